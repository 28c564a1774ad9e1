"""``ehope track DATAROOT``: run the trackers over a split, write their tracks, print Occ-Track.

Detections come from a devkit detection result file (``--detections``) or from noisy
ground truth, a stand-in for a detector that is reported as such; the work is
``ehope.metrics.tracking``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ehope.commands import argtypes
from ehope.data import NuScenesFrames
from ehope.data.side_table import load_side_table
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, check_writable
from ehope.metrics.occlusion import occlusion_metrics
from ehope.metrics.tracking import (
    NoisyGTConfig,
    evaluate_tracking,
    load_detection_file,
    run_tracking,
    tracking_results_json,
)
from ehope.track import TRACKERS


def check_detections(dets: dict, source) -> None:
    """Refuse detections with a non-finite centre, size, yaw or score, or a size <= 0: a NaN
    translation would otherwise enter the tracker's filters and corrupt its tracks silently.
    (Unknown velocities, NaN in devkit files, are zeroed by the reader.)"""
    for token, boxes in dets.items():
        for name in ("center", "size", "yaw", "score"):
            values = np.asarray(getattr(boxes, name), dtype=np.float64).reshape(len(boxes), -1)
            bad = ~np.isfinite(values).all(axis=1)
            if name == "size":
                bad |= ~(values > 0).all(axis=1)
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                field = {"center": "translation", "yaw": "rotation", "score": "detection_score"}.get(name, name)
                raise DataError(f"{source}: sample {token}: box {j} has a bad {field} "
                                f"{values[j].tolist()} (must be finite{', > 0' if name == 'size' else ''})")


# -- CLI: ehope track -------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataroot", help="nuScenes-schema dataroot (e.g. written by 'ehope simulate')")
    parser.add_argument("--version", default="v1.0-ehope", help="dataset version folder (default v1.0-ehope)")
    parser.add_argument("--split", default="longtail", help="split to track (default longtail)")
    parser.add_argument("--detections", default="noisy-gt",
                        help="'noisy-gt' (visible GT boxes + noise, drop-outs, false positives) or a devkit detection result JSON")
    parser.add_argument("--tracker", default="hope", choices=[*TRACKERS, "all"],
                        help="which tracker (default hope; 'all' runs the three)")
    parser.add_argument("--scenes", nargs="*", default=None, help="only these scene names")
    parser.add_argument("--no-points", action="store_true",
                        help="do not give the trackers the point cloud (no free-space test, no sign finder, no noise estimate)")
    parser.add_argument("--amota", action="store_true", help="also compute AMOTA/AMOTP with the devkit (needs motmetrics)")
    parser.add_argument("--out", default="runs/track", help="output folder for track JSON and metrics (default runs/track)")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the noisy-gt detections")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    kinds = list(TRACKERS) if args.tracker == "all" else [args.tracker]
    for name in [f"tracks_{k}.json" for k in kinds] + ["track_metrics.json"]:
        check_writable(out / name, args.force, kind="file")
    if args.scenes is not None and not args.scenes:
        raise ConfigError("--scenes needs at least one scene name (leave it out to track the whole split)")
    frames = NuScenesFrames(args.dataroot, version=args.version, split=args.split, with_annotations=True)
    # Occ-Track needs the simulator's side table: read it now, so a broken one fails before
    # any track file is written.
    load_side_table(args.dataroot)
    scenes = args.scenes
    if scenes:
        unknown = sorted(set(scenes) - set(frames.scene_names()))
        if unknown:
            raise DataError(f"--scenes: not in split {args.split}: {', '.join(unknown)}")
    if args.detections == "noisy-gt":
        dets = "noisy-gt"
        print("detections: noisy ground truth (visible boxes + noise, drop-outs, false positives), not a detector")
    else:
        dets = load_detection_file(args.detections, frames.nusc)
        check_detections(dets, args.detections)
        print(f"detections: {args.detections} ({len(dets)} samples)")
    summary = {}
    all_tracks = run_tracking(frames, kinds, dets, NoisyGTConfig(seed=args.seed), scenes, use_points=not args.no_points)
    for kind in kinds:
        tracks = all_tracks[kind]
        atomic_write_json(out / f"tracks_{kind}.json", {tok: tf.to_dict() for tok, tf in tracks.items()})
        report = occlusion_metrics(args.dataroot, tracks, args.version, scenes)
        summary[kind] = {"occlusion": report.to_dict()}
        print(f"{kind:7s} {report.summary()}")
        if args.amota:
            try:
                res_path = out / f"tracking_results_{kind}.json"
                atomic_write_json(res_path, tracking_results_json(frames.nusc, frames.sample_tokens(), tracks))
                amota = evaluate_tracking(args.dataroot, args.version, args.split, res_path, out / f"devkit_{kind}",
                                          scenes=scenes)
                summary[kind]["devkit"] = amota
                print(f"{'':7s} AMOTA {amota['amota']:.3f}  AMOTP {amota['amotp']:.3f}  IDS {amota['ids']}")
            except DataError as err:
                print(f"{'':7s} AMOTA skipped: {err}", file=sys.stderr)
    atomic_write_json(out / "track_metrics.json", summary, indent=2)
    print(f"wrote {out}/tracks_*.json and {out}/track_metrics.json")
    return 0
