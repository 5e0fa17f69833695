"""The trials of each part, as plain dicts (see :mod:`.trials`). Keys name a trial uniquely:
``<group>/<model>/<variant>/s<seed>``; a trial several parts need (MLP_Deep of Table III is also a
row of Table II, of the observation sweep and of Fig. 8) appears once.

Paper setting (Tables I-III, Figs. 5, 7, 8, 9): the paper-profile data (q = 0 starts, stop at
2 cm, bias actuation, N*m labels), the paper's Cartesian input, the paper's noise and validation-
loss checkpoint, evaluated on the paper protocol. Fidelity: coverage data, computed-torque plant,
the measured recipe (configs/base.yaml). Tracking (``--task``): the task's data, the reference and
its preview as input (``joint_track``), the tracking recipe (:data:`TRACK_LR`).
"""

from __future__ import annotations

from typing import Any

from mpc_clone.workflows.study.baselines import BASELINES
from mpc_clone.workflows.study.settings import ARCHITECTURES, HEADLINE, Budget, StudySettings

OBS_SWEEP = ("cartesian_error", "joint_target", "joint_error")
# the tracking recipe measured on circle and spline (README "Moving references"): configs/base.yaml
# (cosine decay, checkpoint by closed loop on the validation seed) with batch 512 and lr 0.003
TRACK_BATCH, TRACK_LR = 512, 0.003


def _common(s: StudySettings, parent: str) -> dict[str, Any]:
    return {"uri": s.uri, "experiment": s.experiment_name, "parent": parent, "work": str(s.work_dir), "cpus": 1}


def _arch(s: StudySettings, b: Budget, model: str, seed: int, obs: str = "cartesian", **kw) -> dict[str, Any]:
    loss = kw.pop("loss", "mse")
    group = kw.pop("group", "arch")
    variant = kw.pop("variant", obs if loss == "mse" else f"{obs}-{loss}")
    spec = {
        "key": f"{group}/{model}/{variant}/s{seed}",
        "part": kw.pop("part", "architectures"),
        "kind": "lightning",
        "model": model,
        "recipe": "study",
        "seed": seed,
        "observation": obs,
        "loss": loss,
        "epochs": b.gru_epochs if model.startswith("gru") else b.epochs,
        "batch_size": None if model.startswith("gru") else b.batch_size,
        "eval_episodes": b.eval_big if model in HEADLINE and obs == "cartesian" and loss == "mse" else b.eval_small,
        "tags": {"config": model, "seed": seed},
    }
    spec.update(kw)
    return spec


def _sk(s: StudySettings, b: Budget, model: str, seed: int, **kw) -> dict[str, Any]:
    spec = {
        "key": f"baseline/{model}/cartesian/s{seed}",
        "part": "baselines",
        "kind": "sklearn",
        "model": model,
        "seed": seed,
        "observation": "cartesian",
        "rows": b.svr_rbf_rows if model == "svr_rbf" else b.baseline_rows,
        "eval_episodes": b.eval_big if model == "mlp_regressor" else b.eval_small,
        "tags": {"config": model, "seed": seed},
    }
    spec.update(kw)
    return spec


def independent(s: StudySettings, data: dict[str, str], parent: str, fidelity_sizes: dict[str, int]) -> list[dict]:
    """Phase 1: every trial that needs only the data."""
    if s.tracking:
        b = s.plan_budget
        return _unique([_track(s, b, m, seed, data["track"]) for m in s.configs for seed in range(s.n_runs)], parent, s)
    b, runs = s.plan_budget, s.n_runs
    paper = data.get("paper")
    specs: list[dict[str, Any]] = []
    parts = set(s.parts)
    full = set(s.configs) if "architectures" in parts else set()
    full |= {"mlp_deep", "gru_deep"} if "loss" in parts else set()
    full |= set(HEADLINE) if "online" in parts else set()
    for model in ARCHITECTURES:
        seeds = range(runs) if model in full else range(1) if "latency" in parts and model == "mlp_deep" else ()
        for seed in seeds:
            specs.append(_arch(s, b, model, seed, data=paper))
    if "architectures" in parts and "mlp_deep" in s.configs:
        # the paper's own recipe on one config, for the measured comparison with the study's recipe
        for seed in range(min(runs, b.recipe_runs)):
            specs.append(
                _arch(
                    s,
                    b,
                    "mlp_deep",
                    seed,
                    data=paper,
                    recipe="paper",
                    epochs=b.paper_epochs,
                    batch_size=None,
                    group="recipe",
                    variant="paper-recipe",
                    eval_episodes=b.eval_big,
                )
            )
    if "architectures" in parts:
        for model in (m for m in ("mlp_deep", "gru_deep") if m in s.configs):
            for obs in OBS_SWEEP:
                for seed in range(min(runs, b.obs_runs)):
                    specs.append(_arch(s, b, model, seed, obs, data=paper, group="obs"))
            for seed in range(min(runs, b.obs_runs)):  # the cartesian row of the sweep
                specs.append(_arch(s, b, model, seed, data=paper))
    if "loss" in parts:
        for model in ("mlp_deep", "gru_deep"):
            for seed in range(runs):
                specs.append(_arch(s, b, model, seed, data=paper, loss="mae", group="loss", part="loss"))
    if "baselines" in parts or "online" in parts:
        names = BASELINES if "baselines" in parts else ("mlp_regressor",)
        for name in names:
            for seed in range(runs):
                specs.append(_sk(s, b, name, seed, data=paper))
    if "scale" in parts:
        for size in b.scale_sizes:
            label = str(size) if size else "all"
            for seed in range(min(runs, b.scale_runs)):
                specs.append(
                    _arch(
                        s,
                        b,
                        "mlp_deep",
                        seed,
                        data=paper,
                        group="scale",
                        variant=f"n{label}",
                        part="scale",
                        max_samples=size or None,
                        eval_episodes=1,
                        tags={"samples": label, "seed": seed, "config": "mlp_deep"},
                    )
                )
                models = ["mlp_regressor", "svr_linear"] + (["svr_rbf"] if 0 < size <= b.svr_rbf_rows else [])
                for name in models:
                    specs.append(
                        _sk(
                            s,
                            b,
                            name,
                            seed,
                            data=paper,
                            key=f"scale/{name}/n{label}/s{seed}",
                            part="scale",
                            rows=size,
                            eval_episodes=0,
                            tags={"samples": label, "seed": seed, "config": name},
                        )
                    )
    if "fidelity" in parts:
        for method, name, obs in (("bc", "coverage", "joint_error"), ("dart", "dart", "joint_error")):
            for frac in b.fidelity_fractions:
                specs.append(_fid(s, b, method, data[name], obs, frac, fidelity_sizes[name]))
        specs.append(_fid(s, b, "bc", data["coverage"], "cartesian_error", 1.0, fidelity_sizes["coverage"]))
    return _unique(specs, parent, s)


def _unique(specs: list[dict[str, Any]], parent: str, s: StudySettings) -> list[dict[str, Any]]:
    """One trial per key, with the common fields, longest first."""
    common = _common(s, parent)
    unique: dict[str, dict] = {}
    for spec in specs:
        unique.setdefault(spec["key"], {**common, **spec})
    # the longest trials first (Tune starts them in this order): the last ones to finish are short
    return sorted(unique.values(), key=lambda t: -cost(t))


def cost(spec: dict[str, Any]) -> float:
    """A rough relative cost of a trial (for the order only): training steps and closed-loop episodes."""
    if spec["kind"] != "lightning":
        return 40.0 + spec.get("eval_episodes", 0) / 10
    per_epoch = 10.0 if spec["model"].startswith("gru") else 8.0 if not spec.get("batch_size") else 2.0
    if spec.get("max_samples"):
        per_epoch *= 0.5
    return spec["epochs"] * per_epoch + spec.get("eval_episodes", 0) / 12


def _fid(s: StudySettings, b: Budget, method: str, data: str, obs: str, frac: float, train_samples: int) -> dict:
    return {
        "key": f"fid/{method}/{obs}/f{frac:g}/s0",
        "part": "fidelity",
        "kind": "lightning",
        "model": "mlp_deep",
        "recipe": "base",
        "seed": 0,
        "observation": obs,
        "data": data,
        "epochs": b.epochs,
        "batch_size": None,
        "max_samples": None if frac >= 1 else max(1, int(frac * train_samples)),
        "eval_episodes": b.eval_fidelity,
        "periodic_episodes": min(50, b.eval_small),
        "tags": {"method": method, "fraction": f"{frac:g}", "config": "mlp_deep", "seed": 0},
    }


def _track(s: StudySettings, b: Budget, model: str, seed: int, data: str) -> dict[str, Any]:
    """A tracking trial: ``model`` on the task's data, evaluated on the task beside its expert."""
    gru = model.startswith("gru")
    return {
        "key": f"track/{model}/joint_track/s{seed}",
        "part": "tracking",
        "kind": "lightning",
        "model": model,
        "recipe": "track",
        "seed": seed,
        "observation": "joint_track",
        "data": data,
        "epochs": b.gru_epochs if gru else b.track_epochs,
        "batch_size": None if gru else TRACK_BATCH,  # sequence batches stay 16 episodes
        "extra_args": ["--model.init_args.optimizer.init_args.lr", str(TRACK_LR)],
        "eval_episodes": b.eval_track,
        "periodic_episodes": min(50, b.eval_small),
        "tags": {"config": model, "seed": seed, "task": s.task_spec.kind},
    }


def dependent(s: StudySettings, data: dict[str, str], parent: str) -> list[dict]:
    """Phase 2: DAgger from the BC cartesian_error policy; the composed policy from the DART joint_error one."""
    if "fidelity" not in s.parts or s.tracking:
        return []
    b = s.plan_budget
    common = _common(s, parent)
    dagger = {
        "key": "fid/dagger/cartesian_error/f1/s0",
        "part": "fidelity",
        "kind": "dagger",
        "from_key": "fid/bc/cartesian_error/f1/s0",
        "data": data["coverage"],
        "seed": 0,
        "rounds": b.dagger_rounds,
        "episodes": b.dagger_episodes,
        "epochs": b.epochs,
        "val_episodes": min(100, b.eval_small),
        "periodic_episodes": min(50, b.eval_small),
        "eval_episodes": b.eval_fidelity,
        "tags": {"method": "dagger", "config": "mlp_deep"},
    }
    compose = {
        "key": "fid/compose/joint_error/f1/s0",
        "part": "fidelity",
        "kind": "compose",
        "from_key": "fid/dart/joint_error/f1/s0",
        "seed": 0,
        "ik_samples": b.compose_ik_samples,
        "ik_epochs": b.compose_ik_epochs,
        "eval_episodes": b.eval_fidelity,
        "tags": {"method": "compose", "config": "mlp_deep"},
    }
    return [{**common, **dagger}, {**common, **compose}]
