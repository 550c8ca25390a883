"""Schema 4: the strategy's frame score moves from ``scores.score`` to ``frame_scores``.

The select step of an array-path strategy wrote its score of every pool candidate into
the wide ``scores`` table, an UPDATE that rewrote each row and its entries in every
index (2-3 s for 100,000 frames on PostgreSQL). ``frame_scores`` holds one row per
round instead: the candidates' frame ids (int64 little endian, ascending) and their
scores (float64 little endian, aligned) as two blobs, one single-row insert
(``alwork.pool.schema.pack_frame_scores``).

The upgrade copies, round by round, every non-NULL ``scores.score`` as it was, those of
old heuristic rounds included (their scoring wrote the heuristic's value there, which
today's SQL top-k path no longer stores anywhere but in the heuristic's column); a frame
whose ``scores.score`` is NULL is left out of its round's blobs. The downgrade writes
every stored score back (NaN as NULL, as schema 3 stored it).

Revision ID: 0004_frame_scores
Revises: 0003_frame_drives
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import sqlalchemy as sa
from alembic import op

from alwork.pool.migrations.marker import set_marker
# Schema 4's blob layout; a later schema that changes it must copy these two here first,
# so that this revision keeps writing and reading schema 4's bytes.
from alwork.pool.schema import pack_frame_scores, unpack_frame_scores

revision = "0004_frame_scores"
down_revision = "0003_frame_drives"
branch_labels = None
depends_on = None
schema_version = 4

# The heuristics whose top-k index ``ix_scores_round_<name>`` scores has (schema 1 on).
SCORE_COLUMNS = ("se", "mi", "tv", "aleatoric", "softmax_entropy")

# The tables as this revision knows them (not the models, which may move on).
FRAME_SCORES = sa.table(
    "frame_scores",
    sa.column("round_id", sa.Integer),
    sa.column("frame_ids", sa.LargeBinary),
    sa.column("scores", sa.LargeBinary),
)
SCORES = sa.table(
    "scores",
    sa.column("round_id", sa.Integer),
    sa.column("frame_id", sa.Integer),
    sa.column("score", sa.Float(53)),
)


def _restore_top_k_indexes() -> None:
    """SQLite: build the rebuilt ``scores`` table's top-k indexes again, with their DESC.

    Batch mode copies the indexes it reflects, and SQLite's reflection drops the sort
    order: ``(round_id, mi, frame_id)`` cannot serve ``ORDER BY mi DESC, frame_id``, so
    every SQL top-k would sort the whole round instead of scanning k index entries.
    """
    for name in SCORE_COLUMNS:
        index = f"ix_scores_round_{name}"
        op.drop_index(index, "scores")
        op.create_index(index, "scores", ["round_id", sa.text(f"{name} DESC"), "frame_id"])


def _schema_3_frame_scores(conn: sa.Connection) -> Iterator[tuple[int, list[int], list[float]]]:
    """``(round_id, frame_ids [F], scores [F])`` of each round with a non-NULL
    ``scores.score``, frame ids ascending: one round in memory at a time, read through
    the ``(round_id, frame_id)`` primary key."""
    rounds = conn.execute(
        sa.select(SCORES.c.round_id).distinct().where(SCORES.c.score.is_not(None)).order_by(SCORES.c.round_id)
    ).scalars().all()
    for round_id in rounds:
        rows = conn.execute(
            sa.select(SCORES.c.frame_id, SCORES.c.score)
            .where(SCORES.c.round_id == round_id, SCORES.c.score.is_not(None))
            .order_by(SCORES.c.frame_id)
        ).all()
        yield int(round_id), [int(f) for f, _ in rows], [float(v) for _, v in rows]


def _copy_to_frame_scores(conn: sa.Connection) -> None:
    """One ``frame_scores`` row per round from schema 3's ``scores.score``."""
    for round_id, frame_ids, scores in _schema_3_frame_scores(conn):
        frame_ids_blob, scores_blob = pack_frame_scores(frame_ids, scores)
        conn.execute(sa.insert(FRAME_SCORES).values(round_id=round_id, frame_ids=frame_ids_blob, scores=scores_blob))


def _copy_back_to_scores(conn: sa.Connection) -> None:
    """``scores.score`` of every frame in a ``frame_scores`` row (NaN and infinities as
    NULL, as schema 3 stored them); the column is new, so the others stay NULL."""
    update = (
        sa.update(SCORES)
        .where(SCORES.c.round_id == sa.bindparam("b_round"), SCORES.c.frame_id == sa.bindparam("b_frame"))
        .values(score=sa.bindparam("b_score"))
    )
    for round_id, frame_ids_blob, scores_blob in conn.execute(
        sa.select(FRAME_SCORES.c.round_id, FRAME_SCORES.c.frame_ids, FRAME_SCORES.c.scores)
    ).all():
        frame_ids, scores = unpack_frame_scores(frame_ids_blob, scores_blob)
        rows = [
            {"b_round": int(round_id), "b_frame": int(f), "b_score": float(v) if math.isfinite(v) else None}
            for f, v in zip(frame_ids.tolist(), scores.tolist())
        ]
        if rows:  # an executemany: one statement per row, fine for a rare downgrade
            conn.execute(update, rows)


def upgrade() -> None:
    op.create_table(
        "frame_scores",
        sa.Column("round_id", sa.Integer, sa.ForeignKey("rounds.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("frame_ids", sa.LargeBinary, nullable=False),
        sa.Column("scores", sa.LargeBinary, nullable=False),
    )
    _copy_to_frame_scores(op.get_bind())
    # Dropping a column rebuilds the table on SQLite (batch mode; alwork.pool.migrate
    # turns foreign keys off around it, so the copy does not cascade); PostgreSQL ALTERs.
    with op.batch_alter_table("scores") as batch:
        batch.drop_column("score")
    if op.get_bind().dialect.name == "sqlite":
        _restore_top_k_indexes()
    set_marker(schema_version)


def downgrade() -> None:
    # Adding a column is a plain ALTER on both backends: the indexes stay as they are.
    with op.batch_alter_table("scores") as batch:
        batch.add_column(sa.Column("score", sa.Float(53)))
    _copy_back_to_scores(op.get_bind())
    op.drop_table("frame_scores")
    set_marker(schema_version - 1)
