"""Point frames from plain files: a folder of ``.pcd.bin`` / ``.npy`` frames played as one scene.

``.pcd.bin`` is float32 × 5 (x, y, z, intensity, ring index; the ring column is dropped);
``.npy`` holds an (N, 3) x y z, (N, 4) + intensity or (N, 5) + time lag in seconds array
(the ``Frame`` layout). Points are taken as ego-frame (x forward, y left, z up, metres). A
folder has no poses: tracks stay in that frame and frames are spaced ``1 / hz`` s apart.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ehope.data import read_pcd_bin
from ehope.data.loader import NEAR_RECORD_RANGE
from ehope.data.points import MAX_POINTS_PER_FRAME
from ehope.errors import ConfigError, DataError
from ehope.structures import Frame

FRAME_SUFFIXES = (".pcd.bin", ".npy")


def read_frame_file(path: Path) -> np.ndarray:
    """(N, 5) float32 points (x, y, z, intensity, time lag) from a ``.pcd.bin`` or ``.npy`` file."""

    if path.name.endswith(".pcd.bin"):
        pts = read_pcd_bin(path).copy()
        pts[:, 4] = 0.0  # ring index → time lag 0 (a single sweep)
        # A LIDAR_TOP file is in its sensor's frame: drop its no-return / ego-body records as the loader does.
        return np.ascontiguousarray(pts[np.einsum("pi,pi->p", pts[:, :3], pts[:, :3]) >= NEAR_RECORD_RANGE ** 2])
    _check_npy_header(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        # numpy's own words ("Cannot load file containing pickled data") say what it refused, not why:
        # a file that is not in .npy format at all (text, another binary) ends up there too.
        with open(path, "rb") as fh:
            magic = fh.read(6)
        if magic != b"\x93NUMPY" and not magic.startswith(b"PK"):
            raise DataError(f"{path} is not a NumPy .npy file (no .npy header); expected an (N, 3|4|5) float "
                            "array saved with numpy.save") from None
        raise DataError(f"cannot read {path} as a numpy array: {err}") from None
    if not isinstance(arr, np.ndarray):  # an .npz archive under a .npy name
        arr.close()
        raise DataError(f"{path} is an .npz archive of several arrays, not one (N, 3|4|5) .npy array")
    return frame_points(arr, str(path))


def _check_npy_header(path: Path) -> None:
    """Refuse an ``.npy`` file by its header, before its data is read: not a real numeric
    (N, 3|4|5) array, more than ``MAX_POINTS_PER_FRAME`` rows, or shorter than its shape says."""
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in read:
                raise DataError(f"{path}: .npy format version {version[0]}.{version[1]} is not read here "
                                "(numpy.save writes 1.0 for a plain numeric array)")
            shape, _, dtype = read[version](fh)
            offset = fh.tell()
    except (ValueError, OSError, SyntaxError, TypeError):
        return  # not an .npy header at all: np.load's error path below names it
    _check_layout(dtype, shape, str(path))
    need = offset + math.prod(shape) * dtype.itemsize
    if path.stat().st_size < need:
        raise DataError(f"{path}: its header declares a {dtype} {shape} array ({need:,} bytes), the file has "
                        f"{path.stat().st_size:,}: truncated")


def _check_layout(dtype: np.dtype, shape: tuple, where: str) -> None:
    real = dtype.kind in "iuf" and dtype.fields is None  # integers, floats: not complex, object, records, bool
    if len(shape) != 2 or shape[1] not in (3, 4, 5) or not real:
        raise DataError(f"{where}: expected a real numeric (N, 3|4|5) array of x, y, z[, intensity[, time lag]], "
                        f"got {dtype} {tuple(shape)}")
    if shape[0] > MAX_POINTS_PER_FRAME:
        raise DataError(f"{where}: {shape[0]:,} points, more than the {MAX_POINTS_PER_FRAME:,} a frame may hold "
                        "(ehope.data.points.MAX_POINTS_PER_FRAME)")


def frame_points(arr, where: str = "points") -> np.ndarray:
    """(N, 5) float32 ``Frame`` points from an (N, 3|4|5) array; rows with a non-finite value dropped."""
    arr = np.asarray(arr)
    _check_layout(arr.dtype, arr.shape, where)
    pts = np.zeros((len(arr), 5), np.float32)
    pts[:, : arr.shape[1]] = arr
    finite = np.isfinite(pts).all(axis=1)
    return np.ascontiguousarray(pts[finite])


class FolderFrames:
    """A folder of frame files as one scene (the interface ``run_inference`` needs)."""

    def __init__(self, folder: str | Path, hz: float = 10.0):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DataError(f"input folder not found: {self.folder}")
        if not hz > 0:
            raise ConfigError(f"--hz must be > 0, got {hz}")
        self.files = sorted(p for p in self.folder.iterdir() if p.is_file() and p.name.endswith(FRAME_SUFFIXES))
        if not self.files:
            versions = sorted(d.name for d in self.folder.glob("v1.0-*") if d.is_dir())
            if versions:  # a dataroot, asked for a version it does not have
                raise DataError(f"{self.folder} is a nuScenes dataroot without the requested --version folder; "
                                f"versions there: {', '.join(versions)}")
            raise DataError(f"{self.folder} holds no .pcd.bin or .npy frames (and is not a nuScenes dataroot)")
        self.hz = hz
        self.scene = self.folder.name or "frames"

    def __len__(self) -> int:
        return len(self.files)

    def scene_names(self) -> list[str]:
        return [self.scene]

    def frames_of_scene(self, name: str) -> list[int]:
        return list(range(len(self.files)))

    def __getitem__(self, i: int) -> Frame:
        path = self.files[i]
        return Frame(
            points=read_frame_file(path), timestamp=int(round(i * 1e6 / self.hz)), ego_to_global=np.eye(4),
            lidar_to_ego=np.eye(4), sample_token=path.name, scene_token=self.scene, scene_name=self.scene,
            frame_index=i, boxes=None,
        )


def is_dataroot(path: Path, version: str) -> bool:
    return (path / version).is_dir()


