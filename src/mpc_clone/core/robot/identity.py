"""A model's identity: its hash (text, assets, arm selection) and the asset encoding headers store."""

from __future__ import annotations

import base64
import hashlib
import json
from collections.abc import Mapping, Sequence

import numpy as np

from mpc_clone.core.robot.common import DEFAULT_NON_ARM, RobotModelError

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
# written (and read) only for a robot with allowed contact pairs (``--allow-contact``)
ROBOT_ALLOW_CONTACT_KEY = "robot_allow_contact"


def _arm_key(joints: Sequence[str] | None, non_arm: str) -> str:
    """The arm selection when it is not the default one ('' for the default)."""
    if joints is None and non_arm == DEFAULT_NON_ARM:
        return ""
    return json.dumps({"joints": list(joints) if joints is not None else None, "non_arm": non_arm}, sort_keys=True)


def model_sha256(
    xml: str,
    assets: Mapping[str, bytes] | None = None,
    joints: Sequence[str] | None = None,
    non_arm: str = "hold",
    allow_contact: Sequence[Sequence[str]] = (),
) -> str:
    """sha256 of a model: its MJCF text, every asset (name and bytes), a non-default arm
    selection and the allowed contact pairs (when any). A plain text model with the default
    selection hashes as its text alone (so the hash of every model made before assets existed is
    unchanged)."""
    arm = _arm_key(joints, non_arm)
    allow = json.dumps([list(p) for p in allow_contact]) if allow_contact else ""
    if not assets and not arm and not allow:
        return hashlib.sha256(xml.encode()).hexdigest()
    h = hashlib.sha256(xml.encode())
    for name in sorted(assets or {}):
        h.update(b"\0asset\0" + name.encode() + b"\0" + hashlib.sha256(assets[name]).digest())
    if arm:
        h.update(b"\0arm\0" + arm.encode())
    if allow:
        h.update(b"\0allow_contact\0" + allow.encode())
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
