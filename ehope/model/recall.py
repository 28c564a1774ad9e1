"""Recall: the memory reports an object while it is hidden (paper §3.4, "retains objects
through occlusions"; the paper's reading of Table 3 (e)).

Without recall the episodic memory refines only the tokens of objects the centre head finds
in this frame. A hidden object has no points, so no heatmap peak and no agent: the detector
cannot report it, and whatever keeps its track alive through an occlusion is the tracker.
With ``MemoryConfig.recall = R > 0`` the memory proposes up to R extra agents per frame from
what it reported before:

* after each frame, the agents it reported (score ≥ ``recall_min_score``, at most
  ``tokens_per_frame``) are kept in a bank in the global frame: the refined token
  (detached), the decoded box, its velocity, the class logits, and how long ago the head
  last saw the object (0 for a fresh agent; a recalled one carries its age on);
* before the next frame every kept entry is moved by its own velocity over the time step
  and re-expressed in the new ego frame. Entries within ``recall_radius`` of one of the
  frame's fresh agents are dropped (the object is seen again: the fresh agent is it), as
  are entries unseen for longer than ``recall_max_age`` seconds and entries off the grid;
  the R best by score become extra agent slots;
* a recalled slot's token is the kept token plus a learned encoding of the time since the
  head last saw it; its prior score is the kept score times ``recall_decay`` per second of
  the step. It then goes through the memory read and the box head like every agent, so the
  box head decides whether the object is still there.

Training (clips, ``ehope.model.detector``) supervises recalled slots with every annotated
box, hidden ones included (the fresh agents learn only boxes with points): a slot that
recalls a hidden object learns to keep reporting it, one that recalls an object that left
learns "no object". The bank is episode state: ``reset`` clears it with the rest of the
memory. docs/memory.md ("Recall") has what it measures.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ehope.model.config import MemoryConfig


def heading_of(ego_to_global: Tensor) -> Tensor:
    """The ego's yaw in the global frame (4x4 pose, rotation about +z)."""
    return torch.atan2(ego_to_global[1, 0], ego_to_global[0, 0])


@dataclass
class RecalledAgents:
    """Up to R recalled objects for one frame, in the frame's ego coordinates."""

    tokens: Tensor  # (R, C) kept token + encoding of the time since last seen
    boxes: Tensor  # (R, 9) x, y, z, w, l, h, yaw, vx, vy (ego frame, velocity in ego axes)
    scores: Tensor  # (R, K) prior class scores (kept scores, decayed)
    age: Tensor  # (R,) seconds since the head last saw the object

    def __len__(self) -> int:
        return int(self.tokens.shape[0])


class RecallBank(nn.Module):
    """The kept objects of one episode and the two learned pieces of a recalled slot."""

    def __init__(self, config: MemoryConfig):
        super().__init__()
        self.config = config
        self.age_bands = 4
        # Zero at the start: a recalled slot first looks exactly like the agent it was.
        self.age_embed = nn.Linear(2 * self.age_bands, config.dim)
        nn.init.zeros_(self.age_embed.weight)
        nn.init.zeros_(self.age_embed.bias)
        self.reset()

    def reset(self) -> None:
        """Forget every kept object (start of an episode)."""
        self.tokens: Tensor | None = None  # (N, C)
        self.xy = self.velocity = None  # (N, 2) global frame
        self.rest = None  # (N, 4): z, w, l, h
        self.yaw = None  # (N,) global frame
        self.logits = None  # (N, K)
        self.age = None  # (N,) seconds since the head last saw it, at ``time``
        self.time: float | None = None

    def __len__(self) -> int:
        return 0 if self.tokens is None else int(self.tokens.shape[0])

    def _age_features(self, age: Tensor) -> Tensor:
        # Periods from 2 × max age down: the box head tells a blink from a long occlusion.
        period = 2.0 * max(self.config.recall_max_age, 1e-3)
        freqs = (2 * math.pi / period) * (2.0 ** torch.arange(self.age_bands, device=age.device, dtype=age.dtype))
        angles = age[:, None] * freqs
        return torch.cat([angles.sin(), angles.cos()], dim=-1)

    def propose(self, fresh_xy: Tensor, ego_to_global: Tensor, timestamp: float,
                grid: tuple[float, float, float, float]) -> RecalledAgents | None:
        """The frame's recalled agents: kept objects moved to ``timestamp``, away from the
        frame's fresh agents (``fresh_xy`` (M, 2) ego metres), inside ``grid`` (x0, y0, x1, y1)."""
        cfg = self.config
        if len(self) == 0 or cfg.recall <= 0:
            return None
        dt = max(0.0, float(timestamp) - float(self.time))
        pose = ego_to_global.to(self.xy.dtype)
        xy = self.xy + self.velocity * dt
        rot = pose[:2, :2]
        ego_xy = (xy - pose[:2, 3]) @ rot  # R^T (p − t)
        age = self.age + dt
        keep = (age <= cfg.recall_max_age)
        keep &= (ego_xy[:, 0] >= grid[0]) & (ego_xy[:, 0] < grid[2]) & (ego_xy[:, 1] >= grid[1]) & (ego_xy[:, 1] < grid[3])
        if fresh_xy.shape[0]:
            nearest = torch.cdist(ego_xy, fresh_xy.to(ego_xy.dtype)).min(dim=1).values
            keep &= nearest > cfg.recall_radius
        idx = torch.nonzero(keep).flatten()
        if len(idx) == 0:
            return None
        scores = torch.sigmoid(self.logits[idx]) * (cfg.recall_decay ** dt)
        order = torch.argsort(scores.max(dim=1).values, descending=True, stable=True)[: cfg.recall]
        idx, scores = idx[order], scores[order]
        yaw = self.yaw[idx] - heading_of(pose)
        velocity = self.velocity[idx] @ rot  # global → ego axes
        boxes = torch.cat([ego_xy[idx], self.rest[idx], yaw[:, None], velocity], dim=1)
        tokens = self.tokens[idx] + self.age_embed(self._age_features(age[idx].to(self.tokens.dtype)))
        return RecalledAgents(tokens, boxes, scores, age[idx])

    @torch.no_grad()
    def store(self, tokens: Tensor, boxes: Tensor, logits: Tensor, age: Tensor, ego_to_global: Tensor,
              timestamp: float) -> None:
        """Keep this frame's reported agents: tokens (N, C), ego boxes (N, 9), logits (N, K),
        ``age`` (N,) seconds since each was last seen (0 for fresh agents); only those scoring
        ≥ ``recall_min_score``, best first, at most ``tokens_per_frame``."""
        cfg = self.config
        score = torch.sigmoid(logits.float()).max(dim=1).values if logits.shape[0] else logits.new_zeros(0)
        idx = torch.nonzero(score >= cfg.recall_min_score).flatten()
        idx = idx[torch.argsort(score[idx], descending=True, stable=True)][: cfg.tokens_per_frame]
        pose = ego_to_global.detach().float()
        rot = pose[:2, :2]
        b = boxes.detach().float()[idx]
        self.tokens = tokens.detach()[idx].clone()
        self.xy = b[:, :2] @ rot.T + pose[:2, 3]
        self.velocity = b[:, 7:9] @ rot.T
        self.rest = b[:, 2:6].clone()
        self.yaw = b[:, 6] + heading_of(pose)
        self.logits = logits.detach().float()[idx].clone()
        self.age = age.detach().float()[idx].clone()
        self.time = float(timestamp)
