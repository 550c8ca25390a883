"""Candidate subsampling (``[al] candidates``): a round scores a seeded random subset of
the pool, stored as the round's scores, and selects only from it; 0 scores every frame."""

from __future__ import annotations

import numpy as np
import pytest

from alwork.acquire.candidates import candidate_count, draw_candidates
from alwork.errors import ConfigError
from alwork.pool import Budget, RoundPlan, open_db, run_round
from alwork.config.settings import ALSettings
from alwork.acquire.strategies import check_options, get_strategy

from plain_sql import q
from pool_driver import DeterministicBackend, make_experiment

SEED = 7


def test_draw_is_a_seeded_subset_of_the_pool_and_zero_is_all():
    ids = np.arange(100, 160)
    a = draw_candidates(ids, 10, seed=3, round_index=1)
    assert a.size == 10 and set(a) <= set(ids) and np.all(np.diff(a) > 0)
    # The same seed and round draw the same frames, whatever the input order.
    np.testing.assert_array_equal(a, draw_candidates(ids[::-1], 10, seed=3, round_index=1))
    assert not np.array_equal(a, draw_candidates(ids, 10, seed=3, round_index=2))
    assert not np.array_equal(a, draw_candidates(ids, 10, seed=4, round_index=1))
    np.testing.assert_array_equal(draw_candidates(ids, 0, 3, 1), ids)
    np.testing.assert_array_equal(draw_candidates(ids, 60, 3, 1), ids)  # N >= pool: all
    np.testing.assert_array_equal(draw_candidates(ids, 99, 3, 1), ids)


def test_candidates_option_is_checked_and_settings_store_it_with_the_round():
    assert candidate_count({}) == 0 and candidate_count({"candidates": 40}) == 40
    for bad in (-1, 2.5, True, "10"):
        with pytest.raises(ConfigError, match="candidates"):
            check_options(get_strategy("mi"), {"candidates": bad})
    assert ALSettings(candidates=0).round_options() == {}
    assert ALSettings(candidates=50, strategy_options={"max_per_drive": 2}).round_options() == {
        "max_per_drive": 2, "candidates": 50}
    with pytest.raises(ConfigError, match="cannot fill a batch"):
        ALSettings(candidates=5, batch_frames=10)
    with pytest.raises(ConfigError, match="not both"):
        ALSettings(candidates=50, strategy_options={"candidates": 40})


def _round_scores(db: str, round_index: int) -> list[int]:
    return [r[0] for r in q(db, "SELECT s.frame_id FROM scores s JOIN rounds r ON r.id = s.round_id "
                                "WHERE r.round_index = ? ORDER BY s.frame_id", round_index)]


def _acquired(db: str, round_index: int) -> list[int]:
    return [r[0] for r in q(db, "SELECT a.frame_id FROM acquisitions a JOIN rounds r ON r.id = a.round_id "
                                "WHERE r.round_index = ? ORDER BY a.rank", round_index)]


@pytest.mark.parametrize("strategy", ["mi", "coreset"])
def test_a_round_scores_only_its_candidates_and_selects_among_them(tmp_path, strategy):
    runs = {}
    for name in ("a", "b")[: 2 if strategy == "mi" else 1]:
        url = f"sqlite:///{tmp_path / name}.db"
        make_experiment(url, "e", tmp_path / f"work_{name}", seed=SEED)
        engine = open_db(url)
        pool = [r[0] for r in q(url, "SELECT id FROM frames WHERE split = 'pool' ORDER BY id")]
        backend = DeterministicBackend(tmp_path / f"work_{name}")
        plan = RoundPlan(strategy, Budget("frames", 4), strategy_options={"candidates": 12})
        run_round(engine, "e", backend, plan)
        engine.dispose()
        scored = _round_scores(url, 1)
        runs[name] = (scored, _acquired(url, 1))
        # The round's scores are its candidates: the seeded subset, and nothing else scored.
        assert scored == draw_candidates(pool, 12, SEED, 1).tolist()
        assert sum(n for stage, n in backend.calls if stage == "score") == 12 + (
            8 if strategy == "coreset" else 0)  # + the labeled frames' features
        assert len(runs[name][1]) == 4 and set(runs[name][1]) <= set(scored)
        stored = q(url, "SELECT strategy_options FROM rounds WHERE round_index = 1")[0][0]
        assert "candidates" in str(stored)
    if "b" in runs:
        assert runs["a"] == runs["b"]  # same seed: same candidates, same selection


def test_zero_candidates_scores_the_whole_pool_as_before(tmp_path):
    picks = []
    for name, options in (("all", {}), ("zero", {"candidates": 0})):
        url = f"sqlite:///{tmp_path / name}.db"
        make_experiment(url, "e", tmp_path / f"work_{name}", seed=SEED)
        engine = open_db(url)
        run_round(engine, "e", DeterministicBackend(tmp_path / f"work_{name}"),
                  RoundPlan("mi", Budget("frames", 4), strategy_options=options))
        engine.dispose()
        assert len(_round_scores(url, 1)) == 60  # every frame of the pool (pool_driver's 60)
        picks.append(_acquired(url, 1))
    assert picks[0] == picks[1]
