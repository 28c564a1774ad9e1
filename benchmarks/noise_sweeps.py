"""The memory's sensor-noise estimate on stacked sweeps: all sweeps vs the newest only.

``isolated_share`` (Eq. 4's noise input, ``ehope.model.memory``) was calibrated on clouds of
one sweep. A model fed 3 stacked sweeps (the v2 weights) would search all of them: the
neighbours of older sweeps fill the gaps around a spurious echo, so p and r_t move, and the
search costs about three times as much. This measures, per weather, the isolated share and
r_t of (a) the single sweep, (b) the 3-sweep stack searched whole (the estimate before it
kept the newest sweep; emulated by zeroing the time-lag column), (c) the 3-sweep stack as
``isolated_share`` now reads it, with the median time per frame of (b) and (c), 1 thread.

    python -m benchmarks.noise_sweeps --dataroot data/longtail --out benchmarks/results/noise_sweeps.json
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ehope.data import NuScenesFrames
from ehope.data.side_table import load_side_table
from ehope.engine.machine import cpu_description
from ehope.io import atomic_write_json
from ehope.model.memory import ContextualGate, NoiseConfig, isolated_share


def reliability(p: float, config: NoiseConfig) -> float:
    return float(ContextualGate.reliability((p - config.midpoint) / config.scale))


def timed(fn, points) -> tuple[float, float]:
    t = time.perf_counter()
    p = fn(points)
    return p, time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", required=True, help="a long-tail dataroot (ehope simulate --suite longtail)")
    parser.add_argument("--split", default="longtail", help="split (default longtail)")
    parser.add_argument("--every", type=int, default=10, help="every K-th frame of each scene (default 10)")
    parser.add_argument("--sweeps", type=int, default=3, help="stacked sweeps to compare with one (default 3)")
    parser.add_argument("--out", required=True, help="result JSON")
    parser.add_argument("--force", action="store_true", help="overwrite --out")
    args = parser.parse_args()
    out = Path(args.out)
    if out.exists() and not args.force:
        raise SystemExit(f"{out} exists; pass --force to overwrite it")
    torch.set_num_threads(1)
    config = NoiseConfig()
    side = load_side_table(args.dataroot)
    one = NuScenesFrames(args.dataroot, split=args.split, with_annotations=False)
    stacked = NuScenesFrames(args.dataroot, split=args.split, sweeps=args.sweeps, with_annotations=False)
    by_weather: dict[str, dict[str, list[float]]] = {}
    scene_r: dict[str, list[float]] = {}  # per weather: each scene's mean r_t (one sweep)
    times_all, times_newest, equal = [], [], []
    scenes = one.scene_names()
    for name in tqdm(scenes, desc="scenes"):
        weather = side.scene_of_sample(one.ref(one.frames_of_scene(name)[0]).sample_token).weather
        r_scene = []
        for i in one.frames_of_scene(name)[args.every - 1::args.every]:  # skip each scene's first frames (one sweep)
            single = one[i].points
            stack = stacked[i].points
            whole = stack.copy()
            whole[:, 4] = 0.0  # one "sweep": the search sees every stacked point
            p1 = isolated_share(single, config)
            p_all, t_all = timed(lambda x: isolated_share(x, config), whole)
            p_new, t_new = timed(lambda x: isolated_share(x, config), stack)
            times_all.append(t_all)
            times_newest.append(t_new)
            equal.append(p_new == p1)
            row = by_weather.setdefault(weather, {k: [] for k in ("p1", "p_all", "p_new", "r1", "r_all", "r_new")})
            for key, p in (("1", p1), ("_all", p_all), ("_new", p_new)):
                row[f"p{key}"].append(p)
                row[f"r{key}"].append(reliability(p, config))
            r_scene.append(reliability(p1, config))
        scene_r.setdefault(weather, []).append(float(np.mean(r_scene)))
    result = {
        "command": "python -m benchmarks.noise_sweeps " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "force" and v is not None),
        "cpu": cpu_description(), "threads": 1, "sweeps": args.sweeps, "frames": len(times_all),
        "median_ms": {"all_sweeps": 1e3 * float(np.median(times_all)), "newest_sweep": 1e3 * float(np.median(times_newest))},
        "newest_equals_single_sweep": bool(all(equal)),
        "weather": {w: {k: {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v))}
                        for k, v in row.items()} | {"frames": len(row["p1"]), "scenes": len(scene_r[w]),
                                                    "scene_r1": {"min": min(scene_r[w]), "max": max(scene_r[w])}}
                    for w, row in sorted(by_weather.items())},
        "noise_config": {"midpoint": config.midpoint, "scale": config.scale},
    }
    atomic_write_json(out, result, indent=2)
    m = result["median_ms"]
    print(f"{result['frames']} frames ({result['cpu']}, 1 thread): all {args.sweeps} sweeps {m['all_sweeps']:.1f} ms, "
          f"newest sweep {m['newest_sweep']:.1f} ms; newest = single sweep: {result['newest_equals_single_sweep']}")
    for w, row in result["weather"].items():
        print(f"  {w:<6} p single {row['p1']['mean']:.4f}; r_t single {row['r1']['mean']:.3f} (scenes "
              f"{row['scene_r1']['min']:.3f}-{row['scene_r1']['max']:.3f}), stacked-all {row['r_all']['mean']:.3f}, "
              f"stacked-newest {row['r_new']['mean']:.3f}  ({row['scenes']} scenes, {row['frames']} frames)")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
