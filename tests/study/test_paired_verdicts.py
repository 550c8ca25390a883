"""The paired table's inference and its generated verdicts on synthetic studies.

The synthetic counts make F1 linear: a frame counted ``(f, 1 - f, 1 - f)`` has F1 ``f``,
and a round's micro F1 over weighted frames is the weighted mean of their ``f``. A gain
planted on every AL round is then an exact AUBC gain: with the budgets 0, 20, 40, 60 and
round 0 shared, the trapezoid gives 5/6 of the per-round gain.
"""

import math

import numpy as np
import pandas as pd
import pytest

from alwork.study.inference import holm
from alwork.study.paired import paired_aubc, paired_table
from alwork.study.power import mde
from alwork.study.verdicts import summary_line, verdict, verdict_lines

BUDGETS = (0, 20, 40, 60)
SHARE = 5 / 6  # AUBC gain per unit of per-round gain on rounds >= 1


def synthetic(rng, gains, n_seeds=8, n_drives=10, per_drive=3, seed_sd=0.006, frame_sd=0.02, exact=()):
    """Per-frame counts of a study: strategy name -> planted per-round gain.

    Each seed draws its test drives' difficulty (shared by every strategy of the seed)
    and, per strategy, a seed-level offset of its AL rounds (``seed_sd``: which frames a
    rule happened to pick) and per-frame noise (``frame_sd``); round 0 is one model. The
    strategies in ``exact`` get neither, so comparisons with one of them are independent.
    """
    parts = []
    n_frames, n_rounds = n_drives * per_drive, len(BUDGETS)
    base = np.array([0.30, 0.34, 0.37, 0.40])
    for s in range(n_seeds):
        drive_effect = np.repeat(rng.normal(0, 0.05, n_drives), per_drive)
        round0 = base[0] + drive_effect + rng.normal(0, frame_sd, n_frames)
        for name, gain in gains.items():
            noise = 0.0 if name in exact else 1.0
            f = base[:, None] + drive_effect[None, :] + noise * rng.normal(0, frame_sd, (n_rounds, n_frames))
            f[1:] += gain + noise * rng.normal(0, seed_sd)
            f[0] = round0
            f = np.clip(f, 0.01, 0.99)
            parts.append(pd.DataFrame(dict(
                strategy=name, seed=s, round=np.repeat(np.arange(n_rounds), n_frames),
                budget=np.repeat(BUDGETS, n_frames), frame_key=np.tile([f"s{s}f{i}" for i in range(n_frames)], n_rounds),
                tp=f.ravel(), fp=1 - f.ravel(), fn=1 - f.ravel(),
                drive=np.tile(np.repeat([f"s{s}d{g}" for g in range(n_drives)], per_drive), n_rounds))))
    return pd.concat(parts, ignore_index=True)


def test_planted_gain_is_found_and_the_null_rule_ties():
    """A primary with +0.02 AUBC is better than random; one with none ties, and its
    sentence says which gains it rules out; the A/A control is the calibration check."""
    rng = np.random.default_rng(11)
    gain = 0.02 / SHARE
    counts = synthetic(rng, {"random": 0.0, "random_aa": 0.0, "planted": gain, "null": 0.0, "extra": 0.0})
    paired = paired_table({"f1@0.5": counts}, primary=["planted", "null"], n_boot=300)
    rows = paired.set_index("strategy")
    assert rows.loc["planted", "aubc_diff"] == pytest.approx(0.02, abs=0.006)
    assert rows["role"].to_dict() == {"random": "baseline", "random_aa": "control", "extra": "exploratory",
                                      "null": "primary", "planted": "primary"}
    assert rows.loc["planted", "baseline"] == "random + random_aa"
    # Holm over the two primaries, on the t p-values; the exploratory rule is uncorrected.
    np.testing.assert_allclose(rows.loc[["null", "planted"], "p_holm"], holm(rows.loc[["null", "planted"], "p_t"]))
    assert math.isnan(rows.loc["extra", "p_holm"])
    # The MDE is the power calculation's, at alpha / 2 for the two primaries.
    assert rows.loc["null", "mde"] == pytest.approx(mde(rows.loc["null", "sd_diff"], 8, m=2))
    assert rows.loc["extra", "mde"] == pytest.approx(mde(rows.loc["extra", "sd_diff"], 8, m=1))

    lines = dict(zip(paired.loc[paired["strategy"] != "random", "strategy"].sort_values(),
                     [verdict(r) for _, r in paired[paired["strategy"] != "random"].sort_values("strategy").iterrows()]))
    assert lines["planted"].endswith("better than random + random_aa")
    null = rows.loc["null"]
    assert null["t_low"] < 0 < null["t_high"] < 0.02
    assert (f"a tie with random + random_aa; it rules out a gain above {null['t_high']:+.3f} and a loss below "
            f"{null['t_low']:+.3f} AUBC, and this design detects {null['mde']:.3f} with 80 % power") in lines["null"]
    assert "A/A calibration check" in lines["random_aa"]
    ordered = verdict_lines(paired, "f1@0.5")
    assert [line.split(" vs ")[0] for line in ordered] == ["random_aa", "null", "planted", "extra"]
    summary = summary_line(paired, "f1@0.5")
    assert "Primary rules (Holm-corrected): better than random + random_aa: planted (+0.0" in summary
    assert f"tied: null (gains above {null['t_high']:+.3f} ruled out" in summary
    assert "Exploratory rules (uncorrected): tied: extra" in summary


def test_few_seeds_give_no_verdict_and_a_lone_significant_exploratory_rule_is_flagged():
    rng = np.random.default_rng(2)
    counts = synthetic(rng, {"random": 0.0, "x": 0.05 / SHARE}, n_seeds=2)
    paired = paired_table({"f1@0.5": counts}, n_boot=100)
    line = verdict(paired.set_index("strategy").loc["x"].rename("x").to_frame().T.reset_index()
                   .rename(columns={"index": "strategy"}).iloc[0])
    assert line.endswith("fewer than 3 seeds, no verdict is possible")
    counts = synthetic(rng, {"random": 0.0, "x": 0.05 / SHARE}, n_seeds=4)
    row = paired_table({"f1@0.5": counts}, n_boot=100).iloc[1]
    assert row["role"] == "exploratory" and row["p_t"] < 0.05
    text = verdict(row)
    # Four seeds: the sign-flip test cannot go below 2 / 16 = 0.125, and the verdict says so.
    assert row["p_signflip"] == pytest.approx(0.125)
    assert "better than random (exploratory, uncorrected for multiple comparisons); the sign-flip test " \
           "cannot confirm it from 4 seeds (its smallest p is 0.125, the level 0.05)" in text


def test_drives_not_frames_are_resampled():
    """Frames repeated within their drive change nothing for the drive bootstrap (each
    drive keeps its weight), while a frame bootstrap reads the copies as independent
    evidence and narrows the interval."""
    rng = np.random.default_rng(5)
    counts = synthetic(rng, {"random": 0.0, "x": 0.0}, n_seeds=3, n_drives=6, per_drive=1)
    copies = pd.concat([counts.assign(frame_key=counts["frame_key"] + f"c{k}") for k in range(4)],
                       ignore_index=True)
    one = paired_aubc(counts, n_boot=400).set_index("strategy").loc["x"]
    four = paired_aubc(copies, n_boot=400).set_index("strategy").loc["x"]
    assert (four["ci_low"], four["ci_high"]) == pytest.approx((one["ci_low"], one["ci_high"]), abs=1e-12)
    frames = paired_aubc(copies.drop(columns="drive"), n_boot=400).set_index("strategy").loc["x"]
    assert frames["ci_high"] - frames["ci_low"] < 0.8 * (one["ci_high"] - one["ci_low"])


def test_the_a_a_draw_pools_into_the_baseline():
    # Constant per-frame F1: random 0.5, random_aa 0.6, x 0.7 on the AL round of x = [0, 10]
    # from 0.5 at round 0: AUBC 0.5, 0.55, 0.6; x vs the pool (0.5 + 0.55) / 2 = +0.075,
    # the A/A control vs random alone +0.05.
    rows = []
    for s in range(3):
        for name, f in (("random", 0.5), ("random_aa", 0.6), ("x", 0.7)):
            for r, v in enumerate((0.5, f)):
                rows += [dict(strategy=name, seed=s, round=r, budget=10 * r, frame_key=f"k{i}", tp=v,
                              fp=1 - v, fn=1 - v) for i in range(3)]
    out = paired_aubc(pd.DataFrame(rows), n_boot=50).set_index("strategy")
    assert out.loc["x", "aubc_diff"] == pytest.approx(0.075)
    assert out.loc["random_aa", "aubc_diff"] == pytest.approx(0.05)
    assert out.loc["random_aa", "role"] == "control"
    no_pool = paired_aubc(pd.DataFrame(rows), n_boot=50, control=None).set_index("strategy")
    assert no_pool.loc["x", "aubc_diff"] == pytest.approx(0.1) and no_pool.loc["random_aa", "role"] == "exploratory"


def coverage(draws, n_seeds, seed=0, n_boot=200):
    """Share of synthetic studies whose t (and drive-bootstrap) 95 % interval holds the
    planted AUBC gain."""
    rng = np.random.default_rng(seed)
    truth = 0.01
    t_hits = boot_hits = 0
    for _ in range(draws):
        counts = synthetic(rng, {"random": 0.0, "x": truth / SHARE}, n_seeds=n_seeds, n_drives=6, per_drive=2)
        row = paired_aubc(counts, n_boot=n_boot).iloc[1]
        t_hits += row["t_low"] <= truth <= row["t_high"]
        boot_hits += row["ci_low"] <= truth <= row["ci_high"]
    return t_hits / draws, boot_hits / draws


def test_t_interval_coverage_is_near_95_percent():
    """200 independent comparisons in one table, each strategy against a noiseless random
    (so no two share noise): a binomial 95 % has sd 0.015 there; a z interval on 4 seeds
    would cover about 86 %."""
    truth = 0.01
    gains = {"random": 0.0, **{f"x{k:03d}": truth / SHARE for k in range(200)}}
    counts = synthetic(np.random.default_rng(3), gains, n_seeds=4, n_drives=4, per_drive=1, exact=("random",))
    rows = paired_aubc(counts, n_boot=1, control=None).iloc[1:]
    covered = ((rows["t_low"] <= truth) & (truth <= rows["t_high"])).mean()
    assert 0.91 <= covered <= 0.99


@pytest.mark.slow
def test_t_interval_coverage_is_near_95_percent_many_draws():
    t_cov, boot_cov = coverage(1000, n_seeds=6, seed=1)
    assert 0.93 <= t_cov <= 0.97
    # The percentile bootstrap over 6 seeds is narrower than the t interval: it covers less.
    assert boot_cov < t_cov


def test_a_primary_verdict_is_checked_by_the_sign_flip_at_the_corrected_level():
    row = dict(strategy="x", baseline="random", role="primary", n_seeds=8, aubc_diff=0.012, t_low=0.002,
               t_high=0.022, ci_low=0.004, ci_high=0.02, p_t=0.004, p_holm=0.012, p_signflip=0.031, mde=0.009)
    alone = verdict(row, m=1)
    assert alone.endswith("(t p = 0.004, Holm p = 0.012, sign-flip p = 0.031): better than random")
    # With three primaries the sign-flip check is at 0.05 / 3 = 0.0167, which 0.031 misses.
    assert verdict(row, m=3).endswith("better than random; the sign-flip test does not confirm it (p = 0.031, "
                                      "the level 0.0167)")
    worse = dict(row, aubc_diff=-0.012, t_low=-0.022, t_high=-0.002, p_signflip=0.0078, p_t=0.0004)
    assert verdict(worse, m=3).endswith("(t p < 0.001, Holm p = 0.012, sign-flip p = 0.008): worse than random")
    tie = dict(row, p_holm=0.2)
    assert "a tie with random; it rules out a gain above +0.022 and a loss below +0.002 AUBC" in verdict(tie)
