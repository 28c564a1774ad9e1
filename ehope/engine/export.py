"""The detector as ONNX graphs: one per route, plus the agent box head (docs/export.md).

Where the cut is, and why (paper Figure 2):

    points ─► [LID + router] ─► route r
      └─► graph route_<r>: PillarEncoder ─► BEVBackbone(r) ─► CenterHead ─► AgentEncoder (top-L peaks)
            ─► GHN of r (Eq. 2-3) ─► [EpisodicMemory] ─► graph box_head ─► [decode: threshold + circle NMS]

Brackets stay in Python (eager torch / numpy). Each route's graph takes one frame's raw points
and returns the head maps, the top-L agents and the agents after the route's interaction;
everything in it has a fixed shape except the point count, the pillar count (the occupied grid
cells) and the points in range. The GHN, whose eager module is a Python loop over
data-dependent hyperedge groups, enters the graph as ``export_ghn.GraphGHN``: the same
function with sorts, scatters and matmuls over the L agent slots. What is left out is left
out because it is not a fixed computation of tensors:

* the LID monitor and router pick *which* graph runs (a KD-tree TwoNN on sub-sampled points);
* the memory holds state across frames (STM ring buffer, test-time-trained LTM weights);
* decoding keeps a data-dependent number of boxes (greedy circle NMS per class);
* the interaction of the comparison rows (pairwise and Euclidean ablations, Transformer; no
  graph form is written for them): their route graphs end at the agents.

Graphs are exported with ``torch.export.export(strict=True)`` (strict: the pillar encoder
sizes tensors by the count of points in range, which the non-strict tracer refuses to
specialise) and translated by ``torch.onnx.export(dynamo=True)``; they run under
onnxruntime's CPU provider (``ehope.engine.onnx_runtime``). The manifest beside them lists
each graph's inputs and outputs with shapes and meaning, the opset, what stays in Python,
and a fingerprint of the exported weights that the runner checks against its model.
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ehope.engine.export_ghn import graph_interaction, stable_argsort_onnx
from ehope.errors import ConfigError
from ehope.io import atomic_write_bytes, atomic_write_json, check_writable, read_json
from ehope.lid.router import ROUTE_NAMES
from ehope.model.agents import Agents
from ehope.model.pillars import POINT_FEATURES, PillarEncoder, scatter_rows

MANIFEST = "manifest.json"
BOX_HEAD = "box_head"
DEFAULT_OPSET = 18  # the lowest opset the dynamo exporter emits; onnxruntime >= 1.14 runs it
POINT_COLUMNS = 5  # x, y, z, intensity, time lag: all the pillar encoder reads (POINT_FEATURES derive from them)
EXAMPLE_POINTS = 30_000  # the traced example frame's size (the point count stays dynamic)

# What each graph's tensors mean, by name (shapes come from the exported graph itself).
ROUTE_INPUTS = {"points": "one frame's LiDAR points, ego frame: x, y, z (m), intensity (0-255), time lag (s)"}
ROUTE_OUTPUTS = {
    "heatmap": "CenterHead class heatmaps, logits (1, num_classes, H, W)",
    "regression": "CenterHead box code per cell (1, 10, H, W): dx, dy, z, log w, log l, log h, sin, cos, vx, vy",
    "agent_features": "AgentEncoder tokens of the top-L peaks (1, L, dim), the interaction's input",
    "agent_positions": "agent centres (1, L, 2), ego frame metres (the GHN's hyperedges, the memory's ego-motion)",
    "agent_scores": "head class scores (sigmoid) at each agent's peak (1, L, num_classes)",
    "agent_mask": "which of the L agent slots are real peaks above agents.min_score (1, L)",
    "agent_cells": "flat head-grid cell of each agent, iy * W + ix (1, L)",
    "agent_code": "head box code at each agent's peak (1, L, 10)",
    "agent_boxes": "head boxes decoded at the peaks (1, L, 9): x, y, z, w, l, h, yaw, vx, vy",
    "num_points": "points inside the range that were encoded (0: a blank frame, whose boxes are dropped)",
    "interacted": "agent tokens after the route's interaction (GHN, Eq. 2-3) (1, L, dim), the memory's input; "
                  "absent where the interaction runs in Python (pairwise, Euclidean, Transformer)",
}
BOX_HEAD_INPUTS = {
    "refined": "agent tokens after interaction and memory (1, L, dim)",
    "agent_features": "agent tokens before interaction (route graph output) (1, L, dim)",
    "agent_scores": "route graph output (1, L, num_classes)",
    "agent_cells": "route graph output (1, L)",
    "agent_code": "route graph output (1, L, 10)",
}
BOX_HEAD_OUTPUTS = {
    "code": "refined box code per agent (1, L, 10)",
    "logits": "refined class logits per agent (1, L, num_classes)",
    "boxes": "refined boxes decoded (1, L, 9): x, y, z, w, l, h, yaw, vx, vy, ego frame",
}
IN_PYTHON = {
    "lid_routing": "LID monitor + router (Eq. 1): choose which route graph runs (KD-tree TwoNN on sub-sampled points)",
    "interaction": "only where the route graph has no 'interacted' output (pairwise, Euclidean, Transformer): "
                   "the route's interaction in eager torch on the graph's agent tokens",
    "memory": "EpisodicMemory (Eq. 4): state across frames (STM buffer, test-time-trained LTM), eager torch",
    "decode": "score threshold, per-class circle NMS and max_detections on the box head's output",
    "tracker": "HOPE tracker over the decoded boxes (not part of the detector)",
}


class Float64StatsGroupNorm(nn.Module):
    """``nn.GroupNorm`` with its mean and variance accumulated in float64, the rest in float32.

    Why: onnxruntime's CPU kernels for the graph's GroupNorm (InstanceNormalization or
    GroupNormalization, and a plain float ReduceMean alike) sum a group's ~10⁵ values in
    float32 one after another, and on the sparse BEV image that loses about 1e-5 of the
    activations' scale per norm, which the backbone's deep route lifts above 1e-4 on the
    head's logits; torch's kernel sums more carefully. Float64 statistics put the graph
    within float32 rounding of torch (tests/test_export.py checks both)."""

    def __init__(self, norm: nn.GroupNorm):
        super().__init__()
        self.num_groups, self.eps = norm.num_groups, norm.eps
        self.weight, self.bias = norm.weight, norm.bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c = x.shape[:2]
        groups = x.reshape(b, self.num_groups, -1)
        wide = groups.double()
        mean = wide.mean(dim=-1, keepdim=True)
        var = (wide - mean).square().mean(dim=-1, keepdim=True)
        y = ((groups - mean.float()) * torch.rsqrt(var + self.eps).float()).reshape(x.shape)
        shape = (1, c) + (1,) * (x.ndim - 2)
        return y * self.weight.reshape(shape) + self.bias.reshape(shape)


@torch.library.custom_op("ehope::scatter_rows", mutates_args=())
def scatter_rows_op(base: torch.Tensor, index: torch.Tensor, src: torch.Tensor, reduce: str) -> torch.Tensor:
    """``ehope.model.pillars.scatter_rows`` as one operator of the exported program, so that it
    becomes one ONNX ``ScatterND`` over whole rows (``_scatter_rows_onnx``)."""
    return scatter_rows(base, index, src, reduce)


@scatter_rows_op.register_fake
def _(base, index, src, reduce):
    return torch.empty_like(base)


def _scatter_rows_onnx(base, index, src, reduce: str):
    """ONNX for ``scatter_rows_op``: ``ScatterND`` with (N, 1) row indices and reduction add or max
    (opset 18). The default translation of the max-pool's ``scatter_reduce`` is ``ScatterElements``
    with an (N, C) index tensor, which onnxruntime runs one element at a time."""
    from onnxscript import opset18 as op

    return op.ScatterND(base, op.Unsqueeze(index, [-1]), src, reduction={"sum": "add", "amax": "max"}[reduce])


CUSTOM_TRANSLATIONS = {torch.ops.ehope.scatter_rows.default: _scatter_rows_onnx,
                       torch.ops.ehope.stable_argsort.default: stable_argsort_onnx}


def exportable(module: nn.Module) -> nn.Module:
    """A copy of ``module`` (sharing nothing with it) whose ``nn.GroupNorm`` layers are
    ``Float64StatsGroupNorm`` (the same function, exported without onnxruntime's float32 drift)
    and whose pillar encoders reduce rows with ``scatter_rows_op`` (the same values, one
    ``ScatterND`` each in the graph)."""
    module = copy.deepcopy(module)
    for parent in list(module.modules()):
        if isinstance(parent, PillarEncoder):
            parent.scatter_rows = scatter_rows_op
        for name, child in parent.named_children():
            if isinstance(child, nn.GroupNorm):
                setattr(parent, name, Float64StatsGroupNorm(child))
    return module


class RouteGraph(nn.Module):
    """One route's fixed-shape part: points (N, 5) → head maps and the top-L agents.

    The same modules as ``EnhancedHOPE.forward_batch`` for a batch of one frame, in the
    same order (copies, through ``exportable``), so the graph computes what eager inference
    computes."""

    def __init__(self, model: nn.Module, route: int):
        super().__init__()
        self.pillars, self.backbone, self.head = (exportable(m) for m in (model.pillars, model.backbone, model.head))
        self.agent_encoder = exportable(model.agent_encoder)
        self.route = int(route)
        # The GHN of the route as fixed-shape tensors (export_ghn.GraphGHN), or None: in Python.
        self.interaction = graph_interaction(copy.deepcopy(model.interaction), self.route)

    @property
    def output_names(self) -> list[str]:
        return [n for n in ROUTE_OUTPUTS if n != "interacted" or self.interaction is not None]

    def forward(self, points: torch.Tensor):
        bev, pillars = self.pillars([points])
        feat = self.backbone(bev, self.route)
        head = self.head(feat)
        a = self.agent_encoder(feat, head)
        out = (head.heatmap, head.regression, a.features, a.positions, a.scores, a.mask, a.cells, a.code, a.boxes,
               pillars.counts.sum())
        if self.interaction is None:
            return out
        return out + (self.interaction(a.features, a.positions, a.mask),)


class BoxHeadGraph(nn.Module):
    """``AgentBoxHead``: refined and original agent tokens → refined codes, logits and boxes."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.box_head = model.box_head

    def forward(self, refined, features, scores, cells, code):
        # The box head reads only these fields of the agents.
        agents = Agents(features=features, positions=None, scores=scores, mask=None, cells=cells, code=code, boxes=None)
        out = self.box_head(refined, agents)
        return out.code, out.logits, out.boxes


def route_indices(routes) -> list[int]:
    """Routes given as names (``ROUTE_NAMES``) or indices → sorted unique indices; None: all."""
    if routes is None:
        return list(range(len(ROUTE_NAMES)))
    out = set()
    for r in routes:
        if isinstance(r, str) and r in ROUTE_NAMES:
            out.add(ROUTE_NAMES.index(r))
        elif isinstance(r, str) and r.isdigit() and int(r) < len(ROUTE_NAMES):
            out.add(int(r))
        elif isinstance(r, int) and not isinstance(r, bool) and 0 <= r < len(ROUTE_NAMES):
            out.add(r)
        else:
            raise ConfigError(f"unknown route {r!r}; choose from {', '.join(ROUTE_NAMES)} (or 0-2)")
    if not out:
        raise ConfigError("no route to export; choose from " + ", ".join(ROUTE_NAMES))
    return sorted(out)


def graph_file(name: str) -> str:
    """File name of graph ``name`` (a route name or ``BOX_HEAD``)."""
    return f"route_{name}.onnx" if name in ROUTE_NAMES else f"{name}.onnx"


def fingerprint(model: nn.Module) -> str:
    """sha256 of the weights the graphs hold (pillars, backbone, head, agent encoder, interaction,
    box head), so a runner can tell that its eager model (for the Python parts) is the exported one."""
    h = hashlib.sha256()
    for part in ("pillars", "backbone", "head", "agent_encoder", "interaction", "box_head"):
        for name, t in sorted(getattr(model, part).state_dict().items()):
            h.update(f"{part}.{name}:{tuple(t.shape)}:{t.dtype}".encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def example_points(config, n: int = EXAMPLE_POINTS, seed: int = 0) -> torch.Tensor:
    """A frame of uniform points inside the range (the tracer needs one; its size does not matter)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(config.pillars.point_range[:3]), np.asarray(config.pillars.point_range[3:])
    xyz = rng.uniform(lo, hi, (n, 3))
    return torch.as_tensor(np.c_[xyz, rng.uniform(0, 255, n), np.zeros(n)], dtype=torch.float32)


@contextlib.contextmanager
def _quiet_exporter():
    """Silence the exporter's notes that concern other packages (torchvision's ops it skips,
    a deprecation inside torch's own pytree code): they are not about this model."""
    logger = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
            yield
    finally:
        logger.setLevel(level)


def _to_onnx(module: nn.Module, args: tuple, names_in: list[str], names_out: list[str], dynamic_shapes, opset: int) -> bytes:
    with torch.no_grad(), _quiet_exporter():
        program = torch.export.export(module.eval(), args, dynamic_shapes=dynamic_shapes, strict=True)
        onnx_program = torch.onnx.export(program, input_names=names_in, output_names=names_out,
                                         opset_version=opset, dynamo=True, verbose=False,
                                         custom_translation_table=CUSTOM_TRANSLATIONS)
    proto = onnx_program.model_proto
    # The tracer names a dynamic size after an internal symbol (e.g. "s6"): call it "N".
    symbols = {d.dim_param for v in proto.graph.input for d in v.type.tensor_type.shape.dim if d.dim_param}
    for v in (*proto.graph.input, *proto.graph.output, *proto.graph.value_info):
        for d in v.type.tensor_type.shape.dim:
            if d.dim_param in symbols:
                d.dim_param = "N"
    return proto.SerializeToString()


def _signature(data: bytes, meanings: dict[str, str], which: str) -> list[dict]:
    """[{name, dtype, shape, meaning}] of a serialised graph's inputs or outputs."""
    import onnx

    proto = onnx.load_model_from_string(data)
    values = proto.graph.input if which == "inputs" else proto.graph.output
    out = []
    for v in values:
        t = v.type.tensor_type
        shape = [d.dim_param or d.dim_value for d in t.shape.dim]
        out.append({"name": v.name, "dtype": onnx.helper.tensor_dtype_to_np_dtype(t.elem_type).name,
                    "shape": shape, "meaning": meanings.get(v.name, "")})
    return out


def export_onnx(model: nn.Module, out_dir, routes=None, opset: int = DEFAULT_OPSET, force: bool = False) -> list[Path]:
    """Write ``route_<name>.onnx`` for each route, ``box_head.onnx`` and ``manifest.json`` to ``out_dir``.

    ``model`` is an ``EnhancedHOPE`` (CPU; put in eval mode here). ``routes``: names or indices
    (default all three). An existing non-empty ``out_dir`` is refused unless ``force``.
    Returns the paths written, the manifest last.
    """
    import onnx
    import onnxscript

    if opset < DEFAULT_OPSET:
        raise ConfigError(f"--opset must be >= {DEFAULT_OPSET} (the exporter's lowest), got {opset}")
    indices = route_indices(routes)
    out_dir = check_writable(out_dir, force=force, kind="dir")
    model = model.cpu().eval()
    config = model.config
    points = example_points(config)
    n = torch.export.Dim("points", min=1)
    graphs, written = {}, []
    for r in indices:
        name = ROUTE_NAMES[r]
        graph = RouteGraph(model, r)
        data = _to_onnx(graph, (points,), list(ROUTE_INPUTS), graph.output_names, {"points": {0: n}}, opset)
        written.append(atomic_write_bytes(out_dir / graph_file(name), data))
        graphs[name] = {"file": graph_file(name), "route": r, "inputs": _signature(data, ROUTE_INPUTS, "inputs"),
                        "outputs": _signature(data, ROUTE_OUTPUTS, "outputs"),
                        "interaction_in_graph": graph.interaction is not None}
    with torch.no_grad():
        agents = model.agent_encoder(*_head_of(model, points))
    # Distinct tensors: the tracer merges inputs that are one tensor object into one graph input.
    box_args = (agents.features.clone(), agents.features, agents.scores, agents.cells, agents.code)
    data = _to_onnx(BoxHeadGraph(model), box_args, list(BOX_HEAD_INPUTS), list(BOX_HEAD_OUTPUTS), None, opset)
    written.append(atomic_write_bytes(out_dir / graph_file(BOX_HEAD), data))
    graphs[BOX_HEAD] = {"file": graph_file(BOX_HEAD), "inputs": _signature(data, BOX_HEAD_INPUTS, "inputs"),
                        "outputs": _signature(data, BOX_HEAD_OUTPUTS, "outputs")}
    in_graph = all(g.get("interaction_in_graph", True) for g in graphs.values())
    manifest = {
        "format": "onnx",
        "opset": opset,
        "model": config.name,
        "fingerprint": fingerprint(model),
        "routes": [ROUTE_NAMES[r] for r in indices],
        "point_columns": POINT_COLUMNS,
        "point_features": POINT_FEATURES,
        "graphs": graphs,
        "pipeline": ["lid_routing", "route_<route>"] + ([] if in_graph else ["interaction"])
                    + ["memory", BOX_HEAD, "decode"],
        "in_python": {k: v for k, v in IN_PYTHON.items() if k != "interaction" or not in_graph},
        "exporter": "torch.export.export(strict=True) + torch.onnx.export(dynamo=True)",
        "versions": {"torch": torch.__version__, "onnx": onnx.__version__, "onnxscript": onnxscript.__version__},
    }
    written.append(atomic_write_json(out_dir / MANIFEST, manifest, indent=2))
    return written


def _head_of(model: nn.Module, points: torch.Tensor):
    """(BEV neck features, HeadOutput) of one frame on the shallow route: an example for the box head."""
    bev, _ = model.pillars([points])
    feat = model.backbone(bev, 0)
    return feat, model.head(feat)


def read_manifest(graph_dir) -> dict:
    """The manifest of an export folder (``ConfigError`` naming the folder when it has none)."""
    path = Path(graph_dir) / MANIFEST
    if not path.is_file():
        raise ConfigError(f"{graph_dir} has no {MANIFEST}; make one with `ehope export --format onnx --out {graph_dir}`")
    manifest = read_json(path, "export manifest")
    if manifest.get("format") != "onnx" or "graphs" not in manifest:
        raise ConfigError(f"{path} is not an ONNX export manifest")
    return manifest
