"""Regression tests from the review of the Titans memory, the trackers and Occ-Track.

Each test failed on the code before its fix (see the docstrings)."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ehope.geometry import make_transform
from ehope.model.memory import EpisodicMemory, MemoryConfig, NeuralMemory, ShortTermMemory, isolated_share, sensor_noise
from ehope.structures import CLASS_INDEX, Boxes
from ehope.track import GreedyTracker, HOPETracker, KalmanTracker

sys.path.insert(0, str(Path(__file__).parent))
from test_track import scenario  # noqa: E402

torch.set_num_threads(1)
CAR = CLASS_INDEX["car"]


# -- STM: the age encoding on real timestamps -------------------------------------------------

def test_stm_readout_does_not_depend_on_the_clock_epoch():
    """Timestamps arrive as seconds since the epoch (nuScenes and the embedded world: ~1.7e9 s).
    Stored in the float32 ring buffer they were rounded to 128 s, so every age came out 0 (or
    ±128 s): the time encoding carried nothing. Only time differences may matter."""
    torch.manual_seed(0)
    stm = ShortTermMemory(MemoryConfig(dim=16, heads=2, horizon=4, tokens_per_frame=4))
    torch.nn.init.normal_(stm.proj.weight)
    outs = []
    for base in (0.0, 1_700_000_000.05):
        stm.reset()
        g = torch.Generator().manual_seed(1)
        for t in range(6):
            pose = torch.as_tensor(make_transform([2.0 * t, 0.0, 0.0], yaw=0.02 * t), dtype=torch.float32)
            tok, pos = torch.randn(4, 16, generator=g), torch.randn(4, 2, generator=g) * 8
            out = stm.read(tok, pos, pose, base + 0.1 * t)
            stm.push(tok, pos, pose, base + 0.1 * t)
        outs.append(out)
    assert torch.allclose(outs[0], outs[1], atol=1e-5)
    # ... and the encoding is really used: other ages give another readout.
    stm.reset()
    g = torch.Generator().manual_seed(1)
    for t in range(6):
        pose = torch.as_tensor(make_transform([2.0 * t, 0.0, 0.0], yaw=0.02 * t), dtype=torch.float32)
        tok, pos = torch.randn(4, 16, generator=g), torch.randn(4, 2, generator=g) * 8
        out = stm.read(tok, pos, pose, 0.5 * t)
        stm.push(tok, pos, pose, 0.5 * t)
    assert not torch.allclose(out, outs[0], atol=1e-3)


# -- LTM: the episode state follows the module ------------------------------------------------

def test_ltm_episode_state_follows_the_module_dtype():
    """``NeuralMemory.state`` / ``velocity`` are plain tensors, so ``.to()`` / ``.double()`` left
    them behind: the next read failed (dtype or device mismatch) until a ``reset()``. The same
    path broke ``EpisodicMemory(...).to("cuda")`` and ``HOPETracker(device="cuda")`` (the memory
    bench on CUDA)."""
    torch.manual_seed(0)
    mem = EpisodicMemory(MemoryConfig(dim=16, heads=2, horizon=3, tokens_per_frame=4)).double()
    assert all(v.dtype == torch.float64 for v in (*mem.ltm.state.values(), *mem.ltm.velocity.values()))
    assert torch.equal(mem.ltm.state["w1"], mem.ltm.init_w1)  # still the learned initial weights
    x, p = torch.randn(4, 16, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64)
    out = mem(x, p, torch.eye(4, dtype=torch.float64), 0.0, noise=0.0)
    out = mem(x, p, torch.eye(4, dtype=torch.float64), 0.1, noise=0.0)
    assert out.tokens.dtype == torch.float64 and torch.isfinite(out.tokens).all()
    m = NeuralMemory(8, 8, 16, project=False).double()
    assert m.recall(torch.randn(2, 8, dtype=torch.float64)).dtype == torch.float64


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_memory_and_hope_tracker_run_on_cuda_without_a_reset():
    mem = EpisodicMemory(MemoryConfig(dim=16, heads=2, horizon=3, tokens_per_frame=4)).to("cuda")
    mem(torch.randn(4, 16, device="cuda"), torch.randn(4, 2, device="cuda"), torch.eye(4, device="cuda"), 0.0, 0.0)
    tracker = HOPETracker(device="cuda")
    for det, pose, ts, pts in scenario(frames=6):
        tracker.update(det, pose, ts, pts)


# -- sensor noise: non-finite returns ---------------------------------------------------------

def rings():
    az = np.deg2rad(np.arange(0, 360, 0.2))
    return np.concatenate([np.stack([r * np.cos(az), r * np.sin(az), np.full_like(az, -1.8)], 1)
                           for r in (10, 15, 20, 30)])


def test_sensor_noise_ignores_non_finite_returns():
    """The pillar encoder and the LID monitor drop NaN / inf records; ``isolated_share`` handed
    them to cKDTree, which raised ValueError — so ``predict`` with a memory attached and every
    tracker's ``update`` (which estimates noise from the points) crashed on such a cloud."""
    rng = np.random.default_rng(0)
    clean = np.concatenate([rings(), rng.uniform(-20, 20, size=(300, 3)) * [1, 1, 0.2]])
    bad = np.concatenate([clean, np.full((40, 3), np.nan), np.full((5, 3), np.inf)])
    bad = bad[rng.permutation(len(bad))]
    assert isolated_share(bad) == isolated_share(clean)
    assert sensor_noise(bad) == sensor_noise(clean)
    assert isolated_share(np.full((10, 5), np.nan)) == 0.0
    pts = np.c_[bad, np.full(len(bad), 50.0), np.zeros(len(bad))].astype(np.float32)
    det = Boxes([[20.0, 0.0, 0.8]], [[1.9, 4.5, 1.6]], [0.0], [CAR], [[0.0, 0.0]], [0.9])
    for tracker in (HOPETracker(), KalmanTracker(), GreedyTracker()):
        out = tracker.update(det, np.eye(4), 0.0, pts)
        assert len(out.boxes) == 1


# -- HOPETracker: an episode does not depend on the episodes before it --------------------------

def test_hope_tracker_reset_makes_an_episode_independent_of_earlier_ones():
    """The track codes (the LTM's values) were drawn from a generator that ``reset()`` did not
    reseed, so a scene's memory — and possibly its ids — depended on which scenes ran before it
    (a subset or shard of a split tracked differently from the whole)."""
    frames = scenario(frames=40)
    fresh = HOPETracker()
    a = [fresh.update(det, pose, ts, pts) for det, pose, ts, pts in frames]
    used = HOPETracker()
    for det, pose, ts, pts in scenario(hidden=range(5, 15), frames=30):
        used.update(det, pose, ts, pts)
    used.reset()
    b = [used.update(det, pose, ts, pts) for det, pose, ts, pts in frames]
    for k in fresh.memory.state:
        assert torch.equal(fresh.memory.state[k], used.memory.state[k])
    assert fresh.codes.keys() == used.codes.keys()
    assert all(torch.equal(fresh.codes[i], used.codes[i]) for i in fresh.codes)
    for x, y in zip(a, b):
        assert np.array_equal(x.boxes.track_id, y.boxes.track_id) and np.allclose(x.boxes.center, y.boxes.center)


# -- GreedyTracker: NaN scores ----------------------------------------------------------------

def test_greedy_tracker_ignores_nan_score_detections_like_the_others():
    """Kalman and HOPE take detections with score >= 0 only; the greedy baseline matched a
    NaN-score box to the track and reported it with score NaN."""
    for tracker in (GreedyTracker(), KalmanTracker(), HOPETracker()):
        for i in range(6):
            score = 0.9 if i < 5 else np.nan
            det = Boxes([[20.0, 0.0, 0.8]], [[1.9, 4.5, 1.6]], [0.0], [CAR], [[0.0, 0.0]], [score])
            out = tracker.update(det, np.eye(4), 0.1 * i)
        assert np.isfinite(out.boxes.score).all(), type(tracker).__name__
        assert not (~out.held).any(), type(tracker).__name__  # nothing *observed* in the NaN frame
