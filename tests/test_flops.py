"""Analytic FLOPs: hand-computed values and torch's FlopCounterMode on the conv/linear parts."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from ehope.cli import main
from ehope.errors import ConfigError
from ehope.model.config import (AgentConfig, BackboneConfig, EHopeConfig, HeadConfig, InteractionConfig, PillarConfig,
                                RoutingConfig)
from ehope.model.detector import EnhancedHOPE
from ehope.model.flops import count_flops, format_table, model_flops
from ehope.structures import Frame


def micro_config() -> EHopeConfig:
    # 8 x 8 pillars of 1 m; stages: 8 ch stride 2 (4x4), 16 ch stride 2 (2x2); head at stride 2 (4x4).
    return EHopeConfig(
        pillars=PillarConfig(point_range=[-4, -4, -2, 4, 4, 2], pillar_size=[1.0, 1.0], channels=8),
        backbone=BackboneConfig(channels=[8, 16], strides=[2, 2], blocks=[[0, 1], [1, 1], [1, 2]],
                                neck_channels=8, out_stride=2),
        head=HeadConfig(channels=8, max_objects=4),
        agents=AgentConfig(num_agents=4, dim=8, hidden=16),
        interaction=InteractionConfig(kind="none"),
        routing=RoutingConfig(mode="static_deep"),
    ).validate()


def counted(fn) -> int:
    with FlopCounterMode(display=False) as mode:
        fn()
    return mode.get_total_flops()


def test_hand_computed_micro_config():
    cfg = micro_config()
    r = count_flops(cfg, route=2, num_points=100, num_pillars=20, num_agents=4)
    s = r.stages
    assert s["pillars.pfn"].dense == 2 * 100 * 10 * 8
    # stage 1 (4x4, 8 ch): strided conv 8->8 + 1 block; stage 2 (2x2, 16 ch): conv 8->16 + 2 blocks
    assert s["backbone.stage1"].dense == 2 * 8 * 8 * 9 * 16 * 2
    assert s["backbone.stage2"].dense == 2 * 8 * 16 * 9 * 4 + 2 * 2 * 16 * 16 * 9 * 4
    # neck: stage 1 is at the head stride (1x1 conv 8->8 on 4x4); stage 2 is upsampled x2 (per input cell)
    assert s["backbone.neck"].dense == 2 * 8 * 8 * 16 + 2 * 16 * 8 * 4 * 4
    # head on 4x4 from 16 channels: shared 3x3 16->8, the heatmap branch's 3x3 8->8 and 1x1 to 10
    # classes on every cell; the regression branch (3x3 8->8, 1x1 to 10 codes) at the 4 agents only
    assert s["head"].dense == 2 * 16 * 8 * 9 * 16 + 2 * 8 * 8 * 9 * 16 + 2 * 8 * 10 * 16
    assert s["agents"].dense == 2 * 4 * (16 + 10 + 10) * 8 + 2 * 4 * 8 * 8 + 2 * 4 * 8 * 9 * 8 + 2 * 4 * 8 * 10
    assert s["box_head"].dense == 2 * 4 * 16 * 16 + 2 * 4 * 16 * 16 + 2 * 4 * 16 * 20
    assert s["pillars.scatter"].other == 20 * 8 and s["interaction"].total == 0
    assert s["decode"].other == 4 * 10 * 5 + 4 * 16
    # What FlopCounterMode misses, by hand (LayerNorm 8, ReLU 1, sigmoid 4 per element):
    # PFN: 5 offsets + the mean's index_add (3) per point, the means' division (3 per pillar),
    # per point channel norm + ReLU + the scatter_reduce max-pool (1).
    assert s["pillars.pfn"].other == 100 * (5 + 3) + 20 * 3 + 100 * 8 * (8 + 1 + 1) == 8860
    # norm + ReLU after the strided conv and after each block: stage 1 (1 block, 8 ch, 4x4),
    # stage 2 (2 blocks, 16 ch, 2x2); the neck's two 8-channel 4x4 outputs.
    assert s["backbone.stage1"].other == 2 * 8 * 16 * 9 == 2304
    assert s["backbone.stage2"].other == 3 * 16 * 4 * 9 == 1728
    assert s["backbone.neck"].other == 2 * 8 * 16 * 9 == 2304
    # head: the shared conv's norm + ReLU, the heatmap branch's ReLU (8 ch on 4x4).
    assert s["head"].other == 8 * 16 * 9 + 8 * 16 == 1280
    # agents: sigmoid of the 10 heatmaps twice, class max, 3x3 max-pool, top-k pass (16 cells);
    # per agent the token MLP's ReLU + norm (8 wide), 20 for decoding its code and the regression
    # branch's ReLU (8 wide).
    assert s["agents"].other == 2 * 10 * 16 * 4 + 10 * 16 + 9 * 16 + 16 + 4 * 8 * 9 + 4 * 20 + 4 * 8 == 2000
    # box head: two ReLUs of 16, the 10-code add, 10 class sigmoids and 20 decoding per agent.
    assert s["box_head"].other == 4 * (2 * 16 + 10 + 10 * 4 + 20) == 408
    shallow = count_flops(cfg, 0, 100, 20, 4)
    assert shallow.stages["backbone.stage1"].dense == 2 * 8 * 8 * 9 * 16
    assert shallow.total < count_flops(cfg, 1, 100, 20, 4).total < r.total


@pytest.mark.parametrize("route", [0, 1, 2])
def test_dense_counts_match_flop_counter(route):
    torch.manual_seed(0)
    cfg = micro_config()
    cfg.backbone.blocks = [[1, 1], [2, 2], [3, 3]]
    model = EnhancedHOPE(cfg)
    rng = np.random.default_rng(route)
    pts = torch.from_numpy(np.concatenate([rng.uniform(-3.9, 3.9, (300, 3)), rng.uniform(0, 1, (300, 2))], 1)).float()
    with torch.no_grad():
        pillars = model.pillars.encode([pts])
        report = count_flops(cfg, route, pillars.num_points, len(pillars.counts), cfg.agents.num_agents)
        s = report.stages
        assert counted(lambda: model.pillars.encode([pts])) == s["pillars.pfn"].dense
        bev = model.pillars.scatter(pillars, 1)
        backbone = sum(v.dense for k, v in s.items() if k.startswith("backbone"))
        assert counted(lambda: model.backbone(bev, route)) == backbone
        feat = model.backbone(bev, route)
        assert counted(lambda: model.head(feat)) == s["head"].dense
        head = model.head(feat)
        assert counted(lambda: model.agent_encoder(feat, head)) == s["agents"].dense
        agents = model.agent_encoder(feat, head)
        assert counted(lambda: model.box_head(agents.features, agents)) == s["box_head"].dense


@pytest.mark.parametrize("kind", ["ghn", "transformer", "euclidean", "pairwise"])
def test_interaction_counts_come_from_the_module(kind):
    """The detector's interaction stage is the module's own analytic count (hand-checked per
    module in tests/test_interaction.py, fused attention and QR included)."""
    cfg = micro_config()
    cfg.interaction.kind = kind
    cfg.interaction.options = {"n": 32} if kind != "transformer" else {"heads": 2}
    model = EnhancedHOPE(cfg)
    for route in range(3):
        r = count_flops(cfg, route, 100, 20, 4, interaction=model.interaction)
        assert r.stages["interaction"].total == model.interaction.flops(4, route)["total"] > 0
    if kind == "transformer":
        # 4 agents, C = 8, 2 heads, depth 6 on the deep route: QKᵀ and A·V, 2·L²·C each per block.
        assert model.interaction.flops(4, 2)["attention"] == 6 * (2 * 16 * 8 + 2 * 16 * 8)


def test_model_flops_uses_the_frames_own_counts():
    cfg = micro_config()
    model = EnhancedHOPE(cfg)
    pts = np.array([[0.5, 0.5, 0, 0, 0], [0.6, 0.5, 0, 0, 0], [2.5, 2.5, 0, 0, 0], [9, 9, 0, 0, 0]], np.float32)
    frame = Frame(points=pts, timestamp=0, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4))
    r = model_flops(model, frame)
    assert (r.num_points, r.num_pillars, r.route) == (3, 2, 2)


def test_flops_command_prints_every_route(capsys):
    assert main(["flops", "--config", "ehope_tiny", "--agents", "64", "--interaction", "none"]) == 0
    out = capsys.readouterr().out
    assert "shallow" in out and "medium" in out and "deep" in out and "total GFLOPs" in out
    assert "L = 64 agents" in out
    assert main(["flops", "--config", "ehope_tiny", "--agents", "0"]) == 2


def test_flops_command_counts_the_retraction_of_its_thread_count(capsys):
    """The GHN's "auto" retraction depends on the thread count; ``--threads`` fixes it (default
    1, so the table is the same on every machine) and the command says what it counted."""
    args = ["flops", "--config", "ehope_tiny", "--agents", "2048"]
    totals = {}
    for threads in (1, 2):
        assert main(args + ["--threads", str(threads)]) == 0
        out = capsys.readouterr().out
        expected = "deep cholesky" if threads == 1 else "deep polar"
        assert f"GHN retraction counted ({threads} thread" in out and expected in out
        totals[threads] = next(line for line in out.splitlines() if line.startswith("total GFLOPs"))
    assert totals[1] != totals[2]
    assert main(args) == 0 and capsys.readouterr().out.splitlines()[-3] == totals[1]
    assert main(args + ["--threads", "0"]) == 2


def small_memory_config(**options):
    from ehope.model.memory import MemoryConfig

    return MemoryConfig(**{"dim": 16, "heads": 2, "horizon": 3, "tokens_per_frame": 4, "ltm_key_dim": 8,
                           "ltm_hidden": 12, **options})


def test_memory_dense_count_matches_flop_counter():
    """One frame of the episodic memory as its buffer fills (0, 4, 8, 12 valid entries of 3 × 4),
    with fewer agents than the per-frame cap and with none: the matmuls FlopCounterMode sees equal ``memory_flops``'s dense
    count (the cross-attention's QKᵀ and A·V too, unless this torch's CPU attention kernel is
    one FlopCounterMode has no formula for)."""
    from ehope.model.flops import memory_flops
    from ehope.model.memory import EpisodicMemory

    config = small_memory_config()
    torch.manual_seed(0)
    memory = EpisodicMemory(config)
    g = torch.Generator().manual_seed(1)
    pose = torch.eye(4)
    seen = []
    for frame, agents in enumerate((6, 6, 6, 6, 3, 0, 5)):
        valid = int(memory.stm.buf_valid.sum())
        seen.append(valid)
        tokens, positions = torch.randn(agents, 16, generator=g), torch.rand(agents, 2, generator=g) * 20.0
        with torch.no_grad():
            ran = counted(lambda: memory(tokens, positions, pose, timestamp=0.1 * frame, noise=-1.0))
        expected = memory_flops(config, agents, buffer_tokens=valid)
        attention = 4 * agents * valid * config.dim
        assert ran in (expected.dense, expected.dense - attention), (frame, agents, valid)
        # Nothing but the (empty) push runs for a frame without agents: its count is zero.
        assert (expected.other > 0) == (agents > 0) and (valid == 0 or agents == 0 or attention > 0)
    assert seen == [0, 4, 8, 12, 12, 11, 7]  # filling, full, then frames of fewer agents
    assert memory_flops(config, 6) == memory_flops(config, 6, buffer_tokens=12)  # default: a full buffer
    with pytest.raises(ConfigError, match="buffer_tokens"):
        memory_flops(config, 6, buffer_tokens=13)


def test_memory_flops_grow_with_agents_and_buffer():
    from ehope.model.flops import memory_flops

    config = small_memory_config()
    empty, full = memory_flops(config, 6, buffer_tokens=0), memory_flops(config, 6)
    assert full.total > empty.total  # the STM read attends to the buffer
    # The write is capped at tokens_per_frame tokens; reading grows with every agent.
    assert memory_flops(config, 40).total > memory_flops(config, 20).total > full.total


def test_count_flops_adds_the_memory_stage():
    """With a memory (its config), the per-frame count has a "memory" stage between the
    interaction and the box head; ``model_flops`` adds it when the model has one attached."""
    from ehope.model.flops import memory_flops
    from ehope.model.memory import EpisodicMemory

    cfg = micro_config()
    memory = small_memory_config(dim=cfg.agents.dim, heads=2)
    plain = count_flops(cfg, 2, 100, 20, 4)
    with_memory = count_flops(cfg, 2, 100, 20, 4, memory=memory)
    assert "memory" not in plain.stages
    stages = list(with_memory.stages)
    assert stages.index("interaction") + 1 == stages.index("memory") == stages.index("box_head") - 1
    assert with_memory.stages["memory"] == memory_flops(memory, 4)
    assert with_memory.total == plain.total + memory_flops(memory, 4).total
    assert count_flops(cfg, 2, 100, 20, 4, memory=memory, buffer_tokens=0).total < with_memory.total
    model = EnhancedHOPE(cfg)
    pts = np.array([[0.5, 0.5, 0, 0, 0], [0.6, 0.5, 0, 0, 0], [2.5, 2.5, 0, 0, 0]], np.float32)
    frame = Frame(points=pts, timestamp=0, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4))
    without = model_flops(model, frame)
    model.memory = EpisodicMemory(memory)
    attached = model_flops(model, frame)
    assert "memory" not in without.stages and attached.stages["memory"] == memory_flops(memory, cfg.agents.num_agents)
    assert "memory" in format_table([attached])
