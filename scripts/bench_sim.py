"""Speed and point statistics of the simulator, per domain, at the default sensor.

    python scripts/bench_sim.py [--frames 40] [--drives 12] [--frames-per-drive 20]

Prints frames per second, rays per second, points per frame, and the mean points per
car in 10 m bands around 10, 30 and 50 m (all cars, and cars less than 10% occluded);
then drive frames per second beside i.i.d. frames per second and their ratio, measured
in this run, interleaved drive by drive so that a change in the machine's load hits
both alike (a drive's time includes laying out its world and its warm-up), and per
scenario type against one-frame drives of that type (each frame its own world); then a
table of BEV encoding time on the default and the paper grid and of rotated BEV IoU
pairs per second. ``scripts/drive_stats.py`` prints the drives' redundancy and long tail.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from alwork.data.bev import BevGrid, encode_bev
from alwork.geometry import iou_bev
from alwork.sim import (
    SCENARIOS,
    DriveConfig,
    LidarConfig,
    domain_config,
    sample_scenario,
    sample_scene,
    simulate_drive,
    simulate_frame,
    trace,
)
from alwork.seeding import numpy_rng


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--drives", type=int, default=12, help="drives per domain (default mix)")
    parser.add_argument("--frames-per-drive", type=int, default=20)
    args = parser.parse_args()
    lidar = LidarConfig()
    bands = (10.0, 30.0, 50.0)
    print(f"sensor: {lidar.beams} beams x {lidar.columns} columns = {lidar.rays} rays")
    for domain in ("highway", "urban"):
        cfg = domain_config(domain, {})
        simulate_frame(cfg, lidar, args.seed, 0)  # warm caches
        start = time.perf_counter()
        frames = [simulate_frame(cfg, lidar, args.seed, i) for i in range(args.frames)]
        elapsed = time.perf_counter() - start
        scene_start = time.perf_counter()
        for i in range(args.frames):
            sample_scene(cfg, numpy_rng(args.seed, "scene", domain, i))
        scene_time = (time.perf_counter() - scene_start) / args.frames
        dense_scene = frames[0].scene
        dense_start = time.perf_counter()
        trace(dense_scene, lidar, wedges=False)
        dense_time = time.perf_counter() - dense_start
        wedge_start = time.perf_counter()
        trace(dense_scene, lidar)
        wedge_time = time.perf_counter() - wedge_start

        points = np.array([len(f.points) for f in frames])
        objects = np.array([len(f.scene.names) for f in frames])
        names = np.concatenate([np.array(f.names, dtype=object) for f in frames])
        dist = np.concatenate([f.distance for f in frames])
        npts = np.concatenate([f.num_points for f in frames])
        occ = np.concatenate([f.occlusion for f in frames])
        per_frame = elapsed / args.frames
        print(f"\n{domain}: {1 / per_frame:.1f} frames/s ({per_frame * 1e3:.1f} ms/frame, "
              f"scene sampling {scene_time * 1e3:.1f} ms), "
              f"{lidar.rays / per_frame / 1e6:.2f} M rays/s")
        print(f"  points/frame {points.mean():.0f} (min {points.min()}, max {points.max()}), "
              f"boxes/frame {objects.mean():.0f}, labeled/frame {len(names) / args.frames:.1f}")
        print(f"  trace of frame 0: wedges {wedge_time * 1e3:.1f} ms, "
              f"dense {dense_time * 1e3:.1f} ms ({dense_time / wedge_time:.1f}x)")
        for d in bands:
            cars = (names == "Car") & (np.abs(dist - d) < 5.0)
            clear = cars & (occ < 0.1)
            print(f"  cars at {d:.0f}+-5 m: n={cars.sum():3d} mean pts {npts[cars].mean():7.1f}"
                  f" | <10% occluded n={clear.sum():3d} mean pts "
                  f"{npts[clear].mean() if clear.any() else float('nan'):7.1f}")

    print_drive_table(lidar, args.seed, args.drives, args.frames_per_drive)
    print_encoder_and_iou_table(frames[0].points, args.seed)


def print_drive_table(lidar: LidarConfig, seed: int, drives: int, per_drive: int) -> None:
    """Drive frames/s against i.i.d. frames/s, one i.i.d. batch of ``per_drive`` frames
    timed right before each drive; then, per scenario type, one drive against as many
    one-frame drives (a fresh world for every frame, nothing reused)."""
    dcfg = DriveConfig(frames_per_drive=per_drive)
    single = DriveConfig(frames_per_drive=1)
    print(f"\ndrives of {per_drive} frames, {dcfg.frame_interval} s apart, default scenario "
          f"shares; i.i.d. frames timed in between\n")
    print("| domain | i.i.d. frames/s | drive frames/s | drive / i.i.d. | drives by scenario |")
    print("| --- | --- | --- | --- | --- |")
    per_type = []
    for domain in ("urban", "highway"):
        cfg = domain_config(domain, {})
        t_iid = t_drive = 0.0
        kinds: dict[str, int] = {}
        for d in range(drives):
            start = time.perf_counter()
            for i in range(per_drive):
                simulate_frame(cfg, lidar, seed, d * per_drive + i)
            t_iid += time.perf_counter() - start
            start = time.perf_counter()
            for _ in simulate_drive(cfg, dcfg, lidar, seed, d):
                pass
            t_drive += time.perf_counter() - start
            kind = sample_scenario(dcfg, domain, seed, d)
            kinds[kind] = kinds.get(kind, 0) + 1
        n = drives * per_drive
        mix = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
        print(f"| {domain} | {n / t_iid:.1f} | {n / t_drive:.1f} | {t_iid / t_drive:.2f} | {mix} |")
        for kind in SCENARIOS[domain]:
            start = time.perf_counter()
            for i in range(per_drive):
                list(simulate_drive(cfg, single, lidar, seed, 10_000 + i, kind))
            t_single = time.perf_counter() - start
            start = time.perf_counter()
            objects = [len(f.frame.scene.names) for f in simulate_drive(cfg, dcfg, lidar, seed, 0, kind)]
            t_kind = time.perf_counter() - start
            per_type.append((domain, kind, per_drive / t_single, per_drive / t_kind,
                             t_single / t_kind, np.mean(objects)))
    print("\n| domain | scenario | one-frame drives frames/s | drive frames/s | ratio "
          "| boxes traced per frame |\n| --- | --- | --- | --- | --- | --- |")
    for domain, kind, fps_single, fps, ratio, objects in per_type:
        print(f"| {domain} | {kind} | {fps_single:.1f} | {fps:.1f} | {ratio:.2f} | {objects:.0f} |")


def _best_of(fn, repeats: int = 20) -> float:
    """Best wall time of ``repeats`` calls, seconds (the least disturbed by other load)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def print_encoder_and_iou_table(points: np.ndarray, seed: int) -> None:
    grids = {
        "default 240x192 @0.25 m": BevGrid(),
        "paper 1000x600 @0.1 m": BevGrid(x_range=(0.0, 100.0), y_range=(-30.0, 30.0), resolution=0.1),
    }
    rng = numpy_rng(seed, "bench", "iou")
    n = 1000
    boxes = np.column_stack([
        rng.uniform(0, 60, n), rng.uniform(-24, 24, n), np.full(n, -0.9),
        rng.uniform(3.5, 5.0, n), rng.uniform(1.5, 2.0, n), np.full(n, 1.5),
        rng.uniform(-np.pi, np.pi, n),
    ])
    print("\n| measure | value |\n| --- | --- |")
    for name, grid in grids.items():
        ms = _best_of(lambda grid=grid: encode_bev(points, grid)) * 1e3
        print(f"| encode_bev, {name}, {len(points)} points | {ms:.2f} ms/frame |")
    t = _best_of(lambda: iou_bev(boxes, boxes), repeats=5)
    print(f"| iou_bev {n}x{n} boxes spread over 60x48 m | {n * n / t / 1e6:.1f} M pairs/s |")
    dense = boxes.copy()
    dense[:, :2] = rng.uniform(0, 8, (n, 2))
    t = _best_of(lambda: iou_bev(dense[:300], dense[:300]), repeats=3)
    print(f"| iou_bev 300x300 boxes all within 8x8 m (every pair overlaps) | {300 * 300 / t / 1e6:.2f} M pairs/s |")


if __name__ == "__main__":
    main()
