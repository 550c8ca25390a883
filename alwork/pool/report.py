"""``alwork status``: one row per round, read from the rounds and metrics tables only.

Labeled counts and the pool's mean MI are stored on each round when it is labeled and
selected, so the table costs the same at a thousand frames as at a million.
"""

from __future__ import annotations

import pandas as pd
from sqlalchemy import select
from sqlalchemy.orm import Session

from alwork.pool.schema import Metric, Round
from alwork.pool.store import get_experiment

# Display labels of the stored metric names (alwork.eval.run.HEADLINE_METRICS), for this table only.
STATUS_METRICS: dict[str, str] = {"f1@0.5": "F1@0.5", "f1@0.7": "F1@0.7", "ap": "AP"}

BASE_COLUMNS = [
    "round", "strategy", "status", "frames", "boxes", "+frames", "+boxes", "pool MI",
]  # fmt: skip


def status_table(
    s: Session, experiment: str, metrics: dict[str, str] | None = None
) -> pd.DataFrame:
    """The experiment's rounds: labeled frames and boxes (cumulative and this round's),
    the pool's mean MI as scored that round, and per test split the ``metrics`` columns
    (``'<split> F1@0.5'``, ...; NaN where a round has no such metric yet)."""
    metrics = STATUS_METRICS if metrics is None else metrics
    exp = get_experiment(s, experiment)
    rounds = s.execute(
        select(
            Round.id, Round.round_index, Round.strategy, Round.status, Round.frames_labeled,
            Round.boxes_labeled, Round.frames_acquired, Round.boxes_acquired, Round.pool_mi_mean,
        )
        .where(Round.experiment_id == exp.id)
        .order_by(Round.round_index)
    ).all()
    values = s.execute(
        select(Metric.round_id, Metric.split, Metric.name, Metric.value)
        .join(Round, Round.id == Metric.round_id)
        .where(Round.experiment_id == exp.id, Metric.name.in_(list(metrics)))
    ).all()
    table = pd.DataFrame(rounds, columns=["id", *BASE_COLUMNS])
    if values:
        m = pd.DataFrame(values, columns=["id", "split", "name", "value"])
        m["column"] = m["split"] + " " + m["name"].map(metrics)
        wide = m.pivot_table(index="id", columns="column", values="value", aggfunc="first")
        order = [
            f"{split} {label}" for split in sorted(m["split"].unique()) for label in metrics.values()
        ]
        wide = wide.reindex(columns=[c for c in order if c in wide.columns])
        table = table.merge(wide, left_on="id", right_index=True, how="left")
    return table.drop(columns="id").reset_index(drop=True)
