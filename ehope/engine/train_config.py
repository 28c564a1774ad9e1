"""What a training run is made of, each option defined once: the loop (``TrainConfig``), the
data it reads (``TrainData``) and how it is augmented (``TrainAugment``), the model it starts
from (``TrainModel``), and recipes that hold them all in one file
(``ehope/resources/configs/train/*.yaml``).

Every field carries its help text and its check in ``field(metadata=...)``; ``ehope train``
builds its options from these fields (``ehope.commands.options``), and the checks run in
``__post_init__``, before a run builds or writes anything, for library callers too. Error
messages name the field and its option, e.g. ``lr (--lr) must be a finite number > 0``.
A bool that defaults to True is the option ``--no-NAME``; its help text describes that flag.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ehope import devices
from ehope.errors import ConfigError
from ehope.resources import config_path

_DEVICE_TYPES = ("cpu", "cuda", "mps")


def parse_device(device) -> torch.device:
    """``device`` as a ``torch.device`` of a type training supports (syntax only), else ConfigError."""
    return devices.parse_device(device, types=_DEVICE_TYPES)


def check_device(device) -> torch.device:
    """``parse_device`` plus: the device is present in this process (CUDA built and visible, index in range)."""
    return devices.check_device(device, types=_DEVICE_TYPES)


# ---------------------------------------------------------------------------------------
# Field checks: each returns what the value must be, or None when it is fine


def _opt(name: str) -> str:
    """A field with its command-line option, for error messages."""
    return f"{name} (--{name.replace('_', '-')})"


def _real(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def integer(low: int | None = None, optional: bool = False):
    def check(value):
        if optional and value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or (low is not None and value < low):
            return "an integer" if low is None else f"an integer >= {low}"
        return None

    return check


def number(low: float, high: float | None = None, *, low_open: bool = False, high_open: bool = False):
    """A finite number in the interval; the message writes it as ``> 0``, ``>= 0`` or ``in [0, 1)``."""
    def check(value):
        ok = _real(value) and math.isfinite(value) and (value > low if low_open else value >= low)
        if high is not None:
            ok = ok and (value < high if high_open else value <= high)
            return None if ok else f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        return None if ok else f"a finite number {'>' if low_open else '>='} {low:g}"

    return check


def one_of(*choices):
    def check(value):
        return None if value in choices else " or ".join(repr(c) for c in choices)

    return check


def boolean(value):
    return None if isinstance(value, bool) else "true or false"


def numbers(count: int, low: float, low_open: bool = False, ordered: bool = False):
    """A list of ``count`` finite numbers, each ``>= low`` (``> low``), optionally non-decreasing."""
    each = number(low, low_open=low_open)

    def check(value):
        ok = isinstance(value, (list, tuple)) and len(value) == count and all(each(v) is None for v in value)
        ok = ok and (not ordered or all(a <= b for a, b in itertools.pairwise(value)))
        what = f"{'> ' if low_open else '>= '}{low:g}{', non-decreasing' if ordered else ''}"
        return None if ok else f"a list of {count} finite numbers {what}"

    return check


def _label(f: dataclasses.Field, section: str | None) -> str:
    """How an error names a field: ``lr (--lr)``; a recipe-only field as ``section.name``."""
    if not f.metadata.get("cli", True):
        return f"{section}.{f.name}" if section else f.name
    return f"{f.name} ({f.metadata.get('flag') or '--' + f.name.replace('_', '-')})"


def check_fields(obj, section: str | None = None) -> None:
    """Run every field's ``metadata["check"]``; the first failure is a ConfigError naming the option
    (or ``section.field`` for a field that is a recipe key only)."""
    for f in dataclasses.fields(obj):
        check = f.metadata.get("check")
        value = getattr(obj, f.name)
        wanted = check(value) if check is not None else None
        if wanted is not None:
            raise ConfigError(f"{_label(f, section)} must be {wanted}, got {value!r}")


def _field(default, help: str, check=None, **meta):
    """A dataclass field with its option's help text and check (see ``ehope.commands.options``)."""
    metadata = {"help": help, **meta}
    if check is not None:
        metadata["check"] = check
    return field(default=default, metadata=metadata)


# ---------------------------------------------------------------------------------------
# The loop


@dataclass
class TrainConfig:
    """Options of one training run (``ehope train --help`` lists them)."""

    out: str = _field("runs/train", "output folder for checkpoints and logs")
    steps: int = _field(2000, "optimizer steps", integer(1))
    batch_size: int = _field(4, "global batch, frames per step over all ranks", integer(1))
    lr: float = _field(2e-3, "peak learning rate", number(0, low_open=True))
    weight_decay: float = _field(0.01, "AdamW weight decay", number(0))
    schedule: str = _field("onecycle", "learning-rate schedule: one-cycle, or linear warm-up and cosine decay",
                           one_of("onecycle", "cosine"), choices=("onecycle", "cosine"))
    warmup_frac: float = _field(0.1, "share of steps warming up the learning rate", number(0, 1, high_open=True))
    grad_clip: float = _field(10.0, "max gradient norm, 0 = off", number(0))
    router_warmup: float = _field(0.3, "share of steps with soft routing while the router's beta anneals (Eq. 1), "
                                       "then straight-through hard", number(0, 1))
    clip_length: int = _field(1, "frames per clip of one scene; > 1 trains the Titans memory through each clip "
                                 "(reset per clip); --batch-size must be a multiple", integer(1))
    clip_stride: int = _field(5, "frames between consecutive frames of a clip (5 = 0.5 s at the 10 Hz keyframe rate)",
                              integer(1))
    seed: int = _field(0, "random seed", integer())
    device: str = _field("cpu", "torch device, e.g. cpu or cuda")
    amp: bool = _field(True, "disable mixed precision on CUDA (it is never used on CPU)")
    num_workers: int = _field(0, "data worker processes reading and augmenting batches ahead of the step (0: in the training process); resume stays exact either way", integer(0))
    shuffle: bool = _field(True, "read the frames in order instead of a seeded shuffle per epoch")
    threads: int | None = _field(None, "torch CPU threads (default: torch's choice)", integer(1, optional=True))
    log_every: int = _field(10, "steps between log lines", integer(1))
    checkpoint_every: int = _field(200, "steps between resumable checkpoints", integer(1))
    stop_after: int | None = _field(None, "stop resumably after this many steps (the schedule still spans --steps)",
                                    integer(1, optional=True))
    progress: bool = _field(True, "no progress bar")
    tensorboard: bool = _field(True, "no TensorBoard scalars (written when the tensorboard package is installed)")

    # Fields that must match for a resume to continue the same run exactly.
    resume_keys = ("steps", "batch_size", "lr", "weight_decay", "schedule", "warmup_frac", "grad_clip", "seed",
                   "shuffle", "router_warmup", "clip_length", "clip_stride")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.batch_size % self.clip_length:
            raise ConfigError(f"{_opt('batch_size')} {self.batch_size} is not a multiple of "
                              f"{_opt('clip_length')} {self.clip_length}")
        parse_device(self.device)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------------------
# The data and the model a run starts from


@dataclass
class TrainData:
    """The split a run trains on (a nuScenes-schema dataroot, e.g. from ``ehope simulate``)."""

    dataroot: str = field(metadata={"help": "nuScenes-schema dataroot, e.g. from 'ehope simulate'"})
    version: str = _field("v1.0-ehope", "dataset version folder")
    split: str = _field("synth_train", "split to train on")
    sweeps: int = _field(1, "LiDAR sweeps stacked per frame (time-lag column)", integer(1))
    max_frames: int | None = _field(None, "use only the first N >= 1 frames of the split (smoke runs)",
                                    integer(1, optional=True))
    augment: bool = _field(False, "shorthand for --augment-preset flip (random left/right flip and yaw rotation "
                                  "within ±22.5°, the augmentation of the shipped ehope_tiny)")

    def __post_init__(self) -> None:
        check_fields(self)


# ---------------------------------------------------------------------------------------
# Augmentation and ground-truth sampling

# Per-class fill-up counts of ground-truth sampling: mmdetection3d's nuScenes recipe
# (db_sampler sample_groups), a frame holding fewer boxes of a class gets pasted ones up to this.
GT_QUOTA = {"car": 2, "truck": 3, "bus": 4, "trailer": 6, "construction_vehicle": 7, "pedestrian": 2,
            "motorcycle": 6, "bicycle": 6, "traffic_cone": 2, "barrier": 2}

# The strengths every preset starts from: all off.
_AUGMENT_OFF = {
    "flip_x": False, "flip_y": False, "rotation": 0.0, "scale": (1.0, 1.0),
    "intensity_gain": 0.0, "intensity_gamma": 0.0, "point_dropout": 0.0, "ring_dropout": 0.0, "ring_beams": 32,
    "tilt": 0.0, "height": 0.0, "translation": (0.0, 0.0, 0.0),
    "gt_quota": GT_QUOTA, "gt_min_points": 5, "gt_snap_to_ground": True,
}
# ``--augment-preset``: the strengths each preset sets (the rest stay off).
AUGMENT_PRESETS: dict[str, dict] = {
    "none": {},
    # The global augmentation of the shipped ehope_tiny (stages 2 and 3).
    "flip": {"flip_y": True, "rotation": math.pi / 8},
    # CenterPoint's nuScenes globals (both flips, ±45° yaw, ×0.95–1.05), plus the transfer
    # augmentations against the simulator's sensor (docs/detector.md, "What the model assumes
    # of its input"): gain 0.5×–2×, gamma, up to half the points, a quarter of the beams, 2° of
    # mount pitch and roll, ±0.2 m of mount height, a 0.2 m global shift.
    "v2": {"flip_x": True, "flip_y": True, "rotation": math.pi / 4, "scale": (0.95, 1.05),
           "intensity_gain": 0.7, "intensity_gamma": 0.3, "point_dropout": 0.5, "ring_dropout": 0.25,
           "tilt": 0.035, "height": 0.2, "translation": (0.2, 0.2, 0.1)},
}


def _strength(help: str, check, **meta):
    """A recipe-only field of ``TrainAugment`` (``augment.NAME``); None takes the preset's value."""
    def check_set(value):
        return None if value is None else check(value)

    return field(default=None, metadata={"help": help, "check": check_set, "cli": False, **meta})


def quota(value):
    from ehope.structures import CLASS_INDEX

    ok = isinstance(value, dict) and all(k in CLASS_INDEX for k in value) and all(integer(0)(v) is None
                                                                                  for v in value.values())
    return None if ok else f"a mapping of class names ({', '.join(CLASS_INDEX)}) to integers >= 0"


@dataclass
class TrainAugment:
    """Augmentation and ground-truth sampling of a run: ``--augment-preset``, ``--gt-database``
    and a recipe's ``augment:`` section.

    ``preset`` gives every strength its value; a strength set in the section (a key below)
    overrides the preset's. The strengths are those of ``ehope.data.dataset.AugmentConfig``
    (global flip, rotation, scale), ``ehope.data.augment.TransferAugmentConfig`` (intensity,
    dropout, mount jitter) and ``GTSampleConfig`` (``gt_*``); ``ehope.engine.train_data``
    builds them. Ground-truth sampling runs when ``gt_database`` is given.
    """

    preset: str = _field("none", "augmentation preset: none; flip (left/right, ±22.5° yaw); v2 (both flips, "
                                 "±45° yaw, scale, and the transfer augmentations: intensity, point and beam dropout, "
                                 "mount tilt and height, shift; docs/training.md); a recipe's augment: section "
                                 "overrides single strengths", one_of(*AUGMENT_PRESETS),
                         choices=tuple(AUGMENT_PRESETS), flag="--augment-preset")
    gt_database: str | None = _field(None, "ground-truth database (.npz written by 'ehope gt-database'): paste its "
                                           "objects into each frame up to the per-class quotas (augment.gt_quota); "
                                           "not with --clip-length > 1")
    flip_x: bool | None = _strength("mirror front/back with probability 0.5", boolean)
    flip_y: bool | None = _strength("mirror left/right with probability 0.5", boolean)
    rotation: float | None = _strength("yaw rotation ~ U(-r, r), radians", number(0, math.pi))
    scale: tuple[float, float] | None = _strength("global scale ~ U(low, high)", numbers(2, 0, low_open=True,
                                                                                         ordered=True))
    intensity_gain: float | None = _strength("intensity gain exp(U(-a, a))", number(0))
    intensity_gamma: float | None = _strength("intensity gamma exp(U(-b, b))", number(0))
    point_dropout: float | None = _strength("a fraction ~ U(0, p) of the points dropped", number(0, 1, high_open=True))
    ring_dropout: float | None = _strength("each beam dropped with this probability", number(0, 1, high_open=True))
    ring_beams: int | None = _strength("beams of the sensor, for ring dropout", integer(1))
    tilt: float | None = _strength("mount pitch and roll ~ U(-t, t), radians", number(0, 0.5))
    height: float | None = _strength("mount height shift ~ U(-h, h), metres", number(0))
    translation: tuple[float, float, float] | None = _strength("global shift, std per axis, metres", numbers(3, 0))
    gt_quota: dict | None = _strength("ground-truth sampling: boxes per class a frame is filled up to",  # noqa: RUF009
                                      quota)  # (the default is None; the preset's mapping is filled in after)
    gt_min_points: int | None = _strength("ground-truth sampling: objects with fewer points are never pasted",
                                          integer(1))
    gt_snap_to_ground: bool | None = _strength("ground-truth sampling: set pasted objects on the frame's own ground",
                                               boolean)

    def __post_init__(self) -> None:
        check_fields(self, "augment")
        values = {**_AUGMENT_OFF, **AUGMENT_PRESETS[self.preset]}
        for name, value in values.items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        self.scale, self.translation = tuple(self.scale), tuple(self.translation)
        # Every class named; a quota given in a recipe counts only the classes it names.
        self.gt_quota = {name: int(self.gt_quota.get(name, 0)) for name in GT_QUOTA}

    def strengths(self) -> dict:
        """Every strength by name (the preset resolved)."""
        return {name: getattr(self, name) for name in _AUGMENT_OFF}

    def record(self, gt_database_sha256: str | None = None):
        """What a checkpoint stores as ``data.augment`` (a resume compares it): False for none, True
        for the ``flip`` preset alone (as checkpoints wrote before the presets), else the
        strengths, with the database's content hash (its path may move) when sampling runs."""
        plain = self.strengths()
        if self.gt_database is None:
            if plain == self._preset_strengths("none"):
                return False
            if plain == self._preset_strengths("flip"):
                return True
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in plain.items()}
        if self.gt_database is None:
            out = {k: v for k, v in out.items() if not k.startswith("gt_")}
        else:
            out["gt_database_sha256"] = gt_database_sha256
        return out

    @staticmethod
    def _preset_strengths(name: str) -> dict:
        return TrainAugment(preset=name).strengths()


@dataclass
class TrainModel:
    """The model a run trains: a model config (its ``memory:`` section included) and optional starting weights."""

    config: str = _field("ehope_tiny", "model config: a YAML path (relative to the current folder) or the name of a "
                                       "shipped config, e.g. ehope_tiny")
    memory: bool = _field(True, "build the model without the Titans episodic memory of its config (ablation e)")
    recall: int | None = _field(None, "memory.recall of the model config for this run: extra agent slots per frame in "
                                      "which the memory reports objects the head no longer sees (ehope.model.recall); "
                                      "default: the config's")
    init: str | None = _field(None, "start from these weights (fine-tuning; fresh optimizer and schedule); tensors "
                                    "whose shapes do not fit, or under --init-exclude, keep their fresh initialisation")
    init_exclude: str = _field("", "comma-separated parameter-name prefixes not taken from --init, "
                                   "e.g. 'interaction.,box_head.'")

    def init_prefixes(self) -> tuple[str, ...]:
        return tuple(p.strip() for p in self.init_exclude.split(",") if p.strip())


# ---------------------------------------------------------------------------------------
# Recipes


@dataclass
class Recipe:
    """A training recipe file: values of ``TrainModel`` (``model:``), ``TrainData`` (``data:``),
    ``TrainConfig`` (``train:``) and ``TrainAugment`` (``augment:``), plus the ``ehope simulate``
    options of the world it trains on (``simulate:``). Sections hold plain values; ``ehope train --recipe`` takes
    them as defaults that explicit options override."""

    path: Path
    about: str = ""
    model: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)
    train: dict = field(default_factory=dict)
    augment: dict = field(default_factory=dict)
    simulate: dict = field(default_factory=dict)

    def simulate_command(self, out: str | Path) -> str:
        """The ``ehope simulate`` command line that generates this recipe's world at ``out``."""
        opts = [f"--{k.replace('_', '-')} {v}" for k, v in self.simulate.items()]
        return " ".join(["ehope simulate", *opts, f"--out {out}"])


_SECTIONS = {"model": TrainModel, "data": TrainData, "train": TrainConfig, "augment": TrainAugment}
_SIMULATE_KEYS = ("suite", "scenes", "frames", "seed", "beams", "azimuth_steps", "range")


def load_recipe(spec: str | Path) -> Recipe:
    """A recipe from a YAML path or a shipped name (``ehope_tiny_detector`` or ``train/ehope_tiny_detector``).

    Unknown sections or keys are a ConfigError naming the file and the key; the values
    themselves are checked when the run's dataclasses are built from them.
    """
    import yaml

    path = Path(spec)
    if not path.is_file():  # a shipped recipe, named with or without its folder
        path = config_path(str(spec) if str(spec).startswith("train/") else f"train/{spec}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise ConfigError(f"recipe {path} is not valid YAML: {' '.join(str(err).split())}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"recipe {path}: expected a mapping of sections")
    unknown = sorted(set(data) - {"about", "simulate", *_SECTIONS})
    if unknown:
        raise ConfigError(f"recipe {path}: unknown section(s) {unknown}; expected some of "
                          f"{sorted(['about', 'simulate', *_SECTIONS])}")
    allowed = {name: {f.name for f in dataclasses.fields(cls)} for name, cls in _SECTIONS.items()}
    allowed["simulate"] = set(_SIMULATE_KEYS)
    for name, keys in allowed.items():
        section = data.get(name) or {}
        if not isinstance(section, dict):
            raise ConfigError(f"recipe {path}: {name} must be a mapping, got {section!r}")
        bad = sorted(set(section) - keys)
        if bad:
            raise ConfigError(f"recipe {path}: unknown key(s) {name}.{bad[0]} …; expected some of {sorted(keys)}")
    return Recipe(path=path, about=str(data.get("about") or ""),
                  **{name: dict(data.get(name) or {}) for name in ("model", "data", "train", "augment", "simulate")})
