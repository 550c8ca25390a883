"""Where a study's runs execute: processes on this machine, or Ray tasks.

``alwork study --executor local`` (the default) runs each batch of experiments in a pool
of spawned processes here; ``--executor ray`` runs each (strategy, seed) experiment as a
Ray task, on a local Ray or a cluster (``--address``). Either way the database is the only
state the runs share, and each run is brought to its target by
:func:`alwork.study.run.run_one`, which resumes from what the database says: a task run
again (Ray re-runs one whose worker died, up to :data:`MAX_RETRIES` times; a user reruns
the study) continues from its last committed step, as the round engine's crash-safe
steps allow.

Paths: a task resolves relative paths (the config's ``data.root``, a relative SQLite
URL) against the driver's working directory and writes checkpoints under the driver's
runs folder (``$ALWORK_RUNS`` or ``./runs``, made absolute). The database stores the
absolute paths of frames and checkpoints, so on a cluster both must be shared storage
mounted at the same path on every node (docs/scale-out.md).
"""

from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from alwork.errors import AlworkError, ConfigError
from alwork.process_setup import set_up_process
from alwork.pool.shards import MAX_RETRIES, ray_session, require_ray, task_resources

if TYPE_CHECKING:
    from alwork.study.design import Run

EXECUTORS = ("local", "ray")
RUN_THREADS = 1  # torch threads of each local run (see LocalExecutor)

# run_one's signature: (run, db, only_round0, device) -> one-line summary. The process it
# runs in was set up (set_up_process) for ``threads`` torch threads by the executor.
RunTask = Callable[..., str]


class Executor(Protocol):
    """Runs batches of a study's experiments; a context manager around the whole study."""

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...

    def run_batch(self, batch: list[Run], db: str | None, n: int, only_round0: bool,
                  device: str | None, task: RunTask) -> list[str]:
        """Summaries of ``batch`` run by ``task`` (:func:`alwork.study.run.run_one`), at most
        ``n`` at a time. A failing run does not stop its siblings; the batch then ends with
        an :class:`AlworkError` saying how to resume."""
        ...


class LocalExecutor:
    """Spawned processes on this machine, one torch thread each (one process: the runs go
    one after the other in this one).

    One thread whatever ``n`` and the core count: the thread count changes how float sums
    are split, so ``cores // n`` threads made a study's selections depend on ``--workers``
    and on the machine (a near-tie flipped between 1 and 2 workers). Parallelism comes
    from runs side by side, which on 2 cores beats one two-thread process anyway.
    """

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def run_batch(self, batch: list[Run], db: str | None, n: int, only_round0: bool,
                  device: str | None, task: RunTask) -> list[str]:
        return run_local(batch, db, n, RUN_THREADS, only_round0, device, task)


class RayExecutor:
    """Each run a Ray task; at most ``n`` in flight, each reserving ``1 / n`` of the
    cluster's CPUs (at most one node's) and, on GPUs, ``1 / n`` of a GPU
    (:func:`task_resources`), and computing on one torch thread (:data:`RUN_THREADS`).

    Args:
        address: a Ray cluster (``auto``, ``ray://host:10001``); None starts a local Ray
            (or uses a session this process already opened, which is then left open).
        task: what each task runs (default :func:`alwork.study.run.run_one`); tests
            pass a wrapper that dies once.
        max_retries: re-runs of a task whose worker process died.
    """

    def __init__(self, address: str | None = None, task: RunTask | None = None,
                 max_retries: int = MAX_RETRIES) -> None:
        self._ray = require_ray("--executor ray")  # refused before anything runs
        self.address = address
        self.task = task
        self.max_retries = max_retries
        self._session: Any = None

    def __enter__(self) -> RayExecutor:
        self._session = ray_session(self.address, "--executor ray")
        self._ray = self._session.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        session, self._session = self._session, None
        if session is not None:
            session.__exit__(*exc)

    def run_batch(self, batch: list[Run], db: str | None, n: int, only_round0: bool,
                  device: str | None, task: RunTask) -> list[str]:
        from alwork.names import runs_root
        from alwork.pool import resolve_url

        ray = self._ray
        n = max(1, n)
        resources = task_resources(ray, n, device)
        # One torch thread, as a local run: the same bits whatever --workers (the CPU share
        # is only reserved, so that no more than n tasks crowd a node).
        threads = RUN_THREADS
        remote = ray.remote(_ray_task).options(max_retries=self.max_retries, **resources)
        # Resolved here, so that every node uses the driver's database, runs folder and
        # working directory (not its own $ALWORK_DB, ./runs, cwd).
        shared = (resolve_url(db), str(runs_root()), os.getcwd())
        task = self.task or task
        todo, running = list(batch), {}
        results: list[str] = []
        failed: list[str] = []
        try:
            while todo or running:
                # A concurrency cap of its own: on a cluster the CPU shares alone would let
                # more than n tasks run at once.
                while todo and len(running) < n:
                    run = todo.pop(0)
                    running[remote.remote(task, run, threads, only_round0, device, *shared)] = run
                done, _ = ray.wait(list(running), num_returns=1)
                for ref in done:
                    run = running.pop(ref)
                    try:
                        results.append(ray.get(ref))
                    except Exception as exc:  # noqa: BLE001 - reported per run, then raised below
                        failed.append(run.name)
                        print(f"error: {run.name} failed: {self._one_line(exc)}", file=sys.stderr, flush=True)
        except BaseException:
            # Interrupted (Ctrl-C): stop the tasks still running; what they committed is kept.
            for ref in running:
                ray.cancel(ref)
            raise
        if failed:
            raise batch_failed(failed, len(batch))
        return results

    def _one_line(self, exc: BaseException) -> str:
        errors = self._ray.exceptions
        if isinstance(exc, errors.RayTaskError) and exc.cause is not None:
            return one_line(exc.cause)  # the run's own error, not Ray's wrapped traceback
        if isinstance(exc, (errors.WorkerCrashedError, errors.OutOfMemoryError, errors.NodeDiedError)):
            return (f"its Ray worker died {self.max_retries + 1} times (killed, or out of memory); "
                    "what it committed is kept")
        return one_line(exc)


def run_local(batch: list[Run], db: str | None, n: int, threads: int, only_round0: bool,
              device: str | None, task: RunTask) -> list[str]:
    """Summaries of ``batch`` run by ``n`` processes (in this one when ``n`` is 1).

    A failing run does not stop its siblings: each failure is printed as one line and the
    batch then ends with an :class:`AlworkError` that says how to resume. An interrupt
    (Ctrl-C, SIGINT to this process) stops the workers at once and is raised again; what
    they committed is kept and the same study command resumes. ``task`` runs one
    experiment (:func:`alwork.study.run.run_one`).
    """
    if n <= 1:
        set_up_process(threads)  # this process is the worker
        return [task(r, db, only_round0, device) for r in batch]
    results, failed = [], []
    # spawn, not fork: a forked child would inherit the parent's open files and threads
    # (SQLite connections, torch's thread pools), which neither supports.
    pool = ProcessPoolExecutor(n, mp_context=get_context("spawn"), initializer=set_up_process, initargs=(threads,))
    try:
        futures = {pool.submit(task, r, db, only_round0, device): r for r in batch}
        for future in as_completed(futures):
            try:
                results.append(future.result())
            except Exception as exc:  # noqa: BLE001 - reported per run, then raised below
                line = one_line(exc)
                failed.append(futures[future].name)
                print(f"error: {futures[future].name} failed: {line}", file=sys.stderr, flush=True)
    except BaseException:
        stop_workers(pool)
        raise
    pool.shutdown(wait=True)
    if failed:
        raise batch_failed(failed, len(batch))
    return results


def stop_workers(pool: ProcessPoolExecutor, grace_s: float = 10.0) -> None:
    """Drop ``pool``'s queued runs and end its workers now.

    ``shutdown`` alone waits for every run already handed to a worker (hours, in a study),
    and a SIGINT sent to this process only does not reach them. The rounds are crash-safe
    (a killed round resumes from its last committed step), so terminating is safe; the
    pool has no public way to reach its processes before Python 3.14.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in processes:
        proc.join(max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()


def batch_failed(failed: list[str], total: int) -> AlworkError:
    """The error a batch ends with when ``failed`` of its ``total`` runs failed."""
    return AlworkError(
        f"{len(failed)} of {total} runs failed ({', '.join(sorted(failed))}); "
        "run the same study command again to resume them"
    )


def one_line(exc: BaseException) -> str:
    if isinstance(exc, BrokenProcessPool):
        return "its worker process died (killed, or out of memory); what it committed is kept"
    text = str(exc).splitlines()[0] if str(exc) else ""
    return text if isinstance(exc, AlworkError) else f"{type(exc).__name__}: {text}".rstrip(": ")


def get_executor(executor: str | Executor = "local", address: str | None = None) -> Executor:
    """The executor named ``executor`` ('local', 'ray'), or ``executor`` itself."""
    if not isinstance(executor, str):
        return executor
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor: {executor!r} is not one of {', '.join(map(repr, EXECUTORS))}")
    if executor == "local":
        if address is not None:
            raise ConfigError("--address names a Ray cluster: use it with --executor ray")
        return LocalExecutor()
    return RayExecutor(address)


def _ray_task(task: RunTask, run: Run, threads: int, only_round0: bool, device: str | None,
              db: str, runs: str, cwd: str) -> str:
    """One run in a Ray worker, with the driver's database, runs folder and working
    directory (where the node has it: else relative paths resolve in the worker's own)."""
    os.environ["ALWORK_RUNS"] = runs
    if Path(cwd).is_dir():
        os.chdir(cwd)
    set_up_process(threads)
    wait_for_foreign_lock(db, run.name)
    return task(run, db, only_round0, device)


def wait_for_foreign_lock(db: str, name: str, stale_after_s: float | None = None,
                          poll_s: float = 5.0) -> float:
    """Wait (at most ``stale_after_s`` + ``poll_s`` seconds) while experiment ``name``'s lock
    is held from another host with a fresh heartbeat; returns the seconds waited.

    A task re-run on another node after its worker died finds the dead worker's lock: the
    lock's own rule frees it at once only on the holder's host (its pid is gone), elsewhere
    once its heartbeat is ``stale_after_s`` old. Without this wait the re-run would be
    refused as busy instead of resuming. A holder on this host is left to that rule.
    """
    from alwork.pool import open_db, transaction
    from alwork.pool.lock import DEFAULT_STALE_AFTER_S, lock_holder, this_host
    from alwork.pool.schema import utcnow

    limit = DEFAULT_STALE_AFTER_S if stale_after_s is None else stale_after_s
    t0 = time.monotonic()
    try:
        engine = open_db(db)
    except AlworkError:
        return 0.0  # the run itself opens (or creates) it and says what is wrong
    try:
        while time.monotonic() - t0 < limit + poll_s:
            try:
                with transaction(engine, read_only=True) as s:
                    row = lock_holder(s, name)
            except AlworkError:
                break  # no such experiment yet: nobody holds it
            if row is None or row.host == this_host():
                break
            if (utcnow() - row.heartbeat).total_seconds() > limit:
                break
            time.sleep(poll_s)
    finally:
        engine.dispose()
    return time.monotonic() - t0
