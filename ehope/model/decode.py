"""From head maps to boxes: peak finding, code decoding, circle NMS — plain torch, CPU-safe.

Peaks are cells that equal the 3x3 max of the class-maximum heatmap (CenterNet's max-pool
NMS); the top K by score are kept. Codes decode back to ego-frame boxes by inverting
``targets.encode_boxes``. Before thresholding, ``bound_boxes`` holds every box to the
physical bounds of ``class_stats`` (sizes clamped into the class range or, when absurdly
large, the box dropped; boxes on the ego's own body or outside the grid's height dropped).
Circle NMS (CenterPoint) then keeps, per class, the highest-scoring box among those whose
centres lie within that class's radius.
"""
from __future__ import annotations

import math

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ehope.model.class_stats import EGO_BODY_HALF_WIDTH, EGO_BODY_X, class_size_bounds
from ehope.model.config import EHopeConfig
from ehope.model.losses import gather_cells
from ehope.structures import Boxes


@dataclass
class Peaks:
    cells: torch.Tensor  # (B, K) long flat index iy * W + ix
    scores: torch.Tensor  # (B, K, num_classes) sigmoid class scores at the cell
    score: torch.Tensor  # (B, K) best class score
    label: torch.Tensor  # (B, K) long
    is_peak: torch.Tensor  # (B, K) bool; False for filler slots when the map has fewer than K maxima


def find_peaks(heatmap_logits: torch.Tensor, k: int) -> Peaks:
    """Top-``k`` local maxima of the class-max heatmap (B, C, H, W); k is capped at H*W."""
    prob = torch.sigmoid(heatmap_logits)
    best, _ = prob.max(dim=1, keepdim=True)  # (B, 1, H, W)
    local_max = F.max_pool2d(best, 3, stride=1, padding=1)
    # Non-peaks go below zero so a map with fewer than k peaks still fills k slots (masked later).
    peak_score = torch.where(best == local_max, best, best - 1.0).flatten(1)
    k = min(k, peak_score.shape[1])
    top, cells = peak_score.topk(k, dim=1)
    scores = gather_cells(prob, cells)  # (B, K, C)
    score, label = scores.max(dim=-1)
    return Peaks(cells, scores, score, label, top >= 0)


def decode_codes(code: torch.Tensor, cells: torch.Tensor, config: EHopeConfig) -> torch.Tensor:
    """(B, K, 10) codes at flat ``cells`` → (B, K, 9) boxes x, y, z, w, l, h, yaw, vx, vy (ego frame)."""
    nx, _ = config.head_grid
    sx, sy = config.head_cell
    x0, y0 = config.pillars.point_range[0], config.pillars.point_range[1]
    ix = (cells % nx).to(code.dtype)
    iy = (cells // nx).to(code.dtype)
    x = (ix + code[..., 0]) * sx + x0
    y = (iy + code[..., 1]) * sy + y0
    size = code[..., 3:6].clamp(max=6.0).exp()  # clamp: an untrained head must not overflow exp
    yaw = torch.atan2(code[..., 6], code[..., 7])
    return torch.cat([x[..., None], y[..., None], code[..., 2:3], size, yaw[..., None], code[..., 8:10]], dim=-1)


def encode_codes(box: torch.Tensor, config: EHopeConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 9) ego boxes → (N,) flat head cells and (N, 10) codes: ``decode_codes`` inverted
    (``targets.encode_boxes`` in torch). Centres off the grid take its nearest border cell."""
    nx, ny = config.head_grid
    sx, sy = config.head_cell
    x0, y0 = config.pillars.point_range[0], config.pillars.point_range[1]
    fx = (box[:, 0] - x0) / sx
    fy = (box[:, 1] - y0) / sy
    ix = torch.floor(fx).clamp(0, nx - 1)
    iy = torch.floor(fy).clamp(0, ny - 1)
    size = box[:, 3:6].clamp(min=1e-3).log()
    code = torch.cat([(fx - ix)[:, None], (fy - iy)[:, None], box[:, 2:3], size,
                      torch.sin(box[:, 6:7]), torch.cos(box[:, 6:7]), box[:, 7:9]], dim=1)
    return (iy * nx + ix).long(), code


def bound_boxes(box: torch.Tensor, label: torch.Tensor, config: EHopeConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, 9) decoded boxes and (K,) labels → (sizes clamped into their class bounds, (K,) keep mask).

    The rules and why are in ``ehope.model.class_stats``: a size axis beyond
    ``REJECT_FACTOR`` times its class's high bound drops the box, otherwise sizes are
    clamped into [low, high]; a box whose footprint contains the ego origin or whose centre
    lies on the ego's body is dropped; so is one centred outside the pillar grid's z range,
    and one with a non-finite value.
    """
    bounds = class_size_bounds()
    cls = label.long().clamp(0, len(bounds.mean) - 1)
    low, high, reject = (torch.as_tensor(a, dtype=box.dtype, device=box.device)[cls]
                         for a in (bounds.low, bounds.high, bounds.reject))
    size = box[:, 3:6]
    keep = torch.isfinite(box).all(dim=1) & (size <= reject).all(dim=1)
    size = torch.minimum(torch.maximum(size, low), high)
    x, y, z, yaw = box[:, 0], box[:, 1], box[:, 2], box[:, 6]
    # The ego origin in each box's own frame: inside the footprint when within half l and half w.
    c, s = torch.cos(yaw), torch.sin(yaw)
    along, across = -(c * x + s * y), s * x - c * y
    holds_origin = (along.abs() <= size[:, 1] / 2) & (across.abs() <= size[:, 0] / 2)
    on_body = (x >= EGO_BODY_X[0]) & (x <= EGO_BODY_X[1]) & (y.abs() <= EGO_BODY_HALF_WIDTH)
    z0, z1 = config.pillars.point_range[2], config.pillars.point_range[5]
    keep &= ~holds_origin & ~on_body & (z >= z0) & (z <= z1)
    return torch.cat([box[:, :3], size, box[:, 6:]], dim=1), keep


def circle_nms(centers: torch.Tensor, scores: torch.Tensor, radius: float) -> torch.Tensor:
    """Greedy NMS on centre distance: indices (into the inputs) kept, by descending score.

    A box is dropped when a higher-scoring kept box lies strictly closer than ``radius``
    metres. ``radius <= 0`` keeps everything.
    """
    order = torch.argsort(scores, descending=True, stable=True)
    if radius <= 0 or len(order) <= 1:
        return order
    c = centers[order]
    # N ≤ a few hundred per class and frame; the greedy pass runs on numpy rows (no per-row torch call).
    close = (torch.cdist(c, c) < radius).cpu().numpy()
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= close[i]
    return order[torch.as_tensor(keep, dtype=torch.long, device=centers.device)]


def heading_from_motion(box: torch.Tensor, min_speed: float) -> torch.Tensor:
    """(K, 9) boxes with the yaw of every box moving at ``min_speed`` m/s or faster turned by π
    where it points against the velocity (``DecodeConfig.heading_from_motion``)."""
    v = box[:, 7:9]
    speed = torch.linalg.vector_norm(v, dim=1)
    forward = torch.cos(box[:, 6]) * v[:, 0] + torch.sin(box[:, 6]) * v[:, 1]
    backwards = (speed >= min_speed) & (forward < 0)
    if not bool(backwards.any()):
        return box
    box = box.clone()
    box[:, 6] = torch.where(backwards, box[:, 6] + math.pi, box[:, 6])
    return box


def boxes_from_tensors(box: torch.Tensor, score: torch.Tensor, label: torch.Tensor, config: EHopeConfig,
                       valid: torch.Tensor | None = None, bounded: bool = True) -> tuple[Boxes, torch.Tensor]:
    """One frame: (K, 9) boxes, (K,) scores and labels → bounded, thresholded, NMS'd ``Boxes``.

    ``bounded`` applies ``bound_boxes`` first (off: the raw head boxes, for measuring what
    the bounds change). Returns the boxes and the indices (into K) they came from, for
    attaching agent features.
    """
    dc = config.decode
    keep = score >= dc.score_threshold
    if bounded:
        box, plausible = bound_boxes(box, label, config)
        keep &= plausible
    if dc.heading_from_motion > 0:
        box = heading_from_motion(box, dc.heading_from_motion)
    if valid is not None:
        keep &= valid
    idx = torch.nonzero(keep).flatten()
    kept, idx_label = [], label[idx]
    for cls in torch.unique(idx_label).tolist():
        members = idx[idx_label == cls]
        sel = circle_nms(box[members, :2], score[members], float(dc.nms_radius[cls]))
        kept.append(members[sel])
    if kept:
        idx = torch.cat(kept)
        idx = idx[torch.argsort(score[idx], descending=True, stable=True)][: dc.max_detections]
    else:
        idx = idx[:0]
    b = box[idx].detach().double().cpu().numpy()
    out = Boxes(center=b[:, 0:3], size=b[:, 3:6], yaw=b[:, 6], label=label[idx].cpu().numpy(),
                velocity=b[:, 7:9], score=score[idx].detach().double().cpu().numpy())
    out.yaw = (out.yaw + np.pi) % (2 * np.pi) - np.pi
    return out, idx
