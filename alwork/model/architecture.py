"""The detector's config: every size, threshold and weight of paper Sec. III in one place.

Defaults are the CPU configuration (width multiplier 0.25 -> backbone widths 16-32-64-128);
``width_multiplier = 1.0`` gives the paper's 64-128-256-512. Lengths are metres, so one
config serves any BEV resolution.

Variants (paper Sec. IV; docs/conventions.md section 3):

| variant               | log-variance head | MC-dropout at test |
| --------------------- | ----------------- | ------------------ |
| baseline              | no                | no                 |
| epistemic             | no                | yes                |
| aleatoric             | yes               | no                 |
| epistemic_aleatoric   | yes               | yes                |

Every variant *trains* with dropout ``dropout`` in the head, as the paper does; the
variant only decides whether the head predicts log variances and whether the test-time
scorer samples dropout masks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from alwork.errors import ConfigError

Variant = Literal["baseline", "epistemic", "aleatoric", "epistemic_aleatoric"]


@dataclass(frozen=True)
class ModelConfig:
    """Detector hyper-parameters; built from the ``[model]`` table with ``from_dict``."""

    variant: Variant = "epistemic"

    # Backbone (ResNet-8): stem conv + four residual blocks. The product of the strides is
    # the total stride the BEV grid must divide; the last map is up-sampled by `upsample`.
    width_multiplier: float = 0.25
    base_widths: tuple[int, int, int, int] = (64, 128, 256, 512)
    stem_stride: int = 2
    block_strides: tuple[int, int, int, int] = (1, 2, 2, 1)
    upsample: int = 2

    # Anchors: sides in metres (16, 32, 48 px at 0.1 m), ratios = x-extent / y-extent.
    anchor_sides: tuple[float, ...] = (1.6, 3.2, 4.8)
    anchor_ratios: tuple[float, ...] = (1.0, 0.5, 2.0)
    # Fixed z range (metres) that lifts a BEV box to a 3D proposal: ground at -1.73 up to
    # 1.9, which encloses cars, vans and trucks up to ~3.6 m.
    anchor_z_range: tuple[float, float] = (-1.73, 1.9)

    # RPN.
    rpn_fg_iou: float = 0.6
    rpn_bg_iou: float = 0.3
    rpn_batch_size: int = 256
    rpn_positive_fraction: float = 0.5
    rpn_pre_nms_top_n_train: int = 2000
    rpn_post_nms_top_n_train: int = 300
    rpn_pre_nms_top_n_test: int = 1000
    rpn_post_nms_top_n_test: int = 100
    rpn_nms_iou: float = 0.7
    rpn_min_size: float = 0.5  # metres; shorter decoded sides are dropped
    rpn_delta_clip: float = math.log(1000.0 / 16.0)  # cap on log-size deltas (exp overflow)
    rpn_smooth_l1_beta: float = 1.0 / 9.0

    # ROI head.
    roi_size: int = 7
    roi_sampling_ratio: int = 2  # bilinear samples per bin side, averaged
    # ROI align implementation (alwork/model/roi_align.py): "gather" (same values as the
    # original "grid_sample" to float rounding, ~5x cheaper forward + backward).
    roi_align: Literal["gather", "grid_sample"] = "gather"
    # Convolution weights (hence activations) in channels-last layout: oneDNN's preferred
    # layout on CPU, the same values to float rounding. At the default widths (16-128) the
    # eval forward is ~12 % faster and a training step the same; at the paper's (64-512)
    # the convolutions' backward is ~2.5x slower on a CPU without AVX-512, so
    # configs/paper.toml turns it off (scripts/bench_model.py, docs/model.md).
    channels_last: bool = True
    fc_width: int = 512
    dropout: float = 0.5
    # ROI heads on the shared backbone and RPN (a multi-head ensemble when > 1; each
    # trains on its own ROI sample; alwork.uncertainty.estimators).
    heads: int = 1
    head_fg_iou: float = 0.5
    head_bg_iou: float = 0.5
    # ROIs sampled per frame for the head's loss, a quarter of them positive (at most 16):
    # 64, chosen by Table I over 3 seeds (docs/model.md).
    head_batch_size: int = 64
    head_positive_fraction: float = 0.25
    head_add_gt_proposals: bool = True
    head_smooth_l1_beta: float = 1.0 / 9.0

    # Loss: (rpn_cls, rpn_reg, head_cls, head_reg) weights (g1..g4 of the paper).
    loss_weights: tuple[float, float, float, float] = (1.0, 0.05, 1.0, 0.05)
    log_var_clamp: tuple[float, float] = (-10.0, 10.0)

    # Inference.
    score_threshold: float = 0.5
    nms_iou: float = 0.1  # rotated BEV IoU
    max_detections: int = 50

    def __post_init__(self) -> None:
        def fail(field: str, why: str) -> None:
            raise ConfigError(f"model.{field}: {why}, got {getattr(self, field)!r}")

        if self.width_multiplier <= 0:
            fail("width_multiplier", "must be positive")
        if any(w < 1 for w in self.base_widths):
            fail("base_widths", "must be positive")
        for name in ("stem_stride", "upsample"):
            if getattr(self, name) < 1:
                fail(name, "must be at least 1")
        if any(s < 1 for s in self.block_strides):
            fail("block_strides", "must be at least 1")
        if self.total_stride % self.upsample:
            fail("upsample", f"must divide the total stride {self.total_stride}")
        if not self.anchor_sides or any(s <= 0 for s in self.anchor_sides):
            fail("anchor_sides", "must be a non-empty list of positive lengths")
        if not self.anchor_ratios or any(r <= 0 for r in self.anchor_ratios):
            fail("anchor_ratios", "must be a non-empty list of positive ratios")
        if not self.anchor_z_range[1] > self.anchor_z_range[0]:
            fail("anchor_z_range", "upper bound must exceed lower bound")
        for lo, hi in (("rpn_bg_iou", "rpn_fg_iou"), ("head_bg_iou", "head_fg_iou")):
            if not 0 <= getattr(self, lo) <= getattr(self, hi) <= 1:
                fail(hi, f"need 0 <= {lo} <= {hi} <= 1")
        for name in ("rpn_positive_fraction", "head_positive_fraction"):
            if not 0 < getattr(self, name) <= 1:
                fail(name, "must lie in (0, 1]")
        for name in (
            "rpn_batch_size", "rpn_pre_nms_top_n_train", "rpn_post_nms_top_n_train",
            "rpn_pre_nms_top_n_test", "rpn_post_nms_top_n_test", "roi_size",
            "roi_sampling_ratio", "fc_width", "head_batch_size", "max_detections", "heads",
        ):
            if getattr(self, name) < 1:
                fail(name, "must be at least 1")
        if self.roi_align not in ("gather", "grid_sample"):
            fail("roi_align", 'must be "gather" or "grid_sample"')
        if not 0 <= self.dropout < 1:
            fail("dropout", "must lie in [0, 1)")
        for name in ("rpn_nms_iou", "nms_iou", "score_threshold"):
            if not 0 <= getattr(self, name) <= 1:
                fail(name, "must lie in [0, 1]")
        if self.rpn_min_size < 0:
            fail("rpn_min_size", "must not be negative")
        if any(w < 0 for w in self.loss_weights):
            fail("loss_weights", "must not be negative")
        if not self.log_var_clamp[1] > self.log_var_clamp[0]:
            fail("log_var_clamp", "upper bound must exceed lower bound")

    @property
    def widths(self) -> tuple[int, ...]:
        """Backbone widths after the multiplier (0.25 -> 16-32-64-128)."""
        return tuple(max(1, round(w * self.width_multiplier)) for w in self.base_widths)

    @property
    def total_stride(self) -> int:
        """Down-sampling of the deepest map; the BEV H and W must be multiples of it."""
        return self.stem_stride * math.prod(self.block_strides)

    @property
    def feature_stride(self) -> int:
        """BEV cells per feature pixel after the up-sampling."""
        return self.total_stride // self.upsample

    @property
    def num_anchors(self) -> int:
        """Anchors per feature pixel."""
        return len(self.anchor_sides) * len(self.anchor_ratios)

    @property
    def aleatoric(self) -> bool:
        """Whether the head predicts 24 log variances."""
        return self.variant in ("aleatoric", "epistemic_aleatoric")

    @property
    def epistemic(self) -> bool:
        """Whether test-time scoring samples MC-dropout masks."""
        return self.variant in ("epistemic", "epistemic_aleatoric")
