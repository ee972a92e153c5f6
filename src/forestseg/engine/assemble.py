"""Assembly of a tiled run, one task per input file on the workers: the tiles' values merged into the
file's points, then the file written with them.

A tile reports one or more groups of points (:class:`forestseg.stages.TileOutput`), each with its own
priorities: a point takes, per group, the values of the record of lowest priority (ties: the first tile in key
order). :func:`merge_file` writes those values into per-point arrays on disk (an input may not fit in memory);
:func:`write_file` streams the input once, adds them and writes the output, through a `finish` object when the
caller has more to do per chunk (``forestseg run``: its classes, density classes and report samples).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import io
from ..core.errors import InputError
from .retile import peak_mb

VALUE = "value_"
NO_RECORD = 255  # the priority of a point no tile has reported yet


class BadTile(Exception):
    """(tile name, reason): a finished tile's file cannot be read."""


def tile_groups(archive: dict) -> list[dict]:
    """The groups of a tile file's arrays: per group ``file_index``, ``point_index``, ``priority`` (or
    None) and ``values`` (name -> array)."""
    groups = []
    g = 0
    while f"g{g}_file_index" in archive:
        prefix = f"g{g}_"
        values = {k[len(prefix) + len(VALUE):]: v for k, v in archive.items() if k.startswith(prefix + VALUE)}
        groups.append({"file_index": archive[prefix + "file_index"], "point_index": archive[prefix + "point_index"],
                       "priority": archive.get(prefix + "priority"), "values": values})
        g += 1
    return groups


def _load_tile(path: Path, name: str) -> dict:
    try:
        with np.load(path) as archive:
            return {n: archive[n] for n in archive.files if n != "products"}  # reads (and checks) every array
    except Exception as error:  # zipfile, numpy and OS errors alike
        raise BadTile(name, f"{type(error).__name__}: {error}") from None


def merge_file(job: dict) -> dict:
    """One task: the values of every tile overlapping input `file_index` merged into its points
    (``merged/{file}.{field}.npy``). Returns the fields (name -> dtype) and, per id field, the ids used."""
    from numpy.lib.format import open_memmap

    file_index, n_points = job["file_index"], job["n_points"]
    merged = Path(job["merged_dir"])
    merged.mkdir(parents=True, exist_ok=True)
    dtypes: dict[str, np.dtype] = {}  # the per-point arrays made so far (file name -> dtype)

    def disk_array(name, dtype, fill):
        if name in dtypes:  # mapped again for each tile: a tile's pages leave the process's memory with it
            return open_memmap(merged / f"{file_index}.{name}.npy", mode="r+")
        dtypes[name] = np.dtype(dtype)
        array = open_memmap(merged / f"{file_index}.{name}.npy", mode="w+", dtype=dtype, shape=(n_points,))
        array[:] = fill
        return array

    for name, offset in job["tiles"]:
        tile = _load_tile(Path(job["tiles_dir"]) / f"{name}.npz", name)
        for g, group in enumerate(tile_groups(tile)):
            mine = group["file_index"] == file_index
            if not mine.any():
                continue
            best = disk_array(f"g{g}.priority", np.uint8, NO_RECORD)
            index = group["point_index"][mine]
            priority = group["priority"][mine] if group["priority"] is not None else np.zeros(len(index), np.uint8)
            better = priority < best[index]
            index = index[better]
            best[index] = priority[better]
            del best
            for field, column in group["values"].items():
                column = column[mine][better]
                if field in job["id_fields"]:
                    column = np.where(column > 0, column + offset, 0).astype(column.dtype)
                values = disk_array(field, column.dtype, np.nan if column.dtype.kind == "f" else 0)
                values[index] = column
                del values
        del tile
    used = {}
    for name in dtypes:
        array = np.load(merged / f"{file_index}.{name}.npy", mmap_mode="r")
        if name.endswith(".priority"):
            missing = int(np.count_nonzero(array == NO_RECORD))
            if missing:
                raise InputError(f"{job['path']}: {missing} points belong to no finished tile")
        elif name in job["id_fields"]:
            used[name] = np.unique(array).tolist()
        del array
    fields = {n: d.str for n, d in dtypes.items() if not n.endswith(".priority")}
    return {"fields": fields, "ids": used, "worker_peak_mb": peak_mb()}


def write_file(job: dict) -> dict:
    """One task: stream input `file_index` with its merged values (ids made dense over all files by
    ``job["dense"]``) into ``job["out"]``, through ``job["finish"]`` (None: the values added as they are).
    Returns the finish object's result for this file."""
    file_index, merged = job["file_index"], Path(job["merged_dir"])
    new_ids = {n: _lookup(np.asarray(ids, dtype=np.int64)) for n, ids in job["dense"].items()}
    finish = job.get("finish")

    def read(name, start, stop):  # mapped for one chunk only: the file's arrays never all in memory
        array = np.load(merged / f"{file_index}.{name}.npy", mmap_mode="r")
        return np.array(array[start:stop])

    def chunks():
        start = 0
        for chunk in io.iter_chunks(job["path"], job["chunk_size"]):
            stop = start + len(chunk)
            part = {n: read(n, start, stop) for n in job["fields"]}
            for field, lookup in new_ids.items():
                if field in part:
                    part[field] = lookup[part[field]].astype(part[field].dtype)
            yield finish.chunk(file_index, chunk, part) if finish is not None else chunk.with_fields(**part)
            start = stop

    io.write_las_chunks(chunks(), job["out"])
    for n in job["fields"]:
        (merged / f"{file_index}.{n}.npy").unlink(missing_ok=True)
    return {"file": file_index, "result": finish.result() if finish is not None else None,
            "worker_peak_mb": peak_mb()}


def _lookup(ids: np.ndarray) -> np.ndarray:
    """The new id of every old id up to the largest of `ids` (sorted, without 0): ``ids[i]`` -> i + 1, others
    (0 among them) -> 0; a gather per chunk instead of a binary search per point."""
    lookup = np.zeros(int(ids[-1]) + 1 if len(ids) else 1, np.int32)
    lookup[ids] = np.arange(1, len(ids) + 1)
    return lookup


def dense_ids(merged: list[dict]) -> dict:
    """Per id field, the sorted ids used over all files (without 0): the values that become 1..N."""
    fields = {f for m in merged for f in m["ids"]}
    return {f: np.setdiff1d(np.concatenate([np.asarray(m["ids"].get(f, []), np.int64) for m in merged]), [0])
            for f in fields}


def products_of(path: Path):
    """The products a tile file holds (None when it holds none)."""
    import pickle

    with np.load(path) as archive:
        if "products" not in archive.files:
            return None
        return pickle.loads(bytes(archive["products"]))


def summary_of(archive) -> dict:
    return json.loads(bytes(archive["summary"]).decode())
