"""The robustness sweep: every perturbation axis alone at several levels, and the presets combined.

A *cell* is one plant perturbation (:class:`~mpc_clone.core.perturbation.PerturbationSpec`): the
nominal plant (``none``), one axis set at one level on top of ``none`` (``payload_rel=0.2``), or a
preset (``realistic``). :data:`AXES` holds each axis's default levels, chosen around the presets'
ranges so that the ``realistic`` preset's value of every axis it perturbs is one of them (and the
``harsh`` one's where it is a single step further); a level is a number or a range ``LO:HI`` of
the spec field, drawn per episode as ``--perturb`` draws it, so ``mpc-clone evaluate --perturb
payload_rel=0.2`` reruns a cell on its own.

:func:`run_sweep` runs every controller of the sweep on every cell through the one evaluator
(:func:`~mpc_clone.core.evaluation.evaluate`; the expert through its cache, which calls it): the same
episodes (seed, protocol, stream) and, per cell, the same plant draws, which depend on
``(seed, stream, episode)`` only. It knows nothing of MLflow, tables or files.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import EvalConfig, evaluate, evaluate_expert_cached, wilson_lower
from mpc_clone.core.evaluation.rollout import ControllerFactory
from mpc_clone.core.experts import ExpertSpecProtocol
from mpc_clone.core.perturbation import PRESETS, RANGE_FIELDS, PerturbationSpec
from mpc_clone.core.robot import Robot

Z_95_TWO_SIDED = 1.959963984540054  # the two-sided 95 % normal quantile of the Wilson intervals
PUSH = {"push_steps": 2, "push_force": (0.02, 0.1)}  # the harsh preset's pushes (a push needs a force)


@dataclass(frozen=True)
class Axis:
    """One perturbation axis of the sweep.

    Args:
        field: the :class:`PerturbationSpec` field a level sets.
        levels: the default levels: numbers, or ``(lo, hi)`` ranges drawn per episode.
        label: what the figure's axis shows, with its unit.
        scale: the figure's factor on a level's magnitude (100: a fraction shown in %).
        spread: a level's magnitude is its largest deviation from 1 (a scale factor ``0.7:1.3``:
            30 %), else its upper bound (the worst case a level draws).
        companions: fields every level of the axis sets besides ``field`` (a push needs its force).
    """

    field: str
    levels: tuple[Any, ...]
    label: str
    scale: float = 1.0
    spread: bool = False
    companions: dict[str, Any] = field(default_factory=dict)

    def magnitude(self, value: Any) -> float:
        lo, hi = (value, value) if not isinstance(value, tuple) else value
        return round(self.scale * (max(abs(1.0 - lo), abs(hi - 1.0)) if self.spread else float(hi)), 9)


# the realistic preset: mass 0.7:1.3, payload_rel 0.2, extra_damping 0:0.02, extra_friction 0.01:0.02,
# delay_steps 1, q_noise 1 mrad, qd_noise 0.01 rad/s; harsh adds gains 0.8:1.2 and pushes (0.02 / step)
AXES: dict[str, Axis] = {
    "mass_scale": Axis("mass_scale", ((0.9, 1.1), (0.8, 1.2), (0.7, 1.3), (0.5, 1.5)),
                       "mass and inertia ± %", scale=100, spread=True),
    "payload_rel": Axis("payload_rel", (0.1, 0.2, 0.3, 0.5), "payload, % of the distal link", scale=100),
    "extra_damping": Axis("extra_damping", ((0.0, 0.01), (0.0, 0.02), (0.0, 0.05)),
                          "extra damping ≤, N·m·s/rad per N·m of limit"),
    "extra_friction": Axis("extra_friction", ((0.0, 0.01), (0.01, 0.02), (0.02, 0.04)),
                           "extra friction ≤, % of the torque limit", scale=100),
    "gain_scale": Axis("gain_scale", ((0.95, 1.05), (0.9, 1.1), (0.8, 1.2)), "actuator gain ± %", scale=100,
                       spread=True),
    "delay_steps": Axis("delay_steps", (1, 2), "actuation delay, control periods"),
    "q_noise": Axis("q_noise", (5e-4, 1e-3, 2e-3), "joint angle noise σ, mrad", scale=1000),
    "qd_noise": Axis("qd_noise", (5e-3, 1e-2, 3e-2), "joint velocity noise σ, rad/s"),
    "push_prob": Axis("push_prob", (0.01, 0.02, 0.05), "push probability per step (2 steps, 2-10 % of the weight)",
                      companions=PUSH),
    # not swept by default (payload_rel is the arm-independent form): kg at the end effector
    "payload_kg": Axis("payload_kg", (0.05, 0.1, 0.2), "payload, kg"),
}  # fmt: skip
DEFAULT_AXES = tuple(a for a in AXES if a != "payload_kg")
DEFAULT_PRESETS = ("none", "mild", "realistic", "harsh")
PRESET_AXIS = "preset"


@dataclass(frozen=True)
class Cell:
    """One plant of the sweep: ``axis`` (an :data:`AXES` key, or ``preset``), ``level`` (its text),
    ``x`` (the level's magnitude on the figure; 0 for the nominal plant, None for other presets)."""

    name: str
    axis: str
    level: str
    x: float | None
    spec: PerturbationSpec

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "axis": self.axis, "level": self.level, "x": self.x,
                "perturbation": self.spec.to_dict()}  # fmt: skip


def level_text(value: Any) -> str:
    if isinstance(value, tuple):
        return f"{value[0]:g}" if value[0] == value[1] else f"{value[0]:g}:{value[1]:g}"
    return f"{value:g}"


def axis_cell(axis: str, value: Any, flag: str = "--levels") -> Cell:
    """The cell of ``axis`` at ``value`` (a number or ``(lo, hi)``): ``none`` with that one axis set."""
    a = AXES[axis]
    name = f"{axis}={level_text(value)}"
    try:
        spec = PerturbationSpec.from_dict({"name": name, a.field: value, **a.companions}, f"{flag} {name}")
    except InputError as exc:
        msg = str(exc)
        raise InputError(msg if msg.startswith(flag) else f"{flag} {name}: {msg}") from exc
    stored = getattr(spec, a.field)
    return Cell(name, axis, level_text(value), a.magnitude(stored), spec)


def preset_cell(name: str) -> Cell:
    return Cell(name, PRESET_AXIS, name, 0.0 if name == "none" else None, PRESETS[name])


def _names(text: str | None, known: Sequence[str], flag: str, noun: str) -> list[str] | None:
    """A comma list of names from ``known`` (None when the flag was not given; '' is the empty list)."""
    if text is None:
        return None
    names = [s.strip() for s in text.split(",") if s.strip()]
    for n in names:
        if n not in known:
            raise InputError(f"{flag}: unknown {noun} {n!r} (known: {', '.join(known)})")
    if len(set(names)) != len(names):
        raise InputError(f"{flag} {text!r}: a name is given twice")
    return names


def parse_levels(texts: Sequence[str]) -> dict[str, list[Any]]:
    """``--levels AXIS=V1,V2[,AXIS=...]`` (repeatable): each value a number or ``LO:HI``."""
    out: dict[str, list[Any]] = {}
    for text in texts:
        axis = None
        for item in (s.strip() for s in str(text).split(",")):
            if "=" in item:
                axis, _, item = (p.strip() for p in item.partition("="))
                if axis not in AXES:
                    raise InputError(f"--levels {text!r}: unknown axis {axis!r} (axes: {', '.join(AXES)})")
                if axis in out:
                    raise InputError(f"--levels {text!r}: the levels of {axis} are given twice")
                out[axis] = []
            if axis is None:
                raise InputError(f"--levels {text!r}: give AXIS=V1,V2,... (V a number or LO:HI): payload_rel=0.1,0.3")
            if not item:
                raise InputError(f"--levels {text!r}: an empty level of {axis}")
            out[axis].append(_level_value(item, axis, text))
    return out


def _level_value(item: str, axis: str, text: str) -> Any:
    parts = item.split(":")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) not in (1, 2) or not all(math.isfinite(v) for v in values):
        raise InputError(f"--levels {text!r}: {item!r} is not a level of {axis} (a number or LO:HI)")
    if AXES[axis].field in RANGE_FIELDS:
        return (values[0], values[-1])
    if len(values) == 2:
        raise InputError(f"--levels {text!r}: {axis} takes one number per level, not a range {item!r}")
    return values[0]


def build_cells(axes: str | None = None, levels: Sequence[str] = (), presets: str | None = None) -> list[Cell]:
    """The sweep's cells from the flags: ``--axes`` (default :data:`DEFAULT_AXES`, and the axes
    ``--levels`` names), ``--levels`` (replaces an axis's default levels) and ``--presets`` (default
    :data:`DEFAULT_PRESETS`); in the order nominal, the axes, the other presets."""
    chosen = _names(axes, list(AXES), "--axes", "axis")
    given = parse_levels(levels)
    if chosen is None:
        chosen = list(DEFAULT_AXES) + [a for a in given if a not in DEFAULT_AXES]
    else:
        extra = [a for a in given if a not in chosen]
        if extra:
            raise InputError(f"--levels: axis {extra[0]} is not one of --axes {axes!r}")
    names = _names(presets, list(PRESETS), "--presets", "preset")
    names = list(DEFAULT_PRESETS) if names is None else names
    cells = [preset_cell("none")] if "none" in names else []
    for axis in chosen:
        seen = set()
        for value in given.get(axis, AXES[axis].levels):
            cell = axis_cell(axis, value)
            if cell.name in seen:
                raise InputError(f"--levels: the level {cell.name} is given twice")
            seen.add(cell.name)
            cells.append(cell)
    cells += [preset_cell(n) for n in names if n != "none"]
    if not cells:
        raise InputError("--axes and --presets leave no plant to sweep: choose an axis or a preset")
    return cells


# ---------------------------------------------------------------------- running it
@dataclass(frozen=True)
class SweepController:
    """A controller of the sweep: ``factory`` (a picklable ``robot -> controller or policy``;
    ``None`` for the expert ``expert`` itself, evaluated through its cache) and ``expert``, the spec
    of its plant (actuation, control period) and of its episodes' targets (IK settings)."""

    name: str
    factory: ControllerFactory | None
    expert: ExpertSpecProtocol


def wilson_interval(successes: int, n: int, z: float = Z_95_TWO_SIDED) -> tuple[float, float]:
    """The Wilson score interval of a rate (two-sided 95 % by default), inside [0, 1] and around the
    rate: its upper bound is one minus the lower bound of the failure rate (the interval is symmetric
    in p, 1 - p); at 0 or n successes the bound on that side is the rate itself, exactly (the
    formula's rounding would put it 1e-17 beyond)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    lo = 0.0 if successes <= 0 else min(p, wilson_lower(successes, n, z))
    hi = 1.0 if successes >= n else max(p, 1.0 - wilson_lower(n - successes, n, z))
    return lo, hi


def cell_result(summary: dict[str, Any]) -> dict[str, Any]:
    """What the sweep keeps of one evaluation JSON (with ``per_episode``): success per tolerance
    with its Wilson interval, first passage, final errors (mean, median, per episode), failures,
    chatter (None in results cached before it was measured)."""
    finals = [e["final_error"] for e in summary["per_episode"]]
    n = len(finals)
    wilson = {}
    for tol in summary["success_rate"]:
        k = sum(1 for f in finals if f is not None and f < float(tol))
        wilson[tol] = list(wilson_interval(k, n))
    keep = ("controller", "observation", "episodes", "success_rate", "success_lower95", "first_passage_rate",
            "mean_final_error_m", "median_final_error_m", "failed_episodes", "failure_reasons", "stop_reasons",
            "saturated_substeps", "chatter", "perturbation_fingerprint", "expert_fingerprint",
            "wall_time_s")  # fmt: skip
    out = {k: summary.get(k) for k in keep}
    out["success_wilson95"] = wilson
    out["final_error_m"] = finals  # per episode, in episode order (None: a failed episode)
    return out


def run_sweep(
    robot: Robot,
    controllers: Sequence[SweepController],
    cells: Sequence[Cell],
    cfg: EvalConfig,
    on_progress: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """Every controller on every cell: ``cfg`` with each controller's plant and the cell's
    perturbation. Returns one record per cell (:meth:`Cell.to_dict` and ``results``: controller
    name -> :func:`cell_result`); ``on_progress(episodes done)`` after every evaluation."""
    done = 0
    out = []
    for cell in cells:
        results = {}
        for c in controllers:
            ccfg = replace(cfg, expert=c.expert, perturbation=cell.spec, record_qpos=0, record_trajectories=False)
            start = done

            def step(d: int, _total: int, start: int = start) -> None:
                if on_progress:
                    on_progress(start + d)

            if c.factory is None:
                summary = {**evaluate_expert_cached(robot, ccfg, on_progress=step), "controller": c.name}
            else:
                result = evaluate(robot, c.factory, ccfg, c.name, latency_decisions=0, on_progress=step)
                summary = json.loads(result.to_json())  # the cached expert's form: non-finite numbers as null
            results[c.name] = cell_result(summary)
            done += cfg.episodes
            if on_progress:
                on_progress(done)
        out.append({**cell.to_dict(), "results": results})
    return out
