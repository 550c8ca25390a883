"""From MC-dropout results to one score per frame and heuristic (what a round stores).

Every heuristic is computed for every frame, so a round stores them all, whichever one
chooses: ``se``, ``mi``, ``tv`` (epistemic, from the MC passes), ``aleatoric`` (the
log-variance head's total spatial variance; NaN without that head), ``softmax_entropy``
(one deterministic pass: the non-Bayesian baseline), and the detection count. Detection
scores are aggregated by :func:`alwork.uncertainty.scores.frame_score`; a frame without any
detection above the floor is scored from its most probable proposals instead of zero.

The per-proposal values stay tensors (on the scoring device) until each heuristic's frame
score becomes one float of the row; the backend turns the rows into its DataFrame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, TypedDict

import numpy as np
import torch

from alwork.config.load import check_range
from alwork.uncertainty.mc import McFrame
from alwork.uncertainty.scores import FrameScore, frame_score
from alwork.uncertainty.ensemble import Clusters

@dataclass(frozen=True)
class ScoringConfig:
    """MC sampling and frame aggregation (the ``[scoring]`` section)."""

    mc_samples: int = 20
    aggregate: Literal["mean", "max", "sum", "topk_mean"] = "mean"
    topk: int = 3
    prob_floor: float = 0.5
    batch_size: int = 4

    def __post_init__(self) -> None:
        for name in ("mc_samples", "topk", "batch_size"):
            check_range("scoring", self, name, 1)
        check_range("scoring", self, "prob_floor", 0, 1)


class FrameScores(TypedDict):
    """One frame's score per heuristic (what a round stores for it): ``se``, ``mi`` (nats),
    ``tv``, ``aleatoric`` (m^2; NaN without a log-variance head), ``softmax_entropy``
    (nats, one deterministic pass), ``miss_mass`` (:func:`miss_mass`), ``ens_mi`` /
    ``ens_entropy`` (nats, a multi-head or deep ensemble's disagreement and entropy at its
    fused detections: the backend fills a deep ensemble's from its cluster-fused members;
    NaN for a single detector), ``mi_fused`` (nats, MI of the cluster-fused passes,
    :func:`alwork.uncertainty.ensemble.cluster_detections`; NaN unless ``[uncertainty] fusion =
    "cluster"``) and ``n_detections`` (fused MC detections at or above the probability
    floor). A TypedDict, so that it is the row the pool's table is built from."""

    se: float
    mi: float
    tv: float
    aleatoric: float
    softmax_entropy: float
    miss_mass: float
    ens_mi: float
    ens_entropy: float
    mi_fused: float
    n_detections: int


def miss_mass(frame: McFrame, prob_floor: float) -> float:
    """The expected number of vehicles the frame's detections miss, as the model sees
    it: the sum of the fused vehicle probabilities ``p`` of the boxes that survive NMS
    down to :data:`alwork.uncertainty.mc.LOW_FLOOR` but stay below ``prob_floor``. Entropy and MI
    only score boxes that are detected; a vehicle the model half-sees stays below the
    floor and adds here instead. 0.0 for a frame without such boxes."""
    if frame.low_index is None:
        return float("nan")
    p = frame.p[frame.low_index]
    return float(p[p < prob_floor].sum())


def _at_detections(frame: McFrame, cfg: ScoringConfig, values: torch.Tensor) -> FrameScore:
    """``values [R]`` (per proposal) aggregated at the frame's detections, falling back to
    its most probable proposals (:func:`alwork.uncertainty.scores.frame_score`)."""
    return frame_score(values[frame.index], frame.p[frame.index], cfg.aggregate, cfg.topk, cfg.prob_floor,
                       fallback_scores=values, fallback_prob=frame.p)


def cluster_score(clusters: Clusters, cfg: ScoringConfig, values: np.ndarray) -> float:
    """A per-cluster score ``[C]`` aggregated over the clusters whose mean probability
    reaches the floor (the most probable ones when none does), as detections are."""
    return float(frame_score(values, clusters.p, cfg.aggregate, cfg.topk, cfg.prob_floor,
                             fallback_scores=values, fallback_prob=clusters.p).score)


def frame_scores(frame: McFrame, cfg: ScoringConfig, members: McFrame | None = None,
                 clusters: Clusters | None = None) -> FrameScores:
    """Every heuristic's score of one frame (see :class:`FrameScores`), on any device;
    ``members``: the frame's multi-head ensemble (:func:`alwork.uncertainty.mc.ensemble_predict`),
    ``clusters``: its cluster-fused passes."""
    def at_detections(values: torch.Tensor) -> FrameScore:
        return _at_detections(frame, cfg, values)

    # The deterministic baseline sees only its own pass: its detections are the proposals
    # it scores above the floor.
    det = frame_score(frame.det_se, frame.det_p, cfg.aggregate, cfg.topk, cfg.prob_floor,
                      fallback_scores=frame.det_se, fallback_prob=frame.det_p)
    se = at_detections(frame.se)
    nan = float("nan")
    out: FrameScores = {
        "se": float(se.score),
        "mi": float(at_detections(frame.mi).score),
        "tv": float(at_detections(frame.tv).score),
        # No log-variance head: a score this model cannot give (stored as missing). Told
        # by the head, not by all-NaN values: a frame without any proposal has empty
        # arrays and scores 0.0, like any frame where nothing is found.
        "aleatoric": float("nan") if frame.sigma2 is None else float(at_detections(frame.ale).score),
        "softmax_entropy": float(det.score),
        "miss_mass": miss_mass(frame, cfg.prob_floor),
        "ens_mi": nan if members is None else float(_at_detections(members, cfg, members.mi).score),
        "ens_entropy": nan if members is None else float(_at_detections(members, cfg, members.se).score),
        "mi_fused": nan if clusters is None else cluster_score(clusters, cfg, clusters.mi),
        "n_detections": int(se.n_detections),
    }
    return out
