"""Schema migrations in place, with Alembic: ``alwork db upgrade`` and ``alwork db current``.

The history is the script directory :mod:`alwork.pool.migrations` (package data, no
``alembic.ini``: :func:`alembic_config` builds the configuration in code). One revision
per schema version, each naming the ``schema_version`` it brings a database to:

- ``0001_base``: schema 1, alwork's first tables;
- ``0002_frame_results``: schema 2, ``rounds.init`` and ``rounds.train_steps`` (old rounds:
  'previous' where they fine-tuned, else 'scratch'; steps unknown), ``frame_results``;
- ``0003_frame_drives``: schema 3, ``frames.drive_id`` and ``frames.scenario`` (NULL for
  old frames: each is its own drive);
- ``0004_frame_scores``: schema 4, ``frame_scores`` (one row of blobs per round: every
  non-NULL ``scores.score`` copied over), ``scores.score`` dropped;
- ``0005_label_files``: schema 5, ``frames.label_sha256`` (NULL for old frames: their
  labels are read where they are) and ``label_files``, the history of imported labels;
- ``0006_ensemble_scores``: schema 6, ``scores.miss_mass``, ``ens_mi``, ``ens_entropy`` and
  ``mi_fused`` (NULL for old rounds), each with its top-k index.

A database records where it stands twice, and every revision keeps the two in step:
Alembic's revision (table ``alembic_version``) and the version marker
``alwork_schema.version``, which is all alwork read before Alembic. A database from
before Alembic has only the marker; it is taken to be at the revision of that schema, and
``alwork db upgrade`` stamps it so, the first time, before migrating it. A new database is
made from the models (``schema.py``) and stamped with the head (:func:`stamp_new`).

An upgrade is one transaction (stamp, every revision, the checks after them): one that
fails anywhere, a bug or a lost connection, leaves the database as it was.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext, MigrationInfo
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, select, text

from alwork.errors import AlworkError
from alwork.pool.schema import SCHEMA_VERSION, SchemaInfo

MIGRATIONS = Path(__file__).with_name("migrations")
VERSION_TABLE = "alembic_version"  # Alembic's default, so its own tools find it too


@dataclass(frozen=True)
class History:
    """The revisions of :data:`MIGRATIONS`, base first: ``revisions[i]`` is schema ``i + 1``."""

    script: ScriptDirectory
    revisions: tuple[str, ...]

    @property
    def head(self) -> str:
        return self.revisions[-1]

    def schema_of(self, revision: str) -> int | None:
        """The schema version ``revision`` stands for; None for a revision not in it."""
        return self.revisions.index(revision) + 1 if revision in self.revisions else None

    def revision_of(self, schema: int) -> str:
        """The revision of schema version ``schema`` (a database from before Alembic)."""
        if not 1 <= schema <= len(self.revisions):
            raise AlworkError(f"the database says schema {schema}, which no alwork ever wrote; it is damaged")
        return self.revisions[schema - 1]


@cache
def history() -> History:
    """The migration history, checked: one line of revisions whose ``schema_version`` counts
    1, 2, 3, ... up to :data:`SCHEMA_VERSION` at the head. Anything else is a mistake in a
    revision file, reported as one (RuntimeError), never guessed around."""
    script = ScriptDirectory(str(MIGRATIONS))
    heads = script.get_heads()
    if len(heads) != 1:
        raise RuntimeError(f"{MIGRATIONS} must have one head revision, not {sorted(heads)}")
    chain = list(script.walk_revisions())[::-1]  # walk_revisions goes from the head down
    for expected, rev in enumerate(chain, start=1):
        if not isinstance(rev.down_revision, str | None):
            raise RuntimeError(f"revision {rev.revision} merges branches; alwork's history is one line")
        declared = getattr(rev.module, "schema_version", None)
        if declared != expected:
            raise RuntimeError(f"revision {rev.revision} declares schema_version = {declared!r}; "
                               f"as revision {expected} of the history it must be {expected}")
    if len(chain) != SCHEMA_VERSION:
        raise RuntimeError(f"the head revision {heads[0]} is schema {len(chain)}, but "
                           f"alwork.pool.schema.SCHEMA_VERSION is {SCHEMA_VERSION}")
    return History(script, tuple(rev.revision for rev in chain))


@dataclass(frozen=True)
class SchemaState:
    """Where a database stands: its version marker and Alembic's revision(s)."""

    marker: int  # alwork_schema.version
    revisions: tuple[str, ...]  # () before Alembic; more than one only if someone branched it

    @property
    def stamped(self) -> bool:
        return bool(self.revisions)

    @property
    def known(self) -> bool:
        """Unstamped (the marker says where it is), or at one revision of this alwork's."""
        if not self.revisions:
            return True
        return len(self.revisions) == 1 and history().schema_of(self.revisions[0]) is not None

    @property
    def revision_schema(self) -> int | None:
        """The schema version the revision stands for (None: unstamped or unknown)."""
        return history().schema_of(self.revisions[0]) if self.stamped and self.known else None

    @property
    def schema(self) -> int:
        """The schema version the database is at: the larger of the two records when they
        disagree. Only an alwork that knows the marker alone moves one without the other,
        forwards (a newer alwork, or one from before Alembic running its own upgrade), and
        taking a database for newer than it is only refuses it."""
        return max(self.marker, self.revision_schema or 0)

    @property
    def newer(self) -> bool:
        return not self.known or self.schema > SCHEMA_VERSION

    @property
    def older(self) -> bool:
        return not self.newer and self.schema < SCHEMA_VERSION

    def describe(self) -> str:
        """One line for ``alwork db current``."""
        head = history().head
        if not self.stamped:
            where = f"no revision yet (from before Alembic), schema {self.marker}"
        elif not self.known:
            where = f"revision {', '.join(self.revisions)}, which this alwork does not know, schema {self.marker}"
        elif self.marker != self.revision_schema:
            where = (f"revision {self.revisions[0]} = schema {self.revision_schema}, but "
                     f"{SchemaInfo.__tablename__} says schema {self.marker}")
        else:
            where = f"revision {self.revisions[0]} = schema {self.schema}"
        if self.newer:
            state = "newer than this alwork"
        elif self.older:
            state = "older: run `alwork db upgrade`"
        elif not self.stamped:
            state = "current; `alwork db upgrade` stamps its revision"
        else:
            state = "current"
        return f"{where} ({state}; this alwork writes revision {head} = schema {SCHEMA_VERSION})"


def refusal(state: SchemaState, where: str, *, upgrading: bool = False) -> AlworkError | None:
    """Why the database cannot be used by this alwork (None: it can). A newer one never;
    an older one only to upgrade it."""
    if not state.known:
        return AlworkError(
            f"database was written by a newer alwork (revision {', '.join(state.revisions)} is not in "
            f"this alwork's history, whose newest is {history().head} = schema {SCHEMA_VERSION}); "
            "upgrade alwork to open it"
        )
    if state.newer:
        return AlworkError(
            f"database was written by a newer alwork (schema {state.schema} > {SCHEMA_VERSION}); "
            "upgrade alwork to open it"
        )
    if state.older and not upgrading:
        return AlworkError(
            f"{where} has schema {state.schema}, older than this alwork's {SCHEMA_VERSION}; "
            "run `alwork db upgrade` (with the same --db) to migrate it in place"
        )
    return None


def _context(conn: Connection) -> MigrationContext:
    return MigrationContext.configure(conn, opts={"version_table": VERSION_TABLE})


def read_state(conn: Connection) -> SchemaState | None:
    """The state of the alwork database on ``conn`` (it has an ``alwork_schema`` table);
    None when that table has no row (a damaged database). Reads, never writes."""
    marker = conn.execute(select(SchemaInfo.version)).scalars().first()
    if marker is None:
        return None
    return SchemaState(int(marker), tuple(_context(conn).get_current_heads()))


def stamp_new(conn: Connection) -> None:
    """Record the head revision in a database just made from the models (in the
    transaction that made it)."""
    _context(conn).stamp(history().script, history().head)


def alembic_config(connection: Connection | None = None,
                   on_version_apply: Sequence[Callable[..., None]] = ()) -> Config:
    """Alembic's configuration for alwork's migrations, built in code.

    ``connection`` is the one the migrations run on, already in a transaction (env.py
    refuses to run without); None is enough for commands that only read the scripts
    (``command.history``, ``command.revision`` without autogenerate).
    """
    cfg = Config()
    # The ini parser behind Config reads '%' as the start of a reference.
    cfg.set_main_option("script_location", str(MIGRATIONS).replace("%", "%%"))
    cfg.set_main_option("path_separator", "os")
    # New revision files are named by their id alone (0004_frames_weather.py), like the others.
    cfg.set_main_option("file_template", "%%(rev)s")
    cfg.attributes["connection"] = connection
    cfg.attributes["on_version_apply"] = tuple(on_version_apply)
    return cfg


def _step_line(step: MigrationInfo) -> str:
    """What one applied revision did, for the user."""
    revision = step.up_revision_id or ""
    schema = history().schema_of(revision) or 0
    if step.is_upgrade:
        return f"upgraded: schema {schema - 1} -> {schema} (revision {revision})"
    below = step.down_revision_ids[0] if step.down_revision_ids else "base"
    return f"downgraded: schema {schema} -> {schema - 1} (to revision {below})"


def _recorder(lines: list[str]) -> Callable[..., None]:
    def on_version_apply(*, step: MigrationInfo, **_: Any) -> None:
        # Called inside the transaction after each revision: the lines are only returned
        # (and so shown) once everything committed.
        lines.append(_step_line(step))

    return on_version_apply


def _set_foreign_keys(conn: Connection, on: bool) -> None:
    # Only outside a transaction does SQLite honour this pragma, hence the driver-level
    # call (SQLAlchemy would begin one first).
    conn.connection.dbapi_connection.execute(f"PRAGMA foreign_keys = {'ON' if on else 'OFF'}")


@contextmanager
def _schema_transaction(engine: Engine) -> Iterator[Connection]:
    """One transaction for a schema change, taken so no other upgrade runs beside it.

    SQLite: foreign keys are turned off for it and checked before the commit. That is
    the procedure SQLite prescribes for rebuilding a table others refer to (what batch
    mode does where SQLite has no ALTER): with them on, dropping the old copy of
    ``frames`` would delete every score, query and acquisition of its frames.
    PostgreSQL: a second upgrade waits for the first on the table lock, then finds
    nothing left to do.
    """
    sqlite = engine.dialect.name == "sqlite"
    with engine.connect() as conn:
        if sqlite:
            _set_foreign_keys(conn, on=False)
        try:
            with conn.begin():  # SQLite: BEGIN IMMEDIATE (db.py), the write lock up front
                if engine.dialect.name == "postgresql":
                    conn.execute(text(f"LOCK TABLE {SchemaInfo.__tablename__} IN ACCESS EXCLUSIVE MODE"))
                yield conn
                if sqlite:
                    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        tables = ", ".join(sorted({str(row[0]) for row in broken}))
                        raise AlworkError(f"the migration would leave rows of {tables} referring to rows "
                                          "that do not exist; nothing was changed")
        finally:
            if sqlite:
                _set_foreign_keys(conn, on=True)


def _read_or_refuse(conn: Connection) -> SchemaState:
    state = read_state(conn)
    if state is None:
        raise AlworkError("the database has no schema version (is it an alwork database?)")
    refused = refusal(state, "the database", upgrading=True)
    if refused is not None:
        raise refused
    return state


def upgrade(engine: Engine) -> list[str]:
    """Bring the database to the head revision; returns one line per step taken (none
    when it was at the head already). A database from before Alembic is stamped with the
    revision of its schema first. A newer database is refused, unchanged."""
    hist = history()
    lines: list[str] = []
    with _schema_transaction(engine) as conn:
        state = _read_or_refuse(conn)
        if not state.stamped:
            revision = hist.revision_of(state.marker)
            _context(conn).stamp(hist.script, revision)
            lines.append(f"stamped: schema {state.marker}, from before Alembic, as revision {revision}")
        command.upgrade(alembic_config(conn, [_recorder(lines)]), "head")
    return lines


def downgrade(engine: Engine, revision: str) -> list[str]:
    """Take a stamped database back to ``revision`` (for developers and the tests; no
    command offers it, since the alwork that wrote the newer schema is the one to run it).
    Returns one line per step."""
    lines: list[str] = []
    with _schema_transaction(engine) as conn:
        if not _read_or_refuse(conn).stamped:
            raise AlworkError("the database has no revision yet; run `alwork db upgrade` first")
        command.downgrade(alembic_config(conn, [_recorder(lines)]), revision)
    return lines
