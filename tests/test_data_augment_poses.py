"""Review: augmented clips must keep the ego poses consistent with the augmented points.

The episodic memory (ClipDataset → model._apply_memory) stores agent positions in the
global frame through ``frame.ego_to_global`` and reads them back in a later frame's ego
frame. If augmentation moves points and boxes but leaves the poses as they were, a static
object seems to move between the frames of one clip.
"""
import numpy as np

from ehope.data import AugmentConfig, ClipDataset, FrameDataset
from ehope.geometry import invert_transform, make_transform, transform_points
from ehope.structures import Boxes, Frame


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
