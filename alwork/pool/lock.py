"""The experiment lock: one process at a time moves an experiment forward.

The lock is a row in the ``locks`` table (one per experiment), so it works wherever the
database is, across processes and hosts. Its holder refreshes ``heartbeat`` from a
background thread. A lock may be taken over when it is stale:

- its heartbeat is older than ``stale_after_s`` seconds (a holder on any host that
  stopped, crashed or lost its network), or
- its holder is on this host and its pid no longer runs (a killed ``alwork round``; the
  next run takes over at once instead of waiting for the heartbeat to age).

- its holder is this very process, under a token no live :class:`ExperimentLock` of the
  process holds (a release that failed because the database server was down: the process
  runs on, so the pid rule cannot tell).

Taking over is a compare-and-swap on the old holder's token, so of two processes racing
for a stale lock exactly one wins: SQLite lets one writer in at a time (``BEGIN
IMMEDIATE``); on PostgreSQL (read committed) the second ``UPDATE ... WHERE token = old``
waits for the first one's row lock, re-reads the row after that commits, finds another
token and matches nothing; two first inserts of the row collide on its primary key.
Every step of a round re-checks the token inside the transaction that records the step
(:meth:`ExperimentLock.assert_held`), so a holder that was paused past the stale limit
and then resumed cannot write over its successor.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from datetime import datetime

from sqlalchemy import Engine, delete, select, update
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.pool.db import DatabaseUnavailable, is_memory_sqlite, transaction
from alwork.pool.schema import Lock, utcnow
from alwork.pool.store import get_experiment

DEFAULT_STALE_AFTER_S = 60.0

# Tokens of the locks this process holds now (ExperimentLock objects not yet released).
_HELD: set[str] = set()

log = logging.getLogger(__name__)


def this_host() -> str:
    return socket.gethostname()


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (a zombie counts as dead)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process, but it exists
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            # Field 3, after the parenthesised command name (which may hold spaces).
            state = fh.read().rsplit(")", 1)[1].split()[0]
        return state not in ("Z", "X")
    except (OSError, IndexError):
        return True


def _fmt_time(t: datetime) -> str:
    return t.strftime("%Y-%m-%d %H:%M:%S UTC")


def stale_reason(row: Lock, now: datetime, stale_after_s: float, host: str) -> str | None:
    """Why the lock in ``row`` may be taken over, or None if its holder looks alive."""
    age = (now - row.heartbeat).total_seconds()
    if age > stale_after_s:
        return f"no heartbeat for {age:.0f} s"
    if row.host == host and not pid_alive(row.pid):
        return f"pid {row.pid} is gone"
    if row.host == host and row.pid == os.getpid() and row.token not in _HELD:
        return "left behind by this process"
    return None


def busy_message(name: str, row: Lock, host: str) -> str:
    what = f"round {row.round_index}" if row.round_index is not None else row.purpose
    where = "" if row.host == host else f" on host {row.host}"
    return (
        f"experiment {name!r} is busy: {what} running in pid {row.pid}{where} since "
        f"{_fmt_time(row.acquired)} (last heartbeat {_fmt_time(row.heartbeat)})"
    )


class ExperimentLock:
    """A held experiment lock; use as a context manager or call :meth:`release`."""

    def __init__(
        self,
        engine: Engine,
        experiment_id: int,
        experiment_name: str,
        token: str,
        stale_after_s: float,
        taken_over: str | None,
        heartbeat: bool,
    ) -> None:
        self.engine = engine
        self.experiment_id = experiment_id
        self.experiment_name = experiment_name
        self.token = token
        self.stale_after_s = stale_after_s
        #: Why a previous holder's lock was taken over, None if the lock was free.
        self.taken_over = taken_over
        self._lost = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # In-memory SQLite has one connection shared by all threads and no other process
        # to keep out: a heartbeat there would only collide with the holder's own work.
        if heartbeat and not is_memory_sqlite(engine):
            self._thread = threading.Thread(
                target=self._beat, name=f"alwork-lock-{experiment_name}", daemon=True
            )
            self._thread.start()

    def _beat(self) -> None:
        interval = max(0.05, self.stale_after_s / 4)
        while not self._stop.wait(interval):
            try:
                with transaction(self.engine) as s:
                    held = self._touch(s)
            except (OperationalError, DatabaseUnavailable) as exc:
                # A busy database, or a server restarting, delays one beat; the stale limit
                # allows for several.
                log.debug("lock heartbeat skipped: %s", exc)
                continue
            if not held:
                self._lost.set()
                return

    def _touch(self, session: Session) -> bool:
        result = session.execute(
            update(Lock)
            .where(Lock.experiment_id == self.experiment_id, Lock.token == self.token)
            .values(heartbeat=utcnow())
        )
        return result.rowcount == 1

    def assert_held(self, session: Session) -> None:
        """Inside a writing transaction: refresh the heartbeat, or raise if the lock was lost.

        The UPDATE also row-locks the lock on PostgreSQL (and SQLite's write lock is
        already held), so no takeover can slip in before this transaction commits.
        """
        if self._lost.is_set() or not self._touch(session):
            self._lost.set()
            raise AlworkError(
                f"the lock on experiment {self.experiment_name!r} was taken over by another "
                "process; stopping without writing"
            )

    def set_round(self, session: Session, round_index: int) -> None:
        """Record which round the holder is running (shown to anyone refused the lock)."""
        self.assert_held(session)
        session.execute(
            update(Lock)
            .where(Lock.experiment_id == self.experiment_id, Lock.token == self.token)
            .values(round_index=round_index)
        )

    def release(self) -> None:
        """Stop the heartbeat and delete the lock row (if it is still ours).

        Should the delete fail (the database unreachable), the row stays behind; the next
        holder takes it over: from another process because this pid is gone, from this
        one because the token is no longer held.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        try:
            with transaction(self.engine) as s:
                s.execute(
                    delete(Lock).where(
                        Lock.experiment_id == self.experiment_id, Lock.token == self.token
                    )
                )
        finally:
            _HELD.discard(self.token)

    def __enter__(self) -> ExperimentLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def acquire_lock(
    engine: Engine,
    experiment: str,
    *,
    purpose: str = "round",
    round_index: int | None = None,
    stale_after_s: float = DEFAULT_STALE_AFTER_S,
    heartbeat: bool = True,
) -> ExperimentLock:
    """Take the lock on ``experiment``, taking over a stale one.

    Raises:
        AlworkError: 'experiment X is busy: round N running in pid P since ...' when a
            live holder has it; nothing is written then.
    """
    host, pid = this_host(), os.getpid()
    token = uuid.uuid4().hex
    # Registered before the row can exist: another thread of this process that reads the
    # row in between must not take it for one left behind.
    _HELD.add(token)
    try:
        return _acquire(engine, experiment, token, host, pid, purpose, round_index,
                        stale_after_s, heartbeat)
    except BaseException:
        _HELD.discard(token)
        raise


def _acquire(
    engine: Engine, experiment: str, token: str, host: str, pid: int, purpose: str,
    round_index: int | None, stale_after_s: float, heartbeat: bool,
) -> ExperimentLock:
    for _attempt in range(3):
        taken_over = None
        try:
            with transaction(engine) as s:
                exp = get_experiment(s, experiment)
                row = s.execute(
                    select(Lock).where(Lock.experiment_id == exp.id)
                ).scalar_one_or_none()
                now = utcnow()
                fields = dict(
                    token=token, pid=pid, host=host, purpose=purpose,
                    round_index=round_index, acquired=now, heartbeat=now,
                )
                if row is None:
                    s.add(Lock(experiment_id=exp.id, **fields))
                    s.flush()
                else:
                    reason = stale_reason(row, now, stale_after_s, host)
                    if reason is None:
                        raise AlworkError(busy_message(experiment, row, host))
                    # Read before the UPDATE: it synchronises the session, so ``row`` then
                    # holds the new holder's fields.
                    old_pid, old_host = row.pid, row.host
                    swapped = s.execute(
                        update(Lock)
                        .where(Lock.experiment_id == exp.id, Lock.token == row.token)
                        .values(**fields)
                    )
                    if swapped.rowcount != 1:
                        continue  # another process took it first: look again
                    taken_over = f"took over the lock of pid {old_pid} on {old_host} ({reason})"
                exp_id = exp.id
        except IntegrityError:
            continue  # a concurrent insert won the race: look again, report it as busy
        return ExperimentLock(
            engine, exp_id, experiment, token, stale_after_s, taken_over, heartbeat
        )
    raise AlworkError(f"experiment {experiment!r} is busy: could not take its lock")


def lock_holder(session: Session, experiment: str) -> Lock | None:
    """The current lock row of ``experiment`` (for status displays), or None, read in the
    caller's transaction."""
    exp = get_experiment(session, experiment)
    return session.execute(select(Lock).where(Lock.experiment_id == exp.id)).scalar_one_or_none()

