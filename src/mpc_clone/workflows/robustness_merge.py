"""`mpc-clone robustness-merge SWEEP.json...`: one sweep from sweeps run in parts.

A sweep of many plants at 1000 episodes each runs for hours. Run in parts (``mpc-clone
robustness ... --axes A --presets '' --out A.json``, one part per axis, on one machine after
another or on several), a stop loses one part, not all of them; this command makes the parts one
sweep again: the table, and the JSON, figure and MLflow run ``robustness`` would have written.

Parts are one sweep when they ran the same episodes (count, steps, seed, protocol, stream, region,
tolerances) on the same robot with the same controllers (name, observation, expert, and the
policy's fingerprint where both record it: a checkpoint's weights and settings, an export's
files; where a file sat does not matter, and a refit of one recipe on one dataset is the same
policy). A plant may be in
one part only. The merged cells are the nominal plant first, then the axes and presets in the
order the parts first name them. One saved sweep alone is shown again (its table, and ``--figure``
or ``--tracking-uri`` made from it).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape

from mpc_clone.core.errors import InputError

SAME_EPISODES = ("episodes", "steps", "seed", "protocol", "stream", "region", "tolerances", "robot_sha256")
LOCATION = ("path", "given", "uri", "fingerprint")  # where a policy sat, and its fingerprint (compared apart)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweeps", nargs="+", metavar="SWEEP.json", help="the parts: `mpc-clone robustness --out` files")
    p.add_argument("--out", default=None, help="the merged sweep's JSON (never written over: see --overwrite)")
    p.add_argument("--figure", default=None, help="the merged sweep's figure as a PNG file")
    p.add_argument("--overwrite", action="store_true", help="write --out and --figure over existing files")
    p.add_argument("--tracking-uri", default=None, help="log the merged sweep as an MLflow run in this store")
    p.add_argument("--experiment", default="robustness", help="MLflow experiment of the run (with --tracking-uri)")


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
    names = [c.get("name") for c in payload["settings"].get("controllers", [])]
    for cell in payload["cells"]:
        if not isinstance(cell, dict) or not {"name", "axis", "level", "results"} <= set(cell):
            raise InputError(f"{p}: a cell without its name, axis, level and results")
        if sorted(cell["results"]) != sorted(names):
            raise InputError(f"{p}: cell {cell['name']} has results of {sorted(cell['results'])}, not of {names}")
    return payload


def _controller_key(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in LOCATION}


def check_same_sweep(first: tuple[str, dict[str, Any]], other: tuple[str, dict[str, Any]]) -> None:
    """``other`` ran the episodes and controllers of ``first`` (each ``(file, payload)``), or one error."""
    (fa, a), (fb, b) = first, other
    sa, sb = a["settings"], b["settings"]
    for k in SAME_EPISODES:
        if sa.get(k) != sb.get(k):
            raise InputError(f"{fb} is not a part of the sweep of {fa}: {k} {sb.get(k)!r} vs {sa.get(k)!r}")
    ca, cb = sa.get("controllers", []), sb.get("controllers", [])
    if [c["name"] for c in ca] != [c["name"] for c in cb]:
        raise InputError(f"{fb} is not a part of the sweep of {fa}: controllers {[c['name'] for c in cb]}"
                         f" vs {[c['name'] for c in ca]}")  # fmt: skip
    for x, y in zip(ca, cb, strict=True):
        if _controller_key(x) != _controller_key(y):
            differ = sorted(k for k in set(x) | set(y) if k not in LOCATION and x.get(k) != y.get(k))
            raise InputError(f"{fb} is not a part of the sweep of {fa}: controller {x['name']} differs in {differ[0]}")
        if x.get("fingerprint") and y.get("fingerprint") and x["fingerprint"] != y["fingerprint"]:
            raise InputError(f"{fb} is not a part of the sweep of {fa}: controller {x['name']} is another policy"
                             f" (fingerprint {y['fingerprint'][:12]}… vs {x['fingerprint'][:12]}…)")  # fmt: skip


def _parts_of(name: str, payload: dict[str, Any]) -> list[dict[str, Any]]:
    """The parts a payload was made of: its own ``parts`` when it is a merged sweep, else itself."""
    s = payload["settings"]
    if s.get("parts"):
        return list(s["parts"])
    return [{"file": name, "axes": s.get("axes"), "levels": s.get("levels"), "presets": s.get("presets"),
             "wall_time_s": payload.get("wall_time_s")}]  # fmt: skip


def merge(parts: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """One sweep payload of ``parts`` (``(file, payload)`` each, checked to be one sweep)."""
    first = parts[0]
    for other in parts[1:]:
        check_same_sweep(first, other)
    seen: dict[str, str] = {}
    cells: list[dict[str, Any]] = []
    for name, payload in parts:
        for cell in payload["cells"]:
            if cell["name"] in seen:
                where = "twice in " + name if seen[cell["name"]] == name else f"in {seen[cell['name']]} and {name}"
                raise InputError(f"plant {cell['name']} is {where}: a plant may be in one part only")
            seen[cell["name"]] = name
            cells.append(cell)
    nominal = [c for c in cells if c["axis"] == "preset" and c["level"] == "none"]
    axes = list(dict.fromkeys(c["axis"] for c in cells if c["axis"] != "preset"))
    ordered = nominal + [c for a in axes for c in cells if c["axis"] == a]
    ordered += [c for c in cells if c["axis"] == "preset" and c["level"] != "none"]
    settings = dict(first[1]["settings"])
    settings["parts"] = [part for n, p in parts for part in _parts_of(n, p)]
    for k in ("axes", "levels", "presets"):
        settings[k] = None  # per part, in settings["parts"]
    wall = sum(float(p.get("wall_time_s") or 0.0) for _n, p in parts)
    return {"command": "robustness", "settings": settings, "cells": ordered, "wall_time_s": wall}


def run(args: argparse.Namespace, console: Console) -> None:
    from mpc_clone.workflows import options
    from mpc_clone.workflows import robustness_report as report
    from mpc_clone.workflows.robustness import check_outputs

    check_outputs(args)
    for f in (args.out, args.figure):
        if f and any(Path(f).exists() and Path(f).samefile(s) for s in args.sweeps if Path(s).exists()):
            raise InputError(f"{f} is one of the parts: write the merged sweep to another file")
    for i, s in enumerate(args.sweeps):
        if any(options.same_file(s, t) for t in args.sweeps[:i]):
            raise InputError(f"{s} is given twice")
    payload = merge([(str(s), read_part(s)) for s in args.sweeps])
    report.render_table(console, payload)
    console.print(f"{len(payload['cells'])} plants from {len(args.sweeps)} parts; their wall time"
                  f" {payload['wall_time_s']:.0f} s", highlight=False)  # fmt: skip
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(report.dumps(payload))
        console.print(f"wrote {escape(str(args.out))}")
    if args.figure:
        report.save_figure(payload, Path(args.figure))
        console.print(f"wrote {escape(str(args.figure))}")
    if args.tracking_uri:
        console.print(escape(report.log_run(payload, args.tracking_uri, args.experiment)), highlight=False)
