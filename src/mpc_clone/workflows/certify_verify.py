"""`mpc-clone certify --verify CERT.json POLICY`: does this certificate hold for this policy?

In order, each failure one line naming what does not hold: the file is a certificate whose claims
follow from its own counts (:func:`mpc_clone.core.certify.statement_problems`: episode count,
failures, Clopper-Pearson bound, action-error order statistics, digest); POLICY is the policy it
was written for (its sha256) and resolves to the same robot, expert and dataset fingerprints; with
``--rerun K`` the first K episodes, run again on the recorded task, end where the certificate says
(final errors within :data:`RERUN_TOL_M`, the same successes) and their action samples agree.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from rich.console import Console
from rich.markup import escape

from mpc_clone.core.errors import InputError
from mpc_clone.workflows import options

# a re-run runs its K episodes as one batch, not in the certificate's batches of 100: a policy's
# outputs differ in the last bits with the batch size (BLAS), and the trajectories by as much
RERUN_TOL_M = 1e-6  # a re-run episode's final error within this of the recorded one, m
RERUN_ACTION_TOL = 1e-4  # and its action sample's errors within this (action units) ...
RERUN_REL_TOL = 1e-3  # ... or this fraction of the recorded error


def read_certificate(path: str) -> dict[str, Any]:
    p = options.readable_file(path, "--verify")
    try:
        cert = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"--verify {p}: not JSON ({exc})") from exc
    if not isinstance(cert, dict):
        raise InputError(f"--verify {p}: not a certificate (a JSON {type(cert).__name__})")
    return cert


def run_verify(args: argparse.Namespace, console: Console) -> None:
    from mpc_clone.core.certify import statement_problems
    from mpc_clone.workflows.certify_setup import fingerprints, resolve

    options.at_least(args.rerun, 0, "--rerun")
    if args.policy is None:
        raise InputError("--verify CERT.json needs the POLICY to check it against")
    cert = read_certificate(args.verify)
    problems = statement_problems(cert)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise InputError(f"--verify {args.verify}: {problems[0]}{more}")
    episodes = min(args.rerun, cert["episodes"]) or 1
    setup = resolve(args, episodes, cert["task"])
    recorded = cert["fingerprints"]
    if setup.policy["sha256"] != recorded.get("policy_sha256"):
        raise InputError(
            f"{args.policy} is not the policy of {args.verify}: its sha256 {str(setup.policy['sha256'])[:16]}… differs"
            f" from the certificate's {str(recorded.get('policy_sha256'))[:16]}…"
        )
    now = fingerprints(setup)
    for key, value in recorded.items():
        if now.get(key) != value:
            raise InputError(f"{args.policy}: its {key} {now.get(key)} differs from the certificate's {value}")
    line = (
        f"certificate {args.verify} holds for {args.policy}: {cert['failure_rate']['statement']}"
        + (f"; {cert['action_error']['statement']}" if cert.get("action_error") else "")
    )
    if args.rerun:
        from mpc_clone.workflows.certify_setup import run_episodes

        if cert.get("action_error") is not None:  # the labels' warm start is the certificate's
            args.warm_start = str(cert["action_error"]["samples"]["warm_start"])
        out = run_episodes(console, setup, args, cert.get("action_error") is not None, "re-run")
        rerun_problem = compare_rerun(cert, out)
        if rerun_problem:
            raise InputError(f"--verify {args.verify} --rerun {args.rerun}: {rerun_problem}")
        line += f"; its first {len(out.results)} episodes re-run to the same results"
    console.print(escape(line), soft_wrap=True)


def compare_rerun(cert: dict[str, Any], out) -> str | None:
    """The first way the re-run episodes ``out`` differ from the certificate's records (None: they agree)."""
    from mpc_clone.core.certify.certificate import is_failure

    tol = float(cert["tolerance_m"])
    for r in out.results:
        was = cert["final_errors_m"][r.index]
        now = r.final_error if math.isfinite(r.final_error) else None
        if is_failure(was, tol) != is_failure(now, tol):
            return f"episode {r.index} {'failed' if is_failure(now, tol) else 'succeeded'} now, not as recorded"
        if (was is None) != (now is None) or (now is not None and abs(now - was) > RERUN_TOL_M):
            return f"episode {r.index} ends {now} m from its target now, the certificate says {was} m"
    action = cert.get("action_error")
    if action is not None:
        rec = action["samples"]
        for s in out.samples:
            i = rec["index"].index(s.index)
            if rec["step"][i] != s.step:
                return f"episode {s.index}: the labelled step is {s.step} now, {rec['step'][i]} recorded"
            for now, was in zip(s.abs_error, rec["abs_error"][i], strict=True):
                if was is None or abs(now - was) > max(RERUN_ACTION_TOL, RERUN_REL_TOL * abs(was)):
                    return f"episode {s.index}: its action error {now:.6g} differs from the recorded {was}"
    return None
