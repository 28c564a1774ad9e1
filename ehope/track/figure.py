"""The construction-zone case of the paper's Figure 6, as ``ehope memory-case``.

One scene is run twice through the same tracker and rule monitor, once with the Titans
LTM (``HOPETracker``: rules recalled from memory) and once memoryless
(``GreedyTracker``: rules only while the sign is seen). Three moments are drawn side by
side for each run — by default t = 0 s (sign seen), t ≈ 5 s (sign hidden by the truck)
and t ≈ 10 s (the end of the episode, no evidence left) — with the points (retroreflective
sign returns marked), the tracked boxes (memory-held ones flagged) and the rules each run
reports at that moment. The PNG shows whether the lane closure / speed limit survive.

Without a DATAROOT the command makes the paper's own script: the one-scene dataroot of
the simulator's ``construction_figure6_work_zone`` (a sign seen at 0 s, hidden by a truck
from 5 s, the ego at the zone start at 10 s) is generated once into ``--cache`` and reused,
and the moments are 0, 5 and 10 s. With a DATAROOT it draws ``--scene`` of that dataroot.

Detections are noisy ground truth (visible boxes + noise) unless a detection result file
is given; the sign itself is found from the raw points by :class:`RuleMonitor`. Only this
command's data preparation calls the simulator; the trackers and the rule monitor see
points, detections and poses alone.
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


def draw_case(runs: dict[str, list], moments: list[int], title: str, extent: float = 40.0, dpi: int = 120,
              view: tuple[float, float, float, float] | None = None) -> bytes:
    """PNG bytes: one row per run, one column per moment; ``extent`` metres around the ego,
    or ``view`` = (x_min, x_max, y_min, y_max) in the ego frame (e.g. a view ahead)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ehope.track.rules import RuleConfig
    from ehope.viz import draw_bev

    cfg = RuleConfig()
    # Panels keep the drawn area's aspect; a row is the panel plus its title and axis labels.
    row = 5.2 if view is None else 5.0 * (view[3] - view[2]) / (view[1] - view[0]) + 1.3
    fig = Figure(figsize=(5.0 * len(moments), row * len(runs)))
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(runs), len(moments), squeeze=False)
    for r, (name, seq) in enumerate(runs.items()):
        t0 = seq[0][0].timestamp
        for c, k in enumerate(moments):
            frame, tracked = seq[k]
            ax = axes[r][c]
            boxes = tracked.boxes
            draw_bev(frame.points, pred=boxes, ax=ax, extent=extent if view is None else max(map(abs, view)),
                     title=f"{name}  t = {(frame.timestamp - t0) / 1e6:.1f} s")
            if view is not None:
                ax.set_xlim(view[0], view[1])
                ax.set_ylim(view[2], view[3])
            if tracked.held.any():
                h = boxes.center[tracked.held]
                ax.scatter(h[:, 0], h[:, 1], s=90, facecolors="none", edgecolors="#d62728", linewidths=1.5,
                           label="memory-held")
            p = frame.points
            for rule in tracked.rules:  # where the rule's zone starts, in this ego frame
                inv = np.linalg.inv(frame.ego_to_global)
                xy = inv[:2, :2] @ np.asarray(rule.position) + inv[:2, 3]
                recalled = rule.source == "memory"
                ax.scatter([xy[0]], [xy[1]], marker="X", s=120, c="#9467bd" if recalled else "#ff7f0e",
                           edgecolors="k", zorder=4, label="rule zone (recalled)" if recalled else "rule zone (seen)")
            bright = p[(p[:, 3] >= cfg.sign_intensity) & (p[:, 2] >= cfg.sign_min_height)]
            if len(bright):  # drawn over the zone marker, which often stands on the sign
                ax.scatter(bright[:, 0], bright[:, 1], marker="*", s=60, c="#d62728", zorder=5, label="sign returns")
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


FIGURE6_CACHE = "runs/figure6/data"
FIGURE6_SCENE = "construction_figure6_work_zone"


def _kinds(rules) -> str:
    return ", ".join(f"{r.kind.replace('_', ' ')} ({'seen' if r.source == 'observed' else 'memory'})"
                     for r in rules) or "nothing"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataroot", nargs="?", default=None,
                        help="a long-tail dataroot (ehope simulate --suite longtail); omitted: the Figure-6 work "
                             "zone, generated once into --cache")
    parser.add_argument("--cache", default=None,
                        help=f"where the Figure-6 dataroot is generated and reused when DATAROOT is omitted "
                             f"(default {FIGURE6_CACHE})")
    parser.add_argument("--version", default="v1.0-ehope", help="dataset version folder (default v1.0-ehope)")
    parser.add_argument("--split", default="longtail", help="split holding the scene (default longtail)")
    parser.add_argument("--scene", default=None,
                        help="scene name, or a scenario named in the scene description (default: "
                             f"{FIGURE6_SCENE} without DATAROOT; occlusion_sign_truck_slow, a sign hidden by a truck, "
                             "with one)")
    parser.add_argument("--times", type=float, nargs=3, default=None,
                        help="the three moments, seconds from the scene start (default 0 5 10 without DATAROOT: "
                             "sign seen, hidden by the truck, ego at the zone; 0 5 8.5 with one: in "
                             "occlusion_sign_truck_slow the sign is seen for 0.5 s, then hidden until 8.8 s)")
    parser.add_argument("--detections", default="noisy-gt", help="'noisy-gt' or a devkit detection result JSON")
    parser.add_argument("--out", default="runs/figure6_memory_case.png", help="output PNG (a JSON of the rules is written beside it)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite existing outputs (and regenerate a --cache that holds other data)")
    parser.add_argument("--no-progress", action="store_true", help="hide the simulator's progress bar")


def run(args: argparse.Namespace) -> int:
    from ehope.data import NuScenesFrames
    from ehope.errors import ConfigError
    from ehope.eval.tracking import load_detection_file

    generated = args.dataroot is None
    if not generated and args.cache is not None:
        raise ConfigError("memory-case: give either DATAROOT or --cache (the generated Figure-6 data), not both")
    scene_arg = args.scene or (FIGURE6_SCENE if generated else "occlusion_sign_truck_slow")
    times = args.times or ([0.0, 5.0, 10.0] if generated else [0.0, 5.0, 8.5])
    out = check_writable(args.out, args.force)
    out_json = check_writable(Path(out).with_suffix(".json"), args.force)
    dataroot = args.dataroot
    if generated:
        from ehope.sim.dataset import figure6_dataroot  # data preparation only, not the perceiver

        dataroot = figure6_dataroot(args.cache or FIGURE6_CACHE, force=args.force, progress=not args.no_progress)
    frames = NuScenesFrames(dataroot, version=args.version, split=args.split, with_annotations=True)
    scene = resolve_scene(frames, scene_arg)
    refs = [frames.ref(i) for i in frames.frames_of_scene(scene)]
    duration = (refs[-1].timestamp - refs[0].timestamp) / 1e6
    bad = [t for t in times if not -0.05 <= t <= duration + 0.05]
    if bad:
        raise ConfigError(f"--times {bad[0]:g}: scene {scene} spans 0-{duration:.1f} s ({len(refs)} frames)")
    dets = "noisy-gt" if args.detections == "noisy-gt" else load_detection_file(args.detections, frames.nusc)
    runs = {"with memory (HOPE)": run_case(frames, scene, "hope", dets),
            "memoryless (CenterPoint-style)": run_case(frames, scene, "greedy", dets)}
    seq = next(iter(runs.values()))
    stamps = np.array([(f.timestamp - seq[0][0].timestamp) / 1e6 for f, _ in seq])
    moments = [int(np.argmin(np.abs(stamps - t))) for t in times]
    source = 'noisy ground-truth detections' if dets == 'noisy-gt' else args.detections
    if generated:
        k = moments[-1]
        reported = "; ".join(f"{name.split(' (')[0]}: {_kinds(s[k][1].rules)}" for name, s in runs.items())
        title = (f"Figure 6, {scene} ({scene_arg}): speed-limit sign seen at 0 s, hidden by a truck from 5 s, "
                 f"ego at the work zone at 10 s ({source})\nreported at t = {stamps[k]:.1f} s: {reported}")
    else:
        title = f"{scene} ({scene_arg}): sign seen, hidden, no evidence left ({source})"
    # The generated case looks ahead: the sign stands 41 m ahead at 0 s, the first cones 60-80 m.
    png = draw_case(runs, moments, title, view=(-20.0, 80.0, -30.0, 30.0) if generated else None)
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
