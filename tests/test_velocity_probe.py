"""benchmarks.velocity_probe: the lag counterfactuals change only the time-lag column."""
import numpy as np

from benchmarks.velocity_probe import with_lag
from ehope.structures import Frame


def _frame(points):
    return Frame(points=points, timestamp=0, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4), sample_token="s",
                 scene_token="c", scene_name="n", frame_index=0, boxes=None, meta={})


def test_lag_counterfactuals():
    pts = np.array([[1, 2, 0, 5, 0.0], [3, 4, 0, 5, 0.1], [5, 6, 0, 5, 0.2]], np.float32)
    frame = _frame(pts)
    assert with_lag(frame, "keep") is frame
    zero, rev = with_lag(frame, "zero").points, with_lag(frame, "reverse").points
    np.testing.assert_array_equal(zero[:, :4], pts[:, :4])
    np.testing.assert_array_equal(zero[:, 4], 0)
    np.testing.assert_allclose(rev[:, 4], [0.2, 0.1, 0.0], atol=1e-7)
    np.testing.assert_array_equal(frame.points, pts)  # the input frame is left alone
    assert with_lag(_frame(pts[:, :4]), "zero").points.shape == (3, 4)
