"""Schema upgrades in place: a version-1 or version-2 database is refused until
``alwork db upgrade`` migrates it, keeps every row, and can run rounds afterwards; a
database from a newer alwork is refused by everything.

The old databases are made the way the engine writes one today, then stripped of what
schemas 2 and 3 added, with plain sqlite3 (not through the package). The tests ending in
``_on_either_backend`` do the same on SQLite and PostgreSQL (``db_url``; plain SQL
through ``plain_sql``), so the migration's SQL is checked on both.
"""

from __future__ import annotations

import sqlite3
from contextlib import closing
from pathlib import Path

import pytest

from alwork import __version__
from alwork.cli import main
from alwork.errors import AlworkError
from alwork.pool import (
    Budget,
    RoundPlan,
    add_frames,
    create_experiment,
    import_labels,
    open_db,
    run_round,
)
from alwork.pool.db import make_engine, upgrade_db
from alwork.pool.migrate import upgrade

import plain_sql
from pool_driver import DeterministicBackend, frame_rows

NEW_ROUND_COLUMNS = ("init", "train_steps")  # schema 2
NEW_FRAME_COLUMNS = ("drive_id", "scenario")  # schema 3
# Round index -> (strategy, init asked for, finetune that today's engine stores for it).
ROUNDS_OF_E = {
    0: ("initial", None, 0),  # round 0 always starts from the seeded initialisation
    1: ("mi", "round0", 1),
    2: ("random", "scratch", 0),
    3: ("tv", "previous", 1),
    4: ("entropy", "scratch", 0),  # left waiting for people's labels
}


def q(db: Path, sql: str, *args) -> list[tuple]:
    with closing(sqlite3.connect(db)) as con:
        return con.execute(sql, args).fetchall()


def columns(db: Path, table: str) -> list[str]:
    return [r[1] for r in q(db, f"PRAGMA table_info({table})")]


def dump(db: Path, skip_round_columns: tuple[str, ...] = (),
         skip_frame_columns: tuple[str, ...] = ()) -> dict[str, list[dict]]:
    """Every row of every table (alwork_schema aside) as column -> value, in rowid order;
    the rounds table without ``skip_round_columns``, frames without ``skip_frame_columns``."""
    skip = {"rounds": skip_round_columns, "frames": skip_frame_columns}
    with closing(sqlite3.connect(db)) as con:
        con.row_factory = sqlite3.Row
        tables = [r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name != 'alwork_schema' ORDER BY name")]
        out = {}
        for t in tables:
            rows = [dict(r) for r in con.execute(f"SELECT * FROM {t} ORDER BY rowid")]
            rows = [{k: v for k, v in r.items() if k not in skip.get(t, ())} for r in rows]
            out[t] = rows
        return out


def schema_objects(db: Path) -> set[tuple[str, str, str]]:
    """(type, name, table) of every table and index: the schema, whatever the column order."""
    return set(q(db, "SELECT type, name, tbl_name FROM sqlite_master WHERE type IN ('table', 'index')"))


def make_v2(db: Path, work: Path) -> None:
    """Experiment 'e' with rounds 0..3 done and round 4 waiting for labels, experiment 'f'
    with round 0; then schema 3's additions (frames.drive_id, frames.scenario) removed and
    the version set to 2."""
    make_rounds(f"sqlite:///{db}", work)
    with closing(sqlite3.connect(db)) as con:
        con.executescript(
            "ALTER TABLE frames DROP COLUMN drive_id;"
            "ALTER TABLE frames DROP COLUMN scenario;"
            "UPDATE alwork_schema SET version = 2;"
        )


def make_rounds(url: str, work: Path) -> None:
    """The rows of :func:`make_v2`, written by today's engine at ``url`` (any backend)."""
    engine = open_db(url, create=True)
    try:
        create_experiment(engine, "e", 7, {"test": True})
        add_frames(engine, "e", frame_rows())
        backend = DeterministicBackend(work / "e")
        run_round(engine, "e", backend)
        run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 3)))
        run_round(engine, "e", backend, RoundPlan("random", Budget("frames", 2), init="scratch"))
        run_round(engine, "e", backend, RoundPlan("tv", Budget("boxes", 6), init="previous"))
        waiting = run_round(engine, "e", backend,
                            RoundPlan("entropy", Budget("frames", 2), init="scratch", label_source="people"))
        assert waiting.status == "awaiting_labels"
        create_experiment(engine, "f", 3, {"test": True})
        add_frames(engine, "f", frame_rows(n_labeled=2, n_pool=4, n_test=1))
        run_round(engine, "f", DeterministicBackend(work / "f"))
    finally:
        engine.dispose()


def make_v1(db: Path, work: Path) -> None:
    """The database of :func:`make_v2`, also stripped of schema 2's additions, version 1."""
    make_v2(db, work)
    with closing(sqlite3.connect(db)) as con:
        con.executescript(
            "ALTER TABLE rounds DROP COLUMN init;"
            "ALTER TABLE rounds DROP COLUMN train_steps;"
            "DROP TABLE frame_results;"
            "UPDATE alwork_schema SET version = 1;"
        )


def break_step(monkeypatch, version: int) -> None:
    """Make migration step ``version`` do all its changes, then fail before the commit."""
    from alwork.pool import migrate

    real = migrate.STEPS[version]

    def broken(conn):
        real(conn)
        raise RuntimeError("disk full")

    monkeypatch.setitem(migrate.STEPS, version, broken)


@pytest.fixture
def v1(tmp_path):
    """(url, db path, workdir) of the version-1 database."""
    db, work = tmp_path / "old.sqlite", tmp_path / "work"
    make_v1(db, work)
    assert q(db, "SELECT version FROM alwork_schema") == [(1,)]
    assert not set(NEW_ROUND_COLUMNS) & set(columns(db, "rounds"))
    assert not set(NEW_FRAME_COLUMNS) & set(columns(db, "frames"))
    return f"sqlite:///{db}", db, work


@pytest.fixture
def v2(tmp_path):
    """(url, db path, workdir) of the version-2 database."""
    db, work = tmp_path / "old2.sqlite", tmp_path / "work"
    make_v2(db, work)
    assert q(db, "SELECT version FROM alwork_schema") == [(2,)]
    assert set(NEW_ROUND_COLUMNS) <= set(columns(db, "rounds"))
    assert not set(NEW_FRAME_COLUMNS) & set(columns(db, "frames"))
    return f"sqlite:///{db}", db, work


@pytest.fixture
def fresh(tmp_path) -> Path:
    """A database created by this alwork (the schema an upgrade must arrive at)."""
    db = tmp_path / "fresh.sqlite"
    open_db(f"sqlite:///{db}", create=True).dispose()
    return db


def cli(capsys, *argv) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


# -- an old database is refused until upgraded ---------------------------------------------


def test_open_db_refuses_schema_1_with_one_line_and_changes_nothing(v1, capsys):
    url, db, _ = v1
    before, raw = dump(db), db.read_bytes()
    for create in (False, True):
        with pytest.raises(AlworkError) as info:
            open_db(url, create=create)
        message = str(info.value)
        assert "\n" not in message
        assert f"{db} has schema 1, older than this alwork's 3" in message
        assert "run `alwork db upgrade`" in message
    # A command that opens the database says the same in one line, exit status 1.
    code, out, err = cli(capsys, "status", "e", "--db", url)
    assert (code, out) == (1, "")
    assert err.count("\n") == 1 and "alwork db upgrade" in err and "Traceback" not in err
    assert dump(db) == before and db.read_bytes() == raw
    assert q(db, "SELECT version FROM alwork_schema") == [(1,)]


def test_db_current_reports_schema_1_as_older_and_writes_nothing(v1, capsys):
    url, db, _ = v1
    raw = db.read_bytes()
    code, out, err = cli(capsys, "db", "current", "--db", url)
    assert (code, err) == (0, "")
    assert out == "schema 1 (older: run `alwork db upgrade`; this alwork writes schema 3)\n"
    assert db.read_bytes() == raw


# -- the upgrade ---------------------------------------------------------------------------


def test_db_upgrade_migrates_schema_1_in_place_keeping_every_row(v1, fresh, capsys):
    url, db, _ = v1
    before = dump(db)
    [(created,)] = q(db, "SELECT created FROM alwork_schema")
    assert len(before["experiments"]) == 2 and len(before["rounds"]) == 6
    assert before["scores"] and before["acquisitions"] and before["metrics"] and before["queries"]

    code, out, err = cli(capsys, "db", "upgrade", "--db", url)
    assert (code, out, err) == (0, "upgraded: schema 1 -> 2\nupgraded: schema 2 -> 3\n", "")

    # Every table of schema 1 holds the same rows, column for column (new ones aside).
    after = dump(db, skip_round_columns=NEW_ROUND_COLUMNS, skip_frame_columns=NEW_FRAME_COLUMNS)
    assert after.pop("frame_results") == []
    assert after == before
    # The schema is the one a new database gets: same tables, indexes and columns.
    assert schema_objects(db) == schema_objects(fresh)
    for table in ("rounds", "frame_results", "frames"):
        assert sorted(columns(db, table)) == sorted(columns(fresh, table))
    assert q(db, "SELECT id, version, alwork_version, created FROM alwork_schema") == [
        (1, 3, __version__, created)]
    # Old frames have no drive and no scenario on record: each is its own drive.
    assert q(db, "SELECT COUNT(*) FROM frames WHERE drive_id IS NOT NULL OR scenario IS NOT NULL") == [(0,)]

    # init says where version 1 trained from: the previous round when it fine-tuned,
    # else from scratch; nobody knows the steps old rounds took.
    rows = q(db, "SELECT r.round_index, r.strategy, r.finetune, r.init, r.train_steps FROM rounds r "
                 "JOIN experiments e ON e.id = r.experiment_id WHERE e.name = 'e' ORDER BY r.round_index")
    assert rows == [
        (0, "initial", 0, "scratch", None),
        (1, "mi", 1, "previous", None),
        (2, "random", 0, "scratch", None),
        (3, "tv", 1, "previous", None),
        (4, "entropy", 0, "scratch", None),
    ]
    assert q(db, "SELECT r.round_index, r.init FROM rounds r JOIN experiments e "
                 "ON e.id = r.experiment_id WHERE e.name = 'f'") == [(0, "scratch")]

    # Current now: reported so, opened without complaint, and a second upgrade does nothing.
    assert cli(capsys, "db", "current", "--db", url) == (
        0, "schema 3 (current; this alwork writes schema 3)\n", "")
    raw = db.read_bytes()
    assert cli(capsys, "db", "upgrade", "--db", url) == (0, "already at schema 3; nothing to do\n", "")
    assert upgrade_db(url) == []
    assert db.read_bytes() == raw
    open_db(url).dispose()


def test_rounds_continue_on_the_upgraded_database(v1, tmp_path):
    url, db, work = v1
    assert upgrade_db(url) == ["schema 1 -> 2", "schema 2 -> 3"]
    engine = open_db(url)
    backend = DeterministicBackend(work / "e")
    try:
        # Round 4 was waiting for labels under version 1 (finetune false: from scratch).
        keys = [k for (k,) in q(db, "SELECT f.key FROM queries x JOIN frames f ON f.id = x.frame_id "
                                    "JOIN rounds r ON r.id = x.round_id WHERE r.round_index = 4 "
                                    "ORDER BY x.rank")]
        assert len(keys) == 2
        labels = tmp_path / "labels"
        labels.mkdir()
        car = "Car 0.00 0 -1.57 100.0 150.0 200.0 250.0 1.50 1.60 3.90 1.00 1.70 20.00 -1.57\n"
        for k in keys:
            (labels / f"{k}.txt").write_text(car)
        assert import_labels(engine, "e", labels).status == "labeled"
        r4 = run_round(engine, "e", backend)
        assert (r4.round_index, r4.status, r4.frames_acquired) == (4, "done", 2)
        assert " from none " in r4.checkpoint.read_text()  # trained from scratch, as stored

        # New rounds start where init says: the previous round's weights, or round 0's.
        r5 = run_round(engine, "e", backend, RoundPlan("mi", Budget("frames", 2), init="previous"))
        r6 = run_round(engine, "e", backend, RoundPlan("random", Budget("frames", 3), init="round0"))
        assert (r5.round_index, r5.status, r6.round_index, r6.status) == (5, "done", 6, "done")
        assert " from 4 " in r5.checkpoint.read_text()
        assert " from 0 " in r6.checkpoint.read_text()
    finally:
        engine.dispose()
    assert q(db, "SELECT round_index, finetune, init FROM rounds r JOIN experiments e "
                 "ON e.id = r.experiment_id WHERE e.name = 'e' AND round_index >= 4 ORDER BY 1") == [
        (4, 0, "scratch"), (5, 1, "previous"), (6, 1, "round0")]
    # 8 initial frames + 3 + 2 (round 2) + round 3's box budget + 2 + 2 + 3, each labeled once.
    (labeled,) = q(db, "SELECT COUNT(*) FROM frames f JOIN experiments e ON e.id = f.experiment_id "
                       "WHERE e.name = 'e' AND f.split = 'labeled'")[0]
    (r3,) = q(db, "SELECT frames_acquired FROM rounds r JOIN experiments e ON e.id = r.experiment_id "
                  "WHERE e.name = 'e' AND round_index = 3")[0]
    assert labeled == 8 + 3 + 2 + r3 + 2 + 2 + 3
    assert q(db, "SELECT COUNT(*) FROM acquisitions a JOIN experiments e ON e.id = a.experiment_id "
                 "WHERE e.name = 'e'") == [(labeled,)]


@pytest.mark.parametrize(("old", "version", "table", "new_columns"), [
    ("v1", 1, "rounds", NEW_ROUND_COLUMNS), ("v2", 2, "frames", NEW_FRAME_COLUMNS)])
def test_an_upgrade_that_fails_half_way_leaves_the_old_schema(old, version, table, new_columns,
                                                             request, monkeypatch):
    url, db, _ = request.getfixturevalue(old)
    before, schema = dump(db), schema_objects(db)

    break_step(monkeypatch, version)
    with pytest.raises(RuntimeError, match="disk full"):
        upgrade_db(url)
    assert q(db, "SELECT version FROM alwork_schema") == [(version,)]
    assert not set(new_columns) & set(columns(db, table))
    assert schema_objects(db) == schema and dump(db) == before
    monkeypatch.undo()
    assert upgrade_db(url) == [f"schema {v} -> {v + 1}" for v in range(version, 3)]


def test_db_upgrade_migrates_schema_2_keeping_every_row_and_frames_take_drives(v2, fresh, capsys):
    url, db, work = v2
    before = dump(db)
    assert len(before["frames"]) == (8 + 60 + 5 + 5) + (2 + 4 + 1 + 1)
    with pytest.raises(AlworkError, match=f"{db} has schema 2, older than this alwork's 3"):
        open_db(url)

    assert cli(capsys, "db", "upgrade", "--db", url) == (0, "upgraded: schema 2 -> 3\n", "")
    assert dump(db, skip_frame_columns=NEW_FRAME_COLUMNS) == before
    assert schema_objects(db) == schema_objects(fresh)
    assert sorted(columns(db, "frames")) == sorted(columns(fresh, "frames"))
    assert q(db, "SELECT DISTINCT drive_id, scenario FROM frames") == [(None, None)]
    assert q(db, "SELECT version FROM alwork_schema") == [(3,)]

    # New frames carry their drive; rounds go on.
    engine = open_db(url)
    try:
        add_frames(engine, "f", [{"key": "900000", "path": "/d/900000.bin", "source": "sim",
                                  "domain": "urban", "split": "pool", "n_boxes": 2,
                                  "drive_id": "2011_09_26_drive_0005", "scenario": "queue"}])
        r = run_round(engine, "f", DeterministicBackend(work / "f"),
                      RoundPlan("mi", Budget("frames", 2), strategy_options={"max_per_drive": 1}))
        assert (r.round_index, r.status, r.frames_acquired) == (1, "done", 2)
    finally:
        engine.dispose()
    assert q(db, "SELECT drive_id, scenario FROM frames WHERE key = '900000'") == [
        ("2011_09_26_drive_0005", "queue")]


# -- a database from a newer alwork --------------------------------------------------------


def test_a_newer_schema_is_refused_by_open_db_and_by_upgrade(fresh, capsys):
    url = f"sqlite:///{fresh}"
    with closing(sqlite3.connect(fresh)) as con:
        con.executescript("UPDATE alwork_schema SET version = 99;")
    before, raw = dump(fresh), fresh.read_bytes()

    with pytest.raises(AlworkError, match=r"written by a newer alwork \(schema 99 > 3\); upgrade alwork"):
        open_db(url)
    with pytest.raises(AlworkError, match=r"schema 99 > 3"):
        upgrade_db(url)
    engine = make_engine(url)  # the migration itself refuses too, whoever calls it
    try:
        with pytest.raises(AlworkError, match=r"schema 99, newer than this alwork's 3"):
            upgrade(engine)
    finally:
        engine.dispose()

    code, out, err = cli(capsys, "db", "upgrade", "--db", url)
    assert (code, out) == (1, "")
    assert err.count("\n") == 1 and "schema 99 > 3" in err and "Traceback" not in err
    assert cli(capsys, "db", "current", "--db", url) == (
        0, "schema 99 (newer than this alwork; this alwork writes schema 3)\n", "")
    assert dump(fresh) == before and fresh.read_bytes() == raw
    assert q(fresh, "SELECT version FROM alwork_schema") == [(99,)]


# -- `alwork db current` on what is no database --------------------------------------------


def test_db_current_on_a_missing_file_creates_nothing(tmp_path, capsys):
    missing = tmp_path / "nothere.sqlite"
    code, _, err = cli(capsys, "db", "current", "--db", f"sqlite:///{missing}")
    assert code == 1 and err.count("\n") == 1
    assert not missing.exists() and "no alwork database at" in err


def test_db_current_on_a_bad_url_gives_one_line(capsys):
    code, _, err = cli(capsys, "db", "current", "--db", "nonsense")
    assert code == 1
    assert err.count("\n") == 1 and "not a database URL" in err


# -- the same on either backend (SQLite, PostgreSQL) -------------------------------------------

# What schema 1 lacked, as plain SQL both backends accept (DROP COLUMN: SQLite >= 3.35).
TO_SCHEMA_1 = (
    "ALTER TABLE frames DROP COLUMN drive_id",
    "ALTER TABLE frames DROP COLUMN scenario",
    "ALTER TABLE rounds DROP COLUMN init",
    "ALTER TABLE rounds DROP COLUMN train_steps",
    "DROP TABLE frame_results",
    "UPDATE alwork_schema SET version = 1",
)


@pytest.fixture
def v1_anywhere(db_url, tmp_path):
    """(url, workdir) of a version-1 database on SQLite, then on PostgreSQL."""
    work = tmp_path / "work"
    make_rounds(db_url, work)
    plain_sql.execute(db_url, TO_SCHEMA_1)
    assert plain_sql.q(db_url, "SELECT version FROM alwork_schema") == [(1,)]
    return db_url, work


def _old_rows(url: str, upgraded: bool) -> dict[str, list[tuple]]:
    """Every table's rows as schema 1 had them (alwork_schema aside). After the upgrade
    the columns schemas 2 and 3 added are cut off: ADD COLUMN appends them, on both
    backends, so they are the last ones."""
    rows = plain_sql.dump(url)
    rows.pop("alwork_schema")
    if upgraded:
        assert rows.pop("frame_results") == []
        for table, new in (("rounds", NEW_ROUND_COLUMNS), ("frames", NEW_FRAME_COLUMNS)):
            assert tuple(plain_sql.columns(url, table)[-len(new):]) == new
            rows[table] = [r[:-len(new)] for r in rows[table]]
    return rows


def test_db_upgrade_from_schema_1_on_either_backend(v1_anywhere, new_database, capsys):
    url, work = v1_anywhere
    before = _old_rows(url, upgraded=False)
    assert len(before["rounds"]) == 6 and before["scores"] and before["acquisitions"]
    with pytest.raises(AlworkError, match="has schema 1, older than this alwork's 3"):
        open_db(url)

    assert cli(capsys, "db", "upgrade", "--db", url) == (
        0, "upgraded: schema 1 -> 2\nupgraded: schema 2 -> 3\n", "")
    assert _old_rows(url, upgraded=True) == before
    # The schema a new database of the same kind gets: tables, columns, indexes.
    fresh = new_database()
    open_db(fresh, create=True).dispose()
    assert plain_sql.tables(url) == plain_sql.tables(fresh)
    for table in plain_sql.tables(fresh):
        assert sorted(plain_sql.columns(url, table)) == sorted(plain_sql.columns(fresh, table)), table
    assert plain_sql.indexes(url) == plain_sql.indexes(fresh)
    assert plain_sql.q(url, "SELECT r.round_index, r.init FROM rounds r JOIN experiments e "
                            "ON e.id = r.experiment_id WHERE e.name = 'e' ORDER BY r.round_index") == [
        (0, "scratch"), (1, "previous"), (2, "scratch"), (3, "previous"), (4, "scratch")]
    assert cli(capsys, "db", "current", "--db", url) == (0, "schema 3 (current; this alwork writes schema 3)\n", "")

    # Rounds go on: experiment 'f' (round 0 only) takes a new round.
    engine = open_db(url)
    try:
        r = run_round(engine, "f", DeterministicBackend(work / "f"), RoundPlan("mi", Budget("frames", 2)))
    finally:
        engine.dispose()
    assert (r.round_index, r.status, r.frames_acquired) == (1, "done", 2)


def test_an_upgrade_that_fails_half_way_changes_nothing_on_either_backend(v1_anywhere, monkeypatch):
    url, _ = v1_anywhere
    before, columns_before = plain_sql.dump(url), plain_sql.columns(url, "rounds")
    break_step(monkeypatch, 1)
    with pytest.raises(RuntimeError, match="disk full"):
        upgrade_db(url)
    # The step's ALTER TABLEs and CREATE TABLE are rolled back with it.
    assert plain_sql.columns(url, "rounds") == columns_before
    assert "frame_results" not in plain_sql.tables(url)
    assert plain_sql.dump(url) == before
