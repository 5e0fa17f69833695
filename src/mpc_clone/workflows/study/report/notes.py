"""The report's closing prose: deviations from the paper's protocol, and how the study runs."""

READING = """**How to read the numbers.** Closed-loop rates (success, first passage, paper-def.) pool the episodes
of all runs of a config: the value is the successes over the evaluated episodes (runs × episodes per run), and the
brackets hold the two-sided 95 % Wilson score interval on that pooled count, so every interval lies inside
[0, 100] %. The runs of a config meet the same targets and differ by their training seed: the interval describes
the episodes, not the seeds; the spread between runs is given apart as the lowest–highest per-run rate ("per run").
Offline metrics (test MSE and MAE: not rates) are the mean over runs ± the 95 % Student-t half-width (Table I) or
± the standard deviation over runs (Tables II and III, Figs. 5 and 7).
"""

TRACKING_READING = """**How to read the numbers.** A tracking study follows one moving task (`--task`), which the paper
has not: there are no paper numbers to stand beside. Every clone is measured against the expert that labelled its data,
on the same references, starts and plant. Errors are of the end effector from the reference after the lead-in
(mean over episodes); the spread over runs (training seeds on the same data and episodes) is the standard deviation
and the lowest–highest run, not an interval over episodes. Rates (the settle rate of held tasks) pool the
segments of all runs, with the two-sided 95 % Wilson interval.
"""

LEFT_OUT = """## Deviations from the paper's protocol, and what is left out

* **Splits**: by episode everywhere (the paper split Table I's rows inside episodes, SPEC 5.12), seeded and the same
  test episodes for every model of the paper setting; validation and test are not swapped (5.3).
* **Recipe**: Table III runs the study recipe (fewer epochs, cosine decay, larger flat batches) so that 12 configs ×
  runs fit the time budget; the paper's own recipe runs on MLP_Deep beside it (the headline states both, and
  the study recipe with Table II's MAE loss).
* **Gradient boosting** is HistGradientBoostingRegressor (per joint), the **RBF SVR** is fitted on a row subsample
  (stated in Table I), **SVR (linear)** is LinearSVR on standardised inputs: the paper gave no SVR numbers.
* **Runs**: the fidelity part, the observation sweep and the scale curve use fewer runs than the tables (stated in
  each); CPU percentages (the paper's "25 % less CPU") are not reproduced: on one thread every controller is at
  ~100 % of a core while it decides, which says nothing (the evaluation JSON keeps `cpu_percent`).
* **Latency**: batch 1, one thread, one process, the same states for every implementation, blocks rotated
  (not the paper's process pool).
"""

NOTES = """## How this was run, and how to run it bigger

* Every (config, seed) training is a Ray Tune trial (`tune.with_resources`: one CPU per trial, the trial's
  closed-loop evaluator runs one worker inside it, so trials never oversubscribe the machine) that runs
  `mpc-clone fit` through `cli_main` and logs its own MLflow run through the project's logger (tags
  `mlflow.parentRunId`, `study_key`); the scikit-learn baselines, DAgger and the composed policy are trials too.
  Per-epoch metrics go to Tune from a Lightning callback (`ray.tune.report`).
* Trials stay in the driver's working directory (`RAY_CHDIR_TO_TRIAL_DIR=0`) and get absolute paths only (data,
  checkpoints, `sqlite:////abs/...`): a relative `sqlite:///mlruns/...` would otherwise land in a trial folder.
* SQLite takes one writer at a time: on one machine the study bounds concurrent trials (at most 4, the CPUs by
  default) and retries on a lock. On a cluster, start a tracking server with a database backend and point the
  study at it, with the project installed on every node:

  ```bash
  mlflow server --backend-store-uri postgresql://USER@DBHOST/mlflow --artifacts-destination s3://BUCKET/mlflow \\
      --host 0.0.0.0 --port 5000
  ray start --head            # then `ray start --address HEAD:6379` on each worker node
  mpc-clone study --address HEAD:6379 --tracking-uri http://MLFLOW_HOST:5000 --runs 10
  ```

  (`--max-concurrent` then defaults to the cluster's CPUs; the expert's cached evaluation is per node.)
* `--resume` continues a killed study from its work directory: Tune's `Tuner.restore` re-runs unfinished and
  errored trials, and each trial first looks for a finished MLflow child run of its key (`study_done`): a finished
  trial is never run twice, a killed attempt's run is deleted before its trial runs again.
* `generate --backend ray --out DIR [--address A] [--tasks N] [--resume]` splits the episodes into N Ray tasks,
  each writing one shard with `generate(shard=(i, N))` and its own expert; the per-step arrays equal a local run's
  of the same seed (tested), and `mpc-clone check DIR` reads the directory as one dataset.
"""
