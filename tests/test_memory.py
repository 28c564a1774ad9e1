"""Titans memory (paper §3.4, Eq. 4), tested in the style of titans-pytorch; then regression
tests of the memory and of the trackers that hold one (each failed on the code before its fix,
see the docstrings)."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from ehope.errors import ConfigError
from ehope.geometry import make_transform
from ehope.model.memory import (
    ContextualGate,
    EpisodicMemory,
    MemoryConfig,
    NeuralMemory,
    ShortTermMemory,
    isolated_share,
    sensor_noise,
    to_ego_xy,
)
from ehope.structures import CLASS_INDEX, Boxes
from ehope.track import GreedyTracker, HOPETracker, KalmanTracker

torch.set_num_threads(1)
CAR = CLASS_INDEX["car"]


def unit(n, d, seed):
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(n, d, generator=g), dim=-1)


# -- LTM ------------------------------------------------------------------------------------

def test_chunk_of_one_is_frame_by_frame_and_scan_matches_recurrence():
    torch.manual_seed(0)
    a = NeuralMemory(16, 16, 32, lr=1.0, momentum=0.6, decay=0.01, project=False)
    b = NeuralMemory(16, 16, 32, lr=1.0, momentum=0.6, decay=0.01, project=False)
    b.load_state_dict(a.state_dict()); b.reset()
    keys = torch.stack([unit(5, 16, s) for s in range(6)])
    values = torch.randn(6, 5, 16)
    strength = torch.rand(6, 5)
    # Frame by frame vs chunks of one: identical by definition of the update.
    for t in range(6):
        a.write(keys[t], values[t], strength[t])
        b.write_chunk(keys[t:t + 1], values[t:t + 1], strength[t:t + 1])
    for name in a.state:
        assert torch.allclose(a.state[name], b.state[name], atol=1e-6)
    # A chunk of 6 takes all gradients at the chunk-start weights (Titans' parallel form):
    # it must equal the momentum/forgetting recurrence run step by step on those gradients.
    a.reset(); b.reset()
    w0 = {k: v.clone() for k, v in a.state.items()}
    grads = [torch.func.grad(NeuralMemory._loss)(w0, keys[t], values[t], strength[t]) for t in range(6)]
    w, s = dict(w0), {k: torch.zeros_like(v) for k, v in w0.items()}
    for t in range(6):
        for k in w:
            s[k] = 0.6 * s[k] - 1.0 * grads[t][k]
            w[k] = (1 - 0.01) * w[k] + s[k]
    b.write_chunk(keys, values, strength)
    for k in w:
        assert torch.allclose(b.state[k], w[k], atol=1e-5)
        assert torch.allclose(b.velocity[k], s[k], atol=1e-5)


def test_linear_regime_chunk_equals_frames_when_keys_are_orthogonal_and_untouched():
    # When frames write disjoint keys and no momentum flows (η = 0, α = 0), the gradient of
    # frame t does not depend on earlier writes only if they leave M(k_t) unchanged; with a
    # zero-strength frame inside the chunk the chunked result must equal the sequential one.
    torch.manual_seed(1)
    a = NeuralMemory(8, 8, 16, lr=1.0, momentum=0.0, decay=0.0, project=False)
    b = NeuralMemory(8, 8, 16, project=False, lr=1.0, momentum=0.0, decay=0.0)
    b.load_state_dict(a.state_dict()); b.reset()
    keys = torch.stack([unit(3, 8, 5), unit(3, 8, 6)])
    values = torch.randn(2, 3, 8)
    strength = torch.stack([torch.ones(3), torch.zeros(3)])
    a.write(keys[0], values[0], strength[0]); a.write(keys[1], values[1], strength[1])
    b.write_chunk(keys, values, strength)
    for k in a.state:
        assert torch.allclose(a.state[k], b.state[k], atol=1e-6)


def test_ltm_recalls_a_key_after_60_frames_without_evidence():
    torch.manual_seed(0)
    m = NeuralMemory(32, 32, 64, lr=1.0, momentum=0.5, decay=0.002, project=False)
    k, v = unit(2, 32, 0), torch.randn(2, 32)
    assert m.surprise(k, v).min() > 0.5  # unknown at first
    for _ in range(8):
        m.write(k, v)
    for _ in range(60):  # frames with no evidence: nothing written, forgetting still applies
        m.write(k[:0], v[:0], torch.ones(0))
    recalled = m.recall(k)
    assert m.surprise(k, v).max() < 0.1
    assert F.cosine_similarity(recalled, v).min() > 0.95
    # A key never written is not "recalled": its readout is far from the stored values.
    assert m.surprise(unit(1, 32, 99), v[:1]).item() > 0.5


def test_reset_forgets_the_episode():
    m = NeuralMemory(16, 16, 32, project=False)
    k, v = unit(1, 16, 0), torch.randn(1, 16)
    before = m.surprise(k, v).item()
    for _ in range(6):
        m.write(k, v)
    assert m.surprise(k, v).item() < 0.2 * before
    m.reset()
    assert math.isclose(m.surprise(k, v).item(), before, rel_tol=1e-5)


def test_retrieve_does_not_change_the_memory():
    m = NeuralMemory(16, 8, 16)
    x = torch.randn(4, 16)
    state = {k: v.clone() for k, v in m.state.items()}
    m.retrieve(x)
    assert all(torch.equal(state[k], m.state[k]) for k in state)


# -- gate (Eq. 4) ---------------------------------------------------------------------------

def test_gate_formula_and_direction():
    g = ContextualGate(ws=2.0, wr=3.0, b=-1.0)
    s, noise = torch.tensor([0.3]), 0.7
    r = ContextualGate.reliability(noise)
    assert torch.isclose(r, torch.tensor(1 - 1 / (1 + math.exp(-0.7))))
    assert torch.allclose(g(s, r), torch.sigmoid(2.0 * 0.3 + 3.0 * r - 1.0))
    default = ContextualGate()
    clean, noisy = ContextualGate.reliability(-4.0), ContextualGate.reliability(4.0)
    assert default(torch.tensor([1.0]), clean) > 0.8  # surprising, clean: write
    assert default(torch.tensor([0.0]), clean) < 0.3  # nothing new: little write
    assert default(torch.tensor([1.0]), noisy) < 0.01  # surprising but unreliable: blocked


def test_gate_blocks_ltm_writes_when_reliability_is_low():
    torch.manual_seed(0)
    mem = EpisodicMemory(MemoryConfig(dim=32, heads=2, horizon=5, tokens_per_frame=8))
    x, p = torch.randn(8, 32), torch.randn(8, 2) * 10
    before = {k: v.clone() for k, v in mem.ltm.state.items()}
    out = mem(x, p, torch.eye(4), 0.0, noise=6.0)  # heavy weather
    assert out.reliability < 0.01 and out.gate.max() < 0.01
    keep = 1 - mem.config.ltm_decay  # forgetting runs every frame; the *write* is what the gate stops
    drift = max((mem.ltm.state[k] - keep * before[k]).abs().max().item() for k in before)
    mem2 = EpisodicMemory(MemoryConfig(dim=32, heads=2, horizon=5, tokens_per_frame=8))
    mem2.load_state_dict(mem.state_dict()); mem2.reset()
    out2 = mem2(x, p, torch.eye(4), 0.0, noise=-6.0)  # clear
    assert out2.gate.min() > 0.5
    drift2 = max((mem2.ltm.state[k] - keep * before[k]).abs().max().item() for k in before)
    assert drift < 0.05 * drift2


def test_gate_parameters_receive_gradients_through_the_inner_loop():
    mem = EpisodicMemory(MemoryConfig(dim=16, heads=2, horizon=3, tokens_per_frame=4))
    with torch.no_grad():
        mem.ltm_out.weight.normal_()
    x, p = torch.randn(4, 16, requires_grad=True), torch.randn(4, 2)
    mem(x, p, torch.eye(4), 0.0, noise=0.0)
    out = mem(x, p, torch.eye(4), 0.1, noise=0.0)
    out.tokens.sum().backward()
    assert mem.gate.ws.grad is not None and mem.gate.ws.grad.abs() > 0
    assert mem.ltm.to_k.weight.grad is not None


# -- STM ------------------------------------------------------------------------------------

def reference_stm(stm, frames, horizon):
    """Windowed cross-attention over explicitly kept history (no ring buffer)."""
    outs = []
    for t, (tok, pos, pose, ts) in enumerate(frames):
        hist = frames[max(0, t - horizon):t]
        if not hist:
            outs.append(tok)
            continue
        cap = stm.config.tokens_per_frame
        mt = torch.cat([h[0][:cap] for h in hist])
        gxy = torch.cat([h[1][:cap] @ h[2][:2, :2].T + h[2][:2, 3] for h in hist])
        age = torch.cat([torch.full((min(len(h[0]), cap),), ts - h[3]) for h in hist])
        outs.append(stm.attend(tok, pos, mt, to_ego_xy(gxy, pose), age, torch.ones(len(mt), dtype=torch.bool)))
    return outs


def test_ring_buffer_equals_windowed_attention():
    torch.manual_seed(0)
    cfg = MemoryConfig(dim=16, heads=4, horizon=3, tokens_per_frame=5)
    stm = ShortTermMemory(cfg)
    torch.nn.init.normal_(stm.proj.weight)
    frames = []
    for t in range(8):
        n = [4, 7, 0, 5, 3, 6, 2, 5][t]
        pose = torch.as_tensor(make_transform([2.0 * t, 0.5 * t, 0.0], yaw=0.1 * t), dtype=torch.float32)
        frames.append((torch.randn(n, 16), torch.randn(n, 2) * 10, pose, 0.1 * t))
    ref = reference_stm(stm, frames, 3)
    for t, (tok, pos, pose, ts) in enumerate(frames):
        out = stm.read(tok, pos, pose, ts)
        stm.push(tok, pos, pose, ts)
        assert torch.allclose(out, ref[t], atol=1e-5), t
    assert stm.buf_tokens.shape == (3, 5, 16)  # bounded, whatever the stream length


@settings(max_examples=15, deadline=None)
@given(st.floats(-100, 100), st.floats(-100, 100), st.floats(-math.pi, math.pi))
def test_stm_is_invariant_to_where_the_episode_happens(dx, dy, dyaw):
    # Moving the whole world (ego poses and objects) by one rigid transform leaves every
    # ego-frame quantity unchanged, so the readout must not change: ego motion is compensated.
    torch.manual_seed(0)
    cfg = MemoryConfig(dim=16, heads=2, horizon=4, tokens_per_frame=4)
    stm = ShortTermMemory(cfg)
    torch.nn.init.normal_(stm.proj.weight)
    world = torch.as_tensor(make_transform([dx, dy, 0.0], yaw=dyaw), dtype=torch.float64)
    stm = stm.double()
    outs = []
    for shift in (torch.eye(4, dtype=torch.float64), world):
        stm.reset()
        g = torch.Generator().manual_seed(1)
        for t in range(5):
            pose = shift @ torch.as_tensor(make_transform([3.0 * t, 0.0, 0.0], yaw=0.05 * t))
            tok, pos = torch.randn(4, 16, generator=g).double(), torch.randn(4, 2, generator=g).double() * 8
            out = stm.read(tok, pos, pose, 0.1 * t)
            stm.push(tok, pos, pose, 0.1 * t)
        outs.append(out)
    assert torch.allclose(outs[0], outs[1], atol=1e-8)


def test_untrained_memory_is_identity_and_stays_bounded():
    mem = EpisodicMemory(MemoryConfig(dim=16, heads=2, horizon=4, tokens_per_frame=3))
    x = torch.randn(10, 16)
    for t in range(12):
        out = mem(x, torch.randn(10, 2), torch.eye(4), 0.1 * t, noise=0.0)
    assert torch.allclose(out.tokens, x)  # zero-initialised output projections
    assert mem.stm.buf_valid.sum() == 4 * 3
    empty = mem(torch.zeros(0, 16), torch.zeros(0, 2), torch.eye(4), 2.0, noise=0.0)
    assert empty.tokens.shape == (0, 16)


def test_bad_inputs_are_named():
    with pytest.raises(ConfigError, match="heads"):
        MemoryConfig(dim=10, heads=4)
    mem = EpisodicMemory(MemoryConfig(dim=16, heads=2))
    with pytest.raises(ConfigError, match="tokens"):
        mem(torch.randn(3, 8), torch.randn(3, 2), torch.eye(4), 0.0, 0.0)
    with pytest.raises(ConfigError, match="positions"):
        mem(torch.randn(3, 16), torch.randn(3, 3), torch.eye(4), 0.0, 0.0)


# -- sensor noise ---------------------------------------------------------------------------

def test_isolated_share_rises_with_spurious_returns():
    rng = np.random.default_rng(0)
    # A dense "surface": a ring of returns every 0.2 degrees on the ground at 10-30 m.
    az = np.deg2rad(np.arange(0, 360, 0.2))
    rings = [np.stack([r * np.cos(az), r * np.sin(az), np.full_like(az, -1.8)], 1) for r in (10, 15, 20, 30)]
    clean = np.concatenate(rings)
    spurious = rng.uniform(-20, 20, size=(800, 3)) * [1, 1, 0.2]
    assert isolated_share(clean) < 0.01
    noisy = np.concatenate([clean, spurious])
    assert isolated_share(noisy) > isolated_share(clean) + 0.05
    assert sensor_noise(noisy) > sensor_noise(clean)
    assert isolated_share(np.zeros((1, 5))) == 0.0


def test_isolated_share_reads_the_newest_sweep_of_a_stack():
    rng = np.random.default_rng(1)
    az = np.deg2rad(np.arange(0, 360, 0.2))
    ground = np.concatenate([np.stack([r * np.cos(az), r * np.sin(az), np.full_like(az, -1.8)], 1) for r in (10, 20)])
    echoes = rng.uniform(-20, 20, size=(300, 3)) * [1, 1, 0.2]
    newest = np.concatenate([ground, echoes])
    newest = np.c_[newest, np.zeros((len(newest), 1)), np.zeros((len(newest), 1))]  # x y z intensity lag
    # Older sweeps of the same echoes' surroundings, 0.1 and 0.2 s back: they must not count.
    older = [np.c_[echoes + rng.normal(0, 0.05, echoes.shape), np.zeros((len(echoes), 1)), np.full((len(echoes), 1), lag)]
             for lag in (0.1, 0.2)]
    stacked = np.concatenate([newest, *older])
    assert isolated_share(stacked) == isolated_share(newest) > 0.01
    flattened = stacked.copy()
    flattened[:, 4] = 0.0  # read as one sweep, the older copies become neighbours of the echoes
    assert isolated_share(flattened) < isolated_share(newest) / 2


def test_closed_form_gradient_equals_autograd():
    torch.manual_seed(3)
    m = NeuralMemory(12, 12, 20, project=False)
    keys, values, strength = unit(6, 12, 1)[None].repeat(2, 1, 1), torch.randn(2, 6, 12), torch.rand(2, 6) * 2
    ours = NeuralMemory._grads(m.state, keys, values, strength)
    for c in range(2):
        ref = torch.func.grad(NeuralMemory._loss)(m.state, keys[c], values[c], strength[c])
        for k in ref:
            assert torch.allclose(ours[k][c], ref[k], atol=1e-5)


# -- STM: the age encoding on real timestamps ------------------------------------------------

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



# -- GreedyTracker: NaN scores ----------------------------------------------------------------
