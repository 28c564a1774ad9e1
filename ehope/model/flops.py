"""FLOPs per frame, per route and per stage (docs/conventions.md §7): every formula of the
detector, the GHN (Eq. 2–3) and the episodic memory (Eq. 4) is written here, once.

Counting convention (the one torch's ``FlopCounterMode`` uses, so the two can be checked
against each other): a multiply-add is 2 FLOPs; a conv costs 2·C_in·C_out·k_h·k_w per
output position (transposed conv: per *input* position); a linear layer 2·in·out per row;
biases are not counted. These "dense" counts are exact and unit-tested against
``FlopCounterMode``.

What ``FlopCounterMode`` misses is counted separately as "other", with per-element costs
stated here (approximations, but of terms that are small next to the convs): GroupNorm /
LayerNorm 8 per element (mean, variance, normalise, affine), ReLU 1, sigmoid 4, the
PFN's index_add for pillar means 3 per point, ``scatter_reduce`` max-pool 1 per point
channel, the BEV scatter 1 per pillar channel (a write), peak finding 9 per cell
(3x3 max-pool) + K per cell (class max), circle NMS at most 4·L² (all agents of one
class); for the PointPillars baseline (``pointpillars_flops``) its rotated-IoU NMS,
``ROTATED_IOU`` per pair of ``decode.max_detections`` candidates; for the SparseDrive-style
baseline (``sparsedrive_flops``) its bilinear taps (``BILINEAR``), keypoint geometry
(``KEYPOINT``) and box decoding (``DECODE``). The interaction stage is
the module's own ``module.flops(num_agents, route)``; for the GHN and its Euclidean ablation that is ``ghn_flops`` / ``euclidean_flops`` below, the
same functions that count what a forward actually ran (``InteractionStats``), split into
matmuls, LAPACK calls and elementwise work (``Cost``) so that the first two can be checked
against the ops a forward executes (``executed_flops``). The memory stage (``memory_flops``)
is counted when a model has one.

Not counted: the LID monitor and the memory's sensor-noise estimate (KD-tree searches; their
cost is reported as latency) and Python/data movement.

``ehope flops --config ehope_tiny`` prints the table (``ehope/commands/flops.py``); a config
whose ``detector`` is a baseline is counted by its own stages (``count_flops`` dispatches).
"""
from __future__ import annotations

import contextlib
import inspect
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from ehope.errors import ConfigError
from ehope.lid.router import ROUTE_NAMES
from ehope.model.attention import LAYERNORM_FLOPS, SOFTMAX_FLOPS
from ehope.model.config import NUM_ROUTES, EHopeConfig, SparseDriveConfig
from ehope.model.ghn_cpu import resolve_retraction
from ehope.model.head import CODE_SIZE
from ehope.model.pillars import POINT_FEATURES
from ehope.model.pointpillars import BOX_CODE_SIZE, DEEP, DIR_BINS
from ehope.model.sparsedrive import ANCHOR_SIZE, num_keypoints

NORM, RELU, SIGMOID = 8, 1, 4
# One rotated BEV IoU (``pointpillars.rotated_bev_iou``): 8 corner-in-box tests, 16 edge
# crossings, the mean and angles of 24 candidates, the shoelace sum; an approximation.
ROTATED_IOU = 600
# The SparseDrive-style decoder's elementwise work that FlopCounterMode does not see:
BILINEAR = 8  # grid_sample: four weighted taps per sampled channel
KEYPOINT = 14  # box-relative offset × size, rotation by yaw, + centre, normalisation to [-1, 1]
DECODE = 20  # per instance: exp of the sizes, atan2 of the yaw, class max


@dataclass
class StageFlops:
    dense: int = 0  # conv / linear / matmul FLOPs (what FlopCounterMode counts)
    other: int = 0  # norms, activations, scatter, peaks, NMS, interaction extras

    @property
    def total(self) -> int:
        return self.dense + self.other


@dataclass
class FlopReport:
    """Per-frame FLOPs of one route; ``stages`` in pipeline order."""

    route: int
    num_points: int
    num_pillars: int
    num_agents: int
    stages: dict[str, StageFlops] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(s.total for s in self.stages.values())

    @property
    def gflops(self) -> float:
        return self.total / 1e9


def conv_flops(cin: int, cout: int, k: int, out_h: int, out_w: int) -> int:
    return 2 * cin * cout * k * k * out_h * out_w


def linear_flops(rows: int, fin: int, fout: int) -> int:
    return 2 * rows * fin * fout


def pillar_flops(config: EHopeConfig, num_points: int, num_pillars: int) -> tuple[StageFlops, StageFlops]:
    c = config.pillars.channels
    pfn = StageFlops(
        dense=linear_flops(num_points, POINT_FEATURES, c),
        # features: 5 subtractions per point (3 to the mean, 2 to the centre) + the mean's index_add
        other=num_points * (5 + 3) + num_pillars * 3 + num_points * c * (NORM + RELU + 1),
    )
    scatter = StageFlops(other=num_pillars * c)
    return pfn, scatter


def backbone_flops(config: EHopeConfig, route: int) -> dict[str, StageFlops]:
    bc = config.backbone
    nx, ny = config.pillars.grid_size
    out: dict[str, StageFlops] = {}
    cin, h, w = config.pillars.channels, ny, nx
    sizes = []
    for s, (cs, stride) in enumerate(zip(bc.channels, bc.strides)):
        h, w = h // stride, w // stride
        n_blocks = bc.blocks[route][s]
        dense = conv_flops(cin, cs, 3, h, w) + n_blocks * conv_flops(cs, cs, 3, h, w)
        other = (1 + n_blocks) * cs * h * w * (NORM + RELU)
        out[f"backbone.stage{s + 1}"] = StageFlops(dense, other)
        sizes.append((cs, h, w))
        cin = cs
    hn, wn = ny // bc.out_stride, nx // bc.out_stride
    neck = StageFlops()
    for cs, h, w in sizes:
        cn = bc.neck_channels
        if h > hn:  # finer than the head: strided conv with kernel = stride
            f = h // hn
            neck.dense += 2 * cs * cn * f * f * hn * wn
        elif h < hn:  # coarser: transposed conv, counted per input position
            f = hn // h
            neck.dense += 2 * cs * cn * f * f * h * w
        else:
            neck.dense += conv_flops(cs, cn, 1, hn, wn)
        neck.other += cn * hn * wn * (NORM + RELU)
    out["backbone.neck"] = neck
    return out


def head_flops(config: EHopeConfig) -> StageFlops:
    nx, ny = config.head_grid
    hw = nx * ny
    cin = config.backbone.neck_channels * len(config.backbone.channels)
    ch, k = config.head.channels, config.head.num_classes
    # The shared conv and the heatmap branch run on every cell; the regression branch only where
    # its code is read (the agents' peaks: agent_flops).
    dense = conv_flops(cin, ch, 3, ny, nx) + conv_flops(ch, ch, 3, ny, nx) + conv_flops(ch, k, 1, ny, nx)
    other = ch * hw * (NORM + RELU) + ch * hw * RELU
    return StageFlops(dense, other)


def agent_flops(config: EHopeConfig, num_agents: int) -> StageFlops:
    nx, ny = config.head_grid
    hw, k = nx * ny, config.head.num_classes
    d = config.agents.dim
    fin = config.backbone.neck_channels * len(config.backbone.channels) + CODE_SIZE + k
    dense = linear_flops(num_agents, fin, d) + linear_flops(num_agents, d, d)
    ch = config.head.channels  # the head's regression branch at the peaks (CenterHead.regression_at)
    dense += linear_flops(num_agents, 9 * ch, ch) + linear_flops(num_agents, ch, CODE_SIZE)
    # peaks: sigmoid (twice: peak finding, token scores) + class max + 3x3 max-pool; top-k ~ one pass
    other = 2 * k * hw * SIGMOID + k * hw + 9 * hw + hw
    other += num_agents * d * (RELU + NORM) + num_agents * 20  # token MLP extras + code decoding
    other += num_agents * ch * RELU
    return StageFlops(dense, other)


def box_head_flops(config: EHopeConfig, num_agents: int) -> StageFlops:
    d, h, k = config.agents.dim, config.agents.hidden, config.head.num_classes
    dense = linear_flops(num_agents, 2 * d, h) + linear_flops(num_agents, h, h) + linear_flops(num_agents, h, CODE_SIZE + k)
    other = num_agents * (2 * h * RELU + CODE_SIZE + k * SIGMOID + 20)
    return StageFlops(dense, other)


def decode_flops(config: EHopeConfig, num_agents: int) -> StageFlops:
    k = config.head.num_classes
    return StageFlops(other=num_agents * k * (SIGMOID + 1) + 4 * num_agents * num_agents)


# ---------------------------------------------------------------------------------------
# The PointPillars baseline (``ehope.model.pointpillars``)


def anchors_per_cell(config: EHopeConfig) -> int:
    return config.head.num_classes * len(config.anchors.rotations)


def anchor_head_flops(config: EHopeConfig) -> StageFlops:
    """The three 1x1 convs of ``AnchorHead``: per anchor a score, 9 residuals and 2 direction logits."""
    nx, ny = config.head_grid
    cin = config.backbone.neck_channels * len(config.backbone.channels)
    return StageFlops(dense=conv_flops(cin, anchors_per_cell(config) * (1 + BOX_CODE_SIZE + DIR_BINS), 1, ny, nx))


def anchor_decode_flops(config: EHopeConfig) -> StageFlops:
    """Sigmoid and threshold on every anchor; for ``decode.max_detections`` candidates the
    residual decoding (20), the direction (4) and the bounds (20), and greedy rotated NMS with
    every pair of them compared once (``ROTATED_IOU`` each): how many candidates pass the score
    threshold depends on the frame, the output cap bounds what a frame reports."""
    nx, ny = config.head_grid
    anchors = nx * ny * anchors_per_cell(config)
    c = config.decode.max_detections
    return StageFlops(other=anchors * (SIGMOID + 1) + c * (20 + 4 + 20) + c * (c - 1) // 2 * ROTATED_IOU)


def pointpillars_flops(config: EHopeConfig, num_points: int, num_pillars: int) -> FlopReport:
    """Per-frame FLOPs of the PointPillars baseline: pillars, the deep backbone, the anchor head, decoding."""
    report = FlopReport(DEEP, int(num_points), int(num_pillars), 0)
    pfn, scatter = pillar_flops(config, num_points, num_pillars)
    report.stages["pillars.pfn"] = pfn
    report.stages["pillars.scatter"] = scatter
    report.stages.update(backbone_flops(config, DEEP))
    report.stages["head"] = anchor_head_flops(config)
    report.stages["decode"] = anchor_decode_flops(config)
    return report


# ---------------------------------------------------------------------------------------
# The SparseDrive-style baseline (``ehope.model.sparsedrive``)


def sparsedrive_flops(config: EHopeConfig, sparse: SparseDriveConfig | None = None, num_points: int = 0,
                      num_pillars: int = 0, temporal: bool = True) -> FlopReport:
    """Per-frame FLOPs of ``SparseDrive.predict`` on one frame, by stage.

    ``sparse`` defaults to the config's ``sparse`` section (its defaults when absent).
    ``temporal``: the bank holds k instances to propagate (every frame but a scene's first).
    The decoder's cost does not depend on the bank otherwise: every layer decodes N instances.
    """
    sc = (sparse or config.sparse or SparseDriveConfig()).validate()
    n, d, k_cls = sc.num_instances, sc.dim, config.head.num_classes
    c_f = config.backbone.neck_channels * len(config.backbone.channels)
    kp, g, hidden = num_keypoints(sc), sc.groups, sc.ffn_mult * sc.dim
    report = FlopReport(route=DEEP, num_points=int(num_points), num_pillars=int(num_pillars), num_agents=n)
    pfn, scatter = pillar_flops(config, num_points, num_pillars)
    report.stages["pillars.pfn"], report.stages["pillars.scatter"] = pfn, scatter
    report.stages.update(backbone_flops(config, DEEP))
    k = sc.num_temporal if temporal else 0
    # Propagation: the centre (3x3), the heading's (cos, sin) and the velocity (2x2 each) rotated;
    # velocity × dt and the translation (3 + 2 + 3 per instance).
    report.stages["sparse.bank"] = StageFlops(dense=k * (2 * 9 + 2 * 4 + 2 * 4), other=k * 8)
    layers = sc.layers
    embed = StageFlops(linear_flops(n, ANCHOR_SIZE, d) + linear_flops(n, d, d), n * (8 + d * (RELU + NORM)))
    report.stages["sparse.anchor_embed"] = StageFlops(embed.dense * layers, embed.other * layers)
    attn_layers = layers - 1
    attn = StageFlops(
        dense=linear_flops(n, d, 2 * d) + linear_flops(n, d, d) + 2 * (2 * n * n * d) + linear_flops(n, d, d),
        # q, k input sum; the 1/√d scale and softmax on N² per head; the residual and norm.
        other=n * d + sc.heads * n * n * (1 + SOFTMAX_FLOPS) + n * d * (1 + NORM),
    )
    report.stages["sparse.attention"] = StageFlops(attn.dense * attn_layers, attn.other * attn_layers)
    agg = StageFlops(
        dense=(linear_flops(n, d, 2 * sc.learned_points) if sc.learned_points else 0)
        + linear_flops(n, d, g * kp) + linear_flops(n, c_f, d),
        # learned offsets' sigmoid, keypoints, bilinear taps, softmax, the weighted sum, the residual
        other=n * sc.learned_points * 2 * (SIGMOID + 2) + n * kp * KEYPOINT + n * kp * c_f * (BILINEAR + 2)
        + n * g * kp * SOFTMAX_FLOPS + n * d * 2,
    )
    report.stages["sparse.aggregation"] = StageFlops(agg.dense * layers, agg.other * layers)
    ffn = StageFlops(linear_flops(n, d, hidden) + linear_flops(n, hidden, d), n * hidden * RELU + n * d * (1 + NORM))
    report.stages["sparse.ffn"] = StageFlops(ffn.dense * layers, ffn.other * layers)
    refine = StageFlops(
        dense=2 * linear_flops(n, d, d) + linear_flops(n, d, ANCHOR_SIZE) + linear_flops(n, d, d)
        + linear_flops(n, d, k_cls),
        other=n * d + 3 * n * d * (RELU + NORM) + n * ANCHOR_SIZE,  # feature + embedding, the MLPs, anchor + delta
    )
    report.stages["sparse.refine"] = StageFlops(refine.dense * layers, refine.other * layers)
    # Decoding: class sigmoid and max, box decoding, the bank's score and decayed confidence.
    report.stages["decode"] = StageFlops(other=n * k_cls * (SIGMOID + 1) + n * DECODE + n * (SIGMOID + 3))
    return report


# ---------------------------------------------------------------------------------------
# The GHN (Eq. 2–3): a cost per operation, and the count of a forward from what it ran


@dataclass(frozen=True)
class Cost:
    """FLOPs of one operation, split by how they can be checked: ``matmul`` (2 per
    multiply-add, what ``FlopCounterMode`` counts), ``lapack`` (Cholesky k³/3, triangular
    solve n·k² per n × k right-hand side, Householder QR with the explicit thin Q: the
    textbook counts, checked call by call by ``executed_flops``) and ``elementwise`` (1 per
    element, a convention; index, gather and sort ops move data and count 0)."""

    matmul: int = 0
    lapack: int = 0
    elementwise: int = 0

    @property
    def total(self) -> int:
        return self.matmul + self.lapack + self.elementwise

    def __add__(self, other: "Cost") -> "Cost":
        return Cost(self.matmul + other.matmul, self.lapack + other.lapack, self.elementwise + other.elementwise)

    def __mul__(self, times: int) -> "Cost":
        times = int(times)
        return Cost(self.matmul * times, self.lapack * times, self.elementwise * times)

    __rmul__ = __mul__


def cholesky_flops(k: int) -> int:
    """LAPACK Cholesky of one k × k matrix."""
    return k ** 3 // 3


def triangular_solve_flops(rows: int, k: int) -> int:
    """LAPACK triangular solve with a k × k factor for ``rows`` right-hand-side vectors."""
    return rows * k * k


def householder_qr_flops(n: int, k: int) -> int:
    """Householder QR of an n×k matrix with the explicit thin Q (Golub & Van Loan 5.2):
    2nk² − (2/3)k³ for R plus the same again to accumulate Q, i.e. 4nk² − (4/3)k³."""
    return 4 * n * k * k - (4 * k ** 3) // 3


def cholesky_qr_cost(n: int, k: int) -> Cost:
    """``cholesky_qr_rows`` per basis: Gram xᵀx (2nk², as the batched matmul computes it),
    Cholesky (k³/3) and the triangular solve Q = x R⁻¹ (nk²)."""
    return Cost(matmul=2 * n * k * k, lapack=cholesky_flops(k) + triangular_solve_flops(n, k))


def polish_check_cost(n: int, k: int) -> Cost:
    """``polish_rows`` up to its decision, per basis: Gram 2nk², the error check 2k²
    (subtract, square-sum)."""
    return Cost(matmul=2 * n * k * k, elementwise=2 * k * k)


def polish_cost(n: int, k: int) -> Cost:
    """``polish_rows`` per basis: the check, then 2nk² + 2nk for 1.5·Qᵀ − 0.5·G·Qᵀ."""
    return polish_check_cost(n, k) + Cost(matmul=2 * n * k * k, elementwise=2 * n * k)


def polar_cost(n: int, k: int, degree: int) -> Cost:
    """``polar_rows`` per basis: Gram 2nk², E = G − I (k), the size check 2k², the first
    Horner term c_d·E + c_{d−1}·I (2k²), d − 1 steps T·E + c_j·I (2k³ + k² each), and
    Qᵀ = T·Ūᵀ (2nk²). Degree 0 (the Cholesky-QR fallback on the same Gram) adds the
    Cholesky and the triangular solve instead of the series."""
    common = Cost(matmul=2 * n * k * k, elementwise=k + 2 * k * k)
    if degree == 0:
        return common + Cost(lapack=cholesky_flops(k) + triangular_solve_flops(n, k))
    return common + Cost(matmul=(degree - 1) * 2 * k ** 3 + 2 * n * k * k,
                         elementwise=2 * k * k + (degree - 1) * k * k)


def cholesky_qr_flops(n: int, k: int) -> int:
    return cholesky_qr_cost(n, k).total


def polish_flops(n: int, k: int) -> int:
    return polish_cost(n, k).total


def polar_flops(n: int, k: int, degree: int) -> int:
    return polar_cost(n, k, degree).total


def retraction_cost(name: str, n: int, k: int, polar_degree: int) -> Cost:
    """One basis retracted inside a round by ``name`` ("polar" at series degree ``polar_degree``)."""
    if name == "polar":
        return polar_cost(n, k, polar_degree)
    if name == "cholesky":
        return cholesky_qr_cost(n, k)
    return Cost(lapack=householder_qr_flops(n, k))


def first_orthonormalisation_cost(n: int, k: int, retraction: str, second_pass: bool = False) -> Cost:
    """The embedding's orthonormalisation per basis: Householder QR for ``retraction="qr"``,
    else one Cholesky-QR pass and one Newton–Schulz polish step (``cholesky_qr_polished_rows``),
    or, where the polish refused (``second_pass``: its Gram and error check ran), a second
    Cholesky-QR pass."""
    if retraction == "qr":
        return Cost(lapack=householder_qr_flops(n, k))
    if second_pass:
        return cholesky_qr_cost(n, k) + polish_check_cost(n, k) + cholesky_qr_cost(n, k)
    return cholesky_qr_cost(n, k) + polish_cost(n, k)


# The polar series degree the analytic count assumes (see assumed_ghn_stats).
POLAR_NOMINAL_DEGREE = 6


def factored_messages(n: int, k: int, m: int) -> bool:
    """Whether M_e·U_i for the members of a hyperedge of m members is cheaper in factored
    form, W_e(W_eᵀU_e) at 4n(mk)² per hyperedge, than in projector form, forming M_e at
    4n²mk: iff m·k < n. The forward computes the form this picks."""
    return m * k < n


def message_cost(n: int, k: int, m: int, edges: int) -> Cost:
    """M_e·U_i for all members of ``edges`` hyperedges of m members, in the cheaper form."""
    width = m * k
    per_edge = 4 * n * width * width if factored_messages(n, k, m) else 4 * n * n * width
    return Cost(matmul=per_edge * edges)


@dataclass
class InteractionStats:
    """What one forward of the GHN (or its Euclidean ablation) did, and the FLOPs counted
    from it (``flops``: exact for that input, not the analytic bound)."""

    route: int
    agents: int  # real agents of the batch, the isolated ones included
    sizes: list[dict[int, int]] = field(default_factory=list)  # per round: {size m: count}
    flops: dict[str, int] = field(default_factory=dict)
    # Polar retraction: {series degree: bases retracted with it} over all rounds (0 = the
    # Cholesky-QR fallback); empty for the other retractions.
    polar_degrees: dict[int, int] = field(default_factory=dict)
    # The retraction the rounds ran ("auto" resolved; "" when no round ran).
    retraction: str = ""
    # Agents alone in their grid cell on every grid the route uses: singletons in every round
    # by construction, so their output is their input and nothing is computed for them (they
    # are counted in ``sizes`` as hyperedges of one member).
    isolated: int = 0
    checked: list[int] = field(default_factory=list)  # per round: Grassmann tests computed
    # Per round, with several hyperedges per agent (GHNConfig.memberships > 1; ``sizes`` then
    # sums the partitions): the bases that took the step and the retraction, once each however
    # many hyperedges of ≥ 2 they were in. Empty for one partition: every member once.
    stepped: list[int] = field(default_factory=list)
    # Bases whose first orthonormalisation took the second Cholesky-QR pass (polish refused).
    second_pass: int = 0


def flop_totals(costs: dict[str, Cost]) -> dict[str, int]:
    """{part: FLOPs} of a cost table, and their sum as "total" (what ``flops()`` returns)."""
    out = {key: cost.total for key, cost in costs.items()}
    out["total"] = sum(out.values())
    return out


def ghn_costs(config, stats: InteractionStats) -> dict[str, Cost]:
    """The GHN's FLOPs, per part, of the forward that ``stats`` describes (``config`` a
    ``GHNConfig``). Per computed agent: the embedding, the first orthonormalisation and the
    starting probe energies r(U⁽⁰⁾); per round and hyperedge size m > 1: the messages and
    √(η/m)·A_t (n², once); per basis that ran the round: φ, the tangent step D = I − ηYᵀU and
    Ū = ηYᵀ + D·Uᵀ, the retraction; then the final probe energies and the read-out. The
    Grassmann tests cost 2nk² + 2k² each. With several partitions per round (``stepped``),
    φ runs per membership, each membership's message is added to its agent's sum (nk) and
    the step and retraction run once per stepped basis. The pairwise variant's ``sizes`` are
    {1: agents without a neighbour, w: agents with w computed neighbour slots, self included}."""
    n, dim, p = config.n, config.dim, config.probes
    k = config.routes[stats.route][1]
    rows = stats.agents - stats.isolated
    costs: dict[str, Cost] = {}
    if rows <= 0:
        return costs

    def add(key: str, cost: Cost) -> None:
        costs[key] = costs.get(key, Cost()) + cost

    probes = Cost(matmul=2 * p * n * k, elementwise=2 * p * k)  # ‖U_iᵀq_p‖²: GEMM, square, sum
    add("embed", Cost(matmul=2 * dim * n * k, elementwise=n * k) * rows)
    add("qr_init", first_orthonormalisation_cost(n, k, config.retraction) * (rows - stats.second_pass)
        + first_orthonormalisation_cost(n, k, config.retraction, second_pass=True) * stats.second_pass)
    add("readout", probes * rows)
    hyper = config.edges == "hyper"
    final_rows = rows
    for t, sizes in enumerate(stats.sizes):
        if hyper:
            add("group", Cost(matmul=2 * n * k * k, elementwise=2 * k * k) * stats.checked[t])
        active = 0
        for m, count in sizes.items():
            if m < 2:
                continue
            if hyper:
                add("message", message_cost(n, k, m, count))
                add("scale", Cost(elementwise=n * n))  # √(η/m)·A_t
                active += m * count
            else:  # every agent averages its m slots' messages W_j(W_jᵀU_i)
                add("message", Cost(matmul=4 * n * m * k * k * count))
                add("scale", Cost(elementwise=m * k * k * count + n * n))
                active += count
        final_rows = rows if hyper else active
        if stats.stepped:  # Σ_{e∋i} over the partitions: φ per membership, one step per basis
            add("phi", Cost(matmul=2 * n * n * k) * active)
            add("message", Cost(elementwise=n * k * active))
            active = stats.stepped[t]
        elif active:
            add("phi", Cost(matmul=2 * n * n * k) * active)
        if active:
            add("tangent", Cost(matmul=4 * n * k * k, elementwise=k * k) * active)
            add("update", Cost(elementwise=n * k) * active)
            if stats.retraction != "polar":
                add("retraction", retraction_cost(stats.retraction, n, k, 0) * active)
    for degree, count in stats.polar_degrees.items():
        add("retraction", polar_cost(n, k, degree) * count)
    add("readout", probes * final_rows + Cost(matmul=2 * p * dim, elementwise=2 * p + dim) * rows)
    return costs


def ghn_flops(config, num_agents: int, route: int, members: int | None = None,
              polar_degree: int = POLAR_NOMINAL_DEGREE, threads: int | None = None,
              cells: int | None = None) -> dict[str, int]:
    """Analytic FLOPs of one GHN forward on ``num_agents`` real agents: ``ghn_costs`` of
    the forward these assumptions describe (``assumed_ghn_stats``), as {part: FLOPs, "total"}."""
    return flop_totals(ghn_costs(config, assumed_ghn_stats(config, num_agents, route, members, polar_degree, threads, cells)))


def assumed_ghn_stats(config, num_agents: int, route: int, members: int | None = None,
                      polar_degree: int = POLAR_NOMINAL_DEGREE, threads: int | None = None,
                      cells: int | None = None) -> InteractionStats:
    """The forward the analytic count assumes.

    Every hyperedge has ``members`` members (default ``h_max``, the worst case for the
    messages under bounded density; one last hyperedge takes the remainder), the agents
    occupy ``cells`` grid cells on every round's grid (default: one cell per hyperedge) and
    every non-anchor passes the Grassmann test at its cell's first anchor, so each round tests
    L − cells agents (a cell of more than h_max agents holds several hyperedges but one
    anchor; agents failing the test would be tested again, up to ``grassmann_passes`` times).
    With ``memberships`` M > 1 that holds on each of a round's M grids (the remainder's
    agents the same on all), so the hyperedges and tests are M times one grid's, and each
    agent in a hyperedge of ≥ 2 takes the step and the retraction once.
    With h_max = 1 nothing can interact and the count is 0, as the forward skips every agent.
    For the pairwise variant, every agent has h_max − 1 neighbours. The polar retraction's
    series degree depends on the data (on ‖ŪᵀŪ − I‖_F); the count assumes ``polar_degree``
    (default 6, enough for ‖ŪᵀŪ − I‖_F ≤ 0.17, its proven radius; docs/ghn.md has the
    sizes the shipped detector reaches); ``last_stats`` has the degrees run. "auto" resolves as a CPU
    forward on ``num_agents`` agents with ``threads`` threads would (default: torch's current
    count), so it can count a polar retraction."""
    if isinstance(route, bool) or not isinstance(route, int) or not 0 <= route < len(config.routes):
        raise ConfigError(f"route must be an int in [0, {len(config.routes)}), got {route!r}")
    rounds, k = config.routes[route]
    big_n = int(num_agents)
    m = config.h_max if members is None else int(members)
    if m < 1:
        raise ConfigError(f"members must be ≥ 1, got {m}")
    stats = InteractionStats(route=route, agents=big_n)
    if big_n == 0 or (config.edges == "hyper" and config.h_max == 1):
        stats.isolated = big_n
        return stats
    if config.edges == "hyper":
        full, rest = divmod(big_n, m)
        hist = {m: full} if full else {}
        if rest:
            hist[rest] = hist.get(rest, 0) + 1
        if cells is not None and not 1 <= int(cells) <= big_n:
            raise ConfigError(f"cells must be in [1, num_agents={big_n}], got {cells!r}")
        anchors = sum(hist.values()) if cells is None else int(cells)
        active = big_n - hist.get(1, 0)
        stats.checked = [(big_n - anchors) * config.memberships] * rounds
        if config.memberships > 1:
            hist = {size: count * config.memberships for size, count in hist.items()}
            stats.stepped = [active] * rounds
    else:
        hist = {config.h_max: big_n} if config.h_max > 1 else {1: big_n}
        active = big_n if config.h_max > 1 else 0
        stats.checked = [0] * rounds
    stats.sizes = [dict(hist) for _ in range(rounds)]
    stats.retraction = resolve_retraction(config.retraction, big_n, k, threads=threads)
    if stats.retraction == "polar" and active:
        stats.polar_degrees = {int(polar_degree): active * rounds}
    return stats


def euclidean_costs(config, stats: InteractionStats) -> dict[str, Cost]:
    """The Euclidean ablation's FLOPs of the forward ``stats`` describes: the embedding, the
    unit-RMS normalisation (4 per element, after the embedding and every round), per round
    A_t X_j, the hyperedge means and the update X + η(M_e − X), and the read-out."""
    n, dim = config.n, config.dim
    k = config.routes[stats.route][1]
    rows = stats.agents
    costs: dict[str, Cost] = {}
    if rows == 0:
        return costs
    costs["embed"] = Cost(matmul=2 * dim * n * k, elementwise=n * k) * rows
    costs["norm"] = Cost(elementwise=4 * n * k * rows * (len(stats.sizes) + 1))
    for key in ("phi", "mean", "update"):
        costs[key] = Cost()
    for sizes in stats.sizes:
        costs["phi"] += Cost(matmul=2 * n * n * k) * rows
        costs["mean"] += Cost(elementwise=n * k * (rows + sum(sizes.values())))
        costs["update"] += Cost(elementwise=3 * n * k) * rows
    costs["readout"] = Cost(matmul=2 * n * k * dim, elementwise=n * k + dim) * rows
    return costs


def euclidean_flops(config, num_agents: int, route: int, members: int | None = None) -> dict[str, int]:
    """Analytic FLOPs of the Euclidean ablation (all hyperedges with ``members`` members,
    default h_max, one last hyperedge the remainder)."""
    if not 0 <= route < len(config.routes):
        raise ConfigError(f"route must be in [0, {len(config.routes)}), got {route!r}")
    rounds = config.routes[route][0]
    big_n = int(num_agents)
    m = config.h_max if members is None else int(members)
    edges = -(-big_n // m)
    stats = InteractionStats(route=route, agents=big_n, sizes=[{m: edges}] * rounds)  # only the count matters
    return flop_totals(euclidean_costs(config, stats))


class ExecutedFlops(TorchDispatchMode):
    """Opt-in count of the FLOPs a block of code executes (nothing in the models' code paths
    tallies anything): ``matmul`` from torch's ``FlopCounterMode`` (mm, bmm, addmm, baddbmm,
    convolutions, attention kernels it knows), ``lapack`` op by op from the shapes of the
    Cholesky, triangular-solve and QR calls, with the per-call formulas above.

        with executed_flops() as ran:
            net(features, positions, mask, route)
        ran.matmul, ran.lapack
    """

    def __init__(self):
        super().__init__()
        self.lapack = 0
        self.calls: dict[str, int] = {}
        self._matmuls = FlopCounterMode(display=False)

    @property
    def matmul(self) -> int:
        return self._matmuls.get_total_flops()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        aten = torch.ops.aten
        packet = func.overloadpacket
        if packet is aten.linalg_cholesky_ex:
            a = args[0]
            k = a.shape[-1]
            self.lapack += (a.numel() // (k * k) if k else 0) * cholesky_flops(k)
        elif packet is aten.linalg_solve_triangular:
            a, b = args[0], args[1]
            k = a.shape[-1]
            self.lapack += triangular_solve_flops(b.numel() // k if k else 0, k)
        elif packet is aten.linalg_qr:
            a = args[0]
            n, k = a.shape[-2], a.shape[-1]
            self.lapack += (a.numel() // (n * k) if n * k else 0) * householder_qr_flops(n, k)
        if packet in (aten.linalg_cholesky_ex, aten.linalg_solve_triangular, aten.linalg_qr):
            self.calls[packet.__name__] = self.calls.get(packet.__name__, 0) + 1
        return func(*args, **kwargs)


@contextlib.contextmanager
def executed_flops():
    """``ExecutedFlops`` over the block (see there)."""
    counter = ExecutedFlops()
    with counter._matmuls, counter:
        yield counter


# ---------------------------------------------------------------------------------------
# The episodic memory (paper §3.4, Eq. 4)


def fourier_flops(values: int, bands: int) -> int:
    """``memory.fourier_features`` of ``values`` numbers: a scale and, per band, a multiply
    and sin and cos (4 each, as a sigmoid)."""
    return values * (1 + bands * (1 + 2 * SIGMOID))


def memory_flops(memory_config, num_agents: int, buffer_tokens: int | None = None) -> StageFlops:
    """One frame of ``EpisodicMemory`` (``memory_config`` a ``MemoryConfig``) on ``num_agents``
    tokens with ``buffer_tokens`` valid entries in the STM ring buffer (default: full, T·K,
    the steady state): the STM cross-attention (the buffer's positions re-expressed in the
    current ego frame, the queries', keys' and values' projections with their position and
    age encodings, QKᵀ and A·V, the output projection), the LTM read M(q) and its output map,
    the surprise (M(k) against v), the Eq. 4 gate, and the LTM write: the closed-form gradient
    of the associative loss on the first ``tokens_per_frame`` tokens and the momentum and
    forgetting update of the memory MLP's weights. ``dense`` is what ``FlopCounterMode``
    counts (exact; attention kernels it does not know aside); norms and softmax as the
    attention baseline counts them (``ehope.model.attention``)."""
    c = memory_config
    L, C, H = int(num_agents), c.dim, c.heads
    slots = c.horizon * c.tokens_per_frame
    M = slots if buffer_tokens is None else int(buffer_tokens)
    if not 0 <= M <= slots:
        raise ConfigError(f"buffer_tokens must be in [0, {slots}] (horizon × tokens_per_frame), got {buffer_tokens!r}")
    D, Hd = c.ltm_key_dim, c.ltm_hidden
    pos_in, age_in = 2 * 2 * 6, 2 * 6  # ShortTermMemory's 6 position and 6 age bands
    written = min(L, c.tokens_per_frame)
    out = StageFlops()
    # STM cross-attention: keys | values of an entry = its token's term (projected once, at
    # push) + its slot's age term (one row per slot) + its position term re-encoded in the
    # current ego frame (the position embedding folded into the key/value map, a 2C×C×24 product).
    if L and M:
        out.dense += linear_flops(M, 2, 2)  # the valid entries' positions to the current ego frame
        out.other += 3 * c.horizon  # the slots' ages
        out.dense += linear_flops(c.horizon, age_in, C) + linear_flops(c.horizon, C, 2 * C)  # age terms
        out.dense += 2 * (2 * C) * C * pos_in + linear_flops(M, pos_in, 2 * C)  # position terms
        out.dense += linear_flops(L, pos_in, C) + linear_flops(L, C, C)  # q
        out.dense += 2 * 2 * L * M * C  # QKᵀ and A·V over all heads
        out.dense += linear_flops(L, C, C)  # output projection
        out.other += (LAYERNORM_FLOPS * C + fourier_flops(2, 6) + C) * L  # norm, position code, add
        out.other += fourier_flops(1, 6) * c.horizon + (fourier_flops(2, 6) + 2 * C) * M
        out.other += (SOFTMAX_FLOPS + 1) * H * L * M + C * L  # softmax with the 1/√d scale, residual
    # LTM read M(q) = W2 silu(W1 q) / √hidden and its output map, the residual.
    mlp = linear_flops(L, D, Hd) + linear_flops(L, Hd, D)
    silu = (SIGMOID + 2) * Hd * L  # σ, multiply, 1/√hidden
    out.dense += linear_flops(L, C, D) + mlp + linear_flops(L, D, C)
    out.other += 3 * D * L + silu + C * L  # normalise q, silu, residual
    # Keys and values, and the surprise ‖M(k) − v‖² / ‖v‖² before the write.
    out.dense += 2 * linear_flops(L, C, D) + mlp
    out.other += 3 * D * L + silu + 5 * D * L + 2 * L
    out.other += (3 + SIGMOID) * L  # Eq. 4: g = σ(w_s s + w_r r + b)
    if written:
        # ∇ of ½ Σ g‖M(k) − v‖² / Σ g: forward (2 GEMMs), W2's gradient, back to W1 (2 GEMMs).
        weights = 2 * D * Hd
        out.dense += 5 * linear_flops(written, D, Hd)
        out.other += (SIGMOID + 2 + 6) * Hd * written + 3 * D * written + written  # σ, silu, silu', err, weights
        out.other += 7 * weights  # S = ηS − θ∇, W = (1 − α)W + S
        out.dense += linear_flops(written, 2, 2)  # the pushed tokens' positions to the global frame
        out.dense += linear_flops(written, C, 2 * C)  # their term of the keys and values, stored with them
        out.other += 2 * written + LAYERNORM_FLOPS * C * written
    return out


# ---------------------------------------------------------------------------------------
# The whole detector


def interaction_flops(module, num_agents: int, route: int, threads: int | None = None) -> StageFlops:
    """The interaction module's own analytic count (its ``flops`` method). ``threads`` is
    passed to a GHN, whose "auto" retraction (and so its count) depends on it."""
    if module is None or not hasattr(module, "flops"):
        return StageFlops()
    extra = {"threads": threads} if "threads" in inspect.signature(module.flops).parameters else {}
    counts = dict(module.flops(num_agents, route, **extra))
    total = int(counts.get("total", sum(int(v) for v in counts.values())))
    # The module's count covers work FlopCounterMode partly misses (QR, fused attention), so all of it is "other".
    return StageFlops(dense=0, other=total)


def count_flops(config: EHopeConfig, route: int, num_points: int, num_pillars: int, num_agents: int | None = None,
                interaction=None, threads: int | None = None, memory=None,
                buffer_tokens: int | None = None) -> FlopReport:
    """Per-frame FLOPs of ``route`` for a frame with ``num_points`` points in ``num_pillars``
    pillars; with ``memory`` (a ``MemoryConfig``) also the episodic memory's, a "memory"
    stage after the interaction (``memory_flops``; ``buffer_tokens`` valid STM entries,
    default a full buffer). A baseline ``config.detector`` is counted by its own stages
    (``pointpillars_flops``, ``sparsedrive_flops`` with a full instance bank: one static path,
    so ``route`` must be 2)."""
    if not 0 <= route < NUM_ROUTES:
        raise ValueError(f"route must be 0, 1 or 2, got {route}")
    if config.detector != "ehope":
        if route != DEEP:
            raise ValueError(f"the {config.detector} detector runs only the deep path (route {DEEP}), got {route}")
        config = config.resolved()
        if config.detector == "pointpillars":
            return pointpillars_flops(config, num_points, num_pillars)
        return sparsedrive_flops(config, None, num_points, num_pillars)
    num_agents = config.agents.num_agents if num_agents is None else int(num_agents)
    report = FlopReport(route, int(num_points), int(num_pillars), num_agents)
    pfn, scatter = pillar_flops(config, num_points, num_pillars)
    report.stages["pillars.pfn"] = pfn
    report.stages["pillars.scatter"] = scatter
    report.stages.update(backbone_flops(config, route))
    report.stages["head"] = head_flops(config)
    report.stages["agents"] = agent_flops(config, num_agents)
    report.stages["interaction"] = interaction_flops(interaction, num_agents, route, threads)
    # Recall (ehope.model.recall) adds up to ``memory.recall`` slots after the interaction.
    recall = 0 if memory is None else int(getattr(memory, "recall", 0))
    slots = num_agents + recall
    if memory is not None:
        if recall:
            report.stages["memory.recall"] = recall_flops(memory, num_agents)
        report.stages["memory"] = memory_flops(memory, slots, buffer_tokens)
    report.stages["box_head"] = box_head_flops(config, slots)
    report.stages["decode"] = decode_flops(config, slots)
    return report


def recall_flops(memory_config, num_agents: int) -> StageFlops:
    """Proposing ``recall`` slots from a full bank (``tokens_per_frame`` kept objects): moving
    and re-expressing the kept centres, their distances to the fresh agents, the age encoding
    of the recalled ones and its linear map to the token width."""
    c = memory_config
    kept, slots = c.tokens_per_frame, c.recall
    move = kept * (2 * 2 + 2 * 2 * 2)  # p + v dt, then R^T (p − t)
    distances = kept * num_agents * 3 * 2
    age = slots * 4 * 2 * 2  # 4 bands, sin and cos
    embed = 2 * slots * (2 * 4) * c.dim
    return StageFlops(dense=embed, other=move + distances + age)


def model_flops(model, frame, route: int | None = None) -> FlopReport:
    """FLOPs of ``model`` (an ``EnhancedHOPE`` or a baseline) on one real frame: its own point and pillar
    counts, and its episodic memory's (a full buffer) when one is attached."""
    points = torch.as_tensor(np.asarray(frame.points, np.float32), device=model.device)
    with torch.no_grad():
        pillars = model.pillars.encode([points])
    if route is None:
        route = int(model.route_of([frame]).index[0])
    memory = None if model.memory is None else model.memory.config
    return count_flops(model.config, route, pillars.num_points, len(pillars.counts), interaction=model.interaction,
                       memory=memory)


def format_table(reports: list[FlopReport]) -> str:
    """Rows: stages; columns: routes; GFLOPs with 4 decimals; last rows total and saving vs deep."""
    names = list(reports[0].stages)
    header = f"{'stage':<20}" + "".join(f"{ROUTE_NAMES[r.route]:>12}" for r in reports)
    lines = [header, "-" * len(header)]
    for n in names:
        lines.append(f"{n:<20}" + "".join(f"{r.stages[n].total / 1e9:>12.4f}" for r in reports))
    lines.append("-" * len(header))
    lines.append(f"{'total GFLOPs':<20}" + "".join(f"{r.gflops:>12.4f}" for r in reports))
    deep = reports[-1].total
    lines.append(f"{'vs deep':<20}" + "".join(f"{100 * (r.total / deep - 1):>11.1f}%" for r in reports))
    return "\n".join(lines)
