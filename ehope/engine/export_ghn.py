"""The GHN of one route (Eq. 2–3) as a computation of tensors, so that it exports to ONNX
inside the route graph (docs/export.md, "The GHN in the graph").

``GrassmannHypergraphNet`` runs its rounds as a Python loop over data-dependent groups: the
hyperedges of round t are built from the bases round t−1 left, and the messages run as one
batched product per hyperedge size present. ``GraphGHN`` computes the same function for one
frame of L agent slots with sorts, scatters, gathers and matmuls, no Python branch on the data:

* **Canonical order.** The agents are first listed as ``spatial_order`` lists them (unshifted
  grid cell, corner distance, x, y, ``feature_key``), invalid slots last: a chain of stable
  sorts, least significant key first (``lexsort``). Every later sort is stable, so ties keep
  this order, as in the eager module.
* **Hyperedges** (``layers/hyperedges.py``) for one grid: per Grassmann pass, a stable sort of
  the still-unsettled agents by cell and corner distance gives each cell's anchor (the first of
  its run), one k × k overlap per agent against its anchor, join or fail. Those who fail meet
  again in the next pass, those left after the last pass are singletons. A final sort by
  (cell, pass settled, corner distance) cuts each group into chunks of at most h_max; each
  agent gets the (L, h_max) table of its hyperedge's members, padded with a zero row.
  Sorts, cumulative sums and scatters over L: O(L log L), no L × L object.
* **Who takes part.** As in the eager module, agents alone in their cell on every grid of the
  route are left out before the embedding, and each round runs only on the agents in a
  hyperedge of two or more (the others keep U): gathers by ``nonzero``, so these are the only
  sizes that depend on the data, and a spare invalid row keeps every tensor non-empty.
* **Messages** per agent: ηY_i = (η/m)·Σ_{j∈e} W_j (W_jᵀ U_i), either factored over the
  padded member table (zero rows add nothing) or through the hyperedge's Σ_j W_jW_jᵀ summed
  into one slot per hyperedge (``GraphGHN._messages``), summed over the M grids of the round
  (``GHNConfig.memberships``); agents in no hyperedge of two or more keep U (Eq. 3 with an
  empty sum), exactly, as do the invalid slots.
* **Retractions** as matmuls only (ONNX has no Cholesky): the first orthonormalisation is
  modified Gram–Schmidt unrolled over the k rows and two Newton–Schulz steps
  (``gram_schmidt_rows``); the tangent steps use the polar retraction
  (``polar_fixed``): a scaled binomial series of fixed degree and two Newton–Schulz steps.
  Both give an orthonormal basis of the same span as the eager retraction, and every
  consumer (φ, ψ, the Grassmann test, the read-out) sees only the span.

So the output equals the eager module's up to float rounding, as long as no Grassmann test or
cell assignment sits within rounding of its threshold (tests/test_export.py compares them).
Only the ``"hyper"`` edges of the GHN are covered; the pairwise and Euclidean ablations and the
Transformer stay in Python (``graph_interaction``).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from ehope.model.ghn import GrassmannHypergraphNet
from ehope.model.interaction import NoInteraction
from ehope.model.layers.grassmann import _SERIES


@torch.library.custom_op("ehope::stable_argsort", mutates_args=())
def stable_argsort(x: torch.Tensor) -> torch.Tensor:
    """``torch.argsort(x, stable=True)`` of a 1-D tensor, as one operator of the exported program
    (ONNX ``TopK`` over the whole length, which lists equal values by index, as a stable sort)."""
    return torch.argsort(x, stable=True)


@stable_argsort.register_fake
def _(x):
    return torch.empty(x.shape, dtype=torch.long, device=x.device)


def stable_argsort_onnx(x):
    """ONNX for ``stable_argsort``: the exporter has no translation of a stable ``aten.sort``."""
    from onnxscript import opset18 as op

    _, index = op.TopK(x, op.Shape(x), axis=0, largest=0, sorted=1)
    return index


def lexsort(keys: list[torch.Tensor]) -> torch.Tensor:
    """Permutation sorting by ``keys``, the last most significant (as ``numpy.lexsort``); full
    ties keep the index order."""
    perm = torch.arange(keys[0].shape[0], device=keys[0].device)
    for key in keys:
        perm = perm[stable_argsort(key[perm])]
    return perm


def runs(sorted_keys: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """For rows sorted so that equal keys are adjacent: (start, size) of each row's run of
    equal ``sorted_keys`` (all keys equal), as positions in the sorted order."""
    count = sorted_keys[0].shape[0]
    change = sorted_keys[0][1:] != sorted_keys[0][:-1]
    for key in sorted_keys[1:]:
        change = change | (key[1:] != key[:-1])
    first = torch.cat([torch.ones(1, dtype=torch.bool, device=change.device), change])
    run = torch.cumsum(first.long(), dim=0) - 1
    position = torch.arange(count, device=change.device)
    # One slot per run (the spare last slot takes every row that does not start one).
    start_of_run = torch.zeros(count + 1, dtype=torch.long, device=change.device).scatter(
        0, torch.where(first, run, count), position)
    size_of_run = torch.zeros(count, dtype=torch.long, device=change.device).scatter_add(
        0, run, torch.ones_like(run))
    return start_of_run[run], size_of_run[run]


def inverse_permutation(perm: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(perm).scatter(0, perm, torch.arange(perm.shape[0], device=perm.device))


def gram_schmidt_rows(xt: torch.Tensor, polish: int = 2) -> torch.Tensor:
    """Orthonormal rows spanning the rows of xt (B, k, n): modified Gram–Schmidt unrolled over
    the k rows (each row normalised, then removed from the rows after it: the Q of QR with a
    positive diagonal, as Cholesky-QR gives), then ``polish`` Newton–Schulz steps, which take
    MGS's loss of orthogonality (about ε·cond) down to rounding without changing the span."""
    k = xt.shape[1]
    later = torch.arange(k, device=xt.device)
    rows = []
    for j in range(k):
        q = xt[:, j, :] / torch.linalg.vector_norm(xt[:, j, :], dim=1, keepdim=True).clamp_min(1e-30)
        rows.append(q)
        if j + 1 < k:
            along = (xt @ q.unsqueeze(2)) * (later > j).to(xt.dtype)[None, :, None]  # (B, k, 1)
            xt = xt - along * q.unsqueeze(1)
    q = torch.stack(rows, dim=1)
    for _ in range(polish):
        q = 1.5 * q - 0.5 * (q @ q.transpose(1, 2)) @ q
    return q


# The polar series' degree and Newton–Schulz steps in the graph: for ‖E‖_F ≤ 0.5 (measured on
# the shipped model: at most 0.17, docs/export.md) the series leaves ≤ 2e-4 and the two steps
# ≤ 1e-7 of orthonormality error; at ‖E‖_F = 2 still ≤ 1e-5.
POLAR_GRAPH_DEGREE = 6
POLAR_GRAPH_POLISH = 2


def polar_fixed(xt: torch.Tensor, degree: int = POLAR_GRAPH_DEGREE, polish: int = POLAR_GRAPH_POLISH) -> torch.Tensor:
    """Polar retraction Q = Ū(ŪᵀŪ)^{-1/2} of row-stored Ū (B, k, n) with a fixed amount of work.

    Ū is first scaled by c = (1 + ‖E‖_F)^{-1/2}, E = ŪᵀŪ − I (the polar factor of cŪ is that
    of Ū): every eigenvalue of c²ŪᵀŪ − I then lies in (−1, 0], where the binomial series of
    (1 + x)^{-1/2} converges, to ``degree`` terms; ``polish`` Newton–Schulz steps
    (Q ← Q(3I − QᵀQ)/2) square the error left. Q is Ū times an invertible polynomial in ŪᵀŪ,
    so its span is span(Ū) exactly."""
    k = xt.shape[1]
    eye = torch.eye(k, dtype=xt.dtype, device=xt.device)
    gram = xt @ xt.transpose(1, 2)
    size = torch.linalg.vector_norm((gram - eye).reshape(-1, k * k), dim=1)
    scale = (1.0 + size).rsqrt()[:, None, None]
    xt = xt * scale
    e = gram * scale.square() - eye
    c = [float(v) for v in _SERIES[: degree + 1]]
    t = e * c[degree] + eye * c[degree - 1]
    for j in range(degree - 2, -1, -1):
        t = t @ e + eye * c[j]
    q = t @ xt
    for _ in range(polish):
        q = 1.5 * q - 0.5 * (q @ q.transpose(1, 2)) @ q
    return q


class GraphGHN(nn.Module):
    """``GrassmannHypergraphNet.forward`` on route ``route`` for one frame (batch of one) with
    shapes fixed by the L agent slots; shares the module's parameters."""

    def __init__(self, ghn: GrassmannHypergraphNet, route: int):
        super().__init__()
        if ghn.config.edges != "hyper":
            raise ValueError("GraphGHN covers the GHN's hyperedges; the pairwise ablation runs in eager torch")
        self.ghn = ghn
        self.route = int(route)

    def forward(self, features: torch.Tensor, positions: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        ghn, c = self.ghn, self.ghn.config
        rounds, k = c.routes[self.route]
        x_all, valid_all = features[0], mask[0]
        pos_all = torch.where(valid_all[:, None], positions[0].to(x_all.dtype), torch.zeros_like(positions[0]))
        side = c.eps_s / math.sqrt(2.0)
        cell0, key0 = self._cells(pos_all, side, 0.0)
        tie = x_all @ (torch.frac(torch.arange(1, c.dim + 1, dtype=torch.float64) * 0.6180339887498949) - 0.5).to(x_all)
        # spatial_order: (cell column, row, corner distance, x, y, feature key), invalid slots last.
        perm = lexsort([tie, pos_all[:, 1], pos_all[:, 0], key0, cell0[:, 1], cell0[:, 0], (~valid_all).to(x_all.dtype)])
        # As the eager module, only the agents that share a cell on some grid of the route take
        # part (the others are singletons in every round: their output is their input), plus one
        # invalid spare row at the origin, so that no tensor below is ever empty.
        offsets = sorted({offset for t in range(rounds) for offset in c.grid_offsets(t)})
        x_pad = torch.cat([x_all[perm], torch.zeros_like(x_all[:1])])
        pos_pad = torch.cat([pos_all[perm], torch.zeros_like(pos_all[:1])])
        valid_pad = torch.cat([valid_all[perm], torch.zeros_like(valid_all[:1])])
        shares = self._shares_a_cell(pos_pad, valid_pad, side, offsets)
        rows = torch.cat([shares[:-1].nonzero().squeeze(1), torch.full_like(perm[:1], perm.shape[0])])
        x, pos, valid = x_pad[rows], pos_pad[rows], valid_pad[rows]

        weight, bias = ghn.embed.weight[:k], ghn.embed.bias[:k]  # _AgentEmbedding, without its scratch
        z = torch.addmm(bias.reshape(-1), x, weight.reshape(k * c.n, c.dim).t()).reshape(-1, k, c.n)
        ut = gram_schmidt_rows(z)
        r0 = self._probe_energy(ut)
        eta = ghn.log_eta[self.route].exp()
        for t in range(rounds):
            grids = [self._hyperedges(pos, valid, ut, side, offset, k) for offset in c.grid_offsets(t)]
            moved = grids[0][2] >= 2
            for _, _, size in grids[1:]:
                moved = moved | (size >= 2)
            # Only the agents in a hyperedge of two or more take the step (Eq. 3 with an empty sum
            # leaves U), and only they are members of one: the round runs on them alone.
            step = moved.nonzero().squeeze(1)
            wt = ut @ ghn.rounds[t].A.t()  # rows of W_j = A_t U_j
            y = torch.zeros_like(ut[step])
            for edge, members, size in grids:
                # A singleton sends no message (with several grids the agent may move on another).
                scale = torch.where(size[step] >= 2, eta[t] / size[step].to(ut.dtype), 0.0)[:, None, None]
                y = y + scale * self._messages(ut, wt, step, edge, members)
            u = ut[step]
            d = torch.eye(k, dtype=ut.dtype, device=ut.device) - y @ u.transpose(1, 2)  # I − ηYᵀU
            ut = ut.index_copy(0, step, polar_fixed(y + d @ u))  # Ū = U + η(I − UUᵀ)Y, retracted
        delta = ghn.readout[self.route]((self._probe_energy(ut) - r0) * (c.n / k))
        # Back to the slots: the spare row and the agents left out get 0, then the canonical order is undone.
        delta = torch.zeros_like(x_pad).index_copy(0, rows, delta)[:-1]
        return (x_all + delta[inverse_permutation(perm)]).unsqueeze(0)

    def _messages(self, ut, wt, step, edge, members) -> torch.Tensor:
        """Σ_{j∈e(i)} (W_jW_jᵀ U_i)ᵀ (rows) for the agents ``step``, in the cheaper of two forms
        (the rule of ``flops.factored_messages`` at the padded size h_max): factored over the
        padded member table, h_max·k < n; else the hyperedge's Σ_j W_jW_jᵀ (n × n), summed
        into one slot per hyperedge (``edge``) from its members (all of them in ``step``) and
        applied to each member: 4n²k per agent."""
        count, k, n = ut.shape
        if self.ghn.config.h_max * k < n:
            padded = torch.cat([wt, torch.zeros_like(wt[:1])])  # row ``count``: a zero member
            w_e = padded[members[step]].reshape(step.shape[0], -1, n)  # (S, h_max·k, n)
            return (w_e @ ut[step].transpose(1, 2)).transpose(1, 2) @ w_e
        w = wt[step]
        outer = (w.transpose(1, 2) @ w).reshape(step.shape[0], n * n)  # W_jW_jᵀ
        summed = torch.zeros(count, n * n, dtype=ut.dtype, device=ut.device).index_add(0, edge[step], outer)
        return ut[step] @ summed[edge[step]].reshape(-1, n, n)

    def _shares_a_cell(self, pos, valid, side: float, offsets) -> torch.Tensor:
        """``shares_a_cell``: does the (valid) agent share its cell with another valid agent on
        any of the grids shifted by ``offsets``?"""
        count = pos.shape[0]
        index = torch.arange(count, device=pos.device)
        out = torch.zeros_like(valid)
        for offset in offsets:
            cell_id, cells, _ = self._cell_ids(pos, side, offset)
            group = torch.where(valid, cell_id, cells + index.double())
            order = stable_argsort(group)
            _, size = runs([group[order]])
            out = out | (size[inverse_permutation(order)] > 1)
        return out

    @staticmethod
    def _cells(pos: torch.Tensor, side: float, offset: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(cell indices (L, 2) as floats, distance to the cell corner) on the grid shifted by ``offset``."""
        shifted = pos + offset
        cell = torch.floor(shifted / side)
        return cell, (shifted - cell * side).norm(dim=1)

    @classmethod
    def _cell_ids(cls, pos: torch.Tensor, side: float, offset: float):
        """(cell id per agent, number of ids, corner distance), float64: cells counted from the
        lowest occupied one, so the ids are small integers, exact in float64."""
        cell, key = cls._cells(pos, side, offset)
        cell = cell - cell.min(dim=0).values
        rows = cell[:, 1].max() + 1
        return (cell[:, 0] * rows + cell[:, 1]).double(), ((cell[:, 0].max() + 1) * rows).double(), key

    def _hyperedges(self, pos, valid, ut, side: float, offset: float, k: int):
        """(hyperedge id in [0, L), members (L, h_max) with L for an empty slot, size (L,)) of
        each agent's hyperedge on one grid: ``build_hyperedges`` with the Grassmann test, in the
        canonical order.

        Each sort is one stable sort of a float64 key group·2^b + corner distance, with the
        group (a cell, or a cell and a pass) a small integer and 2^b above any corner
        distance: exact for every corner distance over 2^-8 m, so the order is the eager
        module's (group, corner distance, canonical index)."""
        c = self.ghn.config
        count = pos.shape[0]
        cell_id, cells, key = self._cell_ids(pos, side, offset)
        span = 2.0 ** math.ceil(math.log2(c.eps_s) + 1)  # > every corner distance (≤ side·√2 = ε_s)
        key = key.double()
        index = torch.arange(count, device=pos.device)
        min_overlap = c.overlap_ratio * k / c.n - 1e-6  # as build_hyperedges: k = n gives 1 − O(ε)
        active = valid
        settled_at = torch.full((count,), -1, dtype=torch.long, device=pos.device)
        flat = ut.reshape(count, -1)
        for p in range(c.grassmann_passes):
            # The unsettled agents of each cell, nearest the corner first: the first is the anchor.
            group = (~active).double() * cells + cell_id
            order = stable_argsort(group * span + key)
            start, _ = runs([group[order]])
            anchor = order[start][inverse_permutation(order)]
            is_anchor = active & (anchor == index)
            cross = (flat[anchor].reshape(ut.shape) @ ut.transpose(1, 2)).reshape(count, -1)
            join = active & ~is_anchor & (cross.square().sum(dim=1) / k >= min_overlap)
            settle = is_anchor | join
            settled_at = torch.where(settle, p, settled_at)
            active = active & ~settle
        # Groups: (cell, pass settled); every other agent (failed every pass, or invalid) alone.
        tag = torch.where(settled_at >= 0, settled_at, c.grassmann_passes + index).double()
        group = cell_id * float(c.grassmann_passes + count) + tag
        order = stable_argsort(group * span + key)
        start, size = runs([group[order]])
        position = torch.arange(count, device=pos.device)
        edge_start = start + torch.div(position - start, c.h_max, rounding_mode="floor") * c.h_max
        edge_size = torch.clamp(start + size - edge_start, max=c.h_max)
        slots = edge_start[:, None] + torch.arange(c.h_max, device=pos.device)
        members = torch.where(slots < (edge_start + edge_size)[:, None],
                              order[slots.clamp(max=count - 1)], count)
        back = inverse_permutation(order)
        return edge_start[back], members[back], edge_size[back]

    def _probe_energy(self, ut: torch.Tensor) -> torch.Tensor:
        proj = ut @ self.ghn.probes.t()  # (L, k, P)
        return proj.square().sum(dim=1)


class GraphIdentity(nn.Module):
    """``NoInteraction`` in the graph: the tokens pass through."""

    def forward(self, features, positions, mask):
        return features


def graph_interaction(interaction: nn.Module, route: int) -> nn.Module | None:
    """The route's interaction as a module the route graph can hold, or None when it stays in
    Python (the pairwise and Euclidean ablations, the Transformer, any other kind)."""
    if isinstance(interaction, GrassmannHypergraphNet) and interaction.config.edges == "hyper":
        return GraphGHN(interaction, route)
    if isinstance(interaction, NoInteraction):
        return GraphIdentity()
    return None
