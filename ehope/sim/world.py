"""The world a scene is made of: paths, agent tracks, static structures, rules.

Agents move along ``Path`` polylines with a per-frame speed profile, so lane following,
lane changes, turns and braking are all "a path and a speed profile". Every agent's whole
trajectory is computed up front (``AgentTrack``), which keeps the per-frame work down to
ray casting and lets the scene check that no two boxes ever overlap.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ehope.sim.shapes import CATEGORY_SPECS, CYCLES, RIDERLESS_HEIGHT, annotated_size, sample_size  # noqa: F401  (re-exported)
from ehope.sim.terrain import Road, Terrain

# Static structure kinds: reflectivity, extra range noise (vegetation is ragged) and porosity
# (the probability that a ray passes through: foliage lets about 40 % of rays on to what lies
# behind; the world-3 scenery only, ``ehope.sim.dataset``).
STRUCTURE_SPECS: dict[str, tuple[float, float, float]] = {
    "building": (0.3, 0.0, 0.0),
    "wall": (0.35, 0.0, 0.0),
    "guardrail": (0.55, 0.0, 0.0),
    "pole": (0.4, 0.0, 0.0),
    "vegetation": (0.2, 0.12, 0.4),
    "sidewalk": (0.18, 0.0, 0.0),
    "sign": (0.97, 0.0, 0.0),  # retroreflective sheeting
    "sign_post": (0.4, 0.0, 0.0),
    "fence": (0.3, 0.0, 0.3),  # slats or mesh: some rays pass between them
}


class Path:
    """A polyline in the global ground plane, sampled by arc length."""

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points, np.float64)
        seg = np.diff(pts, axis=0)
        keep = np.concatenate([[True], np.hypot(seg[:, 0], seg[:, 1]) > 1e-6])
        self.points = pts[keep]
        seg = np.diff(self.points, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        self.heading = np.arctan2(seg[:, 1], seg[:, 0])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def sample(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) at arc lengths ``s`` (extrapolated linearly)."""
        s = np.asarray(s, np.float64)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.heading) - 1)
        h = self.heading[i]
        ds = s - self.s[i]
        xy = self.points[i] + np.stack([np.cos(h), np.sin(h)], -1) * ds[..., None]
        # Smooth the heading across polyline vertices by sampling the chord around s.
        a = self._chord(s - 0.6)
        b = self._chord(s + 0.6)
        d = b - a
        heading = np.where(np.hypot(d[..., 0], d[..., 1]) > 1e-6, np.arctan2(d[..., 1], d[..., 0]), h)
        return xy, heading

    def _chord(self, s):
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.heading) - 1)
        h = self.heading[i]
        ds = s - self.s[i]
        return self.points[i] + np.stack([np.cos(h), np.sin(h)], -1) * ds[..., None]


def build_path(start, heading: float, segments: list[tuple]) -> Path:
    """A path from ``start`` with ``heading`` and a list of segments:

    ``("straight", length)``, ``("arc", radius, angle)`` (angle > 0 turns left),
    ``("shift", length, lateral)`` (a lane change: a smooth sideways move, + = left).
    """
    pts = [np.asarray(start, np.float64)]
    pos = pts[0].copy()
    h = float(heading)
    for seg in segments:
        kind = seg[0]
        if kind == "straight":
            n = max(2, int(seg[1] / 2.0) + 1)
            for u in np.linspace(0, seg[1], n)[1:]:
                pts.append(pos + u * np.array([np.cos(h), np.sin(h)]))
            pos = pts[-1].copy()
        elif kind == "arc":
            radius, angle = seg[1], seg[2]
            n = max(4, int(abs(angle) * radius / 0.5))
            sign = np.sign(angle)
            centre = pos + radius * np.array([np.cos(h + sign * np.pi / 2), np.sin(h + sign * np.pi / 2)])
            a0 = h - sign * np.pi / 2
            for u in np.linspace(0, angle, n + 1)[1:]:
                a = a0 + u
                pts.append(centre + radius * np.array([np.cos(a), np.sin(a)]))
            pos = pts[-1].copy()
            h = h + angle
        elif kind == "shift":
            length, lateral = seg[1], seg[2]
            n = max(6, int(length / 1.0))
            fwd = np.array([np.cos(h), np.sin(h)])
            left = np.array([-np.sin(h), np.cos(h)])
            for u in np.linspace(0, 1, n + 1)[1:]:
                pts.append(pos + fwd * u * length + left * lateral * 0.5 * (1 - np.cos(np.pi * u)))
            pos = pts[-1].copy()
        else:
            raise ValueError(f"unknown path segment {kind!r}")
    return Path(np.stack(pts))


def speed_profile(frames: int, dt: float, keys: list[tuple[float, float]]) -> np.ndarray:
    """Per-frame speed (m/s) by linear interpolation of (time s, speed) key points."""
    t = np.arange(frames) * dt
    kt = np.array([k[0] for k in keys], np.float64)
    kv = np.array([k[1] for k in keys], np.float64)
    return np.maximum(np.interp(t, kt, kv), 0.0)


@dataclass
class AgentTrack:
    """One annotated agent over the whole scene (global frame)."""

    category: str
    size: np.ndarray  # (3,) w, l, h
    xy: np.ndarray  # (T, 2)
    yaw: np.ndarray  # (T,)
    z: float  # box centre height
    parked: bool = False  # vehicle attribute "parked" rather than "stopped" when still
    ridden: bool = True  # cycles: with rider
    reflectivity: float = 0.45
    role: str = ""  # scenario role, e.g. "occluder", "hidden_target", "lead"
    attached_to: int = -1  # a trailer's tractor (index into the scene's agents)

    def velocity(self, dt: float) -> np.ndarray:
        """(T, 2) velocity in m/s by central differences."""
        return np.gradient(self.xy, dt, axis=0) if len(self.xy) > 1 else np.zeros_like(self.xy)

    def attributes(self, dt: float) -> list[str]:
        """The nuScenes attribute name per frame ('' for cones and barriers)."""
        speed = np.hypot(*self.velocity(dt).T)
        moving = speed > 0.3
        cat = self.category
        if cat.startswith("human.pedestrian"):
            return ["pedestrian.moving" if m else "pedestrian.standing" for m in moving]
        if cat in ("vehicle.bicycle", "vehicle.motorcycle"):
            return ["cycle.with_rider" if (self.ridden or m) else "cycle.without_rider" for m in moving]
        if cat.startswith("movable_object"):
            return [""] * len(moving)
        still = "vehicle.parked" if self.parked else "vehicle.stopped"
        return ["vehicle.moving" if m else still for m in moving]


def drive(frames: int, dt: float, v_cruise: float, v0: float | None = None, s0: float = 0.0,
          stops: tuple = (), limits: tuple = (), accel: float = 2.0, decel: float = 3.0,
          speed_keys: tuple = ()) -> np.ndarray:
    """Per-frame arc length of a simple longitudinal controller.

    ``stops``: (s_stop, t_go) — stop before arc length ``s_stop`` until time ``t_go`` (a red
    light, a jaywalker); ``limits``: (s_from, s_to, v_max) speed limits on a stretch (a work
    zone); ``speed_keys``: (t, v) key points overriding ``v_cruise`` over time (braking).
    Acceleration and deceleration are bounded, so braking looks like braking.
    """
    v = v_cruise if v0 is None else v0
    s = s0
    out = np.empty(frames)
    kt = np.array([k[0] for k in speed_keys]) if speed_keys else None
    kv = np.array([k[1] for k in speed_keys]) if speed_keys else None
    for i in range(frames):
        out[i] = s
        t = i * dt
        target = float(np.interp(t, kt, kv)) if speed_keys else v_cruise
        for s_from, s_to, v_max in limits:
            lead = max(v * v - v_max * v_max, 0.0) / (2 * decel) + 2.0
            if s_from - lead <= s <= s_to:
                target = min(target, v_max)
        for s_stop, t_go in stops:
            if t < t_go and s < s_stop + 0.5:
                target = min(target, np.sqrt(2 * decel * 0.8 * max(s_stop - s - 0.3, 0.0)))
        dv = np.clip(target - v, -decel * 1.6 * dt, accel * dt)
        v = max(v + dv, 0.0)
        s += v * dt
    return out


def track_on_path(category: str, path: Path, s: np.ndarray, rng: np.random.Generator, size=None,
                  z_ground: float = 0.0, **kw) -> AgentTrack:
    """An agent following ``path`` at per-frame arc lengths ``s``."""
    size = annotated_size(category, sample_size(category, rng) if size is None else size, kw.get("ridden", True))
    xy, yaw = path.sample(np.asarray(s, np.float64))
    refl = CATEGORY_SPECS[category][2] * float(np.clip(1 + 0.15 * rng.standard_normal(), 0.6, 1.4))
    return AgentTrack(category, size, xy, yaw, z_ground + size[2] / 2, reflectivity=refl, **kw)


def static_track(category: str, xy, yaw: float, frames: int, rng: np.random.Generator, size=None,
                 z_ground: float = 0.0, **kw) -> AgentTrack:
    size = annotated_size(category, sample_size(category, rng) if size is None else size, kw.get("ridden", True))
    xy = np.broadcast_to(np.asarray(xy, np.float64), (frames, 2)).copy()
    refl = CATEGORY_SPECS[category][2] * float(np.clip(1 + 0.15 * rng.standard_normal(), 0.6, 1.4))
    return AgentTrack(category, size, xy, np.full(frames, float(yaw)), z_ground + size[2] / 2,
                      reflectivity=refl, **kw)


def trailer_behind(truck: AgentTrack, path: Path, s_truck: np.ndarray, rng, index: int) -> AgentTrack:
    """A trailer hitched behind ``truck`` on the same path (``s_truck`` its per-frame arc length).

    Its box stands on the ground (it holds the wheels, as nuScenes' trailer boxes do); the
    body is the raised part in ``SHAPES``."""
    size = sample_size("vehicle.trailer", rng)
    size[0] = truck.size[0]
    gap = 0.8
    s = np.asarray(s_truck) - (truck.size[1] / 2 + gap + size[1] / 2)
    xy, yaw = path.sample(s)
    return AgentTrack("vehicle.trailer", size, xy, yaw, size[2] / 2, parked=truck.parked,
                      reflectivity=0.45, attached_to=index)


@dataclass
class Structure:
    """A static box that reflects LiDAR but is not annotated (buildings, poles, signs...)."""

    kind: str
    center: np.ndarray  # (3,)
    size: np.ndarray  # (3,) w, l, h
    yaw: float
    name: str = ""  # e.g. the sign's id for the side table

    @property
    def reflectivity(self) -> float:
        return STRUCTURE_SPECS[self.kind][0]


@dataclass
class RuleZone:
    """A traffic rule active while the ego is inside a stretch of road (e.g. a work zone)."""

    kind: str  # "lane_closure" | "speed_limit"
    value: float  # closed lane index, or the limit in km/h
    start_xy: np.ndarray  # where the rule begins (the sign), global
    end_xy: np.ndarray  # where it ends, global
    sign: str = ""  # the sign structure that announces it


@dataclass
class SceneSpec:
    """Everything needed to render a scene's frames."""

    name: str
    family: str
    scenario: str
    description: str
    frames: int
    dt: float
    ego_xy: np.ndarray  # (T, 2)
    ego_yaw: np.ndarray  # (T,)
    agents: list[AgentTrack]
    structures: list[Structure]
    weather_kind: str = "clear"
    weather_intensity: np.ndarray = None  # (T,)
    rules: list[RuleZone] = field(default_factory=list)
    lane_marks: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (origin, direction) of marked lines
    location: str = "ehope-synthetic"
    # The ground (``ehope.sim.terrain``): the builder's terrain, else one derived from the
    # roads (``roads``: the builder's, else read off the kerbs and guard rails) when the
    # data set's scenery has terrain. Roads run along the scene's x (or y) axis.
    roads: list[Road] = field(default_factory=list)
    terrain: Terrain | None = None

    def __post_init__(self) -> None:
        if self.weather_intensity is None:
            self.weather_intensity = np.zeros(self.frames)


def footprints_overlap(xy_a, yaw_a, wl_a, xy_b, yaw_b, wl_b, margin: float = 0.0) -> np.ndarray:
    """Per frame, whether two ground rectangles (centres (T, 2), yaws, sizes (w, l): w across
    the heading, l along it) come closer than ``margin`` (separating-axis test)."""
    xy_a, xy_b = np.atleast_2d(xy_a), np.atleast_2d(xy_b)
    d = xy_b - xy_a
    yaw_a = np.broadcast_to(yaw_a, d.shape[:1])
    yaw_b = np.broadcast_to(yaw_b, d.shape[:1])

    def axes(yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        return np.stack([c, s], -1), np.stack([-s, c], -1)

    ua, va = axes(yaw_a)
    ub, vb = axes(yaw_b)
    sep = np.zeros(len(d), bool)
    for ax in (ua, va, ub, vb):
        proj = np.abs(np.sum(d * ax, -1))
        ra = wl_a[1] / 2 * np.abs(np.sum(ua * ax, -1)) + wl_a[0] / 2 * np.abs(np.sum(va * ax, -1))
        rb = wl_b[1] / 2 * np.abs(np.sum(ub * ax, -1)) + wl_b[0] / 2 * np.abs(np.sum(vb * ax, -1))
        sep |= proj > ra + rb + margin
    return ~sep


def boxes_overlap(a: AgentTrack, b: AgentTrack, margin: float = 0.2) -> bool:
    """Whether two tracks' ground footprints ever come within ``margin`` of each other."""
    if min(len(a.xy), len(b.xy)) == 0:
        return False
    d = b.xy - a.xy
    if np.all(np.hypot(d[:, 0], d[:, 1]) > 0.5 * (np.hypot(a.size[0], a.size[1]) + np.hypot(b.size[0], b.size[1])) + margin):
        return False
    return bool(footprints_overlap(a.xy, a.yaw, a.size[:2], b.xy, b.yaw, b.size[:2], margin).any())


# Structures an agent's body must never enter. A sidewalk is ground (a 15 cm slab that
# pedestrians stand on), not an obstacle.
OBSTACLE_KINDS = tuple(k for k in STRUCTURE_SPECS if k != "sidewalk")


def structure_contact(track: AgentTrack, st: Structure) -> np.ndarray:
    """Per frame, whether ``track``'s box intersects the structure's box (footprints overlap
    and the height ranges overlap: an agent may pass under a tree's crown or a sign plate)."""
    h = track.size[2]
    z_top = min(track.z + h / 2, st.center[2] + st.size[2] / 2)
    z_bottom = max(track.z - h / 2, st.center[2] - st.size[2] / 2)
    out = np.zeros(len(track.xy), bool)
    if z_top - z_bottom <= 1e-6:
        return out
    reach = 0.5 * (np.hypot(track.size[0], track.size[1]) + np.hypot(st.size[0], st.size[1]))
    near = np.hypot(*(track.xy - st.center[:2]).T) < reach
    if near.any():
        out[near] = footprints_overlap(track.xy[near], track.yaw[near], track.size[:2], st.center[:2], st.yaw,
                                       st.size[:2])
    return out


def hits_structure(track: AgentTrack, structures: list[Structure]) -> bool:
    """Whether ``track`` ever enters an obstacle (any structure but a sidewalk)."""
    obstacles = [st for st in structures if st.kind in OBSTACLE_KINDS]
    if len(track.xy) == 0 or not obstacles:
        return False
    # Only structures near the bounding box of the agent's whole trajectory can touch it.
    centre = np.array([st.center[:2] for st in obstacles])
    reach = 0.5 * np.hypot(*np.array([st.size[:2] for st in obstacles]).T)[:, None] + 0.5 * np.hypot(*track.size[:2])
    near = np.all((centre + reach >= track.xy.min(0)) & (centre - reach <= track.xy.max(0)), axis=1)
    return any(structure_contact(track, obstacles[j]).any() for j in np.flatnonzero(near))
