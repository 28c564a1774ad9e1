"""Do stacked sweeps show an object's motion? The input-side check behind velocity regression.

    python -m benchmarks.sweep_motion data/fresh results/model_v2/sweep_motion.json

For every annotated box moving faster than ``--min-speed`` in every 7th frame of a split
(3 stacked sweeps, as the v2 recipe), the points above the box's bottom (+0.3 m) within its
half-diagonal + 0.3 m + v·Δt of its centre are split by sweep; the centroid of the oldest
sweep's points (lag Δt) minus that of the key sweep's, projected on the expected displacement
−v·Δt, gives a ratio: 1 when the old sweep sits where the object was, 0 when the sweeps show no
motion. The cut around the current box drops part of the old sweep's points, so ratios below 1
are expected even for exact data. Prints and writes the median ratio and error, and the share of those boxes whose heading points
against their velocity. With ``--train-augment GT_DATABASE`` the frames are the training items
instead (the v2 augmentations and ground-truth pasting, epoch 3): whether what the model is
taught is consistent.

    python -m benchmarks.sweep_motion data/train results/model_v2/sweep_motion_train.json \
        --train-augment data/train_gt.npz --stride 61 --classes car
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from ehope.io import atomic_write_json


def motion_ratios(frames, min_speed: float, stride: int, labels=None) -> np.ndarray:
    """(speed, shift ratio, |shift − expected| m, heading against velocity) per moving box."""
    rows = []
    for i in range(0, len(frames), stride):
        f = frames[i]
        p, b = f.points, f.boxes
        if b is None or len(b) == 0:
            continue
        lags = np.unique(np.round(p[:, 4], 3))
        oldest = float(lags.max())
        if oldest <= 0:
            continue
        speed = np.hypot(*b.velocity.T)
        moving = speed > min_speed
        if labels is not None:
            moving &= np.isin(b.label, labels)
        for j in np.nonzero(moving)[0]:
            bottom = b.center[j, 2] - b.size[j, 2] / 2
            reach = np.hypot(*b.size[j, :2]) / 2 + 0.3 + speed[j] * oldest
            near = ((np.hypot(*(p[:, :2] - b.center[j, :2]).T) < reach) & (p[:, 2] > bottom + 0.3)
                    & (p[:, 2] < bottom + b.size[j, 2] + 0.2))
            key, old = near & (np.abs(p[:, 4]) < 1e-3), near & (np.abs(p[:, 4] - oldest) < 1e-3)
            if key.sum() < 15 or old.sum() < 15:
                continue
            shift = p[old, :2].mean(0) - p[key, :2].mean(0)
            expected = -b.velocity[j] * oldest
            heading = np.array([np.cos(b.yaw[j]), np.sin(b.yaw[j])])
            rows.append((speed[j], float(shift @ expected / (expected @ expected)),
                         float(np.linalg.norm(shift - expected)), float(heading @ b.velocity[j] < 0)))
    return np.asarray(rows).reshape(-1, 4)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot", help="an `ehope simulate` dataroot")
    parser.add_argument("out", help="JSON file to write")
    parser.add_argument("--split", default="synth_train")
    parser.add_argument("--sweeps", type=int, default=3)
    parser.add_argument("--min-speed", type=float, default=4.0, help="m/s (default: 4)")
    parser.add_argument("--stride", type=int, default=7, help="every Nth frame (default: 7)")
    parser.add_argument("--classes", default=None, help="comma-separated detection classes (default: all)")
    parser.add_argument("--train-augment", default=None, metavar="GT_DATABASE",
                        help="read the training items (v2 augmentations + pasting from this database) instead")
    args = parser.parse_args(argv)
    from ehope.data import NuScenesFrames
    from ehope.structures import DETECTION_CLASSES

    if args.train_augment:
        from ehope.engine.train_config import TrainAugment
        from ehope.engine.train_data import build_dataset

        frames = build_dataset(args.dataroot, "v1.0-ehope", args.split, args.sweeps, None,
                               TrainAugment(preset="v2", gt_database=args.train_augment), 0)
        frames.set_epoch(3)
    else:
        frames = NuScenesFrames(args.dataroot, "v1.0-ehope", split=args.split, sweeps=args.sweeps,
                                with_annotations=True)
    labels = None if args.classes is None else [DETECTION_CLASSES.index(c) for c in args.classes.split(",")]
    rows = motion_ratios(frames, args.min_speed, args.stride, labels)
    if len(rows) == 0:
        print("no moving object with enough points in both sweeps")
        return 1
    result = {"dataroot": str(args.dataroot), "split": args.split, "sweeps": args.sweeps, "min_speed": args.min_speed,
              "stride": args.stride, "objects": int(len(rows)), "median_speed": float(np.median(rows[:, 0])),
              "median_ratio": float(np.median(rows[:, 1])), "median_error_m": float(np.median(rows[:, 2])),
              "old_sweep_behind": float(np.mean(rows[:, 1] > 0)), "heading_against_velocity": float(np.mean(rows[:, 3])),
              "classes": args.classes, "train_augment": args.train_augment}
    print(f"{result['objects']} objects above {args.min_speed} m/s (median {result['median_speed']:.1f}): old-sweep "
          f"centroid shift / expected, median {result['median_ratio']:.2f}; |shift - expected| median "
          f"{result['median_error_m']:.2f} m; old sweep behind {result['old_sweep_behind']:.2f}; heading against "
          f"velocity {result['heading_against_velocity']:.2f}")
    atomic_write_json(args.out, result, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
