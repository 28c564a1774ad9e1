"""Checkpoints round-trip, and every way of being wrong is a CheckpointError naming the cause."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from ehope.engine.checkpoint import (
    TrainingState,
    capture_rng,
    checkpoint_paths,
    config_from_dict,
    config_to_dict,
    load_training_state,
    load_weights,
    read_meta,
    restore_rng,
    resumable,
    save_training_state,
    save_weights,
)
from ehope.errors import CheckpointError


@dataclass
class Inner:
    width: int = 8
    routes: tuple[int, ...] = (2, 4, 6)


@dataclass
class Outer:
    name: str = "tiny"
    inner: Inner = field(default_factory=Inner)
    scale: float | None = None


def _net(width=8):
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(4, width), nn.BatchNorm1d(width), nn.Linear(width, 2))


def test_roundtrip_weights_and_meta(tmp_path):
    net = _net()
    path = save_weights(tmp_path / "m", net, Outer(), step=7, epoch=2, metrics={"loss": 0.5})
    assert path.name == "m.safetensors" and (tmp_path / "m.json").is_file()
    other = _net()
    with torch.no_grad():
        for p in other.parameters():
            p.zero_()
    meta = load_weights(path, other)
    for k, v in net.state_dict().items():
        assert torch.equal(v, other.state_dict()[k])
    assert (meta.step, meta.epoch, meta.metrics["loss"]) == (7, 2, 0.5)
    assert meta.torch_version == torch.__version__ and meta.ehope_version
    assert config_from_dict(Outer, meta.config) == Outer()
    assert read_meta(tmp_path / "m.json").weights_sha256 == meta.weights_sha256


def test_tied_weights_save(tmp_path):
    net = nn.Linear(3, 3)
    tied = nn.ModuleDict({"a": net, "b": net})
    save_weights(tmp_path / "t", tied)
    load_weights(tmp_path / "t", tied)


def test_missing_file_named(tmp_path):
    with pytest.raises(CheckpointError, match="not found.*nothing.safetensors"):
        load_weights(tmp_path / "nothing.safetensors", _net())


def test_corrupt_file_named(tmp_path):
    path = save_weights(tmp_path / "c", _net())
    path.write_bytes(path.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="c.safetensors"):
        load_weights(path, _net())


def test_foreign_json_detected(tmp_path):
    a = save_weights(tmp_path / "a", _net())
    torch.manual_seed(5)
    save_weights(tmp_path / "b", nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.Linear(8, 2)))
    (tmp_path / "a.json").write_text((tmp_path / "b.json").read_text())
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_weights(a, _net())


def test_wrong_shape_names_first_tensor(tmp_path):
    path = save_weights(tmp_path / "w", _net(width=8))
    with pytest.raises(CheckpointError, match=r"'0.weight' has shape \(8, 4\).*expects \(16, 4\)"):
        load_weights(path, _net(width=16))


def test_missing_and_extra_tensors_named(tmp_path):
    path = save_weights(tmp_path / "w", nn.Sequential(nn.Linear(4, 8)))
    with pytest.raises(CheckpointError, match="lacks tensor '1.weight'"):
        load_weights(path, nn.Sequential(nn.Linear(4, 8), nn.Linear(8, 2)))
    path = save_weights(tmp_path / "x", nn.Sequential(nn.Linear(4, 8), nn.Linear(8, 2)))
    with pytest.raises(CheckpointError, match=r"tensor '1\.(bias|weight)' that the model does not have \(2 extra\)"):
        load_weights(path, nn.Sequential(nn.Linear(4, 8)))


def test_bad_json_named(tmp_path):
    save_weights(tmp_path / "j", _net())
    (tmp_path / "j.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="j.json is not valid JSON"):
        load_weights(tmp_path / "j.safetensors", _net())


def test_unknown_config_key_is_error():
    with pytest.raises(CheckpointError, match="bogus"):
        config_from_dict(Outer, {"bogus": 1})


def test_training_state_roundtrip_and_rng(tmp_path):
    net = _net()
    opt = torch.optim.AdamW(net.parameters())
    net(torch.randn(3, 4)).sum().backward()
    opt.step()
    rng = capture_rng()
    expected = torch.rand(5)
    state = TrainingState(step=3, epoch=1, batch_in_epoch=2, optimizer=opt.state_dict(), scheduler=None, scaler=None, rng=rng)
    save_weights(tmp_path / "s", net, step=3)
    state_path = save_training_state(tmp_path / "s.safetensors", state)
    assert state_path == checkpoint_paths(resumable(tmp_path / "s.safetensors"))[2] and state_path.is_file()
    assert state_path.name == "s.step-00000003.state.safetensors"
    torch.rand(7)
    loaded = load_training_state(tmp_path / "s")
    restore_rng(loaded.rng)
    assert torch.equal(torch.rand(5), expected)
    assert (loaded.step, loaded.epoch, loaded.batch_in_epoch) == (3, 1, 2)
    # The optimizer state comes back with its exact types and values (int parameter keys, tuples, tensors).
    back = loaded.optimizer
    assert back["param_groups"] == opt.state_dict()["param_groups"]
    for k, v in opt.state_dict()["state"].items():
        assert set(back["state"][k]) == set(v) and all(torch.equal(back["state"][k][n], v[n]) for n in v)
    assert type(loaded.rng["python"]) is tuple and loaded.rng["numpy"][1].dtype == rng["numpy"][1].dtype
    state_path.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="s.step-00000003.state.safetensors is corrupt"):
        load_training_state(tmp_path / "s")


@settings(max_examples=25, deadline=None)
@given(
    width=st.integers(0, 1000),
    routes=st.lists(st.integers(-5, 5), max_size=4).map(tuple),
    scale=st.none() | st.floats(allow_nan=False, allow_infinity=False),
    name=st.text(max_size=10),
)
def test_config_roundtrip_property(width, routes, scale, name):
    cfg = Outer(name=name, inner=Inner(width=width, routes=routes), scale=scale)
    data = json.loads(json.dumps(config_to_dict(cfg)))
    assert config_from_dict(Outer, data) == cfg
