"""Shared fixtures: the paper's arm, a 2-link planar arm written to a temporary MJCF, a tiny dataset,
tiny checkpoints fitted once per session, one local Ray per session; and the session's hygiene:

* the expert's evaluation cache of the whole run is one temporary folder (``MPC_CLONE_CACHE``),
  never the user's home, shared by every test (and by pytest-xdist workers);
* every new SQLite MLflow store starts as a copy of one store migrated once per session (MLflow's
  ~100 alembic migrations cost 2-8 s per store on a slow disk), and this process's SQLite writes
  skip fsync (nothing here must survive a power cut);
* the checkout gains no files: every test writes under ``tmp_path``.
"""

from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import pytest

from mpc_clone.core.robot import Robot

CHECKOUT = Path(__file__).resolve().parent.parent
CONFIG_DIR = CHECKOUT / "configs"

TWO_LINK_XML = """
<mujoco model="two_link">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <default>
    <joint armature="0.1" damping="0.5" frictionloss="0.02"/>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="l1" pos="0 0 0.2">
      <joint name="shoulder" type="hinge" axis="0 0 1" range="-2.5 2.5" limited="true"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="0.5"/>
      <body name="l2" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" range="-2.5 2.5" limited="true"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" mass="0.3"/>
        <site name="tip" pos="0.25 0 0"/>
      </body>
    </body>
    <body name="prop" pos="1 1 0.1"><freejoint/><geom type="box" size="0.05 0.05 0.05" mass="0.2"/></body>
  </worldbody>
  <actuator>
    <motor name="m_elbow" joint="elbow" gear="2" ctrlrange="-1 1"/>
    <motor name="m_shoulder" joint="shoulder" gear="1" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
"""


def _run_root(tmp_path_factory) -> Path:
    """This run's temporary root: shared by every xdist worker of the run (each has its own basetemp)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


# ---------------------------------------------------------------------- hygiene and speed
_NOT_THE_CHECKOUT = {".git", "__pycache__", ".pytest_cache", ".ruff_cache"}


def checkout_entries(root: Path = CHECKOUT) -> set[str]:
    """Every file and folder of the checkout, without git's, caches and virtual environments."""
    found: set[str] = set()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [
            d
            for d in dirnames
            if d not in _NOT_THE_CHECKOUT
            and not d.endswith(".egg-info")
            and not (Path(dirpath) / d / "pyvenv.cfg").is_file()
        ]
        rel = Path(dirpath).relative_to(root)
        found.update(str(rel / name) for name in dirnames + filenames)
    return found


@pytest.fixture(scope="session", autouse=True)
def checkout_stays_clean():
    """Fails the session (an error at the last test's teardown) if the checkout gained a file."""
    before = checkout_entries()
    yield
    new = sorted(checkout_entries() - before)
    if new:
        pytest.fail(
            f"the tests left {len(new)} new files or folders in the checkout {CHECKOUT} (every test must write "
            f"under tmp_path): {', '.join(new[:10])}",
            pytrace=False,
        )


@pytest.fixture(scope="session", autouse=True)
def python_handles_sigint():
    """Ctrl-C as a terminal gives it, whatever started the suite: a shell's background job (`make
    test &`) starts with SIGINT ignored, which every process it spawns inherits, and then the tests
    of Ctrl-C (tests/test_interrupts.py, tests/test_nmpc.py) would see no signal at all."""
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)  # exec'd children get the default back
    yield


@pytest.fixture(scope="session", autouse=True)
def expert_cache(tmp_path_factory):
    """One expert-evaluation cache for the run, in its temporary folder (subprocesses inherit it)."""
    path = _run_root(tmp_path_factory) / "expert-cache"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MPC_CLONE_CACHE", str(path))
        yield path


@pytest.fixture(scope="session", autouse=True)
def fast_mlflow_stores(tmp_path_factory):
    """New SQLite MLflow stores are a copy of one migrated empty store, and skip fsync.

    MLflow migrates a new store with alembic (about 100 scripts, each a few fsynced transactions):
    2-8 s per store here, the largest single cost of most tests that fit. The first store of the
    session is migrated by MLflow itself; every later new store receives a copy of it (SQLite's
    backup API: the same schema, the same alembic revision, still empty). Stores created in
    subprocesses and Ray workers are migrated as usual.
    """
    import mlflow.store.db.utils as db_utils
    import mlflow.store.model_registry.sqlalchemy_store as registry_store
    from sqlalchemy import event
    from sqlalchemy.engine import Engine

    migrate = db_utils._initialize_tables
    template = tmp_path_factory.mktemp("mlflow-template") / "empty.db"

    def initialize(engine) -> None:
        database = engine.url.database
        if engine.url.get_backend_name() != "sqlite" or not database or database == ":memory:":
            return migrate(engine)
        if not template.is_file():
            from sqlalchemy import create_engine

            first = create_engine(f"sqlite:///{template}")
            migrate(first)
            first.dispose()
        source = sqlite3.connect(template)
        raw = engine.raw_connection()
        try:
            source.backup(raw.driver_connection)
        finally:
            raw.close()
            source.close()

    def no_fsync(dbapi_connection, _record) -> None:
        if isinstance(dbapi_connection, sqlite3.Connection):
            dbapi_connection.execute("PRAGMA synchronous=OFF")

    event.listen(Engine, "connect", no_fsync)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(db_utils, "_initialize_tables", initialize)
        mp.setattr(registry_store, "_initialize_tables", initialize)
        yield
    event.remove(Engine, "connect", no_fsync)


# what a worker of core.parallel.make_pool imports (torch for its one-thread setting, the solvers,
# the core's generation, evaluation and labelling): imported once by the forkserver
WORKER_PRELOAD = ["torch", "mujoco", "casadi", "osqp", "mpc_clone.core.generation", "mpc_clone.core.evaluation",
                  "mpc_clone.core.relabel", "mpc_clone.core.dagger", "mpc_clone.core.ik_data"]  # fmt: skip


@pytest.fixture(scope="session", autouse=True)
def preloaded_worker_pools():
    """Worker pools fork from a forkserver that imported :data:`WORKER_PRELOAD` once, instead of
    every worker importing torch and the solvers itself (a 2-worker pool: ~10 s under load, 0.1 s
    so). The workers are still fresh processes of their own (initializer, SIGINT blocked, one
    thread): only their imports are inherited. Spawn-only platforms are left as they are."""
    from mpc_clone.core.parallel import worker_context

    ctx = worker_context()
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(["__main__", *WORKER_PRELOAD])
    yield


# ---------------------------------------------------------------------- robots and data
@pytest.fixture(scope="session")
def paper_robot() -> Robot:
    return Robot()


@pytest.fixture(scope="session")
def two_link_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("mjcf") / "two_link.xml"
    path.write_text(TWO_LINK_XML)
    return path


@pytest.fixture(scope="session")
def two_link_robot(two_link_path) -> Robot:
    return Robot(two_link_path, site="tip")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, paper_robot) -> Path:
    """20 coverage episodes x 30 steps of the paper's arm (about 1 s to make)."""
    from dataclasses import replace

    from mpc_clone.core.generation import PROFILES, generate

    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    generate(path, 20, seed=0, robot=paper_robot, profile=replace(PROFILES["coverage"], steps=30))
    return path


# ---------------------------------------------------------------------- checkpoints, Ray
# a tiny fit: one epoch of 3 batches, one validation batch, a 2-episode closed-loop evaluation at
# the end (no periodic one, no latency), the best checkpoint by validation loss
TINY_FIT = ["--trainer.max_epochs", "1", "--trainer.limit_train_batches", "3", "--trainer.limit_val_batches", "1"]
TINY_FIT += ["--trainer.log_every_n_steps", "1", "--trainer.enable_progress_bar", "false"]
TINY_FIT += ["--trainer.callbacks.every_n_epochs", "null", "--trainer.callbacks.episodes", "2"]
TINY_FIT += ["--trainer.callbacks.workers", "1", "--trainer.callbacks.latency_decisions", "0"]
TINY_FIT += ["--checkpoint.monitor", "val/loss"]


@dataclass(frozen=True)
class Fitted:
    """A tiny fit of :func:`fitted_checkpoint`: its checkpoints, MLflow run and store."""

    best: str
    last: str
    run_id: str
    uri: str
    root: Path  # the fit's --checkpoint.root (a held-out stage restoring the callback needs it)


@pytest.fixture(scope="session")
def fitted_checkpoint(tiny_dataset, tmp_path_factory):
    """``fitted_checkpoint(config, observation, view=None) -> Fitted``: a :data:`TINY_FIT` of
    ``configs/<config>.yaml`` on :func:`tiny_dataset`, made once per session for each key.

    Every fit logs into one session store; the checkpoints are shared: copy one before changing it.
    """
    from mpc_clone.workflows.train import cli_main, config_path

    tmp = tmp_path_factory.mktemp("fitted")
    uri = f"sqlite:///{tmp}/mlflow.db"
    made: dict[tuple[str, str, str | None], Fitted] = {}

    def fit(config: str = "mlp_small", observation: str = "joint_error", view: str | None = None) -> Fitted:
        key = (config, observation, view)
        if key not in made:
            root = tmp / "-".join(k for k in key if k)
            args = ["fit", "--config", config_path(config), "--data.path", str(tiny_dataset)]
            args += ["--data.observation", observation, *(["--data.view", view] if view else [])]
            args += ["--trainer.logger.init_args.tracking_uri", uri, "--checkpoint.root", str(root)]
            cli = cli_main(args + TINY_FIT)
            ckpt = cli.trainer.checkpoint_callback
            made[key] = Fitted(ckpt.best_model_path, ckpt.last_model_path, cli.trainer.logger.run_id, uri, root)
        return made[key]

    return fit


@pytest.fixture(scope="session")
def ray_local():
    """One local Ray of 2 CPUs for the session (the commands reuse a Ray that is already up).
    Its tests carry ``xdist_group("ray")``, so under pytest-xdist one worker starts it."""
    import ray

    from mpc_clone.ray_backend import init_ray

    init_ray(num_cpus=2)
    yield
    ray.shutdown()
