"""Head-only MC-dropout: the paper's N stochastic passes at about the cost of one.

Only the ROI head holds dropout, so everything up to the first FC layer's pre-dropout
output ``h1`` is identical in every pass. :func:`mc_predict` computes it once per frame,
then draws N dropout masks per frame and runs the rest of the head for all N passes in
batched matmuls. BatchNorm stays in eval mode throughout; the model's mode is restored.

Axis conventions follow :mod:`alwork.uncertainty.scores`: MC samples on the last axis of the
scores (``[R, N]``) and just before the vector axes of corners (``[R, N, 8, 3]``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch import Tensor

from alwork.uncertainty.estimators import UncertaintyConfig
from alwork.model.detector import ScoredBoxes
from alwork.model import Detector
from alwork.model.targets import proposal_diagonal
from alwork.seeding import torch_generator
from alwork.uncertainty.scores import (
    aleatoric_total,
    aleatoric_variance,
    axis_total_variance,
    binary_entropy,
    classification_uncertainty,
)


@dataclass
class McFrame:
    """One frame's MC-dropout result. R proposals, N passes, D fused detections.

    Per proposal: ``proposals [R, 4]`` (axis-aligned BEV, metres), ``probs [R, N]`` per-pass
    vehicle probability, ``corners [R, N, 8, 3]`` (metres, LiDAR frame), ``p``, ``se``,
    ``mi``, ``tv`` ``[R]``, ``tv_axis [R, 3]`` (m^2), ``ale [R]`` (aleatoric total variance,
    m^2, NaN without a log-variance head), ``det_p [R]`` and ``det_se [R]`` of one
    deterministic pass (no dropout; the non-Bayesian softmax-entropy baseline).

    Detections (mean probability, mean corners, rotated NMS): ``boxes [D, 7]``,
    ``scores [D]``, ``det_corners [D, 8, 3]``, ``index [D]`` (rows of the proposal arrays).
    ``pooled [Cf]``: the frame's average-pooled backbone features (for core-set selection).
    ``low_index [L]``: rows of the same NMS run down to :data:`LOW_FLOOR` (the likely
    misses below the detection floor are among them; :func:`alwork.uncertainty.frame_scores.miss_mass`).

    An ensemble's frame (:func:`ensemble_predict`) has the same fields with its members
    in place of the passes.
    """

    proposals: Tensor
    probs: Tensor
    corners: Tensor
    p: Tensor
    se: Tensor
    mi: Tensor
    tv: Tensor
    tv_axis: Tensor
    ale: Tensor
    sigma2: Tensor | None
    det_p: Tensor
    det_se: Tensor
    boxes: Tensor
    scores: Tensor
    det_corners: Tensor
    index: Tensor
    pooled: Tensor
    low_index: Tensor | None = None

    def detection(self, name: str) -> Tensor:
        """A per-proposal quantity (``se``, ``mi``, ``tv``, ...) at the detections, ``[D, ...]``."""
        return getattr(self, name)[self.index]

    def to(self, device: torch.device | str) -> McFrame:
        """This frame with every tensor on ``device`` (itself where they already are)."""
        moved = {f.name: getattr(self, f.name).to(device) for f in fields(self)
                 if isinstance(getattr(self, f.name), Tensor)}
        return replace(self, **moved)

    def numpy(self) -> dict[str, np.ndarray]:
        """All fields as numpy arrays."""
        return {
            k: (v.detach().cpu().numpy() if isinstance(v, Tensor) else v)
            for k, v in self.__dict__.items()
        }


# The lowest vehicle probability a fused box may have to count as a possible miss.
LOW_FLOOR = 0.05


def _frame_generators(seed: int, keys: Sequence[str | int]) -> list[torch.Generator]:
    return [torch_generator(seed, "mc", k) for k in keys]


def design_masks(head, design: UncertaintyConfig, n: int, rows: int, g: torch.Generator,
           device: torch.device) -> tuple[tuple[Tensor, Tensor, Tensor], float | None]:
    """One frame's three keep-masks (``[N, 1, F]`` per frame, ``[N, R, F]`` per proposal)
    and the rate they were drawn at (None: the head's, the default path).

    A layer the design does not sample gets the constant ``1 - p`` instead of a 0/1 mask,
    so that times the dropout scale ``1 / (1 - p)`` it passes its input unchanged (the
    deterministic layer); such masks need the dense path (:func:`head_sample`)."""
    p = design.dropout or None
    shape = (n, 1 if design.masks == "frame" else rows, head.width)
    masks = head.draw_masks(shape, g, device, p)
    keep = 1.0 - (head.p if p is None else p)
    masks = tuple(m if on else torch.full_like(m, keep) for m, on in zip(masks, design.head_layers))
    return masks, p  # type: ignore[return-value]


def head_sample(head, h1: Tensor, masks: tuple[Tensor, Tensor, Tensor], p: float | None,
                design: UncertaintyConfig):
    """``head.sample`` with :func:`design_masks`' masks: the pruned path only when every layer
    is sampled (it reads masks as 0/1)."""
    return head.sample(h1, masks=masks, p=p, pruned=None if all(design.head_layers) else False)


@torch.no_grad()
def mc_predict(
    model: Detector,
    bev: Tensor,
    n_samples: int,
    seed: int,
    frame_keys: Sequence[str | int] | None = None,
    score_threshold: float | None = None,
    design: UncertaintyConfig | None = None,
) -> list[McFrame]:
    """MC-dropout predictions for ``bev [B, C, H, W]``, one :class:`McFrame` per frame.

    ``design`` (``[uncertainty]``; None: the default, the paper's) sets the test-time
    rate, the head layers sampled and masks per frame or per proposal; its ``rpn`` layer
    and ``cluster`` fusion are :func:`alwork.uncertainty.sampling.pass_detections`' instead.

    Frame ``b``'s masks come from ``(seed, "mc", frame_keys[b])``, so a frame's result does
    not depend on which frames share its batch. ``score_threshold`` overrides the model's
    detection floor. The frames' tensors are on ``bev``'s device (the model's); the masks
    are drawn by CPU generators and moved there, so every device draws the same masks.
    """
    if n_samples < 1:
        raise ValueError(f"mc_predict: n_samples must be >= 1, got {n_samples}")
    keys = list(range(bev.shape[0])) if frame_keys is None else list(frame_keys)
    was_training = model.training
    model.eval()
    try:
        f = model.features(bev)
        counts = f.counts
        head = model.head
        # Pass n samples one network: one mask per layer, shared by all of the frame's
        # proposals (dropout as a distribution over weights). Each proposal's N samples
        # are distributed exactly as with independent per-row masks, and [N, 1, F]
        # masks instead of [N, R, F] remove the largest costs of the MC head (drawing
        # and applying the masks).
        design = UncertaintyConfig() if design is None else design
        frame_masks = [design_masks(head, design, n_samples, r, g, f.h1.device)
                       for g, r in zip(_frame_generators(seed, keys), counts)]
        det_p = torch.softmax(head(f.h1)[0], dim=-1)[:, 1].split(counts)  # eval: no dropout
        pooled = f.feature_map.mean(dim=(2, 3))
        out = []
        for b, (props, h1, (m, p)) in enumerate(zip(f.proposals, f.h1.split(counts), frame_masks)):
            cls, offsets, log_var = head_sample(head, h1, m, p, design)  # [N, R, 2], [N, R, 24], ...
            probs = torch.softmax(cls, dim=-1)[..., 1].transpose(0, 1)  # [R, N]
            out.append(_fuse(model, props, probs, offsets, log_var, det_p[b], pooled[b], score_threshold))
        return out
    finally:
        model.train(was_training)


def _fuse(
    model: Detector,
    proposals: Tensor,
    probs: Tensor,
    offsets: Tensor,
    log_var: Tensor | None,
    det_p: Tensor,
    pooled: Tensor,
    score_threshold: float | None,
) -> McFrame:
    """Scores per proposal, then detections from the mean probability and mean corners."""
    corners = model.decode_corners(offsets, proposals).transpose(0, 1)  # [R, N, 8, 3]
    p, se, mi = classification_uncertainty(probs)
    r = corners.shape[0]
    # Eq. 4-5 by axis; their sum is total_variance(corners.flatten(-2)) up to the float
    # summation order, kept as it was so that stored TV scores do not move.
    tv_axis = axis_total_variance(corners)
    tv = tv_axis.sum(dim=-1)
    if log_var is not None:
        lv = log_var.transpose(0, 1)  # [R, N, 24]
        sigma2 = aleatoric_variance(lv, proposal_diagonal(proposals), mean_over_samples=True)
        ale = aleatoric_total(sigma2)
    else:
        sigma2, ale = None, torch.full((r,), float("nan"), dtype=probs.dtype, device=probs.device)
    mean_offsets = offsets.mean(dim=0)
    det = model.postprocess(proposals, p, mean_offsets, score_threshold=score_threshold)
    index = det.proposal_index
    low = model.postprocess(proposals, p, mean_offsets, score_threshold=LOW_FLOOR).proposal_index
    return McFrame(
        proposals=proposals, probs=probs, corners=corners, p=p, se=se, mi=mi, tv=tv,
        tv_axis=tv_axis, ale=ale, sigma2=sigma2, det_p=det_p, det_se=binary_entropy(det_p),
        boxes=det.boxes, scores=det.scores, det_corners=det.corners, index=index,
        pooled=pooled, low_index=low,
    )


@torch.no_grad()
def ensemble_predict(model: Detector, bev: Tensor, score_threshold: float | None = None) -> list[McFrame]:
    """A multi-head detector's members for ``bev [B, C, H, W]``, one :class:`McFrame` per
    frame with its K heads in place of MC passes (``probs [R, K]``; ``mi`` the members'
    disagreement, ``p`` their mean): each head one deterministic pass on the shared
    proposals. Detections from the members' mean probability and corners."""
    was_training = model.training
    model.eval()
    try:
        f = model.features(bev)
        counts = f.counts
        outs = [head(head.embed(f.rois)) for head in model.members]  # K x (cls, offsets, log_var)
        cls = torch.stack([o[0] for o in outs])  # [K, R, 2]
        offsets = torch.stack([o[1] for o in outs])
        log_var = None if outs[0][2] is None else torch.stack([o[2] for o in outs])
        probs = torch.softmax(cls, dim=-1)[..., 1]  # [K, R]
        pooled = f.feature_map.mean(dim=(2, 3))
        out = []
        for b, props in enumerate(f.proposals):
            lo, hi = sum(counts[:b]), sum(counts[: b + 1])
            lv = None if log_var is None else log_var[:, lo:hi]
            out.append(_fuse(model, props, probs[:, lo:hi].transpose(0, 1), offsets[:, lo:hi], lv,
                             probs[0, lo:hi], pooled[b], score_threshold))
        return out
    finally:
        model.train(was_training)


def mc_over_samples(
    model: Detector,
    samples: Sequence,
    n_samples: int,
    seed: int,
    batch_size: int = 4,
    score_threshold: float | None = None,
    progress=None,
    design: UncertaintyConfig | None = None,
    members: bool = False,
) -> list[McFrame]:
    """:func:`mc_predict` over many :class:`alwork.data.samples.Sample` in fixed-size batches
    (``members``: :func:`ensemble_predict` instead, the multi-head ensemble's frames).

    Each frame's masks derive from ``(seed, "mc", frame_id)``. Frames run on the model's
    device and come back on the CPU: a pool's results would otherwise hold GPU memory
    for every frame, and their readers (scores, numpy tables) work on the CPU anyway.
    """
    out: list[McFrame] = []
    for start in range(0, len(samples), batch_size):
        chunk = samples[start : start + batch_size]
        bev = torch.from_numpy(np.stack([s.bev for s in chunk])).to(model.device)
        if members:
            frames = ensemble_predict(model, bev, score_threshold)
        else:
            frames = mc_predict(model, bev, n_samples, seed, [s.frame_id for s in chunk], score_threshold,
                                design)
        out += [f.to("cpu") for f in frames]
        if progress is not None:
            progress(len(chunk))
    return out


def as_detections(frames: Sequence[McFrame]) -> list[ScoredBoxes]:
    """The fused MC detections in the format of :func:`alwork.eval.run.predict`."""
    return [ScoredBoxes(f.boxes.detach().cpu().numpy(), f.scores.detach().cpu().numpy()) for f in frames]
