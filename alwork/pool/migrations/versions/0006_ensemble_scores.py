"""Schema 6: the scores of the ensemble and miss-aware estimators.

``scores`` gains ``miss_mass`` (probability mass of the fused boxes below the detection
floor), ``ens_mi`` and ``ens_entropy`` (a multi-head ensemble's disagreement and
entropy) and ``mi_fused`` (MI of the cluster-fused passes), each with its top-k index
``(round_id, <col> DESC, frame_id)`` as the other heuristics. Existing rounds were scored
without them: NULL, a score that round's model did not give.

Revision ID: 0006_ensemble_scores
Revises: 0005_label_files
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from alwork.pool.migrations.marker import set_marker

revision = "0006_ensemble_scores"
down_revision = "0005_label_files"
branch_labels = None
depends_on = None
schema_version = 6

NEW_COLUMNS = ("miss_mass", "ens_mi", "ens_entropy", "mi_fused")


def upgrade() -> None:
    # Adding columns is a plain ALTER on both backends (no table rebuild, indexes kept).
    for name in NEW_COLUMNS:
        op.add_column("scores", sa.Column(name, sa.Float(53)))
    for name in NEW_COLUMNS:
        op.create_index(f"ix_scores_round_{name}", "scores", ["round_id", sa.text(f"{name} DESC"), "frame_id"])
    set_marker(schema_version)


def downgrade() -> None:
    for name in NEW_COLUMNS:
        op.drop_index(f"ix_scores_round_{name}", "scores")
    with op.batch_alter_table("scores") as batch:
        for name in reversed(NEW_COLUMNS):
            batch.drop_column(name)
    if op.get_bind().dialect.name == "sqlite":
        # Dropping columns rebuilt the table; SQLite's reflection lost the indexes' DESC.
        for name in ("se", "mi", "tv", "aleatoric", "softmax_entropy"):
            index = f"ix_scores_round_{name}"
            op.drop_index(index, "scores")
            op.create_index(index, "scores", ["round_id", sa.text(f"{name} DESC"), "frame_id"])
    set_marker(schema_version - 1)
