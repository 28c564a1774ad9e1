"""Calibration must measure d̂ exactly as the calibrated monitor will at inference.

The detector hands the monitor every stacked sweep and lets ``LIDConfig.newest_sweep_only``
decide; calibration must not cut the cloud to the key sweep behind the config's back, or a
monitor with ``newest_sweep_only=False`` is calibrated on other clouds than it routes.
"""
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ehope.lid import LIDConfig, LIDMonitor
from ehope.lid.calibrate import calibrate, estimate_frames

sys.path.insert(0, str(Path(__file__).parent))
from test_lid_calibrate import _frames  # noqa: E402


def _stacked_frames(n=6):
    """test_lid_calibrate's frames with a second, older sweep shifted 0.7 m (time lag 0.1 s)."""
    out = []
    for frame in _frames(n):
        old = frame.points.copy()
        old[:, 0] += 0.7
        old[:, 4] = 0.1  # one sweep older
        out.append(replace(frame, points=np.concatenate([frame.points, old])))
    return out


@pytest.mark.parametrize("newest_only", [True, False])
@pytest.mark.parametrize("space", ["xyz", "pillar_rp", "xyzt"])
def test_calibration_sees_what_the_monitor_sees(space, newest_only):
    frames = _stacked_frames()
    cfg = LIDConfig(feature_space=space, newest_sweep_only=newest_only)
    mon = LIDMonitor(cfg)
    d_hat, valid = estimate_frames(frames, mon, progress=False)
    expect = np.array([mon.estimate(f.points).d_hat for f in frames])
    assert valid.all()
    np.testing.assert_array_equal(d_hat, expect)
    cal = calibrate(frames, cfg, progress=False)
    assert cal.lid.newest_sweep_only == newest_only
