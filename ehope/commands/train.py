"""``ehope train``: train a model, one process or many under ``torchrun``, with exact ``--resume``.

The options are the fields of ``TrainModel`` (the model config and starting weights),
``TrainData`` (the split), ``TrainAugment`` (``--augment-preset``, ``--gt-database``; a
recipe's ``augment:`` section sets single strengths) and ``TrainConfig`` (the loop) of
``ehope.engine.train_config``.
``--recipe NAME_OR_PATH`` (a shipped ``ehope/resources/configs/train/NAME.yaml`` or a file)
gives their values as defaults; options given on the command line override them. The loop
itself is ``ehope.engine.training.train``; docs/training.md describes it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from ehope.commands import argtypes
from ehope.commands.options import add_options, from_args
from ehope.engine.distributed import is_main_process, shutdown
from ehope.engine.train_config import (
    TrainAugment,
    TrainConfig,
    TrainData,
    TrainModel,
    check_device,
    load_recipe,
)
from ehope.engine.train_data import dataset_of
from ehope.engine.train_output import check_out_is_folder, check_output, resume_path
from ehope.engine.training import build_model, init_from, train
from ehope.errors import ConfigError
from ehope.resources import config_path, shipped_configs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recipe", default=None,
                   help="training recipe: a shipped name (e.g. ehope_tiny_detector, see ehope/resources/configs/train/) "
                        "or a YAML path; its values are the defaults, options given here override them")
    add_options(p, TrainModel)
    add_options(p, TrainData)
    add_options(p, TrainAugment)
    add_options(p, TrainConfig)
    p.add_argument("--resume", default=None, help="resume from a checkpoint (out/last.safetensors); 'auto' = OUT/last if present")
    p.add_argument("--force", action="store_true",
                   help="train into a non-empty --out folder, or resume into one that is not the checkpoint's own run "
                        "(overwrites its checkpoints, log and train_config.json)")


def _model_config(spec: str) -> Path:
    try:
        return config_path(spec)
    except ConfigError:
        raise ConfigError(f"--config {spec} not found: neither a file nor a shipped config "
                          f"({', '.join(shipped_configs())})") from None


def run(args: argparse.Namespace) -> int:
    recipe = load_recipe(args.recipe) if args.recipe else None
    # Every option is checked before anything is read or written.
    model_opts = from_args(TrainModel, args, recipe and recipe.model)
    data = from_args(TrainData, args, recipe and recipe.data)
    cfg = from_args(TrainConfig, args, recipe and recipe.train)
    # --augment (data.augment) is the flip preset, unless a preset is named (option, then recipe).
    augment = from_args(TrainAugment, args, {**({"preset": "flip"} if data.augment else {}),
                                             **((recipe and recipe.augment) or {})})
    if augment.gt_database is not None and cfg.clip_length > 1:
        raise ConfigError(f"--gt-database cannot be used with --clip-length {cfg.clip_length}: objects pasted into "
                          "a clip would move with the ego; paste in single-frame stages only")
    argtypes.check_run_numbers(cfg.seed, cfg.threads)
    check_device(cfg.device)
    config = _model_config(model_opts.config)
    out = Path(cfg.out)
    check_out_is_folder(out)
    resume = resume_path(args.resume, out)
    if is_main_process() and not args.force:
        check_output(out, resume, auto=args.resume == "auto")

    torch.manual_seed(cfg.seed)  # identical initial weights on every rank (DDP also broadcasts them)
    model = build_model(config, memory=model_opts.memory, recall=model_opts.recall)
    init_info = None
    if model_opts.init and resume is None:
        init_info = init_from(model, model_opts.init, model_opts.init_prefixes())
        if is_main_process():
            parts = ", ".join(sorted({k.split(".")[0] for k in init_info["fresh"]})) or "none"
            print(f"init from {model_opts.init}: {init_info['loaded']} tensors loaded, {len(init_info['fresh'])} "
                  f"fresh ({parts})")
    dataset, data_info = dataset_of(data, cfg.seed, augment)
    data_info.update(config_path=str(config), init=init_info and {k: v for k, v in init_info.items() if k != "fresh"})
    extra = {"command": " ".join(sys.argv)}
    if recipe is not None:
        extra["recipe"] = str(recipe.path)
    result = train(model, dataset, cfg, model_config=model.config, resume=resume, data_info=data_info, extra=extra)
    if is_main_process():
        state = "finished" if result.finished else "stopped (resumable)"
        how = "" if result.finished else f"; continue with --resume {result.checkpoint}"
        print(f"{state} at step {result.step}/{cfg.steps}: loss {result.last_loss:.4f}, "
              f"{result.frames_per_s:.2f} frames/s, {result.wall_s:.0f} s; weights {result.checkpoint}{how}")
    shutdown()
    return 0
