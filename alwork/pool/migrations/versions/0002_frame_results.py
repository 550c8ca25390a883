"""Schema 2: ``rounds.init`` and ``rounds.train_steps``, the ``frame_results`` table.

``init`` records where a round's training started. Schema 1 knew only ``finetune``: a
round that fine-tuned started from the previous round's weights, any other from the
seeded initialisation, so old rounds get 'previous' or 'scratch'. Nobody recorded how
many steps old rounds trained (``train_steps`` stays NULL), and old rounds have no
per-frame test results (``frame_results`` starts empty; reports say so).

Revision ID: 0002_frame_results
Revises: 0001_base
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from alwork.pool.migrations.marker import set_marker

revision = "0002_frame_results"
down_revision = "0001_base"
branch_labels = None
depends_on = None
schema_version = 2


def upgrade() -> None:
    # Adding columns is an ALTER on both backends; batch keeps SQLite's limits in one place.
    with op.batch_alter_table("rounds") as batch:
        batch.add_column(sa.Column("init", sa.String(16)))
        batch.add_column(sa.Column("train_steps", sa.Integer))
    rounds = sa.table("rounds", sa.column("init", sa.String), sa.column("finetune", sa.Boolean))
    op.execute(rounds.update().values(init=sa.case((rounds.c.finetune, "previous"), else_="scratch")))
    op.create_table(
        "frame_results",
        sa.Column("round_id", sa.Integer, sa.ForeignKey("rounds.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("iou", sa.Float(53), primary_key=True),
        sa.Column("tp", sa.Integer, nullable=False),
        sa.Column("fp", sa.Integer, nullable=False),
        sa.Column("fn", sa.Integer, nullable=False),
    )
    set_marker(schema_version)


def downgrade() -> None:
    op.drop_table("frame_results")
    # Dropping a column rebuilds the table on SQLite (alwork.pool.migrate turns foreign
    # keys off around it, so the copy does not cascade into scores and the rest).
    with op.batch_alter_table("rounds") as batch:
        batch.drop_column("train_steps")
        batch.drop_column("init")
    set_marker(schema_version - 1)
