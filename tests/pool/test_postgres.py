"""PostgreSQL specifics: the driver a plain URL gets, one-line refusals (no driver, no
server, a refused login, no such database, someone else's tables), and a server restarted
in the middle of a round.

The behaviour shared with SQLite (rounds, crashes, the lock, upgrades) is tested on both
backends by the ``db_url`` fixture in the other files. Tests here that need a server take
``pg_url`` / ``pg_databases`` (skipped unless ``ALWORK_TEST_PG`` names one) or
``own_pg_server``, a private server they may restart without disturbing the shared one.
"""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from sqlalchemy.engine import make_url

from alwork.cli import main
from alwork.errors import AlworkError
from alwork.pool import Budget, RoundPlan, SCHEMA_VERSION, open_db, run_round
from alwork.pool import db as pool_db
from alwork.pool.db import DatabaseUnavailable, make_engine
from alwork.pool.migrate import history
from alwork.pool.lock import this_host

import plain_sql
from pg_server import free_port
from pool_driver import BLOCK_ENV, PAUSE_ENV, DeterministicBackend, at_crash_point, make_experiment
from test_rounds import DRIVER, ROUND1, SEED, check_invariants

SPEC = ("random", "--boxes", 30)
PLAN = RoundPlan("random", Budget("boxes", 30), score_chunk=7)


def refused(capsys, url: str) -> str:
    """``alwork status`` on ``url``: exit 1 and one line on stderr, no traceback; the line."""
    code = main(["status", "e", "--db", url])
    out = capsys.readouterr()
    assert (code, out.out) == (1, "")
    assert out.err.count("\n") == 1 and "Traceback" not in out.err, out.err
    return out.err


# -- without a server ----------------------------------------------------------------------


def test_a_plain_postgresql_url_means_psycopg_3():
    pytest.importorskip("psycopg")
    for scheme in ("postgresql", "postgres", "postgresql+psycopg"):
        engine = make_engine(f"{scheme}://someone@127.0.0.1:5432/alwork")  # does not connect
        assert (engine.dialect.name, engine.dialect.driver) == ("postgresql", "psycopg")
        engine.dispose()


def test_a_missing_driver_is_one_line_naming_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "psycopg", None)  # `import psycopg` now fails
    url = "postgresql://someone@127.0.0.1:5432/alwork"
    with pytest.raises(AlworkError, match=r"the postgresql driver 'psycopg' is not installed; "
                                          r"pip install -e '\.\[postgres\]'"):
        open_db(url)
    assert "pip install -e '.[postgres]'" in refused(capsys, url)
    # Another driver named explicitly is not ours to install: its module is named.
    with pytest.raises(AlworkError, match=r"driver 'pg8000' is not installed; install the Python package"):
        make_engine("postgresql+pg8000://someone@127.0.0.1/alwork")


def test_an_unknown_kind_of_database_is_one_line():
    with pytest.raises(AlworkError, match=r"'mongodb' is not a kind of database SQLAlchemy knows"):
        open_db("mongodb://127.0.0.1/alwork")


def test_a_server_nobody_runs_is_one_line(capsys):
    pytest.importorskip("psycopg")
    url = f"postgresql://alwork@127.0.0.1:{free_port()}/alwork"
    with pytest.raises(AlworkError, match=r"^cannot connect to the database at postgresql\+psycopg://alwork@"
                                          r"127\.0\.0\.1:\d+/alwork: .*Connection refused$"):
        open_db(url, create=True)
    assert "Connection refused" in refused(capsys, url)
    code = main(["db", "current", "--db", url])
    assert code == 1 and "cannot connect" in capsys.readouterr().err


def test_the_connect_timeout_is_set_unless_the_url_sets_one(monkeypatch):
    pytest.importorskip("psycopg")
    seen = []
    monkeypatch.setattr(pool_db, "create_engine", lambda url, **kw: seen.append(kw["connect_args"]))
    make_engine("postgresql://u@h/d")
    make_engine("postgresql://u@h/d?connect_timeout=3")
    assert seen == [{"connect_timeout": pool_db.CONNECT_TIMEOUT_S}, {}]


# -- refusals by a server --------------------------------------------------------------------


def test_a_refused_login_is_one_line(pg_databases, capsys):
    role = f"alwork_pw_{uuid.uuid4().hex[:8]}"
    plain_sql.execute(pg_databases.admin_url, [f"CREATE ROLE {role} LOGIN PASSWORD 'right'"])
    try:
        wrong = pg_databases.admin.set(username=role, password="wrong").render_as_string(hide_password=False)
        try:
            engine = open_db(wrong, create=True)
        except AlworkError as exc:
            message = str(exc)
        else:  # a server that trusts every login cannot refuse a password
            engine.dispose()
            pytest.skip(f"the server at {pg_databases.admin.host}:{pg_databases.admin.port} accepts any password")
        assert message.startswith(f"cannot connect to the database at postgresql+psycopg://{role}:***@")
        assert f'password authentication failed for user "{role}"' in message
        assert "wrong" not in message  # the password is never shown
        assert "password authentication failed" in refused(capsys, wrong)
    finally:
        plain_sql.execute(pg_databases.admin_url, [f"DROP ROLE {role}"])


def test_a_database_that_does_not_exist_is_one_line_saying_to_create_it(pg_databases, capsys):
    url = pg_databases.admin.set(database="alwork_no_such_db").render_as_string(hide_password=False)
    with pytest.raises(AlworkError, match=r'database "alwork_no_such_db" does not exist \(create it first, '
                                          r"e\.g\. `createdb alwork_no_such_db`"):
        open_db(url, create=True)
    assert "does not exist" in refused(capsys, url)


def test_a_database_with_other_tables_is_refused_and_left_alone(pg_url, capsys):
    plain_sql.execute(pg_url, ["CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)",
                               "INSERT INTO customers VALUES (1, 'ada')"])
    for create in (False, True):
        with pytest.raises(AlworkError, match=r"is not an alwork database \(it has tables customers but no "
                                              r"alwork_schema table\)"):
            open_db(pg_url, create=create)
    assert "is not an alwork database" in refused(capsys, pg_url)
    assert plain_sql.tables(pg_url) == ["customers"]
    assert plain_sql.q(pg_url, "SELECT * FROM customers") == [(1, "ada")]


def test_an_empty_database_is_made_alworks_only_when_asked(pg_url, monkeypatch, capsys):
    with pytest.raises(AlworkError, match=r"is not an alwork database \(it is empty; run `alwork init`"):
        open_db(pg_url)
    assert plain_sql.tables(pg_url) == []
    # Nothing of SQLite's (file checks, WAL) runs on a server URL.
    monkeypatch.setattr(pool_db, "_ensure_wal", lambda engine: pytest.fail("PRAGMA on PostgreSQL"))
    monkeypatch.setattr(pool_db, "_check_sqlite_file", lambda *a: pytest.fail("file check on PostgreSQL"))
    open_db(pg_url, create=True).dispose()
    assert "alwork_schema" in plain_sql.tables(pg_url) and "locks" in plain_sql.tables(pg_url)
    assert main(["db", "current", "--db", pg_url]) == 0
    head = f"revision {history().head} = schema {SCHEMA_VERSION}"
    assert capsys.readouterr().out == f"{head} (current; this alwork writes {head})\n"


def test_a_newer_schema_is_refused_unchanged(pg_url):
    open_db(pg_url, create=True).dispose()
    plain_sql.execute(pg_url, [f"UPDATE alwork_schema SET version = {SCHEMA_VERSION + 1}"])
    before = plain_sql.dump(pg_url)
    with pytest.raises(AlworkError, match=rf"newer alwork \(schema {SCHEMA_VERSION + 1} > {SCHEMA_VERSION}\)"):
        open_db(pg_url)
    assert plain_sql.dump(pg_url) == before


def test_a_role_that_may_not_create_tables_is_one_line(pg_databases, pg_url):
    """PostgreSQL 15 lets only a database's owner create tables in its 'public' schema."""
    role = f"alwork_ro_{uuid.uuid4().hex[:8]}"
    admin = pg_databases.admin_url
    plain_sql.execute(admin, [f"CREATE ROLE {role} LOGIN PASSWORD 'pw'"])
    try:
        plain_sql.execute(pg_url, ["REVOKE CREATE ON SCHEMA public FROM PUBLIC"])
        url = make_url(pg_url).set(username=role, password="pw").render_as_string(hide_password=False)
        with pytest.raises(AlworkError, match=r"cannot create alwork's tables in .*: permission denied for schema public"):
            open_db(url, create=True)
        assert plain_sql.tables(pg_url) == []  # DDL is transactional: nothing half made
    finally:
        plain_sql.execute(admin, [f"DROP ROLE {role}"])  # it owns nothing: no object to drop first


# -- the lock's compare-and-swap ----------------------------------------------------------------


def test_three_takeovers_of_one_stale_lock_one_swap_succeeds(pg_url, monkeypatch):
    """Every racer reads the stale row before any of them writes (a barrier after the
    read), so all three try ``UPDATE ... WHERE token = <old>``: PostgreSQL makes two wait
    for the first one's row lock, and after its commit they match nothing, look again and
    find a live holder. (SQLite cannot be held like this: its BEGIN IMMEDIATE already
    lets one racer in at a time; the process race in test_pool_db covers both.)"""
    import threading
    from datetime import timedelta

    from alwork.pool import acquire_lock, create_experiment
    from alwork.pool import lock as lock_mod
    from alwork.pool.db import transaction
    from alwork.pool.schema import Lock, utcnow

    engine = open_db(pg_url, create=True)
    with transaction(engine) as session:
        create_experiment(session, "e", 1, {})
    now = utcnow()
    with transaction(engine) as s:
        s.add(Lock(experiment_id=1, token="x" * 32, pid=12345, host="elsewhere", purpose="round",
                   round_index=3, acquired=now - timedelta(seconds=700), heartbeat=now - timedelta(seconds=600)))
    racers = 3
    barrier = threading.Barrier(racers, timeout=30)
    first_look = threading.local()
    calls: list[str | None] = []
    real = lock_mod.stale_reason

    def held_after_reading(row, now, stale_after_s, host):  # type: ignore[no-untyped-def]
        reason = real(row, now, stale_after_s, host)
        calls.append(reason)
        if not getattr(first_look, "done", False):
            first_look.done = True
            barrier.wait()  # everyone has read the stale row now
        return reason

    monkeypatch.setattr(lock_mod, "stale_reason", held_after_reading)
    outcomes: list[object] = []

    def race() -> None:
        try:
            outcomes.append(acquire_lock(engine, "e", round_index=7, heartbeat=False))
        except AlworkError as exc:
            outcomes.append(exc)

    threads = [threading.Thread(target=race) for _ in range(racers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    winners = [o for o in outcomes if not isinstance(o, Exception)]
    losers = [o for o in outcomes if isinstance(o, Exception)]
    assert len(winners) == 1 and len(losers) == racers - 1, outcomes
    assert winners[0].taken_over == "took over the lock of pid 12345 on elsewhere (no heartbeat for 600 s)"
    for exc in losers:
        assert str(exc).startswith(f"experiment 'e' is busy: round 7 running in pid {os.getpid()} ")
    # Three first looks at the stale row, then one more by each loser whose swap failed.
    assert len(calls) == racers + (racers - 1)
    assert calls[:racers] == ["no heartbeat for 600 s"] * racers and calls[racers:] == [None] * (racers - 1)
    winners[0].release()
    engine.dispose()


# -- the server restarted in the middle of a round ---------------------------------------------


@pytest.fixture(scope="module")
def restart_reference(own_pg_server, tmp_path_factory):
    """Round 1 of :data:`PLAN` run without interruption on the private server, as rows."""
    url = _new_database(own_pg_server)
    work = tmp_path_factory.mktemp("restart_reference") / "work"
    make_experiment(url, "e", work, seed=SEED)
    engine = open_db(url)
    run_round(engine, "e", DeterministicBackend(work), PLAN)
    engine.dispose()
    return {k: f(url) for k, f in ROUND1.items()}


def _new_database(server) -> str:
    name = f"alwork_restart_{uuid.uuid4().hex[:12]}"
    plain_sql.execute(server.url, [f'CREATE DATABASE "{name}"'], atomic=False)
    return make_url(server.url).set(database=name).render_as_string(hide_password=False)


@pytest.fixture
def restart_exp(own_pg_server, tmp_path):
    """Experiment 'e' after round 0 in a new database of the private server: (url, work)."""
    url = _new_database(own_pg_server)
    work = tmp_path / "work"
    make_experiment(url, "e", work, seed=SEED)
    yield url, work
    plain_sql.forget(url)
    plain_sql.execute(own_pg_server.url, [f'DROP DATABASE "{make_url(url).database}" WITH (FORCE)'], atomic=False)


def _same_round_as_uninterrupted(url: str, reference: dict) -> None:
    check_invariants(url, box_budget=30)
    for name, read in ROUND1.items():
        assert read(url) == reference[name], name
    assert plain_sql.q(url, "SELECT COUNT(*) FROM locks") == [(0,)]


# Inside a step's writing transaction (its rows sent, COMMIT not yet): the restart cuts
# the connection under it, so the step fails and is rolled back.
@pytest.mark.parametrize("point", ["score:inside", "select:inside", "label:inside", "train:inside",
                                   "evaluate:inside", "done:inside"])
def test_a_restart_inside_a_step_fails_it_cleanly_and_a_rerun_finishes_the_round(
        point, own_pg_server, restart_exp, restart_reference):
    url, work = restart_exp
    engine = open_db(url)
    undo = at_crash_point(point, own_pg_server.restart)
    try:
        with pytest.raises(DatabaseUnavailable) as info:
            run_round(engine, "e", DeterministicBackend(work), PLAN)
    finally:
        undo()
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("lost the connection to the database at postgresql+psycopg://postgres@127.0.0.1:")
    assert message.endswith("so run the command again to resume")
    # The step was rolled back, the lock given back; the same engine (its pool refilled
    # with fresh connections) finishes the round as an uninterrupted run did.
    assert plain_sql.q(url, "SELECT status FROM rounds WHERE round_index = 1") != [("done",)]
    assert plain_sql.q(url, "SELECT COUNT(*) FROM locks") == [(0,)]
    resumed = run_round(engine, "e", DeterministicBackend(work), PLAN)
    engine.dispose()
    assert (resumed.round_index, resumed.status) == (1, "done")
    _same_round_as_uninterrupted(url, restart_reference)


def test_a_restart_between_steps_is_not_even_noticed(own_pg_server, restart_exp, restart_reference):
    """Between two transactions no connection is in use: the pool's pre-ping replaces the
    dead ones at the next checkout, and the round goes on in the same call."""
    url, work = restart_exp
    engine = open_db(url)
    undo = at_crash_point("train:before", own_pg_server.restart)
    try:
        result = run_round(engine, "e", DeterministicBackend(work), PLAN)
    finally:
        undo()
        engine.dispose()
    assert (result.round_index, result.status, result.resumed_from) == (1, "done", None)
    _same_round_as_uninterrupted(url, restart_reference)


def test_a_server_down_until_after_the_round_failed_leaves_a_lock_this_process_takes_back(
        own_pg_server, restart_exp, restart_reference):
    """Stopped (not restarted) inside a step: the step fails, and so does giving the lock
    back. Once the server is up again, a rerun in the same process (whose pid is alive,
    so the dead-pid rule cannot help) takes the left-behind lock at once."""
    url, work = restart_exp
    engine = open_db(url)
    undo = at_crash_point("label:inside", own_pg_server.stop)
    try:
        with pytest.raises(DatabaseUnavailable, match=r"^lost the connection to the database at "):
            run_round(engine, "e", DeterministicBackend(work), PLAN)
    finally:
        undo()
        own_pg_server.start()  # on the same port: the URL still holds
    assert plain_sql.q(url, "SELECT pid FROM locks") == [(os.getpid(),)]
    resumed = run_round(engine, "e", DeterministicBackend(work), PLAN)
    engine.dispose()
    assert (resumed.round_index, resumed.status, resumed.resumed_from) == (1, "done", "selected")
    assert resumed.notes[0] == (f"took over the lock of pid {os.getpid()} on {this_host()} "
                                "(left behind by this process)")
    _same_round_as_uninterrupted(url, restart_reference)


def test_a_restart_under_a_round_process_is_one_line_and_the_rerun_finishes(
        own_pg_server, restart_exp, restart_reference, tmp_path):
    """The same from outside: the round's process pauses inside the selection's
    transaction, the server restarts, the process ends with one line (exit 1), and the
    next run finishes the round."""
    url, work = restart_exp
    gate = tmp_path / "gate"
    gate.mkdir()
    strategy, flag, amount = SPEC
    args = [sys.executable, str(DRIVER), url, "e", str(work), "--strategy", strategy, flag, str(amount),
            "--chunk", "7"]
    proc = subprocess.Popen(args, env={**os.environ, PAUSE_ENV: "select:inside", BLOCK_ENV: str(gate)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_file(gate / "paused", proc)
        own_pg_server.restart()
    finally:
        (gate / "go").touch()
        out, err = proc.communicate(timeout=120)
    assert (proc.returncode, out) == (1, ""), err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("error: lost the connection to the database at ")
    rerun = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert (rerun.returncode, rerun.stdout) == (0, "round 1 done\n"), rerun.stderr
    _same_round_as_uninterrupted(url, restart_reference)


def _wait_for_file(path: Path, proc: subprocess.Popen, timeout: float = 60) -> None:
    import time

    deadline = time.monotonic() + timeout
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.02)
