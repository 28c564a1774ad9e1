"""``ehope export``: the detector as ONNX graphs for onnxruntime, one per route (docs/export.md).

    ehope export --format onnx --out runs/onnx
    ehope export --format onnx --out runs/onnx --routes shallow,deep --force

Writes ``route_<name>.onnx`` (points in; head maps, the top-L agents and the agents after the
route's GHN out), ``box_head.onnx`` (refined agent tokens in, refined boxes out) and
``manifest.json``; the LID routing, the memory, decoding and the tracker stay in Python
(``ehope.engine.onnx_runtime``).
"""
from __future__ import annotations

import argparse
import time

import torch

from ehope.commands import argtypes
from ehope.commands.options import comma_list
from ehope.engine.export import DEFAULT_OPSET, MANIFEST, export_onnx, read_manifest, route_indices
from ehope.engine.inference import load_model
from ehope.errors import ConfigError
from ehope.io import check_writable
from ehope.lid.router import ROUTE_NAMES
from ehope.resources import SHIPPED_WEIGHTS

FORMATS = ("onnx",)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=str(SHIPPED_WEIGHTS),
                   help="weights to export, NAME.safetensors beside its NAME.json (default: the shipped ehope_tiny)")
    p.add_argument("--config", default=None, help="model config YAML (default: stored with the checkpoint)")
    p.add_argument("--out", required=True, help="output folder for the graphs and manifest.json (must be new or empty)")
    p.add_argument("--format", choices=FORMATS, default="onnx", help="graph format (default: %(default)s)")
    p.add_argument("--routes", type=comma_list, default=ROUTE_NAMES,
                   help=f"comma-separated routes to export, of {','.join(ROUTE_NAMES)} (default: all)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                   help="ONNX opset (default: %(default)s, the exporter's lowest; onnxruntime >= 1.14 runs it)")
    p.add_argument("--threads", type=argtypes.positive_int, default=None,
                   help="torch CPU threads while tracing (default: torch's own)")
    p.add_argument("--force", action="store_true", help="overwrite an existing non-empty --out folder")


def run(args: argparse.Namespace) -> int:
    routes = route_indices(args.routes)
    check_writable(args.out, force=args.force, kind="dir")  # before the model loads: fail fast
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"ehope export needs onnx, onnxscript and onnxruntime ({err.name} is missing): "
                          "pip install 'ehope[export]'") from None
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    model, config, _ = load_model(args.checkpoint, args.config, routing=None)
    if config.detector != "ehope":
        raise ConfigError(f"ehope export: checkpoint {args.checkpoint} is a {config.detector} model; only the "
                          "Enhanced HOPE detector ('ehope') has an ONNX export")
    t = time.perf_counter()
    print(f"exporting {len(routes)} route graph(s) + box head (about a minute per route) ...", flush=True)
    paths = export_onnx(model, args.out, routes=routes, opset=args.opset, force=args.force)
    for path in paths:
        print(f"wrote {path} ({path.stat().st_size / 2 ** 20:.1f} MiB)" if path.name != MANIFEST else f"wrote {path}")
    in_python = ", ".join(read_manifest(args.out)["in_python"])
    print(f"{config.name}: {len(routes)} route graph(s) + box head, opset {args.opset}, "
          f"{time.perf_counter() - t:.0f} s; in Python: {in_python} "
          "(ehope.engine.onnx_runtime.OnnxDetector runs them around the graphs)")
    return 0
