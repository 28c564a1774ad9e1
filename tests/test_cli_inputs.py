"""Bad input at the command line: one clear line and exit code 2, strict JSON out, user files
kept. Each case below was a traceback, a silent wrong result or an overwrite before."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from ehope.cli import main
from ehope.errors import DataError
from ehope.io import atomic_write_json, check_writable, OutputExistsError, read_json
from ehope.paths import SHIPPED_WEIGHTS

CONFIG = "configs/ehope_tiny.yaml"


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
