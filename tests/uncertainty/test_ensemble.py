"""Ensemble disagreement and the clustering fusion, on hand-made members and boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from alwork.uncertainty.ensemble import cluster_detections, member_disagreement


def _h(p: float) -> float:
    return -(p * math.log(p) + (1 - p) * math.log(1 - p)) if 0 < p < 1 else 0.0


def test_members_that_agree_have_no_mutual_information():
    p, entropy, mi = member_disagreement([[0.7, 0.2, 1.0], [0.7, 0.2, 1.0], [0.7, 0.2, 1.0]])
    np.testing.assert_allclose(p, [0.7, 0.2, 1.0])
    np.testing.assert_allclose(entropy, [_h(0.7), _h(0.2), 0.0])
    np.testing.assert_allclose(mi, 0.0, atol=1e-15)


def test_two_members_disagreement_by_hand():
    """Members 0.9 and 0.1: p = 0.5, H(p) = ln 2, mean H(p_k) = H(0.9) = 0.3251 nats,
    MI = 0.6931 - 0.3251 = 0.3681; members 1 and 0: MI = ln 2."""
    p, entropy, mi = member_disagreement([[0.9, 1.0], [0.1, 0.0]])
    np.testing.assert_allclose(p, [0.5, 0.5])
    np.testing.assert_allclose(entropy, [math.log(2), math.log(2)])
    np.testing.assert_allclose(mi, [math.log(2) - _h(0.9), math.log(2)])
    assert mi[0] == pytest.approx(0.368064, abs=1e-6)


def _box(x: float, y: float = 0.0) -> list[float]:
    return [x, y, -0.9, 4.0, 2.0, 1.5, 0.0]


def test_a_box_found_by_three_of_five_members_counts_two_zeros():
    """Three members see the car at x = 10 (p 0.9, 0.8, 0.7), two do not: the cluster's
    p = (0.9 + 0.8 + 0.7 + 0 + 0) / 5 = 0.48 and its MI is H(0.48) - (H(.9) + H(.8) + H(.7)) / 5."""
    boxes = [[_box(10.0)], [_box(10.2)], [_box(9.9)], [], []]
    scores = [[0.9], [0.8], [0.7], [], []]
    c = cluster_detections(boxes, scores, iou_threshold=0.5)
    assert len(c.p) == 1 and c.found.tolist() == [3]
    np.testing.assert_allclose(c.member_p, [[0.9, 0.8, 0.7, 0.0, 0.0]])
    assert c.p[0] == pytest.approx(0.48)
    assert c.mi[0] == pytest.approx(_h(0.48) - (_h(0.9) + _h(0.8) + _h(0.7)) / 5)
    np.testing.assert_allclose(c.boxes[0, :3], [(10.0 + 10.2 + 9.9) / 3, 0.0, -0.9])


def test_clusters_below_the_iou_threshold_stay_apart():
    """Two cars 3 m apart along x (4 m long: BEV IoU 1/7 ~ 0.14 < 0.5), each found by
    both members: two clusters of two, neither taking the other's boxes; at a threshold
    below their IoU they would merge, one box per member."""
    boxes = [[_box(10.0), _box(13.0)], [_box(10.0), _box(13.0)]]
    scores = [[0.9, 0.6], [0.8, 0.7]]
    c = cluster_detections(boxes, scores, iou_threshold=0.5)
    assert c.found.tolist() == [2, 2]
    np.testing.assert_allclose(c.member_p, [[0.9, 0.8], [0.6, 0.7]])
    np.testing.assert_allclose(c.boxes[:, 0], [10.0, 13.0])
    merged = cluster_detections(boxes, scores, iou_threshold=0.1)
    # The seed (0.9 at x = 10) takes member 1's best box within IoU 0.1 (0.8 at x = 10);
    # the two at x = 13 then form the second cluster.
    np.testing.assert_allclose(merged.member_p, [[0.9, 0.8], [0.6, 0.7]])


def test_one_box_per_member_in_a_cluster():
    """A member with two overlapping boxes gives the cluster its best one; the other
    starts a cluster of its own, where the other member counts 0."""
    boxes = [[_box(10.0), _box(10.1)], [_box(10.0)]]
    scores = [[0.9, 0.5], [0.8]]
    c = cluster_detections(boxes, scores, iou_threshold=0.5)
    np.testing.assert_allclose(c.member_p, [[0.9, 0.8], [0.5, 0.0]])


def test_no_detections_give_no_clusters():
    c = cluster_detections([[], []], [[], []])
    assert c.boxes.shape == (0, 7) and c.member_p.shape == (0, 2) and len(c.mi) == 0
