"""The box convention, held against nuscenes-devkit's own Box and quaternion utilities."""
import numpy as np
from hypothesis import given, settings, strategies as st
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from ehope.geometry import (
    box_corners_bev, invert_transform, make_transform, points_in_boxes, quaternion_to_rotation,
    quaternion_to_yaw, transform_points, yaw_to_quaternion,
)
from ehope.structures import Boxes

angles = st.floats(-np.pi + 1e-6, np.pi - 1e-6)


@given(angles)
def test_yaw_quaternion_matches_pyquaternion(yaw):
    q = yaw_to_quaternion(yaw)
    ref = Quaternion(axis=[0, 0, 1], angle=yaw)
    assert np.allclose(quaternion_to_rotation(q), ref.rotation_matrix, atol=1e-12)
    assert np.isclose(quaternion_to_yaw(q), quaternion_yaw(ref), atol=1e-9)


@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1))
def test_arbitrary_quaternion_yaw_matches_devkit(v):
    ref = Quaternion(np.asarray(v) / np.linalg.norm(v))
    if np.linalg.norm(ref.rotate([1.0, 0.0, 0.0])[:2]) < 0.1:
        return  # x axis nearly vertical: the heading is undefined
    assert np.isclose(np.cos(quaternion_to_yaw(ref.elements)), np.cos(quaternion_yaw(ref)), atol=1e-9)
    assert np.isclose(np.sin(quaternion_to_yaw(ref.elements)), np.sin(quaternion_yaw(ref)), atol=1e-9)


@settings(max_examples=50)
@given(angles, st.floats(0.3, 5), st.floats(0.5, 12), st.floats(0.5, 4))
def test_bev_corners_match_devkit_box(yaw, w, l, h):
    center = np.array([3.0, -2.0, 1.0])
    box = Box(center, [w, l, h], Quaternion(axis=[0, 0, 1], angle=yaw))
    ref = box.bottom_corners()[:2].T  # (4, 2): devkit's bottom corners
    ours = box_corners_bev(center, [w, l, h], yaw)[0]
    # Same set of corners (order conventions differ).
    d = np.linalg.norm(ref[:, None] - ours[None], axis=-1)
    assert np.allclose(d.min(axis=1), 0, atol=1e-9)
    # l runs along the heading as in the devkit: the front face's midpoint is l/2 ahead.
    front = ours[[0, 3]].mean(0)
    assert np.allclose(front, center[:2] + l / 2 * np.array([np.cos(yaw), np.sin(yaw)]), atol=1e-9)


def test_points_in_boxes_matches_devkit():
    from nuscenes.utils.geometry_utils import points_in_box

    rng = np.random.default_rng(0)
    pts = rng.uniform(-4, 4, (20000, 3))
    center, size, yaw = np.array([1.0, 0.5, 0.2]), np.array([2.0, 4.5, 1.6]), 0.7
    box = Box(center, size, Quaternion(axis=[0, 0, 1], angle=yaw))
    ours = points_in_boxes(pts, center, size, yaw)[:, 0]
    assert ours.sum() > 20
    assert np.array_equal(ours, points_in_box(box, pts.T))


def test_transforms_roundtrip_and_boxes_transformed():
    t = make_transform([10.0, -3.0, 1.0], yaw=0.4)
    pts = np.random.default_rng(1).normal(size=(10, 3))
    assert np.allclose(transform_points(invert_transform(t), transform_points(t, pts)), pts)
    boxes = Boxes([[1.0, 0, 0]], [[2, 4, 1.5]], [0.1], [0], velocity=[[1.0, 0.0]])
    moved = boxes.transformed(t)
    assert np.allclose(moved.center[0], transform_points(t, boxes.center)[0])
    assert np.isclose(moved.yaw[0], 0.5)
    assert np.allclose(moved.velocity[0], [np.cos(0.4), np.sin(0.4)])
