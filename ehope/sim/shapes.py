"""What an agent looks like to a LiDAR: its size distribution and the part boxes it is cast as.

The annotation box is the label; the parts are the geometry inside it that the rays meet
(a bonnet and a cabin, a cab and a cargo body, a rider on a bike). ``agent_parts`` is what
the renderer reads: part boxes in the agent's own frame, per frame where the shape moves.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# nuScenes categories we emit: (w, l, h) mean size in metres, size jitter (a fraction,
# 1 sigma per axis) and LiDAR reflectivity (construction workers' vests and cones are bright).
CATEGORY_SPECS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "vehicle.car": ((1.9, 4.6, 1.7), 0.08, 0.45),
    "vehicle.emergency.police": ((2.0, 5.0, 1.6), 0.03, 0.6),
    "vehicle.emergency.ambulance": ((2.3, 6.2, 2.6), 0.04, 0.7),
    "vehicle.truck": ((2.5, 7.0, 3.2), 0.12, 0.4),
    "vehicle.bus.rigid": ((2.9, 11.5, 3.4), 0.05, 0.5),
    "vehicle.trailer": ((2.5, 11.0, 3.6), 0.12, 0.45),
    "vehicle.construction": ((2.8, 6.5, 3.2), 0.15, 0.55),
    "human.pedestrian.adult": ((0.65, 0.7, 1.75), 0.08, 0.35),
    "human.pedestrian.child": ((0.5, 0.5, 1.2), 0.1, 0.35),
    "human.pedestrian.construction_worker": ((0.7, 0.75, 1.8), 0.06, 0.8),
    "human.pedestrian.police_officer": ((0.7, 0.75, 1.8), 0.06, 0.7),
    "vehicle.motorcycle": ((0.8, 2.1, 1.5), 0.08, 0.5),
    "vehicle.bicycle": ((0.6, 1.75, 1.3), 0.06, 0.3),
    "movable_object.trafficcone": ((0.4, 0.4, 0.75), 0.1, 0.85),
    "movable_object.barrier": ((2.2, 0.5, 1.0), 0.15, 0.6),
}

# Shapes: an agent is cast as a few boxes inside its annotation box, so the points trace a
# bonnet and cabin, a cab and cargo body, a rider on a bike, a trailer's raised floor.
# Each part: (centre offset along the heading as a fraction of l, z bottom and top as
# fractions of h, length and width fractions). Categories not listed are one solid box.
SHAPES: dict[str, tuple[tuple[float, float, float, float, float], ...]] = {
    "vehicle.car": ((0.0, 0.0, 0.55, 1.0, 1.0), (-0.08, 0.55, 1.0, 0.55, 0.9)),
    "vehicle.emergency.police": ((0.0, 0.0, 0.55, 1.0, 1.0), (-0.08, 0.55, 1.0, 0.55, 0.9)),
    "vehicle.truck": ((0.37, 0.0, 1.0, 0.26, 1.0), (-0.13, 0.15, 0.9, 0.72, 1.0)),
    "vehicle.trailer": ((0.0, 0.18, 1.0, 1.0, 1.0),),
    "vehicle.motorcycle": ((0.0, 0.0, 0.55, 1.0, 0.5), (-0.1, 0.55, 1.0, 0.4, 1.0)),
    "vehicle.bicycle": ((0.0, 0.0, 0.55, 1.0, 0.4), (-0.1, 0.55, 1.0, 0.35, 1.0)),
}


CYCLES = ("vehicle.bicycle", "vehicle.motorcycle")
# A riderless cycle is its frame alone: this fraction of the ridden height (the box is cut
# down to it, so the annotation bounds the geometry as in nuScenes).
RIDERLESS_HEIGHT = 0.8


def shape_parts(track) -> tuple[tuple[float, float, float, float, float], ...]:
    """The part boxes of an agent (see ``SHAPES``); a riderless cycle is one narrow frame as
    tall as its box."""
    if track.category in CYCLES and not track.ridden:
        return ((0.0, 0.0, 1.0, 1.0, 0.4),)
    return SHAPES.get(track.category, ((0.0, 0.0, 1.0, 1.0, 1.0),))


def annotated_size(category: str, size, ridden: bool) -> np.ndarray:
    """The box of an agent of ``size`` (the ridden size for cycles): a riderless cycle's box
    is only as tall as its frame."""
    size = np.asarray(size, np.float64).copy()
    if category in CYCLES and not ridden:
        size[2] *= RIDERLESS_HEIGHT
    return size


def sample_size(category: str, rng: np.random.Generator) -> np.ndarray:
    mean, jitter, _ = CATEGORY_SPECS[category]
    return np.asarray(mean) * (1 + jitter * np.clip(rng.standard_normal(3), -2, 2))




@dataclass(frozen=True)
class Parts:
    """An agent's part boxes in its own frame: x along its heading, y to its left, z up from
    the bottom of its annotation box. Every part keeps the agent's yaw."""

    center: np.ndarray  # (F, K, 3) metres; F = 1 for a rigid shape, else one row per frame
    size: np.ndarray  # (K, 3) w (across), l (along), h metres
    reflectivity: np.ndarray  # (K,) in [0, 1]; > 0.9 is retro-reflective

    def at(self, frame: int) -> np.ndarray:
        """(K, 3) part centres in ``frame``."""
        return self.center[0 if len(self.center) == 1 else frame]


def agent_parts(track, frames: int) -> Parts:
    """The part boxes ``track`` is cast as, over ``frames`` frames (see ``SHAPES``)."""
    w, l, h = (float(v) for v in track.size)
    rows = shape_parts(track)
    center = np.array([[fx * l, 0.0, h * (z0 + z1) / 2] for fx, z0, z1, _, _ in rows])
    size = np.array([[w * fw, l * fl, h * (z1 - z0)] for fx, z0, z1, fl, fw in rows])
    return Parts(center[None], size, np.full(len(rows), float(track.reflectivity)))
