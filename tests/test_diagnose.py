"""The study diagnostics: frame errors, score/error correlations and batch spread, on
hand-computed cases."""

import numpy as np
import pandas as pd
import pytest

from alwork.eval.metrics import FrameResult
from alwork.study.diagnose import frame_errors, score_correlations, spread_ratio

CAR = [3.9, 1.6, 1.56, 0.0]  # l, w, h, yaw


def box(x: float, y: float) -> list[float]:
    return [x, y, -1.0, *CAR]


def test_frame_errors_counts_fp_misses_and_skips_low_scores_and_ignored():
    gt = np.array([box(10, 0), box(20, 5), box(30, -5)])
    det = np.array([box(10, 0), box(40, 10), box(20, 5), box(30, -5)])
    scores = np.array([0.9, 0.8, 0.3, 0.7])  # the 0.3 detection of GT 1 is below 0.5
    ignore = np.array([False, False, True])  # GT 2 is ignored: its detection is neither
    table = frame_errors([FrameResult(det, scores, gt, ignore, "pool/000001"),
                          FrameResult(np.zeros((0, 7)), np.zeros(0), np.zeros((0, 7)), None, "pool/000002")])
    first, empty = table.iloc[0], table.iloc[1]
    assert first.frame_key == "pool/000001"
    assert (first.n_gt, first.tp, first.fp, first.fn, first.errors) == (2, 1, 1, 1, 2)
    assert first.one_minus_f1 == pytest.approx(2 / 4)  # F1 = 2 * 1 / (2 * 1 + 1 + 1)
    assert (empty.n_gt, empty.errors, empty.one_minus_f1) == (0, 0, 0.0)


def test_score_correlations_rank_agreement_and_missing_columns():
    table = pd.DataFrame({
        "mi": [0.1, 0.2, 0.3, 0.4],
        "tv": [4.0, 3.0, 2.0, 1.0],
        "se": [0.5, np.nan, 0.7, 0.6],
        "errors": [0, 1, 5, 9],
        "one_minus_f1": [0.0, 0.1, 0.2, 0.3],
        "n_gt": [3, 3, 3, 3],
    })
    out = score_correlations(table).set_index("heuristic")
    assert list(out.index) == ["se", "mi", "tv"]  # aleatoric, softmax_entropy absent
    assert out.loc["mi", "rho_errors"] == pytest.approx(1.0)
    assert out.loc["tv", "rho_errors"] == pytest.approx(-1.0)
    # se over its three finite rows: ranks (1, 3, 2) against errors' (1, 2, 3); centred
    # (-1, 1, 0) . (-1, 0, 1) = 1 over sqrt(2 * 2) -> 0.5
    assert out.loc["se", "rho_errors"] == pytest.approx(0.5)
    assert np.isnan(out.loc["mi", "rho_n_gt"])  # a constant column has no rank order


def test_spread_ratio_on_a_line():
    x = np.array([[0.0], [1.0], [2.0], [3.0]])
    # pool: pairs 1, 2, 3, 1, 2, 1 -> mean 10 / 6
    assert spread_ratio(x, np.array([True, True, False, False])) == pytest.approx(1 / (10 / 6))
    assert spread_ratio(x, np.array([True, False, False, True])) == pytest.approx(3 / (10 / 6))
    assert np.isnan(spread_ratio(x, np.array([True, False, False, False])))
    with pytest.raises(ValueError):
        spread_ratio(x, np.array([True, False]))
