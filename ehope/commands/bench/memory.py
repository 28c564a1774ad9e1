"""``ehope bench memory``: the cost of the episodic memory and the tracker per frame.

Two measurements, both on synthetic streams (no dataset needed):

1. median milliseconds per frame of ``EpisodicMemory.forward`` (STM read + LTM read +
   gated LTM write + buffer push) and of ``HOPETracker.update`` at L = 64 and 384 agents,
   after the STM buffer is full (T = 50 frames), so the bounded steady state is timed;
2. resident memory (RSS) over a long stream (default 10,000 frames) of memory + tracker:
   RSS at the start and end and its maximum, which must stay flat (fixed-size ring buffer,
   fixed-size LTM weights, tracks that end).

Results: ``benchmarks/results/memory.json`` (and ``memory.csv``).
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from ehope.commands.bench import options
from ehope.data import NuScenesFrames
from ehope.data.side_table import load_side_table
from ehope.devices import check_device
from ehope.engine.machine import cpu_description
from ehope.errors import ConfigError
from ehope.io import atomic_write_text, check_writable
from ehope.model.memory import (
    ContextualGate,
    EpisodicMemory,
    MemoryConfig,
    isolated_share,
    sensor_noise,
)
from ehope.structures import CLASS_INDEX, Boxes
from ehope.track import HOPETracker


def rss_mib() -> float:
    """Resident set size of this process (Linux /proc; ru_maxrss elsewhere)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class AgentStream:
    """A synthetic world of L agents moving at constant velocity around a driving ego."""

    def __init__(self, num_agents: int, dim: int, seed: int = 0, turnover: float = 0.02):
        self.rng = np.random.default_rng(seed)
        self.n, self.dim, self.turnover = num_agents, dim, turnover
        self.xy = self.rng.uniform(-50, 50, (num_agents, 2))
        self.vel = self.rng.normal(0, 3, (num_agents, 2))
        self.t = 0

    def step(self, dt: float = 0.1):
        self.t += 1
        self.xy += self.vel * dt
        # Agents leave and new ones arrive, so the tracker keeps creating and ending tracks.
        gone = self.rng.random(self.n) < self.turnover
        self.xy[gone] = self.rng.uniform(-50, 50, (int(gone.sum()), 2))
        ego = np.eye(4)
        ego[0, 3] = 5.0 * dt * self.t
        ego_xy = self.xy - ego[:2, 3]
        boxes = Boxes(np.c_[ego_xy, np.full(self.n, 0.8)], np.tile([1.9, 4.5, 1.6], (self.n, 1)), np.zeros(self.n),
                      np.full(self.n, CLASS_INDEX["car"]), self.vel, np.full(self.n, 0.9))
        tokens = torch.as_tensor(self.rng.standard_normal((self.n, self.dim)), dtype=torch.float32)
        return boxes, ego, 0.1 * self.t, tokens, torch.as_tensor(ego_xy, dtype=torch.float32)


def time_memory(num_agents: int, config: MemoryConfig, frames: int, device) -> tuple[float, float]:
    """Median ms per frame for EpisodicMemory.forward and HOPETracker.update (steady state)."""

    mem = EpisodicMemory(config).to(device).eval()
    tracker = HOPETracker(device=device)
    stream = AgentStream(num_agents, config.dim)
    mem_ms, trk_ms = [], []
    with torch.no_grad():
        for i in range(config.horizon + frames):
            boxes, ego, ts, tokens, pos = stream.step()
            tokens, pos = tokens.to(device), pos.to(device)
            t0 = time.perf_counter()
            mem(tokens, pos, torch.as_tensor(ego, dtype=torch.float32, device=device), ts, noise=-3.0)
            if device.type == "cuda":
                torch.cuda.synchronize()
            t1 = time.perf_counter()
            tracker.update(boxes, ego, ts)
            t2 = time.perf_counter()
            if i >= config.horizon:
                mem_ms.append(1e3 * (t1 - t0))
                trk_ms.append(1e3 * (t2 - t1))
    return float(np.median(mem_ms)), float(np.median(trk_ms))


def rss_stream(num_agents: int, config: MemoryConfig, frames: int, device, progress: bool = True) -> dict:
    from tqdm import tqdm

    mem = EpisodicMemory(config).to(device).eval()
    tracker = HOPETracker(device=device)
    stream = AgentStream(num_agents, config.dim, seed=1)
    samples = []
    with torch.no_grad():
        for i in tqdm(range(frames), desc="rss stream", disable=not progress, leave=False):
            boxes, ego, ts, tokens, pos = stream.step()
            mem(tokens.to(device), pos.to(device), torch.as_tensor(ego, dtype=torch.float32, device=device), ts, -3.0)
            tracker.update(boxes, ego, ts)
            if i % max(1, frames // 100) == 0 or i == frames - 1:
                samples.append((i, rss_mib(), len(tracker.tracks)))
    # The first tenth is warm-up (allocator pools, the STM buffer filling).
    warm = [s for s in samples if s[0] >= frames // 10]
    return {"frames": frames, "agents": num_agents, "rss_start_mib": samples[0][1], "rss_after_warmup_mib": warm[0][1],
            "rss_end_mib": samples[-1][1], "rss_max_mib": max(s[1] for s in samples),
            "growth_after_warmup_mib": samples[-1][1] - warm[0][1], "tracks_end": samples[-1][2],
            "trace": samples}


def noise_by_weather(dataroot: str, version: str = "v1.0-ehope", split: str = "longtail", every: int = 10) -> list[dict]:
    """Isolated-return share and Eq. 4 reliability per scene, with the side table's weather label.

    The check behind ``NoiseConfig``'s calibration: r_t must fall in rain / fog / snow.
    """

    side = load_side_table(dataroot)
    frames = NuScenesFrames(dataroot, version=version, split=split, with_annotations=False)
    rows = []
    for name in frames.scene_names():
        idx = frames.frames_of_scene(name)[::every]
        sc = side.scene_of_sample(frames.ref(idx[0]).sample_token)
        pts = [frames[i].points for i in idx]
        share = [isolated_share(p) for p in pts]
        rel = [float(ContextualGate.reliability(sensor_noise(p))) for p in pts]
        rows.append({"scene": name, "scenario": sc.scenario, "weather": sc.weather,
                     "sim_noise_level": float(np.mean([side.noise_at(frames.ref(i).sample_token) for i in idx])),
                     "isolated_share": float(np.mean(share)), "reliability": float(np.mean(rel)),
                     "reliability_min": float(np.min(rel)), "reliability_max": float(np.max(rel))})
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--agents", type=int, nargs="+", default=[64, 384], help="agent counts L to time (default 64 384)")
    parser.add_argument("--frames", type=int, default=100, help="timed frames per L after the buffer is full (default 100)")
    parser.add_argument("--stream", type=int, default=10000, help="frames of the RSS stream (default 10000; 0 skips)")
    parser.add_argument("--stream-agents", type=int, default=64, help="agents in the RSS stream (default 64)")
    parser.add_argument("--dim", type=int, default=64, help="token width C (default 64)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--out", default="benchmarks/results/memory.json", help="result JSON (a CSV is written beside it)")
    parser.add_argument("--noise-dataroot", default=None,
                        help="also report the isolated-return share and reliability r_t per scene of this long-tail dataroot")
    parser.add_argument("--force", action="store_true", help="overwrite existing results")


def check_args(args: argparse.Namespace) -> tuple[torch.device, MemoryConfig]:
    """The device and memory config of a run, after refusing counts it cannot use."""
    options.at_least("--agents", args.agents, 1, "agent counts L", maximum=options.MAX_AGENTS)
    options.at_least("--frames", args.frames, 1, "timed frames per L; a median of none is undefined", maximum=options.MAX_FRAMES)
    options.at_least("--stream", args.stream, 0, "frames of the RSS stream; 0 skips it", maximum=options.MAX_FRAMES)
    options.at_least("--stream-agents", args.stream_agents, 1, maximum=options.MAX_AGENTS)
    options.at_least("--dim", args.dim, 1, maximum=options.MAX_DIM)
    options.at_least("--threads", args.threads, 1, maximum=options.MAX_THREADS)
    device = check_device(args.device)
    try:
        config = MemoryConfig(dim=args.dim)
    except ConfigError as err:
        raise ConfigError(f"--dim {args.dim}: {err}") from None
    return device, config


def run(args: argparse.Namespace) -> int:
    device, config = check_args(args)
    out = check_writable(args.out, args.force)
    out_csv = check_writable(Path(out).with_suffix(".csv"), args.force)
    torch.set_num_threads(args.threads)
    rows = []
    for n in args.agents:
        mem_ms, trk_ms = time_memory(n, config, args.frames, device)
        rows.append({"agents": n, "memory_ms": round(mem_ms, 3), "tracker_ms": round(trk_ms, 3),
                     "total_ms": round(mem_ms + trk_ms, 3)})
        print(f"L={n:4d}  memory {mem_ms:7.2f} ms  tracker {trk_ms:7.2f} ms  total {mem_ms + trk_ms:7.2f} ms (median/frame)")
    result = {"device": str(device), "threads": args.threads, "cpu": cpu_description(),
              "config": {"dim": config.dim, "horizon": config.horizon, "tokens_per_frame": config.tokens_per_frame},
              "timing": rows}
    if args.stream:
        s = rss_stream(args.stream_agents, config, args.stream, device)
        print(f"RSS over {s['frames']} frames (L={s['agents']}): start {s['rss_start_mib']:.1f} MiB, after warm-up "
              f"{s['rss_after_warmup_mib']:.1f}, end {s['rss_end_mib']:.1f}, max {s['rss_max_mib']:.1f} "
              f"(growth after warm-up {s['growth_after_warmup_mib']:+.1f} MiB; {s['tracks_end']} live tracks)")
        result["rss"] = s
    if args.noise_dataroot:
        rows_n = noise_by_weather(args.noise_dataroot)
        by = {}
        for r in rows_n:
            by.setdefault(r["weather"], []).append(r)
        for w, rs in sorted(by.items()):
            print(f"weather {w:6s} scenes {len(rs):2d}  isolated share {np.mean([r['isolated_share'] for r in rs]):.4f}  "
                  f"r_t mean {np.mean([r['reliability'] for r in rs]):.3f} "
                  f"[{min(r['reliability_min'] for r in rs):.3f}, {max(r['reliability_max'] for r in rs):.3f}]")
        result["noise"] = rows_n
    atomic_write_text(out, json.dumps(result, indent=2))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out_csv, buf.getvalue())
    print(f"wrote {out} and {out_csv}")
    return 0
