"""How well does a checkpoint predict the velocity of fast objects? A quick probe for training.

    python -m benchmarks.velocity_probe CKPT data/fresh --out results/model_v2/velocity_probe.json

On about ``--frames`` frames spread evenly over a split (stacked as the checkpoint records), every annotated box faster than ``--min-speed`` is matched to the nearest
predicted box (any class) within 2 m, and the prediction's velocity is compared with the
label: mean true and predicted speed, mean cosine and mean |cosine| of the two vectors (|cos|
near 1 with cos near 0: the axis is right and the sign a coin toss), the shares pointing the
right and the wrong way (cos > 0.7 / < −0.7), the speed error, the share of matched
headings flipped by more than 90°, the share of wrong-way boxes whose heading is flipped too
and the mean cosine of the predicted velocity with the predicted heading (both near 1: the
sign of the velocity is taken from the heading, i.e. from the shape). Much cheaper than ``ehope diagnose``; not a devkit metric.

``--lag zero`` / ``--lag reverse`` is a counterfactual: the same frames with the time-lag column
set to 0, or reversed (lag → max lag − lag, the oldest sweep becomes the key one, so a
prediction that reads the time order must turn round; matched within 8 m, since the boxes
move to the other end of the smear). A direction that does not change under either is read
from the shape, not from the time order of the sweeps.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
import torch

from ehope.io import atomic_write_json


LAG_MODES = ("keep", "zero", "reverse")


def with_lag(frame, mode: str):
    """``frame`` with its time-lag column kept, zeroed or reversed (see the module docstring)."""
    if mode == "keep" or frame.points.shape[1] < 5:
        return frame
    points = frame.points.copy()
    lag = points[:, 4]
    points[:, 4] = 0.0 if mode == "zero" else np.where(lag >= 0, lag.max() - lag, lag)
    return dataclasses.replace(frame, points=points)


def probe(model, frames, count: int, min_speed: float, lag: str = "keep") -> dict:
    true_speed, pred_speed, cosine, flipped, along_heading = [], [], [], [], []
    radius = 8.0 if lag == "reverse" else 2.0
    for i in range(0, len(frames), max(1, len(frames) // count)):
        frame = with_lag(frames[i], lag)
        with torch.no_grad():
            det = model.predict([frame])[0]
        gt, pred = frame.boxes, det.boxes
        if gt is None or len(pred) == 0:
            continue
        for j in range(len(gt)):
            v = gt.velocity[j]
            speed = float(np.hypot(*v))
            if not np.isfinite(speed) or speed < min_speed:
                continue
            dist = np.hypot(*(pred.center[:, :2] - gt.center[j, :2]).T)
            k = int(np.argmin(dist))
            if dist[k] > radius:
                continue
            pv = pred.velocity[k]
            ps = float(np.hypot(*pv))
            true_speed.append(speed)
            pred_speed.append(ps)
            cosine.append(float(pv @ v / (ps * speed + 1e-9)))
            flipped.append(abs((pred.yaw[k] - gt.yaw[j] + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2)
            along_heading.append(float(pv @ np.array([np.cos(pred.yaw[k]), np.sin(pred.yaw[k])]) / (ps + 1e-9)))
    t, p, c, f = np.asarray(true_speed), np.asarray(pred_speed), np.asarray(cosine), np.asarray(flipped, bool)
    if len(t) == 0:
        return {"matched": 0}
    return {"matched": int(len(t)), "true_speed": float(t.mean()), "pred_speed": float(p.mean()),
            "cos": float(c.mean()), "abs_cos": float(np.abs(c).mean()), "right_way": float(np.mean(c > 0.7)),
            "wrong_way": float(np.mean(c < -0.7)), "speed_error": float(np.abs(t - p).mean()),
            "heading_flipped": float(f.mean()),
            # Is the sign read from the heading (the shape)? Wrong-way boxes that are also flipped,
            # and the cosine between the predicted velocity and the predicted heading.
            "wrong_way_also_flipped": float(f[c < -0.7].mean()) if (c < -0.7).any() else 0.0,
            "cos_velocity_heading": float(np.mean(along_heading))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="weights, NAME.safetensors beside its NAME.json")
    parser.add_argument("dataroot", help="a dataroot with ground truth (e.g. `ehope simulate --seed 2027`)")
    parser.add_argument("--split", default="synth_train")
    parser.add_argument("--frames", type=int, default=30, help="frames, spread over the split (default: 30)")
    parser.add_argument("--min-speed", type=float, default=5.0, help="m/s (default: 5)")
    parser.add_argument("--lag", choices=LAG_MODES, default="keep",
                        help="time-lag column: as read, set to 0, or reversed (a counterfactual; default: keep)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="JSON file to write (default: print only)")
    args = parser.parse_args(argv)
    from ehope.data import NuScenesFrames
    from ehope.engine.inference import data_sweeps, load_model

    torch.set_num_threads(args.threads)
    model, _, meta = load_model(args.checkpoint)
    model.eval()
    sweeps = data_sweeps(meta)
    frames = NuScenesFrames(args.dataroot, "v1.0-ehope", split=args.split, sweeps=sweeps, with_annotations=True)
    result = {"checkpoint": str(args.checkpoint), "split": args.split, "sweeps": sweeps, "min_speed": args.min_speed,
              "lag": args.lag, **probe(model, frames, args.frames, args.min_speed, args.lag)}
    if result["matched"]:
        print(f"{args.checkpoint} (lag {args.lag}): {result['matched']} fast objects matched; speed true {result['true_speed']:.2f} / "
              f"pred {result['pred_speed']:.2f} m/s, cos {result['cos']:.2f}, |cos| {result['abs_cos']:.2f}, right / "
              f"wrong way {result['right_way']:.2f} / {result['wrong_way']:.2f}, speed error "
              f"{result['speed_error']:.2f}, headings flipped {result['heading_flipped']:.2f}")
    else:
        print(f"{args.checkpoint}: no fast object matched")
    if args.out:
        atomic_write_json(args.out, result, indent=2)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
