"""Review fixes: `ehope simulate`, `ehope reproduce` and `ehope demo` around existing data.

Every world here is 1-8 beams x 8-256 azimuth steps and 2-6 frames, so each builds in
well under a second."""
from __future__ import annotations

import argparse
import dataclasses
import json

import pytest
import torch

from ehope.cli import main
from ehope.errors import ConfigError
from ehope.io import OutputExistsError
from ehope.sim import LidarConfig, generate_dataset

SPECK = LidarConfig(beams=1, azimuth_steps=8)
SMALL = ["--frames", "2", "--beams", "1", "--azimuth-steps", "8", "--no-progress"]
SCENARIO = "highway_light_traffic"


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


# --- 1. reproduce reuses a world only when it was made with this run's settings ----------------

def test_reproduce_refuses_a_world_made_with_other_settings(tmp_path):
    from ehope.reproduce import QUICK, Schedule, ensure_world

    quick_world = ensure_world(tmp_path / "train", "train", dataclasses.replace(QUICK), 0)
    assert ensure_world(quick_world, "train", dataclasses.replace(QUICK), 0) == quick_world  # same settings: reused
    with pytest.raises(ConfigError, match=r"--train-root .*beams 8 \(wanted 32\).*another --train-root"):
        ensure_world(quick_world, "train", Schedule(), 0)  # a full run must not train on the smoke world
    with pytest.raises(ConfigError, match=r"seed 0 \(wanted 1\)"):
        ensure_world(quick_world, "train", dataclasses.replace(QUICK), 1)
    # A dataroot without a simulator manifest (e.g. real nuScenes) cannot be checked: refused.
    foreign = tmp_path / "foreign"
    (foreign / "v1.0-ehope").mkdir(parents=True)
    with pytest.raises(ConfigError, match=r"--longtail-root .*no \.ehope_sim/manifest\.json"):
        ensure_world(foreign, "longtail", dataclasses.replace(QUICK), 0, "--longtail-root")


def test_reproduce_quick_worlds_default_under_out(tmp_path):
    from ehope.reproduce import world_roots

    args = argparse.Namespace(quick=True, out=str(tmp_path / "o"), train_root=None, longtail_root=None)
    assert world_roots(args) == (tmp_path / "o" / "data" / "train", tmp_path / "o" / "data" / "longtail")
    args.quick = False
    assert [str(p) for p in world_roots(args)] == ["data/train", "data/longtail"]


# --- 2. simulate --force deletes only what the simulator wrote --------------------------------

def test_simulate_force_never_deletes_files_it_did_not_write(tmp_path, capsys):
    mine = tmp_path / "x"
    (mine / "samples").mkdir(parents=True)
    (mine / "samples" / "keep.txt").write_text("precious")
    assert main(["simulate", "--suite", "longtail", "--scenario", SCENARIO, *SMALL, "--out", str(mine), "--force"]) == 2
    assert "no simulator manifest" in capsys.readouterr().err
    assert (mine / "samples" / "keep.txt").read_text() == "precious"
    # A real nuScenes layout is refused as well, and left as it was.
    nusc = tmp_path / "nuscenes"
    for sub in ("v1.0-mini", "samples/LIDAR_TOP", "maps"):
        (nusc / sub).mkdir(parents=True)
    (nusc / "samples" / "LIDAR_TOP" / "n008.pcd.bin").write_bytes(b"\0" * 20)
    (nusc / "maps" / "map.png").write_bytes(b"png")
    before = _files(nusc)
    with pytest.raises(OutputExistsError, match="v1.0-mini"):
        generate_dataset(nusc, "longtail", frames=2, lidar=SPECK, progress=False, scenarios=[SCENARIO], force=True)
    assert _files(nusc) == before


def test_simulate_force_replaces_only_its_own_earlier_files(tmp_path):
    root = generate_dataset(tmp_path / "d", "longtail", scenes=2, frames=2, lidar=SPECK, progress=False)
    (root / "samples" / "LIDAR_TOP" / "mine.txt").write_text("mine")
    (root / "notes").mkdir()
    (root / "notes" / "a.txt").write_text("notes")
    lidar_dir = root / "samples" / "LIDAR_TOP"
    old_scene_1 = sorted(p.name for p in lidar_dir.glob("ehope-longtail-0001__*"))
    assert old_scene_1
    (lidar_dir / f".{old_scene_1[0]}.abc123.tmp").write_bytes(b"torn")  # an interrupted atomic write
    generate_dataset(root, "longtail", frames=2, seed=3, lidar=SPECK, progress=False, scenarios=[SCENARIO], force=True)
    assert (lidar_dir / "mine.txt").read_text() == "mine" and (root / "notes" / "a.txt").read_text() == "notes"
    left = sorted(p.name for p in lidar_dir.iterdir())
    assert not [n for n in left if n.startswith(("ehope-longtail-0001", ".ehope-longtail-0001"))]  # stale scene gone
    manifest = json.loads((root / ".ehope_sim" / "manifest.json").read_text())
    assert manifest["seed"] == 3 and manifest["scenes"] == ["longtail-0000"] and manifest["complete"]


# --- 3. / 6. conflicting or repeated scene choices ----------------------------------------------

def test_simulate_rejects_a_repeated_scenario(tmp_path, capsys):
    out = tmp_path / "dup"
    assert main(["simulate", "--suite", "longtail", "--scenario", SCENARIO, "--scenario", SCENARIO, *SMALL,
                 "--out", str(out)]) == 2
    assert f"--scenario given more than once for {SCENARIO}" in capsys.readouterr().err
    assert not out.exists()


def test_simulate_rejects_scenes_with_scenario(tmp_path, capsys):
    out = tmp_path / "both"
    assert main(["simulate", "--suite", "longtail", "--scenes", "5", "--scenario", SCENARIO, *SMALL,
                 "--out", str(out)]) == 2
    assert "not both" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ConfigError, match="not both"):
        generate_dataset(out, "longtail", scenes=5, frames=2, lidar=SPECK, progress=False, scenarios=[SCENARIO])


# --- 4. reproduce checks its options before generating any world -------------------------------

@pytest.mark.parametrize("bad", [["--steps", "0"], ["--batch-size", "3", "--clip-length", "2"], ["--lr", "nan"],
                                 ["--router-warmup", "5"], ["--device", "cuda"], ["--val-every", "0"]])
def test_reproduce_checks_options_before_generating_worlds(tmp_path, capsys, bad):
    if bad == ["--device", "cuda"] and torch.cuda.is_available():
        pytest.skip("CUDA is present here")
    train, longtail = tmp_path / "train", tmp_path / "longtail"
    rc = main(["reproduce", "--quick", "--rows", "centerpoint", *bad, "--train-root", str(train),
               "--longtail-root", str(longtail), "--out", str(tmp_path / "out"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err
    assert bad[0] in err and "Traceback" not in err
    assert not train.exists() and not longtail.exists()


# --- 5. demo --force regenerates a data set of other settings -----------------------------------

def test_demo_force_regenerates_an_unfinished_data_set_made_with_other_settings(tmp_path):
    from ehope.demo import DemoConfig, DemoContext, step_dataset

    out = tmp_path / "demo"
    data = generate_dataset(out / "data", "longtail", frames=3, lidar=SPECK, progress=False, scenarios=[SCENARIO])
    manifest = data / ".ehope_sim" / "manifest.json"
    unfinished = json.loads(manifest.read_text())
    unfinished.pop("complete")
    manifest.write_text(json.dumps(unfinished))  # as an interrupted run leaves it
    (data / "samples" / "keep.txt").write_text("mine")
    cfg = dict(out=out, scenarios=(SCENARIO, "urban_jaywalker"), frames=2, beams=1, azimuth_steps=8, progress=False)
    with pytest.raises(ConfigError, match=r"unfinished data set made with other settings: frames 3 \(wanted 2\).*--force"):
        step_dataset(DemoContext(DemoConfig(**cfg)))
    step_dataset(DemoContext(DemoConfig(**cfg, force=True)))  # was: the same "pass --force" error again
    now = json.loads(manifest.read_text())
    assert now["complete"] and now["frames"] == 2 and now["scenes"] == ["longtail-0000", "longtail-0009"]
    assert (data / "samples" / "keep.txt").read_text() == "mine"  # not the simulator's: kept
    step_dataset(DemoContext(DemoConfig(**cfg, force=True)))  # same settings: reused as it is
    assert json.loads(manifest.read_text()) == now
    # A finished data set of other settings stays a one-line error, --force or not (documented).
    with pytest.raises(ConfigError, match=r"frames 2 \(wanted 4\).*remove it"):
        step_dataset(DemoContext(DemoConfig(**{**cfg, "frames": 4}, force=True)))


# --- 7. help shows the defaults -----------------------------------------------------------------

def test_simulate_help_shows_range_and_seed_defaults():
    from ehope.sim.cli import add_arguments

    parser = argparse.ArgumentParser(formatter_class=lambda prog: argparse.HelpFormatter(prog, width=1000))
    add_arguments(parser)
    lines = {line.split()[0]: line for line in parser.format_help().splitlines() if line.strip().startswith("--")}
    assert "(default: 80.0)" in lines["--range"] and "(default: 0)" in lines["--seed"]


def test_bench_sim_force_keeps_user_files_inside_a_previous_data_set(tmp_path, capsys):
    from ehope.cli import main
    from tests.test_bench_inputs import SIM

    work = tmp_path / "work"
    base = ["bench", "sim", *SIM, "--workdir", str(work), "--force"]
    assert main([*base, "--out", str(tmp_path / "a" / "sim.json")]) == 0
    mine = work / "dataroot" / "samples" / "my_notes.txt"  # inside a folder the simulator writes
    mine.write_text("mine")
    assert main([*base, "--out", str(tmp_path / "b" / "sim.json")]) == 0  # the old _clear removed samples/ whole
    assert mine.read_text() == "mine"
    assert (work / "dataroot" / "v1.0-ehope" / "sample.json").is_file()
