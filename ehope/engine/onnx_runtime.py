"""Run an ONNX export (``ehope.engine.export``) under onnxruntime's CPU provider, with the
Python parts around the graphs: LID routing, the episodic memory and decoding, taken from the eager model the graphs were exported from.

Per frame (as ``EnhancedHOPE.predict`` on a batch of one):

    route = LID + router(points)                      Python (the model's own routing)
    maps, agents, refined = route_<route>.onnx(points)   onnxruntime, the GHN included
    (refined = interaction(agents, route)             eager torch, only for the pairwise and
                                                      Euclidean ablations, which stay in Python)
    refined = memory(refined)                         eager torch, state across frames
    code, logits, boxes = box_head.onnx(refined, agents)  onnxruntime
    Boxes = threshold + circle NMS                    ehope.model.decode.boxes_from_tensors
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ehope.engine.export import (
    BOX_HEAD,
    POINT_COLUMNS,
    fingerprint,
    read_manifest,
)
from ehope.errors import ConfigError
from ehope.lid.router import ROUTE_NAMES
from ehope.model.agents import Agents
from ehope.model.decode import boxes_from_tensors
from ehope.model.detector import Detections, ForwardOutput
from ehope.model.head import HeadOutput
from ehope.structures import Frame


@dataclass
class RouteOutput:
    """What a route graph returned for one frame, as torch tensors (batch of one)."""

    head: HeadOutput
    agents: Agents
    num_points: int
    interacted: torch.Tensor | None = None  # the route's interaction, where the graph holds it


def graph_points(points) -> np.ndarray:
    """A frame's points as the route graphs take them: (N, 5) float32 (a missing time-lag
    column is zeros, as the pillar encoder reads it; extra columns are not read). A frame
    with no points becomes one NaN point, which the encoder drops: the graph's point
    count is at least 1."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] < 4:
        raise ValueError(f"points must be (N, >=4), got {pts.shape}")
    if pts.shape[1] < POINT_COLUMNS:
        pts = np.concatenate([pts, np.zeros((len(pts), POINT_COLUMNS - pts.shape[1]), np.float32)], axis=1)
    pts = np.ascontiguousarray(pts[:, :POINT_COLUMNS])
    return pts if len(pts) else np.full((1, POINT_COLUMNS), np.nan, np.float32)


def session_options(threads: int = 1, spin: bool = False):
    """onnxruntime options: ``threads`` intra-op threads, one inter-op, and (``spin`` False) worker threads that sleep between ops instead of busy-waiting, which on a
    machine whose cores other processes hold turns every op's hand-off into a wait for a core."""
    import onnxruntime as ort

    if threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if not spin:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


class OnnxDetector:
    """The exported graphs in ``graph_dir`` plus ``model``'s Python parts; ``predict`` mirrors
    ``EnhancedHOPE.predict`` frame by frame and gives the same ``Detections``.

    ``model`` must be the exported one (the manifest's weight fingerprint is checked): its
    routing and memory run in Python; its pillars, backbone, heads and GHN are not used.

    ``threads``: onnxruntime intra-op threads of the box head graph (torch's own setting runs the
    Python parts). The route graphs always run on one: with more, onnxruntime's CPU ScatterND
    with reduction="max" (the pillar max-pool) races on rows that several threads update, and
    the same frame gives other heatmaps from run to run (benchmarks/onnx_threads.py,
    docs/export.md "Threads").
    """

    ROUTE_THREADS = 1

    def __init__(self, model, graph_dir, threads: int = 1, spin: bool = False):
        import onnxruntime as ort

        self.model = model.cpu().eval()
        self.graph_dir = Path(graph_dir)
        self.manifest = read_manifest(graph_dir)
        if self.manifest.get("fingerprint") != fingerprint(self.model):
            raise ConfigError(f"{graph_dir} was exported from other weights than this model's "
                              "(manifest fingerprint differs); export this checkpoint again")
        options = {BOX_HEAD: session_options(threads, spin)}
        self.sessions = {}
        for name, graph in self.manifest["graphs"].items():
            path = self.graph_dir / graph["file"]
            if not path.is_file():
                raise ConfigError(f"{path} is missing (listed in {self.graph_dir / 'manifest.json'})")
            so = options.get(name) or session_options(self.ROUTE_THREADS, spin)
            self.sessions[name] = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self.routes = [ROUTE_NAMES.index(n) for n in self.manifest["routes"]]

    def run_route(self, route: int, points) -> RouteOutput:
        """Route ``route``'s graph on one frame's points."""
        if route not in self.routes:
            raise ConfigError(f"route {ROUTE_NAMES[route]} was not exported to {self.graph_dir} "
                              f"(it has {', '.join(self.manifest['routes'])})")
        session = self.sessions[ROUTE_NAMES[route]]
        outs = session.run(None, {"points": graph_points(points)})
        t = {o.name: torch.from_numpy(np.asarray(v)) for o, v in zip(session.get_outputs(), outs)}
        agents = Agents(t["agent_features"], t["agent_positions"], t["agent_scores"], t["agent_mask"], t["agent_cells"],
                        t["agent_code"], t["agent_boxes"])
        return RouteOutput(HeadOutput(t["heatmap"], t["regression"]), agents, int(t["num_points"]), t.get("interacted"))

    def run_box_head(self, refined: torch.Tensor, agents: Agents):
        """(code, logits, boxes) of the box head graph."""
        feeds = {"refined": refined, "agent_features": agents.features, "agent_scores": agents.scores,
                 "agent_cells": agents.cells, "agent_code": agents.code}
        outs = self.sessions[BOX_HEAD].run(None, {k: np.ascontiguousarray(v.detach().numpy()) for k, v in feeds.items()})
        return tuple(torch.from_numpy(o) for o in outs)

    @torch.no_grad()
    def predict(self, frames: list[Frame], route: int | None = None) -> list[Detections]:
        """Detections for frames, one at a time (with a memory they must be in scene order)."""
        return [self._predict_one(f, route) for f in frames]

    def _predict_one(self, frame: Frame, route: int | None) -> Detections:
        model = self.model
        timings = {}
        t = time.perf_counter()
        points = torch.as_tensor(np.asarray(frame.points, np.float32))
        routing = model._routing([frame], [points], route, hard=True)  # LID + router, as eager inference
        r = int(routing.index[0])
        timings["route"] = time.perf_counter() - t
        t = time.perf_counter()
        out = self.run_route(r, frame.points)
        timings["graph"] = time.perf_counter() - t
        t = time.perf_counter()
        agents = out.agents
        if out.interacted is not None:
            refined = out.interacted  # the GHN ran inside the route graph (timed with it)
        else:
            refined = model.interaction(agents.features, agents.positions, agents.mask, r)
        timings["interaction"] = time.perf_counter() - t
        fwd = ForwardOutput(out.head, agents, refined, None, None, timings)
        if model.memory is not None:
            t = time.perf_counter()
            model._apply_memory([frame], fwd)
            timings["memory"] = time.perf_counter() - t
        t = time.perf_counter()
        if fwd.out is None:
            _, logits, boxes = self.run_box_head(fwd.refined, agents)
        else:
            # The memory's recall ran the box head (eager) inside its loop: what a frame reports is
            # what the next frame recalls, and its recall slots are not the graph's L agents.
            logits, boxes = fwd.out.logits, fwd.out.boxes
        timings["box_head"] = time.perf_counter() - t
        t = time.perf_counter()
        score, label = torch.sigmoid(logits).max(dim=-1)
        # As eager predict: a frame without a point in range is a blank map, whose peaks are the bias.
        mask = fwd.agents.mask[0] if out.num_points > 0 else torch.zeros_like(fwd.agents.mask[0])
        result, idx = boxes_from_tensors(boxes[0], score[0], label[0], model.config, mask,
                                         bounded=model.config.decode.physical_bounds)
        recalled = None if fwd.agents.recalled is None else fwd.agents.recalled[0, idx].cpu().numpy()
        timings["decode"] = time.perf_counter() - t
        timings["total"] = sum(timings.values())
        return Detections(result, r, float(routing.d_hat[0]), fwd.refined[0, idx].detach().cpu(), timings,
                          routing.weights[0].detach().cpu().numpy(),
                          fwd.noise[0] if fwd.noise is not None else math.nan, recalled)
