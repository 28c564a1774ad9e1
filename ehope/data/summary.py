"""What is in a dataroot: ``summarize_dataset`` (the library behind ``ehope summary``).

Per scene family (from the simulator's side table; real nuScenes has none, so everything is
one group "all"): scenes, frames, LiDAR points per frame, annotated objects per detection
class, and occlusion events (docs/conventions.md §7: an object seen before and after ≥ 5.0 s
with 0 LiDAR points, counted from the side table's occlusion intervals of annotated
objects; the class-range condition of §7 is applied by the Occ-Track metric, not here).
Hidden signs (not annotated, so not in the detection metrics) are counted beside them as
"(+N sign)".

Point counts are the finite records in each key frame's ``.pcd.bin`` (the loader's count); a
file larger than ``MAX_POINTS_PER_FRAME`` records is refused by its size before it is read.
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ehope.data.loader import LIDAR_CHANNEL, open_nuscenes, split_scene_names
from ehope.data.points import load_pcd_bin
from ehope.data.side_table import FILENAME, load_side_table
from ehope.errors import DataError
from ehope.io import atomic_write_json, atomic_write_text, check_writable
from ehope.structures import DETECTION_CLASSES

OCCLUSION_MIN_S = 5.0  # docs/conventions.md §7
ALL = "all"


@dataclass
class GroupSummary:
    """One row of the summary table (a scene family, or every scene)."""

    name: str
    scenes: int
    frames: int
    points_mean: float
    points_min: int
    points_max: int
    objects: dict[str, int]  # annotated boxes (object × frame) per detection class
    instances: dict[str, int]  # distinct objects per detection class
    occlusion_events: int | None  # None when there is no side table
    sign_occlusion_events: int | None = None  # the same for unannotated structures (signs)
    rule_frames: int | None = None  # frames with a traffic rule active for the ego (side table)

    @property
    def total_objects(self) -> int:
        return int(sum(self.objects.values()))


@dataclass
class DatasetSummary:
    dataroot: str
    version: str
    split: str | None
    groups: list[GroupSummary]  # families in first-seen order, then "all"
    side_table: bool
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_markdown(self) -> str:
        head = f"# Data set summary\n\n`{self.dataroot}` · version `{self.version}` · split `{self.split or 'all scenes'}`\n\n"
        cols = ["family", "scenes", "frames", "points/frame (mean, min–max)", "objects", "occlusion events",
                "frames with rules"]
        rows = []
        for g in self.groups:
            occ = "n/a" if g.occlusion_events is None else str(g.occlusion_events)
            if g.sign_occlusion_events:
                occ += f" (+{g.sign_occlusion_events} sign)"
            rules = "n/a" if g.rule_frames is None else str(g.rule_frames)
            pts = f"{g.points_mean:,.0f} ({g.points_min:,}–{g.points_max:,})" if g.frames else "–"
            name = f"**{g.name}**" if g.name == ALL else g.name
            rows.append([name, str(g.scenes), str(g.frames), pts, f"{g.total_objects:,}", occ, rules])
        text = head + markdown_table(cols, rows)
        cls_cols = ["family"] + [c for c in DETECTION_CLASSES]
        cls_rows = [[g.name] + [f"{g.objects[c]:,} ({g.instances[c]})" for c in DETECTION_CLASSES] for g in self.groups]
        text += "\n\nObjects per class: annotated boxes (distinct objects)\n\n" + markdown_table(cls_cols, cls_rows)
        if self.notes:
            text += "\n\n" + "\n".join(f"- {n}" for n in self.notes)
        return text + "\n"


def markdown_table(cols: list[str], rows: list[list[str]]) -> str:
    """A left-aligned markdown table (the summary and realism reports print theirs this way)."""
    widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c) for i, c in enumerate(cols)]
    fmt = lambda cells: "| " + " | ".join(x.ljust(w) for x, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([fmt(cols), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *(fmt(r) for r in rows)])


def _side_info(dataroot: Path, scenes: list[str]):
    """(family, occlusion events, frames with active rules) per scene name, or None without a side table."""

    if not (dataroot / FILENAME).is_file():
        return None
    table = load_side_table(dataroot)  # present but broken: DataError, not a silent "n/a"
    by_name = {sc.scene_name: sc for sc in table.scenes}
    families = {name: by_name[name].family if name in by_name else "unknown" for name in scenes}
    events = {name: [0, 0] for name in scenes}  # [annotated objects, unannotated structures (signs)]
    for ev in table.events(OCCLUSION_MIN_S, annotated_only=False):
        if ev.scene_name in events:
            events[ev.scene_name][0 if ev.annotated else 1] += 1
    rule_frames = {name: sum(1 for r in by_name[name].rules if r) if name in by_name else 0 for name in scenes}
    return families, events, rule_frames, int(table.generator.get("world", 1))


def summarize_dataset(dataroot: str | os.PathLike, version: str = "v1.0-ehope", split: str | None = None,
                      nusc=None) -> DatasetSummary:
    """Count frames, points, objects and occlusion events per scene family."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    root = Path(dataroot)
    nusc = nusc if nusc is not None else open_nuscenes(root, version)
    scenes = split_scene_names(nusc, split)
    side = _side_info(root, scenes)
    notes = []
    if side is None:
        notes.append("no simulator side table: scene families and occlusion events are not available (n/a)")
    else:  # the simulator writes its manifest into the side table; one without a world version is v1
        notes.append(f"embedded world v{side[3]}" + (" (made before the world-v2 labels and layout fixes)"
                                                     if side[3] < 2 else ""))
    family_of = side[0] if side else {name: ALL for name in scenes}

    # Per scene: point counts per frame, boxes and instances per class.
    per_scene = {}
    dropped = 0
    for name in scenes:
        scene = nusc.get("scene", nusc.field2token("scene", "name", name)[0])
        points, objects, instances = [], dict.fromkeys(DETECTION_CLASSES, 0), {c: set() for c in DETECTION_CLASSES}
        token, walked = scene["first_sample_token"], 0
        while token:
            walked += 1
            if walked > len(nusc.sample):  # only an unchecked ``nusc`` can get here (check_tables)
                raise DataError(f"scene {name}: its sample chain does not end (a 'next' cycle in sample.json)")
            sample = nusc.get("sample", token)
            sd = nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
            path = root / sd["filename"]
            if path.is_file():
                # Read, not sized: a truncated file is an error naming it, and records with
                # NaN/inf (which the loader drops) are not counted as points.
                pf = load_pcd_bin(path)
                points.append(len(pf.points))
                dropped += pf.num_dropped
            else:
                points.append(0)
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                cls = category_to_detection_name(ann["category_name"])
                if cls is not None:
                    objects[cls] += 1
                    instances[cls].add(ann["instance_token"])
            token = sample["next"]
        per_scene[name] = (points, objects, instances)
    missing = sum(1 for p, _, _ in per_scene.values() for n in p if n == 0)
    if missing:
        notes.append(f"{missing} frame(s) have an empty or missing LiDAR file")
    if dropped:
        notes.append(f"{dropped} LiDAR record(s) hold NaN/inf and are not counted (the loader drops them)")

    order = list(dict.fromkeys(family_of[name] for name in scenes))
    groups = [_group(fam, [n for n in scenes if family_of[n] == fam], per_scene, side) for fam in order if fam != ALL]
    groups.append(_group(ALL, scenes, per_scene, side))
    return DatasetSummary(str(root), version, split, groups, side is not None, notes)


def _group(name: str, scenes: list[str], per_scene: dict, side) -> GroupSummary:
    points = np.array([n for s in scenes for n in per_scene[s][0]], dtype=np.int64)
    objects = {c: int(sum(per_scene[s][1][c] for s in scenes)) for c in DETECTION_CLASSES}
    instances = {c: len(set().union(*(per_scene[s][2][c] for s in scenes))) if scenes else 0 for c in DETECTION_CLASSES}
    events = None if side is None else int(sum(side[1][s][0] for s in scenes))
    signs = None if side is None else int(sum(side[1][s][1] for s in scenes))
    rules = None if side is None else int(sum(side[2][s] for s in scenes))
    return GroupSummary(
        name=name, scenes=len(scenes), frames=len(points),
        points_mean=float(points.mean()) if len(points) else 0.0,
        points_min=int(points.min()) if len(points) else 0, points_max=int(points.max()) if len(points) else 0,
        objects=objects, instances=instances, occlusion_events=events, sign_occlusion_events=signs, rule_frames=rules,
    )


def write_summary(summary: DatasetSummary, out_dir: str | os.PathLike, force: bool = False) -> tuple[Path, Path]:
    """``summary.md`` and ``summary.json`` in ``out_dir`` (atomic; no overwrite without force)."""
    out_dir = Path(out_dir)
    md, js = out_dir / "summary.md", out_dir / "summary.json"
    for p in (md, js):
        check_writable(p, force, kind="file")
    atomic_write_text(md, summary.to_markdown())
    atomic_write_json(js, summary.to_dict(), indent=2)
    return md, js


