"""ehope.Pipeline: the per-frame API a robot stack calls, and the README's quick-start."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import ehope
from ehope.data import NuScenesFrames
from ehope.engine.inference import data_sweeps, load_model, make_trackers, run_inference
from ehope.errors import ConfigError, DataError
from ehope.resources import SHIPPED_WEIGHTS

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture(scope="module")
def scene_frames(tiny_longtail):
    frames = NuScenesFrames(tiny_longtail, version="v1.0-ehope", split="longtail", sweeps=1, with_annotations=False)
    first = frames.scene_names()[0]
    return frames, [frames[i] for i in frames.frames_of_scene(first)[:6]]


def test_step_matches_the_evaluation_path(scene_frames, tiny_longtail):
    """Frame for frame, the pipeline gives what ``ehope eval`` / ``ehope detect`` compute: fed one
    sweep per call, it stacks the past ones as the loader does for the model's sweeps."""
    _, scene = scene_frames
    model, _, meta = load_model(SHIPPED_WEIGHTS)
    stacked = NuScenesFrames(tiny_longtail, version="v1.0-ehope", split="longtail", sweeps=data_sweeps(meta),
                             with_annotations=False)
    ref = run_inference(model, stacked, trackers=make_trackers(["hope"]), progress=False, max_frames=len(scene))
    pipe = ehope.Pipeline.from_pretrained()
    for frame in scene:
        out = pipe.step(frame.points, frame.ego_to_global, frame.timestamp * 1e-6)
        want = ref.tracks["hope"][frame.sample_token]
        record = next(r for r in ref.records if r.sample_token == frame.sample_token)
        assert out.route == ("shallow", "medium", "deep")[record.route]
        assert out.d_hat == pytest.approx(record.d_hat, nan_ok=True)
        # The past sweeps reach the key frame through the ego poses here and the global poses in
        # the loader: float32 rounding of the points, micrometres in the boxes.
        np.testing.assert_allclose(out.boxes.center, want.boxes.center, atol=1e-4)
        np.testing.assert_array_equal(out.boxes.track_id, want.boxes.track_id)
        np.testing.assert_array_equal(out.held, want.held)
        assert out.latency_s > 0


def test_reset_starts_a_new_episode(scene_frames):
    _, scene = scene_frames
    pipe = ehope.Pipeline.from_pretrained()
    first = [pipe.step(f.points, f.ego_to_global, f.timestamp * 1e-6) for f in scene[:3]]
    pipe.reset()
    again = [pipe.step(f.points, f.ego_to_global, f.timestamp * 1e-6) for f in scene[:3]]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.boxes.track_id, b.boxes.track_id)
        np.testing.assert_allclose(a.boxes.score, b.boxes.score, atol=1e-6)


def test_stacked_sweeps_are_moved_into_the_current_frame():
    model, _, _ = load_model(SHIPPED_WEIGHTS)
    pipe = ehope.Pipeline(model, tracker=None, sweeps=3)
    pts = np.array([[10.0, 0.0, 0.0, 5.0]], np.float32)
    moved_1m = np.eye(4)
    moved_1m[0, 3] = 1.0  # the ego drove 1 m forward between frames
    pipe._past.append((ehope.data.frames.frame_points(pts), np.eye(4), 0.0))
    stacked = pipe._stack(ehope.data.frames.frame_points(pts), moved_1m, 0.1)
    np.testing.assert_allclose(stacked[:, :3], [[10, 0, 0], [9, 0, 0]], atol=1e-6)  # a static point, seen from 1 m on
    np.testing.assert_allclose(stacked[:, 4], [0.0, 0.1], atol=1e-6)


def test_bad_input_is_named():
    pipe = ehope.Pipeline.from_pretrained(tracker=None)
    with pytest.raises(DataError, match="points"):
        pipe.step(np.zeros((10, 2)))
    with pytest.raises(DataError, match="ego_to_global"):
        pipe.step(np.zeros((10, 4)), np.eye(3))
    pipe.step(np.zeros((10, 4)), timestamp=1.0)
    with pytest.raises(DataError, match="not after the previous frame"):
        pipe.step(np.zeros((10, 4)), timestamp=1.0)
    with pytest.raises(ConfigError, match="tracker"):
        ehope.Pipeline(pipe.model, tracker="sort")
    with pytest.raises(ConfigError, match="route"):
        ehope.Pipeline(pipe.model, route=3)


def test_public_names_are_the_components():
    for name in ("TwoNN", "LIDRouter", "GrassmannHypergraphNet", "EpisodicMemory", "HOPETracker", "EnhancedHOPE",
                 "load_model", "Pipeline"):
        assert getattr(ehope, name).__name__ == name
    with pytest.raises(AttributeError):
        ehope.no_such_name  # noqa: B018


def test_readme_quick_start_runs(scene_frames, tmp_path, monkeypatch, capsys):
    """The README's first Python block, run as a user would, next to a frame file."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)
    assert blocks, "README.md has no ```python block"
    _, scene = scene_frames
    np.save(tmp_path / "frame.npy", scene[0].points[:, :4])
    monkeypatch.chdir(tmp_path)
    exec(compile(blocks[0], "README.md", "exec"), {"__name__": "__readme__"})
    assert capsys.readouterr().out.strip()
