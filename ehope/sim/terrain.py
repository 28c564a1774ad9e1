"""The ground of a scene: a height field h(x, y) in the scene frame (docs/simulator.md, "The sensor").

Real roads are not flat planes, and a LiDAR shows it: the lanes fall from the crown to the
edges, the road climbs and dips along its length, and beyond a highway's edge the ground
drops into a ditch or down an embankment. ``Terrain`` models exactly that:

    h(x, y) = grade(x, y) + max over roads of cross_i(v_i)

- ``grade``: a gentle longitudinal grade varying along the road (a long sine along the main
  road, slope amplitude ``grade``), plus a slight constant slope across it;
- ``cross_i``: the cross-section of road ``i`` at lateral distance ``v_i`` from its centre
  line: the crown (``crown`` cross slope falling from the centre line to the edges), then
  beyond the edge a kerb-level flat (urban) or a verge with a ditch or an embankment
  (rural, one profile per side, ``Verge``).

The height field is continuous and piecewise smooth with bounded slope (``MAX_SLOPE``), so
the ray caster finds its first crossing with a ray reliably (``ehope.sim.lidar``). Per-point
roughness (``roughness``: grass verges a few centimetres, asphalt about one) is the
vertical scatter of the returns, drawn by the caster.

A scene's terrain is the builder's (``SceneSpec.terrain``) or derived from its roads
(``SceneSpec.roads``, else read off its kerbs and guard rails) by ``scene_terrain``, with a
generator of its own so the terrain does not shift any other draw of the scene.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CROWN = (0.015, 0.025)  # cross slope of the lanes (fall per metre from the centre line)
GRADE = (0.01, 0.035)  # slope amplitude of the longitudinal grade
GRADE_WAVELENGTH = (800.0, 1600.0)  # metres: long enough that a 40 m slab follows it within centimetres
CROSS_GRADE = 0.008  # the largest slope of the whole ground across the main road
ASPHALT_ROUGHNESS = 0.01  # metres (1 sigma, vertical)
VERGE_ROUGHNESS = (0.02, 0.05)  # grass
KERB_ROUGHNESS = 0.012  # paving beyond an urban road's edge
MAX_SLOPE = 0.6  # no face of the terrain is steeper (the verge slopes are at most 1:2)
DEFAULT_HALF_WIDTH = 7.0  # a road's half width where a scene shows none


@dataclass(frozen=True)
class Road:
    """A straight road of a scene: its centre line (along the scene's x axis at ``y = offset``,
    or along y at ``x = offset``), the distance from it to the asphalt edge on each side, and
    what lies beyond the edges ("urban": kerb level; "rural": a verge, a ditch or embankment)."""

    axis: str = "x"
    offset: float = 0.0
    half_width: float = DEFAULT_HALF_WIDTH
    verge: str = "urban"

    def lateral(self, x, y):
        """Signed distance from the centre line (+ = left of the road's +axis direction)."""
        return (y - self.offset) if self.axis == "x" else -(x - self.offset)


@dataclass(frozen=True)
class Verge:
    """One side's ground beyond a rural road's edge, as a piecewise-linear profile: height
    ``z`` (relative to the edge) at distance ``u`` beyond it."""

    u: tuple[float, ...]
    z: tuple[float, ...]

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Verge:
        """A verge 0.5-2 m wide, then a slope of 1:4 to 1:2 down 0.3-1.5 m: an embankment
        (the ground stays down) or a ditch (a flat bottom, then back up to about road level)."""
        width = float(rng.uniform(0.5, 2.0))
        slope = float(rng.uniform(0.25, 0.5))
        depth = float(rng.uniform(0.3, 1.5))
        fall = -0.04 * width  # the verge falls gently away from the road
        u = [0.0, width, width + depth / slope]
        z = [0.0, fall, fall - depth]
        if rng.random() < 0.5:  # a ditch
            bottom = float(rng.uniform(0.5, 2.0))
            far = float(rng.uniform(-0.3, 0.3))
            u += [u[-1] + bottom, u[-1] + bottom + (far - z[-1]) / slope]
            z += [z[-1], far]
        u.append(u[-1] + 500.0)
        z.append(z[-1])
        return cls(tuple(u), tuple(z))


FLAT_VERGE = Verge((0.0, 1e6), (0.0, 0.0))


@dataclass(frozen=True)
class Terrain:
    """A scene's height field (scene frame, metres). ``height(x, y)`` gives h and its
    gradient; ``roughness(x, y)`` the vertical scatter of returns there."""

    roads: tuple[Road, ...] = (Road(),)
    crown: float = 0.02
    grade: float = 0.0  # slope amplitude along the main road (its axis: the first road's)
    wavelength: float = 1000.0
    phase: float = 0.0
    cross_grade: float = 0.0  # slope of the ground across the main road (it is not level)
    verges: tuple[tuple[Verge, Verge], ...] = ()  # per road: (left, right); () = flat beyond the edges
    verge_roughness: float = VERGE_ROUGHNESS[0]

    def _along_across(self, x, y):
        main = self.roads[0] if self.roads else Road()
        return (x, y) if main.axis == "x" else (y, -x)

    def height(self, x, y, grad: bool = True):
        """(h, dh/dx, dh/dy) at scene-frame points (arrays of one shape); the gradient is
        (None, None) unless ``grad``."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        u, v = self._along_across(x, y)
        k = 2 * np.pi / self.wavelength
        h = self.grade / k * np.sin(k * u + self.phase) + self.cross_grade * v
        best, b_lat, b_road = None, None, None
        for i, road in enumerate(self.roads):
            lat = road.lateral(x, y)
            a = np.abs(lat)
            z = -self.crown * np.minimum(a, road.half_width)
            if self.verges and self.verges[i] != (FLAT_VERGE, FLAT_VERGE):
                z = z + self._verge_table(i)(lat)
            if best is None:
                best, b_lat, b_road = z, lat, np.zeros(x.shape, np.int64)
            else:
                take = z > best
                best = np.where(take, z, best)
                b_lat = np.where(take, lat, b_lat)
                b_road = np.where(take, i, b_road)
        if best is None:
            best = np.zeros(x.shape)
        if not grad:
            return h + best, None, None
        du = self.grade * np.cos(k * u + self.phase)
        main = self.roads[0] if self.roads else Road()
        gx, gy = (du, np.full(x.shape, self.cross_grade)) if main.axis == "x" else (np.full(x.shape, -self.cross_grade), du)
        for i, road in enumerate(self.roads):
            mine = b_road == i
            if not mine.any():
                continue
            lat = b_lat
            dz = np.where(np.abs(lat) < road.half_width, -self.crown * np.sign(lat), 0.0)  # d z / d lateral
            if self.verges and self.verges[i] != (FLAT_VERGE, FLAT_VERGE):
                dz = dz + self._verge_slope(i, lat)
            dz = np.where(mine, dz, 0.0)
            if road.axis == "x":  # lateral = y - offset
                gy = gy + dz
            else:  # lateral = -(x - offset)
                gx = gx - dz
        return h + best, gx, gy

    def _verge_knots(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Road ``i``'s verges as one piecewise-linear table over the signed lateral distance
        (right side negative), from the edges outward (the crown's part is separate)."""
        left, right = self.verges[i]
        hw = self.roads[i].half_width
        ku = np.concatenate([-(hw + np.asarray(right.u[::-1])), hw + np.asarray(left.u)])
        kz = np.concatenate([np.asarray(right.z[::-1]), np.asarray(left.z)])
        return ku, kz

    def _verge_table(self, i: int):
        ku, kz = self._verge_knots(i)
        return lambda lat: np.interp(lat, ku, kz)

    def _verge_slope(self, i: int, lat: np.ndarray) -> np.ndarray:
        ku, kz = self._verge_knots(i)
        seg = np.clip(np.searchsorted(ku, lat, side="right") - 1, 0, len(ku) - 2)
        slope = (kz[1:] - kz[:-1]) / np.maximum(ku[1:] - ku[:-1], 1e-12)
        return slope[seg]

    def kinks(self, x0: float, y0: float, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
        """(N, K) distances along the scene-frame rays from (x0, y0) in horizontal unit
        directions (dx, dy) (N,) at which the cross-sections bend (centre lines, edges, verge
        knots); NaN where a ray never meets one. Between them the ground is smooth, so a
        profile sampled there and on a coarse grid is exact up to the gentle grade's curvature."""
        out = []
        for i, road in enumerate(self.roads):
            v0 = road.lateral(x0, y0)
            w = road.lateral(x0 + dx, y0 + dy) - v0
            knots = [0.0, road.half_width, -road.half_width]
            if self.verges and self.verges[i] != (FLAT_VERGE, FLAT_VERGE):
                ku, _ = self._verge_knots(i)
                knots += [float(u) for u in ku[1:-1]]
            with np.errstate(divide="ignore", invalid="ignore"):
                r = (np.asarray(knots)[None] - v0) / w[:, None]
            out.append(np.where(np.isfinite(r) & (r > 0), r, np.nan))
        return np.concatenate(out, axis=1) if out else np.zeros((len(dx), 0))

    def on_road(self, x, y) -> np.ndarray:
        """Whether scene-frame points lie on some road's asphalt."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        out = np.zeros(x.shape, bool)
        for road in self.roads:
            out |= np.abs(road.lateral(x, y)) <= road.half_width
        return out

    def roughness(self, x, y) -> np.ndarray:
        """Vertical scatter (metres, 1 sigma) of the returns at scene-frame points."""
        off = self.verge_roughness if self.verges else KERB_ROUGHNESS
        return np.where(self.on_road(x, y), ASPHALT_ROUGHNESS, off)

    def attitude(self, x: float, y: float, yaw: float, wheelbase: float = 2.6, track: float = 1.6):
        """Height under a vehicle's origin (rear axle), and its pitch and roll (radians, nuScenes'
        ego convention: pitch > 0 nose down, roll > 0 left side up) from the ground under its
        front axle and its left and right wheels."""
        c, s = np.cos(yaw), np.sin(yaw)
        mid = np.array([x + c * wheelbase / 2, y + s * wheelbase / 2])
        px = np.array([x, x + c * wheelbase, mid[0] - s * track / 2, mid[0] + s * track / 2])
        py = np.array([y, y + s * wheelbase, mid[1] + c * track / 2, mid[1] - c * track / 2])
        h, _, _ = self.height(px, py)
        pitch = -np.arctan((h[1] - h[0]) / wheelbase)
        roll = np.arctan((h[2] - h[3]) / track)
        return float(h[0]), float(pitch), float(roll)


def _edges(structures) -> list[Road]:
    """Roads read off a scene's kerbs and guard rails: sidewalks and guard rails parallel to
    an axis mark its edges (the nearest on each side bounds the asphalt)."""
    found: dict[str, dict] = {}
    for st in structures:
        if st.kind not in ("sidewalk", "guardrail"):
            continue
        yaw = float(st.yaw) % np.pi
        if min(yaw, np.pi - yaw) < 1e-3:
            axis, lat = "x", float(st.center[1])
        elif abs(yaw - np.pi / 2) < 1e-3:
            axis, lat = "y", float(st.center[0])
        else:
            continue
        edge = abs(lat) - float(st.size[0]) / 2
        if edge < 1.0:
            continue
        entry = found.setdefault(axis, {"edge": np.inf, "urban": False})
        entry["edge"] = min(entry["edge"], edge)
        entry["urban"] |= st.kind == "sidewalk"
    return [Road(axis, 0.0, e["edge"], "urban" if e["urban"] else "rural") for axis, e in sorted(found.items())]


def scene_terrain(spec, rng: np.random.Generator) -> Terrain:
    """The terrain of a scene whose builder set none: its roads (``spec.roads``, else read off
    its kerbs and guard rails, else one rural road along x), crown, grade and verges drawn
    from ``rng``."""
    roads = tuple(spec.roads) if getattr(spec, "roads", None) else tuple(_edges(spec.structures))
    if not roads:
        roads = (Road(verge="rural"),)
    crown = float(rng.uniform(*CROWN))
    grade = float(rng.uniform(*GRADE))
    wavelength = float(rng.uniform(*GRADE_WAVELENGTH))
    phase = float(rng.uniform(0, 2 * np.pi))
    cross = float(rng.uniform(-CROSS_GRADE, CROSS_GRADE))
    rural = any(r.verge == "rural" for r in roads)
    verges = tuple((Verge.draw(rng), Verge.draw(rng)) if r.verge == "rural" else (FLAT_VERGE, FLAT_VERGE)
                   for r in roads) if rural else ()
    rough = float(rng.uniform(*VERGE_ROUGHNESS))
    return Terrain(roads, crown, grade, wavelength, phase, cross, verges, rough)


@dataclass
class GroundView:
    """A terrain as the ray caster sees it: in the level LiDAR frame of one sweep (origin at
    the sensor, axes the scene's turned by ``yaw``), heights relative to the sensor."""

    terrain: Terrain
    origin: np.ndarray  # (3,) the sensor in the scene frame
    yaw: float
    _rot: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        self._rot = np.array([[c, -s], [s, c]])

    def to_scene(self, x, y):
        (c, ms), (s, _) = self._rot
        return self.origin[0] + x * c + y * ms, self.origin[1] + x * s + y * c

    def height(self, x, y, grad: bool = True):
        """(z, dz/dx, dz/dy) of the ground at level-frame (x, y) ((z, None, None) unless ``grad``)."""
        gx_, gy_ = self.to_scene(x, y)
        h, gx, gy = self.terrain.height(gx_, gy_, grad)
        if not grad:
            return h - self.origin[2], None, None
        (c, _), (s, _) = self._rot
        return h - self.origin[2], gx * c + gy * s, -gx * s + gy * c

    def kinks(self, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
        """(N, K) ranges along level-frame horizontal unit directions where the ground bends."""
        (c, ms), (s, _) = self._rot
        return self.terrain.kinks(self.origin[0], self.origin[1], ux * c + uy * ms, ux * s + uy * c)

    def roughness(self, x, y) -> np.ndarray:
        return self.terrain.roughness(*self.to_scene(x, y))
