"""The database side of selection: ranked SQL for single-score strategies, and loading
the candidates (scores, features) that the other strategies take as arrays."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
from sqlalchemy import Select, exists, func, select
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.pool.schema import Feature, Frame, Round, Score
from alwork.acquire.candidates import Candidates
from alwork.acquire.ranking import fill_budget
from alwork.acquire.strategies import Strategy
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.acquire.budget import Budget


def pool_mi_mean(session: Session, round_id: int) -> float | None:
    value = session.execute(select(func.avg(Score.mi)).where(Score.round_id == round_id)).scalar()
    return None if value is None else float(value)


def ranked_pool_query(round_id: int, column: str) -> Select[tuple[int, float]]:
    """``SELECT frame_id, <column>`` of the round's pool frames, best first (ties: frame id).

    Driven by the ``(round_id, <column> DESC, frame_id)`` index alone: pool membership is a
    per-row primary-key probe (EXISTS), so with a LIMIT the scan stops after the rows it
    returns (plus any already labeled), however large the pool.
    """
    col = Score.__table__.c[column]
    in_pool = exists().where(Frame.id == Score.frame_id, Frame.split == "pool")
    return (
        select(Score.frame_id, col)
        .where(Score.round_id == round_id, in_pool)
        .order_by(col.desc(), Score.frame_id)
    )


def select_by_column_sql(
    session: Session, round_id: int, column: str, budget: Budget, yield_per: int = 1000
) -> list[tuple[int, float]]:
    """The budget's worth of pool frames by stored ``column`` descending, ties by frame id.

    One indexed ``ORDER BY <column> DESC, frame_id LIMIT ...`` over the round's scores; a
    box budget streams the ranked rows only as far as it needs them. Equals the pure
    strategy on the same scores. Returns ``[(frame_id, score)]`` in rank order.
    """
    if column not in SCORE_COLUMNS:
        raise ValueError(f"not a score column: {column!r}")
    col = Score.__table__.c[column]
    missing = session.execute(
        select(func.count()).where(Score.round_id == round_id, col.is_(None))
    ).scalar_one()
    if missing:
        raise AlworkError(
            f"{missing} pool frames have no {column!r} score this round; the model may not "
            "produce it (choose another strategy)"
        )
    ranked = ranked_pool_query(round_id, column)
    if budget.unit == "frames":
        rows = session.execute(ranked.limit(budget.amount)).all()
        return [(int(f), float(v)) for f, v in rows]
    n_boxes = select(Frame.n_boxes).where(Frame.id == Score.frame_id).scalar_subquery()
    q = ranked.add_columns(n_boxes)
    # A lower bound of the smallest candidate (every pool frame, scored or not), read
    # from the (experiment_id, split, n_boxes) index: stop once nothing can fit.
    experiment_id = select(Round.experiment_id).where(Round.id == round_id).scalar_subquery()
    smallest = session.execute(
        select(func.min(Frame.n_boxes)).where(Frame.experiment_id == experiment_id, Frame.split == "pool")
    ).scalar()
    taken: list[tuple[int, float]] = []
    stream = session.execute(q.execution_options(yield_per=yield_per))

    def costs() -> Iterator[int]:
        for f, v, nb in stream:
            taken.append((int(f), float(v)))
            yield int(budget.costs(np.array([-1 if nb is None else int(nb)]))[0])

    # Costs grow with the box count, so the smallest frame's cost bounds every frame's.
    min_cost = int(budget.costs(np.array([int(smallest or 0)]))[0])
    chosen = fill_budget(costs(), budget, min_cost=min_cost)
    stream.close()
    return [taken[i] for i in chosen]


def load_candidates(session: Session, rnd: Round, strategy: Strategy) -> Candidates:
    """The round's scored pool frames with the columns (and features) ``strategy`` reads,
    each frame's drive (``frames.drive_id``; NULL: its own drive), and the labeled
    frames' drives."""
    cols = [Score.__table__.c[c] for c in strategy.needs]  # n_detections too (the count rule)
    rows = session.execute(
        select(Score.frame_id, Frame.n_boxes, Frame.drive_id, *cols)
        .join(Frame, Frame.id == Score.frame_id)
        .where(Score.round_id == rnd.id, Frame.split == "pool")
        .order_by(Score.frame_id)
    ).all()
    fid = np.array([r[0] for r in rows], dtype=np.int64)
    n_boxes = np.array([-1 if r[1] is None else r[1] for r in rows], dtype=np.int64)
    scores = {
        name: np.array([np.nan if r[3 + j] is None else r[3 + j] for r in rows], dtype=np.float64)
        for j, name in enumerate(strategy.needs)
    }
    features = labeled = None
    if strategy.needs_features:
        vecs = feature_vectors(session, rnd.id, Frame.experiment_id == rnd.experiment_id, Frame.split == "pool")
        if len(vecs) != len(fid):
            raise AlworkError(
                f"strategy {strategy.name!r} needs pooled backbone features, and "
                f"{len(fid) - len(vecs)} pool frames have none this round"
            )
        features = np.stack([vecs[int(f)] for f in fid]) if len(fid) else None
        lab = feature_vectors(session, rnd.id, Frame.experiment_id == rnd.experiment_id, Frame.split == "labeled")
        labeled = np.stack([lab[k] for k in sorted(lab)]) if lab else None
    drive = [r[2] for r in rows]
    labeled_drive = session.execute(
        select(Frame.drive_id).where(Frame.experiment_id == rnd.experiment_id, Frame.split == "labeled")
    ).scalars().all()
    return Candidates.build(fid, n_boxes, scores, features, labeled, drive=drive,
                            labeled_drive=labeled_drive)


def feature_vectors(session: Session, round_id: int, *where: Any) -> dict[int, np.ndarray]:
    """Frame id -> ``[D]`` float64 pooled feature stored by round ``round_id``, for the
    frames matching the SQL conditions ``where`` (on :class:`Frame`)."""
    rows = session.execute(
        select(Feature.frame_id, Feature.vector)
        .join(Frame, Frame.id == Feature.frame_id)
        .where(Feature.round_id == round_id, *where)
    ).all()
    return {int(f): np.frombuffer(v, dtype="<f4").astype(np.float64) for f, v in rows}
