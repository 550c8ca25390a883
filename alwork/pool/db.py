"""Opening the pool database: URL resolution, SQLite settings, schema checks.

Where the database is, first match wins: an explicit URL (``--db``), the ``ALWORK_DB``
environment variable, then ``sqlite:///db/alwork.sqlite`` relative to the working
directory. Any SQLAlchemy URL works; the queries in this package avoid SQLite-only SQL.
A plain ``postgresql://`` (or ``postgres://``) URL means the psycopg 3 driver (the
``postgres`` extra), which is what the tests run PostgreSQL with.

On SQLite every connection turns foreign keys on and waits for a busy database instead
of failing; the file is switched to WAL once it is known to be alwork's, so readers
(``alwork status``) never block the round that writes. Transactions start with ``BEGIN
IMMEDIATE``: a transaction that reads and then writes takes the write lock up front, so
two processes (or the lock's heartbeat thread) never fail each other mid-transaction.

Everything that can be refused is refused before anything is written: a file that is not
SQLite, a SQLite file with someone else's tables, a read-only file, a database written by
a newer alwork; and on a server, one that cannot be reached, a refused login, a missing
driver, a database with someone else's tables.

A connection lost in the middle of a transaction (a server restarted or gone) rolls that
transaction back and becomes one :class:`DatabaseUnavailable` line; every step of a round
commits whole or not at all, so running the command again resumes where it stopped.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import Engine, create_engine, event, inspect
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError, OperationalError
from sqlalchemy.orm import Session
from sqlalchemy.pool import StaticPool

from alwork import __version__
from alwork.errors import AlworkError, NoSpaceError
from alwork.fileio import device_of
from alwork.pool.schema import ALL_TABLES, SCHEMA_VERSION, Base, SchemaInfo, utcnow

if TYPE_CHECKING:
    from alwork.pool.migrate import SchemaState

ENV_VAR = "ALWORK_DB"
DEFAULT_PATH = Path("db") / "alwork.sqlite"
BUSY_TIMEOUT_MS = 30_000
READ_ONLY_OPTION = "alwork_read_only"
# How long a connection attempt to a server may take before it is an error, unless the
# URL sets its own: a dropped packet should not hang a command for minutes.
CONNECT_TIMEOUT_S = 10
# The driver a plain postgresql:// URL gets, and where it comes from.
POSTGRES_DRIVER = "psycopg"
INSTALL_HINTS = {"postgresql": "pip install -e '.[postgres]'"}


class DatabaseUnavailable(AlworkError):
    """The database could not be used for a while: locked by another process past the
    busy timeout, or the connection to its server was lost. The transaction was rolled
    back; trying again later may succeed (the lock's heartbeat does exactly that)."""


def resolve_url(url: str | None = None) -> str:
    """The database URL: ``url``, else ``$ALWORK_DB``, else the default SQLite file.

    The default is made absolute against the current working directory, so a process
    that changes directory later keeps using the same file.
    """
    if url:
        return url
    env = os.environ.get(ENV_VAR)
    if env:
        return env
    return f"sqlite:///{(Path.cwd() / DEFAULT_PATH).as_posix()}"


def _parse(url: str) -> URL:
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise AlworkError(f"{url!r} is not a database URL (e.g. sqlite:///db/alwork.sqlite)") from None
    # SQLAlchemy's default PostgreSQL driver is psycopg2, which alwork does not install;
    # 'postgres' is the scheme libpq and many hosting services hand out.
    if parsed.drivername in ("postgresql", "postgres"):
        parsed = parsed.set(drivername=f"postgresql+{POSTGRES_DRIVER}")
    return parsed


def is_memory_sqlite(engine: Engine) -> bool:
    """An in-memory SQLite database: one shared connection, no other process can see it."""
    return engine.dialect.name == "sqlite" and sqlite_file(engine.url) is None


def sqlite_file(url: URL) -> Path | None:
    """The file of a file-backed SQLite URL, None for other databases and ``:memory:``."""
    if url.get_backend_name() != "sqlite":
        return None
    database = url.database or ""
    if database in ("", ":memory:") or database.startswith("file::memory:"):
        return None
    if database.startswith("file:"):
        database = database[len("file:"):].split("?", 1)[0]
    return Path(database).expanduser().absolute()


def _where(url: URL) -> str:
    path = sqlite_file(url)
    return str(path) if path is not None else url.render_as_string(hide_password=True)


def _reason(exc: DBAPIError) -> str:
    """The driver's message in one line (psycopg adds hint lines and double spaces)."""
    text = str(exc.orig) if exc.orig is not None else str(exc)
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    first = first.removeprefix("connection failed: ")
    return " ".join(first.split())


def _connect_error(exc: DBAPIError, url: URL) -> AlworkError:
    """A failed connection to a database server as one line (refused, unreachable,
    login refused, no such database)."""
    reason = _reason(exc)
    hint = ""
    if "does not exist" in reason and "database" in reason:
        hint = f" (create it first, e.g. `createdb {url.database}` on the server; alwork makes the tables)"
    return AlworkError(f"cannot connect to the database at {_where(url)}: {reason}{hint}")


def _is_read_only(path: Path) -> bool:
    # root passes os.access on a chmod 444 file; a file without any write bit is meant
    # to be read-only, so honour the mode bits as well.
    mode = path.stat().st_mode
    no_write_bits = not mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
    return no_write_bits or not os.access(path, os.W_OK)


def _check_sqlite_file(path: Path, create: bool) -> None:
    """Refuse, before connecting, a path SQLite would fail on or silently create."""
    if path.is_dir():
        raise AlworkError(f"{path} is a directory, not an alwork database file")
    if not path.exists():
        if not create:
            raise AlworkError(
                f"no alwork database at {path} (run `alwork init` first, or point --db / "
                f"{ENV_VAR} at one)"
            )
        parent = path.parent
        parent.mkdir(parents=True, exist_ok=True)
        if not os.access(parent, os.W_OK):
            raise AlworkError(f"cannot create {path}: directory {parent} is read-only")
        return
    # The file is never opened here: closing any descriptor of a database file drops every
    # POSIX lock this process holds on it, including those of its open SQLite connections,
    # and another process's SQLite would then believe it is the last user and remove the
    # WAL under them (a "disk I/O error" in a parallel study). SQLite itself tells a
    # non-SQLite file by its header (see _check_schema).
    if _is_read_only(path):
        raise AlworkError(
            f"database file {path} is read-only; alwork writes to its database "
            "(make it writable or copy it)"
        )
    # WAL keeps -wal and -shm files beside the database.
    if not os.access(path.parent, os.W_OK):
        raise AlworkError(
            f"database directory {path.parent} is read-only; SQLite needs to create its "
            "journal there"
        )


def _install_sqlite_hooks(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:  # type: ignore[no-untyped-def]
        # Take transaction control from the sqlite3 module (it would BEGIN lazily, only
        # before the first write) so that BEGIN IMMEDIATE below applies.
        dbapi_connection.isolation_level = None
        cur = dbapi_connection.cursor()
        cur.execute("PRAGMA foreign_keys = ON")
        cur.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn) -> None:  # type: ignore[no-untyped-def]
        # Readers (status, export) take no write lock: in WAL they see a snapshot and
        # never wait for, or hold up, a round that is writing.
        read_only = conn.get_execution_options().get(READ_ONLY_OPTION, False)
        conn.exec_driver_sql("BEGIN" if read_only else "BEGIN IMMEDIATE")


def _create_engine(parsed: URL, **kwargs: object) -> Engine:
    """``create_engine``, with a missing driver or an unknown dialect as one line."""
    try:
        return create_engine(parsed, **kwargs)
    except NoSuchModuleError:
        raise AlworkError(
            f"{parsed.drivername!r} is not a kind of database SQLAlchemy knows "
            "(e.g. sqlite:///db/alwork.sqlite, postgresql://user@host/dbname)"
        ) from None
    except ImportError as exc:
        backend = parsed.get_backend_name()
        hint = INSTALL_HINTS.get(backend) if parsed.get_driver_name() == POSTGRES_DRIVER else None
        how = hint or f"install the Python package {exc.name or parsed.get_driver_name()!r}"
        raise AlworkError(
            f"the {backend} driver {parsed.get_driver_name()!r} is not installed; {how}"
        ) from None


def make_engine(url: str) -> Engine:
    """An engine for ``url`` with the SQLite hooks; does not check the schema."""
    parsed = _parse(url)
    if parsed.get_backend_name() == "sqlite":
        kwargs = {}
        if sqlite_file(parsed) is None:
            # One shared connection, or every checkout would see a new empty database.
            kwargs = {"poolclass": StaticPool, "connect_args": {"check_same_thread": False}}
        engine = _create_engine(parsed, **kwargs)
        _install_sqlite_hooks(engine)
        return engine
    connect_args: dict[str, object] = {}
    if parsed.get_backend_name() == "postgresql" and "connect_timeout" not in parsed.query:
        connect_args["connect_timeout"] = CONNECT_TIMEOUT_S
    # pre_ping: a connection the server dropped while it sat in the pool (a restart between
    # two transactions) is replaced on checkout instead of failing the next step.
    return _create_engine(parsed, pool_pre_ping=True, connect_args=connect_args)


def _check_schema(engine: Engine, where: str, create: bool, upgrade: bool = False) -> list[str]:
    """Refuse what is not a current alwork database (or create / upgrade it, when asked);
    returns the upgrade steps taken."""
    # Imported here: Alembic is needed only once a database is opened.
    from alwork.pool import migrate

    try:
        with engine.connect() as conn:
            names = set(inspect(conn).get_table_names())
            if SchemaInfo.__tablename__ not in names:
                if names:
                    shown = ", ".join(sorted(names)[:5]) + (", ..." if len(names) > 5 else "")
                    raise AlworkError(
                        f"{where} is not an alwork database (it has tables {shown} but no "
                        f"{SchemaInfo.__tablename__} table)"
                    )
                if not create:
                    raise AlworkError(
                        f"{where} is not an alwork database (it is empty; run `alwork init` "
                        "to create one)"
                    )
                state = None
            else:
                state = migrate.read_state(conn)
    except DBAPIError as exc:
        reason = _reason(exc)
        if "file is not a database" in reason:
            raise AlworkError(f"{where} is not an alwork database (not an SQLite file)") from None
        if engine.dialect.name != "sqlite" and isinstance(exc, OperationalError):
            raise _connect_error(exc, engine.url) from None
        raise AlworkError(f"{where} cannot be opened as an alwork database: {reason}") from None

    if SchemaInfo.__tablename__ in names:
        if state is None:
            raise AlworkError(f"{where} is damaged: its {SchemaInfo.__tablename__} table is empty")
        # Newer (a higher marker, or an Alembic revision this alwork does not know) is
        # refused; older only unless upgrading.
        refused = migrate.refusal(state, where, upgrading=upgrade)
        if refused is not None:
            raise refused
        if upgrade:
            return _upgrade(engine, where)
        missing = sorted({t.name for t in ALL_TABLES} - names)
        if missing:
            raise AlworkError(f"{where} is damaged: tables {', '.join(missing)} are missing")
        return []

    try:
        with engine.begin() as conn:
            Base.metadata.create_all(conn)
            conn.execute(
                SchemaInfo.__table__.insert().values(
                    id=1, version=SCHEMA_VERSION, alwork_version=__version__, created=utcnow()
                )
            )
            # Made from the models, so at the head revision (no migration runs).
            migrate.stamp_new(conn)
    except DBAPIError as exc:
        # e.g. PostgreSQL 15+ lets only the database's owner create tables in 'public'.
        # DDL is transactional there, so nothing is left half made.
        raise AlworkError(f"cannot create alwork's tables in {where}: {_reason(exc)}") from None
    return []


def _upgrade(engine: Engine, where: str) -> list[str]:
    """:func:`alwork.pool.migrate.upgrade`, with a failed database call as one line (the
    upgrade is one transaction, so the database is as it was)."""
    from alwork.pool.migrate import upgrade

    try:
        return upgrade(engine)
    except DBAPIError as exc:
        mapped = _database_error(engine, exc)
        if mapped is not None:
            raise mapped from None
        raise AlworkError(f"cannot upgrade {where}: {_reason(exc)} (nothing was changed)") from None


def _ensure_wal(engine: Engine) -> None:
    # journal_mode cannot change inside a transaction, so use a driver-level connection.
    with engine.connect() as conn:
        raw = conn.connection.dbapi_connection
        cur = raw.cursor()
        mode = cur.execute("PRAGMA journal_mode").fetchone()[0]
        if str(mode).lower() != "wal":
            cur.execute("PRAGMA journal_mode = WAL")
        cur.close()


def open_db(url: str | None = None, *, create: bool = False, upgrade: bool = False) -> Engine:
    """Open (and with ``create``, make) the alwork database at ``url``.

    Args:
        url: a SQLAlchemy URL; None resolves through :func:`resolve_url`.
        create: create the file and the schema when the database does not exist or is
            empty (``alwork init``); otherwise a missing database is an error.
        upgrade: migrate a database of an older schema in place (``alwork db upgrade``,
            :mod:`alwork.pool.migrate`) instead of refusing it.

    Returns:
        An engine whose database holds alwork's current schema.

    Raises:
        AlworkError: not an alwork database, not SQLite, read-only, from a newer alwork;
            nothing is written in any of these cases.
    """
    return _open(url, create, upgrade)[0]


def stored_schema(url: str | None = None) -> SchemaState:
    """Where the database at ``url`` stands (Alembic revision, schema version), read
    without checking or changing anything (``alwork db current``: it must work on an old
    or a newer database too)."""
    from alwork.pool.migrate import read_state

    parsed = _parse(resolve_url(url))
    path = sqlite_file(parsed)
    if path is not None and not path.is_file():
        raise AlworkError(f"no alwork database at {path}")
    engine = make_engine(parsed.render_as_string(hide_password=False))
    try:
        with engine.connect() as conn:
            if SchemaInfo.__tablename__ not in inspect(conn).get_table_names():
                raise AlworkError(f"{_where(parsed)} is not an alwork database (no {SchemaInfo.__tablename__} table)")
            state = read_state(conn)
    except DBAPIError as exc:
        if engine.dialect.name != "sqlite" and isinstance(exc, OperationalError):
            raise _connect_error(exc, engine.url) from None
        raise AlworkError(f"cannot read the schema version of {_where(parsed)}: {_reason(exc)}") from None
    finally:
        engine.dispose()
    if state is None:
        raise AlworkError(f"{_where(parsed)} is damaged: its {SchemaInfo.__tablename__} table is empty")
    return state


def upgrade_db(url: str | None = None) -> list[str]:
    """Migrate the database at ``url`` to the current schema; returns the steps taken
    (empty when it was current already)."""
    engine, steps = _open(url, create=False, upgrade=True)
    engine.dispose()
    return steps


def _open(url: str | None, create: bool, upgrade: bool) -> tuple[Engine, list[str]]:
    parsed = _parse(resolve_url(url))
    path = sqlite_file(parsed)
    if path is not None:
        _check_sqlite_file(path, create)
    engine = make_engine(parsed.render_as_string(hide_password=False))
    try:
        steps = _check_schema(engine, _where(parsed), create, upgrade)
        if path is not None:
            _ensure_wal(engine)
    except BaseException:
        engine.dispose()
        raise
    return engine, steps


def _database_error(engine: Engine, exc: DBAPIError) -> AlworkError | None:
    """The one-line error a failed transaction means to a user, or None (a bug: re-raise)."""
    if exc.connection_invalidated or (
        engine.dialect.name != "sqlite" and isinstance(exc, OperationalError) and _is_disconnect(exc)
    ):
        return DatabaseUnavailable(
            f"lost the connection to the database at {_where(engine.url)} ({_reason(exc)}); "
            "each step is recorded whole or not at all, so run the command again to resume"
        )
    text = str(exc.orig).lower() if exc.orig is not None else str(exc).lower()
    if _is_disk_full(exc, text):
        path = sqlite_file(engine.url)
        device = device_of(path) if path is not None else f"the database server at {_where(engine.url)}"
        return NoSpaceError(
            f"no space left on {device} while writing the database; the transaction was rolled "
            "back (nothing half-written), free some space and run the command again"
        )
    if not isinstance(exc, OperationalError):
        return None
    if engine.dialect.name == "sqlite" and ("locked" in text or "busy" in text):
        return DatabaseUnavailable(
            f"the database stayed locked by another process for {BUSY_TIMEOUT_MS // 1000} s; "
            "try again when it is done"
        )
    if "readonly" in text or "read-only" in text:
        return AlworkError("the database is read-only; alwork needs to write to it")
    return None


def _is_disk_full(exc: DBAPIError, text: str) -> bool:
    # SQLite: SQLITE_FULL; PostgreSQL: SQLSTATE 53100 (disk_full) or ENOSPC in the message.
    return ("database or disk is full" in text or "no space left on device" in text
            or getattr(exc.orig, "sqlstate", None) == "53100")


def _is_disconnect(exc: OperationalError) -> bool:
    # A checkout that cannot reconnect (the server still down) is an OperationalError
    # from the driver's connect, which SQLAlchemy does not flag as an invalidation.
    text = str(exc.orig).lower() if exc.orig is not None else str(exc).lower()
    return text.startswith("connection failed") or "server closed the connection" in text


@contextmanager
def transaction(engine: Engine, *, read_only: bool = False) -> Iterator[Session]:
    """One short transaction: commits on success, rolls back on any exception.

    ``read_only`` starts a plain snapshot transaction on SQLite instead of taking the write
    lock up front (for queries that only read). A database that stays locked or whose
    connection is lost (:class:`DatabaseUnavailable`), or that turns out read-only,
    becomes a one-line :class:`AlworkError`.
    """
    bind = engine.execution_options(**{READ_ONLY_OPTION: True}) if read_only else engine
    try:
        with Session(bind, expire_on_commit=False) as session, session.begin():
            yield session
    except DBAPIError as exc:
        mapped = _database_error(engine, exc)
        if mapped is None:
            raise
        raise mapped from None
    except OverflowError as exc:  # the driver's: an integer beyond 64 bits, nothing stored
        raise AlworkError(f"a value is beyond what the database stores ({exc}); nothing was written") from None
