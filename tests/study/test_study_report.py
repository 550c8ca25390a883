"""The study report: rounds table, labels saved, picks, figures and report.md, from a
hand-built pool database with known labels and metrics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sqlalchemy import select

from alwork.errors import AlworkError
from alwork.pool import add_frames, create_experiment, open_db, transaction
from alwork.pool.schema import Acquisition, Frame, Metric, Round, utcnow
from alwork.study import report as rep

STUDY = "st"
SEEDS = (0, 1)
# Pool frames: boxes per frame; frame 1 is a highway frame mixed into the pool.
POOL_BOXES = (1, 1, 2, 2, 3, 3)
HIGHWAY_POOL = {1}
# Pool frame indices each strategy acquires in rounds 1, 2, ...
PICKS = {"random": ([0, 1], [2, 3]), "mi": ([4, 5], [0, 1]), "full": ([0, 1, 2, 3, 4, 5],)}
# test_urban f1@0.5 per round (round 0 first) for each (strategy, seed).
URBAN_F1 = {
    ("random", 0): (0.40, 0.60, 0.80),
    ("random", 1): (0.30, 0.50, 0.55),
    ("mi", 0): (0.40, 0.80, 0.82),
    ("mi", 1): (0.30, 0.62, 0.64),
    ("full", 0): (0.40, 0.80),
    ("full", 1): (0.30, 0.60),
}
SIM_CLASSES = ("Car", "Van", "Truck", "Pedestrian")


def _pool_key(i: int) -> str:
    return f"{'pool_highway' if i in HIGHWAY_POOL else 'pool_urban'}/{i:06d}"


def _write_data(root: Path) -> dict[str, Path]:
    """Split folders with sim_gt files: pool frame i has POOL_BOXES[i] objects, object j
    of class SIM_CLASSES[(i + j) % 4] at 10 (i + 1) + j metres, occluded 0.25 j."""
    dirs = {name: root / name for name in ("labeled_highway", "pool_urban", "pool_highway",
                                           "test_highway", "test_urban")}
    for d in dirs.values():
        (d / "sim_gt").mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(POOL_BOXES):
        split, fid = _pool_key(i).split("/")
        objs = [{"name": SIM_CLASSES[(i + j) % 4], "box": [0.0] * 7, "num_points": 10,
                 "distance": 10.0 * (i + 1) + j, "occlusion": 0.25 * j, "in_fov": True}
                for j in range(n)]
        (dirs[split] / "sim_gt" / f"{fid}.json").write_text(json.dumps(objs))
    return dirs


def _frames(dirs: dict[str, Path]) -> list[dict]:
    rows = [dict(key=f"labeled_highway/{100 + i:06d}", path=str(dirs["labeled_highway"]), source="sim",
                 domain="highway", split="labeled", n_boxes=3) for i in range(2)]
    for i, n in enumerate(POOL_BOXES):
        key = _pool_key(i)
        rows.append(dict(key=key, path=str(dirs[key.split("/")[0]]), source="sim",
                         domain="highway" if i in HIGHWAY_POOL else "urban", split="pool", n_boxes=n))
    rows.append(dict(key="test_highway/000200", path=str(dirs["test_highway"]), source="sim",
                     domain="highway", split="test_highway", n_boxes=2))
    rows.append(dict(key="test_urban/000300", path=str(dirs["test_urban"]), source="sim",
                     domain="urban", split="test_urban", n_boxes=2))
    return rows


def _round(s, exp_id: int, index: int, strategy: str, status: str = "done") -> Round:
    rnd = Round(experiment_id=exp_id, round_index=index, strategy=strategy, status=status,
                budget_unit=None if index == 0 else "frames", budget=None if index == 0 else 2,
                label_source="oracle", finetune=False, strategy_options={}, pool_size=None,
                pool_mi_mean=None, started=utcnow(),
                # Stage seconds a real round would store; round 0 neither scores nor selects.
                timings={"train": 60.0 * (index + 1), "evaluate": 6.0,
                         **({"score": 30.0, "select": 0.6} if index else {})})
    s.add(rnd)
    s.flush()
    return rnd


def _label(s, exp_id: int, rnd: Round, keys: list[str]) -> None:
    frames = s.execute(select(Frame).where(Frame.experiment_id == exp_id, Frame.key.in_(keys))).scalars().all()
    assert len(frames) == len(keys)
    for rank, f in enumerate(sorted(frames, key=lambda f: keys.index(f.key)), start=1):
        s.add(Acquisition(experiment_id=exp_id, round_id=rnd.id, frame_id=f.id, rank=rank, score=None,
                          n_boxes=f.n_boxes, labeled_at=utcnow()))
        f.split, f.labeled_round = "labeled", rnd.round_index


def _metrics(s, rnd: Round, urban_f1: float) -> None:
    # The other metrics are fixed offsets of the urban F1@0.5, so each column is checkable.
    values = {("test_urban", "f1@0.5"): urban_f1, ("test_urban", "f1@0.7"): urban_f1 - 0.2,
              ("test_urban", "ap"): urban_f1 - 0.1,
              ("test_highway", "f1@0.5"): 0.9 - 0.05 * rnd.round_index}
    for (split, name), v in values.items():
        s.add(Metric(round_id=rnd.id, split=split, name=name, value=v))


def _build(tmp: Path) -> object:
    engine = open_db(f"sqlite:///{tmp}/x.sqlite", create=True)
    for seed in SEEDS:
        dirs = _write_data(tmp / "data" / f"s{seed}")
        for strategy in ("random", "mi", "full"):
            name = f"{STUDY}-{strategy}-s{seed}"
            # The reference of seed 1 says 'random' in its config: its name marks it.
            stored = "random" if (strategy, seed) == ("full", 1) else strategy
            with transaction(engine) as session:
                exp_id = create_experiment(session, name, seed, {"seed": seed, "al": {"strategy": stored}})
            with transaction(engine) as session:
                add_frames(session, name, _frames(dirs))
            with transaction(engine) as s:
                r0 = _round(s, exp_id, 0, "initial")
                _label(s, exp_id, r0, ["labeled_highway/000100", "labeled_highway/000101"])
                f1 = URBAN_F1[strategy, seed]
                _metrics(s, r0, f1[0])
                for index, picks in enumerate(PICKS[strategy], start=1):
                    rnd = _round(s, exp_id, index, strategy)
                    _label(s, exp_id, rnd, [_pool_key(i) for i in picks])
                    _metrics(s, rnd, f1[index])
                if (strategy, seed) == ("mi", 1):
                    _round(s, exp_id, 3, "mi", status="scoring")  # in progress: no labels yet
    # Experiments of other studies, one of them a prefix collision.
    for name in ("st-extra-mi-s0", "other-mi-s0"):
        with transaction(engine) as session:
            create_experiment(session, name, 0, {"seed": 0, "al": {"strategy": "mi"}})
    return engine


def _read(engine, read, *args, **kwargs):
    """``read(session, *args, **kwargs)`` in one read-only transaction, as a report reads."""
    with transaction(engine, read_only=True) as s:
        return read(s, *args, **kwargs)


@pytest.fixture(scope="module")
def study_db(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    engine = _build(tmp)
    yield engine, tmp
    engine.dispose()


@pytest.fixture(scope="module")
def table(study_db):
    return _read(study_db[0], rep.rounds_table, STUDY)


def _row(table: pd.DataFrame, strategy: str, seed: int, rnd: int) -> pd.Series:
    rows = table[(table["strategy"] == strategy) & (table["seed"] == seed) & (table["round"] == rnd)]
    assert len(rows) == 1
    return rows.iloc[0]


# --- rounds table ---------------------------------------------------------------------------------


def test_rounds_table_has_one_row_per_round_of_the_study_only(table):
    # random 2 x 3, mi 3 + 4 (one round in progress), full 2 x 2; decoys excluded.
    assert len(table) == 17
    assert set(table["experiment"]) == {f"{STUDY}-{s}-s{k}" for s in ("random", "mi", "full") for k in SEEDS}
    assert list(table.columns[: len(rep.BASE_COLUMNS)]) == rep.BASE_COLUMNS
    assert rep.metric_columns(table) == [
        "test_highway f1@0.5", "test_urban f1@0.5", "test_urban f1@0.7", "test_urban ap",
    ]
    # Display order: random first, full last.
    assert list(dict.fromkeys(table["strategy"])) == ["random", "mi", "full"]
    assert (table["study"] == STUDY).all()


def test_rounds_table_counts_labels_and_reads_metrics(table):
    r0 = _row(table, "random", 0, 0)
    assert (r0["round_strategy"], r0["labeled_frames"], r0["labeled_boxes"]) == ("initial", 2, 6)
    assert (r0["acquired_frames"], r0["acquired_boxes"], r0["urban_frames_labeled"]) == (0, 0, 0)
    r2 = _row(table, "random", 0, 2)  # frames 0, 1 then 2, 3: 1 + 1 + 2 + 2 boxes, frame 1 highway
    assert (r2["labeled_frames"], r2["labeled_boxes"]) == (6, 12)
    assert (r2["acquired_frames"], r2["acquired_boxes"], r2["urban_frames_labeled"]) == (4, 6, 3)
    assert r2["test_urban f1@0.5"] == pytest.approx(0.80)
    assert r2["test_urban f1@0.7"] == pytest.approx(0.60)
    assert r2["test_urban ap"] == pytest.approx(0.70)
    assert r2["test_highway f1@0.5"] == pytest.approx(0.80)
    m1 = _row(table, "mi", 0, 1)  # frames 4, 5 first: 6 boxes
    assert (m1["acquired_frames"], m1["acquired_boxes"], m1["urban_frames_labeled"]) == (2, 6, 2)
    full = _row(table, "full", 1, 1)
    assert full["experiment"] == "st-full-s1"  # config said 'random'; the name wins
    assert (full["acquired_frames"], full["acquired_boxes"], full["urban_frames_labeled"]) == (6, 12, 5)


def test_round_in_progress_keeps_labels_and_has_no_metrics(table):
    r3 = _row(table, "mi", 1, 3)
    assert r3["status"] == "scoring"
    assert (r3["acquired_frames"], r3["acquired_boxes"]) == (4, 8)
    assert r3[rep.metric_columns(table)].isna().all()


def test_unknown_study_lists_the_studies_there(study_db):
    with pytest.raises(AlworkError, match=r"no experiments of study 'nope'.*other, st, st-extra"):
        _read(study_db[0], rep.rounds_table, "nope")


# --- labels saved ---------------------------------------------------------------------------------


def test_labels_saved_interpolates_between_rounds(table):
    saved = rep.labels_saved(table).set_index(["strategy", "fraction"])
    assert list(saved.index) == [("random", 0.9), ("random", 0.95), ("mi", 0.9), ("mi", 0.95)]
    # Full pool: 0.80 (seed 0), 0.60 (seed 1). Thresholds 0.72 / 0.54 and 0.76 / 0.57.
    # random s0 0.60 -> 0.80 over frames 2 -> 4: t = 0.6 at 90 %, 0.8 at 95 %, on log
    # frames: 2 * 2^t; random s1 0.50 -> 0.55: t = 0.8 at 90 %, never 0.57. Boxes are read
    # off each run's frames-to-boxes line (boxes = 2 frames - 2 here).
    f = {0.6: 2 * 2 ** 0.6, 0.8: 2 * 2 ** 0.8}
    r90 = saved.loc[("random", 0.9)]
    assert r90["reference"] == pytest.approx(0.70)
    assert r90["frames"] == pytest.approx((f[0.6] + f[0.8]) / 2)
    assert r90["boxes"] == pytest.approx(2 * (f[0.6] + f[0.8]) / 2 - 2)
    assert (r90["seeds"], r90["seeds_reached"]) == (2, 2)
    assert r90["frames_vs_random"] == pytest.approx(1.0)
    r95 = saved.loc[("random", 0.95)]
    assert math.isnan(r95["frames"]) and math.isnan(r95["boxes"]) and r95["seeds_reached"] == 1
    # Lower bounds: seed 0's crossing, seed 1's last round (4 frames, 6 boxes).
    assert r95["frames_at_least"] == pytest.approx((f[0.8] + 4) / 2)
    assert r95["boxes_at_least"] == pytest.approx((2 * f[0.8] - 2 + 6) / 2)
    assert r90["frames_at_least"] == pytest.approx(r90["frames"])
    assert math.isnan(r90["frames_vs_random_below"])  # random got there: the exact share applies
    # mi s0 0.40 -> 0.80 over frames 0 -> 2, boxes 0 -> 6: t = 0.8 (90 %), 0.9 (95 %);
    # mi s1 0.30 -> 0.62: t = 0.75 (90 %), 0.84375 (95 %); from 0 frames, linear in frames.
    m90 = saved.loc[("mi", 0.9)]
    assert m90["frames"] == pytest.approx((1.6 + 1.5) / 2)
    assert m90["boxes"] == pytest.approx((4.8 + 4.5) / 2)
    assert m90["frames_vs_random"] == pytest.approx(1.55 / r90["frames"])
    assert m90["boxes_vs_random"] == pytest.approx(4.65 / r90["boxes"])
    m95 = saved.loc[("mi", 0.95)]
    assert m95["frames"] == pytest.approx((1.8 + 1.6875) / 2)
    assert m95["boxes"] == pytest.approx((5.4 + 5.0625) / 2)
    assert m95["seeds_reached"] == 2
    assert math.isnan(m95["frames_vs_random"])  # random never got there ...
    assert m95["frames_vs_random_below"] == pytest.approx(1.74375 / r95["frames_at_least"])  # ... so a bound
    assert m95["boxes_vs_random_below"] == pytest.approx(5.23125 / r95["boxes_at_least"])
    # Two seeds: no verdict, whatever the numbers say.
    assert rep.goal_verdict(rep.labels_saved(table)).startswith("No verdict is possible: 2 seeds per strategy")


def test_goal_met_needs_three_seeds_and_an_interval_above_zero(table):
    """The same saving, from 3 seeds: "Goal met" only with the paired interval above 0."""
    saved = rep.labels_saved(table)
    saved["seeds"] = 3
    above = pd.DataFrame([{"strategy": "mi", "metric": "f1@0.5", "ci_low": 0.01, "ci_high": 0.05}])
    met = rep.goal_verdict(saved, above)
    assert met.startswith("Goal met: the best uncertainty strategy, mi, reaches 95% of the full-pool")
    assert "so that is under 47% of random's need" in met
    assert met.endswith("Its AUBC difference to random is above zero (95 % CI [+0.010, +0.050]).")
    across = above.assign(ci_low=-0.01)
    not_met = rep.goal_verdict(saved, across)
    assert not_met.startswith("Goal not met: the best uncertainty strategy, mi,")
    assert "includes zero" in not_met
    assert rep.goal_verdict(saved).startswith("Goal not settled")  # no interval at all
    # With primaries named, only they compete: here mi is exploratory and "other" the one
    # primary, which has no row in the labels-saved table, so nothing reached the target.
    exploratory = pd.concat([above.assign(role="exploratory"),
                             pd.DataFrame([{"strategy": "other", "metric": "f1@0.5", "role": "primary"}])])
    assert rep.goal_verdict(saved, exploratory) == "Goal not measurable: no primary rule ran against 95% of " \
        "the full-pool test_urban f1@0.5."
    # A paired table with the seed t interval is read by it, not by the bootstrap's.
    seeded = above.assign(t_low=-0.002, t_high=0.06, role="primary")
    assert rep.goal_verdict(saved, seeded).endswith(
        "But its AUBC difference to random, seed t interval at the Holm-Bonferroni level [-0.002, +0.060], "
        "includes zero: the saving is not distinguishable from noise.")


def _curve(strategy: str, seed: int, f1: list[float], frames: list[int]) -> list[dict]:
    return [{"experiment": f"s-{strategy}-s{seed}", "strategy": strategy, "seed": seed, "round": r,
             "acquired_frames": x, "acquired_boxes": 2 * x, rep.TARGET_METRIC: v}
            for r, (v, x) in enumerate(zip(f1, frames))]


def test_labels_saved_round_zero_fallback_reference_and_goal():
    rows = (
        _curve("full", 0, [0.5, 1.0], [0, 100])
        + _curve("random", 0, [0.5, 0.7, 0.9, 1.0], [0, 10, 20, 30])
        + _curve("random", 1, [0.5, 0.6, 0.8, 1.0], [0, 10, 20, 30])  # seed 1: no full run
        + _curve("mi", 0, [0.96, 0.97], [0, 10])  # there before any pool label
        + _curve("mi", 1, [0.5, 1.0], [0, 10])
    )
    saved = rep.labels_saved(pd.DataFrame(rows), fractions=(0.95,)).set_index("strategy")
    # Threshold 0.95 for both seeds (seed 1 falls back to the mean reference, 1.0); on log
    # frames between 20 and 30: seed 0 t = 0.5, seed 1 t = 0.75.
    random = (20 * 1.5 ** 0.5 + 20 * 1.5 ** 0.75) / 2
    assert saved.loc["random", "frames"] == pytest.approx(random)
    assert saved.loc["random", "boxes"] == pytest.approx(2 * random)
    assert saved.loc["mi", "frames"] == pytest.approx((0 + 9) / 2)  # from 0 frames: linear
    assert saved.loc["mi", "frames_vs_random"] == pytest.approx(4.5 / random)
    verdict = rep.goal_verdict(saved.reset_index())
    assert verdict.startswith("No verdict is possible: 2 seeds per strategy, and a verdict needs at least 3")


def test_goal_undecided_when_random_falls_short_early():
    rows = (_curve("full", 0, [0.5, 1.0], [0, 100]) + _curve("random", 0, [0.5, 0.6], [0, 10])
            + _curve("mi", 0, [0.5, 1.0], [0, 10]))
    saved = rep.labels_saved(pd.DataFrame(rows), fractions=(0.95,)).set_index("strategy")
    assert saved.loc["mi", "frames"] == pytest.approx(9.0)  # t = 0.45 / 0.5
    assert saved.loc["mi", "frames_vs_random_below"] == pytest.approx(0.9)  # random needs > 10
    assert rep.goal_verdict(saved.reset_index().assign(seeds=3)).startswith("Goal undecided:")


def test_goal_missed_only_when_the_rules_ran_past_the_share_else_censored():
    """Random needs 20 x 1.5 ** 0.5 = 24.5 frames for 95 %, so the goal allows 12.2: a rule
    short of the target at 20 frames missed it; one stopped at 10 frames is censored."""
    base = _curve("full", 0, [0.5, 1.0], [0, 100]) + _curve("random", 0, [0.5, 0.7, 0.9, 1.0], [0, 10, 20, 30])
    far = rep.labels_saved(pd.DataFrame(base + _curve("mi", 0, [0.5, 0.6, 0.7], [0, 10, 20])), fractions=(0.95,))
    assert rep.goal_verdict(far.assign(seeds=3)) == (
        "Goal missed: no uncertainty strategy reached 95% of the full-pool test_urban f1@0.5 within the "
        "rounds run (to 20.0 acquired frames), though every one ran past 50% of random's 24.5 (12.2).")
    short = rep.labels_saved(pd.DataFrame(base + _curve("mi", 0, [0.5, 0.6], [0, 10])), fractions=(0.95,))
    assert rep.goal_verdict(short.assign(seeds=3)) == (
        "Goal not settled (censored): no uncertainty strategy reached 95% of the full-pool test_urban f1@0.5 "
        "within the rounds run (to 10.0 acquired frames), short of 50% of random's 24.5 (12.2): the frames "
        "the goal allows were never acquired.")
    # Random itself short of the target (lower bound 20): half of its need is unknown.
    unsure = _curve("full", 0, [0.5, 1.0], [0, 100]) + _curve("random", 0, [0.5, 0.7, 0.8], [0, 10, 20])
    unsure = rep.labels_saved(pd.DataFrame(unsure + _curve("mi", 0, [0.5, 0.6, 0.7], [0, 10, 20])),
                              fractions=(0.95,))
    assert rep.goal_verdict(unsure.assign(seeds=3)).startswith(
        "Goal not settled (censored): no uncertainty strategy reached 95% of the full-pool test_urban f1@0.5 "
        "within the rounds run (to 20.0 acquired frames); random's own need is censored too (more than 20.0: "
        "not every seed reached the target)")


def test_labels_saved_without_a_reference_reaches_nothing():
    table = pd.DataFrame(_curve("random", 0, [0.5, 0.9], [0, 10]) + _curve("mi", 0, [0.5, 0.9], [0, 10]))
    saved = rep.labels_saved(table)
    assert len(saved) == 4 and saved["frames"].isna().all() and (saved["seeds_reached"] == 0).all()
    assert rep.goal_verdict(saved.assign(seeds=3)) == (
        "Goal not measurable: the study has no evaluated full-pool reference run.")
    with pytest.raises(AlworkError, match="no metric 'test_urban ap'"):
        rep.labels_saved(table, target_metric="test_urban ap")


def test_curve_summary_means_and_bands_over_seeds(table):
    summary = rep.curve_summary(table, rep.TARGET_METRIC).set_index(["strategy", "round"])
    mi2 = summary.loc[("mi", 2)]
    assert (mi2["x"], mi2["seeds"]) == (4, 2)
    assert mi2["mean"] == pytest.approx(0.73)
    assert (mi2["min"], mi2["max"]) == (pytest.approx(0.64), pytest.approx(0.82))
    assert mi2["std"] == pytest.approx(np.std([0.82, 0.64], ddof=1))
    assert ("mi", 3) not in summary.index  # not evaluated yet
    boxes = rep.curve_summary(table, rep.TARGET_METRIC, "acquired_boxes").set_index(["strategy", "round"])
    assert boxes.loc[("random", 2), "x"] == 6 and boxes.loc[("mi", 1), "x"] == 6


def test_final_table_uses_the_last_round_all_seeds_evaluated(table):
    final = rep.final_table(table).set_index("strategy")
    assert final.loc["mi", "round"] == 2 and final.loc["full", "round"] == 1
    assert final.loc["mi", rep.TARGET_METRIC] == pytest.approx(0.73)
    assert final.loc["random", "acquired_frames"] == 4


# --- where the time went -------------------------------------------------------------------------


def test_stage_seconds_and_where_the_time_went(study_db, table):
    from alwork.study.tables import STAGES, stage_seconds, time_summary

    seconds = _read(study_db[0], stage_seconds, STUDY)
    assert len(seconds) == len(table)  # one row per round of the study
    own = seconds[seconds["experiment"] == f"{STUDY}-random-s{SEEDS[0]}"].set_index("round")
    assert own["train"].tolist() == [60.0, 120.0, 180.0] and own["score"].tolist() == [0.0, 30.0, 30.0]
    assert (own["label"] == 0).all() and (own["other"] == 0).all()
    times = time_summary(seconds).set_index("strategy")
    assert list(times.index) == ["random", "mi", "full", "all"]
    # random: 2 seeds x rounds 0..2 -> train 2 x 360 s, score 2 x 60 s, select 2 x 1.2 s,
    # evaluate 2 x 18 s, in minutes.
    rnd = times.loc["random"]
    assert (rnd["train"], rnd["score"], rnd["evaluate"]) == pytest.approx((12.0, 2.0, 0.6))
    assert rnd["total"] == pytest.approx(12.0 + 2.0 + 0.04 + 0.6)
    assert times.loc["all", "total"] == pytest.approx(times.loc[["random", "mi", "full"], "total"].sum())
    assert times.loc["all", "share"] == pytest.approx(1.0)
    assert rnd["share"] == pytest.approx(rnd["total"] / times.loc["all", "total"])
    assert set(STAGES) < set(times.columns)


# --- picks ----------------------------------------------------------------------------------------


def test_metric_names_are_the_evaluators():
    from alwork.eval.run import HEADLINE_METRICS
    from alwork.study import tables

    assert tables.METRIC_ORDER == tuple(HEADLINE_METRICS)


def test_sim_classes_match_the_simulator():
    from alwork.sim.classes import LABELED_CLASSES, VEHICLE_CLASSES
    from alwork.study import picks

    assert picks.LABELED_CLASSES == LABELED_CLASSES and picks.VEHICLE_CLASSES == VEHICLE_CLASSES


def test_picks_table_from_sim_gt(study_db):
    frames = _read(study_db[0], rep.acquired_frames, STUDY)
    assert len(frames) == 2 * (4 + 4 + 6) and (frames["round"] >= 1).all()
    # The study's frames were added without drives or scenarios: each its own drive.
    assert list(frames.columns[-2:]) == ["drive_id", "scenario"]
    assert frames["drive_id"].isna().all() and frames["scenario"].isna().all()
    objects = rep.sim_objects(frames)
    assert len(objects) == 2 * (6 + 8 + 12)
    picks = rep.picks_table(frames, objects).set_index("strategy")
    assert list(picks.index) == ["random", "mi", "full"]
    assert (picks.loc["random", "frames"], picks.loc["random", "boxes"]) == (8, 12)
    assert picks.loc["random", "boxes_per_frame"] == pytest.approx(1.5)
    assert picks.loc["mi", "boxes_per_frame"] == pytest.approx(2.0)
    assert picks.loc["random", "urban_share"] == pytest.approx(0.75)
    assert picks.loc["full", "urban_share"] == pytest.approx(5 / 6)
    # random's frames 0-3 hold Car, Van, Truck + Pedestrian, Pedestrian + Car.
    assert picks.loc["random", "Car share"] == pytest.approx(2 / 6)
    assert picks.loc["random", "Pedestrian share"] == pytest.approx(2 / 6)
    assert picks.loc["random", "vehicle distance mean"] == pytest.approx((10 + 20 + 30 + 41) / 4)
    assert picks.loc["random", "vehicle occlusion mean"] == pytest.approx(0.25 / 4)
    # mi's frames 4, 5, 0, 1: vehicles at 50, 51, 52, 60, 61, 10, 20 m.
    assert picks.loc["mi", "vehicle distance mean"] == pytest.approx(304 / 7)
    assert picks.loc["mi", "vehicles occluded >= 0.5"] == pytest.approx(1 / 7)
    assert "Cyclist share" not in picks.columns  # no cyclist was simulated


def test_sim_objects_skips_frames_without_sim_gt(tmp_path):
    frames = pd.DataFrame([{"experiment": "e", "strategy": "mi", "seed": 0, "round": 1,
                            "frame_key": "pool_urban/000001", "path": str(tmp_path),
                            "domain": "urban", "n_boxes": 2}])
    assert len(rep.sim_objects(frames)) == 0


# --- the report -----------------------------------------------------------------------------------

PNGS = ("curves_frames.png", "curves_boxes.png", "urban_f1.png", "forgetting.png", "picks.png")


def test_write_report_writes_tables_figures_and_markdown(study_db):
    engine, tmp = study_db
    out = tmp / "report"
    out.mkdir()
    pd.DataFrame({
        "split": ["test_highway"] * 3 + ["pool_urban"] * 3,
        "frame_key": [f"k{i}" for i in range(6)],
        "mi": [0.01, 0.02, 0.03, 0.10, 0.20, 0.30],
    }).to_csv(out / "mi_before.csv", index=False)
    config = "[study]\nname = \"st\"\nseeds = [0, 1]\n"
    path = rep.write_report(engine, STUDY, out, config_text=config)
    assert path == out / "report.md"

    rounds = pd.read_csv(out / "rounds.csv")
    assert len(rounds) == 17 and "test_urban f1@0.5" in rounds.columns
    times = pd.read_csv(out / "timings.csv")
    assert times["strategy"].tolist() == ["random", "mi", "full", "all"]
    assert "## Where the time went" in path.read_text()
    both = pd.read_csv(out / "labels_saved.csv")
    assert set(both["metric"]) == {"test_urban f1@0.5", "test_urban ap"}  # AP read beside the goal's F1
    saved = both[both["metric"] == "test_urban f1@0.5"].reset_index(drop=True)
    assert list(saved["strategy"]) == ["random", "random", "mi", "mi"]
    assert saved["frames"].iloc[2] == pytest.approx(1.55)
    assert len(pd.read_csv(out / "picks.csv")) == 3
    for name in (*PNGS, "mi_before.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name

    text = path.read_text()
    for name in (*PNGS, "mi_before.png"):
        assert f"]({name})" in text
    # Thresholds are 90 % / 95 % of the mean reference 0.70; random's needs on log frames
    # (test_labels_saved_interpolates_between_rounds): 3.26 frames / 4.51 boxes at 90 %.
    assert "| mi | test_urban f1@0.5 | 90% = 0.630 | 1.6 | 4.7 | 48% | 103% | 2/2 |" in text
    assert "| mi | test_urban f1@0.5 | 95% = 0.665 | 1.7 | 5.2 | < 47% | < 95% | 2/2 |" in text
    assert "| random | test_urban f1@0.5 | 95% = 0.665 | not reached (> 3.7) | not reached (> 5.5) | n/a | n/a | 1/2 |" in text
    assert "reach 90% and 95% of the full-pool `test_urban f1@0.5`" in text
    assert "On `test_urban ap` (AP (R40) at 3D IoU 0.5) the paired table has no interval" in text
    assert "No verdict is possible: 2 seeds per strategy" in text and "Goal met" not in text
    assert config.strip() in text
    assert "| numpy |" in text and "| torch |" in text and "| alwork |" in text
    assert "| pool_urban | 3 | 0.200 | 0.200 |" in text  # MI summary (count, mean, median)
    # Two rounds per run cannot fix a three-parameter curve: a note, no plan, no plan.csv.
    assert "no label budget plan: no run of the study has 3 evaluated rounds" in text
    assert "## Label budget plan" not in text and not (out / "plan.csv").exists()
    # Frame budgets: the per-box reading beside it, every rule exploratory, no bootstrap.
    boxes = pd.read_csv(out / "paired_boxes.csv")
    assert boxes[["strategy", "metric"]].values.tolist() == [["random", "f1@0.5"], ["mi", "f1@0.5"],
                                                             ["random", "f1@0.7"], ["mi", "f1@0.7"]]
    assert boxes["role"].tolist() == ["baseline", "exploratory"] * 2 and boxes["ci_low"].isna().all()
    assert "## Per acquired box (exploratory)" in text and "Per acquired box verdicts on urban `f1@0.5`:" in text
    on_ap = pd.read_csv(out / "paired_ap.csv")  # AP has no per-frame counts: paired on the rounds table
    assert on_ap["metric"].unique().tolist() == ["ap"] and "## AUBC on AP (exploratory)" in text


def test_a_report_reads_the_database_in_one_read_only_transaction(study_db):
    """Every table, the gates, the picks, the gallery and the page of one report come from
    one read-only transaction, so they are one snapshot even while a study commits rounds
    (a transaction per table could read two tables at two moments)."""
    from sqlalchemy import event

    from alwork.pool.db import READ_ONLY_OPTION

    engine, tmp = study_db
    begins: list[bool] = []

    def on_begin(conn) -> None:
        begins.append(conn.get_execution_options().get(READ_ONLY_OPTION, False))

    event.listen(engine, "begin", on_begin)
    try:
        rep.write_report(engine, STUDY, tmp / "one_snapshot", html=True, detect_top=0)
    finally:
        event.remove(engine, "begin", on_begin)
    assert begins == [True]
    assert (tmp / "one_snapshot" / "report.html").is_file() and (tmp / "one_snapshot" / "gate.csv").is_file()


def test_write_report_without_mi_before_notes_it_and_embeds_the_stored_config(study_db):
    engine, tmp = study_db
    out = tmp / "report2"
    path = rep.write_report(engine, STUDY, out)
    text = path.read_text()
    assert not (out / "mi_before.png").exists()
    assert "no mi_before.csv beside the report" in text
    assert '"strategy": "random"' in text  # the stored config of the first experiment
    for name in PNGS:
        assert (out / name).is_file()


def test_write_report_of_a_study_without_rounds(study_db):
    engine, tmp = study_db
    path = rep.write_report(engine, "st-extra", tmp / "report3")  # one experiment, never run
    assert list(pd.read_csv(tmp / "report3" / "rounds.csv").columns) == rep.BASE_COLUMNS
    text = path.read_text()
    assert "1 experiment: strategies mi; seeds 0." in text
    assert "no experiment of the study has started a round yet" in text
    assert not list((tmp / "report3").glob("*.png"))
    with pytest.raises(AlworkError, match="no experiments of study 'nope'"):
        rep.write_report(engine, "nope", tmp / "report4")
    assert not (tmp / "report4").exists()


def test_scenario_shares_and_distinct_drives_per_round_by_hand():
    from alwork.study.picks import drives_per_round, scenario_shares

    rows = [
        # strategy, seed, round, frame_key, drive_id, scenario
        ("mi", 0, 1, "p/1", "3", "queue"), ("mi", 0, 1, "p/2", "3", "queue"),
        ("mi", 0, 2, "p/3", "4", "urban_street"), ("mi", 1, 1, "p/1", "5", "queue"),
        ("mi", 1, 1, "p/7", None, "urban_street"),
        ("random", 0, 1, "p/8", "1", "urban_street"), ("random", 0, 1, "p/9", "2", "parking_lot"),
        ("full", 0, 1, "p/1", "3", "queue"), ("full", 0, 1, "p/8", "1", "urban_street"),
        ("full", 0, 1, "p/9", "2", "parking_lot"), ("full", 0, 1, "p/3", "4", "urban_street"),
    ]
    frames = pd.DataFrame(rows, columns=["strategy", "seed", "round", "frame_key", "drive_id", "scenario"])
    shares = scenario_shares(frames).set_index("strategy")
    assert list(shares.index) == ["random", "mi", "full"]
    assert shares.loc["mi"].to_dict() == {"parking_lot": 0.0, "queue": 0.6, "urban_street": 0.4}
    assert shares.loc["full"].to_dict() == {"parking_lot": 0.25, "queue": 0.25, "urban_street": 0.5}
    drives = drives_per_round(frames).set_index("strategy")
    # mi round 1: seed 0 picked 2 frames of drive 3 (1 drive), seed 1 one of drive 5 and one
    # without a drive (2 drives): mean 1.5; round 2 only seed 0 (1 drive).
    assert drives.loc["mi", "round 1"] == 1.5 and drives.loc["mi", "round 2"] == 1.0
    assert drives.loc["random", "round 1"] == 2.0
    assert math.isnan(drives.loc["random", "round 2"])
    iid = frames.assign(drive_id=None, scenario=None)
    assert scenario_shares(iid).empty and drives_per_round(iid).empty


# --- a study budgeted in boxes --------------------------------------------------------------------

# Boxes of urban pool frames 0..5 (800 in all): frames of very different sizes, so that an
# axis in frames and one in boxes disagree.
BOX_POOL = (40, 60, 200, 100, 150, 250)
# Per-test-frame counts (tp, fp, fn) of an F1 (2 tp / (2 tp + fp + fn)); both test frames
# of a round get the same counts, so the frame bootstrap cannot move a round's F1.
F1_COUNTS = {0.2: (1, 8, 0), 0.3: (3, 14, 0), 0.4: (1, 3, 0), 0.5: (1, 2, 0), 0.6: (3, 4, 0)}
# (F1 per round, round 0 first; pool frames acquired by rounds 1, 2, ...) per (strategy, seed).
# random: 0, 100, 300 boxes (0, 2, 3 frames); mi: 0, 200, 300 boxes (0, 1, 2 frames).
BOX_RUNS = {
    ("random", 0): ((0.2, 0.4, 0.5), ([0, 1], [2])),
    ("mi", 0): ((0.2, 0.3, 0.5), ([2], [3])),
    ("full", 0): ((0.2, 0.6), ([0, 1, 2, 3, 4, 5],)),
}


def _box_frames(root: Path) -> list[dict]:
    rows = [dict(key=f"labeled_highway/{100 + i:06d}", path=str(root), source="sim", domain="highway",
                 split="labeled", n_boxes=3) for i in range(2)]
    rows += [dict(key=f"pool_urban/{i:06d}", path=str(root), source="sim", domain="urban", split="pool",
                  n_boxes=n) for i, n in enumerate(BOX_POOL)]
    rows += [dict(key=f"test_urban/{300 + i:06d}", path=str(root), source="sim", domain="urban",
                  split="test_urban", n_boxes=2) for i in range(2)]
    return rows


def build_box_study(engine, root: Path, study: str, runs: dict, units: dict | None = None) -> None:
    """A study of ``runs`` (as :data:`BOX_RUNS`) on the :data:`BOX_POOL` frames: its AL
    rounds budgeted in boxes (``units`` overrides per run), the full-pool reference's one
    round in frames, as ``alwork study`` stores it. Rounds whose F1 is in
    :data:`F1_COUNTS` also store per-frame test counts (the paired AUBC's input)."""
    from alwork.pool.schema import FrameResult

    root.mkdir(parents=True, exist_ok=True)
    for (strategy, seed), (f1, picks) in runs.items():
        name = f"{study}-{strategy}-s{seed}"
        with transaction(engine) as session:
            exp_id = create_experiment(session, name, seed, {"seed": seed, "al": {"strategy": strategy}})
        with transaction(engine) as session:
            add_frames(session, name, _box_frames(root))
        unit = (units or {}).get((strategy, seed), "frames" if strategy == "full" else "boxes")
        with transaction(engine) as s:
            tests = s.execute(select(Frame.id).where(Frame.experiment_id == exp_id,
                                                     Frame.split == "test_urban")).scalars().all()
            for index, value in enumerate(f1):
                rnd = _round(s, exp_id, index, "initial" if index == 0 else strategy)
                if index:
                    rnd.budget_unit, rnd.budget = unit, 850 if unit == "boxes" else 20
                    _label(s, exp_id, rnd, [f"pool_urban/{i:06d}" for i in picks[index - 1]])
                else:
                    _label(s, exp_id, rnd, ["labeled_highway/000100", "labeled_highway/000101"])
                _metrics(s, rnd, value)
                if value in F1_COUNTS:
                    tp, fp, fn = F1_COUNTS[value]
                    s.add_all([FrameResult(round_id=rnd.id, frame_id=fid, iou=0.5, tp=tp, fp=fp, fn=fn)
                               for fid in tests])


@pytest.fixture(scope="module")
def box_db(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("boxes")
    engine = open_db(f"sqlite:///{tmp}/x.sqlite", create=True)
    build_box_study(engine, tmp / "data", "bx", BOX_RUNS)
    # The same runs, but mi budgeted in frames: no one axis.
    build_box_study(engine, tmp / "data", "mix", BOX_RUNS, units={("mi", 0): "frames"})
    yield engine, tmp
    engine.dispose()


def test_budget_axis_follows_the_al_rounds_not_the_reference_or_round_zero(box_db, table):
    from alwork.study.tables import budget_axis

    boxes = _read(box_db[0], rep.rounds_table, "bx")
    # The reference's round is stored in frames and round 0 has no unit: neither counts.
    assert set(boxes.loc[boxes["strategy"] == "full", "budget_unit"].dropna()) == {"frames"}
    assert boxes.loc[boxes["round"] == 0, "budget_unit"].isna().all()
    assert budget_axis(boxes) == "acquired_boxes"
    assert budget_axis(table) == "acquired_frames"  # the frame study of the tests above
    assert budget_axis(table[table["round"] == 0]) == "acquired_frames"  # nothing acquired yet
    assert budget_axis(table.drop(columns="budget_unit")) == "acquired_frames"  # a hand-built table


def test_a_study_mixing_frame_and_box_budgets_is_refused_with_one_error(box_db):
    from alwork.study.tables import budget_axis, frame_counts

    engine, tmp = box_db
    message = (r"the study's AL rounds mix budget units: 2 in boxes \(random\) and 2 in frames \(mi\); "
               "AUBC and the label plan need one budget axis")
    with pytest.raises(AlworkError, match=message):
        budget_axis(_read(engine, rep.rounds_table, "mix"))
    with pytest.raises(AlworkError, match=message):
        _read(engine, frame_counts, "mix")
    with pytest.raises(AlworkError, match=message):
        rep.write_report(engine, "mix", tmp / "mix_report")
    assert not (tmp / "mix_report").exists()  # refused before any file is written


def test_a_box_studys_aubc_is_over_acquired_boxes(box_db):
    from alwork.study.paired import curves, paired_aubc
    from alwork.study.tables import frame_counts

    engine, _ = box_db
    counts = _read(engine, frame_counts, "bx")
    runs = curves(counts[counts["strategy"] != "full"]).set_index(["strategy", "round"])
    assert runs.loc["random", "budget"].tolist() == [0, 100, 300]
    assert runs.loc["random", "f1"].tolist() == pytest.approx([0.2, 0.4, 0.5])
    # random: (0.3 x 100 + 0.45 x 200) / 300 = 0.4; mi: (0.25 x 200 + 0.4 x 100) / 300 = 0.3.
    paired = paired_aubc(counts[counts["strategy"] != "full"], n_boot=50).set_index("strategy")
    assert paired.loc["random", "aubc"] == pytest.approx(0.4)
    assert paired.loc["mi", "aubc"] == pytest.approx(0.3)
    assert paired.loc["mi", ["aubc_diff", "ci_low", "ci_high"]].tolist() == pytest.approx([-0.1] * 3)
    # Over frames the same points read otherwise: random (0.3 x 2 + 0.45 x 1) / 3 = 0.35,
    # mi (0.25 x 1 + 0.4 x 1) / 2 = 0.325.
    frames = _read(engine, frame_counts, "bx", axis="acquired_frames")
    by_frames = paired_aubc(frames[frames["strategy"] != "full"], n_boot=50).set_index("strategy")
    assert by_frames.loc[["random", "mi"], "aubc"].tolist() == pytest.approx([0.35, 0.325])


def test_a_box_studys_report_speaks_of_boxes(box_db):
    engine, tmp = box_db
    out = tmp / "bx_report"
    text = rep.write_report(engine, "bx", out).read_text()
    paired = pd.read_csv(out / "paired.csv")
    assert list(paired.columns) == ["strategy", "metric", "n_seeds", "aubc", "aubc_diff", "ci_low", "ci_high",
                                     "p_holm", "role", "baseline", "t_low", "t_high", "p_t", "p_signflip",
                                     "sd_diff", "mde"]
    assert paired["aubc"].tolist() == pytest.approx([0.4, 0.3])
    assert "AUBC is the area under a run's urban test F1 curve against acquired boxes" in text
    assert "over rounds 0 to 2 (0 to 300 acquired boxes), the rounds every run has finished" in text
    assert "The study budgets its rounds in **boxes**" in text
    assert "| round | boxes | random | mi |" in text  # the by-round table's x
    # The labels-saved table keeps both units: 90 % of the reference 0.6 = 0.54, which
    # neither run reaches (random's lower bound: its last round, 3 frames and 300 boxes).
    assert "| random | test_urban f1@0.5 | 90% = 0.540 | not reached (> 3.0) | not reached (> 300.0) | n/a | n/a | 0/1 |" in text
    # Its paired table is per box already: no second, per-box one.
    assert "Per acquired box" not in text and not (out / "paired_boxes.csv").exists()


def test_the_aubc_span_names_the_unit():
    counts = pd.DataFrame({"strategy": "random", "seed": 0, "round": [0, 1, 2], "budget": [0, 850, 1700],
                           "frame_key": "k", "tp": 1, "fp": 0, "fn": 0})
    assert rep.aubc_span(counts, "boxes") == (
        "rounds 0 to 2 (0 to 1,700 acquired boxes), the rounds every run has finished")
    assert rep.aubc_span(counts.assign(budget=[0, 20, 40])) == (
        "rounds 0 to 2 (0 to 40 acquired frames), the rounds every run has finished")


def test_the_goal_of_a_box_study_is_judged_in_boxes(table):
    """test_goal_met_needs_three_seeds_and_an_interval_above_zero's saving is met in
    frames (mi under 47 % of random's), but in boxes mi needs 5.23 of random's more than
    5.48: no settled saving."""
    saved = rep.labels_saved(table)
    saved["seeds"] = 3
    above = pd.DataFrame([{"strategy": "mi", "metric": "f1@0.5", "ci_low": 0.01, "ci_high": 0.05}])
    boxes = rep.goal_verdict(saved, above, unit="boxes")
    assert boxes.startswith("Goal undecided: the best uncertainty strategy, mi, reaches 95% of the full-pool "
                            "test_urban f1@0.5 with 5.2 acquired boxes; random did not get there")
    assert "(it needs more than 5.5), so the share is under 95%" in boxes
    with pytest.raises(AlworkError, match="goal unit"):
        rep.goal_verdict(saved, above, unit="points")
