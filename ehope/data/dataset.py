"""Torch-side access to frames: a Dataset, a collate function and global augmentation
(the transfer augmentations and ground-truth pasting are ``ehope.data.augment``).

The model consumes point clouds of different sizes, so a batch is a list of (N_i, 5)
tensors rather than one padded tensor; the pillar encoder scatters each on its own grid.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from ehope.data.augment import (
    GTDatabase,
    GTSampleConfig,
    TransferAugmentConfig,
    gt_paste_frame,
    transfer_augment,
)
from ehope.errors import ConfigError
from ehope.structures import Boxes, Frame, wrap_angle


@dataclass
class FrameBatch:
    """A training batch: the frames themselves plus their points as tensors."""

    frames: list[Frame]
    points: list[torch.Tensor]  # (N_i, 5) float32 each, ego frame
    boxes: list[Boxes]  # ground truth per frame (empty Boxes when unlabelled)
    # Frames per clip: consecutive groups of this many frames are one scene in time order
    # (``ClipDataset``); the model runs its episodic memory through each group. 1 = independent frames.
    clip_length: int = 1

    def __len__(self) -> int:
        return len(self.frames)

    def to(self, device) -> FrameBatch:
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
    reflected or rotated, so a point inside a box stays inside it. The ego pose is
    conjugated by the same map (``ego_to_global`` → M·ego_to_global·M⁻¹, still rigid), so
    frames of one clip augmented with one draw live in one consistent, mirrored / rotated /
    scaled world and ego-motion compensation across them (the episodic memory) still holds;
    ``lidar_to_ego`` is left as it was. The transform used is recorded in
    ``meta['augment']`` as a 3x3 matrix on (x, y, z).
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
    m4, m4_inv = np.eye(4), np.eye(4)
    m4[:3, :3], m4_inv[:3, :3] = m, np.linalg.inv(m)
    ego_to_global = m4 @ np.asarray(frame.ego_to_global, np.float64) @ m4_inv
    return replace(frame, points=points, boxes=boxes, ego_to_global=ego_to_global, meta={**frame.meta, "augment": m})


class FrameDataset(torch.utils.data.Dataset):
    """A torch Dataset over any sequence of frames (usually ``NuScenesFrames``).

    Each item runs, in this order, with generators seeded by (seed, epoch, draw key):

    1. ``gt_db`` with ``gt_sample``: ground-truth objects pasted (``gt_paste_frame``), before
       any global transform so that they move with the frame; key (seed, epoch, key, 1);
    2. ``augment``: ``augment_frame`` (flip, rotation, scale), key (seed, epoch, key), the
       draw it has always had, so adding 1 and 3 leaves it unchanged;
    3. ``transfer``: ``transfer_augment`` (intensity, dropout, mount jitter), key
       (seed, epoch, key, 2);
    4. ``transform`` (a callable Frame → Frame), unseeded.

    An epoch is reproducible, and ``set_epoch`` changes every draw.
    """

    def __init__(self, frames: Sequence[Frame], augment: AugmentConfig | None = None, seed: int = 0,
                 transform: Callable[[Frame], Frame] | None = None, transfer: TransferAugmentConfig | None = None,
                 gt_db: GTDatabase | None = None, gt_sample: GTSampleConfig | None = None):
        if (gt_db is None) != (gt_sample is None):
            raise ConfigError("FrameDataset: ground-truth sampling needs both gt_db and gt_sample")
        self.frames = frames
        self.augment = augment
        self.seed = seed
        self.transform = transform
        self.transfer = transfer
        self.gt_db, self.gt_sample = gt_db, gt_sample
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw (call once per epoch, as with DistributedSampler)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        return self.get(i)

    def get(self, i: int, draw: int | None = None) -> Frame:
        """Frame ``i``; ``draw`` picks the augmentation draw (default ``i``; a clip shares one)."""
        frame = self.frames[i]
        key = i if draw is None else draw
        if self.gt_db is not None:
            frame = gt_paste_frame(frame, self.gt_db, self.gt_sample, np.random.default_rng((self.seed, self.epoch, key, 1)))
        if self.augment is not None:
            frame = augment_frame(frame, self.augment, np.random.default_rng((self.seed, self.epoch, key)))
        if self.transfer is not None:
            frame = transfer_augment(frame, self.transfer, np.random.default_rng((self.seed, self.epoch, key, 2)))
        if self.transform is not None:
            frame = self.transform(frame)
        return frame


class ClipDataset(torch.utils.data.Dataset):
    """Clips of ``length`` frames of one scene, ``stride`` frames apart, in time order.

    Item ``c`` is a list of frames; :func:`collate_clips` flattens a list of clips into one
    ``FrameBatch`` with ``clip_length = length``. This is how the episodic memory gets a
    training signal (paper §3.4): the model resets its memory at every clip start and runs
    it through the clip, so the losses of later frames reach the memory's parameters
    through what earlier frames wrote. One augmentation draw per clip (a clip is one
    drive, seen in one mirror, through one jittered mount), keyed by the clip's first frame.
    Ground-truth pasting is refused: a pasted object sits at a fixed ego-relative position,
    so over a clip it would ride along with the ego, unlike anything in the world.

    ``groups``: the dataset indices of each scene in time order (e.g. from
    :func:`scene_groups`). Clips start at every frame that leaves room for the clip
    (overlapping clips; the sampler shuffles them).
    """

    def __init__(self, frames: FrameDataset, groups: Sequence[Sequence[int]], length: int, stride: int = 1):
        if length < 1 or stride < 1:
            raise ValueError(f"clip length and stride must be >= 1, got {length}, {stride}")
        if getattr(frames, "gt_db", None) is not None:
            raise ConfigError("clips (clip_length > 1) cannot use ground-truth sampling: pasted objects would move "
                              "with the ego; train clips without --gt-database")
        self.frames, self.length, self.stride = frames, length, stride
        span = (length - 1) * stride
        self.clips = [[int(g[s + j * stride]) for j in range(length)]
                      for g in groups for s in range(len(g) - span)]

    def set_epoch(self, epoch: int) -> None:
        if hasattr(self.frames, "set_epoch"):
            self.frames.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.clips)

    def __getitem__(self, c: int) -> list[Frame]:
        idx = self.clips[c]
        get = getattr(self.frames, "get", None)
        if get is None:
            return [self.frames[i] for i in idx]
        return [get(i, draw=idx[0]) for i in idx]


def scene_groups(frames) -> list[list[int]]:
    """Indices of ``frames`` (a ``NuScenesFrames`` or anything with ``ref(i)``) per scene, in time order."""
    groups: dict[str, list[tuple[int, int]]] = {}
    for i in range(len(frames)):
        ref = frames.ref(i)
        groups.setdefault(ref.scene_token, []).append((ref.timestamp, i))
    return [[i for _, i in sorted(g)] for g in groups.values()]


def collate_clips(clips: list[list[Frame]]) -> FrameBatch:
    """Collate for ``ClipDataset``: clips flattened in order, ``clip_length`` recorded."""
    lengths = {len(c) for c in clips}
    if len(lengths) != 1:
        raise ValueError(f"clips of one batch must have one length, got {sorted(lengths)}")
    batch = collate_frames([f for clip in clips for f in clip])
    return replace(batch, clip_length=lengths.pop())
