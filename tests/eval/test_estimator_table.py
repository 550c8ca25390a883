"""The estimator table's measures on hand-made detections and frames."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from alwork.eval.estimator_table import (
    distance_aurocs,
    drive_bootstrap_auroc,
    estimator_row,
    seed_mean_auroc,
    spearman,
)


def _dets():
    # Seed 0: both FPs (0.9, 0.8) above both TPs (0.1, 0.2): AUROC 1. Seed 1: FPs 0.9, 0.3
    # against TPs 0.5, 0.1: 3 of the 4 (FP, TP) pairs ordered right, AUROC 0.75. Two drives.
    rows = [
        (0, "a", 1, False, 0.6, 0.9), (0, "a", 1, True, 0.9, 0.1), (0, "b", 2, False, 0.55, 0.8),
        (0, "b", 2, True, 0.8, 0.2),
        (1, "a", 1, False, 0.6, 0.9), (1, "a", 1, True, 0.9, 0.5), (1, "b", 2, False, 0.55, 0.3),
        (1, "b", 2, True, 0.8, 0.1),
    ]
    return pd.DataFrame(rows, columns=["seed", "frame", "drive", "tp", "prob", "score"])


def test_seed_mean_auroc_by_hand():
    assert seed_mean_auroc(_dets()) == pytest.approx((1.0 + 0.75) / 2)


def test_the_drive_bootstrap_interval_holds_the_estimate_and_is_seeded():
    lo, hi = drive_bootstrap_auroc(_dets(), n=200)
    assert lo <= seed_mean_auroc(_dets()) <= hi
    assert (lo, hi) == drive_bootstrap_auroc(_dets(), n=200)
    assert all(math.isnan(v) for v in drive_bootstrap_auroc(_dets()[_dets().drive == 1], n=10))


def test_spearman_of_frame_errors_and_their_rate():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(spearman([1, 1, 1], [1, 2, 3]))
    # A score that counts vehicles ranks errors (crowded frames err more) but not errors
    # per vehicle: rho 1 against errors, -1 against the rate.
    frames = pd.DataFrame({"seed": 0, "frame": list("wxyz"), "drive": [1, 1, 2, 2],
                           "score": [1.0, 2.0, 3.0, 4.0], "errors": [1, 2, 3, 4], "n_gt": [1, 4, 9, 16]})
    row = estimator_row(_dets(), frames, n_boot=50)
    assert row["spearman_frame_errors"] == pytest.approx(1.0)
    assert row["spearman_error_rate"] == pytest.approx(-1.0)
    assert row["seeds"] == 1 and 0 <= row["ece"] <= 1 and row["nll"] > 0


def test_distance_aurocs_by_hand():
    # _dets() at ranges: seed 0's FPs (0.9, 0.8) and TP 0.1 near (5, 15, 10 m), its TP 0.2
    # at 25 m; seed 1's all four at 50 m.
    dets = _dets().assign(range=[5.0, 10.0, 15.0, 25.0, 50.0, 50.0, 50.0, 50.0])
    table = distance_aurocs(dets)
    assert list(table["range_m"]) == ["0-20", "20-40", "40+"]
    near, mid, far = (table.iloc[k] for k in range(3))
    # Near: seed 0's FPs 0.9, 0.8 above its TP 0.1: AUROC 1, 2 FPs of 3.
    assert (near.n_tp, near.n_fp) == (1, 2) and near.fp_share == pytest.approx(2 / 3)
    assert near.auroc_fp_tp == pytest.approx(1.0)
    # 20-40 m: one TP, no FP: no AUROC.
    assert (mid.n_tp, mid.n_fp) == (1, 0) and math.isnan(mid.auroc_fp_tp)
    # Far: seed 1 alone, 0.75 as in test_seed_mean_auroc_by_hand.
    assert (far.n_tp, far.n_fp) == (2, 2) and far.auroc_fp_tp == pytest.approx(0.75)
    # Bins of one's own; a range beyond the last edge is left out.
    two = distance_aurocs(dets, edges=(0.0, 20.0, 40.0))
    assert list(two["range_m"]) == ["0-20", "20-40"] and two["n_tp"].sum() + two["n_fp"].sum() == 4
