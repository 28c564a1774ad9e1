"""The 18 Dec 2026 review of the command line: each case was a traceback, a misleading message,
a late failure or a silently ignored option before."""
from __future__ import annotations

import numpy as np
import pytest

from ehope.cli import main
from tests.test_cli_inputs import one_line_error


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
