"""One dataclass tree configures the whole detector; ``load_config`` reads it from YAML.

Keys are lower case and mirror the field names below one to one. An unknown key, a value
of the wrong type or an inconsistent setting raises ``ConfigError`` naming the file and
the dotted key, so a typo never silently falls back to a default.

Routes are indexed 0 (shallow), 1 (medium), 2 (deep) everywhere (paper §3.1-3.2).
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field

from ehope.errors import ConfigError
from ehope.resources import config_path, shipped_configs
from ehope.structures import DETECTION_CLASSES, NUSCENES_MEAN_SIZE

NUM_ROUTES = 3
# Upper bounds of the sizes a config may ask for. A config (or a checkpoint's JSON) is input:
# a channel count of 10^9 or a memory horizon of 10^12 frames must be a one-line ConfigError,
# not an allocation that takes the machine down. They are far above any useful model.
MAX_WIDTH = 8192  # channels / token widths / hidden sizes
MAX_COUNT = 65536  # agents, objects, detections, tokens per frame, memory horizon (frames)
MAX_BLOCKS = 64  # conv blocks per backbone stage
MAX_STRIDE = 16  # per backbone stage
MAX_HEADS = 256
MAX_GRID_CELLS = 4096 * 4096  # pillars of the BEV grid (nx * ny)
MAX_LID_BUDGET = 1_000_000  # rows of the LID monitor's neighbour search
MAX_ANCHORS = 1 << 24  # anchors of an anchor head (head cells x classes x rotations)
MAX_ROTATIONS = 8  # anchor yaws per class and cell
MAX_SIZE_M = 100.0  # an anchor's width, length or height, metres
INTERACTION_KINDS = ("ghn", "transformer", "euclidean", "pairwise", "none")
ROUTING_MODES = ("lid", "static_deep", "random")
# ``EHopeConfig.detector`` -> the config section only that detector reads (None: none).
# ``ehope.model.build.build_detector`` builds each; a baseline (every detector but "ehope")
# runs the deep backbone alone: static routing, no interaction, no memory.
DETECTOR_SECTIONS: dict[str, str | None] = {"ehope": None, "pointpillars": "anchors", "sparsedrive": "sparse"}
DETECTORS = tuple(DETECTOR_SECTIONS)


@dataclass
class PillarConfig:
    """Pillar grid and the PFN layer (PointPillars)."""

    # x_min, y_min, z_min, x_max, y_max, z_max in the ego frame (origin: rear axle on the ground), metres;
    # z from -3 to 5 m is CenterPoint's -5..3 m about a LiDAR mounted 1.84 m up.
    point_range: list[float] = field(default_factory=lambda: [-51.2, -51.2, -3.0, 51.2, 51.2, 5.0])
    pillar_size: list[float] = field(default_factory=lambda: [0.8, 0.8])  # x, y metres
    channels: int = 32  # PFN output width = BEV input channels
    # nuScenes writes intensity in 0..255; scale it to ~0..1 before the PFN.
    intensity_scale: float = 1.0 / 255.0

    @property
    def grid_size(self) -> tuple[int, int]:
        """(nx, ny) number of pillars along x and y."""
        x0, y0, _, x1, y1, _ = self.point_range
        return (round((x1 - x0) / self.pillar_size[0]), round((y1 - y0) / self.pillar_size[1]))

    def validate(self, where: str) -> None:
        if len(self.point_range) != 6:
            raise ConfigError(f"{where}.point_range: expected 6 numbers, got {len(self.point_range)}")
        if len(self.pillar_size) != 2 or min(self.pillar_size) <= 0:
            raise ConfigError(f"{where}.pillar_size: expected two positive numbers, got {self.pillar_size}")
        x0, y0, z0, x1, y1, z1 = self.point_range
        if not (x1 > x0 and y1 > y0 and z1 > z0):
            raise ConfigError(f"{where}.point_range: every max must exceed its min, got {self.point_range}")
        for axis, (lo, hi, size) in enumerate([(x0, x1, self.pillar_size[0]), (y0, y1, self.pillar_size[1])]):
            n = (hi - lo) / size
            if abs(n - round(n)) > 1e-6:
                raise ConfigError(f"{where}.pillar_size[{axis}]={size} does not divide the range {hi - lo}")
        _positive(self.channels, f"{where}.channels", MAX_WIDTH)
        nx, ny = self.grid_size
        if nx * ny > MAX_GRID_CELLS:
            raise ConfigError(f"{where}: the pillar grid {nx}x{ny} has more than {MAX_GRID_CELLS:,} cells "
                              "(ehope.model.config.MAX_GRID_CELLS)")


@dataclass
class BackboneConfig:
    """2-D BEV CNN: stages of (strided conv + blocks), blocks per stage chosen by route."""

    channels: list[int] = field(default_factory=lambda: [32, 64, 128])
    strides: list[int] = field(default_factory=lambda: [2, 2, 2])  # each stage's downsampling
    # blocks[route][stage]: 3x3 conv blocks after the strided conv. Deeper routes must use at
    # least as many blocks in every stage: their extra blocks follow the shared ones.
    blocks: list[list[int]] = field(default_factory=lambda: [[1, 1, 1], [2, 3, 3], [3, 5, 5]])
    neck_channels: int = 32  # each stage is resampled to out_stride with this many channels
    out_stride: int = 2  # head resolution relative to the pillar grid
    groups: int = 8  # GroupNorm groups (GroupNorm: batch-size-1 CPU training, no SyncBN in DDP)

    def validate(self, where: str) -> None:
        n = len(self.channels)
        if n == 0 or len(self.strides) != n:
            raise ConfigError(f"{where}: channels and strides need the same (non-zero) length")
        for i, (c, st) in enumerate(zip(self.channels, self.strides)):
            _positive(c, f"{where}.channels[{i}]", MAX_WIDTH)
            _positive(st, f"{where}.strides[{i}]", MAX_STRIDE)
        _positive(self.neck_channels, f"{where}.neck_channels", MAX_WIDTH)
        _positive(self.out_stride, f"{where}.out_stride", MAX_STRIDE ** n)
        _positive(self.groups, f"{where}.groups", MAX_WIDTH)
        if len(self.blocks) != NUM_ROUTES or any(len(b) != n for b in self.blocks):
            raise ConfigError(f"{where}.blocks: expected {NUM_ROUTES} routes x {n} stages, got {self.blocks}")
        for s in range(n):
            counts = [self.blocks[r][s] for r in range(NUM_ROUTES)]
            if min(counts) < 0 or max(counts) > MAX_BLOCKS or counts != sorted(counts):
                raise ConfigError(f"{where}.blocks: stage {s} block counts must be >= 0 and non-decreasing "
                                  f"from shallow to deep, got {counts}")
        _positive(self.groups, f"{where}.groups")
        _positive(self.out_stride, f"{where}.out_stride")
        for c in self.channels + [self.neck_channels]:
            _positive(c, f"{where}.channels")
            if c % self.groups:
                raise ConfigError(f"{where}.groups={self.groups} must divide every channel count, not {c}")
        cumulative = 1
        for s, stride in enumerate(self.strides):
            _positive(stride, f"{where}.strides[{s}]")
            cumulative *= stride
            if cumulative % self.out_stride and self.out_stride % cumulative:
                raise ConfigError(f"{where}.out_stride={self.out_stride} must be a multiple or divisor of "
                                  f"every stage's cumulative stride ({cumulative})")


@dataclass
class HeadConfig:
    """CenterPoint-style centre head and its training targets."""

    channels: int = 32  # shared 3x3 conv width
    num_classes: int = len(DETECTION_CLASSES)
    min_radius: int = 2  # Gaussian radius floor in head cells (CenterPoint)
    gaussian_overlap: float = 0.1  # CenterNet radius from this min IoU
    max_objects: int = 256  # per frame; extra ground truth boxes are dropped from regression
    velocity: bool = True  # regress (vx, vy); meaningful with stacked sweeps (time-lag column)

    def validate(self, where: str) -> None:
        _positive(self.channels, f"{where}.channels", MAX_WIDTH)
        if self.num_classes != len(DETECTION_CLASSES):
            raise ConfigError(f"{where}.num_classes must be {len(DETECTION_CLASSES)} (the nuScenes classes)")
        _positive(self.min_radius, f"{where}.min_radius", MAX_WIDTH)
        if not 0 < self.gaussian_overlap < 1:
            raise ConfigError(f"{where}.gaussian_overlap must lie in (0, 1), got {self.gaussian_overlap}")
        _positive(self.max_objects, f"{where}.max_objects", MAX_COUNT)


@dataclass
class AgentConfig:
    """Top-L heatmap peaks become agents for the interaction module (paper §3.2)."""

    num_agents: int = 128  # L
    dim: int = 64  # agent token width C (input and output of the interaction module)
    min_score: float = 0.0  # peaks below this heatmap score are masked out
    match_radius: float = 1.5  # metres: an agent this close to a ground-truth centre learns that box
    hidden: int = 128  # box-head MLP width

    def validate(self, where: str) -> None:
        _positive(self.num_agents, f"{where}.num_agents", MAX_COUNT)
        _positive(self.dim, f"{where}.dim", MAX_WIDTH)
        _positive(self.hidden, f"{where}.hidden", MAX_WIDTH)
        if not 0 <= self.min_score < 1:
            raise ConfigError(f"{where}.min_score must lie in [0, 1), got {self.min_score}")
        if self.match_radius <= 0:
            raise ConfigError(f"{where}.match_radius must be > 0")


@dataclass
class InteractionConfig:
    """Which module refines the agents; ``options`` go to ``make_interaction`` as keywords."""

    kind: str = "ghn"
    options: dict = field(default_factory=dict)

    def validate(self, where: str) -> None:
        if self.kind not in INTERACTION_KINDS:
            raise ConfigError(f"{where}.kind must be one of {INTERACTION_KINDS}, got {self.kind!r}")


@dataclass
class RoutingConfig:
    """How a frame's route is chosen (Eq. 1), and the soft warm-up of training."""

    mode: str = "lid"  # lid | static_deep | random
    # Keyword arguments for ehope.lid.LIDConfig and ehope.lid.LIDRouter (owned by LID).
    monitor: dict = field(default_factory=dict)
    router: dict = field(default_factory=dict)
    seed: int = 0  # random routing draws from a generator seeded with this

    def validate(self, where: str) -> None:
        if self.mode not in ROUTING_MODES:
            raise ConfigError(f"{where}.mode must be one of {ROUTING_MODES}, got {self.mode!r}")
        # The LID package's own configs, typed and bounded here so that a checkpoint's JSON with
        # e.g. string centres is refused by name (their constructors would iterate the string).
        from ehope.lid.monitor import LIDConfig
        from ehope.lid.router import RouterConfig

        for name, cls in (("monitor", LIDConfig), ("router", RouterConfig)):
            try:
                built = _build(cls, getattr(self, name), f"{where}.{name}")
            except ConfigError as err:
                raise ConfigError(str(err).replace("\n", " ")) from None
            if name == "monitor":
                _positive(built.point_budget, f"{where}.monitor.point_budget", MAX_LID_BUDGET)
                _positive(built.embedding_budget, f"{where}.monitor.embedding_budget", MAX_LID_BUDGET)
                _positive(built.rp_dim, f"{where}.monitor.rp_dim", MAX_WIDTH)


@dataclass
class DecodeConfig:
    """From agent boxes to detections: score threshold and per-class circle NMS."""

    score_threshold: float = 0.1
    # Centre-distance NMS radius per class, metres, in DETECTION_CLASSES order; 0 disables.
    # CenterPoint's nuScenes thresholds (4, 12, 10, 1, 0.85, 0.175) are compared with the
    # *squared* distance; these are their square roots. Taken as distances, they would suppress
    # true detections in adjacent lanes and parked rows.
    nms_radius: list[float] = field(default_factory=lambda: [2.0, 3.46, 3.16, 3.16, 3.46, 0.42, 0.92, 0.92, 0.42, 1.0])
    max_detections: int = 200
    # Decoded boxes bounded by class statistics (``ehope.model.decode.bound_boxes``: sizes
    # clamped, absurd boxes and the ego's own body dropped); False keeps the raw head boxes.
    physical_bounds: bool = True
    # Heading from motion (m/s; 0 = off): a box moving at least this fast whose heading points
    # against its velocity is turned by π. Road users move forwards (reversing is slow), so
    # above walking pace the velocity settles the front/back ambiguity that the shape of a
    # sparse box leaves open; the velocity itself comes from the stacked sweeps.
    heading_from_motion: float = 0.0

    def validate(self, where: str) -> None:
        if not 0 <= self.heading_from_motion <= 100:
            raise ConfigError(f"{where}.heading_from_motion must lie in [0, 100] m/s (0 = off), "
                              f"got {self.heading_from_motion!r}")
        if not 0 <= self.score_threshold < 1:
            raise ConfigError(f"{where}.score_threshold must lie in [0, 1)")
        if not isinstance(self.physical_bounds, bool):
            raise ConfigError(f"{where}.physical_bounds must be true or false, got {self.physical_bounds!r}")
        if len(self.nms_radius) != len(DETECTION_CLASSES) or min(self.nms_radius) < 0:
            raise ConfigError(f"{where}.nms_radius: expected {len(DETECTION_CLASSES)} radii >= 0")
        _positive(self.max_detections, f"{where}.max_detections", MAX_COUNT)


@dataclass
class LossConfig:
    """Loss weights (CenterPoint: focal heatmap + masked L1; the box head on agents)."""

    heatmap: float = 1.0
    regression: float = 0.25
    # Per-term weights of the regression code (dx, dy, z, log w, log l, log h, sin, cos, vx, vy).
    code_weights: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2])
    agent_class: float = 1.0
    agent_box: float = 0.25
    # Ground-truth boxes with fewer LiDAR points than this are not targets (as mmdet3d /
    # OpenPCDet filter nuScenes' empty boxes): a detector trained on fully hidden objects
    # learns to report what it cannot see. Boxes with an unknown count (−1) are kept.
    min_points: int = 1

    def validate(self, where: str) -> None:
        if len(self.code_weights) != 10 or min(self.code_weights) < 0:
            raise ConfigError(f"{where}.code_weights: expected 10 weights >= 0")
        for name in ("heatmap", "regression", "agent_class", "agent_box"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{where}.{name} must be >= 0")


@dataclass
class MemoryConfig:
    """Titans episodic memory over the agent tokens (paper §3.4, Eq. 4; ``ehope.model.memory``)."""

    dim: int | None = None  # agent token width C; None: the agents' dim (EHopeConfig.resolved)
    heads: int = 4  # STM attention heads
    horizon: int = 50  # STM ring buffer length T, frames
    tokens_per_frame: int = 64  # cap on tokens stored per frame (highest-scoring first)
    pos_scale: float = 50.0  # metres; positions are divided by this before encoding
    time_scale: float = 5.0  # seconds; longest period of the age encoding
    ltm_key_dim: int = 32  # LTM key/value width
    ltm_hidden: int = 64  # LTM MLP hidden width
    ltm_lr: float = 1.0  # θ: step size of a write (per unit gate)
    ltm_momentum: float = 0.5  # η: how much past surprise keeps flowing
    ltm_decay: float = 0.002  # α: forgetting per write step (per frame)
    gate_ws: float = 5.0  # Eq. 4 initial w_s
    gate_wr: float = 10.0  # Eq. 4 initial w_r
    gate_b: float = -11.0  # Eq. 4 initial b
    dropout: float = 0.0
    # Recall (ehope.model.recall): up to ``recall`` extra agents per frame for objects the memory
    # reported before and the head does not see now (hidden). 0: off, the memory only refines.
    recall: int = 0
    recall_radius: float = 2.0  # metres; a kept object this close to a fresh agent is that agent
    recall_min_score: float = 0.2  # reported score an agent needs to be kept
    recall_decay: float = 0.9  # prior score factor per second of a step
    recall_max_age: float = 8.0  # seconds unseen after which a kept object is forgotten

    def __post_init__(self) -> None:
        if self.dim is not None and self.dim % self.heads:
            raise ConfigError(f"MemoryConfig: dim {self.dim} is not divisible by heads {self.heads}")
        for name in ("dim", "heads", "horizon", "tokens_per_frame", "ltm_key_dim", "ltm_hidden"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"MemoryConfig: {name} must be >= 1, got {value}")
        if not 0.0 <= self.ltm_momentum < 1.0:
            raise ConfigError(f"MemoryConfig: ltm_momentum must be in [0, 1), got {self.ltm_momentum}")
        if not 0.0 <= self.ltm_decay < 1.0:
            raise ConfigError(f"MemoryConfig: ltm_decay must be in [0, 1), got {self.ltm_decay}")
        if self.recall < 0:
            raise ConfigError(f"MemoryConfig: recall must be >= 0, got {self.recall}")
        if not 0.0 <= self.recall_min_score < 1.0:
            raise ConfigError(f"MemoryConfig: recall_min_score must be in [0, 1), got {self.recall_min_score}")
        if not 0.0 < self.recall_decay <= 1.0:
            raise ConfigError(f"MemoryConfig: recall_decay must be in (0, 1], got {self.recall_decay}")

    def validate(self, where: str) -> None:
        try:
            self.__post_init__()  # fields may have been set after construction
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from None
        for name, high in (("dim", MAX_WIDTH), ("heads", MAX_HEADS), ("horizon", MAX_COUNT),
                           ("tokens_per_frame", MAX_COUNT), ("ltm_key_dim", MAX_WIDTH), ("ltm_hidden", MAX_WIDTH)):
            if getattr(self, name) is not None:
                _positive(getattr(self, name), f"{where}.{name}", high)
        for name in ("pos_scale", "time_scale", "recall_radius", "recall_max_age"):
            _positive(getattr(self, name), f"{where}.{name}")
        if self.recall > MAX_COUNT:
            raise ConfigError(f"{where}.recall: must be <= {MAX_COUNT}, got {self.recall}")


@dataclass
class AnchorHeadConfig:
    """The PointPillars baseline's anchor head and its target assignment (Lang et al. 2019;
    the values of OpenPCDet's nuScenes PointPillars config, ``cbgs_pp_multihead``).

    Per-class lists are in ``DETECTION_CLASSES`` order. Every head cell holds one anchor per
    class and rotation, sized by the class mean (``sizes``, w l h) and standing on the ground
    (centre z = h / 2). An anchor whose BEV IoU with a box of its class reaches
    ``matched_threshold`` is positive, one below ``unmatched_threshold`` against every box
    of its class is negative, the rest are ignored; each box's best anchor is positive.
    """

    sizes: list[list[float]] = field(default_factory=lambda: [list(NUSCENES_MEAN_SIZE[c]) for c in DETECTION_CLASSES])
    rotations: list[float] = field(default_factory=lambda: [0.0, math.pi / 2])  # yaw of each anchor, radians
    matched_threshold: list[float] = field(default_factory=lambda: [0.6, 0.55, 0.55, 0.5, 0.5, 0.6, 0.5, 0.5, 0.6, 0.55])
    unmatched_threshold: list[float] = field(default_factory=lambda: [0.45, 0.4, 0.4, 0.35, 0.35, 0.4, 0.3, 0.35, 0.4, 0.4])
    # Direction classifier: 2 bins of the yaw, split at ``dir_offset`` (OpenPCDet: pi/4). Traffic
    # heads near 0, ±pi/2 and pi, so the bin boundaries (pi/4, 5 pi/4) fall between the common headings.
    dir_offset: float = math.pi / 4
    # Loss: sigmoid focal classification (alpha, gamma), smooth-L1 box residuals (beta) with
    # per-code weights (dx, dy, dz, log w, log l, log h, yaw, vx, vy), cross-entropy direction.
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    code_weights: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2])
    cls_weight: float = 1.0
    box_weight: float = 0.25
    dir_weight: float = 0.2
    # Decoding: per class, the ``nms_pre_max`` best-scoring anchors above decode.score_threshold
    # enter rotated BEV NMS at ``nms_iou``; at most ``nms_post_max`` survive per class.
    nms_iou: float = 0.2
    nms_pre_max: int = 1000
    nms_post_max: int = 83

    def validate(self, where: str) -> None:
        k = len(DETECTION_CLASSES)
        if len(self.sizes) != k or any(len(s) != 3 for s in self.sizes):
            raise ConfigError(f"{where}.sizes: expected {k} (w, l, h) triples, one per class in DETECTION_CLASSES order")
        for i, size in enumerate(self.sizes):
            for v in size:
                _positive(v, f"{where}.sizes[{i}]", MAX_SIZE_M)
        if not 1 <= len(self.rotations) <= MAX_ROTATIONS or not all(math.isfinite(r) for r in self.rotations):
            raise ConfigError(f"{where}.rotations: expected 1 to {MAX_ROTATIONS} finite yaws, got {self.rotations}")
        for name in ("matched_threshold", "unmatched_threshold"):
            values = getattr(self, name)
            if len(values) != k or not all(0 < v <= 1 for v in values):
                raise ConfigError(f"{where}.{name}: expected {k} IoUs in (0, 1], got {values}")
        if any(u > m for u, m in zip(self.unmatched_threshold, self.matched_threshold)):
            raise ConfigError(f"{where}.unmatched_threshold must not exceed matched_threshold for any class, got "
                              f"{self.unmatched_threshold} vs {self.matched_threshold}")
        if not math.isfinite(self.dir_offset):
            raise ConfigError(f"{where}.dir_offset must be a finite angle, got {self.dir_offset!r}")
        if not 0 <= self.focal_alpha <= 1:
            raise ConfigError(f"{where}.focal_alpha must lie in [0, 1], got {self.focal_alpha}")
        if not 0 <= self.focal_gamma <= 10:
            raise ConfigError(f"{where}.focal_gamma must lie in [0, 10], got {self.focal_gamma}")
        _positive(self.smooth_l1_beta, f"{where}.smooth_l1_beta")
        if len(self.code_weights) != 9 or not all(0 <= w < math.inf for w in self.code_weights):
            raise ConfigError(f"{where}.code_weights: expected 9 finite weights >= 0, got {self.code_weights}")
        for name in ("cls_weight", "box_weight", "dir_weight"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ConfigError(f"{where}.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if not 0 < self.nms_iou <= 1:
            raise ConfigError(f"{where}.nms_iou must lie in (0, 1], got {self.nms_iou}")
        _positive(self.nms_pre_max, f"{where}.nms_pre_max", MAX_COUNT)
        _positive(self.nms_post_max, f"{where}.nms_post_max", MAX_COUNT)


# The sparse detector's anchor code: box centre, log size, heading as (sin, cos), velocity.
# ``ehope.model.sparsedrive`` regresses it and ``encode_anchors`` writes ground truth in it.
ANCHOR = ("x", "y", "z", "log_w", "log_l", "log_h", "sin", "cos", "vx", "vy")


@dataclass
class SparseDriveConfig:
    """The SparseDrive-style baseline's own settings (``ehope.model.sparsedrive``; Sparse4D v2/v3's
    sparse instances and temporal instance bank). Pillars, backbone (its deep route), head
    (classes, velocity), decode and the loss's ``min_points`` come from the ``EHopeConfig``."""

    num_instances: int = 160  # N instance queries per frame (propagated + fresh); Sparse4D: 900
    num_temporal: int = 64  # k instances the bank carries into the next frame; Sparse4D: 600
    dim: int = 64  # instance feature width
    layers: int = 3  # D decoder layers (the bank joins after the first); Sparse4D: 6
    heads: int = 4  # self-attention heads
    ffn_mult: int = 2  # FFN hidden width = ffn_mult × dim
    learned_points: int = 4  # keypoints predicted from the feature, besides the 9 fixed ones
    learned_extent: float = 1.0  # learned keypoints lie within ± this × half the box (Sparse4D: 1)
    groups: int = 8  # BEV channel groups, each with its own keypoint weights (must divide C_F)
    confidence_decay: float = 0.6  # a banked instance's confidence: max(decay × last, score now)
    id_threshold: float = 0.25  # an instance without an id gets one at this score
    max_interval: float = 2.0  # seconds; a longer gap (or a new scene) starts the bank afresh
    pos_scale: float = 1.0  # anchor embedding reads x, y, z / (half the grid's extent × this)
    vel_scale: float = 10.0  # m/s mapped to 1 in the anchor embedding
    cls_weight: float = 2.0  # focal classification, in the matching cost and the loss
    box_weight: float = 0.25  # weighted L1 on the anchor code, in the matching cost and the loss
    # Per-term weights of the L1 on (x, y, z, log w, log l, log h, sin, cos, vx, vy).
    reg_weights: list[float] = field(default_factory=lambda: [2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    nms: bool = False  # True: the EHopeConfig's per-class circle NMS after decoding (Sparse4D has none)

    def validate(self, where: str = "sparse") -> SparseDriveConfig:
        for name, high in (("num_instances", MAX_COUNT), ("num_temporal", MAX_COUNT), ("dim", MAX_WIDTH),
                           ("layers", MAX_BLOCKS), ("heads", MAX_HEADS), ("ffn_mult", MAX_WIDTH),
                           ("groups", MAX_WIDTH)):
            _positive(getattr(self, name), f"{where}.{name}", high)
        _positive(self.ffn_mult * self.dim, f"{where}.ffn_mult × dim", MAX_WIDTH)
        if isinstance(self.learned_points, bool) or not isinstance(self.learned_points, int) \
                or not 0 <= self.learned_points <= MAX_BLOCKS:
            raise ConfigError(f"{where}.learned_points must be an integer in 0..{MAX_BLOCKS}, "
                              f"got {self.learned_points!r}")
        if self.num_temporal >= self.num_instances:
            raise ConfigError(f"{where}.num_temporal={self.num_temporal} must be below num_instances="
                              f"{self.num_instances} (fresh instances fill the rest)")
        if self.layers < 2:
            raise ConfigError(f"{where}.layers must be >= 2: the bank's instances join after the first layer")
        if self.dim % self.heads:
            raise ConfigError(f"{where}.dim={self.dim} is not divisible by heads={self.heads}")
        for name in ("learned_extent", "max_interval", "pos_scale", "vel_scale"):
            _positive(getattr(self, name), f"{where}.{name}")
        for name in ("confidence_decay", "id_threshold"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{where}.{name} must lie in [0, 1], got {getattr(self, name)!r}")
        for name in ("cls_weight", "box_weight"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ConfigError(f"{where}.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if len(self.reg_weights) != len(ANCHOR) or not all(0 <= w < math.inf for w in self.reg_weights):
            raise ConfigError(f"{where}.reg_weights: expected {len(ANCHOR)} finite weights >= 0, one per {ANCHOR}")
        if not isinstance(self.nms, bool):
            raise ConfigError(f"{where}.nms must be true or false, got {self.nms!r}")
        return self


@dataclass
class EHopeConfig:
    """The whole detector. ``ehope.model.build.build_detector(config)`` builds everything from this.

    ``detector`` picks the model: "ehope" (``EnhancedHOPE``) or a baseline ("pointpillars":
    ``ehope.model.pointpillars.PointPillars``, which reads ``pillars``, ``backbone`` (its deep
    route), ``anchors``, ``decode`` and ``loss.min_points``; "sparsedrive":
    ``ehope.model.sparsedrive.SparseDrive``, which reads the same with ``sparse`` in place of
    ``anchors``, and ``head.num_classes`` / ``head.velocity``). ``memory`` (YAML ``memory:``) is
    the Titans episodic memory; absent or null builds the model without one (ablation (e)).
    """

    name: str = "ehope"
    detector: str = "ehope"
    pillars: PillarConfig = field(default_factory=PillarConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    agents: AgentConfig = field(default_factory=AgentConfig)
    interaction: InteractionConfig = field(default_factory=InteractionConfig)
    routing: RoutingConfig = field(default_factory=RoutingConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    memory: MemoryConfig | None = None
    anchors: AnchorHeadConfig | None = None  # the pointpillars detector's head; None: its defaults
    sparse: SparseDriveConfig | None = None  # the sparsedrive detector's decoder and bank; None: its defaults

    def validate(self, source: str = "config") -> EHopeConfig:
        if self.detector not in DETECTORS:
            raise ConfigError(f"{source}: detector must be one of {DETECTORS}, got {self.detector!r}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if hasattr(value, "validate"):
                value.validate(f"{source}: {f.name}")
        nx, ny = self.pillars.grid_size
        total = math.prod(self.backbone.strides)
        if nx % total or ny % total:
            raise ConfigError(f"{source}: the pillar grid {nx}x{ny} must be divisible by the backbone's "
                              f"total stride {total}")
        if self.backbone.out_stride > total:
            raise ConfigError(f"{source}: backbone.out_stride={self.backbone.out_stride} exceeds the total stride {total}")
        if self.memory is not None and self.memory.dim not in (None, self.agents.dim):
            raise ConfigError(f"{source}: memory.dim={self.memory.dim} must equal agents.dim={self.agents.dim} "
                              "(the memory refines the agent tokens); leave it out to take the agents' dim")
        own = DETECTOR_SECTIONS[self.detector]
        for section in sorted({s for s in DETECTOR_SECTIONS.values() if s is not None and s != own}):
            if getattr(self, section) is not None:
                raise ConfigError(f"{source}: {section}: only the {_reader_of(section)} detector reads this section, "
                                  f"and detector is {self.detector!r}; remove it or set detector")
        if self.detector != "ehope":
            if self.routing.mode != "static_deep":
                raise ConfigError(f"{source}: routing.mode must be static_deep for detector {self.detector!r} "
                                  f"(a baseline runs its deep backbone on every frame), got {self.routing.mode!r}")
            if self.interaction.kind != "none":
                raise ConfigError(f"{source}: interaction.kind must be none for detector {self.detector!r} "
                                  f"(a baseline has no agent interaction), got {self.interaction.kind!r}")
            if self.memory is not None:
                raise ConfigError(f"{source}: memory: detector {self.detector!r} has no episodic memory; "
                                  "remove the section (or set it to null)")
        if self.detector == "pointpillars":
            nx, ny = self.head_grid
            rotations = len(self.anchors.rotations) if self.anchors is not None else len(AnchorHeadConfig().rotations)
            if nx * ny * len(DETECTION_CLASSES) * rotations > MAX_ANCHORS:
                raise ConfigError(f"{source}: anchors: {nx}x{ny} head cells x {len(DETECTION_CLASSES)} classes x "
                                  f"{rotations} rotations are more than {MAX_ANCHORS:,} anchors "
                                  "(ehope.model.config.MAX_ANCHORS); raise backbone.out_stride or the pillar size")
        if self.detector == "sparsedrive":
            groups = (self.sparse or SparseDriveConfig()).groups
            bev = self.backbone.neck_channels * len(self.backbone.channels)
            if bev % groups:
                raise ConfigError(f"{source}: sparse.groups={groups} must divide the BEV map's {bev} channels "
                                  "(backbone.neck_channels x stages)")
        return self

    def resolved(self) -> EHopeConfig:
        """This config with the defaults that depend on other sections filled in (memory.dim =
        agents.dim; a baseline's own section, ``anchors`` or ``sparse``, at its defaults when absent)."""
        config = self
        if config.detector == "pointpillars" and config.anchors is None:
            config = dataclasses.replace(config, anchors=AnchorHeadConfig())
        if config.detector == "sparsedrive" and config.sparse is None:
            config = dataclasses.replace(config, sparse=SparseDriveConfig())
        if config.memory is None or config.memory.dim is not None:
            return config
        return dataclasses.replace(config, memory=dataclasses.replace(config.memory, dim=config.agents.dim))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def head_grid(self) -> tuple[int, int]:
        """(nx, ny) cells of the head's output map."""
        nx, ny = self.pillars.grid_size
        return nx // self.backbone.out_stride, ny // self.backbone.out_stride

    @property
    def head_cell(self) -> tuple[float, float]:
        """Head cell size in metres (x, y)."""
        s = self.backbone.out_stride
        return self.pillars.pillar_size[0] * s, self.pillars.pillar_size[1] * s


def _reader_of(section: str) -> str:
    """The detector that reads ``section`` (a value of ``DETECTOR_SECTIONS``)."""
    return next(name for name, own in DETECTOR_SECTIONS.items() if own == section)


def _positive(value, where: str, high: float | None = None) -> None:
    """``value`` > 0 (and at most ``high``, one of the MAX_* bounds above), else ConfigError naming the key."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{where} must be a positive number, got {value!r}")
    if high is not None and value > high:
        raise ConfigError(f"{where}={value!r} is more than the {high:,} allowed (ehope.model.config MAX_* bounds)")


def _convert(value, hint, where: str):
    """Check/convert one YAML value against a type hint (the few kinds the tree uses)."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        return _build(hint, value, where)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(options) != 1 or len(options) == len(typing.get_args(hint)):
            raise ConfigError(f"{where}: unsupported type {hint}")  # the tree uses only ``X | None``
        return None if value is None else _convert(value, options[0], where)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if hint is dict or origin is dict:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = typing.get_args(hint)
        return [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        items = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(items) != len(value):
            raise ConfigError(f"{where}: expected {len(items)} values, got {len(value)}")
        return tuple(_convert(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, items)))
    raise ConfigError(f"{where}: unsupported type {hint}")


def _build(cls, data: dict, where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(names)}")
    kwargs = {k: _convert(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    return cls(**kwargs)


def config_from_dict(data: dict, source: str = "config") -> EHopeConfig:
    """Build and validate an ``EHopeConfig`` from a plain mapping (e.g. a checkpoint's JSON)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    try:
        config = _build(EHopeConfig, data, "")
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from None
    return config.validate(source)


def stored_config_dict(config: dict, extra: dict) -> dict:
    """A checkpoint's model config as a plain mapping, from its JSON's ``config`` and ``extra``.

    Checkpoints written before the memory was part of the model config keep the memory's
    config in ``extra["memory"]``; it is taken from there when ``config`` has no ``memory`` key.
    """
    data = dict(config)
    if data and "memory" not in data and extra.get("memory") is not None:
        data["memory"] = extra["memory"]
    return data


def load_config(path) -> EHopeConfig:
    """Read an ``EHopeConfig`` from a YAML file, or from a shipped config by name (``ehope_tiny``)."""
    import yaml

    try:
        path = config_path(path)
    except ConfigError:
        raise ConfigError(f"config file not found: {path} (nor a shipped config: {', '.join(shipped_configs())})") from None
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        problem = getattr(err, "problem", None) or " ".join(str(err).split())
        raise ConfigError(f"{path} is not valid YAML{where}: {problem}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not a text (UTF-8) YAML file; is it a checkpoint or other binary?") from None
    return config_from_dict(data or {}, str(path))
