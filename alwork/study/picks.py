"""What each strategy picked: the simulator's objects in its acquired frames.

Reads the ``sim_gt`` JSON files the simulator writes beside each frame (real KITTI data
has none and contributes no rows); pure tables after that.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from alwork.study.tables import strategies_in

# The simulator's classes (alwork.sim.classes), spelled out so that a report never
# imports the simulator package (which pulls in torch); a test checks they agree.
LABELED_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Cyclist")
VEHICLE_CLASSES = ("Car", "Van", "Truck")


def _sim_gt_path(path: str, frame_key: str) -> Path:
    """Where a frame's ``sim_gt`` JSON is: ``path`` is its KITTI split folder (or, in
    older rows, the point cloud ``<split>/velodyne/<id>.bin`` itself)."""
    fid = frame_key.rsplit("/", 1)[-1]
    p = Path(path)
    if p.suffix == ".bin":
        fid, p = p.stem, p.parent.parent
    return p / "sim_gt" / f"{fid}.json"


def sim_objects(frames: pd.DataFrame) -> pd.DataFrame:
    """The simulator's objects of ``frames`` (rows of :func:`acquired_frames`), one row per
    object: the frame's columns but ``path``, then ``name, distance, occlusion,
    num_points, in_fov``. Frames without a readable ``sim_gt`` file (real KITTI data)
    contribute no rows; each file is read once however many runs picked the frame."""
    cache: dict[Path, list[dict[str, Any]] | None] = {}
    keep = [c for c in frames.columns if c != "path"]
    rows: list[dict[str, Any]] = []
    for frame in frames.itertuples(index=False):
        path = _sim_gt_path(frame.path, frame.frame_key)
        if path not in cache:
            try:
                data = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                data = None
            cache[path] = data if isinstance(data, list) else None
        base = {c: getattr(frame, c) for c in keep}
        for obj in cache[path] or ():
            if not isinstance(obj, dict):
                continue
            rows.append({
                **base,
                "name": str(obj.get("name", "")),
                "distance": float(obj.get("distance", math.nan)),
                "occlusion": float(obj.get("occlusion", math.nan)),
                "num_points": obj.get("num_points"),
                "in_fov": obj.get("in_fov"),
            })
    columns = [*keep, "name", "distance", "occlusion", "num_points", "in_fov"]
    return pd.DataFrame(rows, columns=columns)


def class_order(names: Iterable[str]) -> list[str]:
    present = set(names)
    return [c for c in LABELED_CLASSES if c in present] + sorted(present - set(LABELED_CLASSES))


def picks_table(frames: pd.DataFrame, objects: pd.DataFrame) -> pd.DataFrame:
    """What each strategy acquired, pooled over its seeds.

    Columns: ``strategy, frames, boxes, boxes_per_frame, urban_share`` (from ``frames``,
    the :func:`acquired_frames` rows) and, from the ``sim_gt`` ``objects``: the share of
    each class among the objects, and over vehicle objects the mean distance (m), mean
    occlusion fraction and the share occluded at least half. The 'full' row is the
    whole pool, the mix the strategies choose from.
    """
    classes = class_order(objects["name"]) if len(objects) else []
    rows = []
    for strategy in strategies_in(frames) if len(frames) else []:
        f = frames[frames["strategy"] == strategy]
        o = objects[objects["strategy"] == strategy] if len(objects) else objects
        n_boxes = pd.to_numeric(f["n_boxes"], errors="coerce")
        row: dict[str, Any] = {
            "strategy": strategy,
            "frames": len(f),
            "boxes": int(n_boxes.sum()),
            "boxes_per_frame": float(n_boxes.mean()) if len(f) else math.nan,
            "urban_share": float((f["domain"] == "urban").mean()) if len(f) else math.nan,
        }
        for c in classes:
            row[f"{c} share"] = float((o["name"] == c).mean()) if len(o) else math.nan
        v = o[o["name"].isin(VEHICLE_CLASSES)] if len(o) else o
        row["vehicle distance mean"] = float(v["distance"].mean()) if len(v) else math.nan
        row["vehicle occlusion mean"] = float(v["occlusion"].mean()) if len(v) else math.nan
        row["vehicles occluded >= 0.5"] = float((v["occlusion"] >= 0.5).mean()) if len(v) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def scenario_shares(frames: pd.DataFrame) -> pd.DataFrame:
    """Share of each scenario type among each strategy's acquired frames, pooled over
    seeds and rounds (:func:`acquired_frames` rows with a ``scenario``); the 'full' row is
    the pool's own mix. Empty when no frame has a scenario."""
    known = frames[frames["scenario"].notna()] if "scenario" in frames else frames.iloc[0:0]
    if not len(known):
        return pd.DataFrame()
    shares = pd.crosstab(known["strategy"], known["scenario"], normalize="index")
    shares = shares.reindex(strategies_in(known))
    return shares.rename_axis(index="strategy", columns=None).reset_index()


def drives_per_round(frames: pd.DataFrame) -> pd.DataFrame:
    """Distinct drives among each round's acquired frames, mean over seeds: strategy down,
    round across (a frame without a drive id counts as a drive of its own). Empty when no
    frame has a drive id."""
    if "drive_id" not in frames or not frames["drive_id"].notna().any():
        return pd.DataFrame()
    f = frames.assign(drive=frames["drive_id"].fillna("frame:" + frames["frame_key"].astype(str)))
    per_run = f.groupby(["strategy", "seed", "round"])["drive"].nunique().reset_index()
    table = per_run.pivot_table(index="strategy", columns="round", values="drive", aggfunc="mean")
    table = table.reindex(strategies_in(per_run))
    table.columns = [f"round {c}" for c in table.columns]
    return table.reset_index()


def pick_summary(frames: pd.DataFrame) -> pd.DataFrame:
    """What each rule picked, in the numbers one seed can show: per strategy, the seeds,
    the frames and boxes per frame it acquired, the share of each domain and of each
    scenario among its frames (pooled over seeds and rounds) and its distinct drives
    (mean over seeds of the drives among a run's acquired frames; a frame without a drive
    is one of its own). ``frames``: :func:`acquired_frames` rows; the 'full' row, the
    whole pool, is the mix the rules choose from."""
    if not len(frames):
        return pd.DataFrame()
    f = frames.assign(drive=frames["drive_id"].fillna("frame:" + frames["frame_key"].astype(str)))
    domains = sorted(f["domain"].dropna().unique())
    scenarios = sorted(f["scenario"].dropna().unique()) if "scenario" in f else []
    rows = []
    for strategy in strategies_in(f):
        g = f[f["strategy"] == strategy]
        row: dict[str, Any] = {
            "strategy": strategy,
            "seeds": g["seed"].nunique(),
            "frames": len(g),
            "boxes_per_frame": float(pd.to_numeric(g["n_boxes"], errors="coerce").mean()),
            "distinct drives": float(g.groupby("seed")["drive"].nunique().mean()),
        }
        for d in domains:
            row[f"{d} share"] = float((g["domain"] == d).mean())
        known = g["scenario"].dropna() if scenarios else g["domain"].iloc[0:0]
        for s in scenarios:
            row[s] = float((known == s).mean()) if len(known) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def one_seed_note(n_seeds: int) -> list[str]:
    """What a study of ``n_seeds`` seeds can and cannot show (empty for more than one)."""
    if n_seeds != 1:
        return []
    return [
        "One seed: the table above is what each rule chose on this seed's data (which domain,",
        "scenarios, how many drives, how crowded the frames), and that it shows. It cannot",
        "show which rule learns faster: a seed fixes the data, the round-0 model and the test",
        "frames, so an AUBC difference of one seed is one draw with no interval. Verdicts need",
        "several seeds (configs/highway_to_urban_v3.toml).",
    ]
