"""Structural checks of a nuScenes-schema database, after the devkit has opened it.

The devkit checks little: a table that is ``{}`` instead of a list loads as an empty
table, and a record without ``name`` or a ``next`` token that resolves to nothing only
fails later, as a bare ``KeyError`` deep inside whatever reads it. ``check_tables`` walks
the records this package reads once, in O(records), and raises ``DataError`` naming the
table file, the record and the field.

Checked:

- every table is a list of JSON objects, and the fields that ``ehope.data``, the summaries
  and the devkit's evaluation read exist, with the right types (integer timestamps and
  point counts, a string file name, a list of attribute tokens);
- poses and boxes are physical: unit quaternions (within ``UNIT_QUATERNION_TOLERANCE``),
  translations within ``MAX_POSE_TRANSLATION`` (ego poses, box centres; a map frame) or
  ``MAX_SENSOR_OFFSET`` (a sensor on its vehicle), box sizes in (0, ``MAX_BOX_SIZE``]: a zero
  quaternion or a 1e300 translation would otherwise turn every later box into NaN and give
  0 detections without a word;
- the tokens that chain and join records resolve (``first_sample_token``, ``next`` / ``prev``,
  a sweep's calibration and ego pose, an annotation's sample, instance and attributes),
  ``next`` and ``prev`` agree, and no chain closes a cycle (which would make every walk
  along it loop forever);
- a sweep's ``filename`` stays inside the dataroot (``ehope.paths.inside``).

(A sample's ``data`` and ``anns`` are built by the devkit from the sweep and annotation
tables, so they always resolve.)
"""
from __future__ import annotations

import math
from pathlib import Path

from ehope.errors import DataError
from ehope.paths import inside

UNIT_QUATERNION_TOLERANCE = 1e-3  # | |q| - 1 | allowed for a stored rotation (rounded decimals)
MAX_POSE_TRANSLATION = 1.0e5  # metres: an ego pose or box centre in its map frame (a city is a few km)
MAX_SENSOR_OFFSET = 100.0  # metres: a calibrated sensor's position on its vehicle
MAX_BOX_SIZE = 500.0  # metres, per side of an annotated box

# table -> fields read by this package (and the devkit's evaluation)
REQUIRED_FIELDS = {
    "scene": ("token", "name", "first_sample_token"),
    "sample": ("token", "timestamp", "scene_token", "next", "prev"),
    "sample_data": ("token", "sample_token", "filename", "timestamp", "prev", "next", "calibrated_sensor_token",
                    "ego_pose_token"),
    "sample_annotation": ("token", "sample_token", "instance_token", "translation", "size", "rotation",
                          "num_lidar_pts", "attribute_tokens"),
    "ego_pose": ("token", "translation", "rotation"),
    "calibrated_sensor": ("token", "translation", "rotation"),
    "instance": ("token", "category_token"),
    "category": ("token", "name"),
    "attribute": ("token", "name"),
}
# table -> (field, target table) whose token must resolve ("" = none, for next / prev)
REFERENCES = {
    "scene": (("first_sample_token", "sample"),),
    "sample": (("next", "sample"), ("prev", "sample")),
    "sample_data": (("next", "sample_data"), ("prev", "sample_data"), ("sample_token", "sample"),
                    ("calibrated_sensor_token", "calibrated_sensor"), ("ego_pose_token", "ego_pose")),
    "instance": (("category_token", "category"),),
    "sample_annotation": (("next", "sample_annotation"), ("prev", "sample_annotation"),
                          ("sample_token", "sample"), ("instance_token", "instance")),
}
CHAINED = ("sample", "sample_data", "sample_annotation")  # tables linked by next / prev
VECTOR_FIELDS = {"translation": 3, "rotation": 4, "size": 3}
INTEGER_FIELDS = {"timestamp": 0, "num_lidar_pts": 0, "num_radar_pts": 0}  # field -> minimum
MAX_TRANSLATION = {"ego_pose": MAX_POSE_TRANSLATION, "sample_annotation": MAX_POSE_TRANSLATION,
                   "calibrated_sensor": MAX_SENSOR_OFFSET}


def check_tables(nusc, table_root: str | Path) -> None:
    """Raise ``DataError`` for the first malformed record of ``nusc``'s tables (see module doc)."""
    table_root = Path(table_root)
    dataroot = Path(getattr(nusc, "dataroot", table_root.parent))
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
            problem = _record_problem(table, rec, dataroot)
            if problem:
                raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) {problem}")
        tokens[table] = {rec["token"] for rec in records}
        if len(tokens[table]) != len(records):
            seen: set = set()
            i, rec = next((i, r) for i, r in enumerate(records) if r["token"] in seen or seen.add(r["token"]))
            raise DataError(f"nuScenes table {where}: record {i} repeats token {rec['token']!r}")
    for table, refs in REFERENCES.items():
        where = table_root / f"{table}.json"
        for i, rec in enumerate(getattr(nusc, table)):
            for field, target in refs:
                value = rec[field]
                if value == "" and field in ("next", "prev"):
                    continue
                if not isinstance(value, str) or value not in tokens[target]:
                    raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field {field!r} "
                                    f"refers to {target} {value!r}, which is not in {target}.json")
            if table == "sample_annotation":
                values = rec["attribute_tokens"]
                if not isinstance(values, list):
                    raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field "
                                    f"'attribute_tokens' must be a list of attribute tokens, got {values!r}")
                for value in values:
                    if not isinstance(value, str) or value not in tokens["attribute"]:
                        raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field "
                                        f"'attribute_tokens' refers to attribute {value!r}, which is not in attribute.json")
    for table in CHAINED:
        check_chain(getattr(nusc, table), table_root / f"{table}.json")


def _record_problem(table: str, rec: dict, dataroot: Path) -> str | None:
    """What is wrong with one record's values (None: nothing), as the tail of a DataError."""
    if not isinstance(rec["token"], str) or not rec["token"]:
        return f"field 'token' must be a non-empty string, got {rec['token']!r}"
    for f, n in VECTOR_FIELDS.items():
        if f in rec and f in REQUIRED_FIELDS[table] and not _is_vector(rec[f], n):
            return f"field {f!r} must be {n} finite numbers, got {rec[f]!r}"
    for f, minimum in INTEGER_FIELDS.items():
        if f in rec and (not isinstance(rec[f], int) or isinstance(rec[f], bool) or rec[f] < minimum):
            return f"field {f!r} must be an integer >= {minimum}, got {rec[f]!r}"
    if "rotation" in REQUIRED_FIELDS[table]:
        norm = math.sqrt(sum(v * v for v in rec["rotation"]))
        if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
            return (f"field 'rotation' must be a unit quaternion (w, x, y, z), got {rec['rotation']!r} "
                    f"(norm {norm:.6g})")
    if table in MAX_TRANSLATION:
        norm = math.sqrt(sum(v * v for v in rec["translation"]))
        if norm > MAX_TRANSLATION[table]:
            return (f"field 'translation' is {norm:.3g} m from the origin, more than the {MAX_TRANSLATION[table]:g} m "
                    f"a {table.replace('_', ' ')} may be")
    if table == "sample_annotation":
        if not all(0.0 < v <= MAX_BOX_SIZE for v in rec["size"]):
            return f"field 'size' must be 3 sizes in (0, {MAX_BOX_SIZE:g}] m, got {rec['size']!r}"
        if not isinstance(rec["attribute_tokens"], list):
            return f"field 'attribute_tokens' must be a list of tokens, got {rec['attribute_tokens']!r}"
    if table == "sample_data":
        try:
            inside(dataroot, rec["filename"], "field 'filename'")
        except DataError as err:
            return str(err)
    return None


def check_chain(records: list[dict], where: Path) -> None:
    """Refuse ``next`` / ``prev`` links that disagree or close a cycle (tokens already resolve).

    Each record's ``next`` must name a record whose ``prev`` names it back, and the other way
    round; then the links form simple chains, and following ``next`` from any record ends.
    """
    by_token = {rec["token"]: (i, rec) for i, rec in enumerate(records)}
    for i, rec in enumerate(records):
        for field, back in (("next", "prev"), ("prev", "next")):
            other = rec[field]
            if other == "":
                continue
            if other == rec["token"]:
                raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field {field!r} "
                                "refers to the record itself (a cycle)")
            target = by_token[other][1]
            if target[back] != rec["token"]:
                raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field {field!r} is "
                                f"{other!r}, but that record's {back!r} is {target[back]!r} (a bad link)")
    # Agreeing links: every record has at most one predecessor and one successor, so a chain
    # can only fail to end by closing a loop in which no record has prev == "".
    seen: set[str] = set()
    for i, rec in enumerate(records):
        if rec["prev"] != "" or rec["token"] in seen:
            continue
        token = rec["token"]
        while token:
            seen.add(token)
            token = by_token[token][1]["next"]
    for i, rec in enumerate(records):
        if rec["token"] not in seen:
            raise DataError(f"nuScenes table {where}: record {i} (token {rec['token']!r}) field 'next' is on a cycle "
                            "of records that never ends (no record of it has prev '')")


def _is_vector(value, n: int) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == n
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))
