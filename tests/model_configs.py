"""A small EnhancedHOPE config shared by the detector tests: ±12.8 m, thin layers, 16 agents."""
from ehope.model.config import (AgentConfig, BackboneConfig, EHopeConfig, HeadConfig, InteractionConfig, PillarConfig,
                                RoutingConfig)


def small_config(kind: str = "none", mode: str = "static_deep") -> EHopeConfig:
    return EHopeConfig(
        name="test",
        pillars=PillarConfig(point_range=[-12.8, -12.8, -3.0, 12.8, 12.8, 3.0], pillar_size=[0.4, 0.4], channels=16),
        backbone=BackboneConfig(channels=[16, 32, 32], strides=[2, 2, 1], blocks=[[1, 1, 0], [1, 1, 1], [2, 2, 1]],
                                neck_channels=16, out_stride=2),
        head=HeadConfig(channels=16, max_objects=16),
        agents=AgentConfig(num_agents=16, dim=32, hidden=32),
        interaction=InteractionConfig(kind=kind, options={"n": 32} if kind in ("ghn", "euclidean", "pairwise") else {}),
        routing=RoutingConfig(mode=mode),
    ).validate()
