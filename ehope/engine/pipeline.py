"""The per-frame pipeline a robot stack calls: points in, tracked boxes out.

    pipe = Pipeline.from_pretrained()                 # the shipped weights
    points = read_points("000042.bin")                # a point file -> ego-frame (N, 5) (ehope.data.frames)
    out = pipe.step(points, ego_to_global, timestamp)  # one LiDAR frame
    pipe.reset()                                      # a new episode

Each ``step`` runs the whole method on one frame: the LID monitor picks a route (Eq. 1),
the detector runs that route's backbone and Grassmannian hypergraph network (Eq. 2–3), the
episodic memory reads and writes (Eq. 4), and the tracker keeps ids through occlusions and
the active traffic rules. State (memory, tracks, stacked sweeps) lives in the pipeline
between steps and is cleared by ``reset``; nothing is global, so several pipelines can run
side by side.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ehope.data.frames import frame_points
from ehope.engine.inference import data_sweeps, load_model
from ehope.errors import ConfigError, DataError
from ehope.lid.router import ROUTE_NAMES
from ehope.structures import Boxes, Frame
from ehope.track import TRACKERS, make_tracker
from ehope.track.rules import Rule


@dataclass
class PipelineOutput:
    """What one ``Pipeline.step`` returns (ego frame of that step, metres, radians, m/s)."""

    boxes: Boxes  # tracked boxes with ``track_id`` and ``score`` (the detections when there is no tracker)
    held: np.ndarray  # (N,) bool: kept by the memory/tracker although not observed in this frame
    route: str  # "shallow" | "medium" | "deep"
    d_hat: float  # the frame's TwoNN intrinsic-dimension estimate (NaN when routing does not use it)
    rules: list[Rule] = field(default_factory=list)  # active traffic rules (e.g. a remembered lane closure)
    latency_s: float = 0.0  # wall time of the model and the tracker on this frame
    detections: Boxes | None = None  # the detector's own boxes, before tracking


class Pipeline:
    """Enhanced HOPE end to end on a stream of frames, one call per frame."""

    def __init__(self, model: torch.nn.Module, tracker: str | None = "hope", sweeps: int = 1,
                 route: int | None = None):
        if tracker is not None and tracker not in TRACKERS:
            raise ConfigError(f"tracker {tracker!r}: choose one of {', '.join(TRACKERS)} or None")
        if route is not None and route not in range(len(ROUTE_NAMES)):
            raise ConfigError(f"route {route!r}: choose 0 (shallow), 1 (medium), 2 (deep) or None (LID routing)")
        if sweeps < 1:
            raise ConfigError(f"sweeps must be >= 1, got {sweeps}")
        self.model = model.eval()
        self.route = route
        self.sweeps = int(sweeps)
        device = str(next(model.parameters()).device)
        self.tracker = make_tracker(tracker, device=device) if tracker is not None else None
        self._past: deque[tuple[np.ndarray, np.ndarray, float]] = deque(maxlen=self.sweeps - 1)
        self._last_time: float | None = None
        self.reset()

    @classmethod
    def from_pretrained(cls, checkpoint: str | Path | None = None, device: str = "cpu", tracker: str | None = "hope",
                        routing: str | None = None, route: int | None = None) -> "Pipeline":
        """A pipeline around a checkpoint (default: the shipped weights), with the sweeps it was trained on.

        ``routing`` overrides the config's routing mode (``lid``, ``static_deep``, ``random``);
        ``route`` forces one route for every frame.
        """
        model, _, meta = load_model(checkpoint, device=device, routing=routing)  # None: the shipped weights
        return cls(model, tracker=tracker, sweeps=data_sweeps(meta), route=route)

    def reset(self) -> None:
        """Start a new episode: clear the memory's buffers and test-time weights, the tracks and past sweeps."""
        self.model.reset()
        if self.tracker is not None:
            self.tracker.reset()
        self._past.clear()
        self._last_time = None

    @torch.no_grad()
    def step(self, points, ego_to_global=None, timestamp: float | None = None) -> PipelineOutput:
        """One frame: ``points`` (N, 3|4|5) x, y, z[, intensity 0–255[, time lag]] in the ego frame, metres
        (a KITTI / nuScenes / ``.npy`` / ``.pcd`` file: ``ehope.data.frames.read_points``);
        ``ego_to_global`` the 4x4 ego pose (identity when None: tracks then stay in the ego frame);
        ``timestamp`` in seconds (default: 0.1 s after the previous frame, a 10 Hz LiDAR)."""
        pose = np.eye(4) if ego_to_global is None else np.asarray(ego_to_global, np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise DataError(f"ego_to_global: expected a finite 4x4 pose, got shape {pose.shape}")
        if timestamp is None:
            timestamp = 0.0 if self._last_time is None else self._last_time + 0.1
        timestamp = float(timestamp)
        if self._last_time is not None and not timestamp > self._last_time:
            raise DataError(f"timestamp {timestamp} s is not after the previous frame's {self._last_time} s; "
                            "call reset() to start a new episode")
        key = frame_points(points, "points")
        frame = Frame(points=self._stack(key, pose, timestamp), timestamp=int(round(timestamp * 1e6)),
                      ego_to_global=pose, lidar_to_ego=np.eye(4))
        t0 = time.perf_counter()
        det = self.model.predict([frame], route=self.route)[0]
        if self.tracker is None:
            boxes, held, rules = det.boxes, np.zeros(len(det.boxes), bool), []
        else:
            tracked = self.tracker.update(det.boxes, pose, timestamp, points=frame.points, noise=det.sensor_noise)
            boxes, held, rules = tracked.boxes, tracked.held, tracked.rules
        latency = time.perf_counter() - t0
        self._past.append((key, pose, timestamp))
        self._last_time = timestamp
        return PipelineOutput(boxes, held, ROUTE_NAMES[int(det.route)], float(det.d_hat), list(rules), latency,
                              det.boxes)

    def _stack(self, key: np.ndarray, pose: np.ndarray, timestamp: float) -> np.ndarray:
        """The key sweep plus the past ``sweeps - 1`` ones, moved into this frame's ego frame, with their
        time lag in the last column (what the loader gives a multi-sweep model)."""
        if not self._past:
            return key
        to_ego = np.linalg.inv(pose)
        parts = [key]
        for pts, past_pose, past_time in reversed(self._past):
            moved = pts.copy()
            rigid = to_ego @ past_pose
            moved[:, :3] = pts[:, :3] @ rigid[:3, :3].T + rigid[:3, 3]
            moved[:, 4] = timestamp - past_time
            parts.append(moved)
        return np.concatenate(parts).astype(np.float32)
