"""Schema 1: alwork's first tables (experiments, frames, rounds, scores, features,
queries, acquisitions, metrics, locks, and ``alwork_schema`` with its one row).

Databases written before alwork used Alembic are stamped with the revision of the
schema their ``alwork_schema.version`` names; this revision's ``upgrade`` runs only on an
empty database. The tables are written out as they were, not taken from ``schema.py``,
which describes the newest schema.

Revision ID: 0001_base
Revises: none
"""

from __future__ import annotations

from datetime import datetime, timezone

import sqlalchemy as sa
from alembic import op

from alwork import __version__

revision = "0001_base"
down_revision = None
branch_labels = None
depends_on = None
schema_version = 1

SCORE_COLUMNS = ("se", "mi", "tv", "aleatoric", "softmax_entropy")
# Every table a schema-1 database has, in the order their foreign keys allow creating them.
TABLES = ("alwork_schema", "experiments", "frames", "rounds", "scores", "features", "queries",
          "acquisitions", "metrics", "locks")


def _fk(table: str) -> sa.ForeignKey:
    return sa.ForeignKey(f"{table}.id", ondelete="CASCADE")


def _round_frame_key() -> list[sa.Column]:
    """The (round, frame) primary key of scores, features and queries."""
    return [sa.Column("round_id", sa.Integer, _fk("rounds"), primary_key=True),
            sa.Column("frame_id", sa.Integer, _fk("frames"), primary_key=True)]


def upgrade() -> None:
    double = sa.Float(53)
    info = op.create_table(
        "alwork_schema",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("alwork_version", sa.String(32), nullable=False),
        sa.Column("created", sa.DateTime, nullable=False),
    )
    # Timestamps are stored as naive UTC (schema.UTCDateTime).
    op.bulk_insert(info, [{"id": 1, "version": 1, "alwork_version": __version__,
                           "created": datetime.now(timezone.utc).replace(tzinfo=None)}])
    op.create_table(
        "experiments",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(200), nullable=False, unique=True),
        sa.Column("seed", sa.BigInteger, nullable=False),
        sa.Column("config", sa.JSON, nullable=False),
        sa.Column("created", sa.DateTime, nullable=False),
    )
    op.create_table(
        "frames",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("experiment_id", sa.Integer, _fk("experiments"), nullable=False),
        sa.Column("key", sa.String(200), nullable=False),
        sa.Column("path", sa.String(1000), nullable=False),
        sa.Column("label_path", sa.String(1000)),
        sa.Column("source", sa.String(200), nullable=False),
        sa.Column("domain", sa.String(64), nullable=False),
        sa.Column("split", sa.String(64), nullable=False),
        sa.Column("n_boxes", sa.Integer),
        sa.Column("labeled_round", sa.Integer),
        sa.UniqueConstraint("experiment_id", "key", name="uq_frames_experiment_key"),
    )
    op.create_index("ix_frames_experiment_split", "frames", ["experiment_id", "split", "n_boxes"])
    op.create_index("ix_frames_experiment_split_id", "frames", ["experiment_id", "split", "id"])
    op.create_table(
        "rounds",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("experiment_id", sa.Integer, _fk("experiments"), nullable=False),
        sa.Column("round_index", sa.Integer, nullable=False),
        sa.Column("strategy", sa.String(64), nullable=False),
        sa.Column("status", sa.String(32), nullable=False),
        sa.Column("budget_unit", sa.String(16)),
        sa.Column("budget", sa.Integer),
        sa.Column("label_source", sa.String(16), nullable=False),
        sa.Column("finetune", sa.Boolean, nullable=False),
        sa.Column("strategy_options", sa.JSON, nullable=False),
        sa.Column("pool_size", sa.Integer),
        sa.Column("pool_mi_mean", double),
        sa.Column("frames_acquired", sa.Integer, nullable=False),
        sa.Column("boxes_acquired", sa.Integer, nullable=False),
        sa.Column("frames_labeled", sa.Integer, nullable=False),
        sa.Column("boxes_labeled", sa.Integer, nullable=False),
        sa.Column("checkpoint_path", sa.String(1000)),
        sa.Column("checkpoint_sha256", sa.String(64)),
        sa.Column("timings", sa.JSON, nullable=False),
        sa.Column("started", sa.DateTime, nullable=False),
        sa.Column("finished", sa.DateTime),
        sa.UniqueConstraint("experiment_id", "round_index", name="uq_rounds_experiment_index"),
    )
    op.create_table(
        "scores",
        *_round_frame_key(),
        *(sa.Column(name, double) for name in SCORE_COLUMNS),
        sa.Column("n_detections", sa.Integer, nullable=False),
        sa.Column("score", double),
    )
    for name in SCORE_COLUMNS:
        # The top k of a round by any heuristic is one index range scan.
        op.create_index(f"ix_scores_round_{name}", "scores", ["round_id", sa.text(f"{name} DESC"), "frame_id"])
    op.create_table(
        "features",
        *_round_frame_key(),
        sa.Column("dim", sa.Integer, nullable=False),
        sa.Column("vector", sa.LargeBinary, nullable=False),
    )
    op.create_table(
        "queries",
        *_round_frame_key(),
        sa.Column("rank", sa.Integer, nullable=False),
        sa.Column("score", double),
        sa.UniqueConstraint("round_id", "rank", name="uq_queries_round_rank"),
    )
    op.create_table(
        "acquisitions",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("experiment_id", sa.Integer, _fk("experiments"), nullable=False),
        sa.Column("round_id", sa.Integer, _fk("rounds"), nullable=False),
        sa.Column("frame_id", sa.Integer, _fk("frames"), nullable=False),
        sa.Column("rank", sa.Integer, nullable=False),
        sa.Column("score", double),
        sa.Column("n_boxes", sa.Integer),
        sa.Column("labeled_at", sa.DateTime, nullable=False),
        sa.UniqueConstraint("round_id", "frame_id", name="uq_acquisitions_round_frame"),
        sa.UniqueConstraint("experiment_id", "frame_id", name="uq_acquisitions_experiment_frame"),
    )
    op.create_index("ix_acquisitions_round_rank", "acquisitions", ["round_id", "rank"])
    op.create_table(
        "metrics",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("round_id", sa.Integer, _fk("rounds"), nullable=False),
        sa.Column("split", sa.String(64), nullable=False),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("value", double, nullable=False),
        sa.UniqueConstraint("round_id", "split", "name", name="uq_metrics_round_split_name"),
    )
    op.create_table(
        "locks",
        sa.Column("experiment_id", sa.Integer, _fk("experiments"), primary_key=True),
        sa.Column("token", sa.String(32), nullable=False),
        sa.Column("pid", sa.Integer, nullable=False),
        sa.Column("host", sa.String(255), nullable=False),
        sa.Column("purpose", sa.String(64), nullable=False),
        sa.Column("round_index", sa.Integer),
        sa.Column("acquired", sa.DateTime, nullable=False),
        sa.Column("heartbeat", sa.DateTime, nullable=False),
    )


def downgrade() -> None:
    for table in reversed(TABLES):
        op.drop_table(table)
