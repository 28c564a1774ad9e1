"""The main job on the embedded world: ``ehope demo --out runs/demo`` (``make demo``).

Steps, each a function of a ``DemoContext`` that records what it wrote:

1. ``step_dataset``  — generate a small long-tail data set, one scripted scenario per scene
   family (highway, urban, intersection, construction zone, adverse weather, occlusion
   case) with the training sensor, unless it is already there (generation is resumable);
2. ``step_load``     — open it through nuscenes-devkit and load every frame as the training
   and evaluation code will (``NuScenesFrames``), counting points and boxes;
3. ``step_summary``  — the summary table (markdown + JSON) with occlusion events from the
   side table;
4. ``step_pictures`` — a BEV PNG per scene family and one GIF around an occlusion of an
   annotated object (the scripted occlusion case when present);
5. ``step_evaluate``  — Enhanced HOPE (adaptive LID routing, memory) with the shipped
   weights over every frame, scored by ``ehope.engine.evaluation.evaluate`` (the code path of
   ``ehope eval``, so the numbers agree): mAP, NDS, LT-mAP, Occ-Track / Occ-Recall for the
   HOPE tracker and the greedy / Kalman baselines, GFLOPs and latency per route, route
   shares; ``metrics.json`` and ``metrics.md``, the table printed;
6. ``step_detection_pictures`` — per scene family, the BEV of one frame with the scored
   detections over the ground truth, its route and d̂ in the title;
7. ``step_lid_figure`` — mean d̂ per scene family with τ1, τ2 (``ehope.metrics.lid_analysis``'s
   Figure-4 drawing, fed the d̂ the evaluation computed);

The checkpoint is loaded first (``step_weights``), so missing or wrong weights fail in a
second, before any data is generated. ``manifest.json`` lists outputs and step timings.
"""
from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ehope.commands import argtypes
from ehope.engine.inference import TRACKER_NAMES
from ehope.errors import ConfigError
from ehope.io import OutputExistsError, atomic_write_json, atomic_write_text
from ehope.structures import Boxes, Frame

# One scripted long-tail scenario per scene family; the occlusion case is a parked car
# hidden by a passing truck for more than 5 s (an Occ-Track event).
DEMO_SCENARIOS = (
    "highway_dense_lane_changes",
    "urban_busy_sidewalks",
    "intersection_busy_crosswalks",
    "construction_left_lane_closed",
    "weather_heavy_rain_urban",
    "occlusion_roadside_bus",
)
GIF_FAMILY = "occlusion"
from ehope.data import NuScenesFrames
from ehope.data.side_table import load_side_table
from ehope.data.summary import summarize_dataset, write_summary
from ehope.engine.evaluation import EvalOptions, evaluate, format_metrics
from ehope.engine.inference import load_model, sample_families
from ehope.errors import CheckpointError
from ehope.geometry import invert_transform, quaternion_to_yaw
from ehope.io import read_json
from ehope.lid.router import ROUTE_NAMES
from ehope.metrics.lid_analysis import column, draw_families
from ehope.resources import SHIPPED_WEIGHTS as DEFAULT_WEIGHTS  # noqa: E402
from ehope.sim import generate_dataset
from ehope.sim.dataset import dataset_manifest, manifest_differences, read_manifest
from ehope.sim.lidar import SENSORS, LidarConfig
from ehope.structures import CLASS_INDEX
from ehope.viz import draw_bev, frame_title, write_gif


@dataclass
class DemoConfig:
    out: Path = Path("runs/demo")
    scenarios: tuple[str, ...] = DEMO_SCENARIOS
    frames: int = 100  # per scene, 10 s at 10 Hz: the scripted occlusions (about 5.8 s each) and their aftermath
    sensor: str = "nuscenes"  # the sensor the shipped weights were trained on (no domain shift)
    beams: int | None = None  # None: the sensor's (32); docs/demo.md gives the demo's run time
    azimuth_steps: int | None = None  # None: the sensor's
    seed: int = 0
    gif_frames: int = 60
    gif_stride: int = 2  # every 2nd frame: 5 fps of scene time at 10 Hz, half the file size
    force: bool = False
    progress: bool = True
    model: bool = True  # run the model steps (weights, evaluate, detection pictures, LID figure)
    weights: Path = DEFAULT_WEIGHTS  # NAME.safetensors; NAME.json beside it holds the config
    trackers: tuple[str, ...] = TRACKER_NAMES
    threads: int | None = None  # torch CPU threads (None: torch's choice, stated in the table)
    # Scenes dealt to N processes of 1 thread each (ehope eval --workers): on a 2-core machine
    # this halves the model pass, and on a loaded one it avoids intra-op threads stalling on
    # each other.
    workers: int = 2
    warmup: int = 3  # frames left out of the latency medians
    picture_score: float = 0.3  # detections drawn in the BEV pictures (all of them are scored)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.weights = Path(self.weights)
        if self.frames < 2:
            raise ConfigError(f"demo: --frames must be at least 2, got {self.frames}")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"demo: --threads must be at least 1, got {self.threads}")
        if self.workers < 1:
            raise ConfigError(f"demo: --workers must be at least 1, got {self.workers}")


@dataclass
class DemoContext:
    config: DemoConfig
    dataroot: Path | None = None
    version: str = "v1.0-ehope"
    split: str = "longtail"
    frames: object = None  # NuScenesFrames once loaded
    model: object = None  # (model, model_config, meta) from ehope.commands.eval.load_model
    metrics: dict | None = None  # what ehope.commands.eval.evaluate returned
    outputs: dict[str, str] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    facts: dict[str, object] = field(default_factory=dict)


def log(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


def step_dataset(ctx: DemoContext) -> None:
    """Generate ``OUT/data``; a finished one with the demo's settings is reused, an unfinished
    one resumed. A finished one made with other settings is refused (``--force`` redoes the
    outputs, never a finished data set); an unfinished one of other settings is refused
    unless ``--force``, which regenerates it (the simulator deletes only the files it wrote).
    A finished one that differs only in its world version was made by an older ehope with
    the demo's own settings: ``--force`` regenerates it as the current world."""

    cfg = ctx.config
    root = cfg.out / "data"
    given = {"beams": cfg.beams, "azimuth_steps": cfg.azimuth_steps}
    lidar = LidarConfig.preset(cfg.sensor, **{k: v for k, v in given.items() if v is not None})
    ctx.dataroot = root
    ctx.outputs["dataroot"] = str(root)
    wanted = dataset_manifest("longtail", frames=cfg.frames, seed=cfg.seed, lidar=lidar, scenarios=list(cfg.scenarios))
    old = read_manifest(root) if root.is_dir() else None
    diffs = manifest_differences(old, wanted) if old is not None else []
    if old is not None:
        if not diffs and old.get("complete"):
            log(f"reusing the data set in {root}")
            return
        if not diffs:
            log(f"resuming the unfinished data set in {root}")
        elif old.get("complete") and not (cfg.force and all(d.startswith("world ") for d in diffs)):
            hint = ("pass --force to regenerate it" if all(d.startswith("world ") for d in diffs)
                    else "remove it or choose another --out")
            raise ConfigError(f"{root} holds a data set made with other settings: {'; '.join(diffs)}; {hint}")
        elif not cfg.force:
            raise ConfigError(f"{root} holds an unfinished data set made with other settings: {'; '.join(diffs)}; "
                              "pass --force to regenerate it, or choose another --out")
        else:
            state = "a data set of an older world" if old.get("complete") else "an unfinished data set made with other settings"
            log(f"--force: regenerating {root} ({state}: {'; '.join(diffs)})")
    log(f"data set: {len(cfg.scenarios)} long-tail scenarios (one per family) x {cfg.frames} frames, "
        f"{lidar.beams}-beam {cfg.sensor} LiDAR -> {root}")
    # force only replaces a data set of other settings (or a folder without one); a matching
    # unfinished one is resumed, not thrown away.
    generate_dataset(root, "longtail", frames=cfg.frames, seed=cfg.seed, lidar=lidar, progress=cfg.progress,
                     scenarios=list(cfg.scenarios), force=cfg.force and (old is None or bool(diffs)))


def step_load(ctx: DemoContext) -> None:
    import numpy as np
    from tqdm import tqdm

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

    summary = summarize_dataset(ctx.dataroot, ctx.version, ctx.split, nusc=ctx.frames.nusc)
    md, js = write_summary(summary, ctx.config.out, force=True)
    ctx.outputs.update(summary_md=str(md), summary_json=str(js))
    print(summary.to_markdown())


def family_middle_frames(frames, side) -> list[tuple[str, str, Frame]]:
    """(family, scene name, middle frame) for the first scene of each scene family."""
    family_of = {sc.scene_name: sc.family for sc in side.scenes}
    picked, done = [], set()
    for name in frames.scene_names():
        family = family_of.get(name, "unknown")
        if family not in done:
            done.add(family)
            indices = frames.frames_of_scene(name)
            picked.append((family, name, frames[indices[len(indices) // 2]]))
    return picked


def step_pictures(ctx: DemoContext) -> None:

    cfg, frames = ctx.config, ctx.frames
    side = load_side_table(ctx.dataroot)
    family_of = {sc.scene_name: sc.family for sc in side.scenes}
    scenario_of = {sc.scene_name: sc.scenario for sc in side.scenes}
    pictures = cfg.out / "pictures"
    pictures.mkdir(parents=True, exist_ok=True)
    for family, name, frame in family_middle_frames(frames, side):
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


def step_weights(ctx: DemoContext) -> None:
    """Load the shipped checkpoint first: missing or wrong weights are a one-line error now."""

    cfg = ctx.config
    if not cfg.weights.is_file():
        raise CheckpointError(f"demo: weights not found: {cfg.weights} (the package ships them as "
                              "ehope/resources/weights/ehope_tiny.safetensors; pass --weights PATH)")
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    ctx.model = load_model(cfg.weights, device="cpu")
    model, model_config, meta = ctx.model
    if model_config.routing.mode != "lid" or model.router is None:
        raise CheckpointError(f"demo: {cfg.weights} routes with {model_config.routing.mode!r}; the demo runs "
                              "Enhanced HOPE with adaptive LID routing (routing.mode: lid)")
    ctx.facts.update(weights=str(cfg.weights), config_name=model_config.name, trained_step=meta and meta.step,
                     tau1=float(model.router.tau1), tau2=float(model.router.tau2),
                     memory=getattr(model, "memory", None) is not None)
    log(f"model {model_config.name} ({model_config.interaction.kind}, LID routing, τ1 {model.router.tau1:.2f}, "
        f"τ2 {model.router.tau2:.2f}, memory {'on' if ctx.facts['memory'] else 'off'}) from {cfg.weights}")


def step_evaluate(ctx: DemoContext) -> None:
    """Score the model over the demo split with ``ehope.commands.eval`` (the ``ehope eval`` path)."""
    import torch

    cfg = ctx.config
    model, model_config, meta = ctx.model
    opts = EvalOptions(checkpoint=str(cfg.weights), dataroot=str(ctx.dataroot), out=str(cfg.out),
                       version=ctx.version, split=ctx.split, device="cpu", threads=cfg.threads,
                       trackers=tuple(cfg.trackers), warmup=cfg.warmup, force=True, progress=cfg.progress,
                       workers=cfg.workers)
    where = (f"{cfg.workers} processes x 1 thread (no progress bar; latency then shares the CPU)"
             if cfg.workers > 1 else f"{torch.get_num_threads()} thread(s)")
    log(f"Enhanced HOPE over {len(ctx.frames)} frames, one at a time in scene order (trackers: "
        f"{', '.join(cfg.trackers)}) on cpu, {where}")
    ctx.metrics = evaluate(opts, model, model_config, meta)
    table = format_metrics(ctx.metrics)
    head = (f"# Demo metrics: Enhanced HOPE ({model_config.name}, shipped weights) on the demo long-tail set\n\n"
            f"Weights `{cfg.weights.name}` (step {ctx.facts.get('trained_step')}); data `{ctx.dataroot}` "
            f"({cfg.sensor} LiDAR, {cfg.frames} frames per scene). Thresholds τ1 {ctx.facts['tau1']:.3f}, "
            f"τ2 {ctx.facts['tau2']:.3f}. Latency is `model.predict` wall time on a machine that may be shared: "
            "noisy. Same numbers as `ehope eval` on this data.\n\n")
    md = cfg.out / "metrics.md"
    atomic_write_text(md, head + "```\n" + table + "\n```\n")
    ctx.outputs.update(metrics_json=str(cfg.out / "metrics.json"), metrics_md=str(md),
                       detection=str(cfg.out / "detection"))
    ctx.facts.update(map=ctx.metrics["map"], nds=ctx.metrics["nds"], lt_map=ctx.metrics["lt_map"],
                     route_share={k: v["share"] for k, v in ctx.metrics["routes"].items()})
    print(table, flush=True)


def scored_detections(results_json: Path, frame) -> Boxes:
    """The boxes the devkit scored for ``frame`` (its ``results_nusc.json``), back in the ego frame."""

    rows = read_json(results_json, "detection results")["results"].get(frame.sample_token, [])
    if not rows:
        return Boxes.empty()
    boxes = Boxes(center=[r["translation"] for r in rows], size=[r["size"] for r in rows],
                  yaw=quaternion_to_yaw(np.array([r["rotation"] for r in rows])),
                  label=[CLASS_INDEX[r["detection_name"]] for r in rows], velocity=[r["velocity"] for r in rows],
                  score=[r["detection_score"] for r in rows])
    return boxes.transformed(invert_transform(frame.ego_to_global))


def step_detection_pictures(ctx: DemoContext) -> None:
    """Per family: the scored detections over the ground truth on the scene's middle frame."""

    cfg, frames = ctx.config, ctx.frames
    record_of = {r["sample_token"]: r for r in ctx.metrics["per_frame"]}
    results = cfg.out / "detection" / "results_nusc.json"
    pictures = cfg.out / "pictures"
    pictures.mkdir(parents=True, exist_ok=True)
    for family, _, frame in family_middle_frames(frames, load_side_table(ctx.dataroot)):
        rec = record_of[frame.sample_token]
        pred = scored_detections(results, frame)
        shown = pred.subset(pred.score >= cfg.picture_score)
        title = (f"{family}: route {ROUTE_NAMES[rec['route']]}, d̂ = {rec['d_hat']:.2f} "
                 f"(τ1 {ctx.facts['tau1']:.2f}, τ2 {ctx.facts['tau2']:.2f}) · {len(shown)} detections "
                 f"with score ≥ {cfg.picture_score:g}\n"
                 + frame_title(frame).split("\n")[0])
        out = pictures / f"detections_{family}.png"
        draw_bev(frame.points, frame.boxes, shown, title=title, out=out, force=True).clear()
        ctx.outputs[f"detections_{family}"] = str(out)
        log(f"wrote {out}")


def step_lid_figure(ctx: DemoContext) -> None:
    """Mean d̂ per family with τ1, τ2: ``ehope.commands.lid.draw_families`` on the evaluation's d̂."""

    model = ctx.model[0]
    monitor = getattr(getattr(model, "monitor", None), "config", None)
    space = getattr(monitor, "feature_space", "pillar_rp")
    norm = getattr(monitor, "density_norm", "none")
    family_of = sample_families(ctx.dataroot)
    rows = [{"family": family_of.get(r["sample_token"], "unknown"), column(space, norm): r["d_hat"]}
            for r in ctx.metrics["per_frame"] if r["d_hat"] is not None]
    out = ctx.config.out / "pictures" / "lid_families.png"
    draw_families(rows, {space: (ctx.facts["tau1"], ctx.facts["tau2"])}, norm, out=out,
                  title="Router d̂ per family (τ1, τ2 dashed)")
    ctx.outputs["lid_families"] = str(out)
    log(f"wrote {out}")


STEPS: list[tuple[str, Callable[[DemoContext], None]]] = [
    ("weights", step_weights),
    ("dataset", step_dataset),
    ("load", step_load),
    ("summary", step_summary),
    ("pictures", step_pictures),
    ("evaluate", step_evaluate),
    ("detection_pictures", step_detection_pictures),
    ("lid_figure", step_lid_figure),
]
MODEL_STEPS = {"weights", "evaluate", "detection_pictures", "lid_figure"}



def run_demo(config: DemoConfig) -> DemoContext:
    """Run every step in order; writes ``manifest.json`` into ``config.out`` at the end."""
    manifest = config.out / "manifest.json"
    if config.out.exists() and not config.out.is_dir():
        raise OutputExistsError(f"--out {config.out} is a file; the demo writes a folder")
    if manifest.exists() and not config.force:
        raise OutputExistsError(f"{config.out} already holds a demo run ({manifest.name}); pass --force to redo "
                                "the summary, metrics and pictures (the data set is reused)")
    # A folder with other contents is someone's own work: the demo writes summary.md, metrics
    # and pictures/ there, so it is refused without --force. A demo interrupted after its data
    # set (data/.ehope_sim/manifest.json, the first step) is the demo's own and is resumed.
    own_partial = (config.out / "data" / ".ehope_sim" / "manifest.json").is_file()
    if (config.out.is_dir() and any(config.out.iterdir()) and not manifest.exists() and not own_partial
            and not config.force):
        raise OutputExistsError(f"{config.out} is not empty and holds no demo run; choose another --out "
                                "or pass --force to write the demo's files into it")
    ctx = DemoContext(config)
    start = time.perf_counter()
    for name, step in STEPS:
        if name in MODEL_STEPS and not config.model:
            continue
        t0 = time.perf_counter()
        step(ctx)
        ctx.timings[name] = round(time.perf_counter() - t0, 2)
    ctx.timings["total"] = round(time.perf_counter() - start, 2)
    atomic_write_json(manifest, {"config": {**asdict(config), "out": str(config.out), "weights": str(config.weights)},
                                 "outputs": ctx.outputs, "timings_s": ctx.timings, "facts": ctx.facts}, indent=2)
    log(f"done in {ctx.timings['total']:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in ctx.timings.items() if k != 'total')}): "
        f"summary {ctx.outputs.get('summary_md')}, metrics {ctx.outputs.get('metrics_md', '(not run)')}, pictures in "
        f"{config.out / 'pictures'}")
    return ctx


# --- the ``ehope demo`` command ------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    parser.add_argument("--frames", type=int, default=DemoConfig.frames,
                        help="frames per scene of the generated data set (default: %(default)s)")
    parser.add_argument("--sensor", choices=SENSORS, default=DemoConfig.sensor,
                        help="LiDAR sensor of the generated data set, as in ehope simulate (default: %(default)s, "
                             "the shipped weights' training sensor)")
    parser.add_argument("--beams", type=argtypes.positive_int, default=None,
                        help="LiDAR beams of the generated data set (default: the sensor's)")
    parser.add_argument("--seed", type=argtypes.seed, default=DemoConfig.seed, help="simulator seed (default: %(default)s)")
    parser.add_argument("--force", action="store_true",
                        help="redo the summary, metrics and pictures in an --out that already has them (a data set "
                             "with the demo's settings is reused; an unfinished one made with other settings is "
                             "regenerated)")
    parser.add_argument("--weights", default=str(DEFAULT_WEIGHTS),
                        help="model checkpoint NAME.safetensors, config in NAME.json (default: the shipped ehope_tiny)")
    parser.add_argument("--threads", type=argtypes.positive_int, default=None,
                        help="torch CPU threads for the model (default: torch's choice; stated in the table)")
    parser.add_argument("--workers", type=argtypes.positive_int, default=DemoConfig.workers,
                        help="processes sharing the scenes, 1 thread each, as in ehope eval (default: %(default)s)")
    parser.add_argument("--no-model", action="store_true",
                        help="only the data set, summary and data pictures (no model, metrics or model pictures)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    run_demo(DemoConfig(out=Path(args.out), frames=args.frames, sensor=args.sensor, beams=args.beams, seed=args.seed,
                        force=args.force, progress=not args.no_progress, model=not args.no_model,
                        weights=Path(args.weights), threads=args.threads, workers=args.workers))
    return 0
