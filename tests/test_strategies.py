"""Acquisition strategies on hand-worked examples, budgets, ties and determinism."""

from __future__ import annotations

import numpy as np
import pytest

from alwork.errors import AlworkError, ConfigError
from alwork.pool.strategies import (
    STRATEGIES,
    Budget,
    Candidates,
    average_ranks,
    fill_budget,
    kcenter_greedy,
    select,
)

FRAMES = Budget("frames", 3)


def _sel(name, cands, budget=FRAMES, seed=0, round_index=1, **options):
    return select(name, cands, budget, seed=seed, round_index=round_index, options=options)


def test_top_k_by_mi_breaks_ties_by_frame_id():
    # 11 and 13 tie at 0.5: the lower frame id goes first.
    cands = Candidates.build([13, 10, 11, 14, 12], [1] * 5, {"mi": [0.5, 0.1, 0.5, 0.2, 0.3]})
    sel = _sel("mi", cands)
    assert sel.frame_id.tolist() == [11, 13, 12]
    assert sel.score.tolist() == [0.5, 0.5, 0.3]


def test_each_single_score_strategy_ranks_by_its_own_column():
    ids = [1, 2, 3, 4]
    cols = {
        "se": [0.1, 0.4, 0.3, 0.2],
        "mi": [0.4, 0.3, 0.2, 0.1],
        "tv": [0.2, 0.1, 0.4, 0.3],
        "aleatoric": [0.3, 0.2, 0.1, 0.4],
        "softmax_entropy": [0.1, 0.2, 0.3, 0.4],
    }
    cands = Candidates.build(ids, [1] * 4, cols)
    expected = {"entropy": 2, "mi": 1, "tv": 3, "aleatoric": 4, "softmax_entropy": 4}
    for name, first in expected.items():
        assert _sel(name, cands, Budget("frames", 1)).frame_id.tolist() == [first], name


def test_rank_fusion_by_hand():
    # mi ranks [1,2,3,4,5]; tv ranks [3,1,5,2,4]; means [2,1.5,4,3,4.5] -> ids 1, 0, 3.
    cands = Candidates.build(
        [0, 1, 2, 3, 4], [1] * 5,
        {"mi": [0.9, 0.8, 0.7, 0.2, 0.1], "tv": [0.5, 0.9, 0.1, 0.8, 0.3]},
    )
    sel = _sel("mi_tv", cands)
    assert sel.frame_id.tolist() == [1, 0, 3]
    # Stored score (N - mean rank) / (N - 1): 1 for first on both, 0 for last on both.
    np.testing.assert_allclose(sel.frame_score, [(5 - 2) / 4, (5 - 1.5) / 4, 0.25, 0.5, 0.125])


def test_average_ranks_share_tied_places():
    np.testing.assert_array_equal(average_ranks([0.5, 0.5, 0.1, 0.9]), [2.5, 2.5, 4.0, 1.0])


def test_kcenter_greedy_picks_the_farthest_point_by_hand():
    # Labeled centre at the origin. Distances: 20->1, 21->5, 22->3, 23->sqrt(26): pick 23.
    # Then min distances 20->1, 21->1, 22->3: pick 22. Then 20 and 21 tie at exactly 1.
    cands = Candidates.build(
        [20, 21, 22, 23], [1] * 4, {},
        features=[[1, 0], [5, 0], [0, 3], [5, 1]],
        labeled_features=[[0, 0]],
    )
    sel = _sel("coreset", cands)
    assert sel.frame_id.tolist() == [23, 22, 20]
    np.testing.assert_allclose(sel.score, [np.sqrt(26), 3.0, 1.0])
    np.testing.assert_allclose(sel.frame_score, [1.0, 5.0, 3.0, np.sqrt(26)])


def test_kcenter_without_labeled_centres_starts_farthest_from_the_mean():
    pos, dist, initial = kcenter_greedy(
        np.array([[0.0], [1.0], [2.0], [10.0]]), None, np.ones(4, dtype=np.int64), Budget("frames", 2)
    )
    # Mean 3.25: 10 is farthest; then 0 is farthest from 10.
    assert pos.tolist() == [3, 0]
    assert np.isinf(initial).all()


def test_mi_diverse_chooses_among_the_top_mi_only():
    # Budget 1 frame, factor 2 -> candidates are the two highest MI (ids 1, 2); the far
    # point 3 (low MI) must not be chosen even though it is farthest from the centre.
    cands = Candidates.build(
        [0, 1, 2, 3], [1] * 4, {"mi": [0.1, 0.9, 0.8, 0.05]},
        features=[[0, 0], [1, 0], [4, 0], [100, 0]],
        labeled_features=[[0, 0]],
    )
    sel = _sel("mi_diverse", cands, Budget("frames", 1), candidate_factor=2)
    assert sel.frame_id.tolist() == [2]


def test_box_budget_greedy_skips_frames_that_do_not_fit():
    # Costs in rank order 3, 4, 2, 1 with 6 boxes: take 3, skip 4, take 2, take 1.
    assert fill_budget(iter([3, 4, 2, 1, 1]), Budget("boxes", 6)) == [0, 2, 3]
    cands = Candidates.build([1, 2, 3, 4], [3, 4, 2, 1], {"mi": [0.9, 0.8, 0.7, 0.6]})
    sel = _sel("mi", cands, Budget("boxes", 6))
    assert sel.frame_id.tolist() == [1, 3, 4]


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_box_budget_never_exceeded_and_filled_greedily(name):
    rng = np.random.default_rng(3)
    for trial in range(15):
        n = int(rng.integers(5, 40))
        cands = Candidates.build(
            rng.permutation(1000)[:n],
            rng.integers(0, 9, n),
            {c: rng.random(n) for c in ("se", "mi", "tv", "aleatoric", "softmax_entropy")},
            features=rng.normal(size=(n, 3)),
            labeled_features=rng.normal(size=(4, 3)),
        )
        budget = Budget("boxes", int(rng.integers(1, 30)))
        sel = _sel(name, cands, budget, seed=trial)
        spent = int(cands.n_boxes[sel.positions].sum())
        assert spent <= budget.amount
        assert len(set(sel.frame_id.tolist())) == len(sel.frame_id)
        if spent < budget.amount:
            # Greedy fill: nothing left out still fits.
            rest = np.setdiff1d(np.arange(n), sel.positions)
            if name not in ("mi_diverse",):  # mi_diverse only considers its top candidates
                assert np.all(cands.n_boxes[rest] > budget.amount - spent)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_selection_ignores_input_row_order(name):
    rng = np.random.default_rng(5)
    n = 30
    ids = np.arange(100, 100 + n)
    cols = {c: np.round(rng.random(n), 1) for c in ("se", "mi", "tv", "aleatoric", "softmax_entropy")}
    feats = np.round(rng.normal(size=(n, 2)))  # coarse values: ties in distance too
    lab = np.zeros((1, 2))
    a = Candidates.build(ids, ids % 4, cols, feats, lab)
    perm = rng.permutation(n)
    b = Candidates.build(ids[perm], (ids % 4)[perm], {k: v[perm] for k, v in cols.items()}, feats[perm], lab)
    budget = Budget("frames", 8)
    assert _sel(name, a, budget).frame_id.tolist() == _sel(name, b, budget).frame_id.tolist()


def test_all_equal_scores_pick_the_lowest_frame_ids():
    cands = Candidates.build([9, 4, 7, 1], [1] * 4, {"mi": [0.3] * 4})
    assert _sel("mi", cands, Budget("frames", 2)).frame_id.tolist() == [1, 4]


def test_random_is_seeded_by_experiment_seed_and_round():
    ids = np.arange(50)
    cands = Candidates.build(ids, np.ones(50))
    b = Budget("frames", 10)
    first = _sel("random", cands, b, seed=1, round_index=2).frame_id.tolist()
    assert _sel("random", cands, b, seed=1, round_index=2).frame_id.tolist() == first
    assert _sel("random", cands, b, seed=1, round_index=3).frame_id.tolist() != first
    assert _sel("random", cands, b, seed=2, round_index=2).frame_id.tolist() != first


def test_unknown_strategy_lists_the_known_ones():
    with pytest.raises(AlworkError, match=r"unknown strategy 'bald' \(known: random, entropy, mi, "):
        _sel("bald", Candidates.build([1], [1]))


def test_unknown_option_and_bad_budget_are_refused():
    cands = Candidates.build([1, 2], [1, 1], {"mi": [0.1, 0.2]})
    with pytest.raises(ConfigError, match="unknown option 'k'"):
        _sel("mi", cands, k=3)
    with pytest.raises(ConfigError, match="positive number of frames"):
        Budget("frames", 0)


def test_missing_scores_and_features_are_refused():
    cands = Candidates.build([1, 2], [1, 1], {"aleatoric": [np.nan, 0.2]})
    with pytest.raises(AlworkError, match="have no 'aleatoric' score"):
        _sel("aleatoric", cands)
    with pytest.raises(AlworkError, match="needs pooled backbone features"):
        _sel("coreset", cands)


def test_box_budget_with_unknown_box_counts_is_refused():
    cands = Candidates.build([1, 2], None, {"mi": [0.1, 0.2]})
    with pytest.raises(AlworkError, match="box budget needs each frame's box count"):
        _sel("mi", cands, Budget("boxes", 3))
