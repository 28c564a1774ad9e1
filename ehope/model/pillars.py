"""Pillar encoder (PointPillars, Lang et al. 2019) in plain torch: no compiled extensions.

Points are binned into vertical pillars on the ground-plane grid. Each point gets 10
features: x, y, z, intensity, time lag, its offset to the mean of its pillar's points
(3) and its offset to the pillar's centre (2). A PFN layer (linear, LayerNorm, ReLU)
lifts them to C channels, a max over each pillar's points gives one vector per pillar
(``scatter_reduce``), and the pillars are written into a dense BEV image with index ops.
Pillars hold any number of points ("dynamic" voxelisation), so nothing is dropped.

The ReLU and the max commute (max_i ReLU(h_i) = max(0, max_i h_i)), so the ReLU is the zero
the max-pool starts from, and the occupied pillars are found by counting points per grid
cell (the grid is small and fixed) rather than by sorting the points.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ehope.model.config import PillarConfig

POINT_FEATURES = 10  # x, y, z, intensity, time lag, 3 offsets to mean, 2 offsets to centre


def scatter_rows(base: torch.Tensor, index: torch.Tensor, src: torch.Tensor, reduce: str) -> torch.Tensor:
    """``base`` with row ``src[i]`` reduced into row ``index[i]`` for every i: ``reduce`` is
    "sum" or "amax" (the element-wise max, ``base`` taking part). The encoder's three
    per-pillar reductions (point counts, coordinate sums, the max-pool) go through here, so
    an export can swap in one whole-row operator for all three (``ehope.engine.export``)."""
    if reduce == "sum":
        return base.index_add(0, index, src)
    return base.scatter_reduce(0, index.view(-1, *([1] * (src.dim() - 1))).expand_as(src), src, reduce="amax",
                               include_self=True)


@dataclass
class Pillars:
    """Non-empty pillars of a batch of point clouds."""

    features: torch.Tensor  # (P, C) one vector per non-empty pillar
    batch: torch.Tensor  # (P,) long, frame index in the batch
    cell: torch.Tensor  # (P, 2) long, (ix, iy) grid indices
    counts: torch.Tensor  # (P,) long, points per pillar
    num_points: int  # points inside the range that were encoded


class PillarEncoder(nn.Module):
    """Points (N_i, 5) per frame → BEV pseudo-image (B, C, ny, nx)."""

    def __init__(self, config: PillarConfig):
        super().__init__()
        self.config = config
        self.nx, self.ny = config.grid_size
        self.register_buffer("range_min", torch.tensor(config.point_range[:3], dtype=torch.float32), persistent=False)
        self.register_buffer("range_max", torch.tensor(config.point_range[3:], dtype=torch.float32), persistent=False)
        self.register_buffer("pillar_size", torch.tensor(config.pillar_size, dtype=torch.float32), persistent=False)
        self.linear = nn.Linear(POINT_FEATURES, config.channels, bias=False)
        self.norm = nn.LayerNorm(config.channels)
        self.scatter_rows = scatter_rows

    def encode(self, points: list[torch.Tensor]) -> Pillars:
        """Per-pillar embeddings of a batch (the PFN layer and max-pool)."""
        device = self.range_min.device
        xyz_all, feat_all, batch_all = [], [], []
        for b, pts in enumerate(points):
            pts = torch.as_tensor(pts, dtype=torch.float32, device=device)
            if pts.ndim != 2 or pts.shape[1] < 4:
                raise ValueError(f"PillarEncoder: frame {b} points must be (N, >=4), got {tuple(pts.shape)}")
            xyz = pts[:, :3]
            # x, y, z, intensity and the time lag (if any) are all read: NaN fails the range test,
            # so only the last two need the finiteness test.
            keep = ((xyz >= self.range_min) & (xyz < self.range_max)).all(dim=1) & torch.isfinite(pts[:, 3:5]).all(dim=1)
            pts = pts[keep]
            intensity = pts[:, 3:4] * self.config.intensity_scale
            lag = pts[:, 4:5] if pts.shape[1] > 4 else torch.zeros_like(intensity)
            xyz_all.append(pts[:, :3])
            feat_all.append(torch.cat([intensity, lag], dim=1))
            batch_all.append(torch.full((len(pts),), b, dtype=torch.long, device=device))
        xyz = torch.cat(xyz_all)
        extra = torch.cat(feat_all)
        batch = torch.cat(batch_all)

        cell = ((xyz[:, :2] - self.range_min[:2]) / self.pillar_size).floor().long()
        cell[:, 0].clamp_(0, self.nx - 1)
        cell[:, 1].clamp_(0, self.ny - 1)
        key = (batch * self.ny + cell[:, 1]) * self.nx + cell[:, 0]
        # torch.unique(key, return_inverse=True, return_counts=True), by counting per cell.
        per_cell = self.scatter_rows(torch.zeros(len(points) * self.ny * self.nx, dtype=torch.long, device=device),
                                     key, torch.ones_like(key), "sum")
        occupied = per_cell > 0
        unique = torch.nonzero(occupied).flatten()
        inverse = (torch.cumsum(occupied, 0) - 1)[key]
        counts = per_cell[unique]
        num_pillars = len(unique)

        # Pillar means by index_add: the offset to the mean tells a point where it sits
        # among its neighbours, the offset to the centre where it sits in the cell.
        sums = self.scatter_rows(xyz.new_zeros(num_pillars, 3), inverse, xyz, "sum")
        mean = sums / counts.clamp(min=1).unsqueeze(1).to(xyz.dtype)
        centre = (cell.to(xyz.dtype) + 0.5) * self.pillar_size + self.range_min[:2]
        point_features = torch.cat([xyz, extra, xyz - mean[inverse], xyz[:, :2] - centre], dim=1)

        hidden = self.norm(self.linear(point_features))  # PFN before its ReLU: (N, C)
        # Max-pool of ReLU(hidden): the pool starts from zeros and takes them in.
        pooled = self.scatter_rows(hidden.new_zeros(num_pillars, hidden.shape[1]), inverse, hidden, "amax")
        pillar_batch = unique // (self.nx * self.ny)
        rem = unique % (self.nx * self.ny)
        pillar_cell = torch.stack([rem % self.nx, rem // self.nx], dim=1)
        return Pillars(pooled, pillar_batch, pillar_cell, counts, int(len(xyz)))

    def scatter(self, pillars: Pillars, batch_size: int) -> torch.Tensor:
        """Write pillar vectors into a dense (B, C, ny, nx) BEV image (empty cells are 0)."""
        c = pillars.features.shape[1]
        canvas = pillars.features.new_zeros(batch_size * self.ny * self.nx, c)
        flat = (pillars.batch * self.ny + pillars.cell[:, 1]) * self.nx + pillars.cell[:, 0]
        canvas = canvas.index_copy(0, flat, pillars.features)
        # The (B, C, H, W) view of the pixel-major canvas is channels-last in memory; left so
        # (no copy to NCHW), the convolutions run faster on it (benchmarks/results/bev_layout.json).
        return canvas.view(batch_size, self.ny, self.nx, c).permute(0, 3, 1, 2)

    def forward(self, points: list[torch.Tensor]) -> tuple[torch.Tensor, Pillars]:
        pillars = self.encode(points)
        return self.scatter(pillars, len(points)), pillars

    @torch.no_grad()
    def embed(self, points) -> torch.Tensor:
        """(P, C) per-pillar embeddings of one frame: the ``stem`` feature space of the LID monitor."""
        return self.encode([points]).features
