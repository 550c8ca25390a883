"""ResNet-8 BEV backbone (paper Sec. III-B): a stem conv, four residual blocks, x2 up-sampling.

With the default strides (stem 2, blocks 1-2-2-1) the deepest map has stride 8 and the
up-sampled output stride 4: a 240 x 192 BEV gives a [128, 60, 48] map at multiplier 0.25.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from alwork.model.architecture import ModelConfig


def conv_bn(c_in: int, c_out: int, kernel: int, stride: int) -> nn.Sequential:
    """Conv (no bias: BatchNorm supplies it) + BatchNorm."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
    )


class ResidualBlock(nn.Module):
    """Basic block: two 3x3 convs; a 1x1 projection on the shortcut when the shape changes."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = conv_bn(c_in, c_out, 3, stride)
        self.conv2 = conv_bn(c_out, c_out, 3, 1)
        self.shortcut = (
            conv_bn(c_in, c_out, 1, stride) if stride != 1 or c_in != c_out else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv2(F.relu(self.conv1(x)))
        return F.relu(y + self.shortcut(x))


class Backbone(nn.Module):
    """``[B, C_in, H, W]`` BEV -> ``[B, widths[-1], H / s, W / s]``, s = ``feature_stride``."""

    def __init__(self, in_channels: int, config: ModelConfig) -> None:
        super().__init__()
        widths = config.widths
        self.stem = nn.Sequential(conv_bn(in_channels, widths[0], 3, config.stem_stride), nn.ReLU())
        blocks = []
        c_in = widths[0]
        for c_out, stride in zip(widths, config.block_strides):
            blocks.append(ResidualBlock(c_in, c_out, stride))
            c_in = c_out
        self.blocks = nn.Sequential(*blocks)
        self.upsample = config.upsample
        self.out_channels = widths[-1]

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        x = self.blocks(self.stem(bev))
        if self.upsample == 1:
            return x
        # Parameter-free bilinear up-sampling, as MV3D: finer anchors/ROIs at no weight cost.
        return F.interpolate(x, scale_factor=self.upsample, mode="bilinear", align_corners=False)
