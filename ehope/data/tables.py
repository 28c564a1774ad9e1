"""Structural checks of a nuScenes-schema database, after the devkit has opened it.

The devkit checks little: a table that is ``{}`` instead of a list loads as an empty
table, and a record without ``name`` or a ``next`` token that resolves to nothing only
fails later, as a bare ``KeyError`` deep inside whatever reads it. ``check_tables`` walks
the records this package reads once, in O(records), and raises ``DataError`` naming the
table file, the record and the field.

Checked: every table is a list of JSON objects; the fields that ``ehope.data`` and the
summaries read exist (and poses have 3 translation and 4 rotation numbers); the tokens
that chain samples and sweeps (``first_sample_token``, ``next`` / ``prev``, a sweep's sensor
calibration and ego pose) resolve. (A sample's ``data`` and ``anns`` are built by the devkit
from the sweep and annotation tables, so they always resolve.)
"""
from __future__ import annotations

import math
from pathlib import Path

from ehope.errors import DataError

# table -> fields read by this package
REQUIRED_FIELDS = {
    "scene": ("token", "name", "first_sample_token"),
    "sample": ("token", "timestamp", "scene_token", "next", "prev"),
    "sample_data": ("token", "filename", "timestamp", "prev", "next", "calibrated_sensor_token", "ego_pose_token"),
    "sample_annotation": ("token", "instance_token", "translation", "size", "rotation", "num_lidar_pts"),
    "ego_pose": ("token", "translation", "rotation"),
    "calibrated_sensor": ("token", "translation", "rotation"),
    "instance": ("token",),
}
# table -> (field, target table) whose token must resolve ("" = none, for next / prev)
REFERENCES = {
    "scene": (("first_sample_token", "sample"),),
    "sample": (("next", "sample"), ("prev", "sample")),
    "sample_data": (("next", "sample_data"), ("prev", "sample_data"),
                    ("calibrated_sensor_token", "calibrated_sensor"), ("ego_pose_token", "ego_pose")),
}
VECTOR_FIELDS = {"translation": 3, "rotation": 4, "size": 3}


def check_tables(nusc, table_root: str | Path) -> None:
    """Raise ``DataError`` for the first malformed record of ``nusc``'s tables (see module doc)."""
    table_root = Path(table_root)
    tokens: dict[str, set] = {}
    for table, fields in REQUIRED_FIELDS.items():
        records = getattr(nusc, table, None)
        where = table_root / f"{table}.json"
        if not isinstance(records, list):
            raise DataError(f"nuScenes table {where} must be a JSON list of records, got {type(records).__name__}")
        for i, rec in enumerate(records):
            if not isinstance(rec, dict):
                raise DataError(f"nuScenes table {where}: record {i} is a {type(rec).__name__}, not an object")
            missing = [f for f in fields if f not in rec]
            if missing:
                raise DataError(f"nuScenes table {where}: record {i} (token {rec.get('token')!r}) lacks "
                                f"field(s) {', '.join(missing)}")
            for f, n in VECTOR_FIELDS.items():
                if f in fields and not _is_vector(rec[f], n):
                    raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field {f!r} "
                                    f"must be {n} finite numbers, got {rec[f]!r}")
        tokens[table] = {rec["token"] for rec in records}
    for table, refs in REFERENCES.items():
        where = table_root / f"{table}.json"
        for i, rec in enumerate(getattr(nusc, table)):
            for field, target in refs:
                value = rec[field]
                if value == "" and field in ("next", "prev"):
                    continue
                if value not in tokens[target]:
                    raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field {field!r} "
                                    f"refers to {target} {value!r}, which is not in {target}.json")


def _is_vector(value, n: int) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))
