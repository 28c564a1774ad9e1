"""Typed frames from any nuScenes-schema dataroot, read through nuscenes-devkit.

One path for every dataset (docs/conventions.md §2): real nuScenes (v1.0-mini / v1.0-trainval) and
the embedded synthetic world are both opened with the devkit's ``NuScenes`` class, so a
loader bug shows up on both. What this module adds on top of the devkit:

- errors that name the broken thing (dataroot, version folder, table, LiDAR file) instead
  of the devkit's bare ``AssertionError`` / ``JSONDecodeError``;
- splits: the devkit's predefined ones for real nuScenes, ``splits.json`` for ours;
- ``Frame`` records in the ego frame at the key frame: points (optionally several sweeps
  stacked, column 5 = time lag in seconds) and ground-truth ``Boxes`` with velocities,
  point counts, instance tokens and a stable integer track id per instance.

Boxes are converted with the devkit's own ``Box`` / pyquaternion utilities (the tests hold
them against ``ehope.geometry``), so our ego-frame convention is exactly the devkit's.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ehope.data.points import MAX_POINTS_PER_FRAME, load_pcd_bin
from ehope.data.tables import check_tables
from ehope.errors import DataError
from ehope.geometry import invert_transform, make_transform, transform_points
from ehope.paths import inside
from ehope.structures import CLASS_INDEX, Boxes, Frame

LIDAR_CHANNEL = "LIDAR_TOP"
# Records nearer than this to the sensor are not scene points: the no-return records real
# sweeps hold at the origin and returns from the ego's own body. The loader drops them for
# every dataset alike (real or simulated).
NEAR_RECORD_RANGE = 1.0  # metres, 3-D, in the sensor frame
# The 13 tables the devkit loads; each must exist as <dataroot>/<version>/<name>.json.
TABLE_NAMES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)


def open_nuscenes(dataroot: str | os.PathLike, version: str = "v1.0-ehope", verbose: bool = False):
    """The devkit's ``NuScenes`` for ``dataroot``/``version``, with errors that name the fault.

    Raises ``DataError`` for a missing dataroot, version folder or table, a table that is
    not valid JSON, a missing map file, tables whose tokens do not resolve, or records that
    lack what this package reads (``ehope.data.tables.check_tables``).
    """
    from nuscenes import NuScenes

    root = Path(dataroot)
    if not root.is_dir():
        raise DataError(f"dataroot not found: {root}")
    table_root = root / version
    if not table_root.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").is_file())
        hint = f"; versions found there: {', '.join(found)}" if found else "; no version folder with scene.json found there"
        raise DataError(f"dataset version folder not found: {table_root}{hint}")
    missing = [name for name in TABLE_NAMES if not (table_root / f"{name}.json").is_file()]
    if missing:
        raise DataError(f"nuScenes table(s) missing in {table_root}: {', '.join(m + '.json' for m in missing)}")
    # The devkit prints even with verbose=False in a few places; keep our output clean.
    sink = io.StringIO()
    try:
        with contextlib.redirect_stdout(sink) if not verbose else contextlib.nullcontext():
            nusc = NuScenes(version=version, dataroot=str(root), verbose=verbose)
    except json.JSONDecodeError:
        raise DataError(_find_broken_table(table_root)) from None
    except AssertionError as err:  # the devkit asserts on e.g. a missing map mask file
        raise DataError(f"nuScenes dataroot {root} rejected by the devkit: {err}") from None
    except KeyError as err:
        raise DataError(_find_malformed_table(table_root)
                        or f"nuScenes tables in {table_root} are inconsistent: token {err} is referenced but missing") from None
    except (TypeError, AttributeError, IndexError) as err:
        raise DataError(_find_malformed_table(table_root)
                        or f"nuScenes tables in {table_root} have an unexpected layout: {type(err).__name__}: {err}") from None
    except Exception as err:  # the devkit raises bare Exception for e.g. a map table without log_tokens
        raise DataError(_find_malformed_table(table_root) or f"nuscenes-devkit could not open {table_root}: {err}") from None
    check_tables(nusc, table_root)  # what the devkit lets through: non-list tables, missing fields, dangling tokens
    return nusc


def _find_broken_table(table_root: Path) -> str:
    """Parse each table alone to name the one the devkit choked on (error path only)."""
    for name in TABLE_NAMES:
        path = table_root / f"{name}.json"
        try:
            with open(path, encoding="utf-8") as fh:
                json.load(fh)
        except json.JSONDecodeError as err:
            return f"nuScenes table {path} is not valid JSON (line {err.lineno}, column {err.colno}): {err.msg}"
    return f"a nuScenes table in {table_root} is not valid JSON"


def _find_malformed_table(table_root: Path) -> str | None:
    """What ``check_tables`` says of the raw tables (error path only: a ``{}`` table or a
    dangling token makes the devkit fail on whatever refers to it, naming the wrong thing)."""
    import types

    tables = {}
    for name in TABLE_NAMES:
        try:
            with open(table_root / f"{name}.json", encoding="utf-8") as fh:
                tables[name] = json.load(fh)
        except (OSError, ValueError):
            return None  # reported by the caller's own message
    try:
        check_tables(types.SimpleNamespace(dataroot=str(table_root.parent), **tables), table_root)
    except DataError as err:
        return str(err)
    return None


def split_scene_names(nusc, split: str | None) -> list[str]:
    """Scene names of ``split`` in the database's scene-table order.

    ``None`` means every scene. Predefined names (``mini_train``, ``val``, …) use the
    devkit's hard-coded lists; any other name is looked up in ``splits.json`` in the version
    folder (where the devkit's DetectionEval looks), falling back to the dataroot.
    """
    from nuscenes.utils.splits import create_splits_scenes, is_predefined_split

    in_db = [s["name"] for s in nusc.scene]
    if split is None:
        return in_db
    if is_predefined_split(split):
        wanted = set(create_splits_scenes()[split])
        names = [n for n in in_db if n in wanted]
        if not names:
            raise DataError(
                f"split {split!r} has no scenes in {nusc.version} at {nusc.dataroot} "
                "(for v1.0-mini use mini_train / mini_val)"
            )
        return names
    splits = read_custom_splits(nusc.dataroot, nusc.version)
    if split not in splits:
        raise DataError(f"split {split!r} not found in splits.json; available: {', '.join(sorted(splits)) or 'none'}")
    wanted = splits[split]
    unknown = sorted(set(wanted) - set(in_db))
    if unknown:
        raise DataError(f"split {split!r} names {len(unknown)} scene(s) not in the scene table, e.g. {unknown[0]!r}")
    wanted = set(wanted)
    return [n for n in in_db if n in wanted]


def read_custom_splits(dataroot: str | os.PathLike, version: str) -> dict[str, list[str]]:
    """``splits.json`` as {split: [scene names]}; DataError when absent or malformed."""
    candidates = [Path(dataroot) / version / "splits.json", Path(dataroot) / "splits.json"]
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        raise DataError(f"custom split requested but no splits.json in {candidates[0].parent} or {candidates[1].parent}")
    try:
        with open(path, encoding="utf-8") as fh:
            splits = json.load(fh)
    except json.JSONDecodeError as err:
        raise DataError(f"{path} is not valid JSON (line {err.lineno}, column {err.colno}): {err.msg}") from None
    if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
        raise DataError(f"{path} must map split names to lists of scene names")
    return splits


@dataclass(frozen=True)
class FrameRef:
    """Where a frame sits, without loading anything."""

    sample_token: str
    scene_token: str
    scene_name: str
    frame_index: int  # position in its scene
    timestamp: int  # microseconds


class NuScenesFrames(Sequence):
    """The LiDAR key frames of a split as ``Frame`` records, in scene order.

    ``frames[i]`` reads the point cloud(s) and annotations of the i-th key frame:
    points in the ego frame at the key frame (x, y, z, intensity, time lag s), and, when
    ``with_annotations``, ground-truth ``Boxes`` in the ego frame for the annotations that
    map to one of the 10 detection classes. ``sweeps > 1`` stacks that many LiDAR sweeps
    (the key one and its predecessors), each moved into the current ego frame through the
    global poses; on real nuScenes those come from ``sweeps/LIDAR_TOP``.

    ``Frame.meta`` notes: ``num_raw_points``, ``nonfinite_dropped`` (NaN/inf records
    removed), ``near_dropped`` (records within ``NEAR_RECORD_RANGE`` of the sensor removed:
    no-returns, the ego's body), ``empty`` (no points left), ``sweeps_used``, and per box
    ``velocity_valid`` (the devkit could estimate it; unknown velocities are 0),
    ``attributes`` (attribute names, "" when none) and ``categories`` (full category names).
    """

    def __init__(self, dataroot: str | os.PathLike, version: str = "v1.0-ehope", split: str | None = None,
                 sweeps: int = 1, with_annotations: bool = True, nusc=None):
        if int(sweeps) != sweeps or sweeps < 1:
            raise DataError(f"sweeps must be a positive integer, got {sweeps!r}")
        self.dataroot = Path(dataroot)
        self.version = version
        self.split = split
        self.sweeps = int(sweeps)
        self.with_annotations = with_annotations
        self.nusc = nusc if nusc is not None else open_nuscenes(dataroot, version)
        self._scenes = split_scene_names(self.nusc, split)
        self._refs: list[FrameRef] = []
        self._scene_frames: dict[str, list[int]] = {}
        for name in self._scenes:
            scene = self.nusc.get("scene", self.nusc.field2token("scene", "name", name)[0])
            indices, token, k = [], scene["first_sample_token"], 0
            while token:
                if k > len(self.nusc.sample):  # only an unchecked ``nusc`` can get here (check_tables)
                    raise DataError(f"scene {name}: its sample chain does not end (a 'next' cycle in sample.json)")
                sample = self.nusc.get("sample", token)
                indices.append(len(self._refs))
                self._refs.append(FrameRef(token, scene["token"], name, k, int(sample["timestamp"])))
                token, k = sample["next"], k + 1
            self._scene_frames[name] = indices
        self._index = {ref.sample_token: i for i, ref in enumerate(self._refs)}
        # Stable integer id per instance: its row in the instance table.
        self._track_ids = {inst["token"]: i for i, inst in enumerate(self.nusc.instance)}
        self._attribute_names = {a["token"]: a["name"] for a in self.nusc.attribute}

    # --- Sequence ---------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._refs)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        return self.load(self._refs[i])

    # --- lookups ----------------------------------------------------------------------
    def scene_names(self) -> list[str]:
        return list(self._scenes)

    def frames_of_scene(self, name: str) -> list[int]:
        if name not in self._scene_frames:
            raise DataError(f"scene {name!r} not in this split; scenes: {', '.join(self._scenes[:10])}"
                            + (" …" if len(self._scenes) > 10 else ""))
        return list(self._scene_frames[name])

    def sample_tokens(self) -> list[str]:
        return [ref.sample_token for ref in self._refs]

    def index_of(self, sample_token: str) -> int:
        if sample_token not in self._index:
            raise DataError(f"sample token {sample_token!r} not in this split of {self.dataroot}")
        return self._index[sample_token]

    def ref(self, i: int) -> FrameRef:
        return self._refs[i]

    def lidar_path(self, i: int) -> Path:
        """The key sweep's ``.pcd.bin`` path of frame ``i``."""
        sd = self.nusc.get("sample_data", self.nusc.get("sample", self._refs[i].sample_token)["data"][LIDAR_CHANNEL])
        return inside(self.dataroot, sd["filename"], f"sample_data {sd['token']} field 'filename'")

    # --- loading ----------------------------------------------------------------------
    def _poses(self, sd: dict) -> tuple[np.ndarray, np.ndarray]:
        cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return (make_transform(cs["translation"], quaternion=cs["rotation"]),
                make_transform(pose["translation"], quaternion=pose["rotation"]))

    def load(self, ref: FrameRef) -> Frame:
        sample = self.nusc.get("sample", ref.sample_token)
        if LIDAR_CHANNEL not in sample["data"]:
            raise DataError(f"sample {ref.sample_token} has no {LIDAR_CHANNEL} data")
        sd = self.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
        lidar_to_ego, ego_to_global = self._poses(sd)
        global_to_ego = invert_transform(ego_to_global)
        ref_time = int(sd["timestamp"])

        chunks, num_raw, dropped, near, used = [], 0, 0, 0, 0
        current = sd
        while current is not None and used < self.sweeps:
            pf = load_pcd_bin(inside(self.dataroot, current["filename"],
                                     f"sample_data {current['token']} field 'filename'"))
            num_raw, dropped = num_raw + pf.num_raw, dropped + pf.num_dropped
            xyz = pf.points[:, :3].astype(np.float64)
            far = np.einsum("pi,pi->p", xyz, xyz) >= NEAR_RECORD_RANGE ** 2
            near += int(len(far) - far.sum())
            kept = pf.points[far]
            if used == 0:
                to_ego = lidar_to_ego
            else:  # an older sweep: its sensor → its ego → global → the key frame's ego
                s_lidar_to_ego, s_ego_to_global = self._poses(current)
                to_ego = global_to_ego @ s_ego_to_global @ s_lidar_to_ego
            pts = np.empty((len(kept), 5), dtype=np.float32)
            pts[:, :3] = transform_points(to_ego, xyz[far])
            pts[:, 3] = kept[:, 3]
            pts[:, 4] = 1e-6 * (ref_time - int(current["timestamp"]))
            chunks.append(pts)
            used += 1
            current = self.nusc.get("sample_data", current["prev"]) if current["prev"] else None
        points = np.concatenate(chunks) if chunks else np.zeros((0, 5), np.float32)
        if len(points) > MAX_POINTS_PER_FRAME:
            raise DataError(f"sample {ref.sample_token}: {used} sweep(s) stack to {len(points):,} points, more than "
                            f"the {MAX_POINTS_PER_FRAME:,} a frame may hold (use fewer --sweeps)")

        meta = {"num_raw_points": num_raw, "nonfinite_dropped": dropped, "near_dropped": near,
                "empty": len(points) == 0,
                "sweeps_used": used}
        boxes = None
        if self.with_annotations:
            boxes, box_meta = self._boxes(sample, ego_to_global)
            meta.update(box_meta)
        return Frame(
            points=points, timestamp=ref_time, ego_to_global=ego_to_global, lidar_to_ego=lidar_to_ego,
            sample_token=ref.sample_token, scene_token=ref.scene_token, scene_name=ref.scene_name,
            frame_index=ref.frame_index, boxes=boxes, meta=meta,
        )

    def _boxes(self, sample: dict, ego_to_global: np.ndarray) -> tuple[Boxes, dict]:
        """Ground truth of a sample in its LiDAR key frame's ego frame, via the devkit's Box."""
        from nuscenes.eval.common.utils import quaternion_yaw
        from nuscenes.eval.detection.utils import category_to_detection_name
        from pyquaternion import Quaternion

        sd = self.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        to_ego_t, to_ego_q = -np.asarray(pose["translation"], float), Quaternion(pose["rotation"]).inverse
        rows, tokens, vel_valid, attrs, cats = [], [], [], [], []
        for ann_token in sample["anns"]:
            ann = self.nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:  # animals, debris, bicycle racks, …: not a detection class
                continue
            box = self.nusc.get_box(ann_token)
            velocity = self.nusc.box_velocity(ann_token)
            known = bool(np.isfinite(velocity[:2]).all())
            box.velocity = velocity if known else np.zeros(3)
            box.translate(to_ego_t)
            box.rotate(to_ego_q)  # rotates the velocity as well
            rows.append((*box.center, *box.wlh, quaternion_yaw(box.orientation), CLASS_INDEX[name],
                         box.velocity[0], box.velocity[1], ann["num_lidar_pts"],
                         self._track_ids.get(ann["instance_token"], -1)))
            tokens.append(ann["instance_token"])
            vel_valid.append(known)
            attrs.append(self._attribute_names[ann["attribute_tokens"][0]] if ann["attribute_tokens"] else "")
            cats.append(ann["category_name"])
        if not rows:
            boxes = Boxes.empty()
            boxes.instance_token = []
        else:
            a = np.asarray(rows, dtype=np.float64)
            boxes = Boxes(center=a[:, 0:3], size=a[:, 3:6], yaw=a[:, 6], label=a[:, 7].astype(np.int64),
                          velocity=a[:, 8:10], score=np.ones(len(a)), track_id=a[:, 11].astype(np.int64),
                          num_points=a[:, 10].astype(np.int64), instance_token=tokens)
        return boxes, {"velocity_valid": np.asarray(vel_valid, bool), "attributes": attrs, "categories": cats}
