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
with what the sensor sees, not with beams × azimuth × boxes.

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

    @classmethod
    def preset(cls, name: str, **overrides) -> "LidarConfig":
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
               "mount_roll_deg": 0.0, "no_return_records": False, "intensity_model": "v1", "ego_body": False}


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
                 "intensity_model": "calibrated", "ego_body": True},
    # KITTI (HDL-64E): 64 beams from -24.8 to +2 degrees, about 2,083 firings per turn, 120 m,
    # 1.73 m up, x forward. KITTI stores reflectance 0-1; our .pcd.bin holds it x 255.
    "kitti": {"beams": 64, "elevations_deg": _HDL64_ELEVATIONS, "fov_up_deg": 2.0, "fov_down_deg": -24.8,
              "azimuth_steps": 2083, "max_range": 120.0, "mount_height": 1.73, "mount_yaw": 0.0,
              "azimuth_jitter_deg": 0.04, "intensity_model": "calibrated"},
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


def box_rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """(3, 3) R_z(yaw) R_y(-pitch) R_x(roll): a box whose length axis rises by ``pitch`` and
    whose left side rises by ``roll``, turned to ``yaw``."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@dataclass
class Sweep:
    """One sweep's returns in the LiDAR frame."""

    points: np.ndarray  # (P, 5) float32: x, y, z, intensity 0-255, ring index
    hit_box: np.ndarray  # (P,) int: index into the BoxSet, -1 ground, -2 weather particle, -3 no return,
    # -4 the ego's own body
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
        ground_rough = None
        if ground is None:
            depth = self.t_ground.copy()
            cos_inc = np.abs(self.dz).copy()  # ground normal is +z
        else:
            depth, cos_inc, ground_rough = self._ground_hits(ground)
        hit = np.full((B, A), -1, np.int64)
        hit[~np.isfinite(depth)] = -3  # no return
        if self.body is not None:
            self._cast_body(depth, hit, cos_inc)
        n = len(boxes.center)
        box_rays = np.zeros(n, np.int64)
        stamp = np.full(B * A, -1, np.int64)
        limit = cfg.max_range
        for k in range(n):
            rot = boxes.rotation(k) if (boxes.pitch[k] or boxes.roll[k]) else None
            block = self._footprint(boxes.center[k], boxes.size[k], boxes.yaw[k], limit, rot)
            if block is None:
                continue
            rows, cols = block
            ix = np.ix_(rows, cols)
            t, cosk = self._slab(ix, boxes.center[k], boxes.size[k], boxes.yaw[k], rot=rot)
            valid = np.isfinite(t)
            if not valid.any():
                continue
            # The unoccluded footprint of an object made of parts is the union of its parts'
            # rays: count only rays no earlier part of the same group has claimed.
            flat = (rows[:, None] * A + cols[None, :])[valid]
            g = boxes.group[k]
            box_rays[k] = int((stamp[flat] != g).sum())
            stamp[flat] = g
            if boxes.porosity[k] > 0:
                # Foliage: each ray passes through with the box's porosity and goes on to what
                # lies behind (it still counts in the box's footprint above).
                t = np.where(rng.random(t.shape) < boxes.porosity[k], np.inf, t)
            closer = t < depth[ix]
            if not closer.any():
                continue
            depth[ix] = np.where(closer, t, depth[ix])
            hit[ix] = np.where(closer, k, hit[ix])
            cos_inc[ix] = np.where(closer, cosk, cos_inc[ix])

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
        dfin = np.where(np.isfinite(depth), depth, limit)
        if cfg.intensity_model == "v1":
            # Intensity: reflectivity x incidence (Lambertian, retroreflectors barely care) x extinction.
            inten = 255.0 * refl * lamb * np.exp(-2 * alpha * dfin) * (1 - 0.5 * np.clip(dfin / limit, 0, 1) ** 2)
        else:
            fade = np.exp(-2 * alpha * dfin) * (1 - 0.5 * np.clip(dfin / limit, 0, 1) ** 2)
            # Calibrated (Velodyne's convention): diffuse surfaces 0-100, saturating with the
            # returned strength; retro-reflectors 101-255, bright at any range (the real tail).
            diffuse = 100.0 * (1 - np.exp(-refl * lamb * fade / DIFFUSE_KNEE))
            retro = 101.0 + 154.0 * cos_inc ** 0.2 * np.exp(-2 * alpha * dfin) * (1 - 0.3 * np.clip(dfin / limit, 0, 1) ** 2)
            inten = np.where(refl > RETRO, retro, diffuse)
        if spur_rate > 0:
            particle = {"rain": 0.04, "snow": 0.25, "fog": 0.08}.get(weather.kind, 0.05)
            inten = np.where(spur, 255.0 * particle * rng.random((B, A)), inten)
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

    def _cast_body(self, depth, hit, cos_inc) -> None:
        """The ego's own body (mount-level frame, so it tilts with the ego): nearer than any
        ground or box hit on the rays that meet it (hit -4)."""
        rows = np.flatnonzero(self.elevation < self.pad_el + 0.05)  # it lies below the sensor
        if len(rows) == 0:
            return
        ix = np.ix_(rows, np.arange(self.config.azimuth_steps))
        for k in range(len(self.body.center)):
            t, cosk = self._slab(ix, self.body.center[k], self.body.size[k], self.body.yaw[k], dirs=self.mount_dirs)
            closer = t < depth[ix]
            depth[ix] = np.where(closer, t, depth[ix])
            hit[ix] = np.where(closer, -4, hit[ix])
            cos_inc[ix] = np.where(closer, cosk, cos_inc[ix])

    def _ground_hits(self, ground):
        """Depth, |cos incidence| and range roughness of each ray's first crossing with the
        height field ``ground`` (inf: none within range).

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

    def _footprint(self, c, size, yaw, limit, rot=None):
        """Rows (beams) and columns (azimuth steps) whose rays can meet this box, or None. A
        pitched or rolled box (``rot``) is bounded by its yaw box grown by the tilt."""
        if rot is not None:
            # Half extents of the tilted box along the heading, across it and up.
            turned = np.abs(np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0],
                                      [0.0, 0.0, 1.0]]) @ rot)
            along, across, up = turned @ (np.asarray(size, np.float64)[[1, 0, 2]] / 2)
            size = (2 * across, 2 * along, 2 * up)
        hw, hl = size[0] / 2, size[1] / 2
        cy, sy = np.cos(yaw), np.sin(yaw)
        # Nearest horizontal distance from the sensor to the box footprint (in the box frame).
        ox, oy = -c[0] * cy - c[1] * sy, c[0] * sy - c[1] * cy
        qx, qy = max(abs(ox) - hl, 0.0), max(abs(oy) - hw, 0.0)
        d_min = np.hypot(qx, qy)
        if d_min > limit:
            return None
        corners_x = c[0] + np.array([hl, hl, -hl, -hl]) * cy - np.array([hw, -hw, -hw, hw]) * sy
        corners_y = c[1] + np.array([hl, hl, -hl, -hl]) * sy + np.array([hw, -hw, -hw, hw]) * cy
        d_max = float(np.hypot(corners_x, corners_y).max())
        if d_min <= 1e-6:
            cols = np.arange(self.config.azimuth_steps)  # the sensor stands inside the footprint
        else:
            a_c = np.arctan2(c[1], c[0])
            da = (np.arctan2(corners_y, corners_x) - a_c + np.pi) % (2 * np.pi) - np.pi
            lo = int(np.ceil((a_c + da.min()) / self.az_step)) - self.pad_cols
            hi = int(np.floor((a_c + da.max()) / self.az_step)) + self.pad_cols
            if hi < lo:
                return None
            if hi - lo + 1 >= self.config.azimuth_steps:
                cols = np.arange(self.config.azimuth_steps)
            else:
                cols = np.arange(lo, hi + 1) % self.config.azimuth_steps
        z_lo, z_hi = c[2] - size[2] / 2, c[2] + size[2] / 2
        d_near = max(d_min, 1e-3)
        e_hi = np.arctan2(z_hi, d_near if z_hi > 0 else d_max)
        e_lo = np.arctan2(z_lo, d_max if z_lo > 0 else d_near)
        rows = np.flatnonzero((self.elevation >= e_lo - self.pad_el - 1e-9) & (self.elevation <= e_hi + self.pad_el + 1e-9))
        if len(rows) == 0:
            return None
        return rows, cols

    def _slab(self, ix, c, size, yaw, rot=None, dirs=None):
        """Entry distance (inf = miss) and |cos incidence| of the rays in ``ix`` on one box
        (``rot``: its full box-to-frame rotation when pitched or rolled; ``dirs``: the ray
        directions to use, default the level frame's)."""
        dx, dy, dz = ((self.dx, self.dy, self.dz) if dirs is None else dirs)
        dx, dy, dz = dx[ix], dy[ix], dz[ix]
        if rot is None:
            cy, sy = np.cos(yaw), np.sin(yaw)
            # Ray directions and the origin in the box frame.
            lx = dx * cy + dy * sy
            ly = -dx * sy + dy * cy
            ox, oy, oz = -c[0] * cy - c[1] * sy, c[0] * sy - c[1] * cy, -c[2]
            comps = (lx, ly, dz)
        else:
            comps = tuple(rot[0, i] * dx + rot[1, i] * dy + rot[2, i] * dz for i in range(3))
            ox, oy, oz = -(rot.T @ np.asarray(c, np.float64))
        half = size[1] / 2, size[0] / 2, size[2] / 2
        t_near = np.full(comps[0].shape, -np.inf)
        t_far = np.full(comps[0].shape, np.inf)
        face = np.zeros(comps[0].shape, np.int8)
        for axis, (d, o, h) in enumerate(zip(comps, (ox, oy, oz), half)):
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                inv = 1.0 / d
                t1 = (-h - o) * inv
                t2 = (h - o) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            # Rays parallel to this slab: inside it (any t) or never.
            par = d == 0
            if par.any():
                inside = abs(o) <= h
                lo = np.where(par, -np.inf if inside else np.inf, lo)
                hi = np.where(par, np.inf if inside else -np.inf, hi)
            better = lo > t_near
            face = np.where(better, axis, face)
            t_near = np.maximum(t_near, lo)
            t_far = np.minimum(t_far, hi)
        ok = (t_near <= t_far) & (t_near > 1e-6)
        t = np.where(ok, t_near, np.inf)
        cos_inc = np.abs(np.choose(face, comps))
        return t, cos_inc
