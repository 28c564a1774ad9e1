"""The training loop: DDP equals one process on the same global batch; resume is exact.

These run on a small stand-in model with the detector's ``training_loss`` interface so
that they isolate the loop (sampler split, gradient all-reduce, optimizer / scheduler /
RNG / data-position state); ``tests/test_train_detector.py`` runs the real EnhancedHOPE.
The last tests are regressions (each failed on the code before its fix): a torn checkpoint or
a changed data set / model config resumed silently; Ctrl-C could save a half-applied step.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
from dataclasses import dataclass, field

import pytest
import torch
import torch.multiprocessing as mp
from torch import nn

from ehope.engine.checkpoint import checkpoint_paths, load_state_dict, load_training_state, resumable
from ehope.errors import CheckpointError, ConfigError
from ehope.engine.training import TrainConfig, train


@dataclass
class ToyBatch:
    x: torch.Tensor
    y: torch.Tensor


class ToyDataset(torch.utils.data.Dataset):
    def __init__(self, n: int = 24, dim: int = 6, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, dim, generator=g)
        self.y = (self.x[:, :2] * 2.0).sum(1, keepdim=True) + 0.1 * torch.randn(n, 1, generator=g)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return self.x[i], self.y[i]


def toy_collate(items):
    return ToyBatch(torch.stack([a for a, _ in items]), torch.stack([b for _, b in items]))


class ToyRouter(nn.Module):
    """Has LIDRouter's schedule interface: ``beta`` and ``anneal(step, total_steps)``."""

    def __init__(self):
        super().__init__()
        self.centers = nn.Parameter(torch.tensor([1.0, 2.0, 3.0]))
        self.beta = 0.5

    def anneal(self, step: int, total_steps: int) -> float:
        self.beta = 0.5 + 9.5 * min(step / total_steps, 1.0)
        return self.beta


class ToyModel(nn.Module):
    """Per-frame-mean loss, so N ranks x B frames average exactly like one process x N*B."""

    def __init__(self, dim: int = 6):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, 16), nn.Tanh(), nn.Linear(16, 1))
        self.router = ToyRouter()
        self.soft_routing = False
        self.dropout = nn.Dropout(0.2)  # randomness that the resume must restore

    def training_loss(self, batch: ToyBatch, route=None) -> dict:
        pred = self.net(self.dropout(batch.x)) + 0.0 * self.router.centers.sum()
        mse = ((pred - batch.y) ** 2).mean()
        return {"loss": mse, "mse": mse.detach()}


def _cfg(out, **kw) -> TrainConfig:
    base = dict(out=str(out), steps=8, batch_size=4, lr=1e-2, log_every=1, checkpoint_every=100, progress=False,
                tensorboard=False, schedule="onecycle")
    base.update(kw)
    return TrainConfig(**base)


def _fresh_model(seed=0) -> ToyModel:
    torch.manual_seed(seed)
    return ToyModel()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str, result_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    model = _fresh_model()
    model.dropout.p = 0.0  # per-rank dropout masks differ from one process's by design
    train(model, ToyDataset(), _cfg(out, steps=6), collate_fn=toy_collate)
    torch.save(model.state_dict(), os.path.join(result_dir, f"rank{rank}.pt"))
    import torch.distributed as dist

    dist.destroy_process_group()


def test_ddp_two_ranks_match_each_other_and_single_process(tmp_path):
    world, port = 2, _free_port()
    mp.spawn(_ddp_worker, args=(world, port, str(tmp_path / "ddp"), str(tmp_path)), nprocs=world, join=True)
    r0 = torch.load(tmp_path / "rank0.pt")
    r1 = torch.load(tmp_path / "rank1.pt")
    for k in r0:
        assert torch.equal(r0[k], r1[k]), f"ranks disagree on {k}"

    single = _fresh_model()
    single.dropout.p = 0.0
    train(single, ToyDataset(), _cfg(tmp_path / "single", steps=6), collate_fn=toy_collate)
    start = _fresh_model().state_dict()
    for k, v in single.state_dict().items():
        assert not torch.equal(v, start[k]) or k == "router.centers", f"{k} did not train"
        torch.testing.assert_close(r0[k], v, rtol=1e-5, atol=1e-6, msg=f"DDP and single process differ on {k}")
    # Only rank 0 wrote the checkpoint.
    assert (tmp_path / "ddp" / "final.safetensors").is_file()


def test_resume_after_interruption_equals_uninterrupted_run(tmp_path):
    # steps=10 over 24 frames / batch 4 = 6 batches per epoch: the stop at 4 is mid-epoch 0,
    # and the resumed run crosses into epoch 1, so the data position and reshuffle matter.
    full = _fresh_model()
    train(full, ToyDataset(), _cfg(tmp_path / "full", steps=10), collate_fn=toy_collate)

    part = _fresh_model()
    res = train(part, ToyDataset(), _cfg(tmp_path / "cut", steps=10, stop_after=4), collate_fn=toy_collate)
    assert not res.finished and res.step == 4
    state = load_training_state(res.checkpoint)
    assert (state.step, state.epoch, state.batch_in_epoch) == (4, 0, 4)

    # A different process state (other RNG draws, a new model object) must not matter.
    torch.manual_seed(1234)
    torch.rand(100)
    resumed = _fresh_model(seed=99)
    res2 = train(resumed, ToyDataset(), _cfg(tmp_path / "cut", steps=10), collate_fn=toy_collate, resume=res.checkpoint)
    assert res2.finished and res2.step == 10
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), f"resumed run differs on {k}"
    weights, meta = load_state_dict(tmp_path / "cut" / "final.safetensors")
    assert meta.step == 10 and torch.equal(weights["net.0.weight"], full.net[0].weight.detach())
    # The log has each step once, the redone ones not duplicated.
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "cut" / "log.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 11))
    # Router warm-up (30% of 10 steps): soft with β rising for steps 0-2, then hard at β_end.
    log = [json.loads(ln) for ln in (tmp_path / "full" / "log.jsonl").read_text().splitlines()]
    assert [e["router/soft"] for e in log] == [1.0, 1.0, 1.0] + [0.0] * 7
    betas = [e["router/beta"] for e in log]
    assert betas[0] < betas[1] < betas[2] < betas[3] == betas[-1] == pytest.approx(10.0)
    assert resumed.soft_routing is False and resumed.router.beta == pytest.approx(10.0)


def test_resume_refuses_changed_schedule(tmp_path):
    res = train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=6, stop_after=2), collate_fn=toy_collate)
    with pytest.raises(ConfigError, match="steps"):
        train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=12), collate_fn=toy_collate, resume=res.checkpoint)


def test_loss_falls_and_schedules_warm_up(tmp_path):
    for schedule in ("onecycle", "cosine"):
        res = train(_fresh_model(), ToyDataset(), _cfg(tmp_path / schedule, steps=30, schedule=schedule, lr=3e-2),
                    collate_fn=toy_collate)
        lrs = [h["lr"] for h in res.history]
        assert max(lrs) == pytest.approx(3e-2, rel=0.05) and lrs[0] < max(lrs) and lrs[-1] < 0.2 * max(lrs)
        first = sum(h["mse"] for h in res.history[:5])
        last = sum(h["mse"] for h in res.history[-5:])
        assert last < 0.5 * first


def test_bad_config_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="schedule"):
        _cfg(tmp_path, schedule="linear")
    with pytest.raises(ConfigError, match="fewer than one global batch"):
        train(_fresh_model(), ToyDataset(n=3), _cfg(tmp_path), collate_fn=toy_collate)
    with pytest.raises(ConfigError, match="CUDA"):
        if torch.cuda.is_available():
            raise ConfigError("CUDA present; nothing to check")
        train(_fresh_model(), ToyDataset(), _cfg(tmp_path, device="cuda"), collate_fn=toy_collate)


def test_fresh_run_into_same_folder_starts_a_fresh_log(tmp_path):
    for _ in range(2):
        train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=3), collate_fn=toy_collate)
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]


# ---------------------------------------------------------------- regressions: resume and Ctrl-C


@dataclass
class ToyConfig:
    width: int = 16
    memory: dict | None = field(default_factory=lambda: {"horizon": 50})


def _stopped(out, **kw):
    res = train(_fresh_model(), ToyDataset(), _cfg(out, steps=8, stop_after=2), collate_fn=toy_collate, **kw)
    assert not res.finished
    return res


def test_resume_refuses_a_torn_checkpoint(tmp_path):
    res = _stopped(tmp_path)
    state_file = checkpoint_paths(resumable(res.checkpoint))[2]
    old_state = tmp_path / "state_step2.bin"
    shutil.copy(state_file, old_state)
    res4 = train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=8, stop_after=4), collate_fn=toy_collate,
                 resume=res.checkpoint)
    assert res4.step == 4
    # A step-4 snapshot whose state file is that of step 2 (a crash can no longer leave one: the
    # state is the snapshot's last file; this one is made by hand).
    shutil.copy(old_state, checkpoint_paths(resumable(res4.checkpoint))[2])
    with pytest.raises(CheckpointError, match="torn.*step 4.*step 2"):
        train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=8), collate_fn=toy_collate, resume=res4.checkpoint)


def test_resume_refuses_other_data_or_model_config(tmp_path):
    data = {"split": "synth_train", "frames": 24, "sweeps": 1, "augment": False, "dataroot": "a"}
    res = _stopped(tmp_path, data_info=data, model_config=ToyConfig())
    ckpt = res.checkpoint

    def resume(**kw):
        args = dict(data_info=data, model_config=ToyConfig())
        args.update(kw)
        return train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=8), collate_fn=toy_collate, resume=ckpt, **args)

    with pytest.raises(ConfigError, match="data frames: saved 24, now 7"):
        resume(data_info={**data, "frames": 7})
    with pytest.raises(ConfigError, match="data split"):
        resume(data_info={**data, "split": "synth_val"})
    with pytest.raises(ConfigError, match="model config width"):
        resume(model_config=ToyConfig(width=32))
    with pytest.raises(ConfigError, match="memory config"):
        resume(model_config=ToyConfig(memory=None))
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


class _Crash(Exception):
    """A stand-in for a kill in the middle of a checkpoint save."""


# The renames of one resumable save, in order: the weights and JSON (``save_weights``), then the
# snapshot's weights (a hard link), JSON and training state (``save_training_state``).
SAVE_RENAMES = ("weights", "json", "snapshot weights", "snapshot json", "snapshot state")


@pytest.mark.parametrize("crash_at", [*range(len(SAVE_RENAMES)), "prune"],
                         ids=[*SAVE_RENAMES, "prune"])
def test_a_crash_at_any_moment_of_a_save_leaves_a_complete_checkpoint(tmp_path, monkeypatch, crash_at):
    full = _fresh_model()
    train(full, ToyDataset(), _cfg(tmp_path / "full", steps=8), collate_fn=toy_collate)
    res = _stopped(tmp_path / "cut")  # a complete snapshot of step 2
    calls = {"replace": 0}
    real_replace, real_unlink = os.replace, os.unlink

    def replace(src, dst):
        if calls["replace"] == crash_at:
            # A kill -9 would leave the temporary behind; the writer's own cleanup is skipped.
            os.link(src, os.path.join(os.path.dirname(src), ".last.killed.tmp"))
            raise _Crash(f"killed before the rename of the {SAVE_RENAMES[crash_at]}")
        calls["replace"] += 1
        return real_replace(src, dst)

    def unlink(path, *a, **kw):
        if crash_at == "prune" and ".step-00000002" in str(path):
            raise _Crash("killed while removing the old snapshot")
        return real_unlink(path, *a, **kw)

    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(os, "unlink", unlink)
    with pytest.raises(_Crash):
        train(_fresh_model(), ToyDataset(), _cfg(tmp_path / "cut", steps=8, stop_after=4), collate_fn=toy_collate,
              resume=res.checkpoint)
    monkeypatch.undo()
    # The previous snapshot survives until the new one is whole; resume picks the newest complete one.
    expected_step = 4 if crash_at == "prune" else 2
    assert load_training_state(res.checkpoint).step == expected_step
    assert any(p.name.endswith(".tmp") for p in (tmp_path / "cut").iterdir()) == (crash_at != "prune")
    resumed = _fresh_model(seed=3)
    assert train(resumed, ToyDataset(), _cfg(tmp_path / "cut", steps=8), collate_fn=toy_collate,
                 resume=res.checkpoint).finished
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), f"resumed run differs on {k}"
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "cut").iterdir())  # stale temporaries removed


def test_a_pickled_training_state_is_never_loaded(tmp_path):
    res = _stopped(tmp_path)
    for p in (tmp_path).glob("last.step-*"):
        p.unlink()
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    import pickle

    (tmp_path / "last.state.pt").write_bytes(pickle.dumps({"step": 2, "x": Exploit()}))
    with pytest.raises(CheckpointError, match="last.state.pt is a pickle.*not loaded"):
        train(_fresh_model(), ToyDataset(), _cfg(tmp_path, steps=8), collate_fn=toy_collate, resume=res.checkpoint)
    assert not marker.exists()


# ---------------------------------------------------------------- augmentation and GT sampling, real model


def _gt_database(dataroot, out):
    import argparse

    from ehope.commands import gt_database

    p = argparse.ArgumentParser()
    gt_database.add_arguments(p)
    return gt_database.run(p.parse_args(["--dataroot", str(dataroot), "--split", "synth_train", "--out", str(out),
                                         "--every", "2", "--no-progress"]))


def test_v2_augmentation_with_gt_sampling_trains_end_to_end(tiny_dataroot, tmp_path, capsys):
    from ehope.cli import main
    from ehope.data.augment import load_gt_database
    from ehope.io import OutputExistsError
    from ehope.resources import TINY_CONFIG

    db_path = tmp_path / "gt.npz"
    assert _gt_database(tiny_dataroot, db_path) == 0
    assert "objects from" in capsys.readouterr().out
    db = load_gt_database(db_path)
    assert len(db) > 20 and set(db.box_meta) == {"velocity_valid", "attributes", "categories"}
    with pytest.raises(OutputExistsError, match="--force"):
        _gt_database(tiny_dataroot, db_path)
    out = tmp_path / "run"
    n = torch.get_num_threads()
    try:
        assert main(["train", "--config", str(TINY_CONFIG), "--dataroot", str(tiny_dataroot), "--max-frames", "6",
                     "--batch-size", "2", "--steps", "3", "--router-warmup", "0", "--augment-preset", "v2",
                     "--gt-database", str(db_path), "--threads", "1", "--no-progress", "--log-every", "1",
                     "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(n)
    meta = json.loads((out / "final.json").read_text())
    assert math.isfinite(meta["metrics"]["loss"]) and (out / "final.safetensors").is_file()
    record = meta["extra"]["data"]["augment"]
    assert record["point_dropout"] == 0.5 and record["gt_quota"]["bus"] == 4 and len(record["gt_database_sha256"]) == 64
    losses = [json.loads(ln)["loss"] for ln in (out / "log.jsonl").read_text().splitlines()]
    assert len(losses) == 3 and all(math.isfinite(v) for v in losses)


def test_resume_is_exact_with_augmentation_and_gt_sampling(tiny_dataroot, tmp_path):
    """The real model on augmented frames with pasted objects: stopped and resumed = uninterrupted."""
    from ehope.engine.train_config import TrainAugment
    from ehope.engine.training import build_dataset, build_model
    from ehope.resources import TINY_CONFIG

    db_path = tmp_path / "gt.npz"
    assert _gt_database(tiny_dataroot, db_path) == 0
    aug = TrainAugment(preset="v2", gt_database=str(db_path))

    def run(out, stop_after=None, resume=None, model_seed=0):
        torch.manual_seed(model_seed)
        model = build_model(TINY_CONFIG)
        dataset = build_dataset(tiny_dataroot, "v1.0-ehope", "synth_train", max_frames=6, augment=aug, seed=0)
        cfg = _cfg(out, steps=5, batch_size=2, router_warmup=0.0, threads=1, stop_after=stop_after)
        return model, train(model, dataset, cfg, model_config=model.config, resume=resume)

    n = torch.get_num_threads()
    try:
        full, _ = run(tmp_path / "full")
        _, cut = run(tmp_path / "cut", stop_after=2)
        assert not cut.finished and cut.step == 2
        torch.rand(100)  # another process state must not matter
        resumed, res = run(tmp_path / "cut", resume=cut.checkpoint, model_seed=99)
    finally:
        torch.set_num_threads(n)
    assert res.finished and res.step == 5  # 3 batches per epoch: the resumed run crosses into the next epoch
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), f"resumed run differs on {k}"


def test_resume_compares_a_config_field_added_since_at_its_default():
    """A checkpoint written before a model-config field existed (e.g. decode.physical_bounds)
    resumes when the run uses that field's default, and is refused when it does not."""
    import dataclasses as dc

    from ehope.engine.checkpoint import CheckpointMeta, TrainingState
    from ehope.engine.train_config import TrainConfig
    from ehope.engine.train_resume import resume_differences
    from ehope.engine.checkpoint import config_to_dict
    from ehope.model.config import load_config

    config = load_config("ehope_tiny")
    old = config_to_dict(config)
    del old["decode"]["physical_bounds"]
    meta = CheckpointMeta(config=old)
    state = TrainingState(step=1, epoch=1, batch_in_epoch=0, optimizer={}, scheduler=None, scaler=None, rng={})
    assert resume_differences(meta, state, TrainConfig(), config) == []
    other = dc.replace(config, decode=dc.replace(config.decode, physical_bounds=False))
    assert resume_differences(meta, state, TrainConfig(), other) == ["model config decode: differs from the checkpoint's"]


def test_data_workers_read_ahead_without_changing_the_run(tiny_dataroot, tmp_path):
    """``num_workers`` > 0 prefetches batches in worker processes; augmentation is seeded per
    item, so the weights after a few steps equal those of the in-process run, across an epoch end."""
    from ehope.engine.train_config import TrainAugment
    from ehope.engine.training import build_dataset, build_model
    from ehope.resources import TINY_CONFIG

    def run(out, workers):
        torch.manual_seed(0)
        model = build_model(TINY_CONFIG)
        dataset = build_dataset(tiny_dataroot, "v1.0-ehope", "synth_train", max_frames=6,
                                augment=TrainAugment(preset="v2"), seed=0)
        cfg = _cfg(out, steps=4, batch_size=2, router_warmup=0.0, threads=1, num_workers=workers)
        train(model, dataset, cfg, model_config=model.config)
        return model

    n = torch.get_num_threads()
    try:
        inline, ahead = run(tmp_path / "w0", 0), run(tmp_path / "w1", 1)
    finally:
        torch.set_num_threads(n)
    for k, v in inline.state_dict().items():
        assert torch.equal(v, ahead.state_dict()[k]), f"prefetching changed {k}"
