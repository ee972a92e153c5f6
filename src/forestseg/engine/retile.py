"""The retiling pass of a tiled run: every input read once, its points sorted into the tiles' regions.

One task per part of an input file (a range of its points: a LAZ file is entered at the compressed chunk
holding the range's first point) streams it in chunks (memory bounded by the chunk) and appends each point to
the piece of every tile whose region (the tile and its buffer) holds it: ``pieces/{file}.{part}/{ix}_{iy}.bin``, raw
records of x, y, z (float64), the point's index in its file (int64) and the fields the stage reads. A tile
task then reads only its own pieces instead of decompressing every chunk that its region touches, so each
point is decompressed once per run, whatever the tile size. A piece holds its points in file order, so a
tile's region is the same cloud, in the same order, as a scan of the files would give
(:func:`forestseg.engine.tiling.read_region`).

A part's folder is written under a temporary name and renamed when complete, with ``index.json`` (record
type, points per tile, the run's digest): a killed pass leaves no half-written folder that looks finished.
COPC inputs need no pass (:mod:`forestseg.io.copc` reads their regions by bounds).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from .. import io
from ..core.cloud import PointCloud
from ..core.errors import InputError

INDEX = "index.json"


def _record_type(chunk: PointCloud, fields, no_data) -> np.dtype:
    columns = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("point_index", "<i8")]
    for name in fields:
        if name in chunk.attrs:  # fields with a "no data" value read as float64 (NaN) in some chunks
            dtype = np.float64 if name in no_data else np.asarray(chunk.attrs[name]).dtype
            columns.append((name, np.dtype(dtype).newbyteorder("<").str))
    return np.dtype(columns)


def index_file(job: dict) -> dict:
    """One task: stream one input and write its pieces (see the module docstring). Returns what it did."""
    import laspy

    item, file_index = job["input"], job["file_index"]
    grid, buffer, fields = job["grid"], job["buffer"], tuple(job["fields"])
    first, stop = job["start"], job["stop"]
    wanted = {tuple(k) for k in job["keys"]}
    final = Path(job["pieces_dir"]) / part_name(file_index, job["part"])
    partial = final.with_name(f"{final.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    counts: dict[str, int] = {}
    dtype, start = None, first
    with laspy.open(item.path) as reader:
        no_data = io.extra_no_data(reader.header)
    for chunk in io.iter_chunks(item.path, job["chunk_size"], first, stop):
        if dtype is None:
            dtype = _record_type(chunk, fields, no_data)
        point, tx, ty = grid.holding(chunk.xyz[:, 0], chunk.xyz[:, 1], buffer)
        records = np.empty(len(point), dtype)
        records["x"], records["y"], records["z"] = (chunk.xyz[point, i] for i in range(3))
        records["point_index"] = start + point
        for name in dtype.names[4:]:
            records[name] = np.asarray(chunk.attrs[name])[point]
        # group by tile, keeping file order within each tile (a stable sort)
        order = np.lexsort((point, ty, tx))
        records, tx, ty = records[order], tx[order], ty[order]
        cuts = np.flatnonzero((np.diff(tx) != 0) | (np.diff(ty) != 0)) + 1
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(records)]):
            if lo == hi or (int(tx[lo]), int(ty[lo])) not in wanted:
                continue
            name = f"{int(tx[lo])}_{int(ty[lo])}"
            with open(partial / f"{name}.bin", "ab") as handle:  # write(), not tofile(): a full disk is ENOSPC
                handle.write(records[lo:hi].tobytes())
            counts[name] = counts.get(name, 0) + int(hi - lo)
        start += len(chunk)
    if start != stop:
        raise InputError(f"{item.path}: truncated file ({start} of {item.n_points} points)")
    if dtype is None:
        dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("point_index", "<i8")])
    (partial / INDEX).write_text(json.dumps({"dtype": dtype.descr, "counts": counts, "digest": job["digest"]}))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(partial, final)
    return {"file": file_index, "part": job["part"], "decompressed": start - first, "pieces": len(counts),
            "written": sum(counts.values()), "worker_peak_mb": peak_mb()}


def part_name(file_index: int, part: int) -> str:
    """The folder of the pieces of one part (a range of points) of one input."""
    return f"{file_index}.{part}"


def file_parts(n_points: int, points_per_part: int) -> list[tuple[int, int]]:
    """The (start, stop) point ranges that split a file into retiling tasks of at most `points_per_part`."""
    n_parts = max(1, -(-n_points // points_per_part))
    edges = np.linspace(0, n_points, n_parts + 1).round().astype(np.int64)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def peak_mb() -> float:
    """Peak resident memory of this (worker) process so far, MB: VmHWM, the high-water mark of the process's
    own memory (getrusage's maxrss would be the parent's when a big parent started the worker, fork + exec)."""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    import resource  # not Linux

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def index_ok(pieces_dir: Path, name: str, digest: str) -> bool:
    """A finished part folder (:func:`part_name`) from this run's settings and inputs (else it is redone)."""
    try:
        info = json.loads((Path(pieces_dir) / name / INDEX).read_text())
        return info.get("digest") == digest
    except (OSError, ValueError):
        return False


def read_piece(pieces_dir, file_index: int, key, n_parts: int = 1):
    """The points of one file in the region of tile `key`: a record array (x, y, z, point_index and the
    fields), in file order (its parts one after the other), or None when the file has none there."""
    name = f"{key[0]}_{key[1]}"
    found = []
    for part in range(n_parts):
        folder = Path(pieces_dir) / part_name(file_index, part)
        info = json.loads((folder / INDEX).read_text())
        count = info["counts"].get(name, 0)
        if not count:
            continue
        records = np.fromfile(folder / f"{name}.bin", np.dtype([tuple(c) for c in info["dtype"]]))
        if len(records) != count:  # damaged after it was written
            raise InputError(f"{folder / name}.bin: {len(records)} of {count} records (damaged work folder)")
        found.append(records)
    if not found:
        return None
    return np.concatenate(found) if len(found) > 1 else found[0]
