"""Scene families and the scripted long-tail scenarios (docs/conventions.md §3).

A family builder takes a random generator, the number of frames and keyword parameters
and returns a ``SceneSpec`` in a road-local frame (the writer places it in the global
frame). Families differ on purpose in agent count, motion diversity and clutter:

- ``highway``: 2-4 lanes each way, fast traffic, trucks with trailers, lane changes,
  guard rails and a median wall; few agents per metre of view, little clutter.
- ``urban``: a street between building facades, parked cars, sidewalks with pedestrians,
  cyclists, buses, trees and poles, jaywalkers the ego brakes for.
- ``intersection``: two crossing streets, signal phases, turning traffic, pedestrians on
  crosswalks; the most agents and the most varied motion.
- ``construction``: a lane closure marked by cones and barriers, a construction vehicle
  and workers, a retroreflective sign announcing a temporary speed limit.
- ``weather``: a highway or urban layout under rain, fog or snow.
- ``occlusion``: a parked car or a sign hidden by a passing truck, a car hidden behind a
  bus, roadside targets hidden by a passing, crawling or stopping bus: hidden 5-12 s (the
  longest in scenes of their own, longer length: ``Scenario.frames``).

``LONGTAIL_SCENARIOS`` lists the 50 scripted scenarios of the long-tail suite;
``EXTRA_SCENARIOS`` named scripted scenes rendered only on request (the Figure-6 work zone).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from itertools import pairwise

import numpy as np

from ehope.sim.world import (
    AgentTrack, Path, RuleZone, SceneSpec, Structure, boxes_overlap, build_path, drive, hits_structure,
    sample_size, static_track, track_on_path, trailer_behind,
)

FAMILIES: tuple[str, ...] = ("highway", "urban", "intersection", "construction", "weather", "occlusion")

LANE_W = 3.5
MEDIAN_W = 0.3  # the median wall of divided roads (on the centre line, inside both inner lanes)

# Scenery: street facades, trees, lamps (docs/simulator.md, "The world"). Buildings have
# ``STOREY``-high floors over a taller ground floor; ``RELIEF`` is how far recesses, bays
# and balconies stand in or out of a facade. A row's plots: open with this probability, else a
# building, behind a front yard with this probability; a gap or alley after a plot with this
# probability; a building of 8-9 storeys (up to 30 m) with this probability.
STOREY = 3.1
GROUND_FLOOR = (3.6, 4.6)
RELIEF = (0.3, 0.8)
OPEN_PLOT, FRONT_YARD, GAP, TALL_BUILDING = 0.08, 0.15, 0.25, 0.1
FORECOURT = 6.0  # a row's building line stands up to this far behind the sidewalk
# A tree's crown starts above any pedestrian (<= 2 m tall, on a 0.15 m sidewalk).
CANOPY_BASE, CANOPY_TOP, CANOPY_WIDTH = (2.5, 4.0), (6.0, 12.0), (3.0, 7.0)
LAMP_HEIGHT = (6.0, 9.0)
HEDGE_HEIGHT, FENCE_HEIGHT = (0.8, 1.8), (1.0, 2.0)
# What hangs over a road (lamp arms, gantry plates) stays above every vehicle (<= 4.5 m tall).
CLEAR_HEIGHT = 5.2
SCENERY_REACH = 140.0  # scenery beyond this distance of every ego position is never cast


def _span(y: float, side: int) -> tuple[float, float]:
    """The half-line beyond ``y`` towards ``side`` (+1: y up, -1: y down), as (lo, hi)."""
    return (y, np.inf) if side > 0 else (-np.inf, y)


class SceneBuilder:
    """Collects agents and structures, rejecting agents whose boxes would ever overlap.

    The layouts keep every agent out of the structures by construction (lanes clear of the
    median and the kerb corners, street furniture off the walking band); ``spec`` still drops
    any agent that would enter an obstacle (a rare outsized vehicle in the inner lane), with
    the trailer or tractor it is hitched to.
    """

    def __init__(self, rng: np.random.Generator, frames: int, dt: float):
        self.rng = rng
        self.scenery = rng.spawn(1)[0]
        self.frames = frames
        self.dt = dt
        self.agents: list[AgentTrack] = []
        self.structures: list[Structure] = []
        self.rules: list[RuleZone] = []
        self.ego: AgentTrack | None = None
        self.lane_marks: list = []

    # -- agents -----------------------------------------------------------------------
    def set_ego(self, path: Path, s: np.ndarray) -> None:
        self.ego = track_on_path("vehicle.car", path, s, self.rng, size=(1.9, 4.8, 1.6))

    def add(self, track: AgentTrack, check: bool = True, group: tuple[AgentTrack, ...] = ()) -> bool:
        """Add ``track`` (and its ``group``, e.g. a trailer) unless it would collide."""
        members = (track,) + tuple(group)
        if check:
            others = self.agents + ([self.ego] if self.ego is not None else [])
            for m in members:
                if any(boxes_overlap(m, o) for o in others):
                    return False
        base = len(self.agents)
        for m in members:
            if m.attached_to == -2:  # a trailer in the group: hitched to the group's first member
                m.attached_to = base
            self.agents.append(m)
        return True

    def vehicle(self, category: str, path: Path, s: np.ndarray, trailer: bool = False, **kw) -> bool:
        truck = track_on_path(category, path, s, self.rng, **kw)
        group = ()
        if trailer:
            tr = trailer_behind(truck, path, s, self.rng, index=-2)
            group = (tr,)
        return self.add(truck, group=group)

    def static(self, category: str, xy, yaw: float, **kw) -> bool:
        return self.add(static_track(category, xy, yaw, self.frames, self.rng, **kw))

    def barrier(self, xy, yaw: float, width: float) -> bool:
        """A barrier whose long side (w, across its heading ``yaw``) is ``width``: barriers that
        must close a gap together get one width, their length and height still vary."""
        size = sample_size("movable_object.barrier", self.rng)
        size[0] = width
        return self.static("movable_object.barrier", xy, yaw, size=size)

    # -- structures -------------------------------------------------------------------
    # Scenery draws from ``self.scenery``, agents from ``self.rng``: more or other clutter
    # never moves an agent.
    def box(self, kind: str, center, size, yaw: float = 0.0, name: str = "") -> None:
        self.structures.append(Structure(kind, np.asarray(center, float), np.asarray(size, float), float(yaw), name))

    def wall_along_x(self, kind: str, x0: float, x1: float, y: float, width: float, height: float,
                     piece: float = 40.0) -> None:
        """A long wall cut into pieces (keeps each box's angular footprint small)."""
        n = max(1, int(np.ceil((x1 - x0) / piece)))
        edges = np.linspace(x0, x1, n + 1)
        for a, b in zip(edges[:-1], edges[1:]):
            self.box(kind, ((a + b) / 2, y, height / 2), (width, b - a, height))

    def behind(self, kind: str, x0: float, x1: float, y_face: float, side: int, d0: float, d1: float,
               z0: float, z1: float) -> None:
        """A box from ``x0`` to ``x1`` along a street, ``d0``-``d1`` m behind the line ``y_face``
        (towards ``side``), from height ``z0`` to ``z1``."""
        self.box(kind, ((x0 + x1) / 2, y_face + side * (d0 + d1) / 2, (z0 + z1) / 2), (d1 - d0, x1 - x0, z1 - z0))

    def building(self, x0: float, x1: float, y_face: float, side: int, depth: float, height: float) -> None:
        """A building whose street face stands at ``y_face`` (nothing of it nearer the street),
        with the relief a LiDAR sees on real facades: a recessed ground floor (shop fronts, an
        arcade on columns), or bays and balcony stacks standing out of the upper floors; a
        set-back top storey on some tall ones."""
        rng = self.scenery
        g = min(rng.uniform(*GROUND_FLOOR), height - 1.0)
        relief = rng.uniform(*RELIEF)
        style = rng.random()
        if style < 0.35:  # recessed ground floor; an arcade has columns on the face line
            self.behind("building", x0, x1, y_face, side, relief, depth, 0.0, g)
            self.behind("building", x0, x1, y_face, side, 0.0, depth, g, height)
            if x1 - x0 > 12 and rng.random() < 0.4:
                for xc in np.linspace(x0 + 0.3, x1 - 0.3, 4)[1:-1]:
                    self.behind("building", xc - 0.25, xc + 0.25, y_face, side, 0.0, relief, 0.0, g)
        elif style < 0.75:  # bays or balcony stacks over the ground floor
            self.behind("building", x0, x1, y_face, side, relief, depth, 0.0, height)
            n = int(min(rng.integers(1, 4), (x1 - x0) // 6))
            for k in range(n):
                w = rng.uniform(2.0, 4.5)
                xc = x0 + (x1 - x0) * (k + 0.5) / n
                top = height - rng.uniform(0.0, STOREY)
                if top > g + 1.0:
                    self.behind("building", xc - w / 2, xc + w / 2, y_face, side, 0.0, relief, g, top)
        else:  # a plain face
            self.behind("building", x0, x1, y_face, side, 0.0, depth, 0.0, height)
            relief = 0.0
        if 12 < height < 24 and x1 - x0 > 8 and rng.random() < 0.35:
            inset = rng.uniform(1.5, 3.0)
            self.behind("building", x0 + inset, x1 - inset, y_face, side, relief + inset, depth - inset,
                        height, height + rng.uniform(2.5, STOREY + 0.5))

    def facades(self, x0: float, x1: float, y_edge: float, side: int, storeys: tuple = (2, 7),
                along_y: bool = False) -> None:
        """A row of buildings along one side of a street (``side`` +1 left, -1 right of +x), none
        nearer the street than ``y_edge`` (the back of the sidewalk): ``storeys`` (a few of 8-9,
        up to 30 m); varied widths; mostly adjoining, with gaps and alleys; some behind a front yard
        with a hedge or fence, some plots open (a fence or hedge, trees). ``along_y``: the same
        row for a street along y (``y_edge`` then an x), built along x and mirrored about x = y.
        The row stays between ``x0`` and ``x1``."""
        rng = self.scenery
        first = len(self.structures)
        forecourt = rng.uniform(0.0, FORECOURT)  # this row's building line
        x = x0
        while x1 - x > 4.0:
            length = min(rng.uniform(8, 30), x1 - x)
            if rng.random() < OPEN_PLOT:
                self.boundary(x, x + length, y_edge, side)
                for xt in np.arange(x + 3.5, x + length - 3.0, rng.uniform(6, 9)):
                    d = rng.uniform(3.0, 7.0)
                    self.tree(xt, y_edge + side * d, y_span=_span(y_edge + side * 1.2, side), x_span=(x, x + length))
            else:
                setback = forecourt + rng.uniform(0.0, 1.5)
                if rng.random() < FRONT_YARD:
                    setback = rng.uniform(2.5, 4.5)
                    self.boundary(x, x + length, y_edge, side)
                n = rng.integers(storeys[0], storeys[1] + 1) if rng.random() > TALL_BUILDING else rng.integers(8, 10)
                height = n * STOREY + rng.uniform(1.0, 1.8)  # a taller ground floor, a parapet
                self.building(x, x + length, y_edge + side * setback, side, rng.uniform(8, 18), height)
            x += length + (rng.uniform(1.5, 6.0) if rng.random() < GAP else 0.0)
        if along_y:
            self.mirror(first)

    def mirror(self, first: int) -> None:
        """Mirror the structures from index ``first`` on about the line x = y: what was built
        along a street on x then stands along the street on y."""
        for st in self.structures[first:]:
            st.center = st.center[[1, 0, 2]]
            st.yaw = np.pi / 2 - st.yaw

    def boundary(self, x0: float, x1: float, y_edge: float, side: int) -> None:
        """A hedge (0.8-1.8 m) or a fence (1-2 m, slats or mesh some rays pass) just behind
        ``y_edge``."""
        rng = self.scenery
        if rng.random() < 0.5:
            t = rng.uniform(0.6, 1.2)
            self.behind("vegetation", x0, x1, y_edge, side, 0.1, 0.1 + t, 0.0, rng.uniform(*HEDGE_HEIGHT))
        else:
            self.behind("fence", x0, x1, y_edge, side, 0.1, 0.16, 0.0, rng.uniform(*FENCE_HEIGHT))

    def tree(self, x: float, y: float, y_span=None, x_span=None) -> None:
        """A trunk ("pole") and a crown ("vegetation", which rays partly pass through): the
        crown from 2.5-4 m (above any pedestrian) to 6-12 m, 3-7 m across, cut to ``y_span``
        / ``x_span`` ((lo, hi)) so it stays over the sidewalk or verge, off the road."""
        rng = self.scenery
        base = rng.uniform(*CANOPY_BASE)
        top = rng.uniform(max(CANOPY_TOP[0], base + 3.0), CANOPY_TOP[1])
        d = rng.uniform(*CANOPY_WIDTH)
        dy = min(d * rng.uniform(0.8, 1.2), CANOPY_WIDTH[1])
        xa, xb, ya, yb = x - d / 2, x + d / 2, y - dy / 2, y + dy / 2
        if x_span is not None:
            xa, xb = max(xa, x_span[0]), min(xb, x_span[1])
        if y_span is not None:
            ya, yb = max(ya, y_span[0]), min(yb, y_span[1])
        trunk = rng.uniform(0.25, 0.35)
        self.box("pole", (x, y, (base + 0.5) / 2), (trunk, trunk, base + 0.5))
        self.box("vegetation", ((xa + xb) / 2, (ya + yb) / 2, (base + top) / 2), (yb - ya, xb - xa, top - base))

    def street_trees(self, poles_x, y: float, y_span) -> None:
        """Street trees in the gaps between a sidewalk's lamp posts (none, one or two a gap),
        their crowns clear of the posts."""
        rng = self.scenery
        xs = np.sort(np.asarray(poles_x, float))
        for a, b in pairwise(xs):
            n = int(rng.choice(3, p=[0.2, 0.4, 0.4]))
            for k in range(n):
                xt = a + (b - a) * (k + 1) / (n + 1) + rng.uniform(-1.0, 1.0)
                self.tree(xt, y, y_span=y_span, x_span=(a + 0.5, b - 0.5))

    def pole(self, x: float, y: float, h: float = 8.0, width: float = 0.3) -> None:
        self.box("pole", (x, y, h / 2), (width, width, h))

    def lamp(self, x: float, y: float, toward: int) -> None:
        """A street lamp: a 6-9 m post and an arm reaching over the road (``toward`` +1 / -1
        in y), above every vehicle."""
        rng = self.scenery
        h, arm = rng.uniform(*LAMP_HEIGHT), rng.uniform(1.2, 2.2)
        self.pole(x, y, h, 0.25)
        self.box("pole", (x, y + toward * arm / 2, h - 0.1), (arm, 0.15, 0.2))

    def gantry(self, x: float, y_lo: float, y_hi: float, lanes_y) -> None:
        """A sign gantry across the road at ``x``: posts beyond both edges, a beam over the
        lanes and retroreflective plates (unnamed: not tracked as signs) over ``lanes_y``,
        facing traffic along +x, their bottoms above every vehicle."""
        rng = self.scenery
        z_beam = rng.uniform(CLEAR_HEIGHT + 1.8, CLEAR_HEIGHT + 2.6)
        for y in (y_lo, y_hi):
            self.box("sign_post", (x, y, (z_beam + 0.5) / 2), (0.4, 0.4, z_beam + 0.5))
        self.box("sign_post", (x, (y_lo + y_hi) / 2, z_beam), (y_hi - y_lo, 0.5, 0.6))
        for yc in lanes_y:
            w, h = rng.uniform(2.5, 4.0), rng.uniform(1.4, 2.0)
            bottom = max(CLEAR_HEIGHT, z_beam + 0.3 - h)
            self.box("sign", (x - 0.35, yc, bottom + h / 2), (w, 0.06, h))

    def roadside_trees(self, x0: float, x1: float, y_from: float, side: int, every: float = 40.0) -> None:
        """Trees beyond ``y_from`` (to ``side``, crowns too): rows along the road and clumps,
        one group about every ``every`` m."""
        rng = self.scenery
        span = _span(y_from, side)
        x = x0 + rng.exponential(every)
        while x < x1:
            if rng.random() < 0.4:  # a row
                gap, d = rng.uniform(7, 12), rng.uniform(4, 9)
                n = int(rng.integers(4, 10))
                for k in range(n):
                    y = y_from + side * (d + rng.uniform(-0.5, 0.5))
                    self.tree(x + k * gap + rng.uniform(-1, 1), y, y_span=span)
                x += n * gap
            else:  # a clump
                d = rng.uniform(5, 22)
                for _ in range(int(rng.integers(1, 5))):
                    self.tree(x + rng.uniform(-6, 6), y_from + side * max(d + rng.uniform(-3, 3), 3.0), y_span=span)
            x += rng.exponential(every)

    def bushes(self, x0, x1, y, side, n) -> None:
        """Bushes beyond ``y`` (to ``side``): no part of one reaches back over ``y``."""
        rng = self.scenery
        for _ in range(n):
            w = rng.uniform(0.8, 2.5)
            l = w * rng.uniform(1, 2.5)
            x, off, yaw = rng.uniform(x0, x1), rng.uniform(0, 4), rng.uniform(0, np.pi)
            self.box("vegetation", (x, y + side * (0.5 * np.hypot(w, l) + off), w / 2 * 0.8), (w, l, w * 0.8), yaw=yaw)

    def sign(self, x: float, y: float, facing_yaw: float, name: str, plate: float = 0.9) -> None:
        """A retroreflective sign on a post; the plate faces traffic coming along ``facing_yaw``."""
        self.box("sign_post", (x, y, 1.1), (0.12, 0.12, 2.2))
        # Thin along the facing direction (l), wide across (w).
        self.box("sign", (x, y, 2.2 + plate / 2), (plate, 0.06, plate), yaw=facing_yaw, name=name)

    def clear_of_structures(self) -> list[AgentTrack]:
        """The agents, less any that would ever enter an obstacle and what is hitched to it
        (``attached_to`` renumbered)."""
        bad = {i for i, a in enumerate(self.agents) if hits_structure(a, self.structures)}
        bad |= {a.attached_to for i, a in enumerate(self.agents) if i in bad and a.attached_to >= 0}
        bad |= {i for i, a in enumerate(self.agents) if a.attached_to in bad}
        kept = [i for i in range(len(self.agents)) if i not in bad]
        new_index = {old: new for new, old in enumerate(kept)}
        return [replace(a, attached_to=new_index[a.attached_to]) if a.attached_to >= 0 else a
                for a in (self.agents[i] for i in kept)]

    def spec(self, name: str, family: str, scenario: str, description: str, **kw) -> SceneSpec:
        assert self.ego is not None
        return SceneSpec(
            name=name, family=family, scenario=scenario, description=description, frames=self.frames,
            dt=self.dt, ego_xy=self.ego.xy, ego_yaw=self.ego.yaw, agents=self.clear_of_structures(),
            structures=self.structures, rules=self.rules, lane_marks=self.lane_marks, **kw,
        )


def straight(x0: float, y: float, heading: float = 0.0, length: float = 2000.0) -> Path:
    return build_path((x0, y), heading, [("straight", length)])


def lane_y(lane: int, direction: int = 1) -> float:
    """Centre of lane ``lane`` (0 = the inner lane next to the centre line, counting outward)
    for traffic along +x (``direction`` 1) or -x (right-hand traffic)."""
    return -direction * (lane + 0.5) * LANE_W


def _rotate_path(path: Path, heading: float) -> Path:
    c, s_ = np.cos(heading), np.sin(heading)
    p = path.points
    return Path(np.stack([p[:, 0] * c - p[:, 1] * s_, p[:, 0] * s_ + p[:, 1] * c], -1))


def _traffic_on_lanes(b: SceneBuilder, lanes: int, x_lo: float, x_hi: float, speeds: list[float],
                      density: float, mix: dict[str, float], lane_change: float = 0.0,
                      direction: int = 1, trailer_p: float = 0.5, exclude=None) -> None:
    """Populate straight lanes with vehicles: per-lane speeds, a category mix, lane changes."""
    rng = b.rng
    cats = list(mix)
    probs = np.array([mix[c] for c in cats], float)
    probs /= probs.sum()
    heading = 0.0 if direction == 1 else np.pi
    for lane in range(lanes):
        y = lane_y(lane, direction)
        x = x_lo + rng.uniform(0, 20)
        while x < x_hi:
            cat = cats[rng.choice(len(cats), p=probs)]
            v = max(2.0, speeds[lane] * rng.uniform(0.92, 1.05))
            start = x if direction == 1 else -x
            # Paths start 300 m back so arc length 300 is the spawn point.
            if rng.random() < lane_change and lanes > 1:
                to = lane + (1 if lane == 0 else (-1 if lane == lanes - 1 else rng.choice([-1, 1])))
                lateral = (lane_y(to, direction) - y) * (1 if direction == 1 else -1)
                at = rng.uniform(5, 60)
                path = build_path((start - 300 * (1 if direction == 1 else -1), y), heading,
                                  [("straight", 300 + at), ("shift", rng.uniform(35, 60), lateral), ("straight", 2000)])
            else:
                path = build_path((start - 300 * (1 if direction == 1 else -1), y), heading, [("straight", 2400)])
            s = drive(b.frames, b.dt, v, s0=300.0)
            if exclude is None or not exclude(x, lane, direction):
                trailer = cat == "vehicle.truck" and rng.random() < trailer_p
                b.vehicle(cat, path, s, trailer=trailer)
            x += rng.exponential(1.0 / density) + 12.0


HIGHWAY_MIX = {"vehicle.car": 0.68, "vehicle.truck": 0.16, "vehicle.bus.rigid": 0.04,
               "vehicle.motorcycle": 0.05, "vehicle.emergency.police": 0.02, "vehicle.construction": 0.01,
               "vehicle.emergency.ambulance": 0.01}
# Urban sidewalks: pedestrians keep within this half-width of the sidewalk's centre line
# (clear of the kerbside poles and the trunks by the facades); poles stand this far apart.
WALKING_BAND = 0.45
T_NEVER = 1e9  # a stop's "go" time for an agent that stays stopped
POLE_SPACING = 25.0
PIT_BARRIER_W = 2.0  # the long side of the barriers round a roadworks pit, fixed so they close it
URBAN_MIX = {"vehicle.car": 0.7, "vehicle.truck": 0.07, "vehicle.bus.rigid": 0.07, "vehicle.motorcycle": 0.06,
             "vehicle.bicycle": 0.06, "vehicle.emergency.police": 0.02, "vehicle.emergency.ambulance": 0.02}


# ----------------------------------------------------------------------------------------
# Families
# ----------------------------------------------------------------------------------------

def highway(rng, frames, dt, lanes: int = 3, ego_speed: float = 27.0, density: float = 0.02,
            lane_change: float = 0.25, brake: bool = False, ego_lane: int = 1, trailer_p: float = 0.6,
            mix: dict | None = None, breakdown: bool = False, **_):
    b = SceneBuilder(rng, frames, dt)
    ego_lane = min(ego_lane, lanes - 1)
    ego_path = straight(-300.0, lane_y(ego_lane))
    keys = ()
    if brake:
        t_b = rng.uniform(0.3, 0.5) * frames * dt
        keys = ((0, ego_speed), (t_b, ego_speed), (t_b + 3.0, ego_speed * 0.35), (t_b + 6.0, ego_speed * 0.6))
    ego_s = drive(frames, dt, ego_speed, s0=300.0, speed_keys=keys, decel=5.0)
    b.set_ego(ego_path, ego_s)
    travel = ego_s[-1] - ego_s[0]
    if brake:
        # A lead vehicle brakes hard ahead of the ego: the reason for the ego's braking.
        lead_s = drive(frames, dt, ego_speed, s0=300.0 + 28.0, decel=6.0,
                       speed_keys=tuple((t - 0.8, v) for t, v in keys))
        b.vehicle("vehicle.car", ego_path, lead_s, role="lead")
    speeds = [ego_speed * f for f in np.linspace(0.82, 1.12, lanes)]
    mix = mix or HIGHWAY_MIX
    excl = (lambda x, lane, d: d == 1 and lane == ego_lane and -40 < x < 60) if brake else None
    _traffic_on_lanes(b, lanes, -120, travel + 150, speeds, density, mix, lane_change, 1, trailer_p, excl)
    _traffic_on_lanes(b, lanes, -150 - travel, 250, speeds[::-1], density, mix, lane_change * 0.5, -1, trailer_p)
    half = lanes * LANE_W
    x0, x1 = -150, travel + 250
    if breakdown:
        # A broken-down car on the hard shoulder, warning cones behind it, a police car stopped behind.
        xb = rng.uniform(0.4, 0.8) * travel + 40
        b.static("vehicle.car", (xb, -half - 1.5), 0.0, parked=True)
        b.static("vehicle.emergency.police", (xb - 9.0, -half - 1.5), 0.0, parked=False)
        for k in range(4):
            b.static("movable_object.trafficcone", (xb - 18.0 - 8.0 * k, -half - 0.3 - 0.5 * k / 3), 0.0)
        # A barrier across the shoulder behind the cones (its long side w across the road).
        b.static("movable_object.barrier", (xb - 14.0, -half - 1.55), 0.0)
    # A thin concrete median wall on the centre line: a bus in the inner lane clears it.
    b.wall_along_x("wall", x0, x1, 0.0, MEDIAN_W, 0.9)
    b.wall_along_x("guardrail", x0, x1, -half - 3.2, 0.3, 0.8)  # beyond a 3 m hard shoulder
    b.wall_along_x("guardrail", x0, x1, half + 3.2, 0.3, 0.8)
    _median_lamps(b, x0, x1)
    seen = min(x1, travel + SCENERY_REACH)
    for side in (-1, 1):
        b.roadside_trees(x0, seen, side * (half + 3.6), side)  # crowns beyond the rail
        b.bushes(x0, x1, side * (half + 3.5), side, int((x1 - x0) / 40))
    if b.scenery.random() < 0.5:  # a sign gantry ahead, across the whole road
        b.gantry(b.scenery.uniform(40, travel + 60), -half - 3.8, half + 3.8,
                 [lane_y(k) for k in range(lanes) if b.scenery.random() < 0.6] or [lane_y(0)])
    b.lane_marks = [("x", side * k * LANE_W, k not in (0, lanes)) for side in (-1, 1) for k in range(1, lanes + 1)]
    return b


def _median_lamps(b: SceneBuilder, x0: float, x1: float) -> None:
    """Lamp posts standing on the median wall, 10 m tall, a cross-bar over both inner lanes."""
    for x in np.arange(x0 + 5.0, x1 - 5.0, 60.0):
        x += b.scenery.uniform(-3, 3)
        b.pole(x, 0.0, 10.0, width=MEDIAN_W)
        b.box("pole", (x, 0.0, 9.8), (4.0, 0.15, 0.2))


def _kerb_furniture(b: SceneBuilder, lamps_x, y_kerb: float, side: int, walk: float, trees: bool = True,
                    trunk_at: float | None = None, trees_from: float | None = None) -> None:
    """A sidewalk's furniture (the road along x, the kerb at ``y_kerb``, the sidewalk ``walk``
    wide towards ``side``): lamp posts 0.3 m from the kerb, arms over the road; street
    trees between them (and from ``trees_from``), trunks ``trunk_at`` from the kerb (by the
    buildings, clear of the walking band), crowns over the sidewalk only."""
    for x in lamps_x:
        b.lamp(x, y_kerb + side * 0.3, -side)
    if trees:
        poles = list(lamps_x) + ([trees_from] if trees_from is not None else [])
        b.street_trees(poles, y_kerb + side * (walk - 0.5 if trunk_at is None else trunk_at),
                       sorted((y_kerb + side * 0.1, y_kerb + side * walk)))


def urban(rng, frames, dt, lanes: int = 1, ego_speed: float = 10.0, peds: int = 24, parked: float = 0.6,
          jaywalkers: int = 1, cyclists: int = 3, bus: bool = True, trees: bool = True, roadworks: bool = False, **_):
    b = SceneBuilder(rng, frames, dt)
    road_half = lanes * LANE_W + 2.5  # lanes + a parking lane each side
    walk = 3.5
    ego_path = straight(-300.0, lane_y(0))
    travel_guess = ego_speed * frames * dt
    stops = []
    jay_x = []
    for j in range(jaywalkers):
        xj = rng.uniform(0.25, 0.6) * travel_guess + 15 + 25 * j
        t_cross = max(0.5, (xj - 14) / max(ego_speed, 1.0))
        jay_x.append((xj, t_cross))
        stops.append((300.0 + xj - 6.0, t_cross + 3.5))
    ego_s = drive(frames, dt, ego_speed, s0=300.0, stops=tuple(stops))
    b.set_ego(ego_path, ego_s)
    travel = ego_s[-1] - ego_s[0]
    x0, x1 = -100, travel + 120
    # Jaywalkers cross in front of the ego (the reason it brakes), from one sidewalk's walking
    # band to the other's, where they stop.
    for xj, tc in jay_x:
        v = rng.uniform(1.2, 1.8)
        t_start = max(0.0, tc - (road_half + 1) / v)
        path = build_path((xj, -road_half - 1.5), np.pi / 2, [("straight", 60)])
        s = drive(frames, dt, v, v0=0.0, s0=0.0, stops=((0.0, t_start), (2 * road_half + 1.5 + walk / 2, T_NEVER)),
                  accel=1.5)
        b.add(track_on_path("human.pedestrian.adult", path, s, rng, z_ground=0.0, role="jaywalker"))
    # Moving traffic both ways.
    _traffic_on_lanes(b, lanes, -60, travel + 80, [ego_speed * 1.05] * lanes, 0.02, URBAN_MIX, 0.1, 1, 0.2,
                      exclude=lambda x, lane, d: lane == 0 and -20 < x < 40)
    _traffic_on_lanes(b, lanes, -80 - travel, 100, [ego_speed] * lanes, 0.025, URBAN_MIX, 0.1, -1, 0.2)
    # Small roadworks in a parking lane: barriers round a pit, cones, a worker.
    works = []
    if roadworks:
        side = int(rng.choice([-1, 1]))
        xw = rng.uniform(20, travel + 40)
        y = side * (lanes * LANE_W + 1.2)
        works.append((side, xw))
        # A barrier across the parking lane at each end (long side w across the road, yaw
        # along it), a row along the kerb side (yaw across).
        for dx in (-4.0, 4.0):
            b.barrier((xw + dx, y), 0.0, PIT_BARRIER_W)
        for dx in (-2.4, 0.0, 2.4):
            b.barrier((xw + dx, y + side * 0.95), np.pi / 2, PIT_BARRIER_W)
        for dx in (-9.0, -7.0, 7.0):
            b.static("movable_object.trafficcone", (xw + dx, y - side * 0.6), 0.0)
        b.static("human.pedestrian.construction_worker", (xw + 1.0, y - side * 0.2), rng.uniform(-np.pi, np.pi))
    # Parked cars on both curbs (not in the roadworks), a wide one no nearer than 0.2 m to the kerb.
    for side in (-1, 1):
        x = x0 + rng.uniform(0, 8)
        while x < x1:
            if rng.random() < parked and not any(sw == side and abs(x - xw_) < 12 for sw, xw_ in works):
                cat = "vehicle.car" if rng.random() < 0.9 else "vehicle.truck"
                size = sample_size(cat, rng)
                y = side * (lanes * LANE_W + min(1.2, road_half - lanes * LANE_W - 0.2 - size[0] / 2))
                b.static(cat, (x, y), 0.0 if side < 0 else np.pi, parked=True, size=size)
            x += rng.uniform(5.5, 8.0)
    # Cyclists by the right edge.
    for _ in range(cyclists):
        cat = "vehicle.bicycle" if rng.random() < 0.7 else "vehicle.motorcycle"
        v = rng.uniform(3.5, 6.0) if cat == "vehicle.bicycle" else rng.uniform(7, 11)
        direction = 1 if rng.random() < 0.7 else -1
        y = direction * -(lanes * LANE_W - 0.9)
        xs = rng.uniform(-30, travel + 60)
        path = build_path((xs - 300 * direction, y), 0.0 if direction == 1 else np.pi, [("straight", 2400)])
        b.vehicle(cat, path, drive(frames, dt, v, s0=300.0))
    if bus:
        xs = rng.uniform(20, travel + 40)
        path = build_path((xs - 300, lane_y(0)), 0.0, [("straight", 2400)])
        stop_at = 300.0 + rng.uniform(20, 60)
        b.vehicle("vehicle.bus.rigid", path, drive(frames, dt, ego_speed * 0.8, s0=300.0,
                                                      stops=((stop_at, rng.uniform(3, 7)),)))
    # Sidewalks: street furniture by the kerb (poles; parked bicycles between them), trees by
    # the facades, pedestrians on the walking band between the two.
    for side in (-1, 1):
        y_walk = side * (road_half + walk / 2)
        b.wall_along_x("sidewalk", x0, x1, y_walk, walk, 0.15)
        for _ in range(peds // 2):
            cat = "human.pedestrian.adult" if rng.random() < 0.85 else "human.pedestrian.child"
            yp = y_walk + rng.uniform(-WALKING_BAND, WALKING_BAND)
            xp = rng.uniform(x0 + 20, x1 - 20)
            if rng.random() < 0.3:
                b.static(cat, (xp, yp), rng.uniform(-np.pi, np.pi), z_ground=0.15)
            else:
                d = rng.choice([-1, 1])
                path = build_path((xp - d * 100, yp), 0.0 if d == 1 else np.pi, [("straight", 400)])
                b.add(track_on_path(cat, path, drive(frames, dt, rng.uniform(0.9, 1.7), s0=100.0), rng, z_ground=0.15))
        n_gaps = int(np.ceil((x1 - x0) / POLE_SPACING))
        for _ in range(rng.integers(0, 4)):
            # Along the kerb, halfway between two poles.
            xb = x0 + POLE_SPACING * (rng.integers(0, n_gaps) + 0.5) + rng.uniform(-3, 3)
            b.static("vehicle.bicycle", (xb, side * (road_half + 0.55)), 0.0, ridden=False, z_ground=0.15)
        b.facades(x0, x1, side * (road_half + walk), side)
        lamps = []
        for x in np.arange(x0, x1, POLE_SPACING):
            xp = x + b.scenery.uniform(-2, 2)
            for xj, _ in jay_x:  # out of the jaywalkers' way
                if abs(xp - xj) < 1.2:
                    xp = xj + (1.2 if xp >= xj else -1.2)
            lamps.append(xp)
        _kerb_furniture(b, lamps, side * road_half, side, walk, trees=trees)
    b.lane_marks = [("x", 0.0, False)] + [("x", s_ * k * LANE_W, True) for s_ in (-1, 1) for k in range(1, lanes)]
    return b


def intersection(rng, frames, dt, ego_turn: str = "straight", ego_speed: float = 9.0, red_for: float = 3.5,
                 cross_density: float = 0.06, peds: int = 45, **_):
    """Two 2-lane-each-way streets crossing at the origin; the ego arrives from -x.

    Lane 0 is the inner lane (next to the centre line); left turns leave from it, right
    turns from the outer lane 1. The main road is red until ``red_for`` seconds, then green.
    A right turn swings into the inner lane of the road it joins, which keeps the widest
    vehicle's body off the kerb corner and its pole (the corner is as far from the arc's
    centre as the kerb is from the lane: its inner side clears it as on the straight); a
    left turn ends in the outer lane, out of the way of the opposite right turns.
    """
    b = SceneBuilder(rng, frames, dt)
    lanes = 2
    half = lanes * LANE_W
    walk = 4.0
    stop_line = half + 3.0  # distance of the stop lines from the junction centre
    T = frames * dt
    t_green = red_for
    r_left, r_right = 10.0, 1.5 * LANE_W

    def approach(dist: float, lane: int, turn: str) -> tuple[tuple[float, float], list]:
        """Start point and segments for a vehicle ``dist`` m before the centre along +x, in local
        coordinates of an approach heading +x (rotated by the caller)."""
        y = lane_y(lane)
        if turn == "left":
            xa = (1.5 * LANE_W) - r_left  # end in the outer lane of the road to the left
            return (-dist, y), [("straight", xa + dist), ("arc", r_left, np.pi / 2), ("straight", 400)]
        if turn == "right":
            xa = -(0.5 * LANE_W) - r_right  # end in the inner lane of the road to the right
            return (-dist, y), [("straight", xa + dist), ("arc", r_right, -np.pi / 2), ("straight", 400)]
        return (-dist, y), [("straight", 800)]

    ego_lane = 1 if ego_turn == "right" else 0
    dist0 = 45.0 + rng.uniform(0, 10)
    start, segs = approach(dist0, ego_lane, ego_turn)
    ego_path = build_path(start, 0.0, segs)
    stop_s = dist0 - stop_line - 2.5
    ego_s = drive(frames, dt, ego_speed, s0=0.0, stops=((stop_s, t_green),), accel=1.8)
    b.set_ego(ego_path, ego_s)

    # Approaches: heading of travel, the light they obey, how many vehicles queue or arrive.
    approaches = [(0.0, t_green, 3), (np.pi, t_green, 4), (np.pi / 2, -1.0, 0), (-np.pi / 2, -1.0, 0)]
    for heading, t_go, n_queue in approaches:
        main = t_go > 0
        for lane in range(lanes):
            if heading == 0.0 and lane == ego_lane:
                continue
            queued = 0
            dist = stop_line + 3.0 + rng.uniform(0, 6)
            n = n_queue if main else int(rng.poisson(cross_density * 220))
            for k in range(n):
                cat = "vehicle.car" if rng.random() < 0.78 else str(rng.choice(
                    ["vehicle.truck", "vehicle.bus.rigid", "vehicle.motorcycle", "vehicle.bicycle",
                     "vehicle.emergency.police"]))
                turn = "straight"
                if rng.random() < 0.35:
                    turn = "left" if lane == 0 else "right"
                start, segs = approach(dist, lane, turn)
                v = rng.uniform(7, 11)
                if main:
                    # Queued at the red light, go on green (one after another).
                    s = drive(frames, dt, v, v0=0.0, s0=0.0,
                              stops=((dist - stop_line - 1.0 - 8.0 * queued, t_go + 1.2 * queued),))
                    queued += 1
                    dist += rng.uniform(7.5, 9.5)
                else:
                    # Cross traffic flows on its green and queues when it turns red at t_green.
                    t_line = (dist - stop_line) / v
                    stops_ = ()
                    if t_line > t_green - 1.0:
                        stops_ = ((dist - stop_line - 1.0 - 8.0 * queued, T + 10.0),)
                        queued += 1
                    s = drive(frames, dt, v, s0=0.0, stops=stops_)
                    dist += rng.exponential(1.0 / max(cross_density, 1e-3)) + 10.0
                # The path is built in the approach frame, then rotated into place.
                b.vehicle(cat, _rotate_path(build_path(start, 0.0, segs), heading), s,
                          trailer=(cat == "vehicle.truck" and rng.random() < 0.3))
    # Pedestrians: crosswalk crossers (walking while their signal allows), corner standers, sidewalk walkers.
    for k in range(peds):
        cat = "human.pedestrian.adult" if rng.random() < 0.88 else "human.pedestrian.child"
        corner = rng.integers(0, 4)
        sx, sy = (1 if corner in (0, 3) else -1), (1 if corner in (0, 1) else -1)
        cx, cy = sx * (half + walk / 2 + 0.5), sy * (half + walk / 2 + 0.5)  # the walking band's centre
        mode = rng.random()
        if mode < 0.35:
            # Cross the cross road (parallel to the main road) during main green, or the main road before.
            v = rng.uniform(1.1, 1.7)
            if rng.random() < 0.5:
                path = build_path((cx, cy), np.pi if sx > 0 else 0.0, [("straight", 2 * abs(cx) + 6)])
                t0 = rng.uniform(t_green, t_green + 4)
            else:
                path = build_path((cx, cy), -np.pi / 2 if sy > 0 else np.pi / 2, [("straight", 2 * abs(cy) + 6)])
                t0 = rng.uniform(0, max(0.1, t_green - 3))
            s = drive(frames, dt, v, v0=0.0, stops=((0.0, t0),), accel=1.5)
            b.add(track_on_path(cat, path, s, rng, z_ground=0.0))
        elif mode < 0.6:
            b.static(cat, (cx + rng.uniform(-1.0, 1.0), cy + rng.uniform(-1.0, 1.0)), rng.uniform(-np.pi, np.pi),
                     z_ground=0.15)
        else:
            along_x = rng.random() < 0.5
            v = rng.uniform(0.9, 1.6)
            if along_x:
                p0 = (cx * rng.uniform(1.5, 5), cy + rng.uniform(-WALKING_BAND, WALKING_BAND))
                hd = np.pi if p0[0] > 0 else 0.0
            else:
                p0 = (cx + rng.uniform(-WALKING_BAND, WALKING_BAND), cy * rng.uniform(1.5, 5))
                hd = -np.pi / 2 if p0[1] > 0 else np.pi / 2
            path = build_path(p0, hd, [("straight", 60)])
            b.add(track_on_path(cat, path, drive(frames, dt, v, s0=0.0), rng, z_ground=0.15))
    # Corners: sidewalks; rows of buildings behind them along both streets (the cross street's
    # beyond the main street's deepest); signal masts on the corners; lamp posts along the
    # kerbs, trees by the buildings between them (the cross street's built along x, mirrored).
    edge = half + walk
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box("sidewalk", (sx * (half + 40), sy * (half + walk / 2), 0.075), (walk, 80, 0.15))
            b.box("sidewalk", (sx * (half + walk / 2), sy * (half + walk + 40), 0.075), (walk, 80, 0.15), yaw=np.pi / 2)
            b.facades(*sorted((sx * (edge + 0.5), sx * (edge + 90.0))), sy * edge, sy)
            b.facades(*sorted((sy * (edge + 20.0), sy * (edge + 90.0))), sx * edge, sx, along_y=True)
            b.pole(sx * (half + 0.6), sy * (half + 0.6), 6.5)
            b.box("pole", (sx * (half + 0.6 - 2.0), sy * (half + 0.6), 6.1), (0.15, 4.0, 0.25))  # the mast's arm
            lamps = [sx * (half + 22 + 25 * k) for k in range(3)]
            for along_y in (False, True):
                first = len(b.structures)
                _kerb_furniture(b, lamps, sy * half, sy, walk, trunk_at=walk - 0.3, trees_from=sx * (edge + 1.0))
                if along_y:
                    b.mirror(first)
    b.lane_marks = [("x", 0.0, False), ("y", 0.0, False), ("x", LANE_W, True), ("x", -LANE_W, True),
                    ("y", LANE_W, True), ("y", -LANE_W, True)]
    return b


def construction(rng, frames, dt, closed_lane: int = 1, limit_kmh: float = 40.0, ego_speed: float = 16.0,
                 zone_length: float = 110.0, cones_spacing: float = 5.0, workers: int = 3, case: str = "closure",
                 **kw):
    """Two lanes each way; lane ``closed_lane`` (0 inner/left, 1 outer/right) of the ego's side is closed.

    ``case="figure6"`` builds the scripted Figure-6 work zone instead (:func:`figure6_work_zone`).
    """
    if case == "figure6":
        return figure6_work_zone(rng, frames, dt, **kw)
    b = SceneBuilder(rng, frames, dt)
    lanes = 2
    ego_lane = 1 - closed_lane
    sign_x = rng.uniform(35, 55)
    taper = 30.0
    zs = sign_x + rng.uniform(30, 45)  # taper start
    ze = zs + taper + zone_length
    ego_path = straight(-300.0, lane_y(ego_lane))
    limit = limit_kmh / 3.6
    ego_s = drive(frames, dt, ego_speed, s0=300.0, limits=((300.0 + sign_x, 300.0 + ze, limit),), decel=2.5)
    b.set_ego(ego_path, ego_s)
    travel = ego_s[-1] - ego_s[0]
    y_closed = lane_y(closed_lane)
    _closure(b, closed_lane, zs, taper, ze, cones_spacing)
    # Work area: a construction vehicle (sometimes two) and workers.
    xw = rng.uniform(zs + taper + 15, ze - 30)
    b.static("vehicle.construction", (xw, y_closed), 0.0, parked=True)
    if rng.random() < 0.5:
        b.static("vehicle.construction", (xw + 18, y_closed), 0.0, parked=False)
    for k in range(workers):
        p0 = (xw + rng.uniform(-12, 12), y_closed + rng.uniform(-1.0, 1.0))
        if rng.random() < 0.5:
            b.static("human.pedestrian.construction_worker", p0, rng.uniform(-np.pi, np.pi))
        else:
            path = build_path(p0, rng.choice([0.0, np.pi]), [("straight", 20)])
            b.add(track_on_path("human.pedestrian.construction_worker", path, drive(frames, dt, 0.6), rng))
    # The sign (retroreflective) on the right shoulder, facing the ego's traffic.
    sign_name = "sign-speed-limit"
    b.sign(sign_x, -lanes * LANE_W - 0.8, 0.0, sign_name)
    b.rules.append(RuleZone("lane_closure", float(closed_lane), np.array([sign_x, 0.0]), np.array([ze, 0.0]), sign_name))
    b.rules.append(RuleZone("speed_limit", float(limit_kmh), np.array([sign_x, 0.0]), np.array([ze, 0.0]), sign_name))
    # Traffic: vehicles in the closed lane merge before the taper; everyone obeys the limit.
    for k in range(int(rng.integers(6, 12))):
        lane = int(rng.integers(0, 2))
        x = rng.uniform(-80, travel + 60)
        if abs(x) < 15 and lane == ego_lane:
            continue
        v = ego_speed * rng.uniform(0.9, 1.1)
        y = lane_y(lane)
        if lane == closed_lane and x < zs:
            path = build_path((x - 300, y), 0.0, [("straight", 300 + max(zs - x - 50, 1)),
                                                   ("shift", 40, lane_y(ego_lane) - y), ("straight", 2000)])
        elif lane == closed_lane:
            continue
        else:
            path = build_path((x - 300, y), 0.0, [("straight", 2400)])
        s = drive(frames, dt, v, s0=300.0, limits=((300.0 + sign_x - x, 300.0 + ze - x, limit),), decel=2.5)
        cat = "vehicle.car" if rng.random() < 0.75 else rng.choice(["vehicle.truck", "vehicle.motorcycle"])
        b.vehicle(cat, path, s, trailer=cat == "vehicle.truck" and rng.random() < 0.4)
    _traffic_on_lanes(b, lanes, -100 - travel, 200, [ego_speed * 1.1] * 2, 0.02, HIGHWAY_MIX, 0.0, -1)
    _divided_road(b, lanes, -100, travel + 200)
    return b


CLOSURE_BARRIER_W = 1.4  # a closure barrier's long side: two span the closed lane, clear of a median wall


def _closure(b: SceneBuilder, closed_lane: int, zs: float, taper: float, ze: float, cones_spacing: float) -> None:
    """Cones from the outer edge of the closed lane to the lane boundary (a taper from
    ``zs``), then along the boundary to ``ze``, all inside the closed lane; barriers
    across the closed lane at the start of the zone and at its end (as nuScenes annotates a
    barrier: w its long side, across the road here, yaw along the road)."""
    y_line = -LANE_W  # boundary between lanes 0 and 1
    side = 1 if closed_lane == 0 else -1  # the closed lane lies to this side (+y / -y) of the boundary
    y_from, y_to = y_line + side * (LANE_W - 0.5), y_line + side * 0.3  # 0.5 m: off a median wall
    for u in np.arange(0, taper + 0.01, cones_spacing * 0.6):
        b.static("movable_object.trafficcone", (zs + u, y_from + (y_to - y_from) * (u / taper)), 0.0)
    for x in np.arange(zs + taper, ze, cones_spacing):
        b.static("movable_object.trafficcone", (x, y_to), 0.0)
    for x in (zs + taper + 2.0, ze - 1.0):
        for k in (-1, 1):
            b.barrier((x, lane_y(closed_lane) + k * 0.85), 0.0, CLOSURE_BARRIER_W)


def _divided_road(b: SceneBuilder, lanes: int, x0: float, x1: float) -> None:
    """Guard rails both sides, a median wall with lamp posts, bushes and trees beyond the
    rails, lane markings."""
    b.wall_along_x("guardrail", x0, x1, -lanes * LANE_W - 1.5, 0.3, 0.8)
    b.wall_along_x("guardrail", x0, x1, lanes * LANE_W + 1.5, 0.3, 0.8)
    b.wall_along_x("wall", x0, x1, 0.0, MEDIAN_W, 0.8)
    _median_lamps(b, x0, x1)
    for side_ in (-1, 1):
        b.bushes(x0, x1, side_ * (lanes * LANE_W + 3), side_, int((x1 - x0) / 25))
        b.roadside_trees(x0, x1, side_ * (lanes * LANE_W + 2.0), side_, every=60.0)
    b.lane_marks = [("x", -LANE_W, True), ("x", LANE_W, True), ("x", -2 * LANE_W, False), ("x", 2 * LANE_W, False)]


# When the Figure-6 work zone's events happen (seconds from the scene start); 101 frames
# at 10 Hz end at t = 10.0 s, the moment the paper's figure shows last.
FIGURE6_FRAMES = 101


def figure6_work_zone(rng, frames, dt, ego_speed: float = 4.3, t_zone: float = 9.6, t_hide: float = 5.0,
                      overtake: float = 1.5, limit_kmh: float = 30.0, taper_gap: float = 20.0,
                      zone_length: float = 100.0, cones_spacing: float = 5.0, workers: int = 3, **_):
    """The construction-zone case of the paper's Figure 6, scripted.

    Slow traffic queues towards a work zone on a 2+2-lane road; the outer (right) lane is
    closed. A retroreflective speed-limit sign (1.2 m plate) on the right shoulder marks the
    zone start; it is in view from t = 0 (about 40 m ahead, near enough for retroreflective
    intensity). A truck with trailer in the closed lane overtakes the ego slowly and from
    ``t_hide`` stands between the ego and the sign (and the first taper cones); it brakes to
    a stop before the taper, waiting to merge. The ego (inner lane, ``ego_speed``) passes the
    zone start at ``t_zone``, still beside the truck. The occlusion itself is measured from
    the ray hits (side table ``structure_points``), not assumed here.
    """
    b = SceneBuilder(rng, frames, dt)
    lanes, ego_lane, closed_lane = 2, 0, 1
    sign_x = ego_speed * t_zone  # the ego's origin (rear axle) starts at x = 0
    zs = sign_x + taper_gap  # taper start
    taper = 30.0
    ze = zs + taper + zone_length
    b.set_ego(straight(-300.0, lane_y(ego_lane)), drive(frames, dt, ego_speed, s0=300.0))
    # The sign: a large work-zone plate facing the ego's traffic.
    sign_y, plate = -lanes * LANE_W - 0.8, 1.2
    sign_name = "sign-speed-limit"
    b.sign(sign_x, sign_y, 0.0, sign_name, plate=plate)
    b.rules.append(RuleZone("lane_closure", float(closed_lane), np.array([sign_x, 0.0]), np.array([ze, 0.0]), sign_name))
    b.rules.append(RuleZone("speed_limit", float(limit_kmh), np.array([sign_x, 0.0]), np.array([ze, 0.0]), sign_name))
    _closure(b, closed_lane, zs, taper, ze, cones_spacing)
    y_closed = lane_y(closed_lane)
    xw = zs + taper + 25.0
    b.static("vehicle.construction", (xw, y_closed), 0.0, parked=True)
    for k in range(workers):
        b.static("human.pedestrian.construction_worker", (xw + rng.uniform(-10, 12), y_closed + rng.uniform(-1.0, 1.0)),
                 rng.uniform(-np.pi, np.pi))
    # The truck: its front enters the sign's shadow at t_hide. From the sensor (mount 0.94 m
    # ahead of the ego origin), the sight line to the plate's near edge crosses the truck's
    # inner side at ``frac`` of the way, so the front must stand there by then.
    t_size = (2.6, 7.5, 3.6)
    y_truck = lane_y(closed_lane)
    x_l, y_l = 0.94, lane_y(ego_lane)
    frac = (y_l - (y_truck + t_size[0] / 2)) / (y_l - (sign_y + plate / 2))
    x_sensor = ego_speed * t_hide + x_l
    front = x_sensor + frac * (sign_x - x_sensor)
    v_truck = ego_speed + overtake
    # The cab's nose is low and its windows set back, so rays still pass over its front for a
    # moment: the front crosses the sight line this long before the sign must be hidden.
    lead = 0.1  # s
    s_start = 300.0 + front - t_size[1] / 2 - v_truck * (t_hide - lead)
    s_stop = 300.0 + zs - 4.0 - t_size[1] / 2  # waits before the first cone to merge
    b.vehicle("vehicle.truck", straight(-300.0, y_truck),
              drive(frames, dt, v_truck, s0=s_start, stops=((s_stop, frames * dt + 10.0),)), trailer=True,
              role="occluder", size=t_size)
    # The queue: a car ahead of the ego and one behind, in the open lane.
    for gap in (28.0, -14.0):
        b.vehicle("vehicle.car", straight(-300.0, lane_y(ego_lane)), drive(frames, dt, ego_speed, s0=300.0 + gap))
    travel = ego_speed * frames * dt
    _traffic_on_lanes(b, lanes, -100 - travel, 200, [12.0, 13.0], 0.02, HIGHWAY_MIX, 0.0, -1)
    _divided_road(b, lanes, -100, travel + 250)
    return b


def weather(rng, frames, dt, kind: str = "rain", intensity: float = 0.7, layout: str = "highway", **kw):
    base = highway if layout == "highway" else urban
    b = base(rng, frames, dt, **kw)
    b.weather_kind = kind
    # Slowly varying intensity (gusts, patches of fog).
    phase = rng.uniform(0, 2 * np.pi)
    t = np.arange(frames) * dt
    b.weather_intensity = np.clip(intensity * (1 + 0.2 * np.sin(0.4 * t + phase)), 0, 1)
    return b


def occlusion(rng, frames, dt, case: str = "parked_car_behind_truck", occluder_speed: float = 3.0,
              trailer: bool | None = None, hide_for: float = 4.5, **kw):
    """Scripted occlusion cases; the interval itself is measured from the ray hits.
    ``trailer``: behind the occluder (None: the case's own, a trailer behind the truck cases'
    truck, none behind the roadside occluder)."""
    b = SceneBuilder(rng, frames, dt)
    T = frames * dt
    if case in ("parked_car_behind_truck", "sign_behind_truck"):
        # The ego waits at a red light; on the far side of the street stands the target; a
        # truck (with trailer) in the oncoming lane rolls past between them.
        ego_path = straight(-300.0, lane_y(0))
        ego_s = drive(frames, dt, 0.0, v0=0.0, s0=300.0, stops=((300.0, T + 1),))
        b.set_ego(ego_path, ego_s)
        tx = rng.uniform(6.0, 10.0)
        if case == "parked_car_behind_truck":
            b.static("vehicle.car", (tx, 2 * LANE_W + 1.2), np.pi, parked=True, size=(1.9, 4.6, 1.6))
            b.agents[-1].role = "hidden_target"
        else:
            b.sign(tx, 2 * LANE_W + 1.5, np.pi, "sign-speed-limit", plate=1.0)
            # A repeater sign: the limit is already in force where the ego waits, so it must be
            # remembered while the sign is hidden.
            b.rules.append(RuleZone("speed_limit", 30.0, np.array([tx - 60.0, 0.0]), np.array([tx + 400.0, 0.0]),
                                    "sign-speed-limit"))
        # The truck's front enters the target's shadow about 1 s in: the shadow on the truck's
        # lane is the target's extent scaled by the ratio of lateral distances from the sensor.
        y_truck = lane_y(0, -1)
        v = occluder_speed
        x_l, y_l = 0.94, lane_y(0)
        y_target = 2 * LANE_W + 1.2
        frac = (y_truck - 1.3 - y_l) / (y_target - y_l)
        shadow_hi = x_l + frac * (tx + 2.3 - x_l)
        x_start = shadow_hi + v * 1.0 + 7.5 / 2
        path = build_path((x_start + 300, y_truck), np.pi, [("straight", 2400)])
        s = drive(frames, dt, v, s0=300.0)
        b.vehicle("vehicle.truck", path, s, trailer=trailer is not False, role="occluder", size=(2.6, 7.5, 3.6))
        _occlusion_street(b, pedestrians=6)
    elif case == "car_behind_bus":
        # The ego drives in lane 0; a bus keeps pace beside it in lane 1; a car in lane 2 drifts
        # back into the bus's shadow, stays hidden, then overtakes and reappears ahead.
        v = 10.0
        ego_path = straight(-300.0, lane_y(0))
        b.set_ego(ego_path, drive(frames, dt, v, s0=300.0))
        bus_path = straight(-300.0 + 4.0, lane_y(1))
        b.vehicle("vehicle.bus.rigid", bus_path, drive(frames, dt, v, s0=300.0), role="occluder",
                  size=(2.9, 12.0, 3.4))
        car_path = straight(-300.0, lane_y(2))
        # Start visible 35 m ahead, drift back into the shadow, keep pace for ``hide_for``
        # seconds, then overtake and reappear ahead.
        keys = ((0.0, v - 4.0), (2.4, v - 4.0), (2.9, v), (2.9 + hide_for, v), (3.7 + hide_for, v + 5.0),
                (T + 1, v + 5.0))
        b.vehicle("vehicle.car", car_path, drive(frames, dt, v, v0=v - 4.0, s0=300.0 + 35.0, speed_keys=keys,
                                                 accel=6.0, decel=6.0), role="hidden_target", size=(1.9, 4.6, 1.6))
        _traffic_on_lanes(b, 3, -80, v * T + 80, [v] * 3, 0.01, URBAN_MIX, 0.0, -1)
        for side in (-1, 1):
            b.wall_along_x("sidewalk", -80, v * T + 120, side * (3 * LANE_W + 2.0), 4.0, 0.15)
            b.facades(-80, v * T + 120, side * (3 * LANE_W + 4.0), side)
            lamps = np.arange(-75.0, v * T + 120, POLE_SPACING)
            _kerb_furniture(b, lamps + b.scenery.uniform(-2, 2, len(lamps)), side * 3 * LANE_W, side, 4.0)
    elif case == "roadside":
        _roadside(b, T, occluder_speed=occluder_speed, trailer=bool(trailer), **kw)
    else:
        raise ValueError(f"unknown occlusion case {case!r}")
    b.lane_marks = [("x", 0.0, False), ("x", -LANE_W, True), ("x", -2 * LANE_W, True)]
    return b


# Where the far-side targets of the roadside set-ups stand (y, metres; the ego's street
# has two lanes each way, a parking lane and a 4 m sidewalk beyond them).
ROADSIDE_Y = {"lane": lane_y(1, -1), "parking": 2 * LANE_W + 1.2, "sidewalk": 2 * LANE_W + 3.9,
              "sidewalk_far": 2 * LANE_W + 5.4}
OCCLUDER_SIZE = {"vehicle.bus.rigid": (2.9, 11.5, 3.4), "vehicle.truck": (2.6, 7.5, 3.6),
                 "vehicle.trailer": (2.6, 12.0, 3.8)}
SENSOR_AHEAD = 0.94  # the LiDAR's mount ahead of the ego origin (the shadow geometry's apex)


def _roadside(b: SceneBuilder, T: float, targets: tuple = (), occluder: str = "vehicle.bus.rigid",
              occluder_speed: float = 2.0, trailer: bool = False, t_in: float = 1.0, stop_for: float = 0.0,
              **_) -> None:
    """Several far-side targets hidden, one after another, by one vehicle in the near oncoming lane.

    The ego waits at a red light in lane 0. ``targets`` are (category, x, place, speed): a
    parked car or cycle, a pedestrian standing or walking, a cyclist riding (``speed`` along
    +x, 0 standing), at ``ROADSIDE_Y[place]``. The occluder (a bus, a truck, a truck with
    trailer) drives along -x at ``occluder_speed``; its front enters the first target's
    shadow at ``t_in`` seconds. Seen from the sensor, the far lines are the occluder's
    lane scaled by the ratio of lateral distances, so every target stays hidden for about the
    occluder's length over its speed, shifted in time by its position along the street.
    ``stop_for``: the occluder stops that many seconds with its centre abreast of the
    targets' shadows (a bus at the stop they wait at), hiding them all that much longer.
    The intervals themselves are measured from the ray hits. A bus is the occluder that works:
    the gaps of a truck's cab, cargo body and trailer let rays through and split the hidden
    intervals below 5 s.
    """
    rng, frames, dt = b.rng, b.frames, b.dt
    ego_path = straight(-300.0, lane_y(0))
    b.set_ego(ego_path, drive(frames, dt, 0.0, v0=0.0, s0=300.0, stops=((300.0, T + 1),)))
    size = OCCLUDER_SIZE[occluder]
    y_o, y_l = lane_y(0, -1), lane_y(0)
    v = occluder_speed
    shadow_hi = []
    for cat, x, place, speed in targets:
        y = ROADSIDE_Y[place]
        z = 0.15 if place.startswith("sidewalk") else 0.0
        yaw = np.pi if speed < 0 else 0.0
        if speed == 0:
            kw = {"parked": True} if cat.startswith("vehicle") and cat not in ("vehicle.bicycle", "vehicle.motorcycle") else {}
            if cat in ("vehicle.bicycle", "vehicle.motorcycle"):
                kw = {"ridden": False}
            b.static(cat, (x, y), yaw if cat.startswith("vehicle") else rng.uniform(-np.pi, np.pi), z_ground=z, **kw)
        else:
            path = build_path((x - np.sign(speed) * 300.0, y), yaw, [("straight", 2400)])
            b.add(track_on_path(cat, path, drive(frames, dt, abs(speed), s0=300.0), rng, z_ground=z))
        a = b.agents[-1]
        a.role = "hidden_target"
        frac = (y_o - size[0] / 2 - y_l) / (y - y_l)
        x_then = x + speed * t_in
        shadow_hi.append(SENSOR_AHEAD + frac * (x_then + a.size[1] / 2 - SENSOR_AHEAD))
    x_c = max(shadow_hi) + v * t_in + size[1] / 2
    stops = ()
    if stop_for > 0:
        ahead = x_c - float(np.mean(shadow_hi))  # its centre's way to the shadows' middle
        stops = ((300.0 + ahead, ahead / v + stop_for),)
    s = drive(frames, dt, v, s0=300.0, stops=stops)
    path = build_path((x_c + 300.0, y_o), np.pi, [("straight", 2400)])
    b.vehicle(occluder, path, s, trailer=trailer, role="occluder", size=size)
    _occlusion_street(b, pedestrians=4)


def _occlusion_street(b: SceneBuilder, pedestrians: int) -> None:
    """The occlusion scenes' street around the set-up: cars parked on the ego's side, pedestrians on
    its sidewalk (which begins 2.5 m beyond the lanes, clear of those cars), sidewalks and facades."""
    rng = b.rng
    for k in range(6):
        b.static("vehicle.car", (-30 + 7 * k + rng.uniform(-0.5, 0.5), -2 * LANE_W - 1.2), 0.0, parked=True)
    for k in range(pedestrians):
        b.static("human.pedestrian.adult", (rng.uniform(-30, 40), -2 * LANE_W - 4.5 + rng.uniform(-1, 1)),
                 rng.uniform(-np.pi, np.pi), z_ground=0.15)
    b.facades(-80, 100, 2 * LANE_W + 6.5, 1)
    b.facades(-80, 100, -2 * LANE_W - 6.5, -1)
    b.wall_along_x("sidewalk", -80, 100, 2 * LANE_W + 4.5, 4.0, 0.15)
    b.wall_along_x("sidewalk", -80, 100, -2 * LANE_W - 4.5, 4.0, 0.15)
    # Lamp posts only on the ego's side (never between the sensor and a far-side target);
    # trees by the facades on both, the far ones behind every far-side target.
    kerb = 2 * LANE_W + 2.5
    lamps = np.arange(-75.0, 100.0, POLE_SPACING)
    lamps += b.scenery.uniform(-2, 2, len(lamps))
    _kerb_furniture(b, lamps, -kerb, -1, 4.0, trunk_at=3.8)
    b.street_trees(lamps, kerb + 3.8, (kerb + 0.1, kerb + 4.0))


BUILDERS = {"highway": highway, "urban": urban, "intersection": intersection, "construction": construction,
            "weather": weather, "occlusion": occlusion}


SUITE_FRAMES = 100  # a suite's standard scene length (10 s at 10 Hz)


@dataclass(frozen=True)
class Scenario:
    """A named, scripted scene: family builder + its parameters. ``frames``: the scene's
    length where its set-up needs a longer one than the suite's (a target hidden 9-12 s must
    be seen before and after); None: the suite's frames."""

    name: str
    family: str
    description: str
    params: dict = field(default_factory=dict)
    frames: int | None = None


def scene_frames(scenario: Scenario, frames: int) -> int:
    """Frames to render ``scenario`` with when the suite's scenes have ``frames``: its own
    ``frames`` at the standard ``SUITE_FRAMES``, in proportion at another length (a short
    test render stays short), never fewer than the suite's."""
    if scenario.frames is None:
        return int(frames)
    return max(int(frames), round(frames * scenario.frames / SUITE_FRAMES))


def build_scene(scenario: Scenario, scene_name: str, rng: np.random.Generator, frames: int, dt: float) -> SceneSpec:
    b = BUILDERS[scenario.family](rng, frames, dt, **scenario.params)
    kind = getattr(b, "weather_kind", "clear")
    inten = getattr(b, "weather_intensity", np.zeros(frames))
    return b.spec(scene_name, scenario.family, scenario.name, scenario.description, weather_kind=kind,
                  weather_intensity=inten)


def _longtail() -> tuple[Scenario, ...]:
    s = []
    add = lambda name, fam, desc, frames=None, **p: s.append(Scenario(name, fam, desc, p, frames))
    # Highway (8)
    add("highway_light_traffic", "highway", "Sparse three-lane highway traffic at speed.", density=0.01)
    add("highway_dense_lane_changes", "highway", "Dense traffic with frequent lane changes.", density=0.035, lane_change=0.5)
    add("highway_truck_convoy", "highway", "Trucks with trailers dominate the right lanes.",
        mix={"vehicle.truck": 0.6, "vehicle.car": 0.4}, trailer_p=0.9)
    add("highway_hard_braking", "highway", "A lead car brakes hard; the ego brakes behind it.", brake=True)
    add("highway_four_lanes", "highway", "Four lanes each way, mixed traffic.", lanes=4, density=0.025)
    add("highway_two_lanes_bus", "highway", "Two-lane road with coaches and motorcycles.", lanes=2,
        mix={"vehicle.bus.rigid": 0.3, "vehicle.car": 0.5, "vehicle.motorcycle": 0.2})
    add("highway_emergency_vehicles", "highway", "Police cars, an ambulance, a breakdown on the shoulder.",
        mix={"vehicle.emergency.police": 0.25, "vehicle.emergency.ambulance": 0.15, "vehicle.car": 0.6},
        breakdown=True)
    add("highway_slow_jam", "highway", "Slow congested traffic.", ego_speed=8.0, density=0.06, lane_change=0.3)
    # Urban (9)
    add("urban_busy_sidewalks", "urban", "Crowded sidewalks, parked cars both sides.", peds=40)
    add("urban_jaywalker", "urban", "A pedestrian crosses mid-block; the ego stops.", jaywalkers=1)
    add("occlusion_roadside_bus", "occlusion", "A passing bus hides a parked car, a cycle row and a pedestrian.",
        case="roadside", occluder="vehicle.bus.rigid", occluder_speed=2.0,
        targets=(("vehicle.car", 8.0, "parking", 0.0), ("vehicle.bicycle", 2.5, "parking", 0.0),
                 ("vehicle.motorcycle", -3.0, "parking", 0.0), ("human.pedestrian.adult", -1.0, "sidewalk", 0.0)))
    add("urban_cyclists", "urban", "Many cyclists and motorcycles in the curb lane.", cyclists=8)
    add("urban_bus_stop", "urban", "A bus stops ahead of the ego.", bus=True, jaywalkers=0)
    add("urban_two_lane_avenue", "urban", "A wide avenue with two lanes each way, roadworks.", lanes=2, peds=30,
        roadworks=True)
    add("urban_quiet_street", "urban", "A quiet residential street with small roadworks.", peds=8, parked=0.3,
        jaywalkers=0, cyclists=1, roadworks=True)
    add("occlusion_roadside_bus_walkers", "occlusion", "A bus hides a parked car, walkers and a parked motorcycle.",
        case="roadside", occluder="vehicle.bus.rigid", occluder_speed=2.0,
        targets=(("vehicle.car", 12.0, "parking", 0.0), ("human.pedestrian.adult", 4.0, "sidewalk", -1.3),
                 ("human.pedestrian.child", -2.0, "sidewalk_far", 1.1), ("vehicle.motorcycle", 0.0, "parking", 0.0)))
    add("urban_fully_parked", "urban", "Every curb spot taken.", parked=0.95, peds=16)
    # Intersection (9)
    add("intersection_straight", "intersection", "Red light, then straight through.", ego_turn="straight")
    add("intersection_left_turn", "intersection", "Unprotected left turn.", ego_turn="left")
    add("intersection_right_turn", "intersection", "Right turn past a crosswalk.", ego_turn="right")
    add("intersection_busy_crosswalks", "intersection", "Many pedestrians on the crosswalks.", peds=70)
    add("intersection_dense_cross_traffic", "intersection", "Dense cross traffic.", cross_density=0.1)
    add("intersection_long_red", "intersection", "A long red phase.", red_for=6.0)
    add("occlusion_bus_stop", "occlusion", "A bus stops in front of the people waiting at a bus stop.",
        frames=150, case="roadside", occluder="vehicle.bus.rigid", occluder_speed=2.0, stop_for=4.5,
        targets=(("human.pedestrian.adult", 0.5, "sidewalk_far", 0.0), ("human.pedestrian.adult", 3.0, "sidewalk_far", 0.0),
                 ("human.pedestrian.child", 5.0, "sidewalk", 0.0), ("vehicle.bicycle", 1.5, "parking", 0.0),
                 ("human.pedestrian.adult", 7.5, "sidewalk_far", 0.0)))
    add("occlusion_roadside_crawling_bus", "occlusion", "A crawling bus hides a row of parked vehicles.",
        case="roadside", occluder="vehicle.bus.rigid", occluder_speed=2.0, t_in=0.5,
        targets=(("vehicle.car", 8.0, "parking", 0.0), ("vehicle.motorcycle", 2.0, "parking", 0.0),
                 ("human.pedestrian.adult", -3.0, "sidewalk", 0.0), ("vehicle.car", 14.0, "parking", 0.0)))
    add("occlusion_roadside_slow_bus", "occlusion", "A bus crawling in a queue hides a car, cycles and a pedestrian.",
        frames=150, case="roadside", occluder="vehicle.bus.rigid", occluder_speed=1.25, t_in=0.8,
        targets=(("vehicle.car", 5.0, "parking", 0.0), ("human.pedestrian.adult", 3.0, "sidewalk_far", 0.0),
                 ("vehicle.motorcycle", 0.5, "parking", 0.0), ("vehicle.bicycle", -2.5, "parking", 0.0)))
    # Construction (8)
    add("construction_left_lane_closed", "construction", "Left lane closed, 40 km/h.", closed_lane=0, limit_kmh=40)
    add("construction_right_lane_closed", "construction", "Right lane closed, 50 km/h.", closed_lane=1, limit_kmh=50)
    add("construction_low_limit", "construction", "Lane closure at 30 km/h.", limit_kmh=30)
    add("construction_long_zone", "construction", "A long work zone.", zone_length=180.0)
    add("construction_dense_cones", "construction", "Cones every 3 m.", cones_spacing=3.0)
    add("construction_many_workers", "construction", "Six workers on site.", workers=6)
    add("construction_fast_approach", "construction", "Fast approach, 60 km/h limit.", ego_speed=22.0, limit_kmh=60)
    add("occlusion_roadside_quick_bus", "occlusion", "A bus hides two parked cars, a parked bicycle and a walker.",
        case="roadside", occluder="vehicle.bus.rigid", occluder_speed=2.0,
        targets=(("vehicle.car", 16.0, "parking", 0.0), ("vehicle.car", 6.0, "parking", 0.0),
                 ("vehicle.bicycle", 2.0, "sidewalk", 0.0), ("human.pedestrian.adult", 10.0, "sidewalk_far", -1.4)))
    # Weather (8)
    add("weather_light_rain_highway", "weather", "Light rain on the highway.", kind="rain", intensity=0.4)
    add("weather_heavy_rain_highway", "weather", "Heavy rain on the highway.", kind="rain", intensity=1.0)
    add("weather_heavy_rain_urban", "weather", "Heavy rain in town.", kind="rain", intensity=0.9, layout="urban")
    add("weather_fog_highway", "weather", "Dense fog on the highway.", kind="fog", intensity=0.9)
    add("weather_fog_urban", "weather", "Fog in town.", kind="fog", intensity=0.6, layout="urban")
    add("weather_snow_highway", "weather", "Snowfall on the highway.", kind="snow", intensity=0.8)
    add("weather_snow_urban", "weather", "Heavy snow in town.", kind="snow", intensity=1.0, layout="urban")
    add("occlusion_roadside_cyclist", "occlusion", "A cyclist rides on in the far lane behind a passing bus; a parked car and motorcycle, a pedestrian.",
        case="roadside", occluder="vehicle.bus.rigid", occluder_speed=2.0, t_in=0.5,
        targets=(("vehicle.bicycle", 4.0, "lane", -1.2), ("vehicle.car", 2.0, "parking", 0.0),
                 ("human.pedestrian.adult", -2.0, "sidewalk", 0.0), ("vehicle.motorcycle", -6.0, "parking", 0.0)))
    # Occlusion (8)
    add("occlusion_parked_car_truck_slow", "occlusion", "A parked car hidden by a slow truck and trailer.",
        case="parked_car_behind_truck", occluder_speed=2.6)
    add("occlusion_parked_car_truck", "occlusion", "A parked car hidden by a passing truck and trailer.",
        case="parked_car_behind_truck", occluder_speed=3.2)
    add("occlusion_parked_car_truck_solo", "occlusion", "A parked car hidden by a slow rigid truck.",
        case="parked_car_behind_truck", occluder_speed=1.3, trailer=False)
    add("occlusion_sign_truck_slow", "occlusion", "A speed-limit sign hidden by a slow truck and trailer.",
        case="sign_behind_truck", occluder_speed=2.6)
    add("occlusion_sign_truck", "occlusion", "A speed-limit sign hidden by a passing truck and trailer.",
        case="sign_behind_truck", occluder_speed=3.2)
    add("occlusion_car_behind_bus", "occlusion", "A car hidden behind a bus that keeps pace with the ego.",
        case="car_behind_bus")
    add("occlusion_car_behind_bus_long", "occlusion", "A car hidden behind a bus for about 10 s.", frames=150,
        case="car_behind_bus", hide_for=9.5)
    add("occlusion_parked_car_truck_fast", "occlusion", "A parked car briefly hidden by a faster truck.",
        case="parked_car_behind_truck", occluder_speed=4.0)
    assert len(s) == 50, len(s)
    return tuple(s)


LONGTAIL_SCENARIOS: tuple[Scenario, ...] = _longtail()

# Named scenarios outside the 50 of the long-tail suite, rendered only on request
# (``generate_dataset(..., "longtail", scenarios=[name])``): scene ``longtail-00NN`` with NN
# counting on from 50, so the suite's own scenes, seeds and bytes stay as they were.
EXTRA_SCENARIOS: tuple[Scenario, ...] = (
    Scenario("construction_figure6_work_zone", "construction",
             "Figure 6: a speed-limit sign seen at 0 s, hidden by a truck from 5 s, the ego at the zone at 10 s.",
             {"case": "figure6"}),
)


def train_scenario(index: int, rng: np.random.Generator) -> Scenario:
    """A randomised scenario for training scene ``index`` (families in turn)."""
    family = FAMILIES[index % len(FAMILIES)]
    p: dict = {}
    if family == "highway":
        p = dict(lanes=int(rng.integers(2, 5)), ego_speed=float(rng.uniform(18, 30)), density=float(rng.uniform(0.01, 0.04)),
                 lane_change=float(rng.uniform(0, 0.5)), brake=bool(rng.random() < 0.25), ego_lane=int(rng.integers(0, 3)),
                 breakdown=bool(rng.random() < 0.3))
    elif family == "urban":
        p = dict(lanes=int(rng.integers(1, 3)), ego_speed=float(rng.uniform(6, 12)), peds=int(rng.integers(6, 40)),
                 parked=float(rng.uniform(0.2, 0.9)), jaywalkers=int(rng.integers(0, 3)), cyclists=int(rng.integers(0, 7)),
                 bus=bool(rng.random() < 0.5), trees=bool(rng.random() < 0.7), roadworks=bool(rng.random() < 0.4))
    elif family == "intersection":
        p = dict(ego_turn=str(rng.choice(["straight", "left", "right"])), red_for=float(rng.uniform(1.0, 6.0)),
                 cross_density=float(rng.uniform(0.03, 0.1)), peds=int(rng.integers(15, 70)))
    elif family == "construction":
        p = dict(closed_lane=int(rng.integers(0, 2)), limit_kmh=float(rng.choice([30, 40, 50, 60])),
                 ego_speed=float(rng.uniform(12, 22)), zone_length=float(rng.uniform(60, 180)),
                 cones_spacing=float(rng.uniform(3, 7)), workers=int(rng.integers(1, 6)))
    elif family == "weather":
        p = dict(kind=str(rng.choice(["rain", "fog", "snow"])), intensity=float(rng.uniform(0.2, 1.0)),
                 layout=str(rng.choice(["highway", "urban"])))
    else:
        case = str(rng.choice(["parked_car_behind_truck", "sign_behind_truck", "car_behind_bus"]))
        p = dict(case=case, occluder_speed=float(rng.uniform(1.5, 4.5)), trailer=bool(rng.random() < 0.7),
                 hide_for=float(rng.uniform(3.0, 6.0)))
    return Scenario(f"train_{family}", family, f"Randomised {family} scene.", p)
