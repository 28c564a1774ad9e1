"""Paths that come from data (a table's file name, a manifest's scene name) stay inside their root.

A path read from a file is untrusted: ``../../etc/passwd`` or ``/home/user`` in a table or a
manifest would otherwise be opened, overwritten or deleted. ``inside`` joins it to the root
and refuses it when the result leaves the root. The check is on the path as written
(normalised, symlinks not followed): a dataroot whose folders are links to another disk is
the owner's own arrangement, a ``..`` in a record is not.
"""
from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

from ehope.errors import DataError


def inside(root: str | os.PathLike, relative, what: str = "path") -> Path:
    """``root / relative``, or ``DataError`` naming ``what`` when it is not a relative path that stays in ``root``.

    ``relative`` must be a non-empty string without NUL bytes; absolute paths, drive or UNC
    prefixes and ``..`` components that climb out of ``root`` are refused.
    """
    if not isinstance(relative, str) or not relative or "\x00" in relative:
        raise DataError(f"{what}: expected a relative path (a non-empty string), got {relative!r}")
    text = relative.replace("\\", "/")
    pure = PurePosixPath(text)
    if pure.is_absolute() or (len(text) > 1 and text[1] == ":") or text.startswith("//"):
        raise DataError(f"{what}: {relative!r} is an absolute path; it must be relative to {root}")
    depth = 0
    for part in pure.parts:
        depth += -1 if part == ".." else (0 if part == "." else 1)
        if depth < 0:
            raise DataError(f"{what}: {relative!r} leads out of {root} (through '..')")
    return Path(root) / os.path.normpath(text)


def check_can_write(path: str | os.PathLike, what: str = "--out") -> Path:
    """Refuse (``ConfigError``) an output the process could not create or write into, before the long part.

    The nearest existing folder on the way to ``path`` must be writable (and ``path`` itself,
    when it exists): permissions and read-only file systems otherwise surface only when the
    results are written, after the whole run. Nothing is created.
    """
    from ehope.errors import ConfigError

    path = Path(path)
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing.exists() and existing.is_dir() and not os.access(existing, os.W_OK | os.X_OK):
        where = "" if existing == path else f" (its folder {existing} is not writable)"
        raise ConfigError(f"{what} {path} cannot be written{where}: permission denied or a read-only file system")
    if existing.is_file() and existing == path and not os.access(existing, os.W_OK):
        raise ConfigError(f"{what} {path} cannot be written: permission denied or a read-only file system")
    return path
