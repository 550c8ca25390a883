"""Does the simulated LiDAR make a box harder to localise with range? The points' answer.

    python scripts/diagnose_point_fit.py [--frames 100] [--domains highway urban] [--min-points 3]

Issue 16 finds the detector's corner error flat in range (Pearson r 0.03) while the points
on a vehicle fall as range^-2.5. This script asks the data, not the detector: for every
labeled vehicle with at least ``--min-points`` returns inside the grid's 60 m, it fits a box
to the vehicle's own points with the true heading given (:func:`alwork.eval.localisation.
fit_known_heading`), once tight around the points and once anchored on the near faces with
the sample's mean length and width as a size prior, and prints the mean corner error of
each (m, per axis) against range: Pearson r and the means per 15 m bin. An error that grows
with range here means the data holds a range-dependent difficulty for a head to learn;
a detector whose own error stays flat is then model-limited, not sensor-limited.
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from alwork.geometry import box_corners
from alwork.eval.localisation import DISTANCE_BINS, binned_means, corner_error_columns, fit_known_heading, pearson_with_reason
from alwork.sim import LidarConfig, domain_config, simulate_frame


def vehicle_fits(domain: str, frames: int, min_points: int, seed: int = 0) -> pd.DataFrame:
    """One row per labeled vehicle: range (m), points, and the two fits' corner errors (m)."""
    cfg, lidar = domain_config(domain, {}), LidarConfig()
    objects = []
    for i in range(frames):
        f = simulate_frame(cfg, lidar, seed, i)
        for k, name in enumerate(f.names):
            pts = f.points[f.point_object == f.scene_index[k], :3]
            if name == "Car" and len(pts) >= min_points and f.distance[k] <= DISTANCE_BINS[-1]:
                objects.append((f.boxes[k], pts, float(f.distance[k])))
    prior = tuple(np.mean([b[3:5] for b, _, _ in objects], axis=0))
    rows = []
    for box, pts, dist in objects:
        row = {"domain": domain, "distance": dist, "points": len(pts)}
        for label, lw in (("tight", None), ("prior", prior)):
            fit = fit_known_heading(pts, box, lw)
            err = corner_error_columns(box_corners(fit)[None] - box_corners(box)[None])
            row |= {f"{label}_{k}": float(v[0]) for k, v in err.items() if not k.startswith("sq")}
        rows.append(row)
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100, help="simulated frames per domain")
    ap.add_argument("--domains", nargs="+", default=["highway", "urban"])
    ap.add_argument("--min-points", type=int, default=3, help="returns a vehicle needs to be fitted")
    args = ap.parse_args()
    for domain in args.domains:
        t = vehicle_fits(domain, args.frames, args.min_points)
        print(f"\n## {domain}: {len(t)} vehicles with >= {args.min_points} points in {args.frames} frames\n")
        print("| fit | r(error, range) | r(x) | r(y) | r(z) | mean error (m) |")
        print("| --- | --- | --- | --- | --- | --- |")
        for label in ("tight", "prior"):
            rs = [pearson_with_reason(t[f"{label}_{a}"], t["distance"]).r for a in ("err", "err_x", "err_y", "err_z")]
            print(f"| {label} | " + " | ".join(f"{r:+.3f}" for r in rs) + f" | {t[f'{label}_err'].mean():.3f} |")
        bins = binned_means(t["distance"], {"points": t["points"], "tight": t["tight_err"], "prior": t["prior_err"]})
        print("\n| range (m) | vehicles | mean points | tight error (m) | prior error (m) |")
        print("| --- | --- | --- | --- | --- |")
        for _, b in bins.iterrows():
            print(f"| {b['interval']} | {int(b['n'])} | {b['points']:.0f} | {b['tight']:.3f} | {b['prior']:.3f} |")


if __name__ == "__main__":
    main()
