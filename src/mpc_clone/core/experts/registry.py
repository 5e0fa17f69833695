"""The one dispatcher: any expert spec from its record or from the ``--expert`` flag.

Records: a dataset header (``expert_params`` JSON beside ``actuation`` and ``control_period``), a
checkpoint's copy of it, an export manifest's ``expert`` and an evaluation JSON's ``expert``. A
record without ``kind`` is the linear expert (every file written before there were other kinds).

The flag: ``--expert linear`` (the default), ``--expert nmpc`` or an import path
(``package.module:factory`` or ``path/to/file.py:factory``, :mod:`.user`), with options from
``--expert-options JSON`` and ``--expert-option KEY=VALUE`` (later ones win). For the built-in
kinds the options are settings of the spec: for ``nmpc`` any field of
:class:`~mpc_clone.core.nmpc.NMPCParams` (``horizon``, ``solver``, ...) or of the spec
(``control_period``, ``friction_compensation``); for ``linear`` any field of
:class:`~mpc_clone.core.expert.ExpertSpec`, :class:`~mpc_clone.core.mpc.MPCParams` or
:class:`~mpc_clone.core.ik.IKParams`. For a user's controller they are its factory's keyword
arguments.
"""

from __future__ import annotations

import json
from dataclasses import fields, replace
from typing import Any

import numpy as np

from mpc_clone.core.errors import InputError
from mpc_clone.core.expert import ExpertSpec
from mpc_clone.core.experts.protocol import ExpertError, ExpertSpecProtocol
from mpc_clone.core.experts.user import KIND as USER_KIND
from mpc_clone.core.experts.user import UserExpertSpec
from mpc_clone.core.ik import IKParams
from mpc_clone.core.mpc import MPCParams
from mpc_clone.core.nmpc import NMPCParams
from mpc_clone.core.nmpc_expert import NMPCExpertSpec
from mpc_clone.core.observer import ObserverParams
from mpc_clone.core.robot import Robot

BUILT_IN = ("linear", "nmpc")
KINDS = (*BUILT_IN, USER_KIND)
EXPERT_HELP = (
    "the expert: 'linear' (IK + linear MPC, default), 'nmpc' (nonlinear MPC on the full dynamics, Cartesian cost)"
    " or your own controller 'package.module:factory' / 'path/to/file.py:factory' (factory(robot, **options)"
    " returns an object with act(sim) and optionally reset(target))"
)


def expert_spec_from_dict(d: dict[str, Any]) -> ExpertSpecProtocol:
    """The spec a record describes (``kind`` absent: the linear expert)."""
    kind = d.get("kind", "linear")
    if kind == "linear":
        return ExpertSpec.from_dict(d)
    if kind == "nmpc":
        try:
            return NMPCExpertSpec.from_dict(d)
        except TypeError as exc:  # a field this version does not know
            raise ExpertError(f"an NMPC expert record this version cannot read ({exc})") from exc
    if kind == USER_KIND:
        return UserExpertSpec.from_dict(d)
    raise ExpertError(f"unknown expert kind {kind!r} in a record (known: {', '.join(KINDS)})")


def expert_spec_from_header(header: dict[str, Any]) -> ExpertSpecProtocol:
    """The expert a dataset (or a checkpoint's copy of its header) was made with."""
    try:
        params = json.loads(str(header.get("expert_params") or "{}"))
    except json.JSONDecodeError as exc:
        raise ExpertError(f"the record's expert_params is not JSON ({exc})") from exc
    if params.get("kind", "linear") == "linear":
        return ExpertSpec.from_header(header)
    spec = expert_spec_from_dict(params)
    for key in ("actuation", "control_period"):
        if key in header and str(header[key]) != str(getattr(spec, key)):
            raise ExpertError(f"the record's {key} {header[key]} differs from its expert's ({getattr(spec, key)})")
    return spec


def rests_at_zero(header: dict[str, Any]) -> bool:
    """Whether the expert a dataset header records commands exactly 0 at rest on its goal, on the
    nominal plant: the linear MPC without a disturbance estimate (both actuation modes compensate
    gravity and bias, and its QP's optimum at zero error is zero), and the NMPC on an arm without
    joint springs (at rest on its goal every term of its cost is least with ``u = 0``, which keeps
    the arm there in both its actuation modes; a spring's force would need ``u`` against it). The
    offset-free one commands the estimate's negative there; a user's controller's rest is not
    known here."""
    try:
        params = json.loads(str(header.get("expert_params") or "{}"))
    except json.JSONDecodeError:
        return False
    kind = params.get("kind", "linear")
    if kind == NMPCExpertSpec.kind:
        robot = Robot.from_header(header)
        return not np.any(robot.model.jnt_stiffness[[j.joint_id for j in robot.joints]])
    return kind == "linear" and not params.get("offset_free", False)


def header_observer(header: dict[str, Any], what: str) -> ObserverParams:
    """The disturbance observer (gain, assumed delay, control period) of the offset-free expert a
    dataset header (or a checkpoint's copy of it) records; any other expert is one
    :class:`~mpc_clone.core.errors.InputError` saying that ``what`` needs the offset-free one."""
    spec = expert_spec_from_header(header)
    params = getattr(spec, "observer_params", lambda: None)()
    if params is None:
        raise InputError(
            f"{what} needs data of the offset-free expert (generate --expert-option offset_free=true), whose"
            f" observer's estimate it reads; this data's expert is {spec.label}"
        )
    return params


def record_label(header: dict[str, Any]) -> str:
    """A line naming a record's expert without building it (a user's module is not imported)."""
    try:
        params = json.loads(str(header.get("expert_params") or "{}"))
    except json.JSONDecodeError:
        return "unreadable expert_params"
    kind = params.get("kind", "linear")
    if kind == "linear":
        return f"linear MPC ({params.get('mpc_impl', 'fast')}{', offset-free' if params.get('offset_free') else ''})"
    if kind == "nmpc":
        p = params.get("nmpc", {})
        return f"NMPC ({p.get('solver', 'ipopt')}, {p.get('hessian', 'exact')} Hessian, horizon {p.get('horizon')})"
    if kind == USER_KIND:
        return f"{params.get('path')} {json.dumps(params.get('options', {}), sort_keys=True)}"
    return f"unknown kind {kind!r}"


def describe(spec: ExpertSpecProtocol) -> dict[str, Any]:
    """What an evaluation JSON records of its expert."""
    return {"kind": spec.kind, "label": spec.label, "fingerprint": spec.fingerprint(), "params": spec.to_dict()}


# ---------------------------------------------------------------------- the --expert flag
def parse_options(options_json: str | None = None, pairs: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """``--expert-options JSON`` then every ``--expert-option KEY=VALUE`` (a VALUE that is not JSON
    is a string), as one mapping."""
    out: dict[str, Any] = {}
    if options_json:
        try:
            given = json.loads(options_json)
        except json.JSONDecodeError as exc:
            raise ExpertError(f"--expert-options {options_json!r}: not JSON ({exc})") from exc
        if not isinstance(given, dict):
            raise ExpertError(f"--expert-options {options_json!r}: a JSON object is needed, e.g. '{{\"gain\": 2}}'")
        out.update(given)
    for pair in pairs:
        key, sep, value = str(pair).partition("=")
        if not sep or not key.strip():
            raise ExpertError(f"--expert-option {pair!r}: KEY=VALUE is needed, e.g. gain=2")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def _settings(options: dict[str, Any], kind: str, groups: dict[str, tuple[str, ...]]) -> dict[str, dict[str, Any]]:
    """``options`` sorted into the dataclass each key belongs to; an unknown key is one error."""
    out: dict[str, dict[str, Any]] = {g: {} for g in groups}
    for key, value in options.items():
        group = next((g for g, names in groups.items() if key in names), None)
        if group is None:
            known = ", ".join(sorted({n for names in groups.values() for n in names}))
            raise ExpertError(f"--expert-option {key!r}: the {kind} expert has no such setting (known: {known})")
        out[group][key] = tuple(value) if isinstance(value, list) else value
    return out


def _names(cls, skip: tuple[str, ...] = ()) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls) if f.name not in skip)


def expert_spec(
    name: str = "linear",
    options: dict[str, Any] | None = None,
    actuation: str | None = None,
    linear: ExpertSpec | None = None,
) -> ExpertSpecProtocol:
    """The spec the ``--expert`` flag names.

    Args:
        name: ``linear``, ``nmpc`` or an import path.
        options: settings of a built-in kind, or the factory's keyword arguments.
        actuation: the plant's actuation mode (``--actuation``); each kind's default when ``None``
            (the linear expert's is the one in ``linear``).
        linear: the linear expert the other flags describe (a profile's, ``--mpc``...).
    """
    options = dict(options or {})
    try:
        if name == "linear":
            base = linear or ExpertSpec()
            groups = {"spec": _names(ExpertSpec, ("ik", "mpc")), "mpc": _names(MPCParams, ("dt",)),
                      "ik": _names(IKParams)}  # fmt: skip
            s = _settings(options, name, groups)
            spec = replace(base, mpc=replace(base.mpc, **s["mpc"]), ik=replace(base.ik, **s["ik"]), **s["spec"])
            observer = [k for k in ("observer_gain", "assumed_delay") if k in s["spec"]]
            if observer and not spec.offset_free:
                raise ExpertError(
                    f"--expert-option {observer[0]} needs offset_free=true (the offset-free expert's observer and"
                    " predictor; the plain expert has none)"
                )
            return spec.with_actuation(actuation) if actuation else spec
        if name == "nmpc":
            groups = {"spec": _names(NMPCExpertSpec, ("nmpc",)), "nmpc": _names(NMPCParams, ("dt",))}
            s = _settings(options, name, groups)
            spec = NMPCExpertSpec(nmpc=NMPCParams(**s["nmpc"]), **s["spec"])
            return spec.with_actuation(actuation) if actuation else spec
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ExpertError):
            raise
        raise ExpertError(f"--expert {name} --expert-option: {exc}") from exc
    return UserExpertSpec(name, options, **({"actuation": actuation} if actuation else {}))
