"""The simulator's layouts: no agent's body ever enters a static structure, every box is
its geometry (docs/simulator.md, the world's layout).

Scenes are built, not ray-cast. The overlap oracle is shapely's polygon intersection, not
the simulator's own separating-axis test. Layout checks look at the builder's agents before
``SceneBuilder.spec`` drops any that would enter an obstacle, so they check the layout
itself, not the safety net.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
import shapely

from ehope.sim.scenarios import (
    BUILDERS,
    CLEAR_HEIGHT,
    LANE_W,
    LONGTAIL_SCENARIOS,
    SceneBuilder,
    build_scene,
    lane_y,
    scene_frames,
    train_scenario,
)
from ehope.sim.world import build_path, static_track, track_on_path, trailer_behind

FRAMES, DT = 100, 0.1
SIDEWALK_TOP = 0.15
# What an agent's body must not enter (a sidewalk is ground: pedestrians stand on it).
OBSTACLES = ("building", "wall", "guardrail", "pole", "vegetation", "sign", "sign_post", "fence")
BY_NAME = {sc.name: (i, sc) for i, sc in enumerate(LONGTAIL_SCENARIOS)}


def _layout(scenario, rng):
    """The builder of a scene: its agents before the structure check, the ego, structures."""
    return BUILDERS[scenario.family](rng, scene_frames(scenario, FRAMES), DT, **scenario.params)


def longtail_layout(name: str, seed: int = 0):
    """The long-tail scene ``name`` as the suite builds it (same random stream as the writer)."""
    i, sc = BY_NAME[name]
    return _layout(sc, np.random.default_rng([seed, 1, i]))


@functools.cache
def shared_layout(name: str):
    """``longtail_layout(name)``, built once for the tests that only read it."""
    return longtail_layout(name)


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


def _bottom(st) -> float:
    return st.center[2] - st.size[2] / 2


@pytest.mark.parametrize("name", MEDIAN_SCENES)
def test_median_poles_stand_on_the_median_wall(name):
    """Every pole standing on the ground between the inner lanes stands on the median wall
    (a lamp's cross-bar over the lanes is held above every vehicle)."""
    b = longtail_layout(name)
    walls = [st for st in b.structures if st.kind == "wall"]
    median = [st for st in b.structures if st.kind == "pole" and abs(st.center[1]) < LANE_W]
    median_poles = [st for st in median if _bottom(st) < 1e-6]
    assert median_poles and walls
    assert all(_bottom(st) >= CLEAR_HEIGHT for st in median if _bottom(st) >= 1e-6)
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


# --- scenery: tall buildings with relief, trees, hedges, fences, lamps, gantries -----------

STREETS = [sc.name for sc in LONGTAIL_SCENARIOS if sc.family in ("urban", "intersection")
           or (sc.family == "occlusion" and sc.params.get("case") == "roadside")]


def _top(st) -> float:
    return st.center[2] + st.size[2] / 2


def _along(st) -> tuple[float, float, float, float]:
    """A box's extent (lo, hi) along the street it stands by and across it (x for yaw 0)."""
    (x, y), (w, l) = st.center[:2], st.size[:2]
    if np.isclose(np.sin(st.yaw), 0.0):
        return x - l / 2, x + l / 2, y - w / 2, y + w / 2
    return y - l / 2, y + l / 2, x - w / 2, x + w / 2


def test_street_buildings_are_tall_varied_and_have_relief():
    """Over the street scenes: buildings (the boxes within one stretch of a row) mostly 6-25 m
    tall, some taller but none above 31 m, of varied widths; and facades have relief, boxes
    of one building whose street faces stand 0.3-0.8 m apart (recessed ground floors, bays,
    balcony stacks, columns)."""
    heights, widths, relief = [], [], 0
    for name in STREETS:
        blds = [st for st in shared_layout(name).structures if st.kind == "building"]
        ext = np.array([_along(st) for st in blds])
        side = np.sign(ext[:, 2] + ext[:, 3])
        face = np.minimum(np.abs(ext[:, 2]), np.abs(ext[:, 3]))
        tops = np.array([_top(st) for st in blds])
        # A building's boxes lie within its stretch along the row, on its side of the street.
        inside = ((ext[:, None, 0] >= ext[None, :, 0] - 1e-6) & (ext[:, None, 1] <= ext[None, :, 1] + 1e-6)
                  & (side[:, None] == side[None, :]))  # [i, j]: box i within box j's stretch
        for j in np.flatnonzero(inside.sum(axis=1) == 1):  # boxes within no other's: buildings
            parts = inside[:, j]
            heights.append(tops[parts].max())
            widths.append(ext[j, 1] - ext[j, 0])
            step = np.abs(face[parts][:, None] - face[parts][None, :])
            relief += bool(np.any((step > 0.29) & (step < 0.81)))
    heights = np.array(heights)
    assert np.mean((heights >= 6) & (heights <= 25)) > 0.75
    assert np.any(heights > 25) and heights.max() <= 31
    assert np.percentile(widths, 90) > 2.5 * np.percentile(widths, 10)
    assert relief > 0.5 * len(heights)


def test_trees_have_trunks_and_crowns_above_pedestrians():
    """Every crown (vegetation up in the air) starts 2.5-4 m up, ends 6-12 m up, is at most
    7 m across and stands over a trunk that reaches into it; hedges and fences line some
    plots of the urban streets, 0.8-1.8 m and 1-2 m tall."""
    hedges = fences = 0
    for name in STREETS + MEDIAN_SCENES[:2]:
        sts = shared_layout(name).structures
        trunks = [st for st in sts if st.kind == "pole" and st.size[0] <= 0.35]
        crowns = [st for st in sts if st.kind == "vegetation" and _bottom(st) > 1.0]
        assert crowns, name
        for c in crowns:
            assert 2.5 <= _bottom(c) <= 4.0 and 6.0 <= _top(c) <= 12.0 and max(c.size[:2]) <= 7.0 + 1e-6, c
            crown = _rects(c.center[:2], c.yaw, c.size[0], c.size[1])[0]
            assert any(crown.contains(shapely.Point(t.center[:2])) and _bottom(c) < _top(t) < _top(c)
                       for t in trunks), (name, c.center)
        hedges += sum(st.kind == "vegetation" and _bottom(st) < 1e-6 and 0.8 <= _top(st) <= 1.8 for st in sts)
        fences += sum(st.kind == "fence" and 1.0 <= _top(st) <= 2.0 for st in sts)
    assert hedges and fences


def test_overhead_scenery_clears_every_vehicle():
    """What hangs over a road (lamp arms, a gantry's beam and plates, signal mast arms)
    starts above every vehicle; lamp posts are 6-9 m; some highways have a sign gantry."""
    gantries = 0
    for name in STREETS + MEDIAN_SCENES:
        sts = shared_layout(name).structures
        up = [st for st in sts if st.kind in ("pole", "sign", "sign_post") and _bottom(st) > 1e-6]
        assert all(_bottom(st) >= CLEAR_HEIGHT for st in up if st.kind != "sign" or not st.name), name
        gantries += any(st.kind == "sign" and not st.name for st in sts)
    assert 0 < gantries < len(MEDIAN_SCENES)


def test_the_scenery_never_moves_an_agent(monkeypatch):
    """Scenery draws from a stream of its own: with other scenery draws every agent (and the
    ego) is the same, while the scenery differs."""
    names = ["urban_busy_sidewalks", "highway_light_traffic", "occlusion_roadside_bus"]
    base = {n: longtail_layout(n) for n in names}
    init = SceneBuilder.__init__

    def other_scenery(self, rng, frames, dt):
        init(self, rng, frames, dt)
        self.scenery = np.random.default_rng(12345)

    monkeypatch.setattr(SceneBuilder, "__init__", other_scenery)
    for n in names:
        b = longtail_layout(n)
        assert np.array_equal(b.ego.xy, base[n].ego.xy) and len(b.agents) == len(base[n].agents)
        assert all(np.array_equal(a.xy, c.xy) and np.array_equal(a.size, c.size)
                   for a, c in zip(b.agents, base[n].agents))
        assert [st.center.tolist() for st in b.structures] != [st.center.tolist() for st in base[n].structures]


def test_roadside_occluders_drive_at_their_scenarios_speed():
    """Each roadside occluder moves at its scenario's ``occluder_speed`` (away from a stop)."""
    for name in [n for n in STREETS if BY_NAME[n][1].params.get("case") == "roadside"]:
        _, sc = BY_NAME[name]
        (occ,) = [a for a in shared_layout(name).agents if a.role == "occluder"]
        speed = np.hypot(*np.diff(occ.xy[:10], axis=0).T) / DT
        assert np.allclose(speed, sc.params["occluder_speed"], atol=1e-6), name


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
