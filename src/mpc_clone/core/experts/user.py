"""A user's own controller as the expert (kind ``user``), named by import path.

``--expert package.module:factory`` (imported: installed, or from the current directory) or
``--expert path/to/file.py:factory`` (loaded from the file, which works from any directory and in
every worker), the way Lightning's ``class_path`` names a class. The factory is called as
``factory(robot, **options)`` (``--expert-options``/``--expert-option``, recorded) and returns the
controller: an object with

* ``act(sim)``: the action at the simulation's current state (``sim.state()`` is ``[q, qd]``,
  ``sim.observed_ee_pos()`` the end-effector position, ``sim.bias()`` and ``sim.mass_matrix()``
  the dynamics, ``sim.torque_bounds()`` the actuators' room: on a perturbed plant, ``--perturb``,
  all of them measured and nominal, while ``sim.ee_pos()`` and ``sim.data`` are the true
  plant's), in the dataset's action units (the
  spec's actuation mode: rad/s^2 for ``computed_torque``, N*m beyond ``qfrc_bias`` for ``bias``):
  an array ``(n,)``, or a :class:`~mpc_clone.core.experts.protocol.Decision` to report whether it
  solved and its own timing (a plain array is timed here);
* optionally ``reset(target)``: a new episode (``target.position``, the IK answer ``target.ik.q``);
  whatever it keeps between decisions must start afresh here;
* optionally ``stage_cost(x, ee, u, target)`` and ``terminal_cost(x, ee, target)``: its own
  objective, on which the evaluator's cost ratio is measured; without them, the linear MPC's
  joint-space objective (Q, R, Q_N of :class:`~mpc_clone.core.mpc.MPCParams`) is used.

Every action is checked (shape ``(n,)``, finite): a wrong one is one :class:`ExpertError` naming the
path, as is a path that does not import, a factory that raises and a controller without ``act``.
The spec records the SHA-256 of the factory's source file (part of its fingerprint, so of every
cache key); rebuilding a recorded spec after that file changed is refused (the record's expert no
longer exists). Only that one file is hashed: helpers it imports are not.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from mpc_clone.core.expert import JointSpaceCost
from mpc_clone.core.experts.protocol import Decision, ExpertError, Target, check_action
from mpc_clone.core.ik import IKParams
from mpc_clone.core.mpc import MPCParams
from mpc_clone.core.robot import Robot
from mpc_clone.core.sim import ACTUATION_MODES, DEFAULT_ACTUATION, ArmSim

KIND = "user"
_LOADED: dict[tuple[str, str], Any] = {}  # (file, sha256) -> module loaded from a file path


def split_path(path: str) -> tuple[str, str]:
    """``(module or file, attribute)`` of ``module:attr`` / ``file.py:attr``."""
    where, sep, attr = str(path).rpartition(":")
    if not sep or not where or not attr:
        raise ExpertError(
            f"--expert {path!r}: not 'linear', 'nmpc' or an import path 'package.module:factory' /"
            " 'path/to/file.py:factory'"
        )
    return where, attr


def is_file_path(where: str) -> bool:
    return where.endswith(".py") or "/" in where or "\\" in where


def normalise(path: str) -> str:
    """The path as recorded: a file's made absolute (records are read from other directories)."""
    where, attr = split_path(path)
    return f"{Path(where).resolve()}:{attr}" if is_file_path(where) else f"{where}:{attr}"


def _sha256(file: Path) -> str:
    return hashlib.sha256(file.read_bytes()).hexdigest()


def _module(path: str) -> tuple[Any, Path]:
    where, _ = split_path(path)
    if is_file_path(where):
        file = Path(where)
        if not file.is_file():
            raise ExpertError(f"expert {path}: no such file {file}")
        key = (str(file.resolve()), _sha256(file))
        if key not in _LOADED:
            name = f"mpc_clone_user_expert_{key[1][:16]}"
            spec = importlib.util.spec_from_file_location(name, file)
            if spec is None or spec.loader is None:
                raise ExpertError(f"expert {path}: {file} cannot be loaded as a Python module")
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module  # pickling and dataclasses look their module up by name
            try:
                spec.loader.exec_module(module)
            except Exception as exc:
                sys.modules.pop(name, None)
                raise ExpertError(f"expert {path}: loading {file} raised {type(exc).__name__}: {exc}") from exc
            _LOADED[key] = module
        return _LOADED[key], file
    try:
        module = _import(where)
    except Exception as exc:  # ModuleNotFoundError, or whatever the module raises on import
        raise ExpertError(f"expert {path}: cannot import {where!r} ({type(exc).__name__}: {exc})") from exc
    source = getattr(module, "__file__", None)
    if not source:
        raise ExpertError(f"expert {path}: module {where!r} has no source file to fingerprint")
    return module, Path(source)


def _import(name: str) -> Any:
    """``import name``; a package in the current directory too (as ``python -m`` and ``uvicorn
    app:app`` find it), the directory appended to ``sys.path`` (so worker processes inherit it and
    nothing installed is shadowed)."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        here = os.getcwd()
        if exc.name != name.split(".")[0] or here in sys.path or "" in sys.path:
            raise
        sys.path.append(here)
        return importlib.import_module(name)


def resolve(path: str) -> tuple[Any, str]:
    """``(factory, sha256 of its module's file)`` for an import path; one ExpertError otherwise."""
    module, file = _module(path)
    obj: Any = module
    _, attr = split_path(path)
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ExpertError(f"expert {path}: {file.name} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ExpertError(f"expert {path}: {attr!r} is a {type(obj).__name__}, not a callable factory")
    return obj, _sha256(file)


@dataclass(frozen=True)
class UserExpertSpec:
    """A user's controller and the plant it is designed for.

    Args:
        path: ``package.module:factory`` or ``path/to/file.py:factory`` (made absolute).
        options: keyword arguments of the factory (JSON values).
        actuation: the plant's actuation mode (the units of the controller's action).
        control_period: seconds an action is held.
        friction_compensation: the simulation's dry-friction feed-forward (``computed_torque``).
        torque_margin: the margin of the torque bounds ``sim.torque_bounds()`` reports.
        source_sha256: SHA-256 of the factory's source file: computed when empty; a recorded one
            must match the file.
    """

    path: str
    options: dict[str, Any] = field(default_factory=dict)
    actuation: str = DEFAULT_ACTUATION
    control_period: float = 0.05
    friction_compensation: bool = True
    torque_margin: float = 0.1
    source_sha256: str = ""

    kind: ClassVar[str] = KIND

    def __post_init__(self) -> None:
        if self.actuation not in ACTUATION_MODES:
            raise ExpertError(f"expert {self.path}: actuation must be one of {ACTUATION_MODES}, got {self.actuation!r}")
        if not self.control_period > 0:
            raise ExpertError(f"expert {self.path}: control period must be > 0 s, got {self.control_period}")
        if not isinstance(self.options, dict):
            raise ExpertError(f"expert {self.path}: options must be a mapping, got {type(self.options).__name__}")
        try:
            options = json.loads(json.dumps(self.options, sort_keys=True))
        except (TypeError, ValueError) as exc:
            raise ExpertError(f"expert {self.path}: options must be JSON values ({exc})") from exc
        object.__setattr__(self, "options", options)
        object.__setattr__(self, "path", normalise(self.path))
        _, sha = resolve(self.path)
        if self.source_sha256 and self.source_sha256 != sha:
            raise ExpertError(
                f"expert {self.path}: its source file changed since this record was written (sha256"
                f" {self.source_sha256[:12]}... then, {sha[:12]}... now): the recorded expert cannot be rebuilt;"
                " restore the file, or make the data again with the controller as it is now"
            )
        object.__setattr__(self, "source_sha256", sha)

    def __hash__(self) -> int:
        return hash(self.to_json())

    @property
    def ik(self) -> IKParams:
        return IKParams()

    @property
    def label(self) -> str:
        return self.path

    def with_actuation(self, actuation: str) -> UserExpertSpec:
        return replace(self, actuation=actuation)

    def make_sim(self, robot: Robot) -> ArmSim:
        return ArmSim(
            robot,
            self.actuation,
            self.control_period,
            friction_compensation=self.friction_compensation,
            torque_margin=self.torque_margin,
        )

    def make_expert(self, robot: Robot) -> UserExpert:
        factory, sha = resolve(self.path)
        if sha != self.source_sha256:
            raise ExpertError(f"expert {self.path}: its source file changed while this run was under way")
        try:
            inner = factory(robot, **self.options)
        except Exception as exc:
            raise ExpertError(f"expert {self.path}: the factory raised {type(exc).__name__}: {exc}") from exc
        if not callable(getattr(inner, "act", None)):
            raise ExpertError(f"expert {self.path}: the factory returned a {type(inner).__name__} without act(sim)")
        return UserExpert(inner, robot, self.path)

    def closed_loop_cost(self, robot: Robot):
        expert = self.make_expert(robot)
        inner = expert.inner
        if callable(getattr(inner, "stage_cost", None)) and callable(getattr(inner, "terminal_cost", None)):
            return UserCost(inner, self.path)
        return JointSpaceCost(robot.n, MPCParams())

    def to_dict(self) -> dict[str, Any]:
        return {"kind": KIND, **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> UserExpertSpec:
        d = dict(d)
        kind = d.pop("kind", None)
        if kind != KIND:
            raise ExpertError(f"not a user expert (kind {kind!r})")
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "path" not in known:
            raise ExpertError("a user expert's record lacks its import path")
        return cls(**known)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def fingerprint(self) -> str:
        """Short hash of the path, options, plant and the source file's hash."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]


class UserExpert:
    """The protocol around a user's controller: every action checked, plain arrays timed."""

    def __init__(self, inner: Any, robot: Robot, path: str):
        self.inner, self.robot, self.path = inner, robot, path
        self._reset = getattr(inner, "reset", None)

    def reset(self, target: Target) -> None:
        if callable(self._reset):
            try:
                self._reset(target)
            except Exception as exc:
                raise ExpertError(f"expert {self.path}: reset raised {type(exc).__name__}: {exc}") from exc

    def act(self, sim: ArmSim) -> Decision:
        t0 = time.perf_counter()
        try:
            out = self.inner.act(sim)
        except Exception as exc:
            raise ExpertError(f"expert {self.path}: act raised {type(exc).__name__}: {exc}") from exc
        elapsed = time.perf_counter() - t0
        if isinstance(out, Decision) or hasattr(out, "u"):
            u, solved = out.u, bool(getattr(out, "solved", True))
            elapsed = float(getattr(out, "solve_time_s", elapsed))
        else:
            u, solved = out, True
        u = check_action(u, self.robot.n, self.path)
        sim.last_solved = solved
        return Decision(u=u, solved=solved, solve_time_s=elapsed)


class UserCost:
    """A user's own ``stage_cost``/``terminal_cost``."""

    def __init__(self, inner: Any, path: str):
        self.inner, self.name = inner, f"{path}: its own stage_cost / terminal_cost"

    def stage(self, x: np.ndarray, ee: np.ndarray, u: np.ndarray, target: Target) -> float:
        return float(self.inner.stage_cost(x, ee, u, target))

    def terminal(self, x: np.ndarray, ee: np.ndarray, target: Target) -> float:
        return float(self.inner.terminal_cost(x, ee, target))
