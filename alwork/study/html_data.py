"""The data of the HTML report page: what each rule queued, and the frames to draw.

One database read per piece, then plain JSON-able values (dicts, lists, numbers, strings)
that :mod:`alwork.study.html_report` embeds in the page:

- :func:`queue_rows`: every frame each (experiment, round >= 1) queued, in rank order, with
  the frame score the round ranked it by (the gallery's reading of ``frame_scores``);
- :func:`other_ranks`: for each queued frame, its rank under the other rules of the same
  seed and round: in their queue, and among their scored candidates where they stored
  frame scores;
- :func:`frame_views`: each queued frame's bird's-eye view (its points subsampled, its
  ground-truth vehicles) and, for the best-ranked picks, the detections of the model the
  round scored with, recomputed as the gallery does (:func:`alwork.study.gallery.load_panels`);
- :func:`coverage` and :func:`mix`: the drives each rule took per round, and the class and
  distance mix of its picks against the pool's.

Boxes in the page are ``[x, y, l, w, yaw]`` (metres, radians, LiDAR frame: the BEV part
of docs/conventions.md section 1); points are int16 pairs at :data:`POINT_SCALE` per metre.
"""

from __future__ import annotations

import base64
import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import select
from sqlalchemy.orm import Session

from alwork.errors import AlworkError
from alwork.pool.schema import Acquisition, Frame, Query, Round
from alwork.study.gallery import _round_frame_scores, _ranked_by, load_panels
from alwork.study.picks import VEHICLE_CLASSES

POINT_SCALE = 20.0  # int16 units per metre: 5 cm steps, +-1638 m
POINT_CELL = 0.2  # metres: one point kept per occupied BEV cell of this size
MAX_POINTS = 1000  # per frame, after the cell thinning: 5.3 kB of base64 each, most of a page's bytes
DISTANCE_BINS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, math.inf)  # metres
QUEUE_COLUMNS = ["experiment", "strategy", "seed", "round", "rank", "frame_id", "frame_key", "path",
                 "score", "domain", "n_boxes", "drive_id", "scenario", "checkpoint_path", "checkpoint_sha256"]


def frame_ref(seed: int, key: str) -> str:
    """A frame's identity across the experiments of a seed: the seed and the frame's key.
    The runs of one seed simulate the same frames (each into its own folder, with its own
    ``frames`` rows), so one key of one seed is one frame, drawn once in the page."""
    return f"{int(seed)}|{key}"


def plain_value(value: Any) -> Any:
    """A value JSON can hold: NaN and infinities as None, numpy scalars as Python's."""
    if value is None or value is pd.NA:
        return None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def _shown(v: Any) -> str:
    """A display cell: a float the Markdown formatter left as a number rounds as its cells do."""
    from alwork.markdown import cell

    return cell(v) if isinstance(v, (float, np.floating)) else str(v)


def table_payload(df: pd.DataFrame, display: pd.DataFrame | None = None) -> dict[str, Any]:
    """A table for the page: ``columns``, ``rows`` (the values as stored, NaN as None) and
    ``display`` (the strings the Markdown report shows, where it formats the table)."""
    out: dict[str, Any] = {
        "columns": [str(c) for c in df.columns],
        "rows": [[plain_value(v) for v in row] for row in df.itertuples(index=False)],
    }
    if display is not None:
        out["display_columns"] = [str(c) for c in display.columns]
        out["display"] = [[_shown(v) for v in row] for row in display.itertuples(index=False)]
    return out


def queue_rows(s: Session, exps: pd.DataFrame) -> pd.DataFrame:
    """Every frame the rounds >= 1 of ``exps`` (rows of
    :func:`~alwork.study.tables.study_experiments`) queued: :data:`QUEUE_COLUMNS`, by
    experiment, round and rank. A round without stored queries (a database written
    before them) gives its acquisitions in their rank order instead. ``checkpoint_*``
    is the model of the round before, the one that scored the pool."""
    ids = [int(i) for i in exps["experiment_id"]]
    frame_cols = (Frame.id, Frame.key, Frame.path, Frame.domain, Frame.n_boxes, Frame.drive_id, Frame.scenario)
    queued = s.execute(
        select(Round.experiment_id, Round.round_index, Query.round_id, Query.rank, Query.score, *frame_cols)
        .join(Query, Query.round_id == Round.id).join(Frame, Frame.id == Query.frame_id)
        .where(Round.experiment_id.in_(ids), Round.round_index >= 1)
    ).all()
    with_queries = {int(r.round_id) for r in queued}
    acquired = s.execute(
        select(Round.experiment_id, Round.round_index, Acquisition.round_id, Acquisition.rank,
               Acquisition.score, *frame_cols)
        .join(Acquisition, Acquisition.round_id == Round.id).join(Frame, Frame.id == Acquisition.frame_id)
        .where(Round.experiment_id.in_(ids), Round.round_index >= 1)
    ).all()
    rows = list(queued) + [r for r in acquired if int(r.round_id) not in with_queries]
    stored = _round_frame_scores(s, {int(r.round_id) for r in rows})
    checkpoints = {(int(e), int(i)): (p, h) for e, i, p, h in s.execute(
        select(Round.experiment_id, Round.round_index, Round.checkpoint_path, Round.checkpoint_sha256)
        .where(Round.experiment_id.in_(ids)))}
    meta = exps.set_index("experiment_id")
    out = []
    for r in rows:
        e = int(r.experiment_id)
        ckpt = checkpoints.get((e, int(r.round_index) - 1), (None, None))
        out.append((meta.at[e, "experiment"], meta.at[e, "strategy"], int(meta.at[e, "seed"]), int(r.round_index),
                    int(r.rank), int(r.id), r.key, r.path, _ranked_by(stored.get(int(r.round_id)), int(r.id), r.score),
                    r.domain, r.n_boxes, r.drive_id, r.scenario, *ckpt))
    table = pd.DataFrame(out, columns=QUEUE_COLUMNS)
    return table.sort_values(["seed", "round", "experiment", "rank"], kind="stable").reset_index(drop=True)


def other_ranks(s: Session, exps: pd.DataFrame, queue: pd.DataFrame) -> dict[str, dict[str, dict[str, Any]]]:
    """``"<seed>|<round>" -> frame ref -> strategy -> {rank, score_rank, of}``: for every
    frame any rule queued at that seed and round, its rank in each rule's queue there
    (None: not queued) and, where that rule's round stored frame scores, its rank by
    score among that rule's ``of`` scored candidates (1 = highest; None: not one of them).
    ``queue`` is :func:`queue_rows` of ``exps``."""
    if not len(queue):
        return {}
    ids = [int(i) for i in exps["experiment_id"]]
    id_of = dict(zip(exps["experiment"], exps["experiment_id"].astype(int)))
    round_of = {(int(e), int(i)): int(r) for r, e, i in s.execute(
        select(Round.id, Round.experiment_id, Round.round_index).where(Round.experiment_id.in_(ids)))}
    wanted = {round_of[(id_of[x], int(r))] for x, r in zip(queue["experiment"], queue["round"])}
    stored = _round_frame_scores(s, wanted)
    seed_of = dict(zip(exps["experiment_id"].astype(int), exps["seed"].astype(int)))
    refs = {int(i): frame_ref(seed_of[int(e)], k) for i, e, k in s.execute(
        select(Frame.id, Frame.experiment_id, Frame.key).where(Frame.experiment_id.in_(ids)))}
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for (seed, rnd), group in queue.groupby(["seed", "round"], sort=True):
        here = list(dict.fromkeys(frame_ref(seed, k) for k in group["frame_key"]))
        table: dict[str, dict[str, Any]] = {ref: {} for ref in here}
        for (experiment, strategy), own in group.groupby(["experiment", "strategy"], sort=False):
            in_queue = {frame_ref(seed, k): int(r) for k, r in zip(own["frame_key"], own["rank"])}
            by_score, n = _score_ranks(stored.get(round_of[(id_of[experiment], int(rnd))]), refs)
            for ref in here:
                table[ref][str(strategy)] = {"rank": in_queue.get(ref), "score_rank": by_score.get(ref), "of": n}
        out[f"{seed}|{rnd}"] = table
    return out


def _score_ranks(stored: tuple[np.ndarray, np.ndarray] | None, refs: Mapping[int, str]) -> tuple[dict[str, int], int]:
    """Frame ref -> rank by descending stored score (ties share the better rank), and the
    number of scored candidates; nothing where the round stored no frame scores."""
    if stored is None:
        return {}, 0
    ids, values = stored
    finite = np.isfinite(values)
    descending = np.sort(-values[finite])
    ranks = {}
    for fid, v in zip(ids[finite], values[finite]):
        ref = refs.get(int(fid))
        if ref is not None:
            ranks[ref] = int(np.searchsorted(descending, -v, side="left")) + 1
    return ranks, int(finite.sum())


def encode_points(points: np.ndarray, x_range: tuple[float, float], y_range: tuple[float, float],
                  max_points: int = MAX_POINTS) -> str:
    """A scan ``[P, >=2]`` (metres) as the page draws it: base64 of little-endian int16
    ``[x0, y0, x1, y1, ...]`` at :data:`POINT_SCALE` per metre. Points outside the x, y
    ranges are dropped, one point is kept per occupied :data:`POINT_CELL` cell (the BEV
    shows occupancy), and then at most ``max_points`` evenly spaced ones (deterministic:
    the same scan gives the same page)."""
    pts = np.asarray(points, dtype=np.float64)
    pts = pts.reshape(len(pts), -1)[:, :2] if pts.size else np.zeros((0, 2))
    inside = ((pts[:, 0] >= x_range[0]) & (pts[:, 0] < x_range[1])
              & (pts[:, 1] >= y_range[0]) & (pts[:, 1] < y_range[1]))
    pts = pts[inside]
    # One integer per cell (row-major over the y range): a 1-D unique, far faster than
    # np.unique over rows.
    width = int(np.ceil((y_range[1] - y_range[0]) / POINT_CELL)) + 1
    cells = (np.floor((pts[:, 0] - x_range[0]) / POINT_CELL).astype(np.int64) * width
             + np.floor((pts[:, 1] - y_range[0]) / POINT_CELL).astype(np.int64))
    _, first = np.unique(cells, return_index=True)
    pts = pts[np.sort(first)]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).round().astype(np.int64)]
    q = np.clip(np.round(pts * POINT_SCALE), -32768, 32767).astype("<i2")
    return base64.b64encode(q.tobytes()).decode("ascii")


def decode_points(text: str) -> np.ndarray:
    """The inverse of :func:`encode_points` up to its thinning: ``[P, 2]`` metres."""
    return np.frombuffer(base64.b64decode(text), dtype="<i2").reshape(-1, 2).astype(np.float64) / POINT_SCALE


def bev_boxes(boxes: np.ndarray) -> list[list[float]]:
    """``[K, 7]`` boxes as the page's ``[x, y, l, w, yaw]`` lists, rounded to the centimetre."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    b = b[np.isfinite(b).all(axis=1)]
    return [[round(float(v), 2) for v in row] for row in b[:, [0, 1, 3, 4, 6]]]


def pool_frames(s: Session, exps: pd.DataFrame) -> pd.DataFrame:
    """The pool every rule of a seed chose from: the frames of the seed's first experiment
    that began in the pool (still there, or labeled by a round >= 1). Columns ``seed,
    frame_key, path, domain, n_boxes, drive_id, scenario``."""
    first = exps.sort_values("experiment_id").groupby("seed", as_index=False).first()
    seed_of = dict(zip(first["experiment_id"].astype(int), first["seed"].astype(int)))
    rows = s.execute(
        select(Frame.experiment_id, Frame.key, Frame.path, Frame.domain, Frame.n_boxes, Frame.drive_id,
               Frame.scenario)
        .where(Frame.experiment_id.in_(list(seed_of)), (Frame.split == "pool") | (Frame.labeled_round >= 1))
        .order_by(Frame.experiment_id, Frame.key)
    ).all()
    out = pd.DataFrame(rows, columns=["experiment_id", "frame_key", "path", "domain", "n_boxes", "drive_id",
                                      "scenario"])
    out.insert(0, "seed", out.pop("experiment_id").map(seed_of))
    return out


def coverage(picked: pd.DataFrame, pool: pd.DataFrame) -> dict[str, Any]:
    """The drives each rule took: ``drives`` the pool's drives (a frame without a drive is
    its own), ``pool`` their frame counts per seed, ``runs`` one entry per (strategy,
    seed, round) with the frames taken from each drive. ``picked`` holds
    :func:`~alwork.study.tables.acquired_frames` rows. All empty for a pool without drive
    ids (i.i.d. frames), as the Markdown report's drives table is."""
    if "drive_id" not in pool or not pool["drive_id"].notna().any():
        return {"drives": [], "pool": {}, "runs": []}  # an i.i.d. pool: every frame its own drive

    def drive(df: pd.DataFrame) -> pd.Series:
        return df["drive_id"].fillna("frame:" + df["frame_key"].astype(str)).astype(str)

    sizes = pool.assign(drive=drive(pool)).groupby(["seed", "drive"]).size() if len(pool) else pd.Series(dtype=int)
    drives = sorted({d for _, d in sizes.index})
    runs = []
    if len(picked):
        taken = picked.assign(drive=drive(picked)).groupby(["strategy", "seed", "round", "drive"]).size()
        for (strategy, seed, rnd), counts in taken.groupby(level=[0, 1, 2]):
            runs.append({"strategy": str(strategy), "seed": int(seed), "round": int(rnd),
                         "drives": {str(k[3]): int(v) for k, v in counts.items()}})
    return {"drives": drives,
            "pool": {f"{seed}": {d: int(n) for (s, d), n in sizes.items() if s == seed}
                     for seed in sorted({s for s, _ in sizes.index})},
            "runs": runs}


def mix(objects: pd.DataFrame, pool_objects: pd.DataFrame) -> dict[str, Any]:
    """Class and distance mix of the simulator's objects in each rule's acquired frames,
    pooled over seeds and rounds, against the pool's (the first row, ``'pool'``): per row
    the share of each class among its objects, and the share of its vehicles in each
    distance bin of :data:`DISTANCE_BINS` (metres). Empty without ``sim_gt`` objects."""
    if not len(objects) and not len(pool_objects):
        return {}
    from alwork.study.picks import class_order
    from alwork.study.tables import strategies_in

    names = pd.concat([objects["name"], pool_objects["name"]]) if len(objects) else pool_objects["name"]
    classes = class_order(names)
    edges = np.asarray(DISTANCE_BINS)

    def row(label: str, o: pd.DataFrame) -> dict[str, Any]:
        v = o[o["name"].isin(VEHICLE_CLASSES)]
        hist = np.histogram(v["distance"].to_numpy(dtype=np.float64), bins=edges)[0] if len(v) else np.zeros(len(edges) - 1)
        return {"strategy": label, "objects": int(len(o)), "vehicles": int(len(v)),
                "class_share": [plain_value(float((o["name"] == c).mean())) if len(o) else None for c in classes],
                "distance_share": [plain_value(float(h / len(v))) if len(v) else None for h in hist]}

    rows = [row("pool", pool_objects)] if len(pool_objects) else []
    for strategy in strategies_in(objects) if len(objects) else []:
        if strategy != "full":  # the reference takes the whole pool: the pool row already
            rows.append(row(str(strategy), objects[objects["strategy"] == strategy]))
    labels = [f"{lo:g}-{hi:g}" if math.isfinite(hi) else f">= {lo:g}" for lo, hi in zip(edges[:-1], edges[1:])]
    return {"classes": classes, "distance_bins": labels, "rows": rows}


def frame_views(
    s: Session, queue: pd.DataFrame, detect_top: int, notes: list[str]
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """``(frames, detections)`` of every queued frame.

    ``frames``: frame ref -> ``{key, domain, drive, scenario, n_boxes, points, gt,
    gt_ignored}`` (points as :func:`encode_points`, on the grid of the first experiment
    that queued it; ``gt`` its vehicles as :func:`bev_boxes`, ``gt_ignored`` per box,
    None where not known). ``detections``: ``"<experiment>|<round>|<ref>" -> {boxes, p,
    mi}`` for the ``detect_top`` best-ranked picks of each queue of the lowest seed (0:
    none): the fused MC
    detections of the model that scored that round, recomputed
    (:func:`~alwork.study.gallery.load_panels`); where that model cannot be read, a note
    says so and the frame is drawn without them."""
    from alwork.experiment import experiment_settings

    _datasets.cache_clear()  # a data folder rewritten since the last page is listed afresh
    frames: dict[str, dict[str, Any]] = {}
    dets: dict[str, dict[str, Any]] = {}
    grids: dict[str, Any] = {}

    def grid_of(experiment: str) -> Any:
        if experiment not in grids:
            grids[experiment] = experiment_settings(s, experiment).grid
        return grids[experiment]

    def remember(row: Any, points: np.ndarray, gt: np.ndarray, ignored: np.ndarray | None) -> None:
        grid = grid_of(row.experiment)
        frames[frame_ref(row.seed, row.frame_key)] = {
            "key": row.frame_key, "domain": row.domain, "drive": plain_value(row.drive_id),
            "scenario": plain_value(row.scenario), "n_boxes": plain_value(row.n_boxes),
            "points": encode_points(points, grid.x_range, grid.y_range), "gt": bev_boxes(gt),
            "gt_ignored": None if ignored is None else [bool(v) for v in ignored]}

    # The lowest seed's queues only, as the gallery draws one seed: an MC pass per frame
    # for every seed of a 10-rule, 4-seed study would take longer than its report.
    first_seed = queue["seed"].min() if len(queue) else None
    top = queue[(queue["rank"] <= detect_top) & (queue["seed"] == first_seed)] if detect_top > 0 else queue.iloc[0:0]
    failed: list[str] = []
    for (experiment, rnd), rows in top.groupby(["experiment", "round"], sort=False):
        try:
            panels = load_panels(s, rows)
        except AlworkError as exc:
            failed.append(f"round {rnd} ({exc})")
            continue
        flat = [p for ps in panels.values() for p in ps]
        ordered = [r for strategy in panels for r in rows[rows["strategy"] == strategy].itertuples(index=False)]
        for row, panel in zip(ordered, flat):
            ref = frame_ref(row.seed, row.frame_key)
            if ref not in frames:
                remember(row, panel.points, panel.gt_boxes, panel.gt_ignored)
            dets[f"{experiment}|{rnd}|{ref}"] = {
                "boxes": bev_boxes(panel.det_boxes), "p": [round(float(v), 4) for v in panel.det_p],
                "mi": [round(float(v), 5) for v in panel.det_mi]}
    if failed:  # one line, not one per queue: a database without checkpoints fails them all
        more = f" and {len(failed) - 1} more" if len(failed) > 1 else ""
        notes.append(f"{len(failed)} queues drawn without detections: {failed[0]}{more}")
    for row in queue.itertuples(index=False):
        if frame_ref(row.seed, row.frame_key) not in frames:
            points, gt = _read_frame(row.path, row.frame_key)
            remember(row, points, gt, None)
    return frames, dets


def _read_frame(path: str, frame_key: str) -> tuple[np.ndarray, np.ndarray]:
    """A frame's scan ``[P, 4]`` and vehicle boxes ``[G, 7]`` from its KITTI files; empty
    arrays where they cannot be read (a pool whose files moved: the page still lists it)."""
    from alwork.errors import DataError
    from alwork.study.gallery import _frame_source

    root, fid = _frame_source(path, frame_key)
    try:
        ds = _datasets(root)
        points = ds.points(fid)
    except (DataError, OSError):
        return np.zeros((0, 4)), np.zeros((0, 7))
    try:
        boxes, names, _ = ds.labels(fid) if ds.has_labels(fid) else (np.zeros((0, 7)), [], None)
    except (DataError, OSError):
        return points, np.zeros((0, 7))
    keep = np.isin(np.asarray(names, dtype=object), VEHICLE_CLASSES) if len(names) else np.zeros(0, bool)
    return points, np.asarray(boxes, dtype=np.float64).reshape(-1, 7)[keep]


@functools.lru_cache(maxsize=64)
def _datasets(root: Path) -> Any:
    """The KITTI split at ``root``, listed once per page however many frames it holds."""
    from alwork.data.dataset import KittiDataset

    return KittiDataset(root, require_labels=False)
