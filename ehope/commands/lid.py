"""``ehope lid DATAROOT``: does LID find scene complexity? d̂ per frame and family, Figure 4, AUROC.

The measurement is ``ehope.metrics.lid_analysis``; outputs in ``--out``: ``frames.csv``
(one row per frame), ``separation.csv`` and ``separation.md`` (the table), ``families.png``
(the figure).

``ehope lid FOLDER`` (a folder of point files, or one file, read as ``ehope detect`` reads
them: ``--format``, ``--lidar-to-ego``, ``--intensity-scale``) has no scene families to
separate: it prints d̂ per frame in each ``--spaces`` feature space and writes ``frames.csv``.
"""
from __future__ import annotations

import argparse
import csv
import io
import math
from pathlib import Path

import numpy as np

from ehope.commands import argtypes
from ehope.commands.calibrate import add_lid_options, open_frames
from ehope.commands.detect import add_point_file_options, folder_frames
from ehope.data.frames import is_dataroot
from ehope.data.side_table import load_side_table
from ehope.errors import ConfigError, DataError
from ehope.io import atomic_write_text, check_writable
from ehope.lid.calibrate import load_calibration, parse_shares, thresholds_from_shares
from ehope.lid.monitor import LIDConfig
from ehope.metrics.lid_analysis import (
    COMPLEX_FAMILIES,
    FAMILY_ORDER,
    SIMPLE_FAMILIES,
    SPACES,
    best_lid,
    column,
    draw_families,
    frames_csv,
    measure_frames,
    separation_table,
    stem_embedder,
    table_markdown,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_lid_options(parser)
    parser.add_argument("--out", default="runs/lid", help="output folder (default: runs/lid)")
    parser.add_argument("--calibration", default=None,
                        help="LID calibration file (ehope calibrate) whose τ1, τ2 are drawn for its feature space; "
                             "other spaces get thresholds at --target-shares on this split")
    parser.add_argument("--target-shares", default="0.4,0.35,0.25",
                        help="shallow,medium,deep shares that place the drawn thresholds (default: 0.4,0.35,0.25)")
    parser.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the random baseline (default: 0)")
    parser.add_argument("--spaces", default=",".join(SPACES),
                        help=f"feature spaces to measure, comma-separated (default: {','.join(SPACES)})")
    parser.add_argument("--stem-config", default=None,
                        help="detector config, a YAML path or a shipped name such as ehope_tiny: also measure d̂ of its pillar-encoder embeddings (d_stem)")
    parser.add_argument("--stem-checkpoint", default=None,
                        help="trained detector checkpoint (NAME.safetensors; its stored config unless --stem-config): "
                             "measure d̂ of its pillar-encoder embeddings")
    add_point_file_options(parser)  # DATAROOT may also be a folder of point files (or one file): d̂ per frame


def run(args: argparse.Namespace) -> int:

    out = check_writable(args.out, args.force, kind="dir")
    source = Path(args.dataroot)
    if source.exists() and not (source.is_dir() and is_dataroot(source, args.version)):
        return _run_on_files(args, source, out)
    shares = parse_shares(args.target_shares)
    if args.sweeps is None:
        args.sweeps = 3
    frames = open_frames(args)
    try:
        families = load_side_table(args.dataroot).sample_families()
    except (DataError, FileNotFoundError) as err:
        raise DataError(f"ehope lid needs the simulator's side table for scene families: {err}") from None
    spaces = tuple(s.strip() for s in args.spaces.split(",") if s.strip())
    if not spaces or not set(spaces) <= set(SPACES):
        raise ConfigError(f"--spaces: choose from {','.join(SPACES)}, got {args.spaces!r}")
    cal = load_calibration(args.calibration) if args.calibration else None  # before the long part
    rows = measure_frames(frames, families, progress=not args.no_progress, seed=args.seed, spaces=spaces,
                          stem_fn=stem_embedder(args.stem_config, args.stem_checkpoint)
                          if (args.stem_config or args.stem_checkpoint) else None)
    n_simple = sum(r["family"] in SIMPLE_FAMILIES for r in rows)
    n_complex = sum(r["family"] in COMPLEX_FAMILIES for r in rows)
    if n_simple == 0 or n_complex == 0:
        print(f"warning: {n_simple} simple and {n_complex} complex frames; AUROC is undefined without both")
    table = separation_table(rows)
    norm = args.density_norm or LIDConfig().density_norm
    thresholds = {}
    for space in spaces:
        if cal is not None and cal.lid.feature_space == space and cal.lid.density_norm == norm:
            thresholds[space] = (cal.tau1, cal.tau2)
        else:
            d = np.array([r[column(space, norm)] for r in rows], float)
            try:
                thresholds[space] = thresholds_from_shares(d, shares)[:2]
            except DataError:
                thresholds[space] = (math.nan, math.nan)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "frames.csv", frames_csv(rows))
    md = table_markdown(table, n_simple, n_complex)
    atomic_write_text(out / "separation.md", md)
    sep_csv = io.StringIO()
    w = csv.writer(sep_csv, lineterminator="\n")
    w.writerow(["signal", "kind", "auroc", "ci_low", "ci_high", "rho_points", "n_invalid"])
    for t in table:
        w.writerow([t.signal, t.kind, f"{t.auroc:.4f}", f"{t.ci_low:.4f}", f"{t.ci_high:.4f}", f"{t.rho_points:.4f}", t.n_invalid])
    atomic_write_text(out / "separation.csv", sep_csv.getvalue())
    draw_families(rows, thresholds, norm, out / "families.png")
    print(md)
    fam_means = {}
    for f in FAMILY_ORDER:
        for space in spaces:
            x = np.array([r[column(space, norm)] for r in rows if r["family"] == f], float)
            if len(x):
                fam_means.setdefault(f, {})[space] = float(np.nanmean(x)) if np.isfinite(x).any() else math.nan
    print("mean d̂ per family (" + ", ".join(spaces) + f"; density_norm={norm}):")
    for f, m in fam_means.items():
        print(f"  {f:13s} " + "  ".join(f"{m.get(s, math.nan):6.2f}" for s in spaces))
    best = best_lid(table)
    baselines = [t for t in table if t.kind == "baseline" and t.signal != "random"]
    top_base = max(baselines, key=lambda t: t.auroc if math.isfinite(t.auroc) else -1)
    print(f"best LID signal: {best.signal} (AUROC {best.auroc:.3f}); best simpler signal: {top_base.signal} "
          f"(AUROC {top_base.auroc:.3f})" + (" — LID loses to a simpler signal" if top_base.auroc > best.auroc else ""))
    print(f"wrote {out}/frames.csv, separation.csv, separation.md, families.png")
    return 0


def _run_on_files(args: argparse.Namespace, source: Path, out) -> int:
    """d̂ per frame of a folder of point files (or one file): no families, so no separation table."""
    for flag, value, default in (("--split", args.split, None), ("--sweeps", args.sweeps, None),
                                 ("--calibration", args.calibration, None),
                                 ("--target-shares", args.target_shares, "0.4,0.35,0.25")):
        if value != default:
            raise ConfigError(f"{flag} applies to a nuScenes dataroot; {source} is a folder of point files "
                              f"(no {args.version}/ table folder in it), one sweep per file")
    if args.stride < 1:
        raise ConfigError(f"--stride must be ≥ 1, got {args.stride}")
    spaces = tuple(s.strip() for s in args.spaces.split(",") if s.strip())
    if not spaces or not set(spaces) <= set(SPACES):
        raise ConfigError(f"--spaces: choose from {','.join(SPACES)}, got {args.spaces!r}")
    frames = folder_frames(source, args)
    frames.files = frames.files[:: args.stride][: args.max_frames]
    print(f"reading {frames.describe()}")
    rows = measure_frames(frames, {}, progress=not args.no_progress, seed=args.seed, spaces=spaces,
                          stem_fn=stem_embedder(args.stem_config, args.stem_checkpoint)
                          if (args.stem_config or args.stem_checkpoint) else None)
    norm = args.density_norm or LIDConfig().density_norm
    names = [column(space, norm) for space in spaces] + (["d_stem"] if "d_stem" in rows[0] else [])
    width = max(len(r["sample_token"]) for r in rows)
    print(f"d̂ per frame (density_norm={norm}):")
    print(f"  {'file':{width}s} {'points':>8s} " + " ".join(f"{n:>12s}" for n in names))
    for r in rows:
        print(f"  {r['sample_token']:{width}s} {r['n_points']:8d} " + " ".join(f"{r[n]:12.3f}" for n in names))
    for r in rows:  # columns that mean nothing without a dataroot
        del r["family"], r["n_agents"], r["random"]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "frames.csv", frames_csv(rows))
    print(f"wrote {out}/frames.csv")
    return 0
