"""NuScenesFrames against the devkit's own transforms, on a real-nuScenes-style layout.

The dataroot built here imitates v1.0-mini where it matters to the loader and where the
synthetic world is gentler: a LiDAR mounted with a translation and a -90° yaw, ego poses
with pitch and roll, 2 Hz key frames with non-key sweeps in ``sweeps/LIDAR_TOP``,
annotations with pitch, a non-detection category, and the devkit's predefined mini splits.
"""
import json
from functools import reduce

import numpy as np
import pytest
from PIL import Image
from pyquaternion import Quaternion

from ehope.data import NuScenesFrames, open_nuscenes, read_pcd_bin
from ehope.errors import DataError
from ehope.geometry import invert_transform, make_transform
from ehope.structures import CLASS_INDEX, Boxes


@pytest.fixture(scope="module")
def mini_root(mini_layout, tmp_path_factory):
    return mini_layout(tmp_path_factory.mktemp("mini"))


@pytest.fixture(scope="module")
def mini(mini_root):
    return open_nuscenes(mini_root, "v1.0-mini")


def test_frames_in_scene_order_with_predefined_splits(mini_root, mini):
    frames = NuScenesFrames(mini_root, "v1.0-mini", nusc=mini)
    assert len(frames) == 6 and frames.scene_names() == ["scene-0061", "scene-0103"]
    assert frames.frames_of_scene("scene-0103") == [3, 4, 5]
    assert [frames.ref(i).frame_index for i in range(6)] == [0, 1, 2, 0, 1, 2]
    train = NuScenesFrames(mini_root, "v1.0-mini", split="mini_train", nusc=mini)
    val = NuScenesFrames(mini_root, "v1.0-mini", split="mini_val", nusc=mini)
    assert train.scene_names() == ["scene-0061"] and val.scene_names() == ["scene-0103"]
    with pytest.raises(DataError, match="split 'test' has no scenes"):
        NuScenesFrames(mini_root, "v1.0-mini", split="test", nusc=mini)
    with pytest.raises(DataError, match="no splits.json"):
        NuScenesFrames(mini_root, "v1.0-mini", split="synth_train", nusc=mini)


def test_points_in_ego_frame_match_devkit(mini_root, mini):
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import transform_matrix

    frames = NuScenesFrames(mini_root, "v1.0-mini", nusc=mini)
    frame = frames[1]
    sd = mini.get("sample_data", mini.get("sample", frame.sample_token)["data"]["LIDAR_TOP"])
    cs = mini.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pc = LidarPointCloud.from_file(str(mini_root / sd["filename"]))
    pc.transform(transform_matrix(cs["translation"], Quaternion(cs["rotation"])))
    assert frame.points.dtype == np.float32 and frame.points.shape == (200, 5)
    assert np.allclose(frame.points[:, :3], pc.points[:3].T, atol=1e-4)
    assert np.allclose(frame.points[:, 3], pc.points[3]) and np.all(frame.points[:, 4] == 0)
    raw = read_pcd_bin(mini_root / sd["filename"])
    assert np.array_equal(raw[:, 3], frame.points[:, 3])
    assert frame.meta["sweeps_used"] == 1 and not frame.meta["empty"]


def test_multisweep_matches_devkit_from_file_multisweep(mini_root, mini):
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import transform_matrix

    frames = NuScenesFrames(mini_root, "v1.0-mini", sweeps=4, nusc=mini)
    frame = frames[2]  # key frame 2: its 4 sweeps reach back into sweeps/LIDAR_TOP
    sample = mini.get("sample", frame.sample_token)
    ref, times = LidarPointCloud.from_file_multisweep(mini, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=4,
                                                      min_distance=0.0)
    sd = mini.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = mini.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ref.transform(transform_matrix(cs["translation"], Quaternion(cs["rotation"])))  # reference sensor → ego
    assert frame.meta["sweeps_used"] == 4 and frame.points.shape == (800, 5)
    assert np.allclose(frame.points[:, :3], ref.points[:3].T, atol=1e-3)
    assert np.allclose(frame.points[:, 4], times[0], atol=1e-6)
    assert np.allclose(np.unique(frame.points[:, 4].round(3)), [0.0, 0.1, 0.2, 0.3])
    # The first frame of a scene has no predecessors: fewer sweeps, no error.
    assert NuScenesFrames(mini_root, "v1.0-mini", sweeps=4, nusc=mini)[0].meta["sweeps_used"] == 1


def test_boxes_match_devkit_and_geometry(mini_root, mini):
    from nuscenes.eval.common.utils import quaternion_yaw

    frames = NuScenesFrames(mini_root, "v1.0-mini", nusc=mini)
    frame = frames[1]
    boxes = frame.boxes
    # The animal is not a detection class; car and pedestrian remain, in annotation order.
    assert list(boxes.label) == [CLASS_INDEX["car"], CLASS_INDEX["pedestrian"]]
    assert boxes.instance_token == ["inst-car", "inst-ped"]
    assert frame.meta["attributes"] == ["vehicle.moving", "pedestrian.standing"]
    assert list(boxes.num_points) == [11, 12]
    inst_rows = [r["token"] for r in mini.instance]
    assert list(boxes.track_id) == [inst_rows.index("inst-car"), inst_rows.index("inst-ped")]
    # The devkit's sample_data boxes are in the sensor frame; move them to ego with the calibration.
    sd_token = mini.get("sample", frame.sample_token)["data"]["LIDAR_TOP"]
    _, dev_boxes, _ = mini.get_sample_data(sd_token)
    cs = mini.get("calibrated_sensor", mini.get("sample_data", sd_token)["calibrated_sensor_token"])
    dev_boxes = [b for b in dev_boxes if not b.name.startswith("animal")]
    for i, b in enumerate(dev_boxes):
        b.rotate(Quaternion(cs["rotation"]))
        b.translate(np.array(cs["translation"]))
        assert np.allclose(boxes.center[i], b.center, atol=1e-9)
        assert np.allclose(boxes.size[i], b.wlh)
        assert np.isclose(boxes.yaw[i], quaternion_yaw(b.orientation), atol=1e-9)
    # ehope.geometry: global records moved by the inverse ego pose give the same boxes
    # (yaw of the projected heading, as the convention says).
    anns = [mini.get("sample_annotation", a) for a in mini.get("sample", frame.sample_token)["anns"]][:2]
    glob = Boxes(center=[a["translation"] for a in anns], size=[a["size"] for a in anns],
                 yaw=[Quaternion(a["rotation"]).yaw_pitch_roll[0] for a in anns], label=[0, 5])
    ours = glob.transformed(invert_transform(frame.ego_to_global))
    assert np.allclose(ours.center, boxes.center, atol=1e-9)
    # Ego pose pitch/roll make the planar yaw differ slightly from the full-rotation heading.
    assert np.allclose(np.cos(ours.yaw - boxes.yaw), 1, atol=1e-3)


def test_velocity_is_devkit_velocity_rotated_into_ego(mini_root, mini):
    frames = NuScenesFrames(mini_root, "v1.0-mini", nusc=mini)
    frame = frames[1]
    ann_car = mini.get("sample", frame.sample_token)["anns"][0]
    v_global = mini.box_velocity(ann_car)
    v_ego = Quaternion(mini.get("ego_pose", mini.get("sample_data", mini.get("sample", frame.sample_token)
                                                     ["data"]["LIDAR_TOP"])["ego_pose_token"])["rotation"]).inverse.rotate(v_global)
    assert np.allclose(frame.boxes.velocity[0], v_ego[:2])
    assert np.linalg.norm(v_global[:2]) > 3  # the car moves 2 m per 0.5 s
    # Back in the global frame the speed is unchanged.
    back = frame.boxes.transformed(frame.ego_to_global)
    assert np.isclose(np.linalg.norm(back.velocity[0]), np.linalg.norm(v_global[:2]), rtol=1e-3)
    assert frame.meta["velocity_valid"].all()


def test_frame_transforms_compose_like_devkit(mini_root, mini):
    from nuscenes.utils.geometry_utils import transform_matrix

    frame = NuScenesFrames(mini_root, "v1.0-mini", nusc=mini)[4]
    sd = mini.get("sample_data", mini.get("sample", frame.sample_token)["data"]["LIDAR_TOP"])
    pose = mini.get("ego_pose", sd["ego_pose_token"])
    assert np.allclose(frame.ego_to_global, transform_matrix(pose["translation"], Quaternion(pose["rotation"])))
    assert frame.timestamp == sd["timestamp"] and frame.scene_name == "scene-0103"
    cs = mini.get("calibrated_sensor", sd["calibrated_sensor_token"])
    assert np.allclose(frame.lidar_to_ego, transform_matrix(cs["translation"], Quaternion(cs["rotation"])))
    # sensor → ego → global composes like the devkit's chain of the two records
    expected = reduce(np.dot, [transform_matrix(pose["translation"], Quaternion(pose["rotation"])),
                               transform_matrix(cs["translation"], Quaternion(cs["rotation"]))])
    assert np.allclose(make_transform([0, 0, 0]) @ frame.ego_to_global @ frame.lidar_to_ego, expected)


def test_without_annotations_and_lookups(mini_root, mini):
    frames = NuScenesFrames(mini_root, "v1.0-mini", with_annotations=False, nusc=mini)
    assert frames[0].boxes is None
    token = frames.sample_tokens()[4]
    assert frames.index_of(token) == 4 and frames[-2].sample_token == token
    assert len(frames[1:3]) == 2
    with pytest.raises(DataError, match="not in this split"):
        frames.index_of("nope")
    with pytest.raises(DataError, match="scene 'scene-9999' not in this split"):
        frames.frames_of_scene("scene-9999")
    with pytest.raises(IndexError):
        frames[6]
    with pytest.raises(DataError, match="sweeps must be a positive integer"):
        NuScenesFrames(frames.dataroot, "v1.0-mini", sweeps=0, nusc=mini)


# --- bad input ------------------------------------------------------------------------

def test_missing_dataroot_and_version(tmp_path, mini_root):
    with pytest.raises(DataError, match="dataroot not found"):
        NuScenesFrames(tmp_path / "nothing")
    with pytest.raises(DataError, match=r"version folder not found.*versions found there: v1.0-mini"):
        NuScenesFrames(mini_root, "v1.0-trainval")


def test_missing_and_broken_tables(mini_layout, tmp_path):
    root = mini_layout(tmp_path / "broken", scenes=("scene-0061",), keys=2)
    table = root / "v1.0-mini" / "sample_annotation.json"
    text = table.read_text()
    table.write_text(text[: len(text) // 2])
    with pytest.raises(DataError, match=r"sample_annotation.json is not valid JSON \(line 1"):
        NuScenesFrames(root, "v1.0-mini")
    table.unlink()
    with pytest.raises(DataError, match=r"table\(s\) missing .*sample_annotation.json"):
        NuScenesFrames(root, "v1.0-mini")
    table.write_text(text)
    (root / "maps" / "map0.png").unlink()
    with pytest.raises(DataError, match="map mask"):
        NuScenesFrames(root, "v1.0-mini")
    Image.new("L", (8, 8)).save(root / "maps" / "map0.png")
    scenes = json.loads((root / "v1.0-mini" / "scene.json").read_text())
    scenes[0]["log_token"] = "log-missing"
    (root / "v1.0-mini" / "scene.json").write_text(json.dumps(scenes))
    frames = NuScenesFrames(root, "v1.0-mini")  # the devkit does not check scene → log
    assert len(frames) == 2
    maps = json.loads((root / "v1.0-mini" / "map.json").read_text())
    (root / "v1.0-mini" / "map.json").write_text(json.dumps([{k: v for k, v in maps[0].items() if k != "log_tokens"}]))
    with pytest.raises(DataError, match="could not open .*log_tokens not in map table"):
        NuScenesFrames(root, "v1.0-mini")
    (root / "v1.0-mini" / "map.json").write_text("[]")
    with pytest.raises(DataError, match="unexpected layout: IndexError"):
        NuScenesFrames(root, "v1.0-mini")
    (root / "v1.0-mini" / "map.json").write_text(json.dumps(maps))
    rows = json.loads((root / "v1.0-mini" / "sample_annotation.json").read_text())
    rows[0]["instance_token"] = "ghost"
    (root / "v1.0-mini" / "sample_annotation.json").write_text(json.dumps(rows))
    # The devkit's own KeyError names only the token; the table, record and field are named instead.
    with pytest.raises(DataError, match=r"sample_annotation.json: record 0 .*'instance_token' refers to instance 'ghost'"):
        NuScenesFrames(root, "v1.0-mini")


def test_truncated_nan_and_empty_point_files(mini_layout, tmp_path):
    root = mini_layout(tmp_path / "pts", scenes=("scene-0061",), keys=2)
    frames = NuScenesFrames(root, "v1.0-mini")
    path = frames.lidar_path(0)
    pts = read_pcd_bin(path)
    pts[[3, 7], 1] = np.nan
    pts[11, 4] = np.inf
    pts.tofile(path)
    frame = frames[0]
    assert frame.meta["nonfinite_dropped"] == 3 and frame.meta["num_raw_points"] == 200
    assert len(frame.points) == 197 and np.isfinite(frame.points).all()
    path.write_bytes(b"")
    frame = frames[0]
    assert frame.meta["empty"] and frame.points.shape == (0, 5) and len(frame.boxes) == 2
    path.write_bytes(pts.tobytes()[:-7])
    with pytest.raises(DataError, match=r"n015__LIDAR_TOP__\d+\.pcd\.bin has 3993 bytes, not a multiple of 20"):
        frames[0]
    path.unlink()
    with pytest.raises(DataError, match="LiDAR file not found: .*n015__LIDAR_TOP"):
        frames[0]
