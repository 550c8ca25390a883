"""Reproduce the paper's Table I on a simulated highway: F1 per IoU threshold per variant.

    python scripts/reproduce_table1.py [--config configs/table1.toml] [--out reports/table1]
        [--train-frames 300] [--test-frames 100] [--mc-samples 40] [--workers 2]
        [--seeds 3] [--set model.roi_align=grid_sample --set train.fused_adam=false]

Simulates a highway training set and a held-out highway test set (seeded by the config's
seed, the same for every training seed), trains the four variants (``alwork train``
subprocesses, ``--workers`` at a time, one thread each), evaluates baseline and aleatoric
with one deterministic pass and the epistemic variants with fused MC-dropout predictions,
and prints Table I (3D and BEV F1 at IoU 0.1 .. 0.8), AP_R40 and the wall times.

``--seeds N`` trains every variant with the experiment seeds ``seed .. seed + N - 1``
(initial weights, sampling, dropout; the data stay fixed), each under ``OUT/seed<k>/``,
and prints the table as mean and sample std over the seeds (``table1_seeds.csv`` keeps
every seed). ``--set TABLE.KEY=VALUE`` overrides a config entry (TOML syntax for VALUE).
Re-running resumes: finished checkpoints are reused.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd
import torch

from alwork.process_setup import set_up_process
from alwork.data.dataset import KittiDataset
from alwork.eval.run import evaluate_detections, predict
from alwork.uncertainty.mc import as_detections, mc_over_samples
from alwork.data.samples import load_samples
from alwork.seeding import derive_seed
from alwork.config.settings import load_settings
from alwork.sim import write_dataset
from alwork.model.train import load_detector

VARIANTS = ("baseline", "epistemic", "aleatoric", "epistemic_aleatoric")


def ensure_data(root: Path, name: str, frames: int, seed: int, settings) -> Path:
    out = root / name
    if not (out / "manifest.json").exists():
        write_dataset(out, "highway", frames, derive_seed(seed, "data", name),
                      settings.sim.highway, settings.sim.lidar, overwrite=True)
    return out


def set_entry(text: str, table: str, key: str, value: str) -> str:
    """``text`` (TOML) with ``key = value`` in ``[table]`` (the table is added if missing);
    a top-level key when ``table`` is empty."""
    lines = text.splitlines()
    start, end = 0, len(lines)
    if table:
        header = [i for i, line in enumerate(lines) if line.split("#")[0].strip() == f"[{table}]"]
        if not header:
            return text.rstrip("\n") + f"\n\n[{table}]\n{key} = {value}\n"
        start = header[0] + 1
    for i in range(start, len(lines)):
        if lines[i].lstrip().startswith("["):
            end = i
            break
    pattern = re.compile(rf"^\s*{re.escape(key)}\s*=")
    body = [line for line in lines[start:end] if not pattern.match(line)]
    return "\n".join(lines[:start] + [f"{key} = {value}"] + body + lines[end:]) + "\n"


def parse_set(items: list[str]) -> list[tuple[str, str, str]]:
    out = []
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise SystemExit(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. model.roi_align=\"gather\"")
        table, _, key = name.strip().rpartition(".")
        value = value.strip()
        if not re.match(r'^(-?[0-9.eE+-]+|true|false|".*"|\[.*\])$', value):
            value = f'"{value}"'  # a bare word is a string
        out.append((table, key, value))
    return out


def variant_config(base: str, variant: str, seed: int, overrides: list[tuple[str, str, str]]) -> str:
    text = set_entry(base, "model", "variant", f'"{variant}"')
    text = set_entry(text, "", "seed", str(seed))
    for table, key, value in overrides:
        text = set_entry(text, table, key, value)
    return text


def train_variant(text: str, variant: str, data: Path, out: Path, frames: int) -> float:
    """Train one variant in its own process (one torch thread) and return its wall time."""
    out.mkdir(parents=True, exist_ok=True)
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


def evaluate(path: Path, test, mc_samples: int, seed: int) -> tuple[pd.DataFrame, float]:
    model, _ = load_detector(path)
    t0 = time.perf_counter()
    if model.config.epistemic:
        dets = as_detections(mc_over_samples(model, test, mc_samples, seed, score_threshold=0.05))
    else:
        dets = predict(model, test, score_floor=0.05)
    seconds = time.perf_counter() - t0
    return evaluate_detections(test, dets, model.config.score_threshold), seconds


def mean_std(table: pd.DataFrame, column: str, variants: list[str]) -> pd.DataFrame:
    """``mean +- std`` strings per (iou_kind, threshold) x variant over the seeds."""
    g = table.groupby(["iou_kind", "threshold", "variant"])[column]
    stats = pd.DataFrame({"mean": g.mean(), "std": g.std(ddof=1)}).reset_index()
    stats["cell"] = [
        f"{m:.3f}" if pd.isna(s) else f"{m:.3f} +- {s:.3f}" for m, s in zip(stats["mean"], stats["std"])
    ]
    return stats.pivot(index=["iou_kind", "threshold"], columns="variant", values="cell")[variants]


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
    ap.add_argument("--seeds", type=int, default=1, help="training seeds (mean and std over them)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE",
                    help="override a config entry, e.g. model.roi_align=grid_sample (repeatable)")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    if args.seeds < 1:
        ap.error("--seeds must be at least 1")
    overrides = parse_set(args.overrides)

    settings = load_settings(args.config)
    base = args.config.read_text()
    seeds = [settings.seed + k for k in range(args.seeds)]
    for seed in seeds:  # fail on a bad override before hours of training
        load_settings_text(variant_config(base, "baseline", seed, overrides), args.out)
    # The data follow the overrides too (a [sim.lidar] change simulates other scans), seeded
    # by the config's seed whatever the training seed. A --data folder already simulated is
    # reused as it is: give each sensor its own.
    settings = load_settings_text(variant_config(base, "baseline", settings.seed, overrides), args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    train_dir = ensure_data(args.data, "highway_train", args.train_frames, settings.seed, settings)
    test_dir = ensure_data(args.data, "highway_test", args.test_frames, settings.seed, settings)

    jobs = [(seed, v) for seed in seeds for v in args.variants]
    print(f"training {len(jobs)} runs ({len(args.variants)} variants x {len(seeds)} seeds), "
          f"{args.workers} at a time ...", file=sys.stderr)
    with ThreadPoolExecutor(args.workers) as pool:
        futures = {
            (seed, v): pool.submit(train_variant, variant_config(base, v, seed, overrides), v, train_dir,
                                   args.out / f"seed{seed}", args.train_frames)
            for seed, v in jobs
        }
        train_seconds = {job: f.result() for job, f in futures.items()}

    torch.set_num_threads(max(1, args.workers))
    test = load_samples(KittiDataset(test_dir), settings.grid, settings.labels)
    tables, eval_seconds = [], {}
    for seed, v in jobs:
        table, eval_seconds[(seed, v)] = evaluate(args.out / f"seed{seed}" / f"{v}.pt", test, args.mc_samples, seed)
        table.insert(0, "variant", v)
        table.insert(0, "seed", seed)
        table.to_csv(args.out / f"seed{seed}" / f"{v}_eval.csv", index=False)
        tables.append(table)

    every = pd.concat(tables)
    every.to_csv(args.out / "table1_seeds.csv", index=False)
    variants = list(args.variants)
    wide = every.pivot_table(index=["iou_kind", "threshold"], columns="variant", values="f1")[variants]
    wide.to_csv(args.out / "table1.csv")  # mean over seeds
    f1 = mean_std(every, "f1", variants)
    ap_r40 = mean_std(every.dropna(subset=["ap_r40"]), "ap_r40", variants)
    over = "one seed" if len(seeds) == 1 else f"mean +- sample std over seeds {seeds[0]}..{seeds[-1]}"
    lines = [
        f"# Table I (simulated highway test set): F1 per IoU threshold ({over})",
        "",
        f"train frames {args.train_frames}, test frames {len(test)}, grid {settings.grid.height}x{settings.grid.width} "
        f"@ {settings.grid.resolution} m, widths x{settings.model.width_multiplier}, dropout {settings.model.dropout}, "
        f"steps {settings.train.steps}, batch {settings.train.batch_size}, lr {settings.train.lr}, "
        f"MC samples {args.mc_samples} (epistemic variants)"
        + (f", overrides: {' '.join(args.overrides)}" if args.overrides else ""),
        "",
        f1.to_string(),
        "",
        "AP_R40:",
        "",
        ap_r40.to_string(),
        "",
        "wall time (mean over seeds): " + ", ".join(
            f"{v} train {sum(train_seconds[(s, v)] for s in seeds) / len(seeds):.0f} s / eval "
            f"{sum(eval_seconds[(s, v)] for s in seeds) / len(seeds):.1f} s" for v in variants),
    ]
    text = "\n".join(lines)
    (args.out / "table1.md").write_text(text + "\n")
    print(text)


def load_settings_text(text: str, out: Path):
    """Validate a config text as ``alwork train`` will read it (a ConfigError names the key)."""
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".check.toml"
    probe.write_text(text)
    try:
        return load_settings(probe)
    finally:
        probe.unlink()


if __name__ == "__main__":
    main()
