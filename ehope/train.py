"""Training: a plain PyTorch loop, one process or many under ``torchrun``.

    model.training_loss(batch) ─► loss["loss"] ─► backward ─► clip ─► AdamW ─► one-cycle / cosine

What the loop owns (the losses themselves are the model's, ``EnhancedHOPE.training_loss``):

- AdamW (no weight decay on biases, norms and other 1-D parameters) with a one-cycle or a
  warm-up + cosine learning-rate schedule, gradient clipping, mixed precision on CUDA only
  (bf16 where supported, otherwise fp16 with a grad scaler).
- The router's warm-up (paper §3.1, Eq. 1): soft routing first, then β annealed, then the
  straight-through hard gate; the loop tells the router where it is in training
  (``router_progress``) and the router's own schedule decides β and hard/soft.
- Distributed data parallel when started by ``torchrun`` (gloo on CPU, nccl on CUDA): the
  global batch ``batch_size`` is split over the ranks by a ``DistributedSampler``, so N
  ranks and one process see the same frames per step; only rank 0 writes.
- Exact resume: ``NAME.state.pt`` beside the weights holds optimizer, scheduler, scaler,
  every rank's RNG states and the data position (epoch, batches consumed); a resumed run
  reproduces the uninterrupted one (with ``num_workers=0``; worker processes draw their own
  seeds, so with workers the data order is exact but augmentation randomness is not).
- A tqdm bar with loss and frames/s; scalars to ``log.jsonl`` always and to TensorBoard
  when the ``tensorboard`` package is installed.

Outputs in ``out/``: ``last.safetensors|.json|.state.pt`` (resumable, every
``checkpoint_every`` steps and on interruption), ``final.safetensors|.json`` at the end,
``log.jsonl``, ``train_config.json``. Nothing is written until the options, data, checkpoint
and old log have been checked, so a run that fails before it starts leaves nothing behind;
``ehope train`` resumes into a non-empty ``out/`` only when its ``train_config.json`` is that
run's (or with ``--force``), and a resume after a crash drops a torn last line of the log.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import BatchSampler, Dataset, DistributedSampler

from ehope.checkpoint import (
    TrainingState,
    capture_rng,
    checkpoint_paths,
    config_to_dict,
    load_training_state,
    load_weights,
    read_meta,
    restore_rng,
    save_training_state,
    save_weights,
)
from ehope import devices
from ehope.errors import CheckpointError, ConfigError, DataError, EhopeError
from ehope.io import OutputExistsError, atomic_write_json, atomic_write_text, check_writable

from ehope.paths import TINY_CONFIG as DEFAULT_CONFIG  # found from the package, not the current folder


class TrainingError(EhopeError, RuntimeError):
    """Training cannot go on (e.g. a non-finite loss); the message names the step."""


@dataclass
class TrainConfig:
    """Options of one training run (``ehope train --help`` mirrors them)."""

    out: str = "runs/train"
    steps: int = 2000  # optimizer steps in total
    batch_size: int = 4  # global batch: frames per step over all ranks
    lr: float = 2e-3  # peak learning rate
    weight_decay: float = 0.01
    schedule: str = "onecycle"  # "onecycle" or "cosine" (linear warm-up, cosine decay)
    warmup_frac: float = 0.1  # share of steps spent warming the learning rate up
    grad_clip: float = 10.0  # max global grad norm; 0 disables clipping
    router_warmup: float = 0.3  # share of steps with soft routing while β anneals (Eq. 1); then hard
    clip_length: int = 1  # frames per clip: > 1 trains the episodic memory through clips of one scene
    clip_stride: int = 5  # frames between a clip's frames (5 = 0.5 s at the 10 Hz keyframe rate)
    seed: int = 0
    device: str = "cpu"
    amp: bool = True  # mixed precision; used only on CUDA
    num_workers: int = 0  # DataLoader workers (0 keeps resume bit-exact)
    shuffle: bool = True
    threads: int | None = None  # torch intra-op threads; None leaves torch's default
    log_every: int = 10
    checkpoint_every: int = 200  # resumable checkpoint period, in steps
    stop_after: int | None = None  # stop resumably after this many steps (tests, time slicing)
    progress: bool = True
    tensorboard: bool = True  # write TensorBoard scalars when the package is installed

    # Fields that must match for a resume to continue the same run exactly.
    resume_keys = ("steps", "batch_size", "lr", "weight_decay", "schedule", "warmup_frac", "grad_clip", "seed",
                   "shuffle", "router_warmup", "clip_length", "clip_stride")

    def __post_init__(self) -> None:
        # Every option is checked here, before a run builds or writes anything.
        for name in ("steps", "batch_size", "clip_length", "clip_stride", "log_every", "checkpoint_every"):
            _require_int(name, getattr(self, name), 1)
        _require_int("num_workers", self.num_workers, 0)
        _require_int("seed", self.seed, None)
        if self.threads is not None:
            _require_int("threads", self.threads, 1)
        if self.stop_after is not None:
            _require_int("stop_after", self.stop_after, 1)
        if self.schedule not in ("onecycle", "cosine"):
            raise ConfigError(f"{_opt('schedule')} must be 'onecycle' or 'cosine', got {self.schedule!r}")
        if not _real(self.lr) or not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"{_opt('lr')} must be a finite number > 0, got {self.lr!r}")
        for name in ("weight_decay", "grad_clip"):
            value = getattr(self, name)
            if not _real(value) or not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{_opt(name)} must be a finite number >= 0, got {value!r}")
        if not _real(self.warmup_frac) or not 0.0 <= self.warmup_frac < 1.0:
            raise ConfigError(f"{_opt('warmup_frac')} must be in [0, 1), got {self.warmup_frac!r}")
        if not _real(self.router_warmup) or not 0.0 <= self.router_warmup <= 1.0:
            raise ConfigError(f"{_opt('router_warmup')} must be in [0, 1], got {self.router_warmup!r}")
        if self.batch_size % self.clip_length:
            raise ConfigError(f"{_opt('batch_size')} {self.batch_size} is not a multiple of "
                              f"{_opt('clip_length')} {self.clip_length}")
        parse_device(self.device)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _opt(name: str) -> str:
    """A TrainConfig field with its command-line option, for error messages."""
    return f"{name} (--{name.replace('_', '-')})"


def _real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _require_int(name: str, value, low: int | None) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
        bound = "an integer" if low is None else f"an integer >= {low}"
        raise ConfigError(f"{_opt(name)} must be {bound}, got {value!r}")


_DEVICE_TYPES = ("cpu", "cuda", "mps")


def parse_device(device) -> torch.device:
    """``device`` as a ``torch.device`` of a type training supports (syntax only), else ConfigError."""
    return devices.parse_device(device, types=_DEVICE_TYPES)


def check_device(device) -> torch.device:
    """``parse_device`` plus: the device is present in this process (CUDA built and visible, index in range)."""
    return devices.check_device(device, types=_DEVICE_TYPES)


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
# Distributed set-up


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str) -> tuple[DistInfo, torch.device]:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1); pick the device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    info = DistInfo(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")))
    dev = check_device(device)
    if info.enabled:
        if dev.type == "cuda":
            if info.local_rank >= torch.cuda.device_count():
                raise ConfigError(f"LOCAL_RANK {info.local_rank}: only {torch.cuda.device_count()} CUDA device(s) are visible")
            dev = torch.device("cuda", info.local_rank)
            torch.cuda.set_device(dev)
        if not dist.is_initialized():
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return info, dev


class _LossModule(nn.Module):
    """``forward`` = the model's ``training_loss``, so DDP's gradient hooks see the call."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch, route=None):
        return self.model.training_loss(batch, route=route)


# ---------------------------------------------------------------------------------------
# Optimizer, schedule, router warm-up


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        # Biases, norm scales and scalar gates (β, router centres, η) are not regularised.
        (no_decay if p.ndim <= 1 else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=cfg.lr, betas=(0.9, 0.99))


def build_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """Learning-rate factor per step (a LambdaLR, so its state is one integer).

    onecycle: linear ramp from lr/10 to lr over the warm-up, cosine down to lr/1000
    (the one-cycle policy without momentum cycling; torch's OneCycleLR divides by zero
    on very short schedules). cosine: linear ramp from 0, cosine down to lr/100.
    """
    warm = max(1, int(round(cfg.warmup_frac * cfg.steps)))
    start, floor = (0.1, 1e-3) if cfg.schedule == "onecycle" else (0.0, 1e-2)

    def factor(step: int) -> float:
        if step < warm:
            return start + (1.0 - start) * (step + 1) / warm
        t = min(1.0, (step + 1 - warm) / max(1, cfg.steps - warm))
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t))

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


def set_router_progress(model: nn.Module, step: int, total_steps: int, warmup_frac: float) -> dict:
    """The router warm-up of Eq. 1: soft mixing with β annealed, then the straight-through hard gate.

    For the first ``warmup_frac`` of training the model runs soft (``model.soft_routing``:
    every path is mixed by the Eq. 1 weights, so every path and the centres learn) while
    ``LIDRouter.anneal`` raises β by the router's own schedule from soft to near one-hot;
    afterwards each frame runs only its route's path with the straight-through gate.
    Models without a router (static / random routing, baselines) are left as they are.
    Returns what was set, for the log.
    """
    warm = int(round(warmup_frac * total_steps))
    report = {}
    if hasattr(model, "soft_routing") and getattr(model, "router", None) is not None:
        model.soft_routing = step < warm
        report["soft"] = float(model.soft_routing)
    for name, module in model.named_modules():
        anneal = getattr(module, "anneal", None)
        if callable(anneal) and hasattr(module, "beta"):
            report["beta" if not name or name == "router" else f"{name}.beta"] = float(anneal(min(step, warm), max(warm, 1)))
    return report


# ---------------------------------------------------------------------------------------
# Data


class _EpochBatches:
    """Batches of one rank for one epoch, optionally skipping those already consumed."""

    def __init__(self, dataset: Dataset, per_rank: int, info: DistInfo, cfg: TrainConfig):
        self.sampler = DistributedSampler(
            dataset, num_replicas=info.world_size, rank=info.rank, shuffle=cfg.shuffle, seed=cfg.seed, drop_last=True
        )
        self.dataset = dataset
        self.per_rank = per_rank
        self.batches_per_epoch = len(self.sampler) // per_rank
        if self.batches_per_epoch == 0:
            raise ConfigError(
                f"dataset has {len(dataset)} frames, fewer than one global batch of {per_rank * info.world_size}"
            )

    def epoch(self, epoch: int, skip: int = 0) -> list[list[int]]:
        self.sampler.set_epoch(epoch)
        if hasattr(self.dataset, "set_epoch"):  # FrameDataset: per-epoch augmentation draw
            self.dataset.set_epoch(epoch)
        batches = list(BatchSampler(list(iter(self.sampler)), self.per_rank, drop_last=True))
        return batches[skip:]


def _clips(dataset: Dataset, cfg: TrainConfig):
    """``dataset`` (a ``FrameDataset`` over scene-ordered frames) as clips for memory training."""
    from ehope.data.dataset import ClipDataset, collate_clips, scene_groups

    if isinstance(dataset, ClipDataset):
        return dataset, collate_clips
    frames = getattr(dataset, "frames", None)
    if frames is None or not hasattr(frames, "ref"):
        raise ConfigError("clip_length > 1 needs a FrameDataset over NuScenesFrames (scene order is read from it)")
    clips = ClipDataset(dataset, scene_groups(frames), cfg.clip_length, cfg.clip_stride)
    if len(clips) == 0:
        raise ConfigError(f"no scene is long enough for clips of {cfg.clip_length} frames {cfg.clip_stride} apart")
    return clips, collate_clips


def _to_device(batch, device: torch.device):
    """Move the tensors of a batch (dataclass, list or tensor) to ``device``."""
    if device.type == "cpu":
        return batch
    if torch.is_tensor(batch):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, list):
        return [_to_device(b, device) for b in batch]
    if dataclasses.is_dataclass(batch) and not isinstance(batch, type):
        changes = {}
        for f in dataclasses.fields(batch):
            value = getattr(batch, f.name)
            if torch.is_tensor(value) or (isinstance(value, list) and value and torch.is_tensor(value[0])):
                changes[f.name] = _to_device(value, device)
        return dataclasses.replace(batch, **changes) if changes else batch
    return batch


def _default_collate():
    from ehope.data import collate_frames

    return collate_frames


# ---------------------------------------------------------------------------------------
# Logging


def read_log(path: Path, resume_step: int) -> list[str]:
    """The lines of an earlier run's ``log.jsonl`` up to its checkpoint at ``resume_step``.

    A resumed run drops the entries written after its checkpoint (they will be redone). A
    torn last line (a write cut short by a crash or a kill) is dropped with a warning; a
    line that is not a JSON object with an integer ``step`` anywhere else is a DataError,
    raised before anything is written.
    """
    if not path.exists():
        return []
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DataError(f"training log {path} cannot be read: {err}") from None
    lines = [(n, ln) for n, ln in enumerate(raw.split(b"\n"), 1) if ln.strip()]
    keep = []
    for k, (n, ln) in enumerate(lines):
        try:
            text = ln.decode("utf-8")
            entry = json.loads(text)
            step = entry.get("step", 0) if isinstance(entry, dict) else None
            if isinstance(step, bool) or not isinstance(step, int):
                raise ValueError("not a JSON object with an integer 'step'")
        except ValueError as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
            if k == len(lines) - 1:
                torn = ln[:40].decode("utf-8", "replace")
                print(f"warning: {path}: dropped its torn last line {n} ({torn!r}), a write cut short by a crash; "
                      "the steps after the checkpoint are redone", file=sys.stderr)
                break
            raise DataError(f"training log {path} is corrupt at line {n} of {len(lines)} ({err}); move it away "
                            "(the resumed run then starts a fresh log) or repair the line") from None
        if step <= resume_step:
            keep.append(text)
    return keep


class _Log:
    def __init__(self, out: Path, enabled: bool, tensorboard: bool, keep: list[str] | None):
        """``keep``: the lines of an earlier log a resumed run keeps (``read_log``); None starts a fresh log."""
        self.path = out / "log.jsonl"
        self.enabled = enabled
        self.writer = None
        if not enabled:
            return
        if self.path.exists() or keep:
            # Atomic: a crash here leaves the old log or the new one, never half of it.
            atomic_write_text(self.path, "".join(k + "\n" for k in keep or ()))
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard not installed: the JSONL log is the record
                SummaryWriter = None
            if SummaryWriter is not None:
                self.writer = SummaryWriter(str(out / "tensorboard"))
        self.fh = open(self.path, "a", encoding="utf-8")

    def write(self, step: int, scalars: dict) -> None:
        if not self.enabled:
            return
        self.fh.write(json.dumps({"step": step, **scalars}) + "\n")
        self.fh.flush()
        if self.writer is not None:
            for k, v in scalars.items():
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        if self.enabled:
            self.fh.close()
            if self.writer is not None:
                self.writer.close()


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

    ``model_config`` (a dataclass) is stored in the checkpoints' JSON so that ``ehope eval``
    can rebuild the model. ``resume`` is a checkpoint written by an earlier call with the
    same ``TrainConfig`` (its ``resume_keys``); the run then continues exactly.
    ``data_info`` (e.g. dataroot, split, sweeps) and ``extra`` (e.g. the memory's config)
    are stored with the checkpoints.
    """
    collate_fn = collate_fn or _default_collate()
    info, device = setup_distributed(cfg.device)
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    if cfg.batch_size % info.world_size:
        raise ConfigError(f"batch_size {cfg.batch_size} is not divisible by the {info.world_size} ranks")
    per_rank = cfg.batch_size // info.world_size
    if per_rank % cfg.clip_length:
        raise ConfigError(f"{per_rank} frames per rank is not a multiple of clip_length {cfg.clip_length}")
    if cfg.clip_length > 1:
        dataset, collate_fn = _clips(dataset, cfg)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out (--out) {out} is a file, not a folder")

    model.to(device)
    model.train()
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg)
    use_amp = cfg.amp and device.type == "cuda"
    amp_dtype = torch.bfloat16 if use_amp and torch.cuda.is_bf16_supported() else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and amp_dtype == torch.float16)

    step, epoch, skip = 0, 0, 0
    torch.manual_seed(cfg.seed + info.rank)  # per-rank randomness (dropout, augmentation)
    if resume is not None:
        step, epoch, skip = _resume(resume, model, optimizer, scheduler, scaler, cfg, info,
                                    model_config=model_config, data_info=data_info, extra=extra)

    loss_module = _LossModule(model)
    if info.enabled:
        # Routes run only their own path, so parameters of the other paths get no gradient.
        loss_module = nn.parallel.DistributedDataParallel(
            loss_module, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
        )

    batches = _EpochBatches(dataset, per_rank // cfg.clip_length, info, cfg)
    # Everything is checked (options, data, checkpoint, the old log): only now is anything written,
    # so a run that fails before it starts leaves nothing behind that would block a rerun.
    keep = read_log(out / "log.jsonl", step) if info.is_main and resume is not None else None
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "train_config.json", cfg.to_dict(), indent=2)
    log = _Log(out, info.is_main, cfg.tensorboard, keep)
    stop_at = cfg.steps if cfg.stop_after is None else min(cfg.steps, cfg.stop_after)

    # SIGTERM (torchrun, a scheduler, `kill`) ends the run at a step boundary with a
    # resumable checkpoint instead of losing the work since the last one.
    # Ctrl-C (SIGINT) does the same: a KeyboardInterrupt raised inside the optimizer step would
    # save weights and moments already updated beside a step count that is not, and the resumed
    # run would apply that batch twice. A second Ctrl-C aborts at once without saving.
    interrupted = {"flag": False}

    def on_sigint(*_):
        if interrupted["flag"]:
            raise KeyboardInterrupt
        interrupted["flag"] = True
        if info.is_main:
            print("\ninterrupt: finishing this step, then saving a resumable checkpoint "
                  "(Ctrl-C again to abort without saving)", file=sys.stderr)

    try:
        old_handler = signal.signal(signal.SIGTERM, lambda *_: interrupted.__setitem__("flag", True))
        old_int_handler = signal.signal(signal.SIGINT, on_sigint)
    except ValueError:  # not the main thread: no handler
        old_handler = old_int_handler = None

    def stop_requested() -> bool:
        if not info.enabled:
            return interrupted["flag"]
        # Every rank must stop at the same step, or the others would wait in all-reduce.
        flag = torch.tensor([float(interrupted["flag"])], device=device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def save_resumable() -> Path:
        rng = capture_rng(model)
        rank_rng = [rng]
        if info.enabled:
            rank_rng = [None] * info.world_size
            dist.all_gather_object(rank_rng, rng)
        if not info.is_main:
            return checkpoint_paths(out / "last")[0]
        path = save_weights(
            out / "last", model, model_config, step=step, epoch=epoch, metrics={"loss": last_loss},
            extra={**(extra or {}), "train_config": cfg.to_dict(), "world_size": info.world_size, "data": data_info or {}},
        )
        save_training_state(path, TrainingState(
            step=step, epoch=epoch, batch_in_epoch=consumed,
            optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(),
            scaler=scaler.state_dict() if scaler.is_enabled() else None,
            rng=rng, rank_rng=rank_rng, world_size=info.world_size, train_config=cfg.to_dict(),
        ))
        return path

    bar = None
    if info.is_main and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="train", unit="step", dynamic_ncols=True)
    history: list[dict] = []
    last_loss = float("nan")
    t_start = time.perf_counter()
    frames_seen = 0
    checkpoint = None
    consumed = skip
    epoch_batches = batches.epoch(epoch, skip)
    try:
        while step < stop_at and not stop_requested():
            if not epoch_batches:
                epoch, consumed = epoch + 1, 0
                epoch_batches = batches.epoch(epoch)
            index = epoch_batches.pop(0)
            batch = _to_device(collate_fn([dataset[i] for i in index]), device)
            router = set_router_progress(model, step, cfg.steps, cfg.router_warmup)

            with torch.autocast(device.type, dtype=amp_dtype, enabled=use_amp):
                losses = loss_module(batch)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                raise TrainingError(f"loss is {loss.item()} at step {step} (epoch {epoch}); lower --lr or check the data")
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            grad_norm = (
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip) if cfg.grad_clip > 0 else torch.tensor(0.0)
            )
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            step += 1
            consumed += 1
            frames_seen += len(index) * cfg.clip_length * info.world_size
            last_loss = float(loss.detach())

            if step % cfg.log_every == 0 or step == stop_at:
                rate = frames_seen / max(time.perf_counter() - t_start, 1e-9)
                scalars = {k: float(v.detach()) for k, v in losses.items() if torch.is_tensor(v) and v.numel() == 1}
                scalars.update(lr=scheduler.get_last_lr()[0], grad_norm=float(grad_norm), frames_per_s=rate, epoch=epoch)
                scalars.update({f"router/{k}": v for k, v in router.items() if isinstance(v, (int, float))})
                history.append({"step": step, **scalars})
                log.write(step, scalars)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{last_loss:.3f}", fps=f"{frames_seen / max(time.perf_counter() - t_start, 1e-9):.1f}")
            if step % cfg.checkpoint_every == 0 and step < cfg.steps:
                checkpoint = save_resumable()
    except KeyboardInterrupt:
        # Only where no handler could be installed, or on a second Ctrl-C: the step may be half
        # done, so nothing is saved; the last periodic checkpoint (if any) stays the resume point.
        if info.is_main:
            last = f"; the last checkpoint is {checkpoint}" if checkpoint is not None else ""
            print(f"\naborted during step {step} without saving{last}", file=sys.stderr)
        raise
    finally:
        if bar is not None:
            bar.close()
        log.close()
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
            signal.signal(signal.SIGINT, old_int_handler)

    finished = step >= cfg.steps
    if finished:
        if info.is_main:
            checkpoint = save_weights(
                out / "final", model, model_config, step=step, epoch=epoch, metrics={"loss": last_loss},
                extra={**(extra or {}), "train_config": cfg.to_dict(), "world_size": info.world_size, "data": data_info or {},
                       "wall_s": time.perf_counter() - t_start},
            )
        else:
            checkpoint = checkpoint_paths(out / "final")[0]
    else:
        checkpoint = save_resumable()
    if info.enabled:
        dist.barrier()
    wall = time.perf_counter() - t_start
    return TrainResult(step, finished, checkpoint, wall, frames_seen / max(wall, 1e-9), last_loss, history)


def _plain(value):
    """``value`` as the checkpoint's JSON stores it (dataclasses as dicts, tuples as lists)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = config_to_dict(value)
    return json.loads(json.dumps(value, default=str))


# What of the data record must match for a resume to continue the same run (not the dataroot's
# path, which may move; not ``init``, which a resumed run does not re-apply).
RESUME_DATA_KEYS = ("version", "split", "sweeps", "frames", "augment")


def _resume(path, model, optimizer, scheduler, scaler, cfg: TrainConfig, info: DistInfo, *,
            model_config=None, data_info: dict | None = None, extra: dict | None = None) -> tuple[int, int, int]:
    state = load_training_state(path)
    meta = read_meta(path)
    if meta.step != state.step:
        # The three files are each written atomically, but not as one: a crash between them
        # leaves weights of one step beside the optimizer and RNG state of another.
        raise CheckpointError(f"checkpoint {path} is torn: its weights are from step {meta.step}, its training "
                              f"state ({checkpoint_paths(path)[2].name}) from step {state.step}; resume from an "
                              "earlier checkpoint")
    saved = state.train_config or {}
    diff = [f"{k}: saved {saved[k]!r}, now {getattr(cfg, k)!r}" for k in cfg.resume_keys if k in saved and saved[k] != getattr(cfg, k)]
    saved_data = meta.extra.get("data") or {}
    diff += [f"data {k}: saved {saved_data[k]!r}, now {data_info[k]!r}" for k in RESUME_DATA_KEYS
             if data_info and k in saved_data and k in data_info and saved_data[k] != data_info[k]]
    if model_config is not None and meta.config:
        now = _plain(model_config)
        diff += [f"model config {k}: differs from the checkpoint's" for k in sorted(set(now) | set(meta.config))
                 if k != "name" and now.get(k) != meta.config.get(k)]
    if extra is not None and "memory" in meta.extra and _plain(extra.get("memory")) != _plain(meta.extra["memory"]):
        diff.append("memory config: differs from the checkpoint's (--no-memory?)")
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


# ---------------------------------------------------------------------------------------
# Command line: ehope train


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    p.add_argument("--config", default=None,
                   help="model config YAML; a path is taken relative to the current folder "
                        "(default: configs/ehope_tiny.yaml of the ehope checkout, wherever ehope is run from)")
    p.add_argument("--dataroot", required=True, help="nuScenes-schema dataroot, e.g. from 'ehope simulate'")
    p.add_argument("--version", default="v1.0-ehope", help="dataset version folder (default: %(default)s)")
    p.add_argument("--split", default="synth_train", help="split to train on (default: %(default)s)")
    p.add_argument("--out", default=d.out, help="output folder for checkpoints and logs (default: %(default)s)")
    p.add_argument("--steps", type=int, default=d.steps, help="optimizer steps (default: %(default)s)")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="global batch, frames per step over all ranks (default: %(default)s)")
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (default: %(default)s)")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="AdamW weight decay (default: %(default)s)")
    p.add_argument("--schedule", choices=("onecycle", "cosine"), default=d.schedule, help="learning-rate schedule (default: %(default)s)")
    p.add_argument("--warmup-frac", type=float, default=d.warmup_frac, help="share of steps warming up the learning rate (default: %(default)s)")
    p.add_argument("--grad-clip", type=float, default=d.grad_clip, help="max gradient norm, 0 = off (default: %(default)s)")
    p.add_argument("--router-warmup", type=float, default=d.router_warmup, help="share of steps with soft routing while the router's beta anneals, then straight-through hard (default: %(default)s)")
    p.add_argument("--clip-length", type=int, default=d.clip_length, help="frames per clip of one scene; > 1 trains the Titans memory through each clip (reset per clip); --batch-size must be a multiple (default: %(default)s)")
    p.add_argument("--clip-stride", type=int, default=d.clip_stride, help="frames between consecutive frames of a clip (default: %(default)s)")
    p.add_argument("--init", default=None, help="start from these weights (fine-tuning; fresh optimizer and schedule); tensors whose shapes do not fit, or under --init-exclude, keep their fresh initialisation")
    p.add_argument("--init-exclude", default="", help="comma-separated parameter-name prefixes not taken from --init, e.g. 'interaction.,box_head.'")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed (default: %(default)s)")
    p.add_argument("--device", default=d.device, help="torch device, e.g. cpu or cuda (default: %(default)s)")
    p.add_argument("--no-amp", action="store_true", help="disable mixed precision on CUDA (it is never used on CPU)")
    p.add_argument("--num-workers", type=int, default=d.num_workers, help="DataLoader workers; 0 keeps resume bit-exact (default: %(default)s)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--log-every", type=int, default=d.log_every, help="steps between log lines (default: %(default)s)")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="steps between resumable checkpoints (default: %(default)s)")
    p.add_argument("--stop-after", type=int, default=None, help="stop resumably after this many steps (the schedule still spans --steps)")
    p.add_argument("--resume", default=None, help="resume from a checkpoint (out/last.safetensors); 'auto' = OUT/last if present")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N >= 1 frames of the split (smoke runs)")
    p.add_argument("--sweeps", type=int, default=1, help="LiDAR sweeps stacked per frame (time-lag column; default: %(default)s)")
    p.add_argument("--augment", action="store_true", help="global augmentation: random left/right flip and yaw rotation within ±22.5°")
    p.add_argument("--no-memory", action="store_true", help="build the model without the Titans episodic memory (ablation e)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true",
                   help="train into a non-empty --out folder, or resume into one that is not the checkpoint's own run "
                        "(overwrites its checkpoints, log and train_config.json)")


def build_model(config_path: str | Path, memory: bool = True):
    """``(EnhancedHOPE, EHopeConfig, memory config dict | None)`` from a YAML file.

    With ``memory`` an ``EpisodicMemory`` sized to the agent tokens is attached
    (``model.memory``); its config is stored with the checkpoint so ``ehope eval`` can
    rebuild the same model.
    """
    from ehope.model import EnhancedHOPE, load_config

    config = load_config(config_path)
    model = EnhancedHOPE(config)
    memory_config = None
    if memory:
        memory_config = attach_memory(model, {"dim": config.agents.dim})
    return model, config, memory_config


def attach_memory(model: nn.Module, memory_config: dict) -> dict:
    """Attach ``EpisodicMemory(MemoryConfig(**memory_config))`` to ``model``; returns the full config."""
    from ehope.model.memory import EpisodicMemory, MemoryConfig

    try:
        cfg = MemoryConfig(**memory_config)
    except TypeError as err:
        raise ConfigError(f"memory config {memory_config}: {err}") from None
    model.memory = EpisodicMemory(cfg)
    return dataclasses.asdict(cfg)


def init_from(model: nn.Module, path: str | Path, exclude: tuple[str, ...] = ()) -> dict:
    """Copy the tensors of checkpoint ``path`` that fit ``model`` (same name and shape), except ``exclude`` prefixes.

    Fine-tuning start (``ehope train --init``): the optimizer and schedule start fresh.
    Returns ``{"path", "sha256", "loaded", "fresh": [names kept at their initialisation]}``.
    """
    from ehope.checkpoint import checkpoint_paths, load_state_dict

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


def build_dataset(dataroot, version: str, split: str, sweeps: int = 1, max_frames: int | None = None,
                  augment: bool = False, seed: int = 0):
    """``FrameDataset`` over a split (optionally its first ``max_frames`` frames)."""
    from ehope.data import AugmentConfig, FrameDataset, NuScenesFrames

    frames = NuScenesFrames(dataroot, version=version, split=split, sweeps=sweeps, with_annotations=True)
    if len(frames) == 0:
        raise ConfigError(f"split {split!r} of {dataroot} has no frames")
    if max_frames is not None:
        if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1:
            raise ConfigError(f"max_frames (--max-frames) must be an integer >= 1, got {max_frames!r}")
        frames = _Prefix(frames, max_frames)
    aug = AugmentConfig(flip_y=True, rotation=math.pi / 8) if augment else None
    return FrameDataset(frames, augment=aug, seed=seed)


class _Prefix:
    """The first ``n`` items of a sequence (keeps ``FrameDataset.set_epoch`` reachable)."""

    def __init__(self, seq, n: int):
        self.seq, self.n = seq, min(n, len(seq))

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.seq[i]

    def ref(self, i):
        if not 0 <= i < self.n:
            raise IndexError(i)
        return self.seq.ref(i)


_LEFTOVERS = ("train_config.json", "log.jsonl", "tensorboard")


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
    """Resuming into a non-empty ``out`` (without --force): it must be this run's own folder.

    That is: its ``train_config.json`` was written by ``ehope train`` for a run with the
    checkpoint's options, or the folder holds nothing but the checkpoint itself. Nothing
    is written before this passes.
    """
    if not out.exists() or not any(out.iterdir()):
        return
    own = {p.resolve() for p in checkpoint_paths(resume)}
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


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    main = int(os.environ.get("RANK", "0")) == 0
    # Every option is checked before anything is read or written.
    for name in ("max_frames", "sweeps"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value}")
    cfg = TrainConfig(
        out=str(out), steps=args.steps, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
        schedule=args.schedule, warmup_frac=args.warmup_frac, grad_clip=args.grad_clip, seed=args.seed,
        router_warmup=args.router_warmup, clip_length=args.clip_length, clip_stride=args.clip_stride,
        device=args.device, amp=not args.no_amp, num_workers=args.num_workers, threads=args.threads,
        log_every=args.log_every, checkpoint_every=args.checkpoint_every, stop_after=args.stop_after,
        progress=not args.no_progress,
    )
    check_device(cfg.device)
    config_path = Path(args.config) if args.config is not None else DEFAULT_CONFIG
    if not config_path.is_file():
        hint = "" if args.config is not None else " (the default, from the ehope checkout); pass --config PATH"
        raise ConfigError(f"--config {config_path} not found{hint}")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder")

    auto = args.resume == "auto"
    resume = args.resume
    if auto:
        resume = out / "last.safetensors" if checkpoint_paths(out / "last")[2].exists() else None
    elif resume is not None:
        resume = Path(resume)
        if not checkpoint_paths(resume)[2].is_file():
            raise CheckpointError(f"--resume {resume}: training state {checkpoint_paths(resume)[2]} not found "
                                  "(a resumable checkpoint is OUT/last.safetensors)")
    if main and not args.force:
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
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank (DDP also broadcasts them)
    model, model_config, memory_config = build_model(config_path, memory=not args.no_memory)
    init_info = None
    if args.init and resume is None:
        exclude = tuple(p.strip() for p in args.init_exclude.split(",") if p.strip())
        init_info = init_from(model, args.init, exclude)
        if int(os.environ.get("RANK", "0")) == 0:
            print(f"init from {args.init}: {init_info['loaded']} tensors loaded, {len(init_info['fresh'])} fresh "
                  f"({', '.join(sorted({k.split('.')[0] for k in init_info['fresh']})) or 'none'})")
    dataset = build_dataset(args.dataroot, args.version, args.split, args.sweeps, args.max_frames, args.augment, args.seed)
    data_info = {"dataroot": str(args.dataroot), "version": args.version, "split": args.split, "sweeps": args.sweeps,
                 "frames": len(dataset), "augment": bool(args.augment), "config_path": str(config_path),
                 "init": init_info and {k: v for k, v in init_info.items() if k != "fresh"}}
    result = train(model, dataset, cfg, model_config=model_config, resume=resume, data_info=data_info,
                   extra={"memory": memory_config, "command": " ".join(sys.argv)})
    if int(os.environ.get("RANK", "0")) == 0:
        state = "finished" if result.finished else "stopped (resumable)"
        how = "" if result.finished else f"; continue with --resume {result.checkpoint}"
        print(
            f"{state} at step {result.step}/{cfg.steps}: loss {result.last_loss:.4f}, "
            f"{result.frames_per_s:.2f} frames/s, {result.wall_s:.0f} s; weights {result.checkpoint}{how}"
        )
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0
