"""``ehope detect``: run a trained model on your own LiDAR frames; write detections and tracks.

Input is either
- a nuScenes-schema dataroot (``--version``, optional ``--split``): real nuScenes, the
  embedded world, or your own data in that schema; poses, calibration and timestamps come
  from it, and a devkit result file (global frame) is written beside our JSON; or
- a folder of point files (or one file), played in file-name order as one sequence, each read
  by ``ehope.data.frames.read_points`` (docs/data.md, "Your own point files"): ``--format``
  (default: from the extension: ``.pcd.bin`` nuScenes float32 × 5, ``.bin`` KITTI float32 × 4,
  ``.npy``, ``.pcd`` PCL), ``--lidar-to-ego`` (the sensor → ego transform; default: the
  format's nominal mount, the ego frame itself for ``.npy`` and ``.pcd``) and
  ``--intensity-scale`` (to the model's 0–255; default: 255 for KITTI, else 1). A folder has
  no poses: tracks are kept in the ego frame (ego motion is not compensated) and frames are
  spaced ``1 / --hz`` seconds apart.

Output ``OUT/detections.json``: one record per frame with its route, d̂, latency and boxes
(ego frame: centre, size (w, l, h), yaw, velocity, class, score, track id, memory-held
flag), plus the tracker's active rules (e.g. a remembered lane closure).
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from ehope.commands import argtypes
from ehope.data import NuScenesFrames
from ehope.data.frames import (
    FORMAT_CHOICES,
    KITTI_VELODYNE_HEIGHT,
    MOUNTS,
    FolderFrames,
    is_dataroot,
)
from ehope.engine.inference import TRACKER_KINDS, data_sweeps, load_model, make_trackers, run_inference
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, check_writable
from ehope.lid.router import ROUTE_NAMES
from ehope.metrics.detection import write_nuscenes_results
from ehope.paths import check_can_write
from ehope.resources import SHIPPED_WEIGHTS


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


def intensity_scale(text: str) -> float | str:
    """``auto`` or a finite factor >= 0 (argparse type of ``--intensity-scale``)."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number or 'auto': {text!r}") from None
    if not (math.isfinite(value) and 0 <= value <= 1e6):
        raise argparse.ArgumentTypeError(f"must be 'auto' or a number in [0, 1e6], got {text}")
    return value


def add_point_file_options(p: argparse.ArgumentParser) -> None:
    """``--format``, ``--lidar-to-ego``, ``--intensity-scale``: how a folder of point files is read
    (``ehope detect`` and ``ehope lid``; ``ehope.data.frames.read_points``)."""
    p.add_argument("--format", choices=FORMAT_CHOICES, default="auto",
                   help="point file format of a folder or file input (default: auto, from each file's extension: "
                        ".pcd.bin nuscenes (float32 x 5: x, y, z, intensity, ring), .bin kitti (float32 x 4: x, y, "
                        "z, reflectance 0-1), .npy (N, 3|4|5), .pcd PCL ascii/binary/binary_compressed); a file that "
                        "does not fit its format is an error")
    p.add_argument("--lidar-to-ego", metavar="FILE", default=None,
                   help="sensor -> ego transform of a folder or file input: a nuScenes calibrated_sensor record "
                        "(JSON: translation x, y, z in metres, rotation quaternion w, x, y, z) or a 4 x 4 matrix "
                        f"(JSON, or 16 numbers as text), or one of {', '.join(MOUNTS)}. Default: the format's "
                        "nominal mount: nuscenes files in the LIDAR_TOP frame (x right, y forward) by v1.0-mini's "
                        f"calibration (0.94 m forward, 1.84 m up), kitti files in the velodyne frame "
                        f"{KITTI_VELODYNE_HEIGHT} m up; .npy and .pcd files taken as already in the ego frame "
                        "(x forward, y left, z up, metres, origin on the ground)")
    p.add_argument("--intensity-scale", type=intensity_scale, default=None, metavar="FACTOR|auto",
                   help="factor that brings the files' intensity to the model's 0-255 scale, or auto (x 255 for a "
                        "file whose intensities all lie in 0-1, x 1 within 0-255, else an error). Default: 255 "
                        "for kitti (reflectance 0-1), 1 for the others (taken as 0-255)")


def folder_frames(source: Path, args: argparse.Namespace, hz: float = 10.0) -> FolderFrames:
    """The folder (or file) input read as ``add_point_file_options`` says."""
    return FolderFrames(source, hz, format=args.format, lidar_to_ego=args.lidar_to_ego,
                        intensity_scale=args.intensity_scale)


def refuse_point_file_options(args: argparse.Namespace, source: Path) -> None:
    """A dataroot carries its own calibration and format: the point file options would be ignored."""
    given = [f"--{name.replace('_', '-')}" for name, default in
             (("format", "auto"), ("lidar_to_ego", None), ("intensity_scale", None)) if getattr(args, name) != default]
    if given:
        raise ConfigError(f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to a folder of point files; "
                          f"{source} is a nuScenes dataroot, read with its own calibrated_sensor table")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="nuScenes-schema dataroot, or a folder of point files (or one file): .pcd.bin, "
                                 ".bin (KITTI), .npy, .pcd; how they are read: --format, --lidar-to-ego, "
                                 "--intensity-scale")
    p.add_argument("--checkpoint", default=str(SHIPPED_WEIGHTS),
                   help="model weights NAME.safetensors (default: the shipped ehope_tiny weights, package data)")
    p.add_argument("--config", default=None, help="model config YAML (default: stored with the checkpoint)")
    p.add_argument("--out", required=True, help="output folder for detections.json")
    p.add_argument("--version", default="v1.0-ehope", help="dataset version folder of a dataroot (default: %(default)s)")
    p.add_argument("--split", default=None, help="split of a dataroot (default: every scene)")
    p.add_argument("--hz", type=argtypes.float_in(0.01, 1000.0), default=None,
                   help="frame rate of a folder input, for tracking, more than 0.01 and at most 1000 "
                        "(default: 10; a dataroot's frames carry their own timestamps)")
    p.add_argument("--tracker", choices=(*TRACKER_KINDS, "none"), default="hope",
                   help="tracker for track ids; bank: the detector's own instance ids (sparsedrive models) (default: %(default)s)")
    p.add_argument("--route", type=int, choices=(0, 1, 2), default=None, help="force one route (default: LID routing)")
    p.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    p.add_argument("--threads", type=argtypes.threads, default=None, help="torch CPU threads")
    p.add_argument("--max-frames", type=argtypes.positive_int, default=None, help="only the first N frames")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out folder")
    add_point_file_options(p)


def run(args: argparse.Namespace) -> int:
    import torch

    out = check_can_write(check_writable(args.out, args.force, kind="dir"))
    if args.threads:
        torch.set_num_threads(args.threads)
    source = Path(args.input)
    if not source.exists():
        raise DataError(f"input not found: {source}")
    if source.is_dir() and is_dataroot(source, args.version):
        if args.hz is not None:
            raise ConfigError("--hz sets the frame spacing of a folder of frame files; a dataroot's frames carry "
                              "their own timestamps")
        refuse_point_file_options(args, source)
        kind = "dataroot"
    else:
        if args.split is not None:
            raise ConfigError(f"--split {args.split} applies to a dataroot; {source} is a folder of frame files "
                              f"(no {args.version}/ table folder in it)")
        frames = folder_frames(source, args, 10.0 if args.hz is None else args.hz)  # checked before the model loads
        kind = "folder"
        print(f"reading {frames.describe()}")
    model, _, meta = load_model(args.checkpoint, args.config, args.device)
    sweeps = data_sweeps(meta)
    if kind == "dataroot":
        frames = NuScenesFrames(source, version=args.version, split=args.split, sweeps=sweeps, with_annotations=False)
    elif sweeps > 1:
        # A folder carries no ego poses, so past files cannot be moved into the current frame.
        print(f"note: {args.checkpoint} was trained on {sweeps} stacked sweeps; a folder gives one sweep "
              "per file (no ego poses to stack them with), so expect fewer detections and no velocity; a dataroot, "
              "or ehope.Pipeline with ego poses, stacks them")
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
        **({"input_points": frames.describe()} if kind == "folder" else {}),
        "frame": "ego (x forward, y left, z up; metres; yaw CCW from +x; size w, l, h)",
        "device": args.device, "threads": torch.get_num_threads(), "wall_s": round(wall, 2), "frames": records,
    }
    atomic_write_json(out / "detections.json", doc, indent=1)
    if kind == "dataroot" and args.split is not None and args.max_frames is None:
        write_nuscenes_results(frames.nusc, args.split, result.detections, out / "results_nusc.json", force=True)
    n_boxes = sum(len(r["boxes"]) for r in records)
    print(f"{len(records)} frames, {n_boxes} boxes in {wall:.1f} s -> {out / 'detections.json'}")
    return 0
