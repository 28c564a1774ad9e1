"""``ehope bench latency``: where a frame's time goes, stage by stage, per route and thread count.

One process, one pass over the same frames for every (threads, route) cell, so the rows are
comparable. A frame runs the whole pipeline a deployed system runs: the LID monitor and the
router (Eq. 1; timed on the adaptive row, where it decides), the pillar encoder, the
backbone of the route, the centre head, the agent encoder, the interaction (GHN Eq. 2–3),
the episodic memory (Eq. 4), the agent box head, decoding (peaks, codes, circle NMS) and
the tracker. The stage times are the model's own ``Detections.timings`` (wall time around
each stage inside ``predict``) plus the tracker's update; "total" is their sum per frame.

The monitor's per-sample cache is cleared before every frame: a stream never shows a frame
twice, so a cache hit would hide the monitor's cost.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ehope.commands.bench import options
from ehope.data import NuScenesFrames
from ehope.engine.inference import data_sweeps, load_model, make_trackers
from ehope.engine.machine import cpu_description
from ehope.errors import DataError
from ehope.io import atomic_write_json, atomic_write_text, check_writable
from ehope.lid.router import ROUTE_NAMES
from ehope.resources import SHIPPED_WEIGHTS

# The stages in pipeline order, as ``EnhancedHOPE.predict`` names them ("route" is the LID
# monitor + router), then the tracker; a stage a model lacks (no memory) is left out.
STAGES = ("route", "pillars", "backbone", "head", "agents", "interaction", "memory", "box_head", "decode", "tracker")
STAGE_LABELS = {"route": "LID + router", "box_head": "box head"}
ADAPTIVE = "adaptive"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=str(SHIPPED_WEIGHTS),
                        help="weights to time (default: the shipped ehope_tiny weights)")
    parser.add_argument("--dataroot", default="runs/demo/data",
                        help="a dataroot whose frames are timed (default: the demo's, made by `ehope demo`)")
    parser.add_argument("--version", default="v1.0-ehope", help="table version folder (default: %(default)s)")
    parser.add_argument("--split", default="longtail", help="split (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=40,
                        help="frames timed per (threads, route) cell, taken scene by scene in order (default: %(default)s)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed frames before each cell (default: %(default)s)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch thread counts to time, each a set of rows (default: 1 2)")
    parser.add_argument("--tracker", default="hope", help="tracker run after the detector (default: %(default)s)")
    parser.add_argument("--out", default="benchmarks/results/latency.json",
                        help="result JSON (a markdown table beside it, same name .md)")
    parser.add_argument("--force", action="store_true", help="overwrite existing results")


def _cells(model) -> list[str]:
    """Rows to time: each fixed route, and the adaptive one when the model routes by LID."""
    rows = list(ROUTE_NAMES)
    if model.config.routing.mode == "lid":
        rows.append(ADAPTIVE)
    return rows


def time_cell(model, tracker, frames, order: list[int], route: int | None, warmup: int) -> list[dict]:
    """Per-frame stage times (seconds) of ``order`` on ``route`` (None: the model's routing).

    The memory and the tracker restart at every scene change, as in a stream."""
    rows, scene = [], None
    for k, i in enumerate(order):
        frame = frames[i]
        if frame.scene_name != scene:
            scene = frame.scene_name
            model.reset()
            tracker.reset()
        model._d_hat_cache.clear()
        det = model.predict([frame], route=route)[0]
        t = time.perf_counter()
        tracker.update(det.boxes, frame.ego_to_global, frame.timestamp * 1e-6, points=frame.points,
                       noise=det.sensor_noise)
        timings = {key: value for key, value in det.timings.items() if key != "total"}
        timings["tracker"] = time.perf_counter() - t
        timings["total"] = sum(timings.values())
        if k >= warmup:
            rows.append({"route_run": int(det.route), **timings})
    return rows


def summarise(rows: list[dict]) -> dict:
    """Median and 95th percentile (ms) of each stage and of the total."""
    out = {}
    for key in (*STAGES, "total"):
        values = [r[key] for r in rows if key in r]
        if values:
            out[key] = {"median_ms": 1e3 * float(np.median(values)), "p95_ms": 1e3 * float(np.percentile(values, 95))}
    return out


def markdown(result: dict) -> str:
    stages = [s for s in (*STAGES, "total") if any(s in c["stages"] for c in result["cells"])]
    head = "| threads | route | " + " | ".join(STAGE_LABELS.get(s, s) for s in stages) + " |"
    lines = [f"Per-stage latency, median (p95) ms per frame, {result['frames']} frames per row; "
             f"{result['cpu']}, torch {result['torch']}.", "", head, "|" + " --- |" * (len(stages) + 2)]
    for c in result["cells"]:
        cells = []
        for s in stages:
            st = c["stages"].get(s)
            cells.append(f"{st['median_ms']:.1f} ({st['p95_ms']:.1f})" if st else "–")
        lines.append(f"| {c['threads']} | {c['route']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    options.at_least("--frames", args.frames, 1, "frames timed per cell", maximum=options.MAX_FRAMES)
    options.at_least("--warmup", args.warmup, 0, "untimed frames before each cell", maximum=options.MAX_FRAMES)
    options.at_least("--threads", args.threads, 1, maximum=options.MAX_THREADS)
    out = check_writable(args.out, args.force, kind="file")
    out_md = check_writable(out.with_suffix(".md"), args.force, kind="file")
    frames = NuScenesFrames(args.dataroot, version=args.version, split=args.split, with_annotations=False)
    order = [i for name in frames.scene_names() for i in frames.frames_of_scene(name)]
    if len(order) < args.warmup + 1:
        raise DataError(f"--split {args.split} of {args.dataroot} has {len(order)} frames; "
                        f"need more than --warmup {args.warmup}")
    order = order[: args.warmup + args.frames]
    model, config, meta = load_model(args.checkpoint)
    model.eval()
    sweeps = data_sweeps(meta)
    if sweeps > 1:  # time what the model reads: the sweeps it was trained with, stacked
        frames = NuScenesFrames(args.dataroot, version=args.version, split=args.split, sweeps=sweeps,
                                with_annotations=False, nusc=frames.nusc)
    tracker = make_trackers([args.tracker])[args.tracker]
    cells = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name in _cells(model):
            route = None if name == ADAPTIVE else ROUTE_NAMES.index(name)
            rows = time_cell(model, tracker, frames, order, route, args.warmup)
            routes_run = np.bincount([r["route_run"] for r in rows], minlength=len(ROUTE_NAMES))
            cells.append({"threads": threads, "route": name, "stages": summarise(rows),
                          "routes_run": {ROUTE_NAMES[i]: int(n) for i, n in enumerate(routes_run)}})
            total = cells[-1]["stages"]["total"]
            print(f"threads {threads}  {name:<9} total {total['median_ms']:7.1f} ms median, {total['p95_ms']:7.1f} p95")
    result = {"checkpoint": str(args.checkpoint), "dataroot": str(args.dataroot), "split": args.split,
              "sweeps": sweeps, "frames": len(order) - args.warmup, "warmup": args.warmup, "tracker": args.tracker,
              "cpu": cpu_description(), "torch": torch.__version__, "cells": cells}
    atomic_write_json(out, result, indent=2)
    table = markdown(result)
    atomic_write_text(out_md, table)
    print(table, end="")
    print(f"wrote {out} and {out_md}")
    return 0
