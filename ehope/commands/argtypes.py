"""argparse value types that refuse bad numbers at parse time.

A bad number then gets argparse's one-line "argument --X: invalid ... value" and exit code 2,
instead of a traceback from deep inside (a negative seed in numpy, a zero interval in a
modulo, a NaN extent in matplotlib)."""
from __future__ import annotations

import argparse
import math

MAX_SEED = 2**32 - 1  # numpy's seeds are 32-bit; torch's would overflow past 2**64
MAX_THREADS = 1024  # torch starts every thread it is asked for: 10^5 of them is a typo, not a machine


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def _at_least(value, minimum, strict: bool, text: str):
    if value < minimum or (strict and value == minimum):
        bound = ("positive" if minimum == 0 else f"more than {minimum}") if strict else (f"at least {minimum}" if minimum else "0 or more")
        raise argparse.ArgumentTypeError(f"must be {bound}, got {text}")
    return value


def positive_int(text: str) -> int:
    """An integer ≥ 1."""
    return _at_least(_int(text), 1, False, text)


def nonnegative_int(text: str) -> int:
    """An integer ≥ 0 (also: seeds, which numpy requires to be non-negative)."""
    return _at_least(_int(text), 0, False, text)


def seed(text: str) -> int:
    """An integer in [0, 2**32 - 1] (what numpy accepts as a seed)."""
    value = _at_least(_int(text), 0, False, text)
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_SEED} (2**32 - 1), got {text}")
    return value


def threads(text: str) -> int:
    """A thread count in [1, MAX_THREADS]."""
    value = _at_least(_int(text), 1, False, text)
    if value > MAX_THREADS:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_THREADS}, got {text}")
    return value


def check_run_numbers(seed_value: int | None = None, threads_value: int | None = None) -> None:
    """The same bounds for values that reached a command through a recipe or a dataclass, not argparse."""
    from ehope.errors import ConfigError

    for option, value, parse in (("--seed", seed_value, seed), ("--threads", threads_value, threads)):
        if value is not None:
            try:
                parse(str(value))
            except argparse.ArgumentTypeError as err:
                raise ConfigError(f"{option} {err}") from None


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _at_least(_float(text), 0.0, True, text)


def nonnegative_float(text: str) -> float:
    """A finite number ≥ 0."""
    return _at_least(_float(text), 0.0, False, text)


def float_in(low: float, high: float):
    """A finite number in (low, high]: for options whose far values break a library (a GIF's
    frame delay is a 16-bit count of 1/100 s; matplotlib cannot raster a 1 µm view)."""

    def parse(text: str) -> float:
        value = _float(text)
        if not low < value <= high:
            raise argparse.ArgumentTypeError(f"must be more than {low:g} and at most {high:g}, got {text}")
        return value

    parse.__name__ = f"number in ({low:g}, {high:g}]"
    return parse
