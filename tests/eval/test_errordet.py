"""Error detection by uncertainty (alwork.eval.errordet): AUROC with ties, sparsification
curves and their areas, by hand and against brute force; then the per-detection records
(alwork.eval.records) on a tiny untrained detector, and ``alwork eval --uncertainty`` end
to end on three simulated frames."""

import math

import numpy as np
import pandas as pd
import pytest
import torch

from alwork.data.bev import BevGrid
from alwork.eval.errordet import (
    ause,
    auroc,
    average_ranks,
    curve_area,
    fractions,
    sparsify_error,
    sparsify_fp,
)
from alwork.eval.records import RECORD_COLUMNS, corner_error, label_detections, n_valid_gt, uncertainty_records
from alwork.eval.run import predict
from alwork.uncertainty.mc import mc_predict
from alwork.model import ModelConfig
from alwork.data.samples import Sample
from alwork.model.train import build_detector

# --- AUROC ------------------------------------------------------------------------------------


def test_average_ranks_share_ties():
    np.testing.assert_array_equal(average_ranks([1, 5, 5, 9]), [1, 2.5, 2.5, 4])
    np.testing.assert_array_equal(average_ranks([9, 5, 1, 5, 5]), [5, 3, 1, 3, 3])


def test_auroc_of_perfect_reversed_and_random_scores():
    fp = np.array([0, 0, 0, 1, 1], dtype=bool)
    assert auroc([0.1, 0.2, 0.3, 0.8, 0.9], fp) == 1.0
    assert auroc([0.9, 0.8, 0.7, 0.2, 0.1], fp) == 0.0
    assert auroc(np.ones(5), fp) == 0.5  # all tied: every pair counts one half
    # Random: with 10 000 of each class the null standard deviation is
    # sqrt((P + Q + 1) / (12 P Q)) ~ 0.004, so 0.02 is five of them.
    rng = np.random.default_rng(0)
    labels = np.r_[np.zeros(10_000, bool), np.ones(10_000, bool)]
    assert auroc(rng.uniform(size=labels.size), labels) == pytest.approx(0.5, abs=0.02)


def test_auroc_with_ties_by_hand():
    """FPs score 0.4 and 0.8, TPs 0.1 and 0.4. Pairs (FP, TP): (0.4, 0.1) 1, (0.4, 0.4) 1/2,
    (0.8, 0.1) 1, (0.8, 0.4) 1: 3.5 of 4."""
    assert auroc([0.1, 0.4, 0.4, 0.8], [False, True, False, True]) == pytest.approx(0.875)


def test_auroc_equals_the_pair_count_on_many_ties():
    rng = np.random.default_rng(1)
    score = rng.integers(0, 5, 300).astype(float)  # five values: ties everywhere
    fp = rng.uniform(size=300) < 0.3
    pos, neg = score[fp][:, None], score[~fp][None, :]
    brute = ((pos > neg) + 0.5 * (pos == neg)).mean()
    assert auroc(score, fp) == pytest.approx(brute, abs=1e-12)


def test_auroc_is_nan_with_one_class_and_refuses_nan_scores():
    assert math.isnan(auroc([0.1, 0.2], [True, True]))
    assert math.isnan(auroc([], []))
    with pytest.raises(ValueError):
        auroc([0.1, float("nan")], [True, False])


# --- sparsification ---------------------------------------------------------------------------


def test_fp_sparsification_by_hand():
    """Ten detections, most uncertain first; the 1st and 3rd are false positives. Removing
    0, 1, 2, 3 .. 9 of them leaves FP shares 2/10, 1/9, 1/8, 0 .. 0; the oracle removes both
    FPs by step 2. They differ only at step 2 (1/8), so AUSE = 0.1 * 1/8 = 0.0125."""
    u = np.arange(10, 0, -1, dtype=float)
    fp = np.zeros(10, bool)
    fp[[0, 2]] = True
    curve = sparsify_fp(u, fp, n_gt=9)
    oracle = sparsify_fp(fp.astype(float), fp, n_gt=9)
    np.testing.assert_allclose(curve.fraction, np.arange(10) / 10)
    assert curve.kept.tolist() == list(range(10, 0, -1))
    np.testing.assert_allclose(curve.fp_share, [0.2, 1 / 9, 1 / 8] + [0.0] * 7)
    np.testing.assert_allclose(oracle.fp_share, [0.2, 1 / 9] + [0.0] * 8)
    assert ause(curve.fraction, curve.fp_share, oracle.fp_share) == pytest.approx(0.0125)
    # F1 = 2 TP / (TP + FP + n_gt): at step 0, 8 TP, 2 FP -> 16/19; at step 3, 7 TP -> 14/16.
    assert curve.f1[0] == pytest.approx(16 / 19) and curve.f1[3] == pytest.approx(14 / 16)
    assert sparsify_fp(u, fp).f1.tolist() == [None] * 10 or np.isnan(sparsify_fp(u, fp).f1).all()


def test_error_sparsification_by_hand():
    # Errors 4, 1, 2, 3 (m); the score ranks them 2nd, 4th, 1st, 3rd most uncertain.
    err = np.array([4.0, 1.0, 2.0, 3.0])
    score = np.array([0.3, 0.1, 0.9, 0.2])
    frac, mean_err = sparsify_error(score, err, steps=4)
    # Removal order: 2.0, 4.0, 3.0 -> means of {4,1,2,3}, {4,1,3}, {1,3}, {1}.
    np.testing.assert_allclose(frac, [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(mean_err, [2.5, 8 / 3, 2.0, 1.0])
    _, best = sparsify_error(err, err, steps=4)
    np.testing.assert_allclose(best, [2.5, 2.0, 1.5, 1.0])


def test_the_oracle_never_gets_worse_and_every_score_lies_above_it():
    rng = np.random.default_rng(2)
    n = 257  # not a multiple of the steps: removal counts are floors
    fp = rng.uniform(size=n) < 0.35
    err = rng.gamma(2.0, 0.2, n)
    oracle_fp = sparsify_fp(fp.astype(float), fp, n_gt=300)
    _, oracle_err = sparsify_error(err, err)
    assert (np.diff(oracle_fp.fp_share) <= 1e-15).all()  # non-increasing
    assert (np.diff(oracle_err) <= 1e-15).all()
    assert oracle_fp.kept[-1] >= 1 and oracle_fp.kept.tolist() == [n - i * n // 10 for i in range(10)]
    for seed in range(5):
        s = np.random.default_rng(10 + seed).uniform(size=n)
        c = sparsify_fp(s, fp)
        _, e = sparsify_error(s, err)
        assert (c.fp_share >= oracle_fp.fp_share - 1e-15).all() and (e >= oracle_err - 1e-12).all()
        assert ause(c.fraction, c.fp_share, oracle_fp.fp_share) >= 0.0


def test_curve_area_is_the_trapezoid_rule():
    assert curve_area([0.0, 0.5, 1.0], [1.0, 1.0, 0.0]) == pytest.approx(0.75)
    assert curve_area([0.0], [3.0]) == 0.0
    np.testing.assert_array_equal(fractions(4), [0, 0.25, 0.5, 0.75])
    empty = sparsify_fp([], [])
    assert empty.kept.tolist() == [0] * 10 and np.isnan(empty.fp_share).all()


# --- records on a tiny detector ---------------------------------------------------------------

GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)
SMALL = {"rpn_pre_nms_top_n_test": 200, "rpn_post_nms_top_n_test": 20, "fc_width": 64}
CAR = [8.0, 0.0, -0.98, 4.0, 1.8, 1.5, 0.3]


def _sample(boxes, ignore, frame_id="f", bev=None) -> Sample:
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    bev = np.zeros(GRID.shape, np.float32) if bev is None else bev
    return Sample(frame_id, bev, boxes, np.asarray(ignore, bool), np.full(len(boxes), 50))


def test_label_detections_and_corner_error_by_hand():
    """One valid car and one ignored car. Detections, by probability: the car exactly, a
    copy shifted 1 m (a duplicate: FP), the ignored car (neither), a far box (FP)."""
    ignored_car = [8.0, 5.0, -0.98, 4.0, 1.8, 1.5, 0.0]
    far = [14.0, -6.0, -0.98, 4.0, 1.8, 1.5, 0.0]
    s = _sample([CAR, ignored_car], [False, True])
    shifted = [9.0, *CAR[1:]]
    boxes = np.array([CAR, shifted, ignored_car, far])
    lab = label_detections(s, boxes, np.array([0.9, 0.8, 0.7, 0.6]))
    assert lab.kept.tolist() == [True, True, False, True]
    assert lab.tp.tolist() == [True, False, False, False]
    assert lab.gt_index.tolist() == [0, -1, -1, -1]
    assert lab.iou[0] == pytest.approx(1.0, abs=1e-5) and lab.iou[3] == 0.0
    # Every corner of the shifted copy is 1 m off; the half-turned car is the same box.
    flipped = [*CAR[:6], CAR[6] + np.pi]
    np.testing.assert_allclose(corner_error(np.array([shifted, flipped, CAR]), np.array([CAR] * 3)),
                               [1.0, 0.0, 0.0], atol=1e-6)
    assert n_valid_gt([s, s]) == 2


@pytest.fixture(scope="module")
def tiny():
    torch.set_num_threads(1)
    model = build_detector(ModelConfig(variant="epistemic_aleatoric", **SMALL), GRID, seed=0)
    g = torch.Generator().manual_seed(5)
    bev = torch.rand((2, *GRID.shape), generator=g)
    bev = (bev * (bev > 0.9)).numpy()
    return model, bev


def test_records_are_the_deterministic_and_the_mc_detections_labeled(tiny):
    model, bev = tiny
    floor = 0.05  # the untrained model's probabilities lie near 0.5: keep all of them
    blank = [_sample(np.zeros((0, 7)), [], f"{i}", bev[i]) for i in range(2)]
    det = predict(model, blank, score_floor=floor)
    assert len(det[0].boxes) > 1
    # Frame 0's only vehicle is its own first deterministic detection: that one is a TP.
    samples = [_sample(det[0].boxes[:1], [False], "0", bev[0]), blank[1]]
    rec = uncertainty_records(model, samples, n_samples=4, seed=3, batch_size=2, score_floor=floor)
    assert list(rec.columns) == list(RECORD_COLUMNS)
    d = rec[rec.source == "deterministic"]
    # The same detections predict() gives, and p = sigmoid(logit) with the exact logit.
    np.testing.assert_allclose(d.prob, np.concatenate([x.scores for x in det]), rtol=1e-6)
    np.testing.assert_allclose(1 / (1 + np.exp(-d.logit)), d.prob, rtol=1e-5)
    assert d.tp.tolist() == [True] + [False] * (len(d) - 1)
    assert d.corner_error.iloc[0] == pytest.approx(0.0, abs=1e-4) and d.corner_error.iloc[1:].isna().all()
    assert d.mi.isna().all() and d.tv.isna().all() and (d.ale > 0).all()
    # MC rows: the fused detections of mc_predict with their own scores, masks by frame id.
    frames = mc_predict(model, torch.from_numpy(bev), 4, 3, ["0", "1"], floor)
    m = rec[rec.source == "mc"]
    np.testing.assert_allclose(m.prob, np.concatenate([f.scores.numpy() for f in frames]), rtol=1e-6)
    for name in ("se", "mi", "tv", "ale"):
        want = np.concatenate([f.detection(name).numpy() for f in frames])
        np.testing.assert_allclose(m[name], want, rtol=1e-6)
    assert m.frame.tolist() == ["0"] * len(frames[0].scores) + ["1"] * len(frames[1].scores)
    assert not m[m.frame == "1"].tp.any()


def test_quality_tables_from_records(tmp_path):
    """The report on designed records: an MI that puts every FP above every TP has AUROC 1
    and AUSE 0 for the FP share; the random row's AUSE is the flat curve's."""
    from alwork.eval.quality import write_report

    n = 40
    rng = np.random.default_rng(4)
    tp = np.arange(n) >= 10  # 10 FPs
    z = rng.normal(2.0, 1.0, n)
    base = {"frame": "a", "prob": 1 / (1 + np.exp(-z)), "logit": z, "tp": tp, "iou_3d": 0.6,
            "corner_error": np.where(tp, rng.uniform(0.1, 0.5, n), np.nan),
            "se": rng.uniform(size=n), "mi": np.where(tp, 0.1, 0.5), "tv": rng.uniform(size=n), "ale": np.nan}
    recs = pd.concat([pd.DataFrame({**base, "source": s}) for s in ("deterministic", "mc")])[list(RECORD_COLUMNS)]
    tables, paths = write_report(tmp_path, recs, recs, n_gt_test=35)
    err = tables["error_detection"].set_index(["source", "score"])
    assert err.loc[("mc", "mi"), "auroc"] == 1.0 and err.loc[("mc", "mi"), "ause_fp"] == pytest.approx(0.0)
    assert ("mc", "ale") not in err.index  # no log-variance head: no aleatoric row
    oracle = sparsify_fp((~tp).astype(float), ~tp)
    flat = np.full(10, oracle.fp_share[0])
    assert err.loc[("mc", "random"), "ause_fp"] == pytest.approx(ause(oracle.fraction, flat, oracle.fp_share))
    cal = tables["calibration"].set_index("source")
    assert cal.loc["mc", "nll_val_after"] <= cal.loc["mc", "nll_val_before"]
    assert {p.name for p in paths} >= {"uncertainty_reliability.png", "uncertainty_sparsification.png",
                                       "uncertainty_calibration.csv", "uncertainty_error_detection.csv"}
    assert all(p.stat().st_size > 0 for p in paths)
    # A temperature on the search bound is pointed out, one that is not is not.
    from alwork.eval.calibration import T_BOUNDS
    from alwork.eval.quality import summary_text

    bounded = tables["calibration"].assign(temperature=[1.3, T_BOUNDS[1]])
    notes = [line for line in summary_text(bounded, tables["error_detection"], "v").splitlines()
             if line.startswith("note:")]
    assert len(notes) == 1 and notes[0].startswith("note: mc: T is at the search bound 100")


# --- the command line -------------------------------------------------------------------------


def test_eval_uncertainty_prints_the_report_and_writes_its_files(tmp_path, capsys):
    from alwork.model.checkpoint import save_checkpoint
    from alwork.cli import main
    from alwork.data.samples import LabelRules
    from alwork.sim import LidarConfig, write_dataset
    from alwork.model.train import TrainConfig, resolved_config

    torch.set_num_threads(1)
    write_dataset(tmp_path / "urban", "urban", 3, seed=5,
                  lidar_cfg=LidarConfig(max_range=24.0, azimuth_resolution_deg=0.4))
    cfg = ModelConfig(variant="epistemic_aleatoric", **SMALL)
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, {"config": resolved_config(GRID, cfg, TrainConfig(), LabelRules(), 1),
                           "model_state": build_detector(cfg, GRID, seed=1).state_dict()})
    report = tmp_path / "report"
    argv = ["eval", "--checkpoint", str(ckpt), "--data", str(tmp_path / "urban"), "--uncertainty",
            "--mc-samples", "3", "--score-floor", "0.05", "--val-frames", "1", "--report-dir", str(report)]
    code = main(argv)
    out = capsys.readouterr().out
    assert code == 0
    assert "Calibration (ECE, 15 bins" in out and "the first 1 of 3 frames, 2 test frames" in out
    assert "Error detection" in out and "AUSE" in out
    cal = pd.read_csv(report / "uncertainty_calibration.csv")
    assert cal.source.tolist() == ["deterministic", "mc"]
    assert (cal.temperature > 0).all() and (cal.nll_val_after <= cal.nll_val_before + 1e-12).all()
    for name in ("reliability", "sparsification"):
        assert (report / f"uncertainty_{name}.png").stat().st_size > 0
    rec = pd.read_csv(report / "uncertainty_records.csv")
    assert set(rec.split) <= {"val", "test"} and set(rec.source) <= {"deterministic", "mc"}
    # Too few frames for the split asked: one error line (after the reading progress),
    # exit 1, before any detection runs or a file is written.
    table = tmp_path / "table.csv"
    code = main([*argv[:-6], "--val-frames", "3", "--report-dir", str(tmp_path / "none"), "--out", str(table)])
    captured = capsys.readouterr()
    last = captured.err.strip().splitlines()[-1]
    assert code == 1 and last.startswith("error: ") and "--val-frames" in last
    assert "Traceback" not in captured.err and "detect" not in captured.err
    assert not table.exists() and not (tmp_path / "none").exists()
