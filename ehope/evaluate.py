"""``ehope eval``: run a trained model over a split and measure everything in one place.

    checkpoint (+ config) ─► EnhancedHOPE ─► per scene, frame by frame: predict ─► trackers
        ─► devkit DetectionEval (mAP, NDS, TP errors, per-class AP, LT-mAP)
        ─► Occ-Track / Occ-Recall per tracker (simulator occlusion ground truth)
        ─► routes: share of frames, GFLOPs per frame (analytic), latency median, per scene family

Frames run one at a time, in scene order, with the model's memory and the trackers reset
at each scene start: that is how a car would run it, and what latency means (DESIGN.md §7:
median per-frame wall time after warm-up, with the device and thread count stated).
Everything lands in ``OUT/metrics.json`` (atomic) plus the devkit's files in
``OUT/detection/``; a table is printed.

Ground truth beyond the schema (scene family, occlusion intervals) comes from the
simulator's side table, which ``eval`` may read (DESIGN.md §8); on a dataroot without one
(real nuScenes) those parts are reported as absent, not guessed.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ehope.bench.machine import cpu_description
from ehope.checkpoint import CheckpointMeta, checkpoint_paths, existing_weights, load_weights, read_meta
from ehope.devices import check_device
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, check_writable
from ehope.structures import Boxes
from ehope import argtypes

ROUTE_NAMES = ("shallow", "medium", "deep")
TRACKERS = ("hope", "greedy", "kalman")


# ---------------------------------------------------------------------------------------
# Loading a model


def load_model(checkpoint: str | Path, config: str | Path | None = None, device: str = "cpu", routing: str | None = None):
    """``(model, config, meta)`` from ``NAME.safetensors`` (+ its JSON, or a YAML config).

    ``config`` (a YAML path) overrides the config stored in the checkpoint's JSON, e.g.
    to evaluate the same weights with another routing mode; ``routing`` overrides only
    ``routing.mode`` (``lid``, ``static_deep``, ``random``).
    """
    from ehope.model import EnhancedHOPE, load_config
    from ehope.model.config import config_from_dict

    device = check_device(device)
    weights, json_path = existing_weights(checkpoint), checkpoint_paths(checkpoint)[1]
    meta = read_meta(weights) if json_path.is_file() else None
    if config is not None:
        model_config = load_config(config)
    elif meta is not None and meta.config:
        model_config = config_from_dict(meta.config, str(json_path))
    else:
        raise ConfigError(f"checkpoint {weights} has no config in {json_path}; pass --config")
    if routing is not None:
        model_config = dataclasses.replace(model_config, routing=dataclasses.replace(model_config.routing, mode=routing))
        model_config.validate("--routing")
    model = EnhancedHOPE(model_config)
    memory_config = meta.extra.get("memory") if meta is not None else None
    if memory_config:
        from ehope.train import attach_memory

        attach_memory(model, memory_config)
    # Weights trained with LID routing hold the router's centres; a static/random model has none.
    load_weights(weights, model, ignore_prefixes=("router.",) if model.router is None else ())
    model.to(device).eval()
    return model, model_config, meta


def data_sweeps(meta: CheckpointMeta | None, default: int = 1) -> int:
    """Sweeps per frame the model was trained with (stored by ``ehope train``)."""
    if meta is None:
        return default
    return int(meta.extra.get("data", {}).get("sweeps", default))


# ---------------------------------------------------------------------------------------
# Running a model over a split


@dataclass
class FrameRecord:
    sample_token: str
    scene_name: str
    frame_index: int
    route: int
    d_hat: float
    latency_s: float  # model.predict wall time for this frame
    num_detections: int
    warm: bool  # counted in latency medians (after the warm-up frames)
    gflops: float  # analytic GFLOPs of this frame on its route
    gflops_deep: float  # the same frame on the deep path (what static deep would spend)


@dataclass
class InferenceRun:
    detections: dict[str, Boxes]  # sample token → ego-frame boxes
    records: list[FrameRecord]
    tracks: dict[str, dict]  # tracker name → sample token → TrackedFrame
    tracker_time_s: dict[str, list[float]]


def make_trackers(names, device: str = "cpu") -> dict:
    """Trackers by name (``hope``, ``greedy``, ``kalman``; see ``ehope.track``)."""
    from ehope.track import make_tracker

    return {name: make_tracker(name, device=device) for name in names}


def reset_model_episode(model) -> None:
    """Start a new episode (scene): clear the memory's buffers and test-time weights."""
    reset = getattr(model, "reset", None)
    if callable(reset):
        reset()
    elif getattr(model, "memory", None) is not None:
        model.memory.reset()


@torch.no_grad()
def run_inference(model, frames, route: int | None = None, trackers: dict | None = None, warmup: int = 3,
                  progress: bool = True, max_frames: int | None = None, scenes: list[str] | None = None) -> InferenceRun:
    """Run ``model`` frame by frame over ``frames`` (a ``NuScenesFrames``), scene by scene.

    ``scenes`` restricts the run to those scenes (a shard of a parallel evaluation).
    """
    trackers = trackers or {}
    names = frames.scene_names() if scenes is None else [n for n in frames.scene_names() if n in set(scenes)]
    order = [i for name in names for i in frames.frames_of_scene(name)]
    if max_frames is not None:
        order = order[:max_frames]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(order), desc="eval", unit="frame", dynamic_ncols=True)
    detections, records = {}, []
    tracks = {name: {} for name in trackers}
    tracker_time = {name: [] for name in trackers}
    scene = None
    for n, i in enumerate(order):
        frame = frames[i]
        if frame.scene_name != scene:
            scene = frame.scene_name
            reset_model_episode(model)
            for t in trackers.values():
                t.reset()
        t0 = time.perf_counter()
        det = model.predict([frame], route=route)[0]
        latency = time.perf_counter() - t0
        detections[frame.sample_token] = det.boxes
        gflops, gflops_deep = frame_gflops(model, frame, int(det.route))
        records.append(FrameRecord(
            frame.sample_token, frame.scene_name, frame.frame_index, int(det.route), float(det.d_hat), latency,
            len(det.boxes), n >= warmup, gflops, gflops_deep,
        ))
        for name, tracker in trackers.items():
            t1 = time.perf_counter()
            tracks[name][frame.sample_token] = tracker.update(
                det.boxes, frame.ego_to_global, frame.timestamp * 1e-6, points=frame.points, noise=det.sensor_noise
            )
            tracker_time[name].append(time.perf_counter() - t1)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(route=ROUTE_NAMES[int(det.route)], ms=f"{latency * 1e3:.0f}")
    if bar is not None:
        bar.close()
    return InferenceRun(detections, records, tracks, tracker_time)


# ---------------------------------------------------------------------------------------
# Compute accounting


def frame_gflops(model, frame, route: int) -> tuple[float, float]:
    """Analytic GFLOPs of ``frame`` on ``route`` and on the deep path (``ehope.model.flops``).

    Counted from the frame's own point and pillar numbers (outside the timed region).
    """
    from ehope.model.flops import count_flops

    points = torch.as_tensor(np.asarray(frame.points, np.float32), device=model.device)
    pillars = model.pillars.encode([points])
    n_pts, n_pil = pillars.num_points, len(pillars.counts)
    cost = count_flops(model.config, route, n_pts, n_pil, interaction=model.interaction).gflops
    deep = cost if route == 2 else count_flops(model.config, 2, n_pts, n_pil, interaction=model.interaction).gflops
    return float(cost), float(deep)


def _median_ms(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.median(values) * 1e3) if values else None


def route_summary(records: list[FrameRecord]) -> dict:
    """Per route: frames, share, mean GFLOPs per frame, latency median, mean d̂."""
    total = len(records)
    out = {}
    for r, name in enumerate(ROUTE_NAMES):
        rows = [x for x in records if x.route == r]
        d = [x.d_hat for x in rows if math.isfinite(x.d_hat)]
        out[name] = {
            "frames": len(rows),
            "share": len(rows) / total if total else 0.0,
            "gflops_per_frame": float(np.mean([x.gflops for x in rows])) if rows else None,
            "latency_ms_median": _median_ms([x.latency_s for x in rows if x.warm]),
            "d_hat_mean": float(np.mean(d)) if d else None,
        }
    return out


def family_summary(records: list[FrameRecord], family_of: dict[str, str]) -> dict:
    """Per scene family (side table): route shares, GFLOPs per frame (and vs deep), latency median."""
    out = {}
    for fam in sorted(set(family_of.values())):
        rows = [x for x in records if family_of.get(x.sample_token) == fam]
        if not rows:
            continue
        counts = [sum(x.route == r for x in rows) for r in range(3)]
        d = [x.d_hat for x in rows if math.isfinite(x.d_hat)]
        out[fam] = {
            "frames": len(rows),
            "route_share": {ROUTE_NAMES[r]: counts[r] / len(rows) for r in range(3)},
            "gflops_per_frame_mean": float(np.mean([x.gflops for x in rows])),
            "gflops_saving_vs_deep": 1.0 - float(np.sum([x.gflops for x in rows]) / np.sum([x.gflops_deep for x in rows])),
            "latency_ms_median": _median_ms([x.latency_s for x in rows if x.warm]),
            "d_hat_mean": float(np.mean(d)) if d else None,
        }
    return out


def sample_families(dataroot) -> dict[str, str]:
    """sample token → scene family from the simulator's side table ({} when there is none:
    real nuScenes or a user's data). A side table that is there but broken is an error naming
    it, not a silent "no families" (which would drop the family and occlusion metrics)."""
    from ehope.data.side_table import FILENAME, load_side_table

    if not (Path(dataroot) / FILENAME).is_file():
        return {}
    table = load_side_table(dataroot)
    return {tok: scene.family for scene in table.scenes for tok in scene.sample_tokens}


# ---------------------------------------------------------------------------------------
# The whole evaluation


@dataclass
class EvalOptions:
    checkpoint: str
    dataroot: str
    out: str
    config: str | None = None
    version: str = "v1.0-ehope"
    split: str = "longtail"
    device: str = "cpu"
    threads: int | None = None
    route: int | None = None  # force one route for every frame (None: the model's routing)
    routing: str | None = None  # override routing.mode: lid | static_deep | random
    trackers: tuple[str, ...] = TRACKERS
    warmup: int = 3
    max_frames: int | None = None
    sweeps: int | None = None  # None: what the checkpoint was trained with
    force: bool = False
    progress: bool = True
    workers: int = 1  # CPU processes, each running whole scenes with 1 thread (latency then shares the CPU)
    scenes: tuple[str, ...] | None = None  # evaluate only these scenes of the split (None: all)
    amota: bool = False  # also AMOTA/AMOTP per tracker with the devkit's TrackingEval (needs motmetrics)


def _shard_worker(opts: EvalOptions, scenes: list[str]) -> InferenceRun:
    """One process of a parallel evaluation: its own model, data and trackers, whole scenes."""
    from ehope.data import NuScenesFrames

    torch.set_num_threads(1)
    model, _, meta = load_model(opts.checkpoint, opts.config, opts.device, opts.routing)
    frames = NuScenesFrames(opts.dataroot, version=opts.version, split=opts.split,
                            sweeps=opts.sweeps or data_sweeps(meta), with_annotations=False)
    return run_inference(model, frames, opts.route, make_trackers(opts.trackers, opts.device), opts.warmup,
                         progress=False, scenes=scenes)


def _parallel_inference(opts: EvalOptions, scene_names: list[str]) -> InferenceRun:
    """Scenes dealt round-robin to ``opts.workers`` processes; results merged in scene order."""
    import multiprocessing as mp

    shards = [scene_names[i::opts.workers] for i in range(opts.workers)]
    with mp.get_context("spawn").Pool(opts.workers) as pool:
        parts = pool.starmap(_shard_worker, [(opts, shard) for shard in shards if shard])
    order = {name: k for k, name in enumerate(scene_names)}
    records = sorted((r for p in parts for r in p.records), key=lambda r: (order[r.scene_name], r.frame_index))
    merged = InferenceRun({}, records, {name: {} for name in opts.trackers}, {name: [] for name in opts.trackers})
    for p in parts:
        merged.detections.update(p.detections)
        for name in opts.trackers:
            merged.tracks[name].update(p.tracks[name])
            merged.tracker_time_s[name].extend(p.tracker_time_s[name])
    return merged


def evaluate(opts: EvalOptions, model=None, model_config=None, meta=None) -> dict:
    """Run and score; returns the metrics dict that is also written to ``OUT/metrics.json``."""
    from ehope.data import NuScenesFrames
    from ehope.eval.detection import evaluate_detections

    out = check_writable(opts.out, opts.force, kind="dir")
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if model is None:
        model, model_config, meta = load_model(opts.checkpoint, opts.config, opts.device, opts.routing)
    sweeps = opts.sweeps or data_sweeps(meta)
    frames = NuScenesFrames(opts.dataroot, version=opts.version, split=opts.split, sweeps=sweeps, with_annotations=True)
    if len(frames) == 0:
        raise DataError(f"split {opts.split!r} of {opts.dataroot} has no frames")
    scene_names = frames.scene_names()
    subset_tokens = None
    if opts.scenes is not None:
        unknown = [s for s in opts.scenes if s not in scene_names]
        if unknown or not opts.scenes:
            raise DataError(f"--scenes: {', '.join(unknown) or '(none given)'} not in split {opts.split!r} of "
                            f"{opts.dataroot}; it has {', '.join(scene_names[:5])}" + (" …" if len(scene_names) > 5 else ""))
        scene_names = [s for s in scene_names if s in set(opts.scenes)]
        subset_tokens = [frames.ref(i).sample_token for s in scene_names for i in frames.frames_of_scene(s)]
    if opts.workers > 1 and opts.max_frames is None and opts.device == "cpu":
        run = _parallel_inference(opts, scene_names)
    else:
        trackers = make_trackers(opts.trackers, opts.device)
        run = run_inference(model, frames, opts.route, trackers, opts.warmup, opts.progress, opts.max_frames,
                            scenes=scene_names if opts.scenes is not None else None)

    detections = run.detections
    if opts.max_frames is not None:
        # The devkit scores whole splits; frames not run get empty predictions (and count as misses).
        detections = {tok: detections.get(tok, Boxes.empty()) for tok in frames.sample_tokens()}
    out.mkdir(parents=True, exist_ok=True)
    report = evaluate_detections(opts.dataroot, opts.version, opts.split, detections, out / "detection", force=True,
                                 nusc=getattr(frames, "nusc", None), sample_tokens=subset_tokens)

    occlusion = {}
    from ehope.eval.occlusion import occlusion_metrics

    family_of = sample_families(opts.dataroot)
    if family_of:  # occlusion ground truth exists only with a side table
        for name, tracks in run.tracks.items():
            try:
                occlusion[name] = _to_jsonable(occlusion_metrics(opts.dataroot, tracks, version=opts.version,
                                                                 scenes=scene_names))
            except (FileNotFoundError, DataError) as err:
                occlusion[name] = {"error": str(err)}

    tracking = _devkit_tracking(opts, frames, run.tracks, scene_names, out) if opts.amota else {}

    routes = route_summary(run.records)
    families = family_summary(run.records, family_of)
    metrics = {
        "checkpoint": str(opts.checkpoint),
        "config_name": getattr(model_config, "name", ""),
        "routing_mode": model_config.routing.mode if opts.route is None else f"forced route {opts.route}",
        "interaction": model_config.interaction.kind,
        "memory": getattr(model, "memory", None) is not None,
        "dataroot": str(opts.dataroot),
        "split": opts.split,
        "frames": len(run.records),
        "scenes": list(opts.scenes) if opts.scenes is not None else "all",
        "sweeps": sweeps,
        "device": str(opts.device),
        "threads": 1 if opts.workers > 1 else torch.get_num_threads(),
        "workers": opts.workers,
        "cpu": cpu_description(),
        "torch": torch.__version__,
        "trained_step": meta.step if meta is not None else None,
        "detection": report.to_dict(),
        "map": report.map,
        "nds": report.nds,
        "lt_map": _nan_none(report.lt_map),
        "occlusion": occlusion,
        "tracking": tracking,
        "routes": routes,
        "gflops_per_frame_mean": float(np.mean([x.gflops for x in run.records])),
        "gflops_saving_vs_deep": 1.0 - float(sum(x.gflops for x in run.records) / sum(x.gflops_deep for x in run.records)),
        "latency_ms_median": _median_ms([x.latency_s for x in run.records if x.warm]),
        "tracker_ms_median": {k: _median_ms(v) for k, v in run.tracker_time_s.items()},
        "families": families,
        "per_frame": [dataclasses.asdict(r) for r in run.records],
    }
    atomic_write_json(out / "metrics.json", _to_jsonable(metrics), indent=2)
    return metrics


def _devkit_tracking(opts: EvalOptions, frames, tracks_by_tracker: dict, scene_names: list[str], out: Path) -> dict:
    """AMOTA / AMOTP / MOTA / IDS / recall per tracker (devkit TrackingEval, tracking_nips_2019),
    on the evaluated scenes only. Without motmetrics: one ``{"error": ...}`` per tracker."""
    from ehope.eval.tracking import evaluate_tracking, tracking_results_json

    result = {}
    subset = scene_names if opts.scenes is not None else None
    for name, tracks in tracks_by_tracker.items():
        payload = tracking_results_json(frames.nusc, frames.sample_tokens(), tracks)
        if not any(payload["results"].values()):
            # The devkit cannot score an empty result file (it fails deep inside its filters).
            result[name] = {"error": "no tracked boxes of the tracking classes: AMOTA undefined"}
            continue
        path = out / "tracking" / f"results_{name}.json"
        atomic_write_json(path, payload)
        try:
            result[name] = evaluate_tracking(opts.dataroot, opts.version, opts.split, path, out / "tracking" / name,
                                             scenes=subset)
        except DataError as err:
            result[name] = {"error": str(err)}
        except Exception as err:  # noqa: BLE001 — a devkit failure must not lose the finished evaluation
            result[name] = {"error": f"devkit TrackingEval failed: {type(err).__name__}: {err}"}
    return result


def _nan_none(v):
    return None if isinstance(v, float) and math.isnan(v) else v


def _to_jsonable(obj):
    if hasattr(obj, "to_dict"):
        return _to_jsonable(obj.to_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return _to_jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _f(v, digits=3, scale=1.0) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v * scale:.{digits}f}"


def _tracker_table(lines: list[str], header: str, results: dict, row) -> None:
    """One line per tracker: ``row(name, result)`` after the name, or the result's error."""
    lines += ["", header]
    for name, r in results.items():
        lines.append(f"{name:<9}  {r['error']}" if "error" in r else f"{name:<9}{row(name, r)}")


def format_metrics(m: dict) -> str:
    """The printed table: headline, routes, scene families, occlusion per tracker."""
    det = m["detection"]
    lines = [
        f"{m['config_name']} ({m['interaction']}, routing {m['routing_mode']}, memory {'on' if m['memory'] else 'off'}) "
        f"on {m['split']}: {m['frames']} frames; {m['device']}, {m['threads']} thread(s)"
        + (f" x {m['workers']} processes" if m.get("workers", 1) > 1 else ""),
        f"mAP {_f(m['map'], 1, 100)}  NDS {_f(m['nds'], 1, 100)}  LT-mAP {_f(m['lt_map'], 1, 100)}  "
        f"(present classes: mAP {_f(det.get('map_present'), 1, 100)}, NDS {_f(det.get('nds_present'), 1, 100)})",
        f"GFLOPs/frame (mean) {_f(m['gflops_per_frame_mean'], 2)}  latency median {_f(m['latency_ms_median'], 1)} ms",
        "",
        f"{'route':<9}{'share':>8}{'frames':>8}{'GFLOPs':>9}{'ms (med)':>10}{'mean d̂':>9}",
    ]
    for name, r in m["routes"].items():
        lines.append(f"{name:<9}{_f(r['share'], 1, 100):>7}%{r['frames']:>8}{_f(r['gflops_per_frame'], 2):>9}"
                     f"{_f(r['latency_ms_median'], 1):>10}{_f(r['d_hat_mean'], 2):>9}")
    if m["families"]:
        lines += ["", f"{'family':<16}{'frames':>7}{'shallow':>9}{'medium':>8}{'deep':>7}{'GFLOPs':>9}{'ms (med)':>10}{'mean d̂':>9}"]
        for fam, r in m["families"].items():
            s = r["route_share"]
            lines.append(f"{fam:<16}{r['frames']:>7}{_f(s['shallow'], 0, 100):>8}%{_f(s['medium'], 0, 100):>7}%"
                         f"{_f(s['deep'], 0, 100):>6}%{_f(r['gflops_per_frame_mean'], 2):>9}"
                         f"{_f(r['latency_ms_median'], 1):>10}{_f(r['d_hat_mean'], 2):>9}")
    if m["occlusion"]:
        _tracker_table(lines, f"{'tracker':<9}{'events':>8}{'Occ-Track':>11}{'Occ-Recall':>12}{'ms (med)':>10}",
                       m["occlusion"], lambda name, o: f"{o.get('events', 'n/a')!s:>8}"
                       f"{_f(o.get('occ_track'), 1, 100):>10}%{_f(o.get('occ_recall'), 1, 100):>11}%"
                       f"{_f(m['tracker_ms_median'].get(name), 2):>10}")
    if m.get("tracking"):
        _tracker_table(lines, f"{'tracker':<9}{'AMOTA':>8}{'AMOTP m':>9}{'MOTA':>8}{'IDS':>6}{'recall':>8}   (devkit TrackingEval)",
                       m["tracking"], lambda name, t: f"{_f(t['amota'], 3):>8}{_f(t['amotp'], 2):>9}{_f(t['mota'], 3):>8}"
                       f"{t['ids']:>6}{_f(t['recall'], 3):>8}")
    lines += [f"note: {n}" for n in det.get("notes", [])]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# Command line


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="model weights NAME.safetensors (its NAME.json holds the config)")
    p.add_argument("--config", default=None, help="model config YAML (default: the one stored with the checkpoint)")
    p.add_argument("--dataroot", required=True, help="nuScenes-schema dataroot to evaluate on")
    p.add_argument("--version", default="v1.0-ehope", help="dataset version folder (default: %(default)s)")
    p.add_argument("--split", default="longtail", help="split to evaluate (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder (metrics.json, detection/)")
    p.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    p.add_argument("--threads", type=argtypes.positive_int, default=None, help="torch CPU threads, stated with the latency (default: torch's choice)")
    p.add_argument("--route", type=int, choices=(0, 1, 2), default=None, help="force one route for every frame (0 shallow, 1 medium, 2 deep)")
    p.add_argument("--routing", choices=("lid", "static_deep", "random"), default=None, help="override the config's routing mode")
    p.add_argument("--trackers", default=",".join(TRACKERS), help="comma-separated trackers for Occ-Track (default: %(default)s)")
    p.add_argument("--warmup", type=argtypes.nonnegative_int, default=3, help="frames excluded from latency medians (default: %(default)s)")
    p.add_argument("--max-frames", type=argtypes.positive_int, default=None, help="run only the first N frames (others count as empty predictions)")
    p.add_argument("--sweeps", type=argtypes.positive_int, default=None, help="LiDAR sweeps per frame (default: as trained)")
    p.add_argument("--scenes", default=None, help="comma-separated scene names: run and score only these scenes of the split (the devkit's metrics on just their samples)")
    p.add_argument("--workers", type=argtypes.positive_int, default=1, help="CPU processes sharing the scenes, 1 thread each (latency medians then share the CPU; default: %(default)s)")
    p.add_argument("--no-amota", action="store_true",
                   help="skip AMOTA/AMOTP (the devkit's tracking evaluation, on by default where motmetrics is installed; "
                        "about a minute per tracker)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out folder")


def _has_motmetrics() -> bool:
    import importlib.util

    return importlib.util.find_spec("motmetrics") is not None and importlib.util.find_spec("pandas") is not None


def options_from_args(args) -> EvalOptions:
    trackers = tuple(t for t in args.trackers.split(",") if t) if args.trackers else ()
    return EvalOptions(
        checkpoint=args.checkpoint, config=args.config, dataroot=args.dataroot, version=args.version, split=args.split,
        out=args.out, device=args.device, threads=args.threads, route=args.route, routing=args.routing,
        trackers=trackers, warmup=args.warmup, max_frames=args.max_frames, sweeps=args.sweeps, force=args.force,
        progress=not args.no_progress, workers=args.workers, amota=not args.no_amota and _has_motmetrics(),
        scenes=tuple(x.strip() for x in args.scenes.split(",") if x.strip()) if args.scenes is not None else None,
    )


def run(args: argparse.Namespace) -> int:
    metrics = evaluate(options_from_args(args))
    print(format_metrics(metrics))
    print(f"\nwrote {Path(args.out) / 'metrics.json'}")
    return 0
