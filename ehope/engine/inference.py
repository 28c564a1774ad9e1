"""Running a model: load a checkpoint, run it frame by frame over a split with trackers,
and account for each frame's route, latency and analytic GFLOPs (``ehope eval``, ``ehope detect``
and the benchmarks build on this).

Frames run one at a time, in scene order, with the model's episode (``EnhancedHOPE.reset``)
and the trackers reset at each scene start: that is how a car would run it, and what
latency means (docs/conventions.md §7: median per-frame wall time after warm-up).

Trackers are ``ehope.track``'s (``hope``, ``greedy``, ``kalman``), or ``bank``: no tracker, the
detector's own track ids passed through (``BankTracks``; SparseDrive's instance bank).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ehope.data.side_table import FILENAME, load_side_table
from ehope.engine.checkpoint import CheckpointMeta, checkpoint_paths, read_meta
from ehope.errors import ConfigError
from ehope.lid.router import ROUTE_NAMES
from ehope.model.build import load_detector
from ehope.model.config import EHopeConfig, config_from_dict, load_config, stored_config_dict
from ehope.model.flops import count_flops
from ehope.resources import SHIPPED_WEIGHTS
from ehope.structures import Boxes
from ehope.track import TrackedFrame, make_tracker
from ehope.track.tracker import TRACKERS

TRACKER_NAMES = tuple(TRACKERS)  # every tracker, the default of an evaluation (they run on any detector)
BANK = "bank"  # the detector's own track ids as tracks (a detector with ``gives_track_ids``)
TRACKER_KINDS = (*TRACKER_NAMES, BANK)  # every name ``make_trackers`` accepts


# ---------------------------------------------------------------------------------------
# Loading a model


def load_model(path: str | Path | None, config=None, device: str = "cpu", routing: str | None = None,
               recall: int | None = None):
    """``(model, config, meta)`` from ``NAME.safetensors`` (+ its JSON, or a YAML config).

    The model is ``ehope.model.build.load_detector(path, device, routing, config=config)``: the
    class the config's ``detector`` names (``EnhancedHOPE.from_pretrained`` for "ehope"), in
    eval mode; ``path`` None is the shipped weights. ``recall`` overrides the memory's
    ``recall`` slots (0: off; ``ehope.model.recall``) for the same weights. ``meta`` is the
    checkpoint's JSON (None when it has none), for what the commands report beside the
    metrics (step, sweeps).
    """

    json_path = checkpoint_paths(SHIPPED_WEIGHTS if path is None else path)[1]
    meta = read_meta(json_path) if json_path.is_file() else None
    if recall is not None:
        config = with_recall(config, meta, json_path, recall)
    model = load_detector(path, device, routing, config=config)
    return model, model.config, meta


def with_recall(config, meta: CheckpointMeta | None, json_path: Path, recall: int):
    """The model config (``config``, else the checkpoint's) with ``memory.recall`` set; one-line errors."""
    if config is None:
        if meta is None:
            raise ConfigError(f"--recall: checkpoint {json_path} has no config; pass --config")
        config = config_from_dict(stored_config_dict(meta.config, meta.extra), str(json_path))
    elif not isinstance(config, EHopeConfig):
        config = load_config(config)
    if config.detector != "ehope" or config.memory is None:
        raise ConfigError(f"--recall {recall}: the model has no episodic memory to recall from")
    try:
        memory = dataclasses.replace(config.memory, recall=int(recall))
    except ConfigError as err:
        raise ConfigError(f"--recall {recall}: {err}") from None
    return dataclasses.replace(config, memory=memory)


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


class BankTracks:
    """The "bank" tracker: a detector's own track ids, passed through as its tracks.

    SparseDrive keeps an id with each instance of its temporal bank (``Boxes.track_id``, −1
    before the instance's score first reached ``sparse.id_threshold``); the tracks are exactly
    its boxes that have one, so Occ-Track measures the bank itself, with nothing in between.
    No box is marked held: whatever the bank carries through an occlusion it reports as a box.
    """

    def reset(self) -> None:
        """Nothing to forget: the ids restart with the detector's own episode (``model.reset``)."""

    def update(self, boxes, ego_to_global, timestamp: float, points=None, noise=None) -> TrackedFrame:
        """This frame's boxes with an id (``ego_to_global``, ``points`` and ``noise`` are unused)."""
        tracked = boxes.subset(boxes.track_id >= 0)
        return TrackedFrame(tracked, np.zeros(len(tracked), bool), timestamp=float(timestamp))


def make_trackers(names, device: str = "cpu") -> dict:
    """Trackers by name: ``hope``, ``greedy``, ``kalman`` (``ehope.track``) or ``bank`` (``BankTracks``)."""

    return {name: BankTracks() if name == BANK else make_tracker(name, device=device) for name in names}


def check_trackers(model, trackers: dict) -> None:
    """The "bank" tracker only on a detector whose boxes carry their own track ids (ConfigError otherwise)."""
    if getattr(model, "gives_track_ids", False):
        return
    for name, tracker in trackers.items():
        if isinstance(tracker, BankTracks):
            detector = getattr(getattr(model, "config", None), "detector", type(model).__name__)
            raise ConfigError(f"tracker {name!r} passes the detector's own track ids through, and the {detector!r} "
                              "detector gives none (only detector 'sparsedrive' does, from its instance bank); "
                              f"choose from {', '.join(TRACKER_NAMES)}")



@torch.no_grad()
def run_inference(model, frames, route: int | None = None, trackers: dict | None = None, warmup: int = 3,
                  progress: bool = True, max_frames: int | None = None, scenes: list[str] | None = None) -> InferenceRun:
    """Run ``model`` frame by frame over ``frames`` (a ``NuScenesFrames``), scene by scene.

    ``scenes`` restricts the run to those scenes (a shard of a parallel evaluation). A "bank"
    tracker on a model without its own track ids is refused before any frame runs.
    """
    trackers = trackers or {}
    check_trackers(model, trackers)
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
            model.reset()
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

    Counted from the frame's own point and pillar numbers (outside the timed region),
    the episodic memory included when the model has one (with a full STM buffer).
    """
    points = torch.as_tensor(np.asarray(frame.points, np.float32), device=model.device)
    pillars = model.pillars.encode([points])
    n_pts, n_pil = pillars.num_points, len(pillars.counts)
    memory = model.config.memory
    cost = count_flops(model.config, route, n_pts, n_pil, interaction=model.interaction, memory=memory).gflops
    deep = cost if route == 2 else count_flops(model.config, 2, n_pts, n_pil, interaction=model.interaction,
                                               memory=memory).gflops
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

    if not (Path(dataroot) / FILENAME).is_file():
        return {}
    table = load_side_table(dataroot)
    return {tok: scene.family for scene in table.scenes for tok in scene.sample_tokens}


