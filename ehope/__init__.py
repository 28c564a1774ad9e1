"""ehope — Enhanced HOPE: geometry-driven adaptive LiDAR perception.

    import ehope
    pipe = ehope.Pipeline.from_pretrained()             # shipped weights, CPU
    out = pipe.step(points, ego_to_global, timestamp)   # route, d̂, tracked boxes
    pipe.reset()                                        # new episode

The method, stage by stage (docs/conventions.md §1): points → LID monitor (``ehope.lid``,
TwoNN) → route (Eq. 1) → pillar encoder → BEV backbone → centre head → agents → Grassmannian
hypergraph network (Eq. 2–3, ``ehope.model``) → Titans episodic memory (Eq. 4) → boxes →
tracks and traffic rules (``ehope.track``); measured by ``ehope.metrics``.

The names below are imported on first use, so ``import ehope`` (and ``ehope --help``) stays
light; each also lives in the module named beside it.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_PUBLIC = {
    "Pipeline": "ehope.engine.pipeline",
    "PipelineOutput": "ehope.engine.pipeline",
    "load_model": "ehope.engine.inference",
    "read_points": "ehope.data.frames",
    "EnhancedHOPE": "ehope.model.detector",
    "load_config": "ehope.model.config",
    "TwoNN": "ehope.lid.twonn",
    "LIDMonitor": "ehope.lid.monitor",
    "LIDRouter": "ehope.lid.router",
    "GrassmannHypergraphNet": "ehope.model.ghn",
    "GHNConfig": "ehope.model.ghn",
    "EpisodicMemory": "ehope.model.memory",
    "MemoryConfig": "ehope.model.memory",
    "HOPETracker": "ehope.track.tracker",
    "Boxes": "ehope.structures",
    "Frame": "ehope.structures",
}
__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ehope' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
