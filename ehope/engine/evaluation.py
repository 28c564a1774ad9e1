"""``ehope eval``: run a trained model over a split and measure everything in one place.

    checkpoint (+ config) ─► EnhancedHOPE ─► per scene, frame by frame: predict ─► trackers
        ─► devkit DetectionEval (mAP, NDS, TP errors, per-class AP, LT-mAP)
        ─► Occ-Track / Occ-Recall per tracker (simulator occlusion ground truth)
        ─► routes: share of frames, GFLOPs per frame (analytic), latency median, per scene family
        ─► 95 % scene-bootstrap intervals of mAP, NDS, LT-mAP, Occ-Track (``ehope.metrics.bootstrap``)

Frames run one at a time, in scene order, with the model's memory and the trackers reset
at each scene start: that is how a car would run it, and what latency means (docs/conventions.md §7:
median per-frame wall time after warm-up, with the device and thread count stated).
Everything lands in ``OUT/metrics.json`` (atomic) plus the devkit's files in
``OUT/detection/``; a table is printed. With ``bootstrap`` resamples (default 1000) the
per-prediction matching records go to ``OUT/bootstrap.npz``, so that ``ehope compare`` can
resample two runs on the same scenes later without running either again.

Ground truth beyond the schema (scene family, occlusion intervals) comes from the
simulator's side table, which ``eval`` may read (docs/conventions.md §8); on a dataroot without one
(real nuScenes) those parts are reported as absent, not guessed.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ehope.data import NuScenesFrames
from ehope.engine.inference import (
    TRACKER_NAMES,
    InferenceRun,
    _median_ms,
    data_sweeps,
    family_summary,
    load_model,
    make_trackers,
    route_summary,
    run_inference,
    sample_families,
)
from ehope.engine.machine import cpu_description
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, check_writable
from ehope.metrics.bootstrap import (
    DEFAULT_LEVEL,
    DEFAULT_RESAMPLES,
    DEFAULT_SEED,
    OCC_PREFIX,
    RECORDS_FILE,
    SceneBootstrap,
)
from ehope.metrics.detection import evaluate_detections
from ehope.metrics.occlusion import occlusion_metrics
from ehope.metrics.tracking import evaluate_tracking, tracking_results_json
from ehope.structures import Boxes

# ---------------------------------------------------------------------------------------
# The whole evaluation


def _option(default, help: str, **meta):
    """A field with its command-line help (``ehope eval`` builds its options from these; ``min``
    is a bound checked when the command line is parsed)."""
    return field(default=default, metadata={"help": help, **meta})


@dataclass
class EvalOptions:
    """Options of one evaluation (``ehope eval --help`` lists them)."""

    checkpoint: str = field(metadata={"help": "model weights NAME.safetensors (its NAME.json holds the config)"})
    dataroot: str = field(metadata={"help": "nuScenes-schema dataroot to evaluate on"})
    out: str = field(metadata={"help": "output folder (metrics.json, detection/)"})
    config: str | None = _option(None, "model config YAML (default: the one stored with the checkpoint)")
    version: str = _option("v1.0-ehope", "dataset version folder")
    split: str = _option("longtail", "split to evaluate")
    device: str = _option("cpu", "torch device")
    threads: int | None = _option(None, "torch CPU threads, stated with the latency (default: torch's choice)", min=1)
    route: int | None = _option(None, "force one route for every frame (0 shallow, 1 medium, 2 deep)",
                                choices=(0, 1, 2))
    routing: str | None = _option(None, "override the config's routing mode", choices=("lid", "static_deep", "random"))
    recall: int | None = _option(None, "override the memory's recall slots (0: off; ehope.model.recall), same weights",
                                 min=0)
    trackers: tuple[str, ...] = _option(TRACKER_NAMES, "comma-separated trackers for Occ-Track: hope, greedy, kalman, "
                                                          "or bank (the detector's own instance ids; sparsedrive only)")
    warmup: int = _option(3, "frames excluded from latency medians", min=0)
    max_frames: int | None = _option(None, "run only the first N frames (others count as empty predictions)", min=1)
    sweeps: int | None = _option(None, "LiDAR sweeps per frame (default: as trained)", min=1)
    force: bool = _option(False, "overwrite an existing --out folder")
    progress: bool = _option(True, "no progress bar")
    workers: int = _option(1, "CPU processes sharing the scenes, 1 thread each (latency medians then share the CPU)",
                           min=1)
    scenes: tuple[str, ...] | None = _option(None, "comma-separated scene names: run and score only these scenes of "
                                                   "the split (the devkit's metrics on just their samples)")
    bootstrap: int = _option(DEFAULT_RESAMPLES, "scene-bootstrap resamples for the intervals (level 0.95) of mAP, "
                                                "NDS, LT-mAP and Occ-Track in metrics.json, with the records 'ehope "
                                                "compare' reads in bootstrap.npz (0: none)", min=0)
    amota: bool = _option(False, "skip AMOTA/AMOTP (the devkit's tracking evaluation, on by default where motmetrics "
                                 "is installed; about a minute per tracker)", flag="--no-amota", cli_default=True)


def _shard_worker(opts: EvalOptions, scenes: list[str]) -> InferenceRun:
    """One process of a parallel evaluation: its own model, data and trackers, whole scenes."""

    torch.set_num_threads(1)
    model, _, meta = load_model(opts.checkpoint, opts.config, opts.device, opts.routing, opts.recall)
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

    out = check_writable(opts.out, opts.force, kind="dir")
    if opts.bootstrap < 0:
        raise ConfigError(f"bootstrap: the number of resamples must be 0 (none) or more, got {opts.bootstrap}")
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if model is None:
        model, model_config, meta = load_model(opts.checkpoint, opts.config, opts.device, opts.routing, opts.recall)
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

    occlusion, occlusion_reports = {}, {}

    family_of = sample_families(opts.dataroot)
    if family_of:  # occlusion ground truth exists only with a side table
        for name, tracks in run.tracks.items():
            try:
                occlusion_reports[name] = occlusion_metrics(opts.dataroot, tracks, version=opts.version,
                                                            scenes=scene_names)
                occlusion[name] = _to_jsonable(occlusion_reports[name])
            except (FileNotFoundError, DataError) as err:
                occlusion[name] = {"error": str(err)}
    intervals = None
    if opts.bootstrap:
        try:
            intervals = _intervals(opts, frames, report, subset_tokens, occlusion_reports, out)
        except DataError as err:  # intervals must not lose the finished evaluation
            intervals = {"error": str(err)}

    tracking = _devkit_tracking(opts, frames, run.tracks, scene_names, out) if opts.amota else {}

    routes = route_summary(run.records)
    families = family_summary(run.records, family_of)
    metrics = {
        "checkpoint": str(opts.checkpoint),
        "config_name": getattr(model_config, "name", ""),
        "routing_mode": model_config.routing.mode if opts.route is None else f"forced route {opts.route}",
        "interaction": model_config.interaction.kind,
        "memory": getattr(model, "memory", None) is not None,
        "recall": model_config.memory.recall if getattr(model_config, "memory", None) is not None else 0,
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
    if intervals is not None:
        metrics["intervals"] = intervals
    atomic_write_json(out / "metrics.json", _to_jsonable(metrics), indent=2)
    return metrics


IDENTITY_TOLERANCE = 1e-9  # the bootstrap's identity resample against the devkit's own figures


def _intervals(opts: EvalOptions, frames, report, subset_tokens, occlusion_reports: dict, out: Path) -> dict:
    """95 % scene-bootstrap intervals of mAP, NDS, LT-mAP (long-tail classes present) and Occ-Track
    (trackers with events), and the records written for ``ehope compare``. The resampling is
    checked at the identity against the devkit's figures; a mismatch leaves an error instead."""
    boot = SceneBootstrap.from_evaluation(frames.nusc, report.result_path, opts.split, sample_tokens=subset_tokens,
                                          occlusion=occlusion_reports)
    point = boot.point()
    for name, devkit in (("map", report.map), ("nds", report.nds), ("lt_map", report.lt_map)):
        both_nan = math.isnan(devkit) and math.isnan(point[name])
        if not both_nan and not abs(point[name] - devkit) <= IDENTITY_TOLERANCE:
            return {"error": f"scene bootstrap: its identity resample gives {name} {point[name]!r}, the devkit "
                             f"{devkit!r}; no intervals (has the devkit's matching changed?)"}
    boot.save(out / RECORDS_FILE)
    found = boot.intervals(opts.bootstrap, DEFAULT_SEED, DEFAULT_LEVEL)
    result = {"map": found["map"].to_dict(), "nds": found["nds"].to_dict()}
    if report.lt_classes:
        result["lt_map"] = found["lt_map"].to_dict()
    occ = {name: found[OCC_PREFIX + name].to_dict() for name, ev in boot.occlusion.items() if len(ev.scene)}
    if occ:
        result["occ_track"] = occ
    result.update(scenes=len(boot.scenes), records=RECORDS_FILE)
    return result


def _devkit_tracking(opts: EvalOptions, frames, tracks_by_tracker: dict, scene_names: list[str], out: Path) -> dict:
    """AMOTA / AMOTP / MOTA / IDS / recall per tracker (devkit TrackingEval, tracking_nips_2019),
    on the evaluated scenes only. Without motmetrics: one ``{"error": ...}`` per tracker."""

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


def _interval_lines(iv: dict | None) -> list[str]:
    """The intervals line of the printed table (percent), or nothing without intervals."""
    if not iv:
        return []
    if "error" in iv:
        return [f"intervals: {iv['error']}"]

    def span(i):
        return f"[{_f(i['low'], 1, 100)}, {_f(i['high'], 1, 100)}]"

    parts = [f"mAP {span(iv['map'])}", f"NDS {span(iv['nds'])}"]
    if "lt_map" in iv:
        parts.append(f"LT-mAP {span(iv['lt_map'])}")
    parts += [f"Occ-Track {name} {span(i)}" for name, i in iv.get("occ_track", {}).items()]
    return [f"{100 * iv['map']['level']:.0f} % scene-bootstrap intervals ({iv['map']['n']} resamples of "
            f"{iv['scenes']} scenes): " + "  ".join(parts)]


def format_metrics(m: dict) -> str:
    """The printed table: headline, routes, scene families, occlusion per tracker."""
    det = m["detection"]
    lines = [
        f"{m['config_name']} ({m['interaction']}, routing {m['routing_mode']}, memory {'on' if m['memory'] else 'off'}) "
        f"on {m['split']}: {m['frames']} frames; {m['device']}, {m['threads']} thread(s)"
        + (f" x {m['workers']} processes" if m.get("workers", 1) > 1 else ""),
        f"mAP {_f(m['map'], 1, 100)}  NDS {_f(m['nds'], 1, 100)}  LT-mAP {_f(m['lt_map'], 1, 100)}  "
        f"(present classes: mAP {_f(det.get('map_present'), 1, 100)}, NDS {_f(det.get('nds_present'), 1, 100)})",
        *_interval_lines(m.get("intervals")),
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


