"""``ehope eval``, ``ehope detect`` and ``ehope reproduce --quick`` end to end on a tiny world."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ehope.cli import main
from ehope.errors import CheckpointError, ConfigError, DataError


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from ehope.sim import LidarConfig, generate_dataset

    root = tmp_path_factory.mktemp("world")
    lidar = LidarConfig(beams=8, azimuth_steps=256)
    train = generate_dataset(root / "train", "train", scenes=3, frames=6, seed=0, lidar=lidar, progress=False)
    longtail = generate_dataset(root / "longtail", "longtail", scenes=1, frames=8, seed=0, lidar=lidar, progress=False)
    return train, longtail


@pytest.fixture(scope="module")
def checkpoint(world, tmp_path_factory):
    """A small model trained 2 steps by the real ``ehope train`` code path (memory attached)."""
    from ehope.model import EnhancedHOPE
    from ehope.commands.reproduce import ROW_BY_NAME, row_config
    from ehope.engine.training import TrainConfig, build_dataset, train

    torch.set_num_threads(1)
    config = row_config("ehope_tiny", ROW_BY_NAME["adaptive"], quick=True)
    torch.manual_seed(0)
    model = EnhancedHOPE(config)
    assert model.memory is not None  # the adaptive row's config has the memory
    out = tmp_path_factory.mktemp("ckpt")
    res = train(model, build_dataset(world[0], "v1.0-ehope", "synth_train"),
                TrainConfig(out=str(out), steps=2, batch_size=2, progress=False, tensorboard=False),
                model_config=model.config, data_info={"sweeps": 1})
    return res.checkpoint


def test_eval_writes_complete_metrics(world, checkpoint, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["eval", "--checkpoint", str(checkpoint), "--dataroot", str(world[1]), "--out", str(out),
               "--threads", "1", "--no-progress", "--warmup", "1"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    printed = capsys.readouterr().out
    assert "mAP" in printed and "route" in printed and "Occ-Track" in printed
    assert m["frames"] == 8 and m["split"] == "longtail" and m["memory"] is True
    assert 0.0 <= m["map"] <= 1.0 and 0.0 <= m["nds"] <= 1.0
    assert set(m["detection"]["tp_errors"]) == {"trans_err", "scale_err", "orient_err", "vel_err", "attr_err"}
    assert len(m["detection"]["per_class_ap"]) == 10
    assert (out / "detection" / "results_nusc.json").is_file() and (out / "detection" / "metrics_summary.json").is_file()
    shares = [r["share"] for r in m["routes"].values()]
    assert sum(shares) == pytest.approx(1.0)
    frames_by_route = {r: sum(f["route"] == i for f in m["per_frame"]) for i, r in enumerate(m["routes"])}
    assert all(m["routes"][r]["frames"] == n for r, n in frames_by_route.items())
    for r in m["routes"].values():
        if r["frames"]:
            assert r["gflops_per_frame"] > 0 and r["latency_ms_median"] > 0
    # Every frame's own route never costs more than the deep path on the same frame.
    assert all(f["gflops"] <= f["gflops_deep"] + 1e-12 for f in m["per_frame"])
    assert set(m["occlusion"]) == {"hope", "greedy", "kalman"}
    assert m["families"] and sum(f["frames"] for f in m["families"].values()) == 8
    assert m["device"] == "cpu" and m["threads"] == 1
    # No overwrite without --force.
    assert main(["eval", "--checkpoint", str(checkpoint), "--dataroot", str(world[1]), "--out", str(out),
                 "--no-progress"]) == 2


def test_eval_forced_route_and_static_override(world, checkpoint, tmp_path):
    from ehope.engine.evaluation import EvalOptions, evaluate

    m = evaluate(EvalOptions(checkpoint=str(checkpoint), dataroot=str(world[1]), out=str(tmp_path / "a"), route=2,
                             trackers=("greedy",), progress=False, max_frames=4))
    assert m["routes"]["deep"]["frames"] == 4 and m["gflops_saving_vs_deep"] == pytest.approx(0.0)
    m = evaluate(EvalOptions(checkpoint=str(checkpoint), dataroot=str(world[1]), out=str(tmp_path / "b"),
                             routing="static_deep", trackers=(), progress=False, max_frames=3))
    assert m["routing_mode"] == "static_deep" and m["routes"]["deep"]["share"] == 1.0 and m["occlusion"] == {}


def test_eval_bad_inputs_are_clear(world, checkpoint, tmp_path):
    from ehope.engine.evaluation import EvalOptions, evaluate
    from ehope.engine.inference import load_model

    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "missing.safetensors")
    with pytest.raises(DataError):
        evaluate(EvalOptions(checkpoint=str(checkpoint), dataroot=str(world[1]), out=str(tmp_path / "x"),
                             split="no_such_split", progress=False))
    with pytest.raises(DataError, match="unknown tracker"):
        evaluate(EvalOptions(checkpoint=str(checkpoint), dataroot=str(world[1]), out=str(tmp_path / "y"),
                             trackers=("sort",), progress=False))
    # A checkpoint of another config names the first mismatching tensor.
    with pytest.raises(CheckpointError, match="has shape"):
        load_model(checkpoint, config="ehope_tiny")


def test_detect_folder_and_dataroot(world, checkpoint, tmp_path):
    from ehope.data import read_pcd_bin

    lidar = sorted((world[1] / "samples" / "LIDAR_TOP").iterdir())[:3]
    folder = tmp_path / "frames"
    folder.mkdir()
    np.save(folder / "000.npy", read_pcd_bin(lidar[0])[:, :3])
    np.save(folder / "001.npy", read_pcd_bin(lidar[1])[:, :4])
    (folder / "002.pcd.bin").write_bytes(lidar[2].read_bytes())
    out = tmp_path / "det"
    assert main(["detect", str(folder), "--checkpoint", str(checkpoint), "--out", str(out), "--no-progress"]) == 0
    doc = json.loads((out / "detections.json").read_text())
    assert [f["sample_token"] for f in doc["frames"]] == ["000.npy", "001.npy", "002.pcd.bin"]
    assert doc["input_kind"] == "folder"
    for f in doc["frames"]:
        assert f["route_name"] in ("shallow", "medium", "deep")
        for b in f["boxes"]:
            assert len(b["center"]) == 3 and b["track_id"] >= 0 and b["class"]
    out2 = tmp_path / "det2"
    assert main(["detect", str(world[1]), "--split", "longtail", "--checkpoint", str(checkpoint), "--out", str(out2),
                 "--no-progress", "--tracker", "greedy"]) == 0
    doc2 = json.loads((out2 / "detections.json").read_text())
    assert doc2["input_kind"] == "dataroot" and len(doc2["frames"]) == 8
    assert (out2 / "results_nusc.json").is_file()


def test_detect_bad_inputs(checkpoint, tmp_path, capsys):
    from ehope.data.frames import FolderFrames, read_frame_file

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["detect", str(empty), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o")]) == 2
    assert "no .pcd.bin or .npy frames" in capsys.readouterr().err
    np.save(tmp_path / "bad.npy", np.zeros((4, 7)))
    with pytest.raises(DataError, match=r"bad.npy.*\(N, 3\|4\|5\)"):
        read_frame_file(tmp_path / "bad.npy")
    (tmp_path / "trunc.pcd.bin").write_bytes(b"\0" * 13)
    with pytest.raises(DataError, match="trunc.pcd.bin"):
        read_frame_file(tmp_path / "trunc.pcd.bin")
    with pytest.raises(ConfigError, match="hz"):
        FolderFrames(tmp_path, hz=0)
    assert main(["detect", str(tmp_path / "nope"), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "o2")]) == 2


def test_reproduce_quick_two_rows(tmp_path):
    out = tmp_path / "repro"
    rc = main(["reproduce", "--quick", "--rows", "centerpoint,adaptive", "--out", str(out), "--no-progress",
               "--train-root", str(tmp_path / "train"), "--longtail-root", str(tmp_path / "longtail")])
    assert rc == 0
    results = out / "results"
    t1 = (results / "table1.md").read_text()
    assert "Quick smoke run" in t1 and "CenterPoint-style" in t1 and "adaptive" in t1 and "ehope reproduce" in t1
    t2 = (results / "table2.md").read_text()
    assert "LT-mAP" in t2 and t2.count("\n| ") >= 3
    data = json.loads((results / "reproduce.json").read_text())
    assert data["format"] == 2 and set(data["rows"]) == {"centerpoint", "adaptive"} and data["seeds"] == [0]
    centerpoint = data["rows"]["centerpoint"]
    assert centerpoint["seeds"][0]["val"]["routes"]["deep"]["share"] == 1.0  # static deep
    assert (out / "adaptive" / "train" / "final.safetensors").is_file()
    assert (results / "claims.md").is_file()
    # Every row: its config, seed, CPU, wall time per stage, and each figure with its interval.
    from ehope.engine.machine import cpu_description

    assert data["machine"]["cpu"] == cpu_description() and data["intervals"]["level"] == 0.95
    assert centerpoint["config"]["interaction"] == "none" and centerpoint["config"]["tracker"] == "greedy"
    for row in data["rows"].values():
        (run,) = row["seeds"]
        assert run["seed"] == 0 and run["cpu"] == cpu_description() and Path(run["dir"]).is_dir()
        assert all(run["wall_s"][stage] > 0 for stage in ("train", "eval_val", "eval_longtail"))
        for key in ("val", "longtail"):
            figures = [run[key][f] for f in ("map", "nds", "gflops", "latency_ms")]
            assert all(f["low"] - 1e-9 <= f["value"] <= f["high"] + 1e-9 for f in figures), figures
        assert run["longtail"]["lt_map"]["low"] - 1e-9 <= run["longtail"]["lt_map"]["value"]
        # Its own tracker, and the HOPE and greedy trackers on the same detections.
        assert set(run["longtail"]["occ_track"]) == {row["config"]["tracker"], *row["config"]["also_tracked"]}
        assert set(run["longtail"]["occ_track"]) >= {"hope", "greedy"}
    # The tables print "value (low–high)"; no claim pairs these two rows, and claims.md says which were not checked.
    v = data["rows"]["adaptive"]["seeds"][0]["val"]["map"]
    assert f"| {100 * v['value']:.1f} ({100 * v['low']:.1f}–{100 * v['high']:.1f}) |" in t1
    assert data["claims"] == [] and {c["key"] for c in data["claims_not_checked"]} >= {"adaptive_no_loss_val", "ghn_vs_none"}
    assert "Not checked (rows not run): adaptive_no_loss_val (static)" in (results / "claims.md").read_text()
    with pytest.raises(ConfigError, match="unknown row"):
        from ehope.commands.reproduce import parse_rows

        parse_rows("adaptive,bogus")


def test_reproduce_quick_seeds_pair_claims_per_seed_and_reuse_gives_the_same(tmp_path):
    """--seeds 0,1: a run per row and seed in ROW/seed-K, mean and per-seed cells, every claim a paired
    check per seed with its interval and verdict; --reuse rebuilds the same tables from row.json."""
    out = tmp_path / "repro"
    argv = ["reproduce", "--quick", "--rows", "static,adaptive", "--seeds", "0,1", "--out", str(out), "--no-progress",
            "--train-root", str(tmp_path / "train"), "--longtail-root", str(tmp_path / "longtail")]
    assert main(argv) == 0
    results = out / "results"
    for row in ("static", "adaptive"):
        for seed in (0, 1):
            assert (out / row / f"seed-{seed}" / "train" / "final.safetensors").is_file()
            assert (out / row / f"seed-{seed}" / "eval_val" / "bootstrap.npz").is_file()
    data = json.loads((results / "reproduce.json").read_text())
    assert data["seeds"] == [0, 1] and [s["seed"] for s in data["rows"]["adaptive"]["seeds"]] == [0, 1]
    assert data["rows"]["no_lid"] == {"label": "(b) w/o LID routing", "same_as": "static"}
    mean = data["rows"]["static"]["mean"]["val"]["gflops"]
    assert mean == pytest.approx(np.mean([s["val"]["gflops"]["value"] for s in data["rows"]["static"]["seeds"]]))
    t1 = (results / "table1.md").read_text()
    assert "Training seeds 0, 1: a cell is the mean over the seeds" in t1
    static = next(line for line in t1.splitlines() if line.startswith("| Ours (static"))
    assert static.count("[") == 4 and static.count("; ") == 4  # mAP, NDS, GFLOPs, latency: two seeds each
    claims = {c["key"]: c for c in data["claims"]}
    assert {"adaptive_no_loss_val", "adaptive_no_loss_longtail", "highway_gflops_longtail"} <= set(claims)
    for c in claims.values():
        assert c["verdict"] in ("met", "not met", "not resolved") and [s["seed"] for s in c["per_seed"]] == [0, 1]
        assert c["verdict"] == (c["per_seed"][0]["verdict"] if len({s["verdict"] for s in c["per_seed"]}) == 1
                                else "not resolved")
    for key in ("adaptive_no_loss_val", "adaptive_no_loss_longtail"):  # paired over the same scenes
        c = claims[key]
        assert (c["a"], c["b"], c["threshold"]) == ("static", "adaptive", -0.01) and "non-inferiority" in c["rule"]
        for s in c["per_seed"]:
            d = s["difference"]
            assert d["value"] == pytest.approx(s["b"] - s["a"]) and d["low"] - 1e-9 <= d["value"] <= d["high"] + 1e-9
            assert d["n"] == 1000 and s["verdict"] == ("met" if d["low"] > -0.01 else "not met" if d["high"] < -0.01
                                                       else "not resolved")
        assert c["seed_spread"] == pytest.approx(abs(c["per_seed"][0]["difference"]["value"]
                                                     - c["per_seed"][1]["difference"]["value"]))
    cut = claims["highway_gflops_longtail"]["per_seed"][0]
    assert cut["difference"]["value"] == pytest.approx(1 - cut["b"] / cut["a"])
    text = (results / "claims.md").read_text()
    lines = [line for line in text.splitlines() if line.startswith("- **")]
    assert len(lines) == len(claims) and all("Verdict: **" in line and "Paper: " in line for line in lines)
    assert all(line.count("95 % interval") == 2 or "not measured" in line for line in lines)
    # --reuse: the same figures and claims from the rows' row.json and evaluation records.
    assert main([*argv, "--reuse", "--force"]) == 0
    again = json.loads((results / "reproduce.json").read_text())
    assert again["claims"] == data["claims"]
    strip = lambda d: {r: [{k: s[k] for k in ("val", "longtail")} for s in v.get("seeds", [])] for r, v in d["rows"].items()}
    assert strip(again) == strip(data)


def test_reproduce_seeds_option_refuses_repeats_and_non_seeds():
    from ehope.commands.reproduce import seed_list

    assert seed_list("3, 1") == (3, 1)
    for bad in ("0,0", "", "1,-2", "a"):
        with pytest.raises(argparse.ArgumentTypeError):
            seed_list(bad)


def test_reproduce_trains_rows_with_the_trunk_sweeps_and_augmentation(tmp_path):
    """--sweeps and --augment-preset reach every row's training data and its checkpoint (which the
    evaluation reads its sweeps from); a bad value is refused before any world is made."""
    out = tmp_path / "repro"
    common = ["reproduce", "--quick", "--rows", "centerpoint", "--out", str(out), "--no-progress",
              "--train-root", str(tmp_path / "train"), "--longtail-root", str(tmp_path / "longtail")]
    assert main([*common, "--sweeps", "0"]) == 2 and not (tmp_path / "train").exists()
    assert main([*common, "--sweeps", "2", "--augment-preset", "v2"]) == 0
    meta = json.loads((out / "centerpoint" / "train" / "final.json").read_text())
    assert meta["extra"]["data"]["sweeps"] == 2 and meta["extra"]["data"]["augment"]["rotation"] > 0
    data = json.loads((out / "results" / "reproduce.json").read_text())
    assert data["schedule"]["sweeps"] == 2 and data["schedule"]["augment"] == "v2"


def test_reproduce_frame_figures_are_the_mean_and_median_of_the_repeated_frames():
    """GFLOPs (mean) and latency (median of warm frames) of a resample equal numpy's on the list in
    which every scene's frames appear as often as the scene is drawn."""
    from ehope.commands.reproduce import FrameFigures, frame_intervals
    from ehope.metrics.bootstrap import scene_draws

    rng = np.random.default_rng(0)
    frames = [{"scene_name": f"s{rng.integers(0, 6)}", "gflops": float(rng.uniform(1, 3)),
               "latency_s": float(rng.choice([0.01, 0.02, 0.03, rng.uniform(0, 0.1)])), "warm": bool(rng.uniform() > 0.2)}
              for _ in range(70)]
    ff = FrameFigures(frames)
    weights = np.vstack([scene_draws(len(ff.scenes), 40, 1), np.eye(len(ff.scenes), dtype=np.int64)])
    for w, g, lat in zip(weights, ff.gflops(weights), ff.latency_ms(weights)):
        repeated = [f for f in frames for _ in range(w[ff.scenes.index(f["scene_name"])])]
        assert g == pytest.approx(np.mean([f["gflops"] for f in repeated]), abs=1e-12)
        warm = [1e3 * f["latency_s"] for f in repeated if f["warm"]]
        assert (np.isnan(lat) and not warm) or lat == pytest.approx(np.median(warm), abs=1e-12)
    iv = frame_intervals(frames, n=200)
    assert iv["gflops"]["value"] == pytest.approx(np.mean([f["gflops"] for f in frames]))
    assert iv["latency_ms"]["value"] == pytest.approx(1e3 * np.median([f["latency_s"] for f in frames if f["warm"]]))
    assert iv["gflops"]["low"] < iv["gflops"]["value"] < iv["gflops"]["high"]  # six scenes: a real interval


def _synthetic_bootstrap(tp_rate: float, n_scenes: int = 16, seed: int = 0, success: float = 0.5):
    """Scene-bootstrap records of one evaluation: 30 car predictions per scene, each a TP at every
    threshold with probability ``tp_rate``; the ground truth and the scenes are the same for every rate."""
    from ehope.metrics.bootstrap import (
        DetectionRecords,
        EventRecords,
        SceneBootstrap,
        devkit_config,
    )

    cfg = devkit_config()
    rng = np.random.default_rng(seed)
    p = 30 * n_scenes
    score = np.sort(rng.uniform(0.05, 1, p))[::-1]
    tp = np.repeat((rng.uniform(size=p) < tp_rate)[:, None], len(cfg.dist_ths), axis=1)
    errors = np.where(tp[:, :1], 0.2, np.nan) * np.ones((1, 5))
    gt = np.zeros((n_scenes, len(cfg.class_names)), np.int64)
    gt[:, 0] = 25
    rec = DetectionRecords(tuple(cfg.class_names), tuple(cfg.dist_ths), tuple(f"scene-{i:02d}" for i in range(n_scenes)),
                           tuple(f"tok-{i}" for i in range(n_scenes)), np.zeros(p), score,
                           np.tile(np.arange(n_scenes), 30), tp, errors, gt)
    events = EventRecords(np.arange(n_scenes), np.random.default_rng(seed + 1).uniform(size=n_scenes) < success)
    return SceneBootstrap(rec, {"hope": events, "kalman": events, "greedy": events})


def _synthetic_row(folder: Path, name: str, seed: int, tp_rate: float, success: float = 0.5) -> dict:
    for key in ("val", "longtail"):
        _synthetic_bootstrap(tp_rate, seed=seed, success=success).save(folder / f"eval_{key}" / "bootstrap.npz")
    return {"row": name, "seed": seed, "dir": str(folder), "val": {}, "longtail": {}}


def test_reproduce_claims_verdicts_follow_the_paired_interval(tmp_path):
    """B clearly above A: met; B below A: not met; B equal to A: "loses no accuracy" met, "B above A" not
    resolved; seeds that disagree leave the claim not resolved."""
    from ehope.commands.reproduce import check_claims, claim_verdict, make_tables
    from ehope.metrics.bootstrap import Interval

    def results(rates: dict, seeds=(0,)):
        return {name: [_synthetic_row(tmp_path / f"{name}-{rate}-{s}", name, s, rate[s] if isinstance(rate, dict) else rate)
                       for s in seeds] for name, rate in rates.items()}

    checked, missing = check_claims(results({"transfusion": 0.3, "static": 0.6, "adaptive": 0.6, "euclidean": 0.8}))
    by = {c.claim.key: c for c in checked}
    assert by["ghn_vs_transformer"].verdict == "met"  # static (0.6) above transfusion (0.3)
    assert by["ablation_euclidean"].verdict == "not met"  # the full model (0.6) below (c) (0.8)
    assert by["adaptive_no_loss_val"].verdict == "met" and by["adaptive_no_loss_val"].seeds[0].difference.value == 0
    (d,) = by["adaptive_no_loss_val"].seeds
    assert d.difference.low == d.difference.high == 0.0  # the same records: exactly zero
    assert by["memory_vs_transformer"].seeds[0].a == pytest.approx(by["memory_vs_transformer"].seeds[0].b)
    assert by["memory_vs_transformer"].verdict == "not resolved"
    assert {c.key for c, _ in missing} >= {"ghn_vs_none", "memory_vs_sparsedrive"}
    # The detector's memory alone: both rows under the greedy tracker, whatever their own trackers are.
    rows = {"no_memory": [_synthetic_row(tmp_path / "nm", "no_memory", 0, 0.5, success=0.1)],
            "recall": [_synthetic_row(tmp_path / "rc", "recall", 0, 0.5, success=0.9)]}
    recall = {c.claim.key: c for c in check_claims(rows)[0]}["recall_occ_track"]
    assert recall.verdict == "met" and "both greedy tracker" in recall.seeds[0].note
    # The highway cuts need per-frame records, which these rows lack: not resolved, with the reason.
    assert by["highway_gflops_val"].verdict == "not resolved" and "no per-frame records" in by["highway_gflops_val"].seeds[0].note
    # Per seed: static above transfusion with seed 0, below with seed 1.
    checked, _ = check_claims(results({"transfusion": {0: 0.3, 1: 0.8}, "static": {0: 0.6, 1: 0.4}}, seeds=(0, 1)))
    c = next(c for c in checked if c.claim.key == "ghn_vs_transformer")
    assert [s.verdict for s in c.seeds] == ["met", "not met"] and c.verdict == "not resolved"
    assert c.spread == pytest.approx(abs(c.seeds[0].difference.value - c.seeds[1].difference.value))
    assert c.spread > c.seeds[0].difference.value > 0
    line = next(x for x in make_tables({}, "ehope reproduce", False, "test", ([c], []))["claims.md"].splitlines()
                if x.startswith("- **"))
    assert "seed 0: " in line and "seed 1: " in line and "between-seed spread" in line and line.endswith("**not resolved**.")
    # The rule of "loses no accuracy": a margin of one mAP point.
    assert [claim_verdict(Interval(0, lo, hi, 1, 0.95, 0), -0.01) for lo, hi in
            ((-0.009, 0.02), (-0.03, -0.011), (-0.02, 0.01))] == ["met", "not met", "not resolved"]
    assert [claim_verdict(Interval(0, lo, hi, 1, 0.95, 0)) for lo, hi in
            ((0.001, 0.02), (-0.03, -0.001), (-0.02, 0.01), (float("nan"), float("nan")))] == \
        ["met", "not met", "not resolved", "not resolved"]


def test_reproduce_tables_print_value_and_interval():
    from ehope.commands.reproduce import make_tables

    iv = lambda lo, hi: {"low": lo, "high": hi}
    split = {"map": 0.2, "nds": 0.3, "lt_map": 0.1, "gflops_per_frame_mean": 1.5, "latency_ms_median": 20.0,
             "intervals": {"map": iv(0.15, 0.25), "nds": iv(0.28, 0.33), "lt_map": iv(0.05, 0.2),
                           "occ_track": {"hope": iv(0.25, 0.75)}, "scenes": 8},
             "occlusion": {"hope": {"occ_track": 0.5, "events": 4, "successes": 2}},
             "frame_intervals": {"gflops": iv(1.4, 1.62), "latency_ms": iv(18.0, 23.5)}}
    result = {"train_wall_s": 60.0, "val": split, "longtail": split}
    tables = make_tables({"adaptive": result}, "ehope reproduce --rows adaptive", False, "test")
    assert "| Ours† (adaptive) = (a) full model | 20.0 (15.0–25.0) | 30.0 (28.0–33.0) | 1.50 (1.40–1.62) | " \
           "20.0 (18.0–23.5) | 1.0 (+0.0 eval) |" in tables["table1.md"]
    assert "| 20.0 (15.0–25.0) | 10.0 (5.0–20.0) | 50.0 (25.0–75.0) | 4 | hope |" in tables["table2.md"]


def test_parallel_eval_equals_serial(world, checkpoint, tmp_path):
    """Scenes dealt to 2 processes give the same detections, routes and tracks as one process."""
    from ehope.engine.evaluation import EvalOptions, evaluate

    kw = dict(checkpoint=str(checkpoint), dataroot=str(world[0]), split="synth_train", trackers=("hope",),
              progress=False)
    one = evaluate(EvalOptions(out=str(tmp_path / "one"), **kw))
    two = evaluate(EvalOptions(out=str(tmp_path / "two"), workers=2, **kw))
    assert len({f["scene_name"] for f in one["per_frame"]}) == 2
    key = lambda m: [(f["sample_token"], f["route"], f["num_detections"]) for f in m["per_frame"]]  # noqa: E731
    assert key(one) == key(two)
    assert one["map"] == two["map"] and one["nds"] == two["nds"]
    assert one["occlusion"] == two["occlusion"] and two["workers"] == 2


def test_eval_scene_subset_scores_only_those_samples(world, checkpoint, tmp_path):
    """--scenes runs and scores a subset: the devkit sees just its samples; a perfect subset scores AP 1."""
    from ehope.data import NuScenesFrames
    from ehope.metrics.detection import evaluate_detections
    from ehope.engine.evaluation import EvalOptions, evaluate

    frames = NuScenesFrames(world[0], split="synth_train")
    first = frames.scene_names()[0]
    m = evaluate(EvalOptions(checkpoint=str(checkpoint), dataroot=str(world[0]), split="synth_train",
                             out=str(tmp_path / "sub"), trackers=("greedy",), progress=False, scenes=(first,)))
    n = len(frames.frames_of_scene(first))
    assert m["frames"] == n and m["scenes"] == [first] and m["detection"]["num_samples"] == n
    # Ground truth of the subset as predictions: perfect on the subset, not on the whole split.
    idx = frames.frames_of_scene(first)
    gt, attrs = {}, {}
    for i in idx:
        f = frames[i]
        gt[f.sample_token] = f.boxes.subset(f.boxes.num_points > 0)  # what the devkit keeps
        attrs[f.sample_token] = [a for a, k in zip(f.meta["attributes"], f.boxes.num_points) if k > 0]
    tokens = list(gt)
    sub = evaluate_detections(world[0], "v1.0-ehope", "synth_train", gt, tmp_path / "d1", sample_tokens=tokens,
                              attributes=attrs)
    full = evaluate_detections(world[0], "v1.0-ehope", "synth_train", gt, tmp_path / "d2", attributes=attrs)
    present = sub.present_classes
    assert present and all(sub.per_class_ap[c] > 0.99 for c in present)
    assert full.num_samples > sub.num_samples == n
    with pytest.raises(DataError, match="not in split"):
        evaluate(EvalOptions(checkpoint=str(checkpoint), dataroot=str(world[0]), split="synth_train",
                             out=str(tmp_path / "bad"), progress=False, scenes=("no-such-scene",)))


def test_reproduce_eval_scenes_keep_every_kth_and_all_event_scenes(world):
    from ehope.commands.reproduce import eval_scenes
    from ehope.data import NuScenesFrames
    from ehope.data.side_table import load_side_table

    names = NuScenesFrames(world[0], split="synth_train").scene_names()
    assert eval_scenes(world[0], "synth_train", 1) is None  # all
    picked = eval_scenes(world[0], "synth_train", 2)
    events = {o.scene_name for o in load_side_table(world[0]).events(5.0)} & set(names)
    assert set(picked) == {n for k, n in enumerate(names) if k % 2 == 0} | events
    assert list(picked) == [n for n in names if n in set(picked)]  # split order kept


def test_bench_routing_compares_adaptive_and_deep_per_family(world, checkpoint, tmp_path, capsys):
    out = tmp_path / "routing.json"
    rc = main(["bench", "routing", "--checkpoint", str(checkpoint), "--dataroot", str(world[1]), "--frames", "3",
               "--warmup", "1", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    fams = res["families"]
    assert fams and sum(f["frames"] for f in fams.values()) == 3
    for f in fams.values():
        assert f["adaptive_ms"] > 0 and f["deep_ms"] > 0 and f["deep_gflops"] >= f["adaptive_gflops"] > 0
    assert "latency cut" in capsys.readouterr().out
    assert main(["bench", "routing", "--checkpoint", str(checkpoint), "--dataroot", str(world[1]), "--out", str(out)]) == 2


def test_eval_reports_devkit_amota_per_tracker(world, checkpoint, tmp_path, capsys):
    """``ehope eval`` adds the devkit's AMOTA/AMOTP per tracker where motmetrics installs (a
    clear note when a tracker reported nothing to score); ``--no-amota`` leaves it out; the
    scoring itself, on perfect tracks, gives AMOTA 1."""
    pytest.importorskip("motmetrics")
    from ehope.data import NuScenesFrames
    from ehope.engine.evaluation import EvalOptions, _devkit_tracking
    from ehope.track import TrackedFrame

    out = tmp_path / "eval"
    rc = main(["eval", "--checkpoint", str(checkpoint), "--dataroot", str(world[1]), "--out", str(out),
               "--threads", "1", "--no-progress", "--warmup", "1", "--trackers", "hope,greedy"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["tracking"]) == {"hope", "greedy"}
    for t in m["tracking"].values():  # a 2-step model: metrics, or the note that nothing was tracked
        assert set(t) == {"amota", "amotp", "mota", "ids", "recall"} or "no tracked boxes" in t["error"]
    assert "AMOTA" in capsys.readouterr().out
    rc = main(["eval", "--checkpoint", str(checkpoint), "--dataroot", str(world[1]), "--out", str(tmp_path / "b"),
               "--threads", "1", "--no-progress", "--trackers", "greedy", "--no-amota"])
    assert rc == 0 and json.loads((tmp_path / "b" / "metrics.json").read_text())["tracking"] == {}

    frames = NuScenesFrames(world[1], split="longtail", with_annotations=True)
    perfect = {}
    for i in range(len(frames)):
        f = frames[i]
        seen = f.boxes.subset(f.boxes.num_points > 0)
        seen.score = np.ones(len(seen))
        perfect[f.sample_token] = TrackedFrame(seen, np.zeros(len(seen), bool))
    opts = EvalOptions(checkpoint=str(checkpoint), dataroot=str(world[1]), out=str(tmp_path / "p"), amota=True)
    res = _devkit_tracking(opts, frames, {"gt": perfect}, frames.scene_names(), tmp_path / "p")
    assert res["gt"]["amota"] > 0.9 and res["gt"]["ids"] == 0
