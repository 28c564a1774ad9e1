"""The main job on the embedded world: ``ehope demo --out runs/demo`` (``make demo``).

Steps, each a function of a ``DemoContext`` that records what it wrote:

1. ``step_dataset``  — generate a small long-tail data set, one scripted scenario per scene
   family (highway, urban, intersection, construction zone, adverse weather, occlusion
   case) with a reduced sensor, unless it is already there (generation is resumable);
2. ``step_load``     — open it through nuscenes-devkit and load every frame as the training
   and evaluation code will (``NuScenesFrames``), counting points and boxes;
3. ``step_summary``  — the summary table (markdown + JSON) with occlusion events from the
   side table;
4. ``step_pictures`` — a BEV PNG per scene family and one GIF around an occlusion of an
   annotated object (the scripted occlusion case when present).

A later step (run the trained detector, score it with ``ehope.eval.detection``) is one more
function appended to ``STEPS``. ``manifest.json`` lists outputs and step timings.
"""
from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ehope.errors import ConfigError
from ehope.io import OutputExistsError, atomic_write_json

# One scripted long-tail scenario per scene family; the occlusion case is a parked car
# hidden by a passing truck for more than 5 s (an Occ-Track event).
DEMO_SCENARIOS = (
    "highway_dense_lane_changes",
    "urban_busy_sidewalks",
    "intersection_busy_crosswalks",
    "construction_left_lane_closed",
    "weather_heavy_rain_urban",
    "occlusion_parked_car_truck",
)
GIF_FAMILY = "occlusion"


@dataclass
class DemoConfig:
    out: Path = Path("runs/demo")
    scenarios: tuple[str, ...] = DEMO_SCENARIOS
    frames: int = 100  # per scene, 10 s at 10 Hz: long enough for a >= 5 s occlusion
    beams: int = 16  # reduced sensor: the demo has to run in about a minute on 2 cores
    azimuth_steps: int = 500
    seed: int = 0
    gif_frames: int = 60
    gif_stride: int = 2  # every 2nd frame: 5 fps of scene time at 10 Hz, half the file size
    force: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.frames < 2:
            raise ConfigError(f"demo: --frames must be at least 2, got {self.frames}")


@dataclass
class DemoContext:
    config: DemoConfig
    dataroot: Path | None = None
    version: str = "v1.0-ehope"
    split: str = "longtail"
    frames: object = None  # NuScenesFrames once loaded
    outputs: dict[str, str] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    facts: dict[str, object] = field(default_factory=dict)


def log(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


def step_dataset(ctx: DemoContext) -> None:
    from ehope.io import read_json
    from ehope.sim import generate_dataset
    from ehope.sim.dataset import plan_suite
    from ehope.sim.lidar import LidarConfig

    cfg = ctx.config
    root = cfg.out / "data"
    lidar = LidarConfig(beams=cfg.beams, azimuth_steps=cfg.azimuth_steps)
    ctx.dataroot = root
    ctx.outputs["dataroot"] = str(root)
    manifest = root / ".ehope_sim" / "manifest.json"
    if manifest.is_file():
        old = read_json(manifest, "simulator manifest")
        wanted = {"suite": "longtail", "frames": cfg.frames, "seed": cfg.seed,
                  "scenes": [p.name for p in plan_suite("longtail", None, cfg.seed, list(cfg.scenarios))],
                  "beams": cfg.beams, "azimuth_steps": cfg.azimuth_steps}
        found = {"suite": old.get("suite"), "frames": old.get("frames"), "seed": old.get("seed"),
                 "scenes": old.get("scenes"), "beams": old.get("lidar", {}).get("beams"),
                 "azimuth_steps": old.get("lidar", {}).get("azimuth_steps")}
        if old.get("complete") and found == wanted:
            log(f"reusing the data set in {root}")
            return
        if old.get("complete"):
            diff = ", ".join(f"{k} {found[k]} (wanted {wanted[k]})" for k in wanted if found[k] != wanted[k])
            raise ConfigError(f"{root} holds a data set made with other settings: {diff}; "
                              "remove it or choose another --out")
    log(f"data set: {len(cfg.scenarios)} long-tail scenarios (one per family) x {cfg.frames} frames, "
        f"{cfg.beams}-beam LiDAR -> {root}")
    generate_dataset(root, "longtail", frames=cfg.frames, seed=cfg.seed, lidar=lidar, progress=cfg.progress,
                     scenarios=list(cfg.scenarios))


def step_load(ctx: DemoContext) -> None:
    import numpy as np
    from tqdm import tqdm

    from ehope.data import NuScenesFrames

    ctx.frames = NuScenesFrames(ctx.dataroot, ctx.version, split=ctx.split)
    points, boxes, dropped = [], [], 0
    for frame in tqdm(ctx.frames, desc="load frames (devkit)", unit="frame", disable=not ctx.config.progress,
                      leave=False):
        points.append(frame.num_points)
        boxes.append(len(frame.boxes))
        dropped += frame.meta["nonfinite_dropped"]
    ctx.facts.update(frames_loaded=len(ctx.frames), mean_points=float(np.mean(points)),
                     mean_boxes=float(np.mean(boxes)), nonfinite_dropped=int(dropped))
    log(f"loaded {len(ctx.frames)} frames through nuscenes-devkit: {np.mean(points):,.0f} points and "
        f"{np.mean(boxes):.1f} boxes per frame")


def step_summary(ctx: DemoContext) -> None:
    from ehope.summary import summarize_dataset, write_summary

    summary = summarize_dataset(ctx.dataroot, ctx.version, ctx.split, nusc=ctx.frames.nusc)
    md, js = write_summary(summary, ctx.config.out, force=True)
    ctx.outputs.update(summary_md=str(md), summary_json=str(js))
    print(summary.to_markdown())


def step_pictures(ctx: DemoContext) -> None:
    from ehope.data.side_table import load_side_table
    from ehope.viz import draw_bev, frame_title, write_gif

    cfg, frames = ctx.config, ctx.frames
    side = load_side_table(ctx.dataroot)
    family_of = {sc.scene_name: sc.family for sc in side.scenes}
    scenario_of = {sc.scene_name: sc.scenario for sc in side.scenes}
    pictures = cfg.out / "pictures"
    pictures.mkdir(parents=True, exist_ok=True)
    done = set()
    for name in frames.scene_names():
        family = family_of.get(name, "unknown")
        if family in done:
            continue
        done.add(family)
        indices = frames.frames_of_scene(name)
        frame = frames[indices[len(indices) // 2]]
        out = pictures / f"bev_{family}.png"
        draw_bev(frame.points, frame.boxes, title=frame_title(frame, prefix=f"{family}: {scenario_of.get(name, '')}"),
                 out=out, force=True).clear()
        ctx.outputs[f"bev_{family}"] = str(out)
        log(f"wrote {out}")
    # The GIF shows an occlusion of an annotated object (its box fades while no LiDAR point
    # reaches it); without one, the occlusion-family scene from its start.
    in_split = set(frames.scene_names())
    hidden = [o for o in side.occlusion_intervals if o.annotated and o.scene_name in in_split]
    if hidden:
        # The scripted occlusion case first, else the longest occlusion anywhere.
        ev = max(hidden, key=lambda o: (family_of.get(o.scene_name) == GIF_FAMILY, o.duration_s))
        gif_scene = ev.scene_name
        scene_idx = frames.frames_of_scene(gif_scene)
        first = frames.index_of(ev.last_visible_sample) - scene_idx[0]
        start = max(0, first - 10)
        indices = scene_idx[start:start + cfg.gif_frames:cfg.gif_stride]
        note = f"{ev.category} hidden {ev.duration_s:.1f} s (faded box)"
    else:
        gif_scene = next((n for n in frames.scene_names() if family_of.get(n) == GIF_FAMILY), frames.scene_names()[-1])
        indices = frames.frames_of_scene(gif_scene)[: cfg.gif_frames: cfg.gif_stride]
        note = scenario_of.get(gif_scene, "")
    ctx.facts["gif_scene"] = gif_scene
    out = pictures / f"scene_{family_of.get(gif_scene, 'scene')}_{gif_scene}.gif"
    write_gif([frames[i] for i in indices], out, fps=5.0, force=True, progress=cfg.progress,
              prefix=f"{family_of.get(gif_scene, '')}: {note}")
    ctx.outputs["gif"] = str(out)
    log(f"wrote {out} ({len(indices)} frames)")


STEPS: list[tuple[str, Callable[[DemoContext], None]]] = [
    ("dataset", step_dataset),
    ("load", step_load),
    ("summary", step_summary),
    ("pictures", step_pictures),
]


def run_demo(config: DemoConfig) -> DemoContext:
    """Run every step in order; writes ``manifest.json`` into ``config.out`` at the end."""
    manifest = config.out / "manifest.json"
    if manifest.exists() and not config.force:
        raise OutputExistsError(f"{config.out} already holds a demo run ({manifest.name}); pass --force to redo "
                                "the summary and pictures (the data set is reused)")
    ctx = DemoContext(config)
    start = time.perf_counter()
    for name, step in STEPS:
        t0 = time.perf_counter()
        step(ctx)
        ctx.timings[name] = round(time.perf_counter() - t0, 2)
    ctx.timings["total"] = round(time.perf_counter() - start, 2)
    atomic_write_json(manifest, {"config": {**asdict(config), "out": str(config.out)}, "outputs": ctx.outputs,
                                 "timings_s": ctx.timings, "facts": ctx.facts}, indent=2)
    log(f"done in {ctx.timings['total']:.0f} s: summary {ctx.outputs.get('summary_md')}, pictures in "
        f"{config.out / 'pictures'}")
    return ctx


# --- the ``ehope demo`` command ------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=DemoConfig.frames,
                        help="frames per scene of the generated data set (default: %(default)s)")
    parser.add_argument("--beams", type=int, default=DemoConfig.beams,
                        help="LiDAR beams of the generated data set (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=DemoConfig.seed, help="simulator seed (default: %(default)s)")
    parser.add_argument("--force", action="store_true",
                        help="redo the summary and pictures in an --out that already has them (the data set is reused)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    run_demo(DemoConfig(out=Path(args.out), frames=args.frames, beams=args.beams, seed=args.seed, force=args.force,
                        progress=not args.no_progress))
    return 0
