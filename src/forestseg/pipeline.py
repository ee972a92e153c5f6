"""`forestseg run`: outliers -> ground -> height -> features and layers -> trees, with GIS outputs and a report.

The user's data is theirs: every input point and field is kept and the vendor classes are not touched;
forestseg's own classes go into ``forestseg_class`` (Classification is rewritten only with
``run.write_classes``, the originals then kept in ``original_classification``). Defaults that depend on the
data (feature radius, slice minimum, raster cell) are derived from it (:func:`derive_defaults`) and written
into the run's ``config.toml`` with the measurements behind them. A stage that cannot make its product is
skipped with a warning; the run goes on and the report and summary say what was skipped and why.

The same stages (:mod:`forestseg.stages`) run in memory on the merged inputs (:func:`run`) or tile by tile on
Dask (:func:`run_tiles`, with a tiling option).

Everything is built in a temporary directory beside the output directory and moved into place at the end,
so a failed run leaves nothing half-written. The folder lists what it wrote in ``.forestseg-run.json``; a
later run replaces only such a folder (with ``overwrite``) and refuses one holding any other file.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__, _outputs, io, limits, report
from ._config import AUTO, build, plain, to_toml
from .cloud import PointCloud
from .errors import EmptyCloudError, ForestsegError, InputError, InvalidParameterError
from .gis.crs import crs_mismatch
from .layers import (DENSITY_THRESHOLDS, MIN_NEIGHBORS, LayerStats, LayersResult, asprs_classification,
                     profile_borders, write_outputs)
from .preprocessing import GROUND, NOISE, NOISE_CLASSES, UNCLASSIFIED, lowest_per_cell, vegetation_mask
from .raster import dtm_grid, fill_gaps
from .stages import Chain, ClassifyStage, HeightStage, LayersStage, TreesStage, run_whole
from .tiling import check_tiling, run_tiled, scan_inputs
from .trees import TABLE_FIELDS, segment_trees, tree_table

log = logging.getLogger(__name__)

OUTPUT_FILES = ("cloud.laz", "trees.csv", "trees.gpkg", "chm.tif", "dtm.tif", "report.html", "config.toml")
RUN_MARKER = ".forestseg-run.json"  # the files an earlier run wrote in its folder
SPARSE_DENSITY = 100.0  # points per m2: below it, a cloud is sparse airborne data (feature radius 1 m)
RASTER_CELLS = (0.25, 0.5, 1.0, 2.0)
SPARSE_RADII = (1.5, 2.0, 3.0, 5.0)  # feature radii for clouds sparser than the paper's ALS
# CSF's time grows faster than its number of cloth nodes (on the 1.85 km2 Flanders SA1 area: 38 k nodes 6 s,
# 116 k nodes 58 s, 205 k nodes 218 s); a cloud spread over a large area gets a coarser cloth
CLOTH_NODES = 40_000


def cloth_resolution(clouds, resolution: float) -> float:
    """`resolution`, or the coarser multiple of 0.5 m that keeps the cloth of the largest input's bounding box
    within :data:`CLOTH_NODES` nodes."""
    area = max(float(np.prod(np.ptp(c.xyz[:, :2], axis=0))) for c in clouds)
    needed = math.ceil(2.0 * math.sqrt(area / CLOTH_NODES)) / 2.0
    return max(resolution, needed)
STAGES = ("read", "outliers, ground", "height", "features and layers", "trees", "write")


def _merge(clouds: list[PointCloud]) -> PointCloud:
    if len(clouds) == 1:
        return clouds[0]
    first = clouds[0]
    mismatch = crs_mismatch(c.header for c in clouds)
    if mismatch:
        raise InputError(f"{clouds[mismatch[1]].source}: its CRS differs from that of {clouds[mismatch[0]].source}")
    common = set.intersection(*(set(c.attrs) for c in clouds))
    attrs = {n: np.concatenate([c.attrs[n] for c in clouds]) for n in first.attrs if n in common}
    return PointCloud(np.vstack([c.xyz for c in clouds]), attrs, first.header, first.source)


def _files_in(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if not p.is_dir() or p.is_symlink())


def check_out_dir(out_dir, overwrite: bool, inputs=(), keep=()) -> None:
    """Refuse an output folder that holds files no earlier run wrote (all of them are replaced), another
    run's results without `overwrite`, or any of the `inputs` (outside the `keep` entries)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InvalidParameterError(f"{out_dir}: exists and is not a directory")
    kept = [Path(os.path.realpath(out_dir / k)) for k in keep]
    for path in inputs:
        real = Path(os.path.realpath(path))
        if any(k == real or k in real.parents for k in kept):
            continue
        if Path(os.path.realpath(out_dir)) in real.parents:
            raise InvalidParameterError(f"{path}: the input lies in the output folder {out_dir}, whose contents "
                                        "are replaced; choose another output folder")
    _outputs.check_writable(out_dir.parent)
    _outputs.clean_stale(out_dir.parent)
    if not out_dir.is_dir():
        return
    present = [f for f in _files_in(out_dir) if f != RUN_MARKER and f.split(os.sep)[0] not in keep]
    if not present:
        return
    try:
        written = set(json.loads((out_dir / RUN_MARKER).read_text())["files"])
    except (OSError, ValueError, KeyError, TypeError):
        written = set()
    foreign = [f for f in present if f not in written]
    if foreign:
        shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
        raise InvalidParameterError(f"{out_dir}: holds files forestseg run did not write ({shown}); "
                                    "choose an empty or new folder")
    if not overwrite:
        raise InvalidParameterError(f"{out_dir}: holds another run's results ({', '.join(present[:5])}); "
                                    "use --overwrite to replace them")


# ----------------------------------------------------------------------------------------------- derived
def point_density(xyz: np.ndarray) -> tuple[float, float]:
    """(points per m2 of the occupied area, mean point spacing 1/sqrt(density) in m).

    The occupied area is the area of the grid cells holding a point (gaps and an irregular outline do not
    count); the cells are 1 m, or larger where the points are sparser than about one per 4 m2, so that a
    cell is not mistaken for empty between two points."""
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    cell = density_cell(hi - lo, len(xyz))
    return _density(len(xyz), len(occupied_cells(xyz[:, :2], lo, hi, cell)) * cell * cell)


def density_cell(span, n: int) -> float:
    """The cell of :func:`point_density` for `n` points spread over a bounding box of sides `span`."""
    return max(1.0, 2.0 * math.sqrt(max(float(span[0] * span[1]), 1e-12) / n))


def occupied_cells(xy: np.ndarray, lo, hi, cell: float) -> np.ndarray:
    """The keys (unique, sorted) of the `cell`-sized cells from `lo` that hold a point of `xy`; the keys of
    any part of a cloud whose bounds are `lo`, `hi` can be united."""
    cells = np.floor((xy - lo) / cell).astype(np.int64)
    return np.unique(cells[:, 0] * (int(np.floor((hi[1] - lo[1]) / cell)) + 1) + cells[:, 1])


def _density(n: int, area: float) -> tuple[float, float]:
    density = n / area
    return float(density), float(1.0 / math.sqrt(density))


def derive_defaults(cloud: PointCloud, height: np.ndarray, vegetation: np.ndarray, config: dict) -> dict:
    """The values of every "auto" key, measured from the cloud, and the measurements behind them.

    * platform: "als" below :data:`SPARSE_DENSITY` points per m2, else "dense" (ULS, MLS, TLS);
    * features.radius: 1 m for sparse airborne data, 0.5 m for dense data (the vegetation-layer paper's
      choice for ALS and for MLS / ULS), raised to the first of 1.5, 2, 3, 5 m that is at least twice the point
      spacing where the points are sparser still (a sphere must hold a few points for the eigen features);
    * layers.min_points: 10 % of the vegetation points of an average height slice, within [10, 1000] (the
      paper's 1000 suits its dense scans; a sparse or small cloud would keep no slice);
    * raster.cell: the smallest of 0.25, 0.5, 1, 2 m that is at least twice the point spacing (fewer
      empty cells: a pit-free CHM).
    """
    derived = derive_from_density(*point_density(cloud.xyz), len(cloud), config)
    h = height[vegetation & np.isfinite(height)]
    derived.update(derive_min_points(len(h), float(h.min()) if len(h) else 0.0, float(h.max()) if len(h) else 0.0,
                                     config))
    return derived


def derive_from_density(density: float, spacing: float, n_points: int, config: dict) -> dict:
    """The "auto" keys that the point density decides (all but layers.min_points), see :func:`derive_defaults`."""
    platform = config["run"]["platform"]
    if platform == AUTO:
        platform = "als" if density < SPARSE_DENSITY else "dense"
    derived = {"points": n_points, "density_per_m2": round(density, 2), "spacing_m": round(spacing, 3),
               "platform": platform}
    if config["features"]["radius"] == AUTO:
        radius = 1.0 if platform == "als" else 0.5
        if radius < 2.0 * spacing:
            radius = next((r for r in SPARSE_RADII if r >= 2.0 * spacing), SPARSE_RADII[-1])
        derived["features.radius"] = radius
    if config["raster"]["cell"] == AUTO:
        derived["raster.cell"] = next((c for c in RASTER_CELLS if c >= 2.0 * spacing), RASTER_CELLS[-1])
    return derived


def derive_min_points(n_vegetation: int, h_min: float, h_max: float, config: dict) -> dict:
    """layers.min_points when "auto", from the count and height range of the vegetation points."""
    if config["layers"]["min_points"] != AUTO:
        return {}
    slices = max(1.0, (h_max - h_min) / config["layers"]["width"]) if n_vegetation else 1.0
    return {"layers.min_points": int(np.clip(round(0.1 * n_vegetation / slices), 10, 1000))}


def _apply(config: dict, derived: dict) -> dict:
    resolved = {s: dict(v) for s, v in config.items()}
    for key, value in derived.items():
        if "." in key:
            section, name = key.split(".")
            resolved[section][name] = value
    return resolved


# ----------------------------------------------------------------------------------------------- progress
class _Bar:
    """One bar over the run's stages, showing the current one (silent with quiet)."""

    def __init__(self, quiet: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=len(STAGES), disable=quiet or None, file=sys.stderr, leave=False,
                        bar_format="run: {desc:<20} {bar} {n_fmt}/{total_fmt} [{elapsed}]")
        self.timings: dict[str, float] = {}
        self._current, self._start = None, time.perf_counter()

    def stage(self, name: str | None):
        now = time.perf_counter()
        if self._current is not None:
            self.timings[self._current] = round(self.timings.get(self._current, 0.0) + now - self._start, 2)
            self.bar.update(1)
        self._current, self._start = name, now
        if name is not None:
            self.bar.set_description_str(name)

    def close(self):
        self.stage(None)
        self.bar.close()


# ----------------------------------------------------------------------------------------------- run
def _prepare_input(cloud: PointCloud, stage, action: str, bar: _Bar):
    """One input: forestseg's classes (:class:`forestseg.stages.ClassifyStage` on the input as one region).
    Ground is decided per input: one classified file does not make the others classified."""
    original = np.asarray(cloud.attrs["classification"]) if "classification" in cloud.attrs else None
    bar.stage("outliers, ground")
    values = run_whole(stage, cloud)
    before = original if original is not None else np.full(len(cloud), UNCLASSIFIED, np.uint8)
    flagged = (values["classification"] == NOISE) & ~np.isin(before, NOISE_CLASSES)
    had_ground = bool(np.any(np.where(flagged, 0, before) == GROUND))
    cloud = cloud.with_fields(**values)
    if action == "drop":  # ground ignores noise, so dropping after it is dropping before
        cloud, original = cloud.subset(~flagged), (original[~flagged] if original is not None else None)
    used = "file" if (stage.use_existing and had_ground) else "csf"
    return cloud, original, {"outliers_flagged": int(flagged.sum()), "ground_from": used}


MAX_RASTER_CELLS = limits.MAX_RASTER_CELLS


def _check_raster(clouds, cell) -> None:
    """Refuse a raster cell that makes the CHM / DTM grids too large, before the stages run."""
    _check_raster_bounds(np.min([c.xyz[:, :2].min(axis=0) for c in clouds], axis=0),
                         np.max([c.xyz[:, :2].max(axis=0) for c in clouds], axis=0), cell)


def _check_raster_bounds(lo, hi, cell) -> None:
    if not isinstance(cell, (int, float)) or isinstance(cell, bool):
        return  # "auto": derived later from the point spacing (at least 0.25 m), checked again then
    cells = float(np.prod(np.floor((hi - lo) / float(cell)) + 1))
    if cells > MAX_RASTER_CELLS:
        raise InvalidParameterError(f"raster.cell {cell:g} m over {hi[0] - lo[0]:.6g} x {hi[1] - lo[1]:.6g} m makes "
                                    f"about {cells:.3g} cells (at most {MAX_RASTER_CELLS:.3g}); use a larger cell")


def classify_stage(config: dict, outliers, ground):
    """The run's first stage (:class:`forestseg.stages.ClassifyStage`) from the configuration."""
    return ClassifyStage(outliers, ground, config["ground"]["use_existing"])


def height_stage(config: dict):
    """The run's second stage (:class:`forestseg.stages.HeightStage`) from the configuration."""
    return HeightStage(config["ground"]["dtm_cell"])


def layers_stage(resolved: dict, lowest: float = 0.0):
    """The run's per-point layers (:class:`forestseg.stages.LayersStage`) from the resolved configuration; the
    cloud it sees has heights already (no ground margin)."""
    lc, fc = resolved["layers"], resolved["features"]
    return LayersStage(float(fc["radius"]), tuple(fc["features"]), tuple(lc["heights"]), lc["height_ref"],
                       float(lowest), 0.0)


def _valid_values(cloud: PointCloud, features) -> tuple:
    """(indices of the points the layer tables average, each feature's values on them)"""
    valid = np.flatnonzero(np.asarray(cloud["layer"]) > 0)
    return valid, {f: np.asarray(cloud[f])[valid] for f in features}


def layer_tables(stats, min_points: int, source: str) -> tuple:
    """(height slices, layers, vertical slices) of the accumulated points; EmptyCloudError without vegetation."""
    if stats.n_vegetation == 0:
        raise EmptyCloudError(f"{source}: no vegetation points (every point is ground or noise)")
    return stats.tables(min_points, source)


def layers_result(stats, tables, resolved: dict, source: str):
    """The :class:`forestseg.layers.LayersResult` of the run (no cloud: its points are in the run's clouds),
    once the density classes are added to `stats`."""
    lc, fc = resolved["layers"], resolved["features"]
    height_slices, layers_table, vertical_slices = tables
    features = tuple(fc["features"])
    params = {"radius": fc["radius"], "width": lc["width"], "min_points": lc["min_points"],
              "heights": list(lc["heights"]), "height_ref": lc["height_ref"], "features": list(features),
              "asprs_classes": False, "min_neighbors": MIN_NEIGHBORS, "density_thresholds": list(DENSITY_THRESHOLDS),
              "source": source, "n_points": stats.n_points, "n_vegetation": stats.n_vegetation,
              "n_valid": stats.n_valid}
    return LayersResult(height_slices, vertical_slices, layers_table, stats.density_table(), tuple(lc["heights"]),
                        profile_borders(height_slices, features), None, features, params)


def run(inputs, out_dir, config: dict, given: set = frozenset(), reference=None, overwrite: bool = False,
        quiet: bool = False, keep=(), *, tile_size=None, buffer=None, workers=None, scheduler=None,
        keep_work: bool = False, worker_timeout=None) -> dict:
    """Run the whole chain on `inputs` and write every product into `out_dir`. Returns a summary.

    `config` is a resolved configuration (:func:`forestseg._config.load_config`); its "auto" values are
    derived from the data. `keep`: names of entries of `out_dir` that are part of the result set but written
    by the caller (the demo's ``input`` folder); they stay in the folder.

    With any of `tile_size`, `buffer`, `workers`, `scheduler` (as :func:`forestseg.tiling.run_tiled`) the
    same stages run over tiles instead of on the merged inputs in memory: see :func:`run_tiles`.
    """
    with _run_lock(out_dir):  # in memory or over tiles: one run at a time writes these results
        if any(v is not None for v in (tile_size, buffer, workers, scheduler)):
            return run_tiles(inputs, out_dir, config, given, reference=reference, overwrite=overwrite, quiet=quiet,
                             keep=keep, tile_size=tile_size, buffer=buffer, workers=workers, scheduler=scheduler,
                             keep_work=keep_work, worker_timeout=worker_timeout)
        return _run_in_memory(inputs, out_dir, config, given, reference, overwrite, quiet, keep)


WORK_MARKER = ".forestseg-work"  # in a run's work folder: forestseg made it (anything else in it is its own)


def work_folder(out_dir) -> Path:
    """The work folder of the run writing `out_dir`: ``.DIR.forestseg-work`` beside it (tiles, the lock)."""
    out_dir = Path(out_dir)
    return Path(os.path.abspath(out_dir.parent / f".{out_dir.name}.forestseg-work"))


@contextlib.contextmanager
def _run_lock(out_dir):
    """Hold the lock of `out_dir`'s work folder for the run (a second run on it stops at once, exit 2). A
    work folder that forestseg did not make is refused (the run would delete it); one the run leaves
    holding only the lock is removed."""
    from .tiling import lock_work_folder

    root = work_folder(out_dir)
    if root.is_dir() and not (root / WORK_MARKER).exists() and any(root.iterdir()):
        raise InvalidParameterError(f"{root}: holds files forestseg did not write (a run's work folder is "
                                    "replaced); move them or choose another -o")
    if root.exists() and not root.is_dir():
        raise InvalidParameterError(f"{root}: exists and is not a folder (a run's work folder goes there)")
    _outputs.check_writable(root.parent)
    made = [p for p in [root.parent, *root.parent.parents] if not p.exists()]  # folders this run creates
    root.mkdir(parents=True, exist_ok=True)
    (root / WORK_MARKER).touch()
    with lock_work_folder(root):
        try:
            yield root
        finally:
            with contextlib.suppress(OSError):
                if root.is_dir() and {e.name for e in root.iterdir()} <= {WORK_MARKER, "lock"}:
                    shutil.rmtree(root)
                for folder in made:  # a run refused before writing leaves no empty folders behind
                    folder.rmdir()


def _run_in_memory(inputs, out_dir, config, given, reference, overwrite, quiet, keep) -> dict:
    start = time.perf_counter()
    out_dir = Path(out_dir)
    check_out_dir(out_dir, overwrite, [*inputs, *([reference] if reference else [])], keep)
    # every algorithm is built (and so checked) before any data is read
    outliers, ground_algorithm, tree_algorithm = (build(config, "outliers"), build(config, "ground"),
                                                  build(config, "trees"))
    inputs = [Path(p).resolve() for p in inputs]
    skipped: dict[str, str] = {}
    bar = _Bar(quiet)
    try:
        bar.bar.total = len(inputs) + 5  # read, classes per input, height, layers, trees, write
        bar.stage("read")
        clouds = [io.read(p).check(min_points=3) for p in inputs]
        _check_raster(clouds, config["raster"]["cell"])
        coarse = {}
        if ("ground", "cloth_resolution") not in given:
            resolution = cloth_resolution(clouds, ground_algorithm.cloth_resolution)
            if resolution != ground_algorithm.cloth_resolution:
                ground_algorithm = ground_algorithm.replace(cloth_resolution=resolution)
                coarse["ground.cloth_resolution"] = resolution
        classify = classify_stage(config, outliers, ground_algorithm)
        prepared, originals, per_input = [], [], []
        for cloud in clouds:
            work, original, facts = _prepare_input(cloud, classify, config["outliers"]["action"], bar)
            prepared.append(work)
            originals.append(original)
            per_input.append({"input": str(cloud.source), **facts})
        bar.stage("height")
        cloud = _merge(prepared)
        # one TIN over the ground of every input: an input's own TIN would extrapolate at its seams
        cloud = cloud.with_fields(**run_whole(height_stage(config), cloud))
        original = (np.concatenate(originals) if all(o is not None for o in originals) else None)
        cls = cloud["classification"]
        height = np.asarray(cloud["HeightAboveGround"], dtype=np.float64)
        vegetation = ~np.isin(cls, (*NOISE_CLASSES, GROUND))
        derived = {**derive_defaults(cloud, height, vegetation, config), **coarse}
        resolved = _apply(config, derived)
        _check_raster(clouds, resolved["raster"]["cell"])
        counts = {"points": len(cloud), "noise": int(np.count_nonzero(np.isin(cls, NOISE_CLASSES))),
                  "ground": int(np.count_nonzero(cls == GROUND))}

        bar.stage("features and layers")
        layers = None
        lc, fc = resolved["layers"], resolved["features"]
        # the layers stage on the whole cloud as one region, the tables from its accumulators (as over tiles)
        lowest = 0.0
        if lc["height_ref"] == "lowest":  # a low noise point must not shift zero
            clean = ~np.isin(cls, NOISE_CLASSES)
            lowest = float(cloud.xyz[clean, 2].min() if clean.any() else cloud.xyz[:, 2].min())
        values = run_whole(layers_stage(resolved, lowest), cloud)
        values.pop("classification")  # unchanged: the cloud has ground classes and heights
        cloud = cloud.with_fields(**values)
        stats = LayerStats(fc["features"], lc["width"], lc["heights"], tuple(cloud.xyz[:, :2].min(axis=0)))
        height = cloud.xyz[:, 2] - lowest if lc["height_ref"] == "lowest" else height
        stats.add(cloud.xyz, cls, height, *_valid_values(cloud, fc["features"]))
        try:
            tables = layer_tables(stats, lc["min_points"], str(cloud.source))
            density = stats.point_density(cloud.xyz, cls, height)
            stats.add_density(density, cls, height, *_valid_values(cloud, fc["features"]))
            cloud = cloud.with_fields(density_class=density)
            layers = layers_result(stats, tables, resolved, str(cloud.source))
            n_slices = len(layers.height_slices["z_min"])
            if n_slices < 3:
                log.warning("layers: only %d height slice(s) hold %d points: the profiles are thin "
                            "(lower layers.min_points)", n_slices, lc["min_points"])
        except ForestsegError as error:
            skipped["layers"] = str(error)
            log.warning("layers skipped: %s", error)

        bar.stage("trees")
        table, info = None, {}
        try:
            cloud, table, info = segment_trees(cloud, tree_algorithm, return_info=True)
        except ForestsegError as error:
            skipped["trees"] = str(error)
            log.warning("trees skipped: %s", error)
        counts["trees"] = 0 if table is None else len(table["treeID"])

        evaluation = None
        if reference:
            from .evaluation import evaluate_cloud

            try:
                evaluation = evaluate_cloud(cloud, reference, positions=Path(reference).suffix.lower() == ".csv")
            except ForestsegError as error:
                if "treeID" not in cloud.attrs:
                    skipped["evaluation"] = str(error)
                    log.warning("evaluation skipped: %s", error)
                else:
                    raise

        bar.stage("write")
        out_cloud = _output_cloud(cloud, original, layers, resolved["run"]["write_classes"])
        settings = {"inputs": [str(p) for p in inputs], **resolved,
                    "derived": {**derived, "inputs": per_input},
                    **({"skipped": skipped} if skipped else {})}
        if reference:
            settings["reference"] = str(Path(reference).resolve())
        work = _outputs.temp_dir(out_dir)  # beside the output folder: the final renames stay on one file system
        try:
            _write_products(out_cloud, cloud, table, info, layers, evaluation, work, resolved, settings,
                            bar.timings, counts, inputs)
            _finish(work, out_dir, keep)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    finally:
        bar.close()
    elapsed = round(time.perf_counter() - start, 1)
    layer_text = ("skipped (" + skipped["layers"] + ")" if "layers" in skipped else
                  f"{len(layers.height_slices['z_min'])} height slices, borders "
                  f"{', '.join(f'{b:g}' for b in layers.borders_fixed)} m")
    log.info("%d points, %d trees; layers: %s; %.1f s", len(cloud), counts["trees"], layer_text, elapsed)
    log.info("derived: platform %s (%.1f points/m2), feature radius %g m, slice minimum %s points, cell %g m",
             derived["platform"], derived["density_per_m2"], resolved["features"]["radius"],
             resolved["layers"]["min_points"], resolved["raster"]["cell"])
    for stage, why in skipped.items():
        log.warning("skipped %s: %s", stage, why)
    log.info("results in %s (report: %s)", out_dir, out_dir / "report.html")
    return {"out_dir": str(out_dir), "timings": bar.timings, "counts": counts, "derived": derived,
            "skipped": skipped, "report": str(out_dir / "report.html"), "time_s": elapsed}


def _finish(work: Path, out_dir: Path, keep) -> None:
    """List the run's files (with the caller's `keep` entries) in its marker and move `work` into place."""
    files = _files_in(work) + [f for k in keep for f in
                               ([k] if (out_dir / k).is_file() else
                                [str(Path(k) / g) for g in _files_in(out_dir / k)]
                                if (out_dir / k).is_dir() else [])]
    (work / RUN_MARKER).write_text(json.dumps({"files": sorted(files)}, indent=1))
    _outputs.replace_dir(work, out_dir, keep)


def _output_cloud(cloud: PointCloud, original, layers, write_classes: bool) -> PointCloud:
    """The cloud as written: the input's fields and classes, forestseg's results in fields of their own."""
    layer = np.asarray(cloud.attrs.get("layer", np.zeros(len(cloud), np.uint8)))
    ours = asprs_classification(np.asarray(cloud["classification"]), layer).astype(np.uint8)
    fields = {"forestseg_class": ours, "layer": layer.astype(np.uint8),
              "treeID": np.asarray(cloud.attrs.get("treeID", np.zeros(len(cloud), np.int32)))}
    attrs = dict(cloud.attrs)
    attrs.pop("classification")
    if write_classes:
        fields["classification"] = ours
        if original is not None:
            fields["original_classification"] = original.astype(np.uint8)
    elif original is not None:
        fields["classification"] = original
    return PointCloud(cloud.xyz, {**attrs, **fields}, cloud.header, cloud.source)


def _rounded(table: dict) -> dict:
    """Tree table to the centimetre (float32 heights would print as 30.309999465942383)."""
    return {k: (np.round(np.asarray(v, dtype=np.float64), 2) if np.asarray(v).dtype.kind == "f" else v)
            for k, v in table.items()}


def _write_products(out_cloud, cloud, table, info, layers, evaluation, work: Path, config, settings, timings,
                    counts, inputs):
    crs = report.crs_wkt(cloud.header) if cloud.header is not None else None
    io.write(out_cloud, work / "cloud.laz")
    if table is None:
        table = {name: np.zeros(0, np.int32 if name in ("treeID", "n_points") else np.float64) for name in TABLE_FIELDS}
    table = _rounded(table)
    io.write_table_csv(table, work / "trees.csv")
    crowns = report.crown_polygons(cloud.xyz[:, :2], np.asarray(out_cloud["treeID"]))
    report.write_gpkg(work / "trees.gpkg", {"trees": table, **({"crowns": crowns} if crowns else {})}, crs)
    cell = config["raster"]["cell"]
    extent = report.grid_extent(cloud.xyz[:, :2], cell)  # CHM and DTM on one grid
    signal = ~np.isin(cloud["classification"], NOISE_CLASSES)
    chm = report.chm_grid(cloud.xyz[signal], cloud["HeightAboveGround"][signal], cell, extent=extent,
                          fill_passes=CHM_FILL_PASSES)
    chm = (np.where(np.isnan(chm[0]), np.nan, np.maximum(chm[0], 0.0)).astype(np.float32), chm[1], chm[2])
    report.write_geotiff(work / "chm.tif", chm[0], chm[1], chm[2], cell, crs)
    ground = cloud["classification"] == GROUND
    if ground.any():
        dtm = report.dtm_grid(cloud.xyz[ground], cell, extent=extent)
        report.write_geotiff(work / "dtm.tif", dtm[0], dtm[1], dtm[2], cell, crs)
    if layers is not None:
        write_outputs(dataclasses.replace(layers, cloud=None), work)  # the points are in cloud.laz
        (work / "layers.config.toml").unlink(missing_ok=True)  # config.toml holds the layer settings

    (work / "config.toml").write_text(to_toml({"forestseg_version": __version__, "command": "run", **settings}))
    view_fields = {n: out_cloud[n] for n in ("treeID", "layer", "HeightAboveGround", "forestseg_class",
                                            "classification", *config["features"]["features"])
                   if n in out_cloud.attrs}
    report.write_report(work / "report.html", title="forestseg run", inputs=[str(p) for p in inputs],
                        params=plain(settings), timings=timings, counts=counts, chm=(*chm, cell), trees=table,
                        crowns=crowns, layers_result=layers, loss_curve=info.get("loss_history"),
                        evaluation=evaluation, cloud_view=(out_cloud.xyz, view_fields))


# ----------------------------------------------------------------------------------------------- over tiles
TILED_CLOUDS = "clouds"  # a tiled run writes the cloud of each input as clouds/NAME
# TIN nodes taken around a tile for its DTM cells: the TIN's edge (and the nearest-node fill outside the
# nodes' hull) stays that far from them (with 5 m, 2 of 5772 cells of the test's DTM differed, by 9 cm)
DTM_MARGIN = 10.0
CHM_FILL_PASSES = 2  # chm.tif's gap filling (forestseg.raster.chm_grid), in memory and over tiles


def _scan(files, chunk_points: int) -> dict:
    """One streaming pass over the inputs: the exact bounds and the occupied cells of :func:`point_density`."""
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for item in files:
        for chunk in io.iter_chunks(item.path, chunk_points):
            lo, hi = np.minimum(lo, chunk.xyz[:, :2].min(axis=0)), np.maximum(hi, chunk.xyz[:, :2].max(axis=0))
    n = sum(item.n_points for item in files)
    cell = density_cell(hi - lo, n)
    keys = np.zeros(0, np.int64)
    for item in files:
        for chunk in io.iter_chunks(item.path, chunk_points):
            keys = np.union1d(keys, occupied_cells(chunk.xyz[:, :2], lo, hi, cell))
    density, spacing = _density(n, len(keys) * cell * cell)
    return {"lo": lo, "hi": hi, "points": n, "density": density, "spacing": spacing}


def _cells_of(a0: float, a1: float, origin: float, cell: float, n: int, down: bool = False) -> tuple[int, int]:
    """The cells (first, past the last) of a grid axis whose centres lie in [a0, a1); `down`: the axis counts
    from `origin` towards smaller coordinates (the rows of a north-up grid)."""
    if down:
        first, stop = math.floor((origin - a1) / cell - 0.5) + 1, math.floor((origin - a0) / cell - 0.5) + 1
    else:
        first, stop = math.ceil((a0 - origin) / cell - 0.5), math.ceil((a1 - origin) / cell - 0.5)
    return min(max(first, 0), n), min(max(stop, 0), n)


class _Rasters:
    """The CHM and DTM of a tiled run, fed chunk by chunk on the grid `extent`.

    CHM: the highest height of each cell, then the gap filling on the whole grid: the CHM of the whole cloud,
    as :func:`_write_products` makes it. DTM: the TIN nodes (the lowest ground point of each cell, as
    :func:`forestseg.preprocessing.ground_model` thins), a TIN per tile over the nodes of the tile and
    :data:`DTM_MARGIN` around it, sampled at the cells whose centre the tile's core holds: the whole TIN's
    values away from the nodes' edge; cells farther than the margin from any node stay empty."""

    def __init__(self, extent, cell: float):
        self.xmin, self.ymax, self.rows, self.cols = extent
        self.cell = float(cell)
        self.top = np.full(self.rows * self.cols, -np.inf)
        self.nodes = []

    def add(self, xyz, cls, height) -> None:

        signal = ~np.isin(cls, NOISE_CLASSES) & np.isfinite(height)
        c = np.floor((xyz[signal, 0] - self.xmin) / self.cell).astype(np.int64)
        r = np.floor((xyz[signal, 1] - (self.ymax - self.rows * self.cell)) / self.cell).astype(np.int64)
        keep = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        np.maximum.at(self.top, r[keep] * self.cols + c[keep], height[signal][keep])
        ground = cls == GROUND
        if ground.any():
            self.nodes.append(lowest_per_cell(xyz[ground], self.cell))

    def chm(self) -> np.ndarray:

        chm = self.top.reshape(self.rows, self.cols).copy()
        chm[~np.isfinite(chm)] = np.nan
        chm = fill_gaps(chm, CHM_FILL_PASSES)[::-1]  # row 0 north, as GeoTIFF stores it
        return np.where(np.isnan(chm), np.nan, np.maximum(chm, 0.0)).astype(np.float32)

    def dtm(self, tile_size: float) -> np.ndarray:

        dtm = np.full((self.rows, self.cols), np.nan, np.float32)
        if not self.nodes:
            return dtm
        nodes = lowest_per_cell(np.vstack(self.nodes), self.cell)
        cell, xmin, ymax, m = self.cell, self.xmin, self.ymax, DTM_MARGIN
        for ix in range(math.floor(xmin / tile_size), math.floor((xmin + self.cols * cell) / tile_size) + 1):
            x0, x1 = ix * tile_size, (ix + 1) * tile_size
            c0, c1 = _cells_of(x0, x1, xmin, cell, self.cols)
            near_x = (nodes[:, 0] >= x0 - m) & (nodes[:, 0] <= x1 + m)
            for iy in range(math.floor((ymax - self.rows * cell) / tile_size), math.floor(ymax / tile_size) + 1):
                y0, y1 = iy * tile_size, (iy + 1) * tile_size
                r0, r1 = _cells_of(y0, y1, ymax, cell, self.rows, down=True)
                near = near_x & (nodes[:, 1] >= y0 - m) & (nodes[:, 1] <= y1 + m)
                if c0 < c1 and r0 < r1 and near.any():
                    dtm[r0:r1, c0:c1] = dtm_grid(nodes[near], cell,
                                                 extent=(xmin + c0 * cell, ymax - r0 * cell, r1 - r0, c1 - c0))[0]
        return dtm


def run_tiles(inputs, out_dir, config: dict, given: set = frozenset(), reference=None, overwrite: bool = False,
              quiet: bool = False, keep=(), *, tile_size=None, buffer=None, workers=None, scheduler=None,
              keep_work: bool = False, chunk_points: int = 1_000_000, worker_timeout=None) -> dict:
    """:func:`run` over tiles (:func:`forestseg.tiling.run_tiled`), in memory bounded by the tile for the
    per-point work. Returns a summary like :func:`run`'s.

    Two tiled passes: :class:`~forestseg.stages.ClassifyStage`, :class:`~forestseg.stages.HeightStage` and
    :class:`~forestseg.stages.LayersStage` chained (classes, heights, features, layers), then
    :class:`~forestseg.stages.TreesStage` (trees anchored by their apex, ids unique over tiles and inputs).
    Then streaming passes over their outputs give the layer tables (the additive accumulators of
    :class:`forestseg.layers.LayerStats`), the trees table and crowns (from the points of trees), the
    CHM and DTM (:class:`_Rasters`), the report and the cloud of each input (``clouds/NAME``: every
    input point and field, vendor classes kept unless ``run.write_classes``).

    Equal to the in-memory run where the maths allows: the derived defaults (the density is counted over all
    points), features and layer tables given the same heights, trees whose crowns the buffer holds, the
    CHM, the heights and the DTM away from sparse ground (a TIN over the ground of the tile and its buffer,
    see :class:`~forestseg.stages.HeightStage`). Not equal: outlier thresholds and CSF ground are the tile's
    (see :class:`~forestseg.stages.ClassifyStage`), so classes, and what depends on them, can differ near
    tile borders where the files have no ground class; the tree ids are numbered by tile, not by height. Needs LAS/LAZ inputs with ``outliers.action = "flag"`` and
    ``layers.height_ref = "ground"``; ``reference`` (evaluation) is not available over tiles.
    """
    from tqdm import tqdm

    start = time.perf_counter()
    out_dir = Path(out_dir)
    check_tiling(tile_size, buffer, workers, scheduler, worker_timeout)
    for key, value, why in (("outliers.action", config["outliers"]["action"], "flag"),
                            ("layers.height_ref", config["layers"]["height_ref"], "ground")):
        if value != why:
            raise InvalidParameterError(f"run over tiles: {key} must be {why!r} (a tiled run keeps every point and "
                                        f"measures heights from the ground), got {value!r}")
    if reference:
        raise InvalidParameterError("run over tiles: --reference is not available; evaluate the clouds with "
                                    "`forestseg evaluate` instead")
    check_out_dir(out_dir, overwrite, inputs, keep)
    outliers, ground_algorithm, tree_algorithm = (build(config, "outliers"), build(config, "ground"),
                                                  build(config, "trees"))
    inputs = [Path(p).resolve() for p in inputs]
    names = [p.name for p in inputs]
    if len(set(names)) != len(names):
        raise InvalidParameterError("run over tiles: inputs with the same file name would write the same "
                                    f"{TILED_CLOUDS}/NAME")
    bar = _Bar(quiet)
    skipped: dict[str, str] = {}
    work_root = work_folder(out_dir)
    try:
        bar.bar.total = 6
        bar.stage("scan")
        files = scan_inputs(inputs)
        scan = _scan(files, chunk_points)
        _check_raster_bounds(scan["lo"], scan["hi"], config["raster"]["cell"])
        derived = derive_from_density(scan["density"], scan["spacing"], scan["points"], config)
        resolved = _apply(config, derived)
        _check_raster_bounds(scan["lo"], scan["hi"], resolved["raster"]["cell"])
        lc, fc = resolved["layers"], resolved["features"]
        features = tuple(fc["features"])
        tiling = {"tile_size": tile_size, "buffer": buffer, "workers": workers, "scheduler": scheduler,
                  "quiet": quiet, "worker_timeout": worker_timeout}

        bar.stage("classes, heights, layers")
        prepared = [work_root / "prepared" / n for n in names]
        heights = height_stage(config)
        points = Chain((classify_stage(config, outliers, ground_algorithm), heights, layers_stage(resolved)),
                       rename=(("classification", "forestseg_class"),))
        first = run_tiled(points, inputs, prepared, **tiling)
        bar.stage("trees")
        labelled = [work_root / "labelled" / n for n in names]
        second = run_tiled(TreesStage(tree_algorithm, "forestseg_class"), prepared, labelled,
                           **{**tiling, "tile_size": first["tile_size"]})

        bar.stage("tables")
        stats = LayerStats(features, lc["width"], lc["heights"], tuple(scan["lo"]))
        veg_n, veg_lo, veg_hi = 0, np.inf, -np.inf
        counts = {"points": 0, "noise": 0, "ground": 0}
        trees_parts, flagged = [], []
        cell = resolved["raster"]["cell"]
        extent = report.grid_extent(np.vstack([scan["lo"], scan["hi"]]), cell)  # CHM and DTM on one grid
        rasters = _Rasters(extent, cell)

        def layer_values(chunk):
            cls = np.asarray(chunk["forestseg_class"])
            return (cls, np.asarray(chunk["HeightAboveGround"], dtype=np.float64),
                    *_valid_values(chunk, features))

        for path in tqdm(labelled, desc="tables", disable=quiet or None, file=sys.stderr, unit="file"):
            flagged.append(0)
            for chunk in io.iter_chunks(path, chunk_points):
                cls, height, valid_idx, values = layer_values(chunk)
                stats.add(chunk.xyz, cls, height, valid_idx, values)
                rasters.add(chunk.xyz, cls, height)
                veg = vegetation_mask(cls, height)
                if veg.any():
                    veg_n += int(veg.sum())
                    veg_lo, veg_hi = min(veg_lo, float(height[veg].min())), max(veg_hi, float(height[veg].max()))
                counts["points"] += len(chunk)
                counts["noise"] += int(np.count_nonzero(np.isin(cls, NOISE_CLASSES)))
                counts["ground"] += int(np.count_nonzero(cls == GROUND))
                original = np.asarray(chunk["classification"])
                flagged[-1] += int(np.count_nonzero((cls == NOISE) & ~np.isin(original, NOISE_CLASSES)))
                tree = np.asarray(chunk["treeID"])
                mine = tree > 0
                trees_parts.append((chunk.xyz[mine], height[mine], tree[mine]))
        derived.update(derive_min_points(veg_n, veg_lo, veg_hi, config))
        resolved = _apply(config, derived)
        lc = resolved["layers"]
        layers = None
        source = f"{len(inputs)} files"
        try:
            tables = layer_tables(stats, lc["min_points"], source)
        except ForestsegError as error:
            skipped["layers"] = str(error)
            log.warning("layers skipped: %s", error)
        # the points of trees only: the table and the crown polygons need each tree's points together
        xyz_t, tree_t = np.concatenate([t[0] for t in trees_parts]), np.concatenate([t[2] for t in trees_parts])
        table = tree_table(xyz_t, np.concatenate([t[1] for t in trees_parts]), tree_t)
        crowns = report.crown_polygons(xyz_t[:, :2], tree_t)
        counts["trees"] = len(table["treeID"])
        del trees_parts, xyz_t, tree_t

        bar.stage("rasters")
        chm, dtm = rasters.chm(), rasters.dtm(first["tile_size"])

        bar.stage("write")
        work = _outputs.temp_dir(out_dir)
        try:
            (work / TILED_CLOUDS).mkdir()
            write_classes = resolved["run"]["write_classes"]
            view = []
            step = max(1, scan["points"] // 150_000)  # the report's viewer shows at most 150 000 points
            shown = ("treeID", "layer", "HeightAboveGround", "forestseg_class", "classification", *features)
            for path, name in zip(labelled, names):
                def chunks(path=path):
                    for chunk in io.iter_chunks(path, chunk_points):
                        cls, height, valid_idx, values = layer_values(chunk)
                        ours = asprs_classification(cls, np.asarray(chunk["layer"])).astype(np.uint8)
                        new = {"forestseg_class": ours}
                        if "layers" not in skipped:
                            new["density_class"] = stats.point_density(chunk.xyz, cls, height)
                            stats.add_density(new["density_class"], cls, height, valid_idx, values)
                        if write_classes:
                            new.update(classification=ours, original_classification=np.asarray(chunk["classification"]))
                        chunk = chunk.with_fields(**new)
                        view.append((chunk.xyz[::step], {f: np.asarray(chunk[f])[::step] for f in shown}))
                        yield chunk

                io.write_las_chunks(chunks(), work / TILED_CLOUDS / name)
            if "layers" not in skipped:
                layers = layers_result(stats, tables, resolved, source)
                write_outputs(layers, work)
                (work / "layers.config.toml").unlink(missing_ok=True)  # config.toml holds the layer settings
            settings = {"inputs": [str(p) for p in inputs], **resolved,
                        "derived": {**derived, "inputs": [{"input": str(p), "outliers_flagged": f}
                                                          for p, f in zip(inputs, flagged)]},
                        "tiling": {"tile_size": first["tile_size"], "buffers": [first["buffer"], second["buffer"]],
                                   "tiles": first["tiles"], "workers": workers, "scheduler": scheduler,
                                   "worker_peak_mb": max(first["worker_peak_mb"], second["worker_peak_mb"])},
                        **({"skipped": skipped} if skipped else {})}
            settings["tiling"] = {k: v for k, v in settings["tiling"].items() if v is not None}
            _write_tiled_products(work, table, crowns, chm, dtm, extent, cell, layers, settings, bar.timings,
                                  counts, inputs, view, crs_of=files[0].path)
            _finish(work, out_dir, keep)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    finally:
        bar.close()
    if keep_work:
        log.info("tiles' work folder kept: %s", work_root)
    else:
        shutil.rmtree(work_root, ignore_errors=True)
    elapsed = round(time.perf_counter() - start, 1)
    log.info("%d points in %d tiles of %g m, %d trees; %.1f s", counts["points"], first["tiles"],
             first["tile_size"], counts["trees"], elapsed)
    for stage, why in skipped.items():
        log.warning("skipped %s: %s", stage, why)
    log.info("results in %s (report: %s)", out_dir, out_dir / "report.html")
    return {"out_dir": str(out_dir), "timings": bar.timings, "counts": counts, "derived": derived,
            "skipped": skipped, "report": str(out_dir / "report.html"), "time_s": elapsed,
            "tiling": settings["tiling"]}


def _write_tiled_products(work: Path, table, crowns, chm, dtm, extent, cell, layers, settings, timings, counts,
                          inputs, view_parts, crs_of):
    import laspy


    with laspy.open(crs_of) as reader:
        crs = report.crs_wkt(reader.header)
    table = _rounded(table)
    io.write_table_csv(table, work / "trees.csv")
    report.write_gpkg(work / "trees.gpkg", {"trees": table, **({"crowns": crowns} if crowns else {})}, crs)
    xmin, ymax = extent[0], extent[1]
    report.write_geotiff(work / "chm.tif", chm, xmin, ymax, cell, crs)
    if np.isfinite(dtm).any():
        report.write_geotiff(work / "dtm.tif", dtm, xmin, ymax, cell, crs)
    (work / "config.toml").write_text(to_toml({"forestseg_version": __version__, "command": "run", **settings}))
    xyz = np.concatenate([p[0] for p in view_parts])
    view_fields = {n: np.concatenate([p[1][n] for p in view_parts]) for n in view_parts[0][1]}
    report.write_report(work / "report.html", title="forestseg run (tiles)", inputs=[str(p) for p in inputs],
                        params=plain(settings), timings=timings, counts=counts, chm=(chm, xmin, ymax, cell),
                        trees=table, crowns=crowns, layers_result=layers, cloud_view=(xyz, view_fields))
