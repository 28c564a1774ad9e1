"""The one check of a ``--device`` option: a torch device this process can use, or a
ConfigError naming the option (one line at the CLI)."""
from __future__ import annotations

import torch

from ehope.errors import ConfigError


def parse_device(spec, option: str = "--device", types: tuple[str, ...] = ("cpu", "cuda")) -> torch.device:
    """``spec`` as a torch.device of one of ``types`` (syntax only: nothing is probed)."""
    try:
        dev = torch.device(spec)
    except (RuntimeError, TypeError, ValueError) as err:
        raise ConfigError(f"{option} {spec!r} is not a torch device (e.g. cpu, cuda, cuda:0): {err}") from None
    if dev.type not in types:
        raise ConfigError(f"{option} {spec!r}: only {', '.join(types)} are supported here, not {dev.type}")
    if dev.type == "cpu" and dev.index not in (None, 0):
        raise ConfigError(f"{option} {spec!r}: a CPU device has no index; use {option} cpu")
    return dev


def check_device(spec, option: str = "--device", types: tuple[str, ...] = ("cpu", "cuda")) -> torch.device:
    """``parse_device`` plus: the device is present (CUDA built and visible, index in range)."""
    dev = parse_device(spec, option, types)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{option} {spec}: no CUDA device is usable here (torch {torch.__version__}"
                              f"{'' if torch.version.cuda else ', built without CUDA'})")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"{option} {spec}: only {torch.cuda.device_count()} CUDA device(s) are visible")
    elif dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ConfigError(f"{option} {spec}: MPS is not available here")
    return dev
