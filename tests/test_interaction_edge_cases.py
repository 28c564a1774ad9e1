"""Edge cases of the agent-interaction modules: ties and duplicates in the grid, non-finite
padding, huge coordinates, inference mode, the Grassmann test and the shifted grid pinned
down, the pairwise graph against brute force, and the analytic count with crowded cells."""
from __future__ import annotations

import math

import pytest
import torch

from ehope.model.interaction import make_interaction
from ehope.model.layers.grassmann import projection_distance, qr_retraction
from ehope.model.layers.hyperedges import build_hyperedges, radius_neighbors, spatial_order

DIM = 16
SMALL = {"n": 16, "probes": 8, "eps_s": 6.0, "routes": ((2, 2), (4, 4), (6, 8))}
KINDS = ["ghn", "pairwise", "euclidean", "transformer"]


def make(kind: str, **options):
    torch.manual_seed(0)
    return make_interaction(kind, DIM, **({} if kind == "transformer" else {**SMALL, **options}))


def tied_scene(seed: int = 0):
    """Agents on a 1 m lattice (many equal corner distances) plus three at one position."""
    g = torch.Generator().manual_seed(seed)
    xs, ys = torch.meshgrid(torch.arange(6.0), torch.arange(5.0), indexing="ij")
    lattice = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1)
    positions = torch.cat([lattice, torch.tensor([[2.5, 2.5]] * 3)]).unsqueeze(0)
    features = torch.randn(1, positions.shape[1], DIM, generator=g)
    return features, positions, torch.ones(1, positions.shape[1], dtype=torch.bool)


@pytest.mark.parametrize("kind", KINDS)
def test_equivariant_with_ties_and_duplicate_positions(kind):
    """Ties in the grid (equidistant or identical positions) are broken by position and
    features, never by the order the agents come in."""
    net = make(kind, h_max=3)
    features, positions, mask = tied_scene()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for route in range(3):
            out = net(features, positions, mask, route)
            for _ in range(3):
                perm = torch.randperm(features.shape[1], generator=g)
                out_perm = net(features[:, perm], positions[:, perm], mask[:, perm], route)
                assert torch.allclose(out[:, perm], out_perm, atol=1e-5), (kind, route)


def test_equivariant_for_equidistant_agents_in_one_cell():
    """Four distinct agents all 5 m from their cell's corner, two slots per hyperedge."""
    net = make("ghn", h_max=2, eps_s=8.0)
    features = torch.randn(1, 4, DIM, generator=torch.Generator().manual_seed(0))
    positions = torch.tensor([[[3.0, 4.0], [4.0, 3.0], [0.0, 5.0], [5.0, 0.0]]])
    mask = torch.ones(1, 4, dtype=torch.bool)
    perm = torch.tensor([0, 2, 1, 3])
    with torch.no_grad():
        for route in range(3):
            out = net(features, positions, mask, route)
            assert torch.allclose(out[:, perm], net(features[:, perm], positions[:, perm], mask, route), atol=1e-6)


def test_spatial_order_is_canonical():
    """The same agents listed in any order come out in the same order (by identity)."""
    features, positions, _ = tied_scene()
    from ehope.model.layers.hyperedges import feature_key

    pos, key = positions[0], feature_key(features[0])
    frame = torch.zeros(pos.shape[0], dtype=torch.long)
    names = torch.arange(pos.shape[0])
    reference = names[spatial_order(pos, frame, 6.0, key)]
    perm = torch.randperm(pos.shape[0], generator=torch.Generator().manual_seed(3))
    assert torch.equal(names[perm][spatial_order(pos[perm], frame, 6.0, key[perm])], reference)


@pytest.mark.parametrize("kind", KINDS)
def test_non_finite_padding_never_reaches_real_agents(kind):
    net = make(kind)
    g = torch.Generator().manual_seed(0)
    features = torch.randn(2, 12, DIM, generator=g)
    positions = torch.rand(2, 12, 2, generator=g) * 8.0
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[:, 9:] = False
    bad_f, bad_p = features.clone(), positions.clone()
    bad_f[:, 9:] = float("nan")
    bad_f[0, 10, 0] = float("inf")
    bad_p[:, 9:] = float("nan")
    with torch.no_grad():
        for route in range(3):
            out = net(features, positions, mask, route)
            out_bad = net(bad_f, bad_p, mask, route)
            assert torch.isfinite(out_bad[mask]).all(), (kind, route)
            assert torch.allclose(out[mask], out_bad[mask], atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_a_non_finite_agent_stays_inside_its_frame(kind):
    """A NaN feature may spoil its own frame's interactions, never another frame's agents."""
    net = make(kind)
    g = torch.Generator().manual_seed(0)
    features = torch.randn(2, 6, DIM, generator=g)
    # Frame 1: a trio and, 100 m away, a pair, so the pair's rows of the pairwise neighbour
    # table have padded slots; frame 0: three real agents around the bad one.
    positions = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
                              [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [100.0, 0.0], [101.0, 0.0], [100.0, 5.9]]])
    positions[1, 5] = torch.tensor([50.0, 50.0])  # alone
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[0, 3:] = False
    bad = features.clone()
    bad[0, 0, 0] = float("nan")
    with torch.no_grad():
        for route in range(3):
            out = net(features, positions, mask, route)
            out_bad = net(bad, positions, mask, route)
            assert torch.allclose(out[1], out_bad[1], atol=1e-5), (kind, route)


def test_positions_beyond_the_grid_are_refused():
    """Past 2⁶¹ grid cells the int64 cell index would overflow and put far-apart agents in
    one cell; the grid refuses such positions with an error naming them."""
    net = make("ghn")
    features = torch.randn(1, 3, DIM)
    positions = torch.tensor([[[1e20, 0.0], [-1e20, 0.0], [0.0, 1e20]]])
    with pytest.raises(ValueError, match="positions"):
        net(features, positions, torch.ones(1, 3, dtype=torch.bool), 2)
    with pytest.raises(ValueError, match="positions"):
        build_hyperedges(positions[0], torch.zeros(3, dtype=torch.long), 8.0, 8)


@pytest.mark.parametrize("order", ["inference_first", "no_grad_first"])
def test_inference_mode_and_no_grad_share_the_workspace(order):
    net = make("ghn")
    small = [t[:, :20] for t in tied_scene()]
    large = tied_scene(seed=1)
    with torch.no_grad():
        expected = net(*large, 2).clone()
    net.workspace.clear()
    if order == "inference_first":
        with torch.inference_mode():
            net(*large, 2)
    else:
        with torch.no_grad():
            net(*small, 2)
        with torch.inference_mode():  # grows the buffers inside inference mode
            net(*large, 2)
    with torch.no_grad():
        assert torch.equal(net(*large, 2), expected)


def test_grassmann_test_separates_distinct_subspaces():
    """One cell, two pairs of agents on orthogonal subspaces: each pair forms a hyperedge; with
    a single pass the second pair (failing the first anchor) becomes two singletons."""
    n, k = 8, 2
    eye = torch.eye(n)
    bases = torch.stack([eye[:k], eye[:k], eye[k : 2 * k], eye[k : 2 * k]])  # rows Uᵀ
    positions = torch.tensor([[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [0.4, 0.4]])
    frame = torch.zeros(4, dtype=torch.long)
    names = ["a", "a2", "b", "b2"]

    def groups(passes):
        edges = build_hyperedges(positions, frame, 6.0, 8, bases=bases, min_overlap=0.5, passes=passes)
        return {frozenset(names[i] for i in edges.order[s : s + m].tolist())
                for s, m in zip(edges.starts.tolist(), edges.sizes.tolist())}

    assert groups(2) == {frozenset({"a", "a2"}), frozenset({"b", "b2"})}
    assert groups(1) == {frozenset({"a", "a2"}), frozenset({"b"}), frozenset({"b2"})}
    # Spatial grouping alone puts all four together.
    edges = build_hyperedges(positions, frame, 6.0, 8)
    assert edges.sizes.tolist() == [4]


def test_hyperedge_members_are_close_on_the_grassmannian():
    """Clustered subspaces and a strict test (overlap ≥ 0.8): any two members of a hyperedge
    are within 2·√(1 − 0.8) ≈ 0.89 < 1 in projection distance (a bound that can fail)."""
    g = torch.Generator().manual_seed(0)
    count, n, k = 300, 8, 3
    centres = torch.randn(3, n, k, generator=g)
    which = torch.randint(0, 3, (count,), generator=g)
    bases = qr_retraction(centres[which] + 0.25 * torch.randn(count, n, k, generator=g)).transpose(1, 2)
    positions = torch.rand(count, 2, generator=g) * 40.0
    frame = torch.zeros(count, dtype=torch.long)
    edges = build_hyperedges(positions, frame, 8.0, 8, bases=bases, min_overlap=0.8)
    grouped = 0
    for start, size in zip(edges.starts.tolist(), edges.sizes.tolist()):
        members = edges.order[start : start + size]
        u = bases[members].transpose(1, 2)
        assert projection_distance(u[:, None], u[None]).max() <= 2 * math.sqrt(0.2) + 1e-5
        grouped += size if size > 1 else 0
    assert grouped > count // 3  # the test is not vacuous: many agents do share hyperedges


def test_odd_rounds_use_the_shifted_grid():
    """Two agents 0.2 m apart across a border of the unshifted grid (cell side ε_s/√2 = 4 m)
    are together only on the grid shifted by half a cell: round 1 (odd) groups them, round 0
    does not; without the shift they never share a cell and are left out altogether."""
    side = 4.0
    positions = torch.tensor([[[side - 0.1, 1.0], [side + 0.1, 1.0]]])
    # Equal features: equal subspaces, so the Grassmann test cannot be what separates them.
    features = torch.randn(1, 1, DIM, generator=torch.Generator().manual_seed(0)).expand(1, 2, DIM).contiguous()
    mask = torch.ones(1, 2, dtype=torch.bool)
    net = make("ghn", eps_s=side * math.sqrt(2.0))
    with torch.no_grad():
        net(features, positions, mask, 0)
    assert net.last_stats.sizes == [{1: 2}, {2: 1}]
    still = make("ghn", eps_s=side * math.sqrt(2.0), shift_grid=False)
    with torch.no_grad():
        assert torch.equal(still(features, positions, mask, 0), features)
    assert still.last_stats.isolated == 2


def test_radius_neighbors_are_the_nearest_within_the_radius():
    """Against brute force: exactly the max_neighbors nearest other agents of the same frame
    within the radius, nearest first (distinct distances)."""
    g = torch.Generator().manual_seed(4)
    count, radius, slots = 300, 5.0, 4
    positions = torch.rand(count, 2, generator=g, dtype=torch.float64) * 40.0
    frame = torch.randint(0, 2, (count,), generator=g)
    table = radius_neighbors(positions.float(), frame, radius, slots)
    dist = torch.cdist(positions, positions)
    dist[frame[:, None] != frame[None, :]] = math.inf
    dist.fill_diagonal_(math.inf)
    for i in range(count):
        within = (dist[i] <= radius).nonzero().squeeze(1)
        expected = within[torch.argsort(dist[i, within])][:slots]
        got = table[i][table[i] >= 0]
        assert torch.equal(got, expected), i
        assert int((table[i] >= 0).sum()) == min(slots, within.numel())


def test_analytic_flops_with_several_hyperedges_per_cell():
    """Cells of 8 agents with h_max = 4: two full hyperedges but one anchor per cell, so each
    round tests L − cells agents; ``flops(cells=)`` counts that and equals the forward's tally."""
    net = make_interaction("ghn", 8, n=8, routes=((2, 2), (2, 4), (2, 8)), h_max=4, probes=4, eps_s=2.0,
                           shift_grid=False, retraction="cholesky")
    centres = torch.tensor([[0.3, 0.3], [10.3, 0.3]])
    positions = (centres.repeat_interleave(8, 0) + 0.01 * torch.arange(16).unsqueeze(1)).unsqueeze(0)
    features = torch.randn(1, 1, 8).expand(1, 16, 8).contiguous()
    mask = torch.ones(1, 16, dtype=torch.bool)
    with torch.no_grad():
        for route in range(3):
            net(features, positions, mask, route)
            assert all(sizes == {4: 4} for sizes in net.last_stats.sizes)
            assert net.last_stats.flops == net.flops(16, route, cells=2)
            assert net.flops(16, route)["group"] < net.last_stats.flops["group"]  # default: one cell per hyperedge


def test_h_max_one_leaves_every_agent_alone():
    net = make("ghn", h_max=1)
    features, positions, mask = tied_scene()
    with torch.no_grad():
        for route in range(3):
            assert torch.equal(net(features, positions, mask, route), features)
            assert net.last_stats.flops == {"total": 0} == net.flops(features.shape[1], route)
            assert net.last_stats.isolated == features.shape[1]


def test_all_masked_forward_reports_zero_flops():
    net = make("ghn")
    features, positions, mask = tied_scene()
    with torch.no_grad():
        net(features, positions, torch.zeros_like(mask), 2)
    assert net.last_stats.flops == {"total": 0} == net.flops(0, 2)


def test_flops_route_must_be_an_int():
    from ehope.errors import ConfigError

    with pytest.raises(ConfigError, match="route"):
        make("ghn").flops(10, True)
