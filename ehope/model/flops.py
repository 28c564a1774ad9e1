"""Analytic FLOPs per frame, per route and per stage (DESIGN.md §7).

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
class). The interaction module reports its own counts (attention matmuls, QR, scatter)
through ``module.flops(num_agents, route)``.

Not counted: the LID monitor (a KD-tree search; its cost is reported as latency) and
Python/data movement.

``ehope flops --config configs/ehope_tiny.yaml`` prints the table (``run`` below).
"""
from __future__ import annotations

import argparse
import inspect
from dataclasses import dataclass, field

from ehope.model.config import NUM_ROUTES, EHopeConfig, load_config
from ehope.model.head import CODE_SIZE
from ehope.model.pillars import POINT_FEATURES

ROUTE_NAMES = ("shallow", "medium", "deep")
NORM, RELU, SIGMOID = 8, 1, 4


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
    dense = conv_flops(cin, ch, 3, ny, nx)
    dense += 2 * conv_flops(ch, ch, 3, ny, nx) + conv_flops(ch, k, 1, ny, nx) + conv_flops(ch, CODE_SIZE, 1, ny, nx)
    other = ch * hw * (NORM + RELU) + 2 * ch * hw * RELU
    return StageFlops(dense, other)


def agent_flops(config: EHopeConfig, num_agents: int) -> StageFlops:
    nx, ny = config.head_grid
    hw, k = nx * ny, config.head.num_classes
    d = config.agents.dim
    fin = config.backbone.neck_channels * len(config.backbone.channels) + CODE_SIZE + k
    dense = linear_flops(num_agents, fin, d) + linear_flops(num_agents, d, d)
    # peaks: sigmoid (twice: peak finding, token scores) + class max + 3x3 max-pool; top-k ~ one pass
    other = 2 * k * hw * SIGMOID + k * hw + 9 * hw + hw
    other += num_agents * d * (RELU + NORM) + num_agents * 20  # token MLP extras + code decoding
    return StageFlops(dense, other)


def box_head_flops(config: EHopeConfig, num_agents: int) -> StageFlops:
    d, h, k = config.agents.dim, config.agents.hidden, config.head.num_classes
    dense = linear_flops(num_agents, 2 * d, h) + linear_flops(num_agents, h, h) + linear_flops(num_agents, h, CODE_SIZE + k)
    other = num_agents * (2 * h * RELU + CODE_SIZE + k * SIGMOID + 20)
    return StageFlops(dense, other)


def decode_flops(config: EHopeConfig, num_agents: int) -> StageFlops:
    k = config.head.num_classes
    return StageFlops(other=num_agents * k * (SIGMOID + 1) + 4 * num_agents * num_agents)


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
                interaction=None, threads: int | None = None) -> FlopReport:
    """Per-frame FLOPs of ``route`` for a frame with ``num_points`` points in ``num_pillars`` pillars."""
    if not 0 <= route < NUM_ROUTES:
        raise ValueError(f"route must be 0, 1 or 2, got {route}")
    num_agents = config.agents.num_agents if num_agents is None else int(num_agents)
    report = FlopReport(route, int(num_points), int(num_pillars), num_agents)
    pfn, scatter = pillar_flops(config, num_points, num_pillars)
    report.stages["pillars.pfn"] = pfn
    report.stages["pillars.scatter"] = scatter
    report.stages.update(backbone_flops(config, route))
    report.stages["head"] = head_flops(config)
    report.stages["agents"] = agent_flops(config, num_agents)
    report.stages["interaction"] = interaction_flops(interaction, num_agents, route, threads)
    report.stages["box_head"] = box_head_flops(config, num_agents)
    report.stages["decode"] = decode_flops(config, num_agents)
    return report


def model_flops(model, frame, route: int | None = None) -> FlopReport:
    """FLOPs of ``model`` (an ``EnhancedHOPE``) on one real frame: its own point and pillar counts."""
    import numpy as np
    import torch

    points = torch.as_tensor(np.asarray(frame.points, np.float32), device=model.device)
    with torch.no_grad():
        pillars = model.pillars.encode([points])
    if route is None:
        route = int(model.route_of([frame]).index[0])
    return count_flops(model.config, route, pillars.num_points, len(pillars.counts), interaction=model.interaction)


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


# ---------------------------------------------------------------- ehope flops
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="model config YAML, e.g. configs/ehope_tiny.yaml")
    parser.add_argument("--agents", type=int, default=None, help="number of agents L (default: the config's num_agents)")
    parser.add_argument("--points", type=int, default=34_000,
                        help="LiDAR points per frame inside the range (default 34000, a nuScenes key sweep)")
    parser.add_argument("--pillars", type=int, default=None,
                        help="non-empty pillars per frame (default: points / 3, capped at the grid size)")
    parser.add_argument("--interaction", default=None,
                        help="override the config's interaction kind (ghn, transformer, euclidean, pairwise, none)")
    parser.add_argument("--threads", type=int, default=1,
                        help="CPU threads the count assumes (default 1): the GHN's default retraction "
                             "'auto' takes the polar one, which counts more FLOPs, for >= 1024 agents on "
                             "a k >= 32 route with >= 2 threads; the table says which one was counted")


def run(args) -> int:
    from ehope.errors import ConfigError
    from ehope.model.detector import build_interaction

    config = load_config(args.config)
    if args.interaction is not None:
        config.interaction.kind = args.interaction
        config.validate(args.config)
    if args.points < 0 or (args.agents is not None and args.agents < 1) or (args.pillars is not None and args.pillars < 0):
        raise ConfigError("--points and --pillars must be >= 0 and --agents >= 1")
    if args.threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {args.threads}")
    nx, ny = config.pillars.grid_size
    pillars = min(args.points // 3, nx * ny) if args.pillars is None else min(args.pillars, nx * ny)
    interaction = build_interaction(config)
    reports = [count_flops(config, r, args.points, pillars, args.agents, interaction, args.threads)
               for r in range(NUM_ROUTES)]
    print(f"{config.name}: {nx}x{ny} pillars, {args.points} points in {pillars} pillars, "
          f"L = {reports[0].num_agents} agents, interaction {config.interaction.kind}")
    print(format_table(reports))
    retraction = _retractions(interaction, reports[0].num_agents, args.threads)
    if retraction:
        print(f"GHN retraction counted ({args.threads} thread{'s' if args.threads > 1 else ''}): {retraction}")
    return 0


def _retractions(interaction, num_agents: int, threads: int) -> str:
    """Which retraction a GHN's count assumed per route ("" for other interactions)."""
    from ehope.model.ghn import GrassmannHypergraphNet, resolve_retraction

    if not isinstance(interaction, GrassmannHypergraphNet):
        return ""
    c = interaction.config
    return ", ".join(f"{ROUTE_NAMES[r]} {resolve_retraction(c.retraction, num_agents, k, threads=threads)}"
                     for r, (_, k) in enumerate(c.routes))
