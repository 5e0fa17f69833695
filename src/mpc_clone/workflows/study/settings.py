"""The study's settings (every field a flag of ``mpc-clone study``) and its two budgets."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from mpc_clone.core.errors import InputError

PARTS = ("baselines", "loss", "architectures", "scale", "online", "latency", "fidelity")
# the study of a moving task (``--task``): its one part, and the configs it trains by default
TRACKING_PARTS = ("tracking",)
TRACK_CONFIGS = ("mlp_deep", "win5_mlp_deep", "gru_deep")
# the paper's Table III: the 12 configs shipped in configs/
ARCHITECTURES = (
    "mlp_small",
    "mlp_medium",
    "mlp_deep",
    "mlp_deep_scaled",
    "win5_mlp_small",
    "win5_mlp_medium",
    "win5_mlp_deep",
    "win5_mlp_deep_scaled",
    "gru_shallow",
    "gru_medium",
    "gru_deep",
    "gru_wide",
)
# Fig. 8's models evaluated on the full set of targets (every other model on a prefix of them)
HEADLINE = ("mlp_deep", "mlp_deep_scaled", "gru_deep")


@dataclass(frozen=True)
class Budget:
    """How big each part is. ``FULL`` is the committed study, ``QUICK`` the smoke run.

    Args:
        paper_episodes: episodes of the paper-profile dataset (Tables I-III, Figs. 5, 7-9).
        coverage_episodes: episodes of each fidelity dataset (plain expert, DART).
        epochs: epochs of the study's training recipe for the flat and window views.
        gru_epochs: epochs of the study's recipe for the GRUs (sequence view, 16 episodes a batch).
        paper_epochs: epochs of the paper's own recipe, run on MLP_Deep for the comparison.
        recipe_runs: runs of that comparison.
        batch_size: batch of the flat and window views (sequence batches stay 16 episodes).
        eval_big: closed-loop episodes of the expert and the headline models (Fig. 8).
        eval_small: closed-loop episodes of every other model (the first ones of the same targets).
        eval_fidelity: closed-loop episodes of the fidelity policies and of their expert.
        baseline_rows: training rows of the scikit-learn baselines (the paper: 35,000 samples).
        svr_rbf_rows: rows an RBF SVR is fitted on (O(n^2) kernel: the limit stated in the report).
        scale_sizes: training samples of Fig. 5 (``0``: the whole training split).
        scale_runs: runs per point of Fig. 5.
        obs_runs: runs of each observation mode of MLP_Deep and GRU_Deep.
        dagger_rounds: DAgger rounds.
        dagger_episodes: rollouts per DAgger round.
        fidelity_fractions: fractions of the fidelity data for the BC and DART label-efficiency points.
        compose_ik_samples: IK solutions the composed policy's learned IK trains on.
        compose_ik_epochs: its epochs.
        latency_decisions: decisions timed per implementation (Fig. 9).
        track_episodes: episodes of the tracking part's data (``--task``: the task's references,
            the tracking expert, DART sigma 1).
        track_epochs: epochs of the tracking recipe for the flat and window views (the GRUs take
            ``gru_epochs``).
        eval_track: closed-loop episodes of every tracking policy and of its expert (report seed 0).
    """

    paper_episodes: int = 1715
    coverage_episodes: int = 400
    epochs: int = 15
    gru_epochs: int = 10
    paper_epochs: int = 50
    recipe_runs: int = 2
    batch_size: int = 256
    eval_big: int = 500
    eval_small: int = 100
    eval_fidelity: int = 200
    baseline_rows: int = 35_000
    svr_rbf_rows: int = 5_000
    scale_sizes: tuple[int, ...] = (1_000, 5_000, 20_000, 0)
    scale_runs: int = 1
    obs_runs: int = 1
    dagger_rounds: int = 2
    dagger_episodes: int = 150
    fidelity_fractions: tuple[float, ...] = (0.25, 1.0)
    compose_ik_samples: int = 10_000
    compose_ik_epochs: int = 40
    latency_decisions: int = 3_000
    track_episodes: int = 600
    track_epochs: int = 30
    eval_track: int = 1000

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, int) and value < 1:
                raise InputError(f"--budget.{f.name} must be >= 1, got {value}")
        if not self.scale_sizes or any(n < 0 for n in self.scale_sizes):
            raise InputError(f"--budget.scale_sizes must be sizes >= 0 (0: the whole split), got {self.scale_sizes}")
        if not self.fidelity_fractions or any(not 0 < f <= 1 for f in self.fidelity_fractions):
            raise InputError(f"--budget.fidelity_fractions must be in (0, 1], got {self.fidelity_fractions}")


FULL = Budget()
QUICK = Budget(
    paper_episodes=150,
    coverage_episodes=40,
    epochs=2,
    gru_epochs=2,
    paper_epochs=4,
    recipe_runs=1,
    eval_big=40,
    eval_small=20,
    eval_fidelity=30,
    baseline_rows=3_000,
    svr_rbf_rows=800,
    scale_sizes=(500, 1_500, 0),
    scale_runs=1,
    obs_runs=1,
    dagger_rounds=1,
    dagger_episodes=10,
    fidelity_fractions=(0.5, 1.0),
    compose_ik_samples=600,
    compose_ik_epochs=4,
    latency_decisions=400,
    track_episodes=30,
    track_epochs=2,
    eval_track=20,
)


@dataclass
class StudySettings:
    """The settings of mpc-clone study: flags, and keys of a --config YAML file.

    Args:
        parts: the parts to run (:data:`PARTS`; with a moving ``task``, :data:`TRACKING_PARTS`, its
            default).
        quick: the smoke budget (:data:`QUICK`) instead of the full one.
        runs: runs (seeds) per config; the paper's 5 by default (2 with ``quick``).
        out: where RESULTS.md and figures/ are written (default ``docs``, the committed report; with
            ``quick`` the work directory's ``report/``, so a smoke run never overwrites it).
        work: the study's datasets, checkpoints, Tune state and study.json.
        address: Ray cluster address (default: a local Ray sized to this machine).
        resume: continue a killed study from work/ (Tune's restore; finished MLflow runs are kept).
        experiment: MLflow experiment.
        tracking_uri: MLflow store (absolute; a relative sqlite path is made absolute).
        max_concurrent: trials at once (default: the cluster's CPUs; at most 4 on a SQLite store).
        configs: subset of the Table III configs (default: all 12; with a moving ``task``, the
            three of :data:`TRACK_CONFIGS`).
        budget: an explicit budget (``--budget.FIELD VALUE`` or a ``budget:`` mapping in ``--config``;
            fields not given keep the full study's values); overrides ``quick``.
        fidelity_expert: the expert of the fidelity part's data (plain and DART), as ``generate
            --expert``: ``linear`` (the default), ``nmpc`` or ``package.module:factory``; its trials,
            their expert runs and DAgger's oracle take it from the data.
        fidelity_expert_options: its settings, as ``--expert-options``.
        task: a moving task (``--task`` of ``generate``: ``circle``, ``spline``, ``jump``, ``waypoints``,
            ``figure8``, with parameters): the tracking study instead of the paper's (which is the
            reach task: its tables compare with the paper's reach numbers). Its data, trials and
            report are the task's own (default work ``data/study-KIND``, report ``docs/tracking/KIND``).
        command: the command line, for the report.
    """

    parts: tuple[str, ...] = PARTS
    quick: bool = False
    runs: int | None = None
    out: str | None = None
    work: str | None = None
    address: str | None = None
    resume: bool = False
    experiment: str | None = None
    tracking_uri: str | None = None
    max_concurrent: int | None = None
    configs: tuple[str, ...] = ARCHITECTURES
    budget: Budget | None = None
    fidelity_expert: str = "linear"
    fidelity_expert_options: dict[str, Any] = field(default_factory=dict)
    task: str | None = None
    command: str = ""

    def __post_init__(self) -> None:
        moving = not self.task_spec.is_reach  # a bad --task fails here, in one line
        if moving and tuple(self.parts) == PARTS:  # the defaults of a tracking study
            self.parts = TRACKING_PARTS
        if moving and tuple(self.configs) == ARCHITECTURES:
            self.configs = TRACK_CONFIGS
        allowed = TRACKING_PARTS if moving else PARTS
        bad = [p for p in self.parts if p not in allowed]
        if bad or not self.parts:
            if moving:
                raise InputError(
                    f"--task {self.task}: a moving task's study has the part {','.join(TRACKING_PARTS)} only (the"
                    f" paper's parts compare with its reach numbers); got {','.join(bad) or 'nothing'}"
                )
            if set(bad) <= set(TRACKING_PARTS):
                raise InputError(f"--parts {','.join(bad)} needs a moving --task (e.g. --task circle)")
            raise InputError(f"--parts must be a comma-separated subset of {','.join(PARTS)}; got {bad or 'nothing'}")
        if moving and (self.fidelity_expert != "linear" or self.fidelity_expert_options):
            raise InputError(
                f"--fidelity-expert and --fidelity-expert-options set the fidelity part's expert; the study of --task"
                f" {self.task} labels its data with the tracking expert (README \"Moving references\")"
            )
        unknown = [c for c in self.configs if c not in ARCHITECTURES]
        if unknown:
            raise InputError(f"--configs must be among {','.join(ARCHITECTURES)}; got {unknown}")
        if self.runs is not None and self.runs < 1:
            raise InputError(f"--runs must be >= 1, got {self.runs}")
        if self.max_concurrent is not None and self.max_concurrent < 1:
            raise InputError(f"--max-concurrent must be >= 1, got {self.max_concurrent}")
        self.fidelity_spec()  # a wrong kind, path or option fails with the settings

    def fidelity_spec(self):
        """The fidelity data's expert (on the coverage profile's plant for the linear one)."""
        from mpc_clone.core.experts.registry import expert_spec
        from mpc_clone.core.generation import PROFILE_EXPERTS

        return expert_spec(self.fidelity_expert, self.fidelity_expert_options, linear=PROFILE_EXPERTS["coverage"])

    @property
    def task_spec(self):
        from mpc_clone.core.task import TaskSpec

        return TaskSpec.parse(self.task)

    @property
    def tracking(self) -> bool:
        """A moving task's study (its part and report instead of the paper's)."""
        return not self.task_spec.is_reach

    @property
    def n_runs(self) -> int:
        return self.runs if self.runs is not None else (2 if self.quick else 5)

    @property
    def plan_budget(self) -> Budget:
        return self.budget or (QUICK if self.quick else FULL)

    @property
    def work_dir(self) -> Path:
        default = "data/study" + (f"-{self.task_spec.kind}" if self.tracking else "") + ("-quick" if self.quick else "")
        return Path(self.work or default).resolve()

    @property
    def out_dir(self) -> Path:
        if self.out:
            return Path(self.out)
        if self.quick:
            return self.work_dir / "report"
        return Path("docs") / "tracking" / self.task_spec.kind if self.tracking else Path("docs")

    @property
    def experiment_name(self) -> str:
        name = "study" + (f"-{self.task_spec.kind}" if self.tracking else "")
        return self.experiment or (name + ("-quick" if self.quick else ""))

    @property
    def uri(self) -> str:
        return absolute_uri(self.tracking_uri)

    def to_json(self) -> str:
        d = asdict(self)
        d["budget"] = asdict(self.plan_budget)
        return json.dumps(d, indent=2, default=list)

    @classmethod
    def from_json(cls, text: str, **overrides) -> StudySettings:
        d = json.loads(text)
        d["budget"] = Budget(**{k: tuple(v) if isinstance(v, list) else v for k, v in d["budget"].items()})
        names = {f.name for f in fields(cls)}
        d = {k: (tuple(v) if k in ("parts", "configs") else v) for k, v in d.items() if k in names}
        return replace(cls(**d), **overrides)


def absolute_uri(uri: str | None) -> str:
    """The tracking URI with a relative ``sqlite:///`` path made absolute: Ray workers (and Tune's
    trial directories) must all reach the same file."""
    from mpc_clone.tracking import default_tracking_uri

    uri = uri or default_tracking_uri()
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        path = Path(uri[len("sqlite:///") :]).resolve()
        path.parent.mkdir(parents=True, exist_ok=True)
        return f"sqlite:///{path}"
    return uri
