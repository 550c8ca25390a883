"""The pool database's tables (SQLAlchemy 2.0 typed ORM).

One experiment owns its frames, rounds and lock; a round owns its scores, frame scores,
features, queries, acquisitions, metrics and per-frame test results. The tables keep to
portable types (no SQLite-only SQL), so the same schema runs on SQLite and PostgreSQL.

Invariants the round engine keeps (and the crash tests check with plain SQL):

- every frame with ``split = 'labeled'`` has exactly one acquisition row, in the round
  whose ``round_index`` equals the frame's ``labeled_round`` (round 0 records the initial
  labeled set);
- ``acquisitions`` is unique per (round, frame) and per (experiment, frame), so a frame
  can never be labeled twice, whatever the engine does;
- a round's ``frames_labeled`` / ``boxes_labeled`` are the size of the labeled set after
  that round, written in the same transaction that labels its frames.

Bump :data:`SCHEMA_VERSION` with every change to these tables (``db.open_db`` refuses a
database from a newer alwork).
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Index,
    LargeBinary,
    String,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from alwork.uncertainty.score_columns import SCORE_COLUMNS

# The tables' version; alwork.pool.migrate lists what each revision up to it adds.
SCHEMA_VERSION = 6

# Round statuses in the order a round passes through them. A round whose labels come
# from people stops in 'awaiting_labels' between 'selected' and 'labeled'; round 0 (the
# initial labeled set) is created directly in 'labeled'.
ROUND_STATUSES = (
    "scoring",
    "selected",
    "awaiting_labels",
    "labeled",
    "trained",
    "evaluated",
    "done",
)

# Where a round's training starts: round 0's (highway) weights, the previous round's, or
# the seeded initialisation.
INIT_POLICIES = ("round0", "previous", "scratch")

# Splits a frame can be in; any other split must start with 'test' (a test set).
TRAIN_SPLITS = ("labeled", "pool")


def is_test_split(split: str) -> bool:
    """True for 'test', 'test_highway', 'test_urban', 'test_<anything>'."""
    return split == "test" or split.startswith("test_")


def utcnow() -> datetime:
    """The current time, timezone-aware UTC (what every timestamp column stores)."""
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp stored as naive UTC and read back timezone-aware.

    SQLite has no timezone type; storing UTC everywhere and attaching the zone on read
    keeps comparisons (the stale-lock rule) right on both backends.
    """

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column; use schema.utcnow()")
        return value.astimezone(timezone.utc).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value


class Base(DeclarativeBase):
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSON, float: Float(53)}


class SchemaInfo(Base):
    """One row: the schema version the database was written with."""

    __tablename__ = "alwork_schema"

    id: Mapped[int] = mapped_column(primary_key=True)
    version: Mapped[int]
    alwork_version: Mapped[str] = mapped_column(String(32))
    created: Mapped[datetime]


class Experiment(Base):
    __tablename__ = "experiments"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    seed: Mapped[int] = mapped_column(BigInteger)
    # The full resolved config, so a round can be reproduced from the database alone.
    config: Mapped[dict[str, Any]]
    created: Mapped[datetime]


class Frame(Base):
    """A LiDAR frame of one experiment: labeled, in the unlabeled pool, or held out."""

    __tablename__ = "frames"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(String(200))  # e.g. KITTI frame id '000123'
    path: Mapped[str] = mapped_column(String(1000))  # the point cloud file
    label_path: Mapped[str | None] = mapped_column(String(1000))  # KITTI label file, if known
    source: Mapped[str] = mapped_column(String(200))  # 'sim', a data set root, ...
    domain: Mapped[str] = mapped_column(String(64))  # 'highway', 'urban', ...
    split: Mapped[str] = mapped_column(String(64))  # 'labeled' | 'pool' | 'test*'
    # Boxes a labeler draws in this frame; None when unknown until people label it.
    n_boxes: Mapped[int | None]
    labeled_round: Mapped[int | None]  # round index that labeled it (0 = initial set)
    # The recording (drive / KITTI sequence) the frame belongs to; NULL for an i.i.d.
    # frame, which is its own drive.
    drive_id: Mapped[str | None] = mapped_column(String(64))
    # The simulated scenario type ('urban_street', 'parking_lot', ...); NULL if unknown.
    scenario: Mapped[str | None] = mapped_column(String(64))
    # sha256 of ``label_path`` where alwork holds the file (a copy of people's labels,
    # verified before every training); NULL where the data set's own file is read.
    label_sha256: Mapped[str | None] = mapped_column(String(64))

    __table_args__ = (
        UniqueConstraint("experiment_id", "key", name="uq_frames_experiment_key"),
        # Covers the pool size / box sums of status and the box-budget minimum.
        Index("ix_frames_experiment_split", "experiment_id", "split", "n_boxes"),
        # Keyset pages of one split in id order (scoring a pool in chunks): a range scan
        # that stops at the page's LIMIT instead of sorting the whole split per page.
        Index("ix_frames_experiment_split_id", "experiment_id", "split", "id"),
    )


class Round(Base):
    __tablename__ = "rounds"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    round_index: Mapped[int]
    strategy: Mapped[str] = mapped_column(String(64))  # 'initial' for round 0
    status: Mapped[str] = mapped_column(String(32))
    budget_unit: Mapped[str | None] = mapped_column(String(16))  # 'frames' | 'boxes'
    budget: Mapped[int | None]
    label_source: Mapped[str] = mapped_column(String(16))  # 'oracle' | 'people'
    finetune: Mapped[bool]  # training starts from a checkpoint (init != 'scratch')
    # The weights training starts from: 'round0' | 'previous' | 'scratch' (INIT_POLICIES).
    init: Mapped[str | None] = mapped_column(String(16))
    train_steps: Mapped[int | None]  # optimiser steps the round's training took
    strategy_options: Mapped[dict[str, Any]]
    pool_size: Mapped[int | None]  # unlabeled frames when the round began
    pool_mi_mean: Mapped[float | None]  # mean MI over the pool as scored this round
    frames_acquired: Mapped[int] = mapped_column(default=0)
    boxes_acquired: Mapped[int] = mapped_column(default=0)
    frames_labeled: Mapped[int] = mapped_column(default=0)  # labeled set size after it
    boxes_labeled: Mapped[int] = mapped_column(default=0)
    checkpoint_path: Mapped[str | None] = mapped_column(String(1000))
    checkpoint_sha256: Mapped[str | None] = mapped_column(String(64))
    timings: Mapped[dict[str, Any]]  # stage -> seconds
    started: Mapped[datetime]
    finished: Mapped[datetime | None]

    __table_args__ = (
        UniqueConstraint("experiment_id", "round_index", name="uq_rounds_experiment_index"),
    )


class Score(Base):
    """Every heuristic's score of one pool frame in one round (the model of round - 1).

    The strategy's own frame score is not here but in :class:`FrameScore`: it is written
    once per selection, and an UPDATE of this wide, seven-index table would rewrite every
    row and every index entry of the pool.
    """

    __tablename__ = "scores"

    round_id: Mapped[int] = mapped_column(
        ForeignKey("rounds.id", ondelete="CASCADE"), primary_key=True
    )
    frame_id: Mapped[int] = mapped_column(
        ForeignKey("frames.id", ondelete="CASCADE"), primary_key=True
    )
    # NULL where the model cannot produce a score (e.g. no aleatoric head).
    se: Mapped[float | None]
    mi: Mapped[float | None]
    tv: Mapped[float | None]
    aleatoric: Mapped[float | None]
    softmax_entropy: Mapped[float | None]
    n_detections: Mapped[int]
    # Schema 5, after n_detections where its migration appends them.
    miss_mass: Mapped[float | None]
    ens_mi: Mapped[float | None]  # NULL: one detector with one head (no ensemble)
    ens_entropy: Mapped[float | None]
    mi_fused: Mapped[float | None]  # NULL: scored with proposal-aligned fusion


# Top-k by any heuristic is one index range scan: ORDER BY <col> DESC, frame_id LIMIT k.
for _col in SCORE_COLUMNS:
    Index(
        f"ix_scores_round_{_col}",
        Score.__table__.c.round_id,
        Score.__table__.c[_col].desc(),
        Score.__table__.c.frame_id,
    )


class FrameScore(Base):
    """The value the round's strategy ranked each candidate by: one row per array-path
    round, the candidates' frame ids and scores as two blobs.

    ``frame_ids``: int64 little endian, ``[F]``, the candidates' frame ids ascending;
    ``scores``: float64 little endian, ``[F]``, aligned with ``frame_ids``, NaN kept as NaN
    (:func:`pack_frame_scores` / :func:`unpack_frame_scores` write and read them). Written
    by the select step of an array-path selection (random, coreset, mi_tv, mi_diverse, any
    strategy with a per-drive cap) in the transaction that stores its queries. The SQL
    top-k path (a heuristic column, no drive cap) writes none: the column of
    :class:`Score` is itself that value.

    Why blobs, as :class:`Feature` stores vectors: every frame score of an array-path
    selection is a function of what the database already stores (heuristic columns,
    features, seed, round), and nobody reads it row by row. A row per candidate pays an
    index entry and two foreign-key checks per candidate: 1.5 s to insert 99,000 on
    PostgreSQL, two thirds of it those checks (0.5 s without them; a loaded 2-core
    machine), in a select of 2.0-2.4 s against a goal of well under a second.
    One row is one single-row INSERT on both backends.
    """

    __tablename__ = "frame_scores"

    round_id: Mapped[int] = mapped_column(
        ForeignKey("rounds.id", ondelete="CASCADE"), primary_key=True
    )
    frame_ids: Mapped[bytes] = mapped_column(LargeBinary)  # int64 LE [F], ascending
    scores: Mapped[bytes] = mapped_column(LargeBinary)  # float64 LE [F], NaN as NaN


# The byte layout of FrameScore's blobs (a change needs a migration revision).
FRAME_ID_DTYPE = np.dtype("<i8")
FRAME_SCORE_DTYPE = np.dtype("<f8")


def pack_frame_scores(frame_ids: ArrayLike, scores: ArrayLike) -> tuple[bytes, bytes]:
    """``(frame_ids_blob, scores_blob)`` of :class:`FrameScore` for candidates
    ``frame_ids [F]`` (integers) scored ``scores [F]`` (floats, NaN allowed).

    The pairs are sorted by frame id; ``frame_ids_blob`` is int64 little endian and
    ``scores_blob`` float64 little endian, 8 * F bytes each, NaN and infinities kept.

    Raises ValueError: not two 1-D arrays of one length, frame ids not integers, or one
    given twice.
    """
    ids = np.asarray(frame_ids)
    values = np.asarray(scores, dtype=np.float64)
    if ids.ndim != 1 or values.shape != ids.shape:
        raise ValueError(f"frame scores: frame_ids {ids.shape} and scores {values.shape} must be [F] and [F]")
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"frame scores: frame ids must be integers, not {ids.dtype}")
    ids = ids.astype(np.int64)
    order = np.argsort(ids, kind="stable")
    ids, values = ids[order], values[order]
    if ids.size > 1 and not (np.diff(ids) > 0).all():
        raise ValueError("frame scores: a frame id is given twice")
    return ids.astype(FRAME_ID_DTYPE).tobytes(), values.astype(FRAME_SCORE_DTYPE).tobytes()


def unpack_frame_scores(frame_ids_blob: bytes, scores_blob: bytes) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`pack_frame_scores`: ``(frame_ids [F] int64, scores [F]
    float64)`` in native byte order, frame ids ascending, NaN where it was stored.

    Raises ValueError: a blob not a whole number of 8-byte values, or the two of
    different lengths.
    """
    ids = np.frombuffer(frame_ids_blob, dtype=FRAME_ID_DTYPE)
    values = np.frombuffer(scores_blob, dtype=FRAME_SCORE_DTYPE)
    if ids.shape != values.shape:
        raise ValueError(f"frame scores: {ids.size} frame ids but {values.size} scores")
    return ids.astype(np.int64), values.astype(np.float64)


class Feature(Base):
    """A pooled backbone feature vector (float32, little endian) for diversity strategies."""

    __tablename__ = "features"

    round_id: Mapped[int] = mapped_column(
        ForeignKey("rounds.id", ondelete="CASCADE"), primary_key=True
    )
    frame_id: Mapped[int] = mapped_column(
        ForeignKey("frames.id", ondelete="CASCADE"), primary_key=True
    )
    dim: Mapped[int]
    vector: Mapped[bytes] = mapped_column(LargeBinary)


class Query(Base):
    """The frames a round selected, in rank order, before they are labeled."""

    __tablename__ = "queries"

    round_id: Mapped[int] = mapped_column(
        ForeignKey("rounds.id", ondelete="CASCADE"), primary_key=True
    )
    frame_id: Mapped[int] = mapped_column(
        ForeignKey("frames.id", ondelete="CASCADE"), primary_key=True
    )
    rank: Mapped[int]  # 1 = chosen first
    score: Mapped[float | None]  # the score it was chosen with

    __table_args__ = (UniqueConstraint("round_id", "rank", name="uq_queries_round_rank"),)


class Acquisition(Base):
    """A frame labeled in a round; written in the transaction that labels the frame."""

    __tablename__ = "acquisitions"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    round_id: Mapped[int] = mapped_column(ForeignKey("rounds.id", ondelete="CASCADE"))
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"))
    rank: Mapped[int]
    score: Mapped[float | None]
    n_boxes: Mapped[int | None]
    labeled_at: Mapped[datetime]

    __table_args__ = (
        UniqueConstraint("round_id", "frame_id", name="uq_acquisitions_round_frame"),
        UniqueConstraint("experiment_id", "frame_id", name="uq_acquisitions_experiment_frame"),
        Index("ix_acquisitions_round_rank", "round_id", "rank"),
    )


class LabelFile(Base):
    """One label file people gave for a frame, as copied into the experiment's store.

    Every import and every correction adds a row, so a frame's history of labels is
    kept; the frame's ``label_path`` / ``label_sha256`` / ``n_boxes`` are its newest row's.
    """

    __tablename__ = "label_files"

    id: Mapped[int] = mapped_column(primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    frame_id: Mapped[int] = mapped_column(ForeignKey("frames.id", ondelete="CASCADE"))
    round_index: Mapped[int]  # the round that labeled the frame
    kind: Mapped[str] = mapped_column(String(16))  # 'import' | 'correction'
    source: Mapped[str] = mapped_column(String(1000))  # the file the user gave
    path: Mapped[str] = mapped_column(String(1000))  # the copy training reads
    sha256: Mapped[str] = mapped_column(String(64))
    n_boxes: Mapped[int]
    imported_at: Mapped[datetime]

    __table_args__ = (Index("ix_label_files_frame", "frame_id", "id"),)


class Metric(Base):
    __tablename__ = "metrics"

    id: Mapped[int] = mapped_column(primary_key=True)
    round_id: Mapped[int] = mapped_column(ForeignKey("rounds.id", ondelete="CASCADE"))
    split: Mapped[str] = mapped_column(String(64))
    name: Mapped[str] = mapped_column(String(64))
    value: Mapped[float]

    __table_args__ = (
        UniqueConstraint("round_id", "split", "name", name="uq_metrics_round_split_name"),
    )


class FrameResult(Base):
    """One test frame's detection counts at one 3D IoU threshold, after one round.

    Detections with probability >= the model's score threshold, matched as
    :mod:`alwork.eval.metrics` does; summing a split's rows gives its stored F1 exactly,
    and any subset of frames (a bootstrap resample) can be scored without the model.
    """

    __tablename__ = "frame_results"

    round_id: Mapped[int] = mapped_column(
        ForeignKey("rounds.id", ondelete="CASCADE"), primary_key=True
    )
    frame_id: Mapped[int] = mapped_column(
        ForeignKey("frames.id", ondelete="CASCADE"), primary_key=True
    )
    iou: Mapped[float] = mapped_column(primary_key=True)  # 3D IoU threshold, 0.5 or 0.7
    tp: Mapped[int]
    fp: Mapped[int]
    fn: Mapped[int]


class Lock(Base):
    """Who is moving an experiment forward; see ``alwork.pool.lock``."""

    __tablename__ = "locks"

    experiment_id: Mapped[int] = mapped_column(
        ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True
    )
    token: Mapped[str] = mapped_column(String(32))  # unique per holder
    pid: Mapped[int]
    host: Mapped[str] = mapped_column(String(255))
    purpose: Mapped[str] = mapped_column(String(64))
    round_index: Mapped[int | None]
    acquired: Mapped[datetime]
    heartbeat: Mapped[datetime]


ALL_TABLES = tuple(Base.metadata.sorted_tables)
