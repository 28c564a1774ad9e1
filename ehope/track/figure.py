"""The construction-sign case of the paper's Figure 6, as ``ehope memory-case``.

One scene is run twice through the same tracker and rule monitor, once with the Titans
LTM (``HOPETracker``: rules recalled from memory) and once memoryless
(``GreedyTracker``: rules only while the sign is seen). Three moments are drawn side by
side for each run — by default t = 0 s (sign seen), t ≈ 5 s (sign hidden by the truck)
and t ≈ 10 s (the end of the episode, no evidence left) — with the points (retroreflective
sign returns marked), the tracked boxes (memory-held ones flagged) and the rules each run
reports at that moment. The PNG shows whether the lane closure / speed limit survive.

Detections are noisy ground truth (visible boxes + noise) unless a detection result file
is given; the sign itself is found from the raw points by :class:`RuleMonitor`.
"""
from __future__ import annotations

import argparse
import io
from pathlib import Path

import numpy as np

from ehope.errors import DataError
from ehope.io import atomic_write_bytes, atomic_write_json, check_writable


def run_case(frames, scene: str, tracker_kind: str, detections="noisy-gt", seed: int = 0):
    """Per frame of ``scene``: (Frame, TrackedFrame) for one tracker."""
    from ehope.eval.tracking import NoisyGTConfig, noisy_gt_detections
    from ehope.structures import Boxes
    from ehope.track import make_tracker

    tracker = make_tracker(tracker_kind)
    rng = np.random.default_rng([seed, 0])
    out = []
    for i in frames.frames_of_scene(scene):
        f = frames[i]
        if detections == "noisy-gt":
            det = noisy_gt_detections(f.boxes, rng, NoisyGTConfig(seed=seed))
        else:
            det = detections.get(f.sample_token, Boxes.empty())
        out.append((f, tracker.update(det, f.ego_to_global, f.timestamp / 1e6, f.points)))
    return out


def _rule_text(rules) -> str:
    if not rules:
        return "no active rule"
    lines = []
    for r in rules:
        tag = "seen" if r.source == "observed" else f"memory {r.confidence:.2f}"
        if r.kind == "speed_limit":
            lines.append(f"speed limit {r.value:.0f} km/h ({tag})")
        else:
            lines.append(f"lane closure {'left' if r.value > 0 else 'right'} ({tag})")
    return "\n".join(lines)


def draw_case(runs: dict[str, list], moments: list[int], title: str, extent: float = 40.0, dpi: int = 120) -> bytes:
    """PNG bytes: one row per run, one column per moment."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ehope.track.rules import RuleConfig
    from ehope.viz import draw_bev

    cfg = RuleConfig()
    fig = Figure(figsize=(5.0 * len(moments), 5.2 * len(runs)))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(runs), len(moments), squeeze=False)
    for r, (name, seq) in enumerate(runs.items()):
        t0 = seq[0][0].timestamp
        for c, k in enumerate(moments):
            frame, tracked = seq[k]
            ax = axes[r][c]
            boxes = tracked.boxes
            draw_bev(frame.points, pred=boxes, ax=ax, extent=extent,
                     title=f"{name}  t = {(frame.timestamp - t0) / 1e6:.1f} s")
            if tracked.held.any():
                h = boxes.center[tracked.held]
                ax.scatter(h[:, 0], h[:, 1], s=90, facecolors="none", edgecolors="#d62728", linewidths=1.5,
                           label="memory-held")
            p = frame.points
            bright = p[(p[:, 3] >= cfg.sign_intensity) & (p[:, 2] >= cfg.sign_min_height)]
            if len(bright):
                ax.scatter(bright[:, 0], bright[:, 1], marker="*", s=60, c="#d62728", label="sign returns")
            for rule in tracked.rules:  # where the rule's zone starts, in this ego frame
                inv = np.linalg.inv(frame.ego_to_global)
                xy = inv[:2, :2] @ np.asarray(rule.position) + inv[:2, 3]
                ax.scatter([xy[0]], [xy[1]], marker="X", s=120, c="#ff7f0e", edgecolors="k",
                           label="rule zone (recalled)" if rule.source == "memory" else "rule zone (seen)")
            ax.text(0.02, 0.02, _rule_text(tracked.rules), transform=ax.transAxes, fontsize=9, va="bottom",
                    bbox={"boxstyle": "round", "fc": "white", "alpha": 0.85})
            handles, labels = ax.get_legend_handles_labels()
            uniq = dict(zip(labels, handles))
            if uniq:
                ax.legend(uniq.values(), uniq.keys(), loc="upper right", fontsize=7)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def resolve_scene(frames, wanted: str) -> str:
    """A scene name, or the scene whose description (nuScenes scene table) names ``wanted``."""
    names = frames.scene_names()
    if wanted in names:
        return wanted
    for rec in frames.nusc.scene:
        if rec["name"] in names and wanted in rec.get("description", "").replace(".", " ").split():
            return rec["name"]
    raise DataError(f"--scene {wanted!r}: no scene of that name or description in the split")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataroot", help="a long-tail dataroot (ehope simulate --suite longtail)")
    parser.add_argument("--version", default="v1.0-ehope", help="dataset version folder (default v1.0-ehope)")
    parser.add_argument("--split", default="longtail", help="split holding the scene (default longtail)")
    parser.add_argument("--scene", default="occlusion_sign_truck_slow",
                        help="scene name, or a scenario named in the scene description (default occlusion_sign_truck_slow: a sign hidden by a truck)")
    parser.add_argument("--times", type=float, nargs=3, default=[0.0, 5.0, 8.5],
                        help="the three moments, seconds from the scene start (default 0 5 8.5: in the default scene the "
                             "sign is seen for 0.5 s, then hidden until 8.8 s)")
    parser.add_argument("--detections", default="noisy-gt", help="'noisy-gt' or a devkit detection result JSON")
    parser.add_argument("--out", default="runs/figure6_memory_case.png", help="output PNG (a JSON of the rules is written beside it)")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")


def run(args: argparse.Namespace) -> int:
    from ehope.data import NuScenesFrames
    from ehope.eval.tracking import load_detection_file

    out = check_writable(args.out, args.force)
    out_json = check_writable(Path(out).with_suffix(".json"), args.force)
    frames = NuScenesFrames(args.dataroot, version=args.version, split=args.split, with_annotations=True)
    scene = resolve_scene(frames, args.scene)
    dets = "noisy-gt" if args.detections == "noisy-gt" else load_detection_file(args.detections, frames.nusc)
    runs = {"with memory (HOPE)": run_case(frames, scene, "hope", dets),
            "memoryless (CenterPoint-style)": run_case(frames, scene, "greedy", dets)}
    seq = next(iter(runs.values()))
    stamps = np.array([(f.timestamp - seq[0][0].timestamp) / 1e6 for f, _ in seq])
    moments = [int(np.argmin(np.abs(stamps - t))) for t in args.times]
    png = draw_case(runs, moments, f"{scene} ({args.scene}): sign seen, hidden, no evidence left "
                                   f"({'noisy ground-truth detections' if dets == 'noisy-gt' else args.detections})")
    atomic_write_bytes(out, png)
    summary = {name: [{"t": float(stamps[k]), "rules": [r.to_dict() for r in s[k][1].rules],
                       "held": int(s[k][1].held.sum())} for k in moments] for name, s in runs.items()}
    atomic_write_json(out_json, summary, indent=2)
    for name, rows in summary.items():
        for row in rows:
            kinds = ", ".join(f"{r['kind']}={r['value']:.0f} ({r['source']})" for r in row["rules"]) or "none"
            print(f"{name:32s} t={row['t']:5.1f}s  rules: {kinds}")
    print(f"wrote {out} and {out_json}")
    return 0
