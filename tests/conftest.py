"""Shared test fixtures."""

import os
import shutil
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
from sqlalchemy.engine import make_url

import plain_sql

# pytester runs a throw-away pytest session in-process (test_kitti checks the CI rule of
# kitti_dir with it, far faster than a pytest subprocess).
pytest_plugins = ["pytester"]

# docs/conventions.md section 7: the frames live in the shared folder beside the repository, which
# CI provides on its fresh clone as ../shared.
DEFAULT_KITTI_DIR = Path(__file__).resolve().parents[2] / "shared/data/kitti/training"


@pytest.fixture
def kitti_dir() -> Path:
    """The three real KITTI frames (``ALWORK_KITTI_DIR``, else ``shared/data/kitti/training``
    beside the repository). Without them the test is skipped on a developer's machine but
    fails when ``CI`` is set: there the data is always present, so its absence means the
    KITTI tests would silently stop running."""
    env = os.environ.get("ALWORK_KITTI_DIR")
    path = Path(env) if env else DEFAULT_KITTI_DIR
    if not (path / "velodyne").is_dir():
        where = "ALWORK_KITTI_DIR" if env else "the shared folder beside the repository"
        message = f"real KITTI frames not found at {path} (from {where})"
        if os.environ.get("CI"):
            pytest.fail(f"{message}; CI is set, and CI must run the real-data tests", pytrace=False)
        pytest.skip(message)
    return path


# -- test times -----------------------------------------------------------------------------

TIMES_ENV = "ALWORK_TEST_TIMES"


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With ``ALWORK_TEST_TIMES=FILE``, append ``cpu_s<TAB>wall_s<TAB>node id`` per test
    (setup, call and teardown, a module fixture counted in its first test). CPU seconds
    (this process and the subprocesses it waited for, not Ray's workers) barely change
    with the machine's load, so they rank tests on a busy machine too; with one torch
    thread they are about the seconds a test takes on an idle one."""
    path = os.environ.get(TIMES_ENV)
    if not path:
        yield
        return
    cpu, wall = _cpu_seconds(), time.monotonic()
    yield
    with open(path, "a") as fh:
        fh.write(f"{_cpu_seconds() - cpu:.2f}\t{time.monotonic() - wall:.2f}\t{item.nodeid}\n")


# -- the tiny configs and the deterministic backend ----------------------------------------


@pytest.fixture
def tiny_experiment(tmp_path) -> Callable[..., Path]:
    """Writes the tiny experiment (``tiny.EXPERIMENT``, data under ``tmp_path/data``) to
    ``tmp_path/NAME`` (``tiny.toml``), with changes as ``tiny.tiny`` takes them:
    ``tiny_experiment(train={"steps": 2})``. Returns the file's path."""
    from tiny import EXPERIMENT, write_tiny

    def write(name: str = "tiny.toml", **changes) -> Path:
        return write_tiny(tmp_path / name, EXPERIMENT, tmp_path, **changes)

    return write


@pytest.fixture
def tiny_study(tmp_path) -> Callable[..., Path]:
    """Writes the tiny study (``tiny.STUDY``: data under ``tmp_path/data``, reports under
    ``tmp_path/reports``) to ``tmp_path/NAME`` (``study.toml``), with changes as
    ``tiny.tiny`` takes them. Returns the file's path."""
    from tiny import STUDY, write_tiny

    def write(name: str = "study.toml", **changes) -> Path:
        return write_tiny(tmp_path / name, STUDY, tmp_path, **changes)

    return write


@pytest.fixture
def deterministic_backend(tmp_path):
    """``pool_driver.DeterministicBackend`` writing its checkpoints to ``tmp_path/work``:
    scores fixed by frame key and round, so that two runs agree bit for bit."""
    from pool_driver import DeterministicBackend

    return DeterministicBackend(tmp_path / "work")


@pytest.fixture(scope="session")
def finished_tiny_study(tmp_path_factory):
    """The tiny study of ``tests/study/test_study.py`` run once per session with one worker: the
    reference that the resumed, the parallel and the rerun studies are compared with."""
    from tiny import run_tiny_study

    return run_tiny_study(tmp_path_factory.mktemp("study"))


# -- databases: SQLite and PostgreSQL --------------------------------------------------

PG_ENV = "ALWORK_TEST_PG"
PG_HOW = (
    f"set {PG_ENV} to a server URL whose user may create databases, e.g. "
    "postgresql://postgres@127.0.0.1:5432/postgres (`python tests/pg_server.py start DIR` "
    "starts a throwaway one and prints its URL; .ci/run does that)"
)


class PgDatabases:
    """Makes an empty database per test on the server ``ALWORK_TEST_PG`` names, and drops
    them all again (``WITH (FORCE)``: a killed round's connection may still linger)."""

    def __init__(self, admin_url: str) -> None:
        self.admin = make_url(admin_url)
        self.made: list[str] = []

    @property
    def admin_url(self) -> str:
        """The server's URL as given (password included)."""
        return self.admin.render_as_string(hide_password=False)

    def _admin(self, sql: str) -> None:
        # CREATE / DROP DATABASE cannot run inside a transaction block.
        plain_sql.execute(self.admin_url, [sql], atomic=False)

    def create(self) -> str:
        """A new empty database; returns its URL (same server, user and password)."""
        name = f"alwork_test_{uuid.uuid4().hex[:12]}"
        self._admin(f'CREATE DATABASE "{name}"')
        self.made.append(name)
        return self.admin.set(database=name).render_as_string(hide_password=False)

    def drop(self, url: str) -> None:
        plain_sql.forget(url)
        name = make_url(url).database
        self._admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        if name in self.made:
            self.made.remove(name)

    def drop_all(self) -> None:
        for name in list(self.made):
            self.drop(self.admin.set(database=name).render_as_string(hide_password=False))


def _pg_unavailable(message: str) -> None:
    """Skip, or fail where CI is set: CI always has a server (.ci/run starts one), so a
    skip there would hide that the PostgreSQL tests stopped running."""
    if os.environ.get("CI"):
        pytest.fail(f"{message}; CI is set, and CI must run the PostgreSQL tests", pytrace=False)
    pytest.skip(message)


@pytest.fixture(scope="session")
def pg_databases():
    """The server of ``ALWORK_TEST_PG`` as a :class:`PgDatabases`. Unset: the PostgreSQL
    tests are skipped (failed under CI). Set but unusable: they fail, never skip."""
    admin = os.environ.get(PG_ENV)
    if not admin:
        _pg_unavailable(f"no PostgreSQL server for the PostgreSQL tests: {PG_HOW}")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        pytest.fail(f"{PG_ENV} is set but psycopg is missing: pip install -e '.[postgres]'", pytrace=False)
    try:
        plain_sql.q(admin, "SELECT 1")
    except Exception as exc:  # any driver error: report it, the tests cannot run
        shown = make_url(admin).render_as_string(hide_password=True)
        pytest.fail(f"{PG_ENV}={shown} cannot be used: {exc}", pytrace=False)
    dbs = PgDatabases(admin)
    yield dbs
    dbs.drop_all()


class DatabaseFactory:
    """Makes empty databases of one kind ('sqlite' files or 'postgresql' databases)."""

    def __init__(self, kind: str, make: Callable[[], str]) -> None:
        self.kind = kind
        self._make = make

    def __call__(self) -> str:
        return self._make()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    """The URL of an empty database, once on SQLite (a file in tmp_path) and once on
    PostgreSQL (a database made for this test on the ``ALWORK_TEST_PG`` server)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'pool.sqlite'}"
        return
    dbs = request.getfixturevalue("pg_databases")
    url = dbs.create()
    yield url
    dbs.drop(url)


@pytest.fixture
def new_database(db_url, request, tmp_path_factory) -> DatabaseFactory:
    """More empty databases of ``db_url``'s kind (a reference run beside the test's own)."""
    if db_url.startswith("sqlite"):
        return DatabaseFactory("sqlite", lambda: f"sqlite:///{tmp_path_factory.mktemp('db') / 'pool.sqlite'}")
    return DatabaseFactory("postgresql", request.getfixturevalue("pg_databases").create)


@pytest.fixture
def pg_url(pg_databases):
    """An empty PostgreSQL database (PostgreSQL-only tests)."""
    url = pg_databases.create()
    yield url
    pg_databases.drop(url)


@pytest.fixture(scope="module")
def own_pg_server(pg_databases):
    """A private throwaway server (tests that restart it must not restart the shared
    one): a :class:`pg_server.PgServer` started in a temporary directory, deleted after."""
    from pg_server import PgServerError, temporary_server

    try:
        server = temporary_server()
    except PgServerError as exc:
        _pg_unavailable(f"cannot run a private PostgreSQL server: {exc}")
    try:
        server.start()
        yield server
    finally:
        try:
            server.stop()
        finally:
            shutil.rmtree(server.root, ignore_errors=True)
