"""ONNX export (ehope.engine.export) and its onnxruntime runner against eager PyTorch.

A small GHN + memory model is exported once per module (all three routes); frames come from
the tiny embedded-world dataroot. Parity: head maps within 1e-4 per route, and the same
decoded boxes (count, labels, centres, scores) through the Python parts around the graphs.
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import pytest
import torch
from torch import nn

pytest.importorskip("onnx", reason="ONNX export needs the 'export' extra (onnx, onnxscript, onnxruntime)")
pytest.importorskip("onnxscript", reason="ONNX export needs the 'export' extra (onnx, onnxscript, onnxruntime)")
pytest.importorskip("onnxruntime", reason="ONNX export needs the 'export' extra (onnx, onnxscript, onnxruntime)")

from ehope.data import NuScenesFrames
from ehope.engine.checkpoint import save_weights
from ehope.engine.export import (
    MANIFEST,
    Float64StatsGroupNorm,
    export_onnx,
    exportable,
    fingerprint,
    graph_file,
)
from ehope.engine.onnx_runtime import OnnxDetector
from ehope.errors import ConfigError
from ehope.io import OutputExistsError
from ehope.lid.router import ROUTE_NAMES
from ehope.model.config import InteractionConfig, MemoryConfig
from ehope.model.detector import EnhancedHOPE
from ehope.structures import Frame

HEAD_TOL = 1e-4  # issue 21: max abs diff on the head maps


@pytest.fixture(scope="module")
def model(small_config):
    torch.manual_seed(0)
    # A GHN of few rounds and narrow subspaces: each round and column is one more unrolled piece of
    # the graph and of the export's time; the deep shipped routes are checked by `ehope bench onnx`,
    # and tests/test_export_ghn.py checks the graph's GHN against the eager one on deeper routes.
    ghn = InteractionConfig(kind="ghn", options={"n": 32, "routes": [[1, 4], [2, 8], [3, 8]]})
    config = dataclasses.replace(small_config("ghn"), memory=MemoryConfig(), interaction=ghn)
    m = EnhancedHOPE(config).eval()
    # Make the head see something: an untrained heatmap bias is a flat map of ties.
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return m


@pytest.fixture(scope="module")
def graphs(model, tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "graphs"
    paths = export_onnx(model, out)
    return out, paths


@pytest.fixture(scope="module")
def frames(tiny_dataroot):
    data = NuScenesFrames(tiny_dataroot, "v1.0-ehope", split="synth_val")
    return [data[i] for i in range(3)]


def test_group_norm_equivalent_is_group_norm():
    torch.manual_seed(1)
    norm = nn.GroupNorm(4, 16)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    x = torch.relu(torch.randn(2, 16, 32, 32)) * (torch.rand(2, 1, 32, 32) < 0.1) * 20.0  # sparse, like a BEV image
    with torch.no_grad():
        ref = norm.double()(x.double())
        norm.float()
        assert (Float64StatsGroupNorm(norm)(x).double() - ref).abs().max() < 1e-5
        assert (norm(x).double() - ref).abs().max() < 1e-5
    seq = nn.Sequential(nn.Conv2d(16, 16, 3), norm)
    copy_ = exportable(seq)
    assert isinstance(copy_[1], Float64StatsGroupNorm) and isinstance(seq[1], nn.GroupNorm)  # the original is untouched
    with torch.no_grad():
        assert torch.allclose(copy_(x), seq(x), atol=1e-5)


def test_manifest_lists_graphs_shapes_and_python_parts(model, graphs):
    out, paths = graphs
    assert [p.name for p in paths] == [graph_file(n) for n in ROUTE_NAMES] + ["box_head.onnx", MANIFEST]
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["routes"] == list(ROUTE_NAMES) and manifest["opset"] == 18
    assert manifest["fingerprint"] == fingerprint(model)
    assert set(manifest["in_python"]) == {"lid_routing", "memory", "decode", "tracker"}  # the GHN is in the graph
    assert all(manifest["graphs"][r]["interaction_in_graph"] for r in ROUTE_NAMES)
    assert "interaction" not in manifest["pipeline"]
    k, (w, h) = model.config.head.num_classes, model.config.head_grid
    route = manifest["graphs"]["deep"]
    assert route["inputs"] == [{"name": "points", "dtype": "float32", "shape": ["N", 5],
                                "meaning": route["inputs"][0]["meaning"]}]
    shapes = {o["name"]: o["shape"] for o in route["outputs"]}
    assert shapes["heatmap"] == [1, k, h, w] and shapes["regression"] == [1, 10, h, w]
    assert shapes["agent_features"] == [1, model.config.agents.num_agents, model.config.agents.dim]
    assert all(o["meaning"] for g in manifest["graphs"].values() for o in g["inputs"] + g["outputs"])
    assert [i["name"] for i in manifest["graphs"]["box_head"]["inputs"]] == [
        "refined", "agent_features", "agent_scores", "agent_cells", "agent_code"]


@pytest.mark.parametrize("route", [0, 1, 2])
def test_head_maps_match_eager(model, graphs, frames, route):
    runner = OnnxDetector(model, graphs[0])
    for frame in frames:
        pts = torch.as_tensor(frame.points)
        with torch.no_grad():
            fwd = model.forward_batch([pts], model._routing([frame], [pts], route, hard=True))
        got = runner.run_route(route, frame.points)
        assert (got.head.heatmap - fwd.head.heatmap).abs().max() <= HEAD_TOL
        assert (got.head.regression - fwd.head.regression).abs().max() <= HEAD_TOL
        # The same agents (top-L cells; tied scores may come in another order).
        assert set(got.agents.cells[0][got.agents.mask[0]].tolist()) == \
            set(fwd.agents.cells[0][fwd.agents.mask[0]].tolist())
        assert got.num_points == fwd.pillars.num_points > 0
        # The GHN inside the graph: the eager interaction of the graph's own agents.
        with torch.no_grad():
            want = model.interaction(got.agents.features, got.agents.positions, got.agents.mask, route)
        assert (got.interacted - want).abs().max() <= HEAD_TOL
        assert (want - got.agents.features).abs().max() > 1e-3  # the agents did interact


def _same_boxes(a, b):
    assert len(a) == len(b)
    np.testing.assert_array_equal(a.label, b.label)
    np.testing.assert_allclose(a.center, b.center, atol=1e-4)
    np.testing.assert_allclose(a.size, b.size, atol=1e-4)
    np.testing.assert_allclose(a.score, b.score, atol=1e-5)


@pytest.mark.parametrize("route", [0, 2])
def test_boxes_match_eager_through_memory(model, graphs, frames, route):
    runner = OnnxDetector(model, graphs[0])
    model.reset()
    eager = [model.predict([f], route=route)[0] for f in frames]  # the memory carries state frame to frame
    model.reset()
    got = runner.predict(frames, route=route)
    model.reset()
    assert sum(len(d.boxes) for d in eager) > 0
    for a, b in zip(eager, got):
        _same_boxes(a.boxes, b.boxes)
        assert a.route == b.route == route
        assert np.isclose(a.sensor_noise, b.sensor_noise)
        assert torch.allclose(a.agent_features, b.agent_features, atol=1e-4)


def test_blank_and_short_frames(model, graphs, frames):
    runner = OnnxDetector(model, graphs[0])
    f = frames[0]
    blank = dataclasses.replace(f, points=np.zeros((0, 5), np.float32), scene_token="blank")
    four = dataclasses.replace(f, points=np.ascontiguousarray(f.points[:, :4]), scene_token="four")
    for frame in (blank, four):
        model.reset()
        a = model.predict([frame], route=1)[0]
        model.reset()
        b = runner.predict([frame], route=1)[0]
        _same_boxes(a.boxes, b.boxes)
    assert len(b.boxes) > 0 and len(a.boxes) > 0
    model.reset()


def test_refuses_to_overwrite_and_other_weights(model, graphs, tmp_path):
    out, _ = graphs
    with pytest.raises(OutputExistsError):
        export_onnx(model, out)
    with pytest.raises(ConfigError, match="route"):
        export_onnx(model, tmp_path / "x", routes=["deepest"])
    with pytest.raises(ConfigError, match="opset"):
        export_onnx(model, tmp_path / "y", opset=13)
    other = EnhancedHOPE(model.config).eval()
    with pytest.raises(ConfigError, match="other weights"):
        OnnxDetector(other, out)
    with pytest.raises(ConfigError, match="manifest"):
        OnnxDetector(model, tmp_path)


def test_export_command_one_route(model, tmp_path, capsys):
    from ehope.commands import export as cmd

    ckpt = save_weights(tmp_path / "small", model, model.config)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    out = tmp_path / "graphs"
    (out).mkdir()
    (out / "stale.txt").write_text("x")
    args = parser.parse_args(["--checkpoint", str(ckpt), "--out", str(out), "--routes", "shallow"])
    with pytest.raises(OutputExistsError):
        cmd.run(args)
    args = parser.parse_args(["--checkpoint", str(ckpt), "--out", str(out), "--routes", "shallow", "--force",
                              "--threads", "1"])
    assert cmd.run(args) == 0
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["routes"] == ["shallow"] and set(manifest["graphs"]) == {"shallow", "box_head"}
    loaded = EnhancedHOPE.from_pretrained(ckpt)
    runner = OnnxDetector(loaded, out)
    with pytest.raises(ConfigError, match="not exported"):
        runner.run_route(2, np.zeros((3, 5), np.float32))
    frame = Frame(points=np.zeros((5, 5), np.float32), timestamp=0, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4))
    assert runner.predict([frame], route=0)[0].route == 0
    assert "wrote" in capsys.readouterr().out


def test_bench_onnx_reports_both_runtimes(model, graphs, tiny_dataroot, tmp_path, capsys):
    from ehope.commands.bench import onnx as bench

    ckpt = save_weights(tmp_path / "small", model, model.config)
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "onnx.json"
    args = parser.parse_args(["--checkpoint", str(ckpt), "--graphs", str(graphs[0]), "--dataroot", str(tiny_dataroot),
                              "--split", "synth_val", "--routes", "shallow,deep", "--frames", "2", "--warmup", "1",
                              "--threads", "1", "--out", str(out)])
    assert bench.run(args) == 0
    result = json.loads(out.read_text())
    assert [(r["route"], r["threads"]) for r in result["results"]] == [("shallow", 1), ("deep", 1)]
    for row in result["results"]:
        assert row["frames"] == 2 and row["frames_with_same_boxes"] == 2
        assert max(row["max_abs_diff"].values()) <= HEAD_TOL and set(row["max_abs_diff"]) == {
            "heatmap", "regression", "interacted"}
        for key in ("eager_frame", "onnx_frame", "eager_network", "onnx_network"):
            assert 0 < row[key]["median_ms"] <= row[key]["p95_ms"]
    assert "onnx graph" in capsys.readouterr().out


def test_row_scatter_operator_equals_the_encoder_reduction(tmp_path):
    """The pillar encoder's per-pillar reductions (point counts, sums, the max-pool) are exported
    as one whole-row ScatterND each (``scatter_rows_op``): the same values as eager, duplicates
    reduced, untouched rows kept."""
    import onnx
    import onnxruntime as ort

    from ehope.engine.export import _to_onnx, scatter_rows_op
    from ehope.model.pillars import scatter_rows

    class Reductions(nn.Module):
        def forward(self, index, src):
            base = torch.zeros(7, src.shape[1]) - 0.25
            return (scatter_rows_op(base, index, src, "amax"), scatter_rows_op(base, index, src, "sum"),
                    scatter_rows_op(torch.zeros(7, dtype=torch.long), index, torch.ones_like(index), "sum"))

    g = torch.Generator().manual_seed(0)
    index, src = torch.tensor([3, 0, 3, 5, 3, 0, 6, 6, 6, 1]), torch.randn(10, 4, generator=g)
    n = torch.export.Dim("n", min=2)
    data = _to_onnx(Reductions(), (index, src), ["index", "src"], ["amax", "sum", "count"],
                    {"index": {0: n}, "src": {0: n}}, 18)
    assert {node.op_type for node in onnx.load_model_from_string(data).graph.node} >= {"ScatterND"}
    assert "ScatterElements" not in {node.op_type for node in onnx.load_model_from_string(data).graph.node}
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    for rows, values in ((index, src), (torch.tensor([2, 2, 2, 2]), -torch.rand(4, 4, generator=g))):
        got = session.run(None, {"index": rows.numpy(), "src": values.numpy()})
        base = torch.zeros(7, 4) - 0.25
        want = (scatter_rows(base, rows, values, "amax"), scatter_rows(base, rows, values, "sum"),
                scatter_rows(torch.zeros(7, dtype=torch.long), rows, torch.ones_like(rows), "sum"))
        assert np.array_equal(got[0], want[0].numpy()) and np.array_equal(got[2], want[2].numpy())
        assert np.allclose(got[1], want[1].numpy(), atol=1e-6)
        assert torch.equal(scatter_rows_op(base, rows, values, "amax"), want[0])


def test_route_graphs_run_on_one_intra_op_thread(model, graphs, frames):
    """With two intra-op threads onnxruntime's route graphs are not the same from run to run
    (docs/export.md, "Threads"): the runner gives them one, whatever ``threads`` says."""
    runner = OnnxDetector(model, graphs[0], threads=2)
    options = {name: s.get_session_options() for name, s in runner.sessions.items()}
    assert all(options[r].intra_op_num_threads == 1 for r in ROUTE_NAMES)
    assert options["box_head"].intra_op_num_threads == 2
    first = runner.run_route(1, frames[0].points)
    again = runner.run_route(1, frames[0].points)
    assert torch.equal(first.head.heatmap, again.head.heatmap) and torch.equal(first.interacted, again.interacted)


def test_a_model_with_recall_runs_through_the_graphs(model, graphs, frames):
    """With the memory's recall on, the box head runs (eager) inside the memory's loop; the
    runner takes its output and its recall slots, and still gives eager's boxes."""
    config = dataclasses.replace(model.config, memory=dataclasses.replace(model.config.memory, recall=4,
                                                                            recall_min_score=0.0))
    recalling = EnhancedHOPE(config).eval()
    missing, _ = recalling.load_state_dict(model.state_dict(), strict=False)
    assert missing and all(name.startswith("memory.recall.") for name in missing)
    runner = OnnxDetector(recalling, graphs[0])  # the graphs hold the same weights (fingerprint)
    sequence = [dataclasses.replace(f, scene_token="one") for f in frames]
    recalling.reset()
    eager = [recalling.predict([f], route=0)[0] for f in sequence]
    recalling.reset()
    got = runner.predict(sequence, route=0)
    recalling.reset()
    assert sum(len(d.boxes) for d in eager) > 0
    for a, b in zip(eager, got):
        _same_boxes(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.recalled, b.recalled)
    assert any(d.recalled.any() for d in got[1:])  # later frames did recall
