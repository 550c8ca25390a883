"""Benchmark the pool database at a million frames (SQLite in a temporary file).

Measures, through the package's own code paths:

- inserting the frames (``add_frames``: validation + Core ``insert`` executemany);
- inserting every pool frame's scores (the round engine's scoring step, with an instant
  backend, so the time is the database's and the validation's);
- selecting the top k unlabeled pool frames by MI (the indexed ``ORDER BY mi DESC,
  frame_id LIMIT k`` the engine uses; nothing of the pool is loaded into Python), for a
  frame and a box budget, after a round has labeled the previous top k (which the
  query must skip);
- the ``alwork status`` table and the per-split counts.

Goals: top-k < 1 s and status < 1 s at 1,000,000 frames. Here the stages are timed with
the instant backend, so they are the engine's overhead only; ``--rounds-of EXPERIMENT``
instead prints the stored stage split of every round of a real experiment (e.g. one of
the demo study's, run on the default configuration) from the database at ``--db``.

    python scripts/bench_pool.py [--frames 1000000] [--topk 1000]
    python scripts/bench_pool.py --rounds-of demo-random-s0 [--db sqlite:///db/alwork.sqlite]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from alwork.pool import Budget, RoundPlan, add_frames, create_experiment, open_db, run_round
from alwork.pool.db import transaction
from alwork.pool.report import status_table
from alwork.pool.selection import ranked_pool_query, select_by_column_sql
from alwork.pool.schema import Round
from alwork.pool.backend import Evaluation
from alwork.pool.store import FrameRef, split_counts


class InstantBackend:
    """Scores by a fixed formula of the frame id; training writes a tiny file."""

    def __init__(self, workdir: Path):
        self.workdir = workdir

    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        ids = np.fromiter((f.id for f in frames), dtype=np.int64, count=len(frames))
        golden = (ids * 0.6180339887498949) % 1.0
        return pd.DataFrame(
            {
                "frame_id": ids,
                "se": golden * 0.69,
                "mi": ((ids * 7919) % 100_003) / 100_003 * 0.5,
                "tv": ((ids * 13) % 1009) / 1009,
                "aleatoric": ((ids * 5) % 997) / 997,
                "softmax_entropy": ((ids * 37) % 101) / 101 * 0.69,
                "n_detections": ids % 7,
            }
        )

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        path = self.workdir / f"round_{round_index}.ckpt"
        path.write_text(f"round {round_index} {len(labeled)}\n")
        return path

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> None:
        return None

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        return Evaluation({"f1@0.5": 0.5, "f1@0.7": 0.3, "ap": 0.4})


def _timed(fn: Callable[[], object], repeat: int = 1) -> tuple[float, object]:
    """Median seconds of ``repeat`` calls, and the last call's result."""
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="pool frames")
    ap.add_argument("--topk", type=int, default=1000)
    ap.add_argument("--chunk", type=int, default=50_000, help="frames per scoring transaction")
    ap.add_argument("--rounds-of", default=None, help="print a real experiment's stage split instead")
    ap.add_argument("--db", default=None, help="database of --rounds-of (default: ALWORK_DB or db/alwork.sqlite)")
    args = ap.parse_args()
    if args.rounds_of:
        print_round_stages(args.rounds_of, args.db)
        return

    with tempfile.TemporaryDirectory(prefix="alwork-bench-") as tmp:
        tmpdir = Path(tmp)
        db = tmpdir / "bench.sqlite"
        engine = open_db(f"sqlite:///{db}", create=True)
        with transaction(engine) as s:
            create_experiment(s, "bench", 0, {"bench": True})
        rows = []
        extra = {"labeled": 1000, "test_highway": 500, "test_urban": 500}
        k = 0
        for split, n in (("labeled", extra["labeled"]), ("pool", args.frames),
                         ("test_highway", extra["test_highway"]), ("test_urban", extra["test_urban"])):
            for _ in range(n):
                rows.append({"key": f"{k:07d}", "path": f"/data/velodyne/{k:07d}.bin", "source": "sim",
                             "domain": "urban", "split": split, "n_boxes": k % 9})
                k += 1
        total_frames = len(rows)
        def insert(rows: list[dict]) -> int:
            with transaction(engine) as s:
                return add_frames(s, "bench", rows)

        t_frames, _ = _timed(lambda rows=rows: insert(rows))
        del rows

        backend = InstantBackend(tmpdir)
        run_round(engine, "bench", backend)  # round 0 on the small labeled set
        t_round, r1 = _timed(lambda: run_round(
            engine, "bench", backend,
            RoundPlan("mi", Budget("frames", args.topk), score_chunk=args.chunk),
        ))

        with transaction(engine) as s:
            rid = s.query(Round.id).filter_by(round_index=1).scalar()

        def topk(budget: Budget) -> list:
            with transaction(engine) as s:
                return select_by_column_sql(s, rid, "mi", budget)

        t_topk, picked = _timed(lambda: topk(Budget("frames", args.topk)), repeat=5)
        t_boxes, picked_boxes = _timed(lambda: topk(Budget("boxes", 4 * args.topk)), repeat=5)
        def status_now():
            with transaction(engine, read_only=True) as s:
                return status_table(s, "bench")

        t_status, table = _timed(status_now, repeat=5)
        def counts_now():
            with transaction(engine, read_only=True) as s:
                return split_counts(s, "bench")

        t_counts, counts = _timed(counts_now, repeat=5)

        with engine.connect() as conn:
            stmt = ranked_pool_query(rid, "mi").limit(args.topk)
            compiled = stmt.compile(conn, compile_kwargs={"literal_binds": True})
            plan = conn.exec_driver_sql(f"EXPLAIN QUERY PLAN {compiled}").all()
        engine.dispose()
        size_mb = sum(p.stat().st_size for p in tmpdir.glob("bench.sqlite*")) / 2**20

    n_scores = r1.pool_size
    lines = [
        ("insert frames (add_frames, Core executemany)", f"{total_frames:,}", t_frames, total_frames / t_frames, ""),
        ("insert scores (engine scoring step)", f"{n_scores:,}", r1.timings["score"], n_scores / r1.timings["score"], ""),
        (f"top-{args.topk} pool frames by MI (ORDER BY LIMIT)", f"{len(picked):,}", t_topk, None, "< 1 s"),
        (f"top pool frames by MI, {4 * args.topk} boxes (streamed)", f"{len(picked_boxes):,}", t_boxes, None, "< 1 s"),
        ("status table", f"{len(table)} rounds", t_status, None, "< 1 s"),
        ("frames and boxes per split", f"{len(counts)} splits", t_counts, None, ""),
    ]
    print(f"SQLite, {args.frames:,} pool frames (+{sum(extra.values()):,} labeled/test), "
          f"database {size_mb:.0f} MiB\n")
    print(f"{'operation':<52} {'rows':>12} {'seconds':>9} {'rows/s':>10}  goal")
    for name, n, sec, rate, goal in lines:
        rate_s = f"{rate:,.0f}" if rate else ""
        ok = "" if not goal else ("  ok" if sec < 1.0 else "  MISSED")
        print(f"{name:<52} {n:>12} {sec:>9.3f} {rate_s:>10}  {goal}{ok}")
    print(f"\nround 1 with an instant backend: {t_round:.1f} s wall; stages (s): "
          + ", ".join(f"{k} {v:.2f}" for k, v in r1.timings.items()))
    print("top-k query plan: " + " | ".join(str(r[-1]) for r in plan))


def print_round_stages(experiment: str, db: str | None) -> None:
    """One row per round: seconds per stage as the round engine stored them."""
    from sqlalchemy import select as sql_select

    from alwork.pool import get_experiment, transaction
    from alwork.pool.schema import Round

    engine = open_db(db)
    with transaction(engine, read_only=True) as s:
        exp = get_experiment(s, experiment)
        rounds = s.execute(
            sql_select(Round.round_index, Round.strategy, Round.frames_acquired, Round.timings)
            .where(Round.experiment_id == exp.id).order_by(Round.round_index)
        ).all()
    stages = ("score", "select", "label", "train", "evaluate")
    print(f"| round | strategy | frames acquired | {' | '.join(stages)} | total |")
    print("|---" * (len(stages) + 4) + "|")
    for idx, strategy, frames, timings in rounds:
        t = timings or {}
        cells = [f"{t[k]:.2f} s" if k in t else "-" for k in stages]
        print(f"| {idx} | {strategy} | {frames} | {' | '.join(cells)} | {sum(t.values()):.1f} s |")


if __name__ == "__main__":
    main()
