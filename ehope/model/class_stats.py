"""Per-class size statistics and the physical bounds decoding holds boxes to.

A centre head regresses log sizes freely, so on inputs unlike its training data (a few
hundred points, clutter) it can decode a 49 m "bus" or a 25 m "car". Objects of one class
have a size only within a physical range, and the ego vehicle is never one of its own
detections, so ``decode.boxes_from_tensors`` holds every box to three rules
(docs/detector.md, "What the model assumes of its input"):

1. **size**: each axis is clamped into ``[low, high]`` of its class (a box whose regressed
   size is a little off keeps its centre, which is what the devkit matches on, so recall is
   kept and the size error can only shrink); a box with any axis beyond
   ``REJECT_FACTOR * high`` is dropped instead: no object of that class is that large, so
   the box is a hallucination over clutter, not a badly sized object. Too-small sizes are
   only clamped (sparse points on a far object shrink the regression; the object is real).
2. **ego**: a box whose BEV footprint contains the ego origin, or whose centre lies on the
   ego's own body (``EGO_BODY``), is dropped.
3. **height**: a box whose centre lies outside the pillar grid's z range is dropped (the
   model sees no points there, so it has no evidence for it).

Sizes are (w, l, h) as ``Boxes`` writes them (w across, l along the heading), in
``DETECTION_CLASSES`` order. The means are nuScenes' training-set means per detection class.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ehope.structures import DETECTION_CLASSES, NUSCENES_MEAN_SIZE

CLASS_MEAN_SIZE = NUSCENES_MEAN_SIZE  # nuScenes per-class mean box size (w, l, h) in metres

# Plausible size per axis as multiples (low, high) of the class mean. Default [0.4, 2.5];
# wider where the class spans very different objects: truck length up to 3x (a
# semi-trailer tractor to a long rigid truck), trailers from 3 m boat trailers (0.25x) to
# 24 m, buses from minibuses to articulated buses (the high side narrower, 2x = 22 m),
# barrier width (its long side) up to 4x (a run of barrier segments, 10 m), cones down to
# 0.25x (30 cm cones).
DEFAULT_SIZE_RANGE: tuple[float, float] = (0.4, 2.5)
SIZE_RANGE_OVERRIDES: dict[str, dict[int, tuple[float, float]]] = {
    "truck": {1: (0.4, 3.0)},
    "bus": {1: (0.4, 2.0)},
    "trailer": {1: (0.25, 2.0)},
    "barrier": {0: (0.4, 4.0)},
    "traffic_cone": {0: (0.25, 2.5), 1: (0.25, 2.5), 2: (0.25, 2.5)},
}

# A box with any axis beyond this multiple of its class's high bound is dropped, not clamped.
REJECT_FACTOR = 1.5

# The ego's own body in the ego frame, metres: x from behind the rear axle to the front
# bumper, y half-width. The nuScenes ego frame has its origin at the rear axle (a Renault
# Zoe: about 1 m of overhang behind it, 4.6 m overall, 1.9 m wide); the simulator's ego
# frame is centred on its car, whose body then covers the origin as well.
EGO_BODY_X: tuple[float, float] = (-1.0, 3.6)
EGO_BODY_HALF_WIDTH = 0.95


@dataclass(frozen=True)
class SizeBounds:
    """Per-class size bounds, (num_classes, 3) arrays of metres (w, l, h)."""

    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    reject: np.ndarray  # REJECT_FACTOR * high


def class_size_bounds() -> SizeBounds:
    """The bounds above as arrays in ``DETECTION_CLASSES`` order."""
    mean = np.array([CLASS_MEAN_SIZE[c] for c in DETECTION_CLASSES], np.float64)
    lo_mult = np.full_like(mean, DEFAULT_SIZE_RANGE[0])
    hi_mult = np.full_like(mean, DEFAULT_SIZE_RANGE[1])
    for name, axes in SIZE_RANGE_OVERRIDES.items():
        k = DETECTION_CLASSES.index(name)
        for axis, (lo, hi) in axes.items():
            lo_mult[k, axis], hi_mult[k, axis] = lo, hi
    high = mean * hi_mult
    return SizeBounds(mean=mean, low=mean * lo_mult, high=high, reject=high * REJECT_FACTOR)
