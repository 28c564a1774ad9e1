"""``make bench``: every ``ehope bench`` benchmark in one go, into ``runs/bench/``.

    python -m benchmarks.run_all                  # each with its own defaults (the scaling sweep alone ~7 min)
    python -m benchmarks.run_all --quick          # small presets (~40 s here): a smoke run of all five
    python -m benchmarks.run_all --only scaling lid --out /tmp/bench

The figures the README quotes live in ``benchmarks/results/`` and were made by the commands
printed beside them; this runner writes elsewhere (default ``runs/bench/``, its own output
folder, refreshed on each run) and refuses ``--out`` inside ``benchmarks/results/``, so it never
overwrites them. ``routing`` times the shipped detector on the demo's data set: it is skipped,
with a message, until ``make demo`` has made it (or pass ``--routing-dataroot``, which must
exist). Exit status: 0 if every benchmark that ran succeeded, 2 for bad arguments.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# name → (arguments always passed, extra arguments of the --quick preset). "{out}" is the
# output folder.
BENCHMARKS: dict[str, tuple[list[str], list[str]]] = {
    "sim": (["--out", "{out}/sim.json"], ["--frames", "20"]),
    "lid": (["--out", "{out}/lid.json"], ["--repeats", "5", "--skdim-repeats", "2"]),
    "memory": (["--out", "{out}/memory.json"], ["--frames", "20", "--stream", "500"]),
    "scaling": (["--out", "{out}", "--name", "scaling", "--no-progress"],
                ["--agents", "192", "384", "1024", "--threads", "1", "--repeats", "3", "--qr-route", "--polar-route",
                 "--cholesky-route"]),
    "routing": (["--out", "{out}/routing.json"], ["--frames", "10"]),
}
DEMO_DATA = Path("runs/demo/data")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.run_all", description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="+", choices=list(BENCHMARKS), metavar="NAME",
                   help=f"run only these benchmarks (of {', '.join(BENCHMARKS)}; default: all)")
    p.add_argument("--quick", action="store_true", help="small presets: a smoke run of every benchmark")
    p.add_argument("--out", type=Path, default=Path("runs/bench"),
                   help="output folder (default: runs/bench; its files are replaced on each run)")
    p.add_argument("--routing-dataroot", type=Path, default=None,
                   help="long-tail dataroot for the routing benchmark (default: the demo's, runs/demo/data)")
    return p.parse_args(argv)


RECORDED = Path(__file__).resolve().parent / "results"


def main(argv=None) -> int:
    from ehope.cli import main as ehope

    args = parse_args(argv)
    names = args.only or list(BENCHMARKS)
    out = args.out.resolve()
    if out == RECORDED or RECORDED in out.parents:
        print(f"run_all: --out {args.out} is the recorded results folder ({RECORDED}); this runner replaces its "
              "outputs on every run, so it writes elsewhere. Re-record a figure with its own `ehope bench` command "
              "(printed in the README), which refuses to overwrite without --force.", file=sys.stderr)
        return 2
    if args.routing_dataroot is not None and not args.routing_dataroot.is_dir() and "routing" in names:
        print(f"run_all: --routing-dataroot {args.routing_dataroot} is not a folder", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    results: list[tuple[str, str, float]] = []
    for name in names:
        fixed, quick = BENCHMARKS[name]
        argv_b = ["bench", name, *(a.replace("{out}", str(args.out)) for a in fixed), *(quick if args.quick else []),
                  "--force"]
        if name == "routing":
            dataroot = args.routing_dataroot or DEMO_DATA
            if not dataroot.is_dir():
                print(f"[skip] routing: no data set at {dataroot} (run `make demo` first, or pass --routing-dataroot)")
                results.append((name, "skipped", 0.0))
                continue
            argv_b += ["--dataroot", str(dataroot)]
        print(f"== ehope {' '.join(argv_b)}", flush=True)
        start = time.perf_counter()
        code = ehope(argv_b)
        results.append((name, "ok" if code == 0 else f"failed (exit {code})", time.perf_counter() - start))
    print("\nbenchmark   result              seconds")
    for name, status, seconds in results:
        print(f"{name:11} {status:19} {seconds:7.1f}")
    print(f"outputs in {args.out}")
    return 0 if all(status in ("ok", "skipped") for _, status, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
