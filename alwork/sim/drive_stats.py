"""Redundancy and long tail of a simulated data set, from its ``sim_gt`` and manifest.

- Redundancy: for every frame that has a next frame in its drive, the share of its track
  ids (``sim_gt`` objects) also present in that next frame; the mean over such frames.
  An i.i.d. set has none (each frame is its own drive).
- Long tail: per frame, the number of vehicles (Car, Van, Truck) whose box centre lies in
  the BEV grid (default: ``alwork.data.bev.BevGrid``'s x 0..60 m, y -24..24 m) and the share of
  them not aligned with the road (heading more than ``align_deg`` off the x axis either
  way); their mean and coefficient of variation (population std / mean) per scenario
  type and over all frames. Frames without vehicles in the grid have no non-aligned share.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from alwork.fileio import read_json
from alwork.sim.classes import VEHICLE_CLASSES


@dataclass(frozen=True)
class SpreadStats:
    """Per-frame vehicle counts and non-aligned shares of a group of frames."""

    frames: int
    vehicles_mean: float
    vehicles_cv: float
    non_aligned_mean: float
    non_aligned_cv: float


@dataclass(frozen=True)
class DriveStats:
    """next_share: mean share of a frame's track ids in the next frame of its drive (NaN
    without consecutive frames); pairs: frames that entered it; per_scenario: by
    scenario type; overall: all frames."""

    next_share: float
    pairs: int
    per_scenario: dict[str, SpreadStats]
    overall: SpreadStats


def _cv(values: np.ndarray) -> float:
    if len(values) == 0:
        return float("nan")
    mean = float(values.mean())
    return float(values.std() / mean) if mean > 0 else float("nan")


def _spread(counts: np.ndarray, shares: np.ndarray) -> SpreadStats:
    shares = shares[np.isfinite(shares)]
    return SpreadStats(
        frames=len(counts),
        vehicles_mean=float(counts.mean()) if len(counts) else float("nan"),
        vehicles_cv=_cv(counts),
        non_aligned_mean=float(shares.mean()) if len(shares) else float("nan"),
        non_aligned_cv=_cv(shares),
    )


def drive_stats(frame_info: Sequence[Mapping[str, Any]],
                sim_gt: Sequence[Sequence[Mapping[str, Any]]],
                x_range: tuple[float, float] = (0.0, 60.0),
                y_range: tuple[float, float] = (-24.0, 24.0),
                align_deg: float = 30.0) -> DriveStats:
    """Redundancy and long-tail statistics of frames ``frame_info`` (the manifest's list)
    with their objects ``sim_gt`` (one list per frame, same order; each object a dict
    with ``name``, ``box`` [7] in the sensor frame (m, rad) and ``track_id``)."""
    if len(frame_info) != len(sim_gt):
        raise ValueError(f"{len(frame_info)} frame_info entries but {len(sim_gt)} sim_gt lists")
    sin_limit = np.sin(np.deg2rad(align_deg))
    counts, shares, ids = [], [], []
    for objects in sim_gt:
        ids.append({int(o["track_id"]) for o in objects})
        yaws = [o["box"][6] for o in objects if o["name"] in VEHICLE_CLASSES
                and x_range[0] <= o["box"][0] < x_range[1] and y_range[0] <= o["box"][1] < y_range[1]]
        counts.append(len(yaws))
        off = np.abs(np.sin(np.asarray(yaws, dtype=np.float64))) > sin_limit
        shares.append(float(off.mean()) if len(yaws) else float("nan"))
    # Consecutive frames of a drive: same drive id, next index.
    where = {(e["drive_id"], e["index_in_drive"]): k for k, e in enumerate(frame_info)}
    overlap = []
    for k, e in enumerate(frame_info):
        nxt = where.get((e["drive_id"], e["index_in_drive"] + 1))
        if nxt is not None and ids[k]:
            overlap.append(len(ids[k] & ids[nxt]) / len(ids[k]))
    counts_a, shares_a = np.array(counts, dtype=np.float64), np.array(shares)
    scenarios = np.array([e["scenario"] for e in frame_info], dtype=object)
    per = {name: _spread(counts_a[scenarios == name], shares_a[scenarios == name])
           for name in dict.fromkeys(scenarios.tolist())}
    return DriveStats(
        next_share=float(np.mean(overlap)) if overlap else float("nan"),
        pairs=len(overlap),
        per_scenario=per,
        overall=_spread(counts_a, shares_a),
    )


def dataset_drive_stats(root: str | Path, **kwargs: Any) -> DriveStats:
    """:func:`drive_stats` of the data set written at ``root`` (manifest and sim_gt)."""
    root = Path(root)
    manifest = read_json(root / "manifest.json", "a data set's manifest")
    info = manifest["frame_info"]
    gt_dir = root / manifest.get("split", "training") / "sim_gt"
    gt = [read_json(gt_dir / f"{e['frame_id']}.json", "a sim_gt file") for e in info]
    return drive_stats(info, gt, **kwargs)


def format_stats(stats: DriveStats) -> str:
    """A Markdown table of ``stats`` (one row per scenario type, then all frames)."""
    lines = [f"next-frame track-id share: {stats.next_share:.3f} over {stats.pairs} frames", "",
             "| scenario | frames | vehicles/frame | CV | non-aligned share | CV |",
             "| --- | --- | --- | --- | --- | --- |"]
    rows = list(stats.per_scenario.items()) + [("all", stats.overall)]
    for name, s in rows:
        lines.append(f"| {name} | {s.frames} | {s.vehicles_mean:.1f} | {s.vehicles_cv:.2f} | "
                     f"{s.non_aligned_mean:.2f} | {s.non_aligned_cv:.2f} |")
    return "\n".join(lines)
