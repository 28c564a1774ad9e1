"""Regression tests from the 18 Dec 2026 review of the detector and the training loop.

Each one failed on the code before its fix: a torn checkpoint or a changed data set / model
config resumed silently; Ctrl-C could save a half-applied step; ``out_stride: 0`` was a
ZeroDivisionError; a NaN time lag blanked a whole frame; ``head.velocity: false`` still let
the box head regress velocity; bf16 peak finding made two agents of one confident object.
"""
from __future__ import annotations

import os
import shutil
import signal
from dataclasses import dataclass, replace

import pytest
import torch

from ehope.checkpoint import checkpoint_paths
from ehope.errors import CheckpointError, ConfigError
from ehope.model.agents import AgentBoxHead, AgentEncoder
from ehope.model.config import BackboneConfig, EHopeConfig, HeadConfig
from ehope.model.head import CODE_SIZE, HeadOutput
from ehope.model.pillars import PillarEncoder
from ehope.train import train
from tests.test_train import ToyDataset, _cfg, _fresh_model, toy_collate


@dataclass
class ToyConfig:
    width: int = 16


def _stopped(out, **kw):
    res = train(_fresh_model(), ToyDataset(), _cfg(out, steps=8, stop_after=2), collate_fn=toy_collate, **kw)
    assert not res.finished
    return res


def test_resume_refuses_a_torn_checkpoint(tmp_path):
    res = _stopped(tmp_path)
    state_file = checkpoint_paths(res.checkpoint)[2]
    old_state = tmp_path / "state_step2.bin"
    shutil.copy(state_file, old_state)
    res4 = train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=8, stop_after=4), collate_fn=toy_collate,
                 resume=res.checkpoint)
    assert res4.step == 4
    # A crash after the weights and JSON of step 4 were written, before the state file was.
    shutil.copy(old_state, checkpoint_paths(res4.checkpoint)[2])
    with pytest.raises(CheckpointError, match="torn.*step 4.*step 2"):
        train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=8), collate_fn=toy_collate, resume=res4.checkpoint)


def test_resume_refuses_other_data_or_model_config(tmp_path):
    data = {"split": "synth_train", "frames": 24, "sweeps": 1, "augment": False, "dataroot": "a"}
    res = _stopped(tmp_path, data_info=data, model_config=ToyConfig(), extra={"memory": {"horizon": 50}})
    ckpt = res.checkpoint

    def resume(**kw):
        args = dict(data_info=data, model_config=ToyConfig(), extra={"memory": {"horizon": 50}})
        args.update(kw)
        return train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=8), collate_fn=toy_collate, resume=ckpt, **args)

    with pytest.raises(ConfigError, match="data frames: saved 24, now 7"):
        resume(data_info={**data, "frames": 7})
    with pytest.raises(ConfigError, match="data split"):
        resume(data_info={**data, "split": "synth_val"})
    with pytest.raises(ConfigError, match="model config width"):
        resume(model_config=ToyConfig(width=32))
    with pytest.raises(ConfigError, match="memory config"):
        resume(extra={"memory": None})
    # The dataroot may move; the same data elsewhere resumes.
    assert resume(data_info={**data, "dataroot": "b"}).finished


class _InterruptingDataset(ToyDataset):
    """Sends this process SIGINT while the batch of step ``at`` is being read."""

    def __init__(self, at_item: int):
        super().__init__()
        self.calls, self.at_item = 0, at_item

    def __getitem__(self, i):
        self.calls += 1
        if self.calls == self.at_item:
            os.kill(os.getpid(), signal.SIGINT)
        return super().__getitem__(i)


@pytest.mark.skipif(not hasattr(signal, "SIGINT"), reason="no SIGINT")
def test_ctrl_c_finishes_the_step_and_resumes_exactly(tmp_path):
    full = _fresh_model()
    train(full, ToyDataset(), _cfg(tmp_path / "full", steps=8), collate_fn=toy_collate)
    # Item 10 is read in step 3 (batch 4): the step completes, then the run stops and saves.
    cut = _fresh_model()
    before = signal.getsignal(signal.SIGINT)
    res = train(cut, _InterruptingDataset(at_item=10), _cfg(tmp_path / "cut", steps=8), collate_fn=toy_collate)
    assert not res.finished and res.step == 3
    resumed = _fresh_model(seed=5)
    res2 = train(resumed, ToyDataset(), _cfg(tmp_path / "cut", steps=8), collate_fn=toy_collate, resume=res.checkpoint)
    assert res2.finished
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), f"resumed run differs on {k}"
    assert signal.getsignal(signal.SIGINT) is before  # restored


@pytest.mark.parametrize("field,value", [("out_stride", 0), ("groups", 0), ("groups", -8)])
def test_zero_or_negative_backbone_divisors_are_config_errors(field, value):
    with pytest.raises(ConfigError, match=field):
        BackboneConfig(**{field: value}).validate("backbone")


def test_nan_time_lag_drops_the_point_not_the_frame():
    enc = PillarEncoder(EHopeConfig().pillars)
    g = torch.Generator().manual_seed(0)
    pts = torch.cat([torch.rand(500, 3, generator=g) * 40 - 20, torch.rand(500, 1, generator=g),
                     torch.zeros(500, 1)], dim=1)
    pts[:, 2] = pts[:, 2] * 0.05
    bad = pts.clone()
    bad[7, 4] = float("nan")
    bev_bad, _ = enc([bad])
    bev_ref, _ = enc([torch.cat([pts[:7], pts[8:]])])
    assert torch.isfinite(bev_bad).all()
    torch.testing.assert_close(bev_bad, bev_ref)


def _agents(config: EHopeConfig, heatmap: torch.Tensor) -> tuple:
    h, w = heatmap.shape[-2:]
    enc = AgentEncoder(8, config)
    bev = torch.zeros(1, 8, h, w)
    reg = torch.zeros(1, CODE_SIZE, h, w)
    return enc, enc(bev, HeadOutput(heatmap, reg))


def test_peaks_in_bf16_match_fp32():
    config = EHopeConfig()
    config = replace(config, agents=replace(config.agents, min_score=0.5))
    k = config.head.num_classes
    logits = torch.full((1, k, 8, 8), -9.0)
    logits[0, 0, 4, 4] = 8.0  # a confident car and its neighbour: sigmoid 0.99966 vs 0.99909,
    logits[0, 0, 4, 5] = 7.0  # both exactly 1.0 in bf16
    _, a32 = _agents(config, logits)
    _, a16 = _agents(config, logits.bfloat16())
    assert torch.equal(a32.cells[a32.mask], a16.cells[a16.mask])
    assert a32.cells[a32.mask].tolist() == [4 * 8 + 4]


def test_velocity_off_means_no_velocity_from_the_box_head():
    config = EHopeConfig()
    config = replace(config, head=replace(config.head, velocity=False))
    logits = torch.full((1, config.head.num_classes, 8, 8), -9.0)
    logits[0, 0, 4, 4] = 3.0
    _, agents = _agents(config, logits)
    head = AgentBoxHead(config)
    torch.nn.init.normal_(head.delta.weight, std=1.0)  # a trained, non-zero correction
    torch.nn.init.normal_(head.delta.bias, std=1.0)
    out = head(agents.features, agents)
    assert torch.equal(out.code[..., 8:10], agents.code[..., 8:10])
    assert torch.equal(out.boxes[..., 7:9], torch.zeros_like(out.boxes[..., 7:9]))
    assert not torch.equal(out.code[..., :8], agents.code[..., :8])  # the rest is still corrected


def test_default_circle_nms_keeps_adjacent_lanes_and_parked_rows():
    from ehope.model.decode import circle_nms

    radius = EHopeConfig().decode.nms_radius[0]  # car
    centres = torch.tensor([[10.0, 0.0], [10.0, 3.5], [10.0, -2.6], [10.3, 0.2]])  # lanes, a parked row, a duplicate
    kept = circle_nms(centres, torch.tensor([0.9, 0.8, 0.7, 0.6]), radius)
    assert sorted(kept.tolist()) == [0, 1, 2]
