"""Unit tests of the detector's parts: config, pillars, backbone routing, targets, losses, decoding."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ehope.errors import ConfigError
from ehope.model.agents import AgentBoxHead, AgentEncoder
from ehope.model.backbone import BEVBackbone
from ehope.model.class_stats import (
    CLASS_MEAN_SIZE,
    EGO_BODY_HALF_WIDTH,
    EGO_BODY_X,
    class_size_bounds,
)
from ehope.model.config import (
    BackboneConfig,
    EHopeConfig,
    HeadConfig,
    config_from_dict,
    load_config,
)
from ehope.model.decode import (
    bound_boxes,
    boxes_from_tensors,
    circle_nms,
    decode_codes,
    find_peaks,
)
from ehope.model.head import CODE_SIZE, CenterHead, HeadOutput
from ehope.model.losses import focal_heatmap_loss, gather_cells, masked_l1_loss
from ehope.model.pillars import PillarEncoder
from ehope.model.targets import (
    build_targets,
    draw_gaussian,
    encode_boxes,
    gaussian_radius,
)
from ehope.structures import DETECTION_CLASSES, Boxes, Frame


# ---------------------------------------------------------------- config
def test_shipped_configs_load():
    tiny = load_config("ehope_tiny")
    assert tiny.pillars.grid_size == (128, 128)
    assert tiny.head_grid == (64, 64) and tiny.head_cell == (1.6, 1.6)
    v2 = load_config("ehope_tiny_v2")  # the v2 detector: head on the pillar grid
    assert v2.head_grid == (128, 128) and v2.head_cell == (0.8, 0.8) and v2.memory is not None
    big = load_config("ehope_nuscenes")
    assert big.pillars.grid_size == (512, 512) and big.pillars.pillar_size == [0.2, 0.2]
    assert config_from_dict(tiny.to_dict()) == tiny  # checkpoints store to_dict()
    assert tiny.memory is not None and tiny.memory.dim is None  # the memory is part of the model config
    assert tiny.resolved().memory.dim == tiny.agents.dim and tiny.resolved().agents == tiny.agents


def test_memory_section_absent_or_null_means_no_memory(tmp_path):
    for text in ("name: x\n", "memory: null\n"):
        (tmp_path / "m.yaml").write_text(text)
        assert load_config(tmp_path / "m.yaml").memory is None
    (tmp_path / "m.yaml").write_text("agents: {dim: 32}\nmemory: {heads: 2}\n")
    cfg = load_config(tmp_path / "m.yaml")
    assert cfg.memory.heads == 2 and cfg.resolved().memory.dim == 32


@pytest.mark.parametrize("text, message", [
    ("pillars: {chanels: 8}", "unknown key"),
    ("bogus: 1", "unknown key"),
    ("pillars: {channels: -4}", "channels"),
    ("pillars: {channels: 4.5}", "expected an integer"),
    ("pillars: {pillar_size: [0.7, 0.7]}", "does not divide"),
    ("backbone: {blocks: [[2, 1, 1], [1, 1, 1], [3, 3, 3]]}", "non-decreasing"),
    ("backbone: {blocks: [[1, 1, 1], [2, 2, 2]]}", "3 routes"),
    ("interaction: {kind: gnn}", "kind must be one of"),
    ("routing: {mode: always}", "mode must be one of"),
    ("decode: {nms_radius: [1, 2]}", "nms_radius"),
    ("decode: {physical_bounds: 1}", "physical_bounds"),
    ("head: {velocity: 1}", "true/false"),
    ("memory: {horizn: 5}", "unknown key"),
    ("memory: {heads: 0}", "heads must be >= 1"),
    ("memory: {dim: 48}", "memory.dim=48 must equal agents.dim"),
    ("memory: 3", "expected a mapping"),
    ("- a list", "mapping"),
])
def test_config_errors_name_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as err:
        load_config(path)
    assert str(path) in str(err.value)


def test_config_missing_and_invalid_yaml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    (tmp_path / "x.yaml").write_text("pillars: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "x.yaml")


# ---------------------------------------------------------------- pillars
def test_pillar_features_and_scatter(small_config):
    cfg = small_config()
    enc = PillarEncoder(cfg.pillars)
    seen = {}
    enc.linear.register_forward_hook(lambda m, i, o: seen.update(x=i[0].detach()))
    # Two points in pillar (ix, iy) = (35, 32), one in (0, 0), one out of range (dropped).
    pts = torch.tensor([[1.3, 0.1, 0.0, 255.0, 0.0],
                        [1.5, 0.3, 1.0, 0.0, 0.5],
                        [-12.7, -12.7, 0.0, 0.0, 0.0],
                        [20.0, 0.0, 0.0, 0.0, 0.0]])
    bev, pillars = enc([pts])
    x = seen["x"]
    assert x.shape == (3, 10) and pillars.num_points == 3
    # offsets to the pillar mean and to the pillar centre (cell centre x = -12.8 + 35.5 * 0.4 = 1.4)
    assert torch.allclose(x[0, 5:8], torch.tensor([-0.1, -0.1, -0.5]), atol=1e-5)
    assert torch.allclose(x[0, 8:10], torch.tensor([1.3 - 1.4, 0.1 - 0.2]), atol=1e-5)
    assert torch.isclose(x[0, 3], torch.tensor(1.0)) and torch.isclose(x[1, 4], torch.tensor(0.5))
    assert bev.shape == (1, 16, 64, 64)
    nonzero = bev.abs().sum(1)[0].nonzero().tolist()
    assert sorted(nonzero) == [[0, 0], [32, 35]]  # (row = iy, col = ix)
    assert torch.equal(bev[0, :, 32, 35], pillars.features[pillars.cell.tolist().index([35, 32])])
    assert enc.embed(pts).shape == (2, 16)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000))
def test_pillars_invariant_to_point_order(small_config, seed):
    rng = np.random.default_rng(seed)
    pts = torch.from_numpy(np.concatenate([rng.uniform(-13, 13, (200, 3)), rng.uniform(0, 255, (200, 2))], 1).astype(np.float32))
    enc = PillarEncoder(small_config().pillars)
    perm = torch.from_numpy(rng.permutation(200))
    with torch.no_grad():
        assert torch.allclose(enc([pts])[0], enc([pts[perm]])[0], atol=1e-5)


# ---------------------------------------------------------------- backbone routing
def test_backbone_runs_only_its_path_and_paths_share_weights(small_config):
    cfg = small_config()
    bb = BEVBackbone(16, cfg.backbone)
    calls = []
    for s, stage in enumerate(bb.stages):
        for i, block in enumerate(stage.blocks):
            block.register_forward_hook(lambda m, inp, out, key=(s, i): calls.append(key))
    x = torch.randn(2, 16, 64, 64)
    outs = []
    for route in range(3):
        calls.clear()
        outs.append(bb(x, route))
        expected = [(s, i) for s, n in enumerate(cfg.backbone.blocks[route]) for i in range(n)]
        assert calls == expected
    assert outs[0].shape == outs[2].shape == (2, bb.out_channels, 32, 32)
    assert not torch.allclose(outs[0], outs[2])
    # A one-hot mixture is exactly that route's path.
    for route in range(3):
        gate = torch.nn.functional.one_hot(torch.tensor([route, route]), 3).float()
        assert torch.allclose(bb.forward_mixed(x, gate), outs[route], atol=1e-5)


# ---------------------------------------------------------------- targets
def test_gaussian_radius_hand_computed():
    # 4 x 2 cells, overlap 0.1: the smallest of the three CornerNet roots.
    h, w, o = 4.0, 2.0, 0.1
    r1 = (6 + math.sqrt(36 - 4 * 8 * 0.9 / 1.1)) / 2
    r2 = (12 + math.sqrt(144 - 16 * 0.9 * 8)) / 2
    r3 = (-1.2 + math.sqrt(1.44 + 4 * 0.4 * 0.9 * 8)) / 2
    assert gaussian_radius(h, w, o) == pytest.approx(min(r1, r2, r3))
    assert gaussian_radius(h, w, o) == pytest.approx(r3)


def test_draw_gaussian_peak_and_symmetry():
    hm = torch.zeros(9, 9)
    draw_gaussian(hm, 4, 4, 2)
    assert hm[4, 4] == 1.0 and hm.max() == 1.0
    assert torch.allclose(hm, hm.flip(0)) and torch.allclose(hm, hm.T)
    assert hm[4, 7] == 0 and hm[4, 6] > 0  # radius 2
    draw_gaussian(hm, 0, 0, 2)  # clipped at the border, max-merged
    assert hm[0, 0] == 1.0 and hm[4, 4] == 1.0


def test_build_targets_places_centres_and_codes(small_config):
    cfg = small_config()  # head: 32 x 32 cells of 0.8 m from -12.8
    boxes = Boxes(center=[[1.0, -2.0, -1.0], [50.0, 0.0, 0.0]], size=[[2.0, 4.0, 1.5]] * 2, yaw=[0.5, 0.0],
                  label=[2, 0], velocity=[[1.0, -1.0], [0, 0]])
    t = build_targets([boxes], cfg)
    ix, iy = int((1.0 + 12.8) / 0.8), int((-2.0 + 12.8) / 0.8)  # 17, 13
    assert t.heatmap[0, 2, iy, ix] == 1.0 and t.heatmap[0, 2].eq(1).sum() == 1
    assert t.heatmap[0, 0].sum() == 0  # the box outside the grid is dropped
    assert t.mask[0].sum() == 1 and t.index[0, 0] == iy * 32 + ix and t.label[0, 0] == 2
    expected = [(1.0 + 12.8) / 0.8 - ix, (-2.0 + 12.8) / 0.8 - iy, -1.0, math.log(2), math.log(4), math.log(1.5),
                math.sin(0.5), math.cos(0.5), 1.0, -1.0]
    assert torch.allclose(t.code[0, 0], torch.tensor(expected), atol=1e-5)


@settings(max_examples=50, deadline=None)
@given(st.floats(-12.7, 12.7), st.floats(-12.7, 12.7), st.floats(-2, 2), st.floats(0.3, 15), st.floats(0.3, 15),
       st.floats(0.3, 5), st.floats(-3.14, 3.14))
def test_encode_decode_roundtrip(small_config, x, y, z, w, l, h, yaw):
    cfg = small_config()
    boxes = Boxes(center=[[x, y, z]], size=[[w, l, h]], yaw=[yaw], label=[0], velocity=[[0.5, -0.25]])
    cells, codes, inside = encode_boxes(boxes, cfg)
    assert inside.all()
    flat = torch.tensor([[cells[0, 1] * cfg.head_grid[0] + cells[0, 0]]])
    dec = decode_codes(torch.from_numpy(codes).float()[None], flat, cfg)[0, 0].double()
    assert torch.allclose(dec[:6], torch.tensor([x, y, z, w, l, h], dtype=torch.float64), atol=1e-4, rtol=1e-4)
    assert abs(math.remainder(float(dec[6]) - yaw, 2 * math.pi)) < 1e-4
    assert torch.allclose(dec[7:], torch.tensor([0.5, -0.25], dtype=torch.float64))


# ---------------------------------------------------------------- losses
def test_focal_loss_hand_computed():
    logits = torch.tensor([[[[0.0, 2.0]]]])  # p = 0.5 at a positive, sigmoid(2) at a negative with target 0.5
    target = torch.tensor([[[[1.0, 0.5]]]])
    p = torch.sigmoid(torch.tensor(2.0))
    expected = -(math.log(0.5) * 0.25) - (torch.log(1 - p) * p**2 * 0.5**4)
    assert torch.isclose(focal_heatmap_loss(logits, target), expected)
    # No positives: normalised by 1, and a confident correct map costs ~0.
    assert focal_heatmap_loss(torch.full((1, 1, 4, 4), -20.0), torch.zeros(1, 1, 4, 4)) < 1e-12


def test_masked_l1_and_gather():
    pred = torch.tensor([[[1.0, 2.0], [5.0, 5.0]]])
    target = torch.tensor([[[0.0, 0.0], [0.0, 0.0]]])
    mask = torch.tensor([[True, False]])
    assert masked_l1_loss(pred, target, mask, torch.tensor([1.0, 0.5])) == pytest.approx(2.0)
    fmap = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(1, 2, 3, 4)
    assert gather_cells(fmap, torch.tensor([[5, 0]])).tolist() == [[[5.0, 17.0], [0.0, 12.0]]]


# ---------------------------------------------------------------- decoding
def test_circle_nms_hand_case():
    centers = torch.tensor([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0], [3.2, 0.1], [10.0, 0.0]])
    scores = torch.tensor([0.9, 0.95, 0.3, 0.8, 0.1])
    assert circle_nms(centers, scores, 1.0).tolist() == [1, 3, 4]
    assert circle_nms(centers, scores, 0.0).tolist() == [1, 0, 3, 2, 4]
    assert circle_nms(centers, scores, 100.0).tolist() == [1]


def test_find_peaks_recovers_planted_peaks():
    logits = torch.full((1, 10, 16, 16), -10.0)
    for cls, (iy, ix), s in [(0, (3, 4), 5.0), (5, (10, 12), 3.0), (9, (3, 5), 1.0)]:
        logits[0, cls, iy, ix] = s
    peaks = find_peaks(logits, 3)
    assert peaks.cells[0, :2].tolist() == [3 * 16 + 4, 10 * 16 + 12]  # (3, 5) is next to a stronger peak
    assert peaks.label[0, :2].tolist() == [0, 5]
    assert peaks.is_peak[0, :2].all()
    # One maximum in a 3x3 map: every other cell sees it, so the other slots are filler.
    single = find_peaks(torch.tensor([[1.0, 2.0, 1.0], [2.0, 5.0, 2.0], [1.0, 2.0, 1.0]]).expand(1, 10, 3, 3), 5)
    assert single.cells[0, 0] == 4 and single.is_peak[0].tolist() == [True, False, False, False, False]


@pytest.mark.parametrize("bounded,x0", [(False, 0.0), (True, 10.0)])  # bounded: away from the ego's body
def test_boxes_from_tensors_nms_per_class_and_threshold(small_config, bounded, x0):
    cfg = small_config()
    box = torch.zeros(4, 9)
    box[:, 0] = torch.tensor([0.0, 0.2, 0.1, 5.0]) + x0
    box[:, 3:6] = 1.0
    score = torch.tensor([0.9, 0.8, 0.7, 0.05])
    label = torch.tensor([0, 0, 5, 0])
    boxes, idx = boxes_from_tensors(box, score, label, cfg, bounded=bounded)
    # box 1 is suppressed by box 0 (same class, 0.2 m), box 2 is another class, box 3 is below threshold
    assert idx.tolist() == [0, 2] and boxes.label.tolist() == [0, 5]
    assert boxes.score.tolist() == pytest.approx([0.9, 0.7])


# ---------------------------------------------------------------- regressions
# Each failed on the code before its fix: ``out_stride: 0`` was a ZeroDivisionError; a NaN time
# lag blanked a whole frame; ``head.velocity: false`` still let the box head regress velocity;
# bf16 peak finding made two agents of one confident object.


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


@pytest.mark.parametrize("velocity", [True, False])
def test_regression_at_cells_equals_the_dense_map(velocity):
    """The code at chosen cells, computed on those cells alone, is the dense map gathered there:
    corners and edges (the conv's zero padding), repeated and interior cells, batches of two."""
    torch.manual_seed(0)
    head = CenterHead(12, HeadConfig(channels=16, velocity=velocity)).eval()
    for p in head.parameters():
        torch.nn.init.normal_(p, std=0.3)
    h, w = 7, 9
    x = torch.randn(2, 12, h, w)
    cells = torch.tensor([[0, w - 1, (h - 1) * w, h * w - 1, 4 * w + 5, 4 * w + 5, w, 2 * w - 1],
                          [3, 10, 17, 24, 31, 38, 45, 62]])
    with torch.no_grad():
        out = head(x)
        sparse = out.code_at(cells)
        dense = out.regression
    assert sparse.shape == (2, 8, CODE_SIZE) and dense.shape == (2, CODE_SIZE, h, w)
    torch.testing.assert_close(sparse, gather_cells(dense, cells), rtol=1e-5, atol=1e-5)
    assert sparse.abs().max() > 0.1  # not all zero
    assert bool((sparse[..., 8:] == 0).all()) is (not velocity)
    # Gradients reach the branch's weights through the cells alone.
    out = head(x)
    out.code_at(cells).sum().backward()
    assert head.regression[0].weight.grad.abs().sum() > 0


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


# ---------------------------------------------------------------- physical bounds (issue 20)
def _holds_ego(boxes: Boxes) -> np.ndarray:
    """Per box: its footprint contains the ego origin, or its centre lies on the ego's body."""
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    x, y = boxes.center[:, 0], boxes.center[:, 1]
    along, across = -(c * x + s * y), s * x - c * y
    origin = (np.abs(along) <= boxes.size[:, 1] / 2) & (np.abs(across) <= boxes.size[:, 0] / 2)
    body = (x >= EGO_BODY_X[0]) & (x <= EGO_BODY_X[1]) & (np.abs(y) <= EGO_BODY_HALF_WIDTH)
    return origin | body


def test_class_size_bounds_follow_the_class_order_and_contain_the_means():
    b = class_size_bounds()
    assert b.mean.shape == b.low.shape == b.high.shape == (len(DETECTION_CLASSES), 3)
    assert np.allclose(b.mean[DETECTION_CLASSES.index("bus")], CLASS_MEAN_SIZE["bus"])
    assert (b.low < b.mean).all() and (b.mean < b.high).all() and (b.high < b.reject).all()
    # The decoded absurdities of issue 20 lie beyond the reject bound; a long bus does not.
    bus, car = DETECTION_CLASSES.index("bus"), DETECTION_CLASSES.index("car")
    assert (np.array([4.95, 49.5, 9.75]) > b.reject[bus]).any() and 25.0 > b.reject[car, 1]
    assert (np.array([2.55, 18.75, 3.2]) <= b.high[bus]).all()


def test_bound_boxes_hand_cases(small_config):
    cfg = small_config()  # z range [-3, 3]
    ped, car, bus, truck = (DETECTION_CLASSES.index(c) for c in ("pedestrian", "car", "bus", "truck"))
    rows = [  # x, y, z, w, l, h, yaw, vx, vy, label
        (20, 5, 0, 1.9, 4.5, 1.6, 0, 0, 0, car),  # 0 plain: unchanged
        (20, -5, 0, 1.9, 15.0, 1.6, 0, 0, 0, car),  # 1 too long, within reject: clamped
        (-20, 5, 0, 1.9, 25.0, 1.6, 0, 0, 0, car),  # 2 the 25 m car: dropped
        (30, 8, 0, 4.95, 49.5, 9.75, 0.3, 0, 0, bus),  # 3 the 49.5 m bus: dropped
        (10, 10, 0, 0.05, 0.05, 0.3, 0, 0, 0, ped),  # 4 tiny pedestrian: clamped up, kept
        (0.3, 0.1, 0, 0.7, 0.7, 1.7, 0, 0, 0, ped),  # 5 on the ego's body: dropped
        (-6, 0.5, 0, 2.5, 14.0, 3.0, 0.05, 0, 0, truck),  # 6 footprint holds the origin: dropped
        (3.0, 0.0, 0, 0.7, 0.7, 1.7, 0, 0, 0, ped),  # 7 centre on the bonnet: dropped
        (20, 20, 4.0, 1.9, 4.5, 1.6, 0, 0, 0, car),  # 8 above the grid: dropped
        (20, 25, float("nan"), 1.9, 4.5, 1.6, 0, 0, 0, car),  # 9 non-finite: dropped
        (-3.0, 0.0, 0, 0.7, 0.7, 1.7, 0, 0, 0, ped),  # 10 behind the rear bumper: kept
    ]
    t = torch.tensor([r[:9] for r in rows], dtype=torch.float64)
    label = torch.tensor([r[9] for r in rows])
    out, keep = bound_boxes(t, label, cfg)
    assert keep.tolist() == [True, True, False, False, True, False, False, False, False, False, True]
    b = class_size_bounds()
    assert torch.equal(out[0], t[0])
    assert out[1, 4].item() == pytest.approx(b.high[car, 1]) and torch.equal(out[1, 3:4], t[1, 3:4])
    assert np.allclose(out[4, 3:6].numpy(), b.low[ped])
    assert torch.equal(out[:, [0, 1, 2, 6, 7, 8]][keep], t[:, [0, 1, 2, 6, 7, 8]][keep])  # only sizes change


def test_bounds_change_nothing_inside_them_and_keep_nms(small_config):
    """Boxes well inside their bounds and away from the ego decode exactly as without bounds."""
    cfg = small_config()
    rng = np.random.default_rng(3)
    b = class_size_bounds()
    n = 60
    label = rng.integers(0, len(DETECTION_CLASSES), n)
    box = np.zeros((n, 9))
    box[:, 0], box[:, 1] = rng.uniform(5, 12, n) * rng.choice([-1, 1], n), rng.uniform(-12, 12, n)
    box[:, 3:6] = b.mean[label] * rng.uniform(0.8, 1.2, (n, 3))
    box[:, 6] = rng.uniform(-np.pi, np.pi, n)
    box[:, 3:6] = np.minimum(box[:, 3:6], np.abs(box[:, :1]) - 0.5)  # no footprint reaches the origin
    box[:, 3:6] = np.maximum(box[:, 3:6], b.low[label])
    score = torch.from_numpy(rng.uniform(0, 1, n)).float()
    args = (torch.from_numpy(box).float(), score, torch.from_numpy(label))
    on, idx_on = boxes_from_tensors(*args, cfg)
    off, idx_off = boxes_from_tensors(*args, cfg, bounded=False)
    assert idx_on.tolist() == idx_off.tolist() and len(on) > 10
    assert np.array_equal(on.size, off.size) and np.array_equal(on.center, off.center)


@pytest.mark.parametrize("num_points", [0, 1, 100])
def test_untrained_head_on_tiny_frames_gives_only_bounded_boxes(small_config, num_points):
    from ehope.model import detector

    torch.manual_seed(0)
    model = detector.EnhancedHOPE(small_config())
    with torch.no_grad():  # an untrained head that fires everywhere, 3 x 14 x 4 m: too long for most classes
        model.head.heatmap[-1].bias.fill_(3.0)
        model.head.regression[-1].bias[3:6] = torch.tensor([math.log(3.0), math.log(14.0), math.log(4.0)])
    rng = np.random.default_rng(num_points)
    pts = np.concatenate([rng.uniform(-6, 6, (num_points, 2)), rng.uniform(-1.5, 1, (num_points, 1)),
                          rng.uniform(0, 100, (num_points, 1)), np.zeros((num_points, 1))], 1).astype(np.float32)
    frame = Frame(points=pts, timestamp=0, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4), sample_token="t")
    boxes = model.predict([frame])[0].boxes
    if num_points == 0:
        assert len(boxes) == 0
        return
    b = class_size_bounds()
    assert len(boxes) > 0
    assert (boxes.size <= b.high[boxes.label] + 1e-6).all() and (boxes.size >= b.low[boxes.label] - 1e-6).all()
    assert not _holds_ego(boxes).any() and np.isfinite(boxes.center).all()
    # The same model without the bounds (decode.physical_bounds off) decodes oversized boxes and
    # boxes on the ego (so this test can fail).
    model.config.decode.physical_bounds = False
    model.reset()
    raw = model.predict([frame])[0].boxes
    assert (raw.size > b.high[raw.label]).any() and _holds_ego(raw).any()



def test_heading_from_motion_turns_only_fast_backward_boxes():
    import math

    import torch

    from ehope.model.decode import heading_from_motion

    # x y z w l h yaw vx vy: forward and fast / backward and fast / backward but slow / backward, at speed on y
    box = torch.tensor([[0, 0, 0, 2, 4, 1.5, 0.0, 10.0, 0.0],
                        [0, 0, 0, 2, 4, 1.5, math.pi, 10.0, 0.0],
                        [0, 0, 0, 2, 4, 1.5, math.pi, 0.5, 0.0],
                        [0, 0, 0, 2, 4, 1.5, -math.pi / 2, 0.0, 3.0]])
    out = heading_from_motion(box, 1.0)
    turned = torch.remainder(out[:, 6] - box[:, 6], 2 * math.pi)
    assert torch.allclose(turned, torch.tensor([0.0, math.pi, 0.0, math.pi]))
    assert torch.equal(out[:, :6], box[:, :6]) and torch.equal(out[:, 7:], box[:, 7:])
    forward = torch.cos(out[:, 6]) * out[:, 7] + torch.sin(out[:, 6]) * out[:, 8]
    assert bool((forward[[0, 1, 3]] > 0).all())  # every fast box now points where it goes
    assert torch.equal(heading_from_motion(box[:1], 1.0), box[:1])  # nothing to turn: the same tensor values


def test_heading_from_motion_option_is_checked(tmp_path):
    from ehope.errors import ConfigError
    from ehope.model import load_config

    p = tmp_path / "c.yaml"
    p.write_text("decode: {heading_from_motion: -1}\n")
    with pytest.raises(ConfigError, match="heading_from_motion"):
        load_config(p)
    p.write_text("decode: {heading_from_motion: 1.5}\n")
    assert load_config(p).decode.heading_from_motion == 1.5
    assert load_config("ehope_tiny").decode.heading_from_motion == 0.0  # off unless a config turns it on
