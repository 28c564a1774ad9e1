"""Paired A/B of ``model.predict`` on the same frames: per-stage medians and the decoded boxes.

The shared part of the inference A/B benchmarks (``bev_layout``, ``head_sparse``): each "way" is
a model of its own (its own memory) and an optional patch active while it predicts; the ways
run on each frame in turn, so slow and quiet spells of a shared CPU fall on both.
"""
from __future__ import annotations

import argparse
import contextlib
import sys

import numpy as np
import torch

from ehope.engine.machine import cpu_description
from ehope.io import atomic_write_json

STAGES = ("pillars", "backbone", "head", "agents", "interaction", "memory", "decode", "total")


def same_boxes(a, b) -> bool:
    return (len(a) == len(b) and np.array_equal(a.label, b.label)
            and np.allclose(a.center, b.center, atol=1e-4))


@torch.no_grad()
def time_ways(models: dict, patches: dict, frames, route: int, warmup: int) -> dict:
    """``models``: way → model; ``patches``: way → a context manager factory (absent: none).
    The first way is the reference the others' boxes are compared with."""
    times = {way: {} for way in models}
    boxes = {way: [] for way in models}
    for model in models.values():
        model.reset()
    for i, frame in enumerate(frames):
        for way, model in models.items():
            with patches.get(way, contextlib.nullcontext)():
                det = model.predict([frame], route=route)[0]
            boxes[way].append(det.boxes)
            if i >= warmup:
                for k in STAGES:
                    if k in det.timings:  # "memory" only on a model with one
                        times[way].setdefault(k, []).append(1e3 * det.timings[k])
    medians = {way: {k: float(np.median(v)) for k, v in t.items()} for way, t in times.items()}
    ref, *others = models
    out = {"median_ms": medians}
    for way in others:
        pairs = list(zip(boxes[ref], boxes[way]))
        out[way] = {"frames_with_same_boxes": sum(same_boxes(a, b) for a, b in pairs), "frames": len(pairs),
                    "max_score_diff": max((float(np.abs(a.score - b.score).max()) for a, b in pairs
                                           if len(a) == len(b) and len(a)), default=0.0)}
    return out


def main(argv, module: str, doc: str, ways: tuple[str, str], patch, shown: tuple[str, ...]) -> int:
    """The command line of an A/B benchmark ``module``: ``ways`` = (the way as the code is, the
    other way, active under ``patch``); for each checkpoint, the shallow and deep routes on
    ``--frames`` consecutive frames at one thread; prints the totals and the ``shown`` stages."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("dataroot", help="a dataroot (e.g. from `ehope simulate`)")
    parser.add_argument("out", help="JSON file to write")
    parser.add_argument("--checkpoint", nargs="+", default=[None], help="weights (default: the shipped ehope_tiny)")
    parser.add_argument("--split", default="synth_train")
    parser.add_argument("--start", type=int, default=200, help="first frame (default: 200)")
    parser.add_argument("--frames", type=int, default=18, help="consecutive frames (default: 18)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames first (default: 3)")
    args = parser.parse_args(argv)
    from ehope.data import NuScenesFrames
    from ehope.engine.inference import data_sweeps, load_model

    torch.set_num_threads(1)
    result = {"cpu": cpu_description(), "threads": 1, "torch": torch.__version__, "dataroot": args.dataroot,
              "command": f"python -m {module} " + " ".join(argv if argv is not None else sys.argv[1:]), "rows": []}
    now, other = ways
    for ckpt in args.checkpoint:
        model, config, meta = load_model(ckpt)
        models = {now: model.eval(), other: load_model(ckpt)[0].eval()}
        sweeps = data_sweeps(meta)
        all_frames = NuScenesFrames(args.dataroot, "v1.0-ehope", split=args.split, sweeps=sweeps,
                                    with_annotations=False)
        frames = [all_frames[i] for i in range(args.start, min(len(all_frames), args.start + args.frames))]
        for route, name in ((0, "shallow"), (2, "deep")):
            ab = time_ways(models, {other: patch}, frames, route, args.warmup)
            m = ab["median_ms"]
            row = {"checkpoint": ckpt or "shipped ehope_tiny", "config": config.name, "sweeps": sweeps, "route": name,
                   "median_ms": m, "saved_ms": m[other]["total"] - m[now]["total"], **ab[other]}
            result["rows"].append(row)
            stages = ", ".join(f"{k} {m[other][k]:.1f} -> {m[now][k]:.1f}" for k in shown)
            print(f"{row['config']} {name}: {m[other]['total']:.1f} -> {m[now]['total']:.1f} ms ({stages}); same boxes "
                  f"{row['frames_with_same_boxes']}/{row['frames']}, max score diff {row['max_score_diff']:.1e}")
    atomic_write_json(args.out, result, indent=2)
    print(f"wrote {args.out}")
    return 0
