"""The layers of the code base, read from the source (``ast``), function-level imports included.

Bottom to top: the robotics core (``mpc_clone.core``) imports neither Lightning nor MLflow nor Ray
nor anything of mpc_clone above it; top-level integration modules (``mpc_clone.paper``,
``mpc_clone.ray_backend``, ``mpc_clone.tracking``, ...) build on the core only; the Lightning wings
(``mpc_clone.datamodules``, ``.lightning_modules``, ``.callbacks``) build on both and never on the
workflows; the workflows may use everything. And no import circle anywhere: a circle that only a
function-level import keeps from failing still marks a misplaced function.

Modules are named as installed: pyproject's ``package-dir`` maps the three Lightning folders into
the ``mpc_clone`` namespace. ``if TYPE_CHECKING:`` imports count (a circle of annotations is still
a circle of meaning); ``import a.b`` is an edge to ``a.b`` only, not to the package ``a`` that
Python also runs (else every package that re-exports its modules would be a circle).
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
CORE = "mpc_clone.core"
WINGS = ("mpc_clone.datamodules", "mpc_clone.lightning_modules", "mpc_clone.callbacks")
WORKFLOWS = "mpc_clone.workflows"
# third-party packages the core must not import (the layer rule of CONVENTIONS.md, and Ray: an
# execution backend is not robotics)
FORBIDDEN_IN_CORE = ("lightning", "pytorch_lightning", "lightning_fabric", "mlflow", "ray")


def _package_roots() -> dict[str, Path]:
    tomllib = pytest.importorskip("tomllib")
    dirs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    roots = {name: ROOT / path for name, path in dirs.items() if name}
    roots["mpc_clone"] = ROOT / dirs[""] / "mpc_clone"
    return roots


@cache
def modules() -> dict[str, tuple[Path, bool]]:
    """Installed module name -> (file, is a package's __init__)."""
    roots = _package_roots()
    out: dict[str, tuple[Path, bool]] = {}
    for name, root in roots.items():
        for f in sorted(root.rglob("*.py")):
            rel = f.relative_to(root).with_suffix("").parts
            if "__pycache__" in rel:
                continue
            is_pkg = rel[-1] == "__init__"
            parts = rel[:-1] if is_pkg else rel
            mod = ".".join((name, *parts))
            out[mod] = (f, is_pkg)
    return out


def _resolve(name: str, known: dict) -> str | None:
    """The longest known module that ``name`` is or lies in (None: not ours)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        cand = ".".join(parts[:i])
        if cand in known:
            return cand
    return None


@cache
def imports() -> dict[str, dict[str, list[int]]]:
    """Module -> {imported name (ours: a module; else the top-level package) -> lines}."""
    known = modules()
    graph: dict[str, dict[str, list[int]]] = {}
    for mod, (path, is_pkg) in known.items():
        package = mod if is_pkg else mod.rpartition(".")[0]
        edges: dict[str, list[int]] = {}
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    stem = ".".join(base + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                # `from pkg import name`: the module pkg.name when there is one, else pkg itself
                targets = [f"{stem}.{a.name}" if f"{stem}.{a.name}" in known else stem for a in node.names]
            for t in targets:
                ours = _resolve(t, known) if t.split(".")[0] == "mpc_clone" else None
                key = ours or t.split(".")[0]
                if key != mod:
                    edges.setdefault(key, []).append(node.lineno)
        graph[mod] = edges
    return graph


def _internal_graph() -> dict[str, set[str]]:
    known = modules()
    return {m: {t for t in edges if t in known} for m, edges in imports().items()}


def components(graph: dict[str, set[str]]) -> list[set[str]]:
    """The groups of modules that import each other (strongly connected components of more than one
    module, Tarjan's algorithm), each group once: every import circle lies inside one of them."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    comps: list[set[str]] = []

    def visit(v: str) -> None:  # recursion depth is bounded by the module count (~150)
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(comps, key=min)


def circle(graph: dict[str, set[str]], comp: set[str]) -> list[str]:
    """A shortest circle through the first module of ``comp`` (breadth-first inside it)."""
    start = min(comp)
    prev: dict[str, str] = {}
    frontier, seen = [start], {start}
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & comp):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [*reversed(path), start]
                if w not in seen:
                    seen.add(w)
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"{sorted(comp)} is not a strongly connected component")


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle per group of modules that import each other."""
    return [circle(graph, comp) for comp in components(graph)]


def _describe(path: list[str]) -> str:
    graph = imports()
    steps = []
    for a, b in zip(path[:-1], path[1:], strict=True):
        steps.append(f"{a} -> {b} (line {', '.join(map(str, sorted(set(graph[a][b]))))})")
    return "\n    ".join(steps)


def _fail_on(graph: dict[str, set[str]], what: str) -> None:
    found = components(graph)
    if found:
        text = [
            f"  {len(comp)} modules import each other: {', '.join(sorted(comp))}\n  a circle among them:\n    "
            + _describe(circle(graph, comp))
            for comp in found
        ]
        pytest.fail(f"{len(found)} import circle(s) {what}:\n" + "\n".join(text))


def _in(mod: str, layer: str | tuple[str, ...]) -> bool:
    layers = (layer,) if isinstance(layer, str) else layer
    return any(mod == p or mod.startswith(p + ".") for p in layers)


# ---------------------------------------------------------------------------------------- tests
def test_the_module_map_covers_the_tree():
    known = modules()
    assert {"mpc_clone", CORE, "mpc_clone.core.robot", "mpc_clone.core.evaluation.rollout", WORKFLOWS} <= set(known)
    assert set(WINGS) <= set(known)
    assert known["mpc_clone.callbacks.closed_loop_eval"][0] == ROOT / "callbacks" / "closed_loop_eval.py"
    # function-level imports are in the graph (latency's replay imports the observation builder inside it)
    assert "mpc_clone.core.observation" in imports()["mpc_clone.core.evaluation.latency"]


def test_the_cycle_finder_finds_and_prints_circles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e2"}, "e2": {"e"}}
    assert cycles(graph) == [["a", "b", "c", "a"], ["e", "e2", "e"]]
    assert components(graph) == [{"a", "b", "c"}, {"e", "e2"}]
    assert cycles({"a": {"b"}, "b": set()}) == []
    # two circles through one module are one group: both are reported through its members
    assert components({"a": {"b", "c"}, "b": {"a"}, "c": {"a"}}) == [{"a", "b", "c"}]


def test_no_import_circle_inside_the_core():
    graph = {m: {t for t in ts if _in(t, CORE)} for m, ts in _internal_graph().items() if _in(m, CORE)}
    _fail_on(graph, "inside mpc_clone.core")


def test_no_import_circle_anywhere():
    _fail_on(_internal_graph(), "in mpc_clone")


def test_the_core_imports_nothing_above_it_and_no_lightning_mlflow_or_ray():
    bad = []
    for mod, edges in imports().items():
        if not _in(mod, CORE):
            continue
        for target, lines in edges.items():
            ours = target == "mpc_clone" or target.startswith("mpc_clone.")
            if (ours and target != "mpc_clone" and not _in(target, CORE)) or target in FORBIDDEN_IN_CORE:
                bad.append(f"{mod} imports {target} (line {', '.join(map(str, lines))})")
    assert not bad, "the core reaches above its layer:\n" + "\n".join(bad)


def test_integrations_build_on_the_core_only():
    # top-level modules beside core/ and workflows/ (paper facts, execution and tracking backends)
    bad = []
    for mod, edges in imports().items():
        if mod.count(".") != 1 or _in(mod, (CORE, WORKFLOWS, *WINGS)):
            continue
        for target, lines in edges.items():
            if _in(target, (WORKFLOWS, *WINGS)):
                bad.append(f"{mod} imports {target} (line {', '.join(map(str, lines))})")
    assert not bad, "\n".join(bad)


def test_the_wings_never_import_the_workflows():
    bad = [
        f"{mod} imports {target} (line {', '.join(map(str, lines))})"
        for mod, edges in imports().items()
        if _in(mod, WINGS)
        for target, lines in edges.items()
        if _in(target, WORKFLOWS)
    ]
    assert not bad, "the Lightning wings reach into the workflows:\n" + "\n".join(bad)
