"""From MC-dropout results to one score per frame and heuristic (what a round stores).

Every heuristic is computed for every frame, so a round stores them all, whichever one
chooses: ``se``, ``mi``, ``tv`` (epistemic, from the MC passes), ``aleatoric`` (the
log-variance head's total spatial variance; NaN without that head), ``softmax_entropy``
(one deterministic pass: the non-Bayesian baseline), and the detection count. Detection
scores are aggregated by :func:`alwork.uncertainty.frame_score`; a frame without any
detection above the floor is scored from its most probable proposals instead of zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from alwork.mc import McFrame
from alwork.uncertainty import frame_score

HEURISTICS = ("se", "mi", "tv", "aleatoric", "softmax_entropy")


@dataclass(frozen=True)
class ScoringConfig:
    """MC sampling and frame aggregation (the ``[scoring]`` section)."""

    mc_samples: int = 20
    aggregate: Literal["mean", "max", "sum", "topk_mean"] = "mean"
    topk: int = 3
    prob_floor: float = 0.5
    batch_size: int = 4


def frame_scores(frame: McFrame, cfg: ScoringConfig) -> dict[str, float]:
    """``{heuristic: score}`` plus ``n_detections`` for one frame."""
    f = frame.numpy()
    idx = f["index"]
    out: dict[str, float] = {}
    per_proposal = {"se": f["se"], "mi": f["mi"], "tv": f["tv"], "aleatoric": f["ale"]}
    n_det = 0
    for name, values in per_proposal.items():
        if np.isnan(values).all():
            out[name] = float("nan")
            continue
        s = frame_score(values[idx], f["p"][idx], cfg.aggregate, cfg.topk, cfg.prob_floor,
                        fallback_scores=values, fallback_prob=f["p"])
        out[name] = float(s.score)
        n_det = int(s.n_detections)
    # The deterministic baseline sees only its own pass: its detections are the proposals
    # it scores above the floor.
    s = frame_score(f["det_se"], f["det_p"], cfg.aggregate, cfg.topk, cfg.prob_floor,
                    fallback_scores=f["det_se"], fallback_prob=f["det_p"])
    out["softmax_entropy"] = float(s.score)
    out["n_detections"] = n_det
    return out
