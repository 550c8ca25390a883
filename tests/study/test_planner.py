"""The label budget planner: power-law fits with known parameters, the labels a target
needs (hand-computed), its interval over seeds, unreachable plateaus, the hold-out
validation, and ``alwork plan`` on a hand-built study database."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from alwork.cli import main
from alwork.errors import AlworkError
from alwork.pool import add_frames, create_experiment, open_db, transaction
from alwork.study import planner
from alwork.study.planner import PowerLaw, fit, labels_for_target, plan_table, predict, validate
from test_study_report import BOX_RUNS, _frames, _label, _metrics, _pool_key, _round, _write_data, build_box_study

METRIC = "test_urban f1@0.5"
N = np.arange(10.0, 101.0, 10.0)  # acquired frames of rounds 1..10


def law(n, a=0.7, b=0.6, c=0.5):
    return a - b * np.asarray(n, dtype=float) ** -c


def rounds(curves: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]], f0: float = 0.2) -> pd.DataFrame:
    """A rounds table as :func:`rounds_table` gives it (only the columns the planner
    reads): round 0 at 0 acquired frames with F1 ``f0``, then one row per curve point."""
    rows = []
    for (strategy, seed), (n, y) in curves.items():
        rows.append({"strategy": strategy, "seed": seed, "round": 0, "acquired_frames": 0, METRIC: f0})
        for r, (x, v) in enumerate(zip(n, y), start=1):
            rows.append({"strategy": strategy, "seed": seed, "round": r, "acquired_frames": x, METRIC: v})
    return pd.DataFrame(rows)


# --- the fit --------------------------------------------------------------------------------------


@pytest.mark.parametrize("a, b, c", [(0.7, 0.6, 0.5), (0.45, 0.3, 1.2), (0.9, 2.0, 0.3)])
def test_fit_recovers_a_noise_free_power_law(a, b, c):
    f = fit(N, law(N, a, b, c))
    assert (f.a, f.b, f.c) == pytest.approx((a, b, c), rel=1e-5)
    assert f.rmse < 1e-9 and f.points == len(N) and f.n_last == 100.0
    assert predict(f, [25.0, 400.0]) == pytest.approx(law([25.0, 400.0], a, b, c))


def test_fit_with_small_noise_stays_near_the_truth_and_beats_it_in_squares():
    n = np.geomspace(5, 320, 12)
    rng = np.random.default_rng(7)
    for _ in range(5):
        y = law(n) + rng.normal(0.0, 0.002, len(n))
        f = fit(n, y)
        assert f.a == pytest.approx(0.7, abs=0.03)
        assert f.b == pytest.approx(0.6, abs=0.15)
        assert f.c == pytest.approx(0.5, abs=0.15)
        # Least squares: no worse than the true parameters on the same points.
        assert ((predict(f, n) - y) ** 2).sum() <= ((law(n) - y) ** 2).sum() + 1e-15
        assert f.rmse < 0.004


def test_fit_keeps_the_bounds():
    # Still rising linearly in log n: the unbounded plateau would exceed 1.
    n = np.array([1.0, 2.0, 4.0, 8.0, 16.0])
    f = fit(n, 0.2 + 0.15 * np.log2(n))
    assert f.a <= 1.0 and f.b >= 0.0 and planner.C_BOUNDS[0] <= f.c <= planner.C_BOUNDS[1]
    # Falling: the best curve with b >= 0 is flat at the mean.
    g = fit(n, [0.5, 0.45, 0.4, 0.35, 0.3])
    assert (g.a, g.b) == pytest.approx((0.4, 0.0))
    assert labels_for_target(g, 0.3) == 0.0


def test_fit_refuses_too_few_or_bad_points():
    with pytest.raises(AlworkError, match="at least 3"):
        fit([10, 20], [0.3, 0.4])
    with pytest.raises(AlworkError, match="n must be > 0"):
        fit([0, 10, 20], [0.2, 0.3, 0.4])
    with pytest.raises(AlworkError, match="repeated n"):
        fit([10, 10, 20], [0.2, 0.3, 0.4])


def test_labels_for_target_by_hand():
    f = PowerLaw(a=0.8, b=0.5, c=1.0, rmse=0.0, points=3, n_last=10.0)
    assert labels_for_target(f, 0.7) == pytest.approx(5.0)  # 0.5 / 0.1
    g = PowerLaw(a=0.7, b=0.6, c=0.5, rmse=0.0, points=3, n_last=10.0)
    assert labels_for_target(g, 0.6) == pytest.approx(36.0)  # (0.6 / 0.1)^2
    assert labels_for_target(g, 0.7) == math.inf  # at the plateau: never
    assert labels_for_target(g, 0.75) == math.inf


# --- the plan -------------------------------------------------------------------------------------


def test_plan_marks_interpolated_and_extrapolated_with_hand_computed_needs():
    table = rounds({("random", 0): (N, law(N)), ("random", 1): (N, law(N)),
                    ("mi", 0): (N, law(N, 0.8, 0.6, 0.5)), ("mi", 1): (N, law(N, 0.8, 0.6, 0.5))})
    inside = plan_table(table, target_f1=0.6).set_index("strategy")
    # random: (0.6 / 0.1)^2 = 36 frames; mi: (0.6 / 0.2)^2 = 9, before its first round.
    assert list(inside.index) == ["random", "mi"]
    assert inside.loc["random", "n_median"] == pytest.approx(36.0, rel=1e-4)
    assert inside.loc["mi", "n_median"] == pytest.approx(9.0, rel=1e-4)
    assert (inside["status"] == "interpolated").all()
    assert (inside["seeds"] == 2).all() and (inside["seeds_reached"] == 2).all()
    assert (inside["measured_to"] == 100.0).all()
    beyond = plan_table(table, target_f1=0.67).set_index("strategy")
    # random: (0.6 / 0.03)^2 = 400 > 100 measured; mi: (0.6 / 0.13)^2 = 21.3.
    assert beyond.loc["random", "n_median"] == pytest.approx(400.0, rel=1e-3)
    assert beyond.loc["random", "status"] == "extrapolated"
    assert beyond.loc["random", "seeds_extrapolated"] == 2
    assert beyond.loc["mi", "n_median"] == pytest.approx((0.6 / 0.13) ** 2, rel=1e-4)
    assert beyond.loc["mi", "status"] == "interpolated"


def test_a_plateau_below_the_target_is_unreachable_not_extrapolated():
    flat = law(N, a=0.5, b=0.3, c=0.8)
    table = rounds({("random", 0): (N, flat), ("random", 1): (N, flat + 0.002)})
    row = plan_table(table, target_f1=0.6).iloc[0]
    assert row["status"] == "unreachable" and row["seeds_reached"] == 0
    assert math.isinf(row["n_median"]) and math.isinf(row["n_low"]) and math.isinf(row["n_high"])
    assert row["plateau"] < 0.6


def test_one_unreachable_seed_opens_the_interval_and_the_mean():
    table = rounds({("random", 0): (N, law(N)), ("random", 1): (N, law(N)),
                    ("random", 2): (N, law(N, a=0.55))})
    row = plan_table(table, target_f1=0.6).iloc[0]
    assert row["seeds_reached"] == 2 and row["status"] == "interpolated"
    assert row["n_median"] == pytest.approx(36.0, rel=1e-4) and row["n_low"] == pytest.approx(36.0, rel=1e-4)
    assert math.isinf(row["n_high"]) and math.isinf(row["n_mean"])


def test_the_min_max_interval_over_noisy_seeds_covers_the_truth():
    # 5 seeds, noise 0.005: the min-max of 5 misses only when all fall on one side (1/16).
    truth = (0.6 / 0.1) ** 2
    covered, medians = 0, []
    rng = np.random.default_rng(0)
    for _ in range(20):
        curves = {("random", s): (N, law(N) + rng.normal(0.0, 0.005, len(N))) for s in range(5)}
        row = plan_table(rounds(curves), target_f1=0.6).iloc[0]
        assert row["seeds_reached"] == 5 and row["n_low"] <= row["n_median"] <= row["n_high"]
        covered += row["n_low"] <= truth <= row["n_high"]
        medians.append(row["n_median"])
    assert covered >= 17
    assert np.median(medians) == pytest.approx(truth, rel=0.1)


def test_a_fractional_target_uses_each_seeds_reference():
    table = rounds({("random", 0): (N, law(N)), ("random", 1): (N, law(N, a=0.8)),
                    ("full", 0): ([240.0], [0.75]), ("full", 1): ([240.0], [0.8])})
    seeds = planner.seed_plan(table, target=0.8, anchor=False).set_index("seed")
    # Seed 0: 0.8 x 0.75 = 0.6, (0.6 / 0.1)^2 = 36; seed 1: 0.64, (0.6 / 0.16)^2.
    assert seeds["threshold"].tolist() == pytest.approx([0.6, 0.64])
    assert seeds["n_star"].tolist() == pytest.approx([36.0, (0.6 / 0.16) ** 2], rel=1e-4)
    assert "full" not in set(planner.plan_table(table, target=0.8)["strategy"])
    with pytest.raises(AlworkError, match="no evaluated full-pool reference.*--target-f1"):
        plan_table(table[table["strategy"] != "full"], target=0.8)


def test_the_full_pool_reference_anchors_the_curve_and_turns_a_guess_into_interpolation():
    # Three early rounds of a = 0.7, b = 0.6, c = 0.5, and the reference on the same curve
    # at the whole pool (240 frames). Target 0.6: (0.6 / 0.1)^2 = 36 frames.
    early = N[:3]
    table = rounds({("random", 0): (early, law(early)), ("full", 0): ([240.0], law([240.0]))})
    anchored = planner.seed_plan(table, target_f1=0.6).iloc[0]
    assert bool(anchored["anchored"]) and anchored["n_last"] == 240.0
    assert anchored["n_star"] == pytest.approx(36.0, rel=1e-4)
    assert anchored["status"] == "interpolated" and anchored["rounds"] == 3
    free = planner.seed_plan(table, target_f1=0.6, anchor=False).iloc[0]
    assert not free["anchored"] and free["status"] == "extrapolated" and free["n_last"] == 30.0
    # A reference that is not beyond the run's rounds adds nothing.
    near = rounds({("random", 0): (early, law(early)), ("full", 0): ([30.0], [0.1])})
    assert not planner.seed_plan(near, target_f1=0.6).iloc[0]["anchored"]


def test_runs_with_too_few_rounds_are_left_out_and_a_study_of_only_those_refused():
    table = rounds({("random", 0): (N, law(N)), ("random", 1): (N[:2], law(N[:2])),
                    ("mi", 0): (N[:2], law(N[:2]))})
    plan = plan_table(table, target_f1=0.6).set_index("strategy")
    assert (plan.loc["random", "seeds"], plan.loc["random", "seeds_short"]) == (1, 1)
    assert plan.loc["mi", "status"] == "too few rounds" and plan.loc["mi", "seeds"] == 0
    with pytest.raises(AlworkError, match="no run of the study has 3 evaluated rounds"):
        plan_table(table[table["seed"] == 1], target_f1=0.6)


@pytest.mark.parametrize("kwargs, message", [
    ({}, "exactly one of --target"),
    ({"target": 0.9, "target_f1": 0.5}, "exactly one of --target"),
    ({"target": 1.2}, r"--target is a fraction .* in \(0, 1\], got 1.2"),
    ({"target": 0.0}, r"in \(0, 1\], got 0"),
    ({"target_f1": -0.1}, r"--target-f1 is a metric value in \(0, 1\]"),
])
def test_bad_targets_are_refused(kwargs, message):
    with pytest.raises(AlworkError, match=message):
        plan_table(rounds({("random", 0): (N, law(N))}), **kwargs)


def test_bare_metric_names_resolve_to_the_urban_split():
    table = rounds({("random", 0): (N, law(N))})
    assert planner.resolve_metric(table, "f1@0.5") == METRIC
    with pytest.raises(AlworkError, match="no metric 'ap'"):
        planner.resolve_metric(table, "ap")


# --- validation -----------------------------------------------------------------------------------


def test_validation_on_an_exact_power_law_has_no_error():
    table = rounds({("random", 0): (N, law(N)), ("random", 1): (N[:6], law(N[:6], 0.6, 0.5, 0.8)),
                    ("mi", 0): (N, law(N, 0.9))})
    errors = validate(table)
    assert set(errors["strategy"]) == {"random"}  # mi is not validated
    # Seed 0: 10 rounds, fitted on 5, predicts 5; seed 1: 6 rounds, fitted on 3, predicts 3.
    assert errors.groupby("seed")["round"].apply(list).to_dict() == {0: [6, 7, 8, 9, 10], 1: [4, 5, 6]}
    assert errors.groupby("seed")["fitted_rounds"].first().to_dict() == {0: 5, 1: 3}
    assert errors["abs_error"].max() < 1e-6 and errors["rel_error"].max() < 1e-5
    assert errors["measured"].tolist()[:1] == pytest.approx([law(60.0)])


def test_validation_reports_the_error_of_a_curve_that_leaves_the_power_law():
    # An exact law for the 5 fitted rounds, then 0.05 lower: each later round's
    # prediction is the law's value, 0.05 above what was measured.
    y = np.where(N <= 50, law(N), law(N) - 0.05)
    errors = validate(rounds({("random", 0): (N, y)}))
    assert errors["predicted"].tolist() == pytest.approx(law(N[5:]).tolist(), abs=1e-6)
    assert errors["error"].tolist() == pytest.approx([0.05] * 5, abs=1e-6)
    assert errors["rel_error"].tolist() == pytest.approx((0.05 / (law(N[5:]) - 0.05)).tolist(), rel=1e-4)


def test_validation_needs_a_round_after_the_fitted_ones():
    with pytest.raises(AlworkError, match="at least 4 evaluated rounds >= 1.*the most any has: 3"):
        validate(rounds({("random", 0): (N[:3], law(N[:3]))}))


# --- the command ----------------------------------------------------------------------------------

# test_urban f1@0.5 of rounds 1.. per (strategy, seed); one pool frame acquired per round,
# so round r sits at r acquired frames. random follows 0.8 - 0.5 n^-0.7 exactly.
DB_CURVES = {
    ("random", 0): tuple(0.8 - 0.5 * n**-0.7 for n in range(1, 6)),
    ("random", 1): tuple(0.8 - 0.5 * n**-0.7 for n in range(1, 6)),
    ("mi", 0): (0.40, 0.55, 0.60),
    ("full", 0): (0.80,),
    ("full", 1): (0.80,),
}


def _build(tmp: Path, study: str, curves: dict) -> None:
    """A study in a pool database by the helpers of ``test_study_report``."""
    engine = open_db(f"sqlite:///{tmp}/x.sqlite", create=True)
    dirs = _write_data(tmp / "data" / study)
    for (strategy, seed), f1 in curves.items():
        name = f"{study}-{strategy}-s{seed}"
        with transaction(engine) as session:
            exp_id = create_experiment(session, name, seed, {"seed": seed, "al": {"strategy": strategy}})
        with transaction(engine) as session:
            add_frames(session, name, _frames(dirs))
        with transaction(engine) as s:
            r0 = _round(s, exp_id, 0, "initial")
            _label(s, exp_id, r0, ["labeled_highway/000100", "labeled_highway/000101"])
            _metrics(s, r0, 0.3)
            picks = [list(range(6))] if strategy == "full" else [[i] for i in range(len(f1))]
            for index, (frames, value) in enumerate(zip(picks, f1), start=1):
                rnd = _round(s, exp_id, index, strategy)
                _label(s, exp_id, rnd, [_pool_key(i) for i in frames])
                _metrics(s, rnd, value)
    engine.dispose()


@pytest.fixture(scope="module")
def plan_db(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plan")
    _build(tmp, "pl", DB_CURVES)
    _build(tmp, "short", {("random", 0): (0.4, 0.5), ("full", 0): (0.8,)})
    return f"sqlite:///{tmp}/x.sqlite"


# A study budgeted in boxes (test_study_report.BOX_POOL): random acquires pool frames 0,
# 1, 2, 3 one a round, 40, 100, 300, 400 boxes, and follows 0.8 - 0.5 (boxes / 100)^-0.7.
BOX_CURVE = tuple(0.8 - 0.5 * (n / 100) ** -0.7 for n in (40, 100, 300, 400))


@pytest.fixture(scope="module")
def box_plan_db(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plan_boxes")
    engine = open_db(f"sqlite:///{tmp}/x.sqlite", create=True)
    build_box_study(engine, tmp / "data", "pb", {("random", 0): ((0.3, *BOX_CURVE), ([0], [1], [2], [3]))})
    build_box_study(engine, tmp / "data", "mix", BOX_RUNS, units={("mi", 0): "frames"})
    engine.dispose()
    return f"sqlite:///{tmp}/x.sqlite"


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_plan_prints_each_strategys_need(plan_db, capsys):
    code, out, err = run(capsys, "plan", "pl", "--target-f1", "0.6", "--no-anchor", "--db", plan_db)
    assert code == 0, err
    lines = {line.split("|")[1].strip(): line for line in out.splitlines() if line.startswith("| ")}
    # (0.5 / 0.2)^(1 / 0.7) = 3.70 frames, within the 5 measured.
    assert "| 3.7 |" in lines["random"] and "interpolated" in lines["random"]
    assert "mi" in lines and "full" not in lines
    code, out, _ = run(capsys, "plan", "pl", "--target", "0.9", "--metric", "f1@0.5", "--no-anchor",
                        "--db", plan_db)
    # 0.9 x 0.80 = 0.72: (0.5 / 0.08)^(1 / 0.7) = 13.7 frames, beyond the 5 measured.
    random_line = next(line for line in out.splitlines() if line.startswith("| random"))
    assert code == 0 and "13.7" in random_line and "extrapolated" in random_line


def test_plan_counts_hours_of_annotation_when_asked(plan_db, capsys):
    from alwork.pool import transaction
    from alwork.study.tables import rounds_table

    with transaction(open_db(plan_db), read_only=True) as s:
        table = rounds_table(s, "pl")
    # The experiments store no [cost]: 30 s a frame and 90 s a box, the defaults.
    want = (table["acquired_frames"] * 30 + table["acquired_boxes"] * 90) / 3600
    assert table["acquired_hours"].tolist() == pytest.approx(want.tolist())
    assert table["acquired_hours"].max() > 0
    code, out, err = run(capsys, "plan", "pl", "--target-f1", "0.6", "--no-anchor", "--axis", "hours", "--db", plan_db)
    assert code == 0, err
    assert out.startswith("Acquired pool hours each strategy of study pl needs to reach test_urban f1@0.5 = 0.6.")
    code, _, err = run(capsys, "plan", "pl", "--target-f1", "0.6", "--axis", "pages", "--db", plan_db)
    assert code == 1 and "budget axis must be one of" in err


def test_plan_validate_prints_the_hold_out_error(plan_db, capsys):
    code, out, err = run(capsys, "plan", "pl", "--validate", "--no-anchor", "--db", plan_db)
    assert code == 0, err
    assert "absolute error: mean 0.000, max 0.000" in out
    assert "(4 predicted rounds, 2 seeds)" in out  # 5 rounds each: fitted on 3, predicts 2


@pytest.mark.parametrize("argv, message", [
    (["plan", "nope", "--target", "0.9"], "no experiments of study 'nope'"),
    (["plan", "pl", "--target", "1.5"], "--target is a fraction"),
    (["plan", "pl", "--target", "0"], "--target is a fraction"),
    (["plan", "pl"], "exactly one of --target"),
    (["plan", "pl", "--target", "0.9", "--target-f1", "0.5"], "exactly one of --target"),
    (["plan", "pl", "--target", "0.9", "--metric", "bogus"], "no metric 'bogus'"),
    (["plan", "short", "--target", "0.9"], "no run of the study has 3 evaluated rounds"),
    (["plan", "short", "--validate"], "validation needs a seed of 'random'"),
])
def test_plan_bad_input_gives_one_line_and_exit_1(plan_db, capsys, argv, message):
    code, out, err = run(capsys, *argv, "--db", plan_db)
    assert code == 1
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_the_shown_plan_marks_a_plateau_fitted_at_its_bound():
    from alwork.study.plan_report import plan_markdown, plateau_text

    assert plateau_text(0.7) == "0.700" and plateau_text(1.0) == "1.000 (at bound)"
    assert plateau_text(math.nan) == "n/a"
    # A curve still rising linearly at its last rounds cannot show where it flattens.
    rising = rounds({("random", 0): (N[:4], 0.2 + 0.004 * N[:4])})
    shown = plan_markdown(plan_table(rising, target_f1=0.3))
    assert shown["plateau a"].iloc[0] == "1.000 (at bound)"
    assert plan_markdown(plan_table(rounds({("random", 0): (N, law(N))}), target_f1=0.6))[
        "plateau a"].iloc[0] == "0.700"


# --- a study budgeted in boxes --------------------------------------------------------------------


def _box_table() -> pd.DataFrame:
    """random and mi on an exact power law in boxes, 0.8 - 0.5 (boxes / 100)^-0.7, at
    frames that are not proportional to the boxes (crowded and sparse frames mixed)."""
    rows = []
    for strategy, boxes, frames in (("random", (100, 200, 300, 400, 500), (2, 3, 5, 6, 9)),
                                    ("mi", (100, 200, 300), (1, 2, 4))):
        rows.append({"strategy": strategy, "seed": 0, "round": 0, "budget_unit": None, "acquired_frames": 0,
                     "acquired_boxes": 0, METRIC: 0.2})
        for r, (b, f) in enumerate(zip(boxes, frames), start=1):
            rows.append({"strategy": strategy, "seed": 0, "round": r, "budget_unit": "boxes",
                         "acquired_frames": f, "acquired_boxes": b, METRIC: 0.8 - 0.5 * (b / 100) ** -0.7})
    return pd.DataFrame(rows)


def test_a_box_studys_plan_is_fitted_and_read_in_boxes():
    table = _box_table()
    plan = plan_table(table, target_f1=0.6, anchor=False).set_index("strategy")
    # 100 (0.5 / 0.2)^(1 / 0.7) = 370.2 boxes: within random's 500, beyond mi's 300.
    assert plan["unit"].tolist() == ["boxes", "boxes"]
    assert plan.loc["random", "n_median"] == pytest.approx(370.242, rel=1e-4)
    assert plan.loc["random", ["measured_to", "status"]].tolist() == [500.0, "interpolated"]
    assert plan.loc["mi", "n_median"] == pytest.approx(370.242, rel=1e-4)
    assert plan.loc["mi", "status"] == "extrapolated"
    # The same rounds on frames are another curve, and another need.
    frames = plan_table(table, target_f1=0.6, anchor=False, axis="acquired_frames").set_index("strategy")
    assert frames["unit"].tolist() == ["frames", "frames"]
    assert frames.loc["random", "n_median"] < 9 and frames.loc["random", "measured_to"] == 9.0
    errors = validate(table, anchor=False)
    assert "acquired_boxes" in errors.columns and "acquired_frames" not in errors.columns
    assert errors["acquired_boxes"].tolist() == [400.0, 500.0] and errors["abs_error"].max() < 1e-6
    assert list(validate(rounds({("random", 0): (N, law(N))}), anchor=False).columns) == planner.VALIDATE_COLUMNS


def test_a_frame_studys_plan_says_frames():
    plan = plan_table(rounds({("random", 0): (N, law(N))}), target_f1=0.6)
    assert list(plan.columns) == planner.PLAN_COLUMNS and plan["unit"].tolist() == ["frames"]


def test_a_plan_over_mixed_budget_units_is_refused():
    table = _box_table()
    table.loc[(table["strategy"] == "mi") & (table["round"] >= 1), "budget_unit"] = "frames"
    with pytest.raises(AlworkError, match=r"mix budget units: 5 in boxes \(random\) and 3 in frames \(mi\)"):
        plan_table(table, target_f1=0.6)


def test_plan_of_a_box_study_prints_boxes(box_plan_db, capsys):
    code, out, err = run(capsys, "plan", "pb", "--target-f1", "0.6", "--no-anchor", "--db", box_plan_db)
    assert code == 0, err
    assert out.startswith("Acquired pool boxes each strategy of study pb needs to reach test_urban f1@0.5 = 0.6.")
    assert "(interpolated: within the measured boxes)" in out
    random_line = next(line for line in out.splitlines() if line.startswith("| random"))
    assert "| 370.2 |" in random_line and "interpolated" in random_line
    code, out, err = run(capsys, "plan", "mix", "--target-f1", "0.6", "--db", box_plan_db)
    assert code == 1 and "mix budget units" in err and err.count("\n") == 1


def test_the_reports_plan_section_of_a_box_study(tmp_path):
    from alwork.study.plan_report import plan_section

    # The reference's one round is stored in frames (the whole pool), and must not make the
    # study look mixed; it anchors every curve at the pool's 800 boxes.
    full = [{"strategy": "full", "seed": 0, "round": 1, "budget_unit": "frames", "acquired_frames": 20,
             "acquired_boxes": 800, METRIC: 0.8 - 0.5 * 8 ** -0.7}]
    table = pd.concat([_box_table(), pd.DataFrame(full)], ignore_index=True)
    notes: list[str] = []
    lines = plan_section(table, tmp_path, notes)
    assert lines[2].startswith("Acquired pool boxes each strategy needs to reach a share of its seed's")
    assert "(n = acquired pool boxes)" in lines[2] and "within the measured boxes" in lines[2]
    plan = pd.read_csv(tmp_path / "plan.csv")
    assert set(plan["unit"]) == {"boxes"} and set(plan["strategy"]) == {"random", "mi"}
    # 0.9 x the reference: on the exact law, 100 (0.5 / (0.8 - 0.9 ref))^(1 / 0.7) boxes.
    ref = full[0][METRIC]
    expected = 100 * (0.5 / (0.8 - 0.9 * ref)) ** (1 / 0.7)
    at90 = plan[(plan["target"] == 0.9) & (plan["strategy"] == "random")]
    assert at90["n_median"].iloc[0] == pytest.approx(expected, rel=1e-4)
    assert "acquired_boxes" in pd.read_csv(tmp_path / "plan_validation.csv").columns
    assert notes == []
