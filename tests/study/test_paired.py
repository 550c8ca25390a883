"""Paired AUBC statistics on tables built by hand.

Per-frame counts used for exact F1 values (F1 = 2tp / (2tp + fp + fn)):
(0, 1, 0) -> 0, (1, 6, 0) -> 0.25, (1, 2, 0) -> 0.5, (3, 2, 0) -> 0.75, (1, 0, 0) -> 1,
(1, 1, 0) -> 2/3, (2, 0, 1) -> 0.8. When every frame of a round has the same counts,
any frame weights scale the sums alike, so the round's F1 does not move under the
frame bootstrap.
"""

import time

import numpy as np
import pandas as pd
import pytest

from alwork.errors import AlworkError
from alwork.eval.metrics import precision_recall_f1
from alwork.study.paired import (
    aubc,
    common_rounds,
    curves,
    f1_of_counts,
    labels_needed,
    paired_aubc,
    versus_count,
)

F0, F25, F50, F75, F100 = (0, 1, 0), (1, 6, 0), (1, 2, 0), (3, 2, 0), (1, 0, 0)


def rows(strategy, seed, frames, per_round, n_frames=3, keys=None):
    """Rows of one run: round r has ``frames[r]`` acquired labels (the ``budget`` column,
    frames or boxes alike) and ``per_round[r]`` counts, one tuple for every frame or a
    list with one tuple per frame."""
    keys = keys or [f"s{seed}-{i}" for i in range(n_frames)]
    out = []
    for r, (x, c) in enumerate(zip(frames, per_round)):
        per_frame = c if isinstance(c, list) else [c] * len(keys)
        for key, (tp, fp, fn) in zip(keys, per_frame):
            out.append(dict(strategy=strategy, seed=seed, round=r, budget=x, frame_key=key, tp=tp, fp=fp, fn=fn))
    return out


def table(*runs):
    return pd.DataFrame([row for run in runs for row in run])


# --- f1_of_counts, aubc -------------------------------------------------------------


def test_f1_of_counts_zero_tp_and_agrees_with_precision_recall_f1():
    assert f1_of_counts(0, 0, 0) == 0.0
    assert f1_of_counts(0, 5, 0) == 0.0
    assert f1_of_counts(0, 0, 4) == 0.0
    assert f1_of_counts(2, 1, 1) == pytest.approx(4 / 6)
    grid = [(tp, fp, fn) for tp in range(4) for fp in range(4) for fn in range(4)]
    tp, fp, fn = np.array(grid).T
    expected = [precision_recall_f1(*g)[2] for g in grid]
    np.testing.assert_allclose(f1_of_counts(tp, fp, fn), expected, rtol=1e-12)
    assert f1_of_counts(np.ones((2, 1)), np.zeros(3), 1).shape == (2, 3)


def test_aubc_hand_computed_single_unsorted_and_repeats():
    # ((0.2 + 0.4) / 2 * 10 + (0.4 + 0.5) / 2 * 20) / 30
    assert aubc([0, 10, 30], [0.2, 0.4, 0.5]) == pytest.approx(0.4)
    assert aubc([30, 0, 10], [0.5, 0.2, 0.4]) == pytest.approx(0.4)
    # A range not starting at 0 is normalised by its own width.
    assert aubc([10, 20], [0.2, 0.4]) == pytest.approx(0.3)
    assert aubc([7], [0.7]) == pytest.approx(0.7)
    with pytest.raises(AlworkError, match="repeated"):
        aubc([0, 10, 10], [0.1, 0.2, 0.3])
    with pytest.raises(AlworkError):
        aubc([0, 10], [0.1])


# --- curves, common_rounds ------------------------------------------------------------


def test_curves_sum_per_run_and_round():
    counts = table(
        rows("random", 0, [0, 5], [[(1, 0, 0), (2, 1, 3)], [(0, 2, 1), (4, 0, 0)]], n_frames=2),
        rows("x", 0, [0, 5], [[(1, 0, 0), (0, 0, 0)], [(0, 0, 0), (0, 0, 0)]], n_frames=2),
    )
    c = curves(counts)
    assert list(c.columns) == ["strategy", "seed", "round", "budget", "tp", "fp", "fn", "f1"]
    r = c[c["strategy"] == "random"].set_index("round")
    assert r.loc[0, ["tp", "fp", "fn"]].tolist() == [3, 1, 3]
    assert r.loc[1, ["tp", "fp", "fn"]].tolist() == [4, 2, 1]
    assert r.loc[0, "f1"] == pytest.approx(6 / 10)
    assert r.loc[1, "f1"] == pytest.approx(8 / 11)
    assert r.loc[1, "budget"] == 5
    x = c[c["strategy"] == "x"].set_index("round")
    assert x.loc[0, "f1"] == pytest.approx(1.0)
    assert x.loc[1, "f1"] == 0.0


def test_common_rounds_intersects_every_run():
    counts = table(
        rows("random", 0, [0, 10, 20, 30], [F50] * 4),
        rows("random", 1, [0, 10, 20, 30], [F50] * 4),
        rows("x", 0, [0, 10, 20], [F50] * 3),
        rows("x", 1, [0, 10], [F50] * 2),
    )
    assert common_rounds(counts) == [0, 1]
    assert common_rounds(counts, ["random"]) == [0, 1, 2, 3]
    with pytest.raises(AlworkError, match="nope"):
        common_rounds(counts, ["nope"])


def test_bad_input_is_refused():
    counts = table(rows("x", 0, [0, 10], [F50, F75]))
    with pytest.raises(AlworkError, match="frame_key"):
        curves(counts.drop(columns="frame_key"))
    with pytest.raises(AlworkError, match="baseline"):
        paired_aubc(counts)
    with pytest.raises(AlworkError, match="repeats"):
        curves(pd.concat([counts, counts.iloc[:1]]))


# --- labels_needed --------------------------------------------------------------------


def test_labels_needed_interpolates_in_log_frames():
    x, censored = labels_needed([10, 40], [0.3, 0.5], 0.4)
    assert x == pytest.approx(10 * 4**0.5) and not censored


def test_labels_needed_uses_running_max():
    # Running max [0.3, 0.3, 0.5]: the crossing is on 20 -> 40 from 0.3, t = 0.5, so
    # 20 * 2 ** 0.5; from the raw dip (0.2) it would be 20 * 2 ** (2 / 3).
    x, censored = labels_needed([10, 20, 40], [0.3, 0.2, 0.5], 0.4)
    assert x == pytest.approx(20 * 2**0.5) and not censored


def test_labels_needed_linear_from_zero_frames_already_and_censored():
    assert labels_needed([0, 100], [0.2, 0.6], 0.3) == (pytest.approx(25.0), False)
    assert labels_needed([5, 10], [0.5, 0.6], 0.4) == (5.0, False)
    assert labels_needed([5, 10, 20], [0.1, 0.3, 0.2], 0.4) == (20.0, True)
    # Unsorted input is sorted by frames first.
    assert labels_needed([40, 10], [0.5, 0.3], 0.4)[0] == pytest.approx(20.0)


# --- paired_aubc ----------------------------------------------------------------------


def noisy(rng, n_frames, n_rounds):
    return [[tuple(int(v) for v in rng.integers(0, 5, 3)) for _ in range(n_frames)] for _ in range(n_rounds)]


def test_identical_curves_give_exactly_zero():
    rng = np.random.default_rng(3)
    runs = []
    for seed in range(3):
        per_round = noisy(rng, 6, 3)
        runs += [rows(s, seed, [0, 10, 30], per_round, n_frames=6) for s in ("random", "random_aa")]
    out = paired_aubc(table(*runs), n_boot=300).set_index("strategy")
    assert out.loc["random_aa", ["aubc_diff", "ci_low", "ci_high"]].tolist() == [0.0, 0.0, 0.0]
    assert out.loc["random_aa", "aubc"] == out.loc["random", "aubc"]


def test_same_frame_weights_in_every_round():
    # The strategy's rounds are the baseline's swapped, on x = [0, 10], so its AUBC is the
    # same sum of two F1s, whatever the frame weights, if each frame keeps one weight
    # across rounds; different weights per round would give a non-zero spread.
    rng = np.random.default_rng(4)
    a, b = noisy(rng, 8, 2)
    counts = table(rows("random", 0, [0, 10], [a, b], n_frames=8), rows("x", 0, [0, 10], [b, a], n_frames=8))
    out = paired_aubc(counts, n_boot=300).set_index("strategy")
    assert out.loc["x", ["aubc_diff", "ci_low", "ci_high"]].tolist() == [0.0, 0.0, 0.0]


def test_one_seed_interval_comes_from_frames():
    # With one seed the seed resample is a no-op: any spread is the frame resample's.
    rng = np.random.default_rng(6)
    counts = table(
        rows("random", 0, [0, 10], noisy(rng, 12, 2), n_frames=12),
        rows("x", 0, [0, 10], noisy(rng, 12, 2), n_frames=12),
    )
    x = paired_aubc(counts, n_boot=500).set_index("strategy").loc["x"]
    assert x["ci_low"] < x["aubc_diff"] < x["ci_high"]
    assert x["n_seeds"] == 1


def test_constant_offset_collapses_interval():
    runs = []
    for seed in range(3):
        runs.append(rows("random", seed, [0, 10, 30], [F25, F50, F50]))
        runs.append(rows("x", seed, [0, 10, 30], [F25, F75, F75]))
    out = paired_aubc(table(*runs), n_boot=500).set_index("strategy")
    # random: (0.375 * 10 + 0.5 * 20) / 30; x: (0.5 * 10 + 0.75 * 20) / 30
    diff = (0.5 * 10 + 0.75 * 20) / 30 - (0.375 * 10 + 0.5 * 20) / 30
    assert out.loc["x", "aubc_diff"] == pytest.approx(diff)
    assert out.loc["x", "ci_low"] == pytest.approx(diff)
    assert out.loc["x", "ci_high"] == pytest.approx(diff)
    assert out.loc["x", "n_seeds"] == 3


def test_two_seeds_interval_spans_the_two_diffs():
    # Constant per-frame counts: only the seed resample moves the mean, which is one of
    # d1, (d1 + d2) / 2, d2 with probabilities 1/4, 1/2, 1/4.
    d1, d2 = 0.8 - 2 / 3, 1.0 - 2 / 3
    counts = table(
        rows("random", 0, [0, 10], [(1, 1, 0)] * 2),
        rows("random", 1, [0, 10], [(1, 1, 0)] * 2),
        rows("x", 0, [0, 10], [(2, 0, 1)] * 2),
        rows("x", 1, [0, 10], [F100] * 2),
    )
    out = paired_aubc(counts, n_boot=4000).set_index("strategy")
    assert out.loc["x", "aubc_diff"] == pytest.approx((d1 + d2) / 2)
    assert out.loc["x", "ci_low"] == pytest.approx(d1)
    assert out.loc["x", "ci_high"] == pytest.approx(d2)


def test_paired_mean_uses_shared_seeds_only():
    counts = table(
        rows("random", 0, [0, 10], [F25, F50]),  # 0.375
        rows("random", 1, [0, 10], [F50, F75]),  # 0.625
        rows("x", 0, [0, 10], [F50, F75]),  # 0.625, diff +0.25
        rows("x", 1, [0, 10], [F50, F100]),  # 0.75, diff +0.125
        rows("x", 2, [0, 10], [F0, F50]),  # 0.25, no baseline for seed 2
    )
    out = paired_aubc(counts, n_boot=200)
    assert out["strategy"].tolist() == ["random", "x"]
    base, x = out.iloc[0], out.iloc[1]
    assert (base["n_seeds"], base["aubc"], base["aubc_diff"], base["ci_low"], base["ci_high"]) == (2, 0.5, 0, 0, 0)
    assert x["n_seeds"] == 2
    assert x["aubc"] == pytest.approx((0.625 + 0.75 + 0.25) / 3)
    assert x["aubc_diff"] == pytest.approx(0.1875)  # not 0.5417 - 0.5: pairs by seed


def test_rounds_restricted_to_common_rounds():
    counts = table(
        rows("random", 0, [0, 10, 30], [F25, F50, F100]),
        rows("x", 0, [0, 10], [F25, F75]),
    )
    out = paired_aubc(counts, n_boot=100).set_index("strategy")
    assert out.loc["random", "aubc"] == pytest.approx(0.375)  # rounds 0-1 only, not 0.625
    assert out.loc["x", "aubc_diff"] == pytest.approx(0.125)
    with pytest.raises(AlworkError, match="no round 2"):
        paired_aubc(counts, rounds=[0, 1, 2])


def test_a_run_with_round_0_only_is_left_out_of_the_span():
    """A seed whose random run has round 0 alone (dropped half way) must not shrink every
    run's span to round 0: before the fix every strategy read exactly 0 [0, 0]."""
    complete = table(
        rows("random", 0, [0, 10, 20], [F25, F50, F50]),  # (0.375 + 0.5) / 2 = 0.4375
        rows("random", 1, [0, 10, 20], [F50, F50, F75]),  # 0.5625
        rows("x", 0, [0, 10, 20], [F25, F50, F100]),  # 0.5625, diff +0.125
        rows("x", 1, [0, 10, 20], [F50, F75, F75]),  # 0.6875, diff +0.125
    )
    counts = pd.concat([complete, table(rows("random", 2, [0], [F0]))], ignore_index=True)
    assert common_rounds(counts) == [0, 1, 2]
    out = paired_aubc(counts, n_boot=200)
    pd.testing.assert_frame_equal(out, paired_aubc(complete, n_boot=200))
    base, x = out.iloc[0], out.iloc[1]
    assert (base["n_seeds"], base["aubc"]) == (2, pytest.approx(0.5))
    assert (x["aubc_diff"], x["ci_low"], x["ci_high"]) == (pytest.approx(0.125),) * 3
    started = table(rows("random", 0, [0], [F50]), rows("x", 0, [0], [F50]))
    assert common_rounds(started) == []
    with pytest.raises(AlworkError, match="at least one AL round"):
        paired_aubc(started)
    with pytest.raises(AlworkError, match="at least one AL round"):
        paired_aubc(complete, rounds=[0])


def test_mismatched_frames_name_the_seed():
    counts = table(
        rows("random", 0, [0, 10], [F25, F50]),
        rows("x", 0, [0, 10], [F25, F50]),
        rows("random", 1, [0, 10], [F25, F50]),
        rows("x", 1, [0, 10], [F25, F50], keys=["s1-0", "s1-1", "other"]),
    )
    with pytest.raises(AlworkError, match="seed 1"):
        paired_aubc(counts, n_boot=10)


def test_deterministic_and_ordered():
    rng = np.random.default_rng(5)
    runs = []
    for seed in range(3):
        for strategy in ("random", "zeta", "alpha", "random_aa"):
            runs.append(rows(strategy, seed, [0, 10, 20], noisy(rng, 10, 3), n_frames=10))
    counts = table(*runs)
    a = paired_aubc(counts, n_boot=400, seed=7)
    b = paired_aubc(counts.sample(frac=1.0, random_state=1), n_boot=400, seed=7)
    pd.testing.assert_frame_equal(a, b)
    assert a["strategy"].tolist() == ["random", "alpha", "random_aa", "zeta"]
    c = paired_aubc(counts, n_boot=400, seed=8)
    assert not np.allclose(a["ci_low"].iloc[1:], c["ci_low"].iloc[1:])
    assert (a["ci_low"].iloc[1:] < a["ci_high"].iloc[1:]).all()


def test_full_size_is_fast():
    rng = np.random.default_rng(0)
    strategies, n_seeds, n_frames, n_rounds = ["random", "random_aa", "a", "b", "c"], 3, 150, 9
    st, sd, rd, fk = np.meshgrid(
        np.arange(len(strategies)), np.arange(n_seeds), np.arange(n_rounds), np.arange(n_frames), indexing="ij"
    )
    n = st.size
    counts = pd.DataFrame(
        dict(
            strategy=np.array(strategies)[st.ravel()],
            seed=sd.ravel(),
            round=rd.ravel(),
            budget=rd.ravel() * 50,
            frame_key=sd.ravel() * 1000 + fk.ravel(),
            tp=rng.integers(0, 5, n),
            fp=rng.integers(0, 3, n),
            fn=rng.integers(0, 3, n),
        )
    )
    start = time.perf_counter()
    out = paired_aubc(counts, n_boot=2000)
    assert time.perf_counter() - start < 3.0
    assert len(out) == 5 and out["n_seeds"].tolist() == [3] * 5


def test_versus_count_pairs_each_primary_with_count_alone():
    runs = []
    mi = {0: [F25, F100], 1: [F25, (2, 0, 1)], 2: [F50, F100]}  # AUBC 0.625, 0.525, 0.75
    for seed in range(3):
        runs.append(rows("random", seed, [0, 10], [F0, F25]))
        runs.append(rows("random_aa", seed, [0, 10], [F0, F0]))
        runs.append(rows("count", seed, [0, 10], [F25, F75]))  # AUBC 0.5 on every seed
        runs.append(rows("mi", seed, [0, 10], mi[seed]))
        runs.append(rows("entropy", seed, [0, 10], [F25, F25]))  # exploratory: left out
    out = versus_count({"f1@0.5": table(*runs)}, primary=["mi"], n_boot=200).set_index("strategy")
    assert out.index.tolist() == ["count", "mi"]  # neither random draw, nor a non-primary
    assert out["role"].tolist() == ["baseline", "primary"]
    assert out.loc["mi", "baseline"] == "count"  # not pooled with the A/A draw
    assert out.loc["count", "aubc"] == pytest.approx(0.5)
    assert out.loc["mi", "aubc_diff"] == pytest.approx((0.125 + 0.025 + 0.25) / 3)
    assert out.loc["mi", "p_holm"] == pytest.approx(out.loc["mi", "p_t"])  # one primary: Holm is p


def test_versus_count_is_empty_without_count_or_a_primary():
    runs = [rows("random", 0, [0, 10], [F0, F25]), rows("mi", 0, [0, 10], [F25, F50])]
    assert versus_count({"f1@0.5": table(*runs)}, primary=["mi"]).empty
    runs.append(rows("count", 0, [0, 10], [F25, F50]))
    assert versus_count({"f1@0.5": table(*runs)}, primary=[]).empty
    assert versus_count({"f1@0.5": table(*runs)}, primary=["softmax_entropy"]).empty

