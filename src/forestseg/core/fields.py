"""The user's fields kept beside forestseg's: an input field of the name a command writes (lidR's ``treeID``,
another tool's ``HeightAboveGround``) is kept as ``NAME_input`` when the command changes its values, as
``Classification`` is kept as ``original_classification``."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .cloud import PointCloud

log = logging.getLogger("forestseg")

INPUT_SUFFIX = "_input"


def _kept_name(cloud: PointCloud, name: str) -> str:
    kept, n = name + INPUT_SUFFIX, 2
    while kept in cloud.attrs:  # never over another field of the user's
        kept, n = f"{name}{INPUT_SUFFIX}{n}", n + 1
    return kept


def stash_inputs(cloud: PointCloud, written) -> tuple[PointCloud, dict]:
    """`cloud` with a copy of each of its fields named in `written` (the fields a command writes), and the map
    field -> copy's name, for :func:`settle_inputs` after the work. The copies travel with the points (subsets,
    merges)."""
    copies = {name: _kept_name(cloud, name) for name in written if name in cloud.attrs}
    if not copies:
        return cloud, {}
    return cloud.with_fields(**{kept: np.asarray(cloud.attrs[name]) for name, kept in copies.items()}), copies


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "iub" and b.dtype.kind in "iub":
        return np.array_equal(a, b)
    # float fields compare at float32, the precision forestseg writes them in
    return np.array_equal(a.astype(np.float32), b.astype(np.float32), equal_nan=True)


def settle_inputs(cloud: PointCloud, copies: dict, command: str) -> PointCloud:
    """Drop the copies of the fields the command left as they were (a height it reused); keep the others, with
    one warning line each."""
    attrs = dict(cloud.attrs)
    for name, kept in copies.items():
        if kept not in attrs:
            continue
        if name not in attrs or _same(attrs[name], attrs[kept]):
            attrs[name] = attrs.pop(kept) if name not in attrs else attrs[name]
            attrs.pop(kept, None)
            continue
        log.warning("%s: the input's field %s is kept as %s (forestseg writes its own %s): %s", command, name, kept,
                    name, Path(cloud.source).name)
    return PointCloud(cloud.xyz, attrs, cloud.header, cloud.source)


def kept_fields(paths, names, command: str = "run") -> list[dict]:
    """Per LAS file of `paths`, {field: NAME_input} for its fields among `names`; one warning line per set of
    files holding such fields, naming the fields and the files (or how many)."""
    import laspy

    kept = []
    for path in paths:
        with laspy.open(path) as reader:
            present = set(reader.header.point_format.dimension_names)
        kept.append({n: n + INPUT_SUFFIX for n in names if n in present})
    by_files: dict[tuple, list] = {}
    for name in names:
        holding = tuple(Path(p).name for p, k in zip(paths, kept) if name in k)
        if holding:
            by_files.setdefault(holding, []).append(name)
    for holding, fields in by_files.items():
        where = ", ".join(holding) if len(holding) <= 3 else f"{len(holding)} of {len(paths)} inputs"
        if len(fields) == 1:
            what = f"field {fields[0]} is kept as {fields[0]}{INPUT_SUFFIX} (forestseg writes its own {fields[0]})"
        else:
            what = f"fields {', '.join(fields)} are kept as NAME{INPUT_SUFFIX} (forestseg writes its own)"
        log.warning("%s: the input's %s: %s", command, what, where)
    return kept


def with_input_copies(chunk: PointCloud, kept: dict) -> PointCloud:
    """`chunk` with a copy of each of its fields in `kept` under the copy's name ({field: NAME_input}, as
    :func:`kept_fields` gives them per file), before a tiled command writes its own values over them."""
    if not kept:
        return chunk
    return chunk.with_fields(**{new: np.asarray(chunk.attrs[old]) for old, new in kept.items()})


class InputFieldsKept:
    """How a tiled command writes its outputs (``finish`` of :func:`forestseg.engine.tiling.run_tiled`): per
    input file, {field: NAME_input} of its fields the command writes too, kept before the command's values go
    on the chunk, as :func:`stash_inputs` keeps them in memory. A tile sees only its part of a file, so the
    copy is kept whether or not the values change."""

    def __init__(self, kept: list[dict]):
        self.kept = kept

    def chunk(self, file_index: int, chunk: PointCloud, values: dict) -> PointCloud:
        return with_input_copies(chunk, self.kept[file_index]).with_fields(**values)

    def result(self) -> None:
        return None
