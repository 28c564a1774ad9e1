"""``ehope bench scaling``: agent-interaction latency vs agent count (paper Figure 3, §4.2).

The GHN on each route and the Transformer baseline of equal depth and the same feature
width, forward only, eval mode, ``torch.no_grad``, at constant agent density (positions
uniform in a square whose area grows with L). Median latency after warm-up (wall clock, and the
calling thread's CPU time beside it: on a shared machine the latter is the steadier), the
configurations of one (threads, L) timed round-robin by default (``--interleave``), peak resident
memory above the process baseline, and FLOPs per agent per round (the GHN's counted from the
hyperedges of that very input, the Transformer's analytic). Writes ``NAME.csv``,
``NAME.json`` (ratios and target checks) and ``NAME.png`` (log-log) to ``--out``.
"""
from __future__ import annotations

import argparse
import csv
import io
import math
import os
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ehope.commands.bench import options
from ehope.devices import check_device
from ehope.engine.machine import cpu_description
from ehope.errors import ConfigError
from ehope.io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_writable,
)
from ehope.model.attention import AttentionConfig
from ehope.model.ghn import GHNConfig
from ehope.model.ghn_cpu import AUTO_POLAR_MIN_AGENTS, AUTO_POLAR_MIN_K
from ehope.model.interaction import make_interaction
from ehope.model.layers.grassmann import cholesky_qr_rows, polar_rows, qr_rows

DEFAULT_AGENTS = (32, 64, 128, 192, 256, 384, 1024, 4096, 16384)
DEFAULT_RETRACTION = GHNConfig.retraction  # what the "ghn" rows use
_DEFAULT_HELP = (f"{DEFAULT_RETRACTION}: polar for >= {AUTO_POLAR_MIN_AGENTS} agents on a k >= {AUTO_POLAR_MIN_K} route "
                 "with >= 2 threads, Cholesky-QR otherwise" if DEFAULT_RETRACTION == "auto" else DEFAULT_RETRACTION)
RETRACTION_NAMES = {"auto": "automatic", "polar": "polar", "cholesky": "Cholesky-QR", "qr": "Householder QR"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, nargs="+", default=list(DEFAULT_AGENTS),
                        help="agent counts L to measure (default: %(default)s)")
    parser.add_argument("--routes", type=int, nargs="+", default=[0, 1, 2],
                        help="GHN routes to measure (0 shallow ℓ=2 k=8, 1 medium ℓ=4 k=16, 2 deep ℓ=6 k=32)")
    parser.add_argument("--transformer-routes", type=int, nargs="+", default=[2],
                        help="Transformer depths to measure, by route (default: 2, i.e. 6 blocks = the deep GHN)")
    parser.add_argument("--qr-route", type=int, nargs="*", default=[2],
                        help="routes also timed with the Householder-QR retraction (the paper's) instead of the "
                             f"default ({_DEFAULT_HELP}); the same function (same span); empty: none")
    parser.add_argument("--cholesky-route", type=int, nargs="*", default=[2],
                        help="routes also timed with the Cholesky-QR retraction if it is not the default "
                             f"({_DEFAULT_HELP}; the default's own rows are the 'ghn' rows); empty: none")
    parser.add_argument("--polar-route", type=int, nargs="*", default=[2],
                        help="routes also timed with the polar retraction instead of the default "
                             f"({_DEFAULT_HELP}): the same function (same span), batched GEMMs only; empty: none")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                        help="torch intra-op thread counts (on a GPU they only affect the host side)")
    parser.add_argument("--device", default="cpu",
                        help="where both models run: cpu (default) or cuda / cuda:N; on a GPU every forward is "
                             "followed by torch.cuda.synchronize and the peak memory is the CUDA allocator's")
    parser.add_argument("--dim", type=int, default=128, help="agent feature width C for both models")
    parser.add_argument("--ghn-n", type=int, default=GHNConfig.n,
                        help="ambient dimension n of the GHN's Gr(k, R^n) (default %(default)s, as docs/conventions.md and the "
                             "shipped detector; another n is a different, untrained model: for what-if timings only)")
    parser.add_argument("--density", type=float, default=0.05,
                        help="agents per square metre (0.05: L = 384 fills an 88 m square)")
    parser.add_argument("--repeats", type=int, default=5, help="timed forwards per configuration (median reported)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed forwards before timing")
    parser.add_argument("--max-seconds", type=float, default=20.0,
                        help="stop repeating a configuration after this many seconds (at least one timed run)")
    parser.add_argument("--transformer-max-agents", type=int, default=None,
                        help="skip the Transformer above this L (it is O(L²); default: no limit)")
    parser.add_argument("--seed", type=int, default=0, help="seed for weights, features and positions")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="output folder")
    parser.add_argument("--name", default="scaling", help="file name stem of the CSV/JSON/PNG outputs")
    parser.add_argument("--force", action="store_true", help="overwrite existing outputs")
    parser.add_argument("--interleave", action=argparse.BooleanOptionalAction, default=True,
                        help="time the models and routes of one (threads, L) round-robin, one forward each in turn, "
                             "so load drift and cache warmth affect all alike (default); --no-interleave: each "
                             "configuration's repeats back to back")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


@dataclass
class Row:
    model: str  # "ghn" (the default retraction), "ghn-<retraction>" (another one), "transformer"
    route: int
    depth: int  # rounds ℓ (GHN) or blocks (Transformer)
    k: int  # subspace dimension (0 for the Transformer)
    agents: int
    threads: int
    median_ms: float
    min_ms: float
    repeats: int
    # Peak memory of one forward above the level before it, the model's reusable buffers freed
    # and the C heap trimmed first: resident set on a CPU (a lower bound: freed memory the
    # allocator keeps can still serve part of it), CUDA allocator on a GPU; NaN if unknown.
    peak_mem_mb: float
    flops: int  # one forward
    flops_per_agent_round: float  # flops / (agents · depth)
    mean_hyperedge: float  # mean members per hyperedge over the rounds (GHN), 0 otherwise
    median_cpu_ms: float = float("nan")  # CPU time of this thread: what a shared machine's waits do not inflate
    held_mb: float = 0.0  # buffers the model keeps between forwards after one at this L (GHN Workspace)
    retraction: str = ""  # what the GHN's rounds ran ("auto" resolved); "" for the Transformer


def _rss_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak() -> bool:
    """Reset the kernel's resident high-water mark (Linux ≥ 4.0); False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


class _PeakMemory:
    """Peak memory above the level at ``start()``, in MB: the process's resident set on a CPU
    (kernel high-water mark), the CUDA caching allocator's peak on a GPU; NaN where unknown."""

    def __init__(self, device: torch.device):
        self.device = device
        self.cuda = device.type == "cuda"
        self.base: int | None = None
        self.ok = False

    def start(self) -> None:
        if self.cuda:
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.base, self.ok = torch.cuda.memory_allocated(self.device), True
            return
        self.base = _rss_kb("VmRSS")
        self.ok = _reset_peak() and self.base is not None

    def stop(self) -> float:
        if not self.ok:
            return float("nan")
        if self.cuda:
            return max(torch.cuda.max_memory_allocated(self.device) - self.base, 0) / 2 ** 20
        peak = _rss_kb("VmHWM")
        return max((peak - self.base) / 1024.0, 0.0) if peak is not None else float("nan")


def _trim_heap() -> None:
    """Return the C heap's free memory to the OS (glibc ``malloc_trim``; a no-op elsewhere), so
    that a resident-set peak counts what the next call allocates instead of reusing memory an
    earlier configuration freed."""
    import ctypes
    import ctypes.util

    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _peak_of(fn, peak: _PeakMemory, release=None) -> float:
    """Peak memory (MB) of one call of ``fn`` above the level before it, after ``release()``
    has freed what the model keeps between calls (the GHN's reused buffers) and the C heap has
    been trimmed, so the figure is what one forward needs, not what it adds to buffers already
    held or takes from memory freed earlier."""
    if release is not None:
        release()
    if not peak.cuda:
        _trim_heap()
    peak.start()
    fn()
    return peak.stop()


def _release(model):
    """The model's reusable inference buffers, freed (GHN ``Workspace``); None if it has none."""
    workspace = getattr(model, "workspace", None)
    return workspace.clear if workspace is not None else None


def _inputs(agents: int, dim: int, density: float, seed: int, device: torch.device | str = "cpu"):
    g = torch.Generator().manual_seed(seed + agents)
    side = math.sqrt(agents / density)
    features = torch.randn(1, agents, dim, generator=g)
    positions = torch.rand(1, agents, 2, generator=g) * side
    mask = torch.ones(1, agents, dtype=torch.bool)
    # Drawn on the CPU, so every device times the same inputs.
    return features.to(device), positions.to(device), mask.to(device)


def run_sweep(args) -> list[Row]:
    from tqdm import tqdm

    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    ghn = make_interaction("ghn", args.dim, n=args.ghn_n).eval()
    # The other retractions, on the same weights: the same function by another numerical routine.
    variants = {}
    for retraction, routes in variant_routes(args).items():
        variants[retraction] = (make_interaction("ghn", args.dim, n=args.ghn_n, retraction=retraction).eval(), routes)
        variants[retraction][0].load_state_dict(ghn.state_dict())
    transformer = make_interaction("transformer", args.dim).eval()
    for model in (ghn, transformer, *(m for m, _ in variants.values())):
        model.to(device)
    peak = _PeakMemory(device)
    plan = []
    for threads in args.threads:
        for agents in args.agents:
            plan += [("ghn", ghn, r, threads, agents) for r in args.routes]
            for retraction, (model, routes) in variants.items():
                plan += [(f"ghn-{retraction}", model, r, threads, agents) for r in routes]
            if args.transformer_max_agents is None or agents <= args.transformer_max_agents:
                plan += [("transformer", transformer, r, threads, agents) for r in args.transformer_routes]
    rows: list[Row] = []
    old_threads = torch.get_num_threads()
    # Configurations of one (threads, L) are timed together: back to back (each config's
    # repeats in a row) or, with --interleave (the default), round-robin, one forward of
    # each in turn, so that drifting machine load and cache warmth affect them alike.
    groups: dict[tuple[int, int], list] = {}
    for name, model, route, threads, agents in plan:
        groups.setdefault((threads, agents), []).append((name, model, route))
    bar = tqdm(total=len(plan), desc="scaling", disable=args.no_progress)
    try:
        for (threads, agents), configs in groups.items():
            torch.set_num_threads(threads)
            features, positions, mask = _inputs(agents, args.dim, args.density, args.seed, device)

            def forward_of(model, route):
                def forward():
                    with torch.no_grad():
                        model(features, positions, mask, route)
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)  # time the kernels, not their launch
                return forward

            fns = [forward_of(model, route) for _, model, route in configs]
            reads = [lambda m=m: _stats(m) for _, m, _ in configs]
            releases = [_release(m) for _, m, _ in configs]
            timing = (args.repeats, args.warmup, args.max_seconds)
            if args.interleave:
                measured = _measure(fns, *timing, after=reads, peak=peak, releases=releases)
            else:  # one configuration at a time
                measured = [_measure([fn], *timing, after=[read], peak=peak, releases=[release])[0]
                            for fn, read, release in zip(fns, reads, releases)]
            for (name, model, route), (times, cpu, peak_mb, (flops_last, mean_edge, held, ran)) in zip(configs, measured):
                if name == "transformer":
                    depth, k = model.config.depths[route], 0
                    flops, mean_edge = model.flops(agents, route)["total"], 0.0
                else:
                    depth, k = model.config.routes[route]
                    flops = flops_last
                rows.append(Row(name, route, depth, k, agents, threads, 1e3 * statistics.median(times),
                                1e3 * min(times), len(times), round(peak_mb, 1), int(flops), flops / (agents * depth),
                                round(mean_edge, 3), 1e3 * statistics.median(cpu), round(held, 1), ran))
                bar.update(1)
    finally:
        bar.close()
        torch.set_num_threads(old_threads)
    return rows


def variant_routes(args) -> dict[str, list[int]]:
    """{retraction: routes} timed besides the default GHN (the default's own flag adds nothing)."""
    chosen = {"qr": args.qr_route, "cholesky": args.cholesky_route, "polar": args.polar_route}
    return {name: list(routes) for name, routes in chosen.items() if routes and name != DEFAULT_RETRACTION}


def _stats(model) -> tuple[int, float, float, str]:
    """(counted FLOPs, mean members per hyperedge, MB of reused buffers held, retraction run)
    of a GHN's last forward; zeros and "" otherwise."""
    workspace = getattr(model, "workspace", None)
    held = workspace.nbytes() / 2 ** 20 if workspace is not None else 0.0
    stats = getattr(model, "last_stats", None)
    if stats is None or not stats.flops:
        return 0, 0.0, held, ""
    edges = sum(sum(h.values()) for h in stats.sizes)
    return stats.flops["total"], (stats.agents * len(stats.sizes) / edges if edges else 0.0), held, stats.retraction


def _measure(fns, repeats: int, warmup: int, max_seconds: float, after,
             peak: _PeakMemory | None = None, releases=None) -> list[tuple]:
    """Time several calls round-robin: warm-up of each, one untimed call of each for its peak
    memory (``_peak_of`` with ``releases[i]``; ``after[i]()`` is read right after it), then
    rounds of one timed call (wall and thread-CPU seconds) of each; a call stops repeating
    once its timed calls exceed ``max_seconds`` (after at least one). With one call this is
    plain back-to-back timing. Returns [(wall times, CPU times, peak MB, after value)] per call."""
    out = []
    peak = peak or _PeakMemory(torch.device("cpu"))
    releases = releases or [None] * len(fns)
    for fn, read, release in zip(fns, after, releases):
        for _ in range(warmup):
            fn()
        out.append(([], [], _peak_of(fn, peak, release), read()))
    spent = [0.0] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            if out[i][0] and spent[i] >= max_seconds:
                continue
            t0, c0 = time.perf_counter(), time.thread_time()
            fn()
            wall = time.perf_counter() - t0
            out[i][0].append(wall)
            out[i][1].append(time.thread_time() - c0)
            spent[i] += wall
    return out


def retraction_micro(agents_list, threads: int, repeats: int = 7, n: int = 64, k: int = 32,
                     device: torch.device | str = "cpu") -> list[dict]:
    """The retraction alone on the same tangent updates Ū = U + ηΨ (η = 0.5, ‖ŪᵀŪ − I‖_F ≈ 0.1,
    like the rounds'), Householder QR (with the sign fix), Cholesky-QR and the polar series
    timed alternately (so all see the same machine load), in tiles of 256 bases as the GHN
    runs them."""

    out = []
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for agents in agents_list:
            g = torch.Generator().manual_seed(agents)
            ut = qr_rows(torch.randn(agents, k, n, generator=g)).to(device)
            y = torch.randn(agents, k, n, generator=g).to(device)
            psi = y - (y @ ut.transpose(1, 2)) @ ut  # tangent (rows)
            # Scale each step so that E = η²ΨᵀΨ has ‖E‖_F = 0.1, as in the rounds.
            size = torch.linalg.matrix_norm(0.25 * psi @ psi.transpose(1, 2))
            u_bar = ut + 0.5 * psi * (0.1 / size).sqrt()[:, None, None]
            tiles = u_bar.split(256)
            methods = {"qr": qr_rows, "cholesky": cholesky_qr_rows, "polar": lambda x: polar_rows(x)[0]}
            times = {name: [] for name in methods}
            with torch.no_grad():
                for _ in range(repeats):
                    for name, fn in methods.items():
                        t0 = time.perf_counter()
                        for tile in tiles:
                            fn(tile)
                        if u_bar.is_cuda:
                            torch.cuda.synchronize(u_bar.device)
                        times[name].append(time.perf_counter() - t0)
                degree = polar_rows(tiles[0])[1]
            qr_ms, chol_ms, polar_ms = (1e3 * statistics.median(times[key]) for key in ("qr", "cholesky", "polar"))
            out.append({"agents": agents, "n": n, "k": k, "threads": threads, "householder_qr_ms": round(qr_ms, 3),
                        "cholesky_qr_ms": round(chol_ms, 3), "polar_ms": round(polar_ms, 3), "polar_degree": degree,
                        "qr_over_cholesky": round(qr_ms / chol_ms, 3),
                        "cholesky_over_polar": round(chol_ms / polar_ms, 3)})
    finally:
        torch.set_num_threads(old)
    return out


def summarise(rows: list[Row]) -> dict:
    """Growth ratios, speed-ups of the deep GHN over the equal-depth Transformer, targets."""
    t = {(r.model, r.route, r.threads, r.agents): r.median_ms for r in rows}
    cpu = {(r.model, r.route, r.threads, r.agents): r.median_cpu_ms for r in rows}
    out: dict = {"growth": [], "speedup": [], "targets": []}
    for (model, route, threads) in sorted({(r.model, r.route, r.threads) for r in rows}):
        for lo, hi in ((192, 384), (4096, 16384)):
            if (model, route, threads, lo) in t and (model, route, threads, hi) in t:
                ratio = t[(model, route, threads, hi)] / t[(model, route, threads, lo)]
                out["growth"].append({"model": model, "route": route, "threads": threads, "from": lo, "to": hi,
                                      "ratio": round(ratio, 3)})
                if model == "ghn":
                    limit = 2.1 if lo == 192 else 4.4
                    out["targets"].append({"check": f"GHN route {route} t({hi})/t({lo}) ≤ {limit}", "threads": threads,
                                           "value": round(ratio, 3), "pass": ratio <= limit})
    for (model, route, threads, agents), ms in sorted(t.items()):
        if model == "ghn" and ("transformer", route, threads, agents) in t:
            speed = t[("transformer", route, threads, agents)] / ms
            # The same ratio in thread CPU time, which time spent waiting for a shared CPU does not inflate.
            speed_cpu = cpu[("transformer", route, threads, agents)] / cpu[(model, route, threads, agents)]
            out["speedup"].append({"route": route, "threads": threads, "agents": agents, "transformer_over_ghn": round(speed, 3),
                                   "transformer_over_ghn_cpu": round(speed_cpu, 3)})
            if route == 2 and agents >= 1024:
                need = 5.0 if agents == 16384 else 1.0
                out["targets"].append({"check": f"deep GHN ≥ {need}× faster than Transformer at L = {agents}",
                                       "threads": threads, "value": round(speed, 3), "pass": speed >= need})
            if route == 2 and agents == 384:
                out["targets"].append({"check": "speed-up at L = 384 (paper: 7.4× on an A100; reported, not a target)",
                                       "threads": threads, "value": round(speed, 3), "pass": None})
        if model.startswith("ghn-") and ("ghn", route, threads, agents) in t:
            # The same function as the default GHN (outputs equal to rounding), another numerical routine.
            variant = model.split("-", 1)[1]
            out.setdefault("retraction", []).append({"variant": variant, "default": DEFAULT_RETRACTION,
                                                     "route": route, "threads": threads, "agents": agents,
                                                     "over_default": round(ms / t[("ghn", route, threads, agents)], 3)})
            if route == 2 and agents >= 1024 and ("transformer", route, threads, agents) in t:
                # Reported beside the default's: the same function, another numerical routine.
                speed = t[("transformer", route, threads, agents)] / ms
                need = 5.0 if agents == 16384 else 1.0
                out["targets"].append({"check": f"deep GHN, {RETRACTION_NAMES[variant]} retraction, ≥ {need}× faster "
                                                f"than Transformer at L = {agents}", "threads": threads,
                                       "value": round(speed, 3), "pass": speed >= need})
    return out


def plot(rows: list[Row], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # (a) the default GHN's routes against the Transformer; (b) the deep route with each
    # retraction; (c) the counted FLOPs per agent per round.
    fig, (ax, rx, bx) = plt.subplots(1, 3, figsize=(16, 4.8))
    colours = {("ghn", 0): "#9ecae1", ("ghn", 1): "#4292c6", ("ghn", 2): "#08519c", ("ghn-qr", 2): "#41ab5d",
               ("ghn-cholesky", 2): "#ff7f00", ("ghn-polar", 2): "#984ea3"}
    names = {"ghn": f"GHN ({RETRACTION_NAMES[DEFAULT_RETRACTION]})",
             **{f"ghn-{key}": f"GHN, {name}" for key, name in RETRACTION_NAMES.items()}}
    lowest = min(r.threads for r in rows)
    for key in sorted({(r.model, r.route, r.threads) for r in rows}):
        model, route, threads = key
        sel = sorted((r for r in rows if (r.model, r.route, r.threads) == key), key=lambda r: r.agents)
        colour = "#cb181d" if model == "transformer" else colours.get((model, route), "#fdae6b")
        style = "-" if threads == lowest else "--"
        label = (f"Transformer {sel[0].depth} blocks" if model == "transformer"
                 else f"{names.get(model, model)} ℓ={sel[0].depth} k={sel[0].k}") + f", {threads} thr"
        xs = [r.agents for r in sel]
        if model in ("ghn", "transformer"):
            ax.plot(xs, [r.median_ms for r in sel], style, marker="o", ms=3, color=colour, label=label)
        if model == "transformer" or route == 2:
            rx.plot(xs, [r.median_ms for r in sel], style, marker="o", ms=3, color=colour, label=label)
        if model != "ghn-qr":
            bx.plot(xs, [r.flops_per_agent_round for r in sel], style if not model.startswith("ghn-") else ":", marker="o",
                    ms=3, color=colour, label=label if threads == lowest else None)
    rx.legend(fontsize=7)
    bx.legend(fontsize=7)
    rx.set_title(f"deep route: retraction ({RETRACTION_NAMES[DEFAULT_RETRACTION]} default, others on the same "
                 "weights)", fontsize=9)
    for a, ylabel in ((ax, "median latency per frame (ms)"), (rx, "median latency per frame (ms)"),
                      (bx, "FLOPs per agent per round")):
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("agents L (constant density)")
        a.set_ylabel(ylabel)
        a.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    # The run's description spans the figure; each panel keeps a short title of its own.
    fig.suptitle(title, fontsize=9)
    ax.set_title("every route vs the Transformer", fontsize=9)
    bx.set_title("compute per agent: GHN flat (O(L)), attention grows with L (O(L²))", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def run(args: argparse.Namespace) -> int:

    options.at_least("--agents", args.agents, 1, maximum=options.MAX_AGENTS)
    options.at_least("--repeats", args.repeats, 1, "timed forwards per configuration", maximum=options.MAX_REPEATS)
    options.at_least("--threads", args.threads, 1, maximum=options.MAX_THREADS)
    options.at_least("--warmup", args.warmup, 0, maximum=options.MAX_FRAMES)
    options.finite("--density", args.density, 0.0, strict=True, what="agents per square metre")
    options.finite("--max-seconds", args.max_seconds, 0.0, strict=False)
    heads = AttentionConfig().heads
    if args.dim < 1 or args.dim % heads:
        raise ConfigError(f"--dim must be a positive multiple of {heads} (the Transformer's heads), got {args.dim}")
    if args.transformer_max_agents is not None:
        options.at_least("--transformer-max-agents", args.transformer_max_agents, 0, maximum=options.MAX_AGENTS)
    if args.ghn_n < GHNConfig().max_k:
        raise ConfigError(f"--ghn-n must be ≥ {GHNConfig().max_k}, the deep route's subspace dimension k; got {args.ghn_n}")
    device = check_device(args.device)
    for option, routes in (("--routes", args.routes), ("--transformer-routes", args.transformer_routes),
                           ("--qr-route", args.qr_route), ("--cholesky-route", args.cholesky_route),
                           ("--polar-route", args.polar_route)):
        bad = [r for r in routes if r not in (0, 1, 2)]
        if bad:
            raise ConfigError(f"{option}: routes must be 0, 1 or 2, got {bad[0]}")
    out = Path(args.out)
    paths = {ext: out / f"{args.name}.{ext}" for ext in ("csv", "json", "png")}
    for path in paths.values():
        check_writable(path, args.force)
    load_before = _load()
    rows = run_sweep(args)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(asdict(rows[0]).keys()))
    writer.writeheader()
    for row in rows:
        writer.writerow(asdict(row))
    atomic_write_text(paths["csv"], buf.getvalue())
    machine = (f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}, CUDA {torch.version.cuda}"
               if device.type == "cuda" else f"{cpu_description()}, torch {torch.__version__}, CPU")
    summary = {"machine": machine, "cpus": os.cpu_count(), "load_average_before_after": [load_before, _load()],
               "device": str(device), "dim": args.dim, "ghn_n": args.ghn_n, "density": args.density,
               "repeats": args.repeats,
               "command": "ehope bench scaling " + " ".join(_argv(args)), **summarise(rows)}
    summary["retraction_micro"] = [item for threads in args.threads
                                   for item in retraction_micro(sorted({min(a, 16384) for a in args.agents}), threads,
                                                                device=device)]
    atomic_write_json(paths["json"], summary, indent=2)
    plot(rows, paths["png"], f"agent interaction, C={args.dim}, n={args.ghn_n}, ρ={args.density}/m², {machine}")
    print(f"{'model':12} {'route':>5} {'ℓ':>2} {'k':>3} {'L':>6} {'thr':>3} {'median ms':>10} {'cpu ms':>10} "
          f"{'peak MB':>8} {'held MB':>8} {'FLOPs/agent/round':>18} ran")
    for r in rows:
        print(f"{r.model:12} {r.route:5d} {r.depth:2d} {r.k:3d} {r.agents:6d} {r.threads:3d} {r.median_ms:10.2f} "
              f"{r.median_cpu_ms:10.2f} {r.peak_mem_mb:8.1f} {r.held_mb:8.1f} {r.flops_per_agent_round:18.0f} "
              f"{r.retraction}")
    for target in summary["targets"]:
        mark = "n/a " if target["pass"] is None else ("PASS" if target["pass"] else "FAIL")
        print(f"[{mark}] {target['check']} ({target['threads']} thr): {target['value']}")
    for item in summary.get("retraction", []):
        print(f"GHN latency with {RETRACTION_NAMES[item['variant']]} / with the default "
              f"({RETRACTION_NAMES[item['default']]}) retraction, route {item['route']}, "
              f"L={item['agents']}, {item['threads']} thr: {item['over_default']}")
    for item in summary["retraction_micro"]:
        print(f"retraction alone, {item['agents']} agents (n={item['n']}, k={item['k']}), {item['threads']} thr: "
              f"Householder QR {item['householder_qr_ms']} ms, Cholesky-QR {item['cholesky_qr_ms']} ms, "
              f"polar {item['polar_ms']} ms (degree {item['polar_degree']}; Cholesky-QR / polar "
              f"{item['cholesky_over_polar']}×)")
    print(f"wrote {paths['csv']}, {paths['json']}, {paths['png']}")
    return 0


def _load() -> float | None:
    """1-minute load average: a shared CPU makes every figure here noisy; record how busy."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _argv(args) -> list[str]:
    parts = ["--agents", *map(str, args.agents), "--routes", *map(str, args.routes), "--device", str(args.device),
             "--transformer-routes", *map(str, args.transformer_routes),
             "--threads", *map(str, args.threads), "--repeats", str(args.repeats), "--warmup", str(args.warmup),
             "--dim", str(args.dim), "--ghn-n", str(args.ghn_n), "--density", str(args.density),
             "--max-seconds", str(args.max_seconds),
             "--seed", str(args.seed), "--name", args.name]
    if args.qr_route != [2]:
        parts += ["--qr-route", *map(str, args.qr_route)]
    if args.cholesky_route != [2]:
        parts += ["--cholesky-route", *map(str, args.cholesky_route)]
    if args.polar_route != [2]:
        parts += ["--polar-route", *map(str, args.polar_route)]
    if args.transformer_max_agents is not None:
        parts += ["--transformer-max-agents", str(args.transformer_max_agents)]
    if not args.interleave:
        parts += ["--no-interleave"]
    return parts
