"""CenterPoint-style centre head (Yin et al. 2021) on the BEV neck output.

Two branches share one 3x3 conv: class heatmaps (one channel per nuScenes class, logits)
and a 10-channel regression code per cell, in this order (``CODE``):
sub-pixel offset (dx, dy) in cells, z centre in metres, log size (w, l, h), yaw as
(sin, cos), and velocity (vx, vy) in m/s (learnable only from stacked sweeps, whose time
lag column the pillar encoder reads).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ehope.model.config import HeadConfig

CODE = ("dx", "dy", "z", "log_w", "log_l", "log_h", "sin", "cos", "vx", "vy")
CODE_SIZE = len(CODE)
# Heatmap bias so that sigmoid starts at 0.1: the focal loss is stable from step one (CenterNet).
HEATMAP_PRIOR = 0.1


@dataclass
class HeadOutput:
    heatmap: torch.Tensor  # (B, K, H, W) logits
    regression: torch.Tensor  # (B, 10, H, W) in CODE order


class CenterHead(nn.Module):
    def __init__(self, in_channels: int, config: HeadConfig):
        super().__init__()
        c = config.channels
        self.config = config
        self.shared = nn.Sequential(nn.Conv2d(in_channels, c, 3, padding=1, bias=False),
                                    nn.GroupNorm(8 if c % 8 == 0 else 1, c), nn.ReLU(inplace=True))
        self.heatmap = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True),
                                     nn.Conv2d(c, config.num_classes, 1))
        self.regression = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True),
                                        nn.Conv2d(c, CODE_SIZE, 1))
        nn.init.constant_(self.heatmap[-1].bias, -math.log((1 - HEATMAP_PRIOR) / HEATMAP_PRIOR))

    def forward(self, x: torch.Tensor) -> HeadOutput:
        x = self.shared(x)
        reg = self.regression(x)
        if not self.config.velocity:
            reg = torch.cat([reg[:, :8], torch.zeros_like(reg[:, 8:])], dim=1)
        return HeadOutput(self.heatmap(x), reg)
