"""The detector of Feng et al. (ITSC 2018, Sec. III): BEV -> ResNet-8 -> RPN -> ROI align ->
ROI head with dropout -> corners.

    bev [B, C, H, W] --backbone--> feature map [B, Cf, H/4, W/4]
        --rpn--> objectness / deltas per anchor --propose--> proposals, per frame [R_b, 4]
        --roi_align--> [R, Cf, S, S] --head.embed--> h1 [R, F]           (= Detector.features)
        --head (dropout)--> cls [R, 2], offsets [R, 24], log_var [R, 24]
        --postprocess--> boxes [D, 7], scores [D], corners [D, 8, 3] per frame

Everything before ``h1`` holds no dropout, so MC-dropout computes :meth:`Detector.features`
once and then calls ``detector.head.sample(features.h1, n, generator)``;
:meth:`Detector.postprocess` turns (mean) scores and offsets into detections.

Training (``model.train()``) returns the loss dict
``{rpn_cls, rpn_reg, head_cls, head_reg, total}``, total = sum of g_i * term_i; all
variants train with the head's dropout (the paper does). Matching uses axis-aligned BEV
IoU between anchors / proposals and the axis-aligned envelope of each ground-truth box;
during training the envelopes also join the proposals (Faster R-CNN practice), so every
vehicle has positive ROIs from the first step. Randomness (anchor / ROI sampling, dropout
masks) comes from the ``generator`` the caller passes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from alwork.data.bev import BevGrid
from alwork.errors import ConfigError
from alwork.geometry_torch import boxes_from_corners, iou_aligned, nms_bev
from alwork.model import losses
from alwork.model.anchors import anchor_shapes, bev_envelope, grid_anchor_iou, grid_anchors
from alwork.model.backbone import Backbone
from alwork.model.architecture import ModelConfig
from alwork.model.head import Head
from alwork.model.roi_align import roi_align
from alwork.model.rpn import RpnHead, propose
from alwork.model.targets import (
    FOREGROUND,
    decode_corners,
    encode_corners,
    encode_deltas,
    match,
    proposal_diagonal,
    sample_balanced,
)



class ScoredBoxes(NamedTuple):
    """One frame's detections as evaluation reads them: ``boxes [D, 7]`` (LiDAR frame,
    metres) and ``scores [D]`` vehicle probability, numpy."""

    boxes: np.ndarray
    scores: np.ndarray


class Detections(NamedTuple):
    """One frame's detections, D of its R proposals (what :meth:`Detector.postprocess` gives).

    ``boxes [D, 7]`` (LiDAR frame, metres; the least-squares box of ``corners``),
    ``scores [D]`` vehicle probability, ``corners [D, 8, 3]`` the regressed corners (metres),
    ``diag [D]`` the proposals' BEV diagonals (metres), ``proposal_index [D]`` rows of
    ``proposals [R, 4]``, and ``log_var [D, 24]`` (offset units: times ``diag**2`` a
    variance in m^2) for the aleatoric variants, else None.
    """

    boxes: Tensor
    scores: Tensor
    corners: Tensor
    diag: Tensor
    proposal_index: Tensor
    proposals: Tensor
    log_var: Tensor | None = None


@dataclass
class DetectorFeatures:
    """What every MC-dropout pass shares.

    feature_map: ``[B, Cf, Hf, Wf]``; proposals / proposal_scores: B tensors ``[R_b, 4]``
    (xyxy, metres) / ``[R_b]`` (RPN logits); h1: ``[R, F]``, ReLU(fc1) of the frames'
    ROIs concatenated in frame order, before any dropout; rois: the pooled ROI features
    ``[R, Cf, S, S]`` (what every head of an ensemble embeds).
    """

    feature_map: Tensor
    proposals: list[Tensor]
    proposal_scores: list[Tensor]
    h1: Tensor
    rois: Tensor | None = None  # [R, Cf, S, S] the pooled ROI features h1 is made from

    @property
    def counts(self) -> list[int]:
        """R_b per frame, to split ``[R, ...]`` head outputs with ``torch.split``."""
        return [p.shape[0] for p in self.proposals]


def check_grid(config: ModelConfig, grid: BevGrid) -> None:
    """The BEV must tile into whole deepest-level pixels; else one ConfigError."""
    s = config.total_stride
    if grid.height % s or grid.width % s:
        raise ConfigError(
            f"grid: BEV size {grid.height} x {grid.width} cells is not divisible by the "
            f"backbone's total stride {s}; change grid ranges/resolution or model strides"
        )


class Detector(nn.Module):
    """Two-stage LiDAR BEV vehicle detector for one BEV grid."""

    def __init__(self, config: ModelConfig, grid: BevGrid) -> None:
        super().__init__()
        check_grid(config, grid)
        self.config = config
        self.grid = grid
        self.backbone = Backbone(grid.channels, config)
        self.rpn = RpnHead(self.backbone.out_channels, config.num_anchors)
        self.head = Head(
            in_features=self.backbone.out_channels * config.roi_size**2,
            width=config.fc_width,
            dropout=config.dropout,
            aleatoric=config.aleatoric,
            log_var_clamp=config.log_var_clamp,
        )
        self.feature_size = (grid.height // config.feature_stride, grid.width // config.feature_stride)
        shapes = anchor_shapes(config.anchor_sides, config.anchor_ratios)
        anchors = grid_anchors(self.feature_size, grid.x_range, grid.y_range, shapes)
        # Not saved in checkpoints: derived from config + grid, and moves with .to(device).
        self.register_buffer("anchors", anchors, persistent=False)
        self.register_buffer("anchor_extents", shapes, persistent=False)
        # Ensemble members beyond the first head, built last so that the rest of the
        # detector draws the same initial weights whatever the number of heads.
        self.extra_heads = nn.ModuleList(
            Head(self.head.fc1.in_features, config.fc_width, config.dropout, config.aleatoric,
                 config.log_var_clamp)
            for _ in range(config.heads - 1)
        )
        if config.channels_last:
            # Only 4-D weights change layout; a convolution follows its weight's layout,
            # and .to(device), load_state_dict and Adam's state all preserve it.
            self.to(memory_format=torch.channels_last)

    # ---- shared steps -------------------------------------------------------------------

    def _check_input(self, bev: Tensor) -> None:
        if bev.dim() != 4 or tuple(bev.shape[1:]) != self.grid.shape:
            raise ValueError(f"Detector: expected BEV [B, {', '.join(map(str, self.grid.shape))}], got {tuple(bev.shape)}")

    def _propose(self, objectness: Tensor, deltas: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        c = self.config
        pre, post = (
            (c.rpn_pre_nms_top_n_train, c.rpn_post_nms_top_n_train)
            if self.training
            else (c.rpn_pre_nms_top_n_test, c.rpn_post_nms_top_n_test)
        )
        boxes, scores = [], []
        for b in range(objectness.shape[0]):
            p, s = propose(
                self.anchors, objectness[b].detach(), deltas[b].detach(), self.grid.x_range,
                self.grid.y_range, pre, post, c.rpn_nms_iou, c.rpn_min_size, c.rpn_delta_clip,
            )
            boxes.append(p)
            scores.append(s)
        return boxes, scores

    @property
    def device(self) -> torch.device:
        """Where the detector's weights are: inputs go here (``.to(model.device)``)."""
        return self.anchors.device

    def _pool(self, feature_map: Tensor, rois: list[Tensor]) -> Tensor:
        c = self.config
        # ROI align samples at the ROIs' coordinates in the map's dtype; under bf16
        # autocast that would round 60 m to a quarter metre, so it pools in float32
        # (a no-op without autocast) and only fc1 after it runs in bf16 again.
        return roi_align(
            feature_map.float(), rois, self.grid.x_range, self.grid.y_range, c.roi_size,
            c.roi_sampling_ratio, method=c.roi_align,
        )

    def features(self, bev: Tensor) -> DetectorFeatures:
        """Backbone, proposals and ``h1`` for ``bev [B, C, H, W]`` (train or test top-k by mode)."""
        self._check_input(bev)
        feature_map = self.backbone(bev)
        objectness, deltas = self.rpn(feature_map)
        proposals, scores = self._propose(objectness, deltas)
        rois = self._pool(feature_map, proposals)
        return DetectorFeatures(feature_map, proposals, scores, self.head.embed(rois), rois)

    def features_rpn_dropout(self, feature_map: Tensor, mask: Tensor) -> DetectorFeatures:
        """:meth:`features` from a computed ``feature_map [B, Cf, Hf, Wf]`` with the RPN
        head's conv output multiplied by ``mask [B, Cf, 1, 1]`` (an inverted-dropout keep
        mask, already scaled): one MC pass whose proposals vary with the mask."""
        objectness, deltas = self.rpn(feature_map, mask)
        proposals, scores = self._propose(objectness, deltas)
        rois = self._pool(feature_map, proposals)
        return DetectorFeatures(feature_map, proposals, scores, self.head.embed(rois), rois)

    def decode_corners(self, offsets: Tensor, proposals: Tensor) -> Tensor:
        """Corners ``[..., R, 8, 3]`` (metres) from offsets ``[..., R, 24]``, proposals ``[R, 4]``."""
        return decode_corners(offsets, proposals, self.config.anchor_z_range)

    def postprocess(
        self,
        proposals: Tensor,
        scores: Tensor,
        offsets: Tensor,
        log_var: Tensor | None = None,
        score_threshold: float | None = None,
    ) -> Detections:
        """One frame's detections from per-proposal vehicle probabilities and offsets.

        Args:
            proposals: ``[R, 4]``; scores: ``[R]`` vehicle probability (a single pass's
                softmax or an MC mean); offsets, log_var: ``[R, 24]``.

        Keeps scores >= ``score_threshold`` (None: the config's; a lower floor serves AP
        curves) with a non-degenerate fitted box, then rotated BEV NMS at ``nms_iou``, at
        most ``max_detections``.
        """
        c = self.config
        corners = self.decode_corners(offsets, proposals)
        boxes = boxes_from_corners(corners)
        floor = c.score_threshold if score_threshold is None else score_threshold
        ok = (scores >= floor) & (boxes[:, 3:6] > 0).all(dim=1) & torch.isfinite(boxes).all(dim=1)
        index = torch.nonzero(ok).flatten()
        keep = nms_bev(boxes[index], scores[index], c.nms_iou, max_keep=c.max_detections)
        index = index[keep]
        return Detections(
            boxes=boxes[index], scores=scores[index], corners=corners[index],
            diag=proposal_diagonal(proposals[index]), proposal_index=index, proposals=proposals,
            log_var=None if log_var is None else log_var[index],
        )

    # ---- training targets ---------------------------------------------------------------

    def _rpn_losses(
        self, objectness: Tensor, deltas: Tensor, gt: list[Tensor], generator: torch.Generator
    ) -> tuple[Tensor, Tensor]:
        c = self.config
        logits, labels, pred, target = [], [], [], []
        for b, boxes in enumerate(gt):
            env = bev_envelope(boxes)
            iou = grid_anchor_iou(
                env, self.feature_size, self.grid.x_range, self.grid.y_range, self.anchor_extents, self.anchors
            )  # = iou_aligned(self.anchors, env), computed near the boxes only
            lab, matched = match(iou, c.rpn_fg_iou, c.rpn_bg_iou, allow_low_quality=True)
            pos, neg = sample_balanced(lab, c.rpn_batch_size, c.rpn_positive_fraction, generator)
            idx = torch.cat((pos, neg))
            logits.append(objectness[b, idx])
            labels.append((lab[idx] == FOREGROUND).long())
            pred.append(deltas[b, pos])
            target.append(encode_deltas(self.anchors[pos], env[matched[pos]]))
        cls = losses.objectness_loss(torch.cat(logits), torch.cat(labels))
        reg = losses.box_loss(torch.cat(pred), torch.cat(target), c.rpn_smooth_l1_beta)
        return cls, reg

    def _sample_rois(
        self, proposals: list[Tensor], gt: list[Tensor], generator: torch.Generator
    ) -> tuple[list[Tensor], Tensor, Tensor]:
        """Per-frame sampled ROIs (positives first), their 0/1 labels ``[R]`` and the corner
        targets ``[P, 24]`` of the positives, frames in order."""
        c = self.config
        rois, labels, targets = [], [], []
        for props, boxes in zip(proposals, gt):
            env = bev_envelope(boxes)
            cand = torch.cat((props, env)) if c.head_add_gt_proposals else props
            lab, matched = match(iou_aligned(cand, env), c.head_fg_iou, c.head_bg_iou)
            pos, neg = sample_balanced(lab, c.head_batch_size, c.head_positive_fraction, generator)
            rois.append(cand[torch.cat((pos, neg))])
            labels.append(torch.cat((torch.ones_like(pos), torch.zeros_like(neg))))
            targets.append(encode_corners(boxes[matched[pos]], cand[pos], c.anchor_z_range))
        return rois, torch.cat(labels), torch.cat(targets)

    def _head_losses(self, head: Head, feature_map: Tensor, proposals: list[Tensor], gt: list[Tensor],
                     generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """One head's classification and corner losses on ROIs it samples from ``proposals``."""
        c = self.config
        rois, labels, corner_targets = self._sample_rois(proposals, gt, generator)
        h1 = head.embed(self._pool(feature_map, rois))
        cls, offsets, log_var = head(h1, generator=generator)
        pos = labels == FOREGROUND  # positives lead each frame's block; a mask keeps it general
        head_cls = losses.class_loss(cls, labels)
        head_reg = losses.corner_loss(
            offsets[pos], corner_targets, None if log_var is None else log_var[pos],
            c.head_smooth_l1_beta, c.log_var_clamp,
        )
        return head_cls, head_reg

    @property
    def members(self) -> list[Head]:
        """Every ROI head: ``head`` first, then the ensemble's further heads."""
        return [self.head, *self.extra_heads]

    def losses(self, bev: Tensor, targets: list[Tensor], generator: torch.Generator) -> dict[str, Tensor]:
        """Loss dict for ``bev [B, C, H, W]`` and B ground-truth sets ``[G_b, 7]`` (vehicles)."""
        self._check_input(bev)
        if len(targets) != bev.shape[0]:
            raise ValueError(f"Detector: {len(targets)} target sets for a batch of {bev.shape[0]}")
        c = self.config
        gt = [t.to(device=bev.device, dtype=bev.dtype).reshape(-1, 7) for t in targets]

        feature_map = self.backbone(bev)
        objectness, deltas = self.rpn(feature_map)
        rpn_cls, rpn_reg = self._rpn_losses(objectness, deltas, gt, generator)

        proposals, _ = self._propose(objectness, deltas)
        head_cls, head_reg = self._head_losses(self.head, feature_map, proposals, gt, generator)
        if len(self.extra_heads):
            # Each further head samples its own ROIs (its own batch of the proposals) and
            # dropout masks, from a generator seeded by the step's stream.
            cls_terms, reg_terms = [head_cls], [head_reg]
            for head in self.extra_heads:
                seed = int(torch.randint(0, 2**62, (1,), generator=generator))
                g = torch.Generator(device=generator.device).manual_seed(seed)
                k_cls, k_reg = self._head_losses(head, feature_map, proposals, gt, g)
                cls_terms.append(k_cls)
                reg_terms.append(k_reg)
            head_cls, head_reg = torch.stack(cls_terms).mean(), torch.stack(reg_terms).mean()
        g1, g2, g3, g4 = c.loss_weights
        total = g1 * rpn_cls + g2 * rpn_reg + g3 * head_cls + g4 * head_reg
        return {"rpn_cls": rpn_cls, "rpn_reg": rpn_reg, "head_cls": head_cls, "head_reg": head_reg, "total": total}

    # ---- entry point --------------------------------------------------------------------

    def forward(
        self,
        bev: Tensor,
        targets: list[Tensor] | None = None,
        generator: torch.Generator | None = None,
        score_threshold: float | None = None,
    ) -> dict[str, Tensor] | list[Detections]:
        """Train mode: the loss dict (``targets`` and ``generator`` required).
        Eval mode: one deterministic pass -> :class:`Detections` per frame (see
        :meth:`postprocess`; ``score_threshold`` overrides the config's floor, e.g. lower
        for AP)."""
        if self.training:
            if targets is None or generator is None:
                raise ValueError("Detector: training needs targets (list of [G, 7]) and a torch.Generator")
            return self.losses(bev, targets, generator)
        f = self.features(bev)
        cls, offsets, log_var = self.head(f.h1)
        probs = torch.softmax(cls, dim=-1)[:, 1]
        out = []
        counts = f.counts
        per_frame = zip(
            f.proposals, probs.split(counts), offsets.split(counts),
            log_var.split(counts) if log_var is not None else [None] * len(counts),
        )
        for props, p, o, lv in per_frame:
            out.append(self.postprocess(props, p, o, lv, score_threshold=score_threshold))
        return out
