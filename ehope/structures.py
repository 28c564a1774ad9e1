"""Typed records passed between the pipeline's stages.

One box convention everywhere (docs/conventions.md §2): ego frame x forward, y left, z up, metres;
``center`` is the box centre (not the bottom); ``size`` is (w, l, h) as nuScenes writes it
(w across, l along the heading); ``yaw`` is counter-clockwise about +z from +x, in radians;
``velocity`` is (vx, vy) in m/s, in the same frame as the centre.

Numpy arrays are used at data boundaries (datasets, evaluation); the model works on torch
tensors and converts at its edges.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

# The 10 nuScenes detection classes, in the devkit's order.
DETECTION_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(DETECTION_CLASSES)}
# The five rarest classes in nuScenes; LT-mAP averages AP over these (docs/conventions.md §2, §7).
LONG_TAIL_CLASSES: tuple[str, ...] = ("construction_vehicle", "trailer", "bus", "motorcycle", "bicycle")

# nuScenes' per-class mean box (w, l, h) in metres (the anchor sizes of mmdetection3d's
# nuScenes configs): the simulator's mean agent sizes and the detector's decoding bounds.
NUSCENES_MEAN_SIZE: dict[str, tuple[float, float, float]] = {
    "car": (1.95, 4.61, 1.72),
    "truck": (2.46, 6.74, 2.73),
    "bus": (2.94, 11.19, 3.47),
    "trailer": (2.87, 12.01, 3.82),
    "construction_vehicle": (2.73, 6.38, 3.13),
    "pedestrian": (0.66, 0.73, 1.76),
    "motorcycle": (0.76, 2.10, 1.44),
    "bicycle": (0.60, 1.68, 1.27),
    "traffic_cone": (0.40, 0.40, 1.06),
    "barrier": (2.49, 0.49, 0.98),
}


@dataclass
class Boxes:
    """N oriented 3-D boxes in one frame (see the module docstring for the convention)."""

    center: np.ndarray  # (N, 3) float
    size: np.ndarray  # (N, 3) float, (w, l, h)
    yaw: np.ndarray  # (N,) float, radians
    label: np.ndarray  # (N,) int, index into DETECTION_CLASSES
    velocity: np.ndarray = None  # (N, 2) float, m/s; zeros when unknown
    score: np.ndarray = None  # (N,) float; 1.0 for ground truth
    track_id: np.ndarray = None  # (N,) int; -1 when unassigned
    num_points: np.ndarray = None  # (N,) int; LiDAR points inside (ground truth), -1 unknown
    instance_token: list[str] | None = None  # ground truth only

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64).reshape(-1, 3)
        n = len(self.center)
        self.size = np.asarray(self.size, dtype=np.float64).reshape(n, 3)
        self.yaw = np.asarray(self.yaw, dtype=np.float64).reshape(n)
        self.label = np.asarray(self.label, dtype=np.int64).reshape(n)
        self.velocity = (
            np.zeros((n, 2)) if self.velocity is None else np.asarray(self.velocity, np.float64).reshape(n, 2)
        )
        self.score = np.ones(n) if self.score is None else np.asarray(self.score, np.float64).reshape(n)
        self.track_id = (
            np.full(n, -1, np.int64) if self.track_id is None else np.asarray(self.track_id, np.int64).reshape(n)
        )
        self.num_points = (
            np.full(n, -1, np.int64) if self.num_points is None else np.asarray(self.num_points, np.int64).reshape(n)
        )
        if self.instance_token is not None and len(self.instance_token) != n:
            raise ValueError(f"Boxes: {len(self.instance_token)} instance tokens for {n} boxes")

    def __len__(self) -> int:
        return len(self.center)

    @classmethod
    def empty(cls) -> "Boxes":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64))

    def subset(self, index) -> "Boxes":
        """Boxes selected by a boolean mask or an integer index array."""
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)
        tokens = None if self.instance_token is None else [self.instance_token[i] for i in index]
        return Boxes(
            self.center[index], self.size[index], self.yaw[index], self.label[index], self.velocity[index],
            self.score[index], self.track_id[index], self.num_points[index], tokens,
        )

    def as_records(self, held: np.ndarray | None = None, digits: int = 3) -> list[dict]:
        """One plain dict per box (JSON-ready): centre, size (w, l, h), yaw, velocity, class, score,
        track id and, when ``held`` is given, whether the memory held it unobserved this frame."""
        rows = []
        for k in range(len(self)):
            row = {
                "center": [round(float(v), digits) for v in self.center[k]],
                "size": [round(float(v), digits) for v in self.size[k]],
                "yaw": round(float(self.yaw[k]), digits + 1),
                "velocity": [round(float(v), digits) for v in self.velocity[k]],
                "class": DETECTION_CLASSES[int(self.label[k])],
                "score": round(float(self.score[k]), digits + 1),
                "track_id": int(self.track_id[k]),
            }
            if held is not None:
                row["held"] = bool(held[k])
            rows.append(row)
        return rows

    def transformed(self, transform: np.ndarray) -> "Boxes":
        """The same boxes under a rigid 4x4 transform (rotation about z assumed for yaw)."""
        rot, trans = transform[:3, :3], transform[:3, 3]
        dyaw = np.arctan2(rot[1, 0], rot[0, 0])
        vel3 = np.concatenate([self.velocity, np.zeros((len(self), 1))], axis=1) @ rot.T
        return replace(
            self,
            center=self.center @ rot.T + trans,
            yaw=wrap_angle(self.yaw + dyaw),
            velocity=vel3[:, :2],
        )


def wrap_angle(angle):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class Frame:
    """One LiDAR key frame as a car sees it, plus (optionally) its ground truth.

    ``points`` are in the ego frame at the key frame's timestamp: columns x, y, z,
    intensity, time lag in seconds (0 for the key sweep, > 0 for older stacked sweeps).
    """

    points: np.ndarray  # (N, 5) float32
    timestamp: int  # microseconds
    ego_to_global: np.ndarray  # (4, 4) float64
    lidar_to_ego: np.ndarray  # (4, 4) float64
    sample_token: str = ""
    scene_token: str = ""
    scene_name: str = ""
    frame_index: int = 0  # position in its scene
    boxes: Boxes | None = None  # ground truth in the ego frame; None when unlabelled
    meta: dict = field(default_factory=dict)  # loader notes, e.g. dropped NaN points

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])
