"""Safe output: atomic writes and the no-overwrite-without-force rule."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

from ehope.errors import DataError


class OutputExistsError(FileExistsError):
    """Raised when an output exists and ``force`` was not given."""


def check_writable(path: str | os.PathLike, force: bool = False, kind: str | None = None) -> Path:
    """Refuse to overwrite an existing file or non-empty directory unless ``force``.

    ``kind`` is what the output will be, "file" or "dir" (None: either): an existing path of the other kind
    (or a file where a folder has to be made on the way) is refused even with ``force``,
    before any work is done, since replacing one by the other is never what was meant."""
    path = Path(path)
    if kind not in (None, "file", "dir"):
        raise ValueError(f"check_writable: kind must be None, 'file' or 'dir', got {kind!r}")
    if kind == "file" and path.is_dir():
        raise OutputExistsError(f"{path} is a folder; this output is a file (give a file name)")
    if kind == "dir" and path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path} is a file; this output is a folder (give a folder name)")
    blocker = next((parent for parent in path.parents if parent.exists() and not parent.is_dir()), None)
    if blocker is not None:
        raise OutputExistsError(f"cannot write {path}: {blocker} is a file, not a folder")
    if path.exists() and not force:
        if path.is_file() or (path.is_dir() and any(path.iterdir())):
            raise OutputExistsError(f"{path} already exists; pass --force to overwrite it")
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates 0600; give the file the mode a plain open() would (umask applied).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_safe(obj):
    """``obj`` with every non-finite float (NaN, ±inf) replaced by None: JSON has no NaN, and a
    bare ``NaN`` literal (Python's default) breaks every strict parser. Undefined values such
    as a NaN d̂ or an Occ-Track with no occlusion events are therefore written as null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "item") and getattr(obj, "ndim", None) == 0:  # numpy / torch scalars
        return json_safe(obj.item())
    return obj


def atomic_write_json(path: str | os.PathLike, obj, indent: int | None = None) -> Path:
    """Strict JSON (non-finite numbers become null, see ``json_safe``), written atomically."""
    return atomic_write_text(path, json.dumps(json_safe(obj), indent=indent, allow_nan=False))


def read_json(path: str | os.PathLike, what: str = "JSON file"):
    """Load JSON with an error that names the file and the position of the fault."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except json.JSONDecodeError as err:
        raise DataError(f"{what} {path} is not valid JSON (line {err.lineno}, column {err.colno}): {err.msg}") from None
    except UnicodeDecodeError:
        raise DataError(f"{what} {path} is not a text (UTF-8) file") from None
