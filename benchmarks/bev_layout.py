"""Channels-last BEV image against a contiguous (NCHW) copy: per-frame latency and outputs.

    python -m benchmarks.bev_layout DATAROOT benchmarks/results/bev_layout.json [--checkpoint W ...]

``PillarEncoder.scatter`` writes the pillars pixel by pixel into an (B, H, W, C) canvas and hands
the backbone its (B, C, H, W) view, which is channels-last in memory; the contiguous layout
costs one copy and slower convolutions. For each checkpoint (default: the shipped weights), on
``--frames`` consecutive frames of one split (the checkpoint's sweeps stacked), at one thread,
the shallow and the deep route are timed both ways, interleaved per frame (two copies of the
model, each with its own memory; medians of ``predict``'s stage timings), and the decoded boxes compared: the same count and classes, centres within 1e-4 m,
and the largest score difference.
"""
from __future__ import annotations

import argparse
import sys
from unittest import mock

import numpy as np
import torch

from ehope.engine.machine import cpu_description
from ehope.io import atomic_write_json

STAGES = ("pillars", "backbone", "head", "agents", "interaction", "memory", "decode", "total")


def contiguous_scatter(real):
    def scatter(self, pillars, batch_size):
        return real(self, pillars, batch_size).contiguous()
    return scatter


def same_boxes(a, b) -> bool:
    return (len(a) == len(b) and np.array_equal(a.label, b.label)
            and np.allclose(a.center, b.center, atol=1e-4))


@torch.no_grad()
def time_route(models: dict, frames, route: int, warmup: int) -> dict:
    """``models``: one model per way (its own memory), run on each frame in turn."""
    from ehope.model.pillars import PillarEncoder

    times = {way: {} for way in models}
    boxes = {way: [] for way in models}
    for model in models.values():
        model.reset()
    contiguous = contiguous_scatter(PillarEncoder.scatter)
    for i, frame in enumerate(frames):
        for way, model in models.items():
            if way == "contiguous":
                with mock.patch.object(PillarEncoder, "scatter", contiguous):
                    det = model.predict([frame], route=route)[0]
            else:
                det = model.predict([frame], route=route)[0]
            boxes[way].append(det.boxes)
            if i >= warmup:
                for k in STAGES:
                    times[way].setdefault(k, []).append(1e3 * det.timings[k])
    medians = {way: {k: float(np.median(v)) for k, v in t.items()} for way, t in times.items()}
    pairs = list(zip(boxes["channels_last"], boxes["contiguous"]))
    score_diff = max((float(np.abs(a.score - b.score).max()) for a, b in pairs if len(a) == len(b) and len(a)),
                     default=0.0)
    return {"median_ms": medians, "saved_ms": medians["contiguous"]["total"] - medians["channels_last"]["total"],
            "frames_with_same_boxes": sum(same_boxes(a, b) for a, b in pairs), "frames": len(pairs),
            "max_score_diff": score_diff}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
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
              "command": "python -m benchmarks.bev_layout " + " ".join(argv or sys.argv[1:]), "rows": []}
    for ckpt in args.checkpoint:
        model, config, meta = load_model(ckpt)
        models = {"channels_last": model.eval(), "contiguous": load_model(ckpt)[0].eval()}
        sweeps = data_sweeps(meta)
        all_frames = NuScenesFrames(args.dataroot, "v1.0-ehope", split=args.split, sweeps=sweeps,
                                    with_annotations=False)
        frames = [all_frames[i] for i in range(args.start, min(len(all_frames), args.start + args.frames))]
        for route, name in ((0, "shallow"), (2, "deep")):
            row = {"checkpoint": ckpt or "shipped ehope_tiny", "config": config.name, "sweeps": sweeps, "route": name,
                   **time_route(models, frames, route, args.warmup)}
            result["rows"].append(row)
            m = row["median_ms"]
            print(f"{row['config']} {name}: {m['contiguous']['total']:.1f} -> {m['channels_last']['total']:.1f} ms "
                  f"(backbone {m['contiguous']['backbone']:.1f} -> {m['channels_last']['backbone']:.1f}); same boxes "
                  f"{row['frames_with_same_boxes']}/{row['frames']}, max score diff {row['max_score_diff']:.1e}")
    atomic_write_json(args.out, result, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
