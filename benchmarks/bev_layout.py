"""Channels-last BEV image against a contiguous (NCHW) copy: per-frame latency and outputs.

    python -m benchmarks.bev_layout DATAROOT benchmarks/results/bev_layout.json [--checkpoint W ...]

``PillarEncoder.scatter`` writes the pillars pixel by pixel into an (B, H, W, C) canvas and hands
the backbone its (B, C, H, W) view, which is channels-last in memory; the contiguous layout
costs one copy and slower convolutions. For each checkpoint (default: the shipped weights), on
``--frames`` consecutive frames of one split (the checkpoint's sweeps stacked), at one thread,
the shallow and the deep route are timed both ways, interleaved per frame (two copies of the
model, each with its own memory; medians of ``predict``'s stage timings), and the decoded boxes compared: the same count and classes, centres within 1e-4 m,
and the largest score difference.
"""
from __future__ import annotations

import sys
from unittest import mock

from benchmarks.predict_ab import main as ab_main


def contiguous_scatter():
    """While active, ``PillarEncoder.scatter`` copies its BEV image to NCHW."""
    from ehope.model.pillars import PillarEncoder

    real = PillarEncoder.scatter

    def scatter(self, pillars, batch_size):
        return real(self, pillars, batch_size).contiguous()
    return mock.patch.object(PillarEncoder, "scatter", scatter)


def main(argv=None) -> int:
    return ab_main(argv, "benchmarks.bev_layout", __doc__, ("channels_last", "contiguous"), contiguous_scatter,
                   ("backbone",))


if __name__ == "__main__":
    sys.exit(main())
