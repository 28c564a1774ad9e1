"""Point files as a user has them: KITTI ``.bin``, nuScenes ``.pcd.bin`` sweeps in the sensor frame,
``.npy``, PCL ``.pcd``; the format from the extension or given, a file that does not fit its
format refused, the sensor → ego transform from a calibrated_sensor record or a 4 × 4 matrix
(``ehope.data.frames.read_points``), and ``ehope detect`` / ``ehope lid`` on such folders."""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pyquaternion import Quaternion

from ehope.cli import main
from ehope.data.frames import (
    KITTI_VELODYNE_HEIGHT,
    NUSCENES_LIDAR_TOP,
    FolderFrames,
    format_of,
    read_lidar_to_ego,
    read_points,
)
from ehope.errors import ConfigError, DataError

RNG = np.random.default_rng(0)
# A LIDAR_TOP-like record (yaw -90 degrees, a little pitch and roll, 0.9 m forward, 1.8 m up).
RECORD = {"token": "cs", "translation": [0.9, 0.05, 1.8],
          "rotation": list((Quaternion(axis=[0, 0, 1], angle=-np.pi / 2) * Quaternion(axis=[0, 1, 0], angle=0.02)
                            * Quaternion(axis=[1, 0, 0], angle=-0.01)).elements)}


def by_hand(xyz: np.ndarray, rotation, translation) -> np.ndarray:
    """Sensor → ego with pyquaternion (the devkit's type), independent of the code under test."""
    return xyz.astype(np.float64) @ Quaternion(rotation).rotation_matrix.T + np.asarray(translation)


def cloud(n: int = 200, intensity_max: float = 255.0) -> np.ndarray:
    """(n, 4) x, y, z, intensity: points 2–40 m from the sensor."""
    xyz = RNG.uniform(-40, 40, (n, 3)) * [1, 1, 0.05]
    xyz[np.linalg.norm(xyz, axis=1) < 2] += 5.0
    return np.c_[xyz, RNG.uniform(0, intensity_max, n)].astype(np.float32)


def assert_one_line(err: Exception, *needles: str) -> None:
    text = str(err)
    assert "\n" not in text, text
    for needle in needles:
        assert needle in text, text


# --- each format ---------------------------------------------------------------------------


def test_a_kitti_bin_is_moved_up_to_the_ego_frame_and_its_reflectance_scaled(tmp_path):
    raw = cloud(intensity_max=1.0)
    raw.tofile(tmp_path / "000000.bin")
    got = read_points(tmp_path / "000000.bin")
    assert got.dtype == np.float32 and got.shape == (len(raw), 5)
    np.testing.assert_allclose(got[:, :2], raw[:, :2])
    np.testing.assert_allclose(got[:, 2], raw[:, 2] + KITTI_VELODYNE_HEIGHT, atol=1e-5)  # axes as the ego's, 1.73 m up
    np.testing.assert_allclose(got[:, 3], raw[:, 3] * 255, rtol=1e-6)  # the model reads 0–255
    assert (got[:, 4] == 0).all()
    same = read_points(tmp_path / "000000.bin", format="kitti", lidar_to_ego="identity")
    np.testing.assert_allclose(same[:, 2], raw[:, 2])


def test_a_nuscenes_sweep_is_taken_in_the_lidar_top_frame(tmp_path):
    raw = np.c_[cloud(), RNG.integers(0, 32, 200)].astype(np.float32)
    raw[:3, :3] = [[0.0, 0.0, 0.0], [0.3, 0.2, -0.1], [0.0, 0.9, 0.0]]  # no-return / ego-body records at the sensor
    raw.tofile(tmp_path / "sweep.pcd.bin")
    got = read_points(tmp_path / "sweep.pcd.bin")
    kept = raw[3:]
    assert got.shape == (len(kept), 5)
    np.testing.assert_allclose(got[:, :3], by_hand(kept[:, :3], NUSCENES_LIDAR_TOP["rotation"],
                                                   NUSCENES_LIDAR_TOP["translation"]), atol=1e-4)
    # x of LIDAR_TOP points to the ego's right: a point 10 m along sensor +y is ~10 m ahead of the car.
    np.testing.assert_allclose(got[:, 3], kept[:, 3])
    assert (got[:, 4] == 0).all()  # ring index → time lag 0
    ahead = np.array([[0.0, 10.0, 0.0, 1.0, 5.0]], np.float32)
    ahead.tofile(tmp_path / "ahead.pcd.bin")
    x, y, z = read_points(tmp_path / "ahead.pcd.bin")[0, :3]
    assert 10.5 < x < 11.5 and abs(y) < 0.2 and 1.5 < z < 2.2


def test_npy_arrays_are_taken_as_ego_frame_points(tmp_path):
    pts = cloud()
    np.save(tmp_path / "a.npy", pts[:, :3])
    np.save(tmp_path / "b.npy", pts)
    np.save(tmp_path / "c.npy", np.c_[pts, np.full(len(pts), 0.05)].astype(np.float64))
    np.testing.assert_array_equal(read_points(tmp_path / "a.npy")[:, :3], pts[:, :3])
    assert (read_points(tmp_path / "a.npy")[:, 3:] == 0).all()
    np.testing.assert_array_equal(read_points(tmp_path / "b.npy")[:, :4], pts)
    np.testing.assert_allclose(read_points(tmp_path / "c.npy")[:, 4], 0.05)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_files_are_read_with_their_intensity(tmp_path, encoding):
    pypcd4 = pytest.importorskip("pypcd4")
    pts = np.round(cloud(), 2).astype(np.float32)
    pts[::2, 2] = 0.0  # repeated values: lzf finds something to compress (else pypcd4 writes plain binary)
    path = tmp_path / f"scan_{encoding}.pcd"
    pypcd4.PointCloud.from_xyzi_points(pts).save(path, encoding=pypcd4.Encoding(encoding))
    assert f"DATA {encoding}" in path.read_bytes()[:400].decode("ascii", "replace")
    got = read_points(path)
    np.testing.assert_allclose(got[:, :4], pts, atol=1e-4)
    # A field named ``i`` is intensity too; without one, intensity is 0; other fields are ignored.
    cloud_i = pypcd4.PointCloud.from_points(pts, ("x", "y", "z", "i"), (np.float32,) * 4)
    cloud_i.save(tmp_path / "i.pcd", encoding=pypcd4.Encoding(encoding))
    np.testing.assert_allclose(read_points(tmp_path / "i.pcd")[:, 3], pts[:, 3], atol=1e-4)
    ring = np.c_[pts[:, :3], np.arange(len(pts)) % 32]
    pypcd4.PointCloud.from_points(ring, ("x", "y", "z", "ring"), (np.float32,) * 3 + (np.uint16,)).save(
        tmp_path / "ring.pcd", encoding=pypcd4.Encoding(encoding))
    assert (read_points(tmp_path / "ring.pcd")[:, 3] == 0).all()


def test_pcd_reflectance_is_scaled_only_when_asked(tmp_path):
    pypcd4 = pytest.importorskip("pypcd4")
    pts = cloud(intensity_max=1.0)
    pypcd4.PointCloud.from_xyzi_points(pts).save(tmp_path / "r.pcd")
    np.testing.assert_allclose(read_points(tmp_path / "r.pcd")[:, 3], pts[:, 3], rtol=1e-6)  # default: as stored
    np.testing.assert_allclose(read_points(tmp_path / "r.pcd", intensity_scale="auto")[:, 3], pts[:, 3] * 255, rtol=1e-5)
    np.testing.assert_allclose(read_points(tmp_path / "r.pcd", intensity_scale=100)[:, 3], pts[:, 3] * 100, rtol=1e-5)
    wide = cloud()
    wide[0, 3] = 4000.0  # neither 0–1 nor 0–255: auto does not guess
    pypcd4.PointCloud.from_xyzi_points(wide).save(tmp_path / "w.pcd")
    with pytest.raises(DataError) as err:
        read_points(tmp_path / "w.pcd", intensity_scale="auto")
    assert_one_line(err.value, "w.pcd", "--intensity-scale")


def test_a_pcd_file_without_xyz_or_with_a_bad_header_is_refused_by_name(tmp_path):
    pypcd4 = pytest.importorskip("pypcd4")
    pypcd4.PointCloud.from_points(cloud()[:, :2], ("x", "y"), (np.float32, np.float32)).save(tmp_path / "xy.pcd")
    with pytest.raises(DataError) as err:
        read_points(tmp_path / "xy.pcd")
    assert_one_line(err.value, "xy.pcd", "without field(s) z")
    header = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA {d}\n"
    cases = {
        "huge.pcd": header.format(n=10**11, d="binary_compressed"),  # would allocate what it declares
        "short.pcd": header.format(n=100, d="binary") + "\0" * 40,
        "rows.pcd": header.format(n=3, d="ascii") + "1 2 3\n4 5 6\n",
        "sizes.pcd": header.format(n=1, d="ascii").replace("SIZE 4 4 4", "SIZE 4 4") + "1 2 3\n",
        "text.pcd": "x y z\n1 2 3\n",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(DataError) as err:
            read_points(tmp_path / name)
        assert_one_line(err.value, name)


# --- the format from the extension, and files that do not fit it ------------------------------


def test_the_format_comes_from_the_extension_or_is_given(tmp_path):
    assert format_of(tmp_path / "a.pcd.bin") == "nuscenes"
    assert format_of(tmp_path / "A.PCD.BIN") == "nuscenes"
    assert format_of(tmp_path / "0001.bin") == "kitti"
    assert format_of(tmp_path / "x.npy") == "npy"
    assert format_of(tmp_path / "x.pcd") == "pcd"
    assert format_of(tmp_path / "x.dat", "kitti") == "kitti"
    with pytest.raises(DataError) as err:
        format_of(tmp_path / "x.ply")
    assert_one_line(err.value, "x.ply", "--format")
    with pytest.raises(ConfigError):
        format_of(tmp_path / "x.bin", "las")
    raw = cloud(intensity_max=1.0)
    raw.tofile(tmp_path / "scan.dat")  # any name, when the format is given
    np.testing.assert_allclose(read_points(tmp_path / "scan.dat", format="kitti"), read_points(_copy(tmp_path, "scan.dat", "k.bin")))


def _copy(folder, name, new):
    (folder / new).write_bytes((folder / name).read_bytes())
    return folder / new


@pytest.mark.parametrize("name, make, needles", [
    # A nuScenes sweep renamed .bin: 3 records of 20 bytes are no whole number of 16-byte ones.
    ("a.bin", lambda: np.zeros((3, 5), np.float32), ("a.bin", "not a multiple of 16")),
    # ... with 4 records they are (80 bytes); its intensities then land outside KITTI's 0–1.
    ("b.bin", lambda: np.tile(np.float32([[5, 5, 0, 30, 7]]), (4, 1)), ("b.bin", "not KITTI's reflectance 0–1")),
    # A KITTI scan renamed .pcd.bin: 3 records of 16 bytes are no whole number of 20-byte ones.
    ("c.pcd.bin", lambda: np.zeros((3, 4), np.float32), ("c.pcd.bin", "not a multiple of 20")),
    # ... with 5 records they are (80 bytes): its "ring" column then holds coordinates.
    ("d.pcd.bin", lambda: cloud(5, 1.0), ("d.pcd.bin", "no ring indices", "--format kitti")),
])
def test_a_file_that_does_not_fit_its_format_is_an_error_not_a_guess(tmp_path, name, make, needles):
    make().tofile(tmp_path / name)
    with pytest.raises(DataError) as err:
        read_points(tmp_path / name)
    assert_one_line(err.value, *needles)


def test_kitti_intensities_already_on_0_255_need_the_scale_said(tmp_path):
    raw = cloud()  # 0–255 in a KITTI-layout file
    raw.tofile(tmp_path / "x.bin")
    with pytest.raises(DataError, match="--intensity-scale 1"):
        read_points(tmp_path / "x.bin")
    np.testing.assert_allclose(read_points(tmp_path / "x.bin", intensity_scale=1)[:, 3], raw[:, 3])
    np.testing.assert_allclose(read_points(tmp_path / "x.bin", intensity_scale="auto")[:, 3], raw[:, 3])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400), suffix=st.sampled_from([".bin", ".pcd.bin", ".pcd"]),
       header=st.booleans())
def test_random_files_are_read_or_refused_in_one_line(tmp_path, data, suffix, header):
    path = tmp_path / f"x{suffix}"
    prefix = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    path.write_bytes((prefix if header and suffix == ".pcd" else b"") + data)
    try:
        pts = read_points(path)
    except (DataError, ConfigError) as err:
        assert_one_line(err, path.name)
    else:
        assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 5 and np.isfinite(pts).all()


# --- the sensor → ego transform ---------------------------------------------------------------


def test_lidar_to_ego_from_a_record_or_a_matrix_gives_the_transform_by_hand(tmp_path):
    raw = np.c_[cloud(), RNG.integers(0, 32, 200)].astype(np.float32)
    raw.tofile(tmp_path / "s.pcd.bin")
    want = by_hand(raw[:, :3], RECORD["rotation"], RECORD["translation"])
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = Quaternion(RECORD["rotation"]).rotation_matrix, RECORD["translation"]
    (tmp_path / "record.json").write_text(json.dumps(RECORD))
    (tmp_path / "table.json").write_text(json.dumps([RECORD]))  # a calibrated_sensor table of one record
    (tmp_path / "matrix.json").write_text(json.dumps(matrix.tolist()))
    (tmp_path / "matrix.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in row) for row in matrix))
    for name in ("record.json", "table.json", "matrix.json", "matrix.txt"):
        got = read_points(tmp_path / "s.pcd.bin", lidar_to_ego=tmp_path / name)
        np.testing.assert_allclose(got[:, :3], want, atol=1e-4, err_msg=name)
        np.testing.assert_allclose(got[:, 3], raw[:, 3])
    np.testing.assert_allclose(read_points(tmp_path / "s.pcd.bin", lidar_to_ego=matrix)[:, :3], want, atol=1e-4)
    # The folder reader takes the same transform for every file.
    frames = FolderFrames(tmp_path, lidar_to_ego=str(tmp_path / "record.json"))
    np.testing.assert_allclose(frames[0].points[:, :3], want, atol=1e-4)


@pytest.mark.parametrize("name, content, needle", [
    ("norm.json", {**RECORD, "rotation": [1.01, 0, 0, 0]}, "unit quaternion"),
    ("far.json", {**RECORD, "translation": [1000.0, 0, 0]}, "more than the 100 m"),
    ("nan.json", {**RECORD, "translation": [0, 0, float("nan")]}, "finite numbers"),
    ("lacks.json", {"translation": [0, 0, 1]}, "lacks rotation"),
    ("two.json", [RECORD, RECORD], "table of 2 records"),
    ("scaled.json", [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]], "not a rigid transform"),
    ("mirror.json", [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rigid transform"),
    ("row.json", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "not a rigid transform"),
    ("small.json", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "4 × 4"),
    ("nine.txt", "1 0 0\n0 1 0\n0 0 1\n", "9 numbers"),
    ("words.txt", "lidar on the roof", "neither JSON nor"),
])
def test_a_bad_lidar_to_ego_is_refused_in_one_line(tmp_path, name, content, needle):
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(DataError) as err:
        read_lidar_to_ego(path)
    assert_one_line(err.value, f"--lidar-to-ego {path}", needle)


def test_missing_lidar_to_ego_and_named_mounts(tmp_path):
    with pytest.raises(DataError, match="file not found"):
        read_lidar_to_ego(tmp_path / "nope.json")
    np.testing.assert_array_equal(read_lidar_to_ego("identity"), np.eye(4))
    np.testing.assert_allclose(read_lidar_to_ego("kitti")[:3, 3], [0, 0, KITTI_VELODYNE_HEIGHT])
    nus = read_lidar_to_ego("nuscenes")
    np.testing.assert_allclose(nus[:3, :3], Quaternion(NUSCENES_LIDAR_TOP["rotation"]).rotation_matrix, atol=1e-12)


# --- the commands -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_folder(tiny_dataroot, tmp_path_factory):
    """Three frames of the tiny world written as KITTI scans (velodyne frame, reflectance 0–1),
    with the ego-frame points they came from."""
    from ehope.data import NuScenesFrames

    frames = NuScenesFrames(tiny_dataroot, version="v1.0-ehope", sweeps=1, with_annotations=False)
    folder = tmp_path_factory.mktemp("kitti")
    ego = []
    for i in range(3):
        pts = frames[i].points
        scan = np.c_[pts[:, :2], pts[:, 2] - KITTI_VELODYNE_HEIGHT, pts[:, 3] / 255.0].astype(np.float32)
        scan.tofile(folder / f"{i:06d}.bin")
        ego.append(pts)
    return folder, ego


def test_detect_on_a_folder_of_kitti_scans(kitti_folder, tmp_path, capsys):
    folder, ego = kitti_folder
    for i, pts in enumerate(ego):  # the reader gives back the ego-frame points the scans came from
        np.testing.assert_allclose(read_points(folder / f"{i:06d}.bin")[:, :4], pts[:, :4], atol=1e-3)
    out = tmp_path / "det"
    assert main(["detect", str(folder), "--out", str(out), "--no-progress", "--tracker", "none"]) == 0
    printed = capsys.readouterr().out
    assert "3 kitti (the KITTI velodyne frame" in printed
    assert "trained on 3 stacked sweeps; a folder gives one sweep per file" in printed  # the shipped weights
    doc = json.loads((out / "detections.json").read_text())
    assert doc["input_kind"] == "folder" and "kitti" in doc["input_points"]
    assert [f["sample_token"] for f in doc["frames"]] == ["000000.bin", "000001.bin", "000002.bin"]
    for f in doc["frames"]:
        assert f["route_name"] in ("shallow", "medium", "deep")
        assert all(len(b["center"]) == 3 for b in f["boxes"])


def test_detect_refuses_point_file_options_on_a_dataroot_and_bad_files_up_front(tiny_dataroot, tmp_path, capsys):
    assert main(["detect", str(tiny_dataroot), "--out", str(tmp_path / "o"), "--format", "kitti"]) == 2
    assert "--format applies to a folder of point files" in capsys.readouterr().err
    folder = tmp_path / "frames"
    folder.mkdir()
    cloud(intensity_max=1.0).tofile(folder / "a.bin")
    np.zeros((3, 5), np.float32).tofile(folder / "b.bin")  # 60 bytes: refused by its size before the model loads
    assert main(["detect", str(folder), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "b.bin" in err and "not a multiple of 16" in err and "Traceback" not in err
    (folder / "b.bin").unlink()
    (folder / "bad.json").write_text(json.dumps({**RECORD, "rotation": [0, 0, 0, 0]}))
    assert main(["detect", str(folder), "--out", str(tmp_path / "o"), "--lidar-to-ego", str(folder / "bad.json")]) == 2
    assert "unit quaternion" in capsys.readouterr().err
    assert main(["detect", str(folder / "a.bin"), "--out", str(tmp_path / "one"), "--no-progress",
                 "--tracker", "none"]) == 0  # one file is a sequence of one frame


def test_lid_on_a_folder_and_on_one_file(kitti_folder, tmp_path, capsys):
    folder, _ = kitti_folder
    out = tmp_path / "lid"
    assert main(["lid", str(folder), "--out", str(out), "--no-progress", "--spaces", "xyz,pillar_rp"]) == 0
    text = capsys.readouterr().out
    assert "d̂ per frame" in text and "000002.bin" in text
    rows = (out / "frames.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("sample_token") and "d_pillar_rp" in rows[0]
    d = [float(r.split(",")[rows[0].split(",").index("d_pillar_rp")]) for r in rows[1:]]
    assert all(np.isfinite(d)) and all(1.0 < v < 40.0 for v in d)
    assert main(["lid", str(folder / "000001.bin"), "--out", str(tmp_path / "one"), "--no-progress",
                 "--spaces", "xyz", "--lidar-to-ego", "identity"]) == 0
    assert len((tmp_path / "one" / "frames.csv").read_text().splitlines()) == 2
    assert main(["lid", str(folder), "--out", str(tmp_path / "x"), "--split", "val"]) == 2
    assert "--split applies to a nuScenes dataroot" in capsys.readouterr().err
