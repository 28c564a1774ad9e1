"""What an agent looks like to a LiDAR: its size distribution and the part boxes it is cast as.

The annotation box is the label; the parts are the geometry inside it that the rays meet:
wheels under a raised body, a bonnet lower than the cabin, licence plates that return the
bright tail of real sweeps, a truck's cab ahead of its cargo box, a walker's swinging legs.
``agent_parts`` is what the renderer reads: part boxes in the agent's own frame, one row of
centres per frame where the shape moves (pedestrians walking).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ehope.structures import NUSCENES_MEAN_SIZE as MEAN

# nuScenes categories we emit: (w, l, h) mean size in metres, size jitter (a fraction of the
# mean, 1 sigma per axis w, l, h, clipped at 2 sigma) and LiDAR reflectivity of the body.
# The detection classes' means are nuScenes' own per-class mean boxes (the anchor sizes
# of mmdetection3d's nuScenes configs); a cycle's is its ridden size.
# Trucks and trailers vary most in length, as real ones do.
CATEGORY_SPECS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]] = {
    "vehicle.car": (MEAN["car"], (0.06, 0.08, 0.08), 0.45),
    "vehicle.emergency.police": ((2.0, 5.0, 1.85), (0.03, 0.04, 0.03), 0.6),
    "vehicle.emergency.ambulance": ((2.3, 6.3, 2.7), (0.04, 0.06, 0.04), 0.7),
    "vehicle.truck": (MEAN["truck"], (0.08, 0.15, 0.12), 0.4),
    "vehicle.bus.rigid": (MEAN["bus"], (0.04, 0.10, 0.05), 0.5),
    "vehicle.trailer": (MEAN["trailer"], (0.05, 0.15, 0.08), 0.45),
    "vehicle.construction": (MEAN["construction_vehicle"], (0.10, 0.15, 0.12), 0.55),
    "human.pedestrian.adult": (MEAN["pedestrian"], (0.08, 0.12, 0.06), 0.35),
    "human.pedestrian.child": ((0.5, 0.5, 1.2), (0.10, 0.12, 0.10), 0.35),
    "human.pedestrian.construction_worker": ((0.7, 0.75, 1.8), (0.06, 0.10, 0.05), 0.35),
    "human.pedestrian.police_officer": ((0.7, 0.75, 1.8), (0.06, 0.10, 0.05), 0.5),
    "vehicle.motorcycle": (MEAN["motorcycle"], (0.10, 0.08, 0.06), 0.5),
    "vehicle.bicycle": (MEAN["bicycle"], (0.08, 0.06, 0.06), 0.3),
    # nuScenes' cones are the tall (about 1 m) kind with reflective collars: their mean box is 1.06 m tall.
    "movable_object.trafficcone": (MEAN["traffic_cone"], (0.10, 0.10, 0.10), 0.55),
    # Barriers: w is the long side, across the barrier's heading (plastic or concrete jersey barriers).
    "movable_object.barrier": (MEAN["barrier"], (0.15, 0.10, 0.08), 0.6),
}

# Surfaces a part can have other than the agent's body reflectivity: tyres, tracks and glass
# return little; licence plates and cone collars are retro-reflective sheeting (above the
# ray caster's ``RETRO``, so they give the calibrated model's 101-255 intensities); workers'
# vests are bright fabric.
SURFACES: dict[str, float] = {"dark": 0.1, "retro": 0.95, "vest": 0.8}
PLATE = (0.52, 0.11)  # licence plate width and height, metres (0.02 m proud of the body)

# Walking (a pedestrian faster than ``WALKING_SPEED``, as the attribute "pedestrian.moving"):
# legs and arms swing fore and aft with a gait phase from the distance walked, one stride
# (two steps) per ``STRIDE`` x height / 1.76 m. A leg box's centre moves half way to its
# foot (a quarter step), an arm's less, against the leg of its side.
WALKING_SPEED = 0.3  # m/s
STRIDE = 1.4  # metres per stride for a 1.76 m adult
LEG_SWING, ARM_SWING = 0.25, 0.15  # centre amplitude, fractions of a step (half a stride)
DT = 0.1  # seconds between frames (10 Hz), unless ``agent_parts`` is told


class Part(NamedTuple):
    """A part box as fractions of its annotation box: centre ``x`` along the heading (of l,
    from the box centre), bottom ``z0`` and top ``z1`` (of h, from the box bottom), length
    ``l`` and width ``w``, centre ``y`` to the left (of w); its ``surface`` ("body": the
    agent's reflectivity, else a key of ``SURFACES``) and, for a walker's limbs, ``swing``:
    the amplitude of its fore-aft swing as a fraction of a step, signed by its phase."""

    x: float
    z0: float
    z1: float
    l: float  # the box convention's length
    w: float
    y: float = 0.0
    surface: str = "body"
    swing: float = 0.0


def _parts(mean, boxes) -> tuple[Part, ...]:
    """Parts from metric extents on a class's mean box: each ``(x0, x1, z0, z1, width, y,
    surface[, swing])``, x from the rear (-l/2) to the front (+l/2), z up from the bottom."""
    w, l, h = mean
    out = []
    for x0, x1, z0, z1, pw, y, surface, *swing in boxes:
        out.append(Part((x0 + x1) / 2 / l, z0 / h, z1 / h, (x1 - x0) / l, pw / w, y / w, surface, *swing))
    return tuple(out)


def _axles(mean, diameter, axles, inset=0.0):
    """One dark box per axle (x of the axle, metres) across the box (less ``inset`` each
    side): its ends are the pair of wheels the rays meet at the sides, its middle hides in
    the body above the ground clearance. A box per wheel would cost the ray caster twice
    as many slab tests for the same visible surfaces."""
    return [(ax - diameter / 2, ax + diameter / 2, 0.0, diameter, mean[0] - 2 * inset, 0.0, "dark") for ax in axles]


def _plates(mean, front_z, rear_z):
    """Front and rear licence plates (bottom heights ``front_z`` / ``rear_z``; None: none)."""
    l = mean[1]
    pw, ph = PLATE
    out = []
    if front_z is not None:
        out.append((l / 2 - 0.02, l / 2, front_z, front_z + ph, pw, 0.0, "retro"))
    if rear_z is not None:
        out.append((-l / 2, -l / 2 + 0.02, rear_z, rear_z + ph, pw, 0.0, "retro"))
    return out


def _car(mean, lightbar: bool = False):
    """A car: wheels at the corners (3 cm proud of the body's sides), a body raised 0.18 m
    between them up to the bonnet, a cabin of dark glass set back from the front (a long
    bonnet, a short boot), a roof set back further (the windscreen's slope as a step),
    plates front and back. Front and back differ."""
    w, l, h = mean
    f = l / 2
    top = h - 0.1 if lightbar else h
    roof = top - 0.12
    belt = 0.92
    boxes = _axles(mean, 0.65, (f - 0.95, -f + 1.0)) + [
        (-f + 0.02, f - 0.02, 0.18, belt, w - 0.06, 0.0, "body"),  # body between the bumpers
        (-f + 0.50, f - 1.50, belt, roof, w - 0.20, 0.0, "dark"),  # cabin glass from the windscreen's base
        (-f + 0.70, f - 2.05, roof, top, w - 0.28, 0.0, "body"),  # roof
    ] + _plates(mean, 0.38, 0.62)
    if lightbar:
        boxes.append((-0.5, 0.1, top, h, w - 0.6, 0.0, "body"))
    return _parts(mean, boxes)


def _ambulance(mean):
    """A van ambulance: wheels, a low body, a short glazed cab and the tall patient box."""
    w, l, h = mean
    f = l / 2
    boxes = _axles(mean, 0.75, (f - 1.0, -f + 1.3)) + [
        (-f + 0.02, f - 0.02, 0.22, 1.05, w - 0.06, 0.0, "body"),
        (f - 1.90, f - 0.55, 1.05, 2.10, w - 0.20, 0.0, "dark"),  # cab glass
        (-f + 0.02, f - 1.95, 1.05, h, w - 0.04, 0.0, "body"),  # patient box
    ] + _plates(mean, 0.40, 0.60)
    return _parts(mean, boxes)


def _truck(mean):
    """A rigid truck: a cab at the front (its glazed top set back), a gap, a taller cargo box
    on a chassis, big wheels front and rear, plates."""
    w, l, h = mean
    f = l / 2
    boxes = _axles(mean, 1.0, (f - 1.2, -f + 1.6)) + [
        (-f + 0.30, f - 0.10, 0.45, 1.05, w - 0.90, 0.0, "body"),  # chassis between the wheels
        (f - 2.10, f - 0.02, 0.50, 1.55, w - 0.04, 0.0, "body"),  # cab
        (f - 2.10, f - 0.20, 1.55, 0.9 * h, w - 0.08, 0.0, "dark"),  # cab windows, set back
        (-f + 0.02, f - 2.35, 1.05, h, w, 0.0, "body"),  # cargo box
    ] + _plates(mean, 0.45, 0.75)  # rear plate low on the chassis: its top below 1.2 m even on tall trucks
    return _parts(mean, boxes)


def _bus(mean):
    """A rigid bus: a long body raised 0.3 m, a rounded front (a step), a band of dark
    windows along its sides, wheels, plates."""
    w, l, h = mean
    f = l / 2
    boxes = _axles(mean, 1.0, (f - 2.6, -f + 3.0)) + [
        (-f + 0.02, f - 0.17, 0.30, h, w - 0.06, 0.0, "body"),
        (f - 0.17, f - 0.02, 0.35, h - 0.25, w - 0.30, 0.0, "body"),  # the rounded front
        (-f + 0.30, f - 0.25, 1.35, 2.95, w, 0.0, "dark"),  # side windows
    ] + _plates(mean, 0.45, 0.60)
    return _parts(mean, boxes)


def _trailer(mean):
    """A semi-trailer: a body on a raised floor, tandem wheels at the rear, landing gear at
    the front (the tractor is its own truck agent), a rear bumper panel (underrun guard and
    lights) holding the plate, whose top stays below 1.2 m as plate rules require."""
    w, l, h = mean
    f = l / 2
    boxes = _axles(mean, 1.0, (-f + 1.2, -f + 2.5), inset=0.05) + [
        (-f + 0.02, f, 1.25, h, w, 0.0, "body"),
        (f - 2.6, f - 2.4, 0.30, 1.25, w - 0.6, 0.0, "body"),  # landing gear
        (-f + 0.02, -f + 0.2, 0.5, 1.25, w - 0.1, 0.0, "body"),  # bumper panel
    ] + _plates(mean, None, 0.85)
    return _parts(mean, boxes)


def _construction(mean):
    """A tracked excavator: two tracks, the house over them, the cab on its left, a boom
    rising forward in two steps, the stick down to the bucket at the front."""
    w, l, h = mean
    f = l / 2
    side = w / 2 - 0.3
    boxes = [
        (-f + 0.2, f - 2.0, 0.0, 0.85, 0.6, side, "dark"),  # tracks
        (-f + 0.2, f - 2.0, 0.0, 0.85, 0.6, -side, "dark"),
        (-f, 0.6, 0.85, 2.15, w - 0.2, 0.0, "body"),  # house
        (-0.4, 0.6, 2.15, 3.0, 0.95, w / 2 - 0.575, "body"),  # cab
        (0.3, 1.4, 1.6, 2.5, 0.5, -0.3, "body"),  # boom, two steps
        (1.4, 2.3, 2.3, h, 0.5, -0.3, "body"),
        (2.3, 2.75, 0.6, 2.9, 0.4, -0.3, "body"),  # stick
        (2.45, f, 0.0, 0.7, 1.0, -0.3, "body"),  # bucket
    ]
    return _parts(mean, boxes)


def _pedestrian(mean, vest: bool = False, walking: bool = True):
    """A person: two legs, a torso (a worker's hi-vis vest), a head, two arms. Limbs marked
    ``swing`` move fore and aft when walking (``agent_parts``); standing, the legs are one
    box and the arms hang at the torso's sides (one box with it, as wide as the shoulders)."""
    h = mean[2]
    leg, torso = 0.49 * h, 0.85 * h
    if not walking:
        return _parts(mean, [
            (-0.08, 0.08, 0.0, leg, 0.32, 0.0, "body"),
            (-0.12, 0.12, leg, torso, 0.52, 0.0, "vest" if vest else "body"),
            (-0.10, 0.10, torso, h, 0.17, 0.0, "body"),  # head
        ])
    return _parts(mean, [
        (-0.08, 0.08, 0.0, leg, 0.14, 0.09, "body", LEG_SWING),
        (-0.08, 0.08, 0.0, leg, 0.14, -0.09, "body", -LEG_SWING),
        (-0.12, 0.12, leg, torso, 0.40, 0.0, "vest" if vest else "body"),
        (-0.10, 0.10, torso, h, 0.17, 0.0, "body"),  # head
        (-0.05, 0.05, 0.46 * h, 0.82 * h, 0.09, 0.26, "body", -ARM_SWING),
        (-0.05, 0.05, 0.46 * h, 0.82 * h, 0.09, -0.26, "body", ARM_SWING),
    ])


def _cycle(mean, wheel: float, tyre: float, body: float, rear_plate: bool):
    """A ridden cycle: two wheels (thin discs as boxes), a frame (a motorcycle's engine and
    tank: ``body`` wide), handlebars across the box, the rider's legs, leaning torso and head."""
    w, l, h = mean
    f = l / 2
    saddle = 0.62 * h
    boxes = [
        (-f, -f + wheel, 0.0, wheel, tyre, 0.0, "dark"),
        (f - wheel, f, 0.0, wheel, tyre, 0.0, "dark"),
        (-0.35 * l, 0.25 * l, 0.35 * wheel + 0.1, saddle, body, 0.0, "body"),  # frame
        (0.17 * l, 0.23 * l, 0.70 * h, 0.77 * h, w, 0.0, "body"),  # handlebars
        (-0.12 * l, 0.08 * l, 0.25 * h, saddle + 0.05 * h, 0.5 * w, 0.0, "body"),  # rider's legs
        (-0.20 * l, 0.05 * l, saddle, 0.88 * h, 0.62 * w, 0.0, "body"),  # torso, leaning forward
        (-0.04 * l, 0.08 * l, 0.86 * h, h, 0.3 * w, 0.0, "body"),  # head
    ]
    if rear_plate:
        boxes.append((-f, -f + 0.02, wheel + 0.02, wheel + 0.17, 0.2, 0.0, "retro"))  # on the rear fender
    return _parts(mean, boxes)


def _cone(mean):
    """A traffic cone: a square base and a stack narrowing upwards, its middle a
    retro-reflective collar."""
    w, l, h = mean
    return _parts(mean, [
        (-l / 2, l / 2, 0.0, 0.04, w, 0.0, "body"),  # base
        (-0.14, 0.14, 0.04, 0.48 * h, 0.28, 0.0, "body"),
        (-0.10, 0.10, 0.48 * h, 0.74 * h, 0.20, 0.0, "retro"),  # collar
        (-0.06, 0.06, 0.74 * h, h, 0.12, 0.0, "body"),
    ])


def _barrier(mean):
    """A jersey barrier: the long side is w; its profile narrows upwards in three steps."""
    w, l, h = mean
    return _parts(mean, [
        (-l / 2, l / 2, 0.0, 0.30 * h, w, 0.0, "body"),
        (-0.33 * l, 0.33 * l, 0.30 * h, 0.62 * h, w, 0.0, "body"),
        (-0.20 * l, 0.20 * l, 0.62 * h, h, w, 0.0, "body"),
    ])


def _mean(category):
    return CATEGORY_SPECS[category][0]


# Shapes: the parts of each category as fractions of its box (built on the class's mean box,
# so they scale with the sampled size). Every part lies inside the box and the top part
# reaches its top.
SHAPES: dict[str, tuple[Part, ...]] = {
    "vehicle.car": _car(_mean("vehicle.car")),
    "vehicle.emergency.police": _car(_mean("vehicle.emergency.police"), lightbar=True),
    "vehicle.emergency.ambulance": _ambulance(_mean("vehicle.emergency.ambulance")),
    "vehicle.truck": _truck(_mean("vehicle.truck")),
    "vehicle.bus.rigid": _bus(_mean("vehicle.bus.rigid")),
    "vehicle.trailer": _trailer(_mean("vehicle.trailer")),
    "vehicle.construction": _construction(_mean("vehicle.construction")),
    "human.pedestrian.adult": _pedestrian(_mean("human.pedestrian.adult")),
    "human.pedestrian.child": _pedestrian(_mean("human.pedestrian.adult")),
    "human.pedestrian.construction_worker": _pedestrian(_mean("human.pedestrian.adult"), vest=True),
    "human.pedestrian.police_officer": _pedestrian(_mean("human.pedestrian.adult")),
    "vehicle.motorcycle": _cycle(_mean("vehicle.motorcycle"), wheel=0.62, tyre=0.14, body=0.40, rear_plate=True),
    "vehicle.bicycle": _cycle(_mean("vehicle.bicycle"), wheel=0.66, tyre=0.05, body=0.06, rear_plate=False),
    "movable_object.trafficcone": _cone(_mean("movable_object.trafficcone")),
    "movable_object.barrier": _barrier(_mean("movable_object.barrier")),
}
SOLID = (Part(0.0, 0.0, 1.0, 1.0, 1.0),)  # a category without a shape is its box
# A pedestrian who never walks in the scene is rigid: legs together, arms at the sides.
STANDING: dict[str, tuple[Part, ...]] = {
    c: _pedestrian(_mean("human.pedestrian.adult"), vest=c.endswith("construction_worker"), walking=False)
    for c in SHAPES if c.startswith("human.pedestrian")
}


CYCLES = ("vehicle.bicycle", "vehicle.motorcycle")
# A riderless cycle is its frame alone: this fraction of the ridden height (the box is cut
# down to it, so the annotation bounds the geometry as in nuScenes).
RIDERLESS_HEIGHT = 0.8
RIDERLESS = (Part(0.0, 0.0, 1.0, 1.0, 0.4),)  # one narrow frame as tall as its box


def shape_parts(track, dt: float = DT) -> tuple[Part, ...]:
    """The part boxes of an agent (see ``SHAPES``); a riderless cycle is one narrow frame as
    tall as its box; a pedestrian who never walks stands (``STANDING``)."""
    if track.category in CYCLES and not track.ridden:
        return RIDERLESS
    if track.category in STANDING and not gait_phase(track, len(track.xy), dt)[1].any():
        return STANDING[track.category]
    return SHAPES.get(track.category, SOLID)


def annotated_size(category: str, size, ridden: bool) -> np.ndarray:
    """The box of an agent of ``size`` (the ridden size for cycles): a riderless cycle's box
    is only as tall as its frame."""
    size = np.asarray(size, np.float64).copy()
    if category in CYCLES and not ridden:
        size[2] *= RIDERLESS_HEIGHT
    return size


def sample_size(category: str, rng: np.random.Generator) -> np.ndarray:
    mean, jitter, _ = CATEGORY_SPECS[category]
    return np.asarray(mean) * (1 + np.asarray(jitter) * np.clip(rng.standard_normal(3), -2, 2))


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


def gait_phase(track, frames: int, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """(frames,) gait phase (radians, from the distance walked) and whether the agent walks."""
    xy = np.asarray(track.xy, np.float64)
    idx = np.minimum(np.arange(frames), len(xy) - 1)
    speed = np.hypot(*track.velocity(dt).T)[idx]
    step = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
    walked = np.concatenate([[0.0], np.cumsum(step)])[idx]
    stride = STRIDE * float(track.size[2]) / 1.76
    return 2 * np.pi * walked / stride, speed > WALKING_SPEED


def agent_parts(track, frames: int, dt: float = DT) -> Parts:
    """The part boxes ``track`` is cast as, over ``frames`` frames (see ``SHAPES``); a
    walking pedestrian's limbs swing (``gait_phase``), else the shape is rigid (F = 1)."""
    w, l, h = (float(v) for v in track.size)
    rows = shape_parts(track, dt)
    center = np.array([[p.x * l, p.y * w, h * (p.z0 + p.z1) / 2] for p in rows])
    size = np.array([[w * p.w, l * p.l, h * (p.z1 - p.z0)] for p in rows])
    refl = np.array([float(track.reflectivity) if p.surface == "body" else SURFACES[p.surface] for p in rows])
    swing = np.array([p.swing for p in rows])
    if swing.any() and len(track.xy) > 1:
        phase, walking = gait_phase(track, frames, dt)
        if walking.any():
            step = STRIDE * h / 1.76 / 2
            # A limb never leaves the box: its swing is capped by the room fore and aft.
            room = np.maximum(l / 2 - size[:, 1] / 2 - np.abs(center[:, 0]), 0.0)
            amp = np.minimum(np.abs(swing) * step, room) * np.sign(swing)
            dx = (walking * np.sin(phase))[:, None] * amp[None]
            moving = np.repeat(center[None], frames, axis=0)
            moving[:, :, 0] += dx
            return Parts(moving, size, refl)
    return Parts(center[None], size, refl)
