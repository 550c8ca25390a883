"""Uncertainty scores of Feng et al. (ITSC 2018, Sec. IV) and their aggregation to frames.

Pure functions. MC-dropout samples always sit on one axis: the LAST axis of per-pass
classification scores (``[..., N]``) and the axis just before the vector axis for
regression samples (``[..., N, D]``, ``[..., N, 8, 3]``), the layout baal's heuristics use.
Logarithms are natural, so entropies lie in ``[0, ln 2]`` for the binary vehicle /
background softmax.

Every function takes torch tensors or numpy arrays (lists too) and returns the kind it was
given: numpy in, numpy out. Computation runs in torch so the functions work on whatever
device the tensors live on and stay differentiable away from the 0 / 1 endpoints.
"""

from __future__ import annotations

import math
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

from alwork.errors import ConfigError

__all__ = [
    "binary_entropy",
    "classification_uncertainty",
    "total_variance",
    "axis_total_variance",
    "aleatoric_variance",
    "aleatoric_total",
    "FrameScore",
    "frame_score",
    "FRAME_METHODS",
    "LN2",
]

ArrayLike = Any  # torch.Tensor | np.ndarray | sequence of floats

FRAME_METHODS = ("mean", "max", "sum", "topk_mean")

# The largest binary entropy; callers normalise SE / MI to [0, 1] with it.
LN2 = math.log(2.0)


def _as_tensor(x: ArrayLike) -> tuple[torch.Tensor, bool]:
    """Return ``(tensor, came_from_numpy)``; integer input becomes floating point."""
    if isinstance(x, torch.Tensor):
        t, was_numpy = x, False
    else:
        t, was_numpy = torch.from_numpy(np.asarray(x)), True
    if not torch.is_floating_point(t):
        # numpy's natural float is float64; torch's is its default dtype.
        t = t.to(torch.float64 if was_numpy else torch.get_default_dtype())
    return t, was_numpy


def _back(t: torch.Tensor, was_numpy: bool) -> torch.Tensor | np.ndarray:
    return t.detach().cpu().numpy() if was_numpy else t


def _binary_entropy_t(p: torch.Tensor) -> torch.Tensor:
    # Softmax outputs can round a hair outside [0, 1]; xlogy of a negative is NaN.
    p = p.clamp(0.0, 1.0)
    # xlogy defines 0 * ln 0 = 0, so exact 0 and 1 give zero entropy, not NaN.
    return -(torch.special.xlogy(p, p) + torch.special.xlogy(1.0 - p, 1.0 - p))


def binary_entropy(p: ArrayLike) -> torch.Tensor | np.ndarray:
    """H(p) = -p ln p - (1 - p) ln(1 - p), elementwise, with 0 ln 0 = 0.

    ``p[...]`` -> ``[...]`` in ``[0, ln 2]``; the maximum ln 2 is at p = 0.5.
    """
    t, was_numpy = _as_tensor(p)
    return _back(_binary_entropy_t(t), was_numpy)


def classification_uncertainty(
    scores: ArrayLike,
) -> tuple[torch.Tensor | np.ndarray, torch.Tensor | np.ndarray, torch.Tensor | np.ndarray]:
    """Vehicle probability, Shannon entropy and mutual information from MC-dropout passes.

    Args:
        scores: ``[..., N]`` per-pass softmax score of the vehicle class (binary task,
            background = 1 - score), MC passes on the last axis, N >= 1.

    Returns:
        ``(p, se, mi)``, each ``[...]``:
        - ``p = mean_n s_n`` (Eq. 1), the predictive vehicle probability;
        - ``se = H(p)`` (Eq. 2), total predictive uncertainty, in ``[0, ln 2]``;
        - ``mi = H(p) - mean_n H(s_n)`` (Eq. 3), the epistemic part: zero when all
          passes agree, ln 2 when half the passes say 1 and half say 0. Clamped at 0,
          since rounding can push it a few ulps negative; ``mi <= se`` always.
    """
    t, was_numpy = _as_tensor(scores)
    if t.ndim == 0 or t.shape[-1] == 0:
        raise ValueError(f"scores need MC passes on the last axis, got shape {tuple(t.shape)}")
    p = t.mean(dim=-1)
    se = _binary_entropy_t(p)
    expected_entropy = _binary_entropy_t(t).mean(dim=-1)
    mi = (se - expected_entropy).clamp(min=0.0)
    return _back(p, was_numpy), _back(se, was_numpy), _back(mi, was_numpy)


def _population_variance(t: torch.Tensor, dim: int) -> torch.Tensor:
    """The variance along the MC axis ``dim`` with the paper's 1/N normaliser (Eq. 4-5);
    the one home of the equation that :func:`total_variance` and
    :func:`axis_total_variance` sum in two ways."""
    return (t - t.mean(dim=dim, keepdim=True)).square().mean(dim=dim)


def total_variance(samples: ArrayLike) -> torch.Tensor | np.ndarray:
    """Trace of the population covariance of N samples of a D-vector (Eq. 4-5).

    Args:
        samples: ``[..., N, D]``, MC passes on axis -2. For the paper's TV pass the corner
            vectors in the LiDAR frame flattened to D = 24 (``corners.reshape(..., N, 24)``),
            or use ``axis_total_variance(corners).sum(-1)``, which is the same number.

    Returns:
        ``[...]``: ``sum_d (1/N) sum_n (x_nd - mean_d)^2``, in the samples' unit squared.
        The 1/N (not 1/(N-1)) normaliser follows the paper; one sample gives 0.
    """
    t, was_numpy = _as_tensor(samples)
    if t.ndim < 2 or t.shape[-2] == 0:
        raise ValueError(f"samples must be [..., N, D] with N >= 1, got {tuple(t.shape)}")
    return _back(_population_variance(t, dim=-2).sum(dim=-1), was_numpy)


def axis_total_variance(corners: ArrayLike) -> torch.Tensor | np.ndarray:
    """Per-axis share of the total variance of MC corner samples.

    Args:
        corners: ``[..., N, 8, 3]`` box corners per MC pass in the LiDAR frame, metres.

    Returns:
        ``[..., 3]``: for x, y, z, the sum over the 8 corners of the population variance
        (1/N) of that coordinate. The three entries sum to the corners' total variance.
    """
    t, was_numpy = _as_tensor(corners)
    if t.ndim < 3 or t.shape[-2:] != (8, 3) or t.shape[-3] == 0:
        raise ValueError(f"corners must be [..., N, 8, 3] with N >= 1, got {tuple(t.shape)}")
    return _back(_population_variance(t, dim=-3).sum(dim=-2), was_numpy)


def aleatoric_variance(
    log_var: ArrayLike,
    diagonal: ArrayLike,
    mean_over_samples: bool = False,
) -> torch.Tensor | np.ndarray:
    """Aleatoric corner variances in the LiDAR frame, metres squared.

    The head predicts ``lambda = log sigma^2`` of the normalised offsets
    ``v = (corners_gt - corners_proposal) / d``; since ``corners = proposal + d * v``,
    the variance in metres is ``exp(lambda) * d^2``.

    Args:
        log_var: ``[..., 24]`` axis-major ``[x0..x7, y0..y7, z0..z7]`` (docs/conventions.md section 1),
            or ``[..., N, 24]`` MC samples when ``mean_over_samples`` is set.
        diagonal: the proposal's BEV diagonal ``d = sqrt(l^2 + w^2)``, metres, broadcastable
            to ``log_var.shape[:-1]`` (to ``log_var.shape[:-2]`` with ``mean_over_samples``,
            since the proposal is the same in every pass).
        mean_over_samples: average over the MC axis -2 in variance space,
            ``mean_n exp(lambda_n) * d^2``, which is the aleatoric term of the
            epistemic+aleatoric decomposition (Kendall & Gal, 2017). Averaging lambda
            first and exponentiating would give the geometric mean of the variances,
            which is biased low; do that yourself only if that is what you want.
            Leave False to keep per-pass variances (one pass for the aleatoric-only
            variant, or to study their spread).

    Returns:
        ``sigma2[..., 8, 3]`` (MC axis removed when ``mean_over_samples``), the same kind
        (torch / numpy) as ``log_var``.
    """
    t, was_numpy = _as_tensor(log_var)
    if t.ndim < 1 or t.shape[-1] != 24:
        raise ValueError(f"log_var must be [..., 24], got {tuple(t.shape)}")
    if mean_over_samples and (t.ndim < 2 or t.shape[-2] == 0):
        raise ValueError(f"mean_over_samples needs log_var [..., N, 24], got {tuple(t.shape)}")
    d, _ = _as_tensor(diagonal)
    d = d.to(dtype=t.dtype, device=t.device)
    if mean_over_samples:
        d = d.unsqueeze(-1)  # the MC axis
    # Axis-major 24 -> [3 axes, 8 corners] -> corner-major [8, 3] like box corners.
    lam = t.unflatten(-1, (3, 8)).transpose(-1, -2)
    sigma2 = lam.exp() * d.square()[..., None, None]
    if mean_over_samples:
        sigma2 = sigma2.mean(dim=-3)
    return _back(sigma2, was_numpy)


def aleatoric_total(sigma2: ArrayLike) -> torch.Tensor | np.ndarray:
    """Sum of the 24 aleatoric corner variances: ``sigma2[..., 8, 3]`` -> ``[...]``."""
    t, was_numpy = _as_tensor(sigma2)
    if t.ndim < 2 or t.shape[-2:] != (8, 3):
        raise ValueError(f"sigma2 must be [..., 8, 3], got {tuple(t.shape)}")
    return _back(t.sum(dim=(-2, -1)), was_numpy)


class FrameScore(NamedTuple):
    """A frame's acquisition score.

    ``n_detections`` counts the detections at or above the probability floor (0 when the
    fallback was used); ``used_fallback`` says the score came from proposals instead.
    """

    score: float
    n_detections: int
    used_fallback: bool


def _aggregate(values: torch.Tensor, method: str, k: int) -> float:
    if method == "mean":
        return float(values.mean())
    if method == "max":
        return float(values.max())
    if method == "sum":
        return float(values.sum())
    # topk_mean: fewer than k values means the mean of all of them.
    top = torch.topk(values, min(k, values.numel())).values
    return float(top.mean())


def frame_score(
    det_scores: ArrayLike,
    det_prob: ArrayLike,
    method: Literal["mean", "max", "sum", "topk_mean"] = "mean",
    k: int = 3,
    prob_floor: float = 0.5,
    fallback_scores: ArrayLike | None = None,
    fallback_prob: ArrayLike | None = None,
) -> FrameScore:
    """Aggregate per-detection uncertainty scores into one score for the frame.

    Args:
        det_scores: ``[D]`` an uncertainty score per detection (SE, MI, TV, ...), larger
            meaning more uncertain.
        det_prob: ``[D]`` the detections' vehicle probability (MC mean). Only detections
            with ``det_prob >= prob_floor`` count, the same "at least" rule as the
            evaluation's score threshold.
        method: ``mean``, ``max``, ``sum`` or ``topk_mean`` (mean of the k largest, of
            all of them when fewer than k).
        k: for ``topk_mean``, and the number of proposals the fallback keeps.
        prob_floor: see ``det_prob``.
        fallback_scores: ``[P]`` scores of the frame's proposals (e.g. the RPN's top
            proposals, scored like the detections). A frame with no detection at the
            floor would otherwise score zero and never be chosen, although a model that
            finds nothing in a frame is exactly one worth asking about; so its score is
            aggregated from these with the same ``method``.
        fallback_prob: ``[P]`` the proposals' vehicle probability. When given, only the k
            most probable proposals (the near-misses) enter the fallback; when None, all
            ``fallback_scores`` do.

    Returns:
        ``FrameScore(score, n_detections, used_fallback)``. A frame with neither a
        detection at the floor nor any fallback proposal scores 0.0 without fallback.
    """
    if method not in FRAME_METHODS:
        raise ConfigError(f"frame score method {method!r} is not one of {FRAME_METHODS}")
    if k < 1:
        raise ConfigError(f"frame score k must be >= 1, got {k}")
    scores, _ = _as_tensor(det_scores)
    prob, _ = _as_tensor(det_prob)
    scores, prob = scores.reshape(-1), prob.reshape(-1)
    if scores.shape != prob.shape:
        raise ValueError(
            f"det_scores {tuple(scores.shape)} and det_prob {tuple(prob.shape)} differ"
        )
    keep = prob >= prob_floor
    n = int(keep.sum())
    if n > 0:
        return FrameScore(_aggregate(scores[keep], method, k), n, False)

    if fallback_scores is None:
        return FrameScore(0.0, 0, False)
    fb, _ = _as_tensor(fallback_scores)
    fb = fb.reshape(-1)
    if fallback_prob is not None:
        fb_prob, _ = _as_tensor(fallback_prob)
        fb_prob = fb_prob.reshape(-1)
        if fb_prob.shape != fb.shape:
            raise ValueError(
                f"fallback_scores {tuple(fb.shape)} and fallback_prob {tuple(fb_prob.shape)} differ"
            )
        fb = fb[torch.topk(fb_prob, min(k, fb.numel())).indices]
    if fb.numel() == 0:
        return FrameScore(0.0, 0, False)
    return FrameScore(_aggregate(fb, method, k), 0, True)
