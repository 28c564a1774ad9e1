"""Bad input at the command line: one clear line and exit code 2, strict JSON out, user files
kept: never a traceback, a silent wrong result or an overwrite."""
from __future__ import annotations

import argparse
import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from ehope.cli import main
from ehope.errors import ConfigError, DataError
from ehope.io import OutputExistsError, atomic_write_json, check_writable, read_json
from ehope.resources import SHIPPED_WEIGHTS
from ehope.sim import LidarConfig, generate_dataset

CONFIG = "ehope_tiny"


def one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    lines = [line for line in err.replace("\r", "\n").splitlines() if ": error: " in line]
    assert len(lines) == 1 and "Traceback" not in err, err  # progress bars aside, one line
    for needle in needles:
        assert needle in lines[0], err
    return lines[0]


# --- io helpers ----------------------------------------------------------------------------

def test_json_output_is_strict_and_undefined_values_are_null(tmp_path):
    path = atomic_write_json(tmp_path / "x.json", {"d_hat": float("nan"), "gain": [1.0, float("inf")],
                                                   "n": np.float32(2.5), "deep": {"v": -float("inf")}})
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"d_hat": None, "gain": [1.0, None], "n": 2.5, "deep": {"v": None}}


def test_read_json_names_a_broken_or_binary_file(tmp_path):
    (tmp_path / "a.json").write_text('{"complete": tr')
    with pytest.raises(DataError, match="a.json is not valid JSON"):
        read_json(tmp_path / "a.json")
    (tmp_path / "b.json").write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(DataError, match="not a text"):
        read_json(tmp_path / "b.json")


def test_check_writable_refuses_the_wrong_kind_even_with_force(tmp_path):
    afile = tmp_path / "notes.txt"
    afile.write_text("mine")
    with pytest.raises(OutputExistsError, match="is a file; this output is a folder"):
        check_writable(afile, force=True, kind="dir")
    with pytest.raises(OutputExistsError, match="is a folder; this output is a file"):
        check_writable(tmp_path, force=True, kind="file")
    with pytest.raises(OutputExistsError, match="notes.txt is a file, not a folder"):
        check_writable(afile / "out.json", force=True)
    assert afile.read_text() == "mine"
    assert check_writable(tmp_path / "new", kind="dir") == tmp_path / "new"


# --- commands ------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, option", [
    (["simulate", "--out", "X", "--seed", "-1"], "--seed"),
    (["track", "D", "--seed", "-1"], "--seed"),
    (["detect", "D", "--out", "X", "--threads", "-1"], "--threads"),
    (["detect", "D", "--out", "X", "--max-frames", "-1"], "--max-frames"),
    (["detect", "D", "--out", "X", "--hz", "inf"], "--hz"),
    (["eval", "--checkpoint", "c", "--dataroot", "d", "--out", "X", "--max-frames", "0"], "--max-frames"),
    (["eval", "--checkpoint", "c", "--dataroot", "d", "--out", "X", "--workers", "-3"], "--workers"),
    (["eval", "--checkpoint", "c", "--dataroot", "d", "--out", "X", "--warmup", "-1"], "--warmup"),
    (["eval", "--checkpoint", "c", "--dataroot", "d", "--out", "X", "--sweeps", "0"], "--sweeps"),
    (["viz", "D", "--out", "x.png", "--extent", "nan"], "--extent"),
    (["viz", "D", "--out", "x.gif", "--gif", "--fps", "inf"], "--fps"),
    (["lid", "D", "--max-frames", "0"], "--max-frames"),
    (["flops", "--config", CONFIG, "--threads", "0"], "--threads"),
])
def test_bad_numbers_are_refused_naming_the_option(argv, option, capsys):
    try:
        code = main(argv)
    except SystemExit as exit_:  # argparse: "argument --x: invalid ... value"
        code = exit_.code
    assert code == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err, err


@pytest.mark.parametrize("device", ["foo", "cuda:7"])
def test_bad_device_is_one_line(device, tmp_path, capsys):
    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has that GPU")
    frames = tmp_path / "frames"
    frames.mkdir()
    np.save(frames / "a.npy", np.zeros((10, 3), np.float32))
    assert main(["detect", str(frames), "--out", str(tmp_path / "o"), "--device", device, "--no-progress"]) == 2
    one_line_error(capsys, "--device")


def test_binary_config_is_named(tmp_path, capsys):
    assert main(["flops", "--config", str(SHIPPED_WEIGHTS)]) == 2
    one_line_error(capsys, "not a text (UTF-8) YAML file")


def test_npz_under_an_npy_name_is_named(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    with open(frames / "a.npy", "wb") as fh:
        np.savez(fh, x=np.zeros((4, 3)), y=np.ones(2))
    assert main(["detect", str(frames), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_line_error(capsys, "npz archive")


def test_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
    afile = tmp_path / "user.txt"
    afile.write_text("mine")
    frames = tmp_path / "frames"
    frames.mkdir()
    np.save(frames / "a.npy", np.zeros((10, 3), np.float32))
    assert main(["detect", str(frames), "--out", str(afile), "--force", "--no-progress"]) == 2
    one_line_error(capsys, "is a file")
    assert main(["simulate", "--out", str(afile), "--force", "--scenes", "1", "--frames", "2", "--no-progress"]) == 2
    one_line_error(capsys, "is a file")
    assert afile.read_text() == "mine"


def test_detect_gives_no_boxes_on_frames_without_points(tmp_path):
    """Empty, all-NaN and all-out-of-range clouds: a blank BEV map, so no detections (the
    head's bias there used to come out as confident buses)."""
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "a_empty.pcd.bin").write_bytes(b"")
    np.save(frames / "b_nan.npy", np.full((50, 5), np.nan, np.float32))
    np.save(frames / "c_far.npy", np.full((50, 3), 500.0, np.float32))
    assert main(["detect", str(frames), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    text = (tmp_path / "o" / "detections.json").read_text()
    assert "NaN" not in text  # d̂ of an empty frame is undefined: null, not a bare NaN
    result = json.loads(text)
    frames_out = result["frames"] if isinstance(result, dict) and "frames" in result else result
    boxes = [b for f in (frames_out.values() if isinstance(frames_out, dict) else frames_out)
             for b in (f.get("boxes", []) if isinstance(f, dict) else [])]
    assert boxes == []


def test_summary_refuses_a_truncated_point_file(tiny_dataroot, tmp_path, capsys):
    root = tmp_path / "root"
    shutil.copytree(tiny_dataroot, root)
    victim = next(root.rglob("*.pcd.bin"))
    victim.write_bytes(victim.read_bytes()[:-7])
    assert main(["summary", str(root), "--split", "synth_val"]) == 2 or main(["summary", str(root)]) == 2
    one_line_error(capsys, "not a multiple of 20")


def test_eval_refuses_a_broken_side_table(tiny_longtail, tmp_path, capsys):
    root = tmp_path / "root"
    shutil.copytree(tiny_longtail, root)
    (root / "side_table.json").write_text('{"x":')
    assert main(["eval", "--checkpoint", str(SHIPPED_WEIGHTS), "--dataroot", str(root), "--out",
                 str(tmp_path / "ev"), "--max-frames", "1", "--no-amota", "--no-progress"]) == 2
    one_line_error(capsys, "side table")


def test_cheap_checks_come_before_the_long_part(tiny_longtail, tmp_path, capsys):
    assert main(["track", str(tiny_longtail), "--scenes", "--out", str(tmp_path / "t")]) == 2
    one_line_error(capsys, "--scenes needs at least one scene")
    assert main(["calibrate", str(tiny_longtail), "--out", str(tmp_path / "cal.txt")]) == 2
    one_line_error(capsys, "must end in .yaml")
    assert main(["memory-case", "--out", str(tmp_path / "case.txt")]) == 2
    one_line_error(capsys, "must end in .png")
    root = tmp_path / "root"
    shutil.copytree(tiny_longtail, root)
    (root / "side_table.json").write_text('{"x":')
    assert main(["track", str(root), "--out", str(tmp_path / "t2")]) == 2
    one_line_error(capsys, "side table")
    assert not (tmp_path / "t2").exists()  # no track file left behind


def test_detect_on_a_dataroot_with_a_wrong_version_names_the_versions(tiny_dataroot, tmp_path, capsys):
    assert main(["detect", str(tiny_dataroot), "--version", "v9", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_line_error(capsys, "without the requested --version folder", "v1.0-ehope")


# --- viz, detect, config and summary inputs ------------------------------------------------
def _argparse_error(capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err


@pytest.fixture()
def frames(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    np.save(folder / "000.npy", np.random.default_rng(0).uniform(-20, 20, (200, 4)).astype(np.float32))
    return folder


@pytest.mark.parametrize("option,value", [("--fps", "0.0001"), ("--fps", "1e9"), ("--extent", "1e-6")])
def test_viz_refuses_values_its_libraries_cannot_draw(capsys, tmp_path, tiny_longtail, option, value):
    _argparse_error(capsys, ["viz", str(tiny_longtail), "--scene", "x", "--gif", option, value,
                             "--out", str(tmp_path / "a.gif")], f"argument {option}: must be more than")


def test_viz_index_with_sample_and_folder_out(capsys, tmp_path, tiny_longtail):
    assert main(["viz", str(tiny_longtail), "--sample", "tok", "--index", "2", "--out", str(tmp_path / "a.png")]) == 2
    one_line_error(capsys, "--index chooses a frame of --scene")
    (tmp_path / "d.png").mkdir()
    assert main(["viz", str(tiny_longtail), "--scene", "x", "--out", str(tmp_path / "d.png"), "--force"]) == 2
    one_line_error(capsys, "is a folder; this output is a file")


def test_detect_hz_bounds_and_conflicts(capsys, tmp_path, frames, tiny_longtail):
    _argparse_error(capsys, ["detect", str(frames), "--out", str(tmp_path / "o"), "--hz", "1e-300"],
                    "argument --hz: must be more than")
    assert main(["detect", str(frames), "--out", str(tmp_path / "o1"), "--split", "val", "--no-progress"]) == 2
    one_line_error(capsys, "--split val applies to a dataroot")
    assert main(["detect", str(tiny_longtail), "--out", str(tmp_path / "o2"), "--hz", "5", "--no-progress"]) == 2
    one_line_error(capsys, "--hz sets the frame spacing of a folder")
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_detect_names_a_non_checkpoint_and_a_non_npy_file(capsys, tmp_path, frames):
    pt = tmp_path / "model.pt"
    pt.write_bytes(b"\x80\x02not safetensors")
    assert main(["detect", str(frames), "--checkpoint", str(pt), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_line_error(capsys, "model.pt is not an ehope checkpoint")
    (frames / "001.npy").write_text("1 2 3 4\n")
    assert main(["detect", str(frames), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_line_error(capsys, "001.npy is not a NumPy .npy file")


def test_bad_yaml_config_is_one_line_with_its_position(capsys, tmp_path, frames):
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\nb: 3\n")
    assert main(["detect", str(frames), "--config", str(bad), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    one_line_error(capsys, "bad.yaml is not valid YAML (line 2, column 2)")


def test_summary_checks_out_before_printing(capsys, tmp_path, tiny_longtail):
    out = tmp_path / "s"
    out.mkdir()
    (out / "summary.md").write_text("mine")
    assert main(["summary", str(tiny_longtail), "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "already exists" in captured.err
    assert (out / "summary.md").read_text() == "mine"


# --- world-making commands: simulate, reproduce, demo, bench sim ---------------------------
SPECK = LidarConfig(beams=1, azimuth_steps=8)
SMALL = ["--frames", "2", "--beams", "1", "--azimuth-steps", "8", "--no-progress"]
SCENARIO = "highway_light_traffic"


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


# --- reproduce reuses a world only when it was made with this run's settings ----------------

def test_reproduce_refuses_a_world_made_with_other_settings(tmp_path):
    from ehope.commands.reproduce import QUICK, Schedule, ensure_world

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
    from ehope.commands.reproduce import world_roots

    args = argparse.Namespace(quick=True, out=str(tmp_path / "o"), train_root=None, longtail_root=None)
    assert world_roots(args) == (tmp_path / "o" / "data" / "train", tmp_path / "o" / "data" / "longtail")
    args.quick = False
    assert [str(p) for p in world_roots(args)] == ["data/train", "data/longtail"]


# --- simulate --force deletes only what the simulator wrote --------------------------------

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


@pytest.mark.parametrize("name", ["../../victim-0000", "/tmp/victim-0000", "longtail-0000/../../x-0000", "longtail-7"])
def test_simulate_force_refuses_a_crafted_manifest_scene_name(tmp_path, name):
    """A manifest's scene names become file names to delete: a name the simulator never
    writes (leaving ``--out``, or not its own pattern) is refused and nothing is deleted."""
    victim = tmp_path / "victim-0000.json"
    victim.write_text("precious")
    root = generate_dataset(tmp_path / "d" / "e", "longtail", scenes=1, frames=2, lidar=SPECK, progress=False)
    manifest_path = root / ".ehope_sim" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["scenes"] = [name]
    manifest_path.write_text(json.dumps(manifest))
    before = _files(tmp_path)
    with pytest.raises(DataError, match="scene name"):
        generate_dataset(root, "longtail", frames=2, lidar=SPECK, progress=False, scenarios=[SCENARIO], force=True)
    assert victim.read_text() == "precious" and _files(tmp_path) == before


# --- / 6. conflicting or repeated scene choices ----------------------------------------------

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


# --- reproduce checks its options before generating any world -------------------------------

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


# --- demo --force regenerates a data set of other settings -----------------------------------

def test_demo_force_regenerates_an_unfinished_data_set_made_with_other_settings(tmp_path):
    from ehope.commands.demo import DemoConfig, DemoContext, step_dataset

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


# --- help shows the defaults -----------------------------------------------------------------

def test_simulate_help_shows_range_and_seed_defaults():
    from ehope.commands.simulate import add_arguments

    parser = argparse.ArgumentParser(formatter_class=lambda prog: argparse.HelpFormatter(prog, width=1000))
    add_arguments(parser)
    lines = {line.split()[0]: line for line in parser.format_help().splitlines() if line.strip().startswith("--")}
    assert "v1 80.0" in lines["--range"] and "nuscenes 100.0" in lines["--range"] and "(default: 0)" in lines["--seed"]


def test_cli_sets_passive_thread_waiting_unless_the_user_chose(monkeypatch, capsys):
    """OpenMP threads that spin cost a factor of three per frame beside a busy process
    (docs/results.md): the command sets the passive policy, but an exported value wins."""
    import os

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert main([]) == 2  # no command: prints the help
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    main([])
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
    capsys.readouterr()
