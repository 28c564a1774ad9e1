"""Detection diagnostics (ehope.metrics.diagnostics) and ``ehope diagnose``."""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from ehope.data import NuScenesFrames
from ehope.errors import ConfigError
from ehope.io import OutputExistsError
from ehope.metrics.diagnostics import (
    SampleBoxes,
    diagnose,
    greedy_match,
    measure_causes,
    read_results,
    yaw_error,
)
from ehope.structures import CLASS_INDEX, DETECTION_CLASSES


def _sb(xy, label, yaw=None, vel=None, size=None, score=None, pts=None, dist=None) -> SampleBoxes:
    n = len(xy)
    return SampleBoxes(
        xy=np.asarray(xy, float).reshape(n, 2), label=np.asarray(label, np.int64),
        yaw=np.zeros(n) if yaw is None else np.asarray(yaw, float),
        velocity=np.zeros((n, 2)) if vel is None else np.asarray(vel, float),
        size=np.tile([1.9, 4.6, 1.7], (n, 1)) if size is None else np.asarray(size, float),
        score=np.ones(n) if score is None else np.asarray(score, float),
        num_pts=np.full(n, 50) if pts is None else np.asarray(pts, np.int64),
        ego_dist=np.linalg.norm(np.asarray(xy, float).reshape(n, 2), axis=1) if dist is None else np.asarray(dist),
    )


def test_greedy_match_takes_scores_in_order_and_nearest():
    gt = np.array([[0.0, 0.0], [1.5, 0.0], [10.0, 0.0]])
    pred = np.array([[0.8, 0.0], [0.1, 0.0], [20.0, 0.0]])
    # The best prediction (0.8, 0) takes the nearest box, (1.5, 0); the second the remaining one.
    assert greedy_match(gt, pred, np.array([0.9, 0.5, 0.7]), 2.0).tolist() == [1, 0, -1]
    assert greedy_match(gt, pred, np.array([0.4, 0.5, 0.7]), 2.0).tolist() == [1, 0, -1]
    # Only one ground-truth box in reach: the higher score gets it.
    assert greedy_match(gt[:1], pred[:2], np.array([0.4, 0.5]), 2.0).tolist() == [-1, 0]
    allowed = np.array([[False, True, True], [True, True, True], [True, True, True]])
    assert greedy_match(gt, pred, np.array([0.9, 0.5, 0.7]), 2.0, allowed).tolist() == [1, 0, -1]
    assert greedy_match(gt, pred, np.array([0.9, 0.5, 0.7]), 0.5).tolist() == [-1, 0, -1]


def test_yaw_error_and_period():
    assert yaw_error(0.1, 2 * math.pi - 0.1) == pytest.approx(0.2)
    assert yaw_error(0.0, math.pi + 0.1) == pytest.approx(math.pi - 0.1)
    assert yaw_error(0.0, math.pi + 0.1, period=math.pi) == pytest.approx(0.1)


def test_measure_causes_hand_case():
    car, truck, ped, cone = (CLASS_INDEX[c] for c in ("car", "truck", "pedestrian", "traffic_cone"))
    gt = _sb([[10, 0], [20, 0], [30, 0], [5, 5], [45, 0]], [car, car, ped, cone, car],
             yaw=[0.0, 0.0, 0.0, 0.0, 1.0], vel=[[0, 0], [8, 0], [1, 0], [0, 0], [0, 0]],
             pts=[3, 50, 10, 200, 150])
    pred = _sb([[10.5, 0], [20, 0.3], [30, 1.0], [60, 0]], [car, car, truck, car],
               yaw=[math.pi, 0.1, 0.0, 0.0], vel=[[0, 0], [2, 0], [0, 0], [0, 0]], score=[0.9, 0.8, 0.7, 0.6])
    m = measure_causes([gt], [pred])
    counts = np.array(m["confusion"]["counts"])
    assert counts[car, car] == 2 and counts[car, -1] == 1 and counts[ped, truck] == 1 and counts[cone, -1] == 1
    assert counts.sum() == 5 and m["confusion"]["unmatched_predictions"]["car"] == 1
    o = m["orientation"]["car"]
    assert o["tps"] == 2 and o["flip_share"] == 0.5
    assert o["aoe_all"] == pytest.approx((math.pi + 0.1) / 2) and o["aoe_without_flips"] == pytest.approx(0.1)
    v = m["velocity"]["car"]
    static, fast = v["static < 0.2 m/s"], v[">= 5.0 m/s"]
    assert static["tps"] == 1 and static["ave"] == 0 and fast["tps"] == 1 and fast["ave"] == pytest.approx(6.0)
    assert "traffic_cone" not in m["velocity"] and "flip_share" not in m["orientation"]["traffic_cone"]
    r = m["recall_by_distance"]
    assert r["car"]["0-20 m"] == {"gt": 1, "recall": 1.0} and r["car"]["20-30 m"]["recall"] == 1.0
    assert r["car"]["40-50 m"] == {"gt": 1, "recall": 0.0} and r["pedestrian"]["30-40 m"]["recall"] == 0.0
    assert r["all"]["0-20 m"]["gt"] == 2 and r["all"]["0-20 m"]["recall"] == 0.5
    p = m["recall_by_points"]
    assert p["car"]["1-5 pts"] == {"gt": 1, "recall": 1.0} and p["car"][">100 pts"] == {"gt": 1, "recall": 0.0}


# --- on the embedded world ---------------------------------------------------------------

@pytest.fixture(scope="module")
def synth(tiny_dataroot):
    frames = NuScenesFrames(tiny_dataroot, split="synth_val")
    dets = {f.sample_token: f.boxes.subset(f.boxes.num_points > 0) for f in frames}
    return frames, dets


def test_perfect_and_flipped_and_swapped_detections(tiny_dataroot, synth, tmp_path):
    frames, dets = synth
    tokens = frames.sample_tokens()
    perfect = diagnose(frames.nusc, tiny_dataroot, "v1.0-ehope", "synth_val", dets, tokens, tmp_path / "a", "truth")
    present = perfect.detection["present_classes"]
    assert present and all(perfect.detection["per_class_ap"][c] == pytest.approx(1.0) for c in present)
    counts = np.array(perfect.confusion["counts"])
    assert counts[:, -1].sum() == 0 and np.array_equal(np.diag(counts), counts[:, :-1].sum(axis=1))
    assert all(b["recall"] in (1.0, None) or math.isnan(b["recall"])
               for row in perfect.recall_by_distance.values() for b in row.values())
    assert all(o.get("flip_share", 0.0) in (0.0,) or math.isnan(o["flip_share"]) for o in perfect.orientation.values())
    assert (tmp_path / "a" / "diagnostics.md").read_text().startswith("# Detection diagnostics")
    assert json.loads((tmp_path / "a" / "diagnostics.json").read_text())["num_samples"] == len(tokens)

    flipped = {t: replace(b, yaw=b.yaw + math.pi) for t, b in dets.items()}
    f = diagnose(frames.nusc, tiny_dataroot, "v1.0-ehope", "synth_val", flipped, tokens, tmp_path / "b", "flipped")
    for c in present:
        o = f.orientation[c]
        if c in ("car", "pedestrian", "truck", "bus") and o["tps"]:
            assert o["flip_share"] == 1.0 and math.isnan(o["aoe_without_flips"])  # all flipped: none left
            assert o["aoe_all"] == pytest.approx(math.pi, abs=1e-6)

    car, truck = CLASS_INDEX["car"], CLASS_INDEX["truck"]
    swapped = {t: replace(b, label=np.where(b.label == car, truck, b.label)) for t, b in dets.items()}
    s = diagnose(frames.nusc, tiny_dataroot, "v1.0-ehope", "synth_val", swapped, tokens, tmp_path / "c", "swapped")
    counts = np.array(s.confusion["counts"])
    n_car = perfect.gt_count["car"]
    assert n_car > 0 and counts[car, truck] == n_car and counts[car, car] == 0
    assert s.detection["per_class_ap"]["car"] == 0.0


def test_a_result_file_diagnoses_as_its_boxes(tiny_dataroot, synth, tmp_path):
    frames, dets = synth
    tokens = frames.sample_tokens()
    shifted = {t: replace(b, center=b.center + [0.7, -0.3, 0.0], score=np.linspace(1, 0.5, len(b)))
               for t, b in dets.items()}
    direct = diagnose(frames.nusc, tiny_dataroot, "v1.0-ehope", "synth_val", shifted, tokens, tmp_path / "a", "x")
    back, attrs = read_results(frames.nusc, tmp_path / "a" / "detection" / "results_nusc.json", tokens[:7])
    for t in tokens[:7]:
        assert np.allclose(back[t].center, shifted[t].center[np.argsort(-shifted[t].score, kind="stable")], atol=1e-6)
    back, attrs = read_results(frames.nusc, tmp_path / "a" / "detection" / "results_nusc.json", tokens)
    again = diagnose(frames.nusc, tiny_dataroot, "v1.0-ehope", "synth_val", back, tokens, tmp_path / "b", "file",
                     attributes=attrs)
    assert again.detection["map"] == pytest.approx(direct.detection["map"], abs=1e-9)
    a, d = again.to_dict(), direct.to_dict()
    assert a["confusion"] == d["confusion"] and a["recall_by_points"] == d["recall_by_points"]
    # A subset of the frames is scored on its own.
    part = diagnose(frames.nusc, tiny_dataroot, "v1.0-ehope", "synth_val", {t: back[t] for t in tokens[:5]},
                    tokens[:5], tmp_path / "c", "file")
    assert part.num_samples == 5 and part.detection["num_samples"] == 5


def _parse(argv):
    from ehope.commands import diagnose as command

    p = argparse.ArgumentParser()
    command.add_arguments(p)
    return command, p.parse_args(argv)


def test_command_reads_a_file_refuses_overwrite_and_mixed_sources(tiny_dataroot, synth, tmp_path, capsys):
    frames, dets = synth
    diagnose(frames.nusc, tiny_dataroot, "v1.0-ehope", "synth_val", dets, frames.sample_tokens(), tmp_path / "a", "x")
    results = str(tmp_path / "a" / "detection" / "results_nusc.json")
    command, args = _parse(["--dataroot", str(tiny_dataroot), "--split", "synth_val", "--detections", results,
                            "--frames-per-scene", "3", "--out", str(tmp_path / "d")])
    assert command.run(args) == 0
    out = json.loads((tmp_path / "d" / "diagnostics.json").read_text())
    assert out["num_samples"] == 3 * len(frames.scene_names())
    assert "Confusion" in capsys.readouterr().out
    with pytest.raises(OutputExistsError, match="--force"):
        command.run(args)
    _, mixed = _parse(["--dataroot", str(tiny_dataroot), "--detections", results, "--checkpoint", "x.safetensors",
                       "--out", str(tmp_path / "e")])
    with pytest.raises(ConfigError, match="one or the other"):
        command.run(mixed)
    assert not (tmp_path / "e").exists()


def test_every_option_has_help():
    from ehope.commands import diagnose as command

    p = argparse.ArgumentParser()
    command.add_arguments(p)
    assert all(a.help for a in p._actions if a.dest != "help")
    assert {"--detections", "--checkpoint", "--max-frames", "--frames-per-scene", "--force"} <= {
        s for a in p._actions for s in a.option_strings}


def test_classes_cover_the_model_order():
    from ehope.model.class_stats import CLASS_MEAN_SIZE

    assert tuple(CLASS_MEAN_SIZE) == DETECTION_CLASSES
