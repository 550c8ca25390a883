"""Ensemble disagreement and the clustering fusion of sampled detections. Pure numpy.

Samples are K members of an ensemble (heads, detectors) or K MC-dropout passes alike.

- :func:`member_disagreement`: from the members' vehicle probabilities ``[K, N]``, the
  mean probability, its entropy and the mutual information (Eq. 1-3 of Feng et al. with
  members in place of passes; Lakshminarayanan et al. 2017).
- :func:`cluster_detections`: the merging of the sampling-based detection literature
  (Miller et al., ICRA 2018 / 2019): every member's detections after its own NMS are
  pooled, and greedily, highest probability first, a box seeds a cluster that takes from
  every other member its highest-probability unassigned box at BEV IoU >= the threshold
  with the seed (at most one box per member). A member without a box in a cluster counts
  as p = 0 there, so a box found by few members is both less probable and uncertain,
  which proposal-aligned fusion (passes sharing the proposals) can never say.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from alwork.geometry import iou_bev
from alwork.uncertainty.scores import classification_uncertainty

__all__ = ["member_disagreement", "Clusters", "cluster_detections"]


def member_disagreement(probs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(p, entropy, mi)`` ``[N]`` each, from ``probs [K, N]`` (member k's vehicle
    probability of item n): ``p = mean_k``, ``entropy = H(p)``, ``mi = H(p) - mean_k
    H(p_k)`` in nats (0 when all members agree, ln 2 when half say 1 and half 0)."""
    a = np.asarray(probs, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 1:
        raise ValueError(f"probs must be [K, N] with K >= 1, got shape {a.shape}")
    p, se, mi = classification_uncertainty(a.T)
    return np.asarray(p), np.asarray(se), np.asarray(mi)


class Clusters(NamedTuple):
    """C clusters of K members' detections.

    ``boxes [C, 7]``: the mean of the members' boxes (yaw from the highest-probability
    box, the seed: angles do not average); ``member_p [C, K]``: each member's probability
    in the cluster, 0 where it has no box; ``p``, ``entropy``, ``mi`` ``[C]`` of
    :func:`member_disagreement` over ``member_p``; ``found [C]``: members with a box.
    """

    boxes: np.ndarray
    member_p: np.ndarray
    p: np.ndarray
    entropy: np.ndarray
    mi: np.ndarray
    found: np.ndarray


def cluster_detections(boxes: Sequence, scores: Sequence, iou_threshold: float = 0.5) -> Clusters:
    """Cluster K members' detections (module docstring).

    Args:
        boxes: K arrays ``[D_k, 7]`` (LiDAR frame, metres), each member's post-NMS boxes.
        scores: K arrays ``[D_k]``, their vehicle probabilities.
        iou_threshold: rotated BEV IoU a box needs with a cluster's seed to join it.

    Returns:
        :class:`Clusters`, ordered by their seed's probability, highest first (ties:
        lower member, then lower row).
    """
    k = len(boxes)
    if k < 1 or len(scores) != k:
        raise ValueError(f"cluster_detections: {len(boxes)} box sets and {len(scores)} score sets, need K >= 1 each")
    b = [np.asarray(x, dtype=np.float64).reshape(-1, 7) for x in boxes]
    s = [np.asarray(x, dtype=np.float64).reshape(-1) for x in scores]
    all_boxes = np.concatenate(b)
    all_p = np.concatenate(s)
    member = np.concatenate([np.full(len(x), i) for i, x in enumerate(b)]).astype(np.int64)
    if len(all_p) != len(all_boxes):
        raise ValueError("cluster_detections: a member has as many scores as boxes")
    order = np.lexsort((np.arange(len(all_p)), member, -all_p))
    iou = iou_bev(all_boxes, all_boxes) if len(all_p) else np.zeros((0, 0))  # [D, D] float64
    free = np.ones(len(all_p), dtype=bool)
    out_boxes, out_p, found = [], [], []
    for seed in order:
        if not free[seed]:
            continue
        row = np.zeros(k)
        taken = [seed]
        free[seed] = False
        row[member[seed]] = all_p[seed]
        for m in range(k):
            if m == member[seed]:
                continue
            cand = [j for j in order if free[j] and member[j] == m and iou[seed, j] >= iou_threshold]
            if cand:  # ``order`` is by probability: the first is the member's best
                free[cand[0]] = False
                taken.append(cand[0])
                row[m] = all_p[cand[0]]
        box = all_boxes[taken].mean(axis=0)
        box[6] = all_boxes[seed, 6]
        out_boxes.append(box)
        out_p.append(row)
        found.append(len(taken))
    member_p = np.asarray(out_p, dtype=np.float64).reshape(-1, k)
    if len(member_p):
        p, entropy, mi = member_disagreement(member_p.T)
    else:
        p = entropy = mi = np.zeros(0)
    return Clusters(np.asarray(out_boxes, dtype=np.float64).reshape(-1, 7), member_p, p, entropy, mi,
                    np.asarray(found, dtype=np.int64))
