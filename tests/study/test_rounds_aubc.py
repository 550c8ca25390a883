"""Paired AUBCs off the rounds table (per acquired box, on AP), and the seed-level paired table under them."""

import pandas as pd
import pytest

from alwork.errors import AlworkError
from alwork.study.rounds_aubc import FRAME_AXIS, rounds_paired, run_aubcs, truncated_mean
from alwork.study.seed_paired import seed_paired
from alwork.study.verdicts import verdict


def test_truncated_mean_cuts_the_curve_and_interpolates_its_end():
    # 0..10: (0.2 + 0.4) / 2 * 10 = 3; 10..15 at 0.4: 2; (3 + 2) / 15.
    assert truncated_mean([0, 10, 20], [0.2, 0.4, 0.4], 15) == pytest.approx(5 / 15)
    # Up to the last point it is the trapezoid AUBC: (0.25 * 10 + 0.45 * 10) / 20.
    assert truncated_mean([0, 10, 20], [0.2, 0.3, 0.6], 20) == pytest.approx(0.35)
    # A round that bought no box adds no area.
    assert truncated_mean([0, 10, 10, 20], [0.2, 0.4, 0.4, 0.4], 20) == pytest.approx((3 + 4) / 20)
    for upto in (0, 21):
        with pytest.raises(AlworkError, match="must lie in"):
            truncated_mean([0, 10, 20], [0.2, 0.4, 0.4], upto)
    with pytest.raises(AlworkError, match="ascending"):
        truncated_mean([0, 20, 10], [0.2, 0.4, 0.4], 10)


def _rounds(curves: dict[tuple[str, int], list[tuple[int, float]]]) -> pd.DataFrame:
    rows = [dict(strategy=st, seed=s, round=r, acquired_boxes=b, **{"test_urban f1@0.5": f})
            for (st, s), points in curves.items() for r, (b, f) in enumerate(points)]
    return pd.DataFrame(rows)


def test_a_rule_buying_more_boxes_per_frame_can_win_per_frame_and_tie_per_box():
    # mi's frames hold 1.5x random's boxes; per frame its curve is higher, per box the same.
    table = _rounds({("random", 0): [(0, 0.3), (100, 0.4), (200, 0.5)],
                     ("mi", 0): [(0, 0.3), (150, 0.45), (300, 0.6)],
                     ("full", 0): [(0, 0.3), (900, 0.9)]})  # the reference is not a run to pair
    values = run_aubcs(table, "test_urban f1@0.5").set_index("strategy")
    assert values["upto"].tolist() == [200, 200]
    # random: (0.35 * 100 + 0.45 * 100) / 200; mi: 0..150 (0.375 * 150) and 150..200 at
    # 0.45 -> 0.5 (0.475 * 50), over 200.
    assert values.loc["random", "value"] == pytest.approx(0.4)
    assert values.loc["mi", "value"] == pytest.approx((56.25 + 23.75) / 200)


def test_the_box_range_stops_at_the_last_round_every_run_finished():
    table = _rounds({("random", 0): [(0, 0.3), (100, 0.4), (200, 0.5)],
                     ("mi", 0): [(0, 0.3), (150, 0.45)]})  # mi finished round 1 only
    values = run_aubcs(table, "test_urban f1@0.5").set_index("strategy")
    assert values["upto"].tolist() == [100, 100]
    assert values.loc["random", "value"] == pytest.approx(0.35)
    assert values.loc["mi", "value"] == pytest.approx((0.3 + 0.4) / 2)  # mi at 100 boxes: 0.4
    with pytest.raises(AlworkError, match="an AL round evaluated by every run"):
        run_aubcs(_rounds({("random", 0): [(0, 0.3)], ("mi", 0): [(0, 0.3), (10, 0.4)]}),
                       "test_urban f1@0.5")


def test_seed_paired_pools_random_with_its_control_as_the_paired_table_does():
    values = pd.DataFrame({"strategy": ["random", "random", "random_aa", "random_aa", "mi", "mi"],
                           "seed": [0, 1, 0, 1, 0, 1], "value": [0.40, 0.50, 0.42, 0.48, 0.43, 0.52]})
    table = seed_paired(values).set_index("strategy")
    # mi - (random + random_aa) / 2 = [0.02, 0.03]; random_aa - random = [0.02, -0.02].
    assert table.loc["mi", "aubc_diff"] == pytest.approx(0.025)
    assert table.loc["mi", "baseline"] == "random + random_aa" and table.loc["mi", "role"] == "exploratory"
    assert table.loc["mi", "sd_diff"] == pytest.approx(0.01 / 2**0.5)
    half = 12.7062047 * (0.01 / 2**0.5) / 2**0.5  # t(0.975, 1) * sd / sqrt(2)
    assert (table.loc["mi", "t_low"], table.loc["mi", "t_high"]) == pytest.approx((0.025 - half, 0.025 + half))
    assert table.loc["mi", "p_signflip"] == pytest.approx(0.5)  # 2 of the 4 sign flips are as far
    assert table.loc["random_aa", "aubc_diff"] == pytest.approx(0.0)
    assert table.loc["random_aa", "baseline"] == "random" and table.loc["random_aa", "role"] == "control"
    assert table["ci_low"].isna().all() and table.loc["mi", "aubc"] == pytest.approx(0.475)


def test_seed_paired_holm_corrects_the_primaries_only():
    d = {"mi": [0.02, 0.03, 0.025], "count": [0.01, 0.012, 0.008], "coreset": [0.02, 0.03, 0.025]}
    rows = [dict(strategy="random", seed=s, value=0.4) for s in range(3)]
    rows += [dict(strategy=st, seed=s, value=0.4 + v) for st, vs in d.items() for s, v in enumerate(vs)]
    table = seed_paired(pd.DataFrame(rows), primary=["mi", "count"]).set_index("strategy")
    low, high = sorted(("mi", "count"), key=lambda st: table.loc[st, "p_t"])
    # Holm over two: the smaller p doubled, the larger kept unless below that.
    assert table.loc[low, "p_holm"] == pytest.approx(2 * table.loc[low, "p_t"])
    assert table.loc[high, "p_holm"] == pytest.approx(max(2 * table.loc[low, "p_t"], table.loc[high, "p_t"]))
    assert pd.isna(table.loc["coreset", "p_holm"]) and table.loc["coreset", "role"] == "exploratory"
    with pytest.raises(AlworkError, match="two values for one seed"):
        seed_paired(pd.DataFrame(rows + [dict(strategy="mi", seed=0, value=0.5)]))
    with pytest.raises(AlworkError, match="baseline strategy 'random'"):
        seed_paired(pd.DataFrame(rows[3:]))


def test_a_seed_level_verdict_names_no_bootstrap_it_does_not_have():
    table = _rounds({(st, s): [(0, 0.3), (100, 0.4 + g + 0.001 * s), (200, 0.5 + g + 0.001 * s)]
                     for st, g in (("random", 0.0), ("mi", 0.0)) for s in range(4)})
    paired = rounds_paired(table, ["f1@0.5"])
    assert paired["upto"].tolist() == [200, 200]
    text = verdict(paired.iloc[1])
    assert text.startswith("mi vs random (exploratory): AUBC +0.000, t interval (95 %) [") and "bootstrap" not in text



def test_on_the_frame_axis_it_is_the_plain_aubc_of_the_round_values():
    rows = [dict(strategy=st, seed=0, round=r, acquired_frames=10 * r, acquired_boxes=b,
                 **{"test_urban ap": ap}) for st, points in
            (("random", [(0, 0.2), (300, 0.3), (700, 0.4)]), ("mi", [(0, 0.2), (500, 0.4), (900, 0.4)]))
            for r, (b, ap) in enumerate(points)]
    table = rounds_paired(pd.DataFrame(rows), ["ap"], FRAME_AXIS).set_index("strategy")
    # random: (0.25 * 10 + 0.35 * 10) / 20 = 0.30; mi: (0.3 * 10 + 0.4 * 10) / 20 = 0.35.
    assert table.loc["random", "aubc"] == pytest.approx(0.30) and table.loc["mi", "aubc"] == pytest.approx(0.35)
    assert table.loc["mi", "aubc_diff"] == pytest.approx(0.05) and table["upto"].tolist() == [20, 20]
    with pytest.raises(AlworkError, match="axis must be"):
        run_aubcs(pd.DataFrame(rows), "test_urban ap", "acquired_hours")
