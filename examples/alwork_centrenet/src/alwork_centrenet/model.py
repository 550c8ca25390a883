"""A single-stage centre-heatmap detector: a small conv body, dropout, K heads.

Each head predicts a ``[H, W]`` logit map of vehicle centres. The heads share the body
and differ by their initial weights, so they disagree where the data do not pin them
down; with dropout kept on at scoring time, T passes x K heads give T * K samples of the
heatmap, from which the backend computes entropy and mutual information.
"""

from __future__ import annotations

import torch
from torch import nn


class CentreNet(nn.Module):
    def __init__(self, in_channels: int = 3, width: int = 16, heads: int = 2, dropout: float = 0.3) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=2, dilation=2), nn.ReLU(),
        )
        self.dropout = nn.Dropout2d(dropout)
        self.heads = nn.ModuleList(nn.Conv2d(width, 1, 1) for _ in range(heads))
        for head in self.heads:  # start near a low prior of a centre per cell
            nn.init.constant_(head.bias, -3.0)

    def features(self, bev: torch.Tensor) -> torch.Tensor:
        """``[B, width, H, W]`` body features of ``[B, C, H, W]`` BEV grids."""
        return self.body(bev)

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits [B, K, H, W], pooled features [B, width])``."""
        f = self.features(bev)
        d = self.dropout(f)
        return torch.cat([head(d) for head in self.heads], dim=1), f.mean(dim=(2, 3))
