"""What `mpc-clone robustness` makes of a sweep: the table, the JSON text, the figure, the MLflow run.

The figure (matplotlib's Agg backend, as the study's): one column per swept axis and one for the
presets; the top row success at 1 cm (with its two-sided 95 % Wilson interval) and the bottom row
the mean final error, against the level, one line per controller. The nominal cell is every
axis's level 0. The MLflow run (experiment ``--experiment``, tag ``kind = robustness``, and
``parts`` for a sweep merged from parts) holds the settings as parameters (lists as JSON),
``<cell>/<controller>/success_0.01`` (every tolerance), ``.../lower95``,
``.../mean_final_error_m`` and ``.../failed_episodes`` as metrics, the JSON and the figure.
"""

from __future__ import annotations

import json
import re
import tempfile
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from mpc_clone.core.errors import InputError
from mpc_clone.core.evaluation import finite_or_null
from mpc_clone.workflows import options

TABLE_TOL = "0.01"  # the table's and figure's success tolerance (1 cm); the JSON holds every one
JSON_ARTIFACT = "robustness/sweep.json"
FIGURE_ARTIFACT = "robustness/sweep.png"


def dumps(payload: dict[str, Any]) -> str:
    """Strict JSON (a failed episode's infinite error is ``null``)."""
    return json.dumps(finite_or_null(payload), indent=1, allow_nan=False)


def controllers(payload: dict[str, Any]) -> list[str]:
    return [c["name"] for c in payload["settings"]["controllers"]]


def _mm(v: float | None) -> str:
    return "—" if v is None else f"{1000 * v:.2f}"


def _chatter(c: dict[str, Any] | None) -> str:
    return "—" if not c else f"{c['p95']:.3f}"


def render_table(console: Console, payload: dict[str, Any]) -> None:
    """Rows: cells; per controller: success at 1 cm with its Wilson interval, mean final error."""
    s = payload["settings"]
    table = Table(
        title=f"robustness: {s['episodes']} episodes x {s['steps']} steps per plant, {s['protocol']} protocol,"
        f" seed {s['seed']}",
        caption=escape(
            "success at 1 cm: final error < 1 cm, in % [two-sided 95 % Wilson interval]; every controller on the"
            " same episodes and the same plant draws per row. Mean final error over the episodes that did not fail."
            " Chatter: the 95th percentile over episodes of the command's largest per-joint standard deviation over"
            " the last 30 steps (a limit cycle at rest; the command's unit)."
        ),
    )
    table.add_column("plant", no_wrap=True)
    names = controllers(payload)
    for name in names:
        table.add_column(f"{escape(name)} 1 cm %", justify="right", no_wrap=True)
        table.add_column(f"{escape(name)} mean mm", justify="right", no_wrap=True)
        table.add_column(f"{escape(name)} chatter", justify="right", no_wrap=True)
    for cell in payload["cells"]:
        row = [escape(cell["name"])]
        for name in names:
            r = cell["results"][name]
            lo, hi = r["success_wilson95"][TABLE_TOL]
            fails = f" ({r['failed_episodes']} failed)" if r.get("failed_episodes") else ""
            row += [escape(f"{100 * r['success_rate'][TABLE_TOL]:.1f} [{100 * lo:.1f}–{100 * hi:.1f}]"),
                    _mm(finite_or_null(r["mean_final_error_m"])) + fails, _chatter(r.get("chatter"))]  # fmt: skip
        table.add_row(*row)
    console.print(table)


# ---------------------------------------------------------------------- the figure
def panels(payload: dict[str, Any]) -> list[tuple[str, list[dict[str, Any]]]]:
    """``(axis, its cells in level order)`` per swept axis (the nominal cell first, at 0), then the presets."""
    cells = payload["cells"]
    nominal = [c for c in cells if c["axis"] == "preset" and c["level"] == "none"]
    axes = list(dict.fromkeys(c["axis"] for c in cells if c["axis"] != "preset"))
    out = [(a, nominal + sorted((c for c in cells if c["axis"] == a), key=lambda c: c["x"])) for a in axes]
    presets = [c for c in cells if c["axis"] == "preset"]
    if presets:
        out.append(("preset", presets))
    return out


def figure(payload: dict[str, Any]):
    """The sweep's matplotlib figure (see the module's docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    from mpc_clone.core.robustness import AXES

    plain = FuncFormatter(lambda v, _pos: f"{v:g}")
    # over more than a decade: the minor ticks at 2 and 5 of each decade labelled, the others not
    sparse = FuncFormatter(lambda v, _pos: f"{v:g}" if v > 0 and f"{v:.0e}"[0] in "25" else "")

    groups = panels(payload)
    fig, axs = plt.subplots(2, len(groups), figsize=(3.2 * len(groups) + 0.8, 5.6), squeeze=False)
    for j, (axis, cells) in enumerate(groups):
        top, bottom = axs[0][j], axs[1][j]
        categorical = axis == "preset"
        xs = list(range(len(cells))) if categorical else [c["x"] for c in cells]
        for name in controllers(payload):
            rs = [c["results"][name] for c in cells]
            rate = [100 * r["success_rate"][TABLE_TOL] for r in rs]
            lo = [max(0.0, rate[i] - 100 * r["success_wilson95"][TABLE_TOL][0]) for i, r in enumerate(rs)]
            hi = [max(0.0, 100 * r["success_wilson95"][TABLE_TOL][1] - rate[i]) for i, r in enumerate(rs)]
            top.errorbar(xs, rate, yerr=[lo, hi], marker="o", capsize=3, label=name)
            err = [finite_or_null(r["mean_final_error_m"]) for r in rs]
            bottom.plot(xs, [1000 * e if e is not None else float("nan") for e in err], marker="o", label=name)
        top.set_title(axis if categorical else AXES[axis].field)
        top.set_ylim(-2, 102)
        bottom.set_yscale("log")
        bottom.yaxis.set_major_formatter(plain)
        low, high = bottom.get_ylim()  # minor labels only where no decade is labelled
        bottom.yaxis.set_minor_formatter(plain if high < 10 * low else sparse)
        bottom.tick_params(axis="y", which="minor", labelsize=7)
        if categorical:
            for ax in (top, bottom):
                ax.set_xticks(xs, [c["level"] for c in cells])
        bottom.set_xlabel("preset" if categorical else AXES[axis].label, fontsize=8)
        if j == 0:
            top.set_ylabel("success at 1 cm, %")
            bottom.set_ylabel("mean final error, mm")
    axs[0][0].legend(fontsize=8)
    s = payload["settings"]
    fig.suptitle(f"robustness: {s['episodes']} episodes per plant, {s['protocol']} protocol, seed {s['seed']}")
    fig.tight_layout()
    return fig


def save_figure(payload: dict[str, Any], path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig = figure(payload)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------- MLflow
def check_store(uri: str) -> None:
    """``--tracking-uri``: a store URI, and for ``sqlite:///`` a database file that can be written."""
    if "://" not in uri:
        raise InputError(f"--tracking-uri {uri}: an MLflow store URI is needed (sqlite:///PATH.db, http://HOST:PORT)")
    if uri.startswith("sqlite:///"):
        options.writable_file(uri[len("sqlite:///") :], "--tracking-uri", overwrite=True)


def metric_key(*parts: str) -> str:
    """An MLflow metric name of ``parts`` (its allowed characters only: ``payload_rel=0.2`` ->
    ``payload_rel_0.2``)."""
    return "/".join(re.sub(r"[^A-Za-z0-9_\-. :]", "_", p) for p in parts)


def metrics(payload: dict[str, Any]) -> dict[str, float]:
    out = {}
    for cell in payload["cells"]:
        for name, r in cell["results"].items():
            key = metric_key(cell["name"], name)
            for tol, v in r["success_rate"].items():
                out[f"{key}/success_{tol}"] = v
                out[f"{key}/lower95_{tol}"] = r["success_wilson95"][tol][0]
            out[f"{key}/mean_final_error_m"] = r["mean_final_error_m"]
            out[f"{key}/failed_episodes"] = r["failed_episodes"]
            if r.get("chatter"):
                out[f"{key}/chatter_p95"] = r["chatter"]["p95"]
    return out


def log_run(payload: dict[str, Any], uri: str, experiment: str) -> str:
    """One MLflow run of the sweep; the line to print. MLflow failing does not fail the command
    (the JSON and the figure are written): the line says so."""
    import matplotlib.pyplot as plt
    from mlflow.entities import Metric, Param

    from mpc_clone.tracking import client_for, experiment_id, retry, run_status, safe_metrics

    now = int(time.time() * 1000)
    ms = [Metric(k, v, now, 0) for k, v in safe_metrics(metrics(payload)).items()]
    s = payload["settings"]
    flat = {k: v for k, v in s.items() if k != "controllers"}
    flat.update(controllers=",".join(c["name"] for c in s["controllers"]), cells=len(payload["cells"]))
    ps = [Param(k, (json.dumps(v) if isinstance(v, (list, dict)) else str(v))[:6000]) for k, v in flat.items()]
    fig = figure(payload)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            local = Path(tmp) / Path(FIGURE_ARTIFACT).name
            fig.savefig(local, dpi=110)
            client = client_for(uri)
            tags = {"kind": "robustness", **({"parts": str(len(s["parts"]))} if s.get("parts") else {})}
            run = retry(client.create_run, experiment_id(uri, experiment), run_name="robustness", tags=tags)
            rid = run.info.run_id
            with run_status(client, rid):
                for i in range(0, max(len(ms), len(ps)), 100):
                    retry(client.log_batch, rid, metrics=ms[i : i + 100], params=ps[i : i + 100])
                retry(client.log_text, rid, dumps(payload), JSON_ARTIFACT)
                retry(client.log_artifact, rid, str(local), str(Path(FIGURE_ARTIFACT).parent))
    except Exception as exc:  # MLflow's, SQLAlchemy's and OS errors: the sweep itself is done and written
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        return f"not logged to MLflow ({first})"
    finally:
        plt.close(fig)
    return f"logged to MLflow run {rid} (experiment {experiment!r}, {uri})"
