"""`mpc-clone certify` (issue 21): the statistics against known values, the episodes and their
action samples, a certificate written, logged and verified, tampering and another policy refused,
and bad input in one line before any episode. Tiny N through a large eps, few steps."""

from __future__ import annotations

import json
import math
import shutil

import mlflow
import numpy as np
import pytest
from scipy.stats import binom

from mpc_clone.core.certify import (
    allowed_exceedances,
    clopper_pearson_interval,
    clopper_pearson_upper,
    episodes_needed,
    quantile_bound,
    run_certify,
    statement_problems,
)
from mpc_clone.core.certify.certificate import body_digest
from mpc_clone.core.episodes import CERTIFY_STREAM, EVAL_STREAM
from mpc_clone.core.evaluation import EvalConfig, expert_factory, specs_for
from mpc_clone.core.evaluation.cache import expert_cache_key
from mpc_clone.workflows.cli import main

# N = ceil(ln 0.25 / ln 0.5) = 2 episodes of 12 steps: seconds, and the flags a user would give
TINY = ["--fail-rate", "0.5", "--confidence", "0.75", "--steps", "12", "--workers", "1"]


# ---------------------------------------------------------------------- statistics
def test_episodes_needed_is_the_smallest_n_with_all_successes_certifying_eps():
    assert episodes_needed(0.001, 0.01) == 4603  # the figure
    assert episodes_needed(0.01, 0.05) == 299
    for eps in (0.5, 0.1, 0.01, 0.003, 1e-4):
        for delta in (0.2, 0.05, 0.01, 1e-3):
            n = episodes_needed(eps, delta)
            assert (1 - eps) ** n <= delta and (n == 1 or (1 - eps) ** (n - 1) > delta)
            assert clopper_pearson_upper(0, n, delta) <= eps  # 0 failures in N certify eps


def test_clopper_pearson_against_known_values():
    # 1000/1000 successes certify >= 99.63 % (two-sided 95 %), the figure of CONVENTIONS.md
    lo, hi = clopper_pearson_interval(0, 1000, 0.95)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 1000), rel=1e-12)
    assert round(100 * (1 - hi), 2) == 99.63
    # 5 of 20 (a textbook example): [0.0866, 0.4910]
    lo, hi = clopper_pearson_interval(5, 20, 0.95)
    assert (round(lo, 4), round(hi, 4)) == (0.0866, 0.4910)
    # the one-sided bound is the p at which k or fewer events have probability delta
    for k, n, delta in ((1, 50, 0.01), (3, 4603, 0.01), (10, 200, 0.1)):
        p = clopper_pearson_upper(k, n, delta)
        assert binom.cdf(k, n, p) == pytest.approx(delta, rel=1e-9)
    assert clopper_pearson_upper(7, 7, 0.1) == 1.0


def test_the_order_statistic_bound_covers_the_quantile_at_the_stated_confidence():
    assert allowed_exceedances(4603, 0.001, 0.01) == 0  # eta = the largest of N
    assert allowed_exceedances(4602, 0.001, 0.01) is None  # too few for any bound
    r = allowed_exceedances(20000, 0.001, 0.01)
    assert binom.cdf(r, 20000, 0.001) <= 0.01 < binom.cdf(r + 1, 20000, 0.001)
    values = np.arange(20000, dtype=float)
    assert quantile_bound(values, 0.001, 0.01).eta == values[-1 - r]  # the (r + 1)-th largest
    # coverage: uniform(0, 1) values, P(X > eta) = 1 - eta; above eps in at most ~delta of the trials
    eps, delta, trials = 0.1, 0.1, 400
    rng = np.random.default_rng(0)
    n = episodes_needed(eps, delta) * 3
    misses = sum(1 - quantile_bound(rng.random(n), eps, delta).eta > eps for _ in range(trials))
    assert misses <= trials * delta + 3 * math.sqrt(trials * delta * (1 - delta))


# ---------------------------------------------------------------------- the episodes
def test_certify_episodes_are_their_own_stream_and_the_evaluation_cache_keys_stay(paper_robot):
    cfg = EvalConfig(episodes=3, steps=5)
    ours = EvalConfig(episodes=3, steps=5, stream=CERTIFY_STREAM)
    a, _ = specs_for(paper_robot, cfg, range(3))
    b, _ = specs_for(paper_robot, ours, range(3))
    assert all(not np.allclose(x.target.position, y.target.position) for x, y in zip(a, b, strict=True))
    assert cfg.stream == EVAL_STREAM and expert_cache_key(paper_robot, cfg) != expert_cache_key(paper_robot, ours)


def test_the_action_bound_of_the_expert_itself_is_zero(paper_robot):
    """Labelling the whole prefix replays the expert's own closed loop: the errors are exactly 0;
    a 4-state warm start leaves only the solver's tolerance."""
    cfg = EvalConfig(episodes=4, steps=15)
    exact = run_certify(paper_robot, expert_factory(cfg.expert), cfg, warm_start=None)
    assert [s.max_error for s in exact.samples] == [0.0] * 4
    assert all(s.solved and 0 <= s.step < 15 for s in exact.samples)
    warm = run_certify(paper_robot, expert_factory(cfg.expert), cfg, warm_start=4)
    assert [s.step for s in warm.samples] == [s.step for s in exact.samples]  # the step depends on the episode only
    assert max(s.max_error for s in warm.samples) < 1e-4
    assert [r.final_error for r in warm.results] == [r.final_error for r in exact.results]


def test_the_action_bound_sees_a_known_error(paper_robot):
    """A controller that is the expert plus 0.25 rad/s^2 on joint 2: eta is 0.25 on that joint, 0 elsewhere."""
    cfg = EvalConfig(episodes=3, steps=10)
    run = run_certify(paper_robot, _offset_expert, cfg, warm_start=None)
    errs = np.array([s.abs_error for s in run.samples])
    assert np.allclose(errs[:, 1], 0.25) and np.allclose(errs[:, [0, 2]], 0.0)
    torque = np.array([s.torque_error for s in run.samples])
    assert np.all(torque[:, 1] > 0) and np.all(torque < 1)  # M(q) du over the 5 N*m limit


class _OffsetExpert:
    observation = None
    name = "expert + 0.25"

    def __init__(self, robot):
        from mpc_clone.core.evaluation import ExpertController

        self.inner = ExpertController(robot)

    def reset(self, episodes):
        self.inner.reset(episodes)

    def act(self, step):
        return self.inner.act(step) + np.array([0.0, 0.25, 0.0])


def _offset_expert(robot):
    return _OffsetExpert(robot)


# ---------------------------------------------------------------------- the command
@pytest.fixture(scope="module")
def certified(fitted_checkpoint, tmp_path_factory):
    fitted = fitted_checkpoint("mlp_small", "joint_error")
    out = tmp_path_factory.mktemp("cert") / "cert.json"
    assert main(["certify", fitted.last, *TINY, "--out", str(out)]) == 0
    return fitted, out


def test_a_certificate_is_written_with_its_claims_and_logged_on_the_run(certified):
    fitted, out = certified
    cert = json.loads(out.read_text())
    assert cert["episodes"] == cert["episodes_required"] == 2 and cert["episodes_source"] == "computed"
    assert cert["task"]["stream"] == CERTIFY_STREAM and cert["perturbation"] == "none"
    k = cert["failure_rate"]["failures"]
    assert k == sum(e is None or e >= 0.01 for e in cert["final_errors_m"]) == len(cert["failed_episodes"])
    assert cert["failure_rate"]["upper_bound"] == pytest.approx(clopper_pearson_upper(k, 2, 0.25))
    assert all(e["reason"] for e in cert["failed_episodes"])
    fp = cert["fingerprints"]
    assert len(fp["policy_sha256"]) == 64 and fp["dataset_fingerprint"] and fp["robot_sha256"]
    action = cert["action_error"]
    eta = max(max(row) for row in action["samples"]["abs_error"])  # N = 2 = episodes_needed: r = 0
    assert action["inf_norm"]["eta"] == eta > 0 and len(action["per_joint"]) == 3
    assert statement_problems(cert) == []
    client = mlflow.MlflowClient(fitted.uri)
    logged = [a.path for a in client.list_artifacts(fitted.run_id, "certificates")]
    assert f"certificates/certificate-{cert['digest'][:12]}.json" in logged


def test_verify_accepts_the_certificate_of_its_policy_and_reruns_it(certified, capsys):
    fitted, out = certified
    capsys.readouterr()
    assert main(["certify", "--verify", str(out), fitted.last, "--rerun", "2", "--workers", "1"]) == 0
    text = capsys.readouterr().out
    assert "holds for" in text and "re-run to the same results" in text


def _tampered(out, tmp_path, change, redigest: bool):
    cert = json.loads(out.read_text())
    change(cert)
    if redigest:
        cert["digest"] = body_digest(cert)
    path = tmp_path / "tampered.json"
    path.write_text(json.dumps(cert))
    return path


@pytest.mark.parametrize(
    "change, redigest, message",
    [
        (lambda c: c["failure_rate"].update(failures=0, upper_bound=0.0), False, "edited after it was written"),
        (lambda c: c["failure_rate"].update(upper_bound=1e-9), True, "does not follow from the final errors"),
        (lambda c: c["final_errors_m"].__setitem__(0, _flip(c["final_errors_m"][0])), True,
         "does not follow from the final errors"),
        (lambda c: c.update(episodes_required=1), True, "is not ceil(ln delta / ln(1 - eps))"),
        (lambda c: c["action_error"]["inf_norm"].update(eta=1e-9), True, "action-error bound does not follow"),
    ],
)
def test_a_tampered_certificate_is_refused(certified, tmp_path, capsys, change, redigest, message):
    fitted, out = certified
    path = _tampered(out, tmp_path, change, redigest)
    capsys.readouterr()
    assert main(["certify", "--verify", str(path), fitted.last, "--workers", "1"]) == 2
    text = capsys.readouterr().out
    assert message in text and "Traceback" not in text and len(text.strip().splitlines()) <= 3


def _flip(final: float | None) -> float:
    """A final error on the other side of the 1 cm tolerance."""
    return 0.001 if final is None or final >= 0.01 else 0.5


def test_a_consistent_edit_of_an_episode_is_caught_by_rerun(certified, tmp_path, capsys):
    """An edited final error on the same side of the tolerance (digest recomputed) leaves every
    claim consistent with the counts: only running the episode again shows it."""
    fitted, out = certified

    def nudge(c):
        e = c["final_errors_m"][1]
        c["final_errors_m"][1] = e * 1.01 if e is not None and e >= 0.01 else (e or 0.0) * 0.99

    path = _tampered(out, tmp_path, nudge, True)
    capsys.readouterr()
    assert main(["certify", "--verify", str(path), fitted.last, "--workers", "1"]) == 0
    assert main(["certify", "--verify", str(path), fitted.last, "--workers", "1", "--rerun", "2"]) == 2
    assert "episode 1 ends" in capsys.readouterr().out


def test_another_policy_is_refused(certified, tmp_path, capsys):
    fitted, out = certified
    other = tmp_path / "other.ckpt"
    shutil.copy(fitted.best if fitted.best != fitted.last else fitted.last, other)
    with open(other, "ab") as f:  # another file: one byte more
        f.write(b"\0")
    capsys.readouterr()
    assert main(["certify", "--verify", str(out), str(other), "--workers", "1"]) == 2
    assert "is not the policy of" in capsys.readouterr().out
    assert main(["certify", "--verify", str(out), "expert", "--workers", "1"]) == 2


def test_certify_the_expert_with_prefix_labels_gives_eta_zero(tmp_path):
    out = tmp_path / "expert.json"
    assert main(["certify", "expert", *TINY, "--warm-start", "prefix", "--out", str(out), "--episodes", "3"]) == 0
    cert = json.loads(out.read_text())
    assert cert["episodes"] == 3 and cert["episodes_source"] == "--episodes"
    assert cert["action_error"]["inf_norm"]["eta"] == 0.0  # 3 >= 2 needed: r = 0, eta = the largest
    assert cert["policy"]["kind"] == "expert" and statement_problems(cert) == []


def test_certify_on_a_perturbed_plant_records_it_and_reruns_on_it(tmp_path):
    """``--perturb``: the episodes run on the certify stream's draws of the spec, the certificate
    records the spec in its task and its perturbation, and --verify --rerun replays the same plants."""
    out = tmp_path / "mild.json"
    argv = ["certify", "expert", *TINY, "--perturb", "mild", "--out", str(out), "--no-action-bound"]
    assert main(argv) == 0
    cert = json.loads(out.read_text())
    assert cert["perturbation"]["name"] == "mild" and cert["task"]["perturbation"] == cert["perturbation"]
    nominal = tmp_path / "none.json"
    assert main(["certify", "expert", *TINY, "--out", str(nominal), "--no-action-bound"]) == 0
    plain = json.loads(nominal.read_text())
    assert plain["perturbation"] == "none" and plain["task"]["perturbation"] is None
    assert cert["final_errors_m"] != plain["final_errors_m"]  # the mild plants are not the nominal one
    assert main(["certify", "--verify", str(out), "expert", "--rerun", "2", "--workers", "1"]) == 0
    assert main(["certify", "expert", *TINY, "--perturb", "nonsense", "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()


# ---------------------------------------------------------------------- bad input, before any episode
@pytest.mark.parametrize(
    "flags, message",
    [
        (["--fail-rate", "0"], "--fail-rate must be strictly between 0 and 1"),
        (["--fail-rate", "1.5"], "--fail-rate must be strictly between 0 and 1"),
        (["--confidence", "1"], "--confidence must be strictly between 0 and 1"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--fail-rate", "1e-6"], "pass --yes"),
        (["--tolerance", "0"], "--tolerance must be a positive number"),
        (["--warm-start", "x"], "--warm-start must be a count"),
        (["--rerun", "2"], "--rerun re-runs episodes of a certificate"),
    ],
)
def test_bad_flags_exit_2_in_one_line_and_write_nothing(flags, message, tmp_path, capsys, monkeypatch):
    import mpc_clone.core.certify.run as run

    monkeypatch.setattr(run, "certify_chunk", _no_episode)
    out = tmp_path / "c.json"
    assert main(["certify", "expert", *TINY, *flags, "--out", str(out)]) == 2
    text = capsys.readouterr().out
    assert message in text and "Traceback" not in text and len(text.strip().splitlines()) <= 3
    assert not out.exists()


def _no_episode(*args, **kwargs):
    raise AssertionError("an episode ran before the input was checked")


@pytest.mark.parametrize("where", ["a directory", "under a file", "exists"])
def test_an_out_that_cannot_be_written_is_refused_before_any_episode(where, tmp_path, capsys, monkeypatch):
    import mpc_clone.core.certify.run as run

    monkeypatch.setattr(run, "certify_chunk", _no_episode)
    (tmp_path / "file").write_text("x")
    out = {"a directory": tmp_path, "under a file": tmp_path / "file" / "c.json", "exists": tmp_path / "file"}[where]
    assert main(["certify", "expert", *TINY, "--out", str(out)]) == 2
    assert "--out" in capsys.readouterr().out
    assert (tmp_path / "file").read_text() == "x"


def test_missing_policy_and_bad_certificates(tmp_path, capsys):
    assert main(["certify", str(tmp_path / "nope.ckpt"), *TINY]) == 2
    assert "nope.ckpt" in capsys.readouterr().out
    assert main(["certify", *TINY]) == 2
    assert "certify needs a POLICY" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["certify", "--verify", str(bad), "expert"]) == 2
    assert "not JSON" in capsys.readouterr().out
    bad.write_text(json.dumps({"kind": "something else"}))
    assert main(["certify", "--verify", str(bad), "expert"]) == 2
    assert "not an mpc-clone certificate" in capsys.readouterr().out
    assert main(["certify", "--verify", str(tmp_path / "none.json"), "expert"]) == 2
    assert "not found" in capsys.readouterr().out


def test_ctrl_c_ends_certify_with_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import mpc_clone.core.certify.run as run

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "certify_chunk", interrupted)
    out = tmp_path / "c.json"
    assert main(["certify", "expert", *TINY, "--out", str(out)]) == 130
    text = capsys.readouterr().out
    assert "interrupted: certify stopped after 0 of 2 episodes; nothing written" in " ".join(text.split())
    assert not out.exists()


# ---------------------------------------------------------------------- an export; Ray
def test_an_export_folder_is_certified_and_verified_like_a_checkpoint(fitted_checkpoint, tmp_path, capsys):
    """The export's folder is hashed file by file; its manifest's run gets no artifact from a store
    that is not there (one line says so, nothing is created)."""
    from mpc_clone.workflows.export import export

    fitted = fitted_checkpoint("mlp_small", "joint_error")
    folder = tmp_path / "policy"
    export(fitted.last, folder, parity_decisions=60, log_to_mlflow=False)
    out = tmp_path / "cert.json"
    store = ["--tracking-uri", f"sqlite:///{tmp_path}/no.db"]
    assert main(["certify", str(folder), *TINY, "--out", str(out), *store]) == 0
    assert "not logged to MLflow" in capsys.readouterr().out and not (tmp_path / "no.db").exists()
    cert = json.loads(out.read_text())
    assert cert["policy"]["kind"] == "export" and cert["fingerprints"]["dataset_fingerprint"]
    assert main(["certify", "--verify", str(out), str(folder), "--workers", "1", "--rerun", "1"]) == 0
    (folder / "notes.txt").write_text("a file more")
    assert main(["certify", "--verify", str(out), str(folder), "--workers", "1"]) == 2
    assert "is not the policy of" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_ray_actors_give_the_local_episodes_and_samples(ray_local, paper_robot):
    from mpc_clone.ray_backend import ray_mapper

    cfg = EvalConfig(episodes=4, steps=8, batch_per_worker=2)
    local = run_certify(paper_robot, _offset_expert, cfg, warm_start=2)
    remote = run_certify(paper_robot, _offset_expert, cfg, warm_start=2, mapper=ray_mapper(actors=2))
    assert [r.final_error for r in remote.results] == [r.final_error for r in local.results]
    assert [s.abs_error for s in remote.samples] == [s.abs_error for s in local.samples]


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_certify_on_ray_from_the_command_line_writes_what_a_local_run_writes(ray_local, tmp_path):
    local, remote = tmp_path / "local.json", tmp_path / "ray.json"
    assert main(["certify", "expert", *TINY, "--episodes", "3", "--out", str(local)]) == 0
    assert main(["certify", "expert", *TINY, "--episodes", "3", "--backend", "ray", "--out", str(remote)]) == 0
    a, b = (json.loads(p.read_text()) for p in (local, remote))
    assert a["final_errors_m"] == b["final_errors_m"] and a["action_error"]["samples"] == b["action_error"]["samples"]
