"""``ehope detect``: run a trained model on your own LiDAR frames; write detections and tracks.

Input is either
- a nuScenes-schema dataroot (``--version``, optional ``--split``): real nuScenes, the
  embedded world, or your own data in that schema; poses and timestamps come from it, and
  a devkit result file (global frame) is written beside our JSON; or
- a folder of frames, one file each, played in file-name order as one sequence:
  ``.pcd.bin`` (float32 × 5: x, y, z, intensity, ring index — the ring column is dropped)
  or ``.npy`` arrays of shape (N, 3) x y z, (N, 4) + intensity, or (N, 5) + time lag in
  seconds (our ``Frame`` layout). Points must be in the ego/sensor frame (x forward,
  y left, z up, metres). A folder has no poses: tracks are kept in that frame (ego motion
  is not compensated) and frames are spaced ``1 / --hz`` seconds apart.

Output ``OUT/detections.json``: one record per frame with its route, d̂, latency and boxes
(ego frame: centre, size (w, l, h), yaw, velocity, class, score, track id, memory-held
flag), plus the tracker's active rules (e.g. a remembered lane closure).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ehope.commands import argtypes
from ehope.data import NuScenesFrames
from ehope.data.frames import FolderFrames, is_dataroot
from ehope.engine.inference import data_sweeps, load_model, make_trackers, run_inference
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, check_writable
from ehope.lid.router import ROUTE_NAMES
from ehope.metrics.detection import write_nuscenes_results
from ehope.paths import check_can_write
from ehope.resources import SHIPPED_WEIGHTS
from ehope.track import TRACKERS


def _box_records(tracked, det_boxes) -> list[dict]:
    if tracked is None:
        return det_boxes.as_records(held=np.zeros(len(det_boxes), bool))
    return tracked.boxes.as_records(held=tracked.held)


def _rules(tracked) -> list:
    if tracked is None:
        return []
    out = []
    for r in getattr(tracked, "rules", []) or []:
        if hasattr(r, "to_dict"):
            out.append(r.to_dict())
        elif hasattr(r, "__dataclass_fields__"):
            import dataclasses

            out.append({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in dataclasses.asdict(r).items()})
        else:
            out.append(str(r))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="nuScenes-schema dataroot, or a folder of .pcd.bin / .npy frames; a folder's "
                                 "points are taken as ego-frame (x forward, y left, z up, metres): files in a "
                                 "sensor frame, such as a dataroot's samples/LIDAR_TOP/*.pcd.bin, must be "
                                 "transformed first or read through their dataroot")
    p.add_argument("--checkpoint", default=str(SHIPPED_WEIGHTS),
                   help="model weights NAME.safetensors (default: the shipped ehope_tiny weights, package data)")
    p.add_argument("--config", default=None, help="model config YAML (default: stored with the checkpoint)")
    p.add_argument("--out", required=True, help="output folder for detections.json")
    p.add_argument("--version", default="v1.0-ehope", help="dataset version folder of a dataroot (default: %(default)s)")
    p.add_argument("--split", default=None, help="split of a dataroot (default: every scene)")
    p.add_argument("--hz", type=argtypes.float_in(0.01, 1000.0), default=None,
                   help="frame rate of a folder input, for tracking, more than 0.01 and at most 1000 "
                        "(default: 10; a dataroot's frames carry their own timestamps)")
    p.add_argument("--tracker", choices=(*TRACKERS, "none"), default="hope", help="tracker for track ids (default: %(default)s)")
    p.add_argument("--route", type=int, choices=(0, 1, 2), default=None, help="force one route (default: LID routing)")
    p.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    p.add_argument("--threads", type=argtypes.threads, default=None, help="torch CPU threads")
    p.add_argument("--max-frames", type=argtypes.positive_int, default=None, help="only the first N frames")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out folder")


def run(args: argparse.Namespace) -> int:
    import torch

    out = check_can_write(check_writable(args.out, args.force, kind="dir"))
    if args.threads:
        torch.set_num_threads(args.threads)
    source = Path(args.input)
    if not source.exists():
        raise DataError(f"input not found: {source}")
    model, config, meta = load_model(args.checkpoint, args.config, args.device)
    if source.is_dir() and is_dataroot(source, args.version):

        if args.hz is not None:
            raise ConfigError("--hz sets the frame spacing of a folder of frame files; a dataroot's frames carry "
                              "their own timestamps")

        frames = NuScenesFrames(source, version=args.version, split=args.split, sweeps=data_sweeps(meta),
                                with_annotations=False)
        kind = "dataroot"
    elif source.is_dir():
        if args.split is not None:
            raise ConfigError(f"--split {args.split} applies to a dataroot; {source} is a folder of frame files "
                              f"(no {args.version}/ table folder in it)")
        frames = FolderFrames(source, 10.0 if args.hz is None else args.hz)
        kind = "folder"
    else:
        raise DataError(f"{source} is a file; pass the folder that holds the frames or a dataroot")
    if len(frames) == 0:
        raise DataError(f"{source}: no frames (split {args.split!r})")
    trackers = make_trackers([args.tracker], args.device) if args.tracker != "none" else {}
    t0 = time.perf_counter()
    result = run_inference(model, frames, args.route, trackers, warmup=0, progress=not args.no_progress,
                           max_frames=args.max_frames)
    wall = time.perf_counter() - t0
    tracks = result.tracks.get(args.tracker, {})
    records = []
    for rec in result.records:
        tracked = tracks.get(rec.sample_token)
        records.append({
            "sample_token": rec.sample_token, "scene": rec.scene_name, "frame_index": rec.frame_index,
            "route": rec.route, "route_name": ROUTE_NAMES[rec.route], "d_hat": rec.d_hat,
            "latency_ms": round(rec.latency_s * 1e3, 2),
            "boxes": _box_records(tracked, result.detections[rec.sample_token]), "rules": _rules(tracked),
        })
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "input": str(source), "input_kind": kind, "checkpoint": str(args.checkpoint), "tracker": args.tracker,
        "frame": "ego (x forward, y left, z up; metres; yaw CCW from +x; size w, l, h)",
        "device": args.device, "threads": torch.get_num_threads(), "wall_s": round(wall, 2), "frames": records,
    }
    atomic_write_json(out / "detections.json", doc, indent=1)
    if kind == "dataroot":

        if args.split is not None and args.max_frames is None:
            write_nuscenes_results(frames.nusc, args.split, result.detections, out / "results_nusc.json", force=True)
    n_boxes = sum(len(r["boxes"]) for r in records)
    print(f"{len(records)} frames, {n_boxes} boxes in {wall:.1f} s -> {out / 'detections.json'}")
    return 0
