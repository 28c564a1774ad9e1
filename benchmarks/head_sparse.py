"""The head's regression code at the read cells only, against the dense map: latency and outputs.

    python -m benchmarks.head_sparse DATAROOT benchmarks/results/head_sparse.json [--checkpoint W ...]

``CenterHead`` computes its regression branch only at the cells that are read (the agents'
peaks; ``HeadOutput.code_at``); before, it ran the branch's 3x3 and 1x1 convolutions on every
cell and gathered. For each checkpoint (default: the shipped weights), on ``--frames``
consecutive frames of one split (the checkpoint's sweeps stacked), at one thread, the shallow
and the deep route are timed both ways, interleaved per frame (``benchmarks.predict_ab``), and
the decoded boxes compared.
"""
from __future__ import annotations

import sys
from unittest import mock

from benchmarks.predict_ab import main as ab_main


def dense_regression():
    """While active, the head computes its dense regression map (the way before the cut)."""
    from ehope.model.head import CenterHead

    real = CenterHead.forward

    def forward(self, x):
        out = real(self, x)
        out.regression  # noqa: B018 - computed now, so code_at gathers from it
        return out
    return mock.patch.object(CenterHead, "forward", forward)


def main(argv=None) -> int:
    return ab_main(argv, "benchmarks.head_sparse", __doc__, ("sparse", "dense"), dense_regression, ("head", "agents"))


if __name__ == "__main__":
    sys.exit(main())
