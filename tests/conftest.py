"""Shared fixtures: tiny embedded-world dataroots, generated once per test session.

Both use a 16-beam x 360-step LiDAR so they build in a few seconds.
- ``tiny_dataroot``: the train suite, one scene per family (6 scenes x 12 frames),
  splits ``synth_train`` (5 scenes) and ``synth_val`` (1 scene).
- ``tiny_longtail``: three scripted long-tail scenarios x 80 frames, split ``longtail``:
  a parked car hidden by a passing truck for > 5 s (an Occ-Track event), a construction
  zone with its retroreflective sign (lane closure + temporary speed limit), a junction.
"""
from __future__ import annotations

import pytest
from hypothesis import settings

from ehope.sim import LidarConfig, generate_dataset

# No per-example deadline: on a shared 2-core machine one example can take 0.3 s for reasons
# that have nothing to do with the code (hypothesis' 200 ms default made
# test_yaw_quaternion_matches_pyquaternion fail under load). Speed is the benchmarks' job.
settings.register_profile("ehope", deadline=None)
settings.load_profile("ehope")

TINY_LIDAR = LidarConfig(beams=16, azimuth_steps=360)
TINY_LONGTAIL_SCENARIOS = ("occlusion_parked_car_truck", "construction_left_lane_closed", "intersection_straight")


@pytest.fixture(scope="session")
def tiny_dataroot(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_dataroot")
    return generate_dataset(out, "train", scenes=6, frames=12, seed=0, force=True, lidar=TINY_LIDAR, progress=False)


@pytest.fixture(scope="session")
def tiny_longtail(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_longtail")
    return generate_dataset(out, "longtail", frames=80, seed=0, force=True, lidar=TINY_LIDAR, progress=False,
                            scenarios=TINY_LONGTAIL_SCENARIOS)
