"""Detections per sample, for the clustering fusion (``[uncertainty] fusion = "cluster"``).

Each MC-dropout pass (or each ensemble member) gives its own detections after its own
NMS; :func:`alwork.uncertainty.ensemble.cluster_detections` then merges them. With ``rpn`` among the
dropout layers, pass n also multiplies the RPN head's conv channels by a keep-mask
(drawn from ``(seed, "mc", "rpn", frame)``), so its proposals, ROI features and
everything after differ from the other passes': the backbone runs once, the RPN,
proposals, ROI pooling and head N times, about N times the cost of one pass after the
backbone. Without ``rpn`` the passes share one set of proposals and only the head's
tail runs N times, as in :func:`alwork.uncertainty.mc.mc_predict`, plus an NMS per pass.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from alwork.uncertainty.ensemble import Clusters, cluster_detections
from alwork.uncertainty.estimators import UncertaintyConfig
from alwork.uncertainty.mc import design_masks, head_sample
from alwork.model import Detector
from alwork.seeding import torch_generator

__all__ = ["pass_detections", "member_detections", "fused_clusters", "clusters_over_samples"]

Boxes = tuple[np.ndarray, np.ndarray]  # boxes [D, 7], scores [D]


def _numpy(det) -> Boxes:
    return det.boxes.detach().double().cpu().numpy(), det.scores.detach().double().cpu().numpy()


def _head_passes(model: Detector, props: Tensor, h1: Tensor, design: UncertaintyConfig, n: int,
                 g: torch.Generator, floor: float) -> list[Boxes]:
    masks, p = design_masks(model.head, design, n, h1.shape[0], g, h1.device)
    cls, offsets, _ = head_sample(model.head, h1, masks, p, design)  # [N, R, 2], [N, R, 24]
    probs = torch.softmax(cls, dim=-1)[..., 1]
    return [_numpy(model.postprocess(props, probs[i], offsets[i], score_threshold=floor)) for i in range(n)]


@torch.no_grad()
def pass_detections(model: Detector, bev: Tensor, n: int, seed: int, keys: Sequence[str | int],
                    design: UncertaintyConfig, floor: float) -> list[list[Boxes]]:
    """Per frame of ``bev [B, C, H, W]``, the N passes' detections (vehicle probability
    >= ``floor``, after NMS), each ``(boxes [D, 7], scores [D])`` numpy. Head masks derive
    from ``(seed, "mc", key)`` as in :func:`alwork.uncertainty.mc.mc_predict`."""
    was_training = model.training
    model.eval()
    try:
        gens = [torch_generator(seed, "mc", k) for k in keys]
        if not design.samples_rpn:
            f = model.features(bev)
            return [_head_passes(model, props, h1, design, n, g, floor)
                    for props, h1, g in zip(f.proposals, f.h1.split(f.counts), gens)]
        feature_map = model.backbone(bev)
        rate = design.rate(model.head.p)
        rpn_gens = [torch_generator(seed, "mc", "rpn", k) for k in keys]
        channels = model.rpn.conv.out_channels
        out: list[list[Boxes]] = [[] for _ in keys]
        for _ in range(n):
            keep = torch.stack([(torch.rand(channels, generator=g) >= rate).float() for g in rpn_gens])
            mask = (keep / (1.0 - rate)).view(len(keys), channels, 1, 1).to(feature_map.device)
            f = model.features_rpn_dropout(feature_map, mask)
            for b, (props, h1, g) in enumerate(zip(f.proposals, f.h1.split(f.counts), gens)):
                out[b] += _head_passes(model, props, h1, design, 1, g, floor)
        return out
    finally:
        model.train(was_training)


@torch.no_grad()
def member_detections(models: Sequence[Detector], bev: Tensor, floor: float) -> list[list[Boxes]]:
    """Per frame, each detector's (a deep ensemble's member's) deterministic detections
    at vehicle probability >= ``floor``."""
    per_member = []
    for m in models:
        was_training = m.training
        m.eval()
        try:
            per_member.append([_numpy(d) for d in m(bev, score_threshold=floor)])
        finally:
            m.train(was_training)
    return [list(frame) for frame in zip(*per_member)]


def fused_clusters(samples: Sequence[Boxes], iou_threshold: float) -> Clusters:
    """:func:`alwork.uncertainty.ensemble.cluster_detections` of one frame's samples."""
    return cluster_detections([b for b, _ in samples], [s for _, s in samples], iou_threshold)


def clusters_over_samples(model: Detector, samples: Sequence, n: int, seed: int, design: UncertaintyConfig,
                          floor: float, batch_size: int = 4) -> list[Clusters]:
    """:func:`pass_detections` clustered per frame, over :class:`alwork.data.samples.Sample`
    in fixed-size batches (masks per frame id, so batching does not change a result)."""
    out: list[Clusters] = []
    for start in range(0, len(samples), batch_size):
        chunk = samples[start : start + batch_size]
        bev = torch.from_numpy(np.stack([s.bev for s in chunk])).to(model.device)
        for frame in pass_detections(model, bev, n, seed, [s.frame_id for s in chunk], design, floor):
            out.append(fused_clusters(frame, design.cluster_iou))
    return out
