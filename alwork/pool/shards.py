"""Ray for the pool: a Ray session, task resources, and MC scoring in K shards.

``alwork round --score-workers K`` wraps the round's backend in a :class:`ShardedScorer`:
a :class:`~alwork.pool.backend.Backend` whose ``score`` hands one chunk of frames to K Ray
tasks, and whose ``train`` and ``evaluate`` are the wrapped backend's. The round's score
step (:meth:`alwork.pool.steps.RoundSteps.score`) is not changed by this: it still pages
the pool, calls ``score`` once per chunk and writes each chunk's rows in its own
transaction, with the same crash points and timings. Only the scoring of one chunk is
spread over workers; the driver writes. Each task builds its own backend (``make_backend``,
sent to it pickled), so the worker loads the checkpoint itself (from the path the round
verified: a worker on another machine needs the runs folder on shared storage).

Sharding keeps the scores bit for bit: a frame's MC-dropout masks are seeded by its frame
id, and a shard is made of whole scoring batches of the one-process run (``align``
frames, ``[scoring] batch_size``), so every forward pass sees the same batch of frames as
it would in one process.

The study executor (:mod:`alwork.study.executor`) uses the session and resource helpers
here too; the pool package stays free of the model (``make_backend`` is the caller's).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd

from alwork.errors import AlworkError
from alwork.pool.backend import Backend, Evaluation, checked_evaluation
from alwork.pool.store import FrameRef

INSTALL_RAY = "pip install -e '.[ray]'"
# Ray re-runs a task whose worker process died (killed, out of memory) this many times.
MAX_RETRIES = 3


def require_ray(what: str) -> Any:
    """The ``ray`` module, or a one-line :class:`AlworkError` naming the extra to install
    (``what``: the option that needs it, e.g. ``"--executor ray"``)."""
    try:
        import ray
    except ImportError:
        raise AlworkError(f"{what} needs Ray, which is not installed: {INSTALL_RAY}") from None
    return ray


@contextmanager
def ray_session(address: str | None, what: str) -> Iterator[Any]:
    """A connected ``ray`` module: a session already open in this process (a test's, a
    script's; left open), else ``ray.init(address)``, shut down on exit. ``address``
    None starts a local Ray on this machine's cores (or joins ``$RAY_ADDRESS``)."""
    ray = require_ray(what)
    if ray.is_initialized():
        yield ray
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no prompt, nothing sent out
    # A local Ray needs no dashboard (and the plain 'ray' wheel has none to start).
    options: dict[str, Any] = {} if address else {"include_dashboard": False}
    try:
        ray.init(address=address, **options)
    except Exception as exc:  # noqa: BLE001 - any failure to start or connect is one line
        where = f" at {address!r}" if address else ""
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise AlworkError(f"{what}: cannot start or reach Ray{where}: {first}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def task_resources(ray: Any, n: int, device: str | None) -> dict[str, float]:
    """``num_cpus`` and ``num_gpus`` of each of ``n`` concurrent tasks.

    The cluster's CPUs are shared ``n`` ways, at most one node's worth (a task runs on one
    node, and asking more than any node has would never schedule). Tasks get a GPU share,
    ``1 / n`` of one (at most a whole GPU), when the cluster has GPUs and ``device`` is
    not 'cpu': Ray hides the GPUs from a task that asks for none. That path is not run on
    the CPU machines the tests use.
    """
    total = ray.cluster_resources()
    node_cpus = max((node["Resources"].get("CPU", 0.0) for node in ray.nodes() if node.get("Alive")),
                    default=1.0)
    cpus = max(1, min(int(total.get("CPU", 1.0)) // max(1, n), int(node_cpus)))
    gpus = 0.0
    if device != "cpu" and total.get("GPU", 0.0) > 0:
        # Ray takes fractions to 4 decimals; rounding down keeps n shares within one GPU.
        gpus = math.floor(min(1.0, total["GPU"] / max(1, n)) * 1e4) / 1e4
    return {"num_cpus": float(cpus), "num_gpus": gpus}


def shard_groups(n_frames: int, shards: int, align: int) -> list[list[int]]:
    """Positions ``0 .. n_frames - 1`` dealt to ``shards`` shards in runs of ``align``.

    Run ``g`` (positions ``g * align`` up to the next run) goes to shard ``g % shards``;
    shards that get nothing are left out. E.g. 10 frames, 2 shards, align 4:
    ``[[0, 1, 2, 3, 8, 9], [4, 5, 6, 7]]``. Each shard then scores whole batches of the
    one-process run (the short last run is the last of its shard).
    """
    if shards < 1 or align < 1:
        raise ValueError(f"shards and align must be >= 1, got {shards} and {align}")
    out: list[list[int]] = [[] for _ in range(shards)]
    for g, start in enumerate(range(0, n_frames, align)):
        out[g % shards].extend(range(start, min(start + align, n_frames)))
    return [s for s in out if s]


def _score_shard(make_backend: Callable[[], Backend], checkpoint: str, frames: list[FrameRef],
                 threads: int) -> pd.DataFrame:
    """One Ray task: score ``frames`` with a backend of its own, on ``threads`` torch threads."""
    from alwork.process_setup import set_up_process

    set_up_process(max(1, threads))  # the shard worker's edge
    return make_backend().score(Path(checkpoint), frames)


class ShardedScorer:
    """A backend that scores each chunk in ``shards`` Ray tasks and trains and evaluates
    with ``backend``. Needs an open Ray session (:func:`ray_session`).

    Args:
        backend: the round's backend (train / evaluate run in this process).
        make_backend: builds a backend in a worker; pickled, so a module-level callable
            or ``functools.partial`` of one.
        shards: tasks per chunk (>= 1).
        align: frames per scoring batch of the backend (see the module docstring).
        resources: Ray options of each task (``num_cpus``, ``num_gpus``); its torch
            threads are ``num_cpus``.
    """

    def __init__(self, backend: Backend, make_backend: Callable[[], Backend], shards: int, *,
                 align: int = 1, resources: dict[str, float] | None = None) -> None:
        if shards < 1:
            raise ValueError(f"shards must be >= 1, got {shards}")
        self.backend = backend
        self.make_backend = make_backend
        self.shards = shards
        self.align = max(1, int(align))
        self.resources = dict(resources or {"num_cpus": 1.0})
        self._task: Any = None  # the remote function, made on first use (Ray is open then)

    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        """The scores of ``frames``, one row each in the order given (as the wrapped
        backend would return them)."""
        import ray

        if not frames:
            return self.backend.score(checkpoint, frames)
        threads = int(self.resources.get("num_cpus", 1))
        if self._task is None:
            self._task = ray.remote(_score_shard).options(max_retries=MAX_RETRIES, **self.resources)
        refs = [self._task.remote(self.make_backend, str(checkpoint), [frames[i] for i in part], threads)
                for part in shard_groups(len(frames), self.shards, self.align)]
        try:
            parts = ray.get(refs)
        except ray.exceptions.RayTaskError as exc:
            raise exc.cause from None  # the backend's own error, as in one process
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.OutOfMemoryError,
                ray.exceptions.NodeDiedError) as exc:
            raise AlworkError(
                f"a scoring worker died {MAX_RETRIES + 1} times ({type(exc).__name__}); the chunks "
                "already scored are kept, run the round again to resume"
            ) from None
        return _in_order(parts, frames)

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        return self.backend.train(labeled, init_checkpoint, round_index)

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> int | None:
        return self.backend.planned_steps(labeled, round_index, from_checkpoint)

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        return checked_evaluation(self.backend.evaluate(checkpoint, split, frames), self.backend)


def _in_order(parts: Sequence[pd.DataFrame], frames: list[FrameRef]) -> pd.DataFrame:
    """The shards' tables as one, its rows in the order of ``frames`` (rows of frames not
    asked for go last: :func:`alwork.pool.backend.score_rows` then refuses them)."""
    table = pd.concat(list(parts), ignore_index=True)
    position = {f.id: i for i, f in enumerate(frames)}
    order = table["frame_id"].map(lambda v: position.get(int(v), len(frames))).to_numpy()
    return table.iloc[order.argsort(kind="stable")].reset_index(drop=True)


@contextmanager
def sharded_scoring(backend: Backend, make_backend: Callable[[], Backend], workers: int, *,
                    align: int, device: str | None, address: str | None = None) -> Iterator[Backend]:
    """``backend`` itself for one worker (today's in-process path, Ray not imported); else
    a :class:`ShardedScorer` of ``workers`` shards in a Ray session (``address``: a
    cluster's, None: a local Ray). No Ray installed: a one-line :class:`AlworkError`."""
    if workers <= 1:
        yield backend
        return
    what = f"--score-workers {workers}"
    with ray_session(address, what) as ray:
        yield ShardedScorer(backend, make_backend, workers, align=align,
                            resources=task_resources(ray, workers, device))
