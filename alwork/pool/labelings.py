"""Labeling frames: the acquisition rows, the frames' split, the round's counters.

Used by the oracle's label step (``rounds``) and by imports of people's labels
(``labels``); always inside the caller's transaction, so a frame's acquisition and its
move to 'labeled' commit together or not at all.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

from sqlalchemy import exists, func, insert, select, update
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.pool.schema import Acquisition, Frame, Query, Round, utcnow

IN_CHUNK = 500  # ids per IN (...) list: far below every backend's parameter limit


def chunks(seq: Sequence[Any], n: int) -> Iterator[Sequence[Any]]:
    for start in range(0, len(seq), n):
        yield seq[start : start + n]


def record_labeling(session: Session, rnd: Round, frames: Sequence[tuple[int, int, float | None]]) -> None:
    """Acquire ``(frame_id, rank, score)`` and mark those frames labeled, in the caller's
    transaction. A frame that is not in the pool any more breaks the invariants: refuse."""
    now = utcnow()
    ids = [f for f, _, _ in frames]
    boxes: dict[int, int | None] = {}
    for part in chunks(ids, IN_CHUNK):
        boxes.update(
            session.execute(
                select(Frame.id, Frame.n_boxes).where(Frame.id.in_(part))
            ).all()
        )
    session.execute(
        insert(Acquisition.__table__),
        [
            dict(experiment_id=rnd.experiment_id, round_id=rnd.id, frame_id=f, rank=r,
                 score=sc, n_boxes=boxes.get(f), labeled_at=now)
            for f, r, sc in frames
        ],
    )
    changed = 0
    for part in chunks(ids, IN_CHUNK):
        changed += session.execute(
            update(Frame.__table__)
            .where(Frame.id.in_(part), Frame.split == "pool")
            .values(split="labeled", labeled_round=rnd.round_index)
        ).rowcount
    if changed != len(ids):
        raise AlworkError(
            f"round {rnd.round_index}: {len(ids) - changed} selected frames are no longer in "
            "the pool; nothing was labeled"
        )


def update_label_counts(session: Session, rnd: Round) -> None:
    acquired, acquired_boxes = session.execute(
        select(func.count(), func.coalesce(func.sum(Acquisition.n_boxes), 0)).where(
            Acquisition.round_id == rnd.id
        )
    ).one()
    labeled, labeled_boxes = session.execute(
        select(func.count(), func.coalesce(func.sum(Frame.n_boxes), 0)).where(
            Frame.experiment_id == rnd.experiment_id, Frame.split == "labeled"
        )
    ).one()
    rnd.frames_acquired, rnd.boxes_acquired = int(acquired), int(acquired_boxes)
    rnd.frames_labeled, rnd.boxes_labeled = int(labeled), int(labeled_boxes)


def pending_queries(session: Session, round_id: int) -> list[tuple[int, int, float | None]]:
    """``(frame_id, rank, score)`` of the round's queries not yet acquired, by rank."""
    acquired = exists().where(Acquisition.round_id == round_id, Acquisition.frame_id == Query.frame_id)
    return [
        (int(f), int(r), sc)
        for f, r, sc in session.execute(
            select(Query.frame_id, Query.rank, Query.score)
            .where(Query.round_id == round_id, ~acquired)
            .order_by(Query.rank)
        )
    ]
