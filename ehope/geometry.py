"""Rotations, rigid transforms and box geometry in the project's one convention.

Quaternions are (w, x, y, z) as nuScenes and pyquaternion write them. Only yaw rotations
(about +z) are produced by the simulator and the model; ``quaternion_to_yaw`` accepts any
quaternion and returns the heading of its x axis projected on the ground plane, which is
what nuscenes-devkit's ``quaternion_yaw`` computes.
"""
from __future__ import annotations

import numpy as np


def yaw_to_quaternion(yaw) -> np.ndarray:
    """(..., ) yaw in radians → (..., 4) unit quaternion (w, x, y, z) about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    half = 0.5 * yaw
    out = np.zeros(yaw.shape + (4,))
    out[..., 0] = np.cos(half)
    out[..., 3] = np.sin(half)
    return out


def quaternion_to_rotation(q) -> np.ndarray:
    """(..., 4) quaternion (w, x, y, z) → (..., 3, 3) rotation matrix (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quaternion_to_yaw(q) -> np.ndarray:
    """Heading of the rotated x axis in the ground plane (devkit's ``quaternion_yaw``)."""
    r = quaternion_to_rotation(q)
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def make_transform(translation, quaternion=None, yaw=None) -> np.ndarray:
    """4x4 rigid transform from a translation and either a quaternion or a yaw."""
    t = np.eye(4)
    if quaternion is not None:
        t[:3, :3] = quaternion_to_rotation(quaternion)
    elif yaw is not None:
        c, s = np.cos(yaw), np.sin(yaw)
        t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def invert_transform(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def transform_points(t: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return xyz @ t[:3, :3].T + t[:3, 3]


def box_corners_bev(center, size, yaw) -> np.ndarray:
    """(N, 4, 2) ground-plane corners, counter-clockwise from front-left.

    ``size`` is (w, l, h): l runs along the heading, w across it.
    """
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    half_l, half_w = size[:, 1] / 2, size[:, 0] / 2
    local = np.stack(
        [
            np.stack([half_l, half_w], -1),
            np.stack([-half_l, half_w], -1),
            np.stack([-half_l, -half_w], -1),
            np.stack([half_l, -half_w], -1),
        ],
        axis=1,
    )  # (N, 4, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = local[..., 0] * c - local[..., 1] * s + center[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + center[:, None, 1]
    return np.stack([x, y], -1)


def points_in_boxes(xyz: np.ndarray, center, size, yaw) -> np.ndarray:
    """(N_points, N_boxes) bool: which points lie inside which oriented boxes."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size, dtype=np.float64).reshape(-1, 3)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
    d = xyz[:, None, :] - center[None]  # (P, B, 3)
    c, s = np.cos(yaw)[None], np.sin(yaw)[None]
    along = d[..., 0] * c + d[..., 1] * s
    across = -d[..., 0] * s + d[..., 1] * c
    return (
        (np.abs(along) <= size[None, :, 1] / 2)
        & (np.abs(across) <= size[None, :, 0] / 2)
        & (np.abs(d[..., 2]) <= size[None, :, 2] / 2)
    )
