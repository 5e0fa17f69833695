"""What several commands share: the robot and region flags, and the checks a command runs on its
flags and files before its first unit of work (each names the flag or file it refuses)."""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mpc_clone.core.errors import InputError
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.experts.registry import EXPERT_HELP, expert_spec, parse_options
from mpc_clone.core.robot import DEFAULT_NON_ARM, NON_ARM_MODES, Robot, RobotModelError

REGION_HELP = (
    "target region: auto (the paper's cylinder on its arm, joint space elsewhere), joint, cylindrical,"
    " cylinder:R0,R1,Z0,Z1[,CX,CY] or box:X0,X1,Y0,Y1,Z0,Z1 (m, world frame)"
)


# ---------------------------------------------------------------------- shared flags
def add_robot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, help="MJCF arm (default: the paper's 3-DOF arm)")
    p.add_argument("--site", default="ee_site", help="end-effector site name")
    p.add_argument(
        "--joints",
        default=None,
        help="NAME,...: the arm's joints (default: every actuated hinge on the chain to the site)",
    )
    p.add_argument(
        "--non-arm",
        choices=NON_ARM_MODES,
        default=DEFAULT_NON_ARM,
        help="actuated joints that are not the arm's (a gripper): 'hold' them where they start with their own"
        " actuator (default) or leave them 'free' (zero actuator force)",
    )
    p.add_argument(
        "--allow-contact",
        action="append",
        default=[],
        metavar="BODY_A:BODY_B",
        help="a pair of bodies whose contact the target, path and stall checks ignore (repeatable; pairs touching"
        " at home or at every sampled configuration are ignored already; recorded with the robot)",
    )


def add_expert_arguments(p: argparse.ArgumentParser) -> None:
    """``--expert``, ``--expert-options`` and ``--expert-option`` (see core/experts/registry.py)."""
    p.add_argument("--expert", default=None, help=EXPERT_HELP)
    p.add_argument(
        "--expert-options",
        default=None,
        metavar="JSON",
        help="the expert's settings as a JSON object: a user's factory's keyword arguments, NMPCParams fields for"
        " nmpc (e.g. '{\"horizon\": 10}'), ExpertSpec/MPCParams/IKParams fields for linear",
    )
    p.add_argument(
        "--expert-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="one setting of the expert (repeatable, after --expert-options; VALUE is JSON or a string)",
    )


def expert_from_args(
    args: argparse.Namespace, linear: ExpertSpec | None = None, actuation: str | None = None
) -> ExpertSpecProtocol:
    """The ``--expert`` flags' spec (built, and for a user's controller imported, here: a wrong
    path fails before any work). ``linear`` is the linear expert the other flags describe;
    ``actuation`` the ``--actuation`` (each kind's default when None)."""
    options = parse_options(args.expert_options, args.expert_option)
    return expert_spec(args.expert or "linear", options, actuation, linear)


def add_perturb_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--perturb SPEC``: the plant's perturbation (core/perturbation.py), parsed in the command's checks."""
    from mpc_clone.core.perturbation import PERTURB_HELP

    p.add_argument("--perturb", default=None, metavar="SPEC", help=f"{what}: {PERTURB_HELP}")


def perturbation_from_args(args: argparse.Namespace):
    """The ``--perturb`` spec (a bad preset, file or field is one error naming the flag)."""
    from mpc_clone.core.perturbation import parse_perturbation

    return parse_perturbation(getattr(args, "perturb", None))


def add_task_argument(p: argparse.ArgumentParser, what: str) -> None:
    """``--task KIND[:key=value,...]``: what the episodes follow (core/task.py), parsed in the checks."""
    from mpc_clone.core.task import TASK_KINDS

    p.add_argument(
        "--task", default=None, metavar="TASK",
        help=f"{what}: one of {', '.join(TASK_KINDS)} (default reach: one fixed target), parameters after a colon,"
        " e.g. circle:radius=0.1,frequency=0.5 or spline:speed=0.5",
    )  # fmt: skip


def task_from_args(args: argparse.Namespace):
    """The ``--task`` spec (an unknown kind or parameter is one error naming the flag)."""
    from mpc_clone.core.task import TaskSpec

    return TaskSpec.parse(getattr(args, "task", None))


def add_region_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--region", default=None, help=REGION_HELP)


def joint_names(text: str | Sequence[str] | None) -> list[str] | None:
    """``--joints a,b`` (or a list) as names; None for the default selection."""
    if not text:
        return None
    items = text.split(",") if isinstance(text, str) else list(text)
    return [name.strip() for name in items if name.strip()] or None


def contact_pairs(items: Sequence[str] | None) -> list[tuple[str, str]]:
    """``--allow-contact A:B`` (repeatable) as body name pairs; InputError naming the flag."""
    out = []
    for item in items or ():
        a, sep, b = str(item).partition(":")
        if not sep or not a.strip() or not b.strip() or ":" in b:
            raise InputError(f"--allow-contact {item!r}: give two body names as BODY_A:BODY_B")
        out.append((a.strip(), b.strip()))
    return out


def robot_from_args(args: argparse.Namespace) -> Robot:
    """The ``--robot/--site/--joints/--non-arm/--allow-contact`` arm (loaded and checked: a bad MJCF
    fails here, an unknown body of ``--allow-contact`` is one error naming the flag)."""
    return load_robot(
        args.robot, args.site, joint_names(args.joints), args.non_arm, getattr(args, "allow_contact", None)
    )


def load_robot(
    path: str | None, site: str, joints: list[str] | None, non_arm: str, allow: Sequence[str] | None
) -> Robot:
    """:class:`Robot` of the robot flags (``allow`` the ``--allow-contact`` strings)."""
    pairs = contact_pairs(allow)
    try:
        return Robot(path, site=site, joints=joints, non_arm=non_arm, allow_contact=pairs)
    except RobotModelError as exc:
        if pairs and str(exc).startswith("allowed contact:"):
            raise InputError(f"--allow-contact: {str(exc).removeprefix('allowed contact: ')}") from exc
        raise


def report_contacts(console, robot: Robot) -> None:
    """The one line naming the contacts the checks leave out (the model's own, the allowed pairs)."""
    note = robot.model_contact_note()
    if note:
        from rich.markup import escape

        console.print(escape(note), highlight=False)


def add_guard_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--guard",
        default=None,
        metavar="CHECKS",
        help="run the policy under the runtime guard (core/evaluation/guard.py): the expert takes over an episode"
        " where a check fails; CHECKS a comma list of progress,feasible ('default': progress)",
    )
    p.add_argument(
        "--guard-expert-option", action="append", default=[], metavar="KEY=VALUE",
        help="a setting of the guard's fallback expert on top of the policy's own (repeatable; a linear expert's"
        " fields, e.g. offset_free=true): the expert that takes over need not be the one that labelled the data",
    )  # fmt: skip


def guard_fallback(spec, pairs: Sequence[str] | None) -> Any:
    """The guard's fallback expert: ``spec`` (the policy's own expert) with ``--guard-expert-option``
    settings on top. Refused for a kind other than ``linear``, or when the settings would change
    the plant (actuation, control period) the policy runs on. (Without ``--guard`` the option is
    refused by the command's checks, before any work.)"""
    if not pairs:
        return spec
    from mpc_clone.core.experts.registry import expert_spec, parse_options

    if getattr(spec, "kind", None) != "linear":
        raise InputError(
            f"--guard-expert-option: the policy's expert is {spec.label}; only a linear expert takes options"
        )
    fallback = expert_spec("linear", parse_options(None, list(pairs)), linear=spec)
    if (fallback.actuation, fallback.control_period) != (spec.actuation, spec.control_period):
        raise InputError(
            "--guard-expert-option: the fallback expert must run the policy's plant (actuation, control period)"
        )
    return fallback


def guard_params(text: str | None):
    """The ``--guard`` flag's :class:`~mpc_clone.core.evaluation.guard.GuardParams` (None: no guard)."""
    if text is None:
        return None
    from mpc_clone.core.evaluation.guard import GuardParams

    if text == "default":
        return GuardParams()
    checks = tuple(c.strip() for c in text.split(",") if c.strip())
    try:
        return GuardParams(checks=checks)
    except InputError as exc:
        raise InputError(f"--guard: {exc}") from exc


# ---------------------------------------------------------------------- values
def at_least(value: int | float, minimum: int | float, flag: str) -> None:
    if not value >= minimum:
        raise InputError(f"{flag} must be >= {minimum}, got {value}")


def positive(value: float, flag: str) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise InputError(f"{flag} must be a positive number, got {value}")


def non_negative(value: float, flag: str) -> None:
    if not (value >= 0 and math.isfinite(value)):
        raise InputError(f"{flag} must be >= 0, got {value}")


def fraction(value: float, flag: str) -> None:
    if not 0 <= value <= 1:
        raise InputError(f"{flag} must be in [0, 1], got {value}")


def seed(value: int, flag: str = "--seed") -> None:
    """NumPy seeds are non-negative integers."""
    if not value >= 0:
        raise InputError(f"{flag} must be >= 0, got {value}")


def formats(text: str | Sequence[str], known: Sequence[str], flag: str = "--formats") -> tuple[str, ...]:
    items = text.split(",") if isinstance(text, str) else list(text)
    chosen = tuple(f.strip() for f in items if f.strip())
    unknown = [f for f in chosen if f not in known]
    if unknown or not chosen:
        raise InputError(f"{flag} must be a non-empty subset of {','.join(known)}; got {list(chosen) or 'nothing'}")
    return chosen


# ---------------------------------------------------------------------- files
def readable_file(path: str | Path, flag: str) -> Path:
    """An existing file this process can open."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{flag} {p}: not found")
    if not p.is_file():
        raise InputError(f"{flag} {p}: not a file")
    try:
        with open(p, "rb"):
            pass
    except OSError as exc:
        raise InputError(f"{flag} {p}: cannot be read ({exc.strerror})") from exc
    return p


def _writable_place(directory: Path, flag: str, target: Path) -> None:
    """``directory`` exists (or can be made) and a file can be created in it; nothing is left."""
    probe = directory.absolute()
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{flag} {target}: {probe} is a file, not a directory")
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as exc:
        raise InputError(f"{flag} {target}: cannot write in {probe} ({exc.strerror or exc})") from exc


def writable_file(path: str | Path, flag: str, overwrite: bool = False, hint: str = "") -> Path:
    """A file to be written: not a directory, in a place that can be written, and (unless
    ``overwrite``) not there yet (``hint`` says what to do instead)."""
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{flag} {p} is a directory, not a file")
    if p.exists() and not overwrite:
        raise InputError(f"{flag} {p} exists{hint or ': choose another ' + flag}")
    _writable_place(p.parent, flag, p)
    return p


def writable_dir(path: str | Path, flag: str, empty: bool = False) -> Path:
    """A directory to be written into (made if missing); with ``empty``, it must not hold files."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"{flag} {p} is a file, not a directory")
    if empty and p.is_dir() and any(p.iterdir()):
        raise InputError(f"{flag} {p} exists and is not empty: choose another {flag}")
    _writable_place(p, flag, p)
    return p


def same_file(a: str | Path, b: str | Path) -> bool:
    a, b = Path(a), Path(b)
    if a.exists() and b.exists():
        return os.path.samefile(a, b)
    return a.absolute() == b.absolute()


# ---------------------------------------------------------------------- a registered policy
def add_tracking_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--tracking-uri",
        default=None,
        help="MLflow store and Model Registry of a models:/ policy (default: $MLFLOW_TRACKING_URI, else"
        " sqlite:///mlruns/mlflow.db)",
    )


def resolve_policy(policy: str, tracking_uri: str | None) -> tuple[str, str | None]:
    """``(policy, None)``, or for an MLflow model URI ``(its export folder, the URI)``: downloaded
    once into the cache (``$MPC_CLONE_CACHE``), then read like any export (robot and parity checks)."""
    from mpc_clone.model_registry import is_model_uri

    if not is_model_uri(policy):
        return policy, None
    from mpc_clone.model_registry import resolve_policy_uri

    return str(resolve_policy_uri(policy, tracking_uri)), policy


# ---------------------------------------------------------------------- a policy's robot
def refuse_other_robot(trained: Robot | None, trained_sha: str | None, given: Robot, policy: str, force: bool) -> None:
    """Refuse ``given`` (the ``--robot``) when it is not the robot ``policy`` was trained on (its
    hash ``trained_sha``), unless ``force`` (``--force-robot``); the message says what differs."""
    if force or not trained_sha or str(trained_sha) == given.sha256:
        return
    from mpc_clone.core.robot_diff import describe_difference, summary

    if trained is not None:
        what = summary(describe_difference(trained, given))
    else:  # a record without the robot itself: only the hashes can be compared
        what = f"robot sha256 {str(trained_sha)[:12]}… vs {given.sha256[:12]}…"
    raise InputError(
        f"--robot {given.source} is not the robot {policy} was trained on (trained vs --robot: {what});"
        " pass --force-robot to run it there anyway"
    )
