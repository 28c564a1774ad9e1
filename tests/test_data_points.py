"""read_pcd_bin: round trips, the 20-byte record rule, and non-finite rows."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from ehope.data import load_pcd_bin, read_pcd_bin
from ehope.errors import DataError

finite_or_not = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(0, 50), st.just(5)), elements=finite_or_not))
def test_round_trip_drops_exactly_the_nonfinite_rows(tmp_path_factory, pts):
    path = tmp_path_factory.mktemp("pcd") / "x.pcd.bin"
    pts.tofile(path)
    pf = load_pcd_bin(path)
    keep = np.isfinite(pts).all(axis=1)
    assert pf.num_raw == len(pts) and pf.num_dropped == int((~keep).sum())
    assert pf.points.dtype == np.float32 and pf.points.shape == (int(keep.sum()), 5)
    assert np.array_equal(pf.points, pts[keep])
    assert np.array_equal(read_pcd_bin(path), pts[keep])


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 200).filter(lambda n: n % 20))
def test_sizes_that_are_not_whole_records_are_rejected(tmp_path_factory, nbytes):
    path = tmp_path_factory.mktemp("pcd") / "bad.pcd.bin"
    path.write_bytes(b"\0" * nbytes)
    with pytest.raises(DataError, match=rf"bad\.pcd\.bin has {nbytes} bytes, not a multiple of 20"):
        read_pcd_bin(path)


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(DataError, match="LiDAR file not found: .*gone.pcd.bin"):
        read_pcd_bin(tmp_path / "gone.pcd.bin")
    (tmp_path / "empty.pcd.bin").write_bytes(b"")
    assert read_pcd_bin(tmp_path / "empty.pcd.bin").shape == (0, 5)
    with pytest.raises(DataError, match="LiDAR file not found"):
        read_pcd_bin(tmp_path)  # a folder is not a file


def test_a_folder_frame_drops_the_records_a_sweep_holds_at_the_sensor(tmp_path):
    """A LIDAR_TOP file read from a folder loses its no-return records (within 1 m) as the loader's do."""
    from ehope.data.frames import read_frame_file

    pts = np.array([[0.01, 0.0, 0.0, 0.0, 3], [0.3, 0.4, 0.0, 0.0, 5], [10.0, 0.0, -1.8, 20.0, 7]], np.float32)
    path = tmp_path / "sweep.pcd.bin"
    pts.tofile(path)
    got = read_frame_file(path)
    np.testing.assert_allclose(got, [[10.0, 0.0, -1.8, 20.0, 0.0]])


def test_newest_sweep_keeps_the_smallest_lag_and_leaves_single_sweeps_alone():
    from ehope.data.points import newest_sweep

    stack = np.array([[0, 0, 0, 1, 0.2], [1, 0, 0, 1, 0.0], [2, 0, 0, 1, 0.1], [3, 0, 0, 1, 0.0005],
                      [4, 0, 0, 1, np.nan]], np.float32)
    np.testing.assert_array_equal(newest_sweep(stack)[:, 0], [1, 3])
    one = stack[[1, 3]]
    assert newest_sweep(one) is one and newest_sweep(stack[:, :4]).shape == (5, 4)
    assert newest_sweep(np.zeros((0, 5))).shape == (0, 5)
