"""The paper's analyses (Feng et al., ITSC 2018, Sec. V) as pure functions over detections.

The unit of analysis is one fused detection (mean probability, mean corners, NMS; see
:mod:`alwork.uncertainty.mc`). :func:`detection_records` turns MC results and their ground truth into
one table row per detection; everything else works on that table:

- :func:`by_iou_interval`: mean scores per IoU interval (Fig. 4 epistemic, Fig. 7
  aleatoric), and :func:`trend`, the Spearman correlation of those means with the
  interval centre ("mean MI and TV fall as IoU rises" reads as a negative value);
- :func:`split_by_iou`: the confident-correct (IoU > 0.8) and wrong (IoU < 0.1) groups
  of the Fig. 5 scatter;
- :func:`distance_correlation_table`: Table II, Pearson's r of the detection's range
  with the per-axis and total variance, epistemic and aleatoric;
- :func:`sensor_facing_corners` and :func:`occluded_corner_share`: Fig. 9, the aleatoric
  variance of the corners facing the sensor against the self-occluded ones, with
  :func:`facing_side` to split it by which face of the box the sensor sees.

The aleatoric diagnosis (the true corner error against range and points) is
:mod:`alwork.eval.localisation`.

Conventions: IoU is the detection's best IoU with any vehicle ground-truth box of its
frame, ignored boxes included (a detection of a hard, ignored vehicle is still a good
box, and the question here is how good the box is, not whether it scores); 0 where it
overlaps nothing. Variances are m^2 in the LiDAR frame; distances are BEV ranges in
metres from the sensor at the origin.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from alwork.eval.metrics import best_iou
from alwork.geometry import box_corners
from alwork.markdown import markdown_table  # re-exported: the scripts print their tables with it

__all__ = [
    "IOU_BINS",
    "AXES",
    "RECORD_COLUMNS",
    "detection_records",
    "detection_sigma2",
    "by_iou_interval",
    "trend",
    "split_by_iou",
    "pearson",
    "spearman",
    "distance_correlation_table",
    "sensor_facing_corners",
    "facing_side",
    "corner_variance_means",
    "CornerShare",
    "occluded_corner_share",
    "markdown_table",
]

# Written out, not arange(0, 1.1, 0.1): 0.1 * 3 != 0.3 in floats, and an edge a hair off
# would move boxes of exactly IoU 0.3 into the wrong interval.
IOU_BINS: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
AXES = ("x", "y", "z")

RECORD_COLUMNS: tuple[str, ...] = (
    "frame", "det", "score",
    "x", "y", "z", "l", "w", "h", "yaw", "distance",
    "iou_3d", "iou_bev", "gt_index", "gt_ignored", "gt_num_points", "occlusion",
    "se", "mi", "det_se",
    "tv", "tv_x", "tv_y", "tv_z",
    "ale", "ale_x", "ale_y", "ale_z",
)


def _np(x: Any) -> np.ndarray:
    """A torch tensor (any device) or array-like as a float64-or-native numpy array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _sim_gt_occlusion(gt_boxes: np.ndarray, objects: Sequence[Mapping[str, Any]], tol: float) -> np.ndarray:
    """``[G]`` the simulator's occlusion fraction of each ground-truth box, NaN if unknown.

    The label file (which ``gt_boxes`` come from) and ``sim_gt`` list the same objects,
    but the labels went through the camera frame and two-decimal text, and DontCare or
    non-vehicle rows sit between them; so pair by nearest centre within ``tol`` metres
    rather than by position in the lists.
    """
    out = np.full(len(gt_boxes), np.nan)
    if len(gt_boxes) == 0 or len(objects) == 0:
        return out
    centres = np.asarray([o["box"][:3] for o in objects], dtype=np.float64)  # [K, 3]
    occ = np.asarray([o.get("occlusion", np.nan) for o in objects], dtype=np.float64)
    dist = np.linalg.norm(gt_boxes[:, None, :3].astype(np.float64) - centres[None], axis=-1)
    nearest = dist.argmin(axis=1)
    found = dist[np.arange(len(gt_boxes)), nearest] <= tol
    out[found] = occ[nearest[found]]
    return out


def detection_records(
    frames: Sequence[Any],
    samples: Sequence[Any],
    sim_gt: Sequence[Sequence[Mapping[str, Any]] | None] | None = None,
    *,
    sim_gt_tolerance: float = 0.3,
) -> pd.DataFrame:
    """One row per fused detection of ``frames`` (McFrame), against ``samples`` (Sample).

    Args:
        frames: MC results, one per frame, in the order of ``samples``.
        samples: the frames' ground truth; ``boxes [G, 7]`` are all its vehicles, ignored
            ones included, and all of them count for the IoU (module docstring).
        sim_gt: per frame the simulator's object list (``alwork.data.dataset.KittiDataset.sim_gt``)
            or None; gives the matched ground truth's occlusion fraction.
        sim_gt_tolerance: metres between a label box's and a sim_gt object's centre that
            still pair them (labels are rounded to centimetres in the camera frame).

    Returns:
        A DataFrame with :data:`RECORD_COLUMNS`: ``frame`` (frame id), ``det`` (rank in
        the frame, by score), ``score`` (mean vehicle probability); the fused box
        ``x .. yaw`` and its BEV range ``distance`` (m); ``iou_3d``, ``iou_bev`` with the
        best-matching ground truth and ``gt_index`` (row of ``sample.boxes`` by 3D IoU,
        -1 where nothing overlaps), that box's ``gt_ignored``, ``gt_num_points`` and
        ``occlusion`` (simulated occluded fraction in [0, 1]; NaN without sim_gt or no
        match); ``se``, ``mi`` (nats), ``det_se`` (softmax entropy of one deterministic
        pass); ``tv`` and ``tv_x/y/z`` (epistemic total variance of the MC corners, m^2);
        ``ale`` and ``ale_x/y/z`` (aleatoric variance summed over the 8 corners, m^2;
        NaN for a model without a log-variance head).
    """
    if len(frames) != len(samples):
        raise ValueError(f"{len(frames)} MC frames but {len(samples)} samples")
    if sim_gt is not None and len(sim_gt) != len(samples):
        raise ValueError(f"{len(sim_gt)} sim_gt lists but {len(samples)} samples")
    parts = []
    for k, (frame, sample) in enumerate(zip(frames, samples)):
        sim_k = sim_gt[k] if sim_gt is not None else None
        parts.append(_frame_records(frame, sample, sim_k, sim_gt_tolerance))
    if not parts:
        return pd.DataFrame({c: [] for c in RECORD_COLUMNS})
    return pd.concat(parts, ignore_index=True)


def _frame_records(frame: Any, sample: Any, sim_gt: Sequence[Mapping[str, Any]] | None,
                   sim_gt_tolerance: float) -> pd.DataFrame:
    """:func:`detection_records` of one frame: its ``D`` fused detections, rank order."""
    boxes = _np(frame.boxes).astype(np.float64).reshape(-1, 7)
    d = len(boxes)
    cols: dict[str, Any] = {
        "frame": [sample.frame_id] * d,
        "det": np.arange(d),
        "score": _np(frame.scores).astype(np.float64).reshape(-1),
    }
    for j, name in enumerate(("x", "y", "z", "l", "w", "h", "yaw")):
        cols[name] = boxes[:, j]
    cols["distance"] = np.hypot(boxes[:, 0], boxes[:, 1])
    cols.update(_match_columns(boxes, sample, sim_gt, sim_gt_tolerance))
    cols.update(_uncertainty_columns(frame, d))
    return pd.DataFrame(cols, columns=list(RECORD_COLUMNS))


def _match_columns(boxes: np.ndarray, sample: Any, sim_gt: Sequence[Mapping[str, Any]] | None,
                   sim_gt_tolerance: float) -> dict[str, Any]:
    """Per detection ``boxes [D, 7]``: the best-matching ground truth of ``sample`` by 3D
    IoU and what is known of it (``iou_3d``, ``iou_bev``, ``gt_index``, ``gt_ignored``,
    ``gt_num_points``, ``occlusion``)."""
    gt = np.asarray(sample.boxes, dtype=np.float64).reshape(-1, 7)
    b3 = best_iou(boxes, gt, iou="3d")
    bb = best_iou(boxes, gt, iou="bev")
    gi = b3.gt_index
    has = gi >= 0
    safe = np.where(has, gi, 0)
    ignored = np.asarray(sample.ignore, dtype=bool).reshape(-1)
    npts = np.asarray(sample.num_points).reshape(-1) if sample.num_points is not None else None
    occ_gt = (
        _sim_gt_occlusion(gt, sim_gt, sim_gt_tolerance)
        if sim_gt is not None
        else np.full(len(gt), np.nan)
    )
    return {
        "iou_3d": b3.iou,
        "iou_bev": bb.iou,
        "gt_index": gi,
        # pandas' nullable types keep "no match" apart from False / 0.
        "gt_ignored": pd.array([bool(ignored[g]) if h else None for g, h in zip(safe, has)], dtype="boolean"),
        "gt_num_points": pd.array(
            [int(npts[g]) if h and npts is not None else None for g, h in zip(safe, has)], dtype="Int64"
        ),
        "occlusion": np.where(has, occ_gt[safe] if len(gt) else np.nan, np.nan),
    }


def _uncertainty_columns(frame: Any, d: int) -> dict[str, Any]:
    """Per fused detection of ``frame`` (``D`` of them): ``se``, ``mi``, ``det_se`` (nats),
    ``tv`` and ``ale`` with their per-axis parts (m^2; ``ale`` NaN without a log-variance head)."""
    idx = _np(frame.index).astype(np.int64)
    tv_axis = _np(frame.tv_axis)[idx].reshape(d, 3)
    sigma2 = frame.sigma2
    if sigma2 is None:
        ale_axis = np.full((d, 3), np.nan)
    else:
        ale_axis = _np(sigma2)[idx].reshape(d, 8, 3).sum(axis=1)
    cols: dict[str, Any] = {
        "se": _np(frame.se)[idx].astype(np.float64),
        "mi": _np(frame.mi)[idx].astype(np.float64),
        "det_se": _np(frame.det_se)[idx].astype(np.float64),
        "tv": tv_axis.sum(axis=1),
    }
    for j, a in enumerate(AXES):
        cols[f"tv_{a}"] = tv_axis[:, j]
    cols["ale"] = ale_axis.sum(axis=1)
    for j, a in enumerate(AXES):
        cols[f"ale_{a}"] = ale_axis[:, j]
    return cols


def detection_sigma2(frames: Sequence[Any]) -> np.ndarray:
    """The detections' aleatoric corner variances ``[sum D, 8, 3]`` (m^2), in the row order
    of :func:`detection_records`; NaN for frames of a model without a log-variance head."""
    parts = []
    for frame in frames:
        idx = _np(frame.index).astype(np.int64)
        if frame.sigma2 is None:
            parts.append(np.full((len(idx), 8, 3), np.nan))
        else:
            parts.append(_np(frame.sigma2)[idx].astype(np.float64).reshape(-1, 8, 3))
    return np.concatenate(parts) if parts else np.zeros((0, 8, 3))


# --- per IoU interval (Fig. 4, Fig. 7) -----------------------------------------------------


def by_iou_interval(
    records: pd.DataFrame,
    columns: str | Sequence[str],
    bins: Sequence[float] = IOU_BINS,
    iou_column: str = "iou_3d",
) -> pd.DataFrame:
    """Mean of ``columns`` over the detections in each IoU interval.

    Intervals are ``[bins[k], bins[k+1])``, the last one closed, so IoU 0 (a detection
    overlapping nothing) lands in the first and IoU 1 in the last. Rows whose IoU is NaN
    or outside the bins are left out; NaN values of a column are skipped in its mean.

    Returns one row per interval, empty ones included (``n`` 0, means NaN): ``interval``
    (text such as ``[0.1, 0.2)``), ``lo``, ``hi``, ``centre``, ``n``, then one column of
    means per entry of ``columns``.
    """
    cols = [columns] if isinstance(columns, str) else list(columns)
    edges = np.asarray(bins, dtype=np.float64)
    if edges.ndim != 1 or len(edges) < 2 or not np.all(np.diff(edges) > 0):
        raise ValueError(f"bins must be at least two increasing edges, got {tuple(bins)}")
    iou = records[iou_column].to_numpy(dtype=np.float64)
    k = np.searchsorted(edges, iou, side="right") - 1
    k = np.where(iou == edges[-1], len(edges) - 2, k)  # close the last interval
    valid = np.isfinite(iou) & (k >= 0) & (k < len(edges) - 1)
    rows = []
    for b in range(len(edges) - 1):
        sel = valid & (k == b)
        lo, hi = float(edges[b]), float(edges[b + 1])
        right = "]" if b == len(edges) - 2 else ")"
        row: dict[str, Any] = {
            "interval": f"[{lo:g}, {hi:g}{right}",
            "lo": lo,
            "hi": hi,
            "centre": 0.5 * (lo + hi),
            "n": int(sel.sum()),
        }
        for c in cols:
            v = records[c].to_numpy(dtype=np.float64)[sel]
            v = v[np.isfinite(v)]
            row[c] = float(v.mean()) if len(v) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def trend(table: pd.DataFrame, column: str, min_count: int = 1) -> float:
    """Spearman's rho between interval centre and the mean ``column`` of a
    :func:`by_iou_interval` table, over intervals with ``n >= min_count`` and a finite
    mean. -1: the mean falls with every step up in IoU; NaN with fewer than 2 intervals.
    """
    keep = (table["n"] >= min_count) & np.isfinite(table[column].to_numpy(dtype=np.float64))
    return spearman(table.loc[keep, "centre"], table.loc[keep, column])


def split_by_iou(
    records: pd.DataFrame, low: float = 0.1, high: float = 0.8, iou_column: str = "iou_3d"
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Fig. 5's two groups: ``(IoU > high, IoU < low)``, strict on both sides."""
    iou = records[iou_column].to_numpy(dtype=np.float64)
    return records[iou > high], records[iou < low]


# --- correlation (Table II) -----------------------------------------------------------------


def pearson(x: Any, y: Any) -> float:
    """Pearson's r of two equally long 1-D samples, over the pairs where both are finite.

    NaN where fewer than two pairs remain or either side is constant (r is undefined).
    """
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    b = np.asarray(y, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"pearson: x has {a.size} values, y has {b.size}")
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if len(a) < 2:
        return math.nan
    da, db = a - a.mean(), b - b.mean()
    denom = math.sqrt(float((da * da).sum()) * float((db * db).sum()))
    if denom == 0.0:
        return math.nan
    # Rounding can push |r| a few ulps past 1 for exactly collinear data.
    return float(np.clip((da * db).sum() / denom, -1.0, 1.0))


def _ranks(v: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties sharing their average rank (the usual rule for Spearman)."""
    return pd.Series(v).rank(method="average").to_numpy(dtype=np.float64)


def spearman(x: Any, y: Any) -> float:
    """Spearman's rho: Pearson's r of the ranks, over the pairs where both are finite."""
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    b = np.asarray(y, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"spearman: x has {a.size} values, y has {b.size}")
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 2:
        return math.nan
    return pearson(_ranks(a[ok]), _ranks(b[ok]))


def distance_correlation_table(
    records_epistemic: pd.DataFrame | None,
    records_aleatoric: pd.DataFrame | None,
    min_iou: float = 0.0,
    iou_column: str = "iou_3d",
) -> pd.DataFrame:
    """Table II: Pearson's r of the detection's BEV range with its variance.

    The ``epistemic`` row correlates ``distance`` with ``tv_x, tv_y, tv_z, tv`` of
    ``records_epistemic``; the ``aleatoric`` row with ``ale_x, ale_y, ale_z, ale`` of
    ``records_aleatoric``. A None input leaves its row out. Only detections with
    ``IoU >= min_iou`` count (0 keeps all, false positives too; 0.5 keeps detections of
    real vehicles).

    Returns a DataFrame indexed by ``uncertainty`` with columns ``x``, ``y``, ``z``,
    ``all`` (r, NaN where undefined) and ``n`` (detections used).
    """
    rows = {}
    for name, recs, prefix in (
        ("epistemic", records_epistemic, "tv"),
        ("aleatoric", records_aleatoric, "ale"),
    ):
        if recs is None:
            continue
        sel = recs[recs[iou_column].to_numpy(dtype=np.float64) >= min_iou]
        dist = sel["distance"].to_numpy(dtype=np.float64)
        row = {a: pearson(dist, sel[f"{prefix}_{a}"]) for a in AXES}
        row["all"] = pearson(dist, sel[prefix])
        row["n"] = int(len(sel))
        rows[name] = row
    table = pd.DataFrame.from_dict(rows, orient="index", columns=["x", "y", "z", "all", "n"])
    table.index.name = "uncertainty"
    return table


# --- facing vs occluded corners (Fig. 9) ---------------------------------------------------


def sensor_facing_corners(boxes: Any) -> np.ndarray:
    """``[D, 8]`` bool: the corners of ``boxes [D, 7]`` that face the sensor.

    Rule: of the four BEV corners, the two nearest the sensor (origin) face it, together
    with their top twins (corner ``k + 4`` above corner ``k``); the other four are the
    self-occluded ones. Fixing the count at four against four keeps the two means
    comparable for every view: "nearer than the box centre" can pick 0, 1 or 2 corners,
    and from a diagonal view three corners are visible, one of which this rule counts as
    occluded. Seen straight ahead at yaw 0 the facing corners are the rear ones, 1 and 2
    (rear-left, rear-right; docs/conventions.md section 1) and 5, 6. A tie for second place (a view
    along a diagonal direction) goes to the lower corner index.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    bev = box_corners(b)[:, :4, :2]  # [D, 4, 2]
    rng = np.linalg.norm(bev, axis=-1)
    nearest = np.argsort(rng, axis=1, kind="stable")[:, :2]  # [D, 2]
    bottom = np.zeros((len(b), 4), dtype=bool)
    np.put_along_axis(bottom, nearest, True, axis=1)
    return np.concatenate([bottom, bottom], axis=1)


_SIDES = {(1, 2): "rear", (0, 3): "front", (0, 1): "left", (2, 3): "right"}


def facing_side(boxes: Any) -> np.ndarray:
    """``[D]`` the face of each box (in its own corner order) that faces the sensor:
    ``rear`` (corners 1, 2), ``front`` (0, 3), ``left`` (0, 1) or ``right`` (2, 3).

    The two nearest BEV corners are always adjacent (their order is that of the corner
    offset's projection on the line of sight), so these four cover every box. Fig. 9's
    share can only separate "occluded" from "a fixed set of corner indices" when more
    than one side occurs: on a road where nearly every vehicle shows its rear, a head
    that simply predicts more variance for the front corners passes too.
    """
    facing = sensor_facing_corners(boxes)[:, :4]
    pairs = [tuple(np.flatnonzero(row)) for row in facing]
    return np.asarray([_SIDES[p] for p in pairs], dtype=object)


def corner_variance_means(sigma2: Any, boxes: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per detection, the mean corner variance of the facing and of the occluded corners.

    ``sigma2 [D, 8, 3]`` (m^2, LiDAR frame, corner order of ``boxes``), ``boxes [D, 7]``.
    A corner's variance is the sum over x, y and z (the trace of its covariance), so it
    does not depend on how the box is turned. Returns ``(facing [D], occluded [D])``.
    """
    s = np.asarray(sigma2, dtype=np.float64).reshape(-1, 8, 3)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(s) != len(b):
        raise ValueError(f"sigma2 has {len(s)} detections, boxes {len(b)}")
    per_corner = s.sum(axis=-1)  # [D, 8]
    facing = sensor_facing_corners(b)
    # Four corners on each side by construction, so a plain mean over the mask works.
    f = np.where(facing, per_corner, 0.0).sum(axis=1) / 4.0
    o = np.where(~facing, per_corner, 0.0).sum(axis=1) / 4.0
    return f, o


class CornerShare(NamedTuple):
    """Fig. 9 in numbers: mean corner variance (m^2) facing / occluded over the
    detections, the share of detections whose occluded mean is strictly higher, and the
    number of detections with finite variances that entered."""

    facing: float
    occluded: float
    share: float
    n: int


def occluded_corner_share(sigma2: Any, boxes: Any) -> CornerShare:
    """Aleatoric variance of sensor-facing against occluded corners (Fig. 9).

    ``sigma2 [D, 8, 3]`` (m^2), ``boxes [D, 7]``; see :func:`corner_variance_means` and
    :func:`sensor_facing_corners`. Detections with a non-finite variance are left out;
    with none left every number is NaN and ``n`` is 0.
    """
    f, o = corner_variance_means(sigma2, boxes)
    ok = np.isfinite(f) & np.isfinite(o)
    f, o = f[ok], o[ok]
    if len(f) == 0:
        return CornerShare(math.nan, math.nan, math.nan, 0)
    return CornerShare(float(f.mean()), float(o.mean()), float((o > f).mean()), int(len(f)))

