"""Reproduce the paper's Table I on a simulated highway: F1 per IoU threshold per variant.

    python scripts/reproduce_table1.py [--config configs/table1.toml] [--out reports/table1]
        [--train-frames 300] [--test-frames 100] [--mc-samples 40] [--workers 2]

Simulates a highway training set and a held-out highway test set (seeded), trains the
four variants (``alwork train`` subprocesses, ``--workers`` at a time, one thread each),
evaluates baseline and aleatoric with one deterministic pass and the epistemic variants
with fused MC-dropout predictions, and prints Table I (3D and BEV F1 at IoU 0.1 .. 0.8),
AP_R40 and the wall times. Re-running resumes: finished checkpoints are reused.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd
import torch

from alwork.dataset import KittiDataset
from alwork.eval.run import evaluate_detections, predict
from alwork.mc import as_detections, mc_over_samples
from alwork.samples import load_samples
from alwork.seeding import derive_seed
from alwork.settings import load_settings
from alwork.sim import write_dataset
from alwork.train import load_detector

VARIANTS = ("baseline", "epistemic", "aleatoric", "epistemic_aleatoric")


def ensure_data(root: Path, name: str, frames: int, seed: int, settings) -> Path:
    out = root / name
    if not (out / "manifest.json").exists():
        write_dataset(out, "highway", frames, derive_seed(seed, "data", name),
                      settings.sim.highway, settings.sim.lidar, overwrite=True)
    return out


def train_variant(config: Path, variant: str, data: Path, out: Path, frames: int) -> float:
    """Train one variant in its own process (one torch thread) and return its wall time."""
    text = config.read_text().replace('variant = "baseline"', f'variant = "{variant}"', 1)
    cfg = out / f"{variant}.toml"
    cfg.write_text(text)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    t0 = time.perf_counter()
    with open(out / f"{variant}.log", "a") as log:
        subprocess.run(
            [sys.executable, "-m", "alwork", "train", "--config", str(cfg), "--data", str(data),
             "--frames", str(frames), "--out", str(out / f"{variant}.pt")],
            check=True, stdout=log, stderr=log, env=env,
        )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=Path("configs/table1.toml"))
    ap.add_argument("--out", type=Path, default=Path("reports/table1"))
    ap.add_argument("--data", type=Path, default=Path("data/table1"))
    ap.add_argument("--train-frames", type=int, default=300)
    ap.add_argument("--test-frames", type=int, default=100)
    ap.add_argument("--mc-samples", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    args = ap.parse_args()

    settings = load_settings(args.config)
    args.out.mkdir(parents=True, exist_ok=True)
    train_dir = ensure_data(args.data, "highway_train", args.train_frames, settings.seed, settings)
    test_dir = ensure_data(args.data, "highway_test", args.test_frames, settings.seed, settings)

    print(f"training {len(args.variants)} variants, {args.workers} at a time ...", file=sys.stderr)
    with ThreadPoolExecutor(args.workers) as pool:
        futures = {v: pool.submit(train_variant, args.config, v, train_dir, args.out, args.train_frames)
                   for v in args.variants}
        train_seconds = {v: f.result() for v, f in futures.items()}

    torch.set_num_threads(max(1, args.workers))
    test = load_samples(KittiDataset(test_dir), settings.grid, settings.labels)
    f1, ap_rows, eval_seconds = {}, [], {}
    for v in args.variants:
        model, _ = load_detector(args.out / f"{v}.pt")
        t0 = time.perf_counter()
        if model.config.epistemic:
            dets = as_detections(mc_over_samples(model, test, args.mc_samples, settings.seed, score_threshold=0.05))
        else:
            dets = predict(model, test, score_floor=0.05)
        eval_seconds[v] = time.perf_counter() - t0
        table = evaluate_detections(test, dets, model.config.score_threshold)
        table.insert(0, "variant", v)
        table.to_csv(args.out / f"{v}_eval.csv", index=False)
        f1[v] = table
        ap_rows.append(table.dropna(subset=["ap_r40"])[["variant", "iou_kind", "threshold", "ap_r40"]])

    both = pd.concat(f1.values())
    wide = both.pivot_table(index=["iou_kind", "threshold"], columns="variant", values="f1")[list(args.variants)]
    wide.to_csv(args.out / "table1.csv")
    ap = pd.concat(ap_rows).pivot_table(index=["iou_kind", "threshold"], columns="variant", values="ap_r40")
    lines = [
        "# Table I (simulated highway test set): F1 per IoU threshold",
        "",
        f"train frames {args.train_frames}, test frames {len(test)}, grid {settings.grid.height}x{settings.grid.width} "
        f"@ {settings.grid.resolution} m, widths x{settings.model.width_multiplier}, dropout {settings.model.dropout}, "
        f"steps {settings.train.steps}, batch {settings.train.batch_size}, lr {settings.train.lr}, "
        f"MC samples {args.mc_samples} (epistemic variants)",
        "",
        wide.to_string(float_format="%.3f"),
        "",
        "AP_R40:",
        "",
        ap.to_string(float_format="%.3f"),
        "",
        "wall time: " + ", ".join(f"{v} train {train_seconds[v]:.0f} s / eval {eval_seconds[v]:.1f} s" for v in args.variants),
    ]
    text = "\n".join(lines)
    (args.out / "table1.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
