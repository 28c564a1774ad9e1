"""ehope demo end to end on a very small configuration (the shipped weights on 2 x 12 frames)."""
import json
import math

import pytest
from PIL import Image

from ehope.cli import main
from ehope.commands.demo import DEFAULT_WEIGHTS, DemoConfig, run_demo
from ehope.errors import CheckpointError, ConfigError
from ehope.io import OutputExistsError
from ehope.sim import WORLD_VERSION

SMALL = dict(scenarios=("occlusion_parked_car_truck", "construction_left_lane_closed"), frames=12, beams=8,
             azimuth_steps=120, gif_frames=8, gif_stride=2, progress=False, threads=1, workers=1)
FAMILIES = ("occlusion", "construction")


def test_demo_runs_the_model_and_writes_metrics_and_pictures(tmp_path, capsys):
    out = tmp_path / "demo"
    ctx = run_demo(DemoConfig(out=out, **SMALL))
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["timings_s"]) == {"weights", "dataset", "load", "summary", "pictures", "evaluate",
                                          "detection_pictures", "lid_figure", "total"}
    assert manifest["facts"]["frames_loaded"] == 24
    summary = json.loads((out / "summary.json").read_text())
    assert [g["name"] for g in summary["groups"]] == ["occlusion", "construction", "all"]

    # Metrics: the ehope.commands.eval dict, every frame run, one entry per tracker, routes adding up.
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 24 and len(metrics["per_frame"]) == 24
    assert metrics["routing_mode"] == "lid" and metrics["memory"] is True
    for key in ("map", "nds"):
        assert 0.0 <= metrics[key] <= 1.0
    assert set(metrics["occlusion"]) == {"hope", "greedy", "kalman"}
    routes = metrics["routes"]
    assert set(routes) == {"shallow", "medium", "deep"}
    assert math.isclose(sum(r["share"] for r in routes.values()), 1.0)
    assert sum(r["frames"] for r in routes.values()) == 24
    for r in routes.values():
        if r["frames"]:
            assert r["gflops_per_frame"] > 0 and math.isfinite(r["gflops_per_frame"])
    assert all(math.isfinite(f["d_hat"]) and f["latency_s"] > 0 for f in metrics["per_frame"])
    assert set(metrics["families"]) == set(FAMILIES)
    assert metrics["device"] == "cpu" and metrics["threads"] == 1
    md = (out / "metrics.md").read_text()
    printed = capsys.readouterr().out
    for text in ("mAP", "NDS", "LT-mAP", "Occ-Track", "Occ-Recall", "shallow", "GFLOPs", "cpu, 1 thread"):
        assert text in md and text in printed
    assert (out / "detection" / "results_nusc.json").is_file()

    # The same numbers as `ehope eval` with the same weights on the same data.
    assert main(["eval", "--checkpoint", str(DEFAULT_WEIGHTS), "--dataroot", str(out / "data"), "--out",
                 str(tmp_path / "eval"), "--threads", "1", "--no-progress"]) == 0
    again = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for key in ("map", "nds", "lt_map", "occlusion", "gflops_per_frame_mean"):
        assert again[key] == metrics[key], key
    assert [(f["route"], f["d_hat"]) for f in again["per_frame"]] == [(f["route"], f["d_hat"]) for f in metrics["per_frame"]]

    # Pictures: data BEVs, detection BEVs per family, the LID figure.
    for family in FAMILIES:
        assert Image.open(out / "pictures" / f"bev_{family}.png").format == "PNG"
        assert Image.open(out / "pictures" / f"detections_{family}.png").format == "PNG"
    assert Image.open(out / "pictures" / "lid_families.png").format == "PNG"
    with Image.open(ctx.outputs["gif"]) as gif:
        assert gif.n_frames == 4


def test_demo_reruns_need_force_and_reuse_the_data_set(tmp_path, capsys):
    out = tmp_path / "demo"
    small = {**SMALL, "model": False}
    run_demo(DemoConfig(out=out, **small))
    assert not (out / "metrics.json").exists()
    with pytest.raises(OutputExistsError, match="pass --force"):
        run_demo(DemoConfig(out=out, **small))
    capsys.readouterr()
    run_demo(DemoConfig(out=out, force=True, **small))
    assert "reusing the data set" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="other settings: frames 12 \\(wanted 13\\)"):
        run_demo(DemoConfig(out=out, force=True, **{**small, "frames": 13}))


def test_demo_force_regenerates_its_data_set_of_an_older_world(tmp_path, capsys):
    """A finished data set of the demo's settings made by an older world version: --force renders it anew."""
    import json

    from ehope.sim import WORLD_VERSION

    out = tmp_path / "demo"
    small = {**SMALL, "model": False}
    run_demo(DemoConfig(out=out, **small))
    manifest = out / "data" / ".ehope_sim" / "manifest.json"
    old = json.loads(manifest.read_text())
    del old["world"]  # what a world-v1 simulator wrote
    manifest.write_text(json.dumps(old))
    with pytest.raises(OutputExistsError, match="pass --force"):
        run_demo(DemoConfig(out=out, **small))
    capsys.readouterr()
    run_demo(DemoConfig(out=out, force=True, **small))
    log = capsys.readouterr().out
    assert "regenerating" in log and f"world 1 (wanted {WORLD_VERSION})" in log
    assert json.loads(manifest.read_text())["world"] == WORLD_VERSION


def test_demo_fails_fast_on_missing_or_wrong_weights(tmp_path):
    with pytest.raises(CheckpointError, match="weights not found"):
        run_demo(DemoConfig(out=tmp_path / "a", weights=tmp_path / "nope.safetensors", **SMALL))
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file")
    (tmp_path / "bad.json").write_text(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    with pytest.raises(CheckpointError, match="corrupt or not safetensors"):
        run_demo(DemoConfig(out=tmp_path / "b", weights=bad, **SMALL))
    # Checked before any data is generated.
    assert not (tmp_path / "a" / "data").exists() and not (tmp_path / "b" / "data").exists()


def test_demo_command_errors_are_one_line(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "d"), "--frames", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--frames must be at least 2" in err and len(err.splitlines()) == 1
    assert main(["demo", "--out", str(tmp_path / "d"), "--weights", str(tmp_path / "x.safetensors")]) == 2
    err = capsys.readouterr().err.strip()
    assert "weights not found" in err and len(err.splitlines()) == 1


def test_demo_refuses_a_folder_of_someone_elses_files(tmp_path):
    """A non-empty --out that holds no demo run keeps its files unless --force is given; a
    file given as --out is refused (checked before any data is generated)."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "summary.md").write_text("my notes")
    with pytest.raises(OutputExistsError, match="not empty and holds no demo run"):
        run_demo(DemoConfig(out=out, **{**SMALL, "model": False}))
    assert (out / "summary.md").read_text() == "my notes" and not (out / "data").exists()
    afile = tmp_path / "afile.txt"
    afile.write_text("x")
    with pytest.raises(OutputExistsError, match="is a file"):
        run_demo(DemoConfig(out=afile, force=True, **{**SMALL, "model": False}))
    assert afile.read_text() == "x"
