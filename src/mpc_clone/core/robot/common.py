"""Names every part of the robot package shares: the error type and the defaults of an arm."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError

DEFAULT_SITE = "ee_site"
HOME_KEY = "home"
NON_ARM_MODES = ("hold", "free")
DEFAULT_NON_ARM = "hold"


class RobotModelError(InputError):
    """The MJCF cannot be used as an arm (does not parse, no site, unactuated hinge, ...)."""


def header_text(value: Any) -> str:
    """A header attribute as text (HDF5 gives bytes or NumPy scalars, checkpoints plain values)."""
    if value is None:
        return ""
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).decode()
    if isinstance(value, np.generic):
        value = value.item()
    return str(value)
