"""Is onnxruntime's output the same from run to run? One ScatterND max, and the route graphs.

    python -m benchmarks.onnx_threads runs/onnx benchmarks/results/onnx_threads.json

1. A single ``ScatterND`` with ``reduction="max"`` (30,000 rows of 32 into 6,000, the shape of
   the pillar max-pool), 100 runs at 4 intra-op threads, with and without onnxruntime's
   ``use_deterministic_compute``: the largest difference from the first run.
2. Each route graph of an ``ehope export`` folder (``runs/onnx``), on 18 frames of a generated
   embedded-world scene, 8 runs per frame, at 1 and 2 intra-op threads
   (``ehope.engine.onnx_runtime.session_options``): how many frames give a
   heatmap that differs between runs, and by how much at most. This is why ``OnnxDetector``
   runs the route graphs on one thread (docs/export.md, "Threads").
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ehope.engine.machine import cpu_description
from ehope.io import atomic_write_json


def scatter_max_model(rows: int, cells: int, channels: int) -> bytes:
    from onnx import TensorProto, helper

    node = helper.make_node("ScatterND", ["data", "index", "updates"], ["out"], reduction="max")
    graph = helper.make_graph(
        [node], "scatter_max",
        [helper.make_tensor_value_info("data", TensorProto.FLOAT, [cells, channels]),
         helper.make_tensor_value_info("index", TensorProto.INT64, [rows, 1]),
         helper.make_tensor_value_info("updates", TensorProto.FLOAT, [rows, channels])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [cells, channels])])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def scatter_case(deterministic: bool, threads: int = 4, runs: int = 100) -> float:
    import onnxruntime as ort

    rows, cells, channels = 30_000, 6_000, 32
    rng = np.random.default_rng(0)
    feeds = {"data": np.zeros((cells, channels), np.float32),
             "index": np.sort(rng.integers(0, cells, rows))[:, None],
             "updates": rng.standard_normal((rows, channels)).astype(np.float32)}
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.use_deterministic_compute = deterministic
    session = ort.InferenceSession(scatter_max_model(rows, cells, channels), so, providers=["CPUExecutionProvider"])
    outs = [session.run(None, feeds)[0] for _ in range(runs)]
    return float(max(np.abs(o - outs[0]).max() for o in outs))


def route_case(graph_dir: Path, route: str, threads: int, frames, runs: int = 8) -> dict:
    import onnxruntime as ort

    from ehope.engine.onnx_runtime import graph_points, session_options

    session = ort.InferenceSession(str(graph_dir / f"route_{route}.onnx"), session_options(threads),
                                   providers=["CPUExecutionProvider"])
    worst = []
    for frame in frames:
        feeds = {"points": graph_points(frame.points)}
        maps = [session.run(["heatmap"], feeds)[0] for _ in range(runs)]
        worst.append(float(max(np.abs(m - maps[0]).max() for m in maps)))
    return {"route": route, "threads": threads, "frames": len(frames), "runs": runs,
            "frames_that_differ": int(sum(w > 0 for w in worst)), "max_abs_diff": max(worst)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("graphs", type=Path, help="an `ehope export --format onnx` folder")
    parser.add_argument("out", type=Path, help="JSON file to write")
    args = parser.parse_args(argv)
    from ehope.commands.bench.onnx import load_frames

    frames = load_frames(argparse.Namespace(dataroot=None, version="v1.0-ehope", split=None, seed=0), 18)
    result = {"cpu": cpu_description(),
              "scatter_max_4_threads": {"deterministic_off": scatter_case(False), "deterministic_on": scatter_case(True)},
              "routes": [route_case(args.graphs, r, t, frames) for r in ("shallow", "medium", "deep") for t in (1, 2)]}
    s = result["scatter_max_4_threads"]
    print(f"ScatterND max, 4 threads, max run-to-run diff: {s['deterministic_off']:.3g} (deterministic off), "
          f"{s['deterministic_on']:.3g} (on)")
    for row in result["routes"]:
        print(f"route_{row['route']:<8} {row['threads']} thread(s): {row['frames_that_differ']:2d} of {row['frames']} "
              f"frames differ between runs, by at most {row['max_abs_diff']:.3g}")
    atomic_write_json(args.out, result, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
