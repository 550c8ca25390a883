"""Schema 5: ``frames.label_sha256`` and ``label_files``.

People's label files are copied into the experiment's store at import, each copy's
sha256 stored and checked before training. Existing frames keep ``label_sha256`` NULL
(their labels are read where they were, unverified, as before), and ``label_files``
starts empty: nothing recorded what earlier imports read.

Revision ID: 0005_label_files
Revises: 0004_frame_scores
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from alwork.pool.migrations.marker import set_marker

revision = "0005_label_files"
down_revision = "0004_frame_scores"
branch_labels = None
depends_on = None
schema_version = 5


def upgrade() -> None:
    with op.batch_alter_table("frames") as batch:
        batch.add_column(sa.Column("label_sha256", sa.String(64)))
    op.create_table(
        "label_files",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("experiment_id", sa.Integer, sa.ForeignKey("experiments.id", ondelete="CASCADE"), nullable=False),
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id", ondelete="CASCADE"), nullable=False),
        sa.Column("round_index", sa.Integer, nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("source", sa.String(1000), nullable=False),
        sa.Column("path", sa.String(1000), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("n_boxes", sa.Integer, nullable=False),
        sa.Column("imported_at", sa.DateTime, nullable=False),
    )
    op.create_index("ix_label_files_frame", "label_files", ["frame_id", "id"])
    set_marker(schema_version)


def downgrade() -> None:
    op.drop_index("ix_label_files_frame", "label_files")
    op.drop_table("label_files")
    with op.batch_alter_table("frames") as batch:
        batch.drop_column("label_sha256")
    set_marker(schema_version - 1)
