"""The evaluation episodes of a moving task, drawn once and kept on disk.

Drawing a moving reference is the slow part of evaluating on one: every point is solved by IK and
checked (limits, contacts, the torque it needs), and a 10 cm circle on the paper arm is redrawn
about 40 times before one fits its joint limits (0.3-0.6 s an episode). The same episodes are
drawn again by every controller evaluated on them: the expert, every policy, every study trial,
every periodic evaluation on the validation seed. So each episode's spec is written once, as an
``.npz`` of plain arrays and a JSON of its scalars (no pickle), under a key of everything it
depends on, and read back by later evaluations: the same specs, bit for bit (tested).

Reach episodes are not kept: their targets take microseconds.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mpc_clone.core.episodes import EpisodeSpec, make_episode
from mpc_clone.core.ik import IKResult
from mpc_clone.core.targets import Sampler, Target
from mpc_clone.core.task import ARRAY_FIELDS, Reference

if TYPE_CHECKING:
    from mpc_clone.core.robot import Robot

# ``cfg`` below is an :class:`~mpc_clone.core.evaluation.config.EvalConfig` (which calls this module:
# not imported here, so the two do not import each other)

# bumped whenever what a kept episode holds, or how an episode is drawn (the sampler's checks, the
# task's reference), changes within one package version: the key names the inputs, not the code
REFERENCE_FORMAT = 1


def reference_key(robot: Robot, cfg: Any) -> str:
    """Everything an evaluation episode of a moving task depends on, but its index: the arm (its
    model, arm selection, allowed contacts, end-effector site), the sampler and the IK that check
    the points, seed, stream, start protocol, task, episode length and control period, version."""
    from mpc_clone import __version__

    key = {
        "robot": robot.sha256,
        "site": robot.site_name,
        "sampler": cfg.sampler,
        "ik": asdict(cfg.expert.ik),
        "seed": cfg.seed,
        "stream": cfg.stream,
        "initial": cfg.initial,
        "task": cfg.task.to_dict(),
        "steps": cfg.steps,
        "dt": cfg.control_period,
        "version": __version__,
        "format": REFERENCE_FORMAT,
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:20]


def cached_specs(
    robot: Robot, sampler: Sampler, cfg: Any, indices: Sequence[int], cache_dir: Path
) -> tuple[list[EpisodeSpec], float]:
    """The specs of episodes ``indices`` of ``cfg`` (a moving task), read from ``cache_dir`` where
    they were kept and drawn (then kept) where not; and the mean seconds each took to draw (the
    IK time per target, as :func:`~mpc_clone.core.episodes.episode_specs` returns it)."""
    folder = cache_dir / "references" / reference_key(robot, cfg)
    specs, seconds = [], []
    for i in indices:
        path = folder / f"{int(i)}.npz"
        kept = _read(path)
        if kept is None:
            t0 = time.perf_counter()
            spec = make_episode(
                robot, sampler, cfg.seed, int(i), cfg.initial, stream=cfg.stream, task=cfg.task, steps=cfg.steps,
                dt=cfg.control_period,
            )  # fmt: skip
            kept = (spec, time.perf_counter() - t0)
            _write(path, *kept)
        specs.append(kept[0])
        seconds.append(kept[1])
    return specs, float(np.mean(seconds)) if seconds else 0.0


def _write(path: Path, spec: EpisodeSpec, seconds: float) -> None:
    """One episode, written whole or not at all (two processes drawing it write the same bytes)."""
    t, ref = spec.target, spec.target.reference
    scalars = {
        "index": spec.index,
        "seed": spec.seed,
        "ik": {"converged": bool(t.ik.converged), "residual": float(t.ik.residual), "iterations": int(t.ik.iterations)},
        "draws": t.draws,
        "rejected": t.rejected,
        "rejected_pairs": t.rejected_pairs,
        "step": t.step,
        "reference": ref.attrs(),
        "seconds": seconds,
    }
    arrays = {"position": t.position, "ik_q": t.ik.q, "q0": spec.q0, "qd0": spec.qd0}
    arrays.update({f"ref_{k}": v for k, v in ref.to_arrays().items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, scalars=np.array(json.dumps(scalars)), **arrays)
    tmp.replace(path)


def _read(path: Path) -> tuple[EpisodeSpec, float] | None:
    """A kept episode, or None when it is missing or unreadable (then it is drawn again)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            s = json.loads(str(z["scalars"]))
            arrays = {k: np.array(z[k]) for k in z.files if k != "scalars"}
        ref = Reference.from_arrays({k: arrays[f"ref_{k}"] for k in ARRAY_FIELDS}, s["reference"])
        ik = IKResult(q=arrays["ik_q"], **s["ik"])
        target = Target(
            position=arrays["position"], ik=ik, draws=int(s["draws"]), rejected=s["rejected"],
            rejected_pairs=s["rejected_pairs"], reference=ref, step=int(s["step"]),
        )  # fmt: skip
        spec = EpisodeSpec(int(s["index"]), int(s["seed"]), target, arrays["q0"], arrays["qd0"])
        return spec, float(s["seconds"])
    except (OSError, ValueError, KeyError, TypeError):  # a truncated or foreign file: drawn again
        return None
