"""Experiments, their frames and rounds: creating them, bulk-adding frames, reading them back.

Every function works in the caller's :class:`~sqlalchemy.orm.Session`: the caller (a
round step, a command) opens the transaction (:func:`alwork.pool.db.transaction`) and
decides what commits together.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import pandas as pd
from sqlalchemy import ColumnElement, func, insert, or_, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.names import check_name
from alwork.fileio import read_error, sha256_file
from alwork.pool.schema import TRAIN_SPLITS, Experiment, Frame, Round, is_test_split, utcnow

FRAME_FIELDS = ("key", "path", "source", "domain", "split", "n_boxes", "label_path", "drive_id", "scenario")


class FrameRef(NamedTuple):
    """What a backend needs to know about a frame (read from the ``frames`` table).

    A named tuple rather than a dataclass: a pool of a million frames is built from rows
    in well under a second.
    """

    id: int
    key: str
    path: str
    source: str
    domain: str
    split: str
    n_boxes: int | None
    label_path: str | None
    # The round that labeled it (0: the initial labeled set); None while unlabeled.
    labeled_round: int | None = None

    @classmethod
    def from_row(cls, row: Any) -> FrameRef:
        """From a row of :data:`FRAME_REF_COLUMNS` (or anything with those attributes)."""
        return cls(row.id, row.key, row.path, row.source, row.domain, row.split, row.n_boxes,
                   row.label_path, row.labeled_round)


def check_split(split: str) -> str:
    if split in TRAIN_SPLITS or is_test_split(split):
        return split
    raise AlworkError(f"split {split!r} is not 'labeled', 'pool' or a test split ('test_<name>')")


def create_experiment(session: Session, name: str, seed: int, config: Mapping[str, Any]) -> int:
    """Insert a new experiment in the caller's transaction; returns its id. A taken name
    is an error (the caller's transaction then rolls back)."""
    check_name(name)
    exp = Experiment(name=name, seed=int(seed), config=dict(config), created=utcnow())
    session.add(exp)
    try:
        session.flush()
    except IntegrityError:
        raise AlworkError(f"experiment {name!r} already exists") from None
    return exp.id


def get_experiment(session: Session, name: str) -> Experiment:
    """The experiment called ``name``; an unknown name lists the known ones, a name that
    is no plain name (:func:`alwork.names.check_name`) is refused as such."""
    check_name(name)
    exp = session.execute(select(Experiment).where(Experiment.name == name)).scalar_one_or_none()
    if exp is None:
        known = session.execute(select(Experiment.name).order_by(Experiment.name)).scalars().all()
        listing = ", ".join(known) if known else "none yet; run `alwork init`"
        raise AlworkError(f"unknown experiment {name!r} (known: {listing})")
    return exp


def add_frames(
    session: Session,
    experiment: str,
    frames: pd.DataFrame | Iterable[Mapping[str, Any]],
    chunk_size: int = 20_000,
) -> int:
    """Bulk-insert frames (Core executemany); returns how many were added.

    Each frame is a mapping (or DataFrame row) with ``key``, ``path``, ``source``,
    ``domain``, ``split`` and optionally ``n_boxes``, ``label_path``, ``drive_id`` (the
    drive or sequence it was recorded in, at most 64 characters; None: its own drive) and
    ``scenario`` (at most 64 characters). Frames in split
    'labeled' form the initial labeled set and may only be added before round 0; pool and
    test frames may be added at any time. The frames go in the caller's transaction: all of
    them, or none when it rolls back (a refused frame raises before any is inserted).
    """
    rows = frames.to_dict("records") if isinstance(frames, pd.DataFrame) else list(frames)
    exp = get_experiment(session, experiment)
    has_rounds = session.execute(
        select(func.count()).select_from(Round).where(Round.experiment_id == exp.id)
    ).scalar_one()
    batch: list[dict[str, Any]] = []
    keys: set[str] = set()
    for i, row in enumerate(rows):
        unknown = sorted(set(row) - set(FRAME_FIELDS))
        if unknown:
            raise AlworkError(f"frame {i}: unknown field {unknown[0]!r} (known: {', '.join(FRAME_FIELDS)})")
        missing = [k for k in ("key", "path", "source", "domain", "split") if row.get(k) is None]
        if missing:
            raise AlworkError(f"frame {i}: missing field {missing[0]!r}")
        split = check_split(str(row["split"]))
        key = str(row["key"])
        if key in keys:
            raise AlworkError(f"frame key {key!r} appears twice")
        keys.add(key)
        if split == "labeled" and has_rounds:
            raise AlworkError(
                f"frame {key!r}: labeled frames can only be added before round 0 "
                "(later frames join the pool and are labeled by rounds)"
            )
        n_boxes = row.get("n_boxes")
        if n_boxes is not None and pd.isna(n_boxes):
            n_boxes = None
        if n_boxes is not None and int(n_boxes) < 0:
            raise AlworkError(f"frame {key!r}: n_boxes must be >= 0, got {n_boxes}")
        label_path = row.get("label_path")
        tags = {f: _optional_text(row.get(f), key, f) for f in ("drive_id", "scenario")}
        batch.append(
            {
                "experiment_id": exp.id,
                "key": key,
                "path": str(row["path"]),
                "label_path": None if label_path is None or pd.isna(label_path) else str(label_path),
                "source": str(row["source"]),
                "domain": str(row["domain"]),
                "split": split,
                "n_boxes": None if n_boxes is None else int(n_boxes),
                "labeled_round": 0 if split == "labeled" else None,
                **tags,
            }
        )
    try:
        for start in range(0, len(batch), chunk_size):
            session.execute(insert(Frame.__table__), batch[start : start + chunk_size])
    except IntegrityError:
        raise AlworkError(
            f"experiment {experiment!r} already has a frame with one of these keys"
        ) from None
    return len(batch)


def _optional_text(value: Any, key: str, name: str) -> str | None:
    """A nullable String(64) frame field as stored (None / NaN: NULL)."""
    if value is None or (isinstance(value, float) and pd.isna(value)):
        return None
    text = str(value)
    if not text or len(text) > 64:
        raise AlworkError(f"frame {key!r}: {name} must be 1 to 64 characters, got {text!r}")
    return text


# Plain columns, not ORM entities: building a million Frame objects would cost seconds.
FRAME_REF_COLUMNS = (
    Frame.id, Frame.key, Frame.path, Frame.source, Frame.domain, Frame.split, Frame.n_boxes,
    Frame.label_path, Frame.labeled_round,
)


def frame_refs(session: Session, experiment_id: int, split: str, ids: Sequence[int] | None = None) -> list[FrameRef]:
    """Frames of one split, ordered by id (optionally only ``ids``)."""
    q = select(*FRAME_REF_COLUMNS).where(Frame.experiment_id == experiment_id, Frame.split == split)
    if ids is not None:
        q = q.where(Frame.id.in_(list(ids)))
    return [FrameRef.from_row(f) for f in session.execute(q.order_by(Frame.id))]


def in_pool_at(round_index: int) -> ColumnElement[bool]:
    """SQL condition: the frame was in the unlabeled pool when round ``round_index``
    scored it (still unlabeled, or labeled by that round or a later one). Acquisition
    moves a frame to split 'labeled', so ``split == 'pool'`` alone forgets past pools."""
    return or_(Frame.split == "pool", Frame.labeled_round >= round_index)


def pool_size_at(session: Session, experiment: str, round_index: int) -> int:
    """How many frames the pool held when round ``round_index`` scored it."""
    exp = get_experiment(session, experiment)
    return int(session.scalar(select(func.count()).select_from(Frame).where(
        Frame.experiment_id == exp.id, in_pool_at(round_index))))


def eval_splits(session: Session, experiment_id: int) -> list[str]:
    """The experiment's test splits, sorted ('test_highway', 'test_urban', ...)."""
    splits = session.execute(
        select(Frame.split).where(Frame.experiment_id == experiment_id).distinct()
    ).scalars()
    return sorted(s for s in splits if is_test_split(s))


def split_counts(session: Session, experiment: str) -> pd.DataFrame:
    """Frames and known boxes per split: columns ``split, frames, boxes``."""
    exp = get_experiment(session, experiment)
    rows = session.execute(
        select(Frame.split, func.count(), func.coalesce(func.sum(Frame.n_boxes), 0))
        .where(Frame.experiment_id == exp.id)
        .group_by(Frame.split)
        .order_by(Frame.split)
    ).all()
    return pd.DataFrame(rows, columns=["split", "frames", "boxes"])


# -- rounds ---------------------------------------------------------------------------


def verify_checkpoint(rnd: Round) -> Path:
    """The round's checkpoint path, after checking the file is there and unchanged."""
    if not rnd.checkpoint_path or not rnd.checkpoint_sha256:
        raise AlworkError(f"round {rnd.round_index} has no checkpoint stored")
    path = Path(rnd.checkpoint_path)
    if not path.is_file():
        raise AlworkError(f"checkpoint {path} of round {rnd.round_index} is missing")
    try:
        digest = sha256_file(path)
    except OSError as exc:
        raise read_error(exc, f"the checkpoint of round {rnd.round_index}", path) from None
    if digest != rnd.checkpoint_sha256:
        raise AlworkError(
            f"checkpoint {path} of round {rnd.round_index} has changed since it was stored "
            f"(sha256 {digest[:12]}... != {rnd.checkpoint_sha256[:12]}...)"
        )
    return path


def latest_round(session: Session, experiment_id: int) -> Round | None:
    return session.execute(
        select(Round)
        .where(Round.experiment_id == experiment_id)
        .order_by(Round.round_index.desc())
        .limit(1)
    ).scalar_one_or_none()


def get_round(session: Session, experiment: Experiment, round_index: int) -> Round:
    rnd = session.execute(
        select(Round).where(Round.experiment_id == experiment.id, Round.round_index == round_index)
    ).scalar_one_or_none()
    if rnd is None:
        last = latest_round(session, experiment.id)
        have = f"rounds 0..{last.round_index}" if last else "no rounds yet"
        raise AlworkError(f"experiment {experiment.name!r} has no round {round_index} ({have})")
    return rnd


def json_value(value: Any) -> Any:
    """A JSON column's value as stored: text is decoded (a backend without a JSON type, or
    SQLite read without SQLAlchemy's type, hands it back as a string)."""
    return json.loads(value) if isinstance(value, str) else value
