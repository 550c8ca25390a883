"""The [cost] model: seconds per frame and box, what a budget in hours buys, what
pre-labels save."""

import pytest

from alwork.acquire.cost import CostSettings, frames_within
from alwork.errors import ConfigError
from alwork.config.settings import load_settings


def test_a_budget_in_hours_buys_the_frames_the_cost_model_says():
    cost = CostSettings(seconds_per_frame=30, seconds_per_box=90, seconds_per_corrected_box=14)
    # 900 s: frame 0 costs 30 + 3 * 90 = 300 (600 left), frame 1 480 (120 left), frame 2
    # 30 (90 left); frame 3's 210 no longer fits and frame 4's 30 + 0 does.
    assert frames_within([3, 5, 0, 2, 0], 0.25, cost) == [0, 1, 2, 4]
    assert frames_within([3, 5, 0, 2, 0], 1.0, cost) == [0, 1, 2, 3, 4]  # 1050 s of 3600
    assert frames_within([40], 1.0, cost) == []  # 3630 s: more than an hour
    with pytest.raises(ValueError, match="hours must be > 0"):
        frames_within([1], 0.0, cost)


def test_seconds_saved_by_prelabels():
    cost = CostSettings()
    # One kept, moved, deleted, added: drawing the final 3 boxes costs 270 s; checking
    # the 3 pre-labels 42 s and drawing the added one 90 s.
    assert cost.corrected_seconds(1, 1, 1, 1) == 132.0
    assert cost.seconds_saved(1, 1, 1, 1) == 138.0
    # Pre-labels that are all wrong cost their checking time and save nothing.
    assert cost.seconds_saved(0, 0, 5, 2) == -70.0


def test_cost_section_is_read_and_checked(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[cost]\nseconds_per_frame = 12.5\nseconds_per_box = 60\n")
    cost = load_settings(path).cost
    assert (cost.seconds_per_frame, cost.seconds_per_box, cost.seconds_per_corrected_box) == (12.5, 60, 14.0)
    path.write_text("[cost]\nseconds_per_box = -1\n")
    with pytest.raises(ConfigError, match=r"cost\.seconds_per_box: must be >= 0, got -1"):
        load_settings(path)
    path.write_text("[cost]\nper_box = 1\n")
    with pytest.raises(ConfigError, match="per_box"):
        load_settings(path)


# -- a round with a budget in hours ----------------------------------------------------------

def _round_with(tmp_path, strategy: str, hours: float):
    from alwork.pool import RoundPlan, open_db, run_round

    from plain_sql import q
    from pool_driver import DeterministicBackend, make_experiment

    url = f"sqlite:///{tmp_path / 'al.sqlite'}"
    make_experiment(url, "e", tmp_path / "work", seed=3)  # pool frame k holds k % 6 boxes
    engine = open_db(url)
    result = run_round(engine, "e", DeterministicBackend(tmp_path / "work"),
                       RoundPlan(strategy, CostSettings().budget(hours)))
    engine.dispose()
    return url, result, q


def test_a_round_with_hours_acquires_what_the_cost_model_buys_in_rank_order(tmp_path):
    url, result, q = _round_with(tmp_path, "mi", 0.5)
    # The pool by the round's MI, best first, and what 1800 s buy at 30 s + 90 s a box.
    ranked = q(url, "SELECT f.id, f.n_boxes FROM scores s JOIN frames f ON f.id = s.frame_id "
                    "JOIN rounds r ON r.id = s.round_id WHERE r.round_index = 1 ORDER BY s.mi DESC, f.id")
    want = [ranked[i][0] for i in frames_within([n for _, n in ranked], 0.5, CostSettings())]
    got = q(url, "SELECT a.frame_id FROM acquisitions a JOIN rounds r ON r.id = a.round_id "
                 "WHERE r.round_index = 1 ORDER BY a.rank")
    assert [f for (f,) in got] == want
    boxes = dict(ranked)
    assert sum(30 + 90 * boxes[f] for f in want) <= 1800
    assert str(result.budget) == "0.50 hours" and result.frames_acquired == len(want)
    assert q(url, "SELECT budget_unit, budget FROM rounds WHERE round_index = 1") == [("seconds", 1800)]


def test_k_center_under_hours_never_spends_more_than_the_budget(tmp_path):
    url, result, q = _round_with(tmp_path, "coreset", 0.3)
    spent = q(url, "SELECT SUM(30 + 90 * f.n_boxes) FROM acquisitions a JOIN frames f ON f.id = a.frame_id "
                   "JOIN rounds r ON r.id = a.round_id WHERE r.round_index = 1")[0][0]
    assert 0 < spent <= 1080 and result.frames_acquired >= 1


def test_hours_beyond_what_the_pool_costs_are_refused_before_the_round_opens(tmp_path):
    from alwork.errors import AlworkError
    from alwork.pool import RoundPlan, open_db, run_round

    from plain_sql import q
    from pool_driver import DeterministicBackend, make_experiment

    url = f"sqlite:///{tmp_path / 'al.sqlite'}"
    make_experiment(url, "e", tmp_path / "work", seed=3)
    engine = open_db(url)
    with pytest.raises(AlworkError, match=r"a budget of 100\.00 hours is more than labeling the whole pool costs"):
        run_round(engine, "e", DeterministicBackend(tmp_path / "work"), RoundPlan("mi", CostSettings().budget(100)))
    with pytest.raises(ConfigError, match="--hours must be a positive number of hours"):
        CostSettings().budget(-1.0)
    engine.dispose()
    assert q(url, "SELECT COUNT(*) FROM rounds") == [(1,)]


# -- the planner's axis in hours -------------------------------------------------------------

def test_a_study_budgeted_in_hours_is_planned_in_hours():
    import pandas as pd

    from alwork.study.planner import plan_table
    from alwork.study.tables import budget_axis

    metric = "test_urban f1@0.5"
    rows = [{"strategy": "random", "seed": 0, "round": 0, "budget_unit": None, "acquired_frames": 0,
             "acquired_boxes": 0, "acquired_hours": 0.0, metric: 0.2}]
    for r, h in enumerate((1.0, 2.0, 3.0, 4.0, 5.0), start=1):
        rows.append({"strategy": "random", "seed": 0, "round": r, "budget_unit": "seconds",
                     "acquired_frames": 2 * r, "acquired_boxes": 37 * r, "acquired_hours": h,
                     metric: 0.8 - 0.5 * h ** -0.7})
    table = pd.DataFrame(rows)
    assert budget_axis(table) == "acquired_hours"
    plan = plan_table(table, target_f1=0.6, anchor=False).set_index("strategy")
    # (0.5 / 0.2)^(1 / 0.7) = 3.7024 hours, within the 5 measured.
    assert plan.loc["random", "unit"] == "hours"
    assert plan.loc["random", "n_median"] == pytest.approx(3.70242, rel=1e-4)
    assert plan.loc["random", "status"] == "interpolated"


def test_the_labels_saved_table_says_how_many_hours_each_rule_saves():
    import pandas as pd

    from alwork.study.budget import labels_saved

    metric = "test_urban f1@0.5"

    def hours(frames, boxes):
        return (frames * 30 + boxes * 90) / 3600

    rows = [{"strategy": "full", "experiment": "t-full-s0", "seed": 0, "round": 1, "acquired_frames": 60,
             "acquired_boxes": 600, "acquired_hours": hours(60, 600), metric: 1.0}]
    for strategy, points in (("random", ((0, 0, 0.2), (10, 100, 0.5), (20, 200, 0.7), (40, 400, 0.9))),
                             ("mi", ((0, 0, 0.2), (10, 80, 0.6), (20, 150, 0.9)))):
        for r, (f, b, v) in enumerate(points):
            rows.append({"strategy": strategy, "experiment": f"t-{strategy}-s0", "seed": 0, "round": r,
                         "acquired_frames": f, "acquired_boxes": b, "acquired_hours": hours(f, b), metric: v})
    saved = labels_saved(pd.DataFrame(rows), fractions=(0.9,)).set_index("strategy")
    # Both reach 0.9 x 1.0 at a measured round: random at 40 frames / 400 boxes, 10.33 h;
    # mi at 20 frames / 150 boxes, 3.92 h, so mi saves 6.42 h.
    assert saved.loc["random", ["frames", "boxes"]].tolist() == [40.0, 400.0]
    assert saved.loc["random", "hours"] == pytest.approx(37200 / 3600)
    assert saved.loc["mi", "hours"] == pytest.approx(14100 / 3600)
    assert saved.loc["mi", "hours_saved"] == pytest.approx(23100 / 3600)
    assert saved.loc["random", "hours_saved"] == 0.0


def test_al_batch_hours_is_a_round_budget_priced_by_the_cost_section(tmp_path):
    from alwork.acquire.budget import Budget

    path = tmp_path / "h.toml"
    path.write_text("[al]\nbatch_hours = 0.5\n[cost]\nseconds_per_frame = 20\n")
    settings = load_settings(path)
    assert settings.al.budget(settings.cost) == Budget("seconds", 1800, 20.0, 90.0)
    path.write_text("[al]\nbatch_hours = 0.5\nbatch_boxes = 10\n")
    with pytest.raises(ConfigError, match="al.batch_hours: give a budget in boxes"):
        load_settings(path)
