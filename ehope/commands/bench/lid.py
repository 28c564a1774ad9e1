"""``ehope bench lid``: the LID monitor's cost per frame, side by side with scikit-dimension.

Cases (median ms per frame over ``--repeats`` runs after warm-up, ``--threads`` torch/BLAS
threads, on the CPU unless ``--device`` says otherwise):

* ``xyz``: a ~30k-point frame, the whole monitor (non-finite check, voxelisation,
  sub-sampling, KD-tree TwoNN). Target ≤ 10 ms at 1 thread.
* ``pillar_rp``: the same frame in the high-D space at its default budget (pillar
  descriptor + blocked torch TwoNN). Target ≤ 15 ms.
* ``stem``: caller-supplied embeddings (here: the detector's untrained ``PillarEncoder``
  output when ``ehope.model`` is importable), budget sub-sampling + TwoNN.
* For each, TwoNN alone on exactly the rows the monitor fed it vs ``skdim.id.TwoNN`` on the
  same rows (same estimate, checked to 1e-6): the speed ratio skdim / ours.
* With the detector available: ``EnhancedHOPE.predict`` on the same frame (tiny config,
  untrained), so the monitor's cost can be read as a share of a full frame.

The frame is the first frame of ``--dataroot`` with the most points up to 35k, or, without
a dataroot, a synthetic 32-beam × 1000-azimuth scan of a ground plane, boxes and clutter.
Results go to ``benchmarks/results/lid.json`` and ``lid.csv``.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import statistics
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ehope.commands.bench import options
from ehope.data import NuScenesFrames
from ehope.devices import check_device
from ehope.engine.machine import cpu_description
from ehope.errors import DataError
from ehope.io import atomic_write_text, check_writable
from ehope.lid import LIDConfig, LIDMonitor, TwoNN
from ehope.model.config import load_config
from ehope.model.detector import EnhancedHOPE
from ehope.structures import Frame


def synthetic_scan(seed: int = 0, beams: int = 32, azimuths: int = 1000) -> np.ndarray:
    """A plausible 32k-point sweep: ray-cast ground plane and box-shaped obstacles, some clutter."""
    rng = np.random.default_rng(seed)
    el = np.deg2rad(np.linspace(-25.0, 3.0, beams))
    az = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    E, A = (a.ravel() for a in np.meshgrid(el, az, indexing="ij"))
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=1)
    t = np.full(len(d), 80.0)
    down = d[:, 2] < -1e-6
    t[down] = np.minimum(1.8 / -d[down, 2], 80.0)  # ground at z = −1.8 m below the sensor
    for _ in range(25):  # axis-aligned boxes (cars, trucks, walls) by slab intersection
        c = np.r_[rng.uniform(-40, 40, 2), -1.8 + rng.uniform(0.7, 1.5)]
        half = np.r_[rng.uniform(0.9, 6.0), rng.uniform(0.9, 1.4), rng.uniform(0.7, 1.5)]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (c - half) / d, (c + half) / d
        near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
        hit = (near <= far) & (near > 0.5) & (near < t)
        t[hit] = near[hit]
    keep = t < 80.0
    xyz = d[keep] * t[keep, None] + rng.normal(0, 0.02, (int(keep.sum()), 3))
    clutter = rng.uniform([-15, -15, -1.8], [15, 15, 2.0], size=(300, 3))
    xyz = np.concatenate([xyz, clutter])
    pts = np.zeros((len(xyz), 5), np.float32)
    pts[:, :3] = xyz
    pts[:, 3] = rng.uniform(0, 255, len(xyz))
    return pts


def frame_from_dataroot(dataroot: str, version: str) -> np.ndarray:

    frames = NuScenesFrames(dataroot, version, with_annotations=False)
    if len(frames) == 0:
        raise DataError(f"--dataroot {dataroot}: version {version} has no frames")
    best, best_n = None, -1
    for i in range(min(len(frames), 50)):
        pts = frames[i].points
        if best_n < len(pts) <= 35_000:
            best, best_n = pts, len(pts)
    if best is None:
        best = frames[0].points
    return best


def median_ms(fn, repeats: int, warmup: int = 3, clock=time.perf_counter) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return 1e3 * statistics.median(times)


def cpu_ms(fn, repeats: int) -> float:
    """Median process CPU time: on a shared machine it leaves out the time spent waiting for a core."""
    return median_ms(fn, repeats, warmup=1, clock=time.process_time)


class _Capture(LIDMonitor):
    """A monitor that keeps the rows it handed to TwoNN (to time TwoNN alone on them)."""

    def __init__(self, config):
        super().__init__(config)
        inner = self.twonn
        self.rows = None

        class _Spy:
            def fit(spy, rows):
                self.rows = np.array(rows, dtype=np.float64)
                return inner.fit(rows)

        self.twonn = _Spy()


def skdim_fit(rows: np.ndarray):
    import skdim

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return skdim.id.TwoNN(discard_fraction=0.1).fit(rows).dimension_


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataroot", default=None, help="take the frame from this dataroot (default: synthetic scan)")
    parser.add_argument("--version", default="v1.0-ehope", help="dataset version folder (default: v1.0-ehope)")
    parser.add_argument("--threads", type=int, default=1, help="torch/BLAS threads (default: 1)")
    parser.add_argument("--repeats", type=int, default=30, help="timed runs per case (default: 30)")
    parser.add_argument("--skdim-repeats", type=int, default=5, help="timed runs of scikit-dimension (default: 5)")
    parser.add_argument("--device", default="cpu", help="torch device of the high-D neighbour search (default: cpu)")
    parser.add_argument("--no-detector", action="store_true", help="skip the full-frame detector timing")
    parser.add_argument("--out", default="benchmarks/results/lid.json", help="result JSON (a CSV is written beside it)")
    parser.add_argument("--force", action="store_true", help="overwrite existing results")


def check_args(args: argparse.Namespace) -> None:
    options.at_least("--threads", args.threads, 1, maximum=options.MAX_THREADS)
    options.at_least("--repeats", args.repeats, 1, "timed runs per case", maximum=options.MAX_REPEATS)
    options.at_least("--skdim-repeats", args.skdim_repeats, 1, "timed runs of scikit-dimension", maximum=options.MAX_REPEATS)
    check_device(args.device)


def run(args: argparse.Namespace) -> int:
    check_args(args)
    out = check_writable(args.out, args.force)
    out_csv = check_writable(Path(out).with_suffix(".csv"), args.force)
    torch.set_num_threads(args.threads)
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    pts = frame_from_dataroot(args.dataroot, args.version) if args.dataroot else synthetic_scan()
    print(f"frame: {len(pts)} points ({'dataroot ' + args.dataroot if args.dataroot else 'synthetic scan'}), "
          f"{args.threads} thread(s), device {args.device}, torch {torch.__version__}")

    cases: list[tuple[str, LIDConfig, object]] = [
        ("xyz", LIDConfig(feature_space="xyz", device=args.device), None),
        ("xyz_dn", LIDConfig(feature_space="xyz", density_norm="range_strata", device=args.device), None),
        ("pillar_rp", LIDConfig(feature_space="pillar_rp", device=args.device), None),
    ]
    detector = None
    if not args.no_detector:
        try:
            detector = EnhancedHOPE(load_config("ehope_tiny")).eval()
            with torch.no_grad():
                stem = detector.pillars.embed(torch.from_numpy(np.asarray(pts, np.float32)))
            cases.append(("stem", LIDConfig(feature_space="stem", device=args.device), stem))
        except Exception as err:  # the detector is optional here; say why it was skipped
            print(f"detector timing skipped: {type(err).__name__}: {err}")
            detector = None

    results = []
    for name, cfg, stem in cases:
        mon = _Capture(cfg)
        est = mon.estimate(pts, stem=stem)
        total = median_ms(lambda: mon.estimate(pts, stem=stem), args.repeats)
        total_cpu = cpu_ms(lambda: mon.estimate(pts, stem=stem), args.repeats)
        rows = mon.rows
        ours_twonn = TwoNN(discard_fraction=cfg.discard_fraction, device=args.device)
        ours = median_ms(lambda: ours_twonn.fit(rows), args.repeats)
        sk_value = skdim_fit(rows)
        sk = median_ms(lambda: skdim_fit(rows), args.skdim_repeats, warmup=1)
        ours_value = ours_twonn.fit(rows).d_fit
        target = 10.0 if name.startswith("xyz") else 15.0
        r = {
            "case": name, "rows": int(rows.shape[0]), "dims": int(rows.shape[1]), "d_hat": est.d_hat,
            "monitor_ms": round(total, 3), "monitor_cpu_ms": round(total_cpu, 3), "target_ms": target, "twonn_ms": round(ours, 3), "skdim_ms": round(sk, 3),
            "speedup_vs_skdim": round(sk / ours, 2), "speedup_monitor_vs_skdim": round(sk / total, 2),
            "same_estimate": bool(abs(ours_value - sk_value) < 1e-6), "abs_diff_vs_skdim": float(abs(ours_value - sk_value)),
        }
        results.append(r)
        print(f"{name:10s} rows {r['rows']:5d}×{r['dims']:<3d} d̂ {est.d_hat:6.3f} | monitor {total:7.2f} ms wall, "
              f"{total_cpu:6.2f} ms CPU (target ≤ {target:.0f}) | TwoNN {ours:7.2f} ms vs skdim {sk:8.2f} ms → {sk / ours:5.1f}× "
              f"(monitor incl. features {sk / total:5.1f}×) | same estimate: {r['same_estimate']}")

    frame_ms = None
    if detector is not None:

        frame = Frame(points=np.asarray(pts, np.float32), timestamp=0, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4))
        with torch.no_grad():
            frame_ms = median_ms(lambda: detector.predict([frame]), max(5, args.repeats // 5), warmup=2)
        mon_ms = next(r["monitor_ms"] for r in results if r["case"] == detector.monitor.config.feature_space) \
            if detector.monitor is not None and any(r["case"] == detector.monitor.config.feature_space for r in results) \
            else results[0]["monitor_ms"]
        print(f"full frame (EnhancedHOPE tiny config, untrained, predict incl. its LID routing): {frame_ms:.1f} ms; "
              f"the monitor is {100 * mon_ms / frame_ms:.1f} % of it")

    meta = {"points": int(len(pts)), "threads": args.threads, "device": args.device, "torch": torch.__version__,
            "machine": cpu_description(), "cpu_count": os.cpu_count(),
            "source": args.dataroot or "synthetic_scan", "detector_frame_ms": frame_ms,
            "load_average_1min": round(os.getloadavg()[0], 2),
            "note": "measured on a shared CPU; medians are noisy (CPU-time medians less so)"}
    atomic_write_text(out, json.dumps({"meta": meta, "results": results}, indent=2) + "\n")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(results[0].keys()), lineterminator="\n")
    w.writeheader()
    w.writerows(results)
    atomic_write_text(out_csv, buf.getvalue())
    print(f"wrote {out} and {out_csv}")
    return 0
