"""Recall (ehope.model.recall): the memory reports objects the head cannot see."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from ehope.data import collate_frames
from ehope.errors import ConfigError
from ehope.geometry import make_transform
from ehope.model.agents import Agents, agent_targets
from ehope.model.config import MemoryConfig
from ehope.model.decode import decode_codes, encode_codes
from ehope.model.detector import EnhancedHOPE
from ehope.model.recall import RecallBank
from ehope.structures import Boxes, Frame

CAR = (1.9, 4.5, 1.6)
GROUND_Z = -1.8


def bank(**options) -> RecallBank:
    return RecallBank(MemoryConfig(**{"dim": 8, "heads": 2, "recall": 4, **options}))


def store_one(b: RecallBank, box, pose=np.eye(4), t=0.0, score=0.9, age=0.0):
    logit = math.log(score / (1 - score))
    b.store(torch.ones(1, b.config.dim), torch.tensor([box], dtype=torch.float32), torch.tensor([[logit] + [-9.0] * 9]),
            torch.tensor([age]), torch.as_tensor(pose, dtype=torch.float32), t)


GRID = (-50.0, -50.0, 50.0, 50.0)


def test_a_kept_object_moves_by_its_velocity_and_into_the_new_ego_frame():
    b = bank(recall_decay=0.5)
    # At t = 0 the ego sits at the origin; a car at (10, 0) drives +y at 2 m/s, heading +y.
    store_one(b, [10.0, 0.0, -0.9, *CAR, math.pi / 2, 0.0, 2.0])
    # One second later the ego is at (10, 0) turned by +90°: the car is 2 m straight ahead.
    pose = make_transform([10.0, 0.0, 0.0], yaw=math.pi / 2)
    rec = b.propose(torch.zeros(0, 2), torch.as_tensor(pose, dtype=torch.float32), 1.0, GRID)
    assert len(rec) == 1
    x, y, z, w, l, h, yaw, vx, vy = rec.boxes[0].tolist()
    assert (x, y) == pytest.approx((2.0, 0.0), abs=1e-5)
    assert (z, w, l, h) == pytest.approx((-0.9, *CAR))
    assert yaw == pytest.approx(0.0, abs=1e-6) and (vx, vy) == pytest.approx((2.0, 0.0), abs=1e-5)
    assert float(rec.scores[0, 0]) == pytest.approx(0.9 * 0.5)  # decayed by one second
    assert float(rec.age[0]) == pytest.approx(1.0)


def test_an_object_seen_again_is_not_recalled_and_old_or_off_grid_ones_are_forgotten():
    b = bank(recall_radius=2.0, recall_max_age=3.0)
    eye = torch.eye(4)
    store_one(b, [5.0, 0.0, -0.9, *CAR, 0.0, 0.0, 0.0])
    assert b.propose(torch.tensor([[5.5, 0.5]]), eye, 0.1, GRID) is None  # a fresh agent 0.7 m away: it is seen
    assert len(b.propose(torch.tensor([[9.0, 0.0]]), eye, 0.1, GRID)) == 1  # 4 m away: another object
    assert b.propose(torch.zeros(0, 2), eye, 3.5, GRID) is None  # unseen for 3.5 s > recall_max_age
    store_one(b, [5.0, 0.0, -0.9, *CAR, 0.0, 0.0, 0.0], age=2.5)  # a recalled object carries its age on
    assert b.propose(torch.zeros(0, 2), eye, 0.4, GRID) is not None
    assert b.propose(torch.zeros(0, 2), eye, 0.6, GRID) is None
    store_one(b, [60.0, 0.0, -0.9, *CAR, 0.0, 0.0, 0.0])
    assert b.propose(torch.zeros(0, 2), eye, 0.1, GRID) is None  # off the grid


def test_store_keeps_the_confident_best_first_and_propose_caps_at_recall():
    b = bank(recall=2, recall_min_score=0.3, recall_decay=1.0)
    scores = torch.tensor([0.2, 0.9, 0.5, 0.7])
    logits = torch.stack([torch.logit(scores), torch.full((4,), -9.0)], dim=1)
    boxes = torch.tensor([[float(i) * 5, 0.0, -0.9, *CAR, 0.0, 0.0, 0.0] for i in range(4)])
    b.store(torch.randn(4, 8), boxes, logits, torch.zeros(4), torch.eye(4), 0.0)
    assert len(b) == 3  # 0.2 < recall_min_score
    rec = b.propose(torch.zeros(0, 2), torch.eye(4), 0.1, GRID)
    assert rec.scores[:, 0].tolist() == pytest.approx([0.9, 0.7])
    assert rec.boxes[:, 0].tolist() == [5.0, 15.0]
    b.reset()
    assert len(b) == 0 and b.propose(torch.zeros(0, 2), torch.eye(4), 0.2, GRID) is None


def test_encode_codes_inverts_decode_codes(small_config):
    config = small_config("none")
    box = torch.tensor([[3.3, -7.1, -0.9, 1.9, 4.5, 1.6, 2.5, 1.0, -3.0], [-12.0, 12.5, 0.0, 0.6, 0.6, 1.7, -1.0, 0, 0]])
    cells, code = encode_codes(box, config)
    assert torch.allclose(decode_codes(code[None], cells[None], config)[0], box, atol=1e-5)


@pytest.mark.parametrize("options", [{"recall": -1}, {"recall_min_score": 1.0}, {"recall_decay": 0.0}])
def test_bad_recall_options_are_refused(options):
    with pytest.raises(ConfigError, match=next(iter(options))):
        MemoryConfig(**options)


def test_recalled_slots_are_matched_against_hidden_boxes_too(small_config):
    config = small_config("none")
    visible = Boxes(center=[[2.0, 0.0, -1.0]], size=[CAR], yaw=[0.0], label=[0])
    every = Boxes(center=[[2.0, 0.0, -1.0], [8.0, 0.0, -1.0]], size=[CAR, CAR], yaw=[0.0, 0.0], label=[0, 0])
    n = 3
    positions = torch.tensor([[[2.1, 0.0], [8.2, 0.0], [8.1, 0.1]]])
    cells, code = encode_codes(torch.cat([positions[0], torch.zeros(n, 7)], dim=1), config)
    agents = Agents(torch.zeros(1, n, 4), positions, torch.zeros(1, n, 10), torch.ones(1, n, dtype=torch.bool),
                    cells[None], code[None], torch.zeros(1, n, 9), torch.tensor([[False, False, True]]))
    targets = agent_targets(agents, [visible], config, [every])
    # The fresh agent at 8.2 m has no visible box; the recalled one at 8.1 m learns the hidden car.
    assert targets.matched.tolist() == [[True, False, True]]
    assert targets.classes[0, :, 0].tolist() == [1.0, 0.0, 1.0]


# --- the detector with recall ---------------------------------------------------------


def car_frame(t: int, hidden: bool, rng) -> Frame:
    """A frame with one parked car at (6, 3); ``hidden``: no points on it (still annotated)."""
    center = np.array([6.0, 3.0, GROUND_Z + CAR[2] / 2])
    w, l, h = CAR
    ground = np.concatenate([rng.uniform(-12.8, 12.8, (1500, 2)), np.full((1500, 1), GROUND_Z)], axis=1)
    parts = [ground]
    if not hidden:
        local = rng.uniform(-0.5, 0.5, (400, 3)) * np.array([l, w, h])
        local[:100, 0], local[100:200, 1], local[200:300, 2] = l / 2, w / 2, h / 2
        parts.append(local + center)
    xyz = np.concatenate(parts)
    points = np.concatenate([xyz, np.full((len(xyz), 1), 50.0), np.zeros((len(xyz), 1))], axis=1)
    boxes = Boxes(center=[center], size=[CAR], yaw=[0.0], label=[0], num_points=[0 if hidden else 400])
    return Frame(points=points.astype(np.float32), timestamp=t * 500_000, ego_to_global=np.eye(4),
                 lidar_to_ego=np.eye(4), sample_token=f"car{t}{hidden}", scene_token="scene-car", frame_index=t,
                 boxes=boxes)


def recall_model(small_config, **options) -> EnhancedHOPE:
    torch.manual_seed(0)
    memory = MemoryConfig(**{"recall": 4, "recall_min_score": 0.05, **options})
    return EnhancedHOPE(dataclasses.replace(small_config("none"), memory=memory))


def test_a_kept_object_is_reported_when_the_head_no_longer_sees_it(small_config):
    rng = np.random.default_rng(0)
    # An untrained head has weak peaks everywhere: a tiny radius keeps them from standing for the car.
    model = recall_model(small_config, recall_radius=0.01).eval()
    first, hidden = car_frame(0, False, rng), car_frame(1, True, rng)
    dets = model.predict([first])
    assert dets[0].recalled is not None and not dets[0].recalled.any()  # nothing to recall in a first frame
    # What an earlier frame reported (here: put in the bank by hand, as a trained head would).
    store_one(model.memory.recall, [6.0, 3.0, -1.0, *CAR, 0.0, 0.0, 0.0], t=0.0, score=0.95)
    det = model.predict([hidden])[0]
    near = np.flatnonzero(np.linalg.norm(det.boxes.center[:, :2] - [6.0, 3.0], axis=1) < 0.5)
    best = near[np.argmax(det.boxes.score[near])]
    assert det.recalled[best] and det.boxes.score[best] == pytest.approx(0.95 * 0.9 ** 0.5, abs=0.01)
    model.reset()
    assert len(model.memory.recall) == 0


def test_recall_off_leaves_the_memory_as_it_was(small_config, tiny_dataroot):
    rng = np.random.default_rng(1)
    frames = [car_frame(0, False, rng), car_frame(1, True, rng)]
    torch.manual_seed(0)
    plain = EnhancedHOPE(dataclasses.replace(small_config("none"), memory=MemoryConfig())).eval()
    assert plain.memory.recall is None
    dets = plain.predict(frames)
    assert all(d.recalled is None for d in dets)


def test_training_teaches_recalled_slots_to_keep_a_hidden_car(small_config):
    """Clips of (car seen, car hidden): after training, the hidden frame reports the car, recalled."""
    rng = np.random.default_rng(2)
    clips = [[car_frame(2 * i, False, rng), car_frame(2 * i + 1, True, rng)] for i in range(4)]
    model = recall_model(small_config)
    optim = torch.optim.AdamW(model.parameters(), lr=3e-3)
    model.train()
    for step in range(150):
        clip = clips[step % len(clips)]
        batch = dataclasses.replace(collate_frames(clip), clip_length=2)
        loss = model.training_loss(batch, route=2)["loss"]
        optim.zero_grad()
        loss.backward()
        optim.step()
    assert model.memory.recall.age_embed.weight.abs().sum() > 0  # the recall's own weights learned
    model.eval()
    seen, hidden = model.predict([car_frame(100, False, rng), car_frame(101, True, rng)])
    assert len(seen.boxes) and not seen.recalled[np.argmax(seen.boxes.score)]
    near = np.linalg.norm(hidden.boxes.center[:, :2] - [6.0, 3.0], axis=1) < 1.0
    assert near.any() and hidden.recalled[near].all() and hidden.boxes.score[near].max() > 0.3


def test_flops_count_the_recalled_slots(small_config):
    from ehope.model.flops import count_flops

    config = small_config("none").resolved()
    memory = MemoryConfig(dim=config.agents.dim)
    plain = count_flops(config, 2, 20000, 3000, memory=memory)
    recall = count_flops(config, 2, 20000, 3000, memory=dataclasses.replace(memory, recall=8))
    slots = config.agents.num_agents
    assert "memory.recall" in recall.stages and "memory.recall" not in plain.stages
    assert recall.stages["box_head"].total == pytest.approx(plain.stages["box_head"].total * (slots + 8) / slots)
    assert recall.total > plain.total


def test_recall_can_be_turned_off_or_on_for_the_same_weights(small_config, tmp_path):
    from ehope.engine.checkpoint import save_weights
    from ehope.engine.inference import load_model

    trained = recall_model(small_config)
    torch.nn.init.normal_(trained.memory.recall.age_embed.weight)
    path = save_weights(tmp_path / "recall", trained, trained.config)
    off, config, _ = load_model(path, recall=0)
    assert off.memory.recall is None and config.memory.recall == 0
    assert torch.equal(off.memory.stm.to_q.weight, trained.memory.stm.to_q.weight)
    same, _, _ = load_model(path)
    assert torch.equal(same.memory.recall.age_embed.weight, trained.memory.recall.age_embed.weight)
    # Weights that never had a recall: its own part starts fresh (zero: the kept token as it was).
    plain = EnhancedHOPE(dataclasses.replace(small_config("none"), memory=MemoryConfig()))
    on, config, _ = load_model(save_weights(tmp_path / "plain", plain, plain.config), recall=6)
    assert config.memory.recall == 6 and on.memory.recall.age_embed.weight.abs().sum() == 0
    no_memory = EnhancedHOPE(small_config("none"))
    with pytest.raises(ConfigError, match="no episodic memory"):
        load_model(save_weights(tmp_path / "none", no_memory, no_memory.config), recall=4)
    with pytest.raises(ConfigError, match="--recall -1"):
        load_model(path, recall=-1)
