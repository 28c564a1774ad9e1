"""``ehope bench NAME`` refuses bad option values with one line naming the option (exit 2), before
anything is written, and ``bench sim --workdir`` never replaces a data set without --force."""
from __future__ import annotations

import json

import pytest

from ehope.cli import main

# Each case: (benchmark, arguments, the option the error must name). The fixed arguments keep a
# run short should the check ever be missing (the old code ran, or crashed, with these).
SIM = ["--per-family", "1", "--frames", "2", "--beams", "4", "--azimuth-steps", "8"]
LID = ["--repeats", "1", "--skdim-repeats", "1", "--no-detector"]
MEMORY = ["--agents", "8", "--frames", "1", "--stream", "0"]
SCALING = ["--agents", "8", "--threads", "1", "--repeats", "1", "--routes", "0", "--qr-route", "--cholesky-route",
           "--polar-route", "--no-progress"]
ROUTING = ["--frames", "2", "--warmup", "0"]
LATENCY = ["--frames", "2", "--warmup", "0", "--threads", "1"]

BAD = [
    ("sim", SIM + ["--per-family", "0"], "--per-family"),
    ("sim", SIM + ["--per-family", "-2"], "--per-family"),
    ("sim", SIM + ["--beams", "0"], "--beams"),  # was LidarConfig's message, naming no option
    ("sim", SIM + ["--azimuth-steps", "4"], "--azimuth-steps"),
    ("lid", LID + ["--repeats", "0"], "--repeats"),
    ("lid", LID + ["--skdim-repeats", "0"], "--skdim-repeats"),
    ("lid", LID + ["--threads", "0"], "--threads"),
    ("lid", LID + ["--device", "tpu"], "--device"),
    ("memory", MEMORY + ["--agents", "-4"], "--agents"),
    ("memory", MEMORY + ["--agents", "8", "0"], "--agents"),
    ("memory", MEMORY + ["--stream", "-5"], "--stream"),
    ("memory", MEMORY + ["--frames", "0"], "--frames"),  # wrote NaN into the JSON
    ("memory", MEMORY + ["--threads", "0"], "--threads"),
    ("memory", MEMORY + ["--stream", "5", "--stream-agents", "0"], "--stream-agents"),
    ("memory", MEMORY + ["--dim", "6"], "--dim"),  # was MemoryConfig's message, naming no option
    ("memory", MEMORY + ["--device", "tpu"], "--device"),
    ("latency", LATENCY + ["--frames", "0"], "--frames"),
    ("latency", LATENCY + ["--frames", "1000000000"], "--frames"),  # huge sizes: refused before any work
    ("memory", MEMORY + ["--agents", "100000000"], "--agents"),
    ("memory", MEMORY + ["--stream", "1000000000"], "--stream"),
    ("scaling", SCALING[:1] + ["10000000"] + SCALING[2:], "--agents"),
    ("sim", SIM + ["--azimuth-steps", "100000000"], "--azimuth-steps"),
    ("lid", LID + ["--repeats", "1000000000"], "--repeats"),
    ("latency", LATENCY + ["--warmup", "-1"], "--warmup"),
    ("latency", LATENCY + ["--threads", "1", "0"], "--threads"),
    ("latency", LATENCY + ["--threads", "100000"], "--threads"),
    ("routing", ROUTING + ["--frames", "0"], "--frames"),  # wrote an empty result
    ("routing", ROUTING + ["--frames", "-1"], "--frames"),  # was Python slicing: all but the last
    ("routing", ROUTING + ["--warmup", "-1"], "--warmup"),
    ("routing", ROUTING + ["--threads", "0"], "--threads"),
    ("scaling", SCALING + ["--density", "nan"], "--density"),
    ("scaling", SCALING + ["--density", "inf"], "--density"),
    ("scaling", SCALING + ["--max-seconds", "nan"], "--max-seconds"),
    ("scaling", SCALING + ["--max-seconds", "-1"], "--max-seconds"),
    ("scaling", SCALING + ["--warmup", "-1"], "--warmup"),
    ("scaling", SCALING + ["--dim", "6"], "--dim"),  # was AttentionConfig's message, naming no option
    ("scaling", SCALING + ["--transformer-max-agents", "-1"], "--transformer-max-agents"),
    ("scaling", SCALING + ["--routes", "5"], "--routes"),
    ("scaling", SCALING + ["--polar-route", "3"], "--polar-route"),
]


@pytest.mark.parametrize("bench, args, option", BAD, ids=[f"{b}{' '.join(a[-2:])}" for b, a, _ in BAD])
def test_bad_numbers_are_refused_naming_the_option(bench, args, option, tmp_path, capsys):
    out = tmp_path / "res"
    target = str(out) if bench == "scaling" else str(out / f"{bench}.json")
    # routing: a dataroot that does not exist, so only the option check can name the option.
    extra = ["--dataroot", str(tmp_path / "no-data")] if bench == "routing" else []
    assert main(["bench", bench, *args, *extra, "--out", target]) == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()  # nothing written


def _tiny_longtail(root, frames: int):
    from ehope.sim import LidarConfig, generate_dataset

    return generate_dataset(root, "longtail", frames=frames, seed=0, lidar=LidarConfig(beams=4, azimuth_steps=8),
                            progress=False, scenarios=["intersection_straight"])


def test_routing_refuses_a_warmup_that_leaves_no_frame_to_time(tmp_path, capsys):
    dataroot = _tiny_longtail(tmp_path / "data", frames=4)
    out = tmp_path / "res" / "routing.json"
    assert main(["bench", "routing", "--dataroot", str(dataroot), "--frames", "2", "--warmup", "4",
                 "--out", str(out)]) == 2  # the old code wrote a result with no families
    err = capsys.readouterr().err
    assert "--warmup 4" in err and "at most 4 frames" in err
    assert not out.exists() and not out.with_suffix(".csv").exists()


def test_sim_workdir_keeps_an_existing_data_set_without_force(tmp_path, capsys):
    work = tmp_path / "work"
    root = work / "dataroot"
    root.mkdir(parents=True)
    mine = root / "notes.txt"
    mine.write_text("mine")
    base = ["bench", "sim", *SIM, "--workdir", str(work)]

    # Something the user put there: refused, untouched, no results.
    assert main([*base, "--out", str(tmp_path / "a" / "sim.json")]) == 2
    err = capsys.readouterr().err
    assert "--workdir" in err and "--force" in err and str(root) in err
    assert mine.read_text() == "mine" and sorted(p.name for p in root.iterdir()) == ["notes.txt"]
    assert not (tmp_path / "a").exists()

    # With --force it proceeds: the data set is written there (the user's other file stays) and kept.
    assert main([*base, "--force", "--out", str(tmp_path / "b" / "sim.json")]) == 0
    result = json.loads((tmp_path / "b" / "sim.json").read_text())["result"]
    assert result["frames"] == 12 and result["mb_per_1000_frames"] > 0
    assert (root / "v1.0-ehope" / "sample.json").is_file() and mine.read_text() == "mine"
    table = root / "v1.0-ehope" / "sample.json"
    before = (table.read_bytes(), table.stat().st_mtime_ns)
    capsys.readouterr()

    # A data set a previous run left: also refused without --force, and not touched.
    assert main([*base, "--out", str(tmp_path / "c" / "sim.json")]) == 2
    assert "--force" in capsys.readouterr().err
    assert (table.read_bytes(), table.stat().st_mtime_ns) == before
    assert not (tmp_path / "c").exists()

    # A file where the folder should be: refused even with --force.
    (tmp_path / "w2").write_text("x")
    assert main(["bench", "sim", *SIM, "--workdir", str(tmp_path / "w2"), "--force",
                 "--out", str(tmp_path / "d" / "sim.json")]) == 2
    assert "--workdir" in capsys.readouterr().err and (tmp_path / "w2").read_text() == "x"


def test_bench_sim_force_keeps_user_files_inside_a_previous_data_set(tmp_path, capsys):
    from ehope.cli import main

    work = tmp_path / "work"
    base = ["bench", "sim", *SIM, "--workdir", str(work), "--force"]
    assert main([*base, "--out", str(tmp_path / "a" / "sim.json")]) == 0
    mine = work / "dataroot" / "samples" / "my_notes.txt"  # inside a folder the simulator writes
    mine.write_text("mine")
    assert main([*base, "--out", str(tmp_path / "b" / "sim.json")]) == 0  # the old _clear removed samples/ whole
    assert mine.read_text() == "mine"
    assert (work / "dataroot" / "v1.0-ehope" / "sample.json").is_file()
