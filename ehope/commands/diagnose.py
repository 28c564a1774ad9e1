"""``ehope diagnose``: where the detection accuracy goes, per class and by cause.

Scores detections with the devkit (AP, TP errors) and measures the causes on the same
boxes: class confusion, heading flips, velocity error by speed, recall by distance and by
LiDAR points, size outliers (``ehope.metrics.diagnostics``). The detections are either a
devkit result JSON (``--detections``, e.g. ``OUT/detection/results_nusc.json`` of
``ehope eval``) or made here by running a model as ``ehope eval`` does (``--checkpoint``,
default the shipped weights), frame by frame in scene order with the memory reset per
scene. Only the frames run (or, with a file, the frames selected) are scored.

Writes ``OUT/diagnostics.md``, ``OUT/diagnostics.json`` and the devkit's files in
``OUT/detection/``.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from ehope.commands.options import add_options, from_args
from ehope.errors import ConfigError


def _option(default, help: str, **meta):
    return field(default=default, metadata={"help": help, **meta})


@dataclass
class DiagnoseOptions:
    """Options of ``ehope diagnose`` (``--help`` lists them)."""

    dataroot: str = field(metadata={"help": "nuScenes-schema dataroot with ground truth"})
    out: str = field(metadata={"help": "output folder (diagnostics.md, diagnostics.json, detection/)"})
    version: str = _option("v1.0-ehope", "dataset version folder")
    split: str = _option("longtail", "split to diagnose")
    detections: str | None = _option(None, "devkit result JSON to diagnose (e.g. an eval's detection/results_nusc.json "
                                           "on this dataroot); without it the model of --checkpoint is run")
    checkpoint: str | None = _option(None, "model weights NAME.safetensors to run (default: the shipped ehope_tiny)")
    config: str | None = _option(None, "model config YAML (default: the one stored with the checkpoint)")
    max_frames: int | None = _option(None, "use only the first N frames of the split, in scene order (default: all)",
                                     min=1)
    frames_per_scene: int | None = _option(None, "use only the first N frames of every scene (spreads a short run "
                                                 "over all scene families; combines with --max-frames)", min=1)
    sweeps: int | None = _option(None, "LiDAR sweeps per frame when running the model (default: as trained)", min=1)
    device: str = _option("cpu", "torch device")
    threads: int = _option(1, "torch CPU threads when running the model", min=1)
    force: bool = _option(False, "overwrite an existing --out folder")
    progress: bool = _option(True, "no progress bar")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, DiagnoseOptions)


def selected_tokens(per_scene: dict[str, list[str]], max_frames: int | None,
                    frames_per_scene: int | None) -> list[str]:
    """Sample tokens per scene (in order) → the selected ones, in scene order."""
    tokens = [t for scene in per_scene.values() for t in scene[:frames_per_scene]]
    return tokens[:max_frames]


def run(args: argparse.Namespace) -> int:
    opts = from_args(DiagnoseOptions, args)
    return diagnose_command(opts)


def diagnose_command(opts: DiagnoseOptions) -> int:
    import torch

    from ehope.data import NuScenesFrames
    from ehope.data.loader import open_nuscenes
    from ehope.io import check_writable
    from ehope.metrics.diagnostics import diagnose, format_markdown, read_results

    if opts.detections is not None and (opts.checkpoint is not None or opts.config is not None or opts.sweeps):
        raise ConfigError("--detections diagnoses a result file; --checkpoint, --config and --sweeps run a model: "
                          "give one or the other")
    out = check_writable(opts.out, opts.force, kind="dir")
    nusc = open_nuscenes(opts.dataroot, opts.version)
    if opts.detections is not None:
        frames = NuScenesFrames(opts.dataroot, version=opts.version, split=opts.split, with_annotations=False,
                                nusc=nusc)
        per_scene = {s: [frames.ref(i).sample_token for i in frames.frames_of_scene(s)] for s in frames.scene_names()}
        tokens = selected_tokens(per_scene, opts.max_frames, opts.frames_per_scene)
        detections, attributes = read_results(nusc, opts.detections, tokens)
        source = f"file {opts.detections}"
    else:
        from ehope.engine.inference import data_sweeps, load_model, run_inference

        torch.set_num_threads(opts.threads)
        model, _, meta = load_model(opts.checkpoint, opts.config, opts.device)
        frames = NuScenesFrames(opts.dataroot, version=opts.version, split=opts.split,
                                sweeps=opts.sweeps or data_sweeps(meta), with_annotations=False, nusc=nusc)
        detections, attributes = {}, None
        budget = opts.max_frames
        for scene in frames.scene_names():
            if budget is not None and budget <= 0:
                break
            n = min(x for x in (opts.frames_per_scene, budget, len(frames.frames_of_scene(scene))) if x is not None)
            run_ = run_inference(model, frames, trackers={}, warmup=0, progress=False, max_frames=n, scenes=[scene])
            detections.update(run_.detections)
            budget = None if budget is None else budget - n
            if opts.progress:
                print(f"\r{len(detections)} frames run", end="", flush=True)
        if opts.progress:
            print()
        tokens = list(detections)
        source = f"checkpoint {opts.checkpoint or 'shipped ehope_tiny'} run here ({opts.device}, {opts.threads} thread(s))"
    if not tokens:
        raise ConfigError(f"split {opts.split!r} of {opts.dataroot}: no frames selected")
    report = diagnose(nusc, opts.dataroot, opts.version, opts.split, detections, tokens, out, source, attributes)
    print(format_markdown(report))
    print(f"wrote {out / 'diagnostics.md'}, {out / 'diagnostics.json'}")
    return 0
