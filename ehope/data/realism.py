"""How far a LiDAR data set is from real LiDAR: ``realism_report`` (``ehope summary --realism``).

The embedded world is meant to look like nuScenes' LIDAR_TOP to the perceiver. This module
measures the statistics in which a simulated sweep and a real one can differ (scan
pattern, ranges, ground, tall structure, intensity, mounting, beams, the LID d̂ the router
sees) on any data, simulated or real, and holds them against ``REFERENCE``: one table of the
figures of real sensors, each with where it was measured. It reads only what a car records
(point files and ``calibrated_sensor``), never the simulator's side table, so it runs on a
real dataroot unchanged.

Each statistic is computed per sweep (``sweep_statistics``), then aggregated over a sample
of sweeps spaced evenly over the data set: the median, with the minimum and maximum.

Inputs (``realism_report``):
- a nuScenes-schema dataroot: each sampled key frame's LIDAR_TOP ``.pcd.bin`` in the sensor
  frame as stored, ``calibrated_sensor`` for the mounting and the ego-frame statistics;
- a folder (or one file) of sweeps: ``.pcd.bin`` (nuScenes float32 × 5, column 5 the ring
  index), KITTI velodyne ``.bin`` (float32 × 4, reflectance 0–1, scaled × 255 here to
  nuScenes' 0–255), ``.npy`` ((N, 3|4|5) x, y, z[, intensity[, time lag]] as ``ehope detect``
  reads it; no ring column, intensity as stored).
  A folder has no calibration: the mounting and ego-frame rows are n/a and d̂ is computed
  on the points as stored.

Definitions (sensor frame unless stated; r = horizontal range, ρ = 3-D range):
- beams: the ring column when there is one (integer-valued), else clusters of elevation
  atan2(z, r) among points with ρ ≥ 2 m; when the clusters overlap (beams not separable),
  beams and every per-ring statistic are n/a. A beam's elevation is the median over its
  points with ρ ≥ 2 m.
- azimuth steps per turn: 360° over the median difference of consecutive sorted azimuths
  within a ring (median over rings); the spacing std excludes gaps wider than 3 × that
  median (missing returns), so a perfect grid has std 0.
- ground mode: the most common z of 3 ≤ r ≤ 30 m points lying more than 0.5 m below the
  sensor (2 cm histogram peak, refined as the median of the z values within ±2 cm of it);
  the shares around it count all 3–30 m points. "Tall" counts all points > 4 m above it.
- mounting: from ``calibrated_sensor`` (LiDAR → ego): yaw = heading of the sensor's x axis
  in the ego ground plane; pitch / roll = how far the sensor's up axis leans towards the
  ego's front (+x) / left (+y), in degrees (positive pitch: the sensor looks down ahead).
- d̂: ``ehope.lid.monitor.LIDMonitor`` with the default ``LIDConfig`` on the ego-frame sweep
  (x, y, z, intensity), as the router sees a key frame.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ehope.data.loader import LIDAR_CHANNEL, open_nuscenes, split_scene_names
from ehope.data.points import load_pcd_bin
from ehope.data.summary import markdown_table
from ehope.errors import ConfigError, DataError
from ehope.geometry import make_transform
from ehope.io import atomic_write_json, atomic_write_text, check_writable, json_safe
from ehope.lid.monitor import LIDConfig, LIDMonitor

# --- the reference: real sensors ---------------------------------------------------------

NUSC = "measured on a nuScenes v1.0-mini LIDAR_TOP sweep"
NUSC_CAL = "nuScenes v1.0-mini calibrated_sensor (LIDAR_TOP)"
NUSC_LID = ("measured on nuScenes v1.0-mini LIDAR_TOP key sweeps (ego frame, default LIDConfig) "
            "and KITTI HDL-64E scans")
WITHIN = 0.25  # the aim: every statistic within 25 % of the real figure


@dataclass(frozen=True)
class Reference:
    """A real sensor's figure: a value, or a range ``low``–``high`` measured over scans."""

    value: float
    source: str
    low: float | None = None
    high: float | None = None
    note: str = ""

    def nearest(self, x: float) -> float:
        """The reference value nearest to ``x`` (``x`` itself inside a range)."""
        if self.low is None or self.high is None:
            return self.value
        return min(max(x, self.low), self.high)


@dataclass(frozen=True)
class Statistic:
    key: str  # a SweepStats field
    label: str
    unit: str
    fmt: str  # format spec of the value
    reference: Reference | None


STATISTICS: tuple[Statistic, ...] = (
    Statistic("records", "records per sweep", "", ",.0f", Reference(34688, NUSC, note="32 rings × 1,084")),
    Statistic("ring_records_min", "records per ring, min", "", ",.0f", None),
    Statistic("ring_records_median", "records per ring, median", "", ",.0f", Reference(1084, NUSC)),
    Statistic("ring_records_max", "records per ring, max", "", ",.0f", None),
    Statistic("records_within_1m", "records within 1 m of the sensor", "", ",.0f", Reference(8029, NUSC)),
    Statistic("azimuth_steps", "azimuth steps per turn (median per ring)", "", ",.0f", Reference(1084, NUSC)),
    Statistic("azimuth_spacing_deg", "azimuth spacing", "°", ".3f", Reference(0.332, NUSC)),
    Statistic("azimuth_spacing_std_deg", "azimuth spacing std", "°", ".3f", Reference(0.169, NUSC)),
    Statistic("max_range", "maximum range", "m", ".1f", Reference(101.0, NUSC)),
    Statistic("ground_mode_z", "ground: mode of z (3–30 m)", "m", ".2f", Reference(-1.73, NUSC)),
    Statistic("ground_within_2cm_pct", "ground: 3–30 m points within ±2 cm of the mode", "%", ".1f",
              Reference(6.7, NUSC)),
    Statistic("ground_std_m", "ground: std of z within ±0.3 m of the mode", "m", ".3f", Reference(0.14, NUSC)),
    Statistic("below_ground_pct", "ground: 3–30 m points > 0.3 m below the mode", "%", ".1f", Reference(9.2, NUSC)),
    Statistic("ground_left_ego", "ground height left (ego, y > 0)", "m", ".2f", Reference(0.43, NUSC)),
    Statistic("ground_right_ego", "ground height right (ego, y < 0)", "m", ".2f", Reference(-0.33, NUSC)),
    Statistic("max_z", "tall: max z", "m", ".1f", Reference(19.0, NUSC)),
    Statistic("z_p99", "tall: 99th percentile z", "m", ".2f", Reference(7.7, NUSC)),
    Statistic("tall_pct", "tall: points > 4 m above the ground mode", "%", ".1f", Reference(11.2, NUSC)),
    Statistic("intensity_p5", "intensity p5", "", ".0f", Reference(3, NUSC)),
    Statistic("intensity_p50", "intensity p50", "", ".0f", Reference(12, NUSC)),
    Statistic("intensity_p95", "intensity p95", "", ".0f", Reference(59, NUSC)),
    Statistic("intensity_max", "intensity max", "", ".0f", Reference(251, NUSC)),
    Statistic("mount_pitch_deg", "mounting pitch", "°", ".2f", Reference(1.4, NUSC_CAL)),
    Statistic("mount_roll_deg", "mounting roll", "°", ".2f", None),
    Statistic("mount_yaw_deg", "mounting yaw", "°", ".2f", None),
    Statistic("mount_height_m", "mounting height", "m", ".2f", Reference(1.84, NUSC_CAL)),
    Statistic("beams", "beams", "", ".0f", Reference(32, NUSC)),
    Statistic("elevation_min_deg", "beam elevation min", "°", ".2f", Reference(-30.67, NUSC)),
    Statistic("elevation_max_deg", "beam elevation max", "°", ".2f", Reference(10.67, NUSC)),
    Statistic("d_hat", "TwoNN d̂ (pillar_rp, ego frame)", "", ".2f",
              Reference(4.65, NUSC_LID, low=4.3, high=5.0, note="KITTI 64-beam: 5.5–6.5")),
)

# --- one sweep ---------------------------------------------------------------------------

GROUND_RANGE = (3.0, 30.0)  # metres, horizontal
MODE_BIN = 0.02  # metres: histogram bin of the ground mode, and the "within ±2 cm" band
GROUND_BAND = 0.3  # metres: the ground's std band, and "below the ground"
# The ground's mode is taken among points this far below the sensor: a beam at 0° elevation
# (the HDL-32E has one) puts every return it gets, on walls and cars alike, at exactly the
# sensor's height, a spike that outvotes a ground spread over slopes and crowns.
GROUND_BELOW = 0.5
TALL = 4.0  # metres above the ground mode
NEAR = 1.0  # metres: "records within 1 m of the sensor"
BEAM_MIN_RANGE = 2.0  # metres: elevations nearer than this are too parallax-prone to cluster
BEAM_GAP_DEG = 0.1  # a gap in sorted elevations wider than this separates two beams
AZ_GAP = 3.0  # azimuth differences wider than this × the median are missing returns


@dataclass
class SweepStats:
    """The statistics of one sweep; None where not defined (n/a) for this input."""

    records: int
    ring_source: str  # "ring column" | "elevation clusters" | "n/a: <why>"
    beams: int | None = None
    ring_records_min: int | None = None
    ring_records_median: float | None = None
    ring_records_max: int | None = None
    records_within_1m: int = 0
    azimuth_steps: float | None = None
    azimuth_spacing_deg: float | None = None
    azimuth_spacing_std_deg: float | None = None
    max_range: float | None = None
    ground_mode_z: float | None = None
    ground_within_2cm_pct: float | None = None
    ground_std_m: float | None = None
    below_ground_pct: float | None = None
    ground_left_ego: float | None = None
    ground_right_ego: float | None = None
    max_z: float | None = None
    z_p99: float | None = None
    tall_pct: float | None = None
    intensity_p5: float | None = None
    intensity_p50: float | None = None
    intensity_p95: float | None = None
    intensity_max: float | None = None
    mount_pitch_deg: float | None = None
    mount_roll_deg: float | None = None
    mount_yaw_deg: float | None = None
    mount_height_m: float | None = None
    elevation_min_deg: float | None = None
    elevation_max_deg: float | None = None
    d_hat: float | None = None
    notes: list[str] = field(default_factory=list)


def sweep_statistics(points_sensor: np.ndarray, lidar_to_ego: np.ndarray | None = None, ring_column: bool = True,
                     monitor: LIDMonitor | None = None) -> SweepStats:
    """Statistics of one sweep: (N, 3|4|5) x, y, z[, intensity 0–255[, ring]] in the sensor frame.

    ``lidar_to_ego`` (4 × 4) gives the mounting and ego-frame rows (None: n/a). Column 5 is
    read as the ring index when ``ring_column`` and its values are integers; otherwise beams
    come from elevation clusters. ``monitor``: the LID monitor of the d̂ row (default config).
    """
    pts = np.asarray(points_sensor, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4, 5):
        raise DataError(f"sweep_statistics: expected an (N, 3|4|5) array, got shape {pts.shape}")
    records = len(pts)
    pts = pts[np.isfinite(pts).all(axis=1)]
    notes = [f"{records - len(pts)} non-finite record(s) dropped"] if len(pts) < records else []
    s = SweepStats(records=records, ring_source="n/a: empty sweep", notes=notes)
    if len(pts) == 0:
        return s
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    r = np.hypot(x, y)
    rho = np.hypot(r, z)
    s.records_within_1m = int((rho < NEAR).sum())
    s.max_range = float(rho.max())

    # Beams: the ring column, or elevation clusters; per ring counts, azimuths and elevations.
    ring, s.ring_source = _rings(pts, rho, ring_column)
    if ring is not None:
        elev = np.degrees(np.arctan2(z, r))
        azim = np.degrees(np.arctan2(y, x)) % 360.0
        ids, counts = np.unique(ring, return_counts=True)
        s.beams = len(ids)
        s.ring_records_min, s.ring_records_max = int(counts.min()), int(counts.max())
        s.ring_records_median = float(np.median(counts))
        beam_elev, spacing, spacing_std = [], [], []
        for b in ids:
            m = ring == b
            far = m & (rho >= BEAM_MIN_RANGE)
            beam_elev.append(float(np.median(elev[far] if far.any() else elev[m])))
            d = _azimuth_diffs(azim[m])
            if d is not None:
                med = float(np.median(d))
                spacing.append(med)
                spacing_std.append(float(np.std(d[d <= AZ_GAP * med])))
        s.elevation_min_deg, s.elevation_max_deg = min(beam_elev), max(beam_elev)
        if spacing:
            s.azimuth_spacing_deg = float(np.median(spacing))
            s.azimuth_steps = float(np.median([360.0 / d for d in spacing]))
            s.azimuth_spacing_std_deg = float(np.median(spacing_std))

    # Ground (sensor frame, as stored) and tall structure.
    ground = (r >= GROUND_RANGE[0]) & (r <= GROUND_RANGE[1])
    if ground.any():
        zg = z[ground]
        below = zg < -GROUND_BELOW
        mode = _mode(zg[below] if below.any() else zg)
        near = np.abs(zg - mode) <= GROUND_BAND
        s.ground_mode_z = mode
        s.ground_within_2cm_pct = 100.0 * float(np.mean(np.abs(zg - mode) <= MODE_BIN))
        s.ground_std_m = float(np.std(zg[near]))
        s.below_ground_pct = 100.0 * float(np.mean(zg < mode - GROUND_BAND))
        s.tall_pct = 100.0 * float(np.mean(z > mode + TALL))
    s.max_z = float(z.max())
    s.z_p99 = float(np.percentile(z, 99))

    if pts.shape[1] >= 4:
        p5, p50, p95 = np.percentile(pts[:, 3], [5, 50, 95])
        s.intensity_p5, s.intensity_p50, s.intensity_p95 = float(p5), float(p50), float(p95)
        s.intensity_max = float(pts[:, 3].max())

    # Mounting and the ego frame.
    ego = pts[:, :3]
    if lidar_to_ego is not None:
        t = np.asarray(lidar_to_ego, dtype=np.float64)
        s.mount_pitch_deg, s.mount_roll_deg, s.mount_yaw_deg = mounting_angles(t)
        s.mount_height_m = float(t[2, 3])
        ego = pts[:, :3] @ t[:3, :3].T + t[:3, 3]
        re = np.hypot(ego[:, 0], ego[:, 1])
        g = (re >= GROUND_RANGE[0]) & (re <= GROUND_RANGE[1])
        g &= ego[:, 2] < t[2, 3] - GROUND_BELOW
        left, right = g & (ego[:, 1] > 0), g & (ego[:, 1] < 0)
        s.ground_left_ego = _mode(ego[left, 2]) if left.any() else None
        s.ground_right_ego = _mode(ego[right, 2]) if right.any() else None

    # d̂ as the router sees the frame (ego frame; intensity as stored, 0–255).
    lid_points = np.concatenate([ego, pts[:, 3:4] if pts.shape[1] >= 4 else np.zeros((len(pts), 1))], axis=1)
    est = (monitor or LIDMonitor(LIDConfig())).estimate(lid_points.astype(np.float32))
    if est.valid:
        s.d_hat = float(est.d_hat)
    else:
        s.notes.append(f"d̂ undefined: {est.reason}")
    return s


def mounting_angles(lidar_to_ego: np.ndarray) -> tuple[float, float, float]:
    """(pitch, roll, yaw) in degrees of a LiDAR → ego transform (module docstring)."""
    rot = np.asarray(lidar_to_ego, dtype=np.float64)[:3, :3]
    up = rot[:, 2]  # the sensor's z axis in the ego frame
    pitch = math.degrees(math.atan2(up[0], up[2]))
    roll = math.degrees(math.atan2(up[1], up[2]))
    yaw = math.degrees(math.atan2(rot[1, 0], rot[0, 0]))
    return pitch, roll, yaw


def _mode(z: np.ndarray) -> float:
    """The most common value of ``z``: the peak of a ``MODE_BIN`` histogram, refined to the
    median of the values within ±``MODE_BIN`` of the peak bin's centre."""
    lo = math.floor(float(z.min()) / MODE_BIN) * MODE_BIN
    counts = np.bincount(((z - lo) / MODE_BIN).astype(np.int64))
    centre = lo + (int(np.argmax(counts)) + 0.5) * MODE_BIN
    return float(np.median(z[np.abs(z - centre) <= MODE_BIN]))


def _azimuth_diffs(az_deg: np.ndarray) -> np.ndarray | None:
    """Differences of consecutive sorted azimuths of one ring, the wrap-around included."""
    if len(az_deg) < 8:
        return None
    a = np.sort(az_deg)
    d = np.diff(np.append(a, a[0] + 360.0))
    d = d[d > 1e-9]  # duplicate azimuths (several returns of one firing) are one step
    return d if len(d) else None


def _rings(pts: np.ndarray, rho: np.ndarray, ring_column: bool) -> tuple[np.ndarray | None, str]:
    """(ring index per point or None, where it came from)."""
    if ring_column and pts.shape[1] == 5:
        col = pts[:, 4]
        if np.all(col == np.round(col)) and col.min() >= 0:
            return col.astype(np.int64), "ring column"
        note = "column 5 is not an integer ring index; "
    else:
        note = ""
    elev = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    far = rho >= BEAM_MIN_RANGE
    if far.sum() < 16:
        return None, f"n/a: {note}too few points beyond {BEAM_MIN_RANGE:g} m to cluster elevations"
    e = np.sort(elev[far])
    cuts = np.flatnonzero(np.diff(e) > BEAM_GAP_DEG) + 1
    groups = [g for g in np.split(e, cuts) if len(g) >= max(5, 0.001 * len(e))]
    covered = sum(len(g) for g in groups) / len(e)
    if not 2 <= len(groups) <= 256 or covered < 0.95:
        return None, f"n/a: {note}elevations do not form separate beams ({len(groups)} clusters, {covered:.0%} of points)"
    centres = np.array([np.median(g) for g in groups])
    width = np.median([np.percentile(g, 95) - np.percentile(g, 5) for g in groups])
    if width > 0.5 * np.median(np.diff(centres)):
        return None, f"n/a: {note}elevation clusters overlap (beams not separable)"
    edges = 0.5 * (centres[1:] + centres[:-1])
    return np.searchsorted(edges, elev), note + "elevation clusters"


# --- many sweeps: the report -------------------------------------------------------------

SWEEP_SUFFIXES = (".pcd.bin", ".bin", ".npy")
KITTI_INTENSITY_SCALE = 255.0  # KITTI stores reflectance 0–1; nuScenes intensity is 0–255


@dataclass
class Aggregate:
    median: float | None
    min: float | None
    max: float | None
    n: int  # sweeps where the statistic is defined


@dataclass
class Row:
    """One statistic: ours beside the reference."""

    key: str
    label: str
    unit: str
    ours: Aggregate
    reference: float | None
    reference_text: str
    ratio: float | None  # ours / reference (the nearest end of a reference range)
    difference: float | None  # ours − reference
    within: bool | None  # |ratio − 1| ≤ WITHIN


@dataclass
class RealismReport:
    source: str
    kind: str  # "dataroot" | "folder"
    label: str | None  # what was measured (e.g. "world v1")
    sweeps_total: int
    sweeps: list[str]  # the sampled sweeps' files
    rows: list[Row]
    ring_sources: dict[str, int]
    notes: list[str] = field(default_factory=list)
    references: dict[str, str] = field(default_factory=dict)  # source → the statistics it gives
    per_sweep: list[dict] = field(default_factory=list)

    @property
    def within_count(self) -> tuple[int, int]:
        judged = [r.within for r in self.rows if r.within is not None]
        return sum(judged), len(judged)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["within_25pct"], d["compared"] = self.within_count
        return json_safe(d)

    def to_markdown(self) -> str:
        ok, n = self.within_count
        head = (f"# Realism: ours beside real LiDAR\n\n`{self.source}` ({self.kind}"
                + (f", {self.label}" if self.label else "") + f") · {len(self.sweeps)} of {self.sweeps_total} "
                f"sweeps, evenly spaced · beams from: "
                + ", ".join(f"{k} ({v})" for k, v in self.ring_sources.items())
                + f"\n\n{ok} of {n} compared statistics within {WITHIN:.0%} of the real figure.\n\n")
        cols = ["statistic", "ours: median (min–max)", "real", "ours/real", "ours − real", f"within {WITHIN:.0%}"]
        fmts = {s.key: s.fmt for s in STATISTICS}
        out = []
        for row in self.rows:
            f = fmts[row.key]
            unit = f" {row.unit}" if row.unit and row.unit != "°" else row.unit
            a = row.ours
            ours = "n/a" if a.median is None else (
                f"{a.median:{f}}{unit}" + ("" if a.min == a.max else f" ({a.min:{f}}–{a.max:{f}})"))
            ratio = "–" if row.ratio is None else f"{row.ratio:.2f}"
            diff = "–" if row.difference is None else f"{row.difference:+{f}}{unit}"
            within = "–" if row.within is None else ("yes" if row.within else "**no**")
            out.append([row.label, ours, row.reference_text, ratio, diff, within])
        text = head + markdown_table(cols, out)
        text += "\n\nWhere the real figures come from:\n\n" + "\n".join(
            f"- {src}: {keys}" for src, keys in self.references.items())
        if self.notes:
            text += "\n\n" + "\n".join(f"- {n}" for n in self.notes)
        return text + "\n"


def read_sweep_file(path: str | os.PathLike) -> tuple[np.ndarray, bool, list[str]]:
    """(points in the sensor frame, whether column 5 is a ring index, notes) of one sweep file."""
    path = Path(path)
    if path.name.endswith(".pcd.bin"):
        return load_pcd_bin(path).points, True, []
    if path.suffix == ".bin":
        size = path.stat().st_size
        if size % 16:
            raise DataError(f"{path} has {size} bytes, not a multiple of 16 (KITTI velodyne: 4 float32 per point): "
                            "truncated or not a LiDAR sweep")
        pts = np.fromfile(path, dtype="<f4").reshape(-1, 4).copy()
        pts[:, 3] *= KITTI_INTENSITY_SCALE
        return pts, False, [f"KITTI .bin intensity (0–1) scaled × {KITTI_INTENSITY_SCALE:g} to nuScenes' 0–255"]
    if path.suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise DataError(f"{path} is not a readable NumPy .npy sweep: {err}") from None
        if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] not in (3, 4, 5) \
                or not np.issubdtype(arr.dtype, np.number):
            what = f"{arr.dtype} {arr.shape}" if isinstance(arr, np.ndarray) else "an .npz archive"
            raise DataError(f"{path}: expected a numeric (N, 3|4|5) array of x, y, z[, intensity[, time lag]], got {what}")
        return arr.astype(np.float32), False, [".npy intensity taken as stored (0–255 expected)"]
    raise DataError(f"{path} is not a LiDAR sweep file (expected {', '.join(SWEEP_SUFFIXES)})")


def _sample(n: int, k: int) -> list[int]:
    """``k`` indices spaced evenly over ``range(n)`` (all of them when k ≥ n)."""
    return sorted(set(np.linspace(0, n - 1, min(n, k)).round().astype(int).tolist())) if n else []


def _dataroot_sweeps(root: Path, version: str, split: str | None) -> list[tuple[Path, np.ndarray]]:
    """(LIDAR_TOP file, LiDAR → ego) of every key frame of the chosen scenes, in scene order."""
    nusc = open_nuscenes(root, version)
    out = []
    for name in split_scene_names(nusc, split):
        token = nusc.get("scene", nusc.field2token("scene", "name", name)[0])["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            sd = nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            out.append((root / sd["filename"], make_transform(cs["translation"], cs["rotation"])))
            token = sample["next"]
    return out


def realism_report(path: str | os.PathLike, version: str = "v1.0-ehope", split: str | None = None,
                   max_sweeps: int = 20, label: str | None = None, progress: bool = False) -> RealismReport:
    """Realism statistics of a dataroot or a folder (or file) of sweeps (module docstring)."""
    from tqdm import tqdm

    if max_sweeps < 1:
        raise ConfigError(f"--max-sweeps must be ≥ 1, got {max_sweeps}")
    root = Path(path)
    if not root.exists():
        raise DataError(f"not found: {root}")
    if root.is_dir() and (root / version).is_dir():
        kind, sweeps = "dataroot", _dataroot_sweeps(root, version, split)
        if not sweeps:
            raise DataError(f"{root} ({version}) has no key frames" + (f" in split {split!r}" if split else ""))
    else:
        if split is not None:
            raise ConfigError("--split applies to a nuScenes dataroot, not to a folder of sweeps")
        files = [root] if root.is_file() else sorted(
            p for p in root.iterdir() if p.is_file() and p.name.endswith(SWEEP_SUFFIXES))
        if not files:
            versions = sorted(d.name for d in root.glob("v1.0-*") if d.is_dir())
            hint = (f"; it looks like a nuScenes dataroot without --version {version} (found: {', '.join(versions)})"
                    if versions else f" (and is not a nuScenes dataroot with --version {version})")
            raise DataError(f"{root} holds no {', '.join(SWEEP_SUFFIXES)} sweeps{hint}")
        kind, sweeps = "folder", [(p, None) for p in files]

    monitor = LIDMonitor(LIDConfig())
    chosen = _sample(len(sweeps), max_sweeps)
    stats, names, notes = [], [], set()
    for i in tqdm(chosen, desc="realism", unit="sweep", disable=not progress, leave=False):
        file, lidar_to_ego = sweeps[i]
        if kind == "dataroot":
            pf = load_pcd_bin(file)
            pts, ring_column = pf.points, True
            if pf.num_dropped:
                notes.add("some records hold NaN/inf and are dropped")
        else:
            pts, ring_column, file_notes = read_sweep_file(file)
            notes.update(file_notes)
        if len(pts) == 0:
            raise DataError(f"{file} holds no points")
        s = sweep_statistics(pts, lidar_to_ego, ring_column, monitor)
        notes.update(n for n in s.notes if not n.endswith("dropped"))
        stats.append(s)
        names.append(str(file.relative_to(root)) if file != root and root.is_dir() else file.name)
    if kind == "folder":
        notes.add("a folder has no calibration: mounting and ego-frame ground rows are n/a, d̂ uses the points as "
                  "stored")
    ring_sources: dict[str, int] = {}
    for s in stats:
        ring_sources[s.ring_source] = ring_sources.get(s.ring_source, 0) + 1
    rows = [_row(st, [getattr(s, st.key) for s in stats]) for st in STATISTICS]
    refs: dict[str, list[str]] = {}
    for st in STATISTICS:
        if st.reference is not None:
            refs.setdefault(st.reference.source, []).append(st.label)
    return RealismReport(
        source=str(root), kind=kind, label=label, sweeps_total=len(sweeps), sweeps=names, rows=rows,
        ring_sources=ring_sources, notes=sorted(notes), references={k: ", ".join(v) for k, v in refs.items()},
        per_sweep=[asdict(s) for s in stats],
    )


def _row(st: Statistic, values: list) -> Row:
    vals = np.array([v for v in values if v is not None], dtype=np.float64)
    agg = Aggregate(*(float(f(vals)) for f in (np.median, np.min, np.max)), n=len(vals)) if len(vals) else \
        Aggregate(None, None, None, 0)
    ref = st.reference
    if ref is None:
        return Row(st.key, st.label, st.unit, agg, None, "–", None, None, None)
    text = f"{ref.low:{st.fmt}}–{ref.high:{st.fmt}}" if ref.low is not None else f"{ref.value:{st.fmt}}"
    if st.unit:
        text += st.unit if st.unit == "°" else f" {st.unit}"
    if ref.note:
        text += f" ({ref.note})"
    if agg.median is None:
        return Row(st.key, st.label, st.unit, agg, ref.value, text, None, None, None)
    target = ref.nearest(agg.median)
    ratio = agg.median / target if target else None
    return Row(st.key, st.label, st.unit, agg, ref.value, text, ratio, agg.median - target,
               None if ratio is None else bool(abs(ratio - 1.0) <= WITHIN))


def write_realism(report: RealismReport, out_dir: str | os.PathLike, force: bool = False) -> tuple[Path, Path]:
    """``realism.md`` and ``realism.json`` in ``out_dir`` (atomic; no overwrite without force)."""
    out_dir = Path(out_dir)
    md, js = realism_paths(out_dir)
    for p in (md, js):
        check_writable(p, force, kind="file")
    atomic_write_text(md, report.to_markdown())
    atomic_write_json(js, report.to_dict(), indent=2)
    return md, js


def realism_paths(out_dir: str | os.PathLike) -> tuple[Path, Path]:
    return Path(out_dir) / "realism.md", Path(out_dir) / "realism.json"


