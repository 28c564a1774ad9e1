"""Training targets for the centre head: Gaussian heatmaps and regression codes.

Each ground-truth box inside the head grid splats a 2-D Gaussian on its class heatmap at
the cell holding its centre. The radius follows CenterNet/CenterPoint: the largest shift
of a box of that footprint (in cells) that keeps IoU ≥ ``gaussian_overlap`` with itself,
floored at ``min_radius``; sigma = (2r + 1) / 6. Overlapping Gaussians take the maximum,
so every centre cell is exactly 1 (the focal loss's positives).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ehope.model.config import EHopeConfig
from ehope.model.head import CODE_SIZE
from ehope.structures import Boxes


def gaussian_radius(length: float, width: float, min_overlap: float = 0.1) -> float:
    """CenterNet radius for a (length x width) footprint in cells (the form CenterPoint uses).

    Three cases (both corners moved inwards, outwards, or one each) each give a quadratic
    in the radius; the smallest root keeps every case above ``min_overlap``.
    """
    h, w, o = float(length), float(width), float(min_overlap)
    b1 = h + w
    c1 = w * h * (1 - o) / (1 + o)
    r1 = (b1 + math.sqrt(b1 * b1 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - o) * w * h
    r2 = (b2 + math.sqrt(b2 * b2 - 16 * c2)) / 2
    a3 = 4 * o
    b3 = -2 * o * (h + w)
    c3 = (o - 1) * w * h
    r3 = (b3 + math.sqrt(b3 * b3 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heatmap: torch.Tensor, cx: int, cy: int, radius: int) -> None:
    """Max-merge a Gaussian of ``radius`` cells centred on (cx, cy) into ``heatmap`` (H, W)."""
    sigma = (2 * radius + 1) / 6.0
    h, w = heatmap.shape
    x0, x1 = max(0, cx - radius), min(w, cx + radius + 1)
    y0, y1 = max(0, cy - radius), min(h, cy + radius + 1)
    if x0 >= x1 or y0 >= y1:
        return
    ys = torch.arange(y0, y1, dtype=heatmap.dtype, device=heatmap.device) - cy
    xs = torch.arange(x0, x1, dtype=heatmap.dtype, device=heatmap.device) - cx
    g = torch.exp(-(ys[:, None] ** 2 + xs[None, :] ** 2) / (2 * sigma * sigma))
    heatmap[y0:y1, x0:x1] = torch.maximum(heatmap[y0:y1, x0:x1], g)


def encode_boxes(boxes: Boxes, config: EHopeConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes → (cells (N, 2) int ix, iy; codes (N, 10); inside (N,) bool) on the head grid."""
    x0, y0 = config.pillars.point_range[0], config.pillars.point_range[1]
    sx, sy = config.head_cell
    nx, ny = config.head_grid
    fx = (boxes.center[:, 0] - x0) / sx
    fy = (boxes.center[:, 1] - y0) / sy
    ix, iy = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    size = np.maximum(boxes.size, 1e-3)
    codes = np.stack([
        fx - ix, fy - iy, boxes.center[:, 2],
        np.log(size[:, 0]), np.log(size[:, 1]), np.log(size[:, 2]),
        np.sin(boxes.yaw), np.cos(boxes.yaw),
        boxes.velocity[:, 0], boxes.velocity[:, 1],
    ], axis=1)
    return np.stack([ix, iy], axis=1), codes, inside


@dataclass
class HeadTargets:
    heatmap: torch.Tensor  # (B, K, H, W) in [0, 1], 1 at centres
    index: torch.Tensor  # (B, M) long, flat cell iy * W + ix
    mask: torch.Tensor  # (B, M) bool, which of the M slots hold a box
    code: torch.Tensor  # (B, M, 10) regression targets in CODE order
    label: torch.Tensor  # (B, M) long


def build_targets(boxes_per_frame: list[Boxes], config: EHopeConfig, device="cpu") -> HeadTargets:
    """Heatmap and regression targets for a batch (boxes in the ego frame)."""
    nx, ny = config.head_grid
    k = config.head.num_classes
    m = config.head.max_objects
    b = len(boxes_per_frame)
    heatmap = torch.zeros(b, k, ny, nx)
    index = torch.zeros(b, m, dtype=torch.long)
    mask = torch.zeros(b, m, dtype=torch.bool)
    code = torch.zeros(b, m, CODE_SIZE)
    label = torch.zeros(b, m, dtype=torch.long)
    sx, sy = config.head_cell
    for i, boxes in enumerate(boxes_per_frame):
        if boxes is None or len(boxes) == 0:
            continue
        cells, codes, inside = encode_boxes(boxes, config)
        keep = np.flatnonzero(inside & (boxes.label >= 0) & (boxes.label < k))[:m]
        for slot, j in enumerate(keep):
            ix, iy = int(cells[j, 0]), int(cells[j, 1])
            radius = gaussian_radius(boxes.size[j, 1] / sx, boxes.size[j, 0] / sy, config.head.gaussian_overlap)
            draw_gaussian(heatmap[i, int(boxes.label[j])], ix, iy, max(config.head.min_radius, int(radius)))
            index[i, slot] = iy * nx + ix
            mask[i, slot] = True
            code[i, slot] = torch.from_numpy(codes[j]).float()
            label[i, slot] = int(boxes.label[j])
    return HeadTargets(heatmap.to(device), index.to(device), mask.to(device), code.to(device), label.to(device))
