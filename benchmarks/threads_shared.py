"""Per-frame latency of the shipped detector on a quiet and on a shared CPU, by thread setting.

Each cell runs in a fresh process (OpenMP reads its wait policy once, when torch loads):
torch threads 1 or 2, OpenMP wait policy as ``ehope`` sets it (PASSIVE) or OpenMP's own
default (threads spin while waiting); "busy" cells run one other CPU-bound process for the
whole cell, as a second job on the machine would.

    python -m benchmarks.threads_shared DATAROOT benchmarks/results/threads_shared.json [--frames 30]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

CELL = r"""
import json, sys, time, statistics, torch
from ehope.data import NuScenesFrames
from ehope.engine.inference import data_sweeps, load_model
torch.set_num_threads(int(sys.argv[2]))
model, _, meta = load_model(None)
# The frames as the weights were trained on them: their stacked sweeps.
frames = NuScenesFrames(sys.argv[1], split="longtail", sweeps=data_sweeps(meta), with_annotations=False)
order = [i for s in frames.scene_names() for i in frames.frames_of_scene(s)][: int(sys.argv[3]) + 3]
times = []
for k, i in enumerate(order):
    f = frames[i]
    t = time.perf_counter()
    model.predict([f])
    if k >= 3:
        times.append(time.perf_counter() - t)
print(json.dumps({"median_ms": 1e3 * statistics.median(times), "max_ms": 1e3 * max(times)}))
"""


def _spin(stop) -> None:
    x = 0
    while not stop.is_set():
        x = (x * 1103515245 + 12345) % 2147483648


def cell(dataroot: str, threads: int, policy: str | None, busy: bool, frames: int) -> dict:
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    stop = mp.Event()
    hog = mp.Process(target=_spin, args=(stop,)) if busy else None
    if hog:
        hog.start()
        time.sleep(0.5)
    try:
        out = subprocess.run([sys.executable, "-c", CELL, dataroot, str(threads), str(frames)], env=env,
                             capture_output=True, text=True, check=True, timeout=1800)
    finally:
        if hog:
            stop.set()
            hog.join()
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataroot", help="a long-tail dataroot (e.g. runs/demo/data)")
    ap.add_argument("out", help="result JSON")
    ap.add_argument("--frames", type=int, default=30, help="timed frames per cell (default: %(default)s)")
    args = ap.parse_args()
    from ehope.engine.machine import cpu_description
    from ehope.io import atomic_write_json

    rows = []
    for busy in (False, True):
        for threads, policy, label in ((2, None, "2 threads, OpenMP default (spin)"), (2, "PASSIVE", "2 threads, PASSIVE (ehope's default)"),
                                       (1, "PASSIVE", "1 thread, PASSIVE")):
            r = cell(args.dataroot, threads, policy, busy, args.frames)
            rows.append({"setting": label, "threads": threads, "omp_wait_policy": policy or "(unset)",
                         "busy_process": busy, **r})
            print(f"{'busy' if busy else 'quiet':<6}{label:<40}{r['median_ms']:9.1f} ms median{r['max_ms']:9.1f} max", flush=True)
    atomic_write_json(Path(args.out), {"cpu": cpu_description(), "cores": os.cpu_count(), "frames": args.frames,
                                       "rows": rows}, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
