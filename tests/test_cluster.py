"""Ray beyond one machine, with a tracking server: a two-node Ray cluster (``ray.cluster_utils.Cluster``,
a head and a worker node of 1 CPU each) and a real ``mlflow server`` process with a database
backend; ``generate --backend ray --address`` writes shards on both nodes, and a tiny ``study
--address ... --tracking-uri http://...`` logs every trial's run to the server, none to a local
file store. These are the commands of the README's cluster recipe."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # about 3 minutes on 2 busy cores: the server alone takes up to a minute to start

CLI = [sys.executable, "-m", "mpc_clone.workflows.cli"]
CONFIGS = ("mlp_small", "mlp_medium")
# the tiny budget of tests/test_study.py, as a settings file (the study's --config)
BUDGET = {"paper_episodes": 12, "epochs": 1, "eval_big": 2, "eval_small": 2, "eval_fidelity": 2, "batch_size": 64}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(url: str, proc: subprocess.Popen, log: Path, timeout: float = 300.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"mlflow server exited with {proc.returncode}: {log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"mlflow server did not answer {url} within {timeout:.0f} s: {log.read_text()[-3000:]}")


def _local_stores(*roots: Path) -> list[Path]:
    """What a local MLflow store leaves: an ``mlruns`` folder or an SQLite file."""
    found = []
    for root in roots:
        found += [p for p in root.rglob("*") if p.name == "mlruns" or p.suffix in (".db", ".sqlite", ".sqlite3")]
    return found


@pytest.fixture(scope="module")
def cluster_and_server(tmp_path_factory):
    """``mlflow server`` (SQLite database backend, proxied artifacts) and a two-node Ray cluster,
    started side by side from directories of their own; both stopped at the end."""
    from ray._private.utils import get_ray_address_file as ray_address_file
    from ray.cluster_utils import Cluster

    root = tmp_path_factory.mktemp("cluster")
    for d in ("server", "nodes", "driver", "work", "cache"):
        (root / d).mkdir()
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}  # a default store would be local
    env |= {"MPC_CLONE_CACHE": str(root / "cache"), "MLFLOW_DISABLE_TELEMETRY": "true"}
    port = _free_port()
    uri = f"http://127.0.0.1:{port}"
    server = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", f"sqlite:///{root}/server/db.sqlite",
              "--artifacts-destination", str(root / "server" / "artifacts"), "--host", "127.0.0.1",
              "--port", str(port), "--workers", "1"]  # fmt: skip
    log = root / "server.log"
    proc = subprocess.Popen(server, cwd=root / "server", env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)  # fmt: skip
    cluster = None
    before = (Path.cwd(), dict(os.environ))
    # Cluster writes its address into Ray's machine-wide "current cluster" file (what a bare ray.init()
    # joins): whatever was there before is put back at the end
    address_file = Path(ray_address_file(None))
    had = address_file.read_text() if address_file.is_file() else None
    try:
        os.chdir(root / "nodes")  # the nodes' processes (raylets, workers) start here, with this environment
        os.environ.clear()
        os.environ.update(env)
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        os.chdir(before[0])
        os.environ.clear()
        os.environ.update(before[1])
        _wait_for(f"{uri}/health", proc, log)
        nodes = [n.node_id for n in cluster.list_all_nodes()]
        assert len(nodes) == 2
        yield {"root": root, "uri": uri, "address": cluster.address, "nodes": nodes, "env": env}
    finally:
        os.chdir(before[0])
        os.environ.clear()
        os.environ.update(before[1])
        if cluster is not None:
            cluster.shutdown()
        if had is not None:
            address_file.write_text(had)
        else:
            address_file.unlink(missing_ok=True)
        os.killpg(proc.pid, signal.SIGTERM)  # the server and the workers it started
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _run(argv: list[str], c: dict) -> subprocess.CompletedProcess:
    res = subprocess.run([*CLI, *argv], cwd=c["root"] / "driver", env=c["env"], capture_output=True, text=True,
                         timeout=1200)  # fmt: skip
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    return res


def test_generate_on_ray_writes_shards_on_both_nodes(cluster_and_server):
    from mpc_clone.core.dataset import validate

    c = cluster_and_server
    out = c["root"] / "work" / "shards"
    argv = ["generate", "--backend", "ray", "--address", c["address"], "--out", str(out), "--episodes", "8"]
    res = _run(argv + ["--seed", "0", "--steps", "20", "--tasks", "4"], c)
    text = " ".join(res.stdout.split())
    m = re.search(r"shards written per Ray node \((\d+) nodes\): (.*)", text)
    assert m is not None, text
    per_node = dict(re.findall(r"\S+ ([0-9a-f]{12})… (\d+)", m.group(2)))
    assert int(m.group(1)) == 2 and sorted(per_node) == sorted(n[:12] for n in c["nodes"])  # both nodes wrote
    assert sum(int(v) for v in per_node.values()) == 4
    info = validate(out)
    assert info.complete and info.episodes + info.skipped == 8 and len(info.paths) == 4


def test_a_study_on_the_cluster_logs_every_trial_to_the_server(cluster_and_server):
    import mlflow

    from mpc_clone import tracking as tr

    c = cluster_and_server
    root = c["root"]
    settings = root / "study.yaml"
    settings.write_text(json.dumps({"budget": BUDGET}))  # JSON is YAML
    work = root / "work" / "study"
    argv = ["study", "--config", str(settings), "--parts", "architectures", "--configs", ",".join(CONFIGS)]
    argv += ["--runs", "1", "--out", str(root / "work" / "report"), "--work", str(work), "--experiment", "cluster"]
    argv += ["--address", c["address"], "--tracking-uri", c["uri"]]
    res = _run(argv, c)
    assert "View run" not in res.stdout  # MLflow's per-run links: the study prints its own lines
    client = mlflow.MlflowClient(c["uri"])
    parent = json.loads((work / "study.json").read_text())["parent_run_id"]
    assert client.get_run(parent).info.status == "FINISHED"
    exp = client.get_experiment_by_name("cluster")
    assert exp.artifact_location.startswith("mlflow-artifacts:")  # artifacts go through the server
    runs = [r for r in tr.children(c["uri"], "cluster", parent) if r.data.tags["study_part"] != "online"]
    assert sorted(r.data.tags["study_key"] for r in runs) == sorted(f"arch/{m}/cartesian/s0" for m in CONFIGS)
    for r in runs:  # every trial's run reached the server, finished, with what the trial logs
        assert r.info.status == "FINISHED" and r.data.tags["study_done"] == "1"
        assert r.data.tags["mlflow.parentRunId"] == parent and r.data.tags["seed"] == "0"
        assert {"test/mse", "eval/success0.02", "data/train_samples"} <= set(r.data.metrics)
        assert client.list_artifacts(r.info.run_id), r.data.tags["study_key"]
        stored = root / "server" / "artifacts" / exp.experiment_id / r.info.run_id
        assert stored.is_dir() and any(p.is_file() for p in stored.rglob("*"))  # in the server's artifact store
    trials = sorted((work / "tune" / "phase1").glob("arch_*"))
    assert len(trials) == len(CONFIGS)
    # no trial (nor the driver) wrote to a local store: the driver's and the nodes' working
    # directories, the work directory with the trial folders, the checkpoints and the data
    assert _local_stores(root / "driver", root / "nodes", root / "work") == []
    assert (root / "work" / "report" / "RESULTS.md").is_file()
    # a trial's checkpoint records the server: its export is registered there, and read back from it
    best = runs[0].data.tags["best_checkpoint"]
    export = root / "work" / "export"
    res = _run(["export", best, "--out", str(export), "--parity-decisions", "50", "--register", "cluster-policy"], c)
    assert f"registered as models:/cluster-policy/1 in {c['uri']}" in " ".join(res.stdout.split())
    assert client.get_model_version("cluster-policy", "1").run_id == runs[0].info.run_id
    finals = []
    for policy in ("models:/cluster-policy/1", str(export)):
        out = root / "work" / f"eval-{len(finals)}.json"
        argv = ["evaluate", "--policy", policy, "--tracking-uri", c["uri"], "--episodes", "3", "--steps", "15"]
        _run(argv + ["--workers", "1", "--latency-decisions", "0", "--out", str(out)], c)
        finals.append([e["final_error"] for e in json.loads(out.read_text())["per_episode"]])
    assert finals[0] == finals[1]
    assert _local_stores(root / "driver", root / "work") == []
