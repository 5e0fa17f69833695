"""What differs between two arms, in words: for refusing a policy on a robot other than its own.

Two robots with different :attr:`~mpc_clone.core.robot.Robot.sha256` may differ in anything the
MJCF says. :func:`describe_difference` names what matters to a policy, in this order: the arm's
joints (count, names, axes, ranges, damping, armature, friction), the bodies (position, which is
where link lengths live, orientation, mass, inertia), the actuators of the arm's joints (gear,
control and force ranges, gain and bias), the end-effector site, the simulation (timestep,
gravity). Bodies and actuators are matched by name. Two models that differ only elsewhere (a
geom's size or colour, contacts, assets) are said to differ "elsewhere in the MJCF".
"""

from __future__ import annotations

import numpy as np

from mpc_clone.core.robot import Robot

_TOL = 1e-9


def _fmt(v) -> str:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    text = ", ".join(f"{x:.4g}" for x in a)
    return text if a.size == 1 else f"({text})"


def _differs(x, y) -> bool:
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    return x.shape != y.shape or not np.allclose(x, y, rtol=0.0, atol=_TOL, equal_nan=True)


def _named(model, kind: str, count: int) -> dict[str, int]:
    get = getattr(model, kind)
    return {get(i).name: i for i in range(count) if get(i).name}


def _joints(a: Robot, b: Robot) -> list[str]:
    na, nb = [j.name for j in a.joints], [j.name for j in b.joints]
    if na != nb:
        return [f"joints: {len(na)} ({', '.join(na)}) vs {len(nb)} ({', '.join(nb)})"]
    out = []
    for ja, jb in zip(a.joints, b.joints, strict=True):
        fields = {
            "axis": (a.model.jnt_axis[ja.joint_id], b.model.jnt_axis[jb.joint_id], ""),
            "range": ((ja.lower, ja.upper), (jb.lower, jb.upper), " rad"),
            "damping": (ja.damping, jb.damping, ""),
            "armature": (a.model.dof_armature[ja.dof_adr], b.model.dof_armature[jb.dof_adr], ""),
            "frictionloss": (ja.frictionloss, jb.frictionloss, ""),
        }
        out += [f"joint {ja.name} {k} {_fmt(x)} vs {_fmt(y)}{u}" for k, (x, y, u) in fields.items() if _differs(x, y)]
    return out


def _bodies(a: Robot, b: Robot) -> list[str]:
    ba, bb = _named(a.model, "body", a.model.nbody), _named(b.model, "body", b.model.nbody)
    out = []
    only = sorted(set(ba) ^ set(bb))
    if only:
        out.append(f"bodies only in one of them: {', '.join(only)}")
    for name in [n for n in ba if n in bb and n != "world"]:
        i, k = ba[name], bb[name]
        fields = {
            "position": (a.model.body_pos[i], b.model.body_pos[k], " m"),
            "orientation": (a.model.body_quat[i], b.model.body_quat[k], " (quaternion)"),
            "mass": (a.model.body_mass[i], b.model.body_mass[k], " kg"),
            "inertia": (a.model.body_inertia[i], b.model.body_inertia[k], " kg m^2"),
        }
        out += [f"body {name} {f} {_fmt(x)} vs {_fmt(y)}{u}" for f, (x, y, u) in fields.items() if _differs(x, y)]
    return out


def _actuators(a: Robot, b: Robot) -> list[str]:
    out = []
    for ja, jb in zip(a.joints, b.joints):  # noqa: B905 - joint lists may differ: described above
        if ja.name != jb.name:
            continue
        i, k = ja.actuator_id, jb.actuator_id
        ma, mb = a.model, b.model
        fields = {
            "gear": (ma.actuator_gear[i, 0], mb.actuator_gear[k, 0]),
            "ctrlrange": (ma.actuator_ctrlrange[i], mb.actuator_ctrlrange[k]),
            "forcerange": (ma.actuator_forcerange[i], mb.actuator_forcerange[k]),
            "gain": (ma.actuator_gainprm[i, :3], mb.actuator_gainprm[k, :3]),
            "bias": (ma.actuator_biasprm[i, :3], mb.actuator_biasprm[k, :3]),
            "torque limit": (ja.torque_limit, jb.torque_limit),
        }
        kinds = (int(ma.actuator_gaintype[i]), int(ma.actuator_biastype[i]), int(ma.actuator_dyntype[i]))
        other = (int(mb.actuator_gaintype[k]), int(mb.actuator_biastype[k]), int(mb.actuator_dyntype[k]))
        if kinds != other:
            out.append(f"actuator of {ja.name}: another kind (gain/bias/dynamics type {kinds} vs {other})")
        out += [f"actuator of {ja.name} {f} {_fmt(x)} vs {_fmt(y)}" for f, (x, y) in fields.items() if _differs(x, y)]
    return out


def _site_and_sim(a: Robot, b: Robot) -> list[str]:
    out = []
    if a.site_name != b.site_name:
        out.append(f"end-effector site {a.site_name} vs {b.site_name}")
    elif _differs(a.model.site_pos[a.site_id], b.model.site_pos[b.site_id]):
        pa, pb = a.model.site_pos[a.site_id], b.model.site_pos[b.site_id]
        out.append(f"site {a.site_name} position {_fmt(pa)} vs {_fmt(pb)} m")
    if _differs(a.timestep, b.timestep):
        out.append(f"timestep {a.timestep:g} vs {b.timestep:g} s")
    if _differs(a.model.opt.gravity, b.model.opt.gravity):
        out.append(f"gravity {_fmt(a.model.opt.gravity)} vs {_fmt(b.model.opt.gravity)} m/s^2")
    if a.non_arm != b.non_arm:
        out.append(f"non-arm joints {a.non_arm} vs {b.non_arm}")
    if a.allow_contact != b.allow_contact:
        def pairs(r: Robot) -> str:
            return ", ".join(f"{x}:{y}" for x, y in r.allow_contact) or "none"

        out.append(f"allowed contacts (--allow-contact) {pairs(a)} vs {pairs(b)}")
    return out


def describe_difference(a: Robot, b: Robot) -> list[str]:
    """What differs from ``a`` to ``b``, one short phrase each (``a``'s value first); empty when
    the two are the same model (equal :attr:`~mpc_clone.core.robot.Robot.sha256`)."""
    if a.sha256 == b.sha256:
        return []
    out = _joints(a, b) + _bodies(a, b) + _actuators(a, b) + _site_and_sim(a, b)
    return out or ["elsewhere in the MJCF (geometry, contacts, options or assets: the robot hashes differ)"]


def summary(differences: list[str], limit: int = 4) -> str:
    """The first ``limit`` differences joined for a one-line message."""
    shown = "; ".join(differences[:limit])
    more = len(differences) - limit
    return shown + (f"; and {more} more" if more > 0 else "")
