"""Every number the paper reports lives in ``mpc_clone/paper.py`` only: the code that shows a paper
number (the report, ``evaluate``, the figures) reads it from there, never restates it."""

from __future__ import annotations

import math
import re
from pathlib import Path

from mpc_clone import paper

ROOT = Path(__file__).resolve().parents[1]
TREES = ("src", "callbacks", "lightning_modules", "datamodules")
PAPER = ROOT / "src" / "mpc_clone" / "paper.py"
# (file relative to the checkout, literal): a paper.py number that means something else there.
# Empty: no source file holds one today; add an entry only with the reason beside it.
ALLOWED: dict[tuple[str, str], str] = {
    # the NMPC expert's measured mean final error (cm), equal by chance to the paper's MLP MSE
    ("src/mpc_clone/core/nmpc.py", "0.146"): "a measurement of this project, not the paper's number",
}


def _text(x: float) -> str:
    return f"{x:.6f}".rstrip("0").rstrip(".")


def _significant(s: str) -> int:
    return len(s.replace(".", "").lstrip("0").rstrip("0"))


def _forms(value: float, scales: tuple[float, ...], exact_units: bool = False) -> set[str]:
    """How a number shows up in source: as stored, in the other unit (% or cm, ms), and rounded to
    3 significant digits (8.729 -> 8.73). Only forms distinctive enough to mean the paper's number:
    3 significant digits or more, or 2 below 0.1 (0.064); ``exact_units`` keeps every form of the
    first scale (latencies in µs: 1100, 610)."""
    out = set()
    if not math.isfinite(value):
        return out
    for i, k in enumerate(scales):
        x = value * k
        found = {_text(x)} | ({_text(float(f"{x:.3g}"))} if _significant(_text(x)) >= 4 else set())
        for s in found:
            sig = _significant(s)
            if sig >= 3 or (sig == 2 and abs(x) < 0.1) or (exact_units and i == 0 and sig > 0):
                out.add(s)
    return out


def paper_forms() -> dict[str, str]:
    """``{literal: what it is in paper.py}`` for every number paper.py holds."""
    out: dict[str, str] = {}

    def add(value: float | None, scales: tuple[float, ...], where: str, exact_units: bool = False) -> None:
        for s in _forms(value, scales, exact_units) if value is not None else ():
            out.setdefault(s, where)

    closed = [v for v in vars(paper).values() if isinstance(v, paper.PaperResult)]
    assert all(any(r is c for c in closed) for r in (paper.EXPERT, paper.MLP_DEEP, paper.GRU, paper.MLP_DEEP_SCALED))
    for r in closed:
        for tol, v in r.success.items():
            add(v, (1, 100), f"{r.label} success@{tol}")
        add(r.mean_final_error_m, (1, 100), f"{r.label} mean final error")
        add(r.latency_mean_us, (1, 1e-3), f"{r.label} latency", exact_units=True)
    for k, v in paper.LATENCY_STD_US.items():
        add(v, (1, 1e-3), f"latency std {k}", exact_units=True)
    for name, table in (("TABLE_I", paper.TABLE_I), ("TABLE_II", paper.TABLE_II)):
        for key, row in table.items():
            for field in ("mse", "mae", "mse_spread", "mae_spread", "explained_variance", "direction_accuracy"):
                add(getattr(row, field), (1,), f"{name}[{key}].{field}")
            for j, v in enumerate(row.mse_per_joint or ()):
                add(v, (1,), f"{name}[{key}].mse_per_joint[{j}]")
    for key, v in paper.TABLE_III_MSE.items():
        add(v, (1,), f"TABLE_III_MSE[{key}]")
    return out


def hits(text: str, forms: dict[str, str]) -> list[tuple[int, str]]:
    """``(line, literal)`` of every paper number written in ``text``."""
    alternatives = "|".join(re.escape(f) for f in sorted(forms, key=len, reverse=True))
    pattern = re.compile(r"(?<![\w.])(" + alternatives + r")(?!\d)")
    return [(i, m.group(1)) for i, line in enumerate(text.splitlines(), 1) for m in pattern.finditer(line)]


def test_the_forms_cover_the_paper_numbers_and_skip_generic_ones():
    forms = paper_forms()
    # SPEC section 4 as a reader meets it in code and prose
    for literal in ("64.16", "84.98", "90.3", "3.16", "3160", "2.66", "1100", "610", "0.064", "0.097", "8.73", "8.729"):
        assert literal in forms, literal
    # tolerances, noise scales, per-joint spreads: too common to mean the paper's number
    for literal in ("0.05", "0.03", "0.02", "0.005", "0.1", "45", "0.48"):
        assert literal not in forms, literal


def test_the_scanner_finds_a_restated_number():
    forms = paper_forms()
    text = 'x = 1\ntext = f"paper: 64.16 % at 2 cm, {mlp} vs 8.73"\ntol = 0.05  # 5 cm\nbig = 164.16\nms = "3.16 ms"\n'
    assert hits(text, forms) == [(2, "64.16"), (2, "8.73"), (5, "3.16")]


def test_paper_numbers_are_written_in_paper_py_only():
    forms = paper_forms()
    found = []
    for tree in TREES:
        for path in sorted((ROOT / tree).rglob("*.py")):
            if path == PAPER:
                continue
            rel = str(path.relative_to(ROOT))
            for line, literal in hits(path.read_text(), forms):
                if (rel, literal) not in ALLOWED:
                    found.append(f"{rel}:{line}: {literal} ({forms[literal]})")
    assert not found, "paper numbers restated outside paper.py (read them from mpc_clone.paper):\n" + "\n".join(found)
    assert hits(PAPER.read_text(), forms), "the scan finds nothing even in paper.py"
