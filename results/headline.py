"""README.md's headline table ("Results next to the paper's"), generated from the committed result files.

    python results/headline.py            # rewrite the table between the README's markers
    python results/headline.py --check    # exit 1 if the README's table differs from the files

The table sits between ``<!-- headline:begin -->`` and ``<!-- headline:end -->``. Each row is a
claim of the paper, the paper's figure (quoted here: the paper is not a file of this
repository) and ours, read from the file that holds it (``SOURCES``; docs/results.md gives the
command that wrote each file). A figure edited by hand in the README, or a result file changed
without regenerating the README, makes ``--check`` fail (tests/test_results_files.py runs it).

Standard library only, run from anywhere: paths are relative to the repository root (the
folder above this file), never to the working directory. This lives outside ``ehope/``
because the library never reads the repository tree.
"""
from __future__ import annotations

import argparse
import csv
import difflib
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- headline:begin -->", "<!-- headline:end -->"

SOURCES = {  # every file a figure of the table comes from
    "longtail": "results/longtail_shipped.json",  # ehope eval of the shipped weights on the long-tail suite
    "routing": "benchmarks/results/routing.json",  # ehope bench routing: adaptive vs static deep per family
    "scaling": "benchmarks/results/scaling_v10.json",  # ehope bench scaling: GHN vs Transformer
    "lid_frames": "benchmarks/results/lid_frames_v3.csv",  # ehope lid: d̂ per frame (world 3, the weights' world)
    "lid_separation": "benchmarks/results/lid_separation_v3.csv",  # ehope lid: AUROC complex vs simple frames
    "figure6": "docs/memory_figure6_work_zone.json",  # ehope memory-case: the Figure 6 case
}
LID_SPACE = "d_pillar_rp"  # the LID monitor's default space (docs/lid.md)
MEMORYLESS = {"greedy": "greedy", "kalman": "Kalman"}  # the trackers without memory, as the table names them


# ---------------------------------------------------------------------------------------
# Reading and formatting


def load(key: str, root: Path):
    path = root / SOURCES[key]
    if not path.is_file():
        raise SystemExit(f"headline: {SOURCES[key]} not found (under {root})")
    if path.suffix == ".csv":
        with open(path, newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))
    return json.loads(path.read_text(encoding="utf-8"))


def pct(v: float) -> str:
    """A share in percent, one decimal: 12.4."""
    return f"{100 * v:.1f}"


def pct_short(v: float) -> str:
    """A share in percent without a trailing .0: 50, 66.7."""
    return f"{100 * v:.1f}".removesuffix(".0")


def with_interval(m: dict, key: str, value: float) -> str:
    """The figure, and its 95 % scene-bootstrap interval where the file has one (``ehope eval``'s
    ``intervals``)."""
    iv = (m.get("intervals") or {}).get(key)
    if isinstance(iv, dict) and iv.get("low") is not None and iv.get("high") is not None:
        return f"{pct(value)} ({pct(iv['low'])}–{pct(iv['high'])})"
    return pct(value)


def times(ratio: float) -> str:
    """Transformer ÷ GHN latency as "5.9× faster" or "3.3× slower"."""
    return f"{ratio:.1f}× faster" if ratio >= 1 else f"{1 / ratio:.1f}× slower"


def threads(n: int) -> str:
    return f"{n} thread" if n == 1 else f"{n} threads"


def one(rows: list[dict], what: str, **match) -> dict:
    found = [r for r in rows if all(r.get(k) == v for k, v in match.items())]
    if len(found) != 1:
        raise SystemExit(f"headline: {len(found)} entries of {what} match {match}, expected one")
    return found[0]


# ---------------------------------------------------------------------------------------
# The rows: (claim, the paper's figure, ours)


def longtail_row(root: Path) -> tuple[str, str, str]:
    m = load("longtail", root)
    return ("Long-tail suite: mAP / LT-mAP (paper: CARLA-LongTail, adaptive)", "71.4 / 56.8",
            (f"{with_interval(m, 'map', m['map'])} / {with_interval(m, 'lt_map', m['lt_map'])} "
            f"(NDS {with_interval(m, 'nds', m['nds'])}; embedded long-tail suite)"))


def occ_track_row(root: Path) -> tuple[str, str, str]:
    m = load("longtail", root)
    occ = m["occlusion"]
    hope = occ["hope"]
    best = max(occ[t]["occ_track"] for t in MEMORYLESS)
    names = " and ".join(MEMORYLESS[t] for t in MEMORYLESS if occ[t]["occ_track"] == best)
    iv = ((m.get("intervals") or {}).get("occ_track") or {}).get("hope")
    span = f", 95 % interval {pct_short(iv['low'])}–{pct_short(iv['high'])} %" if iv and iv.get("low") is not None else ""
    return ("Occ-Track, occlusions > 5 s: ours vs the best memoryless tracker", "61.3 % vs 38.7 % (TransFusion)",
            (f"{pct_short(hope['occ_track'])} % ({hope['successes']}/{hope['events']} events{span}) vs "
            f"{pct_short(best)} % ({names})"))


def compute_row(root: Path) -> tuple[str, str, str]:
    m = load("longtail", root)
    return ("Compute, adaptive vs static deep", "21.7 vs 35.1 GFLOPs (−38 %)",
            (f"{m['gflops_per_frame_mean']:.2f} vs {m['routes']['deep']['gflops_per_frame']:.2f} GFLOPs "
            f"(−{100 * m['gflops_saving_vs_deep']:.0f} %, memory included)"))


def highway_row(root: Path) -> tuple[str, str, str]:
    r = load("routing", root)
    h = r["families"]["highway"]
    short = "but only " if h["latency_cut"] < 0.38 else ""  # below the paper's −38 %
    return ("Highway frames: compute / latency cut by routing", "−38 % latency, no accuracy loss",
            (f"−{100 * h['gflops_cut']:.0f} % GFLOPs, {short}−{100 * h['latency_cut']:.0f} % latency "
            f"({threads(r['threads'])})"))


def growth_row(root: Path) -> tuple[str, str, str]:
    s = load("scaling", root)
    ghn = one(s["growth"], "growth", model="ghn", route=2, threads=1, **{"from": 192, "to": 384})
    tf = one(s["growth"], "growth", model="transformer", route=2, threads=1, **{"from": 192, "to": 384})
    return ("GHN vs Transformer: t(384) / t(192)", "≈ 2.0× vs ≈ 3.2×",
            f"{ghn['ratio']:.2f}× vs {tf['ratio']:.2f}× (deep route, 1 thread)")


def speed_384_row(root: Path) -> tuple[str, str, str]:
    s = load("scaling", root)
    x = one(s["speedup"], "speedup", route=2, threads=1, agents=384)["transformer_over_ghn"]
    return ("GHN vs Transformer speed at L = 384", "7.4× faster", f"{times(x)} ({x:.2f}×)")


def speed_16384_row(root: Path) -> tuple[str, str, str]:
    s = load("scaling", root)
    x1 = one(s["speedup"], "speedup", route=2, threads=1, agents=16384)["transformer_over_ghn"]
    x2 = one(s["speedup"], "speedup", route=2, threads=2, agents=16384)["transformer_over_ghn"]
    second = f"{x2:.1f}×" if (x1 >= 1) == (x2 >= 1) else times(x2)
    return ("GHN vs Transformer speed at L = 16384", "—", f"{times(x1)} (1 thread), {second} (2 threads)")


def lid_row(root: Path) -> tuple[str, str, str]:
    frames = load("lid_frames", root)
    mean = {fam: statistics.fmean(float(f[LID_SPACE]) for f in frames if f["family"] == fam)
            for fam in ("highway", "intersection")}
    auroc = float(one(load("lid_separation", root), "lid_separation", signal=LID_SPACE)["auroc"])
    return ("LID d̂, highway vs intersection (mean per family)", "3.2 vs 14.5",
            (f"{mean['highway']:.2f} vs {mean['intersection']:.2f}: a narrow range; AUROC complex vs simple frames "
            f"{auroc:.2f}"))


def figure6_row(root: Path) -> tuple[str, str, str]:
    case = load("figure6", root)["with memory (HOPE)"]
    last = case[-1]
    sign = [r for r in last["rules"] if r["kind"] == "speed_limit" and r["source"] == "memory"]
    ours = f"yes (presence {sign[0]['confidence']:.2f} at t = {last['t']:g} s)" if sign else f"no (at t = {last['t']:g} s)"
    return ("Memory recalls a hidden speed-limit sign (Figure 6)", "yes", ours)


ROWS = (longtail_row, occ_track_row, compute_row, highway_row, growth_row, speed_384_row, speed_16384_row, lid_row,
        figure6_row)


def table(root: Path = ROOT) -> str:
    lines = ["| claim (paper) | paper | ours |", "|---|---|---|"]
    lines += ["| " + " | ".join(row(root)) + " |" for row in ROWS]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# The README block


def split_readme(text: str, name: str) -> tuple[str, str, str]:
    """(before and the begin marker line, the block, the end marker line and after)."""
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise SystemExit(f"headline: {name} must hold {BEGIN} and {END} once each")
    head, rest = text.split(BEGIN, 1)
    block, tail = rest.split(END, 1)
    if not block.startswith("\n"):
        raise SystemExit(f"headline: {name}: {BEGIN} must end its line")
    return head + BEGIN + "\n", block[1:], END + tail


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only compare: exit 1 if README's table differs")
    p.add_argument("--readme", type=Path, default=ROOT / "README.md", help="the README to check or rewrite")
    p.add_argument("--root", type=Path, default=ROOT, help="repository root holding the result files")
    args = p.parse_args(argv)
    text = args.readme.read_text(encoding="utf-8")
    head, block, tail = split_readme(text, str(args.readme))
    wanted = table(args.root)
    if args.check:
        if block == wanted:
            print(f"{args.readme}: the headline table matches the result files")
            return 0
        diff = difflib.unified_diff(block.splitlines(), wanted.splitlines(), "README (as committed)",
                                    "from the result files", lineterm="")
        print(f"{args.readme}: the headline table differs from the result files; run python results/headline.py",
              file=sys.stderr)
        print("\n".join(diff), file=sys.stderr)
        return 1
    if block != wanted:
        fd, tmp = tempfile.mkstemp(dir=args.readme.parent, prefix=".readme.")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(head + wanted + tail)
        os.chmod(tmp, args.readme.stat().st_mode & 0o777)
        os.replace(tmp, args.readme)
    print(f"{'rewrote' if block != wanted else 'unchanged:'} {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
