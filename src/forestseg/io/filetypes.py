"""The point-cloud file types forestseg reads and writes, known by their extension."""
from __future__ import annotations

from pathlib import Path

from ..core.errors import InputError


LAS_SUFFIXES = (".las", ".laz")
TEXT_SUFFIXES = (".txt", ".xyz", ".csv", ".asc", ".pts")
SUFFIXES = (*LAS_SUFFIXES, *TEXT_SUFFIXES, ".ply", ".npy")


def file_type(path) -> str:
    """The extension of `path`, lower case, when forestseg reads and writes that type; else a one-line
    InputError naming the known ones (so a bad output name fails before any work)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(f"{path}: unknown file type {path.suffix!r} (known: {', '.join(SUFFIXES)})")
    return suffix
