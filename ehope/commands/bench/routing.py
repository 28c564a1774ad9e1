"""``ehope bench routing``: adaptive LID routing vs static deep, latency and GFLOPs per scene family.

The paper's claim (§4.2): adaptive routing cuts GFLOPs by ≥ 38 % and latency by ≥ 30 % on
highway frames against the static deep model. Both are measured here in **one process,
interleaved frame by frame**: two copies of the same weights, one routing by the LID
monitor (its estimate included in the time), one forced onto the deep path (which skips the
monitor, as a static model has none), each with its own episodic memory and in scene order.
Interleaving makes the ratio robust to load that changes during the run (a shared CPU).

Latency is the median ``model.predict`` wall time of one frame after ``--warmup`` frames per
scene; GFLOPs are the analytic counts of ``ehope.model.flops`` for each frame's own route.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from ehope.commands.bench import options
from ehope.data import NuScenesFrames
from ehope.engine.inference import (
    data_sweeps,
    frame_gflops,
    load_model,
    sample_families,
)
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, atomic_write_text, check_writable
from ehope.resources import SHIPPED_WEIGHTS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=str(SHIPPED_WEIGHTS),
                        help="weights trained with LID routing (default: the shipped ehope_tiny weights)")
    parser.add_argument("--dataroot", default="runs/demo/data",
                        help="a long-tail dataroot with a side table (default: the demo's, made by `ehope demo`)")
    parser.add_argument("--split", default="longtail", help="split (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=60, help="frames timed per scene (default: %(default)s)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames at each scene start (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    parser.add_argument("--out", default="benchmarks/results/routing.json", help="result JSON (a CSV beside it)")
    parser.add_argument("--force", action="store_true", help="overwrite existing results")


def run(args: argparse.Namespace) -> int:

    options.at_least("--frames", args.frames, 1, "frames timed per scene", maximum=options.MAX_FRAMES)
    options.at_least("--warmup", args.warmup, 0, "untimed frames at each scene start", maximum=options.MAX_FRAMES)
    options.at_least("--threads", args.threads, 1, maximum=options.MAX_THREADS)
    out = check_writable(args.out, args.force)
    out_csv = check_writable(Path(out).with_suffix(".csv"), args.force)
    # The data set first (cheap): a split whose scenes are all used up by the warm-up would
    # time nothing and write an empty table.
    frames = NuScenesFrames(args.dataroot, split=args.split, with_annotations=False)
    scenes = frames.scene_names()
    if not scenes:
        raise DataError(f"--split {args.split}: no scenes in {args.dataroot}")
    lengths = {scene: len(frames.frames_of_scene(scene)) for scene in scenes}
    timed = [scene for scene in scenes if lengths[scene] > args.warmup]
    if not timed:
        raise ConfigError(f"--warmup {args.warmup}: every scene of split {args.split!r} has at most "
                          f"{max(lengths.values())} frames, so none would be timed; use a smaller --warmup")
    if len(timed) < len(scenes):
        print(f"note: {len(scenes) - len(timed)} of {len(scenes)} scenes have no more than --warmup {args.warmup} "
              "frames and are not timed")
    torch.set_num_threads(args.threads)
    adaptive, config, meta = load_model(args.checkpoint)
    if config.routing.mode != "lid":
        raise ConfigError(f"bench routing: {args.checkpoint} does not route by LID (mode {config.routing.mode!r})")
    sweeps = data_sweeps(meta)
    if sweeps > 1:  # time what the model reads: the sweeps it was trained with, stacked
        frames = NuScenesFrames(args.dataroot, split=args.split, sweeps=sweeps, with_annotations=False,
                                nusc=frames.nusc)
    deep, _, _ = load_model(args.checkpoint)
    adaptive.eval()
    deep.eval()
    family_of = sample_families(args.dataroot)
    rows = []
    for scene in timed:
        adaptive.reset()
        deep.reset()
        for k, i in enumerate(frames.frames_of_scene(scene)[: args.warmup + args.frames]):
            frame = frames[i]
            t = time.perf_counter()
            det = adaptive.predict([frame])[0]
            t_adaptive = time.perf_counter() - t
            t = time.perf_counter()
            deep.predict([frame], route=2)
            t_deep = time.perf_counter() - t
            if k < args.warmup:
                continue
            g_route, g_deep = frame_gflops(adaptive, frame, det.route)
            rows.append({"scene": scene, "family": family_of.get(frame.sample_token, "?"), "route": det.route,
                         "d_hat": det.d_hat, "adaptive_ms": 1e3 * t_adaptive, "deep_ms": 1e3 * t_deep,
                         "adaptive_gflops": g_route, "deep_gflops": g_deep})
    summary = {}
    for fam in sorted({r["family"] for r in rows}):
        rs = [r for r in rows if r["family"] == fam]
        a, d = np.median([r["adaptive_ms"] for r in rs]), np.median([r["deep_ms"] for r in rs])
        ga, gd = np.mean([r["adaptive_gflops"] for r in rs]), np.mean([r["deep_gflops"] for r in rs])
        summary[fam] = {"frames": len(rs), "adaptive_ms": float(a), "deep_ms": float(d), "latency_cut": float(1 - a / d),
                        "adaptive_gflops": float(ga), "deep_gflops": float(gd), "gflops_cut": float(1 - ga / gd),
                        "shallow_share": float(np.mean([r["route"] == 0 for r in rs]))}
    result = {"checkpoint": str(args.checkpoint), "dataroot": str(args.dataroot), "threads": args.threads,
              "frames_per_scene": args.frames, "torch": torch.__version__, "families": summary}
    atomic_write_json(out, result, indent=2)
    keys = list(rows[0]) if rows else []
    atomic_write_text(out_csv, "\n".join([",".join(keys)] + [",".join(str(r[k]) for k in keys) for r in rows]) + "\n")
    print(f"{'family':<14}{'frames':>7}{'adaptive ms':>13}{'deep ms':>9}{'latency cut':>13}"
          f"{'GFLOPs a/d':>13}{'GFLOPs cut':>12}{'shallow':>9}")
    for fam, s in summary.items():
        print(f"{fam:<14}{s['frames']:>7}{s['adaptive_ms']:>13.1f}{s['deep_ms']:>9.1f}{100 * s['latency_cut']:>12.1f}%"
              f"{s['adaptive_gflops']:>7.2f}/{s['deep_gflops']:<5.2f}{100 * s['gflops_cut']:>11.1f}%"
              f"{100 * s['shallow_share']:>8.0f}%")
    print(f"{args.threads} thread(s); medians of per-frame predict wall time, interleaved per frame; wrote {out}")
    return 0
