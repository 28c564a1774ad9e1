"""The LID routing gate, Eq. 1 of the paper.

    w_j = exp(−β |d̂ − c_j|) / Σ_j' exp(−β |d̂ − c_j'|),   j ∈ {shallow, medium, deep}

with learnable path centres c_j and a temperature β annealed during training (low β: soft,
exploratory mixing; high β: nearly one-hot). At inference the route is the hard argmax;
in training the hard one-hot is used forward with the straight-through estimator
(Bengio et al. 2013, the paper's ref. 5): gate = onehot + w − stopgrad(w), so gradients
reach d̂'s consumers and the centres c_j.

Because the logits are −β|d̂ − c_j|, argmax_j w_j is the nearest centre: with ordered
centres, hard routing is exactly the threshold rule d̂ < τ1 → shallow, τ1 ≤ d̂ < τ2 →
medium, d̂ ≥ τ2 → deep with τ1, τ2 the midpoints between consecutive centres. The
thresholds are therefore *derived* from the centres (``tau1``, ``tau2``), and calibration
(``ehope calibrate``) places the centres so that these midpoints sit at data quantiles.

An invalid LID estimate (NaN, or ``valid=False``) is routed to the deep path — the safe
choice when the monitor cannot tell — and flagged in ``RouteDecision.fallback``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ehope.errors import ConfigError

ROUTE_NAMES = ("shallow", "medium", "deep")
DEEP = 2


@dataclass
class RouterConfig:
    """Eq. 1 settings: initial centres (shallow, medium, deep) and the β schedule."""

    # `ehope calibrate` on the long-tail suite for the default pillar_rp space (40/35/25 %
    # shares; benchmarks/results/lid_calibration_longtail.yaml). The paper's scale (3 … 14)
    # would send every frame of ours to the shallow path. Recalibrate for other data.
    centers: tuple[float, float, float] = (3.9, 4.14, 4.39)
    beta: float = 1.0  # current temperature (set by the schedule during training)
    beta_start: float = 0.5
    beta_end: float = 10.0
    anneal: str = "exp"  # exp | linear | cosine

    def __post_init__(self) -> None:
        self.centers = tuple(float(c) for c in self.centers)
        if len(self.centers) != 3 or not (self.centers[0] < self.centers[1] < self.centers[2]):
            raise ConfigError(f"RouterConfig: centers must be 3 increasing values, got {self.centers}")
        if self.beta <= 0 or self.beta_start <= 0 or self.beta_end <= 0:
            raise ConfigError("RouterConfig: beta, beta_start and beta_end must be > 0")
        if self.anneal not in ("exp", "linear", "cosine"):
            raise ConfigError(f"RouterConfig: anneal must be exp, linear or cosine, got {self.anneal!r}")


def beta_schedule(step: int, total_steps: int, beta_start: float = 0.5, beta_end: float = 10.0,
                  kind: str = "exp") -> float:
    """β at ``step`` of ``total_steps``: from ``beta_start`` (soft) to ``beta_end`` (near-hard).

    "exp" interpolates log β linearly (geometric annealing, the usual choice for a
    temperature), "linear" interpolates β, "cosine" follows a half cosine. Clamped at the ends.
    """
    t = min(max(step / max(total_steps, 1), 0.0), 1.0)
    if kind == "exp":
        return float(beta_start * (beta_end / beta_start) ** t)
    if kind == "linear":
        return float(beta_start + (beta_end - beta_start) * t)
    if kind == "cosine":
        return float(beta_end + (beta_start - beta_end) * 0.5 * (1 + math.cos(math.pi * t)))
    raise ValueError(f"beta_schedule: kind must be exp, linear or cosine, got {kind!r}")


@dataclass
class RouteDecision:
    """Routing of a batch of frames (B = batch size, 3 paths)."""

    weights: torch.Tensor  # (B, 3) soft Eq. 1 weights (one-hot deep for fallbacks)
    gate: torch.Tensor  # (B, 3) straight-through one-hot if hard, else the soft weights
    index: torch.Tensor  # (B,) long, 0 shallow, 1 medium, 2 deep
    fallback: torch.Tensor  # (B,) bool, True where an invalid d̂ forced the deep path

    def describe(self) -> list[str]:
        """One line per frame: the path taken and why when it is a fallback."""
        return [
            f"{ROUTE_NAMES[int(i)]}" + (" (fallback: invalid LID estimate)" if bool(f) else "")
            for i, f in zip(self.index, self.fallback)
        ]


class LIDRouter(nn.Module):
    """Eq. 1 gate over J = 3 paths with learnable centres ``centers`` and temperature ``beta``."""

    def __init__(self, config: RouterConfig | None = None):
        super().__init__()
        self.config = config or RouterConfig()
        self.centers = nn.Parameter(torch.tensor(self.config.centers, dtype=torch.float32))
        self.register_buffer("_beta", torch.tensor(float(self.config.beta)))

    @property
    def beta(self) -> float:
        return float(self._beta)

    @beta.setter
    def beta(self, value: float) -> None:
        if not value > 0:
            raise ValueError(f"LIDRouter: beta must be > 0, got {value}")
        self._beta.fill_(float(value))

    def anneal(self, step: int, total_steps: int) -> float:
        """Set β by the configured schedule; returns the new β."""
        c = self.config
        self.beta = beta_schedule(step, total_steps, c.beta_start, c.beta_end, c.anneal)
        return self.beta

    @property
    def tau1(self) -> float:
        """Shallow/medium threshold: the midpoint of the first two (sorted) centres."""
        c = self.centers.detach().sort().values
        return float((c[0] + c[1]) / 2)

    @property
    def tau2(self) -> float:
        """Medium/deep threshold: the midpoint of the last two (sorted) centres."""
        c = self.centers.detach().sort().values
        return float((c[1] + c[2]) / 2)

    @torch.no_grad()
    def set_thresholds(self, tau1: float, tau2: float, medium_center: float | None = None) -> None:
        """Place the centres so hard routing switches at τ1 and τ2 (pure threshold routing).

        With c2 ∈ (τ1, τ2) (default: halfway), c1 = 2τ1 − c2 and c3 = 2τ2 − c2 make τ1, τ2
        the midpoints, i.e. the argmax boundaries of Eq. 1.
        """
        if not (math.isfinite(tau1) and math.isfinite(tau2) and tau1 < tau2):
            raise ConfigError(f"LIDRouter: need finite tau1 < tau2, got {tau1}, {tau2}")
        c2 = (tau1 + tau2) / 2 if medium_center is None else float(medium_center)
        if not tau1 < c2 < tau2:
            raise ConfigError(f"LIDRouter: medium centre {c2} must lie between tau1={tau1} and tau2={tau2}")
        self.centers.copy_(torch.tensor([2 * tau1 - c2, c2, 2 * tau2 - c2]))

    def threshold_index(self, d_hat: torch.Tensor) -> torch.Tensor:
        """Pure hard routing by the thresholds τ1 < τ2 (non-finite d̂ → deep)."""
        d_hat = torch.as_tensor(d_hat, dtype=torch.float32)
        index = (d_hat >= self.tau1).long() + (d_hat >= self.tau2).long()
        return torch.where(torch.isfinite(d_hat), index, torch.full_like(index, DEEP))

    def forward(self, d_hat: torch.Tensor, valid: torch.Tensor | None = None, hard: bool = True) -> RouteDecision:
        """Route a batch: ``d_hat`` (B,), ``valid`` (B,) bool (None: valid where finite)."""
        d_hat = torch.as_tensor(d_hat, dtype=self.centers.dtype, device=self.centers.device).reshape(-1)
        ok = torch.isfinite(d_hat)
        if valid is not None:
            ok = ok & torch.as_tensor(valid, dtype=torch.bool, device=d_hat.device).reshape(-1)
        # Invalid rows get a placeholder d̂ so no NaN enters the graph; their outputs are
        # overwritten with a detached one-hot deep below.
        d_safe = torch.where(ok, d_hat, torch.zeros_like(d_hat))
        logits = -self._beta * (d_safe[:, None] - self.centers[None, :]).abs()  # Eq. 1
        weights = logits.softmax(dim=-1)
        index = weights.argmax(dim=-1)
        index = torch.where(ok, index, torch.full_like(index, DEEP))
        deep = F.one_hot(torch.full_like(index, DEEP), 3).to(weights.dtype)
        weights = torch.where(ok[:, None], weights, deep)
        if hard:
            one_hot = F.one_hot(index, 3).to(weights.dtype)
            gate = one_hot + weights - weights.detach()  # straight-through estimator
        else:
            gate = weights
        return RouteDecision(weights=weights, gate=gate, index=index, fallback=~ok)
