"""The output folder of a training run: which checkpoint ``resume`` means, and when ``out/`` may be written.

Rules (checked before anything is written, and skipped with ``force``):

- a fresh run needs an empty or new ``out/``;
- a folder that holds only what a run writes before its first checkpoint
  (``train_config.json``, ``log.jsonl``, ``tensorboard/``) is a run that died early: plain
  reruns are refused with a hint, ``--resume auto`` starts it again;
- a resume into a non-empty ``out/`` must be the checkpoint's own run: its
  ``train_config.json`` was written by ``ehope train`` with the checkpoint's options, or the
  folder holds nothing but the checkpoint itself.

``out/`` that is a file is refused even with ``force``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ehope.engine.checkpoint import (
    checkpoint_files,
    has_training_state,
    load_training_state,
    read_meta,
    resumable,
)
from ehope.engine.train_config import TrainConfig
from ehope.errors import CheckpointError, ConfigError
from ehope.io import OutputExistsError, check_writable

_LEFTOVERS = ("train_config.json", "log.jsonl", "tensorboard")


def check_out_is_folder(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out (--out) {out} is a file, not a folder")


def resume_path(resume: str | Path | None, out: Path) -> Path | None:
    """The checkpoint ``--resume`` names: ``auto`` = ``OUT/last`` when it exists (else None)."""
    if resume == "auto":
        return out / "last.safetensors" if has_training_state(out / "last") else None
    if resume is None:
        return None
    resume = Path(resume)
    if resume.is_dir():
        raise CheckpointError(f"--resume {resume} is a folder; give its checkpoint, e.g. {resume / 'last.safetensors'}")
    try:
        resumable(resume)
    except CheckpointError as err:
        raise CheckpointError(f"--resume {resume}: {err} (a resumable checkpoint is OUT/last.safetensors)") from None
    return resume


def check_output(out: Path, resume: Path | None, auto: bool) -> None:
    """Refuse to write into ``out`` unless the rules of the module docstring allow it."""
    if resume is not None:
        _check_resume_out(out, resume)
    elif out.is_dir() and any(out.iterdir()) and _leftovers_only(out):
        if not auto:
            raise OutputExistsError(
                f"{out} holds the train_config.json and log of a run that stopped before its first checkpoint; "
                "pass --resume auto to start it again, or --force")
        print(f"{out}: no checkpoint yet (the earlier run stopped before its first one); starting it again",
              file=sys.stderr)
    else:
        check_writable(out)


def _ehope_train_config(path: Path) -> dict | None:
    """``train_config.json`` as written by ``train`` (a dict with TrainConfig's fields), else None."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not {"out", "steps", "batch_size", "lr", "seed"} <= set(data):
        return None
    return data


def _leftovers_only(out: Path) -> bool:
    """``out`` holds only what a run writes before its first checkpoint (it failed or was killed early)."""
    if _ehope_train_config(out / "train_config.json") is None:
        return False
    return all(p.name in _LEFTOVERS or (p.name.startswith(".") and p.name.endswith(".tmp")) for p in out.iterdir())


def _check_resume_out(out: Path, resume: Path) -> None:
    """Resuming into a non-empty ``out``: it must be this run's own folder (see the module docstring)."""
    if not out.exists() or not any(out.iterdir()):
        return
    own = {p.resolve() for p in checkpoint_files(resume)}
    tc = out / "train_config.json"
    if not tc.exists():
        if all(p.resolve() in own for p in out.iterdir()):
            return
        raise OutputExistsError(
            f"--out {out} is not empty and has no train_config.json of the run of --resume {resume}; refusing to "
            "resume into it (its files would be overwritten): pass an empty --out, or --force")
    saved = _ehope_train_config(tc)
    if saved is None:
        raise OutputExistsError(
            f"{tc} was not written by 'ehope train'; refusing to resume into --out {out} (it would be overwritten): "
            "pass an empty --out, or --force")
    try:
        ckpt = read_meta(resume).extra.get("train_config")
    except CheckpointError:
        ckpt = None
    if not isinstance(ckpt, dict):
        ckpt = load_training_state(resume).train_config or {}
    diff = [f"{k}: {tc.name} has {saved[k]!r}, the checkpoint {ckpt[k]!r}"
            for k in TrainConfig.resume_keys if k in saved and k in ckpt and saved[k] != ckpt[k]]
    if diff:
        raise OutputExistsError(
            f"--out {out} holds another training run than --resume {resume} ({'; '.join(diff)}); refusing to "
            "overwrite it: pass an empty --out, or --force")
