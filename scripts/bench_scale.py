"""Benchmark scale-out: pool scoring on Ray workers, and a large pool's database operations.

(a) MC scoring of a simulated experiment's pool (the shipped highway_to_urban grid, model
    and ``mc_samples``, round 0 trained a few steps), through the paths
    ``alwork round`` takes: the backend in this process (``--score-workers 1``) and
    :class:`alwork.pool.shards.ShardedScorer` over a local Ray with 1 and with 2 workers of
    one torch thread each (``--score-workers 2``); frames/s, the 2-to-1 worker ratio, and
    whether every path stored the same scores; the CPU each worker got while scoring and
    what two tasks can gain on this machine at all (pure Python, torch matmuls); the
    round trip of an empty Ray task.
(b) A pool of ``--frames`` frames (100,000) with synthetic scores (the score step with an
    instant backend, bench_pool.py's): seconds of ``select`` (the SQL top-k of mi, and
    random's array path), ``status`` and ``export``, on SQLite and, when ALWORK_TEST_PG
    names a server (``python tests/pg_server.py start DIR`` prints one), on PostgreSQL
    in a database made for the run and dropped after.

It prints Markdown tables and never asserts a time. On a machine shared with other jobs
the numbers move from run to run; say so next to them.

    python scripts/bench_scale.py [--pool 96] [--mc-samples 20] [--frames 100000]
                                  [--skip-scoring] [--skip-pool]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))  # bench_pool's instant backend

from bench_pool import InstantBackend, _timed  # noqa: E402

from alwork.process_setup import set_up_process
from alwork.pool import Budget, RoundPlan, add_frames, create_experiment, open_db, run_round  # noqa: E402


# -- (a) scoring ---------------------------------------------------------------------------


def _bench_settings(pool: int, mc_samples: int, root: Path):
    from alwork.study.design import load_study

    _, s = load_study(REPO / "configs" / "highway_to_urban_iid.toml")
    data = replace(s.data, root=str(root / "data"), labeled_highway=4, pool_urban=pool, pool_highway=0,
                   test_highway=1, test_urban=1)
    return replace(s, data=data, train=replace(s.train, steps=20, checkpoint_every=20),
                   scoring=replace(s.scoring, mc_samples=mc_samples))


def _chunks(frames: list, size: int = 256) -> list[list]:
    """The score step's pages (RoundPlan.score_chunk)."""
    return [frames[i:i + size] for i in range(0, len(frames), size)]


def bench_scoring(pool: int, mc_samples: int) -> None:
    import torch

    from alwork.backends.detector import DetectorBackend
    from alwork.experiment import init_experiment
    from alwork.pool import get_experiment, transaction
    from alwork.pool.shards import ShardedScorer, shard_groups
    from alwork.pool.store import frame_refs

    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="alwork-scale-") as tmp:
        root = Path(tmp)
        os.environ["ALWORK_RUNS"] = str(root / "runs")  # before Ray starts: its workers inherit it
        settings = _bench_settings(pool, mc_samples, root)
        engine = open_db(f"sqlite:///{root / 'bench.sqlite'}", create=True)
        t0 = time.perf_counter()
        init_experiment(engine, "scale", settings)
        backend = DetectorBackend(settings, root / "runs" / "scale", device="cpu")
        run_round(engine, "scale", backend)  # round 0: the checkpoint the pool is scored with
        with transaction(engine, read_only=True) as s:
            frames = frame_refs(s, get_experiment(s, "scale").id, "pool")
        engine.dispose()
        checkpoint = root / "runs" / "scale" / "round_000.pt"
        print(f"set-up (simulate {len(frames)} pool frames, train round 0): {time.perf_counter() - t0:.0f} s\n")

        def score_all(scorer) -> pd.DataFrame:
            return pd.concat([scorer.score(checkpoint, c) for c in _chunks(frames)], ignore_index=True)

        def make() -> DetectorBackend:
            return DetectorBackend(settings, root / "runs" / "scale", device="cpu")

        rows, tables = [], {}
        warm = settings.scoring.batch_size
        make().score(checkpoint, frames[:warm])  # the first call's one-off costs (allocator, kernels)
        for threads in sorted({1, cores}, reverse=True):
            torch.set_num_threads(threads)
            sec, tables[f"here-{threads}"] = _timed(lambda: score_all(make()))
            rows.append(("this process (--score-workers 1)", 1, threads, sec))
        torch.set_num_threads(cores)

        import ray

        ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False)
        try:
            one_cpu = {"num_cpus": 1.0}
            # Warm both workers (their first task imports torch and the model): 2 shards at once.
            score_all_warm = ShardedScorer(make(), make, 2, align=settings.scoring.batch_size, resources=one_cpu)
            score_all_warm.score(checkpoint, frames[: 2 * settings.scoring.batch_size])
            for k in (1, 2):
                scorer = ShardedScorer(make(), make, k, align=settings.scoring.batch_size, resources=one_cpu)
                sec, tables[k] = _timed(lambda scorer=scorer: score_all(scorer))
                what = "--score-workers 2" if k == 2 else "one shard"
                rows.append((f"Ray, {k} worker{'s' if k > 1 else ''} ({what})", k, 1, sec))

            @ray.remote(num_cpus=1)
            def empty() -> None:
                return None

            ray.get(empty.remote())
            trip, _ = _timed(lambda: ray.get(empty.remote()), repeat=50)
            burst, _ = _timed(lambda: ray.get([empty.remote() for _ in range(100)]), repeat=3)

            # The CPU each worker got while scoring (other jobs on the machine take theirs).
            timed = ray.remote(num_cpus=1)(_timed_shard)
            shares = {}
            for k in (1, 2):
                parts = shard_groups(len(frames), k, settings.scoring.batch_size)
                got = ray.get([timed.remote(make, str(checkpoint), [frames[i] for i in p]) for p in parts])
                shares[k] = [cpu / wall for wall, cpu in got]

            # What 2 workers can gain here at all: one task against two at once, of pure
            # Python (no torch, no I/O) and of one-thread torch matmuls (the scoring's kind of
            # work). Other jobs, or two vCPUs on one physical core, lower these below 2.
            ceilings = {}
            for what, fn in (("Python loop", _busy_loop), ("torch matmul", _busy_matmul)):
                busy = ray.remote(num_cpus=1)(fn)
                ray.get([busy.remote(), busy.remote()])  # warm both workers
                alone, _ = _timed(lambda busy=busy: ray.get(busy.remote()))
                pair, _ = _timed(lambda busy=busy: ray.get([busy.remote(), busy.remote()]))
                ceilings[what] = 2 * alone / pair
        finally:
            ray.shutdown()

    ray1 = next(sec for name, k, _, sec in rows if name.startswith("Ray") and k == 1)
    g = settings.grid
    print(f"MC scoring of {len(frames)} pool frames, mc_samples {mc_samples}, highway_to_urban's grid "
          f"(x {g.x_range}, y {g.y_range}, {g.resolution} m) and model, {cores} CPU cores\n")
    print("| path | workers | torch threads each | seconds | frames/s | vs Ray 1 worker |")
    print("|---|---|---|---|---|---|")
    for name, k, threads, sec in rows:
        print(f"| {name} | {k} | {threads} | {sec:.1f} | {len(frames) / sec:.2f} | {ray1 / sec:.2f}x |")
    diffs = {f"this process on {cores} threads": tables[f"here-{cores}"], "Ray 1 worker": tables[1],
             "Ray 2 workers": tables[2]}
    print("\nlargest score difference from this process on 1 thread (0: bit for bit): "
          + ", ".join(f"{name} {_largest_difference(tables['here-1'], t):.1e}" for name, t in diffs.items()))
    print("CPU time / wall time of each worker while scoring (1.00: a whole core): "
          + "; ".join(f"{k} worker{'s' if k > 1 else ''} " + ", ".join(f"{v:.2f}" for v in shares[k])
                      for k in (1, 2)))
    print("the machine's ceiling now, two CPU-bound Ray tasks at once against one (2.00x on 2 idle cores): "
          + ", ".join(f"{what} {c:.2f}x" for what, c in ceilings.items()))
    print(f"empty Ray task round trip: {trip * 1e3:.1f} ms one at a time (median of 50), "
          f"{burst / 100 * 1e3:.2f} ms per task in bursts of 100\n")


def _timed_shard(make: Callable[[], object], checkpoint: str, frames: list) -> tuple[float, float]:
    """``(wall, CPU)`` seconds of one worker scoring ``frames`` on one torch thread."""
    import torch

    torch.set_num_threads(1)
    wall, cpu = time.perf_counter(), time.process_time()
    make().score(Path(checkpoint), frames)
    return time.perf_counter() - wall, time.process_time() - cpu


def _busy_matmul(n: int = 150) -> float:
    import torch

    torch.set_num_threads(1)
    a = torch.rand(384, 384)
    for _ in range(n):
        a = torch.tanh(a @ a)
    return float(a.sum())


def _busy_loop(n: int = 20_000_000) -> int:
    total = 0
    for i in range(n):
        total += i
    return total


def _largest_difference(a: pd.DataFrame, b: pd.DataFrame) -> float:
    """Largest absolute difference of any score or feature value, frame by frame."""
    a, b = a.sort_values("frame_id").reset_index(drop=True), b.sort_values("frame_id").reset_index(drop=True)
    if not a["frame_id"].equals(b["frame_id"]):
        return float("inf")
    plain = [c for c in a.columns if c not in ("feature", "frame_id")]
    x, y = a[plain].to_numpy(dtype=float), b[plain].to_numpy(dtype=float)
    both_nan = np.isnan(x) & np.isnan(y)
    scores = float(np.where(both_nan, 0.0, np.abs(x - y)).max(initial=0.0))
    features = max((float(np.abs(u - v).max()) for u, v in zip(a["feature"], b["feature"])), default=0.0)
    return max(scores, features)


# -- (b) a large pool ----------------------------------------------------------------------


def bench_pool_ops(url: str, frames: int, topk: int, workdir: Path) -> dict[str, float]:
    """Seconds per operation on a pool of ``frames`` frames in the database at ``url``."""
    from alwork.pool import export_queries, status_table, transaction
    from alwork.pool.store import split_counts

    engine = open_db(url, create=True)
    with transaction(engine) as s:
        create_experiment(s, "big", 0, {"bench": True})
    rows, k = [], 0
    for split, n in (("labeled", 1000), ("pool", frames), ("test_urban", 500)):
        for _ in range(n):
            rows.append({"key": f"{split}/{k:07d}", "path": f"/data/{split}", "source": "sim",
                         "domain": "urban", "split": split, "n_boxes": k % 9})
            k += 1
    out: dict[str, float] = {}
    def insert(rows: list[dict]) -> int:
        with transaction(engine) as s:
            return add_frames(s, "big", rows)

    def counts_now():
        with transaction(engine, read_only=True) as s:
            return split_counts(s, "big")

    def status_now():
        with transaction(engine, read_only=True) as s:
            return status_table(s, "big")

    out["insert frames (add_frames)"], _ = _timed(lambda rows=rows: insert(rows))
    del rows
    backend = InstantBackend(workdir)
    run_round(engine, "big", backend)  # round 0
    r1 = run_round(engine, "big", backend, RoundPlan("mi", Budget("frames", topk), score_chunk=50_000))
    out[f"write {frames:,} synthetic scores (score step)"] = r1.timings["score"]
    out[f"select top {topk} by mi (SQL top-k)"] = r1.timings["select"]
    out[f"label {topk} frames"] = r1.timings["label"]
    r2 = run_round(engine, "big", backend, RoundPlan("random", Budget("frames", topk), score_chunk=50_000))
    out[f"select {topk} at random (all candidates loaded)"] = r2.timings["select"]
    out["status (alwork status table)"], _ = _timed(status_now, repeat=3)
    out["frames per split (alwork status counts)"], _ = _timed(counts_now, repeat=3)
    csv = workdir / "queries.csv"
    out[f"export round 1's {topk} queries (CSV)"], _ = _timed(
        lambda: export_queries(engine, "big", 1, csv), repeat=3)
    engine.dispose()
    return out


def _pg_database(admin_url: str) -> tuple[str, Callable[[], None]]:
    """A new database on the server of ``admin_url``, and how to drop it."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    admin = make_url(admin_url)
    if admin.drivername in ("postgresql", "postgres"):
        admin = admin.set(drivername="postgresql+psycopg")  # alwork's driver (the postgres extra)
    name = f"alwork_bench_{uuid.uuid4().hex[:12]}"
    eng = create_engine(admin, isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with eng.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        eng.dispose()

    return admin.set(database=name).render_as_string(hide_password=False), drop


def bench_large_pool(frames: int, topk: int) -> None:
    columns: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="alwork-bigpool-") as tmp:
        work = Path(tmp)
        columns["SQLite"] = bench_pool_ops(f"sqlite:///{work / 'big.sqlite'}", frames, topk, work)
        pg = os.environ.get("ALWORK_TEST_PG")
        if pg:
            url, drop = _pg_database(pg)
            try:
                columns["PostgreSQL"] = bench_pool_ops(url, frames, topk, work)
            finally:
                drop()
    names = list(columns)
    print(f"A pool of {frames:,} frames (+1,000 labeled, 500 test), seconds per operation"
          + ("" if "PostgreSQL" in columns else " (PostgreSQL: set ALWORK_TEST_PG to a server to add it)")
          + "\n")
    print("| operation | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for op in columns["SQLite"]:
        print(f"| {op} | " + " | ".join(f"{columns[n][op]:.3f}" for n in names) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pool", type=int, default=96, help="pool frames scored in (a)")
    ap.add_argument("--mc-samples", type=int, default=20, help="MC-dropout passes per frame in (a)")
    ap.add_argument("--frames", type=int, default=100_000, help="pool frames of (b)")
    ap.add_argument("--topk", type=int, default=1000, help="frames selected per round in (b)")
    ap.add_argument("--skip-scoring", action="store_true", help="leave out (a)")
    ap.add_argument("--skip-pool", action="store_true", help="leave out (b)")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    print(f"load average at the start: {' '.join(f'{v:.2f}' for v in os.getloadavg())} "
          f"({os.cpu_count()} cores)\n")
    if not args.skip_scoring:
        bench_scoring(args.pool, args.mc_samples)
    if not args.skip_pool:
        bench_large_pool(args.frames, args.topk)


if __name__ == "__main__":
    main()
