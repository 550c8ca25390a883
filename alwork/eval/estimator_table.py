"""The estimator table's measures: does a score tell a wrong box from a right one, and
does its frame score rank the frames by the model's errors? Pure numpy / pandas.

Inputs are two long tables over detector seeds:

- detections (one row per counted detection at the model's threshold): ``seed, frame,
  drive, tp`` (matched at 3D IoU 0.5), ``prob`` (the fused vehicle probability) and the
  score's value ``score`` (larger: less sure);
- frames (one row per test frame): ``seed, frame, drive, score`` (the frame score, the
  study's aggregation), ``errors`` (false positives + false negatives at 3D IoU 0.5) and
  ``n_gt`` (the frame's counted vehicles).

Measures (:func:`estimator_row`): ``auroc_fp_tp`` (:func:`alwork.eval.errordet.auroc` of
the score for false against true positives, the mean over seeds), its 95 % interval by
bootstrap over test drives (every replicate resamples whole drives with replacement,
the same drives for every seed, and takes the mean over seeds);
``spearman_frame_errors`` (rank correlation of the frame score with the frame's errors,
mean over seeds) and ``spearman_error_rate`` (with errors per counted vehicle, frames
with at least one), so that a score that only counts crowded frames does not pass; ECE
and NLL of the fused probability against "matched" (:mod:`alwork.eval.calibration`).

The per-distance view (:func:`distance_aurocs`) splits the detections by their BEV range
(``range``, metres from the sensor) into :data:`DISTANCE_BINS` and gives each bin's
false and true positives and the seed-mean AUROC, so a score that misses can be read as
missing near or far.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy.stats import spearmanr

from alwork.eval import calibration as cal
from alwork.eval.errordet import auroc
from alwork.seeding import numpy_rng

__all__ = ["spearman", "seed_mean_auroc", "drive_bootstrap_auroc", "estimator_row", "distance_aurocs",
           "BOOTSTRAP", "DISTANCE_BINS", "DISTANCE_COLUMNS"]

BOOTSTRAP = 1000
# BEV range bins (m) of the per-distance view: [0, 20), [20, 40), [40, inf); the grid
# reaches x = 60 m, and its corners a little beyond 60 m of range.
DISTANCE_BINS: tuple[float, ...] = (0.0, 20.0, 40.0, math.inf)
DISTANCE_COLUMNS = ["range_m", "n_tp", "n_fp", "fp_share", "auroc_fp_tp"]


def spearman(x, y) -> float:
    """Spearman's rho of ``x [N]`` and ``y [N]`` (average ranks for ties); NaN when
    either is constant or N < 3."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(spearmanr(x, y).statistic)


def seed_mean_auroc(dets: pd.DataFrame) -> float:
    """Mean over seeds of the AUROC of ``score`` for false (not ``tp``) against true positives."""
    values = [auroc(d["score"].to_numpy(dtype=np.float64), ~d["tp"].to_numpy(dtype=bool))
              for _, d in dets.groupby("seed")]
    values = [v for v in values if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def drive_bootstrap_auroc(dets: pd.DataFrame, n: int = BOOTSTRAP, seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of :func:`seed_mean_auroc` over ``n`` replicates that
    resample the test drives with replacement (seeded by ``(seed, "bootstrap", "drives")``)."""
    drives = np.unique(dets["drive"].to_numpy())
    if len(drives) < 2:
        return float("nan"), float("nan")
    rng = numpy_rng(seed, "bootstrap", "drives")
    # Per seed and drive, the (score, is FP) arrays: a replicate only concatenates them.
    parts = {s: {d: (g["score"].to_numpy(dtype=np.float64), ~g["tp"].to_numpy(dtype=bool))
                 for d, g in by_seed.groupby("drive")} for s, by_seed in dets.groupby("seed")}
    stats = []
    for _ in range(n):
        pick = rng.choice(drives, size=len(drives), replace=True)
        values = []
        for per_drive in parts.values():
            chosen = [per_drive[d] for d in pick if d in per_drive]
            if chosen:
                v = auroc(np.concatenate([c[0] for c in chosen]), np.concatenate([c[1] for c in chosen]))
                if np.isfinite(v):
                    values.append(v)
        if values:
            stats.append(float(np.mean(values)))
    if not stats:
        return float("nan"), float("nan")
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(lo), float(hi)


def _seed_mean(values: list[float]) -> float:
    values = [v for v in values if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def estimator_row(dets: pd.DataFrame, frames: pd.DataFrame, n_boot: int = BOOTSTRAP) -> dict[str, float]:
    """The table's measures of one (estimator, setting, score) (module docstring)."""
    lo, hi = drive_bootstrap_auroc(dets, n_boot)
    rho, rho_rate = [], []
    for _, f in frames.groupby("seed"):
        rho.append(spearman(f["score"], f["errors"]))
        hit = f[f["n_gt"] > 0]
        rho_rate.append(spearman(hit["score"], hit["errors"] / hit["n_gt"]))
    prob = np.clip(dets["prob"].to_numpy(dtype=np.float64), cal.PROB_EPS, 1 - cal.PROB_EPS)
    correct = dets["tp"].to_numpy(dtype=bool)
    return {
        "auroc_fp_tp": seed_mean_auroc(dets), "auroc_ci_low": lo, "auroc_ci_high": hi,
        "spearman_frame_errors": _seed_mean(rho), "spearman_error_rate": _seed_mean(rho_rate),
        "ece": cal.expected_calibration_error(prob, correct) if len(prob) else float("nan"),
        "nll": cal.binary_nll(cal.logit(prob), correct) if len(prob) else float("nan"),
        "seeds": int(frames["seed"].nunique()),
    }


def _bin_name(lo: float, hi: float) -> str:
    return f"{lo:g}+" if math.isinf(hi) else f"{lo:g}-{hi:g}"


def distance_aurocs(dets: pd.DataFrame, edges: Sequence[float] = DISTANCE_BINS) -> pd.DataFrame:
    """Per BEV range bin ``[edges[k], edges[k+1])`` of ``dets`` (the detection table of
    the module docstring, with ``range`` in metres): ``range_m`` (the bin, "0-20", "40+"),
    ``n_tp``, ``n_fp`` and ``fp_share`` over all seeds, and ``auroc_fp_tp``, the
    :func:`seed_mean_auroc` of the bin's detections (NaN where no seed has both a false
    and a true positive in it). One row per bin, empty ones included; a range outside the
    edges (or NaN) is left out."""
    r = dets["range"].to_numpy(dtype=np.float64) if len(dets) else np.zeros(0)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        d = dets[(r >= lo) & (r < hi)]
        n_tp = int(d["tp"].sum())
        n = len(d)
        rows.append({"range_m": _bin_name(lo, hi), "n_tp": n_tp, "n_fp": n - n_tp,
                     "fp_share": (n - n_tp) / n if n else float("nan"),
                     "auroc_fp_tp": seed_mean_auroc(d) if n else float("nan")})
    return pd.DataFrame(rows, columns=DISTANCE_COLUMNS)
