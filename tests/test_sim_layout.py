"""The simulator's layouts: no agent's body ever enters a static structure, every box is
its geometry (docs/simulator.md, the world's layout).

Scenes are built, not ray-cast. The overlap oracle is shapely's polygon intersection, not
the simulator's own separating-axis test. Layout checks look at the builder's agents before
``SceneBuilder.spec`` drops any that would enter an obstacle, so they check the layout
itself, not the safety net.
"""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from ehope.sim.scenarios import BUILDERS, LANE_W, LONGTAIL_SCENARIOS, SceneBuilder, build_scene, lane_y, train_scenario
from ehope.sim.world import build_path, static_track, track_on_path, trailer_behind

FRAMES, DT = 100, 0.1
SIDEWALK_TOP = 0.15
# What an agent's body must not enter (a sidewalk is ground: pedestrians stand on it).
OBSTACLES = ("building", "wall", "guardrail", "pole", "vegetation", "sign", "sign_post")
BY_NAME = {sc.name: (i, sc) for i, sc in enumerate(LONGTAIL_SCENARIOS)}


def _layout(scenario, rng):
    """The builder of a scene: its agents before the structure check, the ego, structures."""
    return BUILDERS[scenario.family](rng, FRAMES, DT, **scenario.params)


def longtail_layout(name: str, seed: int = 0):
    """The long-tail scene ``name`` as the suite builds it (same random stream as the writer)."""
    i, sc = BY_NAME[name]
    return _layout(sc, np.random.default_rng([seed, 1, i]))


def train_layout(index: int, seed: int = 0):
    sc = train_scenario(index, np.random.default_rng([seed, 7_000_001, index]))
    return sc, _layout(sc, np.random.default_rng([seed, 2, index]))


def _rects(xy, yaw, w, l):
    """Shapely rectangles (one per row of ``xy``): w across the heading, l along it."""
    xy = np.atleast_2d(xy)
    yaw = np.broadcast_to(yaw, len(xy))
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([(l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2)])
    x = xy[:, None, 0] + corners[None, :, 0] * c[:, None] - corners[None, :, 1] * s[:, None]
    y = xy[:, None, 1] + corners[None, :, 0] * s[:, None] + corners[None, :, 1] * c[:, None]
    return shapely.polygons(np.stack([x, y], -1))


def _tracks(b):
    return [("ego", b.ego)] + [(k, a) for k, a in enumerate(b.agents)]


def entries(b, kinds=OBSTACLES) -> list[tuple]:
    """(agent index or 'ego', category, structure kind, frames) for every agent that enters a
    structure of ``kinds``: footprints with a common area and overlapping height ranges."""
    sts = [st for st in b.structures if st.kind in kinds]
    if not sts:
        return []
    polys = np.array([_rects(st.center[:2], st.yaw, st.size[0], st.size[1])[0] for st in sts])
    z_lo = np.array([st.center[2] - st.size[2] / 2 for st in sts])
    z_hi = np.array([st.center[2] + st.size[2] / 2 for st in sts])
    tree = shapely.STRtree(polys)
    out = []
    for name, a in _tracks(b):
        boxes = _rects(a.xy, a.yaw, a.size[0], a.size[1])
        frame, j = tree.query(boxes, predicate="intersects")
        deep = shapely.area(shapely.intersection(boxes[frame], polys[j])) > 1e-6
        up = np.minimum(z_hi[j], a.z + a.size[2] / 2) - np.maximum(z_lo[j], a.z - a.size[2] / 2) > 1e-6
        hit = deep & up
        for jj in np.unique(j[hit]):
            out.append((name, a.category, sts[jj].kind, sorted(set(frame[hit & (j == jj)].tolist()))))
    return out


# --- right turns and the corner poles (intersection family) ---------------------------------

INTERSECTIONS = [sc.name for sc in LONGTAIL_SCENARIOS if sc.family == "intersection"]


def test_right_turning_ego_clears_the_corner_pole():
    b = longtail_layout("intersection_right_turn")
    assert not [e for e in entries(b) if e[0] == "ego"]


@pytest.mark.parametrize("name", INTERSECTIONS)
def test_no_vehicle_sweeps_over_a_kerb_corner_or_its_pole(name):
    """Turning vehicles (the widest trucks and buses included) keep off the corner poles and
    the sidewalk corners."""
    b = longtail_layout(name)
    hits = [e for e in entries(b, ("pole", "sidewalk")) if e[0] == "ego" or e[1].startswith("vehicle")]
    assert not hits, hits


# --- the highway median ----------------------------------------------------------------------

MEDIAN_SCENES = [sc.name for sc in LONGTAIL_SCENARIOS if sc.family == "highway"
                 or (sc.family == "weather" and sc.params.get("layout", "highway") == "highway")]


@pytest.mark.parametrize("name", MEDIAN_SCENES)
def test_median_poles_stand_on_the_median_wall(name):
    b = longtail_layout(name)
    walls = [st for st in b.structures if st.kind == "wall"]
    median_poles = [st for st in b.structures if st.kind == "pole" and abs(st.center[1]) < LANE_W]
    assert median_poles and walls
    wall_area = shapely.union_all([_rects(w.center[:2], w.yaw, w.size[0], w.size[1])[0] for w in walls])
    for p in median_poles:
        assert wall_area.contains(_rects(p.center[:2], p.yaw, p.size[0], p.size[1])[0]), p.center
    assert not entries(b, ("pole", "wall"))


# --- barriers --------------------------------------------------------------------------------

CONSTRUCTION = [sc.name for sc in LONGTAIL_SCENARIOS if sc.family == "construction"]


@pytest.mark.parametrize("name", CONSTRUCTION)
def test_closure_barriers_stand_across_the_closed_lane(name):
    """A closure barrier's long side (w, across its heading, as nuScenes annotates a barrier)
    runs across the closed lane, and the barriers lie inside it."""
    _, sc = BY_NAME[name]
    closed = sc.params.get("closed_lane", 1)
    b = longtail_layout(name)
    barriers = [a for a in b.agents if a.category == "movable_object.barrier"]
    assert len(barriers) >= 2
    lo, hi = sorted((lane_y(closed) - LANE_W / 2, lane_y(closed) + LANE_W / 2))
    for a in barriers:
        assert a.size[0] > a.size[1]  # w is the long side
        assert np.allclose(np.sin(a.yaw), 0.0)  # heading along the road, so w lies across it
        ys = shapely.get_coordinates(_rects(a.xy[0], a.yaw[0], a.size[0], a.size[1]))[:, 1]
        assert lo <= ys.min() and ys.max() <= hi, (ys, lo, hi)


def test_breakdown_barrier_stands_across_the_shoulder():
    b = longtail_layout("highway_emergency_vehicles")
    (barrier,) = [a for a in b.agents if a.category == "movable_object.barrier"]
    assert np.allclose(np.sin(barrier.yaw), 0.0)
    half = 3 * LANE_W  # the road's edge; the hard shoulder lies beyond it
    ys = shapely.get_coordinates(_rects(barrier.xy[0], barrier.yaw[0], *barrier.size[:2]))[:, 1]
    assert ys.max() < -half


@pytest.mark.parametrize("name", ["urban_two_lane_avenue", "urban_quiet_street"])
def test_roadworks_pit_is_closed_by_its_barriers(name):
    """The pit's end barriers stand across the parking lane, its side row along the road."""
    b = longtail_layout(name)
    barriers = [a for a in b.agents if a.category == "movable_object.barrier"]
    assert len(barriers) == 5
    across = [a for a in barriers if np.allclose(np.sin(a.yaw[0]), 0.0)]
    along = [a for a in barriers if np.allclose(np.abs(np.sin(a.yaw[0])), 1.0)]
    assert len(across) == 2 and len(along) == 3
    xs = sorted(a.xy[0, 0] for a in across)
    assert all(xs[0] < a.xy[0, 0] < xs[1] for a in along)


# --- buildings and sidewalks -----------------------------------------------------------------

@pytest.mark.parametrize("family", ["urban", "intersection", "occlusion"])
def test_buildings_stay_behind_the_sidewalks(family):
    names = [sc.name for sc in LONGTAIL_SCENARIOS if sc.family == family]
    for name in names:
        b = longtail_layout(name)
        walks = [st for st in b.structures if st.kind == "sidewalk"]
        walk_area = shapely.union_all([_rects(s.center[:2], s.yaw, s.size[0], s.size[1])[0] for s in walks])
        for st in b.structures:
            if st.kind == "building":
                poly = _rects(st.center[:2], st.yaw, st.size[0], st.size[1])[0]
                assert poly.intersection(walk_area).area < 1e-6, (name, st.center, st.size)
        assert not [e for e in entries(b, ("building",))], name


# --- boxes are their geometry ----------------------------------------------------------------

@pytest.mark.parametrize("name", ["highway_truck_convoy", "urban_busy_sidewalks", "urban_fully_parked",
                                  "urban_cyclists", "intersection_busy_crosswalks"])
def test_every_box_stands_on_the_ground(name):
    b = longtail_layout(name)
    for a in [b.ego] + b.agents:
        bottom = a.z - a.size[2] / 2
        assert np.isclose(bottom, 0.0) or np.isclose(bottom, SIDEWALK_TOP), (a.category, bottom)


def test_riderless_bicycle_box_is_as_tall_as_its_frame():
    rng = np.random.default_rng(0)
    ridden = static_track("vehicle.bicycle", (0.0, 0.0), 0.0, 3, rng, size=(0.6, 1.75, 1.3))
    parked = static_track("vehicle.bicycle", (0.0, 0.0), 0.0, 3, rng, size=(0.6, 1.75, 1.3), ridden=False,
                          z_ground=SIDEWALK_TOP)
    assert ridden.size[2] == pytest.approx(1.3)
    assert parked.size[2] == pytest.approx(0.8 * 1.3)  # the frame alone, without the rider
    assert parked.z - parked.size[2] / 2 == pytest.approx(SIDEWALK_TOP)


def test_trailer_box_stands_on_the_ground():
    rng = np.random.default_rng(0)
    path = build_path((0.0, 0.0), 0.0, [("straight", 100.0)])
    s = np.linspace(40, 50, 5)
    truck = track_on_path("vehicle.truck", path, s, rng)
    trailer = trailer_behind(truck, path, s, rng, index=0)
    assert trailer.z - trailer.size[2] / 2 == pytest.approx(0.0)


# --- the safety net --------------------------------------------------------------------------

def test_spec_drops_an_agent_that_enters_a_structure_with_its_trailer():
    rng = np.random.default_rng(0)
    b = SceneBuilder(rng, 10, DT)
    b.set_ego(build_path((-300.0, lane_y(0)), 0.0, [("straight", 400.0)]), np.full(10, 300.0))
    b.box("wall", (50.0, -LANE_W * 2, 0.5), (0.3, 40.0, 1.0))
    far = build_path((-100.0, lane_y(1, -1)), 0.0, [("straight", 400.0)])
    into_wall = build_path((-100.0, -LANE_W * 2), 0.0, [("straight", 400.0)])
    s = np.linspace(100.0, 140.0, 10)
    assert b.vehicle("vehicle.car", far, s)
    assert b.vehicle("vehicle.truck", into_wall, s, trailer=True)
    assert b.vehicle("vehicle.truck", far, s - 30.0, trailer=True)
    spec = b.spec("t", "highway", "t", "")
    assert len(b.agents) == 5 and len(spec.agents) == 3
    assert [a.category for a in spec.agents] == ["vehicle.car", "vehicle.truck", "vehicle.trailer"]
    assert spec.agents[2].attached_to == 1


# --- the general invariant -------------------------------------------------------------------

def _all_layouts():
    for name, (i, sc) in BY_NAME.items():
        yield sc, name, longtail_layout(name)
    for index in range(12):  # two per family
        sc, b = train_layout(index)
        yield sc, f"train-{index} ({sc.family})", b


def test_no_agent_ever_enters_a_structure():
    """Over the whole long-tail suite and twelve train scenes, no agent's box (the ego's
    included) ever shares volume with a building, wall, guard rail, pole, tree, bush or sign,
    and nothing but a pedestrian ever enters a sidewalk slab (what stands on one stands on its
    top), before the builder's own check; so that check drops nothing and every scripted
    role (occluder, hidden target, lead car, jaywalker) is still in the scene."""
    bad = {}
    for sc, name, b in _all_layouts():
        hits = entries(b) + [e for e in entries(b, ("sidewalk",)) if not e[1].startswith("human")]
        if hits:
            bad[name] = hits
            continue
        roles = sorted(a.role for a in b.agents if a.role)
        spec = b.spec(name, sc.family, sc.name, sc.description)
        assert len(spec.agents) == len(b.agents), name
        assert sorted(a.role for a in spec.agents if a.role) == roles, name
    n = sum(len(v) for v in bad.values())
    assert not bad, f"{n} agent/structure entries in {len(bad)} scenes, e.g. {[(k, v[:2]) for k, v in bad.items()][:4]}"


def test_same_seed_same_layout():
    i, sc = BY_NAME["intersection_right_turn"]
    a = build_scene(sc, "x", np.random.default_rng([0, 1, i]), FRAMES, DT)
    b = build_scene(sc, "x", np.random.default_rng([0, 1, i]), FRAMES, DT)
    assert np.array_equal(a.ego_xy, b.ego_xy) and len(a.agents) == len(b.agents)
    assert all(np.array_equal(x.xy, y.xy) and np.array_equal(x.size, y.size) for x, y in zip(a.agents, b.agents))
    assert all(np.array_equal(x.center, y.center) for x, y in zip(a.structures, b.structures))
