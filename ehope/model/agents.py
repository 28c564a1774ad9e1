"""Agents: the top-L heatmap peaks as tokens for the interaction module (paper §3.2).

Each agent carries the BEV neck feature at its peak cell together with the centre head's
box code and class scores there, projected to ``dim`` channels; its position is the
decoded centre in metres (what the GHN's spatial hyperedges and the memory's ego-motion
compensation need). After the interaction module, ``AgentBoxHead`` refines each agent's
box: it predicts a correction to the head's code and to its class logits. Its last layer
starts near zero, so before training the refined boxes equal the head's boxes and the
no-interaction variant starts as plain CenterPoint.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ehope.model.config import EHopeConfig
from ehope.model.decode import decode_codes, find_peaks
from ehope.model.head import CODE_SIZE, HeadOutput
from ehope.model.losses import gather_cells, masked_l1_loss, sigmoid_focal_loss
from ehope.model.targets import encode_boxes
from ehope.structures import Boxes


@dataclass
class Agents:
    """L agents per frame of a batch (padded; ``mask`` says which are real)."""

    features: torch.Tensor  # (B, L, C) tokens
    positions: torch.Tensor  # (B, L, 2) centres, ego frame metres
    scores: torch.Tensor  # (B, L, K) head class scores (sigmoid) at the peak
    mask: torch.Tensor  # (B, L) bool
    cells: torch.Tensor  # (B, L) long flat head-grid cells
    code: torch.Tensor  # (B, L, 10) head regression code at the peak
    boxes: torch.Tensor  # (B, L, 9) decoded head boxes x, y, z, w, l, h, yaw, vx, vy
    recalled: torch.Tensor | None = None  # (B, L) bool: slots the memory recalled (ehope.model.recall)

    def frame(self, i: int) -> Agents:
        """Frame ``i`` as a batch of one."""
        return Agents(*(None if v is None else v[i:i + 1] for v in (
            self.features, self.positions, self.scores, self.mask, self.cells, self.code, self.boxes, self.recalled)))

    def followed_by(self, other: Agents) -> Agents:
        """These slots, then ``other``'s (same batch; both with ``recalled`` set)."""
        names = ("features", "positions", "scores", "mask", "cells", "code", "boxes", "recalled")
        return Agents(*(torch.cat([getattr(self, n), getattr(other, n)], dim=1) for n in names))

    @staticmethod
    def stack(frames: list[Agents]) -> Agents:
        """Batches of one (``frame``) back into one batch."""
        names = ("features", "positions", "scores", "mask", "cells", "code", "boxes", "recalled")
        return Agents(*(None if getattr(frames[0], n) is None else torch.cat([getattr(f, n) for f in frames])
                        for n in names))


class AgentEncoder(nn.Module):
    """Select the top-L peaks and embed them: [BEV feature, head code, class scores] → MLP."""

    def __init__(self, bev_channels: int, config: EHopeConfig):
        super().__init__()
        self.config = config
        k = config.head.num_classes
        d = config.agents.dim
        self.embed = nn.Sequential(nn.Linear(bev_channels + CODE_SIZE + k, d), nn.ReLU(inplace=True),
                                   nn.Linear(d, d), nn.LayerNorm(d))

    def forward(self, bev: torch.Tensor, head: HeadOutput) -> Agents:
        # Which cells become agents is a discrete choice; the tokens themselves stay differentiable.
        # float32: under bf16 autocast sigmoid rounds confident logits to 1.0, so neighbouring cells tie
        # and become two agents where an fp32 forward (inference) finds one.
        peaks = find_peaks(head.heatmap.detach().float(), self.config.agents.num_agents)
        feats = gather_cells(bev, peaks.cells)
        code = head.code_at(peaks.cells)
        # float32: under CUDA autocast fp16 scores near 1 would round to 1 and their logit to inf.
        scores = gather_cells(torch.sigmoid(head.heatmap.float()), peaks.cells)
        code = code.float()
        tokens = self.embed(torch.cat([feats, code.to(feats.dtype), scores.to(feats.dtype)], dim=-1))
        boxes = decode_codes(code, peaks.cells, self.config)
        mask = peaks.is_peak & (peaks.score >= self.config.agents.min_score)
        return Agents(tokens, boxes[..., :2], scores, mask, peaks.cells, code, boxes)


@dataclass
class AgentOutput:
    code: torch.Tensor  # (B, L, 10) refined codes
    logits: torch.Tensor  # (B, L, K) refined class logits
    boxes: torch.Tensor  # (B, L, 9) decoded refined boxes


class AgentBoxHead(nn.Module):
    """Refined tokens (and the pre-interaction tokens) → corrections to the head's box and class."""

    def __init__(self, config: EHopeConfig):
        super().__init__()
        self.config = config
        d, h, k = config.agents.dim, config.agents.hidden, config.head.num_classes
        self.mlp = nn.Sequential(nn.Linear(2 * d, h), nn.ReLU(inplace=True), nn.Linear(h, h), nn.ReLU(inplace=True))
        self.delta = nn.Linear(h, CODE_SIZE + k)
        # Near zero rather than zero: the refined box starts at the head's box, yet gradients
        # reach the interaction module and the tokens from the first step.
        nn.init.normal_(self.delta.weight, std=1e-3)
        nn.init.zeros_(self.delta.bias)

    def forward(self, refined: torch.Tensor, agents: Agents) -> AgentOutput:
        delta = self.delta(self.mlp(torch.cat([refined, agents.features.to(refined.dtype)], dim=-1))).float()
        correction = delta[..., :CODE_SIZE]
        if not self.config.head.velocity:  # as the centre head: no velocity regressed, none corrected
            correction = torch.cat([correction[..., :8], torch.zeros_like(correction[..., 8:])], dim=-1)
        code = agents.code + correction
        logits = torch.logit(agents.scores.clamp(1e-4, 1 - 1e-4)) + delta[..., CODE_SIZE:]
        return AgentOutput(code, logits, decode_codes(code, agents.cells, self.config))


@dataclass
class AgentTargets:
    matched: torch.Tensor  # (B, L) bool, agent has a ground-truth box within match_radius
    code: torch.Tensor  # (B, L, 10) target code relative to the agent's cell
    classes: torch.Tensor  # (B, L, K) one-hot class target (zeros when unmatched)


def agent_targets(agents: Agents, boxes_per_frame: list[Boxes], config: EHopeConfig,
                  recall_boxes: list[Boxes] | None = None) -> AgentTargets:
    """Match each agent to the nearest ground-truth centre within ``match_radius`` (one GT per agent).

    Recalled slots (``agents.recalled``) are matched against ``recall_boxes`` when given:
    every annotated box, hidden ones included, since a recalled slot stands for an object the
    head cannot see (ehope.model.recall).
    """
    if recall_boxes is None or agents.recalled is None or not bool(agents.recalled.any()):
        return _match_agents(agents, agents.mask, boxes_per_frame, config)
    fresh = _match_agents(agents, agents.mask & ~agents.recalled, boxes_per_frame, config)
    recalled = _match_agents(agents, agents.mask & agents.recalled, recall_boxes, config)
    pick = recalled.matched
    return AgentTargets(fresh.matched | pick, torch.where(pick[..., None], recalled.code, fresh.code),
                        fresh.classes + recalled.classes)


def _match_agents(agents: Agents, valid_mask: torch.Tensor, boxes_per_frame: list[Boxes],
                  config: EHopeConfig) -> AgentTargets:
    b, n = agents.mask.shape
    k = config.head.num_classes
    device = agents.positions.device
    matched = torch.zeros(b, n, dtype=torch.bool)
    code = torch.zeros(b, n, CODE_SIZE)
    classes = torch.zeros(b, n, k)
    nx, _ = config.head_grid
    pos = agents.positions.detach().cpu().numpy()
    cells = agents.cells.cpu().numpy()
    valid = valid_mask.cpu().numpy()
    for i, boxes in enumerate(boxes_per_frame):
        if boxes is None or len(boxes) == 0:
            continue
        dist = np.linalg.norm(pos[i][:, None, :] - boxes.center[None, :, :2], axis=-1)  # (L, G): L, G ≤ hundreds
        nearest = dist.argmin(axis=1)
        ok = (dist[np.arange(n), nearest] < config.agents.match_radius) & valid[i]
        ok &= (boxes.label[nearest] >= 0) & (boxes.label[nearest] < k)
        if not ok.any():
            continue
        gt_cells, gt_codes, _ = encode_boxes(boxes, config)
        j = nearest[ok]
        c = gt_codes[j].copy()
        # Re-express the offset relative to the agent's own cell: the agent may sit one cell off.
        c[:, 0] += gt_cells[j, 0] - cells[i][ok] % nx
        c[:, 1] += gt_cells[j, 1] - cells[i][ok] // nx
        matched[i, torch.from_numpy(ok)] = True
        code[i, torch.from_numpy(ok)] = torch.from_numpy(c).float()
        classes[i, torch.from_numpy(np.flatnonzero(ok)), torch.from_numpy(boxes.label[j])] = 1.0
    return AgentTargets(matched.to(device), code.to(device), classes.to(device))


def agent_losses(out: AgentOutput, agents: Agents, targets: AgentTargets, config: EHopeConfig) -> dict[str, torch.Tensor]:
    weights = torch.tensor(config.loss.code_weights, dtype=out.code.dtype, device=out.code.device)
    # Padded agents (mask False) are left out; the rest learn "no object" unless matched.
    cls = sigmoid_focal_loss(out.logits[agents.mask], targets.classes[agents.mask], normaliser=targets.matched.sum())
    box = masked_l1_loss(out.code, targets.code, targets.matched, weights)
    return {"agent_class": cls, "agent_box": box}
