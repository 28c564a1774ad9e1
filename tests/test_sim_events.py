"""The long-tail suite's roadside occlusion set-ups give Occ-Track events (docs/conventions.md §7).

Each ``case="roadside"`` scenario hides several far-side targets behind one bus in the near
oncoming lane; the events must exist in the side table and pass the Occ-Track class-range
filter (``ehope.metrics.occlusion.load_events``). The set-ups that hide targets 9-12 s are
150-frame scenes of their own length (``Scenario.frames``); one of them is rendered here
scene by scene (``render_scene``) and its intervals taken from the ray hits as the writer
takes them.

Suite count (not run here; the whole suite at the default v1 sensor, 32 beams x 1000 steps):

    from ehope.sim import generate_dataset, LidarConfig
    from ehope.sim.scenarios import LONGTAIL_SCENARIOS
    from ehope.metrics.occlusion import load_events
    root = generate_dataset(out, "longtail", scenarios=[s.name for s in LONGTAIL_SCENARIOS], frames=100,
                            lidar=LidarConfig(beams=32, azimuth_steps=1000), progress=False, force=True)
    len(load_events(root)[0])
"""
from __future__ import annotations

import numpy as np

from ehope.data.side_table import load_side_table, occlusion_intervals
from ehope.metrics.occlusion import CLASS_RANGE, load_events
from ehope.sim import LidarConfig, generate_dataset
from ehope.sim.dataset import DETECTION_OF, render_scene
from ehope.sim.lidar import RayCaster
from ehope.sim.scenarios import (
    LONGTAIL_SCENARIOS,
    SUITE_FRAMES,
    build_scene,
    scene_frames,
)

PICKED = ("occlusion_roadside_bus", "occlusion_roadside_crawling_bus")


def test_roadside_scenarios_are_in_the_suite():
    names = [s.name for s in LONGTAIL_SCENARIOS]
    assert len(names) == 50 and len(set(names)) == 50
    roadside = [s for s in LONGTAIL_SCENARIOS if s.params.get("case") == "roadside"]
    assert len(roadside) >= 7


def test_roadside_events_pass_the_occ_track_filter(tmp_path):
    root = generate_dataset(tmp_path / "lt", "longtail", scenarios=list(PICKED), frames=100,
                            lidar=LidarConfig(beams=32, azimuth_steps=1000), progress=False, force=True)
    raw = load_side_table(root).events(5.0)
    events, _, _ = load_events(root)
    assert len(raw) >= 6
    assert len(events) == len(raw)
    assert {e.category for e in events} >= {"car", "pedestrian", "motorcycle"}
    assert all(5.0 <= e.duration_s <= 12.0 for e in events)


def test_long_hidden_scenarios_have_their_own_length():
    """The set-ups that hide targets 9-12 s are longer scenes (a target must be seen before
    and after); every other scene keeps the suite's length, and a short render stays short."""
    long = [s for s in LONGTAIL_SCENARIOS if s.frames is not None]
    assert {s.name for s in long} >= {"occlusion_bus_stop", "occlusion_roadside_slow_bus",
                                      "occlusion_car_behind_bus_long"}
    assert all(s.family == "occlusion" and s.frames > SUITE_FRAMES for s in long)
    assert all(scene_frames(s, SUITE_FRAMES) == SUITE_FRAMES for s in LONGTAIL_SCENARIOS if s.frames is None)
    bus_stop = next(s for s in long if s.name == "occlusion_bus_stop")
    assert scene_frames(bus_stop, SUITE_FRAMES) == bus_stop.frames
    assert SUITE_FRAMES // 5 <= scene_frames(bus_stop, SUITE_FRAMES // 5) < SUITE_FRAMES


def test_bus_stopping_at_the_stop_hides_its_waiting_people_about_ten_seconds():
    """The bus that stops in front of the bus stop hides every waiting target for 9-12 s,
    each seen before and after within its class range (the Occ-Track filter's test)."""
    i, sc = next((i, s) for i, s in enumerate(LONGTAIL_SCENARIOS) if s.name == "occlusion_bus_stop")
    frames, dt = scene_frames(sc, SUITE_FRAMES), 0.1
    rng = np.random.default_rng([0, 1, i])  # the suite's stream of scene i
    spec = build_scene(sc, "bus-stop", rng, frames, dt)
    lidar = LidarConfig(beams=32, azimuth_steps=1000)
    counts = np.full((frames, len(spec.agents)), -1)
    for f, (_, annotated, hits, *_) in enumerate(render_scene(spec, lidar, RayCaster(lidar), rng)):
        counts[f, annotated] = hits[annotated]
    classes = [DETECTION_OF.get(a.category, "") for a in spec.agents]
    stamps = [int(f * dt * 1e6) for f in range(frames)]
    long = [o for o in occlusion_intervals(counts, stamps, list(range(frames)), "bus-stop",
                                           list(range(len(spec.agents))), classes) if o.duration_s >= 5.0]
    targets = {k for k, a in enumerate(spec.agents) if a.role == "hidden_target"}
    assert {o.instance_token for o in long} == targets
    assert all(9.0 <= o.duration_s <= 12.0 for o in long), [o.duration_s for o in long]
    for o in long:
        a = spec.agents[o.instance_token]
        for f in (o.last_visible_sample, o.reappear_sample):
            assert np.hypot(*(a.xy[f] - spec.ego_xy[f])) <= CLASS_RANGE[o.category]
