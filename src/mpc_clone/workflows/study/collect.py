"""The study's results read back from MLflow (the same numbers the UI shows) as plain records:
what the report's sections take, so that they need neither MLflow nor Ray."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

from mpc_clone import tracking as tr

# text artifacts a report section reads, by (group, model) of the trial's key
ARTIFACTS = {("fid", "dagger"): ("study/dagger_curve.json",)}
# the closed-loop episodes of a run's evaluation: the metric, else its evaluation JSON's count
EPISODES, EVAL_JSON = "eval/episodes", "eval/policy.json"


@dataclass
class Record:
    """One finished trial: its key's parts, its run's metrics and tags, the closed-loop episodes
    its rates are counted on (None: not evaluated, or unknown), the text artifacts the report
    reads (:data:`ARTIFACTS`)."""

    key: str
    group: str
    model: str
    variant: str
    seed: int
    run_id: str
    metrics: dict[str, float] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)
    episodes: int | None = None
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
        texts = {p: t for p in ARTIFACTS.get((group, model), ()) if (t := tr.artifact_text(rid, p, uri)) is not None}
        metrics = dict(run.data.metrics)
        out[key] = Record(key, group, model, variant, seed, rid, metrics, tags, episodes(rid, metrics, uri), texts)
    return list(out.values())


def episodes(run_id: str, metrics: dict[str, float], uri: str) -> int | None:
    """The episodes of a run's closed-loop evaluation: the ``eval/episodes`` metric, or for a run
    logged without it the ``episodes`` of its ``eval/policy.json``; None for a run that was not
    evaluated (no ``eval/success*`` metric) or whose count cannot be read."""
    if EPISODES in metrics:
        return int(metrics[EPISODES])
    if not any(k.startswith("eval/success") for k in metrics):
        return None
    text = tr.artifact_text(run_id, EVAL_JSON, uri)
    try:
        n = json.loads(text).get("episodes") if text else None
    except (ValueError, AttributeError):
        return None
    return int(n) if isinstance(n, (int, float)) and n > 0 else None


def select(recs: list[Record], group: str, model: str | None = None, variant: str | None = None) -> list[Record]:
    return [
        r
        for r in recs
        if r.group == group and (model is None or r.model == model) and (variant is None or r.variant == variant)
    ]
