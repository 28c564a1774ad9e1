"""Checks of the ``ehope bench`` options that argparse's ``type=int`` / ``type=float`` let through.

A zero, negative or non-finite count would otherwise surface as a traceback from deep inside
(``statistics.median`` of no timings, ``torch.set_num_threads(0)``, a division by zero) or,
worse, as a results file of NaNs or empty tables. Each check raises ``ConfigError`` naming the
option, which ``ehope`` prints as one line with exit status 2, before anything is written.
"""
from __future__ import annotations

import math

from ehope.commands.argtypes import MAX_THREADS  # noqa: F401  (the one thread bound, for the benchmarks)
from ehope.errors import ConfigError


# Upper bounds: a size past these is a typo, and would otherwise ask for terabytes or days
# before failing somewhere deep inside.
MAX_AGENTS = 1 << 18  # agents L per scene (the scaling curve stops at 16,384)
MAX_FRAMES = 100_000  # frames per cell, scene or stream
MAX_REPEATS = 10_000
MAX_BEAMS = 256
MAX_AZIMUTH_STEPS = 100_000
MAX_DIM = 4096


def at_least(option: str, value, minimum: int = 1, what: str = "", maximum: int | None = None) -> None:
    """``value`` (an int, or a list of ints from ``nargs``) must be ≥ ``minimum`` (and ≤ ``maximum``)."""
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    bad = next((v for v in values if v < minimum), None)
    if bad is not None:
        hint = f" ({what})" if what else ""
        raise ConfigError(f"{option} must be ≥ {minimum}{hint}, got {bad}")
    big = next((v for v in values if maximum is not None and v > maximum), None)
    if big is not None:
        raise ConfigError(f"{option} must be ≤ {maximum:,}, got {big:,}")


def finite(option: str, value: float, minimum: float = 0.0, strict: bool = True, what: str = "") -> None:
    """``value`` must be a finite number above (``strict``) or at least ``minimum``; NaN and ±inf are refused."""
    ok = math.isfinite(value) and (value > minimum if strict else value >= minimum)
    if not ok:
        hint = f" ({what})" if what else ""
        relation = ">" if strict else "≥"
        raise ConfigError(f"{option} must be a finite number {relation} {minimum:g}{hint}, got {value}")
