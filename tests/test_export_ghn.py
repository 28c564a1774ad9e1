"""The fixed-shape GHN of the ONNX export (ehope.engine.export_ghn) against the eager module.

It must build the same hyperedges as ``build_hyperedges`` (same partition, ties and chunks
included), give orthonormal bases of the same spans with matmuls only, and so return the
eager ``GrassmannHypergraphNet``'s output up to float rounding, on every route, with one or
several memberships, padded slots and isolated agents.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ehope.engine.export_ghn import GraphGHN, gram_schmidt_rows, graph_interaction, lexsort, polar_fixed, runs
from ehope.model.ghn import GHNConfig, GrassmannHypergraphNet
from ehope.model.interaction import make_interaction
from ehope.model.layers.grassmann import orthonormality_error, qr_rows, subspace_overlap
from ehope.model.layers.hyperedges import build_hyperedges


def _partition(members: torch.Tensor, size: torch.Tensor, valid: torch.Tensor) -> set[frozenset]:
    count = members.shape[0]
    return {frozenset(int(j) for j in members[i, : int(size[i])] if j < count) for i in range(count) if valid[i]}


def _eager_partition(edges, rows: torch.Tensor) -> set[frozenset]:
    out = set()
    for e in range(edges.num_edges):
        start, size = int(edges.starts[e]), int(edges.sizes[e])
        out.add(frozenset(int(rows[i]) for i in edges.order[start:start + size]))
    return out


def _agents(count: int, seed: int, k: int, n: int, similar: float = 0.7):
    """Positions in a small area (crowded cells), bases near a few shared subspaces so that
    some Grassmann tests pass and some fail, two agents on one spot (a tie)."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(count, 2, generator=g) * 24.0 - 12.0
    pos[1] = pos[0]
    centres = torch.randn(3, k, n, generator=g)
    raw = similar * centres[torch.randint(0, 3, (count,), generator=g)] + torch.randn(count, k, n, generator=g)
    return pos, qr_rows(raw)


@pytest.mark.parametrize("offset", [0.0, 2.83])
@pytest.mark.parametrize("h_max,passes", [(8, 2), (3, 1), (2, 3)])
def test_hyperedges_are_the_eager_partition(offset, h_max, passes):
    k, n = 4, 16
    config = GHNConfig(dim=8, n=n, routes=((1, k),), h_max=h_max, grassmann_passes=passes)
    graph = GraphGHN(GrassmannHypergraphNet(config), 0)
    for seed in range(4):
        pos, bases = _agents(40, seed, k, n)
        valid = torch.rand(40, generator=torch.Generator().manual_seed(seed)) > 0.2
        valid[:2] = True
        rows = valid.nonzero().squeeze(1)
        edges = build_hyperedges(pos[rows], torch.zeros(len(rows), dtype=torch.long), config.eps_s, h_max,
                                 offset=offset, bases=bases[rows], min_overlap=config.overlap_ratio * k / n,
                                 passes=passes)
        side = config.eps_s / math.sqrt(2.0)
        _, members, size = graph._hyperedges(torch.where(valid[:, None], pos, 0.0), valid, bases, side, offset, k)
        assert _partition(members, size, valid) == _eager_partition(edges, rows)
        assert bool((size[~valid] == 1).all())  # padding slots are alone
        sizes = sorted(len(e) for e in _eager_partition(edges, rows))
        assert sizes[-1] >= 2 and sizes[0] == 1  # the case has both groups and singletons


def test_lexsort_and_runs():
    a = torch.tensor([2.0, 1.0, 2.0, 1.0, 3.0])
    b = torch.tensor([0.5, 0.5, 0.1, 0.5, 0.0])
    order = lexsort([b, a])
    assert order.tolist() == np.lexsort((b.numpy(), a.numpy())).tolist() == [1, 3, 2, 0, 4]
    start, size = runs([a[order]])
    assert start.tolist() == [0, 0, 2, 2, 4] and size.tolist() == [2, 2, 2, 2, 1]


def test_gram_schmidt_and_polar_keep_the_span_and_are_orthonormal():
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(64, 8, 32, generator=g) * torch.logspace(0, 2, 8)[None, :, None]  # condition ~100
    q = gram_schmidt_rows(raw)
    assert orthonormality_error(q.transpose(1, 2)) < 1e-5
    assert torch.allclose(subspace_overlap(q.transpose(1, 2), qr_rows(raw).transpose(1, 2)), torch.ones(64), atol=1e-5)
    base = qr_rows(torch.randn(64, 8, 32, generator=g))
    for size, tol in ((0.5, 1e-6), (2.0, 2e-5)):
        # Ū = U + Ψ with Ψ tangent (UᵀΨ = 0) and ‖ŪᵀŪ − I‖_F = size: the tangent steps' case.
        psi = torch.randn(64, 8, 32, generator=g)
        psi = psi - (psi @ base.transpose(1, 2)) @ base
        e = psi @ psi.transpose(1, 2)
        psi = psi * (size / torch.linalg.matrix_norm(e)).sqrt()[:, None, None]
        u_bar = base + psi
        q = polar_fixed(u_bar)
        assert orthonormality_error(q.transpose(1, 2)) < tol
        assert torch.allclose(subspace_overlap(q.transpose(1, 2), qr_rows(u_bar).transpose(1, 2)), torch.ones(64),
                              atol=1e-5)


@pytest.mark.parametrize("memberships", [1, 2])
@pytest.mark.parametrize("route", [0, 1, 2])
def test_graph_ghn_equals_the_eager_module(route, memberships):
    torch.manual_seed(0)
    ghn = GrassmannHypergraphNet(GHNConfig(dim=24, n=24, routes=((1, 4), (2, 8), (3, 12)), h_max=3,
                                           memberships=memberships)).eval()
    with torch.no_grad():
        for p in ghn.parameters():
            p.add_(0.1 * torch.randn_like(p))
    graph = GraphGHN(ghn, route)
    for seed in range(3):
        g = torch.Generator().manual_seed(seed)
        features = torch.randn(1, 48, 24, generator=g)
        positions = torch.rand(1, 48, 2, generator=g) * 40.0 - 20.0
        positions[0, 5] = torch.tensor([300.0, 300.0])  # alone on every grid
        mask = torch.rand(1, 48, generator=g) > 0.15
        mask[0, 5] = True
        with torch.no_grad():
            want = ghn(features, positions, mask, route)
            got = graph(features, positions, mask)
        assert (got - want).abs().max() < 1e-5
        assert torch.equal(got[~mask], features[~mask])  # padding comes back as it was
        assert torch.equal(got[0, 5], features[0, 5])  # so does an agent in no hyperedge
        assert (want - features).abs().max() > 1e-2  # the case does interact


def test_graph_interaction_covers_ghn_and_none_only():
    assert isinstance(graph_interaction(make_interaction("ghn", 16, n=32), 1), GraphGHN)
    none = graph_interaction(make_interaction("none", 16), 0)
    x = torch.randn(1, 4, 16)
    assert torch.equal(none(x, torch.zeros(1, 4, 2), torch.ones(1, 4, dtype=torch.bool)), x)
    for kind in ("pairwise", "euclidean", "transformer"):
        assert graph_interaction(make_interaction(kind, 16, **({} if kind == "transformer" else {"n": 32})), 0) is None


def test_frames_where_nobody_interacts_come_back_unchanged():
    ghn = GrassmannHypergraphNet(GHNConfig(dim=16, n=16, routes=((2, 4),))).eval()
    graph = GraphGHN(ghn, 0)
    features = torch.randn(1, 6, 16)
    far_apart = torch.arange(6, dtype=torch.float32)[None, :, None].repeat(1, 1, 2) * 30.0  # one per cell
    for mask in (torch.ones(1, 6, dtype=torch.bool), torch.zeros(1, 6, dtype=torch.bool)):
        with torch.no_grad():
            assert torch.equal(graph(features, far_apart, mask), features)
    with torch.no_grad():  # all padding, positions on one spot: still nobody
        assert torch.equal(graph(features, torch.zeros(1, 6, 2), torch.zeros(1, 6, dtype=torch.bool)), features)
