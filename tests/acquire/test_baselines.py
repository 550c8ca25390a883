"""The baseline rules (random_drive, count, typicality, hybrid, hybrid_kcenter): hand-worked
selections, seeded k-means, and the registry around them."""

from __future__ import annotations

import numpy as np
import pytest

from alwork.acquire.baselines import HYBRID_SCORES, drive_tiers, kmeans, typicality
from alwork.errors import AlworkError, ConfigError
from alwork.uncertainty.score_columns import SCORE_COLUMNS
from alwork.seeding import numpy_rng
from alwork.acquire.candidates import Candidates
from alwork.acquire.strategies import STRATEGIES, select
from alwork.acquire.budget import Budget


def _sel(name, cands, budget, seed=3, **options):
    return select(name, cands, budget, seed=seed, round_index=1, options=options)


def test_random_drive_takes_one_frame_per_drive_before_a_second():
    # Drives a a a b c: three frames must be a, b, c in some order; a fourth is an a.
    cands = Candidates.build([1, 2, 3, 4, 5], [1] * 5, drive=["a", "a", "a", "b", "c"])
    for seed in range(5):
        three = _sel("random_drive", cands, Budget("frames", 3), seed=seed).frame_id.tolist()
        assert sorted(three[:1] + three[1:])[-2:] == [4, 5] and len(set(three) & {1, 2, 3}) == 1
        four = _sel("random_drive", cands, Budget("frames", 4), seed=seed).frame_id.tolist()
        assert four[:3] == three and four[3] in {1, 2, 3}
    # Drive a already has a labeled frame: b and c come first, then one of a.
    labeled = Candidates.build([1, 2, 3, 4, 5], [1] * 5, drive=["a", "a", "a", "b", "c"],
                               labeled_drive=["a", None])
    picks = _sel("random_drive", labeled, Budget("frames", 2)).frame_id.tolist()
    assert sorted(picks) == [4, 5]
    # Frames without a drive are drives of their own (tier 0).
    assert drive_tiers(np.array([0, 0, -1, -1]), np.array([0, 1, 2, 3]), None).tolist() == [0, 1, 0, 0]
    assert drive_tiers(np.array([0, 1, 0]), np.array([2, 0, 1]), np.array([1, 1])).tolist() == [1, 2, 0]


def test_random_drive_is_seeded_and_random_within_its_tiers():
    cands = Candidates.build(range(1, 41), [1] * 40, drive=[i // 10 for i in range(40)])
    a = _sel("random_drive", cands, Budget("frames", 8), seed=1).frame_id.tolist()
    assert a == _sel("random_drive", cands, Budget("frames", 8), seed=1).frame_id.tolist()
    assert a != _sel("random_drive", cands, Budget("frames", 8), seed=2).frame_id.tolist()
    assert [len({(f - 1) // 10 for f in a[i:i + 4]}) for i in (0, 4)] == [4, 4]


def test_count_takes_the_frames_with_most_detections():
    # Detections 3 1 3 0 2: a batch of 3 is the two 3s and the 2; the score is the count.
    cands = Candidates.build([1, 2, 3, 4, 5], [1, 1, 1, 1, 1], {"n_detections": [3, 1, 3, 0, 2]})
    sel = _sel("count", cands, Budget("frames", 3))
    assert sorted(sel.frame_id[:2].tolist()) == [1, 3] and sel.frame_id[2] == 5
    np.testing.assert_array_equal(sel.score, [3, 3, 2])
    np.testing.assert_array_equal(sel.frame_score, [3, 1, 3, 0, 2])
    # A box budget of 5 (boxes 4 1 1 1 1 here): frame 1 costs 4, then one more of cost 1.
    boxes = Candidates.build([1, 2, 3, 4, 5], [4, 1, 1, 1, 1], {"n_detections": [3, 1, 3, 0, 2]})
    got = _sel("count", boxes, Budget("boxes", 5)).frame_id.tolist()
    assert got in ([1, 3], [3, 1])
    # Ties in the count are broken by a seeded key, not by frame id: over seeds both of
    # two tied frames come first.
    tied = Candidates.build([1, 2], [1, 1], {"n_detections": [2, 2]})
    firsts = {int(_sel("count", tied, Budget("frames", 1), seed=s).frame_id[0]) for s in range(12)}
    assert firsts == {1, 2}
    with pytest.raises(AlworkError, match="n_detections"):
        _sel("count", Candidates.build([1], [1]), Budget("frames", 1))


def _blob(centre, offsets):
    return [np.add(centre, o) for o in offsets]


CROSS = [(0, 0), (0.1, 0), (-0.1, 0), (0, 0.1), (0, -0.1)]  # the centre is the densest


def test_typicality_picks_the_densest_frame_of_each_cluster():
    # Blob A (5 frames, ids 1-5, centre id 1) and blob B (3 frames, ids 6-8, centre id 6).
    x = np.array(_blob((0, 0), CROSS) + _blob((10, 10), [(0, 0), (0.2, 0), (-0.2, 0)]))
    cands = Candidates.build(range(1, 9), [1] * 8, features=x)
    sel = _sel("typicality", cands, Budget("frames", 2))
    assert sel.frame_id.tolist() == [1, 6]  # the larger cluster first
    # The centre of the cross: mean distance 0.1 to its 4 neighbours; an arm: 0.148.
    t = typicality(x[:5])
    np.testing.assert_allclose(t[0], 10.0)
    np.testing.assert_allclose(t[1], 1 / ((0.1 + 2 * np.sqrt(0.02) + 0.2) / 4))


def test_typicality_skips_clusters_the_labeled_set_covers():
    # Blobs A, B, C; a labeled frame sits in A: with 1 + 2 clusters, B and C are picked.
    x = np.array(_blob((0, 0), CROSS) + _blob((10, 0), CROSS[:3]) + _blob((0, 10), CROSS[:4]))
    cands = Candidates.build(range(1, 13), [1] * 12, features=x, labeled_features=[[0.0, 0.05]])
    assert _sel("typicality", cands, Budget("frames", 2)).frame_id.tolist() == [9, 6]
    with pytest.raises(AlworkError, match="features"):
        _sel("typicality", Candidates.build([1], [1]), Budget("frames", 1))


def test_kmeans_is_seeded_and_finds_separated_blobs():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(c, 0.1, size=(20, 2)) for c in ((0, 0), (5, 0), (0, 5))])
    labels = kmeans(x, 3, numpy_rng(1, "k"))
    assert [len(set(labels[i:i + 20])) for i in (0, 20, 40)] == [1, 1, 1]
    assert len(set(labels)) == 3
    np.testing.assert_array_equal(labels, kmeans(x, 3, numpy_rng(1, "k")))
    assert kmeans(x[:2], 5, numpy_rng(1, "k")).max() <= 1  # at most one cluster per row


def test_hybrid_shortlists_by_uncertainty_then_spreads_over_drives():
    # MI 0.9 .. 0.1 on ids 1..9; drives a a a b b c c d d. A batch of 2 with factor 2
    # shortlists ids 1-4 (drives a a a b): one per drive first -> 1 (a), 4 (b).
    mi = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1]
    drives = ["a", "a", "a", "b", "b", "c", "c", "d", "d"]
    cands = Candidates.build(range(1, 10), [1] * 9, {"mi": mi}, drive=drives)
    assert _sel("hybrid", cands, Budget("frames", 2), candidate_factor=2).frame_id.tolist() == [1, 4]
    # Factor 5 shortlists all nine: drives a, b, c, d each give their most uncertain frame.
    assert _sel("hybrid", cands, Budget("frames", 4)).frame_id.tolist() == [1, 4, 6, 8]
    # The shortlist column is an option. TV reversed shortlists 9 8 7 6 (drives d d c c),
    # and d has a labeled frame: c's best (7) first, then 9 (d) and 6 (c) tie on tier 1.
    tv = Candidates.build(range(1, 10), [1] * 9, {"tv": mi[::-1], "mi": mi}, drive=drives,
                          labeled_drive=["d"])
    assert _sel("hybrid", tv, Budget("frames", 2), score="tv", candidate_factor=2).frame_id.tolist() == [7, 9]
    with pytest.raises(ConfigError, match="hybrid score"):
        _sel("hybrid", cands, Budget("frames", 2), score="n_boxes")


def test_hybrid_kcenter_picks_far_apart_frames_of_the_shortlist():
    # Shortlist (factor 2, batch 2): ids 1-4 at x = 0, 0.1, 5, 0.2; labeled frame at 0.
    # Farthest from the labeled one: id 3 (x = 5), then id 4 (x = 0.2).
    cands = Candidates.build([1, 2, 3, 4, 5], [1] * 5, {"mi": [0.9, 0.8, 0.7, 0.6, 0.1]},
                             features=[[0.0], [0.1], [5.0], [0.2], [9.0]], labeled_features=[[0.0]])
    sel = _sel("hybrid_kcenter", cands, Budget("frames", 2), candidate_factor=2)
    assert sel.frame_id.tolist() == [3, 4]
    np.testing.assert_allclose(sel.score, [5.0, 0.2])


def test_baselines_are_registered_and_hybrid_loads_every_score_column():
    for name in ("random_drive", "count", "typicality", "hybrid", "hybrid_kcenter"):
        assert name in STRATEGIES
    assert HYBRID_SCORES == SCORE_COLUMNS == STRATEGIES["hybrid"].needs
    assert STRATEGIES["count"].needs == ("n_detections",)


def test_count_and_random_drive_run_as_rounds(tmp_path):
    # pool_driver's backend gives frame key k n_detections = k % 4: the count rule labels
    # frames with 3 detections only (the pool has 15 of them).
    from alwork.pool import RoundPlan, open_db, run_round
    from plain_sql import q
    from pool_driver import make_experiment, DeterministicBackend

    url = f"sqlite:///{tmp_path / 'e.db'}"
    make_experiment(url, "e", tmp_path / "work", seed=7)
    engine = open_db(url)
    run_round(engine, "e", DeterministicBackend(tmp_path / "work"), RoundPlan("count", Budget("frames", 5)))
    run_round(engine, "e", DeterministicBackend(tmp_path / "work"), RoundPlan("random_drive", Budget("frames", 5)))
    engine.dispose()
    keys = q(url, "SELECT r.round_index, f.key FROM acquisitions a JOIN frames f ON f.id = a.frame_id "
                  "JOIN rounds r ON r.id = a.round_id WHERE r.round_index > 0 ORDER BY a.rank")
    assert [int(k) % 4 for r, k in keys if r == 1] == [3] * 5
    assert len([k for r, k in keys if r == 2]) == 5


def test_every_registered_rule_gets_its_own_color_in_the_figures():
    from alwork.study.figures import _colors

    colors = _colors(list(STRATEGIES))
    assert len({tuple(c) for c in colors.values()}) == len(STRATEGIES) + 1  # + the full pool
