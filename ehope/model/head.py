"""CenterPoint-style centre head (Yin et al. 2021) on the BEV neck output.

Two branches share one 3x3 conv: class heatmaps (one channel per nuScenes class, logits)
and a 10-channel regression code per cell (computed only at the cells that are read:
``HeadOutput.code_at``), in this order (``CODE``):
sub-pixel offset (dx, dy) in cells, z centre in metres, log size (w, l, h), yaw as
(sin, cos), and velocity (vx, vy) in m/s (learnable only from stacked sweeps, whose time
lag column the pillar encoder reads).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ehope.model.config import HeadConfig
from ehope.model.losses import gather_cells

CODE = ("dx", "dy", "z", "log_w", "log_l", "log_h", "sin", "cos", "vx", "vy")
CODE_SIZE = len(CODE)
# Heatmap bias so that sigmoid starts at 0.1: the focal loss is stable from step one (CenterNet).
HEATMAP_PRIOR = 0.1


class HeadOutput:
    """The head's maps: class heatmap logits (B, K, H, W) and the regression code.

    The code is read only at a few cells (the top-L peaks, the training targets), so it is
    computed where asked (``code_at``) from the shared features; the dense (B, 10, H, W) map
    (``regression``) is computed on first use only (an export's head maps, a test). Both give
    the same numbers: ``code_at`` runs the branch's 3x3 convolution as a matmul on each cell's
    3x3 neighbourhood. On the 128 x 128 grid of ``ehope_tiny_v2`` that skips two of the head's
    three 3x3 convolutions on the inference path (docs/detector.md, "Model v2").
    """

    def __init__(self, heatmap: torch.Tensor, regression: torch.Tensor | None = None, *,
                 shared: torch.Tensor | None = None, head: CenterHead | None = None):
        if regression is None and (shared is None or head is None):
            raise ValueError("HeadOutput needs a dense regression map, or the shared features and their head")
        self.heatmap = heatmap
        self._regression = regression
        self._shared = shared
        self._head = head

    @property
    def regression(self) -> torch.Tensor:
        """(B, 10, H, W) in CODE order."""
        if self._regression is None:
            self._regression = self._head.dense_regression(self._shared)
        return self._regression

    def code_at(self, cells: torch.Tensor) -> torch.Tensor:
        """(B, M) flat head-grid cells → (B, M, 10) regression code there."""
        if self._regression is not None:
            return gather_cells(self._regression, cells)
        return self._head.regression_at(self._shared, cells)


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
        shared = self.shared(x)
        return HeadOutput(self.heatmap(shared), shared=shared, head=self)

    def dense_regression(self, shared: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) shared features → (B, 10, H, W) code map."""
        return self._velocity_gate(self.regression(shared), dim=1)

    def regression_at(self, shared: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """The regression branch at (B, M) flat cells only: (B, M, 10), equal to ``dense_regression``
        gathered there. The 3x3 conv (zero padding, as ``nn.Conv2d(padding=1)``) becomes a matmul
        with each cell's 3x3 neighbourhood, the 1x1 output a linear layer."""
        conv, _, out = self.regression
        b, c, h, w = shared.shape
        padded = F.pad(shared, (1, 1, 1, 1)).reshape(b, c, (h + 2) * (w + 2))
        row, col = cells // w, cells % w  # (B, M)
        # Neighbour (dy, dx) of cell (row, col) sits at (row + 1 + dy, col + 1 + dx) in the padded
        # grid; the order (dy, dx) row-major matches the conv weight's (ky, kx).
        offsets = torch.arange(3, device=cells.device)
        rows = row[..., None, None] + offsets[:, None]  # (B, M, 3, 1)
        cols = col[..., None, None] + offsets[None, :]  # (B, M, 1, 3)
        flat = (rows * (w + 2) + cols).reshape(b, -1)  # (B, M * 9)
        patches = padded.gather(2, flat.unsqueeze(1).expand(b, c, flat.shape[1]))  # (B, C, M * 9)
        patches = patches.reshape(b, c, -1, 9).permute(0, 2, 1, 3).reshape(b, -1, c * 9)  # (B, M, C * 9)
        hidden = torch.relu(F.linear(patches, conv.weight.reshape(conv.out_channels, -1), conv.bias))
        code = F.linear(hidden, out.weight.reshape(out.out_channels, -1), out.bias)
        return self._velocity_gate(code, dim=-1)

    def _velocity_gate(self, code: torch.Tensor, dim: int) -> torch.Tensor:
        if self.config.velocity:
            return code
        kept, velocity = code.split([8, CODE_SIZE - 8], dim=dim)  # no velocity regressed: (vx, vy) = 0
        return torch.cat([kept, torch.zeros_like(velocity)], dim=dim)
