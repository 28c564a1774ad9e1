"""evaluate_detections: the devkit's DetectionEval on known predictions, and LT-mAP by hand."""
import json
from dataclasses import replace

import numpy as np
import pytest

from ehope.data import NuScenesFrames
from ehope.errors import DataError
from ehope.io import OutputExistsError
from ehope.metrics.detection import (
    VALID_ATTRIBUTES,
    default_attribute,
    evaluate_detections,
    format_report,
    write_nuscenes_results,
)
from ehope.structures import CLASS_INDEX, DETECTION_CLASSES, LONG_TAIL_CLASSES, Boxes

INSTANCES = (("vehicle.car", "vehicle.moving"), ("vehicle.bus.rigid", "vehicle.moving"),
             ("vehicle.bicycle", "cycle.with_rider"), ("human.pedestrian.adult", "pedestrian.moving"))


@pytest.fixture(scope="module")
def mini(mini_layout, tmp_path_factory):
    root = mini_layout(tmp_path_factory.mktemp("evalmini"), keys=4, instances=INSTANCES)
    frames = NuScenesFrames(root, "v1.0-mini", split="mini_val")
    return root, frames


def gt_detections(frames):
    return ({f.sample_token: f.boxes for f in frames}, {f.sample_token: f.meta["attributes"] for f in frames})


def test_ground_truth_as_predictions_scores_one(mini, tmp_path):
    root, frames = mini
    dets, attrs = gt_detections(frames)
    report = evaluate_detections(root, "v1.0-mini", "mini_val", dets, tmp_path / "ev", nusc=frames.nusc,
                                 attributes=attrs)
    assert report.present_classes == ["car", "bus", "pedestrian", "bicycle"]  # devkit class order
    for c in report.present_classes:
        assert report.per_class_ap[c] == pytest.approx(1.0)
        assert report.per_class_tp[c]["trans_err"] == pytest.approx(0.0, abs=1e-6)
        assert report.per_class_tp[c]["attr_err"] == pytest.approx(0.0)
    # The devkit averages over all 10 classes: absent ones count as AP 0.
    assert report.map == pytest.approx(4 / 10)
    assert report.map_present == pytest.approx(1.0) and report.nds_present == pytest.approx(1.0, abs=1e-3)
    assert report.lt_classes == ["bus", "bicycle"] and report.lt_map == pytest.approx(1.0)
    assert report.num_samples == 4 and report.num_gt_boxes == 16 == report.num_pred_boxes
    written = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert written["lt_map"] == pytest.approx(1.0) and written["split"] == "mini_val"
    assert (tmp_path / "ev" / "metrics_summary.json").is_file()
    assert "LT-mAP 1.000" in format_report(report)


def test_shifted_boxes_lose_the_tight_thresholds(mini, tmp_path):
    """A 1.5 m shift matches at 2 m and 4 m but not at 0.5 m and 1 m: AP = 2/4, ATE = 1.5."""
    root, frames = mini
    dets, attrs = gt_detections(frames)
    shifted = {t: replace(b, center=b.center + [1.5 * np.cos(0.4), 1.5 * np.sin(0.4), 0.0]) for t, b in dets.items()}
    report = evaluate_detections(root, "v1.0-mini", "mini_val", shifted, tmp_path / "ev", nusc=frames.nusc,
                                 attributes=attrs)
    for c in report.present_classes:
        assert report.per_class_ap[c] == pytest.approx(0.5)
        assert report.per_class_tp[c]["trans_err"] == pytest.approx(1.5, abs=1e-3)  # ego pitch tilts the shift slightly
    assert report.map_present == pytest.approx(0.5)


def test_lt_map_is_the_mean_over_present_long_tail_classes(mini, tmp_path):
    root, frames = mini
    dets, attrs = gt_detections(frames)
    bike = CLASS_INDEX["bicycle"]
    # Bicycles shifted 1.5 m (AP 0.5), buses missed entirely (AP 0), cars exact (AP 1).
    changed = {}
    for t, b in dets.items():
        center = b.center.copy()
        center[b.label == bike] += [1.5, 0.0, 0.0]
        keep = b.label != CLASS_INDEX["bus"]
        changed[t] = replace(b, center=center).subset(keep)
    attrs = {t: [a for a, k in zip(attrs[t], dets[t].label != CLASS_INDEX["bus"]) if k] for t in attrs}
    report = evaluate_detections(root, "v1.0-mini", "mini_val", changed, tmp_path / "ev", nusc=frames.nusc,
                                 attributes=attrs)
    ap = report.per_class_ap
    assert ap["bicycle"] == pytest.approx(0.5) and ap["bus"] == 0.0 and ap["car"] == pytest.approx(1.0)
    assert report.lt_classes == [c for c in LONG_TAIL_CLASSES if c in ("bus", "bicycle")]
    assert report.lt_map == pytest.approx((ap["bus"] + ap["bicycle"]) / 2) == pytest.approx(0.25)
    assert report.map == pytest.approx(sum(ap.values()) / 10)
    assert any("trailer" in n for n in report.notes)


def test_result_file_conventions(mini, tmp_path):
    root, frames = mini
    dets, _ = gt_detections(frames)
    first = frames.sample_tokens()[0]
    payload = write_nuscenes_results(frames.nusc, "mini_val", {first: dets[first]}, tmp_path / "r.json")
    assert set(payload["results"]) == set(frames.sample_tokens())  # every sample, even without detections
    assert all(payload["results"][t] == [] for t in frames.sample_tokens()[1:])
    ann = frames.nusc.get("sample_annotation", frames.nusc.get("sample", first)["anns"][0])
    entry = payload["results"][first][0]
    assert type(entry["detection_score"]) is float
    assert np.allclose(entry["translation"], ann["translation"], atol=1e-6)  # back in the global frame
    v_global = frames.nusc.box_velocity(ann["token"])[:2]
    assert np.allclose(entry["velocity"], v_global, atol=2e-2)  # global velocity (ego pitch drops vz)
    for e in payload["results"][first]:
        assert e["attribute_name"] in VALID_ATTRIBUTES[e["detection_name"]]
    with pytest.raises(OutputExistsError):
        write_nuscenes_results(frames.nusc, "mini_val", {}, tmp_path / "r.json")
    with pytest.raises(DataError, match="not in split 'mini_val'"):
        write_nuscenes_results(frames.nusc, "mini_val", {"nope": dets[first]}, tmp_path / "s.json")
    with pytest.raises(DataError, match="attribute 'vehicle.moving' is not valid for class 'bicycle'"):
        write_nuscenes_results(frames.nusc, "mini_val", {first: dets[first]}, tmp_path / "t.json",
                               attributes={first: ["vehicle.moving"] * len(dets[first])})
    bad = replace(dets[first], center=np.full_like(dets[first].center, np.nan))
    with pytest.raises(DataError, match="non-finite translation"):
        write_nuscenes_results(frames.nusc, "mini_val", {first: bad}, tmp_path / "u.json")
    bad = replace(dets[first], label=np.full_like(dets[first].label, 10))
    with pytest.raises(DataError, match="class index 10"):
        write_nuscenes_results(frames.nusc, "mini_val", {first: bad}, tmp_path / "v.json")


def test_default_attributes_are_valid_for_every_class():
    for name in DETECTION_CLASSES:
        for speed in (0.0, 5.0):
            assert default_attribute(name, speed) in VALID_ATTRIBUTES[name]


# --- on the embedded world ---------------------------------------------------------------

@pytest.fixture(scope="module")
def synth_gt(tiny_dataroot):
    frames = NuScenesFrames(tiny_dataroot, split="synth_val")  # a custom split from splits.json
    # The devkit drops ground truth with 0 points; a prediction there would be a false positive.
    dets = {f.sample_token: f.boxes.subset(f.boxes.num_points > 0) for f in frames}
    attrs = {f.sample_token: [a for a, n in zip(f.meta["attributes"], f.boxes.num_points) if n > 0] for f in frames}
    return frames, dets, attrs


def test_embedded_world_round_trip_scores_one(tiny_dataroot, synth_gt, tmp_path):
    frames, dets, attrs = synth_gt
    report = evaluate_detections(tiny_dataroot, "v1.0-ehope", "synth_val", dets, tmp_path / "ev", nusc=frames.nusc,
                                 attributes=attrs)
    assert len(report.present_classes) >= 3 and report.num_samples == len(frames)
    for c in report.present_classes:
        assert report.per_class_ap[c] == pytest.approx(1.0)
    assert report.map == pytest.approx(len(report.present_classes) / 10)
    assert report.map_present == pytest.approx(1.0) and report.tp_errors["vel_err"] < 1.0
    assert report.lt_classes and report.lt_map == pytest.approx(1.0)
    assert all(report.per_class_tp[c]["vel_err"] < 1e-6 for c in report.present_classes
               if c not in ("traffic_cone", "barrier"))


def test_embedded_world_shift_halves_ap(tiny_dataroot, synth_gt, tmp_path):
    frames, dets, attrs = synth_gt
    shifted = {t: replace(b, center=b.center + [1.5, 0.0, 0.0]) for t, b in dets.items()}
    report = evaluate_detections(tiny_dataroot, "v1.0-ehope", "synth_val", shifted, tmp_path / "ev",
                                 nusc=frames.nusc, attributes=attrs)
    # Matches at 2 m and 4 m only; a few boxes cross the class range when shifted. A shifted
    # box can match a neighbour of its class nearer than 1.5 m (pedestrians in groups), so the
    # translation error is exactly the shift only for classes whose boxes stand > 3.5 m apart.
    crowded = set()
    for b in dets.values():
        for k in np.unique(b.label):
            xy = b.center[b.label == k, :2]
            d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) + 1e9 * np.eye(len(xy))
            if len(xy) > 1 and d.min() < 3.5:
                crowded.add(DETECTION_CLASSES[int(k)])
    for c in report.present_classes:
        assert 0.4 <= report.per_class_ap[c] <= 0.55
        if c in crowded:
            assert 0.0 < report.per_class_tp[c]["trans_err"] <= 1.5 + 1e-3
        else:
            assert report.per_class_tp[c]["trans_err"] == pytest.approx(1.5, abs=1e-3)
    assert set(report.present_classes) - crowded  # the exact check runs on some class
    assert report.map_present == pytest.approx(0.5, abs=0.05)
    assert report.lt_map == pytest.approx(np.mean([report.per_class_ap[c] for c in report.lt_classes]))
    # Dropping every other prediction as well lowers recall and AP further.
    halved = {t: b.subset(np.arange(len(b)) % 2 == 0) for t, b in shifted.items()}
    worse = evaluate_detections(tiny_dataroot, "v1.0-ehope", "synth_val", halved, tmp_path / "ev2", nusc=frames.nusc)
    assert worse.map_present < report.map_present - 0.1


def test_custom_split_needs_splits_json_where_the_devkit_reads_it(mini_layout, tmp_path):
    root = mini_layout(tmp_path / "m", scenes=("scene-0061",), keys=2)
    frames = NuScenesFrames(root, "v1.0-mini")
    with pytest.raises(DataError, match="DetectionEval reads .*v1.0-mini/splits.json"):
        evaluate_detections(root, "v1.0-mini", "mine", {}, tmp_path / "ev", nusc=frames.nusc)


def test_no_predictions_at_all_score_zero_instead_of_crashing_the_devkit(mini, tmp_path):
    """A model that detects nothing: the devkit's box filter cannot read the box type of an
    empty result and raises; we let the empty set through and the devkit scores it."""
    root, frames = mini
    empty = {f.sample_token: Boxes.empty() for f in frames}
    report = evaluate_detections(root, "v1.0-mini", "mini_val", empty, tmp_path / "ev", nusc=frames.nusc)
    assert report.num_pred_boxes == 0 and report.num_gt_boxes == 16
    assert report.map == 0.0 and report.nds == pytest.approx(0.0)
    assert all(report.per_class_ap[c] == 0.0 for c in report.present_classes)
    assert all(report.per_class_tp[c]["trans_err"] == 1.0 for c in report.present_classes)
    assert any("no predicted boxes" in n for n in report.notes)
    # and a later, non-empty evaluation still goes through the devkit's own filter
    dets, attrs = gt_detections(frames)
    again = evaluate_detections(root, "v1.0-mini", "mini_val", dets, tmp_path / "ev2", nusc=frames.nusc, attributes=attrs)
    assert again.map == pytest.approx(4 / 10)
