"""Exact resume: check that a checkpoint continues this very run, then restore its state.

The newest complete snapshot of the checkpoint (``ehope.engine.checkpoint.resumable``) holds
optimizer, scheduler, scaler, every rank's RNG states and the data position (epoch, batches
consumed). A resume is refused (ConfigError, listing what differs) when the options of
``TrainConfig.resume_keys``, the data record (``RESUME_DATA_KEYS``), the model config (its
memory included) or the number of ranks differ; and (CheckpointError) when no snapshot is
complete (its files from different steps, or a pickled state of an older version).
"""
from __future__ import annotations

import dataclasses
import json

from torch import nn

from ehope.engine.checkpoint import (
    CheckpointMeta,
    TrainingState,
    checkpoint_paths,
    config_to_dict,
    load_training_state,
    load_weights,
    read_meta,
    remove_stale_temporaries,
    restore_rng,
    resumable,
)
from ehope.engine.distributed import DistInfo
from ehope.engine.train_config import TrainConfig
from ehope.errors import CheckpointError, ConfigError
from ehope.model.config import config_from_dict, stored_config_dict

# What of the data record must match for a resume to continue the same run (not the dataroot's
# path, which may move; not ``init``, which a resumed run does not re-apply).
RESUME_DATA_KEYS = ("version", "split", "sweeps", "frames", "augment")


def _plain(value):
    """``value`` as the checkpoint's JSON stores it (dataclasses as dicts, tuples as lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = config_to_dict(value)
    return json.loads(json.dumps(value, default=str))


def resume_differences(meta: CheckpointMeta, state: TrainingState, cfg: TrainConfig, model_config=None,
                       data_info: dict | None = None) -> list[str]:
    """What differs between the checkpoint's run and this one (empty: the resume is exact)."""
    saved = state.train_config or {}
    diff = [f"{k}: saved {saved[k]!r}, now {getattr(cfg, k)!r}" for k in cfg.resume_keys
            if k in saved and saved[k] != getattr(cfg, k)]
    saved_data = meta.extra.get("data") or {}
    diff += [f"data {k}: saved {saved_data[k]!r}, now {data_info[k]!r}" for k in RESUME_DATA_KEYS
             if data_info and k in saved_data and k in data_info and saved_data[k] != data_info[k]]
    saved_model = stored_config_dict(meta.config, meta.extra)
    if model_config is not None and saved_model:
        now = _plain(model_config)
        try:  # a field added since the checkpoint was written compares at its default
            saved_model = _plain(config_from_dict(saved_model, "checkpoint")) | {
                k: v for k, v in saved_model.items() if k not in now}
        except ConfigError:
            pass  # an unreadable stored config is compared as written (and so differs)
        for k in sorted(set(now) | set(saved_model)):
            if k != "name" and now.get(k) != saved_model.get(k):
                diff.append("memory config: differs from the checkpoint's (--no-memory?)" if k == "memory"
                            else f"model config {k}: differs from the checkpoint's")
    return diff


def restore(path, model: nn.Module, optimizer, scheduler, scaler, cfg: TrainConfig, info: DistInfo, *,
            model_config=None, data_info: dict | None = None) -> tuple[int, int, int]:
    """Load checkpoint ``path`` into the run's objects; returns ``(step, epoch, batches consumed in epoch)``.

    Rank 0 first removes the temporaries a killed save left beside the checkpoint.
    """
    if info.is_main:
        remove_stale_temporaries(path)
    path = resumable(path)  # the newest snapshot whose weights, JSON and state agree
    state = load_training_state(path)
    meta = read_meta(path)
    diff = resume_differences(meta, state, cfg, model_config, data_info)
    if diff:
        raise ConfigError(f"cannot resume {path} exactly; options differ: " + "; ".join(diff))
    if state.world_size != info.world_size:
        raise ConfigError(
            f"checkpoint {path} was written by {state.world_size} rank(s), this run has {info.world_size}; "
            "the data partition would differ, so the resume would not be exact"
        )
    load_weights(path, model)
    try:
        optimizer.load_state_dict(state.optimizer)
        scheduler.load_state_dict(state.scheduler)
    except (ValueError, KeyError) as err:
        raise CheckpointError(f"training state {checkpoint_paths(path)[2]} does not fit this model's optimizer: {err}") from None
    if state.scaler is not None and scaler.is_enabled():
        scaler.load_state_dict(state.scaler)
    rngs = state.rank_rng or [state.rng]
    restore_rng(rngs[info.rank] if info.rank < len(rngs) else state.rng, model)
    return state.step, state.epoch, state.batch_in_epoch
