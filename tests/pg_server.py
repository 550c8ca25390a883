"""A throwaway PostgreSQL server for the tests: ``initdb`` in a temporary directory,
listening on 127.0.0.1 only, on a free port, stopped and deleted at the end.

Standard library only, so ``.ci/run`` can start one before the virtual environment
exists. PostgreSQL refuses to run as root, so under root every server command runs as
the ``postgres`` user (``runuser``), and the directory is handed to that user.

Authentication: the ``postgres`` superuser is trusted (the tests connect as it and make
one database per test); every other role must give its password (scram-sha-256), so a
test can check what a wrong password does.

As a script (what ``.ci/run`` does)::

    python tests/pg_server.py start DIR     # prints postgresql://postgres@127.0.0.1:PORT/postgres
    python tests/pg_server.py restart DIR
    python tests/pg_server.py stop DIR      # stops it; DIR is left for the caller to delete
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

BINDIR_ENV = "ALWORK_PG_BINDIR"
SUPERUSER = "postgres"
# Durability is of no use to a server deleted after the run; these make it several times
# faster on a slow disk.
FAST_SETTINGS = {"fsync": "off", "synchronous_commit": "off", "full_page_writes": "off"}
HBA = (
    "local all all trust\n"
    f"host all {SUPERUSER} 127.0.0.1/32 trust\n"
    "host all all 127.0.0.1/32 scram-sha-256\n"
)


class PgServerError(RuntimeError):
    """The server could not be set up, started or stopped (the message has its log)."""


def find_bindir() -> Path:
    """Where ``initdb`` and ``pg_ctl`` are: ``$ALWORK_PG_BINDIR``, the PATH, or Debian's
    versioned ``/usr/lib/postgresql/<N>/bin`` (not on the PATH there), newest first."""
    env = os.environ.get(BINDIR_ENV)
    if env:  # asked for: that one or none
        if (Path(env) / "initdb").is_file() and (Path(env) / "pg_ctl").is_file():
            return Path(env)
        raise PgServerError(f"{BINDIR_ENV}={env} holds no initdb and pg_ctl")
    candidates = []
    on_path = shutil.which("initdb")
    if on_path:
        candidates.append(Path(on_path).parent)
    debian = glob.glob("/usr/lib/postgresql/*/bin")
    candidates += sorted((Path(p) for p in debian), key=lambda p: _version_key(p.parent.name), reverse=True)
    for path in candidates:
        if (path / "initdb").is_file() and (path / "pg_ctl").is_file():
            return path
    raise PgServerError(
        f"no PostgreSQL server binaries (initdb, pg_ctl) found; install postgresql or set {BINDIR_ENV}"
    )


def _version_key(name: str) -> tuple[int, ...]:
    return tuple(int(p) for p in name.split(".") if p.isdigit())


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PgServer:
    """One throwaway server whose files all live under ``root``.

    ``root/data`` is the cluster, ``root/server.log`` its log, ``root/port`` the port it
    was started on (so ``stop`` / ``restart`` from another process find it).
    """

    def __init__(self, root: Path, bindir: Path | None = None) -> None:
        self.root = Path(root)
        self.bindir = bindir or find_bindir()
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self._port_file = self.root / "port"

    # -- running the server's own commands -------------------------------------------

    def _as_owner(self, args: list[str]) -> list[str]:
        # initdb and postgres refuse root; any other user runs them itself.
        if os.geteuid() == 0:
            return ["runuser", "-u", SUPERUSER, "--", *args]
        return args

    def _run(self, tool: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        cmd = self._as_owner([str(self.bindir / tool), *args])
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=self.root)
        if proc.returncode != 0:
            log = self.log.read_text(errors="replace")[-2000:] if self.log.exists() else ""
            raise PgServerError(
                f"{tool} {' '.join(args)} failed ({proc.returncode}): "
                f"{(proc.stderr or proc.stdout).strip()}\n{log}"
            )
        return proc

    # -- life cycle ----------------------------------------------------------------------

    @property
    def port(self) -> int:
        return int(self._port_file.read_text())

    @property
    def url(self) -> str:
        """The superuser's URL, for making and dropping per-test databases."""
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/postgres"

    def init(self) -> None:
        """Create the cluster (UTF-8, C locale, the tests' authentication rules)."""
        self.root.mkdir(parents=True, exist_ok=True)
        if os.geteuid() == 0:
            # The postgres user must own its directory and be able to reach it.
            owner = pwd.getpwnam(SUPERUSER)
            os.chown(self.root, owner.pw_uid, owner.pw_gid)
        os.chmod(self.root, 0o700)
        self._run("initdb", "-D", str(self.data), "-U", SUPERUSER, "-A", "trust", "-E", "UTF8",
                  "--locale=C", "--no-sync", "--no-instructions")
        hba = self.data / "pg_hba.conf"
        self._write_as_owner(hba, HBA)

    def _write_as_owner(self, path: Path, text: str) -> None:
        path.write_text(text)
        if os.geteuid() == 0:
            owner = pwd.getpwnam(SUPERUSER)
            os.chown(path, owner.pw_uid, owner.pw_gid)

    def _options(self, port: int) -> str:
        # No Unix socket: its default directory may not exist here, and the tests use TCP.
        settings = {"listen_addresses": "127.0.0.1", "port": str(port), "unix_socket_directories": "''",
                    **FAST_SETTINGS}
        return " ".join(f"-c {k}={v}" for k, v in settings.items())

    def start(self, attempts: int = 3) -> str:
        """Start on a free port (retried if another process takes it first), or on the
        port it had, when it ran before (its URL stays valid); returns :attr:`url`."""
        if not self.data.is_dir():
            self.init()
        again = self._port_file.exists()
        error: PgServerError | None = None
        for _ in range(1 if again else attempts):
            port = self.port if again else free_port()
            self._write_as_owner(self._port_file, str(port))
            try:
                self._run("pg_ctl", "start", "-w", "-t", "60", "-D", str(self.data), "-l", str(self.log),
                          "-o", self._options(port))
                return self.url
            except PgServerError as exc:
                error = exc
        assert error is not None
        raise error

    def restart(self) -> None:
        """``pg_ctl restart -m fast``: every open connection is cut, the server comes back
        on the same port before this returns."""
        self._run("pg_ctl", "restart", "-w", "-t", "60", "-m", "fast", "-D", str(self.data),
                  "-l", str(self.log), "-o", self._options(self.port))

    def stop(self) -> None:
        """Stop the server if it runs (fast shutdown: open connections are cut)."""
        if (self.data / "postmaster.pid").exists():
            self._run("pg_ctl", "stop", "-w", "-t", "60", "-m", "fast", "-D", str(self.data))

    def __enter__(self) -> PgServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def temporary_server() -> PgServer:
    """A server object in a fresh directory under the system temp dir (not under pytest's
    tmp_path: that is private to root, and the postgres user could not reach it)."""
    bindir = find_bindir()  # before making the directory, so a refusal leaves nothing
    return PgServer(Path(tempfile.mkdtemp(prefix="alwork-pg-")), bindir)


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("start", "stop", "restart"):
        print("usage: pg_server.py start|stop|restart DIR", file=sys.stderr)
        return 2
    action, root = argv
    try:
        server = PgServer(Path(root))
        if action == "start":
            print(server.start())
        elif action == "restart":
            server.restart()
        else:
            server.stop()
    except (PgServerError, OSError, KeyError, subprocess.TimeoutExpired) as exc:
        print(f"pg_server: {action} failed: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
