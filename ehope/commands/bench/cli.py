"""``ehope bench NAME``: speed and memory benchmarks that print medians and ratios.

Each benchmark module defines ``add_arguments(parser)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import importlib

# (name, module, one-line purpose) — one line per working benchmark.
BENCHMARKS: list[tuple[str, str, str]] = [
    ("scaling", "ehope.commands.bench.scaling", "agent-interaction latency vs L: GHN per route vs equal-depth Transformer (Figure 3), CSV + PNG"),
    ("sim", "ehope.commands.bench.sim", "embedded-world generation: frames/s, MB per 1000 frames, projected long-tail suite time"),
    ("lid", "ehope.commands.bench.lid", "LID monitor ms per frame (xyz, pillar_rp, stem) vs scikit-dimension TwoNN"),
    ("routing", "ehope.commands.bench.routing", "adaptive LID routing vs static deep: latency and GFLOPs per scene family, interleaved per frame"),
    ("latency", "ehope.commands.bench.latency", "per-stage latency (LID, pillars, backbone, head, agents, interaction, memory, decode, tracker) per route and thread count"),
    ("onnx", "ehope.commands.bench.onnx", "onnxruntime vs eager latency per route: whole frame and the exported network part, median and p95, 1 and 2 threads"),
    ("memory", "ehope.commands.bench.memory", "episodic memory + tracker ms per frame at L = 64 / 384; RSS over a 10,000-frame stream"),
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="benchmark", metavar="NAME", title="benchmarks", required=True)
    for name, module, purpose in BENCHMARKS:
        p = sub.add_parser(name, help=purpose, description=purpose)
        p.set_defaults(_bench_module=module)
        importlib.import_module(module).add_arguments(p)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(args._bench_module).run(args) or 0)
