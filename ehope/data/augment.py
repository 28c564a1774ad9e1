"""Augmentations against the simulator's artefacts, and ground-truth database sampling.

A detector trained on one simulated sensor learns that sensor: its intensity scale, its
point density, its beam pattern, its exact mount height and attitude. Real sweeps
(nuScenes LIDAR_TOP, KITTI HDL-64E) differ in all of them, so training perturbs each
(issue 18, docs/detector.md "What the model assumes of its input"):

- ``scale_intensity``: a global gain and gamma on the intensity column, clipped to the
  input's range (the sensors' intensity calibrations differ);
- ``drop_points``: each point dropped with one probability (densities differ);
- ``drop_rings``: whole rings (beams) dropped (beam counts and dead beams differ);
  ``ring_index`` recovers the ring from each point's elevation where the column is gone;
- ``rigid_jitter``: a small mount pitch / roll about the ego origin, a common height shift
  and a global translation, applied to points and boxes alike (mounts differ).

``gt_paste`` is ground-truth database sampling (SECOND, CBGS): objects cut from training
frames (``build_gt_database``: the points inside each box, with a margin) are pasted into
a frame at their own positions, up to a per-class quota, where their boxes overlap no box
already there (exact BEV rectangle overlap), after the frame's points inside them are
removed. The rare classes then appear in every frame.

Everything is pure numpy on arrays and ``Boxes`` and draws only from the generator it is
given, so one seed gives one result; every transform is the identity at zero strength.
Points are (N, C) with columns x, y, z, intensity, ... (``Frame.points``).
"""
from __future__ import annotations

import io
import os
from dataclasses import dataclass, field, replace

import numpy as np

from ehope.errors import ConfigError, DataError
from ehope.geometry import box_corners_bev, points_in_boxes
from ehope.io import atomic_write_bytes
from ehope.structures import DETECTION_CLASSES, Boxes, Frame, wrap_angle

INTENSITY_COLUMN = 3


# ---------------------------------------------------------------------------------------
# The transforms, one at a time


def scale_intensity(points: np.ndarray, gain: float, gamma: float, max_value: float) -> np.ndarray:
    """Intensity ``i`` → ``max_value * gain * (i / max_value) ** gamma``, clipped to [0, max_value]."""
    out = points.copy()
    if gain == 1.0 and gamma == 1.0:
        return out
    rel = np.clip(points[:, INTENSITY_COLUMN].astype(np.float64) / max_value, 0.0, None)
    out[:, INTENSITY_COLUMN] = np.clip(max_value * gain * rel ** gamma, 0.0, max_value)
    return out


def drop_points(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """The points kept when each is dropped independently with probability ``fraction``."""
    if fraction <= 0:
        return points.copy()
    return points[rng.random(len(points)) >= fraction]


def ring_index(points: np.ndarray, lidar_to_ego: np.ndarray, beams: int, fov_deg: tuple[float, float]) -> np.ndarray:
    """(N,) ring of each ego-frame point from its elevation in the sensor frame, for evenly
    spaced beams over ``fov_deg`` (down, up) degrees (HDL-32E: 32 over -30.67..10.67)."""
    rot, t = lidar_to_ego[:3, :3], lidar_to_ego[:3, 3]
    local = (points[:, :3].astype(np.float64) - t) @ rot  # ego → sensor
    elevation = np.degrees(np.arctan2(local[:, 2], np.hypot(local[:, 0], local[:, 1])))
    lo, hi = fov_deg
    step = (hi - lo) / max(beams - 1, 1)
    return np.clip(np.rint((elevation - lo) / step), 0, beams - 1).astype(np.int64)


def drop_rings(points: np.ndarray, rings: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """The points kept when each distinct ring of ``rings`` (N,) is dropped with probability ``fraction``."""
    if fraction <= 0:
        return points.copy()
    present = np.unique(rings)
    dropped = present[rng.random(len(present)) < fraction]
    return points[~np.isin(rings, dropped)]


def tilt_matrix(pitch: float, roll: float) -> np.ndarray:
    """3x3 rotation: roll about x, then pitch about y (a mount's attitude error)."""
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return ry @ rx


def rigid_jitter(points: np.ndarray, boxes: Boxes | None, transform: np.ndarray) -> tuple[np.ndarray, Boxes | None]:
    """Points and boxes under a rigid 4x4 ``transform`` of the ego frame (a tilt, a height
    shift, a translation). Boxes stay upright: centres move with the points, yaws follow
    the heading's projection, velocities rotate; a point inside a box stays inside it up to
    the tilt's displacement over the box."""
    rot, t = transform[:3, :3], transform[:3, 3]
    out = points.copy()
    out[:, :3] = (points[:, :3].astype(np.float64) @ rot.T + t).astype(points.dtype)
    if boxes is None or len(boxes) == 0:
        return out, boxes
    heading = np.stack([np.cos(boxes.yaw), np.sin(boxes.yaw), np.zeros(len(boxes))], 1) @ rot.T
    vel = np.concatenate([boxes.velocity, np.zeros((len(boxes), 1))], 1) @ rot.T
    return out, replace(boxes, center=boxes.center @ rot.T + t,
                        yaw=wrap_angle(np.arctan2(heading[:, 1], heading[:, 0])), velocity=vel[:, :2])


# ---------------------------------------------------------------------------------------
# All of them on a frame


@dataclass
class TransferAugmentConfig:
    """Strengths of the transfer augmentations; all zero (off) by default."""

    intensity_gain: float = 0.0  # gain = exp(U(-a, a)): 0.7 spans 0.5x-2x
    intensity_gamma: float = 0.0  # gamma = exp(U(-b, b))
    intensity_max: float = 255.0  # the intensity column's range [0, max] (nuScenes and the simulator: 255)
    point_dropout: float = 0.0  # per frame a fraction ~ U(0, point_dropout) of the points is dropped
    ring_dropout: float = 0.0  # each ring dropped with this probability
    beams: int = 32  # for ``ring_index`` (the frame's rings are estimated from elevation)
    fov_deg: tuple[float, float] = (-30.67, 10.67)
    tilt: float = 0.0  # radians; pitch and roll each ~ U(-tilt, tilt)
    height: float = 0.0  # metres; common z shift ~ U(-height, height)
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # metres, std per axis (normal)

    def __post_init__(self) -> None:
        for name in ("intensity_gain", "intensity_gamma", "point_dropout", "ring_dropout", "tilt", "height"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"TransferAugmentConfig.{name} must be a finite number >= 0, got {v!r}")
        if self.point_dropout >= 1 or self.ring_dropout >= 1:
            raise ConfigError("TransferAugmentConfig: point_dropout and ring_dropout must be below 1")
        if not self.intensity_max > 0 or self.beams < 1:
            raise ConfigError("TransferAugmentConfig: intensity_max must be > 0 and beams >= 1")


def transfer_augment(frame: Frame, config: TransferAugmentConfig, rng: np.random.Generator) -> Frame:
    """The frame under the configured transfer augmentations, in a fixed order of draws.

    Ring dropout (on the original geometry) → point dropout → intensity → one rigid map
    M (tilt, height, translation) applied to points and boxes. The ego pose is conjugated
    by M (``ego_to_global`` → M·ego_to_global·M⁻¹), as ``ehope.data.dataset.augment_frame``
    does, so the frames of a clip augmented with one draw stay consistent for ego-motion
    compensation. Options at zero draw nothing; with all at zero the frame comes back
    unchanged. ``meta['transfer_augment']`` records what was drawn.
    """
    c = config
    points, drawn = frame.points, {}
    if c.ring_dropout > 0:
        rings = ring_index(points, np.asarray(frame.lidar_to_ego, np.float64), c.beams, c.fov_deg)
        points = drop_rings(points, rings, c.ring_dropout, rng)
    if c.point_dropout > 0:
        drawn["point_dropout"] = float(rng.uniform(0.0, c.point_dropout))
        points = drop_points(points, drawn["point_dropout"], rng)
    if c.intensity_gain > 0 or c.intensity_gamma > 0:
        drawn["gain"] = float(np.exp(rng.uniform(-c.intensity_gain, c.intensity_gain)))
        drawn["gamma"] = float(np.exp(rng.uniform(-c.intensity_gamma, c.intensity_gamma)))
        points = scale_intensity(points, drawn["gain"], drawn["gamma"], c.intensity_max)
    m = np.eye(4)
    if c.tilt > 0:
        m[:3, :3] = tilt_matrix(rng.uniform(-c.tilt, c.tilt), rng.uniform(-c.tilt, c.tilt))
    if c.height > 0:
        m[2, 3] += rng.uniform(-c.height, c.height)
    if any(s > 0 for s in c.translation):
        m[:3, 3] += rng.normal(0.0, 1.0, 3) * np.asarray(c.translation, np.float64)
    if points is frame.points and np.array_equal(m, np.eye(4)):
        return frame
    boxes = frame.boxes
    if not np.array_equal(m, np.eye(4)):
        points, boxes = rigid_jitter(points, boxes, m)
        drawn["rigid"] = m
    ego_to_global = m @ np.asarray(frame.ego_to_global, np.float64) @ np.linalg.inv(m)
    return replace(frame, points=np.ascontiguousarray(points), boxes=boxes, ego_to_global=ego_to_global,
                   meta={**frame.meta, "transfer_augment": drawn})


# ---------------------------------------------------------------------------------------
# Ground-truth database sampling


@dataclass
class GTDatabase:
    """Objects cut from training frames: their boxes (in the ego frame of their source
    frame) and the points that were inside, concatenated; object i owns
    ``points[offsets[i]:offsets[i + 1]]``."""

    boxes: Boxes
    points: np.ndarray  # (sum of M_i, C) float32
    offsets: np.ndarray  # (N + 1,) int64
    source: list[str]  # sample token of each object's frame

    def __len__(self) -> int:
        return len(self.boxes)

    def object_points(self, i: int) -> np.ndarray:
        return self.points[self.offsets[i]:self.offsets[i + 1]]


def _inside(points: np.ndarray, boxes: Boxes, margin: float) -> np.ndarray:
    """(P, B) points inside each box grown by ``margin`` metres on every side."""
    if len(boxes) == 0 or len(points) == 0:
        return np.zeros((len(points), len(boxes)), bool)
    return points_in_boxes(points[:, :3], boxes.center, boxes.size + 2 * margin, boxes.yaw)


def build_gt_database(frames, margin: float = 0.1, min_points: int = 5) -> GTDatabase:
    """Cut every labelled box with at least ``min_points`` points inside (box grown by
    ``margin``) out of ``frames`` (an iterable of ``Frame`` with boxes)."""
    boxes, chunks, sizes, source = [], [], [], []
    for frame in frames:
        if frame.boxes is None or len(frame.boxes) == 0:
            continue
        inside = _inside(frame.points, frame.boxes, margin)
        for j in np.flatnonzero(inside.sum(axis=0) >= min_points):
            pts = frame.points[inside[:, j]]
            boxes.append(frame.boxes.subset([j]))
            chunks.append(pts)
            sizes.append(len(pts))
            source.append(frame.sample_token)
    if not boxes:
        cols = 5
        return GTDatabase(Boxes.empty(), np.zeros((0, cols), np.float32), np.zeros(1, np.int64), [])
    merged = _concat_boxes([replace(b, instance_token=None) for b in boxes])
    return GTDatabase(merged, np.concatenate(chunks).astype(np.float32),
                      np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64), source)


def _concat_boxes(parts: list[Boxes]) -> Boxes:
    parts = [p for p in parts if p is not None]
    tokens = None
    if any(p.instance_token is not None for p in parts):
        tokens = [t for p in parts for t in (p.instance_token or [""] * len(p))]
    return Boxes(
        np.concatenate([p.center for p in parts]), np.concatenate([p.size for p in parts]),
        np.concatenate([p.yaw for p in parts]), np.concatenate([p.label for p in parts]),
        np.concatenate([p.velocity for p in parts]), np.concatenate([p.score for p in parts]),
        np.concatenate([p.track_id for p in parts]), np.concatenate([p.num_points for p in parts]), tokens,
    )


def save_gt_database(db: GTDatabase, path: str | os.PathLike) -> None:
    """An ``.npz`` of plain arrays (no pickle), written atomically."""
    buf = io.BytesIO()
    b = db.boxes
    np.savez(buf, center=b.center, size=b.size, yaw=b.yaw, label=b.label, velocity=b.velocity,
             num_points=b.num_points, points=db.points, offsets=db.offsets, source=np.array(db.source, dtype=str))
    atomic_write_bytes(path, buf.getvalue())


def load_gt_database(path: str | os.PathLike) -> GTDatabase:
    try:
        with np.load(path, allow_pickle=False) as z:
            boxes = Boxes(z["center"], z["size"], z["yaw"], z["label"], z["velocity"], num_points=z["num_points"])
            db = GTDatabase(boxes, z["points"], z["offsets"], [str(s) for s in z["source"]])
    except (OSError, KeyError, ValueError) as err:
        raise DataError(f"ground-truth database {path}: not a database written by save_gt_database ({err})") from None
    if len(db.offsets) != len(boxes) + 1 or db.offsets[-1] != len(db.points) or (np.diff(db.offsets) < 0).any():
        raise DataError(f"ground-truth database {path}: offsets do not match its boxes and points")
    return db


def bev_overlap(a: Boxes, b: Boxes) -> np.ndarray:
    """(len(a), len(b)) bool: the BEV rectangles intersect (separating-axis test, exact;
    touching edges count as not overlapping)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), bool)
    ca, cb = box_corners_bev(a.center, a.size, a.yaw), box_corners_bev(b.center, b.size, b.yaw)  # (N, 4, 2)

    def axes(yaw):  # the two edge normals of each rectangle
        c, s = np.cos(yaw), np.sin(yaw)
        return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)  # (N, 2, 2)

    overlap = np.ones((len(a), len(b)), bool)
    for ax_set, first in ((axes(a.yaw), True), (axes(b.yaw), False)):
        for k in range(2):
            ax = ax_set[:, k]  # (N, 2), owned by a (first) or b
            if first:
                pa = np.einsum("ncd,nd->nc", ca, ax)[:, None, :]  # (A, 1, 4)
                pb = np.einsum("mcd,nd->nmc", cb, ax)  # (A, B, 4)
            else:
                pa = np.einsum("ncd,md->nmc", ca, ax)  # (A, B, 4)
                pb = np.einsum("mcd,md->mc", cb, ax)[None]  # (1, B, 4)
            sep = (pa.max(-1) <= pb.min(-1)) | (pb.max(-1) <= pa.min(-1))
            overlap &= ~sep
    return overlap


@dataclass
class GTSampleConfig:
    """Class-balanced quotas for ``gt_paste``: a frame is filled up to ``quota[c]`` boxes of
    class c (SECOND's sample groups); ``DETECTION_CLASSES`` order, 0 pastes none."""

    quota: tuple[int, ...] = field(default_factory=lambda: (0,) * len(DETECTION_CLASSES))
    min_points: int = 5  # objects with fewer points in the database are never pasted

    def __post_init__(self) -> None:
        if len(self.quota) != len(DETECTION_CLASSES) or min(self.quota) < 0:
            raise ConfigError(f"GTSampleConfig.quota: expected {len(DETECTION_CLASSES)} counts >= 0, got {self.quota}")


def gt_paste(points: np.ndarray, boxes: Boxes, db: GTDatabase, config: GTSampleConfig, rng: np.random.Generator,
             sample_token: str = "") -> tuple[np.ndarray, Boxes]:
    """Paste database objects into a frame (points (N, C), its ``boxes``), per class up to its quota.

    For class c, ``max(0, quota[c] - boxes of c already there)`` candidates are drawn without
    replacement from the database objects of that class (other than the frame's own,
    ``sample_token``, and those with fewer than ``min_points`` points); a candidate is
    pasted when its BEV box overlaps no box of the frame and no box pasted before it.
    The frame's points inside the pasted boxes are removed and the objects' points added.
    Pasted boxes come last, with ``track_id`` -1. Returns the new points and boxes.
    """
    sizes = np.diff(db.offsets)
    chosen: list[int] = []
    placed = boxes
    for k in range(len(DETECTION_CLASSES)):
        need = config.quota[k] - int((boxes.label == k).sum())
        if need <= 0:
            continue
        pool = np.flatnonzero((db.boxes.label == k) & (sizes >= config.min_points)
                              & (np.asarray(db.source, dtype=object) != sample_token))
        for i in rng.permutation(pool)[:need]:
            cand = db.boxes.subset([i])
            if not bev_overlap(cand, placed).any():
                chosen.append(int(i))
                placed = _concat_boxes([placed, replace(cand, track_id=np.full(1, -1), instance_token=None)])
    if not chosen:
        return points.copy(), boxes
    pasted = db.boxes.subset(chosen)
    clear = ~_inside(points, pasted, 0.0).any(axis=1)
    extra = [db.object_points(i).astype(points.dtype)[:, :points.shape[1]] for i in chosen]
    pasted_boxes = replace(pasted, track_id=np.full(len(chosen), -1), instance_token=None)
    if boxes.instance_token is not None:
        pasted_boxes = replace(pasted_boxes, instance_token=[f"gt_paste:{i}" for i in chosen])
    return np.concatenate([points[clear], *extra]), _concat_boxes([boxes, pasted_boxes])


def gt_paste_frame(frame: Frame, db: GTDatabase, config: GTSampleConfig, rng: np.random.Generator) -> Frame:
    """``gt_paste`` on a ``Frame`` (unlabelled frames come back unchanged); ``meta['gt_pasted']``
    counts the pasted objects."""
    if frame.boxes is None:
        return frame
    points, boxes = gt_paste(frame.points, frame.boxes, db, config, rng, frame.sample_token)
    return replace(frame, points=points, boxes=boxes, meta={**frame.meta, "gt_pasted": len(boxes) - len(frame.boxes)})
