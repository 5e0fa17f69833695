"""The arm as one object: a MuJoCo model, its arm joints and actuators, home, identity.

* **Home**: a keyframe named ``home`` gives the start pose of the paper protocol, the canonical
  IK start and the pose of everything that is not the arm; without it, q = 0 (within the limits)
  and the model's ``qpos0``.
* :meth:`Robot.header_attrs` is what datasets and checkpoints store, :meth:`Robot.from_header`
  rebuilds the same model and checks its hash; :attr:`Robot.sha256` covers the text, every asset
  and a non-default arm selection. A Robot pickles as its text and assets (workers rebuild it).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from mpc_clone.core.robot.common import (
    DEFAULT_NON_ARM,
    DEFAULT_SITE,
    HOME_KEY,
    NON_ARM_MODES,
    RobotModelError,
    header_text,
)
from mpc_clone.core.robot.contacts import ArmContacts, resolve_body_pairs
from mpc_clone.core.robot.discovery import arm_bodies, discover_joints, held_actuators
from mpc_clone.core.robot.identity import ROBOT_ALLOW_CONTACT_KEY, decode_assets, encode_assets, model_sha256
from mpc_clone.core.robot.kinematics import ArmKinematics
from mpc_clone.core.robot.mjcf import check_text_assets, compile_model, load_path, paper_arm_path


class Robot(ArmKinematics, ArmContacts):
    """An arm loaded from MJCF.

    Args:
        path: MJCF file; the paper's arm when ``None`` (and ``xml`` is ``None``).
        site: name of the end-effector site.
        xml: MJCF text instead of a path (the dataset stores the MJCF text it was made with).
        assets: files the text uses (``{name: bytes}``), with ``xml``.
        joints: names of the arm's joints (default: every actuated hinge on the site's chain).
        non_arm: ``hold`` (default: actuated joints that are not the arm's stay at their initial
            position, driven by their own actuator) or ``free`` (zero actuator force on them).
        allow_contact: ``[(body_a, body_b), ...]`` whose contacts the target, path and stall checks
            ignore (besides the model's own contacts, :attr:`model_contacts`); recorded in the hash
            and the header when non-empty.
    """

    def __init__(
        self,
        path: str | Path | None = None,
        site: str = DEFAULT_SITE,
        xml: str | None = None,
        assets: Mapping[str, bytes] | None = None,
        joints: Sequence[str] | None = None,
        non_arm: str = DEFAULT_NON_ARM,
        allow_contact: Sequence[Sequence[str]] | None = None,
    ):
        if non_arm not in NON_ARM_MODES:
            raise RobotModelError(f"non-arm joints must be one of {NON_ARM_MODES}, got {non_arm!r}")
        if xml is None:
            path = Path(path) if path is not None else paper_arm_path()
            if not path.is_file():
                raise RobotModelError(f"robot MJCF not found: {path}")
            source = str(path)
            xml, assets = load_path(path)
        else:
            source = "<xml string>"
            assets = dict(assets or {})
            xml = check_text_assets(xml, assets, source)
        self.xml = xml
        self.assets: dict[str, bytes] = dict(assets)
        self.source = source
        self.model = model = compile_model(xml, self.assets, source)
        self.site_name = site
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        if self.site_id < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise RobotModelError(f"MJCF {source} has no site named {site!r} (sites: {names or 'none'})")
        self.joint_selection = list(joints) if joints is not None else None
        self.non_arm = non_arm
        self.home_key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEY)
        self.qpos_home = model.key_qpos[self.home_key].copy() if self.home_key >= 0 else model.qpos0.copy()
        self.joints = discover_joints(model, self.site_id, site, self.joint_selection, source)
        self.n = len(self.joints)
        self.qpos_idx = np.array([j.qpos_adr for j in self.joints])
        self.dof_idx = np.array([j.dof_adr for j in self.joints])
        self.act_idx = np.array([j.actuator_id for j in self.joints])
        self.gear = np.array([j.gear for j in self.joints])
        self.lower = np.array([j.lower for j in self.joints])
        self.upper = np.array([j.upper for j in self.joints])
        self.torque_limit = np.array([j.torque_limit for j in self.joints])
        self.damping = np.array([j.damping for j in self.joints])
        self.frictionloss = np.array([j.frictionloss for j in self.joints])
        self.actuators = [j.actuator for j in self.joints]
        self.plain_motors = all(a is not None and a.plain_motor for a in self.actuators)
        self.held = held_actuators(model, self.joints, self.site_id, non_arm)
        self.home = self.clip_to_limits(self.qpos_home[self.qpos_idx].copy())
        self.timestep = float(model.opt.timestep)
        try:
            self.allowed_bodies = resolve_body_pairs(model, allow_contact or (), f"MJCF {source}")
        except ValueError as exc:
            raise RobotModelError(f"allowed contact: {exc}") from exc
        # the allowed pairs by name, each pair and the list sorted (what the hash and header record)
        names = (tuple(sorted((self.body_name(a), self.body_name(b)))) for a, b in self.allowed_bodies)
        self.allow_contact: tuple[tuple[str, str], ...] = tuple(sorted(names))  # type: ignore[arg-type]
        self.sha256 = model_sha256(xml, self.assets, self.joint_selection, non_arm, self.allow_contact)
        self._scratch = mujoco.MjData(model)
        self.arm_bodies = arm_bodies(model, self.joints)
        self._collide: dict[float, tuple[mujoco.MjModel, mujoco.MjData]] = {}
        self._can_collide: bool | None = None
        self._model_contacts: tuple[tuple[int, int], ...] | None = None

    def __reduce__(self):
        """Pickle as the model text and assets (workers rebuild the same model; MjModel/MjData stay local)."""
        args = (self.xml, self.site_name, self.assets, self.joint_selection, self.non_arm, self.allow_contact)
        return (_rebuild, args)

    # ------------------------------------------------------------------ header
    def header_attrs(self) -> dict[str, Any]:
        """What a dataset header (and a checkpoint) stores to rebuild this robot (:data:`ROBOT_HEADER_KEYS`,
        and :data:`ROBOT_ALLOW_CONTACT_KEY` only when there are allowed contact pairs)."""
        allow = json.dumps([list(p) for p in self.allow_contact])
        return {
            "robot_mjcf": self.xml,
            "robot_sha256": self.sha256,
            "site": self.site_name,
            "n_joints": self.n,
            "robot_assets": encode_assets(self.assets),
            "robot_joints": json.dumps([j.name for j in self.joints]) if self.joint_selection is not None else "",
            "robot_non_arm": self.non_arm,
            # only when there are any: the header of every robot without them is unchanged
            **({ROBOT_ALLOW_CONTACT_KEY: allow} if self.allow_contact else {}),
        }

    @classmethod
    def from_header(cls, header: Mapping[str, Any], site: str | None = None) -> Robot:
        """The robot a dataset header (or a checkpoint's copy of it) names, checked by hash.

        Headers written before assets existed (no ``robot_assets``/``robot_joints``) still load.
        """
        if not header.get("robot_mjcf"):
            raise RobotModelError("the header holds no robot MJCF (robot_mjcf)")
        joints_text = header_text(header.get("robot_joints"))
        joints = json.loads(joints_text) if joints_text.strip() else None
        allow_text = header_text(header.get(ROBOT_ALLOW_CONTACT_KEY))
        allow = json.loads(allow_text) if allow_text.strip() else None
        robot = cls(
            xml=header_text(header["robot_mjcf"]),
            site=str(header.get("site") or site or DEFAULT_SITE),
            assets=decode_assets(header.get("robot_assets")),
            joints=joints,
            non_arm=header_text(header.get("robot_non_arm")) or DEFAULT_NON_ARM,
            allow_contact=allow,
        )
        want = header.get("robot_sha256")
        if want is not None and header_text(want) != robot.sha256:
            raise RobotModelError(
                f"the stored robot does not match its robot_sha256 ({header_text(want)[:12]}… vs {robot.sha256[:12]}…):"
                " MJCF text or assets edited or corrupt"
            )
        if "n_joints" in header and int(header["n_joints"]) != robot.n:
            raise RobotModelError(f"the stored robot has {robot.n} arm joints but the header says {header['n_joints']}")
        return robot

    def __repr__(self) -> str:
        names = ", ".join(j.name for j in self.joints)
        return f"Robot({self.source}, n={self.n}: [{names}], site={self.site_name!r})"


def _rebuild(
    xml: str, site: str, assets: dict[str, bytes], joints: list[str] | None, non_arm: str, allow=()
) -> Robot:
    return Robot(xml=xml, site=site, assets=assets, joints=joints, non_arm=non_arm, allow_contact=allow)
