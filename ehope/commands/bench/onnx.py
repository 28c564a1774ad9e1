"""``ehope bench onnx``: onnxruntime vs eager PyTorch latency per route (docs/export.md).

Per route and thread count, every frame runs twice, interleaved: ``EnhancedHOPE.predict`` (eager)
and ``OnnxDetector.predict`` (the route graph and the box head under onnxruntime's CPU provider,
the LID routing, memory and decoding in Python as in eager). Each side loads its own
model, so each carries its own memory state through the frames. Two figures per side,
median and p95 over the frames after warm-up:

* ``frame``: the whole ``predict`` (routing to decoded boxes);
* ``network``: what the route graph replaces: eager pillars + backbone + head + agents (+ the
  GHN, which the graph holds) vs the route graph's onnxruntime call;

and, untimed, the largest difference graph vs eager of the head maps and of the GHN's output
over the frames, and how many frames decode to the same boxes (count and labels).

With ``--threads`` N, torch runs on N threads on both sides and the box head graph on N
onnxruntime threads; the route graphs always run on one (``OnnxDetector``: with more,
onnxruntime's output is not the same from run to run).

The frames are those of ``--dataroot`` or, without one, a generated embedded-world scene
(``ehope.sim``, default sensor). Results: a table on stdout and JSON at ``--out``.

    ehope bench onnx --out benchmarks/results/onnx.json --frames 20 --threads 1 2
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ehope.commands.bench import options
from ehope.commands.options import comma_list
from ehope.engine.export import export_onnx, read_manifest, route_indices
from ehope.engine.inference import data_sweeps, load_model
from ehope.engine.machine import cpu_description
from ehope.engine.onnx_runtime import OnnxDetector
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, check_writable
from ehope.lid.router import ROUTE_NAMES
from ehope.resources import SHIPPED_WEIGHTS

# The eager stages a route graph replaces (with the interaction where the graph holds it).
EAGER_NETWORK = ("pillars", "backbone", "head", "agents")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=str(SHIPPED_WEIGHTS),
                        help="weights, NAME.safetensors beside its NAME.json (default: the shipped ehope_tiny)")
    parser.add_argument("--graphs", default=None,
                        help="an `ehope export` folder of these weights (default: export to a temporary folder first)")
    parser.add_argument("--dataroot", default=None,
                        help="nuScenes-schema dataroot to take frames from (default: a generated embedded-world scene)")
    parser.add_argument("--version", default="v1.0-ehope", help="dataset version folder of --dataroot (default: %(default)s)")
    parser.add_argument("--split", default=None, help="split of --dataroot (default: every scene)")
    parser.add_argument("--routes", type=comma_list, default=ROUTE_NAMES,
                        help=f"comma-separated routes, of {','.join(ROUTE_NAMES)} (default: all)")
    parser.add_argument("--frames", type=int, default=20, help="frames timed per route and thread count (default: %(default)s)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames first (default: %(default)s)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="thread counts to time, torch and onnxruntime alike (default: 1 2)")
    parser.add_argument("--out", required=True, help="JSON results file to write")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --out file")


def load_frames(args, count: int, sweeps: int = 1) -> list:
    """``count`` frames of one scene (with a memory, scene order matters), ``sweeps`` stacked."""
    from ehope.data import NuScenesFrames

    if args.dataroot is not None:
        frames = NuScenesFrames(args.dataroot, args.version, split=args.split, sweeps=sweeps)
        if len(frames) == 0:
            raise DataError(f"--dataroot {args.dataroot} has no frames")
        return [frames[i % len(frames)] for i in range(count)]
    from ehope.sim import generate_dataset

    with tempfile.TemporaryDirectory(prefix="ehope-bench-onnx-") as tmp:
        root = generate_dataset(Path(tmp) / "data", "train", scenes=1, frames=min(count, 40), seed=0, force=True,
                                progress=False)
        frames = list(NuScenesFrames(root, "v1.0-ehope", sweeps=sweeps))
    return [frames[i % len(frames)] for i in range(count)]


def _stats(ms: list[float]) -> dict:
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95))}


def time_route(eager, runner: OnnxDetector, frames: list, route: int, warmup: int) -> dict:
    """Paired eager / onnxruntime timings of ``route`` over ``frames`` (the first ``warmup`` untimed)."""
    eager.reset()
    runner.model.reset()
    rows = {"eager_frame": [], "onnx_frame": [], "eager_network": [], "onnx_network": []}
    boxes_equal, worst = 0, {}
    for i, frame in enumerate(frames):
        a = eager.predict([frame], route=route)[0]
        b = runner.predict([frame], route=route)[0]
        if i < warmup:
            continue
        rows["eager_frame"].append(1e3 * a.timings["total"])
        rows["onnx_frame"].append(1e3 * b.timings["total"])
        in_graph = runner.manifest["graphs"][ROUTE_NAMES[route]].get("interaction_in_graph", False)
        stages = EAGER_NETWORK + (("interaction",) if in_graph else ())
        rows["eager_network"].append(1e3 * sum(a.timings[k] for k in stages))
        rows["onnx_network"].append(1e3 * b.timings["graph"])
        boxes_equal += int(len(a.boxes) == len(b.boxes) and np.array_equal(a.boxes.label, b.boxes.label))
        for name, diff in network_parity(eager, runner, frame, route).items():
            worst[name] = max(worst.get(name, 0.0), diff)
    out = {k: _stats(v) for k, v in rows.items()}
    out["frames"] = len(rows["eager_frame"])
    out["frames_with_same_boxes"] = boxes_equal
    out["max_abs_diff"] = worst
    return out


@torch.no_grad()
def network_parity(eager, runner: OnnxDetector, frame, route: int) -> dict[str, float]:
    """Max abs difference, graph vs eager, of the head maps and (where the graph holds it) the
    route's interaction of the graph's own agents, on one frame (untimed)."""
    points = torch.as_tensor(np.asarray(frame.points, np.float32))
    fwd = eager.forward_batch([points], eager._routing([frame], [points], route, hard=True))
    got = runner.run_route(route, frame.points)
    out = {"heatmap": float((got.head.heatmap - fwd.head.heatmap).abs().max()),
           "regression": float((got.head.regression - fwd.head.regression).abs().max())}
    if got.interacted is not None:
        a = got.agents
        out["interacted"] = float((got.interacted - eager.interaction(a.features, a.positions, a.mask, route)).abs().max())
    return out


def run(args: argparse.Namespace) -> int:
    options.at_least("--frames", args.frames, maximum=options.MAX_FRAMES)
    options.at_least("--warmup", args.warmup, 0, maximum=options.MAX_FRAMES)
    options.at_least("--threads", args.threads, maximum=options.MAX_THREADS)
    routes = route_indices(args.routes)
    out = check_writable(args.out, force=args.force, kind="file")
    model, config, meta = load_model(args.checkpoint)
    if config.detector != "ehope":
        raise ConfigError(f"ehope bench onnx: checkpoint {args.checkpoint} is a {config.detector} model; only the "
                          "Enhanced HOPE detector ('ehope') has an ONNX export")
    frames = load_frames(args, args.warmup + args.frames, data_sweeps(meta))
    with tempfile.TemporaryDirectory(prefix="ehope-onnx-") as tmp:
        graphs = args.graphs
        if graphs is None:
            print(f"exporting {', '.join(ROUTE_NAMES[r] for r in routes)} to a temporary folder ...", flush=True)
            graphs = Path(tmp) / "graphs"
            export_onnx(model, graphs, routes=routes)
        missing = [ROUTE_NAMES[r] for r in routes if ROUTE_NAMES[r] not in read_manifest(graphs)["routes"]]
        if missing:
            raise ConfigError(f"--graphs {graphs} has no graph for route(s) {', '.join(missing)}")
        results = []
        for threads in args.threads:
            torch.set_num_threads(threads)
            runner = OnnxDetector(load_model(args.checkpoint)[0], graphs, threads=threads)
            for r in routes:
                t = time.perf_counter()
                row = time_route(model, runner, frames, r, args.warmup)
                row.update(route=ROUTE_NAMES[r], threads=threads, seconds=time.perf_counter() - t)
                results.append(row)
    points = float(np.median([f.num_points for f in frames]))
    print(f"{config.name}, {cpu_description()}, {args.frames} frames (median {points:.0f} points), ms per frame")
    print(f"{'threads':>7} {'route':<8} {'eager frame':>14} {'onnx frame':>14} {'eager net':>12} {'onnx graph':>12} "
          f"{'net x':>6} {'same boxes':>10} {'max |diff| heatmap / GHN':>25}")
    for row in results:
        ef, of, en, on = (row[k] for k in ("eager_frame", "onnx_frame", "eager_network", "onnx_network"))
        print(f"{row['threads']:>7} {row['route']:<8} {ef['median_ms']:>6.1f} p95 {ef['p95_ms']:>4.0f} "
              f"{of['median_ms']:>6.1f} p95 {of['p95_ms']:>4.0f} {en['median_ms']:>5.1f} p95 {en['p95_ms']:>3.0f} "
              f"{on['median_ms']:>5.1f} p95 {on['p95_ms']:>3.0f} {en['median_ms'] / on['median_ms']:>6.2f} "
              f"{row['frames_with_same_boxes']:>4}/{row['frames']}   {row['max_abs_diff']['heatmap']:.1e} / "
              f"{row['max_abs_diff'].get('interacted', float('nan')):.1e}")
    import onnxruntime

    atomic_write_json(out, {"model": config.name, "checkpoint": str(args.checkpoint), "cpu": cpu_description(),
                            "frames": args.frames, "warmup": args.warmup, "median_points": points,
                            "dataroot": args.dataroot, "onnxruntime": onnxruntime.__version__,
                            "torch": torch.__version__, "results": results}, indent=2)
    print(f"wrote {out}")
    return 0
