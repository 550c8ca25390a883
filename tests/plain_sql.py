"""Plain SQL against a test database, bypassing alwork: sqlite3 for SQLite, psycopg for
PostgreSQL. The crash and migration tests check the database's invariants with it, so a
bug in the package's own database code cannot hide itself.

Queries are written once with ``?`` placeholders (sqlite3's style) and get psycopg's
``%s`` on PostgreSQL; keep ``%`` out of the SQL itself.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterable
from contextlib import closing
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.engine import make_url

Target = str | Path  # a database URL, or the path of an SQLite file


def _sqlite_path(target: Target) -> Path | None:
    if isinstance(target, Path):
        return target
    url = make_url(target)
    return Path(url.database or "") if url.get_backend_name() == "sqlite" else None


def _pg_connect(url: str) -> Any:
    import psycopg

    # libpq takes the URL itself, without SQLAlchemy's '+driver'.
    conninfo = make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)
    return psycopg.connect(conninfo, autocommit=True)


# One open connection per database for q(): a new one costs about 10 ms, and an invariant
# check runs dozens of queries.
_connections: dict[str, Any] = {}


def _pg_rows(url: str, sql: str, args: tuple) -> list[tuple]:
    import psycopg

    for attempt in (1, 2):
        con = _connections.get(url)
        if con is None or con.closed:
            con = _connections[url] = _pg_connect(url)
        try:
            cur = con.execute(sql, args)
            return [tuple(r) for r in cur.fetchall()] if cur.description else []
        except psycopg.OperationalError:
            # The server cut the connection (a restart test, a dropped database): reads
            # are safe to repeat on a new one, once.
            forget(url)
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


def forget(url: str) -> None:
    """Close the cached connection to ``url`` (before its database is dropped)."""
    con = _connections.pop(url, None)
    if con is not None:
        con.close()


def is_postgres(target: Target) -> bool:
    return _sqlite_path(target) is None


def q(target: Target, sql: str, *args: Any) -> list[tuple]:
    """All rows of one query, as tuples."""
    path = _sqlite_path(target)
    if path is not None:
        with closing(sqlite3.connect(path)) as con:
            return con.execute(sql, args).fetchall()
    assert "%" not in sql, "psycopg would read % as a placeholder"
    return _pg_rows(str(target), sql.replace("?", "%s"), args)


def execute(target: Target, statements: Iterable[str], atomic: bool = True) -> None:
    """Run statements in one transaction (DDL included: both backends roll it back), or
    with ``atomic=False`` each on its own (PostgreSQL's CREATE DATABASE needs that)."""
    path = _sqlite_path(target)
    if path is not None:
        with closing(sqlite3.connect(path)) as con, con:
            for sql in statements:
                con.execute(sql)
        return
    with _pg_connect(str(target)) as con:
        if not atomic:
            for sql in statements:
                con.execute(sql)
            return
        with con.transaction():
            for sql in statements:
                con.execute(sql)


def tables(target: Target) -> list[str]:
    """The database's table names, sorted."""
    if is_postgres(target):
        sql = ("SELECT table_name FROM information_schema.tables WHERE table_schema = 'public' "
               "AND table_type = 'BASE TABLE' ORDER BY table_name")
    else:
        sql = "SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name"
    return [name for (name,) in q(target, sql)]


def columns(target: Target, table: str) -> list[str]:
    """The column names of ``table``, in table order."""
    if is_postgres(target):
        return [c for (c,) in q(target, "SELECT column_name FROM information_schema.columns "
                                        "WHERE table_schema = 'public' AND table_name = ? "
                                        "ORDER BY ordinal_position", table)]
    return [r[1] for r in q(target, f"PRAGMA table_info({table})")]


def indexes(target: Target) -> set[tuple[str, str]]:
    """(index name, table) of every index alwork made (not those behind constraints)."""
    if is_postgres(target):
        rows = q(target, "SELECT indexname, tablename FROM pg_indexes WHERE schemaname = 'public'")
        named = {(i, t) for i, t in rows if i.startswith("ix_")}
    else:
        named = set(q(target, "SELECT name, tbl_name FROM sqlite_master WHERE type = 'index' "
                              "AND name LIKE 'ix^_%' ESCAPE '^'"))
    return named


def dump(target: Target) -> dict[str, list[tuple]]:
    """Every row of every table, in a stable order (by its first two columns, or its one:
    Alembic's ``alembic_version`` has a single column)."""
    def ordered(table: str) -> str:
        return "1, 2" if len(columns(target, table)) > 1 else "1"

    return {t: q(target, f"SELECT * FROM {t} ORDER BY {ordered(t)}") for t in tables(target)}


def unpack(frame_ids: bytes, scores: bytes) -> list[tuple[int, float | None]]:
    """``[(frame id, score)]`` of one ``frame_scores`` row's blobs, decoded here from their
    documented layout (int64 and float64, little endian), not through alwork; NaN read as
    None, as a NULL would be."""
    fids = np.frombuffer(bytes(frame_ids), dtype="<i8").tolist()
    vals = np.frombuffer(bytes(scores), dtype="<f8").tolist()
    assert len(fids) == len(vals), (len(fids), len(vals))
    return [(f, None if v != v else v) for f, v in zip(fids, vals)]


def frame_scores(target: Target) -> dict[int, list[tuple[int, float | None]]]:
    """Round id -> :func:`unpack` of its ``frame_scores`` row, in stored order."""
    rows = q(target, "SELECT round_id, frame_ids, scores FROM frame_scores ORDER BY round_id")
    return {round_id: unpack(ids, values) for round_id, ids, values in rows}
