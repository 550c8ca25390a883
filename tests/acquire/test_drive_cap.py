"""The per-drive cap (``max_per_drive``, an option of every strategy): hand-worked fills,
the cap holding for every registered strategy under frame and box budgets, the capped
selection equal to the uncapped one when the cap cannot bind, and determinism."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from alwork.errors import AlworkError, ConfigError
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.acquire.kcenter import within_across_distance
from alwork.acquire.candidates import Candidates
from alwork.acquire.kcenter import kcenter_greedy
from alwork.acquire.ranking import drive_cap, fill_budget
from alwork.acquire.strategies import STRATEGIES, check_options, get_strategy, select
from alwork.acquire.budget import Budget
from alwork.seeding import numpy_rng


def _sel(name, cands, budget, **options):
    return select(name, cands, budget, seed=3, round_index=2, options=options)


# -- hand-worked -----------------------------------------------------------------------


def test_fill_budget_skips_frames_of_a_full_drive():
    # Rank order 0..5, drives 0 0 1 1 -1 -1 (-1: no drive, never capped).
    drives = [0, 0, 1, 1, -1, -1]
    frames = Budget("frames", 4)
    assert fill_budget(iter([1] * 6), frames, drives=drives, max_per_drive=1) == [0, 2, 4, 5]
    assert fill_budget(iter([1] * 6), frames, drives=drives, max_per_drive=2) == [0, 1, 2, 3]
    # No drives given: the cap has nothing to count, the fill is the plain one.
    assert fill_budget(iter([1] * 6), frames, max_per_drive=1) == [0, 1, 2, 3]
    # Boxes 6, costs 3 2 2 1 4 1: cap 1 takes 0 (3 left), skips 1, takes 2 (1 left),
    # skips 3 (drive 1 full), 4 does not fit, takes 5 (0 left).
    assert fill_budget(iter([3, 2, 2, 1, 4, 1]), Budget("boxes", 6), drives=drives,
                       max_per_drive=1) == [0, 2, 5]
    # A frame that does not fit does not count against its drive: 0 (cost 5) does not
    # fit a budget of 4, so drive 0 still has room for 1.
    assert fill_budget(iter([5, 2, 2]), Budget("boxes", 4), drives=[0, 0, 0],
                       max_per_drive=1) == [1]


def test_top_mi_with_a_cap_of_one_per_drive():
    # MI 0.9 .. 0.4 on ids 1..6; ids 1, 2 in drive 'a', 3, 4 in 'b', 5, 6 without a drive.
    cands = Candidates.build([1, 2, 3, 4, 5, 6], [2] * 6, {"mi": [0.9, 0.8, 0.7, 0.6, 0.5, 0.4]},
                             drive=["a", "a", "b", "b", None, None])
    assert _sel("mi", cands, Budget("frames", 3)).frame_id.tolist() == [1, 2, 3]
    assert _sel("mi", cands, Budget("frames", 3), max_per_drive=1).frame_id.tolist() == [1, 3, 5]
    assert _sel("mi", cands, Budget("boxes", 6), max_per_drive=1).frame_id.tolist() == [1, 3, 5]
    sel = _sel("mi", cands, Budget("frames", 4), max_per_drive=1)
    assert sel.frame_id.tolist() == [1, 3, 5, 6]
    np.testing.assert_allclose(sel.score, [0.9, 0.7, 0.5, 0.4])
    # The pool runs out of eligible frames before the budget: fewer frames, never more.
    two_drives = Candidates.build([1, 2, 3], [1] * 3, {"mi": [0.3, 0.2, 0.1]}, drive=["a", "a", "b"])
    assert _sel("mi", two_drives, Budget("frames", 3), max_per_drive=1).frame_id.tolist() == [1, 3]


def test_kcenter_drops_a_drive_that_has_its_share():
    # Points 1, 2, 10, 11 on a line, the labeled frame at 0. Farthest first: 11 (drive b);
    # then the distances to {0, 11} are 1, 2, 1: uncapped 2 comes next, but with one frame
    # per drive 2 and 10 (drive b too) are out and 1 (drive a) is left.
    x = np.array([[1.0], [2.0], [10.0], [11.0]])
    drives = np.array([0, 1, 1, 1])
    costs = np.ones(4, dtype=np.int64)
    pos, _, _ = kcenter_greedy(x, np.zeros((1, 1)), costs, Budget("frames", 2))
    assert pos.tolist() == [3, 1]
    pos, dist, _ = kcenter_greedy(x, np.zeros((1, 1)), costs, Budget("frames", 2), drives=drives,
                                  max_per_drive=1)
    assert pos.tolist() == [3, 0]
    np.testing.assert_allclose(dist, [11.0, 1.0])
    cands = Candidates.build([1, 2, 3, 4], [1] * 4, features=x, labeled_features=np.zeros((1, 1)),
                             drive=["a", "b", "b", "b"])
    assert _sel("coreset", cands, Budget("frames", 2), max_per_drive=1).frame_id.tolist() == [4, 1]


def test_drive_codes_do_not_depend_on_row_order():
    a = Candidates.build([3, 1, 2, 4], drive=["x", "y", "x", None])
    b = Candidates.build([4, 2, 1, 3], drive=[None, "x", "y", "x"])
    # Sorted by id: 1 y, 2 x, 3 x, 4 none -> codes by first appearance 0, 1, 1, -1.
    assert a.drive.tolist() == b.drive.tolist() == [0, 1, 1, -1]
    assert Candidates.build([1, 2]).drive is None
    with pytest.raises(ValueError, match="drive has 1 values for 2 frames"):
        Candidates.build([1, 2], drive=["a"])


def test_max_per_drive_is_an_option_of_every_strategy_and_must_be_a_positive_integer():
    assert drive_cap({}) is None and drive_cap({"max_per_drive": 2}) == 2
    for strategy in STRATEGIES.values():
        check_options(strategy, {"max_per_drive": 1})
        for bad in (0, -1, True, 1.5, "2"):
            with pytest.raises(ConfigError, match=rf"strategy '{strategy.name}': max_per_drive must "
                                                  rf"be an integer >= 1, got {bad!r}"):
                check_options(strategy, {"max_per_drive": bad})


# -- every strategy --------------------------------------------------------------------


def _pool(n: int = 48, n_drives: int = 6) -> Candidates:
    """Scores, features and box counts from fixed streams; frames in drives of 8 (ids
    0..n-1, drive = id // 8) except every fifth frame, which has no drive."""
    rng = numpy_rng(11, "test", "drive_cap")
    ids = np.arange(n)
    cols = {c: rng.random(n) for c in SCORE_COLUMNS}
    cols["n_detections"] = ((ids * 7) % 5).astype(float)  # for the count rule
    drive = [None if i % 5 == 4 else f"d{i * n_drives // n}" for i in ids]
    return Candidates.build(ids, 1 + ids % 4, cols, rng.normal(size=(n, 3)), rng.normal(size=(2, 3)),
                            drive=drive)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize("budget", [Budget("frames", 12), Budget("boxes", 25)], ids=str)
def test_the_cap_holds_for_every_strategy(name, budget):
    cands = _pool()
    drive_of = dict(zip(cands.frame_id.tolist(), cands.drive.tolist()))
    for cap in (1, 2):
        sel = _sel(name, cands, budget, max_per_drive=cap)
        per_drive = Counter(drive_of[f] for f in sel.frame_id.tolist() if drive_of[f] >= 0)
        assert per_drive and max(per_drive.values()) <= cap
        assert len(set(sel.frame_id.tolist())) == len(sel.frame_id)
        if budget.unit == "boxes":
            assert cands.n_boxes[sel.positions].sum() <= budget.amount
        else:
            assert len(sel.frame_id) <= budget.amount
    uncapped = _sel(name, cands, budget)
    uncapped_drives = Counter(drive_of[f] for f in uncapped.frame_id.tolist() if drive_of[f] >= 0)
    if name not in ("random_drive", "hybrid"):  # those spread over drives by themselves
        assert max(uncapped_drives.values()) > 1  # so cap 1 above did bind


@pytest.mark.parametrize("name", sorted(STRATEGIES))
@pytest.mark.parametrize("budget", [Budget("frames", 12), Budget("boxes", 25)], ids=str)
def test_a_cap_that_cannot_bind_changes_nothing_and_selection_is_deterministic(name, budget):
    cands = _pool()
    plain = _sel(name, cands, budget)
    for sel in (_sel(name, cands, budget, max_per_drive=1000), _sel(name, cands, budget, max_per_drive=8)):
        np.testing.assert_array_equal(sel.frame_id, plain.frame_id)
        np.testing.assert_array_equal(sel.score, plain.score)
        np.testing.assert_array_equal(sel.frame_score, plain.frame_score)
    # Same inputs in another row order, same capped selection, bit for bit.
    perm = numpy_rng(5, "test", "perm").permutation(len(cands))
    drive = [None if d < 0 else int(d) for d in cands.drive]
    shuffled = Candidates.build(cands.frame_id[perm], cands.n_boxes[perm],
                                {k: v[perm] for k, v in cands.scores.items()}, cands.features[perm],
                                cands.labeled_features, drive=[drive[i] for i in perm])
    a = _sel(name, cands, budget, max_per_drive=2)
    b = _sel(name, shuffled, budget, max_per_drive=2)
    np.testing.assert_array_equal(a.frame_id, b.frame_id)
    np.testing.assert_array_equal(a.score, b.score)


# -- the round engine --------------------------------------------------------------------


def _ranked_keys(db_url: str, experiment: str, round_index: int) -> list[tuple[str, str | None]]:
    from sqlalchemy import create_engine, text

    engine = create_engine(db_url)
    try:
        with engine.connect() as con:
            return [tuple(r) for r in con.execute(text(
                "SELECT f.key, f.drive_id FROM queries x JOIN frames f ON f.id = x.frame_id "
                "JOIN rounds r ON r.id = x.round_id JOIN experiments e ON e.id = r.experiment_id "
                "WHERE e.name = :e AND r.round_index = :i ORDER BY x.rank"), {"e": experiment, "i": round_index})]
    finally:
        engine.dispose()


@pytest.mark.parametrize("budget", [Budget("frames", 6), Budget("boxes", 12)], ids=str)
def test_rounds_honour_the_cap_on_the_sql_strategies_too(tmp_path, budget):
    from alwork.pool import RoundPlan, add_frames, create_experiment, open_db, run_round, transaction

    from pool_driver import DeterministicBackend, frame_rows

    url = f"sqlite:///{tmp_path}/d.sqlite"
    engine = open_db(url, create=True)
    rows = frame_rows()
    for r in rows:  # pool keys 8..67 in three drives of 20 frames, d0 d1 d2 by key mod 3
        if r["split"] == "pool":
            r["drive_id"] = f"d{int(r['key']) % 3}"
    try:
        for name in ("capped", "plain"):
            with transaction(engine) as session:
                create_experiment(session, name, 7, {"test": True})
            with transaction(engine) as session:
                add_frames(session, name, rows)
            backend = DeterministicBackend(tmp_path / name)
            run_round(engine, name, backend)
            options = {"max_per_drive": 2} if name == "capped" else {}
            run_round(engine, name, backend, RoundPlan("mi", budget, strategy_options=options))
    finally:
        engine.dispose()

    # By hand: round 1 ranks the pool by the backend's MI of round 0's model,
    # ((7919 k) mod 1009) / 1009 / 2, ties by key; cap 2 skips a drive with 2 taken.
    pool = [(int(r["key"]), r["n_boxes"]) for r in rows if r["split"] == "pool"]
    ranked = sorted(pool, key=lambda kb: (-((kb[0] * 7919) % 1009), kb[0]))

    def fill(cap: int | None) -> list[str]:
        taken, out, left = Counter(), [], budget.amount
        for k, nb in ranked:
            if cap is not None and taken[k % 3] >= cap:
                continue
            cost = 1 if budget.unit == "frames" else nb
            if cost <= left:
                out.append(f"{k:06d}")
                taken[k % 3] += 1
                left -= cost
            if left == 0:
                break
        return out

    capped, plain = _ranked_keys(url, "capped", 1), _ranked_keys(url, "plain", 1)
    assert [k for k, _ in capped] == fill(2)
    assert [k for k, _ in plain] == fill(None)  # the SQL top-k, unchanged
    assert max(Counter(d for _, d in capped).values()) <= 2
    assert max(Counter(d for _, d in plain).values()) > 2  # the cap did bind


def test_the_command_line_cap_joins_the_config_strategy_options():
    from dataclasses import replace

    from alwork.commands.pool import _plan
    from alwork.config.settings import Settings

    s = Settings()
    s = replace(s, al=replace(s.al, strategy="mi_diverse", strategy_options={"candidate_factor": 4}))
    assert _plan(None, 5, None, 2, s).strategy_options == {"candidate_factor": 4, "max_per_drive": 2}
    assert _plan(None, 5, None).strategy_options is None  # nothing typed: the config's, later


def test_within_and_across_drive_distance_by_hand():
    # Pairs: (0, 1) same drive, distance 1; (0, 3) and (1, 3) across, distances 3 and 2.
    x = np.array([[0.0], [1.0], [3.0]])
    within, across = within_across_distance(x, np.array([7, 7, 9]))
    assert within == 1.0 and across == 2.5
    # One drive only: no pair across, said as NaN rather than a made-up 0.
    within, across = within_across_distance(x, np.array([1, 1, 1]))
    assert within == pytest.approx(2.0) and np.isnan(across)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_a_capped_name_selects_as_the_strategy_with_the_option(name):
    cands = _pool()
    budget = Budget("frames", 12)
    capped = _sel(f"{name}_cap2", cands, budget)
    with_option = _sel(name, cands, budget, max_per_drive=2)
    assert capped.frame_id.tolist() == with_option.frame_id.tolist()
    np.testing.assert_array_equal(capped.frame_score, with_option.frame_score)
    assert get_strategy(f"{name}_cap2").column is None  # never the uncapped SQL path
    # Its own cap given again is harmless; another cap contradicts the name.
    assert _sel(f"{name}_cap2", cands, budget, max_per_drive=2).frame_id.tolist() == \
        capped.frame_id.tolist()
    with pytest.raises(ConfigError, match=rf"strategy '{name}_cap2' caps drives at 2"):
        _sel(f"{name}_cap2", cands, budget, max_per_drive=3)


def test_a_capped_name_needs_a_known_strategy_and_a_positive_cap():
    for bad in ("bogus_cap2", "mi_cap0", "mi_cap", "mi_cap-1"):
        with pytest.raises(AlworkError, match=rf"unknown strategy '{bad}'"):
            get_strategy(bad)
    assert get_strategy("mi_diverse_cap3").options == ("candidate_factor",)
    assert get_strategy("mi_cap1").needs == ("mi",)
