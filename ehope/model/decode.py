"""From head maps to boxes: peak finding, code decoding, circle NMS — plain torch, CPU-safe.

Peaks are cells that equal the 3x3 max of the class-maximum heatmap (CenterNet's max-pool
NMS); the top K by score are kept. Codes decode back to ego-frame boxes by inverting
``targets.encode_boxes``. Circle NMS (CenterPoint) keeps, per class, the highest-scoring
box among those whose centres lie within that class's radius.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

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


def circle_nms(centers: torch.Tensor, scores: torch.Tensor, radius: float) -> torch.Tensor:
    """Greedy NMS on centre distance: indices (into the inputs) kept, by descending score.

    A box is dropped when a higher-scoring kept box lies strictly closer than ``radius``
    metres. ``radius <= 0`` keeps everything.
    """
    order = torch.argsort(scores, descending=True, stable=True)
    if radius <= 0 or len(order) <= 1:
        return order
    c = centers[order]
    close = torch.cdist(c, c) < radius  # N ≤ a few hundred per class and frame
    suppressed = torch.zeros(len(order), dtype=torch.bool, device=centers.device)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= close[i]
    return order[torch.tensor(keep, dtype=torch.long, device=centers.device)]


def boxes_from_tensors(box: torch.Tensor, score: torch.Tensor, label: torch.Tensor, config: EHopeConfig,
                       valid: torch.Tensor | None = None) -> tuple[Boxes, torch.Tensor]:
    """One frame: (K, 9) boxes, (K,) scores and labels → thresholded, NMS'd ``Boxes``.

    Returns the boxes and the indices (into K) they came from, for attaching agent features.
    """
    dc = config.decode
    keep = score >= dc.score_threshold
    if valid is not None:
        keep &= valid
    idx = torch.nonzero(keep).flatten()
    kept = []
    for cls in torch.unique(label[idx]).tolist():
        members = idx[label[idx] == cls]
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
