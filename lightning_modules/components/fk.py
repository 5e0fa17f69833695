"""The arm's forward kinematics in PyTorch (differentiable, batched), from the plain description of
its chain that :meth:`~mpc_clone.core.robot.kinematics.ArmKinematics.chain` reads from MuJoCo:
``q (B, n) -> end-effector position (B, 3)``, MuJoCo's own frame arithmetic (``mj_kinematics``:
a body's offset and orientation in its parent's frame, then each joint's rotation about its
anchor, or shift along its axis, by ``q - qpos0``). It lets the learned IK train on where its
answer puts the hand, not only on how far its angles are from the expert's IK."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def _quat_matrix(w: float, x: float, y: float, z: float) -> Tensor:
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ],
        dtype=torch.float64,
    )


def _axis_angle(axis: Tensor, angle: Tensor) -> Tensor:
    """Rotation matrices ``(B, 3, 3)`` about the unit ``axis`` by ``angle (B,)`` (Rodrigues)."""
    x, y, z = axis
    k = torch.stack([torch.stack([0 * x, -z, y]), torch.stack([z, 0 * x, -x]), torch.stack([-y, x, 0 * x])])
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    eye = torch.eye(3, dtype=k.dtype, device=k.device)
    return eye + s * k + (1 - c) * (k @ k)


class ChainFK(nn.Module):
    """``q (B, n) -> (B, 3)``: the end-effector site's world position (the chain's dtype follows
    the module's: ``.double()`` for checks against MuJoCo, float32 to train)."""

    def __init__(self, chain: dict) -> None:
        super().__init__()
        self.joints: list[list[tuple[bool, int, float, float]]] = []
        for i, body in enumerate(chain["bodies"]):
            self.register_buffer(f"pos{i}", torch.as_tensor(body["pos"], dtype=torch.float64))
            self.register_buffer(f"rot{i}", _quat_matrix(*[float(v) for v in body["quat"]]))
            spec = []
            for j, jnt in enumerate(body["joints"]):
                axis = torch.as_tensor(jnt["axis"], dtype=torch.float64)
                self.register_buffer(f"axis{i}_{j}", axis / axis.norm())
                self.register_buffer(f"anchor{i}_{j}", torch.as_tensor(jnt["anchor"], dtype=torch.float64))
                spec.append((bool(jnt["hinge"]), int(jnt["arm"]), float(jnt["value"]), float(jnt["qpos0"])))
            self.joints.append(spec)
        self.register_buffer("site", torch.as_tensor(chain["site_pos"], dtype=torch.float64))

    def forward(self, q: Tensor) -> Tensor:
        n = len(q)
        rot = torch.eye(3, dtype=q.dtype, device=q.device).expand(n, 3, 3)
        x = torch.zeros(n, 3, dtype=q.dtype, device=q.device)
        for i, spec in enumerate(self.joints):
            x = x + rot @ getattr(self, f"pos{i}").to(q.dtype)
            rot = rot @ getattr(self, f"rot{i}").to(q.dtype)
            for j, (hinge, arm, value, qpos0) in enumerate(spec):
                angle = (q[:, arm] if arm >= 0 else torch.full((n,), value, dtype=q.dtype, device=q.device)) - qpos0
                axis, anchor = getattr(self, f"axis{i}_{j}").to(q.dtype), getattr(self, f"anchor{i}_{j}").to(q.dtype)
                if hinge:
                    world_anchor = x + rot @ anchor
                    rot = rot @ _axis_angle(axis, angle)
                    x = world_anchor - rot @ anchor
                else:
                    x = x + rot @ axis * angle[:, None]
        return x + rot @ self.site.to(q.dtype)
