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

from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, check_writable
from ehope.structures import DETECTION_CLASSES, Frame
from ehope import argtypes
from ehope.paths import SHIPPED_WEIGHTS

ROUTE_NAMES = ("shallow", "medium", "deep")
FRAME_SUFFIXES = (".pcd.bin", ".npy")


def read_frame_file(path: Path) -> np.ndarray:
    """(N, 5) float32 points (x, y, z, intensity, time lag) from a ``.pcd.bin`` or ``.npy`` file."""
    from ehope.data import read_pcd_bin

    if path.name.endswith(".pcd.bin"):
        pts = read_pcd_bin(path).copy()
        pts[:, 4] = 0.0  # ring index → time lag 0 (a single sweep)
        return pts
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as err:
        # numpy's own words ("Cannot load file containing pickled data") say what it refused, not why:
        # a file that is not in .npy format at all (text, another binary) ends up there too.
        with open(path, "rb") as fh:
            magic = fh.read(6)
        if magic != b"\x93NUMPY" and not magic.startswith(b"PK"):
            raise DataError(f"{path} is not a NumPy .npy file (no .npy header); expected an (N, 3|4|5) float "
                            "array saved with numpy.save") from None
        raise DataError(f"cannot read {path} as a numpy array: {err}") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive under a .npy name
        arr.close()
        raise DataError(f"{path} is an .npz archive of several arrays, not one (N, 3|4|5) .npy array")
    if arr.ndim != 2 or arr.shape[1] not in (3, 4, 5) or not np.issubdtype(arr.dtype, np.number):
        raise DataError(f"{path}: expected a numeric (N, 3|4|5) array of x, y, z[, intensity[, time lag]], "
                        f"got {arr.dtype} {arr.shape}")
    pts = np.zeros((len(arr), 5), np.float32)
    pts[:, : arr.shape[1]] = arr
    finite = np.isfinite(pts).all(axis=1)
    return np.ascontiguousarray(pts[finite])


class FolderFrames:
    """A folder of frame files as one scene (the interface ``run_inference`` needs)."""

    def __init__(self, folder: str | Path, hz: float = 10.0):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DataError(f"input folder not found: {self.folder}")
        if not hz > 0:
            raise ConfigError(f"--hz must be > 0, got {hz}")
        self.files = sorted(p for p in self.folder.iterdir() if p.is_file() and p.name.endswith(FRAME_SUFFIXES))
        if not self.files:
            versions = sorted(d.name for d in self.folder.glob("v1.0-*") if d.is_dir())
            if versions:  # a dataroot, asked for a version it does not have
                raise DataError(f"{self.folder} is a nuScenes dataroot without the requested --version folder; "
                                f"versions there: {', '.join(versions)}")
            raise DataError(f"{self.folder} holds no .pcd.bin or .npy frames (and is not a nuScenes dataroot)")
        self.hz = hz
        self.scene = self.folder.name or "frames"

    def __len__(self) -> int:
        return len(self.files)

    def scene_names(self) -> list[str]:
        return [self.scene]

    def frames_of_scene(self, name: str) -> list[int]:
        return list(range(len(self.files)))

    def __getitem__(self, i: int) -> Frame:
        path = self.files[i]
        return Frame(
            points=read_frame_file(path), timestamp=int(round(i * 1e6 / self.hz)), ego_to_global=np.eye(4),
            lidar_to_ego=np.eye(4), sample_token=path.name, scene_token=self.scene, scene_name=self.scene,
            frame_index=i, boxes=None,
        )


def is_dataroot(path: Path, version: str) -> bool:
    return (path / version).is_dir()


def _box_records(tracked, det_boxes) -> list[dict]:
    boxes = tracked.boxes if tracked is not None else det_boxes
    held = tracked.held if tracked is not None else np.zeros(len(boxes), bool)
    return [
        {
            "center": [round(float(v), 3) for v in boxes.center[k]],
            "size": [round(float(v), 3) for v in boxes.size[k]],
            "yaw": round(float(boxes.yaw[k]), 4),
            "velocity": [round(float(v), 3) for v in boxes.velocity[k]],
            "class": DETECTION_CLASSES[int(boxes.label[k])],
            "score": round(float(boxes.score[k]), 4),
            "track_id": int(boxes.track_id[k]),
            "held": bool(held[k]),
        }
        for k in range(len(boxes))
    ]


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
                   help="model weights (default: the shipped weights/ehope_tiny.safetensors of this checkout)")
    p.add_argument("--config", default=None, help="model config YAML (default: stored with the checkpoint)")
    p.add_argument("--out", required=True, help="output folder for detections.json")
    p.add_argument("--version", default="v1.0-ehope", help="dataset version folder of a dataroot (default: %(default)s)")
    p.add_argument("--split", default=None, help="split of a dataroot (default: every scene)")
    p.add_argument("--hz", type=argtypes.float_in(0.01, 1000.0), default=None,
                   help="frame rate of a folder input, for tracking, more than 0.01 and at most 1000 "
                        "(default: 10; a dataroot's frames carry their own timestamps)")
    p.add_argument("--tracker", choices=("hope", "greedy", "kalman", "none"), default="hope", help="tracker for track ids (default: %(default)s)")
    p.add_argument("--route", type=int, choices=(0, 1, 2), default=None, help="force one route (default: LID routing)")
    p.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    p.add_argument("--threads", type=argtypes.positive_int, default=None, help="torch CPU threads")
    p.add_argument("--max-frames", type=argtypes.positive_int, default=None, help="only the first N frames")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out folder")


def run(args: argparse.Namespace) -> int:
    import torch

    from ehope.evaluate import data_sweeps, load_model, make_trackers, run_inference

    out = check_writable(args.out, args.force, kind="dir")
    if args.threads:
        torch.set_num_threads(args.threads)
    source = Path(args.input)
    if not source.exists():
        raise DataError(f"input not found: {source}")
    model, config, meta = load_model(args.checkpoint, args.config, args.device)
    if source.is_dir() and is_dataroot(source, args.version):
        from ehope.data import NuScenesFrames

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
        from ehope.eval.detection import write_nuscenes_results

        if args.split is not None and args.max_frames is None:
            write_nuscenes_results(frames.nusc, args.split, result.detections, out / "results_nusc.json", force=True)
    n_boxes = sum(len(r["boxes"]) for r in records)
    print(f"{len(records)} frames, {n_boxes} boxes in {wall:.1f} s -> {out / 'detections.json'}")
    return 0
