"""A certificate on the terminal (rich tables) and on the policy's MLflow run (an artifact)."""

from __future__ import annotations

import json
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

ARTIFACT_DIR = "certificates"
FAILED_SHOWN = 20  # failed episodes listed on the terminal (the certificate lists all)


def _eta(bound: dict[str, Any] | None, digits: int = 4) -> str:
    if not bound or bound.get("eta") is None:
        return "—"
    return f"{bound['eta']:.{digits}g}"


def render_certificate(console: Console, cert: dict[str, Any]) -> None:
    """The claims (failure rate, action error), then the failed episodes."""
    fail, n = cert["failure_rate"], cert["episodes"]
    eps, conf = cert["fail_rate"], cert["confidence"]
    table = Table(
        title=f"certificate: {escape(cert['policy']['name'])}, {n:,} fresh {cert['task']['protocol']}-protocol"
        f" episodes x {cert['task']['steps']} steps, tolerance {100 * cert['tolerance_m']:g} cm, perturbation"
        f" {_plant(cert['perturbation'])}"
        + (f", task {escape(str(cert['task']['task'].get('kind')))}" if cert["task"].get("task") else ""),
        caption="failure: end-effector error after the last step at or above the tolerance. Bound: exact one-sided"
        " Clopper-Pearson at the confidence. Action error: one on-policy state per episode (uniform step), the expert"
        " labelling it; eta = the order statistic that bounds the (1 - eps) quantile at the confidence.",
    )
    table.add_column("claim", no_wrap=True)
    table.add_column("value", justify="right")
    table.add_column("statement")
    ok = "[bold green]certified[/bold green]" if fail["certified"] else "[bold red]not certified[/bold red]"
    table.add_row("episodes", f"{n:,}", f"needed for eps {eps:g} at {conf:g}: {cert['episodes_required']:,}"
                  f" ({cert['episodes_source']})")  # fmt: skip
    table.add_row("failures", str(fail["failures"]), escape(fail["statement"]))
    table.add_row("P(fail) upper bound", f"{fail['upper_bound']:.4g}", f"{ok}: target eps {eps:g}")
    action = cert.get("action_error")
    if action:
        units = action["units"]
        table.add_row("|u_pi - u_MPC|_inf", f"{_eta(action['inf_norm'])} {units}", escape(action["statement"]))
        per = " / ".join(_eta(b) for b in action["per_joint"])
        table.add_row("  per joint", per, f"{units}, each joint's own statement")
        torque = action["torque_limit_units"]
        per_t = " / ".join(_eta(b, 3) for b in torque["per_joint"])
        table.add_row("  in torque limits", f"{_eta(torque['inf_norm'], 3)} ({per_t})",
                      "|dtau| / tau_max (dtau = M(q) du under computed_torque)")  # fmt: skip
        if action["unsolved_labels"]:
            table.add_row("  unsolved labels", str(action["unsolved_labels"]), "the expert's action there: u = 0")
    else:
        table.add_row("action error", "—", "skipped (--no-action-bound)")
    if cert["task"].get("guard"):
        ev = cert["evaluation"]
        steps = n * cert["task"]["steps"]
        table.add_row("guard fallbacks", f"{ev.get('fallback_steps', 0)} steps",
                      f"{100 * ev.get('fallback_steps', 0) / steps:.2f} % of {steps} steps, in"
                      f" {ev.get('fallback_episodes', 0)} episodes (--guard {cert['task']['guard']})")  # fmt: skip
    wall = cert["wall_time_s"]
    table.add_row("wall time", f"{wall:.1f} s", f"{n / wall:.1f} episodes/s" if wall > 0 else "")
    console.print(table)
    failed = cert["failed_episodes"]
    if failed:
        ft = Table(title=f"failed episodes ({len(failed)}; the certificate lists them all)")
        for col in ("index", "target (m)", "final error", "reason"):
            ft.add_column(col)
        for e in failed[:FAILED_SHOWN]:
            err = e["final_error_m"]
            ft.add_row(str(e["index"]), ", ".join(f"{v:.3f}" for v in e["target"]),
                       "—" if err is None else f"{100 * err:.2f} cm", escape(e["reason"]))  # fmt: skip
        console.print(ft)


def log_certificate(cert: dict[str, Any], records: dict[str, Any], tracking_uri: str | None) -> str | None:
    """Log ``cert`` as an artifact of the policy's MLflow run (``certificates/``); the line to print
    (None when the policy has no run). MLflow failing never fails the command: the line says so."""
    run_id = records.get("run_id")
    if not run_id:
        return None
    from mpc_clone.tracking import default_tracking_uri
    from mpc_clone.workflows.export_mlflow import missing_store

    uri = records.get("tracking_uri") or tracking_uri or default_tracking_uri()
    name = f"{ARTIFACT_DIR}/certificate-{cert['digest'][:12]}.json"
    if missing_store(uri):
        return f"not logged to MLflow: the policy's store {uri} does not exist from here (run {run_id})"
    try:
        from mpc_clone.tracking import client_for, retry

        client = client_for(uri)
        client.get_run(run_id)
        retry(client.log_text, run_id, json.dumps(cert, indent=1), name)
    except Exception as exc:  # MLflow's, SQLAlchemy's and OS errors: the certificate itself is written
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        return f"not logged to MLflow run {run_id} ({first})"
    return f"logged to MLflow run {run_id} as {name}"


def _plant(record) -> str:
    """The certificate's perturbation in a few words: ``none``, or the preset's name."""
    return record if isinstance(record, str) else f"{record.get('name', 'custom')} (plant perturbed)"
