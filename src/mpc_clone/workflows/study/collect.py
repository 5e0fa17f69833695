"""The study's results read back from MLflow (the same numbers the UI shows) as plain records:
what the report's sections take, so that they need neither MLflow nor Ray."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from mpc_clone.workflows.study import tracking as tr

# text artifacts a report section reads, by (group, model) of the trial's key
ARTIFACTS = {("fid", "dagger"): ("study/dagger_curve.json",)}


@dataclass
class Record:
    """One finished trial: its key's parts, its run's metrics and tags, the text artifacts the
    report reads (:data:`ARTIFACTS`)."""

    key: str
    group: str
    model: str
    variant: str
    seed: int
    run_id: str
    metrics: dict[str, float] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)
    texts: dict[str, str] = field(default_factory=dict)

    def get(self, name: str, default: float = math.nan) -> float:
        return float(self.metrics.get(name, default))


def records(uri: str, experiment: str, parent: str) -> list[Record]:
    """Every finished trial of the study (``study_done``), one record per key."""
    out: dict[str, Record] = {}
    for run in tr.children(uri, experiment, parent):
        tags = run.data.tags
        key = tags.get(tr.KEY)
        if not key or tags.get(tr.DONE) != "1" or key in out:
            continue
        parts = key.split("/")
        group, model, variant = (parts + ["", "", ""])[:3]
        seed = int(parts[-1][1:]) if parts[-1].startswith("s") and parts[-1][1:].isdigit() else 0
        rid = run.info.run_id
        texts = {p: t for p in ARTIFACTS.get((group, model), ()) if (t := artifact_text(rid, p, uri)) is not None}
        out[key] = Record(key, group, model, variant, seed, rid, dict(run.data.metrics), tags, texts)
    return list(out.values())


def select(recs: list[Record], group: str, model: str | None = None, variant: str | None = None) -> list[Record]:
    return [
        r
        for r in recs
        if r.group == group and (model is None or r.model == model) and (variant is None or r.variant == variant)
    ]


def artifact_text(run_id: str, path: str, uri: str) -> str | None:
    """A text artifact of a run in the store ``uri`` (None when it cannot be read); the client is
    given the store explicitly: mlflow's process-wide default would open (and create) another."""
    import tempfile

    import mlflow
    from mlflow.exceptions import MlflowException

    try:
        with tempfile.TemporaryDirectory() as tmp:
            local = mlflow.MlflowClient(uri).download_artifacts(run_id, path, tmp)
            return Path(local).read_text()
    except (MlflowException, OSError):
        return None
