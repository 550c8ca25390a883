"""Redundancy and long tail of drives: from a written data set, or simulated here.

    python scripts/drive_stats.py DIR
    python scripts/drive_stats.py --domain urban --drives 200 [--frames-per-drive 20]
        [--frame-interval 0.5] [--seed 0]

Prints the share of a frame's track ids also present in the next frame of its drive, and
per scenario type and over all frames the mean and coefficient of variation of vehicles
per frame (centres in the default BEV grid) and of the share of them not aligned with
the road (``alwork.sim.drive_stats``). Simulated here, the frames are scanned by a very
coarse sensor: the ground truth these statistics read (boxes, classes, track ids) does
not depend on the sensor, only the points do.
"""

from __future__ import annotations

import argparse
import time

from alwork.sim import (
    DriveConfig,
    LidarConfig,
    dataset_drive_stats,
    domain_config,
    drive_stats,
    simulate_drive,
)
from alwork.sim.drive_stats import format_stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", nargs="?", help="a data set folder (manifest.json, sim_gt)")
    parser.add_argument("--domain", default="urban")
    parser.add_argument("--drives", type=int, default=200)
    parser.add_argument("--frames-per-drive", type=int, default=20)
    parser.add_argument("--frame-interval", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.dataset:
        print(f"{args.dataset}:")
        print(format_stats(dataset_drive_stats(args.dataset)))
        return
    cfg = domain_config(args.domain, {})
    dcfg = DriveConfig(frames_per_drive=args.frames_per_drive, frame_interval=args.frame_interval)
    lidar = LidarConfig(beams=4, azimuth_resolution_deg=5.0)  # the truth needs no rays
    info, gt = [], []
    start = time.perf_counter()
    for d in range(args.drives):
        for f in simulate_drive(cfg, dcfg, lidar, args.seed, d):
            info.append({"drive_id": d, "index_in_drive": f.index, "time": f.time,
                         "scenario": f.scenario})
            gt.append(f.frame.ground_truth())
    print(f"{args.domain}: {args.drives} drives x {args.frames_per_drive} frames, "
          f"{args.frame_interval} s apart, seed {args.seed} "
          f"({time.perf_counter() - start:.0f} s)\n")
    print(format_stats(drive_stats(info, gt)))


if __name__ == "__main__":
    main()
