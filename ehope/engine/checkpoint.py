"""Checkpoints: model weights as safetensors plus a small JSON, and the training state for resume.

A checkpoint named ``NAME`` is two files side by side:

- ``NAME.safetensors`` — the model's ``state_dict`` (tensors only; safe to load from anyone).
- ``NAME.json`` — what the weights are: the model config (a plain dict), step, epoch,
  metrics, the torch / ehope versions that wrote it, and the SHA-256 of the weights file,
  so a JSON that belongs to other weights is caught instead of silently trusted.

A run's rolling checkpoint (``OUT/last``) is also resumable: ``save_training_state`` adds a
*snapshot* of step N, ``NAME.step-0000000N.{safetensors,json,state.safetensors}`` (the weights
hard-linked, not copied, where the file system allows). The ``.state.safetensors`` file holds
optimizer, scheduler, grad scaler, RNG states of python / numpy / torch and the data position:
its tensors as safetensors, everything else as JSON in the safetensors header (no pickle, so
a state file from anyone can be read without running code). It is written last and records
the step and the SHA-256 of the weights it belongs to: a snapshot is complete exactly when
its state file is there and agrees with its weights and JSON. Older snapshots are removed
only after the new one is complete, so a kill at any moment of a save leaves the previous
complete snapshot; ``resumable`` picks the newest complete one and ``remove_stale_temporaries``
clears what a kill -9 left half written.

Every file is written atomically (temporary file + rename, ``ehope.io``); the weights are
written before the JSON, so a crash between the two leaves a JSON whose hash does not
match rather than a JSON pointing at half a file. Every failure to read is a
``CheckpointError`` that names the file and, for a model that does not fit, the first
mismatching tensor.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import random
import re
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ehope import __version__
from ehope.errors import CheckpointError
from ehope.io import atomic_write_bytes, atomic_write_json

WEIGHTS_SUFFIX = ".safetensors"
STATE_SUFFIX = ".state.safetensors"
LEGACY_STATE_SUFFIX = ".state.pt"  # the pickled training state of older versions: refused, never loaded
STATE_FORMAT = "ehope-training-state-1"
_SNAPSHOT = re.compile(r"^(?P<name>.+)\.step-(?P<step>\d{8,})$")


def checkpoint_paths(path: str | Path) -> tuple[Path, Path, Path]:
    """(weights, json, training state) for a checkpoint given by any of its files or its stem."""
    path = Path(path)
    name = path.name
    for suffix in (STATE_SUFFIX, LEGACY_STATE_SUFFIX, WEIGHTS_SUFFIX, ".json"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    stem = path.with_name(name)
    return (
        stem.with_name(name + WEIGHTS_SUFFIX),
        stem.with_name(name + ".json"),
        stem.with_name(name + STATE_SUFFIX),
    )


@dataclass
class CheckpointMeta:
    """The JSON beside the weights."""

    config: dict = field(default_factory=dict)  # the model config as a plain dict
    step: int = 0
    epoch: int = 0
    metrics: dict = field(default_factory=dict)
    model_class: str = ""
    torch_version: str = torch.__version__
    ehope_version: str = ""
    created: str = ""
    weights_sha256: str = ""
    extra: dict = field(default_factory=dict)  # e.g. the train config, the command line

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: Path | None = None) -> "CheckpointMeta":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CheckpointError(f"checkpoint metadata {source}: unknown keys {unknown}")
        return cls(**d)


def _ehope_version() -> str:

    return __version__


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def config_to_dict(config) -> dict:
    """A model config (dataclass, possibly nested) as JSON-ready data."""
    if config is None:
        return {}
    if dataclasses.is_dataclass(config):
        config = dataclasses.asdict(config)
    if not isinstance(config, dict):
        raise TypeError(f"config must be a dataclass or dict, not {type(config).__name__}")
    return json.loads(json.dumps(config, default=_json_default))


def _json_default(obj):
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot store {type(obj).__name__} in a checkpoint's JSON")


def config_from_dict(cls, data: dict, where: str = "config"):
    """Rebuild a (nested) config dataclass from ``config_to_dict`` output.

    Unknown keys are an error (a checkpoint from a different code version should say so,
    not be half-loaded); missing keys take the dataclass defaults.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise CheckpointError(f"{where}: keys {unknown} are not fields of {cls.__name__}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value, hint = data[f.name], hints.get(f.name)
        kwargs[f.name] = _coerce(hint, value, f"{where}.{f.name}")
    return cls(**kwargs)


def _coerce(hint, value, where):
    if value is None:
        return None
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return config_from_dict(hint, value, where)
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, where)
            except (TypeError, CheckpointError):
                continue
        return value
    if origin is tuple and isinstance(value, list):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where) for v in value)
        if args and len(args) == len(value):
            return tuple(_coerce(a, v, where) for a, v in zip(args, value))
        return tuple(value)
    if origin is list and isinstance(value, list) and args:
        return [_coerce(args[0], v, where) for v in value]
    return value


# ---------------------------------------------------------------------------------------
# Weights


def save_weights(
    path: str | Path,
    model: nn.Module | dict[str, torch.Tensor],
    config=None,
    step: int = 0,
    epoch: int = 0,
    metrics: dict | None = None,
    extra: dict | None = None,
) -> Path:
    """Write ``NAME.safetensors`` and ``NAME.json``; returns the weights path."""
    from safetensors.torch import save as st_save

    weights_path, json_path, _ = checkpoint_paths(path)
    model_class = ""
    if isinstance(model, nn.Module):
        model_class = f"{type(model).__module__}.{type(model).__qualname__}"
        state = model.state_dict()
    else:
        state = model
    # safetensors refuses tensors that share storage; independent contiguous CPU copies
    # are what a checkpoint should hold anyway.
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in state.items()}
    data = st_save(tensors, metadata={"format": "pt"})
    meta = CheckpointMeta(
        config=config_to_dict(config),
        step=int(step),
        epoch=int(epoch),
        metrics=json.loads(json.dumps(metrics or {}, default=_json_default)),
        model_class=model_class,
        ehope_version=_ehope_version(),
        created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        weights_sha256=_sha256(data),
        extra=json.loads(json.dumps(extra or {}, default=_json_default)),
    )
    atomic_write_bytes(weights_path, data)
    atomic_write_json(json_path, meta.to_dict(), indent=2)
    return weights_path


def existing_weights(path: str | Path) -> Path:
    """The weights file of the checkpoint ``path`` names; CheckpointError when there is none."""
    weights_path = checkpoint_paths(path)[0]
    given = Path(path)
    if given.is_dir():
        found = sorted(p.name for p in given.glob(f"*{WEIGHTS_SUFFIX}")
                       if not p.name.endswith(STATE_SUFFIX) and not _SNAPSHOT.match(p.name[: -len(WEIGHTS_SUFFIX)]))
        hint = f"; checkpoints there: {', '.join(found)}" if found else "; it holds no NAME.safetensors"
        raise CheckpointError(f"checkpoint {given} is a folder, not a checkpoint file{hint}")
    if not weights_path.is_file():
        if given.is_file() and given != weights_path:  # e.g. a torch .pt: say what is wrong with it
            raise CheckpointError(f"{given} is not an ehope checkpoint: expected NAME{WEIGHTS_SUFFIX} with NAME.json "
                                  "beside it (as written by 'ehope train')")
        raise CheckpointError(f"checkpoint weights not found: {weights_path}")
    return weights_path


def read_meta(path: str | Path) -> CheckpointMeta:
    """The JSON of a checkpoint (given by any of its files)."""
    _, json_path, _ = checkpoint_paths(path)
    if not json_path.is_file():
        raise CheckpointError(f"checkpoint metadata not found: {json_path}")
    try:
        data = json.loads(json_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"checkpoint metadata {json_path} is not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"checkpoint metadata {json_path} is not a JSON object")
    return CheckpointMeta.from_dict(data, json_path)


def load_state_dict(path: str | Path, verify: bool = True) -> tuple[dict[str, torch.Tensor], CheckpointMeta | None]:
    """Tensors of ``NAME.safetensors`` and its metadata (None when the JSON is absent).

    With ``verify`` the weights' SHA-256 must match the JSON's, when there is a JSON.
    """
    from safetensors.torch import load as st_load

    weights_path, json_path = existing_weights(path), checkpoint_paths(path)[1]
    data = weights_path.read_bytes()
    try:
        tensors = st_load(data)
    except Exception as err:  # safetensors raises its own SafetensorError / OSError variants
        raise CheckpointError(f"checkpoint weights {weights_path} are corrupt or not safetensors: {err}") from None
    meta = read_meta(weights_path) if json_path.is_file() else None
    if verify and meta is not None and meta.weights_sha256 and meta.weights_sha256 != _sha256(data):
        raise CheckpointError(
            f"checkpoint {weights_path} does not match its metadata {json_path} (SHA-256 differs): "
            "the two files come from different saves"
        )
    return tensors, meta


def check_compatible(model: nn.Module, tensors: dict[str, torch.Tensor], source: Path) -> None:
    """Raise a CheckpointError naming the first tensor that is missing, extra or mis-shaped."""
    expected = model.state_dict()
    for name, ref in expected.items():
        if name not in tensors:
            raise CheckpointError(f"checkpoint {source} lacks tensor '{name}' (shape {tuple(ref.shape)}) that the model has")
        got = tensors[name]
        if tuple(got.shape) != tuple(ref.shape):
            raise CheckpointError(
                f"checkpoint {source}: tensor '{name}' has shape {tuple(got.shape)}, "
                f"the model expects {tuple(ref.shape)} (was it trained with another config?)"
            )
    extra = [k for k in tensors if k not in expected]
    if extra:
        raise CheckpointError(f"checkpoint {source} has tensor '{extra[0]}' that the model does not have ({len(extra)} extra)")


def load_weights(path: str | Path, model: nn.Module, strict: bool = True,
                 ignore_prefixes: tuple[str, ...] = (), fresh_prefixes: tuple[str, ...] = ()) -> CheckpointMeta | None:
    """Load ``NAME.safetensors`` into ``model`` (in place) and return its metadata.

    ``ignore_prefixes``: checkpoint tensors to leave out on purpose (e.g. ``router.`` when
    weights trained with LID routing are evaluated with static routing). ``fresh_prefixes``:
    model tensors the checkpoint may lack, which then keep their initialisation (e.g. the
    memory's recall turned on for weights trained without it).
    """
    weights_path, _, _ = checkpoint_paths(path)
    tensors, meta = load_state_dict(weights_path)
    if ignore_prefixes:
        tensors = {k: v for k, v in tensors.items() if not k.startswith(tuple(ignore_prefixes))}
    if fresh_prefixes:
        own = model.state_dict()
        tensors = {**{k: v for k, v in own.items() if k.startswith(tuple(fresh_prefixes)) and k not in tensors},
                   **tensors}
    if strict:
        check_compatible(model, tensors, weights_path)
    try:
        model.load_state_dict(tensors, strict=strict)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {weights_path} does not fit the model: {err}") from None
    return meta


# ---------------------------------------------------------------------------------------
# Training state (resume)


def capture_rng(model: nn.Module | None = None) -> dict:
    """The python, numpy and torch (CPU and CUDA) random states, and the model's own generators.

    Modules may hold a ``torch.Generator`` (e.g. random routing draws from one seeded by
    the config); those states are saved by module name so a resume continues their streams.
    """
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    if model is not None:
        state["modules"] = {key: g.get_state() for key, g in _module_generators(model)}
    return state


def _module_generators(model: nn.Module):
    for name, module in model.named_modules():
        for attr, value in vars(module).items():
            if isinstance(value, torch.Generator):
                yield f"{name}:{attr}", value


def restore_rng(state: dict, model: nn.Module | None = None) -> None:
    if model is not None and "modules" in state:
        generators = dict(_module_generators(model))
        for key, value in state["modules"].items():
            if key in generators:
                generators[key].set_state(value)
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@dataclass
class TrainingState:
    """Everything beyond the weights that an exact resume needs."""

    step: int
    epoch: int
    batch_in_epoch: int  # batches of ``epoch`` already consumed (by this rank)
    optimizer: dict
    scheduler: dict | None
    scaler: dict | None
    rng: dict  # capture_rng() of rank 0 (per-rank states in ``rank_rng``)
    rank_rng: list[dict] | None = None
    world_size: int = 1
    train_config: dict = field(default_factory=dict)


# --- the state file: tensors as safetensors, the rest as tagged JSON in its header ----------
# JSON has no tuples, non-string keys, arrays or non-finite floats; they are written as
# one-key objects with these tags, and ``_decode`` accepts nothing else (no classes, no code).
_TAGS = ("__tensor__", "__ndarray__", "__tuple__", "__items__", "__float__")
_NDARRAY_DTYPES = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                   "float16", "float32", "float64")


def _encode(obj, tensors: dict, where: str):
    if isinstance(obj, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = obj.detach().to("cpu").contiguous().clone()
        return {"__tensor__": key}
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _NDARRAY_DTYPES:
            raise TypeError(f"training state {where}: cannot store a numpy {obj.dtype} array")
        return {"__ndarray__": [obj.dtype.name, list(obj.shape), obj.ravel().tolist()]}
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in obj):
            return {k: _encode(v, tensors, f"{where}.{k}") for k, v in obj.items()}
        return {"__items__": [[_encode(k, tensors, where), _encode(v, tensors, f"{where}.{k}")] for k, v in obj.items()]}
    raise TypeError(f"training state {where}: cannot store a {type(obj).__name__}")


def _decode(obj, tensors: dict, source: Path):
    if isinstance(obj, list):
        return [_decode(v, tensors, source) for v in obj]
    if not isinstance(obj, dict):
        return obj
    tag = next((t for t in _TAGS if t in obj), None)
    if tag is None:
        return {k: _decode(v, tensors, source) for k, v in obj.items()}
    value = obj[tag]
    try:
        if len(obj) != 1:
            raise ValueError(f"{tag} with other keys")
        if tag == "__tensor__":
            return tensors[value]
        if tag == "__ndarray__":
            dtype, shape, data = value
            if dtype not in _NDARRAY_DTYPES:
                raise ValueError(f"array dtype {dtype!r}")
            return np.asarray(data, dtype=dtype).reshape([int(n) for n in shape])
        if tag == "__float__":
            if value not in ("nan", "inf", "-inf"):
                raise ValueError(f"float {value!r}")
            return float(value)
        if tag == "__tuple__":
            return tuple(_decode(v, tensors, source) for v in value)
        return {_hashable(_decode(k, tensors, source)): _decode(v, tensors, source) for k, v in value}
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"training state {source} is corrupt: bad {tag} entry ({err})") from None


def _hashable(key):
    if isinstance(key, (list, dict)):
        raise TypeError(f"a {type(key).__name__} as a key")
    return key


def _state_bytes(state: TrainingState, weights_sha256: str) -> bytes:
    from safetensors.torch import save as st_save

    tensors: dict[str, torch.Tensor] = {}
    body = _encode(dataclasses.asdict(state), tensors, "state")
    header = {"format": STATE_FORMAT, "step": str(int(state.step)), "weights_sha256": weights_sha256,
              "state": json.dumps(body, allow_nan=False)}
    return st_save(tensors, metadata=header)


def _read_state_file(state_path: Path) -> tuple[TrainingState, dict]:
    """The training state and header of a ``.state.safetensors`` file; CheckpointError naming it otherwise."""
    from safetensors.torch import load as st_load

    try:
        data = state_path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"cannot read training state {state_path}: {err}") from None
    try:
        n = int.from_bytes(data[:8], "little")
        if len(data) < 8 or n > len(data) - 8:
            raise ValueError("header longer than the file")
        header = json.loads(data[8:8 + n]).get("__metadata__") or {}
        if header.get("format") != STATE_FORMAT:
            raise ValueError(f"format {header.get('format')!r}, expected {STATE_FORMAT!r}")
        tensors = st_load(data)
        body = json.loads(header["state"])
    except Exception as err:  # noqa: BLE001 - safetensors / JSON errors of many kinds mean the same to the user
        raise CheckpointError(f"training state {state_path} is corrupt: {err}") from None
    try:
        data = _decode(body, tensors, state_path)
    except RecursionError:
        raise CheckpointError(f"training state {state_path} is corrupt: nested too deeply") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"training state {state_path} is corrupt: not an object")
    names = {f.name for f in dataclasses.fields(TrainingState)}
    missing = sorted(n for n in ("step", "epoch", "batch_in_epoch", "optimizer", "rng") if n not in data)
    if missing:
        raise CheckpointError(f"training state {state_path} lacks {missing}")
    for key in ("step", "epoch", "batch_in_epoch"):
        if not isinstance(data[key], int) or isinstance(data[key], bool) or data[key] < 0:
            raise CheckpointError(f"training state {state_path}: {key} must be an integer >= 0, got {data[key]!r}")
    return TrainingState(**{k: v for k, v in data.items() if k in names}), header


# --- snapshots: the resumable steps of a rolling checkpoint ---------------------------------


def snapshot_stem(path: str | Path, step: int) -> Path:
    """``OUT/NAME.step-0000000N``: the stem of checkpoint ``path``'s snapshot of ``step``."""
    weights = checkpoint_paths(path)[0]
    name = weights.name[: -len(WEIGHTS_SUFFIX)]
    match = _SNAPSHOT.match(name)
    name = match["name"] if match else name
    return weights.with_name(f"{name}.step-{int(step):08d}")


def _snapshots(path: str | Path) -> list[tuple[int, Path]]:
    """(step, stem) of every snapshot file set of checkpoint ``path``, newest first."""
    stem = snapshot_stem(path, 0)
    name = stem.name[: -len(".step-00000000")]
    found = {}
    if stem.parent.is_dir():
        for p in stem.parent.iterdir():
            base = p.name
            for suffix in (STATE_SUFFIX, WEIGHTS_SUFFIX, ".json"):
                if base.endswith(suffix):
                    base = base[: -len(suffix)]
                    break
            match = _SNAPSHOT.match(base)
            if match and match["name"] == name:
                found[int(match["step"])] = p.with_name(base)
    return sorted(found.items(), reverse=True)


def _snapshot_problem(stem: Path) -> str | None:
    """Why snapshot ``stem`` cannot be resumed (None: it is complete)."""
    weights_path, json_path, state_path = checkpoint_paths(stem)
    for p in (weights_path, json_path, state_path):
        if not p.is_file():
            return f"{p.name} is missing (the save of that step did not finish)"
    try:
        state, header = _read_state_file(state_path)
        meta = read_meta(json_path)
        sha = _sha256(weights_path.read_bytes())
    except (CheckpointError, OSError) as err:
        return str(err)
    if meta.step != state.step:
        return (f"it is torn: its weights are from step {meta.step}, its training state ({state_path.name}) "
                f"from step {state.step}")
    if header.get("weights_sha256") != sha or meta.weights_sha256 not in ("", sha):
        return f"it is torn: its training state ({state_path.name}) belongs to other weights (SHA-256 differs)"
    return None


def resumable(path: str | Path) -> Path:
    """The weights path of the newest complete snapshot of checkpoint ``path``.

    ``path`` is a run's checkpoint (``OUT/last.safetensors``, any of its files or its stem) or
    one snapshot of it; CheckpointError, naming the file and the reason, when none can be
    resumed (a torn one, a pickled state of an older version, no training state at all).
    """
    weights = checkpoint_paths(path)[0]
    if _SNAPSHOT.match(weights.name[: -len(WEIGHTS_SUFFIX)]):
        problem = _snapshot_problem(weights.with_name(weights.name[: -len(WEIGHTS_SUFFIX)]))
        if problem:
            raise CheckpointError(f"checkpoint {weights} cannot be resumed: {problem}")
        return weights
    problems = []
    for _, stem in _snapshots(path):
        problem = _snapshot_problem(stem)
        if problem is None:
            return checkpoint_paths(stem)[0]
        problems.append(f"{stem.name}: {problem}")
    if problems:
        raise CheckpointError(f"checkpoint {weights} has no complete snapshot to resume: " + "; ".join(problems))
    legacy = weights.with_name(weights.name[: -len(WEIGHTS_SUFFIX)] + LEGACY_STATE_SUFFIX)
    if legacy.is_file():
        raise CheckpointError(
            f"training state {legacy} is a pickle written by an older ehope; it is not loaded (unpickling can run "
            f"code): start from its weights with --init {weights} instead")
    raise CheckpointError(f"training state of {weights} not found: no {weights.name[: -len(WEIGHTS_SUFFIX)]}"
                          f".step-N{STATE_SUFFIX} beside it (was the run saved with a resumable checkpoint?)")


def checkpoint_files(path: str | Path) -> list[Path]:
    """The files of checkpoint ``path`` that exist: its weights and JSON, every snapshot's files, a
    pickled state of an older version, and temporaries of a killed save."""
    weights = checkpoint_paths(path)[0]
    name = snapshot_stem(path, 0).name[: -len(".step-00000000")]
    files = [p for p in checkpoint_paths(path)[:2] if p.is_file()]
    files += [p for _, stem in _snapshots(path) for p in checkpoint_paths(stem) if p.is_file()]
    legacy = weights.with_name(name + LEGACY_STATE_SUFFIX)
    if legacy.is_file():
        files.append(legacy)
    if weights.parent.is_dir():
        files += [p for p in weights.parent.iterdir() if p.name.startswith(f".{name}.") and p.name.endswith(".tmp")]
    return files


def has_training_state(path: str | Path) -> bool:
    """Whether checkpoint ``path`` has any snapshot (complete or not) or an older version's state file."""
    name = snapshot_stem(path, 0).name[: -len(".step-00000000")]
    return bool(_snapshots(path)) or checkpoint_paths(path)[0].with_name(name + LEGACY_STATE_SUFFIX).is_file()


def _link_or_copy(src: Path, dst: Path, data: bytes) -> None:
    """``dst`` as a hard link to ``src`` (``data`` is its content; written instead where links fail)."""
    tmp = dst.with_name(f".{dst.name}.link.tmp")
    try:
        if tmp.exists():
            tmp.unlink()
        os.link(src, tmp)
        os.replace(tmp, dst)
    except OSError:
        if tmp.exists():
            tmp.unlink()
        atomic_write_bytes(dst, data)


def save_training_state(path: str | Path, state: TrainingState) -> Path:
    """Make checkpoint ``path`` resumable at ``state.step``; returns the snapshot's state path.

    ``save_weights(path, ..., step=state.step)`` must have written the weights and JSON
    first. The snapshot's weights, JSON and state are written in that order, then the other
    snapshots of ``path`` are removed (see the module docstring).
    """
    weights_path, json_path, _ = checkpoint_paths(path)
    try:
        weights, meta_bytes = weights_path.read_bytes(), json_path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"cannot snapshot checkpoint {weights_path}: {err} (save_weights first)") from None
    meta = read_meta(json_path)
    sha = _sha256(weights)
    if meta.step != state.step or meta.weights_sha256 != sha:
        raise CheckpointError(f"checkpoint {weights_path} holds step {meta.step}, not the training state's step "
                              f"{state.step} (save_weights of the same step first)")
    snap = snapshot_stem(path, state.step)
    snap_weights, snap_json, snap_state = checkpoint_paths(snap)
    _link_or_copy(weights_path, snap_weights, weights)
    atomic_write_bytes(snap_json, meta_bytes)
    atomic_write_bytes(snap_state, _state_bytes(state, sha))
    for _, stem in _snapshots(path):
        if stem != snap:
            for p in checkpoint_paths(stem):
                if p.exists():
                    p.unlink()
    return snap_state


def remove_stale_temporaries(path: str | Path) -> list[Path]:
    """Delete the half-written temporaries (``.NAME*.tmp``) a killed save of checkpoint ``path`` left."""
    removed = [p for p in checkpoint_files(path) if p.name.endswith(".tmp") and p.is_file()]
    for p in removed:
        p.unlink()
    return removed


def load_training_state(path: str | Path) -> TrainingState:
    """The training state of checkpoint ``path``'s newest complete snapshot (``resumable``)."""
    return _read_state_file(checkpoint_paths(resumable(path))[2])[0]
