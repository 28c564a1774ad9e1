"""``ehope bench sim``: how fast the embedded world generates, and how big it is.

Generates long-tail scenarios end to end with ``generate_dataset`` (scene building, ray
casting, weather, writing every ``.pcd.bin`` and table) into a temporary folder, and
reports frames per second, seconds per 1,000 frames, MB per 1,000 frames and the
projected time of the full long-tail suite at its standard length (``SUITE_FRAMES`` per
scene, a scenario with a length of its own ``scene_frames``: 5,150 frames). By default it
renders the first ``--per-family`` scenarios of every family; ``--full`` renders the whole
suite (50 scenes of ``--frames``, the longer ones in proportion) and, at the standard
length, reports its measured time instead of a projection. Every scene renders ``scene_frames(scenario, --frames)``
frames, as ``ehope simulate`` renders it. A second pass times the
ray casting alone (no scene building, no writing) to show where the time goes.
Results go to ``benchmarks/results/sim.json`` and ``sim.csv``.

With ``--workdir W`` the data set is written to ``W/dataroot`` and kept. The benchmark times
generation from scratch, so an existing non-empty ``W/dataroot`` (a previous run's or anything
else) is refused unless ``--force``, which replaces the simulator's files there.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from ehope.commands.bench import options
from ehope.errors import ConfigError
from ehope.io import OutputExistsError, atomic_write_text, check_writable
from ehope.sim import generate_dataset
from ehope.sim.dataset import OWNED, remove_previous_run, render_scene
from ehope.sim.lidar import LidarConfig, RayCaster
from ehope.sim.scenarios import (
    FAMILIES,
    LONGTAIL_SCENARIOS,
    SUITE_FRAMES,
    build_scene,
    scene_frames,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--per-family", type=int, default=1, help="long-tail scenarios per family (default 1: 6 scenes)")
    parser.add_argument("--frames", type=int, default=SUITE_FRAMES,
                        help=f"frames per scene (default {SUITE_FRAMES}; a scenario with a length of its own "
                             "renders proportionally more)")
    parser.add_argument("--full", action="store_true",
                        help="render the whole long-tail suite (50 scenes of --frames, the longer ones in proportion)")
    parser.add_argument("--beams", type=int, default=LidarConfig.beams, help="LiDAR beams (default 32)")
    parser.add_argument("--azimuth-steps", type=int, default=LidarConfig.azimuth_steps,
                        help="LiDAR azimuth steps (default 1000)")
    parser.add_argument("--workdir", default=None,
                        help="keep the data in WORKDIR/dataroot, which must not hold data yet unless --force "
                             "(default: a temporary folder, removed after)")
    parser.add_argument("--out", default="benchmarks/results/sim.json", help="result JSON (a CSV is written beside it)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite existing results and replace a data set already in WORKDIR/dataroot")


def _size_bytes(root: Path) -> int:
    """Bytes of the data set the simulator wrote (its own entries only, not its work folder)."""

    tops = [root / name for name in OWNED if name != ".ehope_sim"]
    return sum(p.stat().st_size for top in tops if top.exists()
               for p in ([top] if top.is_file() else top.rglob("*")) if p.is_file())


def check_args(args: argparse.Namespace) -> None:
    """Refuse counts the run cannot use and a ``--workdir`` whose data set it would replace."""
    options.at_least("--per-family", args.per_family, 1, "long-tail scenarios per family", maximum=options.MAX_REPEATS)
    options.at_least("--frames", args.frames, 2, "frames per scene", maximum=options.MAX_FRAMES)
    options.at_least("--beams", args.beams, 1, maximum=options.MAX_BEAMS)
    options.at_least("--azimuth-steps", args.azimuth_steps, 8, maximum=options.MAX_AZIMUTH_STEPS)
    if args.workdir is None:
        return
    workdir = Path(args.workdir)
    root = workdir / "dataroot"
    for path in (workdir, root):
        if path.exists() and not path.is_dir():
            raise ConfigError(f"--workdir {args.workdir}: {path} is a file, not a folder")
    if root.is_dir() and any(root.iterdir()) and not args.force:
        raise OutputExistsError(
            f"--workdir {args.workdir}: {root} already holds data; bench sim generates its data set from scratch "
            "and would replace it: pass --force to let it, or give another --workdir")


def _clear(root: Path) -> None:
    """Remove what an earlier simulator run wrote in ``root`` (the files its manifest accounts
    for, nothing else; a dataset without a simulator manifest is refused), before timing."""

    # The manifest stays: generate_dataset(force=True) then finds an empty simulator data set,
    # not a folder of unknown files it must refuse (a user's file kept in samples/, say).
    remove_previous_run(root, keep_manifest=True)


def run(args: argparse.Namespace) -> int:

    check_args(args)
    out = check_writable(args.out, args.force)
    out_csv = check_writable(Path(out).with_suffix(".csv"), args.force)
    lidar = LidarConfig(beams=args.beams, azimuth_steps=args.azimuth_steps)
    if args.full:
        names = [s.name for s in LONGTAIL_SCENARIOS]
    else:
        names = [s.name for fam in FAMILIES for s in [x for x in LONGTAIL_SCENARIOS if x.family == fam][: args.per_family]]
    tmp = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="ehope-bench-sim-"))
    root = tmp / "dataroot"
    if args.workdir and args.force and root.is_dir():
        _clear(root)  # --force: replace the old data set, outside the timed part
    try:
        t0 = time.perf_counter()
        # Without --force, check_args has made sure the root is new or empty; with it, what
        # _clear left (files that are not the simulator's) stays, as generate_dataset keeps it too.
        generate_dataset(root, "longtail", frames=args.frames, seed=0, force=args.force, lidar=lidar, scenarios=names)
        wall = time.perf_counter() - t0
        size = _size_bytes(root)
    finally:
        if not args.workdir:
            shutil.rmtree(tmp, ignore_errors=True)
    scenario_of = {s.name: s for s in LONGTAIL_SCENARIOS}
    n_frames = sum(scene_frames(scenario_of[n], args.frames) for n in names)
    fps = n_frames / wall
    # The whole suite at its standard length, as ``ehope simulate --suite longtail`` renders it:
    # measured when --full rendered exactly that, projected from frames/s otherwise.
    suite_frames = sum(scene_frames(s, SUITE_FRAMES) for s in LONGTAIL_SCENARIOS)
    measured = args.full and args.frames == SUITE_FRAMES

    # Where the time goes: scene building + ray casting without any writing, per family.
    caster = RayCaster(lidar)
    cast_rows = []
    # With --full, one scenario per family is enough to see the split.
    firsts = [next(s.name for s in LONGTAIL_SCENARIOS if s.family == fam) for fam in FAMILIES]
    for name in firsts if args.full else names:
        sc = scenario_of[name]
        frames = scene_frames(sc, args.frames)
        rng = np.random.default_rng(0)
        t = time.perf_counter()
        spec = build_scene(sc, "bench", rng, frames, 1.0 / lidar.frequency_hz)
        t_build = time.perf_counter() - t
        t = time.perf_counter()
        n_pts = 0
        for pts, *_ in render_scene(spec, lidar, caster, rng):
            n_pts += len(pts)
        t_cast = time.perf_counter() - t
        cast_rows.append({"scenario": name, "family": sc.family, "agents": len(spec.agents),
                          "structures": len(spec.structures), "build_s": round(t_build, 3),
                          "cast_ms_per_frame": round(1000 * t_cast / frames, 2),
                          "points_per_frame": round(n_pts / frames)})

    result = {
        "scenes": len(names), "frames": n_frames, "beams": lidar.beams, "azimuth_steps": lidar.azimuth_steps,
        "wall_s": round(wall, 2), "frames_per_s": round(fps, 2), "s_per_1000_frames": round(1000 / fps, 1),
        "mb_per_1000_frames": round(size / 1e6 / n_frames * 1000, 1),
        "longtail_suite_frames": suite_frames,
        "longtail_suite_min": round(wall / 60, 2) if measured else round(suite_frames / fps / 60, 2),
        "longtail_measured": bool(measured),
    }
    meta = {"machine": platform.machine(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "load_avg_1min": round(os.getloadavg()[0], 2), "note": "single process, one core; CPU may be shared"}
    print(f"ehope bench sim: {n_frames} frames ({len(names)} scenes, {lidar.beams} beams x {lidar.azimuth_steps} steps)"
          f" in {wall:.1f} s -> {fps:.2f} frames/s, {result['mb_per_1000_frames']:.0f} MB per 1000 frames")
    what = "measured" if measured else "projected"
    print(f"  long-tail suite ({suite_frames} frames): {result['longtail_suite_min']:.1f} min ({what}); "
          f"target < 15 min; load average {meta['load_avg_1min']} on {meta['cpus']} CPUs")
    print(f"  {'scenario':40s} {'agents':>6s} {'structs':>7s} {'build s':>7s} {'cast ms/frame':>13s} {'points':>7s}")
    for r in cast_rows:
        print(f"  {r['scenario']:40s} {r['agents']:6d} {r['structures']:7d} {r['build_s']:7.2f} "
              f"{r['cast_ms_per_frame']:13.1f} {r['points_per_frame']:7d}")
    atomic_write_text(out, json.dumps({"meta": meta, "result": result, "per_scenario": cast_rows}, indent=2) + "\n")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(cast_rows[0].keys()), lineterminator="\n")
    w.writeheader()
    w.writerows(cast_rows)
    atomic_write_text(out_csv, buf.getvalue())
    print(f"  wrote {out} and {out_csv}")
    return 0
