"""The training loop on the real EnhancedHOPE (small grid): resume is exact, DDP ranks agree,
the router warm-up runs soft then hard, and checkpoints rebuild the model for evaluation."""
from __future__ import annotations

import dataclasses
import os
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from ehope.engine.checkpoint import load_state_dict
from ehope.data import FrameDataset, collate_frames
from ehope.model import EnhancedHOPE, load_config
from ehope.commands.reproduce import shrink_config
from ehope.structures import Boxes, Frame
from ehope.engine.training import TrainConfig, train
from ehope.model.config import MemoryConfig


def small_config(mode: str = "lid", memory: bool = False):
    """ehope_tiny on a ±25.6 m grid with thin layers: the same code paths, a fraction of the cost."""
    cfg = shrink_config(load_config("ehope_tiny"))
    cfg.routing.mode = mode
    cfg.memory = MemoryConfig(heads=4) if memory else None
    return cfg.validate("small_config")


def synthetic_frame(i: int, rng: np.random.Generator) -> Frame:
    """Cars as point blobs on a ground plane; enough structure for every loss term."""
    n = 3
    centers = np.c_[rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), np.full(n, 0.8)]
    size = np.tile([1.9, 4.5, 1.6], (n, 1))
    yaw = rng.uniform(-np.pi, np.pi, n)
    parts = []
    for k in range(n):
        local = rng.uniform(-0.5, 0.5, (150, 3)) * size[k][[1, 0, 2]]
        c, s = np.cos(yaw[k]), np.sin(yaw[k])
        parts.append(local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + centers[k])
    parts.append(np.c_[rng.uniform(-25, 25, (1500, 2)), np.full(1500, -0.9)])
    xyz = np.concatenate(parts)
    points = np.c_[xyz, rng.uniform(0, 100, len(xyz)), np.zeros(len(xyz))].astype(np.float32)
    boxes = Boxes(centers, size, yaw, np.zeros(n, np.int64), num_points=np.full(n, 150))
    return Frame(points, i * 100_000, np.eye(4), np.eye(4), sample_token=f"tok{i}", scene_token="scene",
                 scene_name="scene", frame_index=i, boxes=boxes)


FRAMES = [synthetic_frame(i, np.random.default_rng(i)) for i in range(8)]


def _model(mode="lid", seed=0, memory=False):
    torch.manual_seed(seed)
    return EnhancedHOPE(small_config(mode, memory))


def _cfg(out, **kw):
    base = dict(out=str(out), steps=6, batch_size=2, lr=2e-3, log_every=1, progress=False, tensorboard=False,
                router_warmup=0.5, checkpoint_every=100)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("mode", ["lid", "random"])
def test_detector_resume_is_exact(tmp_path, mode):
    torch.set_num_threads(1)
    data = FrameDataset(FRAMES)
    full = _model(mode)
    res_full = train(full, data, _cfg(tmp_path / "full"), collate_fn=collate_frames, model_config=full.config)
    assert res_full.finished
    part = _model(mode)
    res = train(part, data, _cfg(tmp_path / "cut", stop_after=2), collate_fn=collate_frames, model_config=part.config)
    assert res.step == 2 and not res.finished
    resumed = _model(mode, seed=7)  # other initial weights and generator draws: all must be restored
    torch.randint(3, (5,), generator=resumed._generator)
    train(resumed, data, _cfg(tmp_path / "cut"), collate_fn=collate_frames, model_config=resumed.config,
          resume=res.checkpoint)
    for k, v in full.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), f"resumed detector differs on {k}"
    if mode == "lid":
        soft = [h["router/soft"] for h in res_full.history]
        assert soft == [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
        assert not torch.equal(full.router.centers, _model(mode).router.centers), "router centres did not learn"
    losses = [h["loss"] for h in res_full.history]
    assert all(np.isfinite(losses))


def test_detector_checkpoint_rebuilds_model(tmp_path):
    from ehope.engine.inference import load_model

    model = _model(memory=True)
    res = train(model, FrameDataset(FRAMES), _cfg(tmp_path, steps=2), collate_fn=collate_frames,
                model_config=model.config)
    loaded, config, meta = load_model(res.checkpoint)
    assert config == model.config and meta.step == 2 and loaded.memory is not None
    assert meta.config["memory"]["dim"] == 32 and "memory" not in meta.extra  # the memory is part of the model config
    assert not loaded.training and EnhancedHOPE.from_pretrained(res.checkpoint).config == config
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    model.eval()
    a, b = model.predict([FRAMES[0]])[0], loaded.predict([FRAMES[0]])[0]
    assert a.route == b.route and np.allclose(a.boxes.center, b.boxes.center)
    static, _, _ = load_model(res.checkpoint, routing="static_deep")
    assert static.predict([FRAMES[1]])[0].route == 2


def test_checkpoint_with_the_memory_in_extra_still_loads(tmp_path):
    """Checkpoints written before the memory was part of the model config keep it in extra["memory"]."""
    from ehope.engine.checkpoint import save_weights
    from ehope.engine.inference import load_model

    model = _model(memory=True)
    config = dataclasses.asdict(model.config)
    memory = config.pop("memory")
    path = save_weights(tmp_path / "old", model, config, extra={"memory": memory})
    loaded, loaded_config, _ = load_model(path)
    assert loaded_config == model.config and loaded.memory is not None
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, out, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    model = _model("lid")
    train(model, FrameDataset(FRAMES), _cfg(out, steps=3, batch_size=2, router_warmup=0.4), collate_fn=collate_frames)
    torch.save(model.state_dict(), os.path.join(result_dir, f"rank{rank}.pt"))
    import torch.distributed as dist

    dist.destroy_process_group()


def test_detector_ddp_ranks_stay_identical(tmp_path):
    """Soft and hard steps under DDP (ranks may pick different routes): weights stay in sync
    on both ranks and equal a single process on the same global batch."""
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path / "ddp"), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    start = _model("lid").state_dict()
    assert any(not torch.equal(r0[k], start[k]) for k in r0)
    for k in r0:
        assert torch.equal(r0[k], r1[k]), f"ranks disagree on {k}"
    weights, meta = load_state_dict(tmp_path / "ddp" / "final.safetensors")  # written by rank 0 only
    assert meta.step == 3
    for k, v in weights.items():
        assert torch.equal(v, r0[k]), f"checkpoint differs from the ranks on {k}"
    # The loss normalisers are global-batch counts (ehope.model.losses.batch_count), so two
    # ranks with one frame each follow one process with both frames per step.
    torch.set_num_threads(1)
    single = _model("lid")
    train(single, FrameDataset(FRAMES), _cfg(tmp_path / "single", steps=3, batch_size=2, router_warmup=0.4),
          collate_fn=collate_frames)
    # Adam scales every step to about lr whatever the gradient's size, so float-level
    # differences in the all-reduced sums (the summation order differs from one process's, and
    # from one CPU's kernels to another's) move single elements whose gradient nearly cancels by
    # a fraction of lr. So: no element off by a quarter of one lr step; each tensor within 1 % of
    # its own update (a rank that dropped or double-counted a frame is off by tens of per cent);
    # 99 % of all elements within 1e-5.
    floats = {k: v for k, v in single.state_dict().items() if v.is_floating_point()}
    worst = max(float((v - r0[k]).abs().max()) for k, v in floats.items())
    assert worst < 0.25 * 2e-3, worst
    rel = {k: float((v - r0[k]).norm() / (v - start[k]).norm()) for k, v in floats.items()
           if float((v - start[k]).norm()) > 0}
    assert max(rel.values()) < 1e-2, sorted(rel.items(), key=lambda kv: -kv[1])[:5]
    close = sum(int(((v - r0[k]).abs() < 1e-5).sum()) for k, v in floats.items())
    assert close >= 0.99 * sum(v.numel() for v in floats.values())


def test_clips_are_one_scene_in_time_order():
    from ehope.data import ClipDataset, collate_clips

    clips = ClipDataset(FrameDataset(FRAMES), [[0, 1, 2, 3], [4, 5, 6, 7]], length=2, stride=2)
    assert clips.clips == [[0, 2], [1, 3], [4, 6], [5, 7]]  # never across scenes, always forward in time
    batch = collate_clips([clips[0], clips[3]])
    assert batch.clip_length == 2 and [f.frame_index for f in batch.frames] == [0, 2, 5, 7]
    assert len(ClipDataset(FrameDataset(FRAMES), [[0, 1, 2]], length=4)) == 0  # scene too short: no clip


def test_memory_learns_through_clips(tmp_path):
    """The memory's training signal: after three clip steps every part of it has moved, the Eq. 4 gate included.

    The gate reaches the loss only through the LTM's read, whose output layer starts at zero, so
    it gets its first gradient on the second step, which the last step of a two-step schedule
    (learning rate at zero) would waste."""
    from ehope.data import ClipDataset, collate_clips

    torch.set_num_threads(1)
    model = _model("static_deep", memory=True)
    before = {k: v.clone() for k, v in model.memory.state_dict().items()}
    clips = ClipDataset(FrameDataset(FRAMES), [list(range(8))], length=2, stride=1)
    res = train(model, clips, _cfg(tmp_path, steps=3, clip_length=2, schedule="cosine", warmup_frac=0.0),
                collate_fn=collate_clips, model_config=model.config)
    assert res.finished
    changed = {k for k, v in model.memory.state_dict().items() if not torch.equal(v, before[k])}
    # (gate.wr moves only where r_t > 0; these blob frames read as noisy, r_t ≈ 0)
    for name in ("stm.proj.weight", "stm.to_k.weight", "ltm_out.weight", "ltm.init_w1", "gate.ws", "gate.b"):
        assert name in changed, f"memory parameter {name} got no training signal"


def test_memory_resets_at_every_clip_start():
    """A batch of two clips equals the two clips run alone: nothing leaks from one clip into the next."""
    torch.set_num_threads(1)
    model = _model("static_deep", memory=True).eval()
    frames = FRAMES[:4]
    points = [torch.as_tensor(f.points) for f in frames]
    with torch.no_grad():
        routing = model._routing(frames, points, None, hard=True)
        both = model.forward_batch(points, routing)
        model._apply_memory(frames, both, reset_every=2)
        alone = []
        for part in (slice(0, 2), slice(2, 4)):
            fwd = model.forward_batch(points[part], model._routing(frames[part], points[part], None, hard=True))
            model.reset()
            model._apply_memory(frames[part], fwd, reset_every=2)
            alone.append(fwd.refined)
    assert torch.allclose(both.refined, torch.cat(alone), atol=1e-5)


def test_init_from_takes_fitting_tensors_only(tmp_path):
    from ehope.engine.checkpoint import save_weights
    from ehope.errors import CheckpointError
    from ehope.engine.training import init_from

    src = _model(memory=True)
    path = save_weights(tmp_path / "w", src, src.config)
    dst = _model(seed=3, memory=True)
    fresh_before = {k: v.clone() for k, v in dst.state_dict().items() if k.startswith("interaction.")}
    info = init_from(dst, path, exclude=("interaction.",))
    assert info["fresh"] and all(k.startswith("interaction.") for k in info["fresh"])
    for k, v in dst.state_dict().items():
        expected = fresh_before[k] if k.startswith("interaction.") else src.state_dict()[k]
        assert torch.equal(v, expected), k
    with pytest.raises(CheckpointError, match="no tensor fits"):
        init_from(torch.nn.Linear(3, 3), path)


def test_hidden_boxes_are_not_targets():
    """A ground-truth box with 0 LiDAR points is no target (min_points = 1): the loss equals that without it."""
    import dataclasses as dc

    from ehope.data import collate_frames

    torch.set_num_threads(1)
    model = _model("static_deep")
    frame = FRAMES[0]
    hidden = dc.replace(frame, boxes=dc.replace(frame.boxes, num_points=np.array([150, 0, 150])))
    dropped = dc.replace(frame, boxes=frame.boxes.subset(np.array([True, False, True])))
    torch.manual_seed(0)
    a = model.training_loss(collate_frames([hidden]))["loss"]
    torch.manual_seed(0)
    b = model.training_loss(collate_frames([dropped]))["loss"]
    torch.manual_seed(0)
    c = model.training_loss(collate_frames([frame]))["loss"]
    assert torch.allclose(a, b) and not torch.allclose(a, c)
