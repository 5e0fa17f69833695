"""`mpc-clone robustness-merge SWEEP.json...`: one sweep from sweeps run in parts.

A sweep of many plants at 1000 episodes each runs for hours. Run in parts (``mpc-clone
robustness ... --axes A --presets '' --out A.json`` per axis, and one part ``--axes '' --presets
none,mild,realistic,harsh``), a stop loses one part, not all of them; this command makes the parts
one sweep again: the table, and the JSON, figure and MLflow run ``robustness`` would have written.

Parts are one sweep when they ran the same episodes (count, steps, seed, protocol, stream, region,
tolerances) on the same robot and site with the same controllers (name, observation, expert) and
no two fingerprints of one controller differ (:func:`~mpc_clone.workflows.robustness.policy_fingerprint`:
a checkpoint's weights and settings, so a refit of one recipe on one dataset is the same policy;
where a file sat does not matter). A plant may be in one part only. The merged cells are the
nominal plant first, then each axis's levels in level order (the axes in the order the parts first
name them), then the presets; its settings name the axes, levels and presets the cells cover (the
flags that run the same sweep whole) and list the parts. One saved sweep alone is shown again, its
JSON unchanged. ``--no-episodes`` leaves the per-episode final errors out: the record a report
keeps beside its tables (every figure they show; it merges again).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from rich.console import Console

from mpc_clone.core.errors import InputError

SAME_EPISODES = ("episodes", "steps", "seed", "protocol", "stream", "region", "tolerances", "robot_sha256", "site")
LOCATION = ("path", "given", "uri", "fingerprint")  # where a policy sat, and its fingerprint (compared apart)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweeps", nargs="+", metavar="SWEEP.json", help="the parts: `mpc-clone robustness --out` files")
    p.add_argument("--out", default=None, help="the merged sweep's JSON (never written over: see --overwrite)")
    p.add_argument("--figure", default=None, help="the merged sweep's figure as a PNG file")
    p.add_argument("--overwrite", action="store_true", help="write --out and --figure over existing files")
    p.add_argument(
        "--no-episodes",
        action="store_true",
        help="leave the per-episode final errors out of --out: every figure the table and figure show, in a record"
        " small enough to keep beside a report (about 5 KB per plant; it merges again)",
    )
    p.add_argument("--tracking-uri", default=None, help="log the merged sweep as an MLflow run in this store")
    p.add_argument("--experiment", default="robustness", help="MLflow experiment of the run (with --tracking-uri)")


# ---------------------------------------------------------------------- reading a part
def read_part(path: str | Path) -> dict[str, Any]:
    """A saved sweep: the JSON ``mpc-clone robustness --out`` wrote, or one :class:`InputError`."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such sweep file")
    try:
        payload = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{p}: not a sweep's JSON ({exc})") from exc
    shaped = isinstance(payload, dict) and isinstance(payload.get("settings"), dict)
    if not shaped or payload.get("command") != "robustness" or not isinstance(payload.get("cells"), list):
        raise InputError(f"{p}: not the JSON of `mpc-clone robustness --out` (no command, settings and cells)")
    records = payload["settings"].get("controllers")
    named = isinstance(records, list) and all(isinstance(c, dict) and isinstance(c.get("name"), str) for c in records)
    if not named:
        raise InputError(f"{p}: its settings hold no list of named controllers")
    wall = payload.get("wall_time_s")
    if wall is not None and not (isinstance(wall, (int, float)) and math.isfinite(wall)):
        raise InputError(f"{p}: wall_time_s {wall!r} is not a number of seconds")
    names = sorted(c["name"] for c in records)
    for cell in payload["cells"]:
        _check_cell(p, cell, names)
    return payload


def _check_cell(p: Path, cell: Any, names: list[str]) -> None:
    from mpc_clone.core.robustness import AXES, PRESET_AXIS

    if not isinstance(cell, dict) or not {"name", "axis", "level", "results"} <= set(cell):
        raise InputError(f"{p}: a cell without its name, axis, level and results")
    if cell["axis"] != PRESET_AXIS and cell["axis"] not in AXES:
        raise InputError(f"{p}: cell {cell['name']} is on an unknown axis {cell['axis']!r}")
    x = cell.get("x")
    if cell["axis"] != PRESET_AXIS and not (isinstance(x, (int, float)) and math.isfinite(x)):
        raise InputError(f"{p}: cell {cell['name']} has no level magnitude x")
    if not isinstance(cell["results"], dict) or sorted(cell["results"]) != names:
        got = sorted(cell["results"]) if isinstance(cell["results"], dict) else cell["results"]
        raise InputError(f"{p}: cell {cell['name']} has results of {got}, not of {names}")


# ---------------------------------------------------------------------- one sweep?
def _controller_key(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in LOCATION}


def check_same_sweep(first: tuple[str, dict[str, Any]], other: tuple[str, dict[str, Any]]) -> None:
    """``other`` ran the episodes and controllers of ``first`` (each ``(file, payload)``), or one error
    (fingerprints are compared over all parts: :func:`fingerprints`)."""
    (fa, a), (fb, b) = first, other
    sa, sb = a["settings"], b["settings"]
    for k in SAME_EPISODES:
        if sa.get(k) != sb.get(k):
            raise InputError(f"{fb} is not a part of the sweep of {fa}: {k} {sb.get(k)!r} vs {sa.get(k)!r}")
    ca, cb = sa["controllers"], sb["controllers"]
    if [c["name"] for c in ca] != [c["name"] for c in cb]:
        raise InputError(f"{fb} is not a part of the sweep of {fa}: controllers {[c['name'] for c in cb]}"
                         f" vs {[c['name'] for c in ca]}")  # fmt: skip
    for x, y in zip(ca, cb, strict=True):
        if _controller_key(x) != _controller_key(y):
            keys = sorted(k for k in set(x) | set(y) if k not in LOCATION)
            k = next(k for k in keys if (k in x) != (k in y) or x.get(k) != y.get(k))
            raise InputError(f"{fb} is not a part of the sweep of {fa}: controller {x['name']} differs in {k}")


def fingerprints(parts: list[tuple[str, dict[str, Any]]]) -> list[str | None]:
    """Per controller, the one fingerprint its parts record (None if none does); two that differ
    are one error naming both parts."""
    out: list[str | None] = []
    for i, record in enumerate(parts[0][1]["settings"]["controllers"]):
        seen: dict[str, str] = {}
        for name, payload in parts:
            f = payload["settings"]["controllers"][i].get("fingerprint")
            if f and seen and f not in seen:
                other, where = next(iter(seen.items()))
                raise InputError(f"{name} is not a part of the sweep of {where}: controller {record['name']} is"
                                 f" another policy (fingerprint {f[:12]}… vs {other[:12]}…)")  # fmt: skip
            if f:
                seen.setdefault(f, name)
        out.append(next(iter(seen), None))
    return out


# ---------------------------------------------------------------------- the merge
def _parts_of(name: str, payload: dict[str, Any]) -> list[dict[str, Any]]:
    """The parts a payload was made of: its own ``parts`` when it is a merged sweep, else itself."""
    s = payload["settings"]
    if s.get("parts"):
        return list(s["parts"])
    return [{"file": str(Path(name).resolve()), "axes": s.get("axes"), "levels": s.get("levels"),
             "presets": s.get("presets"), "cells": [c["name"] for c in payload["cells"]],
             "wall_time_s": payload.get("wall_time_s")}]  # fmt: skip


def covered(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """The ``robustness`` flags that run ``cells`` whole: ``axes``, ``levels`` (every axis's, in
    ``--levels`` form) and ``presets``."""
    from mpc_clone.core.robustness import PRESET_AXIS

    axes = list(dict.fromkeys(c["axis"] for c in cells if c["axis"] != PRESET_AXIS))
    levels = [f"{a}=" + ",".join(c["level"] for c in cells if c["axis"] == a) for a in axes]
    presets = [c["level"] for c in cells if c["axis"] == PRESET_AXIS]
    return {"axes": ",".join(axes), "levels": levels, "presets": ",".join(presets)}


def merge(parts: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """One sweep payload of ``parts`` (``(file, payload)`` each, checked to be one sweep). One
    plain part is returned as it is."""
    first = parts[0]
    for other in parts[1:]:
        check_same_sweep(first, other)
    prints = fingerprints(parts)
    if len(parts) == 1 and not first[1]["settings"].get("parts"):
        return first[1]
    seen: dict[str, str] = {}
    cells: list[dict[str, Any]] = []
    for name, payload in parts:
        for cell in payload["cells"]:
            if cell["name"] in seen:
                where = "twice in " + name if seen[cell["name"]] == name else f"in {seen[cell['name']]} and {name}"
                raise InputError(f"plant {cell['name']} is {where}: a plant may be in one part only")
            seen[cell["name"]] = name
            cells.append(cell)
    presets = [c for c in cells if c["axis"] == "preset"]
    axes = list(dict.fromkeys(c["axis"] for c in cells if c["axis"] != "preset"))
    ordered = [c for c in presets if c["level"] == "none"]
    ordered += [c for a in axes for c in sorted((c for c in cells if c["axis"] == a), key=lambda c: c["x"])]
    ordered += [c for c in presets if c["level"] != "none"]
    settings = dict(first[1]["settings"])
    settings["controllers"] = [{**r, "fingerprint": f} if f else r
                               for r, f in zip(settings["controllers"], prints, strict=True)]  # fmt: skip
    settings.update(covered(ordered))
    settings["parts"] = [part for n, p in parts for part in _parts_of(n, p)]
    wall = sum(float(p.get("wall_time_s") or 0.0) for _n, p in parts)
    return {"command": "robustness", "settings": settings, "cells": ordered, "wall_time_s": wall}


def without_episodes(cell: dict[str, Any]) -> dict[str, Any]:
    """``cell`` without its controllers' per-episode final errors (``final_error_m``)."""
    results = {n: {k: v for k, v in r.items() if k != "final_error_m"} for n, r in cell["results"].items()}
    return {**cell, "results": results}


def run(args: argparse.Namespace, console: Console) -> None:
    from mpc_clone.workflows import options
    from mpc_clone.workflows import robustness_report as report
    from mpc_clone.workflows.robustness import check_outputs, write_outputs

    for i, s in enumerate(args.sweeps):
        if any(options.same_file(s, t) for t in args.sweeps[:i]):
            raise InputError(f"{s} is given twice")
    for f in (args.out, args.figure):
        if f and any(options.same_file(f, s) for s in args.sweeps):
            raise InputError(f"{f} is one of the parts: write the merged sweep to another file")
    check_outputs(args)
    payload = merge([(str(s), read_part(s)) for s in args.sweeps])
    if args.no_episodes:
        payload = {**payload, "cells": [without_episodes(c) for c in payload["cells"]]}
    report.render_table(console, payload)
    n = len(payload["settings"].get("parts") or [None])
    console.print(f"{len(payload['cells'])} plants from {n} part{'s' if n != 1 else ''}; their wall time"
                  f" {payload.get('wall_time_s') or 0.0:.0f} s", highlight=False)  # fmt: skip
    write_outputs(args, payload, console)
