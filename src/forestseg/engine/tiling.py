"""Whole forests: a grid of tiles with buffers, processed on Dask (a local cluster or any scheduler).

Tiles start at the inputs' south-west corner (:class:`forestseg.engine.tilegrid.TileGrid`; keys ``"{ix}_{iy}"``,
stable between runs on the same inputs) and own their points half-open (``x0 <= x < x1``, ``y0 <= y < y1``). A
retiling task per input file (:mod:`forestseg.engine.retile`) decompresses it once, in chunks, into per-tile
pieces of the work folder; each tile task reads its tile plus a buffer from those pieces (COPC files directly,
by bounds: :mod:`forestseg.io.copc`), so every point is decompressed once per run and point arrays never travel
through the scheduler; it writes the values of the points it owns to ``tiles/{key}.npz`` atomically. The
summary counts the points decompressed (``read_amplification``: that count over the points of the inputs;
writing the outputs streams each input once more). A manifest records the retiled files and the finished
tiles, so a run that is interrupted resumes without redoing them. Assembly then streams every input file once
and writes one output per input, with exactly that file's points and the new fields.

Resuming is safe: the work folder (``.forestseg-<stage>-<digest of the outputs>`` in the output folder, one per
output set) is locked for the whole run, so a second run on the same outputs stops with an error instead of
mixing its tiles in; the manifest records the settings and each input by content (size, modification time and
a hash), and every tile file carries the digest of those, so a changed input recomputes, a work folder of the
same inputs with other settings is refused (resume it with its settings or delete it), and a corrupt manifest
or a truncated tile is detected and recomputed.
"""
from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import logging
import math
import os
import pickle
import re
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..core import limits
from ..io import copc
from .. import io
from . import retile, tile_warnings
from .assemble import BadTile, dense_ids, merge_file, products_of, write_file
from .tilegrid import TileGrid
from ..core.cloud import PointCloud
from ..core.params import AUTO, Param, check_values
from ..core.progress import bar as progress_bar
from ..core.errors import ForestsegError, InputError, InvalidParameterError
from ..gis.crs import crs_key, crs_mismatch
from ..stages import LayersStage

DEFAULT_POINTS_PER_TILE = 4_000_000
CHUNK_POINTS = 1_000_000
RETILE_POINTS = 4_000_000  # points per retiling task: a large file is retiled by several workers
# Bounds refused up front (the estimate is in the message): more tiles than this is a unit mistake
# (tile size in km for m), more workers than this oversubscribes any machine.
MAX_TILES = limits.MAX_TILES
MAX_WORKERS_PER_CORE = limits.MAX_WORKERS_PER_CORE
FULL_HASH_BYTES = 256 * 2**20  # inputs up to this size are hashed whole (about 0.5 s); larger: head and tail
HASH_SAMPLE_BYTES = 4 * 2**20
WORKER_POLL_S = 2.0  # how often a run checks that its cluster still has workers

#: Tiling options declared once (the flags and the checks come from here).
TILING_PARAMS = (
    Param("tile_size", float, None, "tile side [from a budget of points per tile: 4 M, 1 M for run]", unit="m", low=0, low_open=True,
          none_ok=True),
    Param("buffer", float, None, "margin read around each tile [what the stage needs]", unit="m", low=0,
          none_ok=True),
    Param("workers", int, None, "local worker processes [one per core]", low=1,
          high=MAX_WORKERS_PER_CORE * (os.cpu_count() or 1), none_ok=True),
    Param("scheduler", str, None, "address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786", none_ok=True),
    Param("worker_timeout", float, 120.0, low=0, low_open=True, unit="s",
          help="stop (exit 2) when the Dask cluster has had no worker this long, instead of waiting forever"),
)

log = logging.getLogger(__name__)


class TileError(ForestsegError):
    """One or more tiles failed; the message names them by key."""


@dataclass(frozen=True)
class InputFile:
    path: str
    n_points: int
    bounds: tuple  # xmin, ymin, xmax, ymax
    crs: str  # the CRS records (gis.crs.crs_key): a changed CRS changes the manifest
    content: str = ""  # size, mtime and hash (see fingerprint): a changed file means recompute


def fingerprint(path) -> str:
    """Identify a file by content: size, modification time (ns) and a BLAKE2 hash of the whole file when it
    is at most FULL_HASH_BYTES, else of its first and last HASH_SAMPLE_BYTES (the LAS header, the VLRs, the
    LAZ chunk table and the EVLRs: any rewrite of the points changes them or the size or mtime)."""
    st = os.stat(path)
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        if st.st_size <= FULL_HASH_BYTES:
            for block in iter(lambda: handle.read(2**20), b""):
                digest.update(block)
        else:
            digest.update(handle.read(HASH_SAMPLE_BYTES))
            handle.seek(st.st_size - HASH_SAMPLE_BYTES)
            digest.update(handle.read(HASH_SAMPLE_BYTES))
    return f"{st.st_size}:{st.st_mtime_ns}:{digest.hexdigest()}"


def expand_inputs(specs) -> list[Path]:
    """Files, directories (their .las/.laz files) and glob patterns -> sorted, unique paths."""
    paths = []
    for spec in specs:
        spec = str(spec)
        if os.path.isdir(spec):
            found = [p for p in sorted(Path(spec).iterdir()) if p.suffix.lower() in io.LAS_SUFFIXES]
            if not found:
                raise InputError(f"{spec}: directory holds no .las/.laz file")
            paths += found
        elif any(ch in spec for ch in "*?["):
            found = sorted(Path(p) for p in glob.glob(spec))
            if not found:
                raise InputError(f"{spec}: pattern matches no file")
            paths += found
        else:
            paths.append(Path(spec))
    unique = list(dict.fromkeys(p.resolve() for p in paths))
    return unique


def scan_inputs(paths) -> list[InputFile]:
    """Read the headers; refuse mixed CRSs and duplicate files."""
    import laspy

    inputs, headers = [], []
    for path in paths:
        path = Path(path)
        if path.suffix.lower() not in io.LAS_SUFFIXES:
            raise InputError(f"{path}: tiled processing reads LAS/LAZ files")
        if not path.is_file():
            raise InputError(f"{path}: no such file")
        try:
            io.check_las_file(path)
            with laspy.open(path) as reader:
                header = reader.header
                io.check_las_header(path, header)
                if copc.is_copc(path):
                    copc.nodes(path)  # its octree checked against the header and the file size
                bounds = (float(header.mins[0]), float(header.mins[1]), float(header.maxs[0]), float(header.maxs[1]))
                # the tiles are laid out from these bounds: they must be numbers a point of the file can have
                reach = 2.0**31 * np.asarray(header.scales) + np.abs(np.asarray(header.offsets))
                if not (np.isfinite(bounds).all() and bounds[0] <= bounds[2] and bounds[1] <= bounds[3]
                        and (np.abs(bounds) <= np.tile(reach[:2], 2)).all()):
                    raise InputError(f"{path}: damaged header bounds {list(bounds)}")
                inputs.append(InputFile(os.path.abspath(path), int(header.point_count), bounds,
                                        crs_key(header), fingerprint(path)))
                headers.append(header)
        except InputError:
            raise
        except Exception as error:
            raise InputError(f"{path}: not a readable LAS/LAZ file ({str(error).splitlines()[0]})") from None
        if inputs[-1].n_points == 0:
            raise InputError(f"{path}: the file has no points")
    mismatch = crs_mismatch(headers)
    if mismatch:
        raise InputError(f"{inputs[mismatch[1]].path}: its CRS differs from that of {inputs[mismatch[0]].path}")
    seen = {}
    for item in inputs:
        signature = (item.n_points, item.bounds)
        if signature in seen:
            raise InputError(f"{item.path}: duplicates {seen[signature]} (same points and bounds)")
        seen[signature] = item.path
    return inputs


def default_tile_size(inputs, points_per_tile: int = DEFAULT_POINTS_PER_TILE) -> float:
    """A tile side (multiple of 10 m) holding about `points_per_tile` points at the inputs' mean density."""
    area = sum(max(b[2] - b[0], 1.0) * max(b[3] - b[1], 1.0) for b in (i.bounds for i in inputs))
    density = sum(i.n_points for i in inputs) / area
    return float(max(10.0, round(math.sqrt(points_per_tile / density) / 10.0) * 10.0))


def expected_points(files, rectangle) -> float:
    """The points the rectangle should hold were every file's points spread evenly over its bounds."""
    x0, y0, x1, y1 = rectangle
    total = 0.0
    for f in files:
        fx0, fy0, fx1, fy1 = f.bounds
        area = max(fx1 - fx0, 1e-9) * max(fy1 - fy0, 1e-9)
        overlap = max(min(x1, fx1) - max(x0, fx0), 0.0) * max(min(y1, fy1) - max(y0, fy0), 0.0)
        total += f.n_points * overlap / area
    return total


def _overlaps(bounds, region) -> bool:
    return not (bounds[2] < region[0] or bounds[0] > region[2] or bounds[3] < region[1] or bounds[1] > region[3])


def read_region(inputs, region, fields=(), chunk_size: int = CHUNK_POINTS):
    """Points of every input inside ``region`` (xmin, ymin, xmax, ymax, inclusive), with their origin.

    Returns a PointCloud (xyz and the requested `fields` that the files have), the index of the input file
    and the index of the point within its file.
    """
    parts = []
    for file_index, item in enumerate(inputs):
        if not _overlaps(item.bounds, region):
            continue
        start = 0
        for chunk in io.iter_chunks(item.path, chunk_size):
            x, y = chunk.xyz[:, 0], chunk.xyz[:, 1]
            inside = np.flatnonzero((x >= region[0]) & (x <= region[2]) & (y >= region[1]) & (y <= region[3]))
            if len(inside):
                attrs = {n: chunk.attrs[n][inside] for n in fields if n in chunk.attrs}
                parts.append((chunk.xyz[inside], attrs, file_index, start + inside))
            start += len(chunk)
    return gather(parts, fields, f"region {region}")


def gather(parts, fields, name: str):
    """One region from its parts (xyz, attrs, file index, point indices), in order: the PointCloud with the
    requested `fields` that every part has, the file index and the point index of each point."""
    if not parts:
        return PointCloud(np.zeros((0, 3))), np.zeros(0, np.int32), np.zeros(0, np.int64)
    common = set.intersection(*(set(p[1]) for p in parts))
    attrs = {n: np.concatenate([p[1][n] for p in parts]) for n in fields if n in common}
    cloud = PointCloud(np.concatenate([p[0] for p in parts]), attrs, None, name)
    file_index = np.concatenate([np.full(len(p[3]), p[2], np.int32) for p in parts])
    return cloud, file_index, np.concatenate([p[3] for p in parts])


# ----------------------------------------------------------------------------------------------- tasks
def read_tile(job: dict):
    """The region of a tile (core and buffer) from the retiled pieces of its files (COPC files by bounds):
    (cloud, file index, point index, points decompressed)."""
    key, stage = tuple(job["key"]), job["stage"]
    region = job["grid"].region(key, job["buffer"])
    parts, decompressed = [], 0
    for file_index in job["sources"]:
        path = job["inputs"][file_index].path
        if copc.is_copc(path):  # read by bounds, no retiling
            xyz, attrs, point_index, count = copc.read_region(path, region, stage.fields)
            decompressed += count
            if len(xyz):
                parts.append((xyz, attrs, file_index, point_index))
            continue
        records = retile.read_piece(job["pieces_dir"], file_index, key, job["parts"][file_index])
        if records is not None:
            xyz = np.column_stack([records["x"], records["y"], records["z"]])
            attrs = {n: records[n] for n in stage.fields if n in records.dtype.names}
            parts.append((xyz, attrs, file_index, records["point_index"]))
    return (*gather(parts, stage.fields, f"region {region}"), decompressed)


def run_tile(job: dict) -> dict:
    """One task: read the tile and its buffer (its files retiled first), run the stage, save what it reports."""
    key = tuple(job["key"])
    stage = job["stage"]
    out = Path(job["work_dir"]) / "tiles" / f"{key[0]}_{key[1]}.npz"
    done = _finished_tile(out, job.get("digest", ""))
    if done is not None:  # run again because the worker holding its result died: the file is already there
        return done
    core = job["grid"].core(key)
    x0, y0, x1, y1 = core
    cloud, file_index, point_index, decompressed = read_tile(job)
    x, y = cloud.xyz[:, 0], cloud.xyz[:, 1]
    owned = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
    arrays, n_ids = {"g0_file_index": np.zeros(0, np.int32), "g0_point_index": np.zeros(0, np.int64)}, 0
    warned = []
    if owned.any():
        with tile_warnings.recorded() as warned:
            result = stage.run(cloud, owned, core)
        groups = result if isinstance(result, tuple) else (result,)
        arrays, products = {}, {}
        for g, part in enumerate(groups):
            arrays[f"g{g}_file_index"] = file_index[part.index]
            arrays[f"g{g}_point_index"] = point_index[part.index]
            if part.priority is not None:
                arrays[f"g{g}_priority"] = part.priority
            arrays.update({f"g{g}_value_{name}": v for name, v in part.values.items()})
            n_ids += part.n_ids
            products.update(part.products or {})
        if products:
            arrays["products"] = np.frombuffer(pickle.dumps(products, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
    arrays["digest"] = np.frombuffer(job.get("digest", "").encode(), np.uint8)  # settings + inputs it came from
    summary = {"key": f"{key[0]}_{key[1]}", "points": int(owned.sum()), "read": len(cloud), "n_ids": n_ids,
               "decompressed": decompressed, "worker_peak_mb": retile.peak_mb(), "warnings": warned}
    arrays["summary"] = np.frombuffer(json.dumps(summary).encode(), np.uint8)
    with io.atomic_path(out) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **arrays)
        size = os.path.getsize(tmp)
    return {**summary, "bytes": size}


def _finished_tile(out: Path, digest: str) -> dict | None:
    """The summary of a tile file this run already wrote (nothing decompressed for it this time), else None."""
    if not out.exists() or not _tile_ok(out, digest, None):
        return None
    try:
        with np.load(out) as tile:
            summary = json.loads(bytes(tile["summary"]).decode())
    except Exception:  # written by an older version, or damaged: computed again
        return None
    return {**summary, "decompressed": 0, "bytes": out.stat().st_size}


# ----------------------------------------------------------------------------------------------- engine
def config_digest(config: dict) -> str:
    return hashlib.blake2b(json.dumps(config, sort_keys=True).encode(), digest_size=16).hexdigest()


def _tile_ok(path: Path, digest: str, size) -> bool:
    """A finished tile file is trusted only when it has its recorded size, opens, and carries the digest of
    this run's settings and inputs (a truncated or foreign file is recomputed)."""
    try:
        if size is not None and path.stat().st_size != size:
            return False
        with np.load(path) as tile:
            return bytes(tile["digest"]).decode() == digest and {"g0_file_index", "g0_point_index"} <= set(tile.files)
    except Exception:  # zipfile, numpy and OS errors: any unreadable tile is redone
        return False


class _Manifest:
    """``manifest.json`` in the work directory: the run's configuration, the input files already retiled
    (by index) and the finished tiles."""

    def __init__(self, work_dir: Path, config: dict):
        self.path = work_dir / "manifest.json"
        self.config = json.loads(json.dumps(config))  # as it reads back: tuples become lists
        self.digest = config_digest(self.config)
        self.done: dict[str, dict] = {}
        self.indexed: dict[str, dict] = {}
        tiles, pieces = work_dir / "tiles", work_dir / "pieces"
        old = {}
        if self.path.exists():
            try:
                old = json.loads(self.path.read_text())
                if not isinstance(old, dict) or not isinstance(old.get("done", {}), dict):
                    raise ValueError("not a manifest")
            except (OSError, ValueError) as error:
                log.warning("%s: unreadable manifest (%s); recomputing every tile", self.path, error)
                old = {}
        old_config = old.get("config") if isinstance(old.get("config"), dict) else {}
        if old_config.get("inputs") == self.config["inputs"]:
            changed = sorted(k for k in set(old_config) | set(self.config) if old_config.get(k) != self.config.get(k))
            if changed:  # resuming would mix two settings; starting again would throw the other run's work away
                raise InvalidParameterError(
                    f"{work_dir}: work folder of a run on these inputs with other settings ({', '.join(changed)}); "
                    "rerun with those settings to resume it, or delete the folder")
        if old_config == self.config:
            for key, info in old.get("indexed", {}).items():
                if isinstance(info, dict) and retile.index_ok(pieces, key, self.digest):
                    self.indexed[key] = info
            for key, info in old.get("done", {}).items():
                if isinstance(info, dict) and _tile_ok(tiles / f"{key}.npz", self.digest, info.get("bytes")):
                    self.done[key] = info
        else:  # another job's state (or none): start again
            shutil.rmtree(tiles, ignore_errors=True)
            shutil.rmtree(pieces, ignore_errors=True)
        for partial in pieces.glob("*.partial-*"):  # retiling tasks of a killed run
            shutil.rmtree(partial, ignore_errors=True)
        tiles.mkdir(parents=True, exist_ok=True)
        pieces.mkdir(exist_ok=True)
        self.save()

    def save(self):
        with io.atomic_path(self.path) as tmp:
            # no indent: json encodes an indented dump in Python, and the manifest is saved at every finished task
            Path(tmp).write_text(json.dumps({"config": self.config, "indexed": self.indexed, "done": self.done}))


# glibc's allocator in the local workers: blocks under 64 MB from the heap, and up to 256 MB of freed heap
# kept, so that a tile's per-point temporaries reuse pages instead of faulting fresh zeroed ones in (Dask's
# own setting trims at 64 kB: a 260 m ALS tile spent a fifth of its CPU time in page faults; ~10x fewer with
# these, for ~200 MB more at a worker's peak)
WORKER_MALLOC = {"MALLOC_MMAP_THRESHOLD_": 1 << 26, "MALLOC_TRIM_THRESHOLD_": 1 << 28}


def worker_threads(workers: int) -> dict:
    """The environment that gives each of `workers` local workers its share of this machine's cores for LAZ
    (lazrs decompresses and compresses on a rayon pool of every core by default: one worker reads with all of
    them, several would oversubscribe them); nothing where the user set RAYON_NUM_THREADS."""
    if "RAYON_NUM_THREADS" in os.environ:
        return {}
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return {"RAYON_NUM_THREADS": str(max(1, cores // max(1, workers)))}


def dask_client(workers, scheduler):
    import logging

    import dask
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(logging.CRITICAL)  # failures are reported by tile key
    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as error:
            raise ForestsegError(f"scheduler {scheduler} does not answer ({error})") from None
        return client, None
    workers = workers or os.cpu_count() or 1
    # The worker processes start with their stderr on /dev/null (they report through Dask, their logs are
    # silenced): a Ctrl-C to the terminal's process group reaches them too, and each printed the traceback of
    # the import it interrupted. This process still gets the Ctrl-C at once and stops the cluster.
    cluster = None
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        try:
            with open(os.devnull, "w") as devnull:
                os.dup2(devnull.fileno(), 2)
            # scheduler and dashboard on the loopback interface only: a local run serves nothing to the network
            environ = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **WORKER_MALLOC,
                       **worker_threads(workers)}
            with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        return Client(cluster), cluster
    except BaseException as error:
        if cluster is not None:
            with contextlib.suppress(Exception):
                cluster.close()
        elif isinstance(error, KeyboardInterrupt):  # a half-started cluster cannot be closed: the worker
            # processes end with this one; Dask's exit hook and its abandoned start tasks would print tracebacks
            from distributed.deploy.spec import SpecCluster

            SpecCluster._instances.clear()
            logging.getLogger("asyncio").setLevel(logging.CRITICAL)
        raise


_SCHEDULER = re.compile(r"^(tcp|tls|ucx|ws|wss)://[^\s/]+:\d+/?$")


def check_tiling(tile_size=None, buffer=None, workers=None, scheduler=None, worker_timeout=None) -> None:
    """Refuse tiling options no run can use (:data:`TILING_PARAMS`), before any file is read."""
    given = {k: v for k, v in dict(tile_size=tile_size, buffer=buffer, workers=workers, scheduler=scheduler,
                                   worker_timeout=worker_timeout).items() if v is not None}
    check_values("tiling", TILING_PARAMS, given, fill=False)
    if scheduler is not None and not _SCHEDULER.match(str(scheduler)):
        raise InvalidParameterError(f"tiling: scheduler must be an address like tcp://host:8786, got {scheduler!r}")


def default_work_dir(stage, outputs) -> Path:
    """``.forestseg-<stage>-<digest>`` in the first output's folder, one per set of outputs (absolute)."""
    outputs = [Path(os.path.abspath(p)) for p in outputs]
    digest = hashlib.blake2b("\n".join(map(str, outputs)).encode(), digest_size=6).hexdigest()
    return outputs[0].parent / f".forestseg-{stage.name}-{digest}"


@contextlib.contextmanager
def lock_work_folder(work_dir: Path):
    """An exclusive lock on the work folder for the whole run: a second run on it stops at once (exit 2)."""
    import fcntl

    work_dir.mkdir(parents=True, exist_ok=True)
    handle = open(work_dir / "lock", "a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            owner = handle.read().strip() or "?"
            raise InvalidParameterError(f"{work_dir}: another forestseg run (pid {owner}) is writing these "
                                        "outputs; wait for it to end or choose another -o") from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        yield
    finally:
        handle.close()  # releases the lock




def run_tiled(stage, inputs, outputs, *, tile_size=None, buffer=None, workers=None, scheduler=None,
              work_dir=None, retries: int = 2, quiet: bool = False, worker_timeout=None, on_products=None,
              finish=None, client=None, while_writing=None) -> dict:
    """Run `stage` over the inputs tile by tile on Dask and write one output per input.

    Parameters
    ----------
    stage : a stage object with ``buffer``, ``run(xyz) -> dict of per-point arrays`` and ``settings()``
    inputs : list of paths (LAS/LAZ)
    outputs : list of output paths, one per input
    tile_size : float, default=None
        Tile side in metres; None chooses it from a budget of 4 million points per tile.
    buffer : float, default=None
        Margin read around each tile; None (or less than the stage needs, with a warning) uses the stage's.
    workers : int, default=None
        Local worker processes (default: one per core). Ignored with `scheduler`.
    scheduler : str, default=None
        Address of a running Dask scheduler (``tcp://host:port``).
    work_dir : path, default=None
        Where tile results and the manifest live (default: :func:`default_work_dir`, in the output folder and
        one per set of outputs). It is locked during the run: a second run on it raises at once.
    retries : int, default=2
        Attempts of a failed task (a killed worker's tasks are rerun elsewhere).
    worker_timeout : float, default=None
        Seconds without any worker after which the run stops (TileError); None: ``TILING_PARAMS``' default.
    on_products : callable, default=None
        ``on_products(tile name, products, offset)`` for every tile, in key order, each once it and every
        tile before it are done (while the others run): what the stage's :class:`~forestseg.stages.TileOutput`
        made beside the points' values (None for a tile without products), read from the tile files one at a
        time; the tile's ids are offset by `offset` before they are made dense (``summary["ids"]``: per id
        field the ids kept, which become 1..N).
    finish : callable, default=None
        Called after `on_products`; returns the object through which every output is written
        (:func:`forestseg.engine.assemble.write_file`): ``chunk(file_index, chunk, values)`` gives the chunk
        to write, ``result()`` what the caller gets back per input (``summary["finished"]``).
    client : distributed.Client, default=None
        A client to run on (the caller's cluster); None makes one from `workers` / `scheduler`.
    while_writing : callable, default=None
        ``while_writing(ids)`` (the dense ids, as ``summary["ids"]``) runs in this process while the workers write
        the outputs; what it returns is ``summary["while_writing"]``.
    """
    paths = [Path(p) for p in inputs]
    outputs = [Path(os.path.abspath(p)) for p in outputs]
    if len(paths) != len(outputs):
        raise InvalidParameterError("run_tiled: one output per input is needed")
    check_tiling(tile_size, buffer, workers, scheduler, worker_timeout)
    if worker_timeout is None:
        worker_timeout = next(p.default for p in TILING_PARAMS if p.name == "worker_timeout")
    files = scan_inputs(paths)
    if tile_size is None:
        tile_size = default_tile_size(files)
    grid = TileGrid.over(files, tile_size)
    n_tiles = grid.count(files)
    if n_tiles > MAX_TILES:
        raise InvalidParameterError(f"tiling: tile size {tile_size:g} m makes about {n_tiles:.3g} tiles over these "
                                    f"inputs (at most {MAX_TILES}); use larger tiles")
    work_dir = Path(os.path.abspath(work_dir)) if work_dir else default_work_dir(stage, outputs)
    with lock_work_folder(work_dir):
        return _run_tiled(stage, files, outputs, grid, buffer, workers, scheduler, work_dir, retries, quiet,
                          float(worker_timeout), on_products, finish, client, while_writing)


def _run_tiled(stage, files, outputs, grid, buffer, workers, scheduler, work_dir, retries, quiet,
               worker_timeout, on_products, finish, client, while_writing) -> dict:
    from ..core.outputs import clean_stale

    need = stage.buffer
    if buffer is None:
        buffer = need
    elif buffer < need:
        warnings.warn(f"tiling: buffer {buffer} m is smaller than the {need} m the {stage.name} stage needs; "
                      f"using {need} m", stacklevel=2)
        buffer = need
    config = {"inputs": [asdict(f) for f in files], **grid.record(), "buffer": buffer, "stage": stage.settings()}
    manifest = _Manifest(work_dir, config)
    for folder in (work_dir, work_dir / "tiles"):  # a killed run's half-written manifest, its workers' tiles
        clean_stale(folder)
    keys = grid.keys(files)
    pieces_dir = work_dir / "pieces"
    parts = {i: retile.file_parts(f.n_points, RETILE_POINTS) for i, f in enumerate(files)}
    todo = [k for k in keys if f"{k[0]}_{k[1]}" not in manifest.done]
    jobs = []
    for k in todo:
        region = grid.region(k, buffer)
        sources = [i for i, f in enumerate(files) if _overlaps(f.bounds, region)]
        jobs.append({"key": k, "grid": grid, "buffer": buffer, "inputs": files, "stage": stage,
                     "sources": sources, "parts": {i: len(parts[i]) for i in sources}, "pieces_dir": str(pieces_dir),
                     "work_dir": str(work_dir), "digest": manifest.digest})
    ready = {retile.part_name(i, p) for i, f in enumerate(files) if copc.is_copc(f.path)
             for p in range(len(parts[i]))} | set(manifest.indexed)
    needed = sorted({i for job in jobs for i in job["sources"]})  # by the tiles left
    index_jobs = {retile.part_name(i, p): {
        "input": files[i], "file_index": i, "part": p, "start": a, "stop": b, "grid": grid,
        "buffer": buffer, "fields": stage.fields, "keys": keys, "pieces_dir": str(pieces_dir),
        "digest": manifest.digest, "chunk_size": CHUNK_POINTS}
        for i in needed for p, (a, b) in enumerate(parts[i]) if retile.part_name(i, p) not in ready}
    errors, failed_files, decompressed, region_points = {}, {}, 0, 0
    seconds, clock = {}, time.perf_counter()

    def phase(name):  # the wall time of each phase, for the summary
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = round(now - clock, 2)
        clock = now

    names = [f"{k[0]}_{k[1]}" for k in keys]
    folded = [0, 0]  # how many tiles (a prefix of `names`) on_products has had, and their ids

    def fold_finished():
        """on_products for the finished tiles in key order, as far as every tile before is finished (while
        the others run): each tile's ids are offset by the ids of the tiles before it in key order."""
        while on_products is not None and folded[0] < len(names) and names[folded[0]] in manifest.done:
            name = names[folded[0]]
            on_products(name, _products(work_dir / "tiles" / f"{name}.npz", name), folded[1])
            folded[0] += 1
            folded[1] += manifest.done[name].get("n_ids", 0)

    with cluster(client, workers, scheduler, quiet) as client, _forgetting_bad_tiles(manifest):
        phase("cluster")
        fold_finished()  # those of an earlier, interrupted run
        if jobs or index_jobs:
            # a tile is submitted once its files are retiled (no Dask dependency: a killed worker then costs
            # only its own tasks, never the retiling results it happened to hold)
            pending = {client.submit(retile.index_file, job, retries=retries, pure=False,
                                     key=f"{stage.name}-retile-{name}") for name, job in index_jobs.items()}
            part_of = {f"{stage.name}-retile-{name}": name for name in index_jobs}
            waiting, tile_of = list(jobs), {}

            def submit_ready():
                # the biggest tiles first (Dask runs tasks in the order they came): a big tile left for last
                # would keep one worker busy while the others wait
                batch = [j for j in waiting if all(retile.part_name(i, p) in ready for i in j["sources"]
                                                   for p in range(j["parts"][i]))]
                for job in sorted(batch, key=lambda j: -expected_points([files[i] for i in j["sources"]],
                                                                       grid.region(j["key"], buffer))):
                    waiting.remove(job)
                    k = job["key"]
                    future = client.submit(run_tile, job, retries=retries, pure=False,
                                           key=f"{stage.name}-tile-{k[0]}_{k[1]}")
                    tile_of[future.key] = f"{k[0]}_{k[1]}"
                    pending.add(future)

            submit_ready()
            bar = progress_bar(total=len(keys), initial=len(keys) - len(todo), quiet=quiet,
                               desc=f"{stage.name} tiles", unit="tile")
            for future, result, error in _completed(client, pending, scheduler, worker_timeout):
                if future.key in part_of:  # a retiling task
                    name = part_of[future.key]
                    if error is not None:  # its tiles are never submitted
                        failed_files[index_jobs[name]["file_index"]] = error
                        continue
                    manifest.indexed[name] = result
                    decompressed += result["decompressed"]
                    manifest.save()
                    ready.add(name)
                    submit_ready()
                    continue
                tile = tile_of[future.key]
                if error is not None:  # reported by tile key; finished tiles stay in the manifest
                    errors[tile] = f"{type(error).__name__}: {_one_line(error)}"
                else:
                    manifest.done[tile] = result
                    decompressed += result.get("decompressed", 0)
                    region_points += result.get("read", 0)
                    manifest.save()
                    fold_finished()
                bar.update(1)
            bar.close()
        phase("tiles")
        tile_warnings.say_once([manifest.done[n].get("warnings", []) for n in names if n in manifest.done],
                               len(keys))
        for error in failed_files.values():  # the work folder could not be written (a full disk): not the input's fault
            if isinstance(error, OSError):
                raise error
        if failed_files:  # an input that cannot be read: the message names it
            messages = {i: _one_line(e) for i, e in failed_files.items()}
            raise InputError("; ".join(m if files[i].path in m else f"{files[i].path}: {m}"
                                       for i, m in sorted(messages.items())))
        if errors:
            listed = "; ".join(f"tile {k}: {v}" for k, v in sorted(errors.items()))
            raise TileError(f"{len(errors)} of {len(keys)} tiles failed ({listed}); rerun to resume")
        offsets = dict(zip(names, np.cumsum([0] + [manifest.done[n].get("n_ids", 0) for n in names])[:-1].tolist()))
        fold_finished()
        if on_products is not None:
            phase("products")  # what was left to fold once the last tile was done
        finished = _assemble(client, files, outputs, work_dir, keys, grid, buffer, stage, offsets,
                             finish() if finish is not None else None, retries, scheduler, worker_timeout, quiet,
                             while_writing)
    phase_peaks = {"retile": [t.get("worker_peak_mb", 0.0) for t in manifest.indexed.values()],
                   "tiles": [t.get("worker_peak_mb", 0.0) for t in manifest.done.values()], **finished["peaks"]}
    peaks = [p for values in phase_peaks.values() for p in values]
    manifest.indexed.clear()  # every tile is done: the pieces are no longer needed
    manifest.save()
    shutil.rmtree(pieces_dir, ignore_errors=True)
    points = sum(f.n_points for f in files)
    return {"tiles": len(keys), **grid.record(), "buffer": buffer, "work_dir": str(work_dir),
            "points": points, "worker_peak_mb": max(peaks, default=0.0), "decompressed": decompressed,
            "read_amplification": round(decompressed / points, 4), "region_points": region_points,
            "largest_tile": max((t.get("points", 0) for t in manifest.done.values()), default=0),
            "finished": finished["results"], "ids": finished["ids"], "while_writing": finished["while_writing"],
            "seconds": {**seconds, **finished["seconds"]},
            "phase_peak_mb": {k: max(v, default=0.0) for k, v in phase_peaks.items()}}


@contextlib.contextmanager
def _forgetting_bad_tiles(manifest):
    """A tile file damaged after it was checked is forgotten, so that the rerun recomputes it."""
    try:
        yield
    except BadTile as error:
        manifest.done.pop(error.args[0], None)
        manifest.save()
        raise TileError(f"tile {error.args[0]}: unreadable tile file ({error.args[1]}); rerun to recompute it") from None


def _products(path: Path, name: str):
    try:
        return products_of(path)
    except Exception as error:  # zipfile, numpy, pickle and OS errors alike
        raise BadTile(name, f"{type(error).__name__}: {error}") from None


@contextlib.contextmanager
def cluster(client, workers, scheduler, quiet):
    """The caller's Dask client, or one made for this run (a local cluster or the `scheduler`'s), closed after."""
    if client is not None:
        yield client
        return
    client, cluster = dask_client(workers, scheduler)
    try:
        if not quiet and client.dashboard_link:
            print(f"Dask dashboard: {client.dashboard_link}", file=sys.stderr)
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_on_cluster(client, func, jobs: dict, retries, scheduler, worker_timeout, desc=None, quiet=True,
                   fold=None, meanwhile=None) -> dict:
    """`func(job)` for every job (name -> job) as Dask tasks; their results by name, or with `fold` none:
    ``fold(result)`` in the order of `jobs`, each result dropped once folded. ``meanwhile()`` runs here once the
    tasks are submitted, while the workers run them. The first failure stops the run with its own exception (a
    killed worker's tasks are rerun elsewhere first)."""
    pending = {client.submit(func, job, retries=retries, pure=False, key=f"{name}") for name, job in jobs.items()}
    results, names = {}, iter(jobs)
    following = next(names, None)
    bar = progress_bar(total=len(jobs), quiet=quiet or desc is None, desc=desc, unit="file")
    try:
        if meanwhile is not None:
            meanwhile()
        # only the unfinished futures are held: a worker forgets each result once it is here
        for future, result, error in _completed(client, pending, scheduler, worker_timeout):
            if error is not None:
                raise error
            results[future.key] = result
            while fold is not None and following in results:  # only the results that came early are held
                fold(results.pop(following))
                following = next(names, None)
            bar.update(1)
    finally:
        bar.close()
    return results


def _assemble(client, files, outputs, work_dir: Path, keys, grid, buffer, stage, offsets: dict, finish, retries,
              scheduler, worker_timeout, quiet, while_writing=None) -> dict:
    """Every input merged from its tiles, then written (one task per input file, on the workers), with
    ``while_writing(ids)`` run here meanwhile; the outputs put in place here (inside a CLI transaction they are
    staged with it)."""
    names = [f"{k[0]}_{k[1]}" for k in keys]
    merged_dir, written_dir = work_dir / "merged", work_dir / "written"
    written_dir.mkdir(exist_ok=True)
    merge_jobs = {}
    for file_index, item in enumerate(files):
        tiles = []
        for key, name in zip(keys, names):
            if _overlaps(item.bounds, grid.region(key, buffer)):
                tiles.append((name, offsets[name]))
        merge_jobs[f"{stage.name}-merge-{file_index}"] = {
            "file_index": file_index, "path": item.path, "n_points": item.n_points, "tiles": tiles,
            "tiles_dir": str(work_dir / "tiles"), "merged_dir": str(merged_dir), "id_fields": tuple(stage.id_fields)}
    start = time.perf_counter()
    merged = run_on_cluster(client, merge_file, merge_jobs, retries, scheduler, worker_timeout,
                            "merge tiles", quiet)
    merged = [merged[f"{stage.name}-merge-{i}"] for i in range(len(files))]
    dense = dense_ids(merged)
    write_jobs = {f"{stage.name}-write-{i}": {
        "file_index": i, "path": item.path, "fields": list(merged[i]["fields"]), "merged_dir": str(merged_dir),
        "dense": dense, "finish": finish, "chunk_size": CHUNK_POINTS,
        "out": str(written_dir / f"{i}{Path(out).suffix}")} for i, (item, out) in enumerate(zip(files, outputs))}
    merge_s = round(time.perf_counter() - start, 2)
    alongside = {}

    def meanwhile():
        alongside["result"] = while_writing(dense)

    written = run_on_cluster(client, write_file, write_jobs, retries, scheduler, worker_timeout, "write", quiet,
                             meanwhile=None if while_writing is None else meanwhile)
    results = [written[f"{stage.name}-write-{i}"] for i in range(len(files))]
    for i, out in enumerate(outputs):
        with io.atomic_path(out) as tmp:
            shutil.move(write_jobs[f"{stage.name}-write-{i}"]["out"], tmp)
    shutil.rmtree(merged_dir, ignore_errors=True)
    shutil.rmtree(written_dir, ignore_errors=True)
    return {"results": [r["result"] for r in results], "ids": dense, "while_writing": alongside.get("result"),
            "seconds": {"merge": merge_s, "write": round(time.perf_counter() - start - merge_s, 2)},
            "peaks": {"merge": [r["worker_peak_mb"] for r in merged], "write": [r["worker_peak_mb"] for r in results]}}


def _completed(client, pending: set, scheduler, worker_timeout: float):
    """(future, result, error) for the futures of `pending` as they finish (the caller may add to it
    meanwhile). Stops (TileError) when the cluster has had no worker for `worker_timeout` seconds, or
    (ForestsegError) when the scheduler stops answering, instead of waiting forever for tasks that nothing
    can run."""
    import queue
    import time

    # one done-callback per future: `distributed.wait(FIRST_COMPLETED)` in a loop leaves a waiter on every
    # unfinished future at each call, so the submitter's memory grew with tasks x polls
    done, watched = queue.SimpleQueue(), set()
    lonely_since = None
    while pending:
        for future in pending - watched:
            watched.add(future)
            future.add_done_callback(done.put)
        finished = set()
        try:
            finished.add(done.get(timeout=min(WORKER_POLL_S, worker_timeout)))
            while True:
                finished.add(done.get_nowait())
        except queue.Empty:
            pass
        finished &= pending
        pending -= finished
        watched -= finished
        for future in finished:
            if future.status == "error":
                yield future, None, future.exception()
                continue
            try:
                yield future, future.result(timeout=WORKER_POLL_S), None
            except TimeoutError:  # its result was on a worker that died: Dask computes it again
                pending.add(future)
            except Exception as error:
                yield future, None, error
        try:
            n_workers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        except Exception as error:  # the scheduler is gone: comm and OS errors
            raise ForestsegError(f"scheduler {scheduler or 'of the local cluster'} stopped answering "
                                 f"({type(error).__name__}); rerun to resume") from None
        if n_workers:
            lonely_since = None
        elif lonely_since is None:
            lonely_since = time.monotonic()
        elif time.monotonic() - lonely_since >= worker_timeout and pending:
            raise TileError(f"scheduler {scheduler or 'of the local cluster'}: no worker for {worker_timeout:g} s "
                            f"with {len(pending)} tasks left; start workers and rerun to resume")


def _one_line(error: Exception) -> str:
    return str(error).splitlines()[0] if str(error) else type(error).__name__


# ----------------------------------------------------------------------------------------------- layers
def _scan_extent(files, chunk_size: int = CHUNK_POINTS) -> dict:
    """One streaming pass over the inputs: the exact minimum x / y of all points (the vertical slices'
    origin), the lowest z of the non-noise points (of all points when every point is noise) and whether
    every file has ``HeightAboveGround``."""
    from ..preprocessing import lowest_z, point_classes

    xmin = ymin = zmin_clean = zmin_all = np.inf
    all_hag = True
    for item in files:
        for chunk in io.iter_chunks(item.path, chunk_size):
            if not len(chunk):
                continue
            xyz = chunk.xyz
            xmin, ymin = min(xmin, float(xyz[:, 0].min())), min(ymin, float(xyz[:, 1].min()))
            zmin_all = min(zmin_all, float(xyz[:, 2].min()))
            zmin_clean = min(zmin_clean, lowest_z(xyz[:, 2], point_classes(chunk), everything_if_noise=False))
            all_hag = all_hag and "HeightAboveGround" in chunk.attrs
    lowest = zmin_clean if np.isfinite(zmin_clean) else zmin_all
    return {"origin": (xmin, ymin), "lowest": lowest, "all_hag": all_hag}


def _layer_chunk(chunk: PointCloud, names, height_ref: str, lowest: float):
    """(the working classes, height as float64, valid point indices, feature values on them) of an output chunk."""
    cls = np.asarray(chunk.attrs["forestseg_class"])
    if height_ref == "lowest":
        height = chunk.xyz[:, 2] - lowest
    else:
        height = np.asarray(chunk.attrs["HeightAboveGround"], dtype=np.float64)
    valid_idx = np.flatnonzero(np.asarray(chunk.attrs["layer"]) > 0)
    values = {f: np.asarray(chunk.attrs[f])[valid_idx] for f in names}
    return cls, height, valid_idx, values


def tiled_layers(inputs, outputs, out_dir, radius, width=0.5, min_points=AUTO, heights=(0.5, 2.0),
                 height_ref="ground", features=None, asprs_classes=False, *, tile_size=None, buffer=None,
                 workers=None, scheduler=None, work_dir=None, dtm_margin=5.0, n_jobs=1, retries=2,
                 quiet=True, worker_timeout=None):
    """:func:`forestseg.layers.vegetation.vegetation_layers` over many files, tile by tile, in bounded memory.

    The tables equal those of an untiled run over the merged cloud (counts exactly, means to rounding) when
    the heights are tile-invariant: ``height_ref="lowest"`` or files with ``HeightAboveGround``; heights from
    the ground points (a TIN per tile + ``dtm_margin``) agree very closely, CSF (no ground class) does not
    (see :class:`LayersStage`).

    Steps: one streaming pass over the inputs (exact minimum x / y, the vertical slices' origin; the lowest
    non-noise z; whether the files have ``HeightAboveGround``); :func:`run_tiled` with :class:`LayersStage`
    writes one output per input with ``layer``, the height, the features, ``number_of_neighbors`` and the
    working classes (``forestseg_class``, the file's ``classification`` untouched); a streaming pass over the
    outputs sums the tables' accumulators (:class:`forestseg.layers.vegetation.LayerStats`, the code path of the
    untiled run); a last pass rewrites every output (atomically) with ``density_class`` and ``forestseg_class``
    with its layers as ASPRS classes 3 / 4 / 5 (and the file's classification so with ``asprs_classes``) while
    summing the density table. ``out_dir`` (optional) receives the tables, figures, summary and config of
    :func:`forestseg.layers.vegetation.write_outputs`, without ``layers.laz`` (the outputs replace it).

    Parameters
    ----------
    inputs, outputs : lists of paths (LAS/LAZ), one output per input
    out_dir : path or None
        Where the tables, figures, summary and config go (None: nothing but the per-input outputs).
    radius, width, min_points, heights, height_ref, features, asprs_classes
        As :func:`forestseg.layers.vegetation.vegetation_layers`; the radius in metres (the commands derive
        "auto" from the files' survey), min_points "auto" from the vegetation of every input.
    tile_size, buffer, workers, scheduler, work_dir, retries, quiet, worker_timeout
        As :func:`run_tiled`; the buffer is at least the stage's (``max(radius, dtm_margin)`` when heights
        come from ground points, else ``radius``).
    dtm_margin : float, default=5.0
        Margin (m) of ground points around a tile for its height model, when the files lack
        ``HeightAboveGround``.
    n_jobs : int, default=1
        Feature threads per tile task.

    Returns
    -------
    LayersResult
        With ``cloud=None``; ``params["tiling"]`` holds run_tiled's summary and ``files`` the written tables.
    """
    from ..core.errors import EmptyCloudError
    from ..features.geometric import feature_names
    from ..core.fields import InputFieldsKept, kept_fields
    from ..preprocessing import point_classes
    from ..layers.vegetation import (DENSITY_THRESHOLDS, LAYER_FIELDS, MIN_NEIGHBORS, LayerStats, LayersResult,
                                     asprs_classification, check_params, profile_borders, write_outputs)

    radius, width, min_points, heights = check_params(radius, width, min_points, heights, height_ref)
    if radius == AUTO:
        raise InvalidParameterError("tiled_layers: radius auto is derived by the commands; give it in metres")
    names = tuple(feature_names(features))
    check_tiling(tile_size, buffer, workers, scheduler, worker_timeout)  # before the first pass over the data
    paths = [Path(p) for p in inputs]
    outputs = [Path(p) for p in outputs]
    if len(paths) != len(outputs):
        raise InvalidParameterError("tiled_layers: one output per input is needed")
    files = scan_inputs(paths)
    extent = _scan_extent(files)
    margin = 0.0 if extent["all_hag"] else float(dtm_margin)
    stage = LayersStage(float(radius), names, tuple(heights), height_ref, float(extent["lowest"]), margin, n_jobs)
    # a file's own heights are the ones used: only the other fields written need a copy
    written = [*LAYER_FIELDS, *(["HeightAboveLowest"] if height_ref == "lowest" else []), *names]
    kept = InputFieldsKept(kept_fields(paths, written, "layers"))
    summary = run_tiled(stage, paths, outputs, tile_size=tile_size, buffer=buffer, workers=workers,
                        scheduler=scheduler, work_dir=work_dir, retries=retries, quiet=quiet,
                        worker_timeout=worker_timeout, finish=lambda: kept)

    stats = LayerStats(names, width, heights, extent["origin"])
    from ..core.outputs import staged

    for out in outputs:  # inside a CLI transaction the outputs are still temporaries: read those
        for chunk in io.iter_chunks(staged(out), CHUNK_POINTS):
            cls, height, valid_idx, values = _layer_chunk(chunk, names, height_ref, extent["lowest"])
            stats.add(chunk.xyz, cls, height, valid_idx, values)
    source = f"{len(paths)} files" if len(paths) > 1 else str(paths[0])
    if stats.n_vegetation == 0:
        raise EmptyCloudError(f"{source}: no vegetation points (every point is ground or noise)")
    derived = {}
    if min_points == AUTO:
        min_points = derived["layers.min_points"] = stats.min_points()
    height_slices, layers_table, vertical_slices = stats.tables(min_points, source)

    for out in outputs:
        def chunks(out=out):
            for chunk in io.iter_chunks(staged(out), CHUNK_POINTS):
                cls, height, valid_idx, values = _layer_chunk(chunk, names, height_ref, extent["lowest"])
                density_class = stats.point_density(chunk.xyz, cls, height)
                stats.add_density(density_class, cls, height, valid_idx, values)
                layer = np.asarray(chunk.attrs["layer"])
                new = {"density_class": density_class, "forestseg_class": asprs_classification(cls, layer)}
                if asprs_classes:  # the file's classes, not the working ones
                    new["classification"] = asprs_classification(point_classes(chunk), layer)
                yield chunk.with_fields(**new)

        io.write_las_chunks(chunks(), out)
    density = stats.density_table()
    borders_detected = profile_borders(height_slices, names)
    params = {"radius": radius, "width": width, "min_points": min_points, "heights": list(heights),
              "height_ref": height_ref, "features": list(names), "asprs_classes": bool(asprs_classes),
              "min_neighbors": MIN_NEIGHBORS, "density_thresholds": list(DENSITY_THRESHOLDS),
              "source": source, "n_points": stats.n_points, "n_vegetation": stats.n_vegetation,
              "n_valid": stats.n_valid, "inputs": [str(p) for p in paths], "outputs": [str(p) for p in outputs],
              "tiling": {k: v for k, v in summary.items() if v is not None}}
    if derived:
        params["derived"] = derived
    result = LayersResult(height_slices, vertical_slices, layers_table, density, tuple(heights), borders_detected,
                          None, names, params)
    if out_dir is not None:
        result.files = write_outputs(result, out_dir)
    return result
