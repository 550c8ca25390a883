"""A small study written straight into a database, with KITTI files behind its pool: the
input of the report page's tests (tests/study/test_html_report.py, tests/study/test_html_browser.py).

Pool frame i of every seed has a scan of points on a ring of radius 5 + (i % 30) metres
(``POINTS`` of them, plus ``clutter`` uniform ones if asked), one Car at
(10 + i % 40, 2) metres and a ``sim_gt`` file; it belongs to drive ``d{i % 3}``. Round
r >= 1 of a rule queues ``per_round`` frames: by descending frame score, where ``mi``
scores frame i as i and ``random`` as (7 i mod n) / n; each round stores every
candidate's score (``frame_scores``), its queue and its acquisitions. The full
reference acquires the whole pool in round 1. Urban F1 grows with the labels, mi's faster.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from sqlalchemy import select

from alwork.data import kitti
from alwork.pool import add_frames, create_experiment, open_db, transaction
from alwork.pool.schema import Acquisition, Frame, FrameResult, FrameScore, Metric, Query, Round, pack_frame_scores, utcnow

POINTS = 400
TEST_FRAMES = 4


def write_pool(root: Path, n: int, clutter: int = 0) -> Path:
    split = root / "pool_urban"
    for folder in ("velodyne", "label_2", "calib", "sim_gt"):
        (split / folder).mkdir(parents=True, exist_ok=True)
    calib = kitti.default_calib()
    angles = np.linspace(-np.pi / 2, np.pi / 2, POINTS)
    for i in range(n):
        fid = f"{i:06d}"
        radius = 5.0 + i % 30
        pts = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(POINTS, -1.0),
                        np.full(POINTS, 0.5)], axis=1)
        if clutter:  # points all over the grid: one per cell survives, so the page's cap binds
            rng = np.random.default_rng(i)
            extra = np.column_stack([rng.uniform(0, 70, clutter), rng.uniform(-40, 40, clutter),
                                     np.full(clutter, -1.0), np.full(clutter, 0.5)])
            pts = np.concatenate([pts, extra])
        pts = pts.astype(np.float32)
        kitti.write_points(split / "velodyne" / f"{fid}.bin", pts)
        box = np.array([[10.0 + i % 40, 2.0, -0.9, 4.0, 1.8, 1.6, 0.1]])
        kitti.write_labels(split / "label_2" / f"{fid}.txt", box, ["Car"], calib)
        kitti.write_calib(split / "calib" / f"{fid}.txt", calib)
        objs = [{"name": "Car", "box": box[0].tolist(), "num_points": 20, "distance": 10.0 + i % 40,
                 "occlusion": 0.0, "in_fov": True}]
        (split / "sim_gt" / f"{fid}.json").write_text(json.dumps(objs))
    return split


def frame_score(strategy: str, i: int, n: int) -> float:
    return float(i) if strategy.startswith("mi") else float((7 * i) % n) / n


def build_study(tmp: Path, study: str = "pg", seeds: dict[str, tuple[int, ...]] | None = None, n: int = 12,
                rounds: int = 2, per_round: int = 3, unit: str = "frames", full: bool = True,
                clutter: int = 0) -> object:
    """``seeds``: strategy -> its seeds (default random and mi on seeds 0 and 1);
    ``clutter`` extra points per scan spread uniformly over 70 x 80 m."""
    engine = open_db(f"sqlite:///{tmp}/{study}.sqlite", create=True)
    seeds = seeds or {"random": (0, 1), "mi": (0, 1)}
    every = sorted({s for v in seeds.values() for s in v})
    runs = dict(seeds, **({"full": tuple(every)} if full else {}))
    pools = {s: write_pool(tmp / "data" / f"s{s}", n, clutter) for s in every}
    for strategy, own in runs.items():
        for seed in own:
            name = f"{study}-{strategy}-s{seed}"
            with transaction(engine) as session:
                exp_id = create_experiment(session, name, seed, {"seed": seed, "al": {"strategy": strategy}})
            frames = [dict(key=f"pool_urban/{i:06d}", path=str(pools[seed]), source="sim", domain="urban",
                           split="pool", n_boxes=1, drive_id=f"d{i % 3}", scenario="urban_street") for i in range(n)]
            frames += [dict(key=f"labeled/{i:06d}", path=str(tmp), source="sim", domain="highway", split="labeled",
                            n_boxes=2) for i in range(2)]
            frames += [dict(key=f"test_urban/{i:06d}", path=str(tmp), source="sim", domain="urban",
                            split="test_urban", n_boxes=2) for i in range(TEST_FRAMES)]
            with transaction(engine) as session:
                add_frames(session, name, frames)
            _rounds(engine, exp_id, strategy, seed, n, 1 if strategy == "full" else rounds,
                    n if strategy == "full" else per_round, unit)
    return engine


def _rounds(engine, exp_id: int, strategy: str, seed: int, n: int, rounds: int, per_round: int, unit: str) -> None:
    with transaction(engine) as s:
        rows = s.execute(select(Frame).where(Frame.experiment_id == exp_id)).scalars().all()
        pool = {f.key: f for f in rows if f.split == "pool"}
        tests = [f for f in rows if f.split == "test_urban"]
        labeled = [f for f in rows if f.split == "labeled"]
        r0 = _round(s, exp_id, 0, "initial", None, unit)
        for rank, f in enumerate(labeled, start=1):
            _acquire(s, exp_id, r0, f, rank, None)
        _evaluate(s, r0, tests, 0, strategy, seed)
        for index in range(1, rounds + 1):
            rnd = _round(s, exp_id, index, strategy, per_round, unit)
            candidates = sorted((f for f in pool.values() if f.split == "pool"), key=lambda f: f.id)
            scores = {f.id: frame_score(strategy, int(f.key[-6:]), n) for f in candidates}
            ids, values = pack_frame_scores(list(scores), list(scores.values()))
            s.add(FrameScore(round_id=rnd.id, frame_ids=ids, scores=values))
            chosen = sorted(candidates, key=lambda f: (-scores[f.id], f.id))[:per_round]
            for rank, f in enumerate(chosen, start=1):
                s.add(Query(round_id=rnd.id, frame_id=f.id, rank=rank, score=scores[f.id]))
                _acquire(s, exp_id, rnd, f, rank, scores[f.id])
            _evaluate(s, rnd, tests, index * per_round, strategy, seed)


def _round(s, exp_id: int, index: int, strategy: str, budget: int | None, unit: str) -> Round:
    rnd = Round(experiment_id=exp_id, round_index=index, strategy=strategy, status="done",
                budget_unit=None if index == 0 else unit, budget=budget, label_source="oracle", finetune=False,
                strategy_options={}, pool_size=None, pool_mi_mean=None, started=utcnow(), timings={"train": 1.0})
    s.add(rnd)
    s.flush()
    return rnd


def _acquire(s, exp_id: int, rnd: Round, f: Frame, rank: int, score: float | None) -> None:
    s.add(Acquisition(experiment_id=exp_id, round_id=rnd.id, frame_id=f.id, rank=rank, score=score,
                      n_boxes=f.n_boxes, labeled_at=utcnow()))
    f.split, f.labeled_round = "labeled", rnd.round_index


def _evaluate(s, rnd: Round, tests: list[Frame], labels: int, strategy: str, seed: int) -> None:
    """Per test frame: tp grows with the labels (mi's twice as fast), so F1 rises."""
    gain = 2 if strategy in ("mi", "full") else 1
    tp = min(2, (labels * gain) // 4)
    for f in tests:
        for iou in (0.5, 0.7):
            s.add(FrameResult(round_id=rnd.id, frame_id=f.id, iou=iou, tp=tp, fp=1 + seed % 2, fn=2 - tp))
    f1 = 2 * tp / (2 * tp + (1 + seed % 2) + (2 - tp))
    for name, v in (("f1@0.5", f1), ("f1@0.7", f1 / 2), ("ap", f1 * 0.9)):
        s.add(Metric(round_id=rnd.id, split="test_urban", name=name, value=v))
