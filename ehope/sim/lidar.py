"""A spinning multi-beam LiDAR, ray-cast against the ground and oriented boxes.

Every ray of one sweep (``beams`` × ``azimuth_steps``) is cast from the sensor origin; the
nearest of (ground, the ego's own roof, every box) wins, so occlusion is physical: a box
fully in the shadow of another receives no ray and therefore no point. Porous boxes
(foliage) let each ray through with their porosity, to what lies behind.

The cast works in the *level* LiDAR frame: the sensor's frame turned by its yaw only, with
gravity along -z. The ground is the plane ``z = -mount_height`` (a flat world) or a height
field (``cast(ground=...)``, ``ehope.sim.terrain``). A mount pitch / roll tilts the beams
inside that frame, and so does the ego's own pitch and roll on a slope (``cast(tilt=...)``);
the returns are written in the tilted sensor frame, the mount tilt goes into
``calibrated_sensor`` (``LidarConfig.lidar_to_ego``) and the ego's into ``ego_pose``, so the
devkit's transforms make the world level again, as on a real car. Boxes are tested with
the slab method on the sub-grid of rays their angular footprint covers, so the cost grows
with what the sensor sees, not with beams × azimuth × boxes; all boxes of a sweep are
tested in one vectorised pass and resolved as if cast one after another.

Weather (docs/conventions.md §3) acts on the returns: extinction (range and intensity loss), random
drop-outs, and spurious near-range returns from drops / flakes / fog that replace the
true return of their ray (so they also hide what lay behind).

Sensors (``SENSOR_PRESETS``, ``LidarConfig.preset``): ``v1`` is the world-1 sensor (a
regular grid, no tilt, only returns written, intensity ``255 × reflectivity × incidence``);
``nuscenes`` resembles LIDAR_TOP (HDL-32E): 1,084 firings per turn with a per-firing
azimuth jitter, the measured mount tilt, a record for every ray (a lost one at the origin
with intensity 0, as the real files hold them) and Velodyne-style calibrated intensity
(diffuse surfaces 0–100, retro-reflectors 101–255); ``kitti`` resembles KITTI's HDL-64E.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ehope.errors import ConfigError

INTENSITY_MODELS = ("v1", "calibrated")
NO_RETURN_RANGE = 0.01  # metres: where a lost ray's record lies, along its ray (azimuth kept)
JITTER_CLIP = 0.75  # a firing's azimuth jitter is clipped to this fraction of the step
RETRO = 0.9  # reflectivity above which a surface is retro-reflective (sign sheeting)
# Mixed edge returns: a beam a few centimetres wide that straddles an object's edge gets light
# from the edge and from what lies behind it, and the receiver reports a range in between.
EDGE_JUMP = 0.5  # metres: a depth step to the next firing of the same beam that makes an edge
MIXED = -5  # hit code of a mixed edge return: between two surfaces, no object's own hit
DIFFUSE_KNEE = 0.4  # calibrated intensity: returned strength at which a diffuse return reaches 63 of 100
INTENSITY_NOISE = 0.12  # calibrated intensity: relative noise (1 sigma)


@dataclass(frozen=True)
class LidarConfig:
    """Sensor model. The defaults are the ``v1`` sensor (a 32-beam, 10 Hz spinner on a
    regular grid); ``LidarConfig.preset`` gives the named sensors of ``SENSOR_PRESETS``."""

    beams: int = 32
    azimuth_steps: int = 1000
    frequency_hz: float = 10.0
    max_range: float = 80.0  # metres; returns beyond are lost
    min_range: float = 1.0  # metres; closer returns are dropped (the ego body, blooming)
    fov_up_deg: float = 10.67
    fov_down_deg: float = -30.67
    mount_x: float = 0.94  # sensor position in the ego frame (metres); ego origin = rear axle on the ground
    mount_y: float = 0.0
    mount_height: float = 1.84
    mount_yaw: float = -np.pi / 2  # x of the LiDAR frame points to the ego's right, as in nuScenes
    range_noise: float = 0.02  # metres (1 sigma)
    dropout: float = 0.01  # base probability that a return is lost
    # World-2 sensor realism; the defaults keep the v1 sensor exactly (``V1_DEFAULTS``).
    name: str = "v1"  # the preset this sensor came from
    elevations_deg: tuple[float, ...] | None = None  # explicit beam elevations, bottom first (else linspace fov)
    azimuth_jitter_deg: float = 0.0  # 1 sigma per firing, drawn per sweep (encoder / timing jitter)
    mount_pitch_deg: float = 0.0  # the sensor's up axis leans towards the ego's front (+x) by this
    mount_roll_deg: float = 0.0  # ... and towards the ego's left (+y) by this
    no_return_records: bool = False  # write a record for every ray, a lost one at the origin (intensity 0)
    intensity_model: str = "v1"  # "v1" (255 x reflectivity x incidence) or "calibrated" (Velodyne 0-100 / 101-255)
    ego_body: bool = False  # cast the ego's own roof (``EGO_ROOF``): the low beams' records near the sensor
    edge_mixing: float = 0.0  # probability that a ray at a depth edge returns a range between the two surfaces

    @classmethod
    def preset(cls, name: str, **overrides) -> LidarConfig:
        """The named sensor of ``SENSOR_PRESETS``, with ``overrides`` (e.g. ``beams=64``)
        replacing its fields. Overriding ``beams`` of a preset with explicit elevations
        spreads the new beams evenly over its field of view."""
        if name not in SENSOR_PRESETS:
            raise ConfigError(f"unknown LiDAR sensor {name!r}; choose one of {', '.join(SENSOR_PRESETS)}")
        fields = dict(SENSOR_PRESETS[name], name=name)
        if "beams" in overrides and overrides["beams"] != fields.get("beams", cls.beams):
            fields["elevations_deg"] = None
        fields.update(overrides)
        return cls(**fields)

    def __post_init__(self) -> None:
        if self.beams < 1 or self.azimuth_steps < 8:
            raise ConfigError(f"LidarConfig: need beams >= 1 and azimuth_steps >= 8, got {self.beams}, {self.azimuth_steps}")
        if not (self.max_range > self.min_range > 0):
            raise ConfigError(f"LidarConfig: need max_range > min_range > 0, got {self.max_range}, {self.min_range}")
        if not (self.fov_down_deg < self.fov_up_deg):
            raise ConfigError("LidarConfig: fov_down_deg must be below fov_up_deg")
        if self.frequency_hz <= 0:
            raise ConfigError("LidarConfig: frequency_hz must be positive")
        if self.elevations_deg is not None:
            object.__setattr__(self, "elevations_deg", tuple(float(e) for e in self.elevations_deg))
            if len(self.elevations_deg) != self.beams:
                raise ConfigError(f"LidarConfig: {len(self.elevations_deg)} elevations_deg for {self.beams} beams")
        if self.intensity_model not in INTENSITY_MODELS:
            raise ConfigError(f"LidarConfig: intensity_model must be one of {', '.join(INTENSITY_MODELS)}, "
                              f"got {self.intensity_model!r}")
        if not (0.0 <= self.edge_mixing <= 1.0):
            raise ConfigError(f"LidarConfig: edge_mixing must be a probability in [0, 1], got {self.edge_mixing}")
        if not (0.0 <= self.azimuth_jitter_deg <= JITTER_CLIP * 360.0 / self.azimuth_steps):
            raise ConfigError(f"LidarConfig: azimuth_jitter_deg must be in [0, {JITTER_CLIP} x the azimuth step]")

    @property
    def num_rays(self) -> int:
        return self.beams * self.azimuth_steps

    def elevations(self) -> np.ndarray:
        """(beams,) elevation angles in radians, bottom beam first (ring index 0)."""
        if self.elevations_deg is not None:
            return np.deg2rad(np.asarray(self.elevations_deg, np.float64))
        if self.beams == 1:
            return np.array([np.deg2rad(0.5 * (self.fov_up_deg + self.fov_down_deg))])
        return np.deg2rad(np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams))

    def azimuths(self) -> np.ndarray:
        """(azimuth_steps,) azimuths in radians in [0, 2 pi), counter-clockwise from LiDAR +x."""
        return np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)

    def tilt(self) -> np.ndarray:
        """(3, 3) rotation of the mount's pitch and roll in the ego frame: R_y(pitch) R_x(-roll),
        so the sensor's up axis leans towards +x by the pitch and towards +y by the roll."""
        p, r = np.deg2rad(self.mount_pitch_deg), np.deg2rad(self.mount_roll_deg)
        ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
        rx = np.array([[1, 0, 0], [0, np.cos(r), np.sin(r)], [0, -np.sin(r), np.cos(r)]])
        return ry @ rx

    def yaw_rotation(self) -> np.ndarray:
        c, s = np.cos(self.mount_yaw), np.sin(self.mount_yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def tilt_in_level_frame(self) -> np.ndarray:
        """(3, 3) sensor frame → level LiDAR frame (the ego frame turned by the mount yaw)."""
        rz = self.yaw_rotation()
        return rz.T @ self.tilt() @ rz

    def lidar_to_ego(self) -> np.ndarray:
        c, s = np.cos(self.mount_yaw), np.sin(self.mount_yaw)
        t = np.eye(4)
        t[:2, :2] = [[c, -s], [s, c]]
        if self.mount_pitch_deg or self.mount_roll_deg:
            t[:3, :3] = self.tilt() @ self.yaw_rotation()
        t[:3, 3] = [self.mount_x, self.mount_y, self.mount_height]
        return t


# The world-1 values of the fields added for world 2: a sensor holding all of them is v1's,
# and its records (manifest, calibration token) leave them out, as world 1 wrote them.
V1_DEFAULTS = {"name": "v1", "elevations_deg": None, "azimuth_jitter_deg": 0.0, "mount_pitch_deg": 0.0,
               "mount_roll_deg": 0.0, "no_return_records": False, "intensity_model": "v1", "ego_body": False,
               "edge_mixing": 0.0}


def lidar_settings(lidar: LidarConfig) -> dict:
    """The sensor's fields as JSON-ready settings; a world-2 field at its v1 value is left out."""
    out = {}
    for key, value in asdict(lidar).items():
        if key in V1_DEFAULTS and value == V1_DEFAULTS[key]:
            continue
        out[key] = list(value) if isinstance(value, tuple) else value
    return out


# HDL-64E (KITTI): an upper block of 32 lasers at 1/3 degree and a lower block of 32 at about 1/2.
_HDL64_ELEVATIONS = tuple(np.round(np.concatenate([np.linspace(-24.8, -8.83, 32), np.linspace(-8.33, 2.0, 32)]), 4))

# Named sensors: field overrides of ``LidarConfig`` (the v1 sensor is the dataclass defaults).
SENSOR_PRESETS: dict[str, dict] = {
    "v1": {},
    # nuScenes LIDAR_TOP (HDL-32E): the real sweep's 1,084 firings per turn (spacing std about
    # 0.17 degrees from a per-firing jitter of 0.13, clipped), 100 m, mounted 1.84 m up with the
    # calibrated pitch and roll of v1.0-mini; every ray has a record (docs/simulator.md).
    "nuscenes": {"azimuth_steps": 1084, "max_range": 100.0, "azimuth_jitter_deg": 0.13,
                 "mount_pitch_deg": 1.39, "mount_roll_deg": -0.34, "no_return_records": True,
                 "intensity_model": "calibrated", "ego_body": True, "edge_mixing": 0.3},
    # KITTI (HDL-64E): 64 beams from -24.8 to +2 degrees, about 2,083 firings per turn, 120 m,
    # 1.73 m up, x forward. KITTI stores reflectance 0-1; our .pcd.bin holds it x 255.
    "kitti": {"beams": 64, "elevations_deg": _HDL64_ELEVATIONS, "fov_up_deg": 2.0, "fov_down_deg": -24.8,
              "azimuth_steps": 2083, "max_range": 120.0, "mount_height": 1.73, "mount_yaw": 0.0,
              "azimuth_jitter_deg": 0.04, "intensity_model": "calibrated", "edge_mixing": 0.2},
}
SENSORS = tuple(SENSOR_PRESETS)


@dataclass(frozen=True)
class Weather:
    """Adverse-weather model for one frame. ``kind`` in clear / rain / fog / snow."""

    kind: str = "clear"
    intensity: float = 0.0  # 0 (none) .. 1 (severe)

    def extinction(self) -> float:
        """Two-way extinction coefficient (1/m): survival of a return at range r is exp(-2 a r)."""
        base = {"clear": 0.0, "rain": 0.008, "snow": 0.014, "fog": 0.03}[self.kind]
        return base * self.intensity

    def spurious_rate(self) -> float:
        """Probability that a ray returns from a near-range particle instead of its target."""
        base = {"clear": 0.0, "rain": 0.02, "snow": 0.06, "fog": 0.04}[self.kind]
        return base * self.intensity

    def extra_dropout(self) -> float:
        base = {"clear": 0.0, "rain": 0.05, "snow": 0.08, "fog": 0.06}[self.kind]
        return base * self.intensity

    def noise_level(self) -> float:
        """A scalar sensor-noise level in [0, 1] recorded in the side table for this frame."""
        if self.kind == "clear":
            return 0.02
        lost = 1.0 - np.exp(-2 * self.extinction() * 30.0)  # share lost at a typical 30 m
        return float(np.clip(0.02 + lost + self.spurious_rate() * 4 + self.extra_dropout(), 0.0, 1.0))


@dataclass
class BoxSet:
    """Oriented boxes in the LiDAR frame to cast against."""

    center: np.ndarray  # (N, 3)
    size: np.ndarray  # (N, 3) w, l, h
    yaw: np.ndarray  # (N,)
    reflectivity: np.ndarray  # (N,) in [0, 1]; > 0.9 = retroreflective
    roughness: np.ndarray = field(default=None)  # (N,) extra range noise (m), e.g. vegetation
    group: np.ndarray = field(default=None)  # (N,) int; consecutive boxes of one group are parts of one object
    porosity: np.ndarray = field(default=None)  # (N,) probability that a ray passes through (foliage); 0 = solid
    pitch: np.ndarray = field(default=None)  # (N,) radians: the box's length axis rises by this (a slab on a grade)
    roll: np.ndarray = field(default=None)  # (N,) radians: its width axis' left side rises by this

    def __post_init__(self) -> None:
        n = len(self.center)
        if self.roughness is None:
            self.roughness = np.zeros(n)
        if self.group is None:
            self.group = np.arange(n)
        for name in ("porosity", "pitch", "roll"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(n))

    def rotation(self, k: int) -> np.ndarray:
        """(3, 3) box-to-frame rotation of box ``k``: R_z(yaw) R_y(-pitch) R_x(roll)."""
        return box_rotation(self.yaw[k], self.pitch[k], self.roll[k])


def box_rotation(yaw, pitch=0.0, roll=0.0) -> np.ndarray:
    """(..., 3, 3) R_z(yaw) R_y(-pitch) R_x(roll): a box whose length axis rises by ``pitch`` and
    whose left side rises by ``roll``, turned to ``yaw``; arrays of angles give a stack."""
    yaw, pitch, roll = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (yaw, pitch, roll)))
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    z, o = np.zeros(yaw.shape), np.ones(yaw.shape)
    shape = yaw.shape + (3, 3)
    rz = np.stack([cy, -sy, z, sy, cy, z, z, z, o], -1).reshape(shape)
    ry = np.stack([cp, z, -sp, z, o, z, sp, z, cp], -1).reshape(shape)
    rx = np.stack([o, z, z, z, cr, -sr, z, sr, cr], -1).reshape(shape)
    return rz @ ry @ rx


@dataclass
class Sweep:
    """One sweep's returns in the LiDAR frame."""

    points: np.ndarray  # (P, 5) float32: x, y, z, intensity 0-255, ring index
    hit_box: np.ndarray  # (P,) int: index into the BoxSet, -1 ground, -2 weather particle, -3 no return,
    # -4 the ego's own body, -5 a mixed edge return (``MIXED``)
    box_points: np.ndarray  # (N,) int: returned points per box
    box_rays: np.ndarray  # (N,) int: rays that would hit the box were nothing in front (its unoccluded
    # footprint); for parts of a group, only the rays no earlier part claimed (sum = the union)
    box_nearest: np.ndarray  # (N,) int: rays on which the box is the nearest surface (before drop-outs)


# The ego's own body (``LidarConfig.ego_body``): the cabin roof under a roof-mounted sensor,
# ``EGO_ROOF`` (w, l) centred under it, its top ``EGO_ROOF_DROP`` below the sensor, down to
# the belt line. The low beams end on it within about 1 m of the sensor, as in the real files
# (docs/simulator.md, "The sensor"); hood and trunk are left out, so few body returns lie
# beyond 1 m, where the loader would keep them.
EGO_ROOF = (1.6, 1.6)  # metres
EGO_ROOF_DROP = 0.42  # metres from the sensor down to the roof
EGO_BELT = 1.0  # metres above the ground: the roof box's bottom
EGO_BODY_REFLECTIVITY = 0.05  # painted metal, seen from above at a steep angle: dim, not black
# Ground hits on a height field (``cast(ground=...)``): the terrain is sampled along each
# firing's azimuth at ``GROUND_SAMPLES`` horizontal ranges spaced geometrically from
# ``GROUND_R0`` and where it bends; the first sample above a ray brackets its hit, refined
# by ``GROUND_NEWTON`` Newton steps.
GROUND_SAMPLES = 48
GROUND_R0 = 0.5
GROUND_NEWTON = 2
_PHI_CLIP = 50.0


class RayCaster:
    """Casts one sweep of a ``LidarConfig`` sensor; the ray grid is built once (per sweep
    when the firings jitter in azimuth or the ego tilts)."""

    def __init__(self, config: LidarConfig):
        self.config = config
        self.elevation = config.elevations()
        self.azimuth = config.azimuths()
        self.az_step = 2 * np.pi / config.azimuth_steps
        self.tilted = bool(config.mount_pitch_deg or config.mount_roll_deg)
        self.level = config.tilt_in_level_frame()
        self._set_grid(self.azimuth)
        self.pad_el, self.pad_cols = self._pads(self.level if self.tilted else None, self.azimuth)
        self._pads0 = (self.pad_el, self.pad_cols)
        self.body = self._ego_body() if config.ego_body else None

    def _pads(self, m, azimuth):
        """Footprint slack: a tilted beam's level-frame elevation strays from its nominal one by
        up to the tilt, its azimuth by what the grid shows; a jittered firing by half a step."""
        pad_el = float(np.arccos(np.clip(m[2, 2], -1.0, 1.0))) if m is not None else 0.0
        pad_cols = 0
        if m is not None or self.config.azimuth_jitter_deg > 0:
            stray = (np.arctan2(self.dy, self.dx) - azimuth[None] + np.pi) % (2 * np.pi) - np.pi
            pad_cols = int(np.ceil(np.abs(stray).max() / self.az_step + JITTER_CLIP)) + 1
        return pad_el, pad_cols

    def _ego_body(self) -> BoxSet:
        """The roof box (``EGO_ROOF``) in the mount-level frame (the ego frame turned by the
        mount yaw, origin at the sensor)."""
        cfg = self.config
        top = cfg.mount_height - EGO_ROOF_DROP
        centre = np.array([[0.0, 0.0, 0.5 * (EGO_BELT + top) - cfg.mount_height]])
        return BoxSet(center=centre, size=np.array([[EGO_ROOF[0], EGO_ROOF[1], top - EGO_BELT]]),
                      yaw=np.array([-cfg.mount_yaw]), reflectivity=np.array([EGO_BODY_REFLECTIVITY]))

    def _set_grid(self, azimuth: np.ndarray, tilt: np.ndarray | None = None) -> None:
        """The rays' unit directions for firings at ``azimuth`` (A,): ``sx, sy, sz`` in the
        sensor frame (the returns are written in it), ``dx, dy, dz`` in the level frame (the
        cast), each (B, A), and the ground hit distance ``t_ground`` (flat world). ``tilt``
        (3, 3): the ego's own pitch and roll in the mount-level frame (the ego on a slope);
        ``mount_dirs`` are then the directions before it (the ego body's frame)."""
        ce, se = np.cos(self.elevation)[:, None], np.sin(self.elevation)[:, None]
        self.sx = (ce * np.cos(azimuth)[None]).astype(np.float64)
        self.sy = (ce * np.sin(azimuth)[None]).astype(np.float64)
        self.sz = np.broadcast_to(se, self.sx.shape).copy()
        self.grid_azimuth = azimuth

        def turn(m):
            return (m[0, 0] * self.sx + m[0, 1] * self.sy + m[0, 2] * self.sz,
                    m[1, 0] * self.sx + m[1, 1] * self.sy + m[1, 2] * self.sz,
                    m[2, 0] * self.sx + m[2, 1] * self.sy + m[2, 2] * self.sz)

        if self.tilted:
            self.dx, self.dy, self.dz = turn(self.level)
        else:
            self.dx, self.dy, self.dz = self.sx, self.sy, self.sz
        self.mount_dirs = (self.dx, self.dy, self.dz)
        if tilt is not None:
            self.dx, self.dy, self.dz = turn(tilt @ self.level if self.tilted else tilt)
        with np.errstate(divide="ignore"):
            self.t_ground = np.where(self.dz < -1e-9, -self.config.mount_height / self.dz, np.inf)

    def cast(self, boxes: BoxSet, rng: np.random.Generator, weather: Weather = Weather(),
             ground_reflectivity=None, ground=None, tilt: np.ndarray | None = None) -> Sweep:
        """Cast all rays; ``ground_reflectivity(x, y)`` optionally paints the ground (lane marks).

        ``ground``: a height field in the level frame (``ehope.sim.terrain.GroundView``:
        ``height(x, y) -> (z, dz/dx, dz/dy)`` relative to the sensor, ``roughness(x, y)``);
        None: the flat ground ``mount_height`` below. ``tilt``: the ego's pitch and roll
        (3, 3, mount-level → level frame), None: level."""
        cfg = self.config
        azimuth = self.azimuth
        if cfg.azimuth_jitter_deg > 0:  # this sweep's firing azimuths
            clip = JITTER_CLIP * self.az_step
            jitter = np.clip(rng.standard_normal(cfg.azimuth_steps) * np.deg2rad(cfg.azimuth_jitter_deg), -clip, clip)
            azimuth = self.azimuth + jitter
            self._set_grid(azimuth, tilt)
        elif tilt is not None or self.grid_azimuth is not self.azimuth or self.mount_dirs[0] is not self.dx:
            self._set_grid(azimuth, tilt)
        if tilt is not None:
            self.pad_el, self.pad_cols = self._pads(tilt @ self.level if self.tilted else tilt, azimuth)
        else:
            self.pad_el, self.pad_cols = self._pads0
        B, A = self.dx.shape
        # The ego's body, then the boxes, nearest first among themselves (``near``: inf where
        # none); the ground comes first in the order, so where one of them is no nearer than
        # the ground, the ground's hit stays.
        near, label, near_cos = np.full((B, A), np.inf), np.full((B, A), -1, np.int64), np.zeros((B, A))
        if self.body is not None:
            self._cast_body(near, label, near_cos)
        n = len(boxes.center)
        box_rays = self._cast_boxes(boxes, rng, near, label, near_cos)
        ground_rough = None
        if ground is None:
            depth = self.t_ground.copy()
            cos_inc = np.abs(self.dz).copy()  # ground normal is +z
        else:
            depth, cos_inc, ground_rough = self._ground_hits(ground, near)
        hit = np.full((B, A), -1, np.int64)
        hit[~np.isfinite(depth)] = -3  # no return
        won = near < depth
        depth[won], hit[won], cos_inc[won] = near[won], label[won], near_cos[won]
        limit = cfg.max_range

        hits = hit.ravel()
        nearest = np.bincount(hits[hits >= 0], minlength=n)[:n] if n else np.zeros(0, np.int64)
        # Reflectivity per ray, then the returns that survive.
        ray_ring = np.broadcast_to(np.arange(B)[:, None], (B, A))
        refl = np.full((B, A), 0.1)
        rough = np.zeros((B, A))
        is_box = hit >= 0
        refl[is_box] = boxes.reflectivity[hit[is_box]]
        rough[is_box] = boxes.roughness[hit[is_box]]
        if ground_reflectivity is not None:
            g = hit == -1
            tg = depth[g]
            refl[g] = ground_reflectivity(self.dx[g] * tg, self.dy[g] * tg)
        if ground_rough is not None:
            g = hit == -1
            rough[g] = ground_rough[g]
        on_body = hit == -4
        if self.body is not None:
            refl[on_body] = EGO_BODY_REFLECTIVITY

        # Wet asphalt reflects the pulse away (fewer, darker ground returns); snow cover is bright.
        if weather.kind in ("rain", "snow") and weather.intensity > 0:
            g = hit == -1
            factor = 1 - 0.5 * weather.intensity if weather.kind == "rain" else 1 + 2.0 * weather.intensity
            refl[g] = np.clip(refl[g] * factor, 0.0, 0.9)
        alpha = weather.extinction()
        keep = (hit != -3) & (depth <= limit) & (depth >= cfg.min_range)
        if self.body is not None:
            keep |= on_body  # the ego's body returns however near: the real files hold them
        survive = np.exp(-2 * alpha * depth) if alpha > 0 else 1.0
        lamb = np.where(refl > RETRO, 0.85 + 0.15 * cos_inc, 0.25 + 0.75 * cos_inc)
        # A return is lost when the pulse is scattered on the way (extinction), at random
        # (drop-outs), or when a dark surface far away returns too little light.
        strength = refl * lamb
        p_keep = (1 - cfg.dropout - weather.extra_dropout()) * survive * np.clip(
            strength / (0.04 * np.clip(depth / limit, 0, 1) ** 2 + 1e-9), 0.0, 1.0)
        u = rng.random((B, A))
        keep &= u < p_keep
        # Spurious particle returns replace the ray's true return (and hide what was behind).
        spur_rate = weather.spurious_rate()
        spur = np.zeros((B, A), bool)
        if spur_rate > 0:
            spur = rng.random((B, A)) < spur_rate
            spur_range = cfg.min_range + rng.exponential(3.0, (B, A))
            spur &= spur_range < np.where(np.isfinite(depth), depth, np.inf)
            depth = np.where(spur, spur_range, depth)
            hit = np.where(spur, -2, hit)
            keep |= spur

        noise = rng.standard_normal((B, A)) * (cfg.range_noise + rough)
        r = depth + noise
        mixed = np.zeros((B, A), bool)
        if cfg.edge_mixing > 0:
            # Where the next firing of the same beam (either side) lies EDGE_JUMP or more behind,
            # the beam straddles an edge: with probability edge_mixing the return is a blend,
            # somewhere between the two surfaces, and it belongs to neither.
            far = np.maximum(np.roll(depth, 1, axis=1), np.roll(depth, -1, axis=1))
            far = np.where(np.isfinite(far) & (far <= limit), far, -np.inf)  # the surface behind is in range
            edge = keep & ~spur & (hit >= -1) & np.isfinite(depth) & (far > depth + EDGE_JUMP)
            w = rng.random((B, A))
            mixed = edge & (rng.random((B, A)) < cfg.edge_mixing)
            r[mixed] += w[mixed] * (far[mixed] - depth[mixed])
            hit = np.where(mixed, MIXED, hit)
        dfin = np.where(np.isfinite(depth), depth, limit)
        if cfg.intensity_model == "v1":
            # Intensity: reflectivity x incidence (Lambertian, retroreflectors barely care) x extinction.
            inten = 255.0 * refl * lamb * np.exp(-2 * alpha * dfin) * (1 - 0.5 * np.clip(dfin / limit, 0, 1) ** 2)
        else:
            fade = np.exp(-2 * alpha * dfin) * (1 - 0.5 * np.clip(dfin / limit, 0, 1) ** 2)
            # Calibrated (Velodyne's convention): diffuse surfaces 0-100, saturating with the
            # returned strength; retro-reflectors 101-255, bright at any range (the real tail).
            inten = 100.0 * (1 - np.exp(-refl * lamb * fade / DIFFUSE_KNEE))
            retro = refl > RETRO
            c, d = cos_inc[retro], dfin[retro]
            inten[retro] = 101.0 + 154.0 * c ** 0.2 * np.exp(-2 * alpha * d) * (1 - 0.3 * np.clip(d / limit, 0, 1) ** 2)
        if spur_rate > 0:
            particle = {"rain": 0.04, "snow": 0.25, "fog": 0.08}.get(weather.kind, 0.05)
            inten = np.where(spur, 255.0 * particle * rng.random((B, A)), inten)
        if cfg.edge_mixing > 0:
            inten = np.where(mixed, 0.5 * inten, inten)  # half the beam's light came back from each surface
        jitter_i = rng.standard_normal((B, A))
        if cfg.intensity_model == "v1":
            inten = np.clip(np.rint(inten + jitter_i * 1.5), 0, 255)
        else:
            inten = np.clip(np.rint(inten * (1 + INTENSITY_NOISE * jitter_i)), 0, 255)
        if cfg.no_return_records:
            # Every ray has a record, as in the real files: a lost one at the origin (along
            # its ray, so its firing's azimuth is kept), intensity 0, no hit.
            lost = ~keep
            r = np.where(lost, NO_RETURN_RANGE, r)
            inten = np.where(lost, 0.0, inten)
            hit = np.where(lost, -3, hit)
            keep = np.ones_like(keep)

        sel = np.flatnonzero(keep.ravel())
        rr = r.ravel()[sel]
        pts = np.empty((len(sel), 5), np.float32)
        pts[:, 0] = self.sx.ravel()[sel] * rr
        pts[:, 1] = self.sy.ravel()[sel] * rr
        pts[:, 2] = self.sz.ravel()[sel] * rr
        pts[:, 3] = inten.ravel()[sel]
        pts[:, 4] = ray_ring.ravel()[sel]
        hit_sel = hit.ravel()[sel]
        counts = np.bincount(hit_sel[hit_sel >= 0], minlength=n)[:n] if n else np.zeros(0, np.int64)
        return Sweep(points=pts, hit_box=hit_sel, box_points=counts.astype(np.int64), box_rays=box_rays,
                     box_nearest=nearest.astype(np.int64))

    def _cast_boxes(self, boxes: BoxSet, rng: np.random.Generator, depth, hit, cos_inc) -> np.ndarray:
        """Cast ``boxes`` over the current hits (``depth``, ``hit``, ``cos_inc``, (B, A), in
        place); returns each box's unoccluded footprint in rays (``Sweep.box_rays``).

        Every box at once: the (box, ray) pairs of all footprints, box after box, then one
        slab test over them all; the nearest hit of each ray wins as if the boxes were cast
        one by one (a strictly closer hit replaces the current one, so ties keep the
        earlier box)."""
        n = len(boxes.center)
        ray, per_box = self._footprints(boxes, self.config.max_range)
        met, t, cosk = self._slab_pairs(ray, per_box, *_box_frames(boxes))
        box = np.repeat(np.arange(n), per_box)[met]
        box_rays = _footprint_rays(box, ray[met], np.asarray(boxes.group).astype(np.int64), n)
        # Foliage: each ray passes through with the box's porosity and goes on to what lies
        # behind (it still counts in the box's footprint above). A porous box that meets a ray
        # draws one number per ray of its footprint, box after box, row after row.
        draws = (boxes.porosity > 0) & (np.bincount(box, minlength=n)[:n] > 0)
        if draws.any():
            drawn = np.where(draws, per_box, 0)
            u = rng.random(int(drawn.sum()))
            at = np.flatnonzero(draws[box])
            k = box[at]
            first_pair, first_draw = np.cumsum(per_box) - per_box, np.cumsum(drawn) - drawn
            through = np.zeros(len(met), bool)
            through[at] = u[first_draw[k] + met[at] - first_pair[k]] < boxes.porosity[k]
            met, t, cosk, box = met[~through], t[~through], cosk[~through], box[~through]
        self._nearest(ray[met], t, cosk, box, depth, hit, cos_inc)
        return box_rays

    def _cast_body(self, depth, hit, cos_inc) -> None:
        """The ego's own body (mount-level frame, so it tilts with the ego): nearer than any
        ground or box hit on the rays that meet it (hit -4)."""
        A = self.config.azimuth_steps
        rows = np.flatnonzero(self.elevation < self.pad_el + 0.05)  # it lies below the sensor
        if len(rows) == 0:
            return
        k = len(self.body.center)
        ray = np.tile((rows[:, None] * A + np.arange(A)[None]).ravel(), k)
        met, t, cosk = self._slab_pairs(ray, np.full(k, len(rows) * A), *_box_frames(self.body), dirs=self.mount_dirs)
        self._nearest(ray[met], t, cosk, np.full(len(met), -4), depth, hit, cos_inc)

    @staticmethod
    def _nearest(ray, t, cosk, label, depth, hit, cos_inc) -> None:
        """Write hits (on ray ``ray``, at distance ``t``, |cos incidence| ``cosk``, ``label``
        into ``hit``), in place: per ray the first hit (in the given order) at the least
        distance, where strictly nearer than ``depth``."""
        d, h, c = depth.reshape(-1), hit.reshape(-1), cos_inc.reshape(-1)
        closer = np.flatnonzero(t < d[ray])
        ray, t = ray[closer], t[closer]
        best = np.full(len(d), np.inf)
        np.minimum.at(best, ray, t)
        ties = np.flatnonzero(t == best[ray])
        first = np.full(len(d), len(closer))
        np.minimum.at(first, ray[ties], ties)
        won = np.flatnonzero(first < len(closer))
        p = first[won]
        d[won], h[won], c[won] = t[p], label[closer[p]], cosk[closer[p]]

    def _ground_hits(self, ground, nearer=None):
        """Depth, |cos incidence| and range roughness of each ray's first crossing with the
        height field ``ground`` (inf: none within range, or a hit in ``nearer`` (B, A) is
        nearer than the ground can be there).

        Per firing column the ground is sampled along the column's azimuth at geometric
        ranges and where its cross-sections bend (``ground.kinks``), so the sampled profile is
        the ground up to its gentle curvature. The ground's elevation slope phi_j = z_j / r_j,
        kept as a running maximum (the horizon: what a nearer rise hides stays hidden), is
        first above a ray's slope dz / |d_h| at the sample that brackets its hit; the ray
        meets the sampled profile there, refined by Newton steps on the ray's own vertical
        gap G(r) = r dz / |d_h| - z(r), kept within the bracket widened by one sample each way
        (the rays of a tilted column stray a little from its azimuth)."""
        cfg = self.config
        r_max = 1.02 * cfg.max_range + GROUND_R0
        grid = GROUND_R0 * (r_max / GROUND_R0) ** np.linspace(0, 1, GROUND_SAMPLES)
        dx, dy, dz = self.dx, self.dy, self.dz
        B, A = dx.shape
        hn = np.maximum(np.hypot(dx, dy), 1e-12)
        ux, uy = dx / hn, dy / hn
        slope = dz / hn
        cx, cy = ux[B // 2], uy[B // 2]
        kinks = np.clip(np.nan_to_num(ground.kinks(cx, cy), nan=r_max), GROUND_R0, r_max)
        r_s = np.sort(np.concatenate([np.broadcast_to(grid, (A, len(grid))), kinks], axis=1), axis=1)
        J = r_s.shape[1]
        gz = ground.height(cx[:, None] * r_s, cy[:, None] * r_s, grad=False)[0]  # (A, J)
        phi = np.maximum.accumulate(np.clip(gz / r_s, -_PHI_CLIP, _PHI_CLIP), axis=1)
        off = (2 * _PHI_CLIP + 1) * np.arange(A)
        q = np.clip(slope, -_PHI_CLIP, _PHI_CLIP) + off[None]
        j = np.searchsorted((phi + off[:, None]).ravel(), q.ravel(), side="left").reshape(B, A) - J * np.arange(A)[None]
        found = j < J
        jf = j[found]
        jj, col = np.clip(jf, 1, J - 1), np.broadcast_to(np.arange(A)[None], (B, A))[found]
        k = slope[found]
        r_lo, r_hi = r_s[col, jj - 1], r_s[col, jj]
        g_lo, g_hi = r_lo * k - gz[col, jj - 1], r_hi * k - gz[col, jj]
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.clip(np.where(g_lo - g_hi > 0, g_lo / (g_lo - g_hi), 1.0), 0.0, 1.0)
        r = np.where(jf == 0, r_s[col, 0], r_lo + frac * (r_hi - r_lo))
        lo = np.where(jf > 1, r_s[col, np.maximum(jj - 2, 0)], 0.0)
        hi = r_s[col, np.minimum(jj + 1, J - 1)]
        if nearer is not None:
            # Where a hit lies before the bracket's near end, the ground's own hit is not needed.
            needed = ~(nearer[found] < lo / hn[found])
            r, lo, hi, k = r[needed], lo[needed], hi[needed], k[needed]
            found[found] = needed
        fx, fy = ux[found], uy[found]
        for _ in range(GROUND_NEWTON):
            z, gx, gy = ground.height(fx * r, fy * r)
            gap = r * k - z
            dgap = k - (gx * fx + gy * fy)
            ok = np.abs(dgap) > 1e-6
            r = np.clip(r - np.where(ok, gap / np.where(ok, dgap, 1.0), 0.0), lo, hi)
        depth = np.full((B, A), np.inf)
        depth[found] = r / hn[found]
        norm = np.sqrt(gx * gx + gy * gy + 1.0)
        cos_inc = np.abs(dz).copy()
        cos_inc[found] = np.abs(-dx[found] * gx - dy[found] * gy + dz[found]) / norm
        rough = np.zeros((B, A))
        rough[found] = ground.roughness(fx * r, fy * r) / np.maximum(cos_inc[found], 0.25)
        return depth, cos_inc, rough

    def _footprints(self, boxes: BoxSet, limit: float) -> tuple[np.ndarray, np.ndarray]:
        """The (box, ray) pairs a slab test needs: per box the rows (beams) and columns (azimuth
        steps) whose rays can meet it, box after box, row-major within one (ray = row × A +
        column). A pitched or rolled box is bounded by its yaw box grown by the tilt."""
        A = self.config.azimuth_steps
        c = np.asarray(boxes.center, np.float64).reshape(-1, 3)
        size = np.asarray(boxes.size, np.float64).reshape(-1, 3)
        yaw = np.asarray(boxes.yaw, np.float64)
        tilted = (boxes.pitch != 0) | (boxes.roll != 0)
        if tilted.any():
            # Half extents of the tilted boxes along the heading, across it and up.
            cw, sw = np.cos(yaw[tilted]), np.sin(yaw[tilted])
            z, o = np.zeros(len(cw)), np.ones(len(cw))
            unturn = np.stack([cw, sw, z, -sw, cw, z, z, z, o], -1).reshape(-1, 3, 3)
            turned = np.abs(unturn @ box_rotation(yaw[tilted], boxes.pitch[tilted], boxes.roll[tilted]))
            along, across, up = (turned @ (size[tilted][:, [1, 0, 2], None] / 2))[..., 0].T
            size = size.copy()
            size[tilted] = np.stack([2 * across, 2 * along, 2 * up], -1)
        hw, hl = size[:, 0] / 2, size[:, 1] / 2
        cy, sy = np.cos(yaw), np.sin(yaw)
        # Nearest horizontal distance from the sensor to the box footprint (in the box frame).
        ox, oy = -c[:, 0] * cy - c[:, 1] * sy, c[:, 0] * sy - c[:, 1] * cy
        d_min = np.hypot(np.maximum(np.abs(ox) - hl, 0.0), np.maximum(np.abs(oy) - hw, 0.0))
        corner_l = hl[:, None] * np.array([1.0, 1.0, -1.0, -1.0])
        corner_w = hw[:, None] * np.array([1.0, -1.0, -1.0, 1.0])
        corners_x = c[:, :1] + corner_l * cy[:, None] - corner_w * sy[:, None]
        corners_y = c[:, 1:2] + corner_l * sy[:, None] + corner_w * cy[:, None]
        d_max = np.hypot(corners_x, corners_y).max(axis=1, initial=-np.inf)
        around = d_min <= 1e-6  # the sensor stands inside the footprint: every column
        a_c = np.arctan2(c[:, 1], c[:, 0])
        da = (np.arctan2(corners_y, corners_x) - a_c[:, None] + np.pi) % (2 * np.pi) - np.pi
        with np.errstate(invalid="ignore"):
            lo = np.ceil((a_c + da.min(axis=1, initial=np.inf)) / self.az_step).astype(np.int64) - self.pad_cols
            hi = np.floor((a_c + da.max(axis=1, initial=-np.inf)) / self.az_step).astype(np.int64) + self.pad_cols
        full = around | (hi - lo + 1 >= A)
        first = np.where(full, 0, lo)
        cols = np.where(full, A, hi - lo + 1)
        z_lo, z_hi = c[:, 2] - size[:, 2] / 2, c[:, 2] + size[:, 2] / 2
        d_near = np.maximum(d_min, 1e-3)
        e_hi = np.arctan2(z_hi, np.where(z_hi > 0, d_near, d_max))
        e_lo = np.arctan2(z_lo, np.where(z_lo > 0, d_max, d_near))
        rows = ((self.elevation[None] >= (e_lo - self.pad_el - 1e-9)[:, None])
                & (self.elevation[None] <= (e_hi + self.pad_el + 1e-9)[:, None]))
        seen = ~(d_min > limit) & (around | (hi >= lo))
        rows &= seen[:, None]
        # Expand: one entry per (box, row), then one pair per column of the entry.
        e_box, e_row = np.nonzero(rows)
        per_entry = cols[e_box]
        entry = np.repeat(np.arange(len(e_box)), per_entry)
        col = np.arange(len(entry)) - np.repeat(np.cumsum(per_entry) - per_entry, per_entry)
        col = (first[e_box][entry] + col) % A
        return e_row[entry] * A + col, rows.sum(axis=1) * cols

    def _slab_pairs(self, ray, per_box, rot, origin, half, dirs=None):
        """The slab method on (box, ray) pairs: ``ray`` (flat ray indices), the first
        ``per_box[0]`` of them on box 0, the next on box 1, ... (boxes as ``_box_frames``
        gives them). Returns the pairs whose ray meets its box (indices into ``ray``), their
        entry distances and |cos incidence|. ``dirs``: the ray directions to use, default the
        level frame's."""
        n_pairs = len(ray)
        dx, dy, dz = (d.reshape(-1)[ray] for d in ((self.dx, self.dy, self.dz) if dirs is None else dirs))

        def each(v):  # a per-box value on each of its pairs
            return np.repeat(v, per_box)

        # Ray directions in the box frame: the box axes (rot's columns) against the rays; a
        # level box's height axis is the frame's, so its rays' components take two terms.
        comps = [each(rot[:, 0, i]) * dx + each(rot[:, 1, i]) * dy for i in range(2)] + [dz]
        level = (rot[:, 2, :2] == 0).all(axis=1) & (rot[:, :2, 2] == 0).all(axis=1) & (rot[:, 2, 2] == 1)
        if not level.all():
            p = np.flatnonzero(each(~level))
            b = np.repeat(np.flatnonzero(~level), per_box[~level])
            px, py, pz = dx[p], dy[p], dz[p]
            for i in range(3):
                comps[i][p] = rot[b, 0, i] * px + rot[b, 1, i] * py + rot[b, 2, i] * pz
        lo_face, hi_face, inside = -half - origin, half - origin, np.abs(origin) <= half
        for axis, d in enumerate(comps):
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                inv = 1.0 / d
                t1, t2 = each(lo_face[:, axis]), each(hi_face[:, axis])
                t1 *= inv
                t2 *= inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2, out=t2)
            # Rays parallel to this slab: inside it (any t) or never.
            par = d == 0
            if par.any():
                par = np.flatnonzero(par)
                ins = each(inside[:, axis])[par]
                lo[par] = np.where(ins, -np.inf, np.inf)
                hi[par] = np.where(ins, np.inf, -np.inf)
            if axis == 0:
                t_near, t_far, face = lo, hi, np.zeros(n_pairs, np.int8)
                continue
            better = lo > t_near  # the entry face: the last slab entered
            face = better.astype(np.int8) if axis == 1 else face + better * (axis - face)
            np.maximum(t_near, lo, out=t_near)
            np.minimum(t_far, hi, out=t_far)
        met = np.flatnonzero((t_near <= t_far) & (t_near > 1e-6) & (t_near != np.inf))
        cos_inc = np.abs(np.stack([c[met] for c in comps])[face[met], np.arange(len(met))])
        return met, t_near[met], cos_inc

    def _footprint(self, c, size, yaw, limit):
        """Rows and columns whose rays can meet one level box, or None (``_footprints``)."""
        ray, _ = self._footprints(BoxSet(np.array([c], np.float64), np.array([size], np.float64),
                                         np.array([yaw], np.float64), np.zeros(1)), limit)
        if len(ray) == 0:
            return None
        A = self.config.azimuth_steps
        rows = np.unique(ray // A)
        return rows, ray[:len(ray) // len(rows)] % A

    def _slab(self, ix, c, size, yaw):
        """Entry distance (inf = miss) and |cos incidence| of the rays ``np.ix_(rows, cols)``
        on one level box (``_slab_pairs``)."""
        ray = (ix[0] * self.config.azimuth_steps + ix[1]).ravel()
        box = BoxSet(np.array([c], np.float64), np.array([size], np.float64), np.array([yaw], np.float64), np.zeros(1))
        met, t_met, cos_met = self._slab_pairs(ray, np.array([len(ray)]), *_box_frames(box))
        t, cos_inc = np.full(len(ray), np.inf), np.zeros(len(ray))
        t[met], cos_inc[met] = t_met, cos_met
        shape = np.broadcast_shapes(ix[0].shape, ix[1].shape)
        return t.reshape(shape), cos_inc.reshape(shape)


def _footprint_rays(box, ray, group, n) -> np.ndarray:
    """(n,) rays each box meets (its unoccluded footprint), from the hits (``box``, ``ray``)
    in box order. The footprint of an object made of parts is the union of its parts' rays:
    a part counts only the rays on which the last earlier box that met them belongs to
    another group."""
    order = np.argsort(ray.astype(np.uint16) if len(ray) and ray.max() < 2 ** 16 else ray, kind="stable")
    r, b = ray[order], box[order]
    g = group[b]
    before = np.empty_like(g)
    before[:1] = -1  # nothing met the ray before
    before[1:] = np.where(r[1:] == r[:-1], g[:-1], -1)
    return np.bincount(b[g != before], minlength=n)[:n].astype(np.int64)


def _box_frames(boxes: BoxSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per box: (N, 3, 3) box-to-frame rotation (R_z(yaw), or ``box_rotation`` when pitched or
    rolled), (N, 3) the sensor origin in the box frame, (N, 3) half extents along the box's
    length, width and height axes."""
    c = np.asarray(boxes.center, np.float64).reshape(-1, 3)
    size = np.asarray(boxes.size, np.float64).reshape(-1, 3)
    yaw = np.asarray(boxes.yaw, np.float64)
    cy, sy = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros(len(yaw)), np.ones(len(yaw))
    rot = np.stack([cy, -sy, z, sy, cy, z, z, z, o], -1).reshape(-1, 3, 3)
    origin = np.stack([-c[:, 0] * cy - c[:, 1] * sy, c[:, 0] * sy - c[:, 1] * cy, -c[:, 2]], -1)
    tilted = np.flatnonzero((boxes.pitch != 0) | (boxes.roll != 0))
    if len(tilted):
        rot[tilted] = box_rotation(yaw[tilted], boxes.pitch[tilted], boxes.roll[tilted])
        origin[tilted] = -(np.swapaxes(rot[tilted], 1, 2) @ c[tilted, :, None])[..., 0]
    half = np.stack([size[:, 1] / 2, size[:, 0] / 2, size[:, 2] / 2], -1)
    return rot, origin, half
