"""Render scenes to a nuScenes-schema dataroot (docs/conventions.md §2): ``generate_dataset``.

Layout written at ``out``::

    v1.0-ehope/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,
                sample_annotation,sample_data,scene,sensor,visibility}.json, splits.json
    samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin   float32 x 5, LiDAR frame
    maps/<token>.png                                           map placeholder
    splits.json                                                custom splits (copy)
    side_table.json                                            ehope.data.side_table
    .ehope_sim/                                                run manifest + per-scene parts

Every file is written atomically. A run writes each scene's point clouds, then that
scene's table rows to ``.ehope_sim/scenes/<name>.json`` (its completion marker); the
tables are assembled from those parts at the end. An interrupted run started again with
the same arguments skips the finished scenes. Existing output is never replaced without
``force``, and ``force`` deletes only the files an earlier simulator run wrote (known from
its manifest), never a folder's other contents.

Labels are written as nuScenes annotates (world ``WORLD_VERSION``): an instance keeps one
box size over its track, its geometry grown by ``annotation_margin`` on every face and
further where one of its own returns would still fall outside, so every return of the
object lies in its box; ``num_lidar_pts`` counts all the sweep's points inside the box (the
devkit's ``points_in_box``), 0 for an object no ray of the sweep returned from. Visibility
and the side table's per-object points stay ray hits on the object itself.
"""
from __future__ import annotations

import hashlib
import json
import zlib
import struct
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ehope.data.side_table import Rule, SceneSide, SideTable, occlusion_intervals, write_side_table
from ehope.errors import ConfigError, DataError
from ehope.geometry import quaternion_to_rotation, yaw_to_quaternion
from ehope.io import OutputExistsError, atomic_write_bytes, atomic_write_json, check_writable, read_json
from ehope.sim.lidar import V1_DEFAULTS, BoxSet, LidarConfig, RayCaster, Weather, lidar_settings
from ehope.sim.scenarios import (
    EXTRA_SCENARIOS, FIGURE6_FRAMES, LONGTAIL_SCENARIOS, SUITE_FRAMES, Scenario, build_scene, scene_frames,
    train_scenario,
)
from ehope.sim.shapes import CATEGORY_SPECS, agent_parts
from ehope.sim.terrain import GroundView, Terrain, scene_terrain
from ehope.sim.world import STRUCTURE_SPECS, SceneSpec

VERSION = "v1.0-ehope"
# The world a dataset was rendered in, recorded in its manifest as "world". World 2: boxes
# enclose their object's points and num_lidar_pts counts the sweep's points inside the box,
# as nuScenes does. A manifest without the key is world 1 (boxes flush on the surfaces,
# num_lidar_pts = ray hits); this version neither resumes nor extends one. World 3: the
# ground is a height field (``ehope.sim.terrain``) that agents, structures and the ego stand
# on, the ego's body is cast, foliage is porous ("terrain" in the manifest), and agents have
# shape (``ehope.sim.shapes``).
WORLD_VERSION = 3
TERRAIN_STREAM = 3_000_017  # the terrain's random stream, apart from the scene's own
# Structures that follow the ground (pitched and rolled with its slope, sunk a little into it
# so a slab spanning a changing grade shows no gap); the others stand upright, those on the
# ground sunk to the lowest terrain under their footprint.
GROUND_FOLLOWING = ("sidewalk", "wall", "guardrail", "fence")
GROUND_SINK = 0.1  # metres
ANNOTATION_MARGIN_SIGMAS = 3.0  # box slack per face, in units of the sensor's range noise
CHANNEL = "LIDAR_TOP"
ANNOTATION_RANGE = 80.0  # metres from the ego within which agents are annotated
CAST_RANGE_MARGIN = 15.0
SUITES = ("train", "longtail")

DETECTION_OF = {
    "movable_object.barrier": "barrier", "vehicle.bicycle": "bicycle", "vehicle.bus.rigid": "bus",
    "vehicle.car": "car", "vehicle.construction": "construction_vehicle", "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone", "vehicle.trailer": "trailer", "vehicle.truck": "truck",
}
CATEGORY_DESCRIPTIONS = {
    "vehicle.car": "Passenger car.", "vehicle.emergency.police": "Police vehicle.",
    "vehicle.emergency.ambulance": "Ambulance.", "vehicle.truck": "Truck or tractor unit.",
    "vehicle.bus.rigid": "Rigid bus.", "vehicle.trailer": "Trailer hitched to a truck.",
    "vehicle.construction": "Construction vehicle.", "human.pedestrian.adult": "Adult pedestrian.",
    "human.pedestrian.child": "Child pedestrian.", "human.pedestrian.construction_worker": "Construction worker.",
    "human.pedestrian.police_officer": "Police officer.", "vehicle.motorcycle": "Motorcycle.",
    "vehicle.bicycle": "Bicycle.", "movable_object.trafficcone": "Traffic cone.",
    "movable_object.barrier": "Temporary barrier.",
}
ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")
VISIBILITY = (("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%"))
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")
BASE_TIMESTAMP = 1_700_000_000_000_000  # microseconds; scenes are spaced one hour apart


def token(*parts) -> str:
    """A deterministic 32-hex token from its parts (same inputs, same token)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


@dataclass(frozen=True)
class ScenePlan:
    """One scene of a suite: its index and name, split, scenario, and the frames it renders."""

    index: int
    name: str
    split: str
    scenario: Scenario
    frames: int


def plan_suite(suite: str, scenes: int | None, seed: int, scenarios=None,
               frames: int = SUITE_FRAMES) -> list[ScenePlan]:
    """Which scenes a suite holds, with their scenario and split (deterministic in ``seed``).

    ``scenarios`` (long-tail suite only) picks scripted scenarios by name; scene names
    keep the scenario's index in the full suite, so a subset renders the same scenes. The
    names may include ``EXTRA_SCENARIOS`` (indices from 50 on), which only a pick renders.
    ``frames``: the suite's scene length; a long-tail scenario with a length of its own
    renders ``scene_frames(scenario, frames)``, every other scene ``frames``.
    """
    if scenarios is not None and suite != "longtail":
        raise ConfigError("--scenario (scenarios=) picks long-tail scenarios; it needs --suite longtail")
    if scenarios is not None and scenes is not None:
        raise ConfigError(f"give --scenes (scenes=) or --scenario (scenarios=), not both: --scenes {scenes} "
                          f"with {len(scenarios)} --scenario name(s)")
    if suite == "longtail":
        named = LONGTAIL_SCENARIOS + EXTRA_SCENARIOS
        index = {sc.name: i for i, sc in enumerate(named)}
        if scenarios is not None:
            scenarios = list(scenarios)
            if not scenarios:
                raise ConfigError("--scenario (scenarios=): no scenario names given")
            repeated = sorted({n for n in scenarios if scenarios.count(n) > 1})
            if repeated:
                raise ConfigError(f"--scenario given more than once for {', '.join(repeated)}; "
                                  "name each scenario once (a scene is rendered once)")
            unknown = [n for n in scenarios if n not in index]
            if unknown:
                raise ConfigError(f"unknown long-tail scenario(s) {', '.join(unknown)}; "
                                  f"see ehope.sim.LONGTAIL_SCENARIOS and ehope.sim.scenarios.EXTRA_SCENARIOS")
            picked = [index[n] for n in scenarios]
        else:
            picked = list(range(len(LONGTAIL_SCENARIOS) if scenes is None else scenes))
        return [ScenePlan(i, f"longtail-{i:04d}", "longtail", named[i], scene_frames(named[i], frames))
                for i in picked]
    if suite == "train":
        n = 60 if scenes is None else scenes
        n_val = 0 if n < 2 else max(1, n // 5)
        plans = []
        for i in range(n):
            # Other seeds than the long-tail suite: the stream is keyed by suite name.
            rng = np.random.default_rng([seed, 7_000_001, i])
            split = "synth_val" if (n_val and i % 5 == 4 and sum(p.split == "synth_val" for p in plans) < n_val) else "synth_train"
            plans.append(ScenePlan(i, f"synth-{i:04d}", split, train_scenario(i, rng), int(frames)))
        # Small suites: make sure the val split is not empty.
        if n_val and not any(p.split == "synth_val" for p in plans):
            p = plans[-1]
            plans[-1] = ScenePlan(p.index, p.name, "synth_val", p.scenario, p.frames)
        return plans
    raise ConfigError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")


# ----------------------------------------------------------------------------------------
# Rendering one scene
# ----------------------------------------------------------------------------------------

def _ground_paint(spec: SceneSpec, lidar_pose):
    """Ground reflectivity with lane markings, as a function of LiDAR-frame (x, y)."""
    marks = spec.lane_marks
    if not marks:
        return None
    px, py, pyaw = lidar_pose
    c, s = np.cos(pyaw), np.sin(pyaw)

    def paint(x, y):
        gx = px + x * c - y * s
        gy = py + x * s + y * c
        refl = np.full(x.shape, 0.09)
        for axis, offset, dashed in marks:
            across, along = (gy, gx) if axis == "x" else (gx, gy)
            on = np.abs(across - offset) < 0.08
            if dashed:
                on &= np.mod(along, 9.0) < 3.0
            refl = np.where(on, 0.55, refl)
        return refl

    return paint


def default_terrain(lidar: LidarConfig) -> bool:
    """Whether a data set has the world-3 scenery (terrain, porous foliage) unless told:
    every sensor but v1's (whose data sets, the demo's and the shipped weights', stay flat)."""
    return lidar.name != "v1"


def agent_ground(spec: SceneSpec) -> np.ndarray:
    """(agents, T) height of the terrain under each agent's centre per frame (0: flat world).
    An agent's box centre stands ``AgentTrack.z`` above it, in the cast and in its labels."""
    if spec.terrain is None or not spec.agents:
        return np.zeros((len(spec.agents), spec.frames))
    return np.stack([spec.terrain.height(a.xy[:, 0], a.xy[:, 1])[0] for a in spec.agents])


def ego_attitude(terrain: Terrain, x: float, y: float, yaw: float) -> tuple[float, np.ndarray]:
    """The ego on the terrain: the height under its origin and its ego-to-scene rotation
    (3, 3) R_z(yaw) R_y(pitch) R_x(roll), pitch and roll from the ground under its wheels."""
    z, pitch, roll = terrain.attitude(x, y, yaw)
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    c, s = np.cos(yaw), np.sin(yaw)
    return z, np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ ry @ rx


def _rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (w, x, y, z), w >= 0."""
    w = np.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _structures_on_terrain(spec: SceneSpec):
    """The structures' centres, sizes, pitches and rolls standing on the scene's terrain."""
    st = spec.structures
    center = np.array([x.center for x in st], np.float64).reshape(len(st), 3)
    size = np.array([x.size for x in st], np.float64).reshape(len(st), 3)
    yaw = np.array([x.yaw for x in st], np.float64).reshape(len(st))
    follow = np.array([x.kind in GROUND_FOLLOWING for x in st], bool).reshape(len(st))
    if not len(st):
        return center, size, np.zeros(0), np.zeros(0)
    h, gx, gy = spec.terrain.height(center[:, 0], center[:, 1])
    c, s = np.cos(yaw), np.sin(yaw)
    pitch = np.where(follow, np.arctan(gx * c + gy * s), 0.0)
    roll = np.where(follow, np.arctan(-gx * s + gy * c), 0.0)
    # Upright structures on the ground reach down to the lowest terrain under their footprint.
    hl, hw = size[:, 1:2] / 2, size[:, 0:1] / 2
    cx = center[:, :1] + np.array([1, 1, -1, -1]) * hl * c[:, None] - np.array([1, -1, -1, 1]) * hw * s[:, None]
    cy = center[:, 1:2] + np.array([1, 1, -1, -1]) * hl * s[:, None] + np.array([1, -1, -1, 1]) * hw * c[:, None]
    low = spec.terrain.height(cx, cy, grad=False)[0].min(axis=1)
    grounded = ~follow & (center[:, 2] - size[:, 2] / 2 < 0.05)
    sink = np.where(follow, GROUND_SINK, np.where(grounded, np.maximum(h - low, 0.0) + 0.02, 0.0))
    center[:, 2] += h - sink / 2
    size[:, 2] += sink
    return center, size, pitch, roll


def render_scene(spec: SceneSpec, lidar: LidarConfig, caster: RayCaster, rng: np.random.Generator,
                 porous: bool = False):
    """Yield, per frame: (points (P, 5) float32, agent indices annotated, per-agent ray hits
    (returned points whose ray hit one of the agent's parts), visibility levels,
    per-structure-name point counts, noise level, per-point agent index (P,) (-1: not an agent)).

    ``spec.terrain`` (None: the flat world) is the ground everything stands on: agents' box
    centres ``AgentTrack.z`` above it (``agent_ground``), structures on it, the ego on it
    tilted with its slope (``ego_attitude``; the cast then runs in the tilted sensor frame).
    ``porous``: foliage lets rays through (``STRUCTURE_SPECS`` porosity)."""
    agents = spec.agents
    terrain = spec.terrain
    n_agents = len(agents)
    # Part boxes (shapes) of every agent, in its own frame (``ehope.sim.shapes.agent_parts``).
    shapes = [agent_parts(a, spec.frames, spec.dt) for a in agents]
    owner = np.concatenate([np.full(len(p.size), i, np.int64) for i, p in enumerate(shapes)]) if shapes \
        else np.zeros(0, np.int64)
    p_size = np.concatenate([p.size for p in shapes]).reshape(len(owner), 3) if shapes else np.zeros((0, 3))
    p_refl = np.concatenate([p.reflectivity for p in shapes]) if shapes else np.zeros(0)
    p_bottom = np.array([a.z - a.size[2] / 2 for a in agents])[owner] if shapes else np.zeros(0)
    animated = any(len(p.center) > 1 for p in shapes)
    rigid_offset = np.concatenate([p.at(0) for p in shapes]).reshape(len(owner), 3) if shapes else np.zeros((0, 3))
    st = spec.structures
    if terrain is None:
        s_center = np.array([x.center for x in st]).reshape(len(st), 3)
        s_size = np.array([x.size for x in st]).reshape(len(st), 3)
        s_pitch = s_roll = None
    else:
        s_center, s_size, s_pitch, s_roll = _structures_on_terrain(spec)
        ground_of = agent_ground(spec)
    s_poro = np.array([STRUCTURE_SPECS[x.kind][2] if porous else 0.0 for x in st]).reshape(len(st))
    s_yaw = np.array([x.yaw for x in st]).reshape(len(st))
    s_refl = np.array([STRUCTURE_SPECS[x.kind][0] for x in st]).reshape(len(st))
    s_rough = np.array([STRUCTURE_SPECS[x.kind][1] for x in st]).reshape(len(st))
    named = {x.name: i for i, x in enumerate(st) if x.name}
    s_radius = 0.5 * np.hypot(s_size[:, 0], s_size[:, 1])
    mx, my, h, myaw = lidar.mount_x, lidar.mount_y, lidar.mount_height, lidar.mount_yaw
    reach = lidar.max_range + CAST_RANGE_MARGIN
    rz_mount = lidar.yaw_rotation()
    for f in range(spec.frames):
        ex, ey = spec.ego_xy[f]
        eyaw = spec.ego_yaw[f]
        ce, se = np.cos(eyaw), np.sin(eyaw)
        lx, ly = ex + mx * ce - my * se, ey + mx * se + my * ce
        lyaw = eyaw + myaw
        ground = tilt = None
        if terrain is not None:
            # The sensor on the tilted ego; the cast's level frame is the scene's turned by lyaw.
            ez, r_ego = ego_attitude(terrain, ex, ey, eyaw)
            sensor = np.array([ex, ey, ez]) + r_ego @ np.array([mx, my, h])
            lx, ly, lz = sensor
            r_flat = np.array([[ce, -se, 0.0], [se, ce, 0.0], [0.0, 0.0, 1.0]])
            tilt = rz_mount.T @ (r_flat.T @ r_ego) @ rz_mount
            ground = GroundView(terrain, sensor, lyaw)
        cl, sl = np.cos(lyaw), np.sin(lyaw)
        # Agents near the ego, in the LiDAR frame.
        if n_agents:
            axy = np.array([a.xy[f] for a in agents])
            ayaw = np.array([a.yaw[f] for a in agents])
            d_ego = np.hypot(axy[:, 0] - ex, axy[:, 1] - ey)
            near = np.flatnonzero(d_ego < reach)
        else:
            axy = np.zeros((0, 2))
            ayaw = np.zeros(0)
            d_ego = np.zeros(0)
            near = np.zeros(0, np.int64)
        # The part boxes of the near agents (grouped by agent, consecutive).
        is_near = np.zeros(n_agents, bool)
        is_near[near] = True
        parts = np.flatnonzero(is_near[owner]) if n_agents else np.zeros(0, np.int64)
        po = owner[parts]
        pyaw = ayaw[po]
        offset = np.concatenate([p.at(f) for p in shapes]).reshape(len(owner), 3)[parts] if animated \
            else rigid_offset[parts]
        cp, sp = np.cos(pyaw), np.sin(pyaw)
        px = axy[po, 0] + offset[:, 0] * cp - offset[:, 1] * sp - lx
        py = axy[po, 1] + offset[:, 0] * sp + offset[:, 1] * cp - ly
        if terrain is None:
            pz = p_bottom[parts] + offset[:, 2] - h
        else:
            pz = p_bottom[parts] + ground_of[po, f] + offset[:, 2] - lz
        c_parts = np.stack([px * cl + py * sl, -px * sl + py * cl, pz], -1).reshape(-1, 3)
        sdx, sdy = s_center[:, 0] - lx, s_center[:, 1] - ly
        s_near = np.flatnonzero(np.hypot(sdx, sdy) - s_radius < reach)
        c_struct = np.stack([sdx[s_near] * cl + sdy[s_near] * sl, -sdx[s_near] * sl + sdy[s_near] * cl,
                             s_center[s_near, 2] - (h if terrain is None else lz)], -1).reshape(-1, 3)
        n_p = len(parts)
        tilted = {} if terrain is None else {
            "pitch": np.concatenate([np.zeros(n_p), s_pitch[s_near]]),
            "roll": np.concatenate([np.zeros(n_p), s_roll[s_near]])}
        boxes = BoxSet(
            center=np.concatenate([c_parts, c_struct]),
            size=np.concatenate([p_size[parts], s_size[s_near]]),
            yaw=np.concatenate([pyaw - lyaw, s_yaw[s_near] - lyaw]),
            reflectivity=np.concatenate([p_refl[parts], s_refl[s_near]]),
            roughness=np.concatenate([np.zeros(n_p), s_rough[s_near]]),
            group=np.concatenate([po, n_agents + np.arange(len(s_near))]),
            porosity=np.concatenate([np.zeros(n_p), s_poro[s_near]]), **tilted,
        )
        weather = Weather(spec.weather_kind, float(spec.weather_intensity[f]))
        sweep = caster.cast(boxes, rng, weather, _ground_paint(spec, (lx, ly, lyaw)), ground=ground, tilt=tilt)
        per_agent = lambda v: np.bincount(po, weights=v[:n_p], minlength=n_agents).astype(np.int64)
        counts, nearest, rays = per_agent(sweep.box_points), per_agent(sweep.box_nearest), per_agent(sweep.box_rays)
        annotated = np.flatnonzero(d_ego <= ANNOTATION_RANGE)
        vis_frac = np.where(rays > 0, nearest / np.maximum(rays, 1), 0.0)
        vis = np.digitize(vis_frac, [0.4, 0.6, 0.8]) + 1  # 1..4 as nuScenes' visibility tokens
        s_counts = {}
        where = {int(i): j for j, i in enumerate(s_near)}
        for name, i in named.items():
            j = where.get(i)
            s_counts[name] = int(sweep.box_points[n_p + j]) if j is not None else 0
        point_agent = np.full(len(sweep.points), -1, np.int64)
        on_agent = (sweep.hit_box >= 0) & (sweep.hit_box < n_p)
        point_agent[on_agent] = po[sweep.hit_box[on_agent]]
        yield sweep.points, annotated, counts, vis, s_counts, weather.noise_level(), point_agent


def _scene_transform(rng: np.random.Generator):
    """A rigid road-local → global placement (so the global frame is not the ego frame)."""
    theta = float(rng.uniform(-np.pi, np.pi))
    offset = np.array([rng.uniform(300, 2500), rng.uniform(300, 2500)])
    return theta, offset


def _to_global(theta, offset, xy, yaw):
    c, s = np.cos(theta), np.sin(theta)
    xy = np.asarray(xy, np.float64)
    g = np.stack([xy[..., 0] * c - xy[..., 1] * s, xy[..., 0] * s + xy[..., 1] * c], -1) + offset
    return g, np.asarray(yaw) + theta


def _r(x, nd=4):
    return [round(float(v), nd) for v in x]


def _logfile(suite: str, index: int) -> str:
    return f"ehope-{suite}-{index:04d}"


def _timestamps(suite: str, index: int, frames: int, frequency_hz: float) -> list[int]:
    """Microsecond timestamps of a scene's frames (scenes one hour apart, the suites apart)."""
    t0 = BASE_TIMESTAMP + index * 3_600_000_000 + (0 if suite == "longtail" else 500_000_000_000)
    step = int(round(1e6 / frequency_hz))
    return [t0 + f * step for f in range(frames)]


def _pcd_filename(suite: str, index: int, ts: int) -> str:
    return f"samples/{CHANNEL}/{_logfile(suite, index)}__{CHANNEL}__{ts}.pcd.bin"


# ----------------------------------------------------------------------------------------
# Labels: boxes that enclose their object's points, counted as the devkit counts them
# ----------------------------------------------------------------------------------------

def annotation_margin(lidar: LidarConfig) -> float:
    """Slack (metres) an annotation box gets beyond its object's geometry on every face.

    Returns lie on the object's surfaces displaced by range noise along the ray, so a box
    flush on the surfaces loses about half of them. ``ANNOTATION_MARGIN_SIGMAS`` x the
    sensor's range noise keeps all but the rare outlier inside; the box written is then
    grown further where an outlier of the instance still sticks out (``write_scene``).
    """
    return ANNOTATION_MARGIN_SIGMAS * lidar.range_noise


def _calibration(lidar: LidarConfig) -> tuple[list[float], list[float]]:
    """The LiDAR's calibrated_sensor translation and rotation (the mount's yaw, and its pitch
    and roll when tilted), rounded as the table holds them."""
    t = lidar.lidar_to_ego()
    if not (lidar.mount_pitch_deg or lidar.mount_roll_deg):
        return _r(t[:3, 3]), _r(yaw_to_quaternion(lidar.mount_yaw), 8)
    from pyquaternion import Quaternion  # the devkit's quaternion type, as it reads the table back

    q = Quaternion(matrix=t[:3, :3]).elements
    return _r(t[:3, 3]), _r(q if q[0] >= 0 else -q, 8)


def _boxes_in_lidar_frame(translation, rotation, ego_t, ego_q, cs_t, cs_q):
    """Written global boxes → (centres (M, 3), box-to-LiDAR rotations (M, 3, 3)) in the
    LiDAR frame, by the devkit's chain (``NuScenes.get_sample_data``: global → ego pose →
    sensor), from the rounded values the tables hold, so counts agree with the devkit's."""
    r_box = quaternion_to_rotation(np.asarray(rotation, np.float64).reshape(-1, 4))
    r_ego, r_cs = quaternion_to_rotation(ego_q), quaternion_to_rotation(cs_q)
    centre = ((np.asarray(translation, np.float64).reshape(-1, 3) - ego_t) @ r_ego - cs_t) @ r_cs
    return centre, (r_cs.T @ r_ego.T) @ r_box


def _ranges(starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The integers of the half-open ranges [starts, ends), and which range each came from."""
    lengths = np.maximum(ends - starts, 0)
    owner = np.repeat(np.arange(len(starts)), lengths)
    first = np.cumsum(lengths) - lengths
    return starts[owner] + np.arange(int(lengths.sum())) - first[owner], owner


def count_points_in_boxes(xyz, centre, rot, half, cell: float = 1.0) -> np.ndarray:
    """(M,) points of ``xyz`` (P, 3) inside each box, faces included, as the devkit's
    ``points_in_box`` decides it. Boxes: ``centre`` (M, 3), ``rot`` (M, 3, 3) box-to-frame,
    ``half`` (M, 3) half extents along the box's x (length), y (width) and z.

    Points are binned on a ``cell``-metre ground grid once; each box tests only the points
    of the cells its bounding sphere covers (one sorted range per grid row).
    """
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    centre, half = np.asarray(centre, np.float64).reshape(-1, 3), np.asarray(half, np.float64).reshape(-1, 3)
    if len(centre) == 0 or len(xyz) == 0:
        return np.zeros(len(centre), np.int64)
    ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
    origin = ij.min(0)
    ij -= origin
    n_i, n_j = (int(v) + 1 for v in ij.max(0))
    key = ij[:, 0] * n_j + ij[:, 1]
    order = np.argsort(key, kind="stable")
    key = key[order]
    reach = np.linalg.norm(half, axis=1)[:, None]
    lo = np.maximum(np.floor((centre[:, :2] - reach) / cell).astype(np.int64) - origin, 0)
    hi = np.minimum(np.floor((centre[:, :2] + reach) / cell).astype(np.int64) - origin, [n_i - 1, n_j - 1])
    rows, box = _ranges(lo[:, 0], hi[:, 0] + 1)  # a range with its end before its start is empty
    first = np.searchsorted(key, rows * n_j + lo[box, 1], "left")
    last = np.searchsorted(key, rows * n_j + hi[box, 1], "right")
    pos, row_of = _ranges(first, last)
    idx, m = order[pos], box[row_of]
    d = xyz[idx] - centre[m]
    near = np.einsum("pi,pi->p", d, d) <= reach[m, 0] ** 2  # inside the bounding sphere
    d, m = d[near], m[near]
    local = np.einsum("pi,pij->pj", d, rot[m])
    inside = np.all(np.abs(local) <= half[m], axis=1)
    return np.bincount(m[inside], minlength=len(centre)).astype(np.int64)


def write_scene(out: Path, plan: ScenePlan, suite: str, seed: int, lidar: LidarConfig,
                caster: RayCaster, calib_token: str, pbar=None, terrain: bool = False) -> dict:
    """Render one scene, ``plan.frames`` long: write its point clouds and return its table
    rows and side-table part.
    ``terrain``: the world-3 scenery (the builder's terrain or ``scene_terrain``'s, porous
    foliage); off, the ground is flat and nothing a builder set as terrain is used."""
    rng = np.random.default_rng([seed, 1 if suite == "longtail" else 2, plan.index])
    dt = 1.0 / lidar.frequency_hz
    spec = build_scene(plan.scenario, plan.name, rng, plan.frames, dt)
    if not terrain:
        spec.terrain = None
    elif spec.terrain is None:
        spec.terrain = scene_terrain(spec, np.random.default_rng(
            [seed, 1 if suite == "longtail" else 2, plan.index, TERRAIN_STREAM]))
    ground_of = agent_ground(spec)
    theta, offset = _scene_transform(rng)
    scene_tok = token(suite, seed, plan.name, "scene")
    log_tok = token(suite, seed, plan.name, "log")
    logfile = _logfile(suite, plan.index)
    ego_g, ego_gyaw = _to_global(theta, offset, spec.ego_xy, spec.ego_yaw)
    agent_g = [_to_global(theta, offset, a.xy, a.yaw) for a in spec.agents]
    attrs = [a.attributes(dt) for a in spec.agents]
    inst_tok = [token(suite, seed, plan.name, "instance", k) for k in range(len(spec.agents))]
    cat_of = [a.category for a in spec.agents]

    samples, sample_data, ego_poses, anns = [], [], [], []
    per_instance: dict[int, list[dict]] = {}
    counts_all = np.full((spec.frames, len(spec.agents)), -1, np.int64)
    noise, rules_per_frame, struct_points = [], [], {}
    sample_toks = [token(suite, seed, plan.name, "sample", f) for f in range(spec.frames)]
    sd_toks = [token(suite, seed, plan.name, "sample_data", f) for f in range(spec.frames)]
    timestamps = _timestamps(suite, plan.index, spec.frames, lidar.frequency_hz)
    rules_g = []
    for rz in spec.rules:
        a, _ = _to_global(theta, offset, rz.start_xy, 0.0)
        b, _ = _to_global(theta, offset, rz.end_xy, 0.0)
        rules_g.append((rz, a, b))
    # Pass 1, per frame: write the sweep, the records (box sizes and point counts are per
    # instance, so they wait for the whole track), and the hull of each agent's own hits in
    # its written box's frame.
    cs_t, cs_q = _calibration(lidar)
    hull = np.zeros((len(spec.agents), 3))  # largest |box-frame coordinate| of own hits: length, width, height
    frames_kept = []  # per frame: (xyz, annotated, their records, box centres, box rotations, their hits)
    for f, (points, annotated, counts, vis, s_counts, nl, point_agent) in enumerate(
            render_scene(spec, lidar, caster, rng, porous=terrain)):
        ts = timestamps[f]
        fname = _pcd_filename(suite, plan.index, ts)
        atomic_write_bytes(out / fname, np.ascontiguousarray(points, np.float32).tobytes())
        samples.append({"token": sample_toks[f], "timestamp": ts, "prev": sample_toks[f - 1] if f else "",
                        "next": sample_toks[f + 1] if f + 1 < spec.frames else "", "scene_token": scene_tok})
        sample_data.append({
            "token": sd_toks[f], "sample_token": sample_toks[f], "ego_pose_token": sd_toks[f],
            "calibrated_sensor_token": calib_token, "timestamp": ts, "fileformat": "pcd", "is_key_frame": True,
            "height": 0, "width": 0, "filename": fname, "prev": sd_toks[f - 1] if f else "",
            "next": sd_toks[f + 1] if f + 1 < spec.frames else "",
        })
        if spec.terrain is None:
            ego_t, ego_q = _r([ego_g[f, 0], ego_g[f, 1], 0.0]), _r(yaw_to_quaternion(ego_gyaw[f]), 8)
        else:  # on the terrain, tilted with it (the scene's placement turns its yaw only)
            ez, r_ego = ego_attitude(spec.terrain, *spec.ego_xy[f], spec.ego_yaw[f])
            c, s_ = np.cos(theta), np.sin(theta)
            r_g = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ r_ego
            ego_t, ego_q = _r([ego_g[f, 0], ego_g[f, 1], ez]), _r(_rotation_to_quaternion(r_g), 8)
        ego_poses.append({"token": sd_toks[f], "timestamp": ts, "rotation": ego_q, "translation": ego_t})
        recs = []
        for k in annotated:
            k = int(k)
            counts_all[f, k] = counts[k]
            a = spec.agents[k]
            ann_tok = token(suite, seed, plan.name, "ann", k, f)
            attr = attrs[k][f]
            rec = {
                "token": ann_tok, "sample_token": sample_toks[f], "instance_token": inst_tok[k],
                "visibility_token": str(int(vis[k])),
                "attribute_tokens": [token("attribute", attr)] if attr else [],
                "translation": _r([agent_g[k][0][f, 0], agent_g[k][0][f, 1], a.z + ground_of[k, f]]),
                "size": None, "rotation": _r(yaw_to_quaternion(agent_g[k][1][f]), 8),
                "prev": "", "next": "", "num_lidar_pts": 0, "num_radar_pts": 0,
            }
            per_instance.setdefault(k, []).append(rec)
            anns.append(rec)
            recs.append(rec)
        xyz = np.array(points[:, :3], np.float32)  # as the devkit loads the file
        centre, rot = _boxes_in_lidar_frame([r["translation"] for r in recs], [r["rotation"] for r in recs],
                                            ego_t, ego_q, cs_t, cs_q)
        row = np.full(len(spec.agents), -1, np.int64)
        row[annotated] = np.arange(len(annotated))
        own = np.flatnonzero(point_agent >= 0)
        own = own[row[point_agent[own]] >= 0]
        m = row[point_agent[own]]
        local = np.einsum("pi,pij->pj", xyz[own].astype(np.float64) - centre[m], rot[m])
        np.maximum.at(hull, point_agent[own], np.abs(local))
        frames_kept.append((xyz, np.asarray(annotated, np.int64), recs, centre, rot, counts[annotated]))
        # Rules in force: the ego is between the zone's start (its sign) and end.
        active = []
        for rz, a, b in rules_g:
            ab = b - a
            u = float(np.dot(ego_g[f] - a, ab) / max(np.dot(ab, ab), 1e-9))
            if 0.0 <= u <= 1.0:
                active.append(asdict(Rule(rz.kind, float(rz.value), rz.sign, tuple(_r(a, 2)), tuple(_r(b, 2)))))
        rules_per_frame.append(active)
        noise.append(round(float(nl), 4))
        for name, c in s_counts.items():
            struct_points.setdefault(name, []).append(c)
        if pbar is not None:
            pbar.update(1)
    # Pass 2: one box size per instance, as an annotator draws it over the whole track: the
    # object's geometry grown by the annotation margin on every face, and further (centred,
    # per axis) where one of its own hits, in any frame, would still fall outside. Rounded
    # up to the table's millimetres, so every hit stays inside the written box.
    margin = annotation_margin(lidar)
    sizes = {}
    for k in per_instance:
        grown = np.asarray(spec.agents[k].size, np.float64) + 2 * margin
        enclosing = np.ceil((2 * hull[k, [1, 0, 2]] + 1e-6) * 1000) / 1000  # w, l, h
        sizes[k] = _r(np.maximum(np.round(grown, 3), enclosing), 3)
    # num_lidar_pts: every point of the sweep inside the written box (ground and other
    # objects' points too), as the devkit's points_in_box counts it; 0 for an object none of
    # whose rays returned, so the devkit's "no points" filter drops exactly the frames the
    # side table calls hidden.
    for xyz, annotated, recs, centre, rot, hits in frames_kept:
        seen = hits > 0
        size = np.array([sizes[int(k)] for k in annotated], np.float64).reshape(-1, 3)
        inside = np.zeros(len(annotated), np.int64)
        inside[seen] = count_points_in_boxes(xyz, centre[seen], rot[seen], size[seen][:, [1, 0, 2]] / 2)
        for rec, k, n in zip(recs, annotated, inside):
            rec["size"] = sizes[int(k)]
            rec["num_lidar_pts"] = int(n)
    instances = []
    for k, recs in per_instance.items():
        for i, rec in enumerate(recs):
            rec["prev"] = recs[i - 1]["token"] if i else ""
            rec["next"] = recs[i + 1]["token"] if i + 1 < len(recs) else ""
        instances.append({"token": inst_tok[k], "category_token": token("category", cat_of[k]),
                          "nbr_annotations": len(recs), "first_annotation_token": recs[0]["token"],
                          "last_annotation_token": recs[-1]["token"]})
    kept = sorted(per_instance)
    side = {
        "scene_token": scene_tok, "scene_name": plan.name, "family": spec.family, "scenario": spec.scenario,
        "description": spec.description, "weather": spec.weather_kind, "sample_tokens": sample_toks,
        "timestamps": timestamps, "noise_level": noise, "instance_tokens": [inst_tok[k] for k in kept],
        "instance_classes": [DETECTION_OF.get(cat_of[k], "") for k in kept],
        "visible_points": counts_all[:, kept].tolist(), "rules": rules_per_frame, "structure_points": struct_points,
    }
    return {
        "scene": {"token": scene_tok, "log_token": log_tok, "nbr_samples": spec.frames,
                  "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1], "name": plan.name,
                  "description": f"{spec.family}: {spec.scenario}. {spec.description}"},
        "log": {"token": log_tok, "logfile": logfile, "vehicle": "ehope-ego", "date_captured": "2026-01-01",
                "location": f"ehope-{spec.family}"},
        "split": plan.split, "sample": samples, "sample_data": sample_data, "ego_pose": ego_poses,
        "instance": instances, "sample_annotation": anns, "side": side,
    }


# ----------------------------------------------------------------------------------------
# The dataset
# ----------------------------------------------------------------------------------------

def _static_tables(lidar: LidarConfig, calib_token: str) -> dict[str, list]:
    sensor_tok = token("sensor", CHANNEL)
    cs_t, cs_q = _calibration(lidar)
    return {
        "attribute": [{"token": token("attribute", a), "name": a, "description": a.replace(".", " ")} for a in ATTRIBUTES],
        "category": [{"token": token("category", c), "name": c, "description": CATEGORY_DESCRIPTIONS[c]}
                     for c in CATEGORY_SPECS],
        "visibility": [{"token": t, "level": lvl, "description": d} for t, lvl, d in VISIBILITY],
        "sensor": [{"token": sensor_tok, "channel": CHANNEL, "modality": "lidar"}],
        "calibrated_sensor": [{"token": calib_token, "sensor_token": sensor_tok,
                               "translation": cs_t, "rotation": cs_q, "camera_intrinsic": []}],
    }


def _png_placeholder() -> bytes:
    """A 1x1 grey PNG: the devkit needs the map table's file to exist, not to be a real map."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    raw = b"\x00\x80"
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def _manifest(suite, plans: list[ScenePlan], frames, seed, lidar: LidarConfig, terrain: bool) -> dict:
    """The run's settings. ``"scene_frames"`` maps each scene whose length is not the suite's
    ``frames`` (``scene_frames``) to its own; it is left out when there is none, so a manifest
    of scenes all of the suite's length reads as before scenes had lengths of their own."""
    manifest = {"generator": "ehope.sim", "format": 1, "world": WORLD_VERSION, "suite": suite,
                "scenes": [p.name for p in plans], "frames": frames}
    own = {p.name: p.frames for p in plans if p.frames != frames}
    if own:
        manifest["scene_frames"] = own
    return dict(manifest, seed=seed, lidar=lidar_settings(lidar), terrain=bool(terrain))


# Top-level paths a simulator run writes (its files inside them are listed by ``_written_files``).
OWNED = (VERSION, "samples", "maps", ".ehope_sim", "splits.json", "side_table.json")
MANIFEST = Path(".ehope_sim") / "manifest.json"


def dataset_manifest(suite: str, scenes: int | None = None, frames: int | None = None, seed: int = 0,
                     lidar: LidarConfig | None = None, scenarios=None, terrain: bool | None = None) -> dict:
    """The settings ``generate_dataset`` records in ``.ehope_sim/manifest.json`` for these
    arguments (checked as ``generate_dataset`` checks them), without the ``complete`` flag."""
    lidar = lidar or LidarConfig()
    terrain = default_terrain(lidar) if terrain is None else bool(terrain)
    frames = SUITE_FRAMES if frames is None else int(frames)
    if frames < 2:
        raise ConfigError(f"--frames must be at least 2, got {frames}")
    if scenes is not None and scenes < 1:
        raise ConfigError(f"--scenes must be at least 1, got {scenes}")
    if suite == "longtail" and scenes is not None and scenes > len(LONGTAIL_SCENARIOS):
        raise ConfigError(f"the longtail suite has {len(LONGTAIL_SCENARIOS)} scenarios; --scenes {scenes} is too many")
    plans = plan_suite(suite, scenes, seed, scenarios, frames)
    return _manifest(suite, plans, frames, seed, lidar, terrain)


class WorldVersionError(OutputExistsError, DataError):
    """An existing simulator data set of another world version: never resumed or extended."""


def _world_of(manifest: dict):
    """The world version a manifest records; one without the key is world 1."""
    return manifest.get("world", 1)


def read_manifest(root) -> dict | None:
    """The simulator manifest of the dataroot ``root`` (None when it has none): the settings
    of the run that wrote it, plus ``"complete": true`` once that run finished. ``"world"``
    is always there (1 for a data set written before world versions were recorded)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return None
    old = read_json(path, "simulator manifest")
    if not isinstance(old, dict) or old.get("generator") != "ehope.sim":
        raise DataError(f"simulator manifest {path} was not written by ehope simulate (no generator 'ehope.sim')")
    return dict(old, world=_world_of(old))


def world_version(root) -> int | None:
    """The world version of the simulator data set at ``root`` (1 or ``WORLD_VERSION``), or
    None for a folder without a simulator manifest (e.g. real nuScenes)."""
    found = read_manifest(root)
    return None if found is None else found["world"]


def _refuse_other_world(out: Path, found: dict) -> None:
    """``WorldVersionError`` unless the manifest ``found`` at ``out`` is of this world version."""
    world = _world_of(found)
    if world != WORLD_VERSION:
        raise WorldVersionError(
            f"{out} holds a world v{world} data set and this version writes world v{WORLD_VERSION} "
            "(terrain, agents with shape, boxes enclosing their points); it cannot be resumed or "
            "extended; pass --force to regenerate it")


def _scene_span(names) -> str:
    if not isinstance(names, list):
        return repr(names)
    if len(names) <= 3:
        return f"{len(names)} ({', '.join(map(str, names))})"
    return f"{len(names)} ({names[0]} .. {names[-1]})"


def manifest_differences(found: dict, wanted: dict) -> list[str]:
    """Each setting that differs between two simulator manifests, as 'NAME FOUND (wanted WANTED)'.
    The ``complete`` flag is not a setting and is ignored. A scene's length is compared per
    scene ('scene_frames SCENE FOUND (wanted WANTED)'); one a manifest does not list in
    ``scene_frames`` has its suite's ``frames``."""
    found, wanted = dict(found, world=_world_of(found)), dict(wanted, world=_world_of(wanted))
    diffs = []
    for key in sorted((set(found) | set(wanted)) - {"complete", "lidar", "scenes", "scene_frames"}):
        if found.get(key) != wanted.get(key):
            diffs.append(f"{key} {found.get(key)!r} (wanted {wanted.get(key)!r})")
    if found.get("scenes") != wanted.get("scenes"):
        diffs.append(f"scenes {_scene_span(found.get('scenes'))} (wanted {_scene_span(wanted.get('scenes'))})")
    f_own, w_own = found.get("scene_frames", {}), wanted.get("scene_frames", {})
    if isinstance(f_own, dict) and isinstance(w_own, dict):
        for name in sorted(set(f_own) | set(w_own), key=str):
            f_len, w_len = f_own.get(name, found.get("frames")), w_own.get(name, wanted.get("frames"))
            if f_len != w_len:
                diffs.append(f"scene_frames {name} {f_len!r} (wanted {w_len!r})")
    elif f_own != w_own:
        diffs.append(f"scene_frames {f_own!r} (wanted {w_own!r})")
    f_lidar, w_lidar = found.get("lidar"), wanted.get("lidar")
    if isinstance(f_lidar, dict) and isinstance(w_lidar, dict):
        # A sensor field a manifest leaves out holds its v1 value (``lidar_settings``).
        f_lidar, w_lidar = dict(V1_DEFAULTS, **f_lidar), dict(V1_DEFAULTS, **w_lidar)
        for key in sorted(set(f_lidar) | set(w_lidar)):
            if f_lidar.get(key) != w_lidar.get(key):
                diffs.append(f"lidar {key} {f_lidar.get(key)!r} (wanted {w_lidar.get(key)!r})")
    elif f_lidar != w_lidar:
        diffs.append(f"lidar {f_lidar!r} (wanted {w_lidar!r})")
    return diffs


def _written_files(out: Path, old: dict) -> list[Path]:
    """Every file a simulator run with manifest ``old`` writes at ``out`` (names are
    deterministic in the settings, so an interrupted run's files are covered too)."""
    path = out / MANIFEST
    try:
        suite, names, frames = old["suite"], list(old["scenes"]), int(old["frames"])
        seed, freq = old["seed"], float(old["lidar"]["frequency_hz"])
        indices = [int(str(n).rsplit("-", 1)[1]) for n in names]
        # Each scene's own length (``_manifest``): the suite's unless listed.
        own = old.get("scene_frames", {})
        if suite not in SUITES or freq <= 0 or not isinstance(own, dict):
            raise ValueError(suite)
        if any(n not in names or type(k) is not int or k < 1 for n, k in own.items()):
            raise ValueError(own)
        lengths = [own.get(n, frames) if isinstance(n, str) else frames for n in names]
    except (KeyError, TypeError, ValueError, IndexError):
        raise DataError(f"simulator manifest {path} is not in a format this version reads; "
                        f"remove {out} yourself if it is no longer needed") from None
    # Scene names become file names to delete: only the names the simulator itself writes
    # ("longtail-0007", "synth-0012") are accepted, so a crafted manifest cannot reach
    # outside ``out`` (an absolute name, "../..", a separator).
    for n, i in zip(names, indices):
        if not isinstance(n, str) or n not in (f"longtail-{i:04d}", f"synth-{i:04d}"):
            raise DataError(f"simulator manifest {path}: scene name {n!r} is not one the simulator writes; "
                            f"nothing was deleted (remove {out} yourself if it is no longer needed)")
    files = [out / MANIFEST] + [out / ".ehope_sim" / "scenes" / f"{n}.json" for n in names]
    files += [out / VERSION / f"{t}.json" for t in TABLES] + [out / VERSION / "splits.json"]
    files += [out / "splits.json", out / "side_table.json", out / "maps" / f"{token('map', suite, seed)}.png"]
    for i, n_frames in zip(indices, lengths):
        files += [out / _pcd_filename(suite, i, ts) for ts in _timestamps(suite, i, n_frames, freq)]
    return files


def _looks_like_dataset(out: Path) -> list[str]:
    """Entries of ``out`` a dataset (ours or another) would have: the simulator's paths, a
    nuScenes version folder (``v1.0-*``) or ``sweeps/``."""
    return sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir()
                  if p.name in OWNED or p.name == "sweeps" or (p.is_dir() and p.name.startswith("v1.0-")))


def remove_previous_run(out, keep_manifest: bool = False) -> int:
    """``--force``: delete the files an earlier simulator run wrote at ``out``, and nothing else.

    The earlier run is known from its manifest (``.ehope_sim/manifest.json``): its tables,
    splits, side table, map placeholder, per-scene parts and point clouds (whose names
    follow from its settings), with the temporary files of an interrupted atomic write;
    folders left empty are removed. Other files, e.g. a user's own in ``samples/``, stay.
    A folder with dataset paths but no simulator manifest (a real nuScenes dataroot, or one
    whose manifest was deleted) is refused: nothing there is provably the simulator's.
    Returns the number of files removed. ``keep_manifest`` leaves the manifest itself, so a
    later call (``generate_dataset(force=True)``) still knows the folder is the simulator's.
    """
    out = Path(out)
    if not out.is_dir():
        return 0
    old = read_manifest(out)
    if old is None:
        found = _looks_like_dataset(out)
        if found:
            raise OutputExistsError(
                f"{out} holds {', '.join(found)} but no simulator manifest ({MANIFEST}): it is not a data set "
                "ehope simulate wrote (a real nuScenes dataroot?), so --force will not delete anything there; "
                "choose another --out")
        return 0
    files = [f for f in _written_files(out, old) if not (keep_manifest and f == out / MANIFEST)]
    by_dir: dict[Path, set[str]] = {}
    for f in files:
        by_dir.setdefault(f.parent, set()).add(f.name)
    removed = 0
    for folder, names in by_dir.items():
        if not folder.is_dir() or folder.is_symlink():
            continue
        for entry in folder.iterdir():
            name = entry.name
            # atomic_write_bytes' temporary files: ".<name>.<random>.tmp"
            tmp_of = name[1:-4].rsplit(".", 1)[0] if name.startswith(".") and name.endswith(".tmp") else None
            if (name in names or tmp_of in names) and (entry.is_file() or entry.is_symlink()):
                entry.unlink()
                removed += 1
    for folder in (out / "samples" / CHANNEL, out / "samples", out / "maps", out / VERSION,
                   out / ".ehope_sim" / "scenes", out / ".ehope_sim"):
        try:
            folder.rmdir()  # only when empty: anything else in it is not ours
        except OSError:
            pass
    return removed


def generate_dataset(out, suite: str, scenes: int | None = None, frames: int | None = None, seed: int = 0,
                     force: bool = False, lidar: LidarConfig | None = None, progress: bool = True,
                     scenarios=None, terrain: bool | None = None) -> Path:
    """Write a nuScenes-schema dataroot for ``suite`` ("train" or "longtail") at ``out``.

    ``scenes``: number of scenes (longtail: the first N of the 50 scripted scenarios; train:
    default 60); ``frames``: frames per scene (default ``SUITE_FRAMES`` at 10 Hz; a long-tail
    scenario with a length of its own renders ``scene_frames(scenario, frames)``, recorded
    in the manifest as ``"scene_frames"``); ``seed``: same seed,
    same bytes. An unfinished run with the same arguments resumes; a finished or different
    one is kept unless ``force``, which deletes only what that earlier simulator run wrote
    (``remove_previous_run``; a folder holding another dataset is refused even then).
    ``scenarios``: long-tail scenario names (each once) to render instead of the first
    ``scenes``; giving both is an error. ``terrain``: the world-3 scenery (a height field
    everything stands on, the ego tilted with it, porous foliage); None: on for every sensor
    but v1's (``default_terrain``). Recorded in the manifest. Returns the dataroot path.
    """
    out = Path(out)
    lidar = lidar or LidarConfig()
    manifest = dataset_manifest(suite, scenes, frames, seed, lidar, scenarios, terrain)
    frames = manifest["frames"]
    plans = plan_suite(suite, scenes, seed, scenarios, frames)
    work = out / ".ehope_sim"
    mpath = work / "manifest.json"
    check_writable(out, force=True, kind="dir")  # a file there is refused even with force
    if force and out.exists():
        remove_previous_run(out)
    elif mpath.is_file():
        old = read_manifest(out)
        _refuse_other_world(out, old)
        if old.get("complete"):
            raise OutputExistsError(f"{out} already holds a finished dataset; pass --force to overwrite it")
        diffs = manifest_differences(old, manifest)
        if diffs:
            raise OutputExistsError(
                f"{out} holds an unfinished dataset made with other settings ({'; '.join(diffs)}); "
                "pass --force to overwrite it")
    else:
        check_writable(out, force=False, kind="dir")
    (work / "scenes").mkdir(parents=True, exist_ok=True)
    atomic_write_json(mpath, manifest, indent=1)

    calib_token = token("calibrated_sensor", CHANNEL, json.dumps(lidar_settings(lidar), sort_keys=True))
    caster = RayCaster(lidar)
    todo = [p for p in plans if not (work / "scenes" / f"{p.name}.json").is_file()]
    pbar = tqdm(total=sum(p.frames for p in todo), desc=f"simulate {suite}", unit="frame", disable=not progress)
    for plan in todo:
        part = write_scene(out, plan, suite, seed, lidar, caster, calib_token, pbar, manifest["terrain"])
        atomic_write_json(work / "scenes" / f"{plan.name}.json", part)
    pbar.close()

    # Assemble the tables from the per-scene parts, in scene order.
    tables = _static_tables(lidar, calib_token)
    for name in ("log", "scene", "sample", "sample_data", "ego_pose", "instance", "sample_annotation"):
        tables[name] = []
    splits: dict[str, list[str]] = {}
    side_scenes, intervals = [], []
    for plan in plans:
        part = read_json(work / "scenes" / f"{plan.name}.json", "simulator scene part")
        tables["log"].append(part["log"])
        tables["scene"].append(part["scene"])
        for name in ("sample", "sample_data", "ego_pose", "instance", "sample_annotation"):
            tables[name].extend(part[name])
        splits.setdefault(part["split"], []).append(plan.name)
        s = dict(part["side"])
        s["rules"] = [[Rule(r["kind"], r["value"], r["sign"], tuple(r["start"]), tuple(r["end"])) for r in fr]
                      for fr in s["rules"]]
        sc = SceneSide(**s)
        side_scenes.append(sc)
        intervals.extend(occlusion_intervals(sc.points_matrix(), sc.timestamps, sc.sample_tokens, sc.scene_name,
                                             sc.instance_tokens, sc.instance_classes))
        for name, pts in sc.structure_points.items():
            intervals.extend(occlusion_intervals(np.asarray(pts)[:, None], sc.timestamps, sc.sample_tokens,
                                                 sc.scene_name, [name], ["sign"], annotated=False))
    map_tok = token("map", suite, seed)
    map_file = f"maps/{map_tok}.png"
    atomic_write_bytes(out / map_file, _png_placeholder())
    tables["map"] = [{"token": map_tok, "log_tokens": [lg["token"] for lg in tables["log"]],
                      "category": "semantic_prior", "filename": map_file}]
    if suite == "train":
        splits.setdefault("synth_train", [])
        splits.setdefault("synth_val", [])
    for name in TABLES:
        atomic_write_json(out / VERSION / f"{name}.json", tables[name])
    # The devkit reads custom splits from <dataroot>/<version>/splits.json; a copy sits at the root.
    atomic_write_json(out / VERSION / "splits.json", splits, indent=1)
    atomic_write_json(out / "splits.json", splits, indent=1)
    write_side_table(out, SideTable(side_scenes, intervals, generator=manifest))
    atomic_write_json(mpath, dict(manifest, complete=True), indent=1)
    return out


FIGURE6_SCENARIO = "construction_figure6_work_zone"


def figure6_dataroot(out, force: bool = False, progress: bool = True) -> Path:
    """The one-scene dataroot of the paper's Figure-6 work zone at ``out``, made once, then reused.

    ``FIGURE6_SCENARIO`` at the default sensor, seed 0, ``FIGURE6_FRAMES`` frames (t = 0-10 s),
    split ``longtail``. A finished copy with those settings is returned as it is. A missing
    or empty ``out`` is rendered into a sibling scratch folder (resumed if an earlier run was
    cut off) and renamed into place, so ``out`` is either whole or absent. Anything else at
    ``out`` is refused unless ``force``, which regenerates there (the simulator removes only
    its own paths).
    """
    out = Path(out)
    lidar = LidarConfig()
    plans = plan_suite("longtail", None, 0, [FIGURE6_SCENARIO], FIGURE6_FRAMES)
    settings = _manifest("longtail", plans, FIGURE6_FRAMES, 0, lidar, default_terrain(lidar))
    finished = dict(settings, complete=True)

    def manifest_of(root: Path):
        path = root / ".ehope_sim" / "manifest.json"
        return read_json(path, "simulator manifest") if path.is_file() else None

    def render(root: Path, overwrite: bool) -> None:
        generate_dataset(root, "longtail", frames=FIGURE6_FRAMES, seed=0, force=overwrite, lidar=lidar,
                         progress=progress, scenarios=[FIGURE6_SCENARIO])

    found = manifest_of(out)
    if found == finished:
        return out
    if out.exists() and (out.is_file() or any(out.iterdir())):
        if not force and isinstance(found, dict) and found.get("generator") == "ehope.sim":
            _refuse_other_world(out, found)
        if not force:
            raise OutputExistsError(f"{out} holds something other than the Figure-6 data set; "
                                    f"pass --force to regenerate it there, or choose another folder")
        render(out, overwrite=True)
        return out
    scratch = out.with_name(f".{out.name}.partial")
    old = manifest_of(scratch)
    if old != finished:
        resumable = old is not None and dict(old, complete=False) == dict(settings, complete=False)
        render(scratch, overwrite=not resumable and scratch.exists())
    if out.is_dir():
        out.rmdir()  # empty, checked above
    scratch.replace(out)
    return out
