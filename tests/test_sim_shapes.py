"""Agents' shapes: the part boxes a LiDAR sees inside each annotation box
(``ehope.sim.shapes``; docs/simulator.md, the sensor's shapes)."""
from __future__ import annotations

import numpy as np
import pytest

from ehope.sim.shapes import agent_parts, shape_parts
from ehope.sim.world import static_track
from tests.test_sim_layout import CONSTRUCTION, longtail_layout

SIDEWALK_TOP = 0.15


@pytest.mark.parametrize("name", CONSTRUCTION)
def test_closure_barrier_is_its_box(name):
    for a in longtail_layout(name).agents:
        if a.category == "movable_object.barrier":
            assert shape_parts(a) == ((0.0, 0.0, 1.0, 1.0, 1.0),)  # the label is the geometry


@pytest.mark.parametrize("name", ["highway_truck_convoy", "urban_busy_sidewalks", "urban_fully_parked",
                                  "urban_cyclists", "intersection_busy_crosswalks"])
def test_every_shape_reaches_its_box_top(name):
    b = longtail_layout(name)
    for a in [b.ego] + b.agents:
        assert max(z1 for _, _, z1, _, _ in shape_parts(a)) == 1.0, a.category  # the top part reaches the box top


def test_riderless_bicycle_frame_fills_its_box():
    rng = np.random.default_rng(0)
    parked = static_track("vehicle.bicycle", (0.0, 0.0), 0.0, 3, rng, size=(0.6, 1.75, 1.3), ridden=False,
                          z_ground=SIDEWALK_TOP)
    assert [p[:3] for p in shape_parts(parked)] == [(0.0, 0.0, 1.0)]  # the frame fills the box


def test_agent_parts_lie_inside_the_box():
    rng = np.random.default_rng(0)
    for cat in ("vehicle.car", "vehicle.truck", "vehicle.trailer", "vehicle.bicycle", "human.pedestrian.adult"):
        a = static_track(cat, (0.0, 0.0), 0.0, 5, rng)
        parts = agent_parts(a, 5)
        w, l, h = a.size
        for f in range(5):
            c = parts.at(f)
            lo, hi = c - parts.size[:, [1, 0, 2]] / 2, c + parts.size[:, [1, 0, 2]] / 2
            assert np.all(lo >= [-l / 2 - 1e-9, -w / 2 - 1e-9, -1e-9]), cat
            assert np.all(hi <= [l / 2 + 1e-9, w / 2 + 1e-9, h + 1e-9]), cat
