"""Reading nuScenes ``.pcd.bin`` LiDAR files.

A ``.pcd.bin`` file is a flat array of little-endian float32 records, five per point:
x, y, z, intensity, ring index (docs/conventions.md §2). Nothing else is in the file, so its size
must be a multiple of 20 bytes; anything else means the file was truncated or is not a
LiDAR file, and we say so instead of reshaping garbage. A file of more than
``MAX_POINTS_PER_FRAME`` records is refused by its size, before anything is read.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehope.errors import DataError

POINT_DIMS = 5
RECORD_BYTES = POINT_DIMS * 4
# The most points one frame may hold (a file, or the sweeps stacked into one frame). Real
# spinning LiDARs give up to a few 100 000 points per sweep; the bound keeps a corrupt or
# hostile file from allocating gigabytes here and in every O(N) step after (voxelisation,
# the rule monitor's neighbour queries).
MAX_POINTS_PER_FRAME = 2_000_000


@dataclass
class PointFile:
    """The finite points of one file plus what was removed on the way."""

    points: np.ndarray  # (N, 5) float32, finite
    num_raw: int  # records in the file
    num_dropped: int  # records with NaN/inf in any column


def load_pcd_bin(path: str | os.PathLike) -> PointFile:
    """Read a ``.pcd.bin`` file, dropping non-finite records and counting them."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"LiDAR file not found: {path}")
    size = path.stat().st_size
    if size % RECORD_BYTES:
        raise DataError(
            f"LiDAR file {path} has {size} bytes, not a multiple of {RECORD_BYTES} "
            f"({POINT_DIMS} float32 per point): truncated or not a .pcd.bin file"
        )
    if size // RECORD_BYTES > MAX_POINTS_PER_FRAME:
        raise DataError(f"LiDAR file {path} holds {size // RECORD_BYTES:,} points, more than the "
                        f"{MAX_POINTS_PER_FRAME:,} a frame may hold (ehope.data.points.MAX_POINTS_PER_FRAME)")
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as err:
        raise DataError(f"cannot read LiDAR file {path}: {err}") from None
    raw = raw.reshape(-1, POINT_DIMS)
    finite = np.isfinite(raw).all(axis=1)
    points = raw if finite.all() else raw[finite]
    return PointFile(np.ascontiguousarray(points, dtype=np.float32), len(raw), int(len(raw) - finite.sum()))


def read_pcd_bin(path: str | os.PathLike) -> np.ndarray:
    """(N, 5) float32 points of a ``.pcd.bin`` file: x, y, z, intensity, ring index.

    Records holding NaN or inf are dropped (``load_pcd_bin`` reports how many); an empty
    file gives a (0, 5) array. A missing file or a size that is not a whole number of
    records raises ``DataError`` naming the file.
    """
    return load_pcd_bin(path).points
