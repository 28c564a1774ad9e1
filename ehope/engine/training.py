"""Training: a plain PyTorch loop, one process or many under ``torchrun``.

    model.training_loss(batch) ─► loss["loss"] ─► backward ─► clip ─► AdamW ─► one-cycle / cosine

What the loop owns (the losses themselves are the model's, ``EnhancedHOPE.training_loss``):

- AdamW (no weight decay on biases, norms and other 1-D parameters) with a one-cycle or a
  warm-up + cosine learning-rate schedule, gradient clipping, mixed precision on CUDA only
  (``ehope.engine.train_optim``).
- The router's warm-up (paper §3.1, Eq. 1): soft routing first, then β annealed, then the
  straight-through hard gate; the loop tells the router where it is in training
  (``set_router_progress``) and the router's own schedule decides β and hard/soft.
- Distributed data parallel when started by ``torchrun`` (``ehope.engine.distributed``): the
  global batch ``batch_size`` is split over the ranks (``ehope.engine.train_data``), so N
  ranks and one process see the same frames per step; only rank 0 writes.
- Exact resume (``ehope.engine.train_resume``): a resumed run reproduces the uninterrupted one
  (every item's augmentation is seeded by seed, epoch and item, so ``num_workers`` data
  worker processes, which read ahead, do not change it).
- A tqdm bar with loss and frames/s; scalars to ``log.jsonl`` always and to TensorBoard
  when the ``tensorboard`` package is installed (``ehope.engine.train_log``).

Outputs in ``out/``: ``last.step-N.safetensors|.json|.state.safetensors`` snapshots
(resumable, every ``checkpoint_every`` steps and on interruption; the previous complete one
is kept until the next is whole, ``ehope.engine.checkpoint``), ``final.safetensors|.json`` at the end,
``log.jsonl``, ``train_config.json``. Nothing is written until the options, data, checkpoint
and old log have been checked, so a run that fails before it starts leaves nothing behind
(the rules for an existing ``out/`` are in ``ehope.engine.train_output``).
"""
from __future__ import annotations

import dataclasses
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from ehope.engine.checkpoint import (
    TrainingState,
    capture_rng,
    checkpoint_paths,
    load_state_dict,
    save_training_state,
    save_weights,
)
from ehope.engine.distributed import (
    DistInfo,
    any_rank,
    barrier,
    gather,
    setup_distributed,
    wrap_ddp,
)
from ehope.engine.train_config import TrainConfig
from ehope.engine.train_data import (
    EpochBatches,
    as_clips,
    build_dataset,  # noqa: F401  (re-exported: the dataset of a run)
    default_collate,
    items_per_rank,
    to_device,
)
from ehope.engine.train_log import TrainLog, read_log
from ehope.engine.train_optim import (
    amp_settings,
    build_optimizer,
    build_scheduler,
    set_router_progress,
)
from ehope.engine.train_output import check_out_is_folder
from ehope.engine.train_resume import restore
from ehope.errors import CheckpointError, ConfigError, EhopeError
from ehope.io import atomic_write_json
from ehope.model import EHopeConfig, load_config
from ehope.model.build import build_detector


class TrainingError(EhopeError, RuntimeError):
    """Training cannot go on (e.g. a non-finite loss); the message names the step."""


@dataclass
class TrainResult:
    step: int  # steps completed
    finished: bool  # False when stopped early (stop_after, signal)
    checkpoint: Path | None  # final weights (finished) or last resumable checkpoint
    wall_s: float
    frames_per_s: float
    last_loss: float
    history: list[dict] = field(default_factory=list)


# ---------------------------------------------------------------------------------------
# The loop


def train(
    model: nn.Module,
    dataset: Dataset,
    cfg: TrainConfig,
    collate_fn=None,
    model_config=None,
    resume: str | Path | None = None,
    data_info: dict | None = None,
    extra: dict | None = None,
) -> TrainResult:
    """Train ``model`` (anything with ``training_loss(batch, route=None) -> dict``) on ``dataset``.

    ``model_config`` (a dataclass, e.g. ``model.config``) is stored in the checkpoints' JSON
    so that ``ehope eval`` can rebuild the model. ``resume`` is a checkpoint written by an
    earlier call with the same ``TrainConfig`` (its ``resume_keys``); the run then continues
    exactly. ``data_info`` (e.g. dataroot, split, sweeps) and ``extra`` (e.g. the command
    line) are stored with the checkpoints.
    """
    run = _set_up(model, dataset, cfg, collate_fn, model_config, resume, data_info, extra)
    stop_at = cfg.steps if cfg.stop_after is None else min(cfg.steps, cfg.stop_after)
    with _StopSignals(run.info) as stop, _Progress(run) as bar:
        try:
            while run.step < stop_at and not any_rank(stop.flag, run.info, run.device):
                losses, grad_norm, router = _optimisation_step(run, run.next_batch())
                if run.step % cfg.log_every == 0 or run.step == stop_at:
                    _log_step(run, losses, grad_norm, router)
                bar.update(run)
                if run.step % cfg.checkpoint_every == 0 and run.step < cfg.steps:
                    run.checkpoint = _save_resumable(run)
        except KeyboardInterrupt:
            _report_abort(run)
            raise
        finally:
            bar.close()
            run.log.close()
    finished = run.step >= cfg.steps
    run.checkpoint = _save_final(run) if finished else _save_resumable(run)
    barrier(run.info)
    wall = time.perf_counter() - run.t_start
    return TrainResult(run.step, finished, run.checkpoint, wall, run.frames_seen / max(wall, 1e-9), run.last_loss,
                       run.history)


# ---------------------------------------------------------------------------------------
# The steps the loop calls


@dataclass
class _Run:
    """Everything one run holds between steps."""

    cfg: TrainConfig
    info: DistInfo
    device: torch.device
    out: Path
    model: nn.Module
    loss_module: nn.Module  # the model's training_loss, under DDP when there are several ranks
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    use_amp: bool
    amp_dtype: torch.dtype
    dataset: Dataset
    collate_fn: object
    batches: EpochBatches
    log: TrainLog
    model_config: object
    data_info: dict
    extra: dict
    step: int = 0
    epoch: int = 0
    consumed: int = 0  # batches of ``epoch`` this rank has consumed
    epoch_batches: list = field(default_factory=list)
    last_loss: float = float("nan")
    frames_seen: int = 0
    t_start: float = 0.0
    checkpoint: Path | None = None
    history: list[dict] = field(default_factory=list)

    workers: int = 0
    _prefetch: object = None  # iterator over the rest of the epoch's batches, built in worker processes

    def next_batch(self):
        """The next batch of this rank (a new epoch's order when this one is used up), on the device.

        With ``workers`` > 0 the rest of the epoch's batches are read and augmented ahead in
        worker processes (a ``DataLoader`` over the same batch list). Every item's augmentation
        is seeded by (seed, epoch, item), so workers change when a batch is made, not what it
        holds: resume stays exact."""
        if not self.epoch_batches:
            self.epoch, self.consumed = self.epoch + 1, 0
            self.epoch_batches = self.batches.epoch(self.epoch)
            self._prefetch = None
        if self.workers and self._prefetch is None:
            self._prefetch = iter(DataLoader(self.dataset, batch_sampler=list(self.epoch_batches),
                                             num_workers=self.workers, collate_fn=self.collate_fn,
                                             prefetch_factor=2, persistent_workers=False))
        index = self.epoch_batches.pop(0)
        batch = next(self._prefetch) if self.workers else self.collate_fn([self.dataset[i] for i in index])
        return to_device(batch, self.device), len(index)


class _LossModule(nn.Module):
    """``forward`` = the model's ``training_loss``, so DDP's gradient hooks see the call."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch, route=None):
        return self.model.training_loss(batch, route=route)


def _set_up(model, dataset, cfg: TrainConfig, collate_fn, model_config, resume, data_info, extra) -> _Run:
    """Check everything (options, data, checkpoint, the old log), then create the output folder."""
    collate_fn = collate_fn or default_collate()
    info, device = setup_distributed(cfg.device)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    per_rank = items_per_rank(cfg, info)
    if cfg.clip_length > 1:
        dataset, collate_fn = as_clips(dataset, cfg)
    out = Path(cfg.out)
    check_out_is_folder(out)

    model.to(device)
    model.train()
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg)
    use_amp, amp_dtype, scaler = amp_settings(cfg, device)
    step, epoch, skip = 0, 0, 0
    torch.manual_seed(cfg.seed + info.rank)  # per-rank randomness (dropout, augmentation)
    if resume is not None:
        step, epoch, skip = restore(resume, model, optimizer, scheduler, scaler, cfg, info,
                                    model_config=model_config, data_info=data_info)
    loss_module = wrap_ddp(_LossModule(model), info, device)
    batches = EpochBatches(dataset, per_rank, info, cfg)
    # Everything is checked: only now is anything written, so a run that fails before it
    # starts leaves nothing behind that would block a rerun.
    keep = read_log(out / "log.jsonl", step) if info.is_main and resume is not None else None
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "train_config.json", cfg.to_dict(), indent=2)
    log = TrainLog(out, info.is_main, cfg.tensorboard, keep)
    return _Run(cfg, info, device, out, model, loss_module, optimizer, scheduler, scaler, use_amp, amp_dtype,
                dataset, collate_fn, batches, log, model_config, data_info or {}, extra or {},
                step=step, epoch=epoch, consumed=skip, epoch_batches=batches.epoch(epoch, skip),
                workers=cfg.num_workers)


def _optimisation_step(run: _Run, batch_and_size) -> tuple[dict, torch.Tensor, dict]:
    """One optimizer step on one batch; returns the losses, the gradient norm and the router's state."""
    batch, size = batch_and_size
    cfg = run.cfg
    router = set_router_progress(run.model, run.step, cfg.steps, cfg.router_warmup)
    with torch.autocast(run.device.type, dtype=run.amp_dtype, enabled=run.use_amp):
        losses = run.loss_module(batch)
    loss = losses["loss"]
    if not torch.isfinite(loss):
        raise TrainingError(f"loss is {loss.item()} at step {run.step} (epoch {run.epoch}); lower --lr or check the data")
    run.optimizer.zero_grad(set_to_none=True)
    run.scaler.scale(loss).backward()
    run.scaler.unscale_(run.optimizer)
    grad_norm = (nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip) if cfg.grad_clip > 0
                 else torch.tensor(0.0))
    run.scaler.step(run.optimizer)
    run.scaler.update()
    run.scheduler.step()
    run.step += 1
    run.consumed += 1
    run.frames_seen += size * cfg.clip_length * run.info.world_size
    run.last_loss = float(loss.detach())
    return losses, grad_norm, router


def _frames_per_s(run: _Run) -> float:
    return run.frames_seen / max(time.perf_counter() - run.t_start, 1e-9)


def _log_step(run: _Run, losses: dict, grad_norm: torch.Tensor, router: dict) -> None:
    scalars = {k: float(v.detach()) for k, v in losses.items() if torch.is_tensor(v) and v.numel() == 1}
    scalars.update(lr=run.scheduler.get_last_lr()[0], grad_norm=float(grad_norm), frames_per_s=_frames_per_s(run),
                   epoch=run.epoch)
    scalars.update({f"router/{k}": v for k, v in router.items() if isinstance(v, (int, float))})
    run.history.append({"step": run.step, **scalars})
    run.log.write(run.step, scalars)


def _checkpoint_extra(run: _Run) -> dict:
    return {**run.extra, "train_config": run.cfg.to_dict(), "world_size": run.info.world_size, "data": run.data_info}


def _save_resumable(run: _Run) -> Path:
    """``OUT/last.*``: weights, JSON and the training state (every rank's RNG gathered to rank 0)."""
    rng = capture_rng(run.model)
    rank_rng = gather(rng, run.info)
    if not run.info.is_main:
        return checkpoint_paths(run.out / "last")[0]
    path = save_weights(run.out / "last", run.model, run.model_config, step=run.step, epoch=run.epoch,
                        metrics={"loss": run.last_loss}, extra=_checkpoint_extra(run))
    save_training_state(path, TrainingState(
        step=run.step, epoch=run.epoch, batch_in_epoch=run.consumed,
        optimizer=run.optimizer.state_dict(), scheduler=run.scheduler.state_dict(),
        scaler=run.scaler.state_dict() if run.scaler.is_enabled() else None,
        rng=rng, rank_rng=rank_rng, world_size=run.info.world_size, train_config=run.cfg.to_dict(),
    ))
    return path


def _save_final(run: _Run) -> Path:
    """``OUT/final.*``: the weights and JSON of the finished run (no training state)."""
    if not run.info.is_main:
        return checkpoint_paths(run.out / "final")[0]
    return save_weights(run.out / "final", run.model, run.model_config, step=run.step, epoch=run.epoch,
                        metrics={"loss": run.last_loss},
                        extra={**_checkpoint_extra(run), "wall_s": time.perf_counter() - run.t_start})


def _report_abort(run: _Run) -> None:
    # Only where no signal handler could be installed, or on a second Ctrl-C: the step may be
    # half done, so nothing is saved; the last periodic checkpoint (if any) stays the resume point.
    if run.info.is_main:
        last = f"; the last checkpoint is {run.checkpoint}" if run.checkpoint is not None else ""
        print(f"\naborted during step {run.step} without saving{last}", file=sys.stderr)


class _StopSignals:
    """SIGTERM and a first Ctrl-C end the run at the next step boundary, with a resumable checkpoint.

    SIGTERM comes from torchrun, a scheduler or ``kill``. A KeyboardInterrupt raised inside
    the optimizer step would save weights and moments already updated beside a step count
    that is not, and the resumed run would apply that batch twice; so the first Ctrl-C only
    sets ``flag``. A second Ctrl-C aborts at once without saving.
    """

    def __init__(self, info: DistInfo):
        self.info = info
        self.flag = False
        self.saved = None

    def _on_sigint(self, *_):
        if self.flag:
            raise KeyboardInterrupt
        self.flag = True
        if self.info.is_main:
            print("\ninterrupt: finishing this step, then saving a resumable checkpoint "
                  "(Ctrl-C again to abort without saving)", file=sys.stderr)

    def _on_sigterm(self, *_):
        self.flag = True

    def __enter__(self) -> "_StopSignals":
        try:
            self.saved = (signal.signal(signal.SIGTERM, self._on_sigterm), signal.signal(signal.SIGINT, self._on_sigint))
        except ValueError:  # not the main thread: no handler
            self.saved = None
        return self

    def __exit__(self, *exc) -> None:
        if self.saved is not None:
            signal.signal(signal.SIGTERM, self.saved[0])
            signal.signal(signal.SIGINT, self.saved[1])


class _Progress:
    """The tqdm bar of rank 0 (with ``cfg.progress``); also starts the run's clock."""

    def __init__(self, run: _Run):
        self.bar = None
        if run.info.is_main and run.cfg.progress:
            from tqdm import tqdm

            self.bar = tqdm(total=run.cfg.steps, initial=run.step, desc="train", unit="step", dynamic_ncols=True)
        run.t_start = time.perf_counter()

    def __enter__(self) -> "_Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, run: _Run) -> None:
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{run.last_loss:.3f}", fps=f"{_frames_per_s(run):.1f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ---------------------------------------------------------------------------------------
# The model a run trains


def build_model(config, memory: bool = True, recall: int | None = None):
    """The model of a config (YAML path, shipped name or ``EHopeConfig``): ``EnhancedHOPE`` or the
    baseline its ``detector`` names (``ehope.model.build.build_detector``).

    ``memory=False`` drops the config's episodic memory (ablation (e)); ``recall`` sets its
    ``recall`` slots (``ehope.model.recall``); otherwise the model is exactly what the config says.
    """

    config = config if isinstance(config, EHopeConfig) else load_config(config)
    if not memory:
        config = dataclasses.replace(config, memory=None)
    if recall is not None:
        if config.memory is None:
            raise ConfigError("--recall: the model has no episodic memory (its config has no memory: section, "
                              "or --no-memory was given)")
        try:
            config = dataclasses.replace(config, memory=dataclasses.replace(config.memory, recall=int(recall)))
        except ConfigError as err:
            raise ConfigError(f"--recall {recall}: {err}") from None
        config.validate("--recall")
    return build_detector(config)


def init_from(model: nn.Module, path: str | Path, exclude: tuple[str, ...] = ()) -> dict:
    """Copy the tensors of checkpoint ``path`` that fit ``model`` (same name and shape), except ``exclude`` prefixes.

    Fine-tuning start (``ehope train --init``): the optimizer and schedule start fresh.
    Returns ``{"path", "sha256", "loaded", "fresh": [names kept at their initialisation]}``.
    """

    weights_path = checkpoint_paths(path)[0]
    tensors, meta = load_state_dict(weights_path)
    own = model.state_dict()
    take = {k: v for k, v in tensors.items()
            if k in own and own[k].shape == v.shape and not k.startswith(exclude)}
    if not take:
        raise CheckpointError(f"--init {weights_path}: no tensor fits this model (wrong checkpoint?)")
    model.load_state_dict(take, strict=False)
    return {"path": str(weights_path), "sha256": getattr(meta, "weights_sha256", None), "loaded": len(take),
            "fresh": [k for k in own if k not in take]}
