"""Labels as nuScenes writes them (world v2 on): boxes enclose their object's points, one size per
instance, num_lidar_pts = the devkit's points_in_box count; the world version in the manifest."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import ehope.sim.dataset as ds
from ehope.cli import main
from ehope.data.side_table import load_side_table
from ehope.errors import DataError
from ehope.io import OutputExistsError
from ehope.sim import WORLD_VERSION, LidarConfig, generate_dataset, world_version
from ehope.sim.dataset import (
    VERSION, WorldVersionError, annotation_margin, count_points_in_boxes, figure6_dataroot, manifest_differences,
    read_manifest,
)

TINY = LidarConfig(beams=16, azimuth_steps=360)
SUITE, SEED = "train", 0


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A small rendered world (one scene per family), with what ``render_scene`` gave while
    ``generate_dataset`` ran: per (scene, frame) the agent each returned point's ray hit, and
    per instance token its agent index and geometric size (w, l, h)."""
    hits, agents = {}, {}
    real = ds.render_scene

    def recording(spec, *args, **kwargs):
        for k, a in enumerate(spec.agents):
            agents[ds.token(SUITE, SEED, spec.name, "instance", k)] = k, np.asarray(a.size, float)
        for f, frame in enumerate(real(spec, *args, **kwargs)):
            hits[spec.name, f] = frame[-1].copy()
            yield frame

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ds, "render_scene", recording)
        root = generate_dataset(tmp_path_factory.mktemp("labels"), SUITE, scenes=6, frames=8, seed=SEED,
                                lidar=TINY, progress=False)
    return root, hits, agents


def _key_frames(nusc):
    """(scene name, frame index, point cloud, devkit boxes in the sensor frame) per key frame."""
    from nuscenes.utils.data_classes import LidarPointCloud

    for scene in nusc.scene:
        tok, f = scene["first_sample_token"], 0
        while tok:
            sample = nusc.get("sample", tok)
            sd = sample["data"]["LIDAR_TOP"]
            _, boxes, _ = nusc.get_sample_data(sd)
            yield scene["name"], f, LidarPointCloud.from_file(nusc.get_sample_data_path(sd)), boxes
            tok, f = sample["next"], f + 1


def test_num_lidar_pts_is_the_devkits_points_in_box_and_boxes_hold_their_hits(rendered):
    from nuscenes import NuScenes
    from nuscenes.utils.geometry_utils import points_in_box

    root, hits, agents = rendered
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    side = {sc.scene_name: sc for sc in load_side_table(root).scenes}
    agree = total = own_in = own_all = seen = 0
    for name, f, pc, boxes in _key_frames(nusc):
        visible = dict(zip(side[name].instance_tokens, side[name].visible_points[f]))
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            inside = points_in_box(box, pc.points[:3])  # the devkit, on the loaded sweep, box in the sensor frame
            own = hits[name, f] == agents[ann["instance_token"]][0]
            agree += int(inside.sum()) == ann["num_lidar_pts"]
            total += 1
            if own.sum() > 0:  # exact wherever the object has hits of its own
                assert int(inside.sum()) == ann["num_lidar_pts"], (name, f, ann["token"])
            own_in += int((inside & own).sum())
            own_all += int(own.sum())
            # Hits are the side table's visible points; every hit lies in the box, so a box
            # with hits has at least that many points and a box without keeps 0 (hidden).
            assert visible[ann["instance_token"]] == int(own.sum())
            assert (ann["num_lidar_pts"] == 0) == (own.sum() == 0)
            assert ann["num_lidar_pts"] >= own.sum()
            seen += own.sum() > 0
    assert total > 500 and seen > 200
    # The generator counts on the rounded tables, as the devkit reads them: exact for every box
    # with hits of its own; a hidden object is written with 0 (the Occ-Track convention,
    # docs/simulator.md) even when another object's or the ground's point falls in its box.
    assert agree >= 0.99 * total
    assert own_all > 10_000 and own_in == own_all


def test_one_box_size_per_instance_grown_by_the_margin(rendered):
    root, _, agents = rendered
    anns = json.loads((Path(root) / VERSION / "sample_annotation.json").read_text())
    per_instance: dict[str, set] = {}
    for a in anns:
        per_instance.setdefault(a["instance_token"], set()).add(tuple(a["size"]))
    assert len(per_instance) > 50
    assert all(len(s) == 1 for s in per_instance.values())
    margin = annotation_margin(TINY)
    assert margin == pytest.approx(3 * TINY.range_noise)
    grown = np.array([next(iter(per_instance[t])) for t in per_instance]) - np.array([agents[t][1] for t in per_instance])
    assert np.all(grown >= 2 * margin - 5e-4)  # rounded to millimetres
    assert np.all(grown <= 2 * margin + 0.12)  # beyond the margin only where a noisy return sticks out
    assert np.median(grown) == pytest.approx(2 * margin, abs=2e-3)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**16), cell=st.sampled_from([0.5, 1.0, 4.0]))
def test_count_points_in_boxes_matches_the_devkit(seed, cell):
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import points_in_box
    from pyquaternion import Quaternion

    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-20, -20, -2], [20, 20, 2], (4000, 3)).astype(np.float32)
    n = int(rng.integers(0, 6))
    centre = rng.uniform([-15, -15, -1], [15, 15, 1], (n, 3))
    size = rng.uniform(0.3, 8.0, (n, 3))  # w, l, h
    yaw = rng.uniform(-np.pi, np.pi, n)
    quats = [Quaternion(axis=[0, 0, 1], angle=y) for y in yaw]
    rot = np.array([q.rotation_matrix for q in quats]).reshape(n, 3, 3)
    ours = count_points_in_boxes(xyz, centre, rot, size[:, [1, 0, 2]] / 2, cell)
    devkit = [int(points_in_box(Box(c, s, q), xyz.T).sum()) for c, s, q in zip(centre, size, quats)]
    assert ours.tolist() == devkit


# -- the world version ------------------------------------------------------------------

def _small(tmp_path, name="d"):
    return dict(out=tmp_path / name, suite="longtail", scenes=1, frames=2, lidar=LidarConfig(beams=8, azimuth_steps=90),
                progress=False)


def _make_v1(root: Path, complete: bool) -> None:
    """Turn a data set into what an earlier version left: a manifest without "world"."""
    path = root / ".ehope_sim" / "manifest.json"
    old = json.loads(path.read_text())
    del old["world"]
    old["complete"] = complete
    path.write_text(json.dumps(old))


def test_world_version_is_written_and_shown(tmp_path):
    kw = _small(tmp_path)
    root = generate_dataset(**kw)
    manifest = json.loads((root / ".ehope_sim" / "manifest.json").read_text())
    assert manifest["world"] == WORLD_VERSION == 3 and manifest["complete"]
    assert manifest["terrain"] is False  # the v1 sensor's data sets keep the flat world
    assert load_side_table(root).generator["world"] == WORLD_VERSION
    assert world_version(root) == 3 and read_manifest(root)["world"] == 3
    (tmp_path / "empty").mkdir()
    assert world_version(tmp_path / "empty") is None
    _make_v1(root, complete=True)
    assert world_version(root) == 1 and read_manifest(root)["world"] == 1
    wanted = ds.dataset_manifest("longtail", scenes=1, frames=2, lidar=kw["lidar"])
    assert "world 1 (wanted 3)" in manifest_differences(read_manifest(root), wanted)


@pytest.mark.parametrize("complete", [False, True])
def test_a_world_v2_data_set_is_never_resumed(tmp_path, complete):
    kw = _small(tmp_path)
    root = generate_dataset(**kw)
    path = root / ".ehope_sim" / "manifest.json"
    old = json.loads(path.read_text())
    old["world"], old["complete"] = 2, complete
    del old["terrain"]  # world 2 had no terrain setting
    path.write_text(json.dumps(old))
    with pytest.raises(WorldVersionError, match=r"world v2 .*v3.*--force") as err:
        generate_dataset(**kw)
    assert "\n" not in str(err.value)
    generate_dataset(**dict(kw, force=True))
    assert world_version(root) == WORLD_VERSION


def test_terrain_setting_is_recorded_and_a_mismatch_refused(tmp_path):
    lidar = LidarConfig.preset("nuscenes", beams=4, azimuth_steps=64)
    assert ds.dataset_manifest("longtail", 1, 2, 0, lidar)["terrain"] is True  # on for every sensor but v1's
    assert ds.dataset_manifest("longtail", 1, 2, 0, LidarConfig())["terrain"] is False
    flat = ds.dataset_manifest("longtail", 1, 2, 0, lidar, terrain=False)
    assert "terrain False (wanted True)" in manifest_differences(flat, ds.dataset_manifest("longtail", 1, 2, 0, lidar))
    kw = dict(_small(tmp_path), lidar=lidar, terrain=False)
    root = generate_dataset(**kw)
    path = root / ".ehope_sim" / "manifest.json"
    path.write_text(json.dumps(dict(json.loads(path.read_text()), complete=False)))  # as if cut off
    with pytest.raises(OutputExistsError, match="terrain False .wanted True."):
        generate_dataset(**dict(kw, terrain=None))


@pytest.mark.parametrize("complete", [False, True])
def test_a_world_v1_data_set_is_never_resumed_or_extended(tmp_path, capsys, complete):
    kw = _small(tmp_path)
    root = generate_dataset(**kw)
    _make_v1(root, complete)
    before = (root / VERSION / "sample_annotation.json").read_bytes()
    with pytest.raises(WorldVersionError, match=r"world v1 .*--force") as err:
        generate_dataset(**kw)  # resume (or find finished) with the same settings
    assert isinstance(err.value, OutputExistsError) and isinstance(err.value, DataError)
    assert str(root) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(WorldVersionError):
        generate_dataset(**dict(kw, scenes=2))  # extend it
    args = ["simulate", "--suite", "longtail", "--scenes", "1", "--frames", "2", "--beams", "8",
            "--azimuth-steps", "90", "--out", str(root), "--no-progress"]
    assert main(args) == 2
    msg = capsys.readouterr().err.strip()
    assert str(root) in msg and "world v1" in msg and "--force" in msg and len(msg.splitlines()) == 1
    assert (root / VERSION / "sample_annotation.json").read_bytes() == before  # nothing touched
    assert main(args + ["--force"]) == 0
    assert world_version(root) == WORLD_VERSION


def test_figure6_cache_of_world_v1_is_refused_without_force(tmp_path):
    cache = tmp_path / "figure6"
    (cache / ".ehope_sim").mkdir(parents=True)
    settings_v1 = {k: v for k, v in ds.dataset_manifest("longtail", frames=ds.FIGURE6_FRAMES,
                                                        scenarios=[ds.FIGURE6_SCENARIO]).items() if k != "world"}
    (cache / ".ehope_sim" / "manifest.json").write_text(json.dumps(dict(settings_v1, complete=True)))
    with pytest.raises(WorldVersionError, match=r"world v1 .*--force"):
        figure6_dataroot(cache, progress=False)
