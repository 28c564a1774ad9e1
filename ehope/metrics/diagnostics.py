"""Where the detection accuracy goes: per-class AP and TP errors, and what causes them.

AP, NDS and the TP errors are the devkit's (``ehope.metrics.detection.evaluate_detections``,
which runs ``DetectionEval``); nothing here recomputes them. On the same boxes — the
devkit's own ground truth and predictions after its filters (class range, ≥ 1 LiDAR
point, bike racks) — this module measures the causes (issue 18):

- **confusion**: each ground-truth box matched to a prediction of *any* class within
  ``MATCH_DIST`` of its centre (BEV), predictions taken by descending score, each taking the
  nearest unmatched box (the devkit's matching rule, without the class); rows are the true
  class, columns the predicted class plus ``missed``; unmatched predictions per class beside.
- **orientation**: on same-class matches at ``MATCH_DIST`` (the devkit's TP threshold), the
  share with a yaw error above 90 degrees (a heading flipped by pi) and the mean yaw error
  with and without them (plain means over the matches; the devkit's AOE averages over the
  recall curve instead, so the two differ a little). Barriers (period pi) and cones (no
  orientation) have none.
- **velocity**: the mean velocity error of the same matches, split by the true speed:
  static (below ``MOVING_SPEED``), up to ``FAST_SPEED``, faster.
- **recall**: the share of ground-truth boxes with a same-class match (at any score), by
  distance from the ego and by the number of LiDAR points in the box.
- **size**: the devkit's ASE; the share of predictions with an axis beyond 2x or below
  0.5x the class's mean size (``ehope.model.class_stats``); the share of ground-truth
  boxes outside the decoding bounds (nonzero means the bounds would clip real objects);
  the median predicted / true size ratio of the matches per axis.

Matching is per sample in the global frame, where BEV distances are those of the ego frame.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ehope.errors import DataError
from ehope.io import atomic_write_json, atomic_write_text, json_safe
from ehope.metrics.detection import (
    MAX_BOXES_PER_SAMPLE,
    MOVING_SPEED,
    DetectionReport,
    evaluate_detections,
)
from ehope.model.class_stats import class_size_bounds
from ehope.structures import DETECTION_CLASSES, Boxes

MATCH_DIST = 2.0  # metres, BEV centre distance (the devkit's TP threshold, dist_th_tp)
FLIP_ANGLE = math.pi / 2  # a yaw error above this is a heading flipped by pi
FAST_SPEED = 5.0  # m/s; the velocity bins are [0, MOVING_SPEED), [MOVING_SPEED, FAST_SPEED), faster
DISTANCE_BINS: tuple[tuple[float, float], ...] = ((0, 20), (20, 30), (30, 40), (40, 50))  # metres, [lo, hi)
POINT_BINS: tuple[tuple[int, int], ...] = ((1, 5), (6, 20), (21, 100), (101, 10**9))  # LiDAR points, inclusive
SIZE_OUTLIER = 2.0  # a predicted axis beyond this multiple (or below its inverse) of the class mean
NO_ORIENTATION = ("traffic_cone",)  # the devkit scores no orientation for these
PERIOD_PI = ("barrier",)  # the devkit's AOE takes these symmetric under a half turn
NO_VELOCITY = ("traffic_cone", "barrier")


def _bin_name(lo, hi, unit: str) -> str:
    return f">{lo - 1} {unit}" if hi >= 10**9 else f"{lo}-{hi} {unit}"


# ---------------------------------------------------------------------------------------
# Boxes as arrays, one sample at a time


@dataclass
class SampleBoxes:
    """The devkit boxes of one sample as arrays (global frame)."""

    xy: np.ndarray  # (N, 2)
    label: np.ndarray  # (N,) index into DETECTION_CLASSES
    yaw: np.ndarray  # (N,)
    velocity: np.ndarray  # (N, 2), NaN where unknown
    size: np.ndarray  # (N, 3) w, l, h
    score: np.ndarray  # (N,); 1 for ground truth
    num_pts: np.ndarray  # (N,); -1 for predictions
    ego_dist: np.ndarray  # (N,) BEV distance from the ego


def _quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw of (N, 4) w, x, y, z quaternions (the heading of the rotated x axis, as the devkit)."""
    w, x, y, z = q.T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def sample_arrays(boxes) -> SampleBoxes:
    """``SampleBoxes`` from a list of the devkit's ``DetectionBox``."""
    n = len(boxes)
    if n == 0:
        z = np.zeros(0)
        return SampleBoxes(np.zeros((0, 2)), np.zeros(0, np.int64), z, np.zeros((0, 2)), np.zeros((0, 3)), z, z, z)
    return SampleBoxes(
        xy=np.array([b.translation[:2] for b in boxes], np.float64),
        label=np.array([DETECTION_CLASSES.index(b.detection_name) for b in boxes], np.int64),
        yaw=_quaternion_yaw(np.array([b.rotation for b in boxes], np.float64)),
        velocity=np.array([b.velocity[:2] for b in boxes], np.float64),
        size=np.array([b.size for b in boxes], np.float64),
        score=np.array([b.detection_score for b in boxes], np.float64),
        num_pts=np.array([b.num_pts for b in boxes], np.int64),
        ego_dist=np.array([b.ego_dist for b in boxes], np.float64),
    )


def greedy_match(gt_xy: np.ndarray, pred_xy: np.ndarray, pred_score: np.ndarray, max_dist: float,
                 allowed: np.ndarray | None = None) -> np.ndarray:
    """(P,) index of the ground-truth box each prediction matched, -1 for none.

    Predictions are taken by descending score; each takes the nearest still unmatched
    ground-truth box within ``max_dist`` (BEV), among those ``allowed[p, g]`` permits (all
    when None). This is the devkit's ``accumulate`` rule; with ``allowed`` = same class it is
    its matching.
    """
    match = np.full(len(pred_xy), -1, np.int64)
    if len(gt_xy) == 0 or len(pred_xy) == 0:
        return match
    dist = np.linalg.norm(pred_xy[:, None, :] - gt_xy[None, :, :], axis=-1)
    if allowed is not None:
        dist = np.where(allowed, dist, np.inf)
    taken = np.zeros(len(gt_xy), bool)
    for p in np.argsort(-pred_score, kind="stable"):
        d = np.where(taken, np.inf, dist[p])
        g = int(np.argmin(d))
        if d[g] < max_dist:
            match[p], taken[g] = g, True
    return match


def yaw_error(a: np.ndarray, b: np.ndarray, period: float = 2 * math.pi) -> np.ndarray:
    """Absolute angle difference in [0, period / 2] (the devkit's ``yaw_diff``)."""
    d = np.abs(np.asarray(a) - np.asarray(b)) % period
    return np.minimum(d, period - d)


# ---------------------------------------------------------------------------------------
# The report


@dataclass
class DiagnosticsReport:
    """What ``diagnose`` measured; see the module docstring for each part."""

    dataroot: str
    version: str
    split: str
    source: str  # where the detections came from (a file, or the checkpoint that was run)
    num_samples: int
    detection: dict  # the devkit's figures (DetectionReport.to_dict())
    gt_count: dict[str, int]  # after the devkit's filters
    pred_count: dict[str, int]
    confusion: dict  # rows, cols, counts (rows x cols), unmatched_predictions
    orientation: dict[str, dict]
    velocity: dict[str, dict]
    recall_by_distance: dict[str, dict]
    recall_by_points: dict[str, dict]
    size: dict[str, dict]

    def to_dict(self) -> dict:
        return json_safe(asdict(self))


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _recall_table(matched: np.ndarray, label: np.ndarray, key: np.ndarray, bins, unit: str, inclusive: bool) -> dict:
    """Per class (and ``all``): per bin, ground-truth count and recall."""
    out = {}
    for name, sel in [("all", np.ones(len(label), bool))] + [(c, label == k) for k, c in enumerate(DETECTION_CLASSES)]:
        row = {}
        for lo, hi in bins:
            in_bin = sel & (key >= lo) & ((key <= hi) if inclusive else (key < hi))
            n = int(in_bin.sum())
            row[_bin_name(lo, hi, unit) if inclusive else f"{lo}-{hi} {unit}"] = {
                "gt": n, "recall": float(matched[in_bin].mean()) if n else float("nan")}
        out[name] = row
    return out


def measure_causes(gt: list[SampleBoxes], pred: list[SampleBoxes]) -> dict:
    """The cause tables (confusion, orientation, velocity, recall, size) over matched samples."""
    k = len(DETECTION_CLASSES)
    confusion = np.zeros((k, k + 1), np.int64)
    unmatched_pred = np.zeros(k, np.int64)
    rows = {"label": [], "matched": [], "dist": [], "pts": []}
    tps = {"label": [], "yaw_gt": [], "yaw_pred": [], "v_gt": [], "v_pred": [], "size_gt": [], "size_pred": []}
    for g, p in zip(gt, pred):
        any_match = greedy_match(g.xy, p.xy, p.score, MATCH_DIST)
        got = np.full(len(g.xy), -1, np.int64)
        got[any_match[any_match >= 0]] = p.label[any_match >= 0]
        for t, q in zip(g.label, got):
            confusion[t, k if q < 0 else q] += 1
        np.add.at(unmatched_pred, p.label[any_match < 0], 1)

        same = greedy_match(g.xy, p.xy, p.score, MATCH_DIST, allowed=p.label[:, None] == g.label[None, :])
        matched = np.zeros(len(g.xy), bool)
        matched[same[same >= 0]] = True
        rows["label"].append(g.label)
        rows["matched"].append(matched)
        rows["dist"].append(g.ego_dist)
        rows["pts"].append(g.num_pts)
        pi, gi = np.flatnonzero(same >= 0), same[same >= 0]
        tps["label"].append(g.label[gi])
        tps["yaw_gt"].append(g.yaw[gi])
        tps["yaw_pred"].append(p.yaw[pi])
        tps["v_gt"].append(g.velocity[gi])
        tps["v_pred"].append(p.velocity[pi])
        tps["size_gt"].append(g.size[gi])
        tps["size_pred"].append(p.size[pi])
    cat = {key: np.concatenate(v) if v else np.zeros(0) for key, v in rows.items()}
    tp = {key: np.concatenate(v) if v else np.zeros(0) for key, v in tps.items()}

    orientation, velocity = {}, {}
    for c_idx, c in enumerate(DETECTION_CLASSES):
        sel = tp["label"] == c_idx
        n = int(sel.sum())
        if c in NO_ORIENTATION:
            orientation[c] = {"tps": n, "note": "no orientation (the devkit scores none)"}
        else:
            period = math.pi if c in PERIOD_PI else 2 * math.pi
            err = yaw_error(tp["yaw_gt"][sel], tp["yaw_pred"][sel], period)
            flips = err > FLIP_ANGLE
            orientation[c] = {
                "tps": n,
                "flip_share": float(flips.mean()) if n and c not in PERIOD_PI else float("nan"),
                "aoe_all": _mean(err),
                "aoe_without_flips": _mean(err[~flips]),
            }
        if c in NO_VELOCITY:
            continue
        v_gt, v_pred = tp["v_gt"][sel].reshape(-1, 2), tp["v_pred"][sel].reshape(-1, 2)
        known = np.isfinite(v_gt).all(axis=1)
        speed = np.linalg.norm(v_gt, axis=1)
        err = np.linalg.norm(v_pred - v_gt, axis=1)
        bins = {}
        for name, lo, hi in ((f"static < {MOVING_SPEED} m/s", 0.0, MOVING_SPEED),
                             (f"{MOVING_SPEED}-{FAST_SPEED} m/s", MOVING_SPEED, FAST_SPEED),
                             (f">= {FAST_SPEED} m/s", FAST_SPEED, math.inf)):
            b = known & (speed >= lo) & (speed < hi)
            bins[name] = {"tps": int(b.sum()), "ave": _mean(err[b]),
                          "mean_true_speed": _mean(speed[b]), "mean_pred_speed": _mean(np.linalg.norm(v_pred[b], axis=1))}
        velocity[c] = bins

    bounds = class_size_bounds()
    size = {}
    for c_idx, c in enumerate(DETECTION_CLASSES):
        sel = tp["label"] == c_idx
        ratio = tp["size_pred"][sel].reshape(-1, 3) / np.maximum(tp["size_gt"][sel].reshape(-1, 3), 1e-6)
        size[c] = {"class_mean_size": bounds.mean[c_idx].tolist(),
                   "tp_size_ratio_median": np.median(ratio, axis=0).tolist() if len(ratio) else None}
    matched_any = cat["matched"].astype(bool)
    return {
        "confusion": {"rows": list(DETECTION_CLASSES), "cols": [*DETECTION_CLASSES, "missed"],
                      "counts": confusion.tolist(),
                      "unmatched_predictions": dict(zip(DETECTION_CLASSES, unmatched_pred.tolist()))},
        "orientation": orientation,
        "velocity": velocity,
        "recall_by_distance": _recall_table(matched_any, cat["label"], cat["dist"], DISTANCE_BINS, "m", False),
        "recall_by_points": _recall_table(matched_any, cat["label"], cat["pts"], POINT_BINS, "pts", True),
        "size": size,
    }


def size_outliers(gt: list[SampleBoxes], pred: list[SampleBoxes]) -> dict[str, dict]:
    """Per class: share of predictions beyond ``SIZE_OUTLIER`` of the class mean on some axis,
    share of ground truth outside the decoding bounds, and the ground truth's mean size."""
    bounds = class_size_bounds()
    out = {}
    p_label = np.concatenate([p.label for p in pred]) if pred else np.zeros(0, np.int64)
    p_size = np.concatenate([p.size for p in pred]) if pred else np.zeros((0, 3))
    g_label = np.concatenate([g.label for g in gt]) if gt else np.zeros(0, np.int64)
    g_size = np.concatenate([g.size for g in gt]) if gt else np.zeros((0, 3))
    for k, c in enumerate(DETECTION_CLASSES):
        ps, gs = p_size[p_label == k], g_size[g_label == k]
        rel = ps / bounds.mean[k]
        outside = ((gs < bounds.low[k] - 1e-9) | (gs > bounds.high[k] + 1e-9)).any(axis=1)
        out[c] = {
            "pred_outlier_share": float(((rel > SIZE_OUTLIER) | (rel < 1 / SIZE_OUTLIER)).any(axis=1).mean())
            if len(ps) else float("nan"),
            "gt_outside_decode_bounds_share": float(outside.mean()) if len(gs) else float("nan"),
            "gt_mean_size": gs.mean(axis=0).tolist() if len(gs) else None,
        }
    return out


# ---------------------------------------------------------------------------------------
# Reading a result file back into ego-frame boxes


def read_results(nusc, path: str | os.PathLike, sample_tokens: list[str]) -> tuple[dict[str, Boxes], dict[str, list[str]]]:
    """Ego-frame ``Boxes`` and attribute names per sample from a devkit result JSON.

    Only ``sample_tokens`` are read (each must be in the file); the inverse of
    ``ehope.metrics.detection.boxes_to_results``, so ``evaluate_detections`` scores the file's
    boxes as they are. Raises ``DataError`` naming the file for a missing or malformed file.
    """
    import json

    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    from ehope.metrics.detection import ego_pose_of_sample

    path = Path(path)
    if not path.is_file():
        raise DataError(f"--detections: {path} not found")
    try:
        results = json.loads(path.read_text())["results"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DataError(f"--detections: {path} is not a devkit result JSON with a 'results' object ({err})") from None
    missing = [t for t in sample_tokens if t not in results]
    if missing:
        raise DataError(f"--detections: {path} has no entry for {len(missing)} of {len(sample_tokens)} samples, "
                        f"e.g. {missing[0]!r}: it was written for another dataset or split")
    detections, attributes = {}, {}
    for token in sample_tokens:
        entries = sorted(results[token], key=lambda e: -float(e["detection_score"]))[:MAX_BOXES_PER_SAMPLE]
        pose = ego_pose_of_sample(nusc, token)
        rot_inv, trans = Quaternion(pose["rotation"]).inverse, np.asarray(pose["translation"], float)
        rows = []
        try:
            for e in entries:
                vel = np.array([*e.get("velocity", [0.0, 0.0])[:2], 0.0], float)
                box = Box(e["translation"], e["size"], Quaternion(e["rotation"]), velocity=vel)
                box.translate(-trans)
                box.rotate(rot_inv)
                rows.append((box.center, box.wlh, box.orientation.yaw_pitch_roll[0], box.velocity[:2],
                             DETECTION_CLASSES.index(e["detection_name"]), float(e["detection_score"]),
                             e.get("attribute_name", "")))
        except (KeyError, ValueError, TypeError) as err:
            raise DataError(f"--detections: {path}, sample {token}: malformed entry ({err})") from None
        if rows:
            c, s, y, v, lab, sc, at = zip(*rows)
            detections[token] = Boxes(np.array(c), np.array(s), np.array(y), np.array(lab),
                                      np.nan_to_num(np.array(v)), np.array(sc))
            attributes[token] = list(at)
        else:
            detections[token], attributes[token] = Boxes.empty(), []
    return detections, attributes


# ---------------------------------------------------------------------------------------
# The whole diagnosis


def diagnose(nusc, dataroot: str | os.PathLike, version: str, split: str, detections: dict[str, Boxes],
             sample_tokens: list[str], out_dir: str | os.PathLike, source: str,
             attributes: dict[str, list[str]] | None = None) -> DiagnosticsReport:
    """Score ``detections`` (ego frame) on ``sample_tokens`` of ``split`` and measure the causes.

    Writes ``out_dir/detection/`` (the devkit's files, via ``evaluate_detections``),
    ``out_dir/diagnostics.json`` and ``out_dir/diagnostics.md``. ``out_dir`` must have been
    checked for overwriting by the caller (this writes into it).
    """
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.loaders import (
        add_center_dist,
        filter_eval_boxes,
        load_gt_of_sample_tokens,
        load_prediction_of_sample_tokens,
    )
    from nuscenes.eval.detection.data_classes import DetectionBox

    out_dir = Path(out_dir)
    report: DetectionReport = evaluate_detections(dataroot, version, split, detections, out_dir / "detection",
                                                  nusc=nusc, attributes=attributes, force=True,
                                                  sample_tokens=sample_tokens)
    # The same boxes the devkit scored: its loaders and filters on the file it was given.
    cfg = config_factory("detection_cvpr_2019")
    gt_boxes = load_gt_of_sample_tokens(nusc, sample_tokens, DetectionBox)
    pred_boxes, _ = load_prediction_of_sample_tokens(report.result_path, cfg.max_boxes_per_sample, DetectionBox,
                                                     sample_tokens=sample_tokens)
    gt_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, gt_boxes), cfg.class_range)
    if any(len(b) for b in pred_boxes.boxes.values()):  # the devkit's filter cannot take an empty set
        pred_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, pred_boxes), cfg.class_range)
    gt = [sample_arrays(gt_boxes[t]) for t in sample_tokens]
    pred = [sample_arrays(pred_boxes[t]) for t in sample_tokens]

    causes = measure_causes(gt, pred)
    outliers = size_outliers(gt, pred)
    for c in DETECTION_CLASSES:
        causes["size"][c] = {"devkit_ase": report.per_class_tp[c]["scale_err"], **outliers[c], **causes["size"][c]}
    for c in DETECTION_CLASSES:
        if "aoe_all" in causes["orientation"][c]:
            causes["orientation"][c]["devkit_aoe"] = report.per_class_tp[c]["orient_err"]
        if c in causes["velocity"]:
            causes["velocity"][c]["devkit_ave"] = report.per_class_tp[c]["vel_err"]
    def count(boxes: list[SampleBoxes]) -> dict[str, int]:
        return {c: int(sum((b.label == k).sum() for b in boxes)) for k, c in enumerate(DETECTION_CLASSES)}

    result = DiagnosticsReport(
        dataroot=str(dataroot), version=version, split=split, source=source, num_samples=len(sample_tokens),
        detection=report.to_dict(), gt_count=count(gt), pred_count=count(pred), **causes,
    )
    atomic_write_json(out_dir / "diagnostics.json", result.to_dict(), indent=1)
    atomic_write_text(out_dir / "diagnostics.md", format_markdown(result))
    return result


# ---------------------------------------------------------------------------------------
# Markdown


def _f(v, digits: int = 2, scale: float = 1.0) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{digits}f}"


def _pct(v, digits: int = 1) -> str:
    text = _f(v, digits, 100)
    return text if text == "–" else text + " %"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def format_markdown(r: DiagnosticsReport) -> str:
    """The report as markdown tables (classes without ground truth or predictions left out)."""
    d = r.detection
    present = [c for c in DETECTION_CLASSES if r.gt_count[c] or r.pred_count[c]]
    lines = [f"# Detection diagnostics: {r.split} of {r.dataroot} ({r.version})", "",
             f"{r.num_samples} samples; detections: {r.source}.", "",
             (f"mAP {_f(d['map'], 3)}, NDS {_f(d['nds'], 3)}, LT-mAP {_f(d['lt_map'], 3)} (devkit, "
              f"detection_cvpr_2019; {d['num_gt_boxes']} ground-truth boxes, {d['num_pred_boxes']} predictions "
              "after its filters)"), "",
             "## Per class (devkit)", ""]
    tp = d["per_class_tp"]
    lines += _table(["class", "GT", "pred", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"],
                    [[c, str(r.gt_count[c]), str(r.pred_count[c]), _f(d["per_class_ap"][c], 1, 100)]
                     + [_f(tp[c][k]) for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")]
                     for c in present])
    conf = r.confusion
    lines += ["", f"## Confusion (ground truth → nearest prediction of any class within {MATCH_DIST} m, by score)", ""]
    short = {c: c.replace("construction_vehicle", "constr.").replace("traffic_cone", "cone") for c in DETECTION_CLASSES}
    cols = [j for j, c in enumerate(conf["cols"]) if c == "missed" or c in present]
    lines += _table(["true \\ pred"] + [short.get(conf["cols"][j], conf["cols"][j]) for j in cols],
                    [[short[c]] + [str(conf["counts"][i][j]) for j in cols]
                     for i, c in enumerate(conf["rows"]) if r.gt_count[c]])
    lines += ["", "Unmatched predictions (no ground truth of any class within "
              f"{MATCH_DIST} m): " + ", ".join(f"{short[c]} {n}" for c, n in conf["unmatched_predictions"].items() if n)]
    lines += ["", f"## Orientation (same-class matches within {MATCH_DIST} m)", ""]
    lines += _table(["class", "TPs", "flipped > 90°", "mean yaw err", "without flips", "devkit AOE"],
                    [[c, str(o["tps"]), _pct(o.get("flip_share")),
                      _f(o.get("aoe_all")), _f(o.get("aoe_without_flips")), _f(o.get("devkit_aoe"))]
                     for c, o in r.orientation.items() if c in present and o["tps"]])
    lines += ["", "## Velocity error by true speed (m/s; same-class matches)", ""]
    bin_names = list(next(iter(r.velocity.values())).keys())[:3] if r.velocity else []
    lines += _table(["class"] + [f"{b}: TPs / AVE / pred speed" for b in bin_names] + ["devkit AVE"],
                    [[c] + [f"{v[b]['tps']} / {_f(v[b]['ave'])} / {_f(v[b]['mean_pred_speed'])}" for b in bin_names]
                     + [_f(v.get("devkit_ave"))] for c, v in r.velocity.items() if c in present])
    for title, table in (("distance from the ego", r.recall_by_distance), ("LiDAR points in the box", r.recall_by_points)):
        bins = list(table["all"].keys())
        lines += ["", f"## Recall by {title} (same-class match within {MATCH_DIST} m, any score): % (GT boxes)", ""]
        lines += _table(["class"] + bins, [[c] + [f"{_f(table[c][b]['recall'], 0, 100)} ({table[c][b]['gt']})"
                                                  for b in bins] for c in ["all", *present] if c == "all" or r.gt_count[c]])
    lines += ["", "## Size (w, l, h; class means of ehope.model.class_stats)", ""]
    lines += _table(["class", "devkit ASE", f"pred axis > {SIZE_OUTLIER:g}x or < 1/{SIZE_OUTLIER:g}x mean",
                     "GT outside decode bounds", "GT mean size", "class mean", "TP pred/true (median)"],
                    [[c, _f(s["devkit_ase"]), _pct(s["pred_outlier_share"]), _pct(s["gt_outside_decode_bounds_share"], 2),
                      " × ".join(_f(v) for v in s["gt_mean_size"]) if s["gt_mean_size"] else "–",
                      " × ".join(_f(v) for v in s["class_mean_size"]),
                      " × ".join(_f(v) for v in s["tp_size_ratio_median"]) if s["tp_size_ratio_median"] else "–"]
                     for c, s in r.size.items() if c in present])
    return "\n".join(lines) + "\n"
