"""Transfer augmentations and ground-truth database sampling (ehope.data.augment)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehope.data.augment import (
    GTSampleConfig,
    TransferAugmentConfig,
    bev_overlap,
    build_gt_database,
    drop_points,
    drop_rings,
    gt_paste,
    gt_paste_frame,
    load_gt_database,
    rigid_jitter,
    ring_index,
    save_gt_database,
    scale_intensity,
    tilt_matrix,
    transfer_augment,
)
from ehope.errors import ConfigError, DataError
from ehope.geometry import points_in_boxes
from ehope.structures import DETECTION_CLASSES, Boxes, Frame


def _frame(seed: int = 0, n_boxes: int = 4, token: str = "f0") -> Frame:
    """Boxes on a grid (no overlaps) with points inside each and clutter around."""
    rng = np.random.default_rng(seed)
    cells = rng.permutation(36)[:n_boxes]  # a 6 x 6 grid of 7 m cells, jittered: no two boxes overlap
    centres = np.array([[5.0 + 7 * (k % 6), -17.5 + 7 * (k // 6), 0.8] for k in cells]).reshape(-1, 3)
    centres[:, :2] += rng.uniform(-1, 1, (n_boxes, 2))
    labels = rng.integers(0, len(DETECTION_CLASSES), n_boxes)
    sizes = np.tile([1.8, 4.0, 1.6], (n_boxes, 1))
    yaws = rng.uniform(-np.pi, np.pi, n_boxes)
    boxes = Boxes(centres, sizes, yaws, labels, velocity=rng.normal(0, 2, (n_boxes, 2)))
    parts = []
    for c, s, y in zip(centres, sizes, yaws):
        local = rng.uniform(-0.45, 0.45, (200, 3)) * s[[1, 0, 2]]
        cy, sy = np.cos(y), np.sin(y)
        xy = local[:, :2] @ np.array([[cy, sy], [-sy, cy]]) + c[:2]
        parts.append(np.concatenate([xy, local[:, 2:] + c[2]], 1))
    clutter = np.concatenate([rng.uniform(-40, 40, (3000, 2)), rng.uniform(-0.2, 0.2, (3000, 1))], 1)
    xyz = np.concatenate(parts + [clutter])
    pts = np.concatenate([xyz, rng.uniform(0, 255, (len(xyz), 1)), np.zeros((len(xyz), 1))], 1).astype(np.float32)
    lidar = np.eye(4)
    lidar[2, 3] = 1.84
    return Frame(points=pts, timestamp=0, ego_to_global=np.eye(4), lidar_to_ego=lidar, sample_token=token, boxes=boxes)


def _inside(frame_or_points, boxes) -> np.ndarray:
    pts = frame_or_points.points if isinstance(frame_or_points, Frame) else frame_or_points
    return points_in_boxes(pts[:, :3], boxes.center, boxes.size, boxes.yaw)


# ---------------------------------------------------------------- single transforms
def test_identity_at_zero_strength():
    frame = _frame()
    rng = np.random.default_rng(0)
    assert transfer_augment(frame, TransferAugmentConfig(), rng) is frame
    assert np.array_equal(scale_intensity(frame.points, 1.0, 1.0, 255.0), frame.points)
    assert np.array_equal(drop_points(frame.points, 0.0, rng), frame.points)
    assert np.array_equal(drop_rings(frame.points, np.zeros(len(frame.points), int), 0.0, rng), frame.points)
    pts, boxes = rigid_jitter(frame.points, frame.boxes, np.eye(4))
    assert np.array_equal(pts, frame.points) and np.allclose(boxes.center, frame.boxes.center)
    empty = GTSampleConfig()
    db = build_gt_database([_frame(1, token="other")])
    p, b = gt_paste(frame.points, frame.boxes, db, empty, rng, "f0")
    assert np.array_equal(p, frame.points) and len(b) == len(frame.boxes)


def test_intensity_gain_gamma_clip_and_leave_geometry():
    pts = np.zeros((5, 5), np.float32)
    pts[:, 3] = [0.0, 63.75, 127.5, 255.0, 300.0]
    out = scale_intensity(pts, 2.0, 1.0, 255.0)
    assert out[:, 3].tolist() == pytest.approx([0.0, 127.5, 255.0, 255.0, 255.0])
    out = scale_intensity(pts, 1.0, 2.0, 255.0)
    assert out[:, 3].tolist() == pytest.approx([0.0, 255 / 16, 255 / 4, 255.0, 255.0], rel=1e-6)
    frame = _frame()
    out = scale_intensity(frame.points, 0.6, 1.4, 255.0)
    assert np.array_equal(out[:, [0, 1, 2, 4]], frame.points[:, [0, 1, 2, 4]])
    assert out[:, 3].min() >= 0 and out[:, 3].max() <= 255
    assert np.all(np.diff(out[np.argsort(frame.points[:, 3]), 3]) >= 0)  # monotone: order of brightness kept


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_point_dropout_fraction_within_a_binomial_bound(fraction):
    n = 20_000
    pts = np.random.default_rng(1).normal(size=(n, 5)).astype(np.float32)
    pts[:, 0] = np.arange(n)  # a row id
    kept = drop_points(pts, fraction, np.random.default_rng(2))
    sigma = np.sqrt(n * fraction * (1 - fraction))
    assert abs((n - len(kept)) - n * fraction) < 5 * sigma
    # A subset of the original rows, in order.
    assert np.array_equal(pts[kept[:, 0].astype(int)], kept) and (np.diff(kept[:, 0]) > 0).all()


def test_ring_index_recovers_beams_and_ring_dropout_drops_whole_rings():
    beams, fov = 32, (-30.67, 10.67)
    elev = np.linspace(fov[0], fov[1], beams)
    lidar = np.eye(4)
    lidar[:3, 3] = [0.9, 0.0, 1.84]
    ring = np.repeat(np.arange(beams), 50)
    az = np.random.default_rng(0).uniform(-np.pi, np.pi, len(ring))
    r = np.random.default_rng(1).uniform(3, 60, len(ring))
    e = np.radians(elev[ring])
    xyz = np.stack([r * np.cos(e) * np.cos(az), r * np.cos(e) * np.sin(az), r * np.sin(e)], 1) + lidar[:3, 3]
    pts = np.concatenate([xyz, np.zeros((len(xyz), 2))], 1).astype(np.float32)
    est = ring_index(pts, lidar, beams, fov)
    assert (est == ring).mean() > 0.99
    kept = drop_rings(pts, est, 0.5, np.random.default_rng(3))
    kept_rings = np.unique(ring_index(kept, lidar, beams, fov))
    # Every ring is either whole or gone.
    for k in range(beams):
        n_kept = int((ring_index(kept, lidar, beams, fov) == k).sum())
        assert n_kept in (0, int((est == k).sum()))
    assert 4 < len(kept_rings) < 28


def test_height_and_translation_keep_points_in_their_boxes():
    frame = _frame()
    before = _inside(frame, frame.boxes)
    m = np.eye(4)
    m[:3, 3] = [1.5, -0.7, 0.25]
    pts, boxes = rigid_jitter(frame.points, frame.boxes, m)
    assert np.array_equal(_inside(pts, boxes), before)
    assert np.allclose(pts[:, :3], frame.points[:, :3] + m[:3, 3], atol=1e-5)
    assert np.allclose(boxes.velocity, frame.boxes.velocity)


def test_tilt_keeps_points_inside_up_to_the_tilt_displacement():
    frame = _frame(3)
    angle = np.radians(2.0)
    m = np.eye(4)
    m[:3, :3] = tilt_matrix(angle, -angle)
    pts, boxes = rigid_jitter(frame.points, frame.boxes, m)
    # A tilt moves a point of a box by at most (half diagonal) x angle relative to the upright box.
    margin = np.linalg.norm(frame.boxes.size, axis=1).max() / 2 * 2 * angle
    core = Boxes(frame.boxes.center, frame.boxes.size - 2 * margin, frame.boxes.yaw, frame.boxes.label)
    core_before = _inside(frame, core)
    assert core_before.sum() > 100
    after = points_in_boxes(pts[:, :3], boxes.center, boxes.size, boxes.yaw)
    assert after[core_before].all()
    assert np.allclose(np.linalg.norm(pts[:, :3], axis=1), np.linalg.norm(frame.points[:, :3], axis=1), atol=1e-3)
    assert np.abs(boxes.yaw - frame.boxes.yaw).max() < 0.01


def test_transfer_augment_is_deterministic_and_keeps_the_ego_pose_consistent():
    frame = _frame(4)
    cfg = TransferAugmentConfig(intensity_gain=0.5, intensity_gamma=0.3, point_dropout=0.3, ring_dropout=0.2,
                                tilt=0.03, height=0.2, translation=(0.5, 0.5, 0.1))
    a = transfer_augment(frame, cfg, np.random.default_rng(7))
    b = transfer_augment(frame, cfg, np.random.default_rng(7))
    c = transfer_augment(frame, cfg, np.random.default_rng(8))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.boxes.center, b.boxes.center)
    assert not np.array_equal(a.points.shape, c.points.shape) or not np.array_equal(a.points, c.points)
    m = a.meta["transfer_augment"]["rigid"]
    # A box's global pose is that of its source moved by M: ego_to_global' = M E M^-1 and centre' = M centre.
    g_before = frame.ego_to_global[:3, :3] @ frame.boxes.center.T
    g_after = (a.ego_to_global @ np.c_[a.boxes.center, np.ones(len(a.boxes))].T)[:3]
    assert np.allclose(g_after, (m @ np.c_[g_before.T, np.ones(len(a.boxes))].T)[:3], atol=1e-9)
    assert len(a.points) < len(frame.points)
    assert a.points.dtype == np.float32


def test_config_bounds_are_one_line_errors():
    with pytest.raises(ConfigError, match="point_dropout"):
        TransferAugmentConfig(point_dropout=1.0)
    with pytest.raises(ConfigError, match="tilt"):
        TransferAugmentConfig(tilt=-0.1)
    with pytest.raises(ConfigError, match="quota"):
        GTSampleConfig(quota=(1, 2))


# ---------------------------------------------------------------- GT database sampling
def test_bev_overlap_hand_cases():
    a = Boxes([[0, 0, 0]], [[2, 4, 1]], [0.0], [0])
    others = Boxes([[3.9, 0, 0], [4.1, 0, 0], [0, 1.9, 0], [0, 2.1, 0], [3.0, 3.0, 0], [2.6, 1.6, 0]],
                   [[2, 4, 1]] * 6, [0.0, 0.0, 0.0, 0.0, np.pi / 4, np.pi / 4], [0] * 6)
    # Separated along x, then y; the rotated box at (3, 3) clears the corner (2, 1), at (2.6, 1.6) it cuts it.
    assert bev_overlap(a, others)[0].tolist() == [True, False, True, False, False, True]
    assert np.array_equal(bev_overlap(others, a)[:, 0], bev_overlap(a, others)[0])


def test_build_database_cuts_points_with_margin_and_round_trips(tmp_path):
    frame = _frame(5)
    db = build_gt_database([frame], margin=0.1, min_points=5)
    assert len(db) == len(frame.boxes) and db.source == ["f0"] * len(db)
    grown = Boxes(frame.boxes.center, frame.boxes.size + 0.2, frame.boxes.yaw, frame.boxes.label)
    inside = _inside(frame, grown)
    for i in range(len(db)):
        assert len(db.object_points(i)) == inside[:, i].sum() >= 200
    save_gt_database(db, tmp_path / "db.npz")
    back = load_gt_database(tmp_path / "db.npz")
    assert np.array_equal(back.points, db.points) and np.array_equal(back.boxes.center, db.boxes.center)
    assert back.source == db.source
    (tmp_path / "bad.npz").write_bytes(b"not a database")
    with pytest.raises(DataError, match="bad.npz"):
        load_gt_database(tmp_path / "bad.npz")


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 6))
def test_pasted_boxes_never_overlap_and_fill_the_quota(seed, quota):
    db = build_gt_database([_frame(s, n_boxes=6, token=f"src{s}") for s in range(6)])
    rng = np.random.default_rng(seed)
    frame = _frame(seed % 7 + 10, n_boxes=int(rng.integers(0, 6)), token="target")
    cfg = GTSampleConfig(quota=(quota,) * len(DETECTION_CLASSES), min_points=5)
    pts, boxes = gt_paste(frame.points, frame.boxes, db, cfg, np.random.default_rng(seed), "target")
    n0 = len(frame.boxes)
    assert np.array_equal(boxes.center[:n0], frame.boxes.center)
    ov = bev_overlap(boxes, boxes)
    np.fill_diagonal(ov, False)
    assert not ov.any()
    for k in range(len(DETECTION_CLASSES)):
        assert (boxes.label == k).sum() <= max(quota, (frame.boxes.label == k).sum())
    assert (boxes.track_id[n0:] == -1).all()
    # The frame's own points inside pasted boxes are gone; each pasted box holds its object's points.
    pasted = boxes.subset(np.arange(n0, len(boxes)))
    if len(pasted):
        kept_frame = ~_inside(frame, pasted).any(axis=1)
        assert len(pts) == kept_frame.sum() + sum(
            len(db.object_points(i)) for i in range(len(db))
            if any(np.array_equal(db.boxes.center[i], c) for c in pasted.center))
        assert (_inside(pts, pasted).sum(axis=0) >= 5).all()


def test_gt_paste_is_deterministic_skips_own_frame_and_counts():
    src = _frame(20, n_boxes=6, token="target")
    db = build_gt_database([src, _frame(21, n_boxes=6, token="other")])
    frame = _frame(22, n_boxes=0, token="target")
    cfg = GTSampleConfig(quota=(3,) * len(DETECTION_CLASSES))
    a = gt_paste_frame(frame, db, cfg, np.random.default_rng(0))
    b = gt_paste_frame(frame, db, cfg, np.random.default_rng(0))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.boxes.center, b.boxes.center)
    assert a.meta["gt_pasted"] == len(a.boxes) > 0
    own = {tuple(c) for c in src.boxes.center}
    assert not any(tuple(c) in own for c in a.boxes.center)  # never its own objects
