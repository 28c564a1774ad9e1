"""``ehope reproduce``: the rows of the paper's Tables 1-3, trained and evaluated on the embedded world.

Each row is one model variant trained by ``ehope.commands.train`` on the training suite
(``synth_train``) and evaluated by ``ehope.commands.eval`` on ``synth_val`` (stands in for
nuScenes val: Tables 1 and 3) and on the long-tail suite (stands in for CARLA-LongTail:
Table 2 and the Occ-Track columns). The paper's rows map to our variants as follows:

=================  ======================  ===========  ==================  =========
row                interaction             routing      episodic memory     tracker
=================  ======================  ===========  ==================  =========
pointpillars       (anchor head, no        static deep  no                  greedy
                   agents: PointPillars)
sparsedrive        (sparse instances, no   static deep  its instance bank   bank (+ hope,
                   agents: SparseDrive)                                     greedy)
centerpoint        none (CenterPoint)      static deep  no                  greedy
transfusion        transformer (TransF.)   static deep  no                  greedy
static             GHN                     static deep  yes                 hope
adaptive  (a)      GHN                     LID (Eq. 1)  yes                 hope
recall             GHN                     LID (Eq. 1)  yes, with recall    greedy (+ hope)
no_lid    (b)      = ``static``: the same model without LID routing (not retrained)
euclidean (c)      Euclidean features      LID          yes                 hope
pairwise  (d)      pairwise edges          LID          yes                 hope
no_memory (e)      GHN                     LID          no                  kalman
random    (f)      GHN                     random       yes                 hope
=================  ======================  ===========  ==================  =========

Row (e) removes the Titans memory from both the detector and the tracker and uses the
long-max-age Kalman tracker so the comparison is about memory, not track lifetime. Every
Enhanced HOPE row is also tracked by the HOPE and the memoryless greedy trackers: under the
greedy tracker, which keeps nothing, Occ-Track measures the detector's memory alone. The
``recall`` row is (a) with the memory's recall (``ehope.model.recall``: 16 slots per frame that
report objects the head no longer sees), the paper's reading of "the memory keeps objects";
it trains through the schedule's clips and is scored under the greedy tracker.
The ``pointpillars`` row is the base config's pillars and the deep route of its backbone
under PointPillars' anchor head (``ehope.model.pointpillars``, docs/baselines.md); Table 1
quotes the paper's figures for it beside ours. The ``sparsedrive`` row is the same trunk under
the SparseDrive-style sparse decoder with its temporal instance bank
(``ehope.model.sparsedrive``): it trains through the schedule's clips (its recipe's, 4 frames
0.5 s apart, at the default schedule; it refuses clips of one frame), and its Occ-Track is
measured with the bank's own track ids (tracker ``bank``) and, on the same detections, with
the HOPE and the memoryless greedy trackers. Tables 1 and 2 quote the paper's figures for it.

Outputs: ``OUT/ROW/train/`` (checkpoints, log), ``OUT/ROW/eval_val/`` and
``OUT/ROW/eval_longtail/`` (``metrics.json``, ``bootstrap.npz``), ``OUT/ROW/row.json``, and
``RESULTS/table1.md``, ``table2.md``, ``table3.md``, ``claims.md`` and ``reproduce.json`` with
the command that made them, the CPU and the wall time per row and stage. Every figure comes
with its 95 % scene-bootstrap interval; every claim is a paired difference of two rows over the
same evaluation scenes with a verdict (``CLAIMS``, ``claim_verdict``; rules in results/README.md).
``--seeds 0,1`` runs every row once per training seed in ``OUT/ROW/seed-K``. ``--quick`` is a
smoke run on a tiny world (minutes); its worlds go to ``OUT/data``, its tables to
``OUT/results`` and say so.

Every option is checked before a world is generated. A world already at ``--train-root`` /
``--longtail-root`` is reused only when its simulator manifest records exactly the
settings this run asks for (``check_world``); otherwise, or when the folder has no
manifest (real nuScenes), reproduce refuses with the settings that differ.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ehope.commands import argtypes
from ehope.commands.compare import LABELS
from ehope.commands.options import comma_list
from ehope.data import NuScenesFrames
from ehope.data.side_table import load_side_table
from ehope.devices import check_device
from ehope.engine.checkpoint import has_training_state, read_meta
from ehope.engine.evaluation import EvalOptions, evaluate
from ehope.engine.inference import sample_families
from ehope.engine.machine import cpu_description
from ehope.engine.train_config import AUGMENT_PRESETS, TrainAugment, TrainConfig
from ehope.engine.training import build_dataset, init_from, train
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_json, atomic_write_text, check_writable, read_json
from ehope.metrics.bootstrap import (
    DEFAULT_LEVEL,
    DEFAULT_RESAMPLES,
    DEFAULT_SEED,
    OCC_PREFIX,
    RECORDS_FILE,
    EventRecords,
    Interval,
    SceneBootstrap,
    paired_difference,
    percentile_interval,
    scene_draws,
)
from ehope.model import load_config
from ehope.model.build import build_detector
from ehope.model.config import (
    NUM_ROUTES,
    InteractionConfig,
    MemoryConfig,
    RoutingConfig,
)
from ehope.resources import TINY_CONFIG
from ehope.sim import LidarConfig, generate_dataset
from ehope.sim.dataset import dataset_manifest, manifest_differences, read_manifest


@dataclass(frozen=True)
class Row:
    name: str
    label: str  # as the paper's tables name it
    interaction: str
    routing: str
    memory: bool
    tracker: str
    same_as: str | None = None  # evaluated from another row's runs (identical model)
    detector: str = "ehope"  # EHopeConfig.detector of the row's model
    paper: str | None = None  # the paper's Table 1 figures for this row (nuScenes val), quoted beside ours
    paper_longtail: str | None = None  # its Table 2 figures (CARLA-LongTail), quoted beside ours
    also_tracked: tuple[str, ...] = ()  # trackers also run on its long-tail detections (Occ-Track beside its own)
    temporal: bool = False  # its detector trains through time: clips of >= 2 frames
    recall: int = 0  # MemoryConfig.recall of its memory: slots that report hidden objects (ehope.model.recall)


ROWS: tuple[Row, ...] = (
    Row("pointpillars", "PointPillars", "none", "static_deep", False, "greedy", detector="pointpillars",
        paper="40.1 mAP, 17.8 GFLOPs"),
    Row("sparsedrive", "SparseDrive-style", "none", "static_deep", False, "bank", detector="sparsedrive",
        paper="63.5 mAP, 38.4 GFLOPs", paper_longtail="67.1 mAP, 49.5 LT-mAP, 36.2 % Occ-Track",
        also_tracked=("hope", "greedy"), temporal=True),
    # Every Enhanced HOPE row is also tracked by the HOPE and the memoryless greedy tracker, so
    # that Occ-Track can be compared under one tracker: the detector's memory alone (greedy).
    Row("centerpoint", "No interaction (CenterPoint-style)", "none", "static_deep", False, "greedy",
        also_tracked=("hope",)),
    Row("transfusion", "Transformer interaction (TransFusion-style)", "transformer", "static_deep", False, "greedy",
        also_tracked=("hope",)),
    Row("static", "Ours (static, ℓ=6)", "ghn", "static_deep", True, "hope", also_tracked=("greedy",)),
    Row("adaptive", "Ours† (adaptive) = (a) full model", "ghn", "lid", True, "hope", also_tracked=("greedy",)),
    Row("recall", "(a) + recall: the memory reports hidden objects", "ghn", "lid", True, "greedy",
        also_tracked=("hope",), temporal=True, recall=16),
    Row("no_lid", "(b) w/o LID routing", "ghn", "static_deep", True, "hope", same_as="static"),
    Row("euclidean", "(c) w/o Grassmann", "euclidean", "lid", True, "hope", also_tracked=("greedy",)),
    Row("pairwise", "(d) w/o hyperedges", "pairwise", "lid", True, "hope", also_tracked=("greedy",)),
    Row("no_memory", "(e) w/o Titans memory", "ghn", "lid", False, "kalman", also_tracked=("hope", "greedy")),
    Row("random", "(f) Random routing", "ghn", "random", True, "hope", also_tracked=("greedy",)),
)
ROW_BY_NAME = {r.name: r for r in ROWS}
TABLE1 = ("pointpillars", "centerpoint", "transfusion", "sparsedrive", "static", "adaptive")
TABLE2 = ("centerpoint", "transfusion", "sparsedrive", "static", "adaptive")
TABLE3 = ("adaptive", "recall", "no_lid", "euclidean", "pairwise", "no_memory", "random")


@dataclass
class Schedule:
    """Training and data sizes. The default trains one row in ≤ 90 min on 2 CPU cores."""

    steps: int = 4000
    batch_size: int = 4
    lr: float = 2e-3
    threads: int = 2
    clip_length: int = 4  # frames per training clip (the memory's and the bank's training signal; all rows alike)
    clip_stride: int = 5
    router_warmup: float = 0.3
    sweeps: int = 1  # stacked LiDAR sweeps per frame (the v2 weights: 3; evaluation reads it from each checkpoint)
    augment: str = "none"  # augmentation preset of every row's training (TrainAugment.preset; the v2 weights: v2)
    init: str | None = None  # shared starting weights (fine-tuning protocol); None: from scratch
    init_exclude: tuple[str, ...] = ("interaction.", "box_head.", "memory.")  # fresh in every row
    val_every: int = 1  # evaluate every K-th synth_val scene
    longtail_every: int = 1  # every K-th long-tail scene, plus every scene with an occlusion event
    workers: int = 1  # evaluation processes
    train_scenes: int | None = None  # None: the simulator's default suite sizes
    train_frames: int | None = None
    longtail_scenes: int | None = None
    longtail_frames: int | None = None
    beams: int | None = None
    azimuth_steps: int | None = None
    val_max_frames: int | None = None
    longtail_max_frames: int | None = None


QUICK = Schedule(steps=4, batch_size=2, lr=1e-3, threads=1, clip_length=2, clip_stride=1, train_scenes=3, train_frames=6, longtail_scenes=1,
                 longtail_frames=8, beams=8, azimuth_steps=256)


def row_config(base_config: str | Path, row: Row, quick: bool = False):
    """The model config of a row: the base YAML with the row's interaction, routing and memory.

    A baseline row (``row.detector`` not "ehope") keeps the base's pillars, decoding and losses
    and runs the deep route of its backbone on every frame, under the baseline's own head.
    """

    cfg = load_config(base_config)
    if row.detector != "ehope":
        deep = list(cfg.backbone.blocks[-1])
        cfg = dataclasses.replace(
            cfg, name=f"{cfg.name}-{row.name}", detector=row.detector,
            backbone=dataclasses.replace(cfg.backbone, blocks=[list(deep) for _ in range(NUM_ROUTES)]),
            interaction=InteractionConfig(kind=row.interaction), routing=RoutingConfig(mode=row.routing), memory=None,
        )
    else:
        cfg = dataclasses.replace(
            cfg, name=f"{cfg.name}-{row.name}",
            interaction=dataclasses.replace(cfg.interaction, kind=row.interaction),
            routing=dataclasses.replace(cfg.routing, mode=row.routing),
            memory=dataclasses.replace(cfg.memory or MemoryConfig(), recall=row.recall) if row.memory else None,
        )
    if quick:
        shrink_config(cfg)
    return cfg.validate(f"row {row.name}")


def shrink_config(cfg):
    """A ±25.6 m grid with thin layers: the same code paths as ``cfg``, in seconds (smoke runs, tests)."""
    cfg.pillars.point_range = [-25.6, -25.6, -5.0, 25.6, 25.6, 3.0]
    cfg.pillars.channels = 16
    cfg.backbone.channels = [16, 16, 32]
    cfg.backbone.neck_channels = 16
    cfg.head.channels = 16
    cfg.agents.num_agents = 32
    cfg.agents.dim = 32
    cfg.agents.hidden = 32
    return cfg


def world_manifest(suite: str, sched: Schedule, seed: int) -> dict:
    """The simulator manifest of the world this schedule trains (``train``) or scores (``longtail``) on."""

    lidar = LidarConfig(beams=sched.beams or LidarConfig.beams, azimuth_steps=sched.azimuth_steps or LidarConfig.azimuth_steps)
    scenes = sched.train_scenes if suite == "train" else sched.longtail_scenes
    frames = sched.train_frames if suite == "train" else sched.longtail_frames
    return dataset_manifest(suite, scenes=scenes, frames=frames, seed=seed, lidar=lidar)


def check_world(root: Path, suite: str, sched: Schedule, seed: int, option: str) -> str:
    """What ``ensure_world`` will do at ``root``: "reuse" (a finished world with exactly this
    run's settings), "generate" (absent or empty) or "resume" (this run's unfinished world).

    Anything else is a ConfigError naming ``option``: a world made with other settings (the
    ones that differ are listed; e.g. a ``--quick`` smoke world where a full run wants the
    full suites) or a folder without a simulator manifest (``.ehope_sim/manifest.json``),
    such as real nuScenes, whose settings cannot be checked: the tables would silently
    measure something else.
    """

    wanted = world_manifest(suite, sched, seed)
    if root.exists() and not root.is_dir():
        raise ConfigError(f"{option} {root} is a file; it must be a dataroot folder")
    if not root.is_dir() or not any(root.iterdir()):
        return "generate"
    found = read_manifest(root)
    if found is None:
        raise ConfigError(f"{option} {root} is not a world made by ehope simulate (no .ehope_sim/manifest.json), so "
                          f"its settings cannot be checked; give {option} an empty or new folder (reproduce generates "
                          "the world there) or one that reproduce or ehope simulate made with this run's settings")
    diffs = manifest_differences(found, wanted)
    if diffs:
        raise ConfigError(f"{option} {root} holds a {found.get('suite')} world made with other settings than this run "
                          f"wants: {'; '.join(diffs)}; pass another {option} (an empty folder is generated), or "
                          "delete that world to have it regenerated")
    return "reuse" if found.get("complete") else "resume"


def ensure_world(root: Path, suite: str, sched: Schedule, seed: int, option: str = "--train-root",
                 action: str | None = None) -> Path:
    """The dataroot at ``root`` with this run's settings: reused when finished, generated
    (or resumed) by the simulator otherwise; a mismatch is refused (``check_world``, unless
    its ``action`` for this root was decided already)."""
    if (action or check_world(root, suite, sched, seed, option)) == "reuse":
        return root

    lidar = LidarConfig(beams=sched.beams or LidarConfig.beams, azimuth_steps=sched.azimuth_steps or LidarConfig.azimuth_steps)
    scenes = sched.train_scenes if suite == "train" else sched.longtail_scenes
    frames = sched.train_frames if suite == "train" else sched.longtail_frames
    return generate_dataset(root, suite, scenes=scenes, frames=frames, seed=seed, lidar=lidar, progress=False)


def train_config(args, sched: Schedule, folder: Path, seed: int | None = None):
    """The TrainConfig of one row's run (it checks every training option: steps, batch vs clip
    length, lr, ...); ``seed``: its training seed (default ``--seed``)."""

    return TrainConfig(out=str(folder / "train"), steps=sched.steps, batch_size=sched.batch_size, lr=sched.lr,
                       seed=args.seed if seed is None else seed, threads=sched.threads, progress=not args.no_progress, log_every=10,
                       checkpoint_every=max(50, sched.steps // 10),
                       device=args.device, clip_length=sched.clip_length, clip_stride=sched.clip_stride,
                       router_warmup=sched.router_warmup)


def world_roots(args) -> tuple[Path, Path]:
    """``--train-root`` and ``--longtail-root``; by default ``data/train`` and ``data/longtail``,
    with ``--quick`` under ``OUT/data`` so the smoke world never sits where a full run looks."""
    data = Path(args.out) / "data" if args.quick else Path("data")
    return (Path(args.train_root) if args.train_root else data / "train",
            Path(args.longtail_root) if args.longtail_root else data / "longtail")


def check_run(args, sched: Schedule, rows: list[Row]) -> None:
    """Every option checked before any world is generated (which takes minutes at the default sizes)."""

    for key in ("val_every", "longtail_every", "workers", "sweeps"):
        value = getattr(sched, key)
        if not isinstance(value, int) or value < 1:
            raise ConfigError(f"--{key.replace('_', '-')} must be at least 1, got {value!r}")
    if sched.augment not in AUGMENT_PRESETS:
        raise ConfigError(f"--augment-preset {sched.augment!r}: choose one of {', '.join(AUGMENT_PRESETS)}")
    if sched.init and not Path(sched.init).exists():
        raise ConfigError(f"--init {sched.init}: no such checkpoint")
    train_config(args, sched, Path(args.out) / "check")
    check_device(args.device, types=("cpu", "cuda", "mps"))
    for row in rows:
        row_config(args.config, ROW_BY_NAME[row.same_as or row.name], args.quick)
        if row.temporal and sched.clip_length < 2:
            raise ConfigError(f"--clip-length {sched.clip_length}: row {row.name} trains its detector through time "
                              "(clips of one scene); give at least 2")


def row_dir(out: Path, name: str, seed: int, seeds: tuple[int, ...]) -> Path:
    """The folder of one row's run with one training seed: ``OUT/ROW`` when the run has one seed,
    ``OUT/ROW/seed-K`` when it has several (``--seeds``)."""
    return out / name if len(seeds) == 1 else out / name / f"seed-{seed}"


def run_row(row: Row, args, sched: Schedule, train_root: Path, longtail_root: Path, folder: Path,
            seed: int) -> dict:
    """Train one row with one seed and evaluate it on synth_val and longtail (``folder``: its ``row_dir``)."""

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    model = build_detector(row_config(args.config, row, args.quick))
    config = model.config
    init_info = None
    if sched.init:

        init_info = init_from(model, sched.init, tuple(sched.init_exclude))
        init_info["fresh"] = sorted({k.split(".")[0] for k in init_info["fresh"]})
    dataset = build_dataset(train_root, "v1.0-ehope", "synth_train", sweeps=sched.sweeps,
                            augment=TrainAugment(preset=sched.augment), seed=seed)
    cfg = train_config(args, sched, folder, seed)
    resume = None
    if has_training_state(folder / "train" / "last") and not (folder / "train" / "final.safetensors").exists():
        resume = folder / "train" / "last.safetensors"  # an interrupted reproduce run picks up here
    result = train(model, dataset, cfg, model_config=config, resume=resume,
                   data_info={"dataroot": str(train_root), "split": "synth_train", "sweeps": sched.sweeps,
                              "augment": TrainAugment(preset=sched.augment).record()},
                   extra={"row": row.name, "init": init_info})
    train_s = time.perf_counter() - t0
    model.eval()
    metrics = {"row": row.name, "seed": seed, "dir": str(folder), "train_wall_s": train_s,
               "train_frames_per_s": result.frames_per_s, "train_steps": result.step, "final_loss": result.last_loss,
               "init": init_info, "schedule": dataclasses.asdict(sched)}
    for split, root, key, max_frames, every in (
            ("synth_val", train_root, "val", sched.val_max_frames, sched.val_every),
            ("longtail", longtail_root, "longtail", sched.longtail_max_frames, sched.longtail_every)):
        opts = EvalOptions(checkpoint=str(result.checkpoint), dataroot=str(root), out=str(folder / f"eval_{key}"),
                           split=split, device=args.device, threads=sched.threads,
                           trackers=(row.tracker, *(row.also_tracked if key == "longtail" else ())),
                           max_frames=max_frames, force=True, progress=not args.no_progress, workers=sched.workers,
                           scenes=eval_scenes(root, split, every))
        t1 = time.perf_counter()
        metrics[key] = evaluate(opts, model=model, model_config=config,
                                meta=_meta(result.checkpoint))
        metrics[f"{key}_eval_wall_s"] = time.perf_counter() - t1
        metrics[key]["frame_intervals"] = frame_intervals(metrics[key]["per_frame"])
    atomic_write_json(folder / "row.json", _slim(metrics), indent=2)
    return metrics


def load_row(path: Path, seed: int) -> dict:
    """A row's ``row.json`` (``--reuse``), with what older versions did not write: its seed, its
    folder, and the intervals of GFLOPs and latency (from its evaluations' per-frame records)."""
    m = read_json(path, what="row summary")
    if not isinstance(m, dict) or "val" not in m or "longtail" not in m:
        raise DataError(f"{path}: not a reproduce row summary (no 'val' and 'longtail' evaluations)")
    m.setdefault("seed", seed)
    m["dir"] = str(path.parent)
    for key in ("val", "longtail"):
        if "frame_intervals" not in m[key]:
            frames = _per_frame(m, key)
            if frames:
                m[key]["frame_intervals"] = frame_intervals(frames)
    return m


def eval_scenes(root: Path, split: str, every: int) -> tuple[str, ...] | None:
    """Every ``every``-th scene of ``split`` plus each scene holding an occlusion event (> 5 s).

    The event scenes are always kept so that Occ-Track counts every event of the suite;
    ``every = 1`` is the whole split (None).
    """
    if every <= 1:
        return None

    names = NuScenesFrames(root, split=split, with_annotations=False).scene_names()
    try:
        events = {o.scene_name for o in load_side_table(root).events(5.0)}
    except (FileNotFoundError, OSError):
        events = set()
    return tuple(n for k, n in enumerate(names) if k % every == 0 or n in events)


def _meta(path):

    return read_meta(path)


def _slim(m: dict) -> dict:
    """Row summary without the per-frame lists."""
    out = {}
    for k, v in m.items():
        if isinstance(v, dict):
            v = {kk: vv for kk, vv in v.items() if kk not in ("per_frame", "detection")}
        out[k] = v
    return out


def _per_frame(m: dict, key: str) -> list[dict] | None:
    """An evaluation's per-frame records: in memory after a run, else from its ``metrics.json``."""
    frames = m.get(key, {}).get("per_frame")
    if frames is not None or "dir" not in m:
        return frames
    path = Path(m["dir"]) / f"eval_{key}" / "metrics.json"
    return read_json(path, what="metrics file").get("per_frame") if path.is_file() else None


# ---------------------------------------------------------------------------------------
# Intervals of the per-frame figures: GFLOPs and latency, resampled by scene
#
# mAP, NDS, LT-mAP and Occ-Track come with their scene-bootstrap intervals from ``ehope eval``
# (metrics["intervals"], ehope.metrics.bootstrap). GFLOPs per frame (a mean) and latency (a
# median over the warm frames) are resampled here with the same unit (whole scenes), the same
# draws (``scene_draws`` over the sorted scene names) and the same percentile interval.


class FrameFigures:
    """Per-frame GFLOPs and latency of one evaluation, as functions of scene multiplicities."""

    def __init__(self, per_frame: list[dict], scenes: tuple[str, ...] | None = None):
        self.scenes = tuple(sorted({f["scene_name"] for f in per_frame})) if scenes is None else tuple(scenes)
        index = {s: k for k, s in enumerate(self.scenes)}
        rows = [f for f in per_frame if f["scene_name"] in index]
        scene = np.array([index[f["scene_name"]] for f in rows], np.int64)
        size = len(self.scenes)
        self._gflops = np.bincount(scene, weights=[f["gflops"] for f in rows], minlength=size)
        self._frames = np.bincount(scene, minlength=size)
        warm = [f for f in rows if f["warm"] and f["latency_s"] is not None]
        latency = np.array([1e3 * f["latency_s"] for f in warm], float)
        order = np.argsort(latency, kind="stable")
        self._latency = latency[order]
        self._latency_scene = np.array([index[f["scene_name"]] for f in warm], np.int64)[order]

    def gflops(self, weights: np.ndarray) -> np.ndarray:
        """(R,) mean GFLOPs per frame of each row of scene multiplicities (R, S)."""
        weights = np.atleast_2d(weights)
        frames = weights @ self._frames
        return np.divide(weights @ self._gflops, frames, out=np.full(len(weights), np.nan), where=frames > 0)

    def latency_ms(self, weights: np.ndarray) -> np.ndarray:
        """(R,) median latency (ms) of the warm frames, each listed as often as its scene is drawn:
        ``np.median`` of that list (the mean of its two middle values when their number is even)."""
        weights = np.atleast_2d(weights)
        out = np.full(len(weights), np.nan)
        if not len(self._latency):
            return out
        for lo in range(0, len(weights), 128):
            cum = np.cumsum(weights[lo:lo + 128][:, self._latency_scene], axis=1)
            total = cum[:, -1]
            # The k-th value (0-based) of the sorted, repeated list: the first with cum > k.
            first = (cum <= ((total - 1) // 2)[:, None]).sum(axis=1)
            second = (cum <= (total // 2)[:, None]).sum(axis=1)
            last = len(self._latency) - 1
            mid = 0.5 * (self._latency[np.minimum(first, last)] + self._latency[np.minimum(second, last)])
            out[lo:lo + 128] = np.where(total > 0, mid, np.nan)
        return out

    def identity(self) -> np.ndarray:
        return np.ones((1, len(self.scenes)), np.int64)


def frame_intervals(per_frame: list[dict], n: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                    level: float = DEFAULT_LEVEL) -> dict:
    """95 % scene-bootstrap intervals of GFLOPs per frame and of the latency median."""
    if not per_frame:
        return {}
    ff = FrameFigures(per_frame)
    draws = scene_draws(len(ff.scenes), n, seed)
    return {name: percentile_interval(float(stat(ff.identity())[0]), stat(draws), level, seed).to_dict()
            for name, stat in (("gflops", ff.gflops), ("latency_ms", ff.latency_ms))}


# ---------------------------------------------------------------------------------------
# The figures of a row: values and intervals


def _figure(value, interval: dict | None) -> dict:
    """{value, low, high}: the evaluation's figure and its interval's bounds (None without one)."""
    ok = isinstance(interval, dict) and "low" in interval
    return {"value": value, "low": interval["low"] if ok else None, "high": interval["high"] if ok else None}


def split_figures(m: dict, row: Row) -> dict:
    """The figures of one evaluation of ``row``: mAP, NDS, LT-mAP, Occ-Track per tracker (with its
    events), GFLOPs per frame and latency, each with its interval; frames, scenes and routes."""
    iv = m.get("intervals") or {}
    if "error" in iv:
        iv = {}
    occ = {}
    for tracker, o in m.get("occlusion", {}).items():
        if isinstance(o, dict) and "error" not in o:
            occ[tracker] = {**_figure(o.get("occ_track"), iv.get("occ_track", {}).get(tracker)),
                            "events": o.get("events"), "successes": o.get("successes")}
    fi = m.get("frame_intervals") or {}
    return {"frames": m.get("frames"), "scenes": iv.get("scenes", m.get("scenes")),
            "map": _figure(m.get("map"), iv.get("map")), "nds": _figure(m.get("nds"), iv.get("nds")),
            "lt_map": _figure(m.get("lt_map"), iv.get("lt_map")), "occ_track": occ,
            "gflops": _figure(m.get("gflops_per_frame_mean"), fi.get("gflops")),
            "latency_ms": _figure(m.get("latency_ms_median"), fi.get("latency_ms")),
            "routes": m.get("routes", {})}


def _runs(value) -> list[dict]:
    """A row's results: one metrics dict per training seed (a single dict is one seed)."""
    return [value] if isinstance(value, dict) else list(value)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def _mean(values) -> float | None:
    values = [v for v in values if _finite(v)]
    return float(np.mean(values)) if values else None


# ---------------------------------------------------------------------------------------
# Claims: paired differences over the same evaluation scenes, with verdicts

NON_INFERIORITY_MARGIN = 0.01  # "loses no accuracy": B − A may go down to −1 mAP point
HIGHWAY_GFLOPS_CUT = 0.38  # the paper's compute saving of adaptive routing, asked of the highway frames
HIGHWAY_LATENCY_CUT = 0.30  # the latency cut asked of the highway frames (the paper: −38 % on simple scenes)


@dataclass(frozen=True)
class Claim:
    """A claim of the paper as a figure of row B against row A on the same evaluation scenes.

    ``figure``: "map", "nds", "lt_map" or "occ_track" (each row's own tracker): the paired
    difference B − A; "highway_gflops_cut" / "highway_latency_cut": 1 − B / A on the frames of
    the highway scenes. Met when the figure's whole interval lies above ``threshold``, not met
    when it lies below, not resolved when it contains it (``claim_verdict``).
    """

    key: str
    text: str  # the claim, as tested here
    paper: str  # the paper's figures for it
    a: str  # the row B is measured against
    b: str
    split: str  # "val" (synth_val) or "longtail"
    figure: str
    threshold: float = 0.0
    tracker: str | None = None  # occ_track under this tracker for both rows (None: each row's own)

    @property
    def cut(self) -> bool:
        return self.figure.endswith("_cut")

    def rule(self) -> str:
        if self.cut:
            return (f"met when the interval of the cut lies above {100 * self.threshold:.0f} %, not met when it "
                    "lies below, else not resolved")
        if self.threshold < 0:
            margin = f"−{100 * -self.threshold:g} {LABELS.get(self.figure, self.figure)} point"
            return (f"non-inferiority with a margin of {margin[1:]}: met when the interval's lower end is above "
                    f"{margin}, not met when its upper end is below {margin}, else not resolved")
        return "met when the interval lies above 0, not met when it lies below 0, not resolved when it contains 0"


CLAIMS: tuple[Claim, ...] = (
    Claim("adaptive_no_loss_val", "Adaptive routing loses no accuracy against static deep",
          "no accuracy loss (Table 1: Ours† adaptive vs Ours static; abstract)", "static", "adaptive", "val", "map",
          -NON_INFERIORITY_MARGIN),
    Claim("adaptive_no_loss_longtail", "Adaptive routing loses no accuracy against static deep on the long tail",
          "no accuracy loss (abstract)", "static", "adaptive", "longtail", "map", -NON_INFERIORITY_MARGIN),
    *(Claim(f"highway_gflops_{split}", f"Adaptive routing cuts the GFLOPs of highway frames by ≥ {100 * HIGHWAY_GFLOPS_CUT:.0f} %",
            "21.7 vs 35.1 GFLOPs (−38 %); 61 % of highway frames shallow", "static", "adaptive", split,
            "highway_gflops_cut", HIGHWAY_GFLOPS_CUT) for split in ("val", "longtail")),
    *(Claim(f"highway_latency_{split}", f"Adaptive routing cuts the latency of highway frames by ≥ {100 * HIGHWAY_LATENCY_CUT:.0f} %",
            "−38 % latency on simple scenes", "static", "adaptive", split, "highway_latency_cut", HIGHWAY_LATENCY_CUT)
      for split in ("val", "longtail")),
    Claim("ghn_vs_transformer", "The GHN beats Transformer interaction (both static deep; the GHN row has the memory)",
          "Table 1: Ours above TransFusion", "transfusion", "static", "val", "map"),
    Claim("ghn_vs_none", "The GHN beats no interaction (both static deep; the GHN row has the memory)",
          "Table 1: Ours above CenterPoint", "centerpoint", "static", "val", "map"),
    Claim("ablation_euclidean", "(c) Removing the Grassmann features costs accuracy",
          "Table 3: (c) below the full model (a)", "euclidean", "adaptive", "val", "map"),
    Claim("ablation_pairwise", "(d) Removing the hyperedges costs accuracy",
          "Table 3: (d) below the full model (a)", "pairwise", "adaptive", "val", "map"),
    Claim("ablation_no_memory", "(e) Removing the Titans memory costs accuracy",
          "Table 3: (e) below the full model (a)", "no_memory", "adaptive", "val", "map"),
    Claim("ablation_random", "(f) Random routing costs accuracy",
          "Table 3: (f) below the full model (a)", "random", "adaptive", "val", "map"),
    Claim("memory_occ_track", "The memory keeps objects: Occ-Track with memory above without (hope vs kalman tracker)",
          "Table 3: (e) w/o Titans memory loses Occ-Track", "no_memory", "adaptive", "longtail", "occ_track"),
    Claim("memory_detector_occ_track", "The detector's memory alone keeps objects: Occ-Track of the full model "
          "above (e), both under the memoryless greedy tracker",
          "Table 3: (e) w/o Titans memory loses Occ-Track", "no_memory", "adaptive", "longtail", "occ_track",
          tracker="greedy"),
    Claim("recall_occ_track", "The memory keeps reporting hidden objects: Occ-Track of (a) + recall above (e), "
          "both under the memoryless greedy tracker",
          "Table 3: (e) w/o Titans memory loses Occ-Track", "no_memory", "recall", "longtail", "occ_track",
          tracker="greedy"),
    Claim("recall_map_cost", "Reporting hidden objects costs no mAP (recall vs the full model; hidden boxes are "
          "not in the devkit's ground truth)", "not claimed by the paper", "adaptive", "recall", "val", "map",
          -NON_INFERIORITY_MARGIN),
    Claim("memory_vs_transformer", "Occ-Track of the full model above the memoryless Transformer row",
          "61.3 % vs 38.7 % (Table 2: Ours vs TransFusion)", "transfusion", "adaptive", "longtail", "occ_track"),
    Claim("memory_vs_sparsedrive", "The episodic memory keeps objects better than SparseDrive's instance bank",
          "61.3 % vs 36.2 % Occ-Track (Table 2)", "sparsedrive", "adaptive", "longtail", "occ_track"),
    Claim("map_vs_sparsedrive", "mAP on the long tail above SparseDrive",
          "71.4 vs 67.1 mAP (Table 2)", "sparsedrive", "adaptive", "longtail", "map"),
    Claim("lt_map_vs_sparsedrive", "LT-mAP above SparseDrive",
          "56.8 vs 49.5 LT-mAP (Table 2)", "sparsedrive", "adaptive", "longtail", "lt_map"),
    Claim("map_vs_pointpillars", "mAP above PointPillars", "PointPillars 40.1 mAP (Table 1)",
          "pointpillars", "adaptive", "val", "map"),
)


def claim_verdict(interval: Interval | None, threshold: float = 0.0) -> str:
    """"met" when the whole interval lies above ``threshold``, "not met" when it lies below it,
    "not resolved" when it contains it (or is undefined)."""
    if interval is None or not (_finite(interval.low) and _finite(interval.high)):
        return "not resolved"
    if interval.low > threshold:
        return "met"
    if interval.high < threshold:
        return "not met"
    return "not resolved"


@dataclass
class SeedCheck:
    """One claim measured on the runs of one training seed."""

    seed: int
    a: float | None  # row A's figure (GFLOPs / ms for a cut)
    b: float | None
    difference: Interval | None  # B − A (the cut 1 − B / A) with its interval
    verdict: str
    note: str = ""

    def to_dict(self) -> dict:
        return {"seed": self.seed, "a": self.a, "b": self.b,
                "difference": self.difference.to_dict() if self.difference else None,
                "verdict": self.verdict, "note": self.note}


@dataclass
class ClaimCheck:
    """A claim over every seed both rows ran: per seed the paired interval and verdict; the claim's
    verdict is the one every seed gives ("not resolved" when they differ)."""

    claim: Claim
    seeds: list[SeedCheck]

    @property
    def verdict(self) -> str:
        verdicts = {s.verdict for s in self.seeds}
        return verdicts.pop() if len(verdicts) == 1 else "not resolved"

    @property
    def mean(self) -> float | None:
        return _mean([s.difference.value for s in self.seeds if s.difference])

    @property
    def spread(self) -> float | None:
        """Between-seed spread: max − min of the per-seed differences (None with one seed)."""
        values = [s.difference.value for s in self.seeds if s.difference and _finite(s.difference.value)]
        return float(max(values) - min(values)) if len(values) > 1 else None

    def to_dict(self) -> dict:
        c = self.claim
        return {"key": c.key, "claim": c.text, "paper": c.paper, "a": c.a, "b": c.b, "split": c.split,
                "figure": c.figure, "threshold": c.threshold, "rule": c.rule(), "verdict": self.verdict,
                "mean_difference": self.mean, "seed_spread": self.spread, "per_seed": [s.to_dict() for s in self.seeds]}


class _Records:
    """The evaluations' scene-bootstrap records and per-frame figures, each read once."""

    def __init__(self):
        self._boot: dict[Path, SceneBootstrap] = {}
        self._families: dict[str, dict[str, str]] = {}

    @staticmethod
    def folder(m: dict, key: str) -> Path:
        if "dir" not in m:
            raise DataError(f"row {m.get('row', '?')}: no run folder recorded, so no evaluation records")
        return Path(m["dir"]) / f"eval_{key}"

    def bootstrap(self, m: dict, key: str) -> SceneBootstrap:
        path = self.folder(m, key) / RECORDS_FILE
        if path not in self._boot:
            if not path.is_file():
                raise DataError(f"{path}: no scene-bootstrap records (evaluated by an older version or with "
                                "--bootstrap 0)")
            self._boot[path] = SceneBootstrap.load(path)
        return self._boot[path]

    def highway(self, m: dict, key: str) -> FrameFigures:
        frames = _per_frame(m, key)
        if not frames:
            raise DataError(f"{self.folder(m, key)}: no per-frame records")
        root = m[key].get("dataroot")
        if root not in self._families:
            self._families[root] = sample_families(root) if root else {}
        family = self._families[root]
        picked = [f for f in frames if family.get(f["sample_token"]) == "highway"]
        if not picked:
            raise DataError("no highway frames among the evaluated scenes (or no side table)")
        return FrameFigures(picked)


def _measure(claim: Claim, ma: dict, mb: dict, records: _Records, n: int, seed: int, level: float) -> SeedCheck:
    row_a, row_b = ROW_BY_NAME[claim.a], ROW_BY_NAME[claim.b]
    if claim.cut:
        fa, fb = records.highway(ma, claim.split), records.highway(mb, claim.split)
        if fa.scenes != fb.scenes:
            raise DataError(f"{claim.a} and {claim.b} were evaluated on different highway scenes")
        stat = FrameFigures.gflops if claim.figure == "highway_gflops_cut" else FrameFigures.latency_ms
        draws = scene_draws(len(fa.scenes), n, seed)
        pa, pb = float(stat(fa, fa.identity())[0]), float(stat(fb, fb.identity())[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            cut = percentile_interval(1 - pb / pa, 1 - stat(fb, draws) / stat(fa, draws), level, seed)
        shallow = (mb[claim.split].get("families", {}).get("highway", {}).get("route_share", {}) or {}).get("shallow")
        note = f"{claim.b} routes {_pct(shallow)} % of the highway frames shallow" if shallow is not None else ""
        return SeedCheck(mb.get("seed", 0), pa, pb, cut, claim_verdict(cut, claim.threshold), note)
    boot_a, boot_b = records.bootstrap(ma, claim.split), records.bootstrap(mb, claim.split)
    tracker_a, tracker_b = (claim.tracker, claim.tracker) if claim.tracker else (row_a.tracker, row_b.tracker)
    stat_a, stat_b = ((OCC_PREFIX + tracker_a, OCC_PREFIX + tracker_b) if claim.figure == "occ_track"
                      else (claim.figure, claim.figure))
    diff = paired_difference(boot_a, boot_b, stat_a, n, seed, level, stat_b=stat_b, names=(claim.a, claim.b))
    note = ""
    if claim.figure == "occ_track":
        events = len(boot_b.occlusion.get(tracker_b, EventRecords([], [])).scene)
        note = (f"{events} occlusion events (both {tracker_a} tracker)" if claim.tracker else
                f"{events} occlusion events ({tracker_a} vs {tracker_b} tracker)")
    return SeedCheck(mb.get("seed", 0), boot_a.point()[stat_a], boot_b.point()[stat_b], diff,
                     claim_verdict(diff, claim.threshold), note)


def check_claims(results: dict, n: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_SEED,
                 level: float = DEFAULT_LEVEL) -> tuple[list[ClaimCheck], list[tuple[Claim, list[str]]]]:
    """Every claim whose two rows ran (per seed both ran), and the others with their missing rows.

    A paired figure is ``paired_difference`` on the two rows' ``bootstrap.npz`` of the split (the
    same scene draws for both); a seed whose records are missing or not of the same scenes is
    "not resolved" with the reason.
    """
    runs = {name: {m.get("seed", 0): m for m in _runs(v)} for name, v in results.items()}
    records = _Records()
    checked, missing = [], []
    for claim in CLAIMS:
        absent = [r for r in (claim.a, claim.b) if r not in runs]
        if absent:
            missing.append((claim, absent))
            continue
        seeds = sorted(set(runs[claim.a]) & set(runs[claim.b]))
        if not seeds:
            missing.append((claim, [f"a seed run by both {claim.a} and {claim.b}"]))
            continue
        per = []
        for s in seeds:
            try:
                per.append(_measure(claim, runs[claim.a][s], runs[claim.b][s], records, n, seed, level))
            except (DataError, FileNotFoundError) as err:
                per.append(SeedCheck(s, None, None, None, "not resolved", str(err)))
        checked.append(ClaimCheck(claim, per))
    return checked, missing


# ---------------------------------------------------------------------------------------
# Tables


def _pct(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def _num(v, digits=2) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _signed(v, scale: float = 100) -> str:
    if not _finite(v):
        return "n/a"
    text = f"{scale * v:+.1f}"
    return "+0.0" if float(text) == 0 else text.replace("-", "−")


def _fig_text(f: dict | None, scale: float, digits: int, unit: str = "") -> str:
    """"value (low–high)", or the value alone when it has no interval."""
    if not f or not _finite(f.get("value")):
        return "n/a"
    text = f"{scale * f['value']:.{digits}f}{unit}"
    if _finite(f.get("low")) and _finite(f.get("high")):
        text += f" ({scale * f['low']:.{digits}f}–{scale * f['high']:.{digits}f})"
    return text


def _cell(figs: list[dict | None], scale: float = 100, digits: int = 1, unit: str = "") -> str:
    """A table cell over the seeds: one seed's "value (low–high)"; with several seeds the mean,
    then each seed's figure in brackets."""
    texts = [_fig_text(f, scale, digits, unit) for f in figs]
    if len(figs) == 1:
        return texts[0]
    mean = _mean([f.get("value") for f in figs if f])
    return f"{'n/a' if mean is None else f'{scale * mean:.{digits}f}{unit}'} [{'; '.join(texts)}]"


def _claim_line(check: ClaimCheck) -> str:
    c = check.claim
    split = "`synth_val`" if c.split == "val" else "the long-tail suite"
    if c.cut:
        what = "GFLOPs per frame" if "gflops" in c.figure else "latency median (ms)"
        label = f"{split}, highway frames, {what}: cut 1 − {c.b} / {c.a}"
    else:
        label = f"{split}, {'Occ-Track' if c.figure == 'occ_track' else LABELS.get(c.figure, c.figure)}, B − A = {c.b} − {c.a}"
    parts = []
    for s in check.seeds:
        d = s.difference
        if d is None:
            body = f"not measured: {s.note}"
        elif c.cut:
            digits = 2 if "gflops" in c.figure else 1
            body = (f"cut {_pct(d.value)} %, 95 % interval [{_pct(d.low)}, {_pct(d.high)}] % "
                    f"({c.b} {_num(s.b, digits)} vs {c.a} {_num(s.a, digits)}{'; ' + s.note if s.note else ''})")
        else:
            unit = "percentage points" if c.figure == "occ_track" else "points"
            body = (f"{_signed(d.value)} {unit}, 95 % interval [{_signed(d.low)}, {_signed(d.high)}] "
                    f"({c.b} {_pct(s.b)} vs {c.a} {_pct(s.a)}{'; ' + s.note if s.note else ''})")
        parts.append(body if len(check.seeds) == 1 else f"seed {s.seed}: {body}, {s.verdict}")
    ours = "; ".join(parts)
    if len(check.seeds) > 1 and check.mean is not None:
        unit = " %" if c.cut else " points"
        ours += (f"; mean over seeds {_pct(check.mean) if c.cut else _signed(check.mean)}{unit}, between-seed spread "
                 f"(max − min) {_pct(check.spread)}{unit}")
    return f"- **{c.text}** ({label}): {ours}. Paper: {c.paper}. Rule: {c.rule()}. Verdict: **{check.verdict}**."


def make_tables(results: dict, command: str, quick: bool, machine: str,
                claims: tuple[list[ClaimCheck], list] | None = None) -> dict[str, str]:
    """Markdown for table1.md, table2.md, table3.md and claims.md from per-row results (a row's
    metrics, or one per seed); ``claims`` from ``check_claims`` (computed here when None)."""
    runs = {name: _runs(v) for name, v in results.items()}
    seeds = sorted({m.get("seed", 0) for v in runs.values() for m in v})
    head = [f"Command: `{command}`", "", (f"Measured on {machine}. CPU latency is the median per-frame "
            "`model.predict` wall time after 3 warm-up frames, one frame at a time; the CPU was shared "
            "with other jobs, so latencies are noisy."), "",
            "Figures: value (95 % scene-bootstrap interval, low–high; `ehope.metrics.bootstrap`, "
            "docs/training.md § Intervals) where the evaluation has one." +
            (f" Training seeds {', '.join(map(str, seeds))}: a cell is the mean over the seeds, then each seed's "
             "figure with its interval in brackets, in seed order." if len(seeds) > 1 else ""), ""]
    any_row = next((v[0] for v in runs.values() if v), None)
    if any_row and any_row.get("schedule"):
        sc = any_row["schedule"]
        start = (f"every row starts from `{sc['init']}` with {', '.join(sc['init_exclude'])} fresh"
                 if sc.get("init") else "every row trains from scratch")
        frames = lambda key: any_row.get(key, {}).get("frames", "?")
        head += [(f"Schedule per row: {sc['steps']} steps × {sc['batch_size']} frames (clips of {sc['clip_length']}, "
                 f"{sc['clip_stride']} frames apart), peak lr {sc['lr']}, soft-routing warm-up {sc['router_warmup']}; "
                 f"{start}. Evaluated on {frames('val')} `synth_val` frames (one scene in {sc['val_every']}) and "
                 f"{frames('longtail')} long-tail frames (one scene in {sc['longtail_every']}, plus every scene with "
                 "an occlusion event; see results/README.md)."), ""]
    if quick:
        head.insert(0, "**Quick smoke run (`--quick`): a tiny world and 4 training steps. These numbers "
                       "only show the pipeline runs; they say nothing about the method.**\n")

    def resolve(name) -> list[dict] | None:
        return runs.get(ROW_BY_NAME[name].same_as or name)

    def figs(name, key) -> list[dict]:
        return [split_figures(m[key], ROW_BY_NAME[ROW_BY_NAME[name].same_as or name]) for m in resolve(name)]

    def wall(name):
        ms = resolve(name)
        train_s = _mean([m.get("train_wall_s") for m in ms]) or 0.0
        evals = _mean([m.get("val_eval_wall_s", 0) + m.get("longtail_eval_wall_s", 0) for m in ms]) or 0.0
        return f"{train_s / 60:.1f} (+{evals / 60:.1f} eval)"

    def occ(fs, tracker) -> list[dict | None]:
        return [f["occ_track"].get(tracker) for f in fs]

    t1 = head + ["Table 1 analogue: `synth_val` of the embedded world (paper: nuScenes val).", "",
                 "| Method | mAP↑ | NDS↑ | GFLOPs↓ | CPU latency ms↓ | train min |", "|---|---|---|---|---|---|"]
    for name in TABLE1:
        if resolve(name) is None:
            continue
        v = figs(name, "val")
        t1.append(f"| {ROW_BY_NAME[name].label} | {_cell([f['map'] for f in v])} | {_cell([f['nds'] for f in v])} | "
                  f"{_cell([f['gflops'] for f in v], 1, 2)} | {_cell([f['latency_ms'] for f in v], 1, 1)} | {wall(name)} |")
    quoted = [f"{ROW_BY_NAME[n].label} {ROW_BY_NAME[n].paper}" for n in TABLE1 if ROW_BY_NAME[n].paper and resolve(n)]
    if quoted:
        t1 += ["", "The paper's Table 1 (nuScenes val, full-size models) for comparison: " + "; ".join(quoted) + "."]
    t2 = head + [("Table 2 analogue: the long-tail suite (paper: CARLA-LongTail). Occ-Track over "
                 "occlusion events > 5 s, each row with its own tracker."), "",
                 "| Method | mAP↑ | LT-mAP↑ | Occ-Track↑ | events | tracker |", "|---|---|---|---|---|---|"]
    for name in TABLE2:
        if resolve(name) is None:
            continue
        lt, tracker = figs(name, "longtail"), ROW_BY_NAME[name].tracker
        events = next((o["events"] for o in occ(lt, tracker) if o and o.get("events") is not None), None)
        t2.append(f"| {ROW_BY_NAME[name].label} | {_cell([f['map'] for f in lt])} | {_cell([f['lt_map'] for f in lt])} | "
                  f"{_cell(occ(lt, tracker))} | {events if events is not None else 'n/a'} | {tracker} |")
    for name in dict.fromkeys(TABLE2 + TABLE3):
        if resolve(name) is None or not ROW_BY_NAME[name].also_tracked:
            continue
        lt = figs(name, "longtail")
        others = ", ".join(f"{t} {_cell(occ(lt, t), unit='%')}" for t in ROW_BY_NAME[name].also_tracked)
        t2 += ["", f"Occ-Track of {ROW_BY_NAME[name].label}'s detections under other trackers: {others}."]
    quoted = [f"{ROW_BY_NAME[n].label} {ROW_BY_NAME[n].paper_longtail}" for n in TABLE2
              if ROW_BY_NAME[n].paper_longtail and resolve(n)]
    if quoted:
        t2 += ["", "The paper's Table 2 (CARLA-LongTail, full-size models) for comparison: " + "; ".join(quoted) + "."]
    t3 = head + ["Table 3 analogue: ablations; mAP and GFLOPs on `synth_val`, Occ-Track on the long-tail suite.", "",
                 "| Variant | mAP | GFLOPs | Occ-Trk | CPU latency ms | train min |", "|---|---|---|---|---|---|"]
    for name in TABLE3:
        if resolve(name) is None:
            continue
        v, lt = figs(name, "val"), figs(name, "longtail")
        note = f" (= {ROW_BY_NAME[name].same_as})" if ROW_BY_NAME[name].same_as else ""
        t3.append(f"| {ROW_BY_NAME[name].label}{note} | {_cell([f['map'] for f in v])} | "
                  f"{_cell([f['gflops'] for f in v], 1, 2)} | {_cell(occ(lt, ROW_BY_NAME[name].tracker))} | "
                  f"{_cell([f['latency_ms'] for f in v], 1, 1)} | {wall(name)} |")
    checked, missing = claims if claims is not None else check_claims(results)
    text = head + [("Claims of the paper, each as a paired difference over the same evaluation scenes (the two rows' "
                   "scene-bootstrap records resampled with the same scene draws), reported either way. Verdicts: "
                   "met / not met / not resolved (the interval contains the claim's threshold: 0 for \"B above A\", "
                   f"−{100 * NON_INFERIORITY_MARGIN:g} mAP point for \"loses no accuracy\", the cut asked for on highway "
                   "frames); with several seeds, "
                   "the verdict all seeds give, else not resolved. Rules in results/README.md."), ""]
    text += [_claim_line(c) for c in checked] or ["- not enough rows run to check any claim."]
    if missing:
        text += ["", "Not checked (rows not run): " + "; ".join(f"{c.key} ({', '.join(m)})" for c, m in missing) + "."]
    return {"table1.md": "\n".join(t1) + "\n", "table2.md": "\n".join(t2) + "\n",
            "table3.md": "\n".join(t3) + "\n", "claims.md": "\n".join(text) + "\n"}


# ---------------------------------------------------------------------------------------
# reproduce.json: every row's runs, figures with intervals, and the claims

RESULTS_FORMAT = 2  # version of reproduce.json


def reproduce_record(results: dict, claims: tuple[list[ClaimCheck], list], *, command: str, quick: bool,
                     machine: dict, sched: Schedule, config: str, data_seed: int,
                     world_wall_s: dict) -> dict:
    """reproduce.json: per row its config, and per seed its folder, wall time per stage and every
    figure with its interval; per row the mean over seeds; the claims with their per-seed checks."""
    rows = {}
    for row in ROWS:
        if row.same_as and row.same_as in results:
            rows[row.name] = {"label": row.label, "same_as": row.same_as}
        if row.name not in results:
            continue
        seeds = []
        for m in _runs(results[row.name]):
            seeds.append({
                "seed": m.get("seed", 0), "dir": m.get("dir"),
                "checkpoint": m.get("val", {}).get("checkpoint"), "cpu": m.get("val", {}).get("cpu"),
                "wall_s": {"train": m.get("train_wall_s"), "eval_val": m.get("val_eval_wall_s"),
                           "eval_longtail": m.get("longtail_eval_wall_s")},
                "train_steps": m.get("train_steps"), "final_loss": m.get("final_loss"), "init": m.get("init"),
                "val": split_figures(m["val"], row), "longtail": split_figures(m["longtail"], row)})
        mean = {}
        for key in ("val", "longtail"):
            mean[key] = {f: _mean([s[key][f]["value"] for s in seeds]) for f in ("map", "nds", "lt_map", "gflops", "latency_ms")}
            trackers = sorted({t for s in seeds for t in s[key]["occ_track"]})
            mean[key]["occ_track"] = {t: _mean([s[key]["occ_track"].get(t, {}).get("value") for s in seeds])
                                      for t in trackers}
        rows[row.name] = {
            "label": row.label,
            "config": {"base": config, "detector": row.detector, "interaction": row.interaction,
                       "routing": row.routing, "memory": row.memory, "tracker": row.tracker,
                       "also_tracked": list(row.also_tracked), "recall": row.recall},
            "seeds": seeds, "mean": mean}
    checked, missing = claims
    return {"format": RESULTS_FORMAT, "command": command, "quick": quick, "machine": machine,
            "schedule": dataclasses.asdict(sched), "data_seed": data_seed,
            "seeds": sorted({m.get("seed", 0) for v in results.values() for m in _runs(v)}),
            "world_wall_s": world_wall_s,
            "intervals": {"unit": "scene", "kind": "percentile", "resamples": DEFAULT_RESAMPLES,
                          "seed": DEFAULT_SEED, "level": DEFAULT_LEVEL},
            "rows": rows, "claims": [c.to_dict() for c in checked],
            "claims_not_checked": [{"key": c.key, "missing": m} for c, m in missing]}


# ---------------------------------------------------------------------------------------
# Command line


def seed_list(text: str) -> tuple[int, ...]:
    """``--seeds 0,1``: distinct training seeds, in the order given."""
    seeds = tuple(argtypes.seed(s) for s in comma_list(text))
    if not seeds:
        raise argparse.ArgumentTypeError("no seeds given")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"a seed is listed twice: {text!r}")
    return seeds


def add_arguments(p: argparse.ArgumentParser) -> None:
    names = ", ".join(r.name for r in ROWS)
    p.add_argument("--rows", default="all", help=f"comma-separated rows or 'all' ({names})")
    p.add_argument("--config", default=str(TINY_CONFIG),
                   help="base model config, a YAML path or a shipped name (default: the shipped ehope_tiny)")
    p.add_argument("--train-root", default=None,
                   help="training-suite dataroot; generated if absent or empty, reused only if made with this run's "
                        "settings (default: data/train, or OUT/data/train with --quick)")
    p.add_argument("--longtail-root", default=None,
                   help="long-tail-suite dataroot; generated if absent or empty, reused only if made with this run's "
                        "settings (default: data/longtail, or OUT/data/longtail with --quick)")
    p.add_argument("--out", default="runs/reproduce", help="folder for per-row checkpoints and metrics (default: %(default)s)")
    p.add_argument("--results", default=None, help="folder for the markdown tables (default: results/, or OUT/results with --quick)")
    p.add_argument("--steps", type=int, default=None, help=f"training steps per row (default: {Schedule().steps})")
    p.add_argument("--batch-size", type=int, default=None, help=f"frames per step (default: {Schedule().batch_size})")
    p.add_argument("--threads", type=argtypes.positive_int, default=None, help=f"torch CPU threads (default: {Schedule().threads})")
    p.add_argument("--lr", type=float, default=None, help=f"peak learning rate (default: {Schedule().lr})")
    p.add_argument("--clip-length", type=int, default=None, help=f"frames per training clip, the memory's training signal (default: {Schedule().clip_length})")
    p.add_argument("--router-warmup", type=float, default=None, help=f"share of steps with soft routing (default: {Schedule().router_warmup})")
    p.add_argument("--sweeps", type=int, default=None, help="stacked LiDAR sweeps per training frame, as the trunk was "
                   f"trained (the v2 weights: 3; default: {Schedule().sweeps})")
    p.add_argument("--augment-preset", dest="augment", choices=tuple(AUGMENT_PRESETS), default=None,
                   help=f"augmentation preset of every row's training (the v2 weights: v2; default: {Schedule().augment})")
    p.add_argument("--init", default=None, help="fine-tuning protocol: every row starts from these weights (pillars, backbone, heads; "
                   "the parts named by --init-exclude start fresh); default: every row from scratch")
    p.add_argument("--init-exclude", default=None, help=f"comma-separated prefixes kept fresh under --init (default: {','.join(Schedule().init_exclude)})")
    p.add_argument("--val-every", type=int, default=None, help="evaluate every K-th synth_val scene (default: 1 = all)")
    p.add_argument("--longtail-every", type=int, default=None, help="evaluate every K-th long-tail scene plus every scene with an occlusion event (default: 1 = all)")
    p.add_argument("--workers", type=int, default=None, help="evaluation processes, 1 thread each (default: 1)")
    p.add_argument("--reuse", action="store_true", help="rows whose OUT/ROW/row.json exists are read, not re-run "
                   "(run rows in separate processes, then build the tables once)")
    p.add_argument("--val-max-frames", type=argtypes.positive_int, default=None, help="evaluate only the first N synth_val frames")
    p.add_argument("--longtail-max-frames", type=argtypes.positive_int, default=None, help="evaluate only the first N long-tail frames")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="seed for data generation, and for training unless "
                   "--seeds is given (default: %(default)s)")
    p.add_argument("--seeds", type=seed_list, default=None, help="comma-separated training seeds: every row is trained "
                   "and evaluated once per seed (OUT/ROW/seed-K), the tables give the mean and each seed's figure, "
                   "the claims every seed's paired check (default: --seed alone, in OUT/ROW)")
    p.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="smoke run: tiny world, tiny model, 4 steps per row")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--force", action="store_true", help="overwrite existing tables")


def parse_rows(spec: str) -> list[Row]:
    if spec == "all":
        return list(ROWS)
    rows = []
    for name in (s.strip() for s in spec.split(",") if s.strip()):
        if name not in ROW_BY_NAME:
            raise ConfigError(f"--rows: unknown row {name!r}; choose from {', '.join(ROW_BY_NAME)}")
        rows.append(ROW_BY_NAME[name])
    if not rows:
        raise ConfigError("--rows: no rows given")
    return rows


RESULT_FILES = ("table1.md", "table2.md", "table3.md", "claims.md", "reproduce.json")


def run(args: argparse.Namespace) -> int:
    rows = parse_rows(args.rows)
    seeds = tuple(args.seeds) if getattr(args, "seeds", None) else (args.seed,)
    sched = dataclasses.replace(QUICK) if args.quick else Schedule()
    for key in ("steps", "batch_size", "threads", "val_max_frames", "longtail_max_frames", "lr", "clip_length",
                "router_warmup", "sweeps", "augment", "init", "val_every", "longtail_every", "workers"):
        if getattr(args, key, None) is not None:
            setattr(sched, key, getattr(args, key))
    if args.init_exclude is not None:
        sched.init_exclude = tuple(x.strip() for x in args.init_exclude.split(",") if x.strip())
    check_run(args, sched, rows)
    out = Path(args.out)
    results_dir = Path(args.results) if args.results else (out / "results" if args.quick else Path("results"))
    for name in RESULT_FILES:
        check_writable(results_dir / name, args.force, kind="file")
    train_root, longtail_root = world_roots(args)
    # Both worlds checked before either is generated (a mismatch fails in a second).
    train_action = check_world(train_root, "train", sched, args.seed, "--train-root")
    longtail_action = check_world(longtail_root, "longtail", sched, args.seed, "--longtail-root")
    world_wall_s = {}
    t0 = time.perf_counter()
    train_root = ensure_world(train_root, "train", sched, args.seed, "--train-root", train_action)
    world_wall_s["train"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    longtail_root = ensure_world(longtail_root, "longtail", sched, args.seed, "--longtail-root", longtail_action)
    world_wall_s["longtail"] = time.perf_counter() - t0

    results: dict[str, list[dict]] = {}
    for row in rows:
        needed = row.same_as or row.name
        if needed in results:
            continue
        results[needed] = []
        for seed in seeds:
            folder = row_dir(out, needed, seed, seeds)
            label = needed if len(seeds) == 1 else f"{needed}, seed {seed}"
            if args.reuse and (folder / "row.json").is_file():
                print(f"== row {label}: reusing {folder / 'row.json'}", file=sys.stderr)
                results[needed].append(load_row(folder / "row.json", seed))
                continue
            print(f"== row {label}", file=sys.stderr)
            results[needed].append(run_row(ROW_BY_NAME[needed], args, sched, train_root, longtail_root, folder, seed))
    command = "ehope reproduce " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else "ehope reproduce"

    machine = f"{cpu_description()} CPU, {sched.threads} torch thread(s), torch {torch.__version__}, device {args.device}"
    claims = check_claims(results)
    tables = make_tables(results, command, args.quick, machine, claims)
    record = reproduce_record(results, claims, command=command, quick=args.quick,
                              machine={"cpu": cpu_description(), "threads": sched.threads, "torch": torch.__version__,
                                       "device": args.device},
                              sched=sched, config=str(args.config), data_seed=args.seed, world_wall_s=world_wall_s)
    results_dir.mkdir(parents=True, exist_ok=True)
    for name, text in tables.items():
        atomic_write_text(results_dir / name, text)
    atomic_write_json(results_dir / "reproduce.json", record, indent=2)
    print(tables["table1.md"] + "\n" + tables["table2.md"] + "\n" + tables["table3.md"] + "\n" + tables["claims.md"])
    print(f"wrote {results_dir}")
    return 0
