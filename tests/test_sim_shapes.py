"""Agents' shapes: the part boxes a LiDAR sees inside each annotation box, their size
distributions, and what a sensor returns from them (``ehope.sim.shapes``;
docs/simulator.md, the sensor's shapes)."""
from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from ehope.sim.lidar import RETRO, BoxSet, LidarConfig, RayCaster
from ehope.sim.shapes import (
    CATEGORY_SPECS,
    DT,
    PLATE,
    SHAPES,
    STANDING,
    STRIDE,
    SURFACES,
    agent_parts,
    sample_size,
    shape_parts,
)
from ehope.sim.world import build_path, static_track, track_on_path
from tests.test_sim_layout import CONSTRUCTION, longtail_layout

SIDEWALK_TOP = 0.15
FRAMES = 30
PEDESTRIANS = [c for c in CATEGORY_SPECS if c.startswith("human.pedestrian")]
PLATED = ("vehicle.car", "vehicle.emergency.police", "vehicle.emergency.ambulance", "vehicle.truck",
          "vehicle.bus.rigid")
# nuScenes' per-class mean boxes (w, l, h), as mmdetection3d's nuScenes anchors hold them.
NUSCENES_MEANS = {
    "vehicle.car": (1.95, 4.61, 1.72), "vehicle.truck": (2.46, 6.74, 2.73), "vehicle.trailer": (2.87, 12.01, 3.82),
    "vehicle.bus.rigid": (2.94, 11.19, 3.47), "vehicle.construction": (2.73, 6.38, 3.13),
    "vehicle.bicycle": (0.60, 1.68, 1.27), "vehicle.motorcycle": (0.76, 2.10, 1.44),
    "human.pedestrian.adult": (0.66, 0.73, 1.76), "movable_object.trafficcone": (0.40, 0.40, 1.06),
    "movable_object.barrier": (2.49, 0.49, 0.98),
}


def _walker(category="human.pedestrian.adult", speed=1.4, frames=FRAMES, seed=0, **kw):
    path = build_path((0.0, 0.0), 0.3, [("straight", 100.0)])
    s = 10.0 + np.cumsum(np.full(frames, speed * DT))
    return track_on_path(category, path, s, np.random.default_rng(seed), **kw)


def _inside(track, parts, frames):
    w, l, h = track.size
    for f in range(frames):
        c = parts.at(f)
        lo, hi = c - parts.size[:, [1, 0, 2]] / 2, c + parts.size[:, [1, 0, 2]] / 2
        assert np.all(lo >= [-l / 2 - 1e-9, -w / 2 - 1e-9, -1e-9]), (track.category, f)
        assert np.all(hi <= [l / 2 + 1e-9, w / 2 + 1e-9, h + 1e-9]), (track.category, f)


# --- the parts lie inside the label -----------------------------------------------------------

@pytest.mark.parametrize("name", CONSTRUCTION)
def test_closure_barrier_is_a_jersey_profile_spanning_its_box(name):
    for a in longtail_layout(name).agents:
        if a.category == "movable_object.barrier":
            parts = shape_parts(a)
            assert all(p.w == 1.0 and p.x == 0.0 and p.y == 0.0 for p in parts)  # each step spans the long side
            assert (parts[0].z0, parts[0].l, parts[-1].z1) == (0.0, 1.0, 1.0)  # the base fills the footprint
            assert all(b.z0 == a_.z1 and b.l < a_.l for a_, b in pairwise(parts))  # narrowing upwards


@pytest.mark.parametrize("name", ["highway_truck_convoy", "urban_busy_sidewalks", "urban_fully_parked",
                                  "urban_cyclists", "intersection_busy_crosswalks"])
def test_every_shape_reaches_its_box_top(name):
    b = longtail_layout(name)
    for a in [b.ego] + b.agents:
        assert max(p.z1 for p in shape_parts(a)) == 1.0, a.category  # the top part reaches the box top


def test_riderless_bicycle_frame_fills_its_box():
    rng = np.random.default_rng(0)
    parked = static_track("vehicle.bicycle", (0.0, 0.0), 0.0, 3, rng, size=(0.6, 1.75, 1.3), ridden=False,
                          z_ground=SIDEWALK_TOP)
    assert [p[:3] for p in shape_parts(parked)] == [(0.0, 0.0, 1.0)]  # the frame fills the box


@pytest.mark.parametrize("category", list(CATEGORY_SPECS))
def test_agent_parts_lie_inside_the_box(category):
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = static_track(category, (0.0, 0.0), 0.0, 5, rng)
        _inside(a, agent_parts(a, 5), 5)
    if category.startswith("human.pedestrian"):
        for speed in (0.8, 1.4, 2.5):  # limbs swinging, every frame, however long the stride
            a = _walker(category, speed, seed=int(speed * 10))
            parts = agent_parts(a, FRAMES)
            assert len(parts.center) == FRAMES
            _inside(a, parts, FRAMES)


def test_every_category_has_its_shape():
    for c in CATEGORY_SPECS:
        assert c in SHAPES and len(SHAPES[c]) >= 3, c


# --- what makes each class look like itself --------------------------------------------------

def _top_profile(parts, xs):
    """The highest part top (fraction of h) over each x (fraction of l, 0 = centre)."""
    return np.array([max([p.z1 for p in parts if abs(x - p.x) <= p.l / 2] or [0.0]) for x in xs])


@pytest.mark.parametrize("category", ["vehicle.car", "vehicle.emergency.police"])
def test_car_front_differs_from_its_back(category):
    parts = SHAPES[category]
    xs = np.linspace(0.02, 0.48, 24)
    front, back = _top_profile(parts, xs), _top_profile(parts, -xs)
    assert not np.allclose(front, back)
    cabin = [p for p in parts if p.surface == "dark" and p.z0 > 0.3]  # the glass above the beltline
    bonnet = 0.5 - max(p.x + p.l / 2 for p in cabin)
    boot = min(p.x - p.l / 2 for p in cabin) + 0.5
    assert bonnet > 2 * boot  # a long bonnet ahead of the cabin, a short boot behind it
    wheels = [p for p in parts if p.surface == "dark" and p.z0 == 0.0]
    assert len(wheels) == 2 and all(p.w == 1.0 for p in wheels)  # a wheel at each corner
    body = max((p for p in parts if p.surface == "body"), key=lambda p: p.l)
    assert 0.08 < body.z0 < 0.12 and body.w < 1.0  # ground clearance; the wheels stand proud of the sides


def test_truck_cab_stands_ahead_of_a_taller_cargo_box():
    parts = SHAPES["vehicle.truck"]
    cab = [p for p in parts if p.x > 0.3 and p.z1 > 0.4]
    cargo = max(parts, key=lambda p: p.l * (p.z1 - p.z0))
    assert max(p.z1 for p in cab) < cargo.z1 == 1.0
    assert min(p.x - p.l / 2 for p in cab) > cargo.x + cargo.l / 2  # a gap between cab and box


def test_trailer_body_rides_on_rear_wheels_only():
    parts = SHAPES["vehicle.trailer"]
    wheels = [p for p in parts if p.surface == "dark"]
    assert wheels and all(p.x < -0.25 for p in wheels)
    body = max(parts, key=lambda p: p.l)
    assert body.z0 > 0.25 and body.z1 == 1.0  # a raised floor, held up in front by the tractor


def test_cone_is_a_tapered_stack_with_a_bright_collar():
    parts = SHAPES["movable_object.trafficcone"]
    assert all(b.w < a.w and b.z0 == a.z1 for a, b in pairwise(parts))
    assert [p.surface for p in parts].count("retro") == 1
    assert CATEGORY_SPECS["movable_object.trafficcone"][0][2] > 1.0  # nuScenes' cones are the tall kind


@pytest.mark.parametrize("category", PLATED)
def test_plates_are_retro_reflective_at_both_ends(category):
    a = static_track(category, (0.0, 0.0), 0.0, 3, np.random.default_rng(1), size=CATEGORY_SPECS[category][0])
    parts = agent_parts(a, 3)
    plates = np.flatnonzero(parts.reflectivity > RETRO)
    assert len(plates) == 2
    ends = parts.at(0)[plates, 0] + np.sign(parts.at(0)[plates, 0]) * parts.size[plates, 1] / 2
    assert sorted(ends) == pytest.approx([-a.size[1] / 2, a.size[1] / 2])  # flush with the front and the back
    assert parts.size[plates, 0] == pytest.approx([PLATE[0]] * 2) and parts.size[plates, 2] == pytest.approx([PLATE[1]] * 2)
    assert np.all(parts.reflectivity[np.setdiff1d(np.arange(len(parts.size)), plates)] <= RETRO)


def test_construction_worker_wears_a_bright_vest():
    for parts in (SHAPES["human.pedestrian.construction_worker"], STANDING["human.pedestrian.construction_worker"]):
        assert [p.surface for p in parts].count("vest") == 1
    a = static_track("human.pedestrian.construction_worker", (0.0, 0.0), 0.0, 3, np.random.default_rng(0))
    assert agent_parts(a, 3).reflectivity.max() == SURFACES["vest"] == 0.8


def test_ridden_cycle_has_wheels_and_a_rider():
    for c in ("vehicle.bicycle", "vehicle.motorcycle"):
        parts = SHAPES[c]
        wheels = [p for p in parts if p.surface == "dark"]
        assert len(wheels) == 2 and {np.sign(p.x) for p in wheels} == {-1.0, 1.0}  # front and back
        assert all(p.w < 0.25 for p in wheels)  # thin discs
        assert max(p.z1 for p in parts if p.surface == "body") == 1.0  # the rider's head tops the box


# --- walking ----------------------------------------------------------------------------------

def test_standing_pedestrian_is_rigid():
    for c in PEDESTRIANS:
        a = static_track(c, (0.0, 0.0), 1.0, FRAMES, np.random.default_rng(0))
        parts = agent_parts(a, FRAMES)
        assert len(parts.center) == 1 and shape_parts(a) == STANDING[c]
        assert len(_walker(c).xy) == FRAMES and len(agent_parts(_walker(c), FRAMES).center) == FRAMES


def test_legs_swing_with_the_stride_when_walking():
    a = _walker(speed=1.4)
    parts = agent_parts(a, FRAMES)
    rows = shape_parts(a)
    left, right = (next(k for k, p in enumerate(rows) if p.swing * s > 0 and p.z0 == 0.0) for s in (1, -1))
    arm = next(k for k, p in enumerate(rows) if p.swing < 0 and p.z0 > 0.0)  # the left arm
    dx = parts.center[:, :, 0] - np.array([p.x for p in rows]) * a.size[1]
    walked = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(a.xy, axis=0).T))])
    gait = np.sin(2 * np.pi * walked / (STRIDE * a.size[2] / 1.76))
    assert np.ptp(dx[:, left]) > 0.25  # the foot's swing, metres fore and aft
    assert np.corrcoef(dx[:, left], gait)[0, 1] > 0.99  # one period per stride walked
    assert dx[:, right] == pytest.approx(-dx[:, left])  # the other leg in antiphase
    assert np.corrcoef(dx[:, arm], dx[:, left])[0, 1] < -0.99  # an arm swings against its leg
    assert np.allclose(parts.center[:, :, 1:], parts.center[:1, :, 1:])  # only fore and aft


def test_limbs_rest_while_a_walker_waits():
    path = build_path((0.0, 0.0), 0.0, [("straight", 100.0)])
    s = 10.0 + np.minimum(np.arange(FRAMES), 12) * 0.14  # walks 1.2 s, then waits
    a = track_on_path("human.pedestrian.adult", path, s, np.random.default_rng(0))
    parts = agent_parts(a, FRAMES)
    rest = np.array([p.x for p in shape_parts(a)]) * a.size[1]
    assert np.ptp(parts.center[:8, :, 0], axis=0).max() > 0.1
    assert np.allclose(parts.center[16:, :, 0], rest)


# --- size distributions ----------------------------------------------------------------------

@pytest.mark.parametrize("category", list(NUSCENES_MEANS))
def test_size_means_match_nuscenes(category):
    rng = np.random.default_rng(3)
    sizes = np.stack([sample_size(category, rng) for _ in range(4000)])
    assert sizes.mean(0) == pytest.approx(NUSCENES_MEANS[category], rel=0.02)
    assert np.all(sizes.std(0) > 0)


def test_trucks_and_trailers_vary_most_in_length():
    rng = np.random.default_rng(4)
    spread = {c: np.stack([sample_size(c, rng) for _ in range(3000)]).std(0) / CATEGORY_SPECS[c][0]
              for c in ("vehicle.car", "vehicle.truck", "vehicle.trailer")}
    assert 0.05 < spread["vehicle.car"][1] < 0.09
    assert spread["vehicle.truck"][1] > 0.1 and spread["vehicle.trailer"][1] > 0.1


# --- what the sensor returns -----------------------------------------------------------------

LIDAR = LidarConfig(intensity_model="calibrated")


def _render(track, xy, yaw, lidar=LIDAR, seed=0):
    """One sweep of a sensor at the origin of its level frame with ``track`` standing at
    ``xy`` (heading ``yaw``): points, and per point the part it hit (-1 ground)."""
    parts = agent_parts(track, 1)
    c, s = np.cos(yaw), np.sin(yaw)
    off = parts.at(0)
    center = np.stack([xy[0] + off[:, 0] * c - off[:, 1] * s, xy[1] + off[:, 0] * s + off[:, 1] * c,
                       off[:, 2] - lidar.mount_height], -1)
    n = len(center)
    boxes = BoxSet(center=center, size=parts.size, yaw=np.full(n, yaw), reflectivity=parts.reflectivity,
                   group=np.zeros(n, np.int64))
    sweep = RayCaster(lidar).cast(boxes, np.random.default_rng(seed))
    return sweep.points, sweep.hit_box, parts


def _car():
    return static_track("vehicle.car", (0.0, 0.0), 0.0, 1, np.random.default_rng(0), size=(1.95, 4.61, 1.72))


def test_rendered_car_shows_its_wheels_and_bright_plates():
    car = _car()
    pts, hit, parts = _render(car, (6.0, -2.5), 0.0)  # its back and left side face the sensor
    wheels = np.flatnonzero((parts.reflectivity == SURFACES["dark"]) & (parts.at(0)[:, 2] < 0.5))
    plates = np.flatnonzero(parts.reflectivity > RETRO)
    assert np.isin(hit, wheels).sum() >= 10
    on_plate = np.isin(hit, plates)
    assert on_plate.sum() >= 3 and np.all(pts[on_plate, 3] >= 101)  # retro-reflective: the bright tail
    on_car = hit >= 0
    assert np.all(pts[on_car & ~on_plate, 3] <= 100)  # paint, glass and tyres stay diffuse
    assert (pts[on_car, 2] + LIDAR.mount_height).min() < 0.3  # the wheels reach the ground


def test_rendered_car_front_and_back_look_different():
    car = _car()
    near_end_top = []
    for yaw in (0.0, np.pi):  # its back, then its front towards the sensor
        pts, hit, _ = _render(car, (7.0, 0.0), yaw)
        p = pts[hit >= 0]
        face = p[:, 0].min()
        near_end_top.append((p[p[:, 0] < face + 0.7, 2] + LIDAR.mount_height).max())
    back, front = near_end_top
    assert back > front + 0.4  # the cabin rises near the short boot; a long low bonnet in front
