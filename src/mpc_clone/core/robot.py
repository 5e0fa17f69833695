"""A MuJoCo arm: the hinges on the chain to an end-effector site, driven by affine actuators.

Everything is looked up by name; nothing assumes a number of joints.

* **The arm** is, by default, every hinge on the kinematic chain from the world to the
  end-effector site that is driven (joint transmission) by an actuator whose force is affine in
  its control: ``force = gain * ctrl + bias`` with ``gain = g0 + g1 l + g2 v`` and
  ``bias = b0 + b1 l + b2 v`` (MuJoCo's ``motor``, ``position``, ``velocity`` and ``general``
  with fixed/affine gain and bias, no activation dynamics). ``joints=[...]`` names them instead.
  The simulation inverts each actuator's own law to apply the torque the expert wants.
* **Other joints** belong to the simulation: free objects and unactuated props are left to
  physics; actuated joints off the arm (a gripper finger, an unselected chain joint) are *held*
  at their initial position by their own actuator (``non_arm="hold"``, the default) or left to
  physics with zero actuator force (``non_arm="free"``).
* **Home**: a keyframe named ``home`` gives the start pose of the paper protocol, the canonical
  IK start and the pose of everything that is not the arm; without it, q = 0 (within the limits)
  and the model's ``qpos0``.
* **Assets**: a model loaded from a file travels as one MJCF text (``<include>`` merged) plus the
  bytes of every mesh, texture, height field and skin file it uses (``meshdir``/``texturedir``
  resolved and removed; files keyed by their path relative to the model's directory).
  :meth:`Robot.header_attrs` is what datasets and checkpoints store, :meth:`Robot.from_header`
  rebuilds the same model and checks its hash; :attr:`Robot.sha256` covers the text, every asset
  and a non-default arm selection.
"""

from __future__ import annotations

import base64
import copy
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path, PurePosixPath
from typing import Any

import mujoco
import numpy as np

from mpc_clone.core.errors import InputError

DEFAULT_SITE = "ee_site"
HOME_KEY = "home"
NON_ARM_MODES = ("hold", "free")
DEFAULT_NON_ARM = "hold"
# what a dataset header (and a checkpoint's copy of it) must carry to rebuild the robot
ROBOT_HEADER_KEYS = (
    "robot_mjcf",
    "robot_sha256",
    "site",
    "n_joints",
    "robot_assets",
    "robot_joints",
    "robot_non_arm",
)
ACTUATOR_KINDS = ("motor", "position", "velocity", "general")


class RobotModelError(InputError):
    """The MJCF cannot be used as an arm (does not parse, no site, unactuated hinge, ...)."""


def paper_arm_path() -> Path:
    """Path of the paper's 3-DOF arm MJCF shipped inside the package."""
    return asset_path("arm3dof.xml")


def asset_path(name: str) -> Path:
    """Path of a model shipped in ``mpc_clone/core/assets`` (``arm7dof_table.xml``, ``servo6dof/arm.xml``)."""
    return Path(str(resources.files("mpc_clone.core") / "assets" / name))


# ---------------------------------------------------------------------- model identity
def _arm_key(joints: Sequence[str] | None, non_arm: str) -> str:
    """The arm selection when it is not the default one ('' for the default)."""
    if joints is None and non_arm == DEFAULT_NON_ARM:
        return ""
    return json.dumps({"joints": list(joints) if joints is not None else None, "non_arm": non_arm}, sort_keys=True)


def model_sha256(
    xml: str, assets: Mapping[str, bytes] | None = None, joints: Sequence[str] | None = None, non_arm: str = "hold"
) -> str:
    """sha256 of a model: its MJCF text, every asset (name and bytes) and a non-default arm
    selection. A plain text model with the default selection hashes as its text alone (so the
    hash of every model made before assets existed is unchanged)."""
    arm = _arm_key(joints, non_arm)
    if not assets and not arm:
        return hashlib.sha256(xml.encode()).hexdigest()
    h = hashlib.sha256(xml.encode())
    for name in sorted(assets or {}):
        h.update(b"\0asset\0" + name.encode() + b"\0" + hashlib.sha256(assets[name]).digest())
    if arm:
        h.update(b"\0arm\0" + arm.encode())
    return h.hexdigest()


def encode_assets(assets: Mapping[str, bytes]) -> str:
    """Assets as JSON text: ``{name: {"sha256": hex, "data": base64}}`` ('' when there are none)."""
    if not assets:
        return ""
    return json.dumps(
        {
            k: {"sha256": hashlib.sha256(v).hexdigest(), "data": base64.b64encode(v).decode("ascii")}
            for k, v in sorted(assets.items())
        },
        sort_keys=True,
    )


def decode_assets(text: str | bytes | None) -> dict[str, bytes]:
    """Inverse of :func:`encode_assets`; every asset is checked against its own sha256."""
    if text is None or (isinstance(text, (bytes, np.bytes_)) and not bytes(text)):
        return {}
    if isinstance(text, (bytes, np.bytes_)):
        text = bytes(text).decode()
    text = str(text)
    if not text.strip():
        return {}
    try:
        table = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RobotModelError(f"the stored robot assets are not valid JSON ({exc})") from exc
    out: dict[str, bytes] = {}
    for name, entry in table.items():
        data = base64.b64decode(entry["data"])
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise RobotModelError(f"robot asset {name!r} does not match its sha256 (file edited or corrupt)")
        out[name] = data
    return out


# ---------------------------------------------------------------------- files the model uses
@dataclass(frozen=True)
class _FileRef:
    kind: str  # mesh, texture, hfield, skin
    name: str
    element: Any  # the MjSpec element
    attr: str  # "file" or "cubefiles[i]"
    value: str


def _file_refs(spec: mujoco.MjSpec) -> list[_FileRef]:
    refs: list[_FileRef] = []
    for kind, items in (("mesh", spec.meshes), ("hfield", spec.hfields), ("skin", spec.skins)):
        for el in items:
            if el.file:
                refs.append(_FileRef(kind, el.name, el, "file", el.file))
    for el in spec.textures:
        if el.file:
            refs.append(_FileRef("texture", el.name, el, "file", el.file))
        for i, f in enumerate(list(el.cubefiles)):
            if f:
                refs.append(_FileRef("texture", el.name, el, f"cubefiles[{i}]", f))
    return refs


def _set_ref(ref: _FileRef, value: str) -> None:
    if ref.attr == "file":
        ref.element.file = value
    else:
        i = int(ref.attr[len("cubefiles[") : -1])
        files = list(ref.element.cubefiles)
        files[i] = value
        ref.element.cubefiles = files


def _ref_dir(spec: mujoco.MjSpec, kind: str) -> str:
    return (spec.texturedir if kind == "texture" else spec.meshdir) or ""


def _spec_from(source: str, text: str | None = None, path: Path | None = None) -> mujoco.MjSpec:
    try:
        return mujoco.MjSpec.from_file(str(path)) if path is not None else mujoco.MjSpec.from_string(text)
    except Exception as exc:
        raise RobotModelError(f"cannot parse MJCF {source}: {exc}") from exc


def _load_path(path: Path) -> tuple[str, dict[str, bytes]]:
    """(MJCF text, assets) of a model file: verbatim text when it uses no other file."""
    text = path.read_text()
    spec = _spec_from(str(path), path=path)
    refs = _file_refs(spec)
    if not refs and "<include" not in text:
        return text, {}
    base = path.parent.resolve()
    assets: dict[str, bytes] = {}
    by_file: dict[Path, str] = {}
    for ref in refs:
        rel = os.path.basename(ref.value) if spec.strippath else ref.value
        full = Path(rel) if os.path.isabs(rel) else base / _ref_dir(spec, ref.kind) / rel
        full = Path(os.path.normpath(full.resolve()))
        if not full.is_file():
            raise RobotModelError(
                f"MJCF {path}: {ref.kind} {ref.name or '(unnamed)'!r} uses {full}, which does not exist"
            )
        key = by_file.get(full)
        if key is None:
            try:
                key = PurePosixPath(full.relative_to(base)).as_posix()
            except ValueError:
                key = f"assets/{full.name}"
            stem, n = key, 1
            while key in assets:
                key, n = f"{stem}.{n}", n + 1
            assets[key] = full.read_bytes()
            by_file[full] = key
        _set_ref(ref, key)
    spec.meshdir = ""
    spec.texturedir = ""
    try:
        xml = spec.to_xml()
    except Exception as exc:
        raise RobotModelError(f"MJCF {path} cannot be written back as one text: {exc}") from exc
    return xml, assets


def _check_text_assets(xml: str, assets: Mapping[str, bytes], source: str) -> str:
    """The text to keep for an (xml, assets) model: verbatim when its file references are asset
    names, else normalised (``meshdir``/``texturedir`` folded into the names)."""
    if "file" not in xml:
        return xml
    spec = _spec_from(source, text=xml)
    refs = _file_refs(spec)
    if not refs:
        return xml
    dirs = bool(spec.meshdir or spec.texturedir)
    for ref in refs:
        key = PurePosixPath(os.path.normpath(os.path.join(_ref_dir(spec, ref.kind), ref.value))).as_posix()
        if key not in assets:
            raise RobotModelError(
                f"MJCF {source}: {ref.kind} {ref.name or '(unnamed)'!r} uses file {key!r}, which is not among the"
                f" model's assets ({sorted(assets) or 'none'})"
            )
        if dirs:
            _set_ref(ref, key)
    if not dirs:
        return xml
    spec.meshdir = ""
    spec.texturedir = ""
    return spec.to_xml()


def _compile(xml: str, assets: Mapping[str, bytes], source: str) -> mujoco.MjModel:
    try:
        return (
            mujoco.MjModel.from_xml_string(xml, assets=dict(assets)) if assets else mujoco.MjModel.from_xml_string(xml)
        )
    except Exception as exc:  # mujoco raises ValueError with the compiler's message
        raise RobotModelError(f"cannot compile MJCF {source}: {exc}") from exc


# ---------------------------------------------------------------------- actuators
@dataclass(frozen=True)
class AffineActuator:
    """An actuator whose force is affine in its control, on a joint transmission.

    ``force = (g0 + g1 l + g2 v) ctrl + (b0 + b1 l + b2 v)`` with ``l, v`` the actuator length
    and velocity (``gear * q``, ``gear * qd``), clamped to ``force_range``; joint torque
    ``gear * force``.
    """

    actuator_id: int
    name: str
    kind: str  # motor, position, velocity or general
    gear: float  # transmission gear (actuator_gear[0])
    gain: tuple[float, float, float]
    bias: tuple[float, float, float]
    ctrl_range: tuple[float, float]  # (-inf, inf) when not limited
    force_range: tuple[float, float]

    @property
    def plain_motor(self) -> bool:
        """Force = g0 * ctrl exactly (the fast path of the simulation)."""
        return self.gain[1:] == (0.0, 0.0) and self.bias == (0.0, 0.0, 0.0)

    @property
    def servo(self) -> bool:
        """Position feedback in the bias (``position`` and its relatives)."""
        return self.bias[1] != 0.0 and self.gain[1:] == (0.0, 0.0)

    def torque_interval(self, length: float, velocity: float) -> tuple[float, float]:
        """Joint torques this actuator can apply now (within ctrlrange and forcerange)."""
        g = self.gain[0] + self.gain[1] * length + self.gain[2] * velocity
        b = self.bias[0] + self.bias[1] * length + self.bias[2] * velocity
        c_lo, c_hi = self.ctrl_range
        f1 = b + (g * c_lo if g else 0.0)
        f2 = b + (g * c_hi if g else 0.0)
        f_lo, f_hi = max(min(f1, f2), self.force_range[0]), min(max(f1, f2), self.force_range[1])
        t1, t2 = self.gear * f_lo, self.gear * f_hi
        return min(t1, t2), max(t1, t2)


def _affine_actuator(m: mujoco.MjModel, a: int) -> tuple[AffineActuator | None, str]:
    """The actuator as an :class:`AffineActuator`, or (None, why it cannot be inverted)."""
    name = m.actuator(a).name or f"actuator#{a}"
    if int(m.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
        return None, "its transmission is not a joint"
    if int(m.actuator_dyntype[a]) != int(mujoco.mjtDyn.mjDYN_NONE):
        dyn = mujoco.mjtDyn(int(m.actuator_dyntype[a])).name
        return None, f"it has activation dynamics ({dyn}): its force is not a function of the current control"
    gaintype, biastype = int(m.actuator_gaintype[a]), int(m.actuator_biastype[a])
    if gaintype not in (int(mujoco.mjtGain.mjGAIN_FIXED), int(mujoco.mjtGain.mjGAIN_AFFINE)):
        return None, f"its gain type {mujoco.mjtGain(gaintype).name} is not affine"
    if biastype not in (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE)):
        return None, f"its bias type {mujoco.mjtBias(biastype).name} is not affine"
    if hasattr(m, "actuator_delay") and float(m.actuator_delay[a]) != 0.0:
        return None, "it has a control delay"
    if hasattr(m, "actuator_ctrlnum") and int(m.actuator_ctrlnum[a]) != 1:
        return None, f"it takes {int(m.actuator_ctrlnum[a])} controls"
    g = tuple(float(v) for v in m.actuator_gainprm[a, :3])
    if gaintype == int(mujoco.mjtGain.mjGAIN_FIXED):
        g = (g[0], 0.0, 0.0)
    b = (0.0, 0.0, 0.0)
    if biastype == int(mujoco.mjtBias.mjBIAS_AFFINE):
        b = tuple(float(v) for v in m.actuator_biasprm[a, :3])
    if g[0] == 0.0:
        return None, "its gain is zero at rest (a damper): it cannot apply a torque on demand"
    gear = float(m.actuator_gear[a, 0])
    if gear == 0.0:
        return None, "its gear is zero"
    inf = float("inf")
    c_rng = tuple(float(v) for v in m.actuator_ctrlrange[a]) if m.actuator_ctrllimited[a] else (-inf, inf)
    f_rng = tuple(float(v) for v in m.actuator_forcerange[a]) if m.actuator_forcelimited[a] else (-inf, inf)
    if b == (0.0, 0.0, 0.0) and g[1:] == (0.0, 0.0):
        kind = "motor"
    elif g[1:] == (0.0, 0.0) and b[0] == 0.0 and b[1] == -g[0]:
        kind = "position"
    elif g[1:] == (0.0, 0.0) and b[:2] == (0.0, 0.0) and b[2] == -g[0]:
        kind = "velocity"
    else:
        kind = "general"
    return AffineActuator(a, name, kind, gear, g, b, c_rng, f_rng), ""


@dataclass(frozen=True)
class ArmJoint:
    """One actuated hinge of the arm."""

    name: str
    joint_id: int
    qpos_adr: int
    dof_adr: int
    actuator_id: int
    gear: float  # joint torque per unit control of a plain motor (gear * gain); see ``actuator``
    lower: float
    upper: float
    torque_limit: float  # static symmetric bound |tau| <= torque_limit in N*m at the joint (inf: state-dependent)
    damping: float  # passive viscous damping at the joint (joint's + actuator's gear^2 * damping)
    frictionloss: float
    actuator: AffineActuator | None = None


@dataclass(frozen=True)
class HeldActuator:
    """An actuator that is not the arm's: how the simulation drives it."""

    actuator: AffineActuator
    joint_id: int
    qpos_adr: int
    dof_adr: int
    # "servo": constant control at its initial length (a servo off the arm's chain, e.g. a finger);
    # "pd": held by a gravity-compensated PD through the actuator's law; "free": zero actuator force
    mode: str


class Robot:
    """An arm loaded from MJCF.

    Args:
        path: MJCF file; the paper's arm when ``None`` (and ``xml`` is ``None``).
        site: name of the end-effector site.
        xml: MJCF text instead of a path (the dataset stores the MJCF text it was made with).
        assets: files the text uses (``{name: bytes}``), with ``xml``.
        joints: names of the arm's joints (default: every actuated hinge on the site's chain).
        non_arm: ``hold`` (default: actuated joints that are not the arm's stay at their initial
            position, driven by their own actuator) or ``free`` (zero actuator force on them).
    """

    def __init__(
        self,
        path: str | Path | None = None,
        site: str = DEFAULT_SITE,
        xml: str | None = None,
        assets: Mapping[str, bytes] | None = None,
        joints: Sequence[str] | None = None,
        non_arm: str = DEFAULT_NON_ARM,
    ):
        if non_arm not in NON_ARM_MODES:
            raise RobotModelError(f"non-arm joints must be one of {NON_ARM_MODES}, got {non_arm!r}")
        if xml is None:
            path = Path(path) if path is not None else paper_arm_path()
            if not path.is_file():
                raise RobotModelError(f"robot MJCF not found: {path}")
            source = str(path)
            xml, assets = _load_path(path)
        else:
            source = "<xml string>"
            assets = dict(assets or {})
            xml = _check_text_assets(xml, assets, source)
        self.xml = xml
        self.assets: dict[str, bytes] = dict(assets)
        self.source = source
        self.model = model = _compile(xml, self.assets, source)
        self.site_name = site
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        if self.site_id < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise RobotModelError(f"MJCF {source} has no site named {site!r} (sites: {names or 'none'})")
        self.joint_selection = list(joints) if joints is not None else None
        self.non_arm = non_arm
        self.home_key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, HOME_KEY)
        self.qpos_home = model.key_qpos[self.home_key].copy() if self.home_key >= 0 else model.qpos0.copy()
        self.joints = self._discover_joints()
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
        self.held = self._held_actuators()
        self.home = self.clip_to_limits(self.qpos_home[self.qpos_idx].copy())
        self.timestep = float(model.opt.timestep)
        self.sha256 = model_sha256(xml, self.assets, self.joint_selection, non_arm)
        self._scratch = mujoco.MjData(model)
        self.arm_bodies = self._arm_bodies()
        self._collide: tuple[mujoco.MjModel, mujoco.MjData, float] | None = None
        self._can_collide: bool | None = None

    def __reduce__(self):
        """Pickle as the model text and assets (workers rebuild the same model; MjModel/MjData stay local)."""
        return (_rebuild, (self.xml, self.site_name, self.assets, self.joint_selection, self.non_arm))

    # ------------------------------------------------------------------ header
    def header_attrs(self) -> dict[str, Any]:
        """What a dataset header (and a checkpoint) stores to rebuild this robot (:data:`ROBOT_HEADER_KEYS`)."""
        return {
            "robot_mjcf": self.xml,
            "robot_sha256": self.sha256,
            "site": self.site_name,
            "n_joints": self.n,
            "robot_assets": encode_assets(self.assets),
            "robot_joints": json.dumps([j.name for j in self.joints]) if self.joint_selection is not None else "",
            "robot_non_arm": self.non_arm,
        }

    @classmethod
    def from_header(cls, header: Mapping[str, Any], site: str | None = None) -> Robot:
        """The robot a dataset header (or a checkpoint's copy of it) names, checked by hash.

        Headers written before assets existed (no ``robot_assets``/``robot_joints``) still load.
        """
        if not header.get("robot_mjcf"):
            raise RobotModelError("the header holds no robot MJCF (robot_mjcf)")
        joints_text = _text(header.get("robot_joints"))
        joints = json.loads(joints_text) if joints_text.strip() else None
        robot = cls(
            xml=_text(header["robot_mjcf"]),
            site=str(header.get("site") or site or DEFAULT_SITE),
            assets=decode_assets(header.get("robot_assets")),
            joints=joints,
            non_arm=_text(header.get("robot_non_arm")) or DEFAULT_NON_ARM,
        )
        want = header.get("robot_sha256")
        if want is not None and str(_text(want)) != robot.sha256:
            raise RobotModelError(
                f"the stored robot does not match its robot_sha256 ({str(_text(want))[:12]}… vs {robot.sha256[:12]}…):"
                " MJCF text or assets edited or corrupt"
            )
        if "n_joints" in header and int(header["n_joints"]) != robot.n:
            raise RobotModelError(f"the stored robot has {robot.n} arm joints but the header says {header['n_joints']}")
        return robot

    # ------------------------------------------------------------------ discovery
    def _chain_bodies(self) -> set[int]:
        m, chain = self.model, set()
        b = int(m.site_bodyid[self.site_id])
        while b > 0:
            chain.add(b)
            b = int(m.body_parentid[b])
        return chain

    def _discover_joints(self) -> list[ArmJoint]:
        m = self.model
        chain = self._chain_bodies()
        actuators_of: dict[int, list[int]] = {}
        for a in range(m.nu):
            if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
                actuators_of.setdefault(int(m.actuator_trnid[a, 0]), []).append(a)
        hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        on_chain = [j for j in hinges if int(m.jnt_bodyid[j]) in chain]
        jname = lambda j: m.joint(j).name or f"joint#{j}"  # noqa: E731
        if self.joint_selection is not None:
            ids = []
            for name in self.joint_selection:
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
                if j < 0:
                    names = [jname(k) for k in hinges]
                    raise RobotModelError(f"MJCF {self.source} has no joint named {name!r} (hinges: {names or 'none'})")
                if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                    raise RobotModelError(f"joint {name!r} is not a hinge: the arm is made of hinges")
                if j not in on_chain:
                    raise RobotModelError(f"joint {name!r} does not move the end-effector site {self.site_name!r}")
                if j not in actuators_of:
                    raise RobotModelError(f"joint {name!r} has no actuator (joint transmission)")
                if j in ids:
                    raise RobotModelError(f"joint {name!r} is named twice in the joint selection")
                ids.append(j)
            chosen = sorted(ids)  # model order: the same arm whatever order the names came in
        else:
            chosen = [j for j in on_chain if j in actuators_of]
        for j in on_chain:  # an unactuated hinge on the chain would flop: the arm cannot be controlled
            if j not in actuators_of:
                raise RobotModelError(
                    f"hinge {jname(j)!r} on the arm's chain has no actuator (every arm hinge must be driven by an"
                    " actuator with a joint transmission, e.g. a motor or a position servo)"
                )
        if not chosen:
            raise RobotModelError(
                f"MJCF {self.source} has no hinge joint driven by an actuator on the chain to site {self.site_name!r}"
            )
        arm: list[ArmJoint] = []
        for j in chosen:
            acts = actuators_of[j]
            if len(acts) > 1:
                names = [m.actuator(a).name or f"actuator#{a}" for a in acts]
                raise RobotModelError(f"joint {jname(j)!r} is driven by {len(acts)} actuators {names}: use one")
            a = acts[0]
            act, why = _affine_actuator(m, a)
            if act is None:
                aname = m.actuator(a).name or f"actuator#{a}"
                raise RobotModelError(
                    f"actuator {aname!r} on joint {jname(j)!r} cannot carry the expert's torque: {why} (supported:"
                    " force affine in the control, e.g. motor, position, velocity, general with affine gain and"
                    " bias, no activation dynamics)"
                )
            dof = int(m.jnt_dofadr[j])
            if m.jnt_limited[j]:
                lo, hi = (float(v) for v in m.jnt_range[j])
            else:
                lo, hi = -np.pi, np.pi
            limit = min(abs(act.force_range[0]), abs(act.force_range[1])) * abs(act.gear)
            if act.plain_motor:
                limit = min(limit, min(abs(act.ctrl_range[0]), abs(act.ctrl_range[1])) * abs(act.gain[0] * act.gear))
            if hasattr(m, "jnt_actfrclimited") and m.jnt_actfrclimited[j]:
                limit = min(limit, *(abs(float(v)) for v in m.jnt_actfrcrange[j]))
            damping = float(m.dof_damping[dof])
            if hasattr(m, "actuator_damping"):
                damping += float(m.actuator_damping[a]) * act.gear**2
            arm.append(
                ArmJoint(
                    name=jname(j),
                    joint_id=j,
                    qpos_adr=int(m.jnt_qposadr[j]),
                    dof_adr=dof,
                    actuator_id=a,
                    gear=act.gear * act.gain[0],
                    lower=lo,
                    upper=hi,
                    torque_limit=float(limit),
                    damping=damping,
                    frictionloss=float(m.dof_frictionloss[dof]),
                    actuator=act,
                )
            )
        return arm

    def _held_actuators(self) -> list[HeldActuator]:
        """Actuators that are not the arm's and that the simulation drives (hold or zero force)."""
        m = self.model
        arm_acts = {j.actuator_id for j in self.joints}
        chain = self._chain_bodies()
        out = []
        for a in range(m.nu):
            if a in arm_acts:
                continue
            act, _ = _affine_actuator(m, a)
            if act is None:
                continue  # not invertible: left at its control (0 or the home keyframe's)
            j = int(m.actuator_trnid[a, 0])
            if self.non_arm == "hold":
                # a servo off the chain (a finger) holds by itself; on the chain a servo's sag under the
                # arm's weight would move the end effector: hold exactly (gravity-compensated PD)
                mode = "servo" if act.servo and int(m.jnt_bodyid[j]) not in chain else "pd"
            else:
                mode = "free" if not act.plain_motor else "zero"
            if mode == "zero":
                continue  # a motor at ctrl 0 applies no force
            out.append(HeldActuator(act, j, int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), mode))
        return out

    def _arm_bodies(self) -> np.ndarray:
        """(nbody,) bool: bodies moved by the arm's joints (links, hand, fingers)."""
        m = self.model
        moving = np.zeros(m.nbody, dtype=bool)
        arm_body = {int(m.jnt_bodyid[j.joint_id]) for j in self.joints}
        for b in range(1, m.nbody):
            c = b
            while c > 0:
                if c in arm_body:
                    moving[b] = True
                    break
                c = int(m.body_parentid[c])
        return moving

    # ------------------------------------------------------------------ kinematics
    def _set_scratch(self, q: np.ndarray) -> mujoco.MjData:
        d = self._scratch
        d.qpos[:] = self.qpos_home
        d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(self.model, d)
        return d

    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-effector position (3,) for joint angles ``q`` (n,); other joints at home."""
        return self._set_scratch(q).site_xpos[self.site_id].copy()

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position (3,), positional Jacobian (3, n)) of the end-effector at ``q``."""
        d = self._set_scratch(q)
        mujoco.mj_comPos(self.model, d)
        jacp = np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, d, jacp, None, self.site_id)
        return d.site_xpos[self.site_id].copy(), jacp[:, self.dof_idx]

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def clip_to_limits(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)

    # ------------------------------------------------------------------ collisions
    @property
    def can_collide(self) -> bool:
        """Some geom moved by the arm can touch something (contype/conaffinity or explicit pairs)."""
        if self._can_collide is None:
            self._can_collide = self._any_arm_collision()
        return self._can_collide

    def _any_arm_collision(self) -> bool:
        m = self.model
        arm_geoms = self.arm_bodies[m.geom_bodyid]
        if m.npair:
            return True
        if not arm_geoms.any():
            return False
        types, affin = m.geom_contype, m.geom_conaffinity
        for g in np.nonzero(arm_geoms)[0]:
            if np.any((types[g] & affin) != 0) or np.any((affin[g] & types) != 0):
                return True
        return False

    def contacts_at(self, q: np.ndarray, clearance: float = 0.0) -> list[tuple[int, int, float]]:
        """Contacts ``(geom1, geom2, distance)`` involving an arm body at configuration ``q`` (the rest
        at home), every pair closer than ``clearance`` m included; self-contacts too. Sorted by distance."""
        if not self.can_collide:
            return []
        if self._collide is None or self._collide[2] != clearance:
            m = copy.copy(self.model)
            if clearance > 0:
                m.geom_margin[:] = m.geom_margin + clearance
            self._collide = (m, mujoco.MjData(m), clearance)
        m, d, _ = self._collide
        d.qpos[:] = self.qpos_home
        d.qpos[self.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        return self.arm_contacts(d, limit=clearance)

    def arm_contacts(self, d: mujoco.MjData, limit: float = 0.0) -> list[tuple[int, int, float]]:
        """Contacts of ``d`` (after collision detection) with an arm body and distance below ``limit``."""
        m, arm = self.model, self.arm_bodies
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if g1 < 0 or g2 < 0:
                continue  # flex contacts
            if (arm[m.geom_bodyid[g1]] or arm[m.geom_bodyid[g2]]) and float(c.dist) < limit:
                out.append((g1, g2, float(c.dist)))
        out.sort(key=lambda t: t[2])
        return out

    def contact_name(self, g1: int, g2: int) -> str:
        """``geom (body) / geom (body)`` of a contact pair."""
        m = self.model

        def one(g: int) -> str:
            gname = m.geom(g).name or f"geom#{g}"
            bname = m.body(int(m.geom_bodyid[g])).name or f"body#{int(m.geom_bodyid[g])}"
            return f"{gname} ({bname})"

        return f"{one(g1)} / {one(g2)}"

    def __repr__(self) -> str:
        names = ", ".join(j.name for j in self.joints)
        return f"Robot({self.source}, n={self.n}: [{names}], site={self.site_name!r})"


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode()
    if isinstance(value, np.generic):
        value = value.item()
    return str(value)


def _rebuild(xml: str, site: str, assets: dict[str, bytes], joints: list[str] | None, non_arm: str) -> Robot:
    return Robot(xml=xml, site=site, assets=assets, joints=joints, non_arm=non_arm)
