"""The schema version marker in ``alwork_schema``, which every revision keeps in step.

alwork versions from before Alembic read only ``alwork_schema.version``: a database a
newer alwork migrated must carry the newer number there too, or an old alwork would
take it for its own schema and write to tables it does not know. The marker is also how
:mod:`alwork.pool.migrate` recognises a database that has no Alembic revision yet.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

from alwork import __version__

# Just the two columns written, not the ORM model: a revision must keep meaning what it
# meant when it was written, whatever schema.py becomes later.
_INFO = sa.table("alwork_schema", sa.column("version", sa.Integer), sa.column("alwork_version", sa.String))


def set_marker(version: int) -> None:
    """Record ``version`` (and the alwork that wrote it) in ``alwork_schema``."""
    op.execute(_INFO.update().values(version=version, alwork_version=__version__))
