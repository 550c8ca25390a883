"""Acquisition strategies on hand-worked examples, budgets, ties and determinism."""

from __future__ import annotations

import numpy as np
import pytest

from alwork.errors import AlworkError, ConfigError
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.acquire.candidates import Candidates
from alwork.acquire.kcenter import _sq_dist_to_rows, kcenter_greedy
from alwork.acquire.ranking import fill_budget, rank_order
from alwork.acquire.strategies import STRATEGIES, Strategy, check_options, select
from alwork.ranks import average_ranks
from alwork.acquire.budget import Budget
from alwork.seeding import numpy_rng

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
            {**{c: rng.random(n) for c in SCORE_COLUMNS},
             "n_detections": np.arange(n) % 3},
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
            if name not in ("mi_diverse", "hybrid", "hybrid_kcenter"):  # they fill from a shortlist
                assert np.all(cands.n_boxes[rest] > budget.amount - spent)


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_selection_ignores_input_row_order(name):
    rng = np.random.default_rng(5)
    n = 30
    ids = np.arange(100, 100 + n)
    cols = {c: np.round(rng.random(n), 1) for c in SCORE_COLUMNS}
    cols["n_detections"] = (ids % 3).astype(float)  # ties in the count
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
    with pytest.raises(AlworkError, match=r"unknown strategy 'bald' \(known: random, random_aa, entropy, mi, "):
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
    """The message says why and what to do instead (a frame budget, --batch)."""
    cands = Candidates.build([1, 2], None, {"mi": [0.1, 0.2]})
    with pytest.raises(AlworkError) as err:
        _sel("mi", cands, Budget("boxes", 3))
    assert str(err.value) == (
        "a box budget needs each frame's box count, and some pool frames have none "
        "(labels from people?); use a frame budget (--batch)"
    )


# --- budgets and candidate tables ---------------------------------------------------


def test_budget_accepts_only_positive_integers_and_prints_plainly():
    assert str(Budget("boxes", np.int64(5))) == "5 boxes"
    for amount in (True, 2.5, 0, -1):
        with pytest.raises(ConfigError, match=f"positive number of frames, got {amount!r}"):
            Budget("frames", amount)
    with pytest.raises(ConfigError, match="'frames', 'boxes' or 'seconds', got 'pages'"):
        Budget("pages", 3)


def test_candidates_build_flattens_sorts_and_converts_types():
    """Columns as they come from a database or DataFrame ([N, 1], int32, float32) become
    the documented flat int64 / float64 arrays, all reordered by frame id."""
    cands = Candidates.build(
        np.array([[3], [1], [2]], dtype=np.int32),
        np.array([[0], [2], [1]], dtype=np.int32),
        {"mi": np.array([[0.75], [0.25], [0.5]], dtype=np.float32)},
        features=np.array([[3, 0], [1, 0], [2, 0]]),
        labeled_features=np.array([[0, 0]]),
    )
    assert cands.frame_id.dtype == np.int64 and cands.frame_id.tolist() == [1, 2, 3]
    assert cands.n_boxes.dtype == np.int64 and cands.n_boxes.tolist() == [2, 1, 0]
    assert cands.scores["mi"].dtype == np.float64 and cands.scores["mi"].tolist() == [0.25, 0.5, 0.75]
    assert cands.features.dtype == np.float64 and cands.features[:, 0].tolist() == [1.0, 2.0, 3.0]
    assert cands.labeled_features.dtype == np.float64
    unknown = Candidates.build([7, 5])
    assert unknown.n_boxes.dtype == np.int64 and unknown.n_boxes.tolist() == [-1, -1]
    assert unknown.features is None and unknown.labeled_features is None


def test_candidates_build_accepts_an_empty_labeled_set_of_any_width():
    """Round 0 may store the labeled set as [0, D'] (nothing labeled yet), and a labeled
    set needs no pool features to be stored."""
    cands = Candidates.build([1, 2], features=[[0.0, 0.0], [1.0, 0.0]], labeled_features=np.zeros((0, 5)))
    assert cands.labeled_features.shape == (0, 5)
    assert Candidates.build([1], labeled_features=[[0.0, 0.0]]).labeled_features.shape == (1, 2)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(frame_id=[4, 2, 4]), r"^candidate frame ids repeat$"),
        (dict(frame_id=[1, 2], scores={"mi": [0.5]}), r"score column 'mi' has 1 values for 2 frames"),
        (dict(frame_id=[1, 2], features=np.zeros((3, 2))), r"features must be \[2, D\], got \(3, 2\)"),
        (dict(frame_id=[1, 2], features=[0.1, 0.2]), r"features must be \[2, D\], got \(2,\)"),
        (dict(frame_id=[1, 2], features=np.zeros((2, 2)), labeled_features=np.zeros((1, 3))),
         r"labeled features must be \[M, D\], got \(1, 3\)"),
        (dict(frame_id=[1, 2], features=np.zeros((2, 2)), labeled_features=[0.0, 0.0]),
         r"labeled features must be \[M, D\], got \(2,\)"),
    ],
)
def test_candidates_build_rejects_malformed_tables(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Candidates.build(**kwargs)


def test_missing_score_column_is_named():
    with pytest.raises(AlworkError, match="no 'tv' scores for this round's pool"):
        _sel("tv", Candidates.build([1, 2], [1, 1], {"mi": [0.1, 0.2]}))


# --- ranking and budget filling -------------------------------------------------------


def test_unsigned_scores_rank_descending_without_wrapping():
    """Negating a uint array wraps around; integer scores (counts) must still rank high first."""
    counts = np.array([1, 3, 0, 3], dtype=np.uint8)  # -0 == 0 would put the 0 first
    assert rank_order(counts, np.array([10, 11, 12, 13])).tolist() == [1, 3, 0, 2]
    assert average_ranks(counts).tolist() == [3.0, 1.5, 4.0, 1.5]


class _Counting:
    """An iterator of costs that records how many were read (costs may be a lazy DB cursor)."""

    def __init__(self, costs):
        self.costs, self.read = list(costs), 0

    def __iter__(self):
        for c in self.costs:
            self.read += 1
            yield c


def test_frame_budget_takes_the_first_frames_whatever_their_box_counts():
    costs = _Counting([5, -1, 7, 1])
    assert fill_budget(iter(costs), Budget("frames", 2)) == [0, 1]
    assert costs.read == 2


def test_box_budget_stops_reading_once_spent_or_below_the_smallest_cost():
    spent = _Counting([2, 2, 1, 1])
    assert fill_budget(iter(spent), Budget("boxes", 4)) == [0, 1]
    assert spent.read == 2
    # 1 box left and every remaining frame has >= 2: stop instead of scanning the pool
    short = _Counting([3, 2, 2])
    assert fill_budget(iter(short), Budget("boxes", 4), min_cost=2) == [0]
    assert short.read == 1
    # exactly min_cost left still fits a frame of that cost
    assert fill_budget(iter([5, 2]), Budget("boxes", 2), min_cost=2) == [1]


def test_blocked_distances_equal_brute_force_for_any_block_size():
    """The pool is processed in memory blocks; the result must not depend on their size."""
    rng = np.random.default_rng(7)
    x, rows = rng.normal(size=(7, 3)), rng.normal(size=(11, 3))
    brute = ((x[:, None, :] - rows[None, :, :]) ** 2).sum(-1).min(1)
    for block in (1, 30, 588, 64 << 20):  # 1-row blocks, 3-row blocks, one block
        np.testing.assert_allclose(_sq_dist_to_rows(x, rows, block_bytes=block), brute, rtol=1e-12)
    assert np.isinf(_sq_dist_to_rows(x, rows[:0])).all()
    assert _sq_dist_to_rows(x[:0], rows).shape == (0,)


# --- k-center ---------------------------------------------------------------------------


def test_kcenter_without_centres_in_two_dimensions_by_hand():
    # Mean (1.75, -0.5); squared distances to it 27.8, 20.8, 13.8, 17.3: first pick p0.
    # Then the farthest from p0 alone (not from the mean too): p1 85, p2 17, p3 89 -> p3.
    x = np.array([[-1.0, 4.0], [1.0, -5.0], [3.0, 3.0], [4.0, -4.0]])
    pos, dist, initial = kcenter_greedy(x, None, np.ones(4, dtype=np.int64), Budget("frames", 2))
    assert pos.tolist() == [0, 3]
    assert dist[0] == np.inf and dist[1] == pytest.approx(np.sqrt(89))
    assert np.isinf(initial).all()


def test_kcenter_distances_are_to_the_labeled_centres_not_from_the_origin():
    # Centre (4, 0): distances 4, 1, 3 (not 0, 5, 1 from the origin).
    cands = Candidates.build([1, 2, 3], [1] * 3, {}, features=[[0, 0], [5, 0], [4, 3]],
                             labeled_features=[[4, 0]])
    sel = _sel("coreset", cands, Budget("frames", 1))
    assert sel.frame_id.tolist() == [1]
    np.testing.assert_allclose(sel.frame_score, [4.0, 1.0, 3.0])
    one = _sel("coreset", Candidates.build([9], [1], {}, features=[[1, 0]], labeled_features=[[4, 0]]))
    assert one.frame_id.tolist() == [9] and one.score.tolist() == [3.0]


def test_coreset_frame_budget_ignores_box_counts():
    cands = Candidates.build([1, 2, 3], [5, 5, 5], {}, features=[[0.0], [1.0], [3.0]],
                             labeled_features=[[0.0]])
    assert _sel("coreset", cands, Budget("frames", 2)).frame_id.tolist() == [3, 2]


def test_coreset_box_budget_takes_zero_box_frames_and_refuses_unknown_counts():
    feats, lab = [[1.0], [2.0], [3.0]], [[0.0]]
    free = Candidates.build([1, 2, 3], [0, 1, 0], {}, features=feats, labeled_features=lab)
    assert sorted(_sel("coreset", free, Budget("boxes", 1)).frame_id.tolist()) == [1, 2, 3]
    unknown = Candidates.build([1, 2, 3], [1, -1, 1], {}, features=feats, labeled_features=lab)
    with pytest.raises(AlworkError, match="box budget needs each frame's box count"):
        _sel("coreset", unknown, Budget("boxes", 2))


def test_coreset_on_an_empty_pool_selects_nothing():
    cands = Candidates.build([], [], {}, features=np.zeros((0, 2)), labeled_features=np.zeros((1, 2)))
    sel = _sel("coreset", cands)
    assert sel.positions.dtype == np.int64 and sel.frame_id.tolist() == []


def test_feature_strategies_name_themselves_when_features_are_missing_or_bad():
    plain = Candidates.build([1, 2], [1, 1], {"mi": [0.1, 0.2]})
    for name in ("coreset", "mi_diverse"):
        with pytest.raises(AlworkError) as err:
            _sel(name, plain)
        assert str(err.value) == (
            f"strategy {name!r} needs pooled backbone features, and the model stored none this round"
        )
    nan = Candidates.build([1, 2], [1, 1], {"mi": [0.1, 0.2]}, features=[[0.0], [np.nan]])
    with pytest.raises(AlworkError, match="strategy 'coreset': some pool features are not finite"):
        _sel("coreset", nan)


# --- stored scores of the other strategies ------------------------------------------


def test_column_strategy_stores_the_column_as_frame_score():
    cands = Candidates.build([2, 1], [1, 1], {"tv": [0.5, 0.25]})
    sel = _sel("tv", cands, Budget("frames", 1))
    assert sel.frame_score.tolist() == [0.25, 0.5]  # in frame-id order
    assert sel.frame_id.tolist() == [2] and sel.score.tolist() == [0.5]


def test_random_uses_the_documented_seed_stream():
    """Reproducible across releases: the keys are numpy_rng(seed, 'select', round)."""
    cands = Candidates.build(np.arange(20), np.ones(20))
    keys = numpy_rng(4, "select", 3).random(20)
    sel = _sel("random", cands, Budget("frames", 5), seed=4, round_index=3)
    assert sel.frame_id.tolist() == np.argsort(-keys)[:5].tolist()
    np.testing.assert_array_equal(sel.frame_score, keys)


def test_rank_fusion_with_one_or_two_candidates():
    one = _sel("mi_tv", Candidates.build([5], [1], {"mi": [0.3], "tv": [0.2]}))
    assert one.frame_id.tolist() == [5] and one.score.tolist() == [1.0]
    two = _sel("mi_tv", Candidates.build([5, 6], [1, 1], {"mi": [0.1, 0.3], "tv": [0.2, 0.4]}))
    assert two.frame_id.tolist() == [6, 5]
    assert two.score.tolist() == [1.0, 0.0] and two.frame_score.tolist() == [0.0, 1.0]


# mi_diverse: MI ranks ids 0..4 in order; id 3 (4th by MI) is by far the most distant.
DIVERSE = Candidates.build(
    [0, 1, 2, 3, 4], [1] * 5, {"mi": [0.9, 0.8, 0.7, 0.6, 0.5]},
    features=[[1.0], [2.0], [3.0], [50.0], [60.0]], labeled_features=[[0.0]],
)


def test_mi_diverse_candidate_factor_default_and_bounds():
    one = Budget("frames", 1)
    assert _sel("mi_diverse", DIVERSE, one).frame_id.tolist() == [2]  # default 3: ids 0-2
    assert _sel("mi_diverse", DIVERSE, one, candidate_factor=4).frame_id.tolist() == [3]
    assert _sel("mi_diverse", DIVERSE, one, candidate_factor=1).frame_id.tolist() == [0]
    for bad in ("2", True, 0.5):
        with pytest.raises(ConfigError, match=f"candidate_factor must be a number >= 1, got {bad!r}"):
            _sel("mi_diverse", DIVERSE, one, candidate_factor=bad)


def test_mi_diverse_candidates_scale_with_the_batch_and_scores_are_stored():
    # batch 2, factor 2: k-center over the top 4 by MI (ids 0-3), from the centre at 0
    sel = _sel("mi_diverse", DIVERSE, Budget("frames", 2), candidate_factor=2)
    assert sel.frame_id.tolist() == [3, 2]
    np.testing.assert_allclose(sel.score, [50.0, 3.0])  # distance to the nearest centre
    np.testing.assert_array_equal(sel.frame_score, [0.9, 0.8, 0.7, 0.6, 0.5])  # MI


def test_options_are_refused_where_a_strategy_takes_none_of_its_own():
    # max_per_drive and candidates are every strategy's (COMMON_OPTIONS), so they are listed.
    with pytest.raises(ConfigError, match=r"strategy 'mi': unknown option 'k' \(known: max_per_drive, candidates\)"):
        _sel("mi", Candidates.build([1], [1], {"mi": [0.5]}), k=3)


def test_unknown_option_lists_every_known_option():
    two = Strategy("two", STRATEGIES["random"].select, "test double", options=("alpha", "beta"))
    with pytest.raises(ConfigError, match=r"unknown option 'gamma' \(known: alpha, beta, max_per_drive, candidates\)"):
        check_options(two, {"gamma": 1, "alpha": 2})
    check_options(two, {"beta": 1})  # known options pass
