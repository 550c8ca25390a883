"""The deep ensemble's cost in a round: train and score with K = 1 (mc_dropout) and K members.

    python scripts/bench_deep_ensemble.py [--config configs/highway_to_urban_v3.toml] [--steps 40]
        [--labeled 8] [--pool 10] [--members 3] [--threads 1]

Takes the grid, model, scoring and training settings of ``--config`` (a study config's
base experiment), trains round 0 for ``--steps`` steps on ``--labeled`` simulated highway
frames and scores ``--pool`` simulated urban frames with the round's checkpoint, once with
``[uncertainty] estimator = "mc_dropout"`` (one detector) and once with a deep ensemble
of ``--members`` detectors (:meth:`alwork.backends.detector.DetectorBackend.train` /
``score``), on the CPU with ``--threads`` torch threads and the memo off, after one
untimed step and score. Prints wall and
CPU seconds (``time.process_time``: this process, all its threads) of each stage and
their ratios: one run each, a measurement of this machine at this moment, not a bound.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from alwork.backends.detector import DetectorBackend
from alwork.data.dataset import KittiDataset
from alwork.pool import FrameRef
from alwork.process_setup import set_up_process
from alwork.sim import write_dataset
from alwork.study.design import load_study
from alwork.uncertainty.estimators import UncertaintyConfig


def _refs(folder: Path, domain: str, n: int, seed: int, first_id: int) -> list[FrameRef]:
    write_dataset(folder, domain, n, seed=seed)
    ds = KittiDataset(folder)
    return [FrameRef(first_id + i, f"{folder.name}/{fid}", str(ds.split_dir), "sim", domain, folder.name,
                     None, None, 0) for i, fid in enumerate(ds.frame_ids)]


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=Path("configs/highway_to_urban_v3.toml"))
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--labeled", type=int, default=8)
    ap.add_argument("--pool", type=int, default=10)
    ap.add_argument("--members", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    os.environ["ALWORK_MEMO"] = "0"  # every stage computed, none read back
    set_up_process(args.threads)
    _, base = load_study(args.config)
    base = replace(base, train=replace(base.train, steps=args.steps, checkpoint_every=args.steps))
    root = Path(tempfile.mkdtemp(prefix="bench_deep_"))
    labeled = _refs(root / "labeled", "highway", args.labeled, base.seed, 1)
    pool = _refs(root / "pool", "urban", args.pool, base.seed + 1, 1000)
    print(f"{args.config}: grid {base.grid.shape}, {args.steps} steps on {args.labeled} highway frames, "
          f"score {args.pool} urban frames (MC {base.scoring.mc_samples}), {args.threads} thread(s)")
    print("| estimator | train wall s | train CPU s | score wall s | score CPU s |")
    print("| --- | --- | --- | --- | --- |")
    # A throwaway step and score first: torch's one-off start-up costs belong to neither.
    warm = DetectorBackend(replace(base, train=replace(base.train, steps=1, checkpoint_every=1)), root / "warm")
    warm.score(warm.train(labeled[:1], None, 0), pool[:1])
    rows = {}
    for name, u in (("mc_dropout (K = 1)", UncertaintyConfig()),
                    (f"deep_ensemble (K = {args.members})",
                     UncertaintyConfig(estimator="deep_ensemble", members=args.members))):
        backend = DetectorBackend(replace(base, uncertainty=u), root / name.split()[0])
        backend.samples(labeled + pool)  # encode the frames outside the timed stages
        ckpt, tw, tc = _timed(lambda b=backend: b.train(labeled, None, 0))
        _, sw, sc = _timed(lambda b=backend, c=ckpt: b.score(c, pool))
        rows[name] = (tw, tc, sw, sc)
        print(f"| {name} | {tw:.1f} | {tc:.1f} | {sw:.1f} | {sc:.1f} |")
    one, many = rows.values()
    print(f"| ratio | {many[0] / one[0]:.2f} | {many[1] / one[1]:.2f} | {many[2] / one[2]:.2f} | "
          f"{many[3] / one[3]:.2f} |")


if __name__ == "__main__":
    main()
