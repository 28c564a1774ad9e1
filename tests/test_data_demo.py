"""ehope demo end to end on a very small configuration."""
import json

import pytest
from PIL import Image

from ehope.cli import main
from ehope.demo import DemoConfig, run_demo
from ehope.errors import ConfigError
from ehope.io import OutputExistsError

SMALL = dict(scenarios=("occlusion_parked_car_truck", "construction_left_lane_closed"), frames=20, beams=8,
             azimuth_steps=120, gif_frames=8, gif_stride=2, progress=False)


def test_demo_writes_summary_pictures_and_manifest(tmp_path, capsys):
    ctx = run_demo(DemoConfig(out=tmp_path / "demo", **SMALL))
    out = tmp_path / "demo"
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["timings_s"]) == {"dataset", "load", "summary", "pictures", "total"}
    assert manifest["facts"]["frames_loaded"] == 40
    summary = json.loads((out / "summary.json").read_text())
    assert [g["name"] for g in summary["groups"]] == ["occlusion", "construction", "all"]
    assert "| construction" in (out / "summary.md").read_text()
    for family in ("occlusion", "construction"):
        assert Image.open(out / "pictures" / f"bev_{family}.png").format == "PNG"
    with Image.open(ctx.outputs["gif"]) as gif:
        assert gif.n_frames == 4
    # A second run refuses to overwrite; with force it reuses the data set.
    with pytest.raises(OutputExistsError, match="pass --force"):
        run_demo(DemoConfig(out=out, **SMALL))
    capsys.readouterr()
    run_demo(DemoConfig(out=out, force=True, **SMALL))
    assert "reusing the data set" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="other settings: frames 20 \\(wanted 21\\)"):
        run_demo(DemoConfig(out=out, force=True, **{**SMALL, "frames": 21}))


def test_demo_command_rejects_bad_arguments(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "d"), "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--frames must be at least 2" in err and len(err.splitlines()) == 1
