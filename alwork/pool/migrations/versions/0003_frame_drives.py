"""Schema 3: ``frames.drive_id`` and ``frames.scenario``.

Both are NULL for existing frames: nothing recorded which drive or scenario they came
from, so each old frame counts as its own drive.

Revision ID: 0003_frame_drives
Revises: 0002_frame_results
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from alwork.pool.migrations.marker import set_marker

revision = "0003_frame_drives"
down_revision = "0002_frame_results"
branch_labels = None
depends_on = None
schema_version = 3


def upgrade() -> None:
    with op.batch_alter_table("frames") as batch:
        batch.add_column(sa.Column("drive_id", sa.String(64)))
        batch.add_column(sa.Column("scenario", sa.String(64)))
    set_marker(schema_version)


def downgrade() -> None:
    with op.batch_alter_table("frames") as batch:
        batch.drop_column("scenario")
        batch.drop_column("drive_id")
    set_marker(schema_version - 1)
