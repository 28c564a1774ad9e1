"""CenterPoint losses: focal loss on heatmaps (CenterNet's variant) and masked L1 on codes."""
from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F


def batch_count(count: torch.Tensor) -> torch.Tensor:
    """A loss normaliser (a count of positives) taken over the *global* batch, at least 1.

    Under DistributedDataParallel gradients are averaged over ranks, so each rank divides
    its summed loss by (global count / world size): the averaged gradient then equals one
    process dividing the whole batch's sum by the whole batch's count. Without a process
    group this is ``count.clamp(min=1)``.
    """
    count = count.detach().float()
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1 and torch.is_grad_enabled():
        count = count.clone()
        dist.all_reduce(count)
        return count.clamp(min=1.0) / dist.get_world_size()
    return count.clamp(min=1.0)


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """Penalty-reduced pixel-wise focal loss (CenterNet, Zhou et al. 2019), mean over positives.

    Cells where ``target == 1`` are positives; elsewhere the (1 - target)^beta factor
    forgives predictions near a centre, where the Gaussian is high.
    """
    logits, target = logits.float(), target.float()  # fp16 (autocast) would underflow the small terms
    log_p = F.logsigmoid(logits)
    log_1mp = F.logsigmoid(-logits)
    p = log_p.exp()
    pos = target.eq(1).to(logits.dtype)
    pos_loss = -(log_p * (1 - p).pow(alpha) * pos).sum()
    neg_loss = -(log_1mp * p.pow(alpha) * (1 - target).pow(beta) * (1 - pos)).sum()
    return (pos_loss + neg_loss) / batch_count(pos.sum())


def masked_l1_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Sum of |pred - target| * weights over the slots in ``mask``, divided by their count.

    pred, target: (..., D); mask: (...) bool; weights: (D,).
    """
    pred, target = pred.float(), target.float()
    m = mask.to(pred.dtype).unsqueeze(-1)
    loss = ((pred - target).abs() * m * weights).sum()
    return loss / batch_count(mask.sum()).to(pred.dtype)


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0, normaliser=None) -> torch.Tensor:
    """Binary focal loss (Lin et al. 2017) summed, divided by ``normaliser`` (default: #positives)."""
    logits, target = logits.float(), target.float()
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    pt = p * target + (1 - p) * (1 - target)
    loss = (ce * (1 - pt).pow(gamma)).sum()
    if normaliser is None:
        normaliser = target.sum()
    return loss / batch_count(torch.as_tensor(normaliser, device=logits.device)).to(logits.dtype)


def gather_cells(feature: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, D, H, W) map, (B, M) flat cell indices → (B, M, D)."""
    b, d = feature.shape[:2]
    flat = feature.reshape(b, d, -1)
    return flat.gather(2, index.unsqueeze(1).expand(b, d, index.shape[1])).transpose(1, 2)
