"""What makes a box hard to localise: the aleatoric diagnosis as pure functions.

The true corner error of matched detections (:func:`corner_residuals`,
:func:`corner_error_columns`), Pearson's r that says why it is undefined
(:func:`pearson_with_reason`, :func:`correlation_table`), means per distance bin
(:func:`binned_means`) and the power law of the point count with range
(:func:`loglog_slope`); ``scripts/diagnose_aleatoric.py`` prints them. Distances are BEV
ranges in metres from the sensor at the origin; errors metres, variances m^2.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from alwork.eval.analysis import AXES, by_iou_interval, pearson, spearman
from alwork.eval.records import corner_residuals as corner_residuals  # re-exported here

# BEV range bins of the diagnosis (m); the default grid ends at x = 60 m.
DISTANCE_BINS: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0, 60.0)


class Correlation(NamedTuple):
    """Pearson's r with what it rests on.

    ``r`` in [-1, 1], NaN where undefined; ``n`` the finite pairs it used; ``note`` empty
    when r is defined, else why it is not (too few pairs, a constant side).
    """

    r: float
    n: int
    note: str


def pearson_with_reason(x: Any, y: Any) -> Correlation:
    """Pearson's r of two equally long samples over their finite pairs, saying why it is NaN.

    ``x``, ``y``: any shape, flattened, same number of values (else ValueError). A pair
    counts only if both values are finite. r is undefined, and the note says so, with
    fewer than two pairs or when either side takes one value only. Constancy is tested
    exactly (all values equal), not as a zero sum of squares: the mean of [0.1, 0.1, 0.1]
    is not exactly 0.1 in floats, and r of such rounding residue would be noise.
    """
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    b = np.asarray(y, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"pearson_with_reason: x has {a.size} values, y has {b.size}")
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    n = int(len(a))
    if n < 2:
        return Correlation(math.nan, n, f"undefined: {n} finite pair(s), r needs at least 2")
    for name, v in (("x", a), ("y", b)):
        if np.ptp(v) == 0.0:
            return Correlation(math.nan, n, f"undefined: {name} is constant ({v[0]:g}) over the {n} finite pairs")
    return Correlation(pearson(a, b), n, "")


def correlation_table(frame: pd.DataFrame, pairs: Sequence[tuple[str, str]]) -> pd.DataFrame:
    """Pearson's and Spearman's r for each ``(x column, y column)`` of ``pairs`` in ``frame``.

    Returns one row per pair: ``x``, ``y`` (the column names), ``pearson`` (NaN where
    undefined), ``spearman`` (the rank correlation, robust to the heavy tail of squared
    errors), ``n`` (finite pairs) and ``note`` (why Pearson's r is undefined; else empty).
    """
    rows = []
    for xc, yc in pairs:
        c = pearson_with_reason(frame[xc], frame[yc])
        rows.append({"x": xc, "y": yc, "pearson": c.r, "spearman": spearman(frame[xc], frame[yc]),
                     "n": c.n, "note": c.note})
    return pd.DataFrame(rows, columns=["x", "y", "pearson", "spearman", "n", "note"])


def binned_means(by: Any, values: Mapping[str, Any], edges: Sequence[float] = DISTANCE_BINS) -> pd.DataFrame:
    """Means of ``values`` per bin of ``by``.

    ``by [N]`` the binned quantity (e.g. BEV range, m); ``values`` maps column names to
    ``[N]`` arrays. Bins are ``[edges[k], edges[k+1])``, the last one closed; values of
    ``by`` that are NaN or outside the edges are left out, and NaN entries of a column are
    skipped in its mean (so ``n``, the rows in the bin, can exceed the values a mean used).
    Returns one row per bin, empty ones included (``n`` 0, means NaN): ``interval``,
    ``lo``, ``hi``, ``centre``, ``n`` and one column of means per key of ``values``.
    """
    b = np.asarray(by, dtype=np.float64).reshape(-1)
    cols = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in values.items()}
    for k, v in cols.items():
        if v.shape != b.shape:
            raise ValueError(f"binned_means: {k} has {v.size} values, by has {b.size}")
    key = "__by__"  # a name no value column can take
    frame = pd.DataFrame({key: b, **cols})
    # by_iou_interval bins any column the same way; the IoU in its name is only its default.
    return by_iou_interval(frame, list(cols), bins=edges, iou_column=key)


def loglog_slope(x: Any, y: Any) -> float:
    """Exponent ``b`` of the least-squares power law ``y = a * x**b`` (fit of log y on log x).

    Pairs where either value is non-finite or not positive are left out (no logarithm);
    NaN with fewer than two pairs or a constant ``x``. A LiDAR's points on a vehicle of
    fixed size fall as range^-2 (fewer beams cross it in both elevation and azimuth).
    """
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    b = np.asarray(y, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"loglog_slope: x has {a.size} values, y has {b.size}")
    ok = np.isfinite(a) & np.isfinite(b) & (a > 0) & (b > 0)
    if ok.sum() < 2 or np.ptp(a[ok]) == 0.0:
        return math.nan
    lx, ly = np.log(a[ok]), np.log(b[ok])
    dx = lx - lx.mean()
    return float((dx * (ly - ly.mean())).sum() / (dx * dx).sum())


def corner_error_columns(residuals: Any) -> dict[str, np.ndarray]:
    """Per-detection error summaries of ``residuals [D, 8, 3]`` (m), each ``[D]``.

    ``err_x/y/z``: mean over the 8 corners of ``|residual|`` on that axis (m);
    ``err``: mean over the corners of the Euclidean corner distance (m, the
    ``corner_error`` of :mod:`alwork.eval.records`); ``sq_x/y/z``: sum over the corners of
    the squared residual on that axis (m^2), and ``sq`` their total: the same sums over
    corners as the aleatoric ``ale_x/y/z`` and ``ale`` of :func:`detection_records`, so a
    calibrated variance has the mean of ``sq_*``.
    """
    r = np.asarray(residuals, dtype=np.float64).reshape(-1, 8, 3)
    out: dict[str, np.ndarray] = {}
    for j, a in enumerate(AXES):
        out[f"err_{a}"] = np.abs(r[:, :, j]).mean(axis=1)
    out["err"] = np.linalg.norm(r, axis=-1).mean(axis=1)
    sq = r * r
    for j, a in enumerate(AXES):
        out[f"sq_{a}"] = sq[:, :, j].sum(axis=1)
    out["sq"] = sq.sum(axis=(1, 2))
    return out


def fit_known_heading(points: np.ndarray, box: np.ndarray, prior_lw: tuple[float, float] | None = None) -> np.ndarray:
    """The box ``[7]`` a points-only estimator finds for one object, given its true heading.

    ``points [P, 3]`` (m, LiDAR frame) are the object's own returns, ``box [7]`` its true
    box (only its centre, to express the points in the box's axes, and its yaw are used).
    Without ``prior_lw`` the box is the tightest one around the points along those axes
    (every unseen side collapses onto the points). With ``prior_lw = (l, w)`` (m) each BEV
    axis keeps the extreme nearer the sensor and extends ``l`` or ``w`` away from it, as a
    detector with a size prior would: the near faces are what a LiDAR sees. The height
    is the points' extent in both cases. This is an upper bound on what the points alone
    tell about the box, not a detector: it separates the data's difficulty from the model's.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("fit_known_heading: the object has no points")
    x, y, z, _, _, _, yaw = (float(v) for v in box)
    c, s = math.cos(yaw), math.sin(yaw)
    d = p - (x, y, z)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    lo, hi = local.min(0), local.max(0)
    if prior_lw is not None:
        sensor = np.array([c * -x + s * -y, -s * -x + c * -y])  # the origin in the box's axes
        for j, size in enumerate(prior_lw):
            if sensor[j] >= 0.0:  # the sensor on the + side: the + face is the one seen
                lo[j] = hi[j] - size
            else:
                hi[j] = lo[j] + size
    centre, size = (lo + hi) / 2.0, hi - lo
    return np.array([x + c * centre[0] - s * centre[1], y + s * centre[0] + c * centre[1],
                     z + centre[2], size[0], size[1], size[2], yaw])
