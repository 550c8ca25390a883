"""Schema upgrades in place: ``alwork db upgrade``.

Each step takes a database from version ``v`` to ``v + 1`` inside one transaction, so an
upgrade that fails half-way leaves the database as it was. Only additive changes so far
(new nullable columns, new tables), written in SQL both SQLite and PostgreSQL accept.

- 1 -> 2: ``rounds.init`` (where training started: 'previous' for rounds that fine-tuned,
  'scratch' for the others, which is what version 1 did) and ``rounds.train_steps``
  (unknown for old rounds: NULL); the ``frame_results`` table (empty: old rounds have
  no per-frame results, and reports say so).
- 2 -> 3: ``frames.drive_id`` and ``frames.scenario`` (NULL for existing frames: nothing
  recorded which drive or scenario they came from, so each is its own drive).
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import Connection, Engine, inspect, select, text, update

from alwork import __version__
from alwork.errors import AlworkError
from alwork.pool.schema import SCHEMA_VERSION, FrameResult, SchemaInfo


def _v1_to_v2(conn: Connection) -> None:
    columns = {c["name"] for c in inspect(conn).get_columns("rounds")}
    if "init" not in columns:
        conn.execute(text("ALTER TABLE rounds ADD COLUMN init VARCHAR(16)"))
    if "train_steps" not in columns:
        conn.execute(text("ALTER TABLE rounds ADD COLUMN train_steps INTEGER"))
    conn.execute(text(
        "UPDATE rounds SET init = CASE WHEN finetune THEN 'previous' ELSE 'scratch' END "
        "WHERE init IS NULL"
    ))
    FrameResult.__table__.create(conn, checkfirst=True)


def _v2_to_v3(conn: Connection) -> None:
    columns = {c["name"] for c in inspect(conn).get_columns("frames")}
    for name in ("drive_id", "scenario"):
        if name not in columns:
            conn.execute(text(f"ALTER TABLE frames ADD COLUMN {name} VARCHAR(64)"))


# version v -> the step that upgrades it to v + 1
STEPS: dict[int, Callable[[Connection], None]] = {1: _v1_to_v2, 2: _v2_to_v3}


def schema_version(engine: Engine) -> int:
    with engine.connect() as conn:
        version = conn.execute(select(SchemaInfo.version)).scalars().first()
    if version is None:
        raise AlworkError("the database has no schema version (is it an alwork database?)")
    return int(version)


def upgrade(engine: Engine) -> list[str]:
    """Bring the database to :data:`SCHEMA_VERSION`; returns one line per step taken."""
    done = []
    version = schema_version(engine)
    if version > SCHEMA_VERSION:
        raise AlworkError(
            f"the database has schema {version}, newer than this alwork's {SCHEMA_VERSION}; "
            "upgrade alwork instead"
        )
    while version < SCHEMA_VERSION:
        with engine.begin() as conn:
            STEPS[version](conn)
            conn.execute(
                update(SchemaInfo.__table__).values(version=version + 1, alwork_version=__version__)
            )
        done.append(f"schema {version} -> {version + 1}")
        version += 1
    return done
