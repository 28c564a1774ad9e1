"""Point frames from plain files: ``read_points`` for one file, ``FolderFrames`` for a folder played as one scene.

The model reads (N, 5) float32 points in the ego frame: x forward, y left, z up, metres, the
origin on the ground under the car; columns x, y, z, intensity on nuScenes' 0–255 scale, time
lag in seconds (docs/detector.md, "What the model assumes of its input"). Each reader turns
one file layout into that (docs/data.md, "Your own point files"):

- ``nuscenes`` (``.pcd.bin``): float32 × 5, x, y, z, intensity 0–255, ring index; the LIDAR_TOP
  sensor frame (x right, y forward); intensity as stored.
- ``kitti`` (``.bin``): float32 × 4, x, y, z, reflectance 0–1; the velodyne frame (x forward,
  1.73 m up); reflectance × 255.
- ``npy`` (``.npy``): an (N, 3|4|5) array, x, y, z[, intensity[, time lag]] (the ``Frame``
  layout); the ego frame; as stored.
- ``pcd`` (``.pcd``): PCL's format (ascii, binary, binary_compressed), fields x, y, z and an
  optional ``intensity`` or ``i``, through pypcd4 (the ``pcd`` extra); the ego frame; as stored.

The format comes from the extension (``format="auto"``) or is given; a file that does not fit
its format (a size that is no whole number of records, a ring column that holds no ring
indices, a KITTI reflectance outside 0–1) is a ``DataError``, never reinterpreted. The sensor
formats are moved to the ego frame by ``lidar_to_ego``: a nuScenes ``calibrated_sensor``
record or a 4 × 4 matrix (``read_lidar_to_ego``), or by default the nominal mount of the
sensor the format comes from (``MOUNTS``). A folder has no poses: tracks stay in the ego frame
and frames are spaced ``1 / hz`` s apart.
"""
from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehope.data.loader import NEAR_RECORD_RANGE
from ehope.data.points import (
    KITTI_DIMS,
    KITTI_KIND,
    MAX_POINTS_PER_FRAME,
    PCD_BIN_KIND,
    POINT_DIMS,
    check_record_size,
    load_kitti_bin,
    load_pcd_bin,
)
from ehope.data.tables import MAX_SENSOR_OFFSET, UNIT_QUATERNION_TOLERANCE
from ehope.errors import ConfigError, DataError
from ehope.geometry import make_transform
from ehope.structures import Frame

INTENSITY_MAX = 255.0  # the model's intensity scale (nuScenes stores 0–255; the pillar encoder divides by this)


@dataclass(frozen=True)
class PointFormat:
    """One file layout: how it is recognised and what its reader assumes when not told."""

    name: str
    suffix: str
    mount: str  # key of MOUNTS taken when no lidar_to_ego is given
    intensity_scale: float  # file intensity × this = the model's 0–255 intensity


FORMATS = {
    "nuscenes": PointFormat("nuscenes", ".pcd.bin", "nuscenes", 1.0),  # float32 × 5: x, y, z, intensity, ring
    "kitti": PointFormat("kitti", ".bin", "kitti", INTENSITY_MAX),  # float32 × 4: x, y, z, reflectance 0–1
    "npy": PointFormat("npy", ".npy", "identity", 1.0),  # (N, 3|4|5): x, y, z[, intensity[, time lag]]
    "pcd": PointFormat("pcd", ".pcd", "identity", 1.0),  # PCL fields x, y, z[, intensity | i]
}
FORMAT_CHOICES = ("auto", *FORMATS)
FRAME_SUFFIXES = tuple(sorted((f.suffix for f in FORMATS.values()), key=len, reverse=True))  # .pcd.bin before .bin

# Nominal sensor → ego transforms, for files whose calibration is not given.
NUSCENES_LIDAR_TOP = {  # v1.0-mini's LIDAR_TOP calibrated_sensor record (scene-0061); vehicles differ by cm and ~1°
    "translation": [0.943713, 0.0, 1.84023],
    "rotation": [0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817],
}
KITTI_VELODYNE_HEIGHT = 1.73  # metres: KITTI's HDL-64E above the ground; its axes are the ego's (x forward, z up)
MOUNTS = {
    "identity": ("the ego frame (no transform)", np.eye(4)),
    "nuscenes": (("the nuScenes LIDAR_TOP frame (x right, y forward), moved to the ego frame by v1.0-mini's "
                  f"calibration ({NUSCENES_LIDAR_TOP['translation'][0]:.2f} m forward, "
                  f"{NUSCENES_LIDAR_TOP['translation'][2]:.2f} m up)"),
                 make_transform(NUSCENES_LIDAR_TOP["translation"], quaternion=NUSCENES_LIDAR_TOP["rotation"])),
    "kitti": (f"the KITTI velodyne frame (x forward, y left), moved {KITTI_VELODYNE_HEIGHT} m up to the ego frame",
              make_transform([0.0, 0.0, KITTI_VELODYNE_HEIGHT])),
}
RING_INDEX_MAX = 1023  # a nuScenes ring column holds small whole numbers (32 rings on LIDAR_TOP)
KITTI_REFLECTANCE_SLACK = 1e-3  # KITTI reflectance is 0–1: beyond this, the file holds something else
LIDAR_TO_EGO_MAX_BYTES = 1 << 20  # a calibration file is a few hundred bytes
PCD_HEADER_MAX_BYTES = 1 << 16


def read_points(path: str | os.PathLike, format: str = "auto", lidar_to_ego=None,
                intensity_scale: float | str | None = None) -> np.ndarray:
    """Ego-frame (N, 5) float32 points (x, y, z, intensity 0–255, time lag s) of one point file.

    ``format``: ``auto`` (from the extension) or one of ``FORMATS``. ``lidar_to_ego``: the
    sensor → ego transform, a 4 × 4 array, a file (``read_lidar_to_ego``) or a ``MOUNTS`` name;
    None takes the format's nominal mount (``FORMATS[f].mount``). ``intensity_scale``: the
    factor that brings the file's intensity to 0–255; None takes the format's (KITTI 255, else
    1); ``"auto"`` takes 255 for a file whose intensities all lie in [0, 1] and 1 for one within
    [0, 255], and refuses any other. Rows with a non-finite value are dropped.
    """
    path = Path(path)
    fmt = FORMATS[format_of(path, format)]
    transform = read_lidar_to_ego(fmt.mount if lidar_to_ego is None else lidar_to_ego)
    if not path.is_file():
        raise DataError(f"point file not found: {path}")
    pts = READERS[fmt.name](path, intensity_scale is None)
    pts[:, 3] *= _intensity_factor(pts[:, 3], fmt, intensity_scale, path)
    if not np.array_equal(transform, np.eye(4)):
        pts[:, :3] = pts[:, :3].astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
    return np.ascontiguousarray(pts[np.isfinite(pts).all(axis=1)], dtype=np.float32)


def format_of(path: Path, format: str = "auto") -> str:
    """The ``FORMATS`` name of ``path``: ``format`` itself, or from the extension for ``auto``."""
    if format != "auto":
        if format not in FORMATS:
            raise ConfigError(f"point format {format!r}: choose one of {', '.join(FORMAT_CHOICES)}")
        return format
    name = Path(path).name.lower()
    for fmt in sorted(FORMATS.values(), key=lambda f: len(f.suffix), reverse=True):
        if name.endswith(fmt.suffix):
            return fmt.name
    raise DataError(f"{path}: cannot tell its point format from the extension (known: "
                    f"{', '.join(FRAME_SUFFIXES)}); give the format (--format {'|'.join(FORMATS)})")


def _intensity_factor(intensity: np.ndarray, fmt: PointFormat, scale, path: Path) -> float:
    if scale is None:
        return fmt.intensity_scale
    if scale == "auto":
        finite = intensity[np.isfinite(intensity)]
        lo, hi = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 0.0)
        if lo >= 0 and hi <= 1:
            return INTENSITY_MAX
        if lo >= 0 and hi <= INTENSITY_MAX:
            return 1.0
        raise DataError(f"{path}: intensities span {lo:g}..{hi:g}, neither 0–1 nor 0–255; give the factor "
                        "that brings them to 0–255 (--intensity-scale NUMBER)")
    scale = float(scale)
    if not (math.isfinite(scale) and scale >= 0):
        raise ConfigError(f"intensity scale must be a finite number >= 0 or 'auto', got {scale}")
    return scale


# --- the readers: path, whether the format's default intensity scale applies -> (N, 5) float32 in the file's frame


def _read_nuscenes(path: Path, default_scale: bool) -> np.ndarray:
    pts = load_pcd_bin(path).points.copy()
    ring = pts[:, 4]
    if len(ring) and not (np.all(ring == np.round(ring)) and ring.min() >= 0 and ring.max() <= RING_INDEX_MAX):
        # A KITTI (N × 4) file whose point count is a multiple of 5 has a size that fits too.
        raise DataError(f"{path}: its 5th column holds no ring indices (whole numbers 0..{RING_INDEX_MAX}), so it "
                        "is not a nuScenes .pcd.bin (x, y, z, intensity, ring); a KITTI (N × 4) file? --format kitti")
    pts[:, 4] = 0.0  # ring index → time lag 0 (a single sweep)
    # A LIDAR_TOP file is in its sensor's frame: drop its no-return / ego-body records as the loader does.
    return pts[np.einsum("pi,pi->p", pts[:, :3], pts[:, :3]) >= NEAR_RECORD_RANGE ** 2]


def _read_kitti(path: Path, default_scale: bool) -> np.ndarray:
    raw = load_kitti_bin(path).points
    if default_scale and len(raw):
        lo, hi = float(raw[:, 3].min()), float(raw[:, 3].max())
        if lo < -KITTI_REFLECTANCE_SLACK or hi > 1 + KITTI_REFLECTANCE_SLACK:
            raise DataError(f"{path}: its 4th column spans {lo:g}..{hi:g}, not KITTI's reflectance 0–1; for "
                            "intensities already on 0–255 give --intensity-scale 1 (a nuScenes N × 5 file? "
                            "--format nuscenes)")
    pts = np.zeros((len(raw), 5), np.float32)
    pts[:, :4] = raw
    return pts


def _read_npy(path: Path, default_scale: bool) -> np.ndarray:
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


def _read_pcd(path: Path, default_scale: bool) -> np.ndarray:
    """A PCL ``.pcd`` file through pypcd4, after its header is checked here: fields x, y, z
    present, at most ``MAX_POINTS_PER_FRAME`` points, and the data as long as the header says
    (pypcd4 would otherwise allocate what a corrupt header declares)."""
    try:
        from pydantic import ValidationError
        from pypcd4 import PointCloud
        from pypcd4.pypcd4 import MetaData
    except ImportError:
        raise ConfigError(f"reading {path} (a PCL .pcd file) needs the optional package pypcd4: "
                          "pip install 'ehope[pcd]'") from None
    with open(path, "rb") as fh:
        lines, data_offset = _pcd_header_lines(fh, path)
        try:
            meta = MetaData.parse_header(lines)
        except (ValidationError, ValueError, TypeError) as err:  # pydantic's message has many lines: keep its first
            first = str(err).splitlines()
            raise DataError(f"{path}: not a valid PCD header ({first[0] if first else type(err).__name__})") from None
        if not len(meta.fields) == len(meta.size) == len(meta.type) == len(meta.count):
            raise DataError(f"{path}: its PCD header lists {len(meta.fields)} FIELDS but {len(meta.size)} SIZE, "
                            f"{len(meta.type)} TYPE and {len(meta.count)} COUNT values")
        try:
            itemsize = meta.build_dtype().itemsize
        except KeyError as err:
            raise DataError(f"{path}: its PCD header has a TYPE/SIZE pair numpy has no type for: {err}") from None
        missing = [f for f in ("x", "y", "z") if f not in meta.fields]
        if missing:
            raise DataError(f"{path}: a PCD file without field(s) {', '.join(missing)} (it has "
                            f"{', '.join(meta.fields)}); x, y, z are needed")
        if meta.points > MAX_POINTS_PER_FRAME or meta.width * meta.height != meta.points:
            raise DataError(f"{path}: its PCD header declares {meta.points:,} points ({meta.width} × {meta.height}); "
                            f"a frame holds at most {MAX_POINTS_PER_FRAME:,} and POINTS must be WIDTH × HEIGHT")
        _check_pcd_data(fh, meta, itemsize, data_offset, path)
        fh.seek(0)
        try:
            cloud = PointCloud.from_fileobj(fh)
            fields = cloud.fields
            xyz = cloud.numpy(("x", "y", "z")) if len(cloud) else np.zeros((0, 3))
            name = next((f for f in ("intensity", "i") if f in fields), None)
            intensity = cloud.numpy((name,))[:, 0] if name and len(cloud) else np.zeros(len(xyz))
        except (ValueError, RuntimeError, TypeError, KeyError, IndexError, struct.error) as err:  # a malformed body
            raise DataError(f"cannot read {path} as a PCD file: {str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
    if len(xyz) != meta.points:
        raise DataError(f"{path}: its PCD header declares {meta.points:,} points, the data holds {len(xyz):,}")
    pts = np.zeros((len(xyz), 5), np.float32)
    pts[:, :3] = xyz
    pts[:, 3] = intensity
    return pts


def _pcd_header_lines(fh, path: Path) -> tuple[list[str], int]:
    """The header lines up to and including ``DATA``, and where the data starts."""
    lines: list[str] = []
    while fh.tell() < PCD_HEADER_MAX_BYTES:
        raw = fh.readline(PCD_HEADER_MAX_BYTES)
        if not raw:
            break
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            break
        if not line or line.startswith("#"):
            continue
        lines.append(line)
        if line.upper().startswith("DATA"):
            return lines, fh.tell()
    raise DataError(f"{path} is not a PCD file: no ascii header ending in a 'DATA' line (read up to "
                    f"{PCD_HEADER_MAX_BYTES:,} bytes)")


def _check_pcd_data(fh, meta, itemsize: int, offset: int, path: Path) -> None:
    size = os.fstat(fh.fileno()).st_size
    need = meta.points * itemsize
    if meta.data.value == "binary" and size - offset < need:
        raise DataError(f"{path}: its PCD header declares {meta.points:,} points ({need:,} bytes of binary data), "
                        f"the file holds {size - offset:,}: truncated")
    if meta.data.value in ("binary_compressed", "binaryscompressed") and meta.points:
        head = fh.read(8)
        if len(head) < 8:
            raise DataError(f"{path}: a binary_compressed PCD file without its compressed sizes: truncated")
        compressed, uncompressed = struct.unpack("<II", head)
        if uncompressed != need or compressed > size - offset - 8:
            raise DataError(f"{path}: its compressed block claims {compressed:,} → {uncompressed:,} bytes; the "
                            f"header needs {need:,} and the file holds {size - offset - 8:,}: corrupt or truncated")


READERS = {"nuscenes": _read_nuscenes, "kitti": _read_kitti, "npy": _read_npy, "pcd": _read_pcd}


# --- the sensor → ego transform


def read_lidar_to_ego(spec) -> np.ndarray:
    """A validated 4 × 4 sensor → ego transform from ``spec``: a 4 × 4 array, a ``MOUNTS`` name,
    or a file holding a nuScenes ``calibrated_sensor`` record (JSON ``translation`` x, y, z in
    metres and ``rotation`` w, x, y, z) or a 4 × 4 matrix (JSON, or 16 numbers in whitespace
    text). The rotation must be a unit quaternion within ``UNIT_QUATERNION_TOLERANCE`` (the
    tables' tolerance) or an orthonormal, right-handed matrix, the translation within
    ``MAX_SENSOR_OFFSET`` of the ego origin."""
    if isinstance(spec, str) and spec in MOUNTS:
        return MOUNTS[spec][1].copy()
    if isinstance(spec, (str, os.PathLike)):
        return _lidar_to_ego_file(Path(spec))
    return _rigid(spec, "lidar_to_ego")


def describe_lidar_to_ego(spec, format: str) -> str:
    """Which frame points of ``format`` are taken in with ``spec``, in words (for a command's report)."""
    if spec is None:
        return MOUNTS[FORMATS[format].mount][0] + " (nominal; --lidar-to-ego FILE gives yours)"
    if isinstance(spec, str) and spec in MOUNTS:
        return MOUNTS[spec][0]
    if isinstance(spec, (str, os.PathLike)):
        return f"a sensor frame, moved to the ego frame by {spec}"
    return "a sensor frame, moved to the ego frame by the given 4 × 4 transform"


def _lidar_to_ego_file(path: Path) -> np.ndarray:
    where = f"--lidar-to-ego {path}"
    if not path.is_file():
        raise DataError(f"{where}: file not found (or give one of {', '.join(MOUNTS)})")
    if path.stat().st_size > LIDAR_TO_EGO_MAX_BYTES:
        raise DataError(f"{where}: {path.stat().st_size:,} bytes is no calibration record or 4 × 4 matrix")
    try:
        text = path.read_text("utf-8")
    except (UnicodeDecodeError, OSError) as err:
        raise DataError(f"{where}: not a text file ({err})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError:
        doc = None
        words = text.replace(",", " ").split()
        try:
            values = [float(w) for w in words if not w.startswith("#")]
        except ValueError:
            raise DataError(f"{where}: neither JSON nor 16 whitespace-separated numbers (a 4 × 4 matrix)") from None
        if len(values) != 16:
            raise DataError(f"{where}: {len(values)} numbers; a 4 × 4 matrix has 16")
        return _rigid(np.array(values).reshape(4, 4), where)
    if isinstance(doc, list) and doc and all(isinstance(r, dict) for r in doc):
        if len(doc) != 1:
            raise DataError(f"{where}: a table of {len(doc)} records; pass the one calibrated_sensor record of "
                            "your LiDAR (e.g. LIDAR_TOP's)")
        doc = doc[0]
    if isinstance(doc, dict):
        return _calibrated_sensor(doc, where)
    return _rigid(doc, where)


def _calibrated_sensor(record: dict, where: str) -> np.ndarray:
    missing = [f for f in ("translation", "rotation") if f not in record]
    if missing:
        raise DataError(f"{where}: a calibrated_sensor record needs 'translation' (x, y, z) and 'rotation' "
                        f"(w, x, y, z); it lacks {', '.join(missing)}")
    t, q = record["translation"], record["rotation"]
    for name, value, n in (("translation", t, 3), ("rotation", q, 4)):
        if not (isinstance(value, list) and len(value) == n and all(_is_number(v) for v in value)):
            raise DataError(f"{where}: field {name!r} must be {n} finite numbers, got {value!r}")
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
        raise DataError(f"{where}: field 'rotation' must be a unit quaternion (w, x, y, z), got {q!r} (norm {norm:.6g})")
    return _rigid(make_transform(t, quaternion=q), where)


def _rigid(matrix, where: str) -> np.ndarray:
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: not a 4 × 4 matrix of numbers") from None
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise DataError(f"{where}: a sensor → ego transform must be a 4 × 4 matrix of finite numbers, got shape "
                        f"{m.shape}")
    r, t = m[:3, :3], m[:3, 3]
    # A rotation built from a quaternion at the tables' tolerance is orthonormal to about twice it.
    err = float(np.abs(r @ r.T - np.eye(3)).max())
    if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9) or err > 2 * UNIT_QUATERNION_TOLERANCE or np.linalg.det(r) < 0:
        raise DataError(f"{where}: not a rigid transform (rotation rows orthonormal to {err:.2g}, determinant "
                        f"{np.linalg.det(r):.3g}, last row {m[3].tolist()}); expected [R t; 0 0 0 1] with R a rotation")
    if np.linalg.norm(t) > MAX_SENSOR_OFFSET:
        raise DataError(f"{where}: translation {np.linalg.norm(t):.3g} m from the ego origin, more than the "
                        f"{MAX_SENSOR_OFFSET:g} m a sensor on its vehicle may be (metres expected)")
    return m


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# --- arrays and files in the ``Frame`` layout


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


def read_frame_file(path: Path) -> np.ndarray:
    """(N, 5) float32 points of a point file in the frame the file holds (no sensor → ego transform)."""
    return read_points(path, lidar_to_ego="identity")


class FolderFrames:
    """A folder of point files (or one file) as one scene (the interface ``run_inference`` needs).

    Files are played in name order; every file with a ``FRAME_SUFFIXES`` extension is a frame,
    read by ``read_points`` with the given ``format``, ``lidar_to_ego`` and ``intensity_scale``.
    """

    def __init__(self, folder: str | Path, hz: float = 10.0, format: str = "auto", lidar_to_ego=None,
                 intensity_scale: float | str | None = None):
        self.folder = Path(folder)
        if not hz > 0:
            raise ConfigError(f"--hz must be > 0, got {hz}")
        if format not in FORMAT_CHOICES:
            raise ConfigError(f"point format {format!r}: choose one of {', '.join(FORMAT_CHOICES)}")
        if self.folder.is_file():
            self.files = [self.folder]
        elif self.folder.is_dir():
            self.files = sorted(p for p in self.folder.iterdir()
                                if p.is_file() and p.name.lower().endswith(FRAME_SUFFIXES))
        else:
            raise DataError(f"input folder not found: {self.folder}")
        if not self.files:
            versions = sorted(d.name for d in self.folder.glob("v1.0-*") if d.is_dir())
            if versions:  # a dataroot, asked for a version it does not have
                raise DataError(f"{self.folder} is a nuScenes dataroot without the requested --version folder; "
                                f"versions there: {', '.join(versions)}")
            raise DataError(f"{self.folder} holds no .pcd.bin or .npy frames, nor KITTI .bin or PCL .pcd ones "
                            "(and is not a nuScenes dataroot)")
        self.formats = sorted({format_of(p, format) for p in self.files})  # an unknown extension fails here
        for p in self.files:  # what the sizes alone tell, before the first frame is read
            record = {"nuscenes": (POINT_DIMS, PCD_BIN_KIND), "kitti": (KITTI_DIMS, KITTI_KIND)}.get(format_of(p, format))
            if record:
                check_record_size(p, *record)
        self.format, self.intensity_scale = format, intensity_scale
        self.lidar_to_ego_spec = lidar_to_ego
        self.lidar_to_ego = None if lidar_to_ego is None else read_lidar_to_ego(lidar_to_ego)  # checked up front
        self.hz = hz
        self.scene = (self.folder.name if self.folder.is_dir() else self.folder.stem) or "frames"

    def __len__(self) -> int:
        return len(self.files)

    def describe(self) -> str:
        """One line: how many files of which format, and the frame their points are taken in."""
        parts = [f"{sum(format_of(p, self.format) == f for p in self.files)} {f} "
                 f"({describe_lidar_to_ego(self.lidar_to_ego_spec, f)})" for f in self.formats]
        return f"{self.folder}: " + "; ".join(parts)

    def scene_names(self) -> list[str]:
        return [self.scene]

    def frames_of_scene(self, name: str) -> list[int]:
        return list(range(len(self.files)))

    def __getitem__(self, i: int) -> Frame:
        path = self.files[i]
        points = read_points(path, self.format, self.lidar_to_ego, self.intensity_scale)
        return Frame(
            points=points, timestamp=round(i * 1e6 / self.hz), ego_to_global=np.eye(4),
            lidar_to_ego=np.eye(4), sample_token=path.name, scene_token=self.scene, scene_name=self.scene,
            frame_index=i, boxes=None,
        )


def is_dataroot(path: Path, version: str) -> bool:
    return (path / version).is_dir()
