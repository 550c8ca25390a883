"""Region proposal network (Faster R-CNN, paper Sec. III-B): objectness and axis-aligned
box deltas for every anchor, then proposals per frame.

Proposals: decode all anchors, clip to the grid, drop boxes with a side under
``min_size``, keep the ``pre_nms_top_n`` best by objectness, axis-aligned NMS, keep the
``post_nms_top_n`` best. They are detached: the head's loss does not flow into the RPN
through box coordinates (as in Faster R-CNN's approximate joint training).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from alwork.geometry_torch import nms_aligned
from alwork.model.targets import decode_deltas


class RpnHead(nn.Module):
    """3x3 conv + ReLU, then 1x1 convs to A objectness logits and 4A deltas per pixel."""

    def __init__(self, channels: int, num_anchors: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)
        self.objectness = nn.Conv2d(channels, num_anchors, 1)
        self.deltas = nn.Conv2d(channels, 4 * num_anchors, 1)
        self.num_anchors = num_anchors

    def forward(self, features: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``[B, C, Hf, Wf]`` -> objectness ``[B, Hf*Wf*A]``, deltas ``[B, Hf*Wf*A, 4]``.

        Flattened in ``(i, j, a)`` order, matching :func:`alwork.model.anchors.grid_anchors`.
        ``mask`` (``[B, C, 1, 1]``, MC-dropout at test time only): multiplies the conv's
        output channels before the two 1x1 convs.
        """
        x = F.relu(self.conv(features))
        if mask is not None:
            x = x * mask.to(x.dtype)
        b, _, hf, wf = x.shape
        a = self.num_anchors
        logits = self.objectness(x).permute(0, 2, 3, 1).reshape(b, hf * wf * a)
        deltas = self.deltas(x).view(b, a, 4, hf, wf).permute(0, 3, 4, 1, 2).reshape(b, hf * wf * a, 4)
        return logits, deltas


@torch.no_grad()
def propose(
    anchors: Tensor,
    objectness: Tensor,
    deltas: Tensor,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    pre_nms_top_n: int,
    post_nms_top_n: int,
    nms_iou: float,
    min_size: float,
    delta_clip: float,
) -> tuple[Tensor, Tensor]:
    """One frame's proposals ``[R, 4]`` (xyxy, metres) and objectness logits ``[R]``.

    Args:
        anchors: ``[A, 4]``; objectness: ``[A]`` logits; deltas: ``[A, 4]``.
    """
    boxes = decode_deltas(anchors, deltas, delta_clip)
    lo = boxes.new_tensor([x_range[0], y_range[0], x_range[0], y_range[0]])
    hi = boxes.new_tensor([x_range[1], y_range[1], x_range[1], y_range[1]])
    boxes = torch.minimum(torch.maximum(boxes, lo), hi)
    size = boxes[:, 2:] - boxes[:, :2]
    # Also drops non-finite boxes: NaN fails every comparison.
    big = (size >= max(min_size, 1e-6)).all(dim=1)
    boxes, scores = boxes[big], objectness[big]
    top = torch.topk(scores, min(pre_nms_top_n, scores.numel())).indices
    boxes, scores = boxes[top], scores[top]
    keep = nms_aligned(boxes, scores, nms_iou, max_keep=post_nms_top_n)
    return boxes[keep], scores[keep]
