"""Project a study's run time from its config and measured per-unit costs (a projection,
not a measurement).

Counts what the study will compute, run by run, from ``plan_runs`` and the ``[al]`` rule
(:func:`alwork.study.design.expected_steps`): optimiser steps, MC-scored frames (candidates
or the unlabeled pool each round, the labeled set's features for rules that read
features; round 1's scoring and round 0's evaluation computed once per seed, as the memo
shares them), evaluated test frames (the urban test set every round, the highway one
after round 0 and the last round) and simulated frames, and multiplies each by a per-unit
cost in core-seconds. The default costs are study v2's, measured on 2 idle cores with
the same grid, model, batch size and MC samples (docs/results/highway_to_urban/: its
``timings.csv`` stage minutes over its ``rounds.csv`` steps and frames):

- training: 0.255 s per optimiser step (random 4219 s / 16,640 steps, full 1307 s /
  5120, mi 506 s / 1920);
- scoring (MC20): 0.075 s per frame (688 s / ~9,640 frames scored);
- evaluation (MC20): 0.082 s per frame (mi 115 s / 1,400 frames);
- simulation: 0.03 CPU-s per frame (``write_drives``, 3 urban drives of 10 frames,
  measured on this machine);
- everything else (process start, database, report): 18 s per run (what v2's 1 h 49 min
  on 2 cores left over its round stages and simulation, 779 core-s, over its 44 runs).

A deep ensemble (``[uncertainty] estimator = "deep_ensemble"``) trains K members, so its
steps count K times; its scoring is priced at one detector's cost per frame, which
understates it (about 3x at K = 3, docs/uncertainty.md).

With these costs the projection of v2's own config is 1 h 49 min, its measured wall time
(a consistency check of the counting, not an independent test: the costs come from it).

    python scripts/project_study_time.py configs/highway_to_urban_v3.toml
    python scripts/project_study_time.py configs/highway_to_urban_v3_candidates.toml --round0-reused
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

from alwork.study.design import expected_steps, load_study, plan_runs
from alwork.acquire.strategies import get_strategy


def run_units(run, pool: int) -> dict[str, float]:
    """Steps, scored frames (beyond round 1), features frames and evaluated frames of one
    run after round 0 (a frame budget)."""
    s = run.settings
    d = s.data
    n_test_urban = d.test_urban_drives() * d.frames_per_drive if d.pool_drives else d.test_urban
    batch = s.al.batch_frames
    cand = s.al.candidates
    needs_features = not run.full_pool and get_strategy(run.strategy).needs_features
    scored = feats = 0
    for r in range(2, run.rounds + 1):
        left = pool - (r - 1) * batch
        scored += min(cand, left) if cand else left
        if needs_features:
            feats += d.labeled_highway + (r - 1) * batch
    evaluated = run.rounds * n_test_urban + d.test_highway
    return {"steps": expected_steps(run), "scored": scored, "features": feats, "evaluated": evaluated}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("--step-s", type=float, default=0.255)
    ap.add_argument("--score-s", type=float, default=0.075)
    ap.add_argument("--eval-s", type=float, default=0.082)
    ap.add_argument("--sim-s", type=float, default=0.03)
    ap.add_argument("--run-s", type=float, default=18.0)
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--round0-reused", action="store_true",
                    help="round 0's checkpoint is another study's (the shared copy under the runs root): "
                         "count its evaluation, not its training")
    args = ap.parse_args()
    study, base = load_study(args.config)
    runs = plan_runs(study, base)
    d = base.data
    pool = d.urban_pool_frames() + d.pool_highway
    n_test_urban = d.test_urban_drives() * d.frames_per_drive if d.pool_drives else d.test_urban
    seeds = sorted({r.seed for r in runs})
    per_seed_round1 = min(base.al.candidates, pool) if base.al.candidates else pool
    feature_rules = {r.strategy for r in runs if not r.full_pool and get_strategy(r.strategy).needs_features}
    cost: dict[str, float] = defaultdict(float)
    by_rule: dict[str, float] = defaultdict(float)
    for r in runs:
        u = run_units(r, pool)
        c = u["steps"] * args.step_s + (u["scored"] + u["features"]) * args.score_s + u["evaluated"] * args.eval_s
        if r.full_pool:
            c += pool * args.score_s  # its round scores the whole pool (no candidates)
            cost["score"] += pool * args.score_s
        by_rule[r.strategy] += c
        cost["train"] += u["steps"] * args.step_s
        cost["score"] += (u["scored"] + u["features"]) * args.score_s
        cost["evaluate"] += u["evaluated"] * args.eval_s
    n = len(seeds)
    # A deep ensemble trains K members; a round 0 copied from an earlier study trains none.
    round0_steps = 0 if args.round0_reused else base.train.steps * base.uncertainty.n_members
    cost["round 0 (train, evaluate)"] = n * (round0_steps * args.step_s + (n_test_urban + d.test_highway) * args.eval_s)
    cost["round-1 scoring (once per seed)"] = n * (per_seed_round1 + (d.labeled_highway if feature_rules else 0)) * args.score_s
    sim_frames = d.labeled_highway + pool + d.test_highway + n_test_urban
    cost["simulation"] = n * sim_frames * args.sim_s
    cost["process, database, report"] = len(runs) * args.run_s
    total = sum(cost.values())
    print(f"{args.config}: {len(runs)} runs on {n} seeds; pool {pool} frames, test {n_test_urban} urban frames")
    print("| stage | core-min |")
    print("| --- | --- |")
    for k, v in cost.items():
        print(f"| {k} | {v / 60:.0f} |")
    print(f"| total | {total / 60:.0f} |")
    print(f"PROJECTED wall on {args.cores} cores: {total / args.cores / 3600:.2f} h "
          f"({math.ceil(total / args.cores / 60)} min), a projection from per-unit costs")
    print("core-min by rule (after round 0): " + ", ".join(f"{k} {v / 60:.0f}" for k, v in sorted(by_rule.items())))


if __name__ == "__main__":
    main()
