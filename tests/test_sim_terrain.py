"""World 3's ground and clutter (ehope.sim.terrain, ehope.sim.lidar): the height field and its
cast, everything standing on it, the ego's own body, porous foliage, pitched slabs."""
from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import ehope.sim.dataset as ds
from ehope.geometry import quaternion_to_rotation
from ehope.sim.lidar import BoxSet, LidarConfig, RayCaster
from ehope.sim.scenarios import LONGTAIL_SCENARIOS, build_scene
from ehope.sim.terrain import GroundView, Road, Terrain, Verge, scene_terrain

EMPTY = BoxSet(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0))


def _rural(seed=3) -> Terrain:
    rng = np.random.default_rng(seed)
    return Terrain(roads=(Road("x", 0.0, 10.5, "rural"),), crown=0.02, grade=0.03, wavelength=900.0, phase=0.4,
                   cross_grade=0.005, verges=((Verge.draw(rng), Verge.draw(rng)),))


def _view(terrain, x=10.0, y=-5.25, yaw=0.3, height=1.84):
    return GroundView(terrain, np.array([x, y, terrain.height(x, y)[0] + height]), yaw)


# -- the height field -------------------------------------------------------------------

def test_crown_falls_to_the_edges_and_rural_verges_drop_beyond():
    t = scene_terrain(build_scene(LONGTAIL_SCENARIOS[0], "s", np.random.default_rng(0), 5, 0.1),
                      np.random.default_rng(1))
    road = t.roads[0]
    assert road.axis == "x" and road.verge == "rural" and road.half_width > 10  # read off the guard rails
    x = np.full(5, 40.0)
    lat = np.array([0.0, 3.0, -3.0, road.half_width - 0.01, -(road.half_width - 0.01)])
    h = t.height(x, lat)[0]
    assert h[0] > h[1] and h[0] > h[2] and h[1] > h[3] and h[2] > h[4]  # the crown
    cross = t.cross_grade * lat
    assert np.allclose(h[0] - (h[3:] - cross[3:]), t.crown * (road.half_width - 0.01), atol=1e-9)
    far = t.height(np.full(2, 40.0), np.array([road.half_width + 12.0, -road.half_width - 12.0]))[0]
    lowest = [min(v.z) for v in t.verges[0]]
    assert all(low < -0.3 for low in lowest)  # a ditch or an embankment 0.3-1.5 m down each side
    assert far.min() < h[0] + 0.3  # the ground beyond is not above the road
    assert t.roughness(40.0, 0.0) < t.roughness(40.0, road.half_width + 3)  # grass is rougher than asphalt
    urban = scene_terrain(build_scene(LONGTAIL_SCENARIOS[8], "u", np.random.default_rng(0), 5, 0.1),
                          np.random.default_rng(1))
    assert urban.roads[0].verge == "urban" and urban.verges == ()


def test_gradient_is_the_height_fields_derivative():
    t = _rural()
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-50, 50, 400), rng.uniform(-25, 25, 400)
    _, gx, gy = t.height(x, y)
    e = 1e-5
    num_x = (t.height(x + e, y)[0] - t.height(x - e, y)[0]) / (2 * e)
    num_y = (t.height(x, y + e)[0] - t.height(x, y - e)[0]) / (2 * e)
    smooth = np.abs(num_y - gy) < 1e-4  # off the kinks
    assert smooth.mean() > 0.95 and np.allclose(gx, num_x, atol=1e-6)


@pytest.mark.parametrize("pitch", [0.0, 1.39])
def test_height_field_cast_matches_a_brute_force_march(pitch):
    """Every ground hit lies on the ground (within 1 cm) and no ray passed more than 1 cm
    below the ground before it (a tangency may count either way), against a 2 cm march."""
    terrain = _rural()
    view = _view(terrain)
    rc = RayCaster(LidarConfig.preset("nuscenes", azimuth_steps=360, mount_pitch_deg=pitch))
    depth, cos_inc, _ = rc._ground_hits(view)
    sub = (slice(None), slice(None, None, 3))
    dx, dy, dz, t_ours = rc.dx[sub], rc.dy[sub], rc.dz[sub], depth[sub]

    def gap(t):
        return dz * t - view.height(dx * t, dy * t, grad=False)[0]

    hit = np.isfinite(t_ours) & (t_ours < 60)
    assert hit.sum() > 2000
    assert np.abs(gap(np.where(hit, t_ours, 1.0))[hit]).max() < 0.01
    deepest = np.zeros(dx.shape)
    for t in np.arange(0.5, 62.0, 0.02):
        before = t < np.where(np.isfinite(t_ours), t_ours, np.inf) - 0.02
        deepest = np.where(before, np.minimum(deepest, gap(t)), deepest)
    assert deepest.min() > -0.01
    assert (cos_inc[np.isfinite(depth)] <= 1.0 + 1e-9).all()


def test_pitched_slab_is_cast_on_its_plane():
    """A thin slab pitched and rolled with a slope: its hits lie on the tilted top face."""
    pitch, roll = 0.05, -0.03
    box = BoxSet(center=np.array([[12.0, 3.0, -1.8]]), size=np.array([[6.0, 10.0, 0.1]]), yaw=np.array([0.4]),
                 reflectivity=np.array([0.3]), pitch=np.array([pitch]), roll=np.array([roll]))
    lidar = LidarConfig(beams=32, azimuth_steps=720, range_noise=1e-9, dropout=0.0)
    s = RayCaster(lidar).cast(box, np.random.default_rng(0))
    pts = s.points[s.hit_box == 0, :3].astype(np.float64)
    assert len(pts) > 50
    normal = box.rotation(0)[:, 2]
    top = box.center[0] + normal * 0.05
    assert np.abs((pts - top) @ normal).max() < 2e-3
    flat = RayCaster(lidar).cast(BoxSet(box.center, box.size, box.yaw, box.reflectivity), np.random.default_rng(0))
    assert len(flat.points) != len(s.points) or not np.array_equal(flat.points, s.points)


# -- the ego's body ---------------------------------------------------------------------

def test_ego_body_gives_the_near_records_of_the_real_files():
    s = RayCaster(LidarConfig.preset("nuscenes")).cast(EMPTY, np.random.default_rng(0))
    rho = np.linalg.norm(s.points[:, :3], axis=1)
    body = s.hit_box == -4
    # The real LIDAR_TOP sweep: 8,029 records within 1 m (no returns and the ego's body); the
    # long-tail suite's sweeps hold about 3,900 lost rays there, the roof the rest.
    assert 3500 < (body & (rho < 1.0)).sum() < 5000
    assert (body & (rho >= 1.0)).sum() < 1000  # few body returns beyond 1 m, where the loader keeps them
    assert (s.points[body, 3] > 0).mean() > 0.99 and np.median(s.points[body, 3]) < 20  # dim painted metal
    assert (s.points[body, 2] < -0.3).all()  # the roof below the sensor
    for name in ("kitti", "v1"):
        assert not (RayCaster(LidarConfig.preset(name)).cast(EMPTY, np.random.default_rng(0)).hit_box == -4).any()


# -- porous foliage ---------------------------------------------------------------------

def _hedge_and_car(porosity):
    return BoxSet(center=np.array([[8.0, 0.0, -0.8], [14.0, 0.0, -1.0]]), size=np.array([[6.0, 1.0, 2.0], [2.0, 4.5, 1.6]]),
                  yaw=np.array([0.0, np.pi / 2]), reflectivity=np.array([0.2, 0.4]), porosity=np.array([porosity, 0.0]))


def test_porosity_zero_is_solid_and_p_lets_about_p_of_the_rays_through():
    lidar = LidarConfig(beams=32, azimuth_steps=1000, dropout=0.0)
    solid = RayCaster(lidar).cast(_hedge_and_car(0.0), np.random.default_rng(4))
    plain = RayCaster(lidar).cast(BoxSet(*(getattr(_hedge_and_car(0.0), k) for k in ("center", "size", "yaw", "reflectivity"))),
                                  np.random.default_rng(4))
    for a, b in ((solid.points, plain.points), (solid.hit_box, plain.hit_box), (solid.box_nearest, plain.box_nearest)):
        assert np.array_equal(a, b)
    p = 0.4
    porous = RayCaster(lidar).cast(_hedge_and_car(p), np.random.default_rng(4))
    n = solid.box_rays[0]
    assert porous.box_rays.tolist() == solid.box_rays.tolist()  # the footprints do not change
    passed = n - porous.box_nearest[0]
    assert n > 500 and abs(passed - p * n) < 4 * np.sqrt(n * p * (1 - p))  # binomial, 4 sigma
    assert porous.box_nearest[1] > solid.box_nearest[1]  # the car behind the hedge is seen through it


# -- everything on the terrain, in a rendered data set ------------------------------------

SMALL = LidarConfig.preset("nuscenes", beams=16, azimuth_steps=360)
PICK = ["highway_light_traffic", "urban_busy_sidewalks"]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    hits, specs = {}, {}
    real = ds.render_scene

    def recording(spec, *args, **kwargs):
        specs[spec.name] = spec
        for f, frame in enumerate(real(spec, *args, **kwargs)):
            hits[spec.name, f] = frame[-1].copy()
            yield frame

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ds, "render_scene", recording)
        root = ds.generate_dataset(tmp_path_factory.mktemp("terrain"), "longtail", frames=3, lidar=SMALL,
                                   progress=False, scenarios=PICK)
    return root, hits, specs


@functools.cache
def _placement(spec_index, seed):
    rng = np.random.default_rng([seed, 1, spec_index])
    plan = ds.plan_suite("longtail", None, seed, [LONGTAIL_SCENARIOS[spec_index].name])[0]
    build_scene(plan.scenario, plan.name, rng, 3, 0.1)
    return ds._scene_transform(rng)


def _local(spec_index, seed, xy):
    """Global xy → the scene frame, by the writer's placement of scene ``spec_index``."""
    theta, offset = _placement(spec_index, seed)
    c, s = np.cos(theta), np.sin(theta)
    d = np.asarray(xy, np.float64) - offset
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], -1), theta


def test_labels_and_ego_stand_on_the_terrain(rendered):
    root, _, specs = rendered
    tables = {n: json.loads((Path(root) / ds.VERSION / f"{n}.json").read_text())
              for n in ("sample_annotation", "instance", "ego_pose", "sample_data", "sample", "scene")}
    assert json.loads((Path(root) / ".ehope_sim" / "manifest.json").read_text())["terrain"] is True
    scene_of_sample = {s["token"]: s["scene_token"] for s in tables["sample"]}
    name_of_scene = {s["token"]: s["name"] for s in tables["scene"]}
    checked = 0
    for ann in tables["sample_annotation"]:
        name = name_of_scene[scene_of_sample[ann["sample_token"]]]
        spec, index = specs[name], int(name.rsplit("-", 1)[1])
        k = next(i for i in range(len(spec.agents)) if ds.token("longtail", 0, name, "instance", i) == ann["instance_token"])
        a = spec.agents[k]
        xy, _ = _local(index, 0, ann["translation"][:2])
        ground = spec.terrain.height(xy[0], xy[1])[0]
        bottom = ann["translation"][2] - a.size[2] / 2  # the object's geometric bottom
        assert min(abs(bottom - ground), abs(bottom - ground - 0.15)) < 0.01  # on the road, or a sidewalk's top
        checked += 1
    assert checked > 50
    tilts = []
    for sd, pose in zip(tables["sample_data"], tables["ego_pose"]):
        name = name_of_scene[scene_of_sample[sd["sample_token"]]]
        spec, index = specs[name], int(name.rsplit("-", 1)[1])
        xy, theta = _local(index, 0, pose["translation"][:2])
        z, pitch, roll = spec.terrain.attitude(xy[0], xy[1], float(np.arctan2(*quaternion_to_rotation(pose["rotation"])[1::-1, 0])) - theta)
        assert abs(pose["translation"][2] - z) < 0.01
        up = quaternion_to_rotation(pose["rotation"])[:, 2]
        tilts.append(np.degrees(np.arccos(up[2])))
        assert abs(np.degrees(np.arccos(up[2])) - np.degrees(np.hypot(pitch, roll))) < 0.05
    assert max(tilts) > 0.3  # the ego leans with the crown and the grade


def test_terrain_boxes_hold_their_hits_and_count_as_the_devkit(rendered):
    from nuscenes import NuScenes
    from nuscenes.utils.geometry_utils import points_in_box

    from tests.test_sim_labels import _key_frames

    root, hits, _ = rendered
    nusc = NuScenes(version=ds.VERSION, dataroot=str(root), verbose=False)
    agree = total = own_in = own_all = 0
    for name, f, pc, boxes in _key_frames(nusc):
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            k = next(i for i in range(10_000) if ds.token("longtail", 0, name, "instance", i) == ann["instance_token"])
            inside = points_in_box(box, pc.points[:3])
            own = hits[name, f] == k
            if own.any():
                agree += int(inside.sum()) == ann["num_lidar_pts"]
                total += 1
            else:  # hidden: 0, so the devkit's "no points" filter drops it (ground may lie in its box)
                assert ann["num_lidar_pts"] == 0
            own_in += int((inside & own).sum())
            own_all += int(own.sum())
    assert total > 50 and agree == total and own_all > 500 and own_in == own_all


def test_terrain_render_is_deterministic(tmp_path):
    def digest(out):
        ds.generate_dataset(out, "longtail", frames=2, lidar=LidarConfig.preset("nuscenes", beams=8, azimuth_steps=120),
                            progress=False, scenarios=["highway_light_traffic"])
        h = hashlib.sha256()
        for p in sorted(Path(out).rglob("*.bin")) + sorted((Path(out) / ds.VERSION).glob("*.json")):
            h.update(p.read_bytes())
        return h.hexdigest()

    assert digest(tmp_path / "a") == digest(tmp_path / "b")
