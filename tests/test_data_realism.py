"""ehope summary --realism: statistics with known answers, folders of real-format sweeps, the command."""
import json

import numpy as np
import pytest
from pyquaternion import Quaternion

from ehope.cli import main
from ehope.data.realism import STATISTICS, mounting_angles, realism_report, sweep_statistics
from ehope.errors import DataError
from ehope.geometry import invert_transform, make_transform


def ring_grid(beams=32, steps=1084, rng_m=10.0, lo=-30.67, hi=10.67, ring=True, intensity=0.0) -> np.ndarray:
    """A full ring × azimuth grid of returns at ``rng_m`` metres (x, y, z, intensity[, ring])."""
    elev = np.radians(np.linspace(lo, hi, beams))[:, None]
    az = (np.arange(steps) * (2 * np.pi / steps))[None, :]
    e, a = np.broadcast_arrays(elev, az)
    cols = [rng_m * np.cos(e) * np.cos(a), rng_m * np.cos(e) * np.sin(a), rng_m * np.sin(e),
            np.full(e.shape, intensity)]
    if ring:
        cols.append(np.broadcast_to(np.arange(beams)[:, None], e.shape))
    return np.stack([c.ravel() for c in cols], axis=1).astype(np.float32)


def plane(z=-1.73, n=40) -> np.ndarray:
    """Points of a flat plane at height ``z``, 3–30 m from the sensor."""
    r, a = np.meshgrid(np.linspace(3, 30, n), np.linspace(0, 2 * np.pi, 4 * n, endpoint=False))
    return np.stack([r.ravel() * np.cos(a.ravel()), r.ravel() * np.sin(a.ravel()), np.full(r.size, z),
                     np.full(r.size, 10.0)], axis=1).astype(np.float32)


def test_flat_plane_is_all_ground():
    s = sweep_statistics(plane(-1.73))
    assert s.ground_mode_z == pytest.approx(-1.73, abs=1e-6)
    assert s.ground_within_2cm_pct == 100.0 and s.ground_std_m == pytest.approx(0.0, abs=1e-6)
    assert s.below_ground_pct == 0.0 and s.tall_pct == 0.0
    # No calibration: the mounting and ego-frame rows are n/a, not zero.
    assert s.mount_pitch_deg is None and s.ground_left_ego is None


def test_ring_azimuth_grid():
    s = sweep_statistics(ring_grid())
    assert s.ring_source == "ring column" and s.beams == 32 and s.records == 32 * 1084
    assert s.ring_records_min == s.ring_records_max == s.ring_records_median == 1084
    assert s.azimuth_steps == pytest.approx(1084, abs=0.01)
    assert s.azimuth_spacing_deg == pytest.approx(360 / 1084, abs=1e-4)
    assert s.azimuth_spacing_std_deg == pytest.approx(0.0, abs=1e-4)
    assert s.elevation_min_deg == pytest.approx(-30.67, abs=1e-3)
    assert s.elevation_max_deg == pytest.approx(10.67, abs=1e-3)
    assert s.records_within_1m == 0 and s.max_range == pytest.approx(10.0, abs=1e-4)
    # Without the ring column, the beams come from elevation clusters, and say so.
    c = sweep_statistics(ring_grid(ring=False))
    assert c.ring_source == "elevation clusters" and c.beams == 32
    assert c.azimuth_steps == pytest.approx(1084, abs=0.01) and c.elevation_min_deg == pytest.approx(-30.67, abs=1e-3)


def test_no_separable_beams_is_na():
    rng = np.random.default_rng(0)
    cloud = np.concatenate([rng.uniform(-30, 30, (5000, 3)), np.zeros((5000, 1))], axis=1)
    s = sweep_statistics(cloud)
    assert s.ring_source.startswith("n/a") and s.beams is None and s.azimuth_steps is None


def test_range_near_points_and_intensity_percentiles():
    far = np.array([[101.0, 0.0, 0.0, 0.0], [0.0, 60.0, -1.0, 0.0], [0.3, 0.2, 0.1, 0.0], [0.0, 0.5, 0.0, 0.0]])
    s = sweep_statistics(far)
    assert s.max_range == pytest.approx(101.0) and s.records_within_1m == 2
    pts = np.zeros((101, 4))
    pts[:, 0] = np.linspace(5, 20, 101)
    pts[:, 3] = np.arange(101)  # intensities 0..100: p5 = 5, p50 = 50, p95 = 95
    s = sweep_statistics(pts)
    assert (s.intensity_p5, s.intensity_p50, s.intensity_p95, s.intensity_max) == (5, 50, 95, 100)
    assert sweep_statistics(pts[:, :3]).intensity_p50 is None  # no intensity column: n/a
    assert sweep_statistics(np.array([[np.nan, 0, 0, 0], [5.0, 0, 0, 1]])).records == 2


def pitched(pitch_deg=1.4, height=1.84) -> Quaternion:
    """LIDAR_TOP's mounting: x to the ego's right (yaw -90°), the up axis leaning forward by pitch."""
    return Quaternion(axis=[0, 1, 0], degrees=pitch_deg) * Quaternion(axis=[0, 0, 1], degrees=-90)


def test_mounting_and_ego_ground():
    t = make_transform([0.94, 0.0, 1.84], list(pitched(1.4).elements))
    pitch, roll, yaw = mounting_angles(t)
    assert (pitch, roll, yaw) == pytest.approx((1.4, 0.0, -90.0), abs=1e-9)
    # A LIDAR_TOP calibration quaternion of nuScenes v1.0-mini: its up axis leans forward by ~1.4°.
    real = make_transform([0.94, 0, 1.84], [0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
                                            -0.7063073142877817])
    assert mounting_angles(real)[0] == pytest.approx(1.39, abs=0.01)
    # Ground +0.43 m on the left, -0.33 m on the right (ego frame), seen through that mounting.
    ego = plane(0.0)
    ego[:, 2] = np.where(ego[:, 1] > 0, 0.43, -0.33)
    sensor = ego.copy()
    sensor[:, :3] = ego[:, :3] @ invert_transform(t)[:3, :3].T + invert_transform(t)[:3, 3]
    s = sweep_statistics(sensor, t)
    assert s.ground_left_ego == pytest.approx(0.43, abs=1e-4) and s.ground_right_ego == pytest.approx(-0.33, abs=1e-4)
    assert s.mount_pitch_deg == pytest.approx(1.4) and s.mount_height_m == pytest.approx(1.84)


def test_dataroot_calibration_with_pitch(mini_layout, tmp_path):
    root = mini_layout(tmp_path / "mini")
    cs_path = root / "v1.0-mini" / "calibrated_sensor.json"
    cs = json.loads(cs_path.read_text())
    cs[0]["rotation"] = list(pitched(1.4).elements)
    cs_path.write_text(json.dumps(cs))
    report = realism_report(root, "v1.0-mini", max_sweeps=3)
    rows = {r.key: r for r in report.rows}
    assert report.kind == "dataroot" and len(report.sweeps) == 3 and report.sweeps_total == 6
    assert rows["mount_pitch_deg"].ours.median == pytest.approx(1.4) and rows["mount_pitch_deg"].within
    assert rows["mount_height_m"].ours.median == pytest.approx(1.84) and rows["mount_height_m"].ratio == pytest.approx(1.0)


def test_kitti_folder(tmp_path):
    folder = tmp_path / "velodyne"
    folder.mkdir()
    for i in range(3):  # a 64-beam sensor, KITTI layout: float32 x 4, reflectance 0-1
        ring_grid(64, 2000, 20.0 + i, -24.8, 2.0, ring=False, intensity=0.2).tofile(folder / f"{i:06d}.bin")
    (folder / "readme.txt").write_text("not a sweep, and not read")
    report = realism_report(folder, max_sweeps=2)
    rows = {r.key: r for r in report.rows}
    assert report.kind == "folder" and report.sweeps == ["000000.bin", "000002.bin"]
    assert report.ring_sources == {"elevation clusters": 2}
    assert rows["beams"].ours.median == 64 and rows["azimuth_steps"].ours.median == pytest.approx(2000, abs=0.1)
    assert rows["elevation_min_deg"].ours.median == pytest.approx(-24.8, abs=1e-3)
    assert rows["intensity_p50"].ours.median == pytest.approx(0.2 * 255, abs=1e-3)  # scaled to nuScenes' 0-255
    assert rows["mount_pitch_deg"].ours.median is None and rows["mount_pitch_deg"].within is None
    assert any("KITTI" in n for n in report.notes) and any("no calibration" in n for n in report.notes)
    md = report.to_markdown()
    assert "| beams" in md and "n/a" in md


def test_every_statistic_has_a_row_and_a_within_rule():
    keys = [s.key for s in STATISTICS]
    assert len(keys) == len(set(keys))
    d_hat = next(s for s in STATISTICS if s.key == "d_hat").reference
    assert d_hat.nearest(4.6) == 4.6 and d_hat.nearest(3.0) == 4.3 and d_hat.nearest(9.0) == 5.0


def test_realism_command_end_to_end(tiny_longtail, tmp_path, capsys):
    out = tmp_path / "r"
    args = ["summary", str(tiny_longtail), "--realism", "--max-sweeps", "3", "--no-progress", "--label", "world v1"]
    assert main([*args, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| records per sweep" in text and "within 25%" in text and f"wrote {out / 'realism.md'}" in text
    data = json.loads((out / "realism.json").read_text())
    assert data["label"] == "world v1" and data["kind"] == "dataroot" and len(data["sweeps"]) == 3
    assert data["sweeps_total"] == 240 and len(data["per_sweep"]) == 3
    rows = {r["key"]: r for r in data["rows"]}
    assert rows["beams"]["ours"]["median"] == 16 and rows["mount_height_m"]["ours"]["median"] == pytest.approx(1.84)
    assert rows["azimuth_steps"]["ours"]["median"] == pytest.approx(360, abs=0.5)
    assert (out / "realism.md").read_text().startswith("# Realism")
    # No overwrite without --force (before any work); --force overwrites.
    assert main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "already exists; pass --force" in err and len(err.splitlines()) == 1
    assert main([*args, "--out", str(out), "--force", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.split("\nwrote ")[0])["label"] == "world v1"


def test_help_explains_realism(capsys):
    with pytest.raises(SystemExit):
        main(["summary", "--help"])
    text = capsys.readouterr().out
    assert "--realism" in text and "KITTI" in text and "--max-sweeps" in text and "within 25 %" in text


def test_bad_inputs_are_one_line_errors(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    bad_bin = tmp_path / "bad_bin"
    bad_bin.mkdir()
    (bad_bin / "000000.bin").write_bytes(b"\x00" * 10)
    bad_npy = tmp_path / "bad_npy"
    bad_npy.mkdir()
    (bad_npy / "frame.npy").write_text("x y z\n1 2 3\n")
    wrong_shape = tmp_path / "wrong_shape"
    wrong_shape.mkdir()
    np.save(wrong_shape / "frame.npy", np.zeros((4, 7), np.float32))
    cases = [
        ([str(empty), "--realism"], str(empty), "holds no"),
        ([str(bad_bin), "--realism"], str(bad_bin / "000000.bin"), "not a multiple of 16"),
        ([str(bad_npy), "--realism"], str(bad_npy / "frame.npy"), "not a readable NumPy"),
        ([str(wrong_shape), "--realism"], str(wrong_shape / "frame.npy"), "(N, 3|4|5)"),
        ([str(tmp_path / "none"), "--realism"], str(tmp_path / "none"), "not found"),
        ([str(empty), "--realism", "--max-sweeps", "0"], "--max-sweeps", "≥ 1"),
        ([str(empty), "--max-sweeps", "3"], "--max-sweeps", "only apply with --realism"),
    ]
    for args, name, message in cases:
        capsys.readouterr()
        assert main(["summary", *args, "--no-progress"] if "--realism" in args else ["summary", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert name in err and message in err and len(err.splitlines()) == 1, err
    np.save(empty / "frame.npy", np.zeros((0, 4), np.float32))
    with pytest.raises(DataError, match="frame.npy holds no points"):
        realism_report(empty)


def test_world_v3_sweeps_are_near_the_real_figures(tmp_path):
    """The default world (v3, `nuscenes` sensor) on an urban scene: the statistics the World v2
    issue compares land where docs/simulator.md reports them (a few frames, full resolution)."""
    from ehope.sim import LidarConfig, generate_dataset

    root = generate_dataset(tmp_path / "w", "longtail", frames=3, seed=0, lidar=LidarConfig.preset("nuscenes"),
                            progress=False, scenarios=["intersection_busy_crosswalks", "construction_left_lane_closed"])
    rows = {r.key: r for r in realism_report(root, max_sweeps=6).rows}
    ours = {k: r.ours.median for k, r in rows.items()}
    assert ours["records"] == 34_688 and ours["ring_records_median"] == 1_084  # a record per ray
    assert ours["azimuth_steps"] == pytest.approx(1_084, rel=0.05) and ours["azimuth_spacing_std_deg"] > 0.1
    assert ours["max_range"] > 90 and ours["beams"] == 32
    assert 2_000 < ours["records_within_1m"] < 20_000  # lost rays and the ego's roof
    assert -2.1 < ours["ground_mode_z"] < -1.5  # the sensor 1.84 m up, the road crowned and graded
    assert ours["ground_within_2cm_pct"] < 15 and 0.08 < ours["ground_std_m"] < 0.2  # terrain, not a plane
    assert ours["max_z"] > 10 and ours["z_p99"] > 4  # buildings and trees
    assert rows["intensity_max"].ours.max > 200 and 5 <= ours["intensity_p50"] <= 25  # signs, plates: the bright tail
    assert ours["mount_pitch_deg"] == pytest.approx(1.39, abs=0.01)
    assert 4.3 <= ours["d_hat"] <= 5.2
