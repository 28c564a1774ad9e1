"""``ehope train`` input handling: bad options, resume into the right folder, torn logs, leftovers.

Every case goes through ``ehope.cli.main`` (exit code 2 and one clear line, never a
traceback) on a tiny long-tail dataroot (2 scenes x 6 frames, 8-beam LiDAR) generated once
for the module; one short resumable run of the real model is shared by the resume tests,
which work on copies of it.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from ehope.cli import main
from ehope.sim import LidarConfig, generate_dataset

from ehope.resources import TINY_CONFIG as CONFIG


@pytest.fixture(autouse=True)
def _keep_threads():
    # --threads 1 below sets torch's process-wide thread count: give the next tests theirs back.
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory):
    out = tmp_path_factory.mktemp("train_inputs_data")
    return generate_dataset(out, "longtail", scenes=2, frames=6, seed=0, force=True,
                            lidar=LidarConfig(beams=8, azimuth_steps=200), progress=False)


def _args(dataroot, out, *extra, config=True):
    base = ["train", "--dataroot", str(dataroot), "--split", "longtail", "--max-frames", "4", "--batch-size", "2",
            "--steps", "3", "--log-every", "1", "--checkpoint-every", "1", "--threads", "1", "--no-progress",
            "--out", str(out)]
    if config:
        base += ["--config", str(CONFIG)]
    return base + list(extra)


@pytest.fixture(scope="module")
def stopped_run(dataroot, tmp_path_factory):
    """A run of 3 steps stopped resumably after 2 (last.* at step 2, log lines 1-2)."""
    out = tmp_path_factory.mktemp("train_inputs_run") / "run"
    assert main(_args(dataroot, out, "--stop-after", "2")) == 0
    return out


def _copy(run: Path, dst: Path) -> Path:
    shutil.copytree(run, dst)
    return dst


def _log_steps(out: Path) -> list[int]:
    return [json.loads(ln)["step"] for ln in (out / "log.jsonl").read_text().splitlines()]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("option, value, names", [
    ("--log-every", "0", "--log-every"),
    ("--checkpoint-every", "0", "--checkpoint-every"),
    ("--max-frames", "-1", "--max-frames"),
    ("--max-frames", "0", "--max-frames"),
    ("--lr", "nan", "--lr"),
    ("--lr", "inf", "--lr"),
    ("--lr", "-0.1", "--lr"),
    ("--threads", "-1", "--threads"),
    ("--threads", "0", "--threads"),
    ("--device", "foo", "--device"),
    ("--device", "meta", "--device"),
    ("--device", "cuda:99", "--device"),
    ("--weight-decay", "nan", "--weight-decay"),
    ("--grad-clip", "-1", "--grad-clip"),
    ("--router-warmup", "nan", "--router-warmup"),
    ("--stop-after", "0", "--stop-after"),
    ("--num-workers", "-1", "--num-workers"),
])
def test_bad_option_is_one_clear_error_and_writes_nothing(dataroot, tmp_path, capsys, option, value, names):
    out = tmp_path / "out"
    assert main(_args(dataroot, out, option, value)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ehope train: error:") and names in err and len(err.splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a CPU-only torch")
def test_cuda_on_cpu_only_torch_is_a_clear_error(dataroot, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_args(dataroot, out, "--device", "cuda")) == 2
    assert "--device" in capsys.readouterr().err and not out.exists()


def test_run_that_fails_before_starting_leaves_nothing(dataroot, tmp_path, capsys):
    # Valid options, but 4 frames hold no global batch of 6: found only once data and model are built.
    out = tmp_path / "out"
    assert main(_args(dataroot, out, "--batch-size", "6")) == 2
    assert "fewer than one global batch" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_resume_into_a_user_folder_is_refused_and_its_files_survive(stopped_run, tmp_path, dataroot, capsys):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "train_config.json").write_text('{"my": "own notes"}\n')
    (user / "log.jsonl").write_text("not a log\nat all\n")
    before = _snapshot(user)
    assert main(_args(dataroot, user, "--resume", str(stopped_run / "last.safetensors"))) == 2
    err = capsys.readouterr().err
    assert "train_config.json" in err and "--force" in err
    assert _snapshot(user) == before


def test_resume_into_another_runs_folder_is_refused(stopped_run, tmp_path, dataroot, capsys):
    other = _copy(stopped_run, tmp_path / "other")
    cfg = json.loads((other / "train_config.json").read_text())
    (other / "train_config.json").write_text(json.dumps({**cfg, "steps": 99, "seed": 5}))
    before = _snapshot(other)
    assert main(_args(dataroot, other, "--resume", str(stopped_run / "last.safetensors"))) == 2
    err = capsys.readouterr().err
    assert "another training run" in err and "steps" in err
    assert _snapshot(other) == before


def test_resume_auto_after_a_crash_drops_the_torn_last_log_line(stopped_run, tmp_path, dataroot, capsys):
    out = _copy(stopped_run, tmp_path / "run")
    with open(out / "log.jsonl", "a") as fh:
        fh.write('{"step": 3, "lo')  # the crash cut this write short
    assert main(_args(dataroot, out, "--resume", "auto")) == 0
    err = capsys.readouterr().err
    assert "torn last line" in err
    assert _log_steps(out) == [1, 2, 3]
    assert (out / "final.safetensors").is_file()


def test_resume_with_a_log_corrupted_before_its_end_is_a_clear_error(stopped_run, tmp_path, dataroot, capsys):
    out = _copy(stopped_run, tmp_path / "run")
    lines = (out / "log.jsonl").read_text().splitlines()
    (out / "log.jsonl").write_text("{oops\n" + "\n".join(lines[1:]) + "\n")
    before = _snapshot(out)
    assert main(_args(dataroot, out, "--resume", str(out / "last.safetensors"))) == 2
    err = capsys.readouterr().err
    assert "log.jsonl is corrupt at line 1" in err and len(err.strip().splitlines()) == 1
    assert _snapshot(out) == before  # train_config.json and the log untouched


def test_resume_auto_restarts_a_run_that_died_before_its_first_checkpoint(stopped_run, tmp_path, dataroot, capsys):
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(stopped_run / "train_config.json", out)
    (out / "log.jsonl").write_text("")
    # A plain rerun says what to do; --resume auto starts it again.
    assert main(_args(dataroot, out, "--steps", "1")) == 2
    assert "--resume auto" in capsys.readouterr().err
    assert main(_args(dataroot, out, "--steps", "1", "--resume", "auto")) == 0
    assert (out / "final.safetensors").is_file() and _log_steps(out) == [1]


def test_out_that_is_a_file_is_refused_even_with_force(dataroot, tmp_path, capsys):
    out = tmp_path / "a_file"
    out.write_text("keep me")
    assert main(_args(dataroot, out, "--force")) == 2
    assert "--out" in capsys.readouterr().err and out.read_text() == "keep me"


def test_default_config_does_not_depend_on_the_current_folder(dataroot, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    # No --config: the checkout's configs/ehope_tiny.yaml is found from anywhere (the run then
    # stops at the deliberate data error, after the model was built from the config).
    assert main(_args(dataroot, tmp_path / "out", "--batch-size", "6", config=False)) == 2
    err = capsys.readouterr().err
    assert "fewer than one global batch" in err, err
    # An explicit relative --config is relative to the current folder.
    shutil.copy(CONFIG, tmp_path / "mine.yaml")
    assert main(_args(dataroot, tmp_path / "out", "--batch-size", "6", "--config", "mine.yaml", config=False)) == 2
    assert "fewer than one global batch" in capsys.readouterr().err
    assert main(_args(dataroot, tmp_path / "out", "--config", "missing.yaml", config=False)) == 2
    assert "--config missing.yaml not found" in capsys.readouterr().err


# ---------------------------------------------------------------- recipes and generated options


def test_shipped_recipes_are_complete_runs():
    """Every shipped recipe names a model config that loads and values every dataclass accepts."""
    from ehope.engine.train_config import TrainConfig, TrainData, TrainModel, load_recipe
    from ehope.model import load_config
    from ehope.resources import shipped_configs

    names = [n for n in shipped_configs() if n.startswith("train/")]
    assert {"train/ehope_tiny_detector", "train/ehope_tiny_memory", "train/ehope_tiny_finetune"} <= set(names)
    for name in names:
        recipe = load_recipe(name)
        model = TrainModel(**recipe.model)
        config = load_config(model.config)
        # The Enhanced HOPE recipes train the memory; the baselines (PointPillars) have none.
        assert config.memory is not None or config.detector != "ehope"
        TrainData(dataroot="data/train", **recipe.data)
        TrainConfig(**recipe.train)
        assert recipe.simulate_command("data/train").startswith("ehope simulate --suite train")
    # The shipped weights' own run: the recipe holds the options its JSON records.
    import json

    from ehope.resources import SHIPPED_WEIGHTS

    extra = json.loads(SHIPPED_WEIGHTS.with_suffix(".json").read_text())["extra"]
    assert extra["recipe"] == "ehope_tiny_v2_memory"  # the last stage (docs/weights.md)
    stored, recipe = extra["train_config"], load_recipe(extra["recipe"])
    assert {k: stored[k] for k in recipe.train if k != "out"} == {k: v for k, v in recipe.train.items() if k != "out"}
    assert {k: extra["data"][k] for k in recipe.data} == recipe.data


def test_recipe_values_are_defaults_and_flags_override_them(dataroot, tmp_path):
    recipe = tmp_path / "mine.yaml"
    recipe.write_text("model: {config: ehope_tiny}\n"
                      "data: {split: longtail, max_frames: 4}\n"
                      f"train: {{out: {tmp_path / 'from_recipe'}, steps: 2, batch_size: 2, log_every: 1, "
                      "checkpoint_every: 5, threads: 1, progress: false, lr: 0.0005}\n")
    out = tmp_path / "given"
    assert main(["train", "--recipe", str(recipe), "--dataroot", str(dataroot), "--steps", "1", "--out", str(out)]) == 0
    saved = json.loads((out / "train_config.json").read_text())
    assert saved["steps"] == 1 and saved["batch_size"] == 2 and saved["lr"] == 0.0005 and saved["threads"] == 1
    assert _log_steps(out) == [1] and not (tmp_path / "from_recipe").exists()
    meta = json.loads((out / "final.json").read_text())
    assert meta["extra"]["recipe"] == str(recipe) and meta["config"]["memory"] is not None


@pytest.mark.parametrize("text, message", [
    ("trian: {steps: 3}", "unknown section"),
    ("train: {stpes: 3}", "train.stpes"),
    ("train: {steps: 0}", "steps (--steps) must be an integer >= 1"),
    ("augment: {rotaton: 1}", "augment.rotaton"),
    ("augment: {rotation: -1}", "augment.rotation must be in [0, 3.14159]"),
    ("augment: {scale: [1.1, 0.9]}", "augment.scale must be a list of 2"),
    ("augment: {point_dropout: 1.0}", "augment.point_dropout must be in [0, 1)"),
    ("augment: {gt_quota: {buss: 2}}", "augment.gt_quota must be a mapping of class names"),
    ("augment: {preset: v3}", "preset (--augment-preset) must be 'none' or 'flip' or 'v2'"),
    ("augment: [1, 2]", "augment must be a mapping"),
])
def test_bad_recipe_is_one_clear_error(dataroot, tmp_path, capsys, text, message):
    recipe = tmp_path / "bad.yaml"
    recipe.write_text(text + "\n")
    assert main(["train", "--recipe", str(recipe), "--dataroot", str(dataroot), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ehope train: error:") and message in err and len(err.splitlines()) == 1, err
    assert main(["train", "--recipe", "no_such_recipe", "--dataroot", str(dataroot)]) == 2
    assert "no_such_recipe" in capsys.readouterr().err


def test_options_come_from_the_dataclass_fields(capsys):
    """One definition per option: flag names, defaults in the help, required options, bools as --no-X."""
    import argparse

    from ehope.commands.options import add_options, from_args
    from ehope.engine.evaluation import EvalOptions
    from ehope.engine.train_config import TrainConfig

    p = argparse.ArgumentParser()
    add_options(p, TrainConfig)
    text = p.format_help()
    assert "--batch-size BATCH_SIZE" in text and "--no-amp" in text and "(default: 2000)" in text
    cfg = from_args(TrainConfig, p.parse_args(["--steps", "7", "--no-amp"]), {"steps": 3, "lr": 0.5})
    assert (cfg.steps, cfg.lr, cfg.amp, cfg.batch_size) == (7, 0.5, False, TrainConfig().batch_size)
    e = argparse.ArgumentParser()
    add_options(e, EvalOptions)
    opts = from_args(EvalOptions, e.parse_args(["--checkpoint", "c", "--dataroot", "d", "--out", "o",
                                                "--scenes", "a, b", "--trackers", "hope"]))
    assert opts.scenes == ("a", "b") and opts.trackers == ("hope",) and opts.amota is True and opts.route is None
    with pytest.raises(SystemExit):
        e.parse_args(["--dataroot", "d", "--out", "o"])  # --checkpoint is required
    assert "--checkpoint" in capsys.readouterr().err


# ---------------------------------------------------------------- augmentation options


def test_augment_presets_resolve_and_a_recipe_overrides_single_strengths():
    import math

    from ehope.engine.train_config import AUGMENT_PRESETS, GT_QUOTA, TrainAugment
    from ehope.engine.train_data import global_config, gt_sample_config, transfer_config

    none, flip = TrainAugment(), TrainAugment(preset="flip")
    assert global_config(none) is None and transfer_config(none) is None
    assert (flip.flip_y, flip.rotation, flip.point_dropout) == (True, math.pi / 8, 0.0)
    assert transfer_config(flip) is None
    v2 = TrainAugment(preset="v2", point_dropout=0.2, gt_quota={"bus": 9})
    assert v2.point_dropout == 0.2 and v2.tilt == AUGMENT_PRESETS["v2"]["tilt"] and v2.flip_x is True
    assert transfer_config(v2).point_dropout == 0.2 and global_config(v2).scale == (0.95, 1.05)
    # A recipe's quota counts only the classes it names; the preset's default is mmdetection3d's.
    assert gt_sample_config(v2).quota == (0, 0, 9, 0, 0, 0, 0, 0, 0, 0)
    assert TrainAugment(preset="v2").gt_quota == GT_QUOTA
    # What a checkpoint records (and a resume compares): as before for none and flip.
    assert none.record() is False and flip.record() is True
    assert TrainAugment(preset="flip", rotation=0.1).record()["rotation"] == 0.1
    assert "gt_quota" not in v2.record() and TrainAugment(preset="none", gt_database="x").record("h")[
        "gt_database_sha256"] == "h"


def test_augment_options_on_the_command_line(dataroot, tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit):
        main(_args(dataroot, out, "--augment-preset", "v3"))
    assert "--augment-preset" in capsys.readouterr().err
    assert main(_args(dataroot, out, "--gt-database", str(tmp_path / "missing.npz"))) == 2
    err = capsys.readouterr().err.strip()
    assert "--gt-database" in err and "missing.npz" in err and len(err.splitlines()) == 1, err
    (tmp_path / "db.npz").write_bytes(b"x")
    assert main(_args(dataroot, out, "--gt-database", str(tmp_path / "db.npz"), "--clip-length", "2")) == 2
    assert "--clip-length 2" in capsys.readouterr().err
    assert not out.exists()


def test_data_augment_true_is_the_flip_preset_and_a_named_preset_wins(dataroot, tmp_path):
    recipe = tmp_path / "r.yaml"
    recipe.write_text("data: {augment: true}\n")
    for extra, expected in (((), True), (("--augment-preset", "v2"), "dict"), (("--augment-preset", "none"), False)):
        out = tmp_path / f"run{len(extra)}{expected}"
        assert main(_args(dataroot, out, "--recipe", str(recipe), "--steps", "1", *extra)) == 0
        record = json.loads((out / "final.json").read_text())["extra"]["data"]["augment"]
        assert (isinstance(record, dict) and record["point_dropout"] == 0.5) if expected == "dict" else record is expected
