"""Sensor presets (ehope.sim.lidar.SENSOR_PRESETS): scan pattern, mounting, no-return
records, calibrated intensity, and the v1 sensor kept bit for bit."""
import hashlib
import json

import numpy as np
import pytest

from ehope.data.loader import NEAR_RECORD_RANGE, NuScenesFrames
from ehope.data.points import load_pcd_bin
from ehope.data.realism import mounting_angles, sweep_statistics
from ehope.errors import ConfigError
from ehope.geometry import make_transform
from ehope.io import OutputExistsError
from ehope.sim.dataset import dataset_manifest, generate_dataset, manifest_differences
from ehope.sim.lidar import SENSORS, BoxSet, LidarConfig, RayCaster, Weather

CAR = dict(center=np.array([[10.0, 2.0, -0.9], [-20.0, 5.0, 0.0]]), size=np.array([[2.0, 4.5, 1.6], [3.0, 10.0, 3.0]]),
           yaw=np.array([0.3, 1.0]), reflectivity=np.array([0.3, 0.95]))

# sha256 of the v1 sensor's sweep of CAR (points, hit_box, box_points, box_rays, box_nearest),
# rng seed 5, rendered by the world-1 caster before the presets existed.
V1_SWEEPS = {
    "clear": "a84efbad94bfcfe387bc27972e26aa1ed767bd72a5e46d899d4224da73a2560c",
    "rain": "8a54a119ecd3c7d5ac40dc3ea87a13e95bbebf45a79dacc30730ee1368ce80be",
    "snow": "eaf6e1bfb4dde19d01e1ba5155ccfda6e705be8f8118b8afdc7c72ffcd94c909",
    "fog": "2450f676d1cc934f21492830eba94a80817784bedb46159a66d26fcfee739f23",
}


def _cast(lidar, kind="clear", seed=5, boxes=None):
    weather = Weather(kind, 0.7 if kind != "clear" else 0.0)
    return RayCaster(lidar).cast(BoxSet(**(boxes or CAR)), np.random.default_rng(seed), weather,
                                 lambda x, y: np.full(x.shape, 0.1))


def _digest(s):
    return hashlib.sha256(s.points.tobytes() + s.hit_box.tobytes() + s.box_points.tobytes()
                          + s.box_rays.tobytes() + s.box_nearest.tobytes()).hexdigest()


@pytest.mark.parametrize("kind", sorted(V1_SWEEPS))
def test_v1_preset_reproduces_world1_bytes(kind):
    assert LidarConfig.preset("v1") == LidarConfig() == LidarConfig(beams=32, azimuth_steps=1000)  # the demo's
    assert _digest(_cast(LidarConfig.preset("v1"), kind)) == V1_SWEEPS[kind]


def test_v1_manifest_and_calibration_as_world1():
    m = dataset_manifest("longtail", 1, 2, 0, LidarConfig.preset("v1"))
    assert set(m["lidar"]) == {"beams", "azimuth_steps", "frequency_hz", "max_range", "min_range", "fov_up_deg",
                               "fov_down_deg", "mount_x", "mount_y", "mount_height", "mount_yaw", "range_noise",
                               "dropout"}
    ns = dataset_manifest("longtail", 1, 2, 0, LidarConfig.preset("nuscenes"))
    assert ns["lidar"]["name"] == "nuscenes"
    diffs = manifest_differences(m, ns)
    assert "lidar name 'v1' (wanted 'nuscenes')" in diffs and any(d.startswith("lidar azimuth_steps") for d in diffs)


def test_presets_and_overrides():
    assert SENSORS == ("v1", "nuscenes", "kitti")
    ns = LidarConfig.preset("nuscenes", max_range=120.0)
    assert (ns.beams, ns.azimuth_steps, ns.max_range, ns.mount_height) == (32, 1084, 120.0, 1.84)
    k = LidarConfig.preset("kitti", beams=16)  # explicit elevations give way to a spread over the fov
    assert k.elevations_deg is None and np.rad2deg(k.elevations()).round(2).tolist()[::15] == [-24.8, 2.0]
    with pytest.raises(ConfigError, match="unknown LiDAR sensor"):
        LidarConfig.preset("velodyne")
    with pytest.raises(ConfigError, match="intensity_model"):
        LidarConfig(intensity_model="bright")


@pytest.mark.parametrize("kind", ["clear", "fog"])
def test_nuscenes_record_per_ray_and_azimuth_jitter(kind):
    lidar = LidarConfig.preset("nuscenes")
    s = _cast(lidar, kind)
    assert len(s.points) == lidar.beams * lidar.azimuth_steps == 34688  # no-returns included
    rho = np.linalg.norm(s.points[:, :3], axis=1)
    lost = s.hit_box == -3
    assert lost.sum() > 1000 and (s.points[lost, 3] == 0).all() and (rho[lost] < NEAR_RECORD_RANGE).all()
    assert np.bincount(s.points[:, 4].astype(int)).tolist() == [1084] * 32
    st = sweep_statistics(s.points)
    assert abs(st.azimuth_spacing_deg - 0.332) < 0.01 and abs(st.azimuth_steps - 1084) < 20
    assert 0.12 < st.azimuth_spacing_std_deg < 0.22  # real LIDAR_TOP: 0.169
    if kind == "clear":  # the v1 grid: regular (fog's lost returns leave gaps in it)
        assert sweep_statistics(_cast(LidarConfig.preset("v1"), kind).points).azimuth_spacing_std_deg < 0.06
    assert _digest(_cast(lidar, kind)) == _digest(s)  # same seed, same bytes


def test_kitti_geometry():
    lidar = LidarConfig.preset("kitti")
    el = np.rad2deg(lidar.elevations())
    assert len(el) == 64 and el[0] == pytest.approx(-24.8) and el[-1] == pytest.approx(2.0) and np.all(np.diff(el) > 0)
    assert np.diff(el)[40:].round(3).max() == pytest.approx(1 / 3, abs=0.01)  # the upper block: 1/3 degree
    s = _cast(lidar)
    st = sweep_statistics(s.points)
    assert st.beams == 64 and abs(st.azimuth_steps - 2083) < 30 and st.max_range > 85
    assert (np.linalg.norm(s.points[:, :3], axis=1) >= lidar.min_range - 0.1).all()  # KITTI files hold returns only
    assert abs(st.ground_mode_z + 1.73) < 0.03


def test_retroreflector_bright_tail():
    sign = dict(center=np.array([[12.0, 0.0, 0.8]]), size=np.array([[1.2, 0.05, 0.8]]), yaw=np.array([0.0]),
                reflectivity=np.array([0.97]))
    s = _cast(LidarConfig.preset("nuscenes"), boxes=sign)
    on_sign, ground = s.hit_box == 0, s.hit_box == -1
    assert on_sign.sum() > 20
    i_sign, i_ground = s.points[on_sign, 3], s.points[ground, 3]
    assert i_sign.min() > 100 and i_sign.max() >= 200 and i_sign.max() <= 255
    assert np.median(i_ground) < 30 and i_sign.min() > np.percentile(i_ground, 99)


def test_mixed_edge_returns_lie_between_the_surfaces_and_belong_to_no_object():
    """A wall in front of a far wall: with edge mixing, rays at the near wall's edges return a
    range between it and what lies behind (hit code MIXED), taken from the wall's hits, never
    beyond the sensor's range; without mixing there are none. Records stay one per ray."""
    from ehope.sim.lidar import MIXED

    walls = dict(center=np.array([[8.0, 0.0, 0.0], [30.0, 0.0, 0.0]]), size=np.array([[4.0, 0.3, 4.0], [40.0, 0.3, 8.0]]),
                 yaw=np.array([0.0, 0.0]), reflectivity=np.array([0.5, 0.5]))
    lidar = LidarConfig.preset("nuscenes", azimuth_jitter_deg=0.0)
    plain = _cast(LidarConfig.preset("nuscenes", azimuth_jitter_deg=0.0, edge_mixing=0.0), boxes=walls)
    mixed = _cast(LidarConfig.preset("nuscenes", azimuth_jitter_deg=0.0, edge_mixing=1.0), boxes=walls)
    assert lidar.edge_mixing == 0.3 and not (plain.hit_box == MIXED).any()
    assert len(mixed.points) == len(plain.points)  # a record per ray either way, in the same order
    m = mixed.hit_box == MIXED
    on_wall = m & (plain.hit_box == 0)
    assert on_wall.sum() >= 8  # the near wall's two vertical edges, over the beams that see them
    r0 = np.linalg.norm(plain.points[m, :3], axis=1)
    r1 = np.linalg.norm(mixed.points[m, :3], axis=1)
    assert (r1 >= r0 - 1e-4).all() and (r1 <= lidar.max_range + 0.1).all()
    r_wall = np.linalg.norm(mixed.points[on_wall, :3], axis=1)
    assert (r_wall > 7.5).all() and (r_wall < 30.5).all()  # between the walls
    assert mixed.box_points[0] == plain.box_points[0] - on_wall.sum()  # taken from the wall, not added


@pytest.fixture(scope="module")
def nuscenes_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("ns") / "root"
    return generate_dataset(out, "longtail", scenes=1, frames=2, seed=0, lidar=LidarConfig.preset("nuscenes"),
                            progress=False)


def test_mount_tilt_in_calibrated_sensor_and_level_ground(nuscenes_root):
    (cs,) = json.loads((nuscenes_root / "v1.0-ehope" / "calibrated_sensor.json").read_text())
    t = make_transform(cs["translation"], quaternion=cs["rotation"])
    pitch, roll, yaw = mounting_angles(t)
    assert (round(pitch, 2), round(roll, 2), round(yaw, 1)) == (1.39, -0.34, -90.0)
    assert cs["translation"][2] == pytest.approx(1.84)
    frames = NuScenesFrames(nuscenes_root, split="longtail")
    f = frames[0]
    raw = load_pcd_bin(frames.lidar_path(0)).points
    # Sensor frame: the ground is tilted (higher ahead, since the sensor looks down there).
    r = np.hypot(raw[:, 0], raw[:, 1])
    ahead, behind = (r > 8) & (r < 25) & (raw[:, 1] > 0), (r > 8) & (r < 25) & (raw[:, 1] < 0)
    band = lambda m: np.median(raw[m & (raw[:, 2] < -1.5) & (raw[:, 2] > -2.3), 2])
    assert band(ahead) - band(behind) > 0.3
    # Ego frame, through the devkit's calibrated_sensor: level again, at z = 0.
    p = f.points
    re = np.hypot(p[:, 0], p[:, 1])
    for m in ((p[:, 0] > 0), (p[:, 0] < 0), (p[:, 1] > 0), (p[:, 1] < 0)):
        g = m & (re > 5) & (re < 25) & (np.abs(p[:, 2]) < 0.3)
        assert abs(np.median(p[g, 2])) < 0.03


def test_loader_drops_records_within_1m(nuscenes_root, tmp_path):
    frames = NuScenesFrames(nuscenes_root, split="longtail")
    raw = load_pcd_bin(frames.lidar_path(1)).points
    near = int((np.linalg.norm(raw[:, :3], axis=1) < NEAR_RECORD_RANGE).sum())
    f = frames[1]
    assert near > 1000 and f.meta["near_dropped"] == near and len(f.points) == len(raw) - near
    # A real-style file: no-returns at the origin (intensity 0), an ego-body return at 0.6 m.
    path = frames.lidar_path(0)
    records = np.array([[0, 0, 0, 0, 3], [0.001, -0.002, 0.0, 0, 7], [0.3, 0.5, -0.1, 14, 2],
                        [5.0, 1.0, -1.7, 12, 4], [20.0, -3.0, 0.5, 80, 20]], np.float32)
    path.write_bytes(records.tobytes())
    f = NuScenesFrames(nuscenes_root, split="longtail")[0]
    assert f.meta["near_dropped"] == 3 and f.meta["num_raw_points"] == 5
    assert f.points[:, 3].tolist() == [12, 80]


def test_resume_with_another_sensor_refused(tmp_path):
    out = tmp_path / "root"
    generate_dataset(out, "longtail", scenes=1, frames=2, lidar=LidarConfig.preset("nuscenes"), progress=False)
    mpath = out / ".ehope_sim" / "manifest.json"
    m = json.loads(mpath.read_text())
    m["complete"] = False
    mpath.write_text(json.dumps(m))
    with pytest.raises(OutputExistsError, match="lidar name 'nuscenes' \\(wanted 'v1'\\)"):
        generate_dataset(out, "longtail", scenes=1, frames=2, lidar=LidarConfig.preset("v1"), progress=False)


def test_cli_sensor_flag(tmp_path, capsys):
    from ehope.cli import main

    out = tmp_path / "k"
    assert main(["simulate", "--suite", "longtail", "--scenes", "1", "--frames", "2", "--sensor", "kitti",
                 "--azimuth-steps", "720", "--out", str(out), "--no-progress"]) == 0
    assert "sensor kitti" in capsys.readouterr().out
    lidar = json.loads((out / ".ehope_sim" / "manifest.json").read_text())["lidar"]
    assert (lidar["name"], lidar["beams"], lidar["azimuth_steps"], lidar["max_range"]) == ("kitti", 64, 720, 120.0)


# -- the batched box cast against a straightforward per-box loop ------------------------------

def _ref_rotation(yaw, pitch, roll):
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def _ref_footprint(caster, c, size, yaw, limit, rot=None):
    """One box's rows and columns, or None: the per-box footprint the batched one replaces."""
    if rot is not None:
        turned = np.abs(np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0],
                                  [0.0, 0.0, 1.0]]) @ rot)
        along, across, up = turned @ (np.asarray(size, np.float64)[[1, 0, 2]] / 2)
        size = (2 * across, 2 * along, 2 * up)
    hw, hl = size[0] / 2, size[1] / 2
    cy, sy = np.cos(yaw), np.sin(yaw)
    ox, oy = -c[0] * cy - c[1] * sy, c[0] * sy - c[1] * cy
    d_min = np.hypot(max(abs(ox) - hl, 0.0), max(abs(oy) - hw, 0.0))
    if d_min > limit:
        return None
    corners_x = c[0] + np.array([hl, hl, -hl, -hl]) * cy - np.array([hw, -hw, -hw, hw]) * sy
    corners_y = c[1] + np.array([hl, hl, -hl, -hl]) * sy + np.array([hw, -hw, -hw, hw]) * cy
    d_max = float(np.hypot(corners_x, corners_y).max())
    A = caster.config.azimuth_steps
    if d_min <= 1e-6:
        cols = np.arange(A)
    else:
        a_c = np.arctan2(c[1], c[0])
        da = (np.arctan2(corners_y, corners_x) - a_c + np.pi) % (2 * np.pi) - np.pi
        lo = int(np.ceil((a_c + da.min()) / caster.az_step)) - caster.pad_cols
        hi = int(np.floor((a_c + da.max()) / caster.az_step)) + caster.pad_cols
        if hi < lo:
            return None
        cols = np.arange(A) if hi - lo + 1 >= A else np.arange(lo, hi + 1) % A
    z_lo, z_hi = c[2] - size[2] / 2, c[2] + size[2] / 2
    d_near = max(d_min, 1e-3)
    e_hi = np.arctan2(z_hi, d_near if z_hi > 0 else d_max)
    e_lo = np.arctan2(z_lo, d_max if z_lo > 0 else d_near)
    el, pad = caster.elevation, caster.pad_el
    rows = np.flatnonzero((el >= e_lo - pad - 1e-9) & (el <= e_hi + pad + 1e-9))
    return (rows, cols) if len(rows) else None


def _ref_slab(caster, ix, c, size, yaw, rot=None):
    """Entry distance (inf = miss) and |cos incidence| of the rays ``ix`` on one box."""
    dx, dy, dz = caster.dx[ix], caster.dy[ix], caster.dz[ix]
    if rot is None:
        cy, sy = np.cos(yaw), np.sin(yaw)
        comps = (dx * cy + dy * sy, -dx * sy + dy * cy, dz)
        origin = (-c[0] * cy - c[1] * sy, c[0] * sy - c[1] * cy, -c[2])
    else:
        comps = tuple(rot[0, i] * dx + rot[1, i] * dy + rot[2, i] * dz for i in range(3))
        origin = -(rot.T @ np.asarray(c, np.float64))
    t_near, t_far = np.full(dx.shape, -np.inf), np.full(dx.shape, np.inf)
    face = np.zeros(dx.shape, np.int8)
    for axis, (d, o, h) in enumerate(zip(comps, origin, (size[1] / 2, size[0] / 2, size[2] / 2))):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / d
            t1, t2 = (-h - o) * inv, (h - o) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        par = d == 0
        lo = np.where(par, -np.inf if abs(o) <= h else np.inf, lo)
        hi = np.where(par, np.inf if abs(o) <= h else -np.inf, hi)
        face = np.where(lo > t_near, axis, face)
        t_near, t_far = np.maximum(t_near, lo), np.minimum(t_far, hi)
    t = np.where((t_near <= t_far) & (t_near > 1e-6), t_near, np.inf)
    return t, np.abs(np.choose(face, comps))


def _ref_cast_boxes(caster, boxes, rng, depth, hit, cos_inc):
    """The boxes cast one after another: what ``RayCaster._cast_boxes`` must reproduce."""
    B, A = depth.shape
    n = len(boxes.center)
    box_rays = np.zeros(n, np.int64)
    stamp = np.full(B * A, -1, np.int64)
    for k in range(n):
        rot = _ref_rotation(boxes.yaw[k], boxes.pitch[k], boxes.roll[k]) if (boxes.pitch[k] or boxes.roll[k]) else None
        block = _ref_footprint(caster, boxes.center[k], boxes.size[k], boxes.yaw[k], caster.config.max_range, rot)
        if block is None:
            continue
        rows, cols = block
        ix = np.ix_(rows, cols)
        t, cosk = _ref_slab(caster, ix, boxes.center[k], boxes.size[k], boxes.yaw[k], rot)
        valid = np.isfinite(t)
        if not valid.any():
            continue
        flat = (rows[:, None] * A + cols[None, :])[valid]
        box_rays[k] = int((stamp[flat] != boxes.group[k]).sum())  # rays no earlier part of the group claimed
        stamp[flat] = boxes.group[k]
        if boxes.porosity[k] > 0:
            t = np.where(rng.random(t.shape) < boxes.porosity[k], np.inf, t)
        closer = t < depth[ix]  # strictly closer: a tie keeps the earlier box
        depth[ix] = np.where(closer, t, depth[ix])
        hit[ix] = np.where(closer, k, hit[ix])
        cos_inc[ix] = np.where(closer, cosk, cos_inc[ix])
    return box_rays


def _random_boxes(rng, n=70):
    """Agents of 1-6 parts, structures, boxes around the sensor and beyond range, pitched,
    rolled and porous ones, and exact duplicates (ties)."""
    center = np.column_stack([rng.uniform(-45, 45, n), rng.uniform(-45, 45, n), rng.uniform(-2.0, 3.0, n)])
    center[:4, :2] = rng.uniform(-2, 2, (4, 2))  # around the sensor
    center[4:6, :2] = [[130.0, 5.0], [-3.0, -140.0]]  # beyond range
    center[6] = [0.0, 0.0, -1.0]  # the sensor inside a box's footprint
    size = np.column_stack([rng.uniform(0.2, 4, n), rng.uniform(0.3, 15, n), rng.uniform(0.3, 6, n)])
    group = np.repeat(np.arange(n), rng.integers(1, 7, n))[:n]
    group[-3] = group[10]  # a group met again after others
    tilted = rng.random(n) < 0.35
    boxes = BoxSet(center=center, size=size, yaw=rng.uniform(-np.pi, np.pi, n), reflectivity=rng.uniform(0.05, 0.97, n),
                   roughness=rng.uniform(0, 0.1, n), group=group,
                   porosity=np.where(rng.random(n) < 0.25, rng.uniform(0.2, 0.8, n), 0.0),
                   pitch=np.where(tilted, rng.normal(0, 0.05, n), 0.0), roll=np.where(tilted, rng.normal(0, 0.05, n), 0.0))
    # Exact duplicates of three solid boxes in groups of their own: the later copy never wins a ray.
    dup = np.flatnonzero((boxes.porosity == 0) & (np.hypot(center[:, 0], center[:, 1]) < 30))[8:11]
    fields = ("center", "size", "yaw", "reflectivity", "roughness", "porosity", "pitch", "roll")
    return BoxSet(**{f: np.concatenate([getattr(boxes, f), getattr(boxes, f)[dup]]) for f in fields},
                  group=np.concatenate([group, group.max() + 1 + np.arange(len(dup))])), dup, n + np.arange(len(dup))


@pytest.mark.parametrize("sensor", ["v1", "nuscenes"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_box_cast_equals_per_box_loop(sensor, seed, monkeypatch):
    """Hits, incidence, footprints (``box_rays``, union per group), nearest counts and the
    porosity draws are those of casting the boxes one by one over the ground, byte for byte,
    on a height field with the ego tilted and on the flat world."""
    from ehope.sim.lidar import box_rotation
    from ehope.sim.terrain import GroundView, Road, Terrain

    lidar = LidarConfig.preset(sensor, beams=16, azimuth_steps=542 if sensor == "nuscenes" else 360)
    boxes, orig, dup = _random_boxes(np.random.default_rng(seed))
    ground = tilt = None
    if sensor == "nuscenes":
        terrain = Terrain(roads=(Road("x", 0.0, 10.5, "rural"),), crown=0.02, grade=0.03, wavelength=900.0, cross_grade=0.005)
        ground = GroundView(terrain, np.array([10.0, -2.0, terrain.height(10.0, -2.0)[0] + lidar.mount_height]), 0.3)
        tilt = box_rotation(0.0, 0.02, -0.01)

    def sweep(rng):
        return RayCaster(lidar).cast(boxes, rng, Weather("rain", 0.5), lambda x, y: np.full(x.shape, 0.1),
                                     ground=ground, tilt=tilt)

    rng_got, rng_want = np.random.default_rng(seed), np.random.default_rng(seed)
    got = sweep(rng_got)
    monkeypatch.setattr(RayCaster, "_cast_boxes", _ref_cast_boxes)
    every_ground_hit = RayCaster._ground_hits  # and the ground refined on every ray it meets
    monkeypatch.setattr(RayCaster, "_ground_hits", lambda self, ground, nearer=None: every_ground_hit(self, ground))
    want = sweep(rng_want)
    assert _digest(got) == _digest(want)
    assert rng_got.bit_generator.state == rng_want.bit_generator.state  # same draws, same order
    # The scene exercises what the batching must keep: ties, porous and tilted boxes, parts.
    assert (want.box_rays[dup] == want.box_rays[orig]).all() and want.box_rays[dup].sum() > 0
    assert (want.box_nearest[dup] == 0).all()
    assert want.box_nearest[(boxes.porosity > 0) & (want.box_rays > 0)].sum() > 0
    assert want.box_nearest[boxes.pitch != 0].sum() > 0
    assert (want.box_rays[np.bincount(boxes.group)[boxes.group] > 1] > 0).any()
    k = np.flatnonzero(boxes.pitch != 0)
    assert np.array_equal(box_rotation(boxes.yaw[k], boxes.pitch[k], boxes.roll[k]),
                          [_ref_rotation(boxes.yaw[i], boxes.pitch[i], boxes.roll[i]) for i in k])
