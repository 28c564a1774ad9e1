"""``ehope simulate``: write the embedded world as a nuScenes-schema dataroot."""
from __future__ import annotations

import argparse
import time

from ehope.commands import argtypes
from ehope.sim.dataset import SUITES, WORLD_VERSION, generate_dataset
from ehope.sim.lidar import SENSORS, LidarConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--suite", choices=SUITES, default="longtail",
                        help="longtail: the 50 scripted scenarios (split 'longtail'); "
                             "train: randomised scenes from the same families (splits synth_train/synth_val); default: %(default)s")
    parser.add_argument("--scenes", type=int, default=None,
                        help="number of scenes (longtail: the first N scenarios, default 50; train: default 60)")
    parser.add_argument("--scenario", action="append", default=None, metavar="NAME",
                        help="long-tail scenario to render by name (repeatable; e.g. occlusion_car_behind_bus); "
                             "instead of --scenes (giving both is an error)")
    parser.add_argument("--frames", type=int, default=100, help="frames per scene at 10 Hz (default 100)")
    parser.add_argument("--seed", type=argtypes.seed, default=0, help="random seed; the same seed gives the same bytes (default: %(default)s)")
    parser.add_argument("--out", required=True, help="dataroot folder to write (nuScenes layout, version v1.0-ehope)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite an existing dataset at --out: deletes only the files an earlier "
                             "ehope simulate run wrote there (never a folder's other contents; a folder "
                             "holding another dataset is refused); also needed to replace a data set of an "
                             "older world version, which is never resumed or extended")
    parser.add_argument("--sensor", choices=SENSORS, default="nuscenes",
                        help="LiDAR preset (ehope.sim.lidar.SENSOR_PRESETS): nuscenes: LIDAR_TOP-like (32 beams, "
                             "1,084 jittered firings, 100 m, tilted mount, a record per ray; world v2's sensor); "
                             "kitti: HDL-64E-like (64 beams, 120 m); v1: the world-1 sensor the shipped weights "
                             "were trained on (32 x 1,000, 80 m); default: %(default)s")
    presets = {name: LidarConfig.preset(name) for name in SENSORS}

    def preset_values(attr: str) -> str:
        return ", ".join(f"{name} {getattr(cfg, attr)}" for name, cfg in presets.items())

    parser.add_argument("--beams", type=int, default=None, help=f"LiDAR beams (default: the preset's: {preset_values('beams')})")
    parser.add_argument("--azimuth-steps", type=int, default=None,
                        help=f"LiDAR azimuth steps per revolution (default: the preset's: {preset_values('azimuth_steps')})")
    parser.add_argument("--range", type=argtypes.positive_float, default=None,
                        help=f"LiDAR maximum range in metres (default: the preset's: {preset_values('max_range')})")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    given = {"beams": args.beams, "azimuth_steps": args.azimuth_steps, "max_range": args.range}
    lidar = LidarConfig.preset(args.sensor, **{k: v for k, v in given.items() if v is not None})
    start = time.perf_counter()
    out = generate_dataset(args.out, args.suite, scenes=args.scenes, frames=args.frames, seed=args.seed,
                           force=args.force, lidar=lidar, progress=not args.no_progress, scenarios=args.scenario)
    print(f"wrote {out} (suite {args.suite}, world v{WORLD_VERSION}, sensor {args.sensor}, {time.perf_counter() - start:.1f} s); "
          f"load with NuScenes(version='v1.0-ehope', dataroot='{out}')")
    return 0
