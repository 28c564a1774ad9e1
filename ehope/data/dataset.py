"""Torch-side access to frames: a Dataset, a collate function and global augmentation.

The model consumes point clouds of different sizes, so a batch is a list of (N_i, 5)
tensors rather than one padded tensor; the pillar encoder scatters each on its own grid.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from ehope.structures import Boxes, Frame, wrap_angle


@dataclass
class FrameBatch:
    """A training batch: the frames themselves plus their points as tensors."""

    frames: list[Frame]
    points: list[torch.Tensor]  # (N_i, 5) float32 each, ego frame
    boxes: list[Boxes]  # ground truth per frame (empty Boxes when unlabelled)

    def __len__(self) -> int:
        return len(self.frames)

    def to(self, device) -> "FrameBatch":
        return replace(self, points=[p.to(device) for p in self.points])


def collate_frames(frames: list[Frame]) -> FrameBatch:
    """``DataLoader`` collate: keep frames, turn points into tensors, keep boxes as numpy."""
    return FrameBatch(
        frames=list(frames),
        points=[torch.from_numpy(np.ascontiguousarray(f.points, dtype=np.float32)) for f in frames],
        boxes=[f.boxes if f.boxes is not None else Boxes.empty() for f in frames],
    )


@dataclass
class AugmentConfig:
    """Global augmentations, all off by default. Applied identically to points and boxes."""

    flip_y: bool = False  # mirror left/right (y → −y) with probability 0.5
    flip_x: bool = False  # mirror front/back (x → −x) with probability 0.5
    rotation: float = 0.0  # uniform yaw rotation in [−rotation, rotation] radians
    scale: tuple[float, float] = (1.0, 1.0)  # uniform global scale range


def augment_frame(frame: Frame, config: AugmentConfig, rng: np.random.Generator) -> Frame:
    """The frame under a random global flip / rotation / scale about the ego origin.

    Boxes follow the points: centres and velocities are transformed, sizes scaled, yaws
    reflected or rotated, so a point inside a box stays inside it. Poses are left as they
    were (an augmented frame is a training sample, not a place in the world); the transform
    used is recorded in ``meta['augment']`` as a 3x3 matrix on (x, y, z).
    """
    m = np.eye(3)
    if config.flip_y and rng.random() < 0.5:
        m = np.diag([1.0, -1.0, 1.0]) @ m
    if config.flip_x and rng.random() < 0.5:
        m = np.diag([-1.0, 1.0, 1.0]) @ m
    angle = rng.uniform(-config.rotation, config.rotation) if config.rotation > 0 else 0.0
    c, s = np.cos(angle), np.sin(angle)
    m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ m
    lo, hi = config.scale
    k = rng.uniform(lo, hi) if hi > lo else lo
    m = k * m
    if np.allclose(m, np.eye(3)):
        return frame

    points = frame.points.copy()
    points[:, :3] = (points[:, :3].astype(np.float64) @ m.T).astype(np.float32)
    boxes = frame.boxes
    if boxes is not None and len(boxes):
        # Heading of the transformed unit vector along each box's length.
        heading = np.stack([np.cos(boxes.yaw), np.sin(boxes.yaw), np.zeros(len(boxes))], 1) @ m.T
        vel = np.concatenate([boxes.velocity, np.zeros((len(boxes), 1))], 1) @ m.T
        boxes = replace(
            boxes, center=boxes.center @ m.T, size=boxes.size * k,
            yaw=wrap_angle(np.arctan2(heading[:, 1], heading[:, 0])), velocity=vel[:, :2],
        )
    return replace(frame, points=points, boxes=boxes, meta={**frame.meta, "augment": m})


class FrameDataset(torch.utils.data.Dataset):
    """A torch Dataset over any sequence of frames (usually ``NuScenesFrames``).

    ``transform`` (a callable Frame → Frame) runs after loading; ``augment`` with a seed
    applies ``augment_frame`` with a per-item generator, so an epoch is reproducible.
    """

    def __init__(self, frames: Sequence[Frame], augment: AugmentConfig | None = None, seed: int = 0,
                 transform: Callable[[Frame], Frame] | None = None):
        self.frames = frames
        self.augment = augment
        self.seed = seed
        self.transform = transform
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw (call once per epoch, as with DistributedSampler)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        frame = self.frames[i]
        if self.augment is not None:
            frame = augment_frame(frame, self.augment, np.random.default_rng((self.seed, self.epoch, i)))
        if self.transform is not None:
            frame = self.transform(frame)
        return frame
