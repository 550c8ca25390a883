"""Why does the aleatoric variance not grow with distance? The measurements behind alwork.eval.localisation.

    python scripts/diagnose_aleatoric.py CHECKPOINT DATA [--frames N] [--passes 0]

The paper's Table II finds the aleatoric variance correlated with the detection's range
(Pearson 0.569 x / 0.412 y / 0.497 z / 0.537 all); alwork measures about 0.05. A head can
only learn a range dependence the error itself has, so this script measures, on the
detections that match a valid ground-truth vehicle at 3D IoU >= ``--iou`` (greedy by
score, as :func:`alwork.eval.records.label_detections`):

1. the true corner error (regressed corners against the matched ground truth, heading
   ambiguity resolved as :func:`alwork.eval.records.corner_error` does) against the
   detection's BEV range and the ground truth's LiDAR point count;
2. the predicted aleatoric variance (m^2) against the squared corner error it is meant
   to estimate, per axis, per corner coordinate and per detection; and the same in the
   offset units the loss works in (``exp(lambda)`` against ``|v - v_gt|``);
3. the point count against range (matched vehicles and every ground-truth vehicle in the
   grid), with the power-law exponent, and the means per distance bin.

Every table is printed as Markdown. ``--passes 0`` is one deterministic pass (dropout
off, the head's own lambda); ``--passes N`` fuses N MC-dropout passes as a round does
(mean corners, variances averaged in variance space).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from alwork.process_setup import set_up_process
from alwork.eval.analysis import AXES, markdown_table, spearman
from alwork.eval.localisation import (
    DISTANCE_BINS,
    binned_means,
    corner_error_columns,
    corner_residuals,
    correlation_table,
    loglog_slope,
    pearson_with_reason,
)
from alwork.config.load import from_dict
from alwork.data.dataset import KittiDataset
from alwork.eval.records import label_detections
from alwork.uncertainty.mc import mc_predict
from alwork.model.targets import proposal_diagonal
from alwork.data.samples import LabelRules, Sample, inside_grid, load_sample
from alwork.model.train import load_detector
from alwork.uncertainty.scores import aleatoric_variance


@dataclass
class FramePrediction:
    """One frame's D detections: ``boxes [D, 7]`` (m), ``scores [D]``, regressed
    ``corners [D, 8, 3]`` (m), aleatoric ``sigma2 [D, 8, 3]`` (m^2) and the proposals'
    BEV diagonals ``diag [D]`` (m)."""

    boxes: np.ndarray
    scores: np.ndarray
    corners: np.ndarray
    sigma2: np.ndarray
    diag: np.ndarray


@dataclass
class Matched:
    """Matched detections: one row each in ``table``, their residuals and variances."""

    table: pd.DataFrame  # frame, distance (m), points, score, iou_3d, err_*, sq_*, ale_*
    residuals: np.ndarray  # [M, 8, 3] regressed - ground-truth corners, m
    sigma2: np.ndarray  # [M, 8, 3] m^2
    diag: np.ndarray  # [M] m


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


@torch.no_grad()
def predict(model, bev: torch.Tensor, passes: int, seed: int, keys: list[str]) -> list[FramePrediction]:
    """Detections of ``bev [B, C, H, W]``: one eval pass (``passes == 0``) or ``passes``
    fused MC-dropout passes with their masks seeded per frame as in a round."""
    if passes == 0:
        model.eval()
        out = []
        for det in model(bev):
            sigma2 = aleatoric_variance(det.log_var, det.diag)
            out.append(FramePrediction(_np(det.boxes), _np(det.scores), _np(det.corners), _np(sigma2), _np(det.diag)))
        return out
    out = []
    for f in mc_predict(model, bev, passes, seed, keys):
        diag = proposal_diagonal(f.proposals[f.index])
        out.append(FramePrediction(_np(f.boxes), _np(f.scores), _np(f.det_corners), _np(f.sigma2[f.index]), _np(diag)))
    return out


def match_frame(sample: Sample, pred: FramePrediction, iou: float) -> Matched:
    """The detections of ``pred`` that are true positives at 3D IoU >= ``iou``."""
    lab = label_detections(sample, pred.boxes, pred.scores, iou)
    hit = np.flatnonzero(lab.tp)
    gt = np.asarray(sample.boxes, dtype=np.float64)[lab.gt_index[hit]]
    res = corner_residuals(pred.corners[hit], gt)
    sigma2 = pred.sigma2[hit]
    cols: dict[str, object] = {
        "frame": [sample.frame_id] * len(hit),
        "distance": np.hypot(pred.boxes[hit, 0], pred.boxes[hit, 1]),
        "gt_distance": np.hypot(gt[:, 0], gt[:, 1]),
        "points": np.asarray(sample.num_points, dtype=np.float64)[lab.gt_index[hit]],
        "score": pred.scores[hit],
        "iou_3d": lab.iou[hit],
        **corner_error_columns(res),
    }
    for j, a in enumerate(AXES):
        cols[f"ale_{a}"] = sigma2[:, :, j].sum(axis=1)
    cols["ale"] = sigma2.sum(axis=(1, 2))
    return Matched(pd.DataFrame(cols), res, sigma2, pred.diag[hit])


def gt_vehicles(sample: Sample, grid) -> pd.DataFrame:
    """Every ground-truth vehicle whose centre lies in the grid: range (m), point count
    (within the label rules' margin) and whether it is ignored (too few points)."""
    boxes = np.asarray(sample.boxes, dtype=np.float64).reshape(-1, 7)
    keep = inside_grid(boxes, grid)
    return pd.DataFrame({
        "distance": np.hypot(boxes[keep, 0], boxes[keep, 1]),
        "points": np.asarray(sample.num_points, dtype=np.float64)[keep],
        "ignored": np.asarray(sample.ignore, dtype=bool)[keep],
    })


def collect(args: argparse.Namespace) -> tuple[Matched, pd.DataFrame, int, float, dict]:
    """Run the model over the frames; matched detections, all GT vehicles, frame count,
    seconds, and the checkpoint's model config."""
    model, payload = load_detector(args.checkpoint)
    if not model.config.aleatoric:
        sys.exit(f"{args.checkpoint}: variant {model.config.variant} has no log-variance head")
    rules = from_dict(LabelRules, payload["config"]["labels"], "labels")
    dataset = KittiDataset(args.data, require_labels=True)
    ids = list(dataset.frame_ids)[: args.frames] if args.frames else list(dataset.frame_ids)
    parts: list[Matched] = []
    gts: list[pd.DataFrame] = []
    t0 = time.perf_counter()
    for start in range(0, len(ids), args.batch_size):
        chunk = ids[start : start + args.batch_size]
        samples = [load_sample(dataset, fid, model.grid, rules) for fid in chunk]
        bev = torch.from_numpy(np.stack([s.bev for s in samples]))
        for s, p in zip(samples, predict(model, bev, args.passes, args.seed, chunk)):
            parts.append(match_frame(s, p, args.iou))
            gts.append(gt_vehicles(s, model.grid))
        print(f"  {start + len(chunk)}/{len(ids)} frames, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    matched = Matched(
        pd.concat([m.table for m in parts], ignore_index=True),
        np.concatenate([m.residuals for m in parts]),
        np.concatenate([m.sigma2 for m in parts]),
        np.concatenate([m.diag for m in parts]),
    )
    return matched, pd.concat(gts, ignore_index=True), len(ids), time.perf_counter() - t0, payload["config"]["model"]


# --- tables ---------------------------------------------------------------------------------


def error_correlations(t: pd.DataFrame) -> pd.DataFrame:
    """1. Does the true corner error grow with range, or shrink with the point count?"""
    errs = [f"err_{a}" for a in AXES] + ["err"]
    pairs = [("distance", e) for e in errs] + [("points", e) for e in errs]
    return correlation_table(t, pairs)


def variance_correlations(m: Matched) -> pd.DataFrame:
    """2. Does the predicted variance follow the squared error it is trained on?

    Per axis: per corner coordinate (8 per detection) sigma^2 against residual^2 (m^2);
    per detection the sums over the corners; and in offset units exp(lambda) against
    |v - v_gt|, which is what the L1-form aleatoric loss is minimised by."""
    rows = []
    d = m.diag[:, None]
    for j, a in enumerate(list(AXES) + ["all"]):
        sl = slice(j, j + 1) if a != "all" else slice(0, 3)
        s2 = m.sigma2[:, :, sl]
        r = m.residuals[:, :, sl]
        scale_v = s2 / (d[:, :, None] ** 2)  # exp(lambda), offset units
        abs_v = np.abs(r) / d[:, :, None]  # |v - v_gt|, offset units
        det_s2 = s2.sum(axis=(1, 2))
        det_sq = (r * r).sum(axis=(1, 2))
        for what, x, y in (
            ("sigma2 vs residual^2, per corner coord (m^2)", s2, r * r),
            ("sum sigma2 vs sum residual^2, per detection (m^2)", det_s2, det_sq),
            ("exp(lambda) vs |v - v_gt|, per corner coord (offset units)", scale_v, abs_v),
        ):
            c = pearson_with_reason(x, y)
            rows.append({"axis": a, "pair": what, "pearson": c.r, "spearman": spearman(x, y), "n": c.n,
                         "note": c.note})
    return pd.DataFrame(rows)


def calibration(m: Matched, clamp: tuple[float, float]) -> pd.DataFrame:
    """2b. Sizes: mean predicted sigma^2 against the mean squared error (m^2), the scale
    exp(lambda) * d (m) against the mean absolute error, and lambda at its clamp."""
    rows = []
    d = m.diag[:, None]
    for j, a in enumerate(AXES):
        s2 = m.sigma2[:, :, j]
        r = m.residuals[:, :, j]
        lam = np.log(s2 / (d**2))
        at_clamp = (np.abs(lam - clamp[0]) < 1e-3) | (np.abs(lam - clamp[1]) < 1e-3)
        rows.append({
            "axis": a,
            "mean sigma2 (m^2)": float(s2.mean()),
            "mean residual^2 (m^2)": float((r * r).mean()),
            "mean exp(lambda)*d (m)": float((s2 / d).mean()),
            "mean |residual| (m)": float(np.abs(r).mean()),
            "2 (exp(lambda) d)^2 (m^2)": float((2.0 * (s2 / d) ** 2).mean()),
            "lambda mean": float(lam.mean()),
            "lambda sd": float(lam.std()),
            # The spread of one corner coordinate's lambda over the detections: what can
            # tell one detection from another (the plain sd mixes in corner-to-corner offsets).
            "lambda sd across detections": float(lam.std(axis=0).mean()),
            "share at clamp": float(at_clamp.mean()),
        })
    return pd.DataFrame(rows)


def composition(m: Matched) -> pd.DataFrame:
    """2c. What makes one detection's variance differ from another's: ``log ale`` is
    ``log sum_k exp(lambda_k)`` plus ``2 log d``, so compare the spread of the two parts
    across detections, and r of ``ale`` with ``d^2`` and with the range."""
    t = m.table
    lam_part = np.log((m.sigma2 / m.diag[:, None, None] ** 2).sum(axis=(1, 2)))
    d_part = 2.0 * np.log(m.diag)
    return pd.DataFrame([{
        "sd log ale": float(np.log(t["ale"]).std()),
        "sd log sum exp(lambda)": float(lam_part.std()),
        "sd 2 log d": float(d_part.std()),
        "r(ale, d^2)": pearson_with_reason(t["ale"], m.diag**2).r,
        "r(sum exp(lambda), range)": pearson_with_reason(np.exp(lam_part), t["distance"]).r,
        "r(d, range)": pearson_with_reason(m.diag, t["distance"]).r,
        "r(ale, range)": pearson_with_reason(t["ale"], t["distance"]).r,
        "r(sq, range)": pearson_with_reason(t["sq"], t["distance"]).r,
        "mean d (m)": float(m.diag.mean()),
    }])


def points_range(t: pd.DataFrame, gts: pd.DataFrame) -> pd.DataFrame:
    """3. Does the sensor thin out with range? r(points, range), the power-law exponent
    (an HDL-64E on a fixed-size vehicle: about -2) and the median count."""
    rows = []
    for name, frame in (("matched detections", t), ("all GT vehicles in grid", gts),
                        ("valid GT vehicles (>= min_points)", gts[~gts["ignored"]])):
        c = pearson_with_reason(frame["points"], frame["distance"])
        rows.append({"vehicles": name, "n": c.n, "r(points, range)": c.r,
                     "r(log points, range)": pearson_with_reason(np.log(frame["points"].clip(lower=1)),
                                                                  frame["distance"]).r,
                     "spearman": spearman(frame["points"], frame["distance"]),
                     "exponent b (points ~ range^b)": loglog_slope(frame["distance"], frame["points"]),
                     "median points": float(frame["points"].median()) if len(frame) else math.nan,
                     "note": c.note})
    return pd.DataFrame(rows)


def by_distance(t: pd.DataFrame, gts: pd.DataFrame) -> pd.DataFrame:
    """3b. Means per distance bin: matched detections' error and variance, and the point
    count of every GT vehicle in the bin."""
    cols = ["points", "err", "err_x", "err_y", "err_z", "sq", "ale", "iou_3d"]
    table = binned_means(t["distance"], {c: t[c] for c in cols}, DISTANCE_BINS)
    g = binned_means(gts["distance"], {"points": gts["points"], "valid": ~gts["ignored"]}, DISTANCE_BINS)
    table.insert(5, "GT n", g["n"])
    table.insert(6, "GT points", g["points"])
    # Matching keeps only boxes of IoU >= the threshold: a bin with a low recall has lost
    # its worst boxes, which would flatten an error trend.
    table.insert(7, "recall", table["n"] / (g["valid"] * g["n"]))
    return table.drop(columns=["lo", "hi", "centre"]).rename(columns={"n": "matched n", "points": "matched points"})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("data", type=Path, help="KITTI-layout test set")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames")
    ap.add_argument("--passes", type=int, default=0, help="MC-dropout passes; 0: one deterministic pass")
    ap.add_argument("--iou", type=float, default=0.5, help="3D IoU a detection needs to match a vehicle")
    ap.add_argument("--seed", type=int, default=0, help="seed of the MC-dropout masks")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--csv", type=Path, default=None, help="also write the matched detections here")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    if args.passes < 0 or (args.frames is not None and args.frames < 1):
        sys.exit("--passes must be >= 0 and --frames >= 1")
    torch.set_num_threads(args.threads)

    m, gts, n_frames, seconds, model_cfg = collect(args)
    t = m.table
    if args.csv is not None:
        t.to_csv(args.csv, index=False)
    mode = "1 deterministic pass" if args.passes == 0 else f"{args.passes} MC-dropout passes"
    print(f"# Aleatoric diagnosis: {args.checkpoint} on {args.data}\n")
    print(f"{n_frames} frames, {mode}, {seconds:.0f} s; {len(t)} detections matched at 3D IoU >= {args.iou:g}; "
          f"{len(gts)} GT vehicles in the grid ({int(gts['ignored'].sum())} ignored).\n")
    print("## 1. True corner error against range and point count\n")
    print(markdown_table(error_correlations(t)), "\n")
    print("## 2. Predicted aleatoric variance against the error it is trained on\n")
    print(markdown_table(variance_correlations(m)), "\n")
    print(markdown_table(calibration(m, tuple(model_cfg["log_var_clamp"]))), "\n")
    print(markdown_table(composition(m)), "\n")
    print("## 3. Points in the ground-truth box against range\n")
    print(markdown_table(points_range(t, gts)), "\n")
    print(markdown_table(by_distance(t, gts)))


if __name__ == "__main__":
    main()
