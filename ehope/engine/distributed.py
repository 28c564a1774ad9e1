"""Distributed data parallel for training: joining the process group and what the ranks agree on.

Launched by ``torchrun`` (``WORLD_SIZE > 1``) a run joins a process group (gloo on CPU, nccl
on CUDA, one GPU per local rank); otherwise everything here is a no-op for one process.
Only rank 0 writes files; every rank takes part in the collective calls below, at the same
step, or the others would wait for it.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from ehope.engine.train_config import check_device
from ehope.errors import ConfigError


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


MAX_WORLD_SIZE = 65536  # ranks; a larger WORLD_SIZE is a typo, not a cluster


def _env_int(name: str, default: int, low: int, high: int) -> int:
    """An integer from torchrun's environment in [low, high]; ConfigError naming the variable otherwise."""
    text = os.environ.get(name, "").strip() or str(default)
    try:
        value = int(text)
    except ValueError:
        raise ConfigError(f"environment variable {name}={text!r} is not an integer") from None
    if not low <= value <= high:
        raise ConfigError(f"environment variable {name}={value} must be in [{low}, {high}]")
    return value


def dist_info_from_env() -> DistInfo:
    """``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` as torchrun sets them (one process when unset), checked."""
    world = _env_int("WORLD_SIZE", 1, 1, MAX_WORLD_SIZE)
    rank = _env_int("RANK", 0, 0, MAX_WORLD_SIZE - 1)
    if rank >= world:
        raise ConfigError(f"environment variable RANK={rank} must be less than WORLD_SIZE={world}")
    return DistInfo(rank, world, _env_int("LOCAL_RANK", 0, 0, MAX_WORLD_SIZE - 1))


def is_main_process() -> bool:
    """Rank 0 (or the only process), read from torchrun's environment before any group exists."""
    return dist_info_from_env().is_main


def setup_distributed(device: str) -> tuple[DistInfo, torch.device]:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1); pick the device."""
    info = dist_info_from_env()
    dev = check_device(device)
    if info.enabled:
        if dev.type == "cuda":
            if info.local_rank >= torch.cuda.device_count():
                raise ConfigError(f"LOCAL_RANK {info.local_rank}: only {torch.cuda.device_count()} CUDA device(s) are visible")
            dev = torch.device("cuda", info.local_rank)
            torch.cuda.set_device(dev)
        if not dist.is_initialized():
            missing = [v for v in ("MASTER_ADDR", "MASTER_PORT") if not os.environ.get(v)]
            if missing:
                raise ConfigError(f"WORLD_SIZE={info.world_size} asks for several ranks, but {', '.join(missing)} "
                                  "is not set: start the run with torchrun, or unset WORLD_SIZE")
            try:
                dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
            except (ValueError, RuntimeError) as err:  # e.g. a MASTER_PORT that is not a port
                raise ConfigError(f"cannot join the process group of {info.world_size} ranks: {err}") from None
    return info, dev


def wrap_ddp(module: nn.Module, info: DistInfo, device: torch.device) -> nn.Module:
    """``module`` under DistributedDataParallel when there are several ranks."""
    if not info.enabled:
        return module
    # Routes run only their own path, so parameters of the other paths get no gradient.
    return nn.parallel.DistributedDataParallel(
        module, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)


def any_rank(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """True on every rank when ``flag`` is True on any rank."""
    if not info.enabled:
        return flag
    value = torch.tensor([float(flag)], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def gather(obj, info: DistInfo) -> list:
    """Every rank's ``obj``, in rank order (``[obj]`` for one process)."""
    if not info.enabled:
        return [obj]
    out = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()


def shutdown() -> None:
    """Leave the process group, if this process joined one."""
    if dist.is_initialized():
        dist.destroy_process_group()
