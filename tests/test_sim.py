"""The embedded world: ray casting, determinism, devkit compatibility, resumable writing."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ehope.data.side_table import load_side_table, occlusion_intervals
from ehope.errors import ConfigError
from ehope.io import OutputExistsError
from ehope.sim import LidarConfig, RayCaster, Weather, generate_dataset
from ehope.sim.dataset import TABLES, VERSION
from ehope.sim.lidar import BoxSet

TINY = LidarConfig(beams=16, azimuth_steps=360)


def _boxes(*rows):
    """rows of (x, y, z, w, l, h, yaw) in the LiDAR frame."""
    a = np.array(rows, float).reshape(-1, 7)
    return BoxSet(a[:, :3], a[:, 3:6], a[:, 6], np.full(len(a), 0.5))


# ----------------------------------------------------------------------------------------
# Ray casting
# ----------------------------------------------------------------------------------------

def test_object_fully_behind_a_box_gets_no_points():
    caster = RayCaster(LidarConfig(beams=32, azimuth_steps=1000, dropout=0.0))
    h = caster.config.mount_height
    truck = (6.0, 0.0, 1.8 - h, 3.0, 10.0, 3.6, np.pi / 2)  # across the line of sight, 6 m ahead
    car = (15.0, 0.0, 0.8 - h, 1.9, 4.5, 1.6, 0.0)  # 15 m ahead, inside the truck's shadow
    alone = caster.cast(_boxes(car), np.random.default_rng(0))
    both = caster.cast(_boxes(truck, car), np.random.default_rng(0))
    assert alone.box_points[0] > 50
    assert both.box_points[1] == 0
    assert both.box_points[0] > 100
    # Its unoccluded footprint is still known (visibility = 0 %).
    assert both.box_rays[1] == alone.box_rays[0]


def test_hits_lie_on_the_box_surface_and_ground():
    cfg = LidarConfig(beams=16, azimuth_steps=360, range_noise=0.0, dropout=0.0)
    caster = RayCaster(cfg)
    box = (8.0, 2.0, 1.0 - cfg.mount_height, 2.0, 4.0, 2.0, 0.3)
    sw = caster.cast(_boxes(box), np.random.default_rng(0))
    on_box = sw.points[sw.hit_box == 0, :3].astype(float)
    c, s = np.cos(0.3), np.sin(0.3)
    d = on_box - np.array(box[:3])
    local = np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], -1)
    half = np.array([2.0, 1.0, 1.0])
    assert np.all(np.abs(local) <= half + 1e-3)
    assert np.all(np.isclose(np.abs(local), half, atol=1e-3).any(axis=1))  # on a face
    ground = sw.points[sw.hit_box == -1]
    assert np.allclose(ground[:, 2], -cfg.mount_height, atol=1e-3)
    assert np.all(np.hypot(ground[:, 0], ground[:, 1]) <= cfg.max_range + 1e-3)
    # Ring index = beam; intensity in 0..255.
    assert set(np.unique(sw.points[:, 4])) <= set(range(cfg.beams))
    assert sw.points[:, 3].min() >= 0 and sw.points[:, 3].max() <= 255


@settings(max_examples=25, deadline=None)
@given(x=st.floats(-40, 40), y=st.floats(-40, 40), yaw=st.floats(-np.pi, np.pi), w=st.floats(0.3, 3.0),
       l=st.floats(0.3, 12.0))
def test_footprint_culling_never_misses_a_hit(x, y, yaw, w, l):
    """The angular sub-grid a box is tested on contains every ray that meets it."""
    cfg = LidarConfig(beams=8, azimuth_steps=90, dropout=0.0, range_noise=0.0)
    caster = RayCaster(cfg)
    if np.hypot(x, y) < 0.5 * np.hypot(w, l) + 0.3:
        return
    c = np.array([x, y, 0.9 - cfg.mount_height])
    size = np.array([w, l, 1.8])
    rows, cols = np.arange(cfg.beams), np.arange(cfg.azimuth_steps)
    t_all, _ = caster._slab(np.ix_(rows, cols), c, size, yaw)
    block = caster._footprint(c, size, yaw, cfg.max_range)
    n_all = int(np.isfinite(t_all).sum())
    if block is None:
        assert n_all == 0
        return
    t_blk, _ = caster._slab(np.ix_(*block), c, size, yaw)
    assert int(np.isfinite(t_blk).sum()) == n_all


def test_weather_adds_near_returns_and_loses_far_ones():
    caster = RayCaster(TINY)
    wall = _boxes((40.0, 0.0, 0.0, 60.0, 1.0, 10.0, 0.0))
    clear = caster.cast(wall, np.random.default_rng(0))
    fog = caster.cast(wall, np.random.default_rng(0), Weather("fog", 1.0))
    assert (fog.hit_box == -2).sum() > 0 and (clear.hit_box == -2).sum() == 0
    assert fog.box_points[0] < 0.5 * clear.box_points[0]
    far_clear = clear.points[clear.hit_box == 0, 3].mean()
    far_fog = fog.points[fog.hit_box == 0, 3].mean()
    assert far_fog < far_clear  # intensity loss
    assert Weather("fog", 1.0).noise_level() > Weather("rain", 0.3).noise_level() > Weather().noise_level()


def test_lidar_config_rejects_bad_values():
    with pytest.raises(ConfigError):
        LidarConfig(beams=0)
    with pytest.raises(ConfigError):
        LidarConfig(max_range=0.5)


# ----------------------------------------------------------------------------------------
# The dataset
# ----------------------------------------------------------------------------------------

def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and ".ehope_sim" not in p.parts:
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    kw = dict(scenes=2, frames=4, lidar=TINY, progress=False)
    a = generate_dataset(tmp_path / "a", "train", seed=3, **kw)
    b = generate_dataset(tmp_path / "b", "train", seed=3, **kw)
    c = generate_dataset(tmp_path / "c", "train", seed=4, **kw)
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)
    lt = dict(frames=3, lidar=TINY, progress=False, scenarios=["weather_snow_urban"])
    assert _digest(generate_dataset(tmp_path / "d", "longtail", **lt)) == _digest(
        generate_dataset(tmp_path / "e", "longtail", **lt))


def test_all_tables_and_layout(tiny_dataroot):
    root = Path(tiny_dataroot)
    for name in TABLES:
        assert (root / VERSION / f"{name}.json").is_file(), name
    splits = json.loads((root / "splits.json").read_text())
    assert splits == json.loads((root / VERSION / "splits.json").read_text())
    assert set(splits) == {"synth_train", "synth_val"} and splits["synth_val"]
    sd = json.loads((root / VERSION / "sample_data.json").read_text())
    pts = np.fromfile(root / sd[0]["filename"], np.float32)
    assert pts.size % 5 == 0 and pts.size > 0


def test_devkit_loads_and_links(tiny_dataroot):
    from nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(tiny_dataroot), verbose=False)
    assert len(nusc.scene) == 6
    scene = nusc.scene[0]
    sample = nusc.get("sample", scene["first_sample_token"])
    n = 1
    while sample["next"]:
        sample = nusc.get("sample", sample["next"])
        n += 1
    assert n == scene["nbr_samples"]
    # Points written in the LiDAR frame; the devkit's calibration puts the ground at z = 0 in the ego frame.
    from nuscenes.utils.data_classes import LidarPointCloud
    from pyquaternion import Quaternion

    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(str(Path(tiny_dataroot) / sd["filename"]))
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    pc.translate(np.array(cs["translation"]))
    z = pc.points[2]
    assert np.median(z[z < 0.3]) == pytest.approx(0.0, abs=0.05)
    # Instance chains and velocities work through the devkit.
    inst = nusc.instance[0]
    ann = nusc.get("sample_annotation", inst["first_annotation_token"])
    k = 1
    while ann["next"]:
        ann = nusc.get("sample_annotation", ann["next"])
        k += 1
    assert k == inst["nbr_annotations"]
    assert np.all(np.isfinite(nusc.box_velocity(inst["first_annotation_token"])[:2]))


def test_num_lidar_pts_matches_points_in_boxes(tiny_dataroot):
    """num_lidar_pts is the devkit's count of the sweep's points in the box (world v2; the
    full check over a whole world is tests/test_sim_labels.py)."""
    from nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    nusc = NuScenes(version=VERSION, dataroot=str(tiny_dataroot), verbose=False)
    sample = nusc.sample[5]
    sd_token = sample["data"]["LIDAR_TOP"]
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sd_token))
    _, boxes, _ = nusc.get_sample_data(sd_token)  # boxes in the sensor frame
    checked = 0
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        if ann["num_lidar_pts"] < 10:
            continue
        assert int(points_in_box(box, pc.points[:3]).sum()) == ann["num_lidar_pts"]
        box.wlh = box.wlh + 0.1  # a larger box holds at least those points
        inside = int(points_in_box(box, pc.points[:3]).sum())
        assert inside >= 0.9 * ann["num_lidar_pts"]
        checked += 1
    assert checked > 0


def _gt_results(nusc, split, perturb=None, rng=None):
    from nuscenes.eval.common.loaders import get_samples_of_custom_split

    results = {}
    for tok in get_samples_of_custom_split(split, nusc):
        boxes = []
        for ann_tok in nusc.get("sample", tok)["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            from nuscenes.eval.detection.utils import category_to_detection_name

            name = category_to_detection_name(ann["category_name"])
            # A perfect detector cannot see 0-point boxes; the devkit drops them from the ground truth.
            if name is None or ann["num_lidar_pts"] == 0:
                continue
            attr = nusc.get("attribute", ann["attribute_tokens"][0])["name"] if ann["attribute_tokens"] else ""
            t = list(ann["translation"])
            if perturb is not None:
                t[0] += float(rng.normal(0, perturb))
                t[1] += float(rng.normal(0, perturb))
            boxes.append({"sample_token": tok, "translation": t, "size": ann["size"], "rotation": ann["rotation"],
                          "velocity": list(nusc.box_velocity(ann_tok)[:2]), "detection_name": name,
                          "detection_score": 1.0, "attribute_name": attr})
        for b in boxes:
            b["velocity"] = [0.0 if np.isnan(v) else float(v) for v in b["velocity"]]
        results[tok] = boxes
    return {"meta": {"use_lidar": True, "use_camera": False, "use_radar": False, "use_map": False,
                     "use_external": False}, "results": results}


def _evaluate(nusc, split, results, tmp_path):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results))
    ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), split, str(tmp_path / "eval"),
                       verbose=False)
    metrics, _ = ev.evaluate()
    return metrics, ev


def test_detection_eval_round_trip(tiny_longtail, tmp_path):
    """Ground truth as predictions scores mAP = 1 on the classes present; noisy boxes score less."""
    from nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(tiny_longtail), verbose=False)
    metrics, ev = _evaluate(nusc, "longtail", _gt_results(nusc, "longtail"), tmp_path / "gt")
    present = {b.detection_name for toks in ev.gt_boxes.boxes.values() for b in toks}
    assert len(present) >= 4
    for name in present:
        assert metrics.get_label_ap(name, 2.0) == pytest.approx(1.0)
        assert metrics.mean_dist_aps[name] == pytest.approx(1.0)
    noisy, _ = _evaluate(nusc, "longtail", _gt_results(nusc, "longtail", 0.6, np.random.default_rng(0)),
                         tmp_path / "noisy")
    # 0.6 m noise per axis: most boxes miss the 0.5 m threshold, few miss 4 m.
    aps = noisy.mean_dist_aps
    for name in present:
        assert aps[name] < 0.85
        assert noisy.get_label_ap(name, 0.5) < noisy.get_label_ap(name, 4.0)
    assert noisy.mean_ap < metrics.mean_ap


def test_side_table_occlusion_and_rules(tiny_longtail):
    side = load_side_table(tiny_longtail)
    fam = {sc.scenario: sc.family for sc in side.scenes}
    assert fam["occlusion_parked_car_truck_solo"] == "occlusion"
    events = side.events(5.0)
    assert any(e.category == "car" and e.hidden_frames >= 51 and e.duration_s > 5.0 for e in events)
    occ = next(sc for sc in side.scenes if sc.family == "occlusion")
    ev = next(e for e in events if e.scene_name == occ.scene_name)
    k = occ.instance_tokens.index(ev.instance_token)
    m = occ.points_matrix()[:, k]
    i0 = occ.timestamps.index(ev.start_timestamp)
    assert m[i0 - 1] >= 1 and np.all(m[i0:i0 + ev.hidden_frames] == 0) and m[i0 + ev.hidden_frames] >= 1
    # The construction zone: rules become active once the ego passes the sign, and the sign is seen brightly.
    con = next(sc for sc in side.scenes if sc.family == "construction")
    kinds = [{r.kind for r in fr} for fr in con.rules]
    assert not kinds[0] and {"lane_closure", "speed_limit"} in kinds
    limit = next(r.value for fr in con.rules for r in fr if r.kind == "speed_limit")
    assert limit == 40.0
    assert max(con.structure_points["sign-speed-limit"]) > 0
    assert all(0 <= v <= 1 for v in con.noise_level)


def test_construction_sign_is_retroreflective(tiny_longtail):
    from nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(tiny_longtail), verbose=False)
    side = load_side_table(tiny_longtail)
    con = next(sc for sc in side.scenes if sc.family == "construction")
    f = int(np.argmax(con.structure_points["sign-speed-limit"]))
    sd = nusc.get("sample_data", nusc.get("sample", con.sample_tokens[f])["data"]["LIDAR_TOP"])
    pts = np.fromfile(Path(tiny_longtail) / sd["filename"], np.float32).reshape(-1, 5)
    bright = (pts[:, 3] > 200).sum()
    assert bright >= con.structure_points["sign-speed-limit"][f] * 0.8


def test_occlusion_intervals_from_counts():
    counts = np.array([[3, -1], [0, 0], [0, 2], [5, 0], [0, 0], [0, -1]])
    ts = [0, 100_000, 200_000, 300_000, 400_000, 500_000]
    out = occlusion_intervals(counts, ts, list("abcdef"), "s", ["i0", "i1"], ["car", "bus"])
    assert len(out) == 1  # i0 frames 1-2 (bounded by 3 and 5); frames 4-5 never reappear; i1 never starts seen
    o = out[0]
    assert (o.hidden_frames, o.duration_s, o.last_visible_sample, o.reappear_sample) == (2, 0.2, "a", "d")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-1, 3), min_size=1, max_size=40))
def test_occlusion_intervals_are_bounded_runs_of_zeros(col):
    counts = np.array(col)[:, None]
    ts = [100_000 * i for i in range(len(col))]
    out = occlusion_intervals(counts, ts, [str(i) for i in range(len(col))], "s", ["i"], ["car"])
    hidden = 0
    for o in out:
        i, j = ts.index(o.start_timestamp), ts.index(o.reappear_timestamp)
        assert col[i - 1] >= 1 and col[j] >= 1 and all(c == 0 for c in col[i:j])
        assert o.hidden_frames == j - i and o.duration_s == pytest.approx(0.1 * (j - i))
        hidden += j - i
    # Every bounded run of zeros is found exactly once.
    s = "".join("v" if c >= 1 else ("0" if c == 0 else "x") for c in col)
    import re
    assert len(out) == len(re.findall(r"(?<=v)0+(?=v)", s))


def test_hidden_annotations_have_no_points_and_low_visibility(tiny_longtail):
    from nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(tiny_longtail), verbose=False)
    side = load_side_table(tiny_longtail)
    ev = side.events(5.0)[0]
    sc = side.scene_of_sample(ev.last_visible_sample)
    i0 = sc.timestamps.index(ev.start_timestamp)
    for tok in sc.sample_tokens[i0:i0 + ev.hidden_frames]:
        ann = next(nusc.get("sample_annotation", a) for a in nusc.get("sample", tok)["anns"]
                   if nusc.get("sample_annotation", a)["instance_token"] == ev.instance_token)
        assert ann["num_lidar_pts"] == 0 and ann["visibility_token"] == "1"
    vis = {a["visibility_token"] for a in nusc.sample_annotation}
    assert vis <= {"1", "2", "3", "4"} and "4" in vis


def test_families_differ_in_agent_counts(tiny_dataroot):
    side = load_side_table(tiny_dataroot)
    per = {sc.family: float((sc.points_matrix() >= 0).sum(1).mean()) for sc in side.scenes}
    assert set(per) == {"highway", "urban", "intersection", "construction", "weather", "occlusion"}
    assert per["urban"] > per["highway"]
    assert per["intersection"] > per["occlusion"]
    assert len({round(v) for v in per.values()}) >= 4


def test_resume_after_interruption(tmp_path, monkeypatch):
    import ehope.sim.dataset as ds

    kw = dict(scenes=3, frames=3, lidar=TINY, progress=False)
    ref = generate_dataset(tmp_path / "ref", "train", **kw)
    real = ds.write_scene
    calls = []
    crash = [True]

    def flaky(out, plan, *a, **k):
        calls.append(plan.name)
        if crash[0] and len(calls) == 2:
            raise RuntimeError("simulated crash")
        return real(out, plan, *a, **k)

    monkeypatch.setattr(ds, "write_scene", flaky)
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate_dataset(tmp_path / "run", "train", **kw)
    assert not (tmp_path / "run" / VERSION / "scene.json").exists()
    calls.clear()
    crash[0] = False
    generate_dataset(tmp_path / "run", "train", **kw)  # resumes: only the unfinished scenes
    assert len(calls) == 2
    assert _digest(tmp_path / "run") == _digest(ref)


def test_existing_output_needs_force(tmp_path):
    kw = dict(scenes=1, frames=2, lidar=TINY, progress=False)
    out = generate_dataset(tmp_path / "d", "train", **kw)
    with pytest.raises(OutputExistsError):
        generate_dataset(out, "train", **kw)
    with pytest.raises(OutputExistsError):
        generate_dataset(out, "train", seed=1, **kw)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        generate_dataset(tmp_path / "other", "train", **kw)
    generate_dataset(out, "train", seed=1, force=True, **kw)
    assert load_side_table(out).generator["seed"] == 1


def test_cli_simulate(tmp_path, capsys):
    from ehope.cli import main

    out = tmp_path / "cli"
    args = ["simulate", "--suite", "longtail", "--scenes", "1", "--frames", "2", "--beams", "8",
            "--azimuth-steps", "90", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    assert (out / VERSION / "scene.json").is_file()
    assert main(args) == 2  # exists, no --force
    assert "--force" in capsys.readouterr().err
    assert main(args + ["--force"]) == 0
    assert main(["simulate", "--out", str(tmp_path / "x"), "--frames", "1"]) == 2
    assert main(["simulate", "--out", str(tmp_path / "y"), "--scenario", "no_such_scenario"]) == 2
    assert "no_such_scenario" in capsys.readouterr().err


def test_vehicle_shapes_and_visibility():
    """A car is cast as body + cabin: high points only over the cabin; unoccluded = visibility 4."""
    from ehope.sim.dataset import render_scene
    from ehope.sim.shapes import agent_parts
    from ehope.sim.world import SceneSpec, static_track

    rng = np.random.default_rng(0)
    car = static_track("vehicle.car", (9.0, 6.0), 0.0, 1, rng, size=(1.9, 4.6, 1.6))
    hidden = static_track("vehicle.car", (30.0, 20.0), np.pi / 4, 1, rng, size=(1.9, 4.6, 1.6))
    wall = static_track("vehicle.bus.rigid", (20.0, 13.0), np.arctan2(20 - 0, 30 - 0.94), 1, rng,
                        size=(2.9, 12.0, 3.4))  # a bus between the sensor and the second car
    spec = SceneSpec("s", "t", "t", "", 1, 0.1, np.zeros((1, 2)), np.zeros(1), [car, hidden, wall], [])
    lidar = LidarConfig(beams=64, azimuth_steps=2000, dropout=0.0, range_noise=0.0)
    pts, _, counts, vis, _, _, point_agent = next(render_scene(spec, lidar, RayCaster(lidar), rng))
    xyz = pts[:, :3] @ lidar.lidar_to_ego()[:3, :3].T + lidar.lidar_to_ego()[:3, 3]
    on_car = (np.abs(xyz[:, 0] - 9.0) < 2.35) & (np.abs(xyz[:, 1] - 6.0) < 1.0) & (xyz[:, 2] > 1e-3)  # not ground
    high = on_car & (xyz[:, 2] > 0.6 * 1.6)
    # The cabin: the parts that rise above 0.6 of the height (ehope.sim.shapes), along the car's x.
    parts = agent_parts(car, 1)
    tall = parts.at(0)[:, 2] + parts.size[:, 2] / 2 > 0.6 * 1.6
    cabin_lo = 9.0 + float((parts.at(0)[tall, 0] - parts.size[tall, 1] / 2).min())
    cabin_hi = 9.0 + float((parts.at(0)[tall, 0] + parts.size[tall, 1] / 2).max())
    assert cabin_hi - cabin_lo < 0.7 * 4.6  # bonnet and boot are lower than the cabin
    assert high.sum() > 20 and np.all((xyz[high, 0] > cabin_lo - 0.05) & (xyz[high, 0] < cabin_hi + 0.05))
    assert abs(int(counts[0]) - int(on_car.sum())) <= 0.01 * counts[0]  # a few hits at z = 0 look like ground
    assert vis[0] == 4 and counts[1] == 0 and vis[1] == 1
    assert [int((point_agent == k).sum()) for k in range(3)] == [int(c) for c in counts]  # per-point owner of the hits


# ----------------------------------------------------------------------------------------
# Scenes with a length of their own (Scenario.frames)
# ----------------------------------------------------------------------------------------

LONG = "occlusion_bus_stop"  # long-tail slot 23: 150 frames at the standard 100
SHORT = "weather_snow_urban"  # slot 40: the suite's length


def _manifest_of(root: Path) -> dict:
    return json.loads((root / ".ehope_sim" / "manifest.json").read_text())


def _samples_on_disk(root: Path) -> set[str]:
    return {f"samples/LIDAR_TOP/{p.name}" for p in (root / "samples" / "LIDAR_TOP").iterdir()}


def test_a_long_scenario_renders_its_own_length(tmp_path, monkeypatch):
    import ehope.sim.dataset as ds
    from ehope.data.loader import NuScenesFrames
    from ehope.data.summary import summarize_dataset
    from ehope.sim.scenarios import LONGTAIL_SCENARIOS, scene_frames

    long_sc = next(s for s in LONGTAIL_SCENARIOS if s.name == LONG)
    assert long_sc.frames == 150 and scene_frames(long_sc, 10) == 15
    totals, real_bar = [], ds.tqdm

    def bar(*a, total, **k):
        totals.append(total)
        return real_bar(*a, total=total, **k)

    monkeypatch.setattr(ds, "tqdm", bar)
    root = generate_dataset(tmp_path / "d", "longtail", frames=10, lidar=TINY, progress=False,
                            scenarios=[LONG, SHORT])
    scenes = {s["name"]: s for s in json.loads((root / VERSION / "scene.json").read_text())}
    assert {n: s["nbr_samples"] for n, s in scenes.items()} == {"longtail-0023": 15, "longtail-0040": 10}
    samples = json.loads((root / VERSION / "sample.json").read_text())
    per_scene = {n: sum(s["scene_token"] == sc["token"] for s in samples) for n, sc in scenes.items()}
    assert per_scene == {"longtail-0023": 15, "longtail-0040": 10}
    sd = json.loads((root / VERSION / "sample_data.json").read_text())
    assert _samples_on_disk(root) == {r["filename"] for r in sd} and len(sd) == 25 and totals == [25]
    manifest = _manifest_of(root)
    assert manifest["frames"] == 10 and manifest["scene_frames"] == {"longtail-0023": 15} and manifest["complete"]
    side = {sc.scene_name: sc for sc in load_side_table(root).scenes}
    assert len(side["longtail-0023"].timestamps) == 15 and side["longtail-0023"].points_matrix().shape[0] == 15
    assert load_side_table(root).generator["scene_frames"] == {"longtail-0023": 15}
    # The loader and the summary read the tables: each scene keeps its own length.
    frames = NuScenesFrames(root, split="longtail", with_annotations=False)
    assert len(frames) == 25 and len(frames.frames_of_scene("longtail-0023")) == 15
    groups = {g.name: g for g in summarize_dataset(root).groups}
    assert groups["all"].frames == 25 and groups["occlusion"].frames == 15 and groups["weather"].frames == 10
    # A suite of scenes all of its own length records none (its manifest reads as before).
    short = generate_dataset(tmp_path / "s", "longtail", frames=10, lidar=TINY, progress=False, scenarios=[SHORT])
    assert "scene_frames" not in _manifest_of(short)


def test_a_changed_scene_length_refuses_resume(tmp_path):
    from ehope.sim.dataset import dataset_manifest, manifest_differences

    kw = {"frames": 10, "lidar": TINY, "progress": False, "scenarios": [LONG]}
    root = generate_dataset(tmp_path / "d", "longtail", **kw)
    path = root / ".ehope_sim" / "manifest.json"
    # As if an earlier version had rendered the scene at the suite's length and been cut off:
    # its manifest lists no length of its own.
    old = {k: v for k, v in _manifest_of(root).items() if k != "scene_frames"}
    path.write_text(json.dumps(dict(old, complete=False)))
    with pytest.raises(OutputExistsError, match=r"scene_frames longtail-0023 10 \(wanted 15\).*--force") as err:
        generate_dataset(root, "longtail", **kw)
    assert "\n" not in str(err.value)
    path.write_text(json.dumps(dict(old, scene_frames={"longtail-0023": 12}, complete=False)))
    with pytest.raises(OutputExistsError, match=r"scene_frames longtail-0023 12 \(wanted 15\)"):
        generate_dataset(root, "longtail", **kw)
    wanted = dataset_manifest("longtail", frames=10, lidar=TINY, scenarios=[LONG])
    assert manifest_differences(wanted, wanted) == []
    assert manifest_differences(dataset_manifest("longtail", frames=20, lidar=TINY, scenarios=[LONG]), wanted) == [
        "frames 20 (wanted 10)", "scene_frames longtail-0023 30 (wanted 15)"]
    # A scene of the suite's length on both sides is no difference, listed or not.
    short = dataset_manifest("longtail", frames=10, lidar=TINY, scenarios=[SHORT])
    assert manifest_differences(dict(short, scene_frames={"longtail-0040": 10}), short) == []


def test_force_over_a_long_scene_leaves_none_of_its_frames(tmp_path):
    from ehope.errors import DataError
    from ehope.sim.dataset import remove_previous_run

    root = generate_dataset(tmp_path / "d", "longtail", frames=10, lidar=TINY, progress=False, scenarios=[LONG])
    mine = root / "samples" / "LIDAR_TOP" / "mine.txt"
    mine.write_text("mine")
    assert len(_samples_on_disk(root)) == 16
    # Shorter now (4 -> 6 frames): none of the 15 old sweeps may stay behind.
    generate_dataset(root, "longtail", frames=4, force=True, lidar=TINY, progress=False, scenarios=[LONG])
    sd = json.loads((root / VERSION / "sample_data.json").read_text())
    assert len(sd) == 6 and _samples_on_disk(root) == {r["filename"] for r in sd} | {"samples/LIDAR_TOP/mine.txt"}
    # A crafted scene length (a scene the manifest does not hold, or not a count) deletes nothing.
    path = root / ".ehope_sim" / "manifest.json"
    good = _manifest_of(root)
    for bad in ({"longtail-0099": 6}, {"longtail-0023": "6"}, {"longtail-0023": True}, ["longtail-0023"]):
        path.write_text(json.dumps(dict(good, scene_frames=bad)))
        with pytest.raises(DataError, match="not in a format this version reads") as err:
            remove_previous_run(root)
        assert "\n" not in str(err.value) and len(_samples_on_disk(root)) == 7
    path.write_text(json.dumps(good))
    assert remove_previous_run(root) > 6
    assert sorted(p.name for p in root.rglob("*") if p.is_file()) == ["mine.txt"]


def test_resume_inside_a_long_scene(tmp_path, monkeypatch):
    """Cut off after the long scene has written more frames than the suite's length: the
    resumed run gives the bytes of an uninterrupted one."""
    import ehope.sim.dataset as ds

    kw = {"frames": 4, "lidar": TINY, "progress": False, "scenarios": [LONG, SHORT]}  # the long scene: 6 frames
    ref = generate_dataset(tmp_path / "ref", "longtail", **kw)
    real = ds.write_scene
    calls, crash = [], [True]

    class Cut:
        def __init__(self, after):
            self.left = after

        def update(self, n):
            self.left -= n
            if self.left == 0:
                raise RuntimeError("simulated crash")

    def flaky(out, plan, suite, seed, lidar, caster, calib_token, pbar=None, terrain=False):
        calls.append((plan.name, plan.frames))
        cut = Cut(5) if crash[0] and plan.name == "longtail-0023" else None
        return real(out, plan, suite, seed, lidar, caster, calib_token, cut or pbar, terrain)

    monkeypatch.setattr(ds, "write_scene", flaky)
    with pytest.raises(RuntimeError, match="simulated crash"):
        generate_dataset(tmp_path / "run", "longtail", **kw)
    assert calls == [("longtail-0023", 6)]
    assert len(_samples_on_disk(tmp_path / "run")) == 5 and not (tmp_path / "run" / VERSION / "scene.json").exists()
    calls.clear()
    crash[0] = False
    generate_dataset(tmp_path / "run", "longtail", **kw)
    assert calls == [("longtail-0023", 6), ("longtail-0040", 4)]
    assert _digest(tmp_path / "run") == _digest(ref)
