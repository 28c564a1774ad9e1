"""FrameDataset, collate_frames and the global augmentation."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ehope.data import (
    AugmentConfig,
    ClipDataset,
    FrameBatch,
    FrameDataset,
    augment_frame,
    collate_frames,
)
from ehope.data.augment import GTSampleConfig, TransferAugmentConfig, build_gt_database
from ehope.errors import ConfigError
from ehope.geometry import (
    invert_transform,
    make_transform,
    points_in_boxes,
    transform_points,
)
from ehope.structures import Boxes, Frame


def make_frame(seed: int, n_points: int = 400, n_boxes: int = 4) -> Frame:
    rng = np.random.default_rng(seed)
    boxes = Boxes(center=np.c_[rng.uniform(-20, 20, (n_boxes, 2)), rng.uniform(0.5, 1, n_boxes)],
                  size=rng.uniform(1, 5, (n_boxes, 3)), yaw=rng.uniform(-np.pi, np.pi, n_boxes),
                  label=rng.integers(0, 10, n_boxes), velocity=rng.normal(0, 3, (n_boxes, 2)))
    # Half the points inside boxes so that containment is meaningful.
    inside = boxes.center[rng.integers(0, n_boxes, n_points // 2)] + rng.uniform(-0.4, 0.4, (n_points // 2, 3))
    outside = rng.uniform(-30, 30, (n_points - n_points // 2, 3))
    xyz = np.concatenate([inside, outside])
    pts = np.c_[xyz, rng.uniform(0, 1, (n_points, 2))].astype(np.float32)
    return Frame(points=pts, timestamp=seed, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4),
                 sample_token=f"t{seed}", boxes=boxes)


def test_collate_keeps_variable_sizes():
    frames = [make_frame(0, 100), make_frame(1, 37), make_frame(2, 0, 0)]
    frames[2].boxes = None
    batch = collate_frames(frames)
    assert isinstance(batch, FrameBatch) and len(batch) == 3
    assert [tuple(p.shape) for p in batch.points] == [(100, 5), (37, 5), (0, 5)]
    assert all(p.dtype == torch.float32 for p in batch.points)
    assert torch.equal(batch.points[1], torch.from_numpy(frames[1].points))
    assert [len(b) for b in batch.boxes] == [4, 4, 0]
    assert batch.to("cpu").points[0].device.type == "cpu"


def test_dataloader_with_collate():
    ds = FrameDataset([make_frame(i) for i in range(5)])
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate_frames)
    sizes = [len(b) for b in loader]
    assert sizes == [2, 2, 1]


def test_augmentation_off_by_default_and_reproducible():
    frames = [make_frame(i) for i in range(3)]
    assert FrameDataset(frames)[1] is frames[1]
    cfg = AugmentConfig(flip_y=True, rotation=np.pi / 4, scale=(0.95, 1.05))
    a, b = FrameDataset(frames, cfg, seed=3), FrameDataset(frames, cfg, seed=3)
    assert np.array_equal(a[2].points, b[2].points)
    a.set_epoch(1)
    assert not np.array_equal(a[2].points, b[2].points)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.booleans(), st.booleans())
def test_augmentation_keeps_points_inside_their_boxes(seed, flip_x, flip_y):
    frame = make_frame(seed % 7)
    cfg = AugmentConfig(flip_x=flip_x, flip_y=flip_y, rotation=np.pi, scale=(0.9, 1.1))
    out = augment_frame(frame, cfg, np.random.default_rng(seed))
    before = points_in_boxes(frame.points[:, :3], frame.boxes.center, frame.boxes.size, frame.boxes.yaw)
    after = points_in_boxes(out.points[:, :3].astype(np.float64), out.boxes.center, out.boxes.size, out.boxes.yaw)
    # float32 points right on a face may flip; everything else must agree.
    assert (before != after).sum() <= 2
    m = out.meta.get("augment", np.eye(3))
    assert np.allclose(out.boxes.center, frame.boxes.center @ m.T)
    assert np.allclose(np.linalg.norm(out.boxes.velocity, axis=1),
                       np.linalg.norm(frame.boxes.velocity, axis=1) * abs(np.linalg.det(m)) ** (1 / 3))
    assert np.array_equal(out.points[:, 3:], frame.points[:, 3:])  # intensity, time lag untouched


# --- augmentation and ego poses ------------------------------------------------------
def _clip_frames():
    """Three frames of a driving, turning ego that passes one static (parked) car."""
    car_global = np.array([[430.0, 1112.0, 0.8]])
    frames = []
    for k in range(3):
        pose = make_transform([400.0 + 4.0 * k, 1100.0 + 1.5 * k, 0.0], yaw=0.6 + 0.05 * k)
        center = transform_points(invert_transform(pose), car_global)
        boxes = Boxes(center=center, size=[[1.9, 4.6, 1.7]], yaw=[0.3 - 0.6 - 0.05 * k], label=[0])
        pts = np.c_[center + np.random.default_rng(k).uniform(-0.5, 0.5, (50, 3)), np.zeros((50, 2))]
        frames.append(Frame(points=pts.astype(np.float32), timestamp=k * 100_000, ego_to_global=pose,
                            lidar_to_ego=np.eye(4), sample_token=f"s{k}", scene_token="scene", boxes=boxes))
    return frames, car_global


def test_static_object_stays_put_in_an_augmented_clip():
    frames, _ = _clip_frames()
    cfg = AugmentConfig(flip_y=True, rotation=np.pi / 8, scale=(0.9, 1.1))
    for seed in range(6):
        clip = ClipDataset(FrameDataset(frames, cfg, seed=seed), [[0, 1, 2]], length=3)[0]
        m = clip[0].meta.get("augment", np.eye(3))
        assert all(np.array_equal(f.meta.get("augment", np.eye(3)), m) for f in clip)  # one draw per clip
        glob = [transform_points(f.ego_to_global, f.boxes.center)[0] for f in clip]
        # In the augmented world the parked car does not move (it did by metres before).
        for g in glob[1:]:
            np.testing.assert_allclose(g, glob[0], atol=1e-6)
        for f in clip:  # poses stay rigid transforms (the memory uses R^T as the inverse)
            rot = f.ego_to_global[:3, :3]
            np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
            assert np.isclose(np.linalg.det(rot), 1.0)
            # points and boxes still agree with the pose: ego → global → ego is the identity
            back = transform_points(invert_transform(f.ego_to_global), transform_points(f.ego_to_global, f.boxes.center))
            np.testing.assert_allclose(back, f.boxes.center, atol=1e-6)


def test_unaugmented_frames_keep_their_poses():
    frames, _ = _clip_frames()
    out = FrameDataset(frames, AugmentConfig(), seed=0)[1]
    assert out is frames[1]


# --- transfer augmentations and ground-truth pasting in the dataset ----------------------
TRANSFER = TransferAugmentConfig(intensity_gain=0.5, intensity_gamma=0.3, point_dropout=0.3, ring_dropout=0.2,
                                 tilt=0.03, height=0.2, translation=(0.3, 0.3, 0.1))


def _gt_setup():
    frames = [make_frame(i, n_points=2000, n_boxes=3) for i in range(4)]
    db = build_gt_database([make_frame(100 + i, n_points=2000, n_boxes=4) for i in range(4)], min_points=3)
    return frames, db, GTSampleConfig(quota=(3,) * 10, min_points=3, snap_to_ground=False)


def test_new_augmentations_leave_the_global_draw_as_it_was():
    """Pasting and the transfer augmentations draw from generators of their own."""
    frames, db, gt = _gt_setup()
    cfg = AugmentConfig(flip_y=True, rotation=np.pi / 4, scale=(0.95, 1.05))
    plain = FrameDataset(frames, cfg, seed=3)
    full = FrameDataset(frames, cfg, seed=3, transfer=TRANSFER, gt_db=db, gt_sample=gt)
    for ds in (plain, full):
        ds.set_epoch(2)
    for i in range(len(frames)):
        a, b = plain[i], full[i]
        assert np.array_equal(a.meta["augment"], b.meta["augment"])
        assert b.meta["gt_pasted"] > 0 and "rigid" in b.meta["transfer_augment"]
        assert np.array_equal(b.points, full[i].points)  # reproducible
    again = FrameDataset(frames, cfg, seed=3, transfer=TRANSFER, gt_db=db, gt_sample=gt)
    again.set_epoch(3)
    assert not np.array_equal(again[0].points, full[0].points)


def test_pasted_objects_move_with_the_frame():
    """Pasting comes first, so the global and rigid maps carry pasted boxes with their points."""
    frames, db, gt = _gt_setup()
    cfg = AugmentConfig(flip_x=True, flip_y=True, rotation=np.pi, scale=(0.9, 1.1))
    transfer = TransferAugmentConfig(height=0.3, translation=(0.5, 0.5, 0.1))  # rigid, no tilt: containment exact
    pasted_only = FrameDataset(frames, seed=1, gt_db=db, gt_sample=gt)
    full = FrameDataset(frames, cfg, seed=1, transfer=transfer, gt_db=db, gt_sample=gt)
    for i in range(len(frames)):
        p, f = pasted_only[i], full[i]
        assert len(p.boxes) == len(f.boxes) > len(frames[i].boxes)
        before = points_in_boxes(p.points[:, :3], p.boxes.center, p.boxes.size, p.boxes.yaw)
        after = points_in_boxes(f.points[:, :3].astype(np.float64), f.boxes.center, f.boxes.size, f.boxes.yaw)
        assert (before != after).sum() <= 2


def test_a_clip_gets_one_rigid_jitter_and_refuses_pasting():
    frames, _ = _clip_frames()
    for seed in range(4):
        clip = ClipDataset(FrameDataset(frames, AugmentConfig(flip_y=True), seed=seed, transfer=TRANSFER),
                           [[0, 1, 2]], length=3)[0]
        m = clip[0].meta["transfer_augment"]["rigid"]
        assert all(np.array_equal(f.meta["transfer_augment"]["rigid"], m) for f in clip)
        glob = [transform_points(f.ego_to_global, f.boxes.center)[0] for f in clip]
        for g in glob[1:]:  # the parked car stays put in the jittered world
            np.testing.assert_allclose(g, glob[0], atol=1e-6)
    _, db, gt = _gt_setup()
    with pytest.raises(ConfigError, match="ground-truth sampling"):
        ClipDataset(FrameDataset(frames, gt_db=db, gt_sample=gt), [[0, 1, 2]], length=3)
    with pytest.raises(ConfigError, match="both gt_db and gt_sample"):
        FrameDataset(frames, gt_db=db)
