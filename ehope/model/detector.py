"""Enhanced HOPE, assembled (paper Figure 2, docs/conventions.md §1).

    points ─► LID monitor + LIDRouter (Eq. 1) ─► route r ∈ {0 shallow, 1 medium, 2 deep}
      └─► PillarEncoder ─► BEVBackbone(depth of r) ─► CenterHead ─► top-L agents
            ─► interaction(route r: GHN (ℓ, k) of r, or a baseline) ─► [EpisodicMemory] ─► AgentBoxHead ─► boxes

Routing at inference is hard: only the selected backbone prefix and the selected
interaction depth run. In training there are two regimes (``soft_routing``):

* soft (warm-up): the Eq. 1 weights mix the three paths. The backbone's paths are nested,
  so one deep pass yields all three and they are mixed after every stage
  (``BEVBackbone.forward_mixed``); the interaction module runs once per route and its
  outputs are mixed with the same weights. Every path and the router's centres learn.
* hard (after warm-up): each frame runs only its route's path; the path's output is
  multiplied by the straight-through gate, whose forward value is 1, so the result is
  unchanged but the router's centres receive the gradient of the selected path's weight
  (Bengio et al. 2013, the paper's ref. 5).

The trainer flips ``soft_routing`` and anneals ``router.beta``; nothing here keeps a step count.
"""
from __future__ import annotations

import dataclasses
import math
import time
import zlib
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ehope.devices import check_device
from ehope.engine.checkpoint import (
    checkpoint_paths,
    existing_weights,
    load_weights,
    read_meta,
)
from ehope.errors import ConfigError
from ehope.lid import LIDConfig, LIDMonitor, LIDRouter, RouteDecision, RouterConfig
from ehope.model.agents import (
    AgentBoxHead,
    AgentEncoder,
    AgentOutput,
    Agents,
    agent_losses,
    agent_targets,
)
from ehope.model.backbone import BEVBackbone
from ehope.model.config import (
    NUM_ROUTES,
    EHopeConfig,
    config_from_dict,
    load_config,
    stored_config_dict,
)
from ehope.model.decode import boxes_from_tensors, decode_codes, encode_codes
from ehope.model.head import CenterHead, HeadOutput
from ehope.model.interaction import make_interaction
from ehope.model.losses import focal_heatmap_loss, masked_l1_loss
from ehope.model.memory import EpisodicMemory, sensor_noise
from ehope.model.pillars import PillarEncoder, Pillars
from ehope.model.targets import build_targets
from ehope.resources import SHIPPED_WEIGHTS
from ehope.structures import Boxes, Frame


@dataclass
class Detections:
    """The model's output for one frame."""

    boxes: Boxes  # ego frame, with scores and velocities
    route: int  # 0 shallow, 1 medium, 2 deep
    d_hat: float  # LID estimate that chose the route (NaN when the routing mode does not use it)
    agent_features: torch.Tensor  # (N, C) refined token of the agent behind each box (CPU)
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage for this frame
    route_weights: np.ndarray | None = None  # (3,) Eq. 1 weights (one-hot for static/random/explicit)
    sensor_noise: float = math.nan  # Eq. 4's noise_t of this frame (computed by the memory; NaN without one)
    recalled: np.ndarray | None = None  # (N,) bool: boxes the memory recalled (hidden objects); None without recall


@dataclass
class ForwardOutput:
    """Everything one batched forward pass produced (for losses, prediction and the memory)."""

    head: HeadOutput
    agents: Agents
    refined: torch.Tensor  # (B, L, C) agent tokens after interaction (and memory, when used)
    out: AgentOutput
    pillars: Pillars
    timings: dict[str, float]
    noise: list[float] | None = None  # per frame: the memory's sensor-noise estimate (Eq. 4 input)


@dataclass
class Routing:
    """A batch's route decision plus the d̂ behind it."""

    gate: torch.Tensor  # (B, 3) mixing weights (soft) or straight-through one-hot (hard)
    weights: torch.Tensor  # (B, 3) Eq. 1 weights
    index: torch.Tensor  # (B,) long
    d_hat: np.ndarray  # (B,) float, NaN where not estimated
    soft: bool  # mix all paths (True) or run only each frame's own path (False)


def visible_boxes(boxes: Boxes, min_points: int) -> Boxes:
    """The training targets of a frame: boxes with at least ``min_points`` LiDAR points (unknown counts kept)."""
    if min_points <= 0 or len(boxes) == 0 or boxes.num_points is None:
        return boxes
    n = np.asarray(boxes.num_points)
    keep = (n >= min_points) | (n < 0)
    return boxes if keep.all() else boxes.subset(keep)


def stored_config(meta, source: str = "checkpoint") -> EHopeConfig:
    """The ``EHopeConfig`` a checkpoint's metadata (``CheckpointMeta``) holds (older ones: see
    ``stored_config_dict``)."""
    return config_from_dict(stored_config_dict(meta.config, meta.extra), source)


def build_interaction(config: EHopeConfig) -> nn.Module:
    """The interaction module of ``config.interaction`` (``ehope.model.interaction.make_interaction``)."""
    kind = config.interaction.kind
    try:

        return make_interaction(kind, config.agents.dim, **config.interaction.options)
    except TypeError as err:
        raise ConfigError(f"interaction.options {config.interaction.options} do not fit {kind!r}: {err}") from None


class EnhancedHOPE(nn.Module):
    """The whole model, built from its config alone (``config.memory`` included)."""

    def __init__(self, config: EHopeConfig, device: str | torch.device = "cpu"):
        super().__init__()
        self.config = config = config.validate().resolved()
        self.pillars = PillarEncoder(config.pillars)
        self.backbone = BEVBackbone(config.pillars.channels, config.backbone)
        self.head = CenterHead(self.backbone.out_channels, config.head)
        self.agent_encoder = AgentEncoder(self.backbone.out_channels, config)
        self.interaction = build_interaction(config)
        self.box_head = AgentBoxHead(config)
        self.monitor = None
        self.router = None
        if config.routing.mode == "lid":

            try:
                self.monitor = LIDMonitor(LIDConfig(**config.routing.monitor))
                self.router = LIDRouter(RouterConfig(**config.routing.router))
            except TypeError as err:
                raise ConfigError(f"routing.monitor/router: {err}") from None
        self.memory = None
        if config.memory is not None:

            self.memory = EpisodicMemory(config.memory)
        self.soft_routing = False  # the trainer sets True during the warm-up
        self._generator = torch.Generator().manual_seed(config.routing.seed)
        self._d_hat_cache: dict[tuple[str, int], tuple[float, bool]] = {}
        self._memory_scene: str | None = None
        self.to(device)

    @classmethod
    def from_pretrained(cls, path=None, device: str | torch.device = "cpu", routing: str | None = None, *,
                        config=None) -> EnhancedHOPE:
        """The model of checkpoint ``path`` (``NAME.safetensors`` + ``NAME.json``), in eval mode.

        ``path`` None loads the shipped weights (``ehope.resources.SHIPPED_WEIGHTS``). The
        model is rebuilt from the config in the checkpoint's JSON, or from ``config`` (an
        ``EHopeConfig``, a YAML path or a shipped config's name) when given; ``routing``
        overrides ``routing.mode`` (``lid``, ``static_deep``, ``random``) for the same weights.
        """

        device = check_device(device)
        weights = existing_weights(SHIPPED_WEIGHTS if path is None else path)
        json_path = checkpoint_paths(weights)[1]
        if isinstance(config, EHopeConfig):
            model_config = config
        elif config is not None:
            model_config = load_config(config)
        elif json_path.is_file():
            model_config = stored_config(read_meta(weights), str(json_path))
        else:
            raise ConfigError(f"checkpoint {weights} has no config in {json_path}; pass --config")
        if routing is not None:
            model_config = dataclasses.replace(model_config, routing=dataclasses.replace(model_config.routing, mode=routing))
            model_config.validate("--routing")
        model = cls(model_config)
        # Weights trained with LID routing hold the router's centres; a static/random model has none.
        # The memory's recall may be turned off (its weights ignored) or on (fresh if never trained).
        ignore = ("router.",) if model.router is None else ()
        recall = model.memory is not None and model.memory.recall is not None
        load_weights(weights, model, ignore_prefixes=ignore + (() if recall else ("memory.recall.",)),
                     fresh_prefixes=("memory.recall.",) if recall else ())
        return model.to(device).eval()

    @property
    def device(self) -> torch.device:
        return self.head.heatmap[-1].weight.device

    # ------------------------------------------------------------------ routing
    def _estimate_d_hat(self, frames: list[Frame], points: list[torch.Tensor]) -> tuple[np.ndarray, np.ndarray]:
        """d̂ per frame from the LID monitor; cached per sample unless it reads the learned stem."""
        stem_space = self.monitor.config.feature_space == "stem"
        d_hat, valid = np.full(len(points), math.nan), np.zeros(len(points), bool)
        for i, pts in enumerate(points):
            token = frames[i].sample_token if frames is not None and i < len(frames) else ""
            key = (token, int(pts.shape[0]))
            if token and not stem_space and key in self._d_hat_cache:
                d_hat[i], valid[i] = self._d_hat_cache[key]
                continue
            stem = self.pillars.embed(pts) if stem_space else None
            # The monitor's geometry (neighbour ratios, random projections) runs in float32 on the
            # CPU whatever autocast the caller holds: bf16 would move d̂ across the thresholds.
            with torch.autocast("cpu", enabled=False):
                est = self.monitor.estimate(pts.detach().cpu().numpy(),
                                            stem=None if stem is None else stem.float())
            d_hat[i], valid[i] = est.d_hat, est.valid
            if token and not stem_space:
                if len(self._d_hat_cache) > 100_000:
                    self._d_hat_cache.clear()
                self._d_hat_cache[key] = (est.d_hat, est.valid)
        return d_hat, valid

    def _random_route(self, frame: Frame | None) -> int:
        """Ablation (f): a uniform route, fixed per sample (seed + sample token) so repeated calls agree."""
        if frame is not None and frame.sample_token:
            return zlib.crc32(f"{self.config.routing.seed}:{frame.sample_token}".encode()) % NUM_ROUTES
        return int(torch.randint(NUM_ROUTES, (1,), generator=self._generator))

    def _routing(self, frames, points: list[torch.Tensor], route, hard: bool) -> Routing:
        b, dev = len(points), self.device
        nan = np.full(b, math.nan)
        if route is not None:
            if hasattr(route, "gate") and hasattr(route, "index"):  # a RouteDecision
                gate, index = route.gate.to(dev), route.index.to(dev)
                # A (straight-through) one-hot gate runs only the chosen paths; a soft one mixes all.
                one_hot = torch.allclose(gate.detach(), F.one_hot(index, NUM_ROUTES).to(gate.dtype), atol=1e-6)
                return Routing(gate, route.weights.to(dev), index, nan, not one_hot)
            route = torch.as_tensor(route, device=dev)
            if route.is_floating_point() and route.ndim == 2:
                if route.shape != (b, NUM_ROUTES):
                    raise ValueError(f"route weights must be ({b}, 3), got {tuple(route.shape)}")
                return Routing(route, route, route.argmax(dim=1), nan, True)
            index = route.long().reshape(-1).expand(b) if route.numel() == 1 else route.long().reshape(-1)
            if len(index) != b or index.min() < 0 or index.max() >= NUM_ROUTES:
                raise ValueError(f"route must be an int in 0..2 or {b} of them, got {route.tolist()}")
            one_hot = F.one_hot(index, NUM_ROUTES).float()
            return Routing(one_hot, one_hot, index, nan, False)
        mode = self.config.routing.mode
        if mode == "static_deep":
            index = torch.full((b,), NUM_ROUTES - 1, dtype=torch.long, device=dev)
        elif mode == "random":
            index = torch.tensor([self._random_route(frames[i] if frames is not None else None) for i in range(b)],
                                 dtype=torch.long, device=dev)
        else:
            d_hat, valid = self._estimate_d_hat(frames, points)
            decision = self.router(torch.as_tensor(d_hat, dtype=torch.float32, device=dev),
                                   torch.as_tensor(valid, device=dev), hard=hard)
            return Routing(decision.gate, decision.weights, decision.index, d_hat, not hard)
        one_hot = F.one_hot(index, NUM_ROUTES).float()
        return Routing(one_hot, one_hot, index, nan, False)

    def route_of(self, frames: list[Frame], hard: bool = True):
        """``RouteDecision`` (ehope.lid) of frames under the configured routing mode."""

        points = [torch.as_tensor(np.asarray(f.points, np.float32), device=self.device) for f in frames]
        r = self._routing(frames, points, None, hard)
        fallback = torch.zeros(len(frames), dtype=torch.bool) if self.config.routing.mode != "lid" else \
            torch.as_tensor(~np.isfinite(r.d_hat))
        return RouteDecision(weights=r.weights, gate=r.gate, index=r.index, fallback=fallback)

    # ------------------------------------------------------------------ forward
    def _run_routed(self, fn, gate: torch.Tensor, index: torch.Tensor, soft: bool):
        """Apply ``fn(route, rows)`` per route group (hard) or mix all routes by ``gate`` (soft)."""
        if soft:
            out = None
            for r in range(NUM_ROUTES):
                y = fn(r, slice(None))
                w = gate[:, r].reshape(-1, *([1] * (y.ndim - 1))).to(y.dtype)
                out = y * w if out is None else out + y * w
            return out
        pieces, order = [], []
        for r in torch.unique(index).tolist():
            rows = torch.nonzero(index == r).flatten()
            y = fn(r, rows)
            if gate.requires_grad and torch.is_grad_enabled():  # straight-through: value 1, gradient to the router
                y = y * gate[rows, r].reshape(-1, *([1] * (y.ndim - 1))).to(y.dtype)
            pieces.append(y)
            order.append(rows)
        order = torch.cat(order)
        out = torch.cat(pieces)
        return out[torch.argsort(order)] if len(pieces) > 1 else out

    def forward_batch(self, points: list[torch.Tensor], routing: Routing) -> ForwardOutput:
        """One batched pass up to the refined agents and their boxes (no loss, no decoding)."""
        timings = {}
        t = time.perf_counter()
        bev, pillars = self.pillars(points)
        timings["pillars"] = time.perf_counter() - t
        t = time.perf_counter()
        if routing.soft:
            feat = self.backbone.forward_mixed(bev, routing.gate)
        else:
            feat = self._run_routed(lambda r, rows: self.backbone(bev[rows], r), routing.gate, routing.index, False)
        timings["backbone"] = time.perf_counter() - t
        t = time.perf_counter()
        head = self.head(feat)
        timings["head"] = time.perf_counter() - t
        t = time.perf_counter()
        agents = self.agent_encoder(feat, head)
        timings["agents"] = time.perf_counter() - t
        t = time.perf_counter()
        refined = self._run_routed(
            lambda r, rows: self.interaction(agents.features[rows], agents.positions[rows], agents.mask[rows], r),
            routing.gate, routing.index, routing.soft)
        timings["interaction"] = time.perf_counter() - t
        return ForwardOutput(head, agents, refined, None, pillars, timings)

    def _finish(self, fwd: ForwardOutput) -> ForwardOutput:
        if fwd.out is not None:  # the memory's recall ran the box head frame by frame
            return fwd
        t = time.perf_counter()
        fwd.out = self.box_head(fwd.refined, fwd.agents)
        fwd.timings["box_head"] = time.perf_counter() - t
        return fwd

    def training_loss(self, batch, route=None) -> dict[str, torch.Tensor]:
        """CenterPoint losses on the head + the box head's losses on the agents; "loss" is the total.

        ``batch`` is an ``ehope.data.FrameBatch``. ``route``: None (the configured routing,
        soft while ``soft_routing``), an int or (B,) ints (fixed routes), (B, 3) mixing
        weights, or a ``RouteDecision``.
        """
        points = [torch.as_tensor(p, dtype=torch.float32).to(self.device) for p in batch.points]
        routing = self._routing(batch.frames, points, route, hard=not self.soft_routing)
        fwd = self.forward_batch(points, routing)
        if self.memory is not None:
            # The memory's training signal: it runs through each clip in time order (reset at
            # every clip start), so later frames' agent losses reach the STM attention, the
            # LTM read-out and projections, and the Eq. 4 gate through what earlier frames wrote.
            self._apply_memory(batch.frames, fwd, reset_every=max(1, int(getattr(batch, "clip_length", 1))))
            self.reset()  # a training clip's episode must not leak into the next call (e.g. predict)
        fwd = self._finish(fwd)
        cfg = self.config
        boxes = [visible_boxes(b, cfg.loss.min_points) for b in batch.boxes]
        targets = build_targets(boxes, cfg, self.device)
        # Recalled slots learn every annotated box, hidden ones included (ehope.model.recall).
        recall_boxes = list(batch.boxes) if fwd.agents.recalled is not None else None
        weights = torch.tensor(cfg.loss.code_weights, device=self.device)
        losses = {
            "heatmap": focal_heatmap_loss(fwd.head.heatmap, targets.heatmap),
            "regression": masked_l1_loss(fwd.head.code_at(targets.index), targets.code,
                                         targets.mask, weights),
        }
        losses.update(agent_losses(fwd.out, fwd.agents, agent_targets(fwd.agents, boxes, cfg, recall_boxes), cfg))
        l = cfg.loss
        losses["loss"] = (l.heatmap * losses["heatmap"] + l.regression * losses["regression"]
                          + l.agent_class * losses["agent_class"] + l.agent_box * losses["agent_box"])
        return losses

    # ------------------------------------------------------------------ inference
    def _apply_memory(self, frames: list[Frame], fwd: ForwardOutput, reset_every: int | None = None) -> None:
        """Refine each frame's agent tokens with the episodic memory, in frame order (paper §3.4).

        The memory is reset whenever the scene changes, and with ``reset_every`` also at every
        multiple of it (training clips: each clip is its own episode). Differentiable when
        grad is enabled (training); the STM buffer itself stores detached tokens. ``noise`` (Eq. 4's reliability input)
        comes from the points alone (``ehope.model.memory.sensor_noise``: the share of
        isolated returns, which rain, fog and snow raise). Agents are in descending score
        order, which the memory's per-frame token cap relies on.
        """

        if self.memory.recall is not None:
            self._apply_memory_with_recall(frames, fwd, reset_every)
            return
        refined = fwd.refined.clone()
        fwd.noise = []
        for i, frame in enumerate(frames):
            if frame.scene_token != self._memory_scene or (reset_every and i % reset_every == 0):
                self.memory.reset()
                self._memory_scene = frame.scene_token
            mask = fwd.agents.mask[i]
            fwd.noise.append(float(sensor_noise(frame.points)) if len(frame.points) else -10.0)
            readout = self.memory(
                tokens=refined[i][mask], positions=fwd.agents.positions[i][mask],
                ego_to_global=torch.as_tensor(frame.ego_to_global, dtype=torch.float32, device=self.device),
                timestamp=frame.timestamp * 1e-6, noise=fwd.noise[-1])
            refined[i, mask] = readout.tokens.to(refined.dtype)
        fwd.refined = refined

    def _grid_bounds(self) -> tuple[float, float, float, float]:
        nx, ny = self.config.head_grid
        sx, sy = self.config.head_cell
        x0, y0 = self.config.pillars.point_range[0], self.config.pillars.point_range[1]
        return x0, y0, x0 + nx * sx, y0 + ny * sy

    def _recalled_slots(self, agents: Agents, recalled, slots: int) -> Agents:
        """Frame agents (a batch of one, L slots) + ``slots`` recall slots filled from
        ``recalled`` (``RecalledAgents`` or None); unfilled slots are masked out."""
        dev, c = agents.features.device, agents.features.shape[-1]
        k = agents.scores.shape[-1]
        n = 0 if recalled is None else len(recalled)
        features = torch.zeros(slots, c, device=dev, dtype=agents.features.dtype)
        boxes = torch.zeros(slots, 9, device=dev)
        scores = torch.zeros(slots, k, device=dev)
        if n:
            features = torch.cat([recalled.tokens.to(features.dtype), features[n:]])
            boxes = torch.cat([recalled.boxes.float(), boxes[n:]])
            scores = torch.cat([recalled.scores.float(), scores[n:]])
        cells, code = encode_codes(boxes, self.config)
        mask = torch.arange(slots, device=dev) < n
        extra = Agents(features[None], boxes[None, :, :2], scores[None], mask[None], cells[None], code[None],
                       decode_codes(code[None], cells[None], self.config), mask[None])
        return dataclasses.replace(agents, recalled=torch.zeros_like(agents.mask)).followed_by(extra)

    def _apply_memory_with_recall(self, frames: list[Frame], fwd: ForwardOutput, reset_every: int | None) -> None:
        """``_apply_memory`` with recall (``MemoryConfig.recall`` slots per frame, ehope.model.recall).

        Each frame gains the memory's recalled agents before the memory read; the box head
        then runs frame by frame, since what a frame reports is what the next one recalls.
        """
        slots = self.config.memory.recall
        bank = self.memory.recall
        num_fresh = fwd.agents.mask.shape[1]
        frame_agents, frame_refined, frame_out = [], [], []
        fwd.noise = []
        box_head_s = 0.0
        for i, frame in enumerate(frames):
            if frame.scene_token != self._memory_scene or (reset_every and i % reset_every == 0):
                self.memory.reset()
                self._memory_scene = frame.scene_token
            pose = torch.as_tensor(frame.ego_to_global, dtype=torch.float32, device=self.device)
            timestamp = frame.timestamp * 1e-6
            fresh = fwd.agents.frame(i)
            recalled = bank.propose(fresh.positions[0][fresh.mask[0]], pose, timestamp, self._grid_bounds())
            agents = self._recalled_slots(fresh, recalled, slots)
            # A recalled slot enters the memory read with its kept token (it had no interaction).
            tokens = torch.cat([fwd.refined[i], agents.features[0, num_fresh:].to(fwd.refined.dtype)])
            rows = torch.nonzero(agents.mask[0]).flatten()
            fwd.noise.append(float(sensor_noise(frame.points)) if len(frame.points) else -10.0)
            readout = self.memory(tokens=tokens[rows], positions=agents.positions[0][rows],
                                  ego_to_global=pose, timestamp=timestamp, noise=fwd.noise[-1])
            refined = tokens.index_put((rows,), readout.tokens.to(tokens.dtype))[None]
            t = time.perf_counter()
            out = self.box_head(refined, agents)
            box_head_s += time.perf_counter() - t
            age = torch.zeros(num_fresh + slots, device=self.device)
            if recalled is not None:
                age[num_fresh:num_fresh + len(recalled)] = recalled.age.float()
            bank.store(refined[0, rows], out.boxes[0, rows], out.logits[0, rows], age[rows], pose, timestamp)
            frame_agents.append(agents)
            frame_refined.append(refined)
            frame_out.append(out)
        fwd.agents = Agents.stack(frame_agents)
        fwd.refined = torch.cat(frame_refined)
        fwd.out = AgentOutput(*(torch.cat([getattr(o, n) for o in frame_out]) for n in ("code", "logits", "boxes")))
        fwd.timings["box_head"] = box_head_s  # run inside the memory's pass; predict charges it apart

    def reset(self) -> None:
        """Start a new episode: clear the memory's buffers and test-time weights (a no-op without memory).

        ``predict`` already resets at every scene change; call this between independent
        sequences of the same scene, or before a new stream whose first scene token may repeat.
        """
        self._memory_scene = None
        if self.memory is not None:
            self.memory.reset()

    @torch.no_grad()
    def predict(self, frames: list[Frame], route: int | None = None) -> list[Detections]:
        """Detections for frames (in order; with a memory attached they must be in scene order)."""
        if len(frames) == 0:
            return []
        t0 = time.perf_counter()
        points = [torch.as_tensor(np.asarray(f.points, np.float32), device=self.device) for f in frames]
        routing = self._routing(frames, points, route, hard=True)
        t_route = time.perf_counter() - t0
        fwd = self.forward_batch(points, routing)
        if self.memory is not None:
            t = time.perf_counter()
            self._apply_memory(frames, fwd)
            # With recall the box head ran inside the memory's pass: its own time is not the memory's.
            fwd.timings["memory"] = time.perf_counter() - t - fwd.timings.get("box_head", 0.0)
        self._finish(fwd)
        t = time.perf_counter()
        probs = torch.sigmoid(fwd.out.logits)
        score, label = probs.max(dim=-1)
        # A frame without a single point in range (empty, all-NaN or all-outside clouds) is a
        # blank BEV map: whatever the head says there is the network's bias, not an object.
        occupied = torch.bincount(fwd.pillars.batch, minlength=len(frames)) > 0
        results = []
        for i in range(len(frames)):
            mask = fwd.agents.mask[i] if bool(occupied[i]) else torch.zeros_like(fwd.agents.mask[i])
            boxes, idx = boxes_from_tensors(fwd.out.boxes[i], score[i], label[i], self.config, mask,
                                            bounded=self.config.decode.physical_bounds)
            recalled = None if fwd.agents.recalled is None else fwd.agents.recalled[i, idx].cpu().numpy()
            results.append((boxes, fwd.refined[i, idx].detach().cpu(), recalled))
        t_decode = (time.perf_counter() - t) / len(frames)
        b = len(frames)
        # Stages ran batched: each frame is charged an equal share (call with one frame for latency).
        shared = {k: v / b for k, v in fwd.timings.items()}
        shared["route"] = t_route / b
        dets = []
        for i, (boxes, feats, recalled) in enumerate(results):
            timings = dict(shared, decode=t_decode)
            timings["total"] = sum(timings.values())
            dets.append(Detections(boxes, int(routing.index[i]), float(routing.d_hat[i]), feats, timings,
                                   routing.weights[i].detach().cpu().numpy(),
                                   fwd.noise[i] if fwd.noise is not None else math.nan, recalled))
        return dets
