"""Reading flat float32 LiDAR files: nuScenes ``.pcd.bin`` and KITTI ``.bin``.

A ``.pcd.bin`` file is a flat array of little-endian float32 records, five per point:
x, y, z, intensity, ring index (docs/conventions.md §2); a KITTI velodyne ``.bin`` holds four:
x, y, z, reflectance (0–1). Nothing else is in either file, so its size must be a multiple of
20 (16) bytes; anything else means the file was truncated or is not such a LiDAR file, and we
say so instead of reshaping garbage. A file of more than ``MAX_POINTS_PER_FRAME`` records is
refused by its size, before anything is read.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehope.errors import DataError

POINT_DIMS = 5
RECORD_BYTES = POINT_DIMS * 4
KITTI_DIMS = 4  # x, y, z, reflectance
PCD_BIN_KIND, KITTI_KIND = "a .pcd.bin file", "a KITTI .bin file"
# The most points one frame may hold (a file, or the sweeps stacked into one frame). Real
# spinning LiDARs give up to a few 100 000 points per sweep; the bound keeps a corrupt or
# hostile file from allocating gigabytes here and in every O(N) step after (voxelisation,
# the rule monitor's neighbour queries).
MAX_POINTS_PER_FRAME = 2_000_000


@dataclass
class PointFile:
    """The finite points of one file plus what was removed on the way."""

    points: np.ndarray  # (N, 5) float32 (KITTI: (N, 4)), finite
    num_raw: int  # records in the file
    num_dropped: int  # records with NaN/inf in any column


def load_pcd_bin(path: str | os.PathLike) -> PointFile:
    """Read a ``.pcd.bin`` file, dropping non-finite records and counting them."""
    return _load_float_records(path, POINT_DIMS, PCD_BIN_KIND)


def load_kitti_bin(path: str | os.PathLike) -> PointFile:
    """Read a KITTI velodyne ``.bin`` file ((N, 4): x, y, z, reflectance), as ``load_pcd_bin`` does."""
    return _load_float_records(path, KITTI_DIMS, KITTI_KIND)


def check_record_size(path: str | os.PathLike, dims: int, kind: str) -> int:
    """The number of ``dims``-float32 records in ``path``, from its size alone (nothing is read);
    ``DataError`` for a missing file, a size that is no whole number of records, or too many."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"LiDAR file not found: {path}")
    size = path.stat().st_size
    if size % (dims * 4):
        raise DataError(
            f"LiDAR file {path} has {size} bytes, not a multiple of {dims * 4} "
            f"({dims} float32 per point): truncated or not {kind}"
        )
    if size // (dims * 4) > MAX_POINTS_PER_FRAME:
        raise DataError(f"LiDAR file {path} holds {size // (dims * 4):,} points, more than the "
                        f"{MAX_POINTS_PER_FRAME:,} a frame may hold (ehope.data.points.MAX_POINTS_PER_FRAME)")
    return size // (dims * 4)


def _load_float_records(path: str | os.PathLike, dims: int, kind: str) -> PointFile:
    path = Path(path)
    check_record_size(path, dims, kind)
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as err:
        raise DataError(f"cannot read LiDAR file {path}: {err}") from None
    raw = raw.reshape(-1, dims)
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


def newest_sweep(points: np.ndarray) -> np.ndarray:
    """The rows of a stacked cloud's newest sweep: those whose time lag (column 4) is the
    smallest finite one. A cloud without a lag column, or of one sweep, comes back as it is.

    What is measured on a frame's geometry (the LID monitor's d̂, the memory's sensor noise)
    must not depend on how many sweeps the loader stacked: a threshold calibrated with one
    setting would be wrong under another.
    """
    if points.ndim != 2 or points.shape[1] < 5 or len(points) == 0:
        return points
    lag = points[:, 4]
    finite = np.isfinite(lag)
    if not finite.any():
        return points
    newest = lag <= lag[finite].min() + 1e-3
    return points if newest.all() else points[newest]
