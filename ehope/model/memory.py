"""Titans-style episodic memory for agents across frames (paper §3.4, Eq. 4; docs/conventions.md §6).

Three parts, combined by :class:`EpisodicMemory`:

* :class:`ShortTermMemory` (STM) — multi-head cross-attention from the current frame's
  agent tokens to a fixed-size ring buffer of the last ``horizon`` (T = 50) frames' tokens.
  Positions are stored in the global frame and re-expressed in the *current* ego frame at
  read time, so ego motion is compensated; keys carry a sinusoidal encoding of their age.
  At most ``tokens_per_frame`` tokens are kept per frame, so the cost per frame is bounded
  by ``L · T · tokens_per_frame``.
* :class:`NeuralMemory` (LTM) — a small MLP ``M`` whose *weights* are the memory (Titans,
  arXiv 2501.00663). Writing is a gradient step on the associative loss
  ``ℓ = ½ ||M(k) − v||²``; the gradient is the "surprise", accumulated with momentum
  (``S_t = η S_{t−1} − θ ∇ℓ``) and applied with a forgetting gate
  (``W_t = (1 − α) W_{t−1} + S_t``). Reading is ``M(q)`` with no update. ``reset()`` restores
  the learned initial weights at each episode (scene).
* :class:`ContextualGate` — Eq. 4, ``g_t = σ(w_s s_t + w_r r_t + b)`` with surprise
  ``s_t`` (normalised prediction error of the LTM before the write) and reliability
  ``r_t = 1 − σ(noise_t)``; ``g_t`` scales the write, so high surprise writes and low
  reliability (noisy sensor) suppresses writes. ``w_s``, ``w_r``, ``b`` are parameters.

:func:`sensor_noise` is the per-frame noise estimate fed to the gate: the share of
isolated LiDAR returns (spurious rain / fog / snow echoes have no neighbours), mapped to a
signed score by :class:`NoiseConfig`.

Everything is batch-free (one episode at a time, tokens ``(L, C)``), as a car runs it.
History in the STM buffer is stored detached: gradients reach the current frame and the
projections applied at read time, not the past frames' encoders (bounded memory in training).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ehope.data.points import newest_sweep
from ehope.errors import ConfigError
from ehope.model.config import MemoryConfig  # noqa: F401  (its options live in the model config: EHopeConfig.memory)
from ehope.model.recall import RecallBank



@dataclass
class MemoryReadout:
    """What :meth:`EpisodicMemory.forward` returns for one frame."""

    tokens: Tensor  # (L, C) refined agent tokens
    surprise: Tensor  # (L,) normalised LTM prediction error before the write (s_t per token)
    reliability: Tensor  # () r_t = 1 − σ(noise_t)
    gate: Tensor  # (L,) Eq. 4 write gate per token

    @property
    def frame_surprise(self) -> float:
        return float(self.surprise.detach().mean()) if self.surprise.numel() else 0.0

    @property
    def frame_gate(self) -> float:
        return float(self.gate.detach().mean()) if self.gate.numel() else 0.0


# ---------------------------------------------------------------------------------------
# Encodings shared by the STM


def fourier_features(x: Tensor, num_bands: int, max_period: float) -> Tensor:
    """(..., D) → (..., 2·D·num_bands) sin/cos at periods max_period / 2^i."""
    freqs = (2 * math.pi / max_period) * (2.0 ** torch.arange(num_bands, device=x.device, dtype=x.dtype))
    angles = x[..., None] * freqs  # (..., D, bands)
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


def to_ego_xy(global_xy: Tensor, ego_to_global: Tensor) -> Tensor:
    """(..., 2) global ground-plane positions → the ego frame of ``ego_to_global`` (4x4)."""
    rot = ego_to_global[:2, :2]
    return (global_xy - ego_to_global[:2, 3]) @ rot  # R^T (p − t), written as row vectors


def to_global_xy(ego_xy: Tensor, ego_to_global: Tensor) -> Tensor:
    return ego_xy @ ego_to_global[:2, :2].T + ego_to_global[:2, 3]


# ---------------------------------------------------------------------------------------
# Short-term memory: cross-attention to a ring buffer


class ShortTermMemory(nn.Module):
    """Cross-attention from current agents to the last T frames' agents (paper §3.4, STM).

    A memory entry's key and value are ``to_k`` / ``to_v`` of
    ``norm_kv(token) + encode_pos(position) + encode_age(age)``. Both maps are linear, so the
    three terms are projected apart (``entry_kv``): the token's term never changes once the
    entry is stored and is kept beside it in the ring (``buf_kv``, filled at push); the
    position term is re-encoded every frame (the ego has moved); the age term is one row per
    stored frame.
    """

    def __init__(self, config: MemoryConfig):
        super().__init__()
        self.config = config
        c = config.dim
        self.pos_bands, self.time_bands = 6, 6
        self.pos_embed = nn.Linear(2 * 2 * self.pos_bands, c)
        self.time_embed = nn.Linear(2 * self.time_bands, c)
        self.norm_q = nn.LayerNorm(c)
        self.norm_kv = nn.LayerNorm(c)
        self.to_q = nn.Linear(c, c, bias=False)
        self.to_k = nn.Linear(c, c, bias=False)
        self.to_v = nn.Linear(c, c, bias=False)
        self.proj = nn.Linear(c, c)
        # Start as an identity map: an untrained memory must not scramble the detector's features.
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        t, k = config.horizon, config.tokens_per_frame
        # Fixed-size ring buffer (non-persistent: it is episode state, not a learned weight).
        self.register_buffer("buf_tokens", torch.zeros(t, k, c), persistent=False)
        self.register_buffer("buf_xy", torch.zeros(t, k, 2), persistent=False)  # global frame
        self.register_buffer("buf_time", torch.zeros(t), persistent=False)
        self.register_buffer("buf_valid", torch.zeros(t, k, dtype=torch.bool), persistent=False)
        # token_kv of each stored token, and which weights it was computed with (``_weights_key``).
        self.register_buffer("buf_kv", torch.zeros(t, k, 2 * c), persistent=False)
        self._kv_key: tuple | None = None
        self.head = 0  # next slot to write
        self.frames_seen = 0
        # Times are kept relative to the episode's first frame: epoch timestamps (~1.7e9 s) in
        # the float32 buffer round to 128 s, which would zero every age the encoding sees.
        self.t0: float | None = None

    def reset(self) -> None:
        self.buf_valid.zero_()
        self.head = 0
        self.frames_seen = 0
        self.t0 = None

    def _episode_time(self, timestamp: float) -> float:
        """Seconds since the episode's first frame (float64 arithmetic, small result)."""
        if self.t0 is None:
            self.t0 = float(timestamp)
        return float(timestamp) - self.t0

    def encode_pos(self, xy: Tensor) -> Tensor:
        return self.pos_embed(fourier_features(xy / self.config.pos_scale, self.pos_bands, 4.0))

    def encode_age(self, age: Tensor) -> Tensor:
        return self.time_embed(fourier_features(age[..., None], self.time_bands, 4.0 * self.config.time_scale))

    def kv_weight(self) -> Tensor:
        """(2C, C): ``to_k`` over ``to_v``, so an entry's key and value come out of one product."""
        return torch.cat([self.to_k.weight, self.to_v.weight])

    def token_kv(self, mem_tokens: Tensor) -> Tensor:
        """(..., C) stored tokens → (..., 2C) their term of the keys and values."""
        return F.linear(self.norm_kv(mem_tokens), self.kv_weight())

    def frame_kv(self, age: Tensor) -> Tensor:
        """(n,) ages → (n, 2C): the age term, plus the constant part (bias) of the position term."""
        return F.linear(self.encode_age(age) + self.pos_embed.bias, self.kv_weight())

    def entry_kv(self, base: Tensor, mem_positions: Tensor) -> Tensor:
        """(M, 2C) keys | values: ``base`` (the token and age terms) plus the position term,
        ``to_k``/``to_v`` of ``pos_embed`` folded into one map of the Fourier features."""
        features = fourier_features(mem_positions / self.config.pos_scale, self.pos_bands, 4.0)
        return torch.addmm(base, features, (self.kv_weight() @ self.pos_embed.weight).T)

    def attend(self, tokens: Tensor, positions: Tensor, mem_tokens: Tensor, mem_positions: Tensor,
               mem_age: Tensor, mem_valid: Tensor) -> Tensor:
        """Pure read: (L, C) queries against (M, C) memory entries already in the current ego frame.

        ``mem_age`` (M,) seconds since each entry was stored; ``mem_valid`` (M,) bool.
        Returns the refined tokens (L, C): ``tokens + proj(attention)``.
        """
        if tokens.shape[0] == 0 or not bool(mem_valid.any()):
            return tokens
        base = self.token_kv(mem_tokens[mem_valid]) + self.frame_kv(mem_age[mem_valid])
        return self.cross_attend(tokens, positions, self.entry_kv(base, mem_positions[mem_valid]))

    def cross_attend(self, tokens: Tensor, positions: Tensor, kv: Tensor) -> Tensor:
        """(L, C) queries against (M, 2C) entry keys | values (``entry_kv``) → ``tokens + proj(attention)``."""
        h, c = self.config.heads, self.config.dim
        q = self.to_q(self.norm_q(tokens) + self.encode_pos(positions))
        # (1, heads, n, C/heads): in this 4-D layout torch's CPU attention runs its fused kernel;
        # 3-D inputs take the unfused path, which materialises and re-scans the whole score matrix.
        split = lambda x: x.reshape(1, x.shape[0], h, c // h).transpose(1, 2)
        k, v = kv.split(c, dim=-1)
        drop = self.config.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(split(q), split(k), split(v), dropout_p=drop)
        return tokens + self.proj(out[0].transpose(0, 1).reshape(-1, c))

    def read(self, tokens: Tensor, positions: Tensor, ego_to_global: Tensor, timestamp: float) -> Tensor:
        """Attend to the buffer, with stored global positions re-expressed in this ego frame.

        Under autograd the tokens' term is recomputed from the stored tokens, so the gradient
        reaches ``norm_kv``, ``to_k`` and ``to_v`` through every entry; otherwise it is ``buf_kv``.
        """
        valid = self.buf_valid.flatten()
        n = int(valid.sum())
        if tokens.shape[0] == 0 or n == 0:
            return tokens
        # The valid entries are usually a prefix of the ring (it fills slot by slot, and frames
        # with at least ``tokens_per_frame`` agents fill their slot): then a view, not a gather.
        # (Indices, not the mask: autograd keeps what indexes a grad-carrying tensor, and push
        # rewrites the mask in place.)
        rows = slice(0, n) if bool(valid[:n].all()) else torch.nonzero(valid).squeeze(1)
        pick = lambda x: x.flatten(0, 1)[rows]
        age = self._episode_time(timestamp) - self.buf_time  # (T,) seconds since each slot was stored
        frame_kv = self.frame_kv(age)[:, None]  # (T, 1, 2C)
        if torch.is_grad_enabled():  # a copy of the tokens: autograd keeps the norm's input, push rewrites the ring
            base = self.token_kv(pick(self.buf_tokens).clone()) + pick(frame_kv.expand_as(self.buf_kv))
        else:
            base = pick(self._stored_kv() + frame_kv)
        kv = self.entry_kv(base, to_ego_xy(pick(self.buf_xy), ego_to_global))
        return self.cross_attend(tokens, positions, kv)

    def _weights_key(self) -> tuple:
        """Identifies the values of the weights ``token_kv`` reads: storage and in-place version
        counter of each (an optimiser step, ``load_state_dict`` or ``.to()`` changes one)."""
        return tuple((p.data_ptr(), p._version) for p in
                     (self.norm_kv.weight, self.norm_kv.bias, self.to_k.weight, self.to_v.weight))

    @torch.no_grad()
    def _stored_kv(self) -> Tensor:
        """``buf_kv``, recomputed for the whole ring first if the weights changed since it was filled."""
        key = self._weights_key()
        if key != self._kv_key:
            if bool(self.buf_valid.any()):
                self.buf_kv.copy_(self.token_kv(self.buf_tokens))
            self._kv_key = key
        return self.buf_kv

    @torch.no_grad()
    def push(self, tokens: Tensor, positions: Tensor, ego_to_global: Tensor, timestamp: float) -> None:
        """Store this frame (at most ``tokens_per_frame`` tokens, the first ones) in the ring."""
        n = min(tokens.shape[0], self.config.tokens_per_frame)
        slot = self.head
        self.buf_valid[slot] = False
        self.buf_tokens[slot, :n] = tokens[:n].detach().to(self.buf_tokens.dtype)
        self._stored_kv()[slot, :n] = self.token_kv(self.buf_tokens[slot, :n])
        self.buf_xy[slot, :n] = to_global_xy(positions[:n].detach(), ego_to_global).to(self.buf_xy.dtype)
        self.buf_valid[slot, :n] = True
        self.buf_time[slot] = self._episode_time(timestamp)
        self.head = (slot + 1) % self.config.horizon
        self.frames_seen += 1


# ---------------------------------------------------------------------------------------
# Long-term memory: an MLP trained at test time (Titans)


class NeuralMemory(nn.Module):
    """Titans neural long-term memory: weights updated by surprise at test time.

    The memory MLP is ``M(k) = W2 · silu(W1 · k)``. Its learned *initial* weights are
    parameters; the per-episode weights ``state`` and momentum ``momentum`` are tensors that
    :meth:`write` replaces each step (differentiably when grad is enabled, so the projections
    and the gate can be trained through the inner loop).
    """

    def __init__(self, dim_in: int, key_dim: int = 32, hidden: int = 64, lr: float = 0.5,
                 momentum: float = 0.5, decay: float = 0.002, project: bool = True,
                 max_grad_norm: float | None = None):
        super().__init__()
        self.key_dim, self.hidden = key_dim, hidden
        self.lr, self.momentum_coef, self.decay = lr, momentum, decay
        # Per-frame cap on the surprise's norm (as titans-pytorch's max_grad_norm): one very
        # surprising frame cannot throw the weights into the nonlinear regime.
        self.max_grad_norm = max_grad_norm
        if project:
            self.to_k = nn.Linear(dim_in, key_dim, bias=False)
            self.to_v = nn.Linear(dim_in, key_dim, bias=False)
            self.to_q = nn.Linear(dim_in, key_dim, bias=False)
        else:  # raw keys/values of width key_dim (used for rule slots)
            if dim_in != key_dim:
                raise ConfigError(f"NeuralMemory(project=False) needs dim_in == key_dim, got {dim_in} vs {key_dim}")
            self.to_k = self.to_v = self.to_q = nn.Identity()
        # Keys are unit vectors, so unit-variance rows give O(1) pre-activations; the hidden
        # layer is scaled by 1/sqrt(hidden) (in ``apply``) so ||silu(W1 k)|| is O(1) and a
        # step size θ ≈ 1 is stable whatever the width.
        self.init_w1 = nn.Parameter(torch.randn(hidden, key_dim))
        self.init_w2 = nn.Parameter(torch.randn(key_dim, hidden) * 0.1)
        self.state: dict[str, Tensor] = {}
        self.velocity: dict[str, Tensor] = {}
        self.reset()

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Start a new episode: weights back to the learned initial values, momentum zero."""
        self.state = {"w1": self.init_w1.clone(), "w2": self.init_w2.clone()}
        self.velocity = {k: torch.zeros_like(v) for k, v in self.state.items()}

    def _apply(self, fn, recurse: bool = True):
        # The episode state is plain tensors, not parameters or buffers: ``.to(device)``,
        # ``.double()`` … must move / cast it too, or the next read mixes devices or dtypes.
        super()._apply(fn, recurse)
        self.state = {k: fn(v) for k, v in self.state.items()}
        self.velocity = {k: fn(v) for k, v in self.velocity.items()}
        return self

    def detach_(self) -> None:
        """Cut the inner-loop graph (truncated back-propagation between training chunks)."""
        self.state = {k: v.detach() for k, v in self.state.items()}
        self.velocity = {k: v.detach() for k, v in self.velocity.items()}

    # -- the memory function ----------------------------------------------------------------
    @staticmethod
    def apply(weights: dict[str, Tensor], keys: Tensor) -> Tensor:
        hidden = F.silu(keys @ weights["w1"].T) / math.sqrt(weights["w1"].shape[0])
        return hidden @ weights["w2"].T

    @staticmethod
    def _normalise(x: Tensor) -> Tensor:
        return F.normalize(x, dim=-1)

    def keys_values(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return self._normalise(self.to_k(x)), self.to_v(x)

    def retrieve(self, x: Tensor) -> Tensor:
        """Read ``M(q)`` for inputs (n, dim_in) without changing the memory."""
        return self.apply(self.state, self._normalise(self.to_q(x)))

    def recall(self, keys: Tensor) -> Tensor:
        """Read with raw keys (already in key space), e.g. rule slots."""
        return self.apply(self.state, self._normalise(keys))

    def surprise(self, keys: Tensor, values: Tensor) -> Tensor:
        """Per-pair normalised prediction error ||M(k) − v||² / (||v||² + ε), before a write."""
        err = (self.apply(self.state, keys) - values).pow(2).sum(-1)
        return err / (values.pow(2).sum(-1) + 1e-6)

    # -- writing ------------------------------------------------------------------------------
    @staticmethod
    def _loss(weights: dict[str, Tensor], keys: Tensor, values: Tensor, strength: Tensor) -> Tensor:
        # Normalised by the total write strength (floor 1): a lone key gets a full step,
        # many keys share one, so a crowded frame cannot blow the weights up.
        err = (NeuralMemory.apply(weights, keys) - values).pow(2).sum(-1)
        return 0.5 * (strength * err).sum() / strength.sum().clamp(min=1.0)

    @staticmethod
    def _grads(weights: dict[str, Tensor], keys: Tensor, values: Tensor, strength: Tensor) -> dict[str, Tensor]:
        """Closed-form gradient of :meth:`_loss` for a chunk: keys/values (c, n, d), strength (c, n).

        Same result as ``torch.func.grad(_loss)`` per frame (tested), without autograd's
        per-call overhead; still differentiable for outer training.
        """
        w1, w2 = weights["w1"], weights["w2"]
        scale = 1.0 / math.sqrt(w1.shape[0])
        pre = keys @ w1.T  # (c, n, H)
        sig = torch.sigmoid(pre)
        act = pre * sig * scale
        err = act @ w2.T - values  # (c, n, D)
        weight = strength / strength.sum(-1, keepdim=True).clamp(min=1.0)  # (c, n)
        d_out = weight[..., None] * err
        g_w2 = d_out.transpose(1, 2) @ act  # (c, D, H)
        d_pre = (d_out @ w2) * scale * (sig * (1 + pre * (1 - sig)))  # silu'(x) = σ(x)(1 + x(1 − σ(x)))
        g_w1 = d_pre.transpose(1, 2) @ keys  # (c, H, d)
        return {"w1": g_w1, "w2": g_w2}

    def write(self, keys: Tensor, values: Tensor, strength: Tensor | None = None) -> None:
        """One frame's write: keys (n, d) normalised, values (n, d), strength (n,) in [0, 1].

        The recurrences themselves, S_t = η S_{t−1} − θ u_t and W_t = (1 − α) W_{t−1} + S_t:
        ``write_chunk`` with c = 1, without the closed form's bookkeeping (tested equal).
        """
        eta, alpha, theta = self.momentum_coef, self.decay, self.lr
        if keys.shape[0] == 0:  # nothing written: the surprise is zero, momentum and forgetting go on
            self.velocity = {name: eta * v for name, v in self.velocity.items()}
        else:
            if strength is None:
                strength = torch.ones(keys.shape[0], device=keys.device, dtype=keys.dtype)
            grads = self._clipped_grads(keys[None], values[None], strength[None])
            self.velocity = {name: eta * self.velocity[name] - theta * grads[name][0] for name in self.state}
        self.state = {name: (1 - alpha) * w + self.velocity[name] for name, w in self.state.items()}

    def _clipped_grads(self, keys: Tensor, values: Tensor, strength: Tensor) -> dict[str, Tensor]:
        """The surprise u_t of each of c frames (``_grads``), its norm capped at ``max_grad_norm``."""
        grads = self._grads(self.state, keys, values, strength)
        if self.max_grad_norm is not None:
            norm = torch.sqrt(sum(g.flatten(1).pow(2).sum(1) for g in grads.values()))  # (c,)
            factor = (self.max_grad_norm / norm.clamp(min=1e-12)).clamp(max=1.0)
            grads = {k: g * factor.view(-1, *([1] * (g.dim() - 1))) for k, g in grads.items()}
        return grads

    def write_chunk(self, keys: Tensor, values: Tensor, strength: Tensor) -> None:
        """Write c frames at once: keys/values (c, n, d), strength (c, n).

        As in Titans' parallel form, all c gradients are taken at the weights of the chunk's
        start (so frames inside a chunk do not see each other's writes); the momentum and
        forgetting recurrences are then solved in closed form. With c = 1 this is exactly
        the frame-by-frame update (``write``).
        """
        c = keys.shape[0]
        grads = self._clipped_grads(keys, values, strength)
        eta, alpha, theta = self.momentum_coef, self.decay, self.lr
        steps = torch.arange(c, device=keys.device)
        # S_t = η S_{t-1} − θ u_t  →  S_t = η^t S_0 − θ Σ_{s≤t} η^{t−s} u_s     (t = 1..c)
        # W_t = (1−α) W_{t-1} + S_t  →  W_c = (1−α)^c W_0 + Σ_t (1−α)^{c−t} S_t
        lag = (steps[:, None] - steps[None, :]).to(keys.dtype)  # (t, s)
        tri = lag >= 0
        mix = torch.where(tri, torch.as_tensor(eta, dtype=keys.dtype) ** lag.clamp(min=0), torch.zeros_like(lag))
        pow_eta = torch.as_tensor(eta, dtype=keys.dtype) ** (steps + 1).to(keys.dtype)  # η^t
        keep = torch.as_tensor(1 - alpha, dtype=keys.dtype) ** (c - 1 - steps).to(keys.dtype)  # (1−α)^{c−t}
        new_state, new_vel = {}, {}
        for name, w0 in self.state.items():
            u = grads[name]  # (c, *shape)
            flat_u = u.reshape(c, -1)
            s_all = pow_eta[:, None] * self.velocity[name].reshape(1, -1) - theta * (mix @ flat_u)  # (c, P)
            w_c = (1 - alpha) ** c * w0.reshape(-1) + (keep[:, None] * s_all).sum(0)
            new_state[name] = w_c.reshape(w0.shape)
            new_vel[name] = s_all[-1].reshape(w0.shape)
        self.state, self.velocity = new_state, new_vel


# ---------------------------------------------------------------------------------------
# Contextual gate (Eq. 4)


class ContextualGate(nn.Module):
    """Eq. 4: g_t = σ(w_s · s_t + w_r · r_t + b), r_t = 1 − σ(noise_t)."""

    def __init__(self, ws: float = 5.0, wr: float = 10.0, b: float = -11.0):
        super().__init__()
        self.ws = nn.Parameter(torch.tensor(float(ws)))
        self.wr = nn.Parameter(torch.tensor(float(wr)))
        self.b = nn.Parameter(torch.tensor(float(b)))

    @staticmethod
    def reliability(noise: Tensor | float) -> Tensor:
        return 1.0 - torch.sigmoid(torch.as_tensor(noise, dtype=torch.float32))

    def forward(self, surprise: Tensor, reliability: Tensor) -> Tensor:
        return torch.sigmoid(self.ws * surprise + self.wr * reliability.to(surprise.dtype) + self.b)


# ---------------------------------------------------------------------------------------
# Sensor-noise estimate (input of the gate)


@dataclass
class NoiseConfig:
    """Maps the isolated-return share p to noise_t = (p − midpoint) / scale.

    A return is *isolated* when its nearest neighbour is farther than ``spacing_factor``
    times the cloud's typical spacing at that range (the median of nearest-neighbour
    distance / range), at least ``min_radius``: relative to the sensor's own resolution, so
    the same setting holds for a 16-beam and a 32-beam LiDAR. Spurious rain / fog / snow
    echoes float free of any surface and are isolated. ``midpoint`` and ``scale`` are
    calibrated on the embedded world's long-tail suite (docs/memory.md): clear scenes lie
    below the midpoint (noise < 0, r_t → 1), heavy rain / fog / snow above it (r_t → 0); light
    rain sits among the busiest clear streets and stays mostly reliable.
    """

    spacing_factor: float = 6.0
    min_radius: float = 0.3  # metres
    max_points: int = 10000  # random subsample of query points, for speed (r_t equal to 20k's within 0.01)
    # World 3's long-tail suite, one sweep (benchmarks/results/noise_sweeps.json, docs/memory.md):
    # clear frames p 0.0013-0.0121 (1st-99th percentile; busy streets highest), light rain
    # 0.0097, heavy rain 0.020, fog 0.023-0.032, snow 0.034-0.036 (scene means).
    midpoint: float = 0.012
    scale: float = 0.0025
    seed: int = 0


def isolated_share(points: np.ndarray, config: NoiseConfig | None = None) -> float:
    """Share of finite returns with no neighbour within a resolution-relative radius (0 for < 3 points)."""
    from scipy.spatial import cKDTree

    config = config or NoiseConfig()
    # The newest sweep only: stacked older sweeps would fill the gaps around a spurious echo
    # and shift p away from the single-sweep calibration (and triple the search's cost).
    xyz = newest_sweep(np.asarray(points))[:, :3].astype(np.float64)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        xyz = xyz[finite]  # as the pillar encoder and the LID monitor do (cKDTree refuses NaN)
    if len(xyz) < 3:
        return 0.0
    # Neighbours are searched in the full cloud, for a random subsample of query points. The
    # share and the median are order-free, so the queries go in the tree's own leaf order
    # (neighbouring queries reuse the same nodes); an unbalanced tree builds faster and the
    # neighbour distances are exact either way.
    tree = cKDTree(xyz, balanced_tree=False)
    leaf_rank = np.empty(len(xyz), np.int64)
    leaf_rank[tree.indices] = np.arange(len(xyz))
    if len(xyz) > config.max_points:
        chosen = np.random.default_rng(config.seed).choice(len(xyz), config.max_points, replace=False)
    else:
        chosen = np.arange(len(xyz))
    query = xyz[chosen[np.argsort(leaf_rank[chosen])]]
    nearest = tree.query(query, k=[2])[0][:, 0]  # k = 1 is the point itself
    rng_ = np.maximum(np.linalg.norm(query, axis=1), 1.0)
    typical = float(np.median(nearest / rng_))  # the sensor's angular spacing, measured
    radius = np.maximum(config.min_radius, config.spacing_factor * typical * rng_)
    return float(np.mean(nearest > radius))


def sensor_noise(points: np.ndarray, config: NoiseConfig | None = None) -> float:
    """Per-frame noise_t for Eq. 4 from raw points (N, ≥3) in the ego frame."""
    config = config or NoiseConfig()
    return (isolated_share(points, config) - config.midpoint) / config.scale


# ---------------------------------------------------------------------------------------
# The combined episodic memory


class EpisodicMemory(nn.Module):
    """STM cross-attention + Titans LTM + Eq. 4 gate over one episode's agent tokens."""

    def __init__(self, config: MemoryConfig):
        super().__init__()
        if config.dim is None:
            raise ConfigError("EpisodicMemory: MemoryConfig.dim is not set (EnhancedHOPE sets it to agents.dim)")
        self.config = config
        self.stm = ShortTermMemory(config)
        self.ltm = NeuralMemory(config.dim, config.ltm_key_dim, config.ltm_hidden, config.ltm_lr,
                                config.ltm_momentum, config.ltm_decay)
        self.gate = ContextualGate(config.gate_ws, config.gate_wr, config.gate_b)
        self.ltm_out = nn.Linear(config.ltm_key_dim, config.dim)
        nn.init.zeros_(self.ltm_out.weight)  # identity at start, as for the STM
        nn.init.zeros_(self.ltm_out.bias)
        # Recall of hidden objects (ehope.model.recall); the detector asks it for extra agents.
        self.recall = RecallBank(config) if config.recall > 0 else None

    def reset(self) -> None:
        """Call at the start of every episode (scene)."""
        self.stm.reset()
        self.ltm.reset()
        if self.recall is not None:
            self.recall.reset()

    def forward(self, tokens: Tensor, positions: Tensor, ego_to_global: Tensor, timestamp: float,
                noise: float) -> MemoryReadout:
        """One frame. tokens (L, C); positions (L, 2) ego metres; ego_to_global (4, 4); time s.

        Reads the STM and the LTM, then writes this frame: LTM by a gated surprise step,
        STM by pushing the tokens into the ring buffer.
        """
        cfg = self.config
        if tokens.dim() != 2 or tokens.shape[1] != cfg.dim:
            raise ConfigError(f"EpisodicMemory: tokens must be (L, {cfg.dim}), got {tuple(tokens.shape)}")
        if positions.shape != (tokens.shape[0], 2):
            raise ConfigError(f"EpisodicMemory: positions must be ({tokens.shape[0]}, 2), got {tuple(positions.shape)}")
        ego_to_global = torch.as_tensor(ego_to_global, dtype=tokens.dtype, device=tokens.device)
        positions = positions.to(tokens.dtype)
        out = self.stm.read(tokens, positions, ego_to_global, timestamp)
        out = out + self.ltm_out(self.ltm.retrieve(tokens))
        keys, values = self.ltm.keys_values(tokens)
        surprise = self.ltm.surprise(keys, values)
        reliability = ContextualGate.reliability(noise).to(tokens.device)
        gate = self.gate(surprise, reliability)
        if tokens.shape[0]:
            n = min(tokens.shape[0], cfg.tokens_per_frame)  # same cap as the STM: bounded write cost
            self.ltm.write(keys[:n], values[:n], gate[:n])
        self.stm.push(tokens, positions, ego_to_global, timestamp)
        return MemoryReadout(out, surprise, reliability, gate)
