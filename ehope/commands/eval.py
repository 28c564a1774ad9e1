"""``ehope eval``: run a trained model over a split and measure everything in one place.

The options are the fields of ``EvalOptions``; ``ehope.engine.evaluation`` describes what is
measured and how. On the command line AMOTA/AMOTP (the devkit's tracking evaluation) are on
by default where motmetrics is installed (``--no-amota`` skips them).
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from ehope.commands import argtypes
from ehope.commands.options import add_options, from_args
from ehope.engine.evaluation import EvalOptions, evaluate, format_metrics
from ehope.paths import check_can_write


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_options(p, EvalOptions)


def _has_motmetrics() -> bool:
    import importlib.util

    return importlib.util.find_spec("motmetrics") is not None and importlib.util.find_spec("pandas") is not None


def options_from_args(args) -> EvalOptions:
    opts = from_args(EvalOptions, args)
    # AMOTA is on by default on the command line, where the devkit's tracking evaluation can run.
    return dataclasses.replace(opts, amota=opts.amota and _has_motmetrics())


def run(args: argparse.Namespace) -> int:
    opts = options_from_args(args)
    argtypes.check_run_numbers(threads_value=opts.threads)
    check_can_write(opts.out)  # before the inference, not when metrics.json is written after it
    metrics = evaluate(opts)
    print(format_metrics(metrics))
    print(f"\nwrote {Path(opts.out) / 'metrics.json'}")
    return 0
