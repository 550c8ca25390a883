"""Schema ${"<N>"}: ${message}

Revision ID: ${up_revision}
Revises: ${down_revision | comma,n}
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
${imports if imports else ""}
from alwork.pool.migrations.marker import set_marker

revision = ${repr(up_revision)}
down_revision = ${repr(down_revision)}
branch_labels = ${repr(branch_labels)}
depends_on = ${repr(depends_on)}
# The schema version this revision brings a database to: the previous revision's + 1,
# and schema.SCHEMA_VERSION once this is the head (alwork.pool.migrate checks both).
schema_version = None


def upgrade() -> None:
    ${upgrades if upgrades else "# the changes: op.add_column, op.create_table, ... (op.batch_alter_table for SQLite)"}
    set_marker(schema_version)


def downgrade() -> None:
    ${downgrades if downgrades else "# the changes undone"}
    set_marker(schema_version - 1)
