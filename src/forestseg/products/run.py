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
import os
import shutil
import time
from pathlib import Path

import numpy as np

from .. import io, report
from ..core import limits
from ..core import outputs as output_files
from ..core.cloud import PointCloud
from ..core.fields import settle_inputs, stash_inputs
from ..core.progress import Progress
from ..features.geometric import feature_radius, kernel_threads, written_features
from ..core.errors import EmptyCloudError, ForestsegError, InputError, InvalidParameterError
from ..core.version import __version__
from ..engine.retile import peak_mb
from ..engine.tiling import scan_inputs
from ..gis import crs_wkt, write_geotiff, write_gpkg
from ..gis.crs import crs_mismatch
from ..grid.raster import chm_grid, crown_cells, crown_polygons, grid_extent
from ..io.settings import plain, to_toml
from ..layers.vegetation import (DENSITY_THRESHOLDS, MIN_NEIGHBORS, LayersResult, LayerStats, asprs_classification,
                                 profile_borders, slice_min_points, write_outputs)
from ..preprocessing import (GROUND, NOISE, NOISE_CLASSES, UNCLASSIFIED, IsolatedOutliers, Survey, cloth_for,
                             dtm_grid, flag_outliers, lowest_z, survey, vegetation_classes)
from ..preprocessing.survey import SurveyScan
from ..stages import ClassifyStage, HeightStage, LayersStage, run_whole
from ..report.maps import in_slice, profile_slice
from ..trees import empty_tree_table, segment_trees
from ..trees.columns import stem_positions, written_trees
from .config import AUTO, build
from .stand import area_of, internal_columns, write_stand
from .summary import closing_summary, run_facts

log = logging.getLogger(__name__)

OUTPUT_FILES = ("cloud.laz", "trees.csv", "trees.gpkg", "chm.tif", "dtm.tif", "report.html", "config.toml")
RUN_MARKER = ".forestseg-run.json"  # the files an earlier run wrote in its folder
RASTER_CELLS = (0.25, 0.5, 1.0, 2.0)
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
    output_files.check_writable(out_dir.parent)
    output_files.clean_stale(out_dir.parent)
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
def derive_defaults(decided: Survey, n_points: int, height: np.ndarray, vegetation: np.ndarray, config: dict) -> dict:
    """The values of every "auto" key, from the run's survey and heights, and the measurements behind them.

    * platform: the survey's (:mod:`forestseg.preprocessing.survey`: "als" below 100 points per m², else dense);
    * features.radius: :func:`forestseg.features.geometric.feature_radius` of the survey;
    * layers.min_points: :func:`forestseg.layers.vegetation.slice_min_points` of the vegetation's heights;
    * raster.cell: the smallest of 0.25, 0.5, 1, 2 m that is at least twice the point spacing (fewer
      empty cells: a pit-free CHM).
    """
    derived = derive_from_survey(decided, n_points, config)
    h = height[vegetation & np.isfinite(height)]
    derived.update(derive_min_points(len(h), float(h.min()) if len(h) else 0.0, float(h.max()) if len(h) else 0.0,
                                     config))
    return derived


def derive_from_survey(decided: Survey, n_points: int, config: dict) -> dict:
    """The "auto" keys that the survey decides (all but layers.min_points), see :func:`derive_defaults`."""
    spacing = decided.spacing_m
    derived = {"points": n_points, "density_per_m2": decided.points_per_m2, "spacing_m": spacing,
               "platform": decided.platform, "ground_source": decided.ground}
    if decided.area_m2 is not None:
        derived["area_m2"] = decided.area_m2  # the stand's area
    if config["features"]["radius"] == AUTO:
        derived["features.radius"] = feature_radius(decided.airborne, spacing)
    if config["raster"]["cell"] == AUTO:
        derived["raster.cell"] = next((c for c in RASTER_CELLS if c >= 2.0 * spacing), RASTER_CELLS[-1])
    return derived


def derive_min_points(n_vegetation: int, h_min: float, h_max: float, config: dict) -> dict:
    """layers.min_points when "auto", from the count and height range of the vegetation points."""
    if config["layers"]["min_points"] != AUTO:
        return {}
    return {"layers.min_points": slice_min_points(n_vegetation, h_min, h_max, config["layers"]["width"])}


def apply_derived(config: dict, derived: dict) -> dict:
    resolved = {s: dict(v) for s, v in config.items()}
    for key, value in derived.items():
        if "." in key:
            section, name = key.split(".")
            resolved[section][name] = value
    return resolved


# ----------------------------------------------------------------------------------------------- run
def _prepare_input(cloud: PointCloud, flagged_classes: np.ndarray, stage, action: str, bar: Progress):
    """One input, its outliers flagged (`flagged_classes`): forestseg's classes (the ground of
    :class:`forestseg.stages.ClassifyStage` on the input as one region, as the run's survey decided)."""
    original = np.asarray(cloud.attrs["classification"]) if "classification" in cloud.attrs else None
    bar.stage("outliers, ground")
    values = run_whole(stage, cloud.with_fields(classification=flagged_classes))
    before = original if original is not None else np.full(len(cloud), UNCLASSIFIED, np.uint8)
    flagged = (values["classification"] == NOISE) & ~np.isin(before, NOISE_CLASSES)
    had_ground = bool(np.any(np.where(flagged, 0, before) == GROUND))
    cloud = cloud.with_fields(**values)
    if action == "drop":  # ground ignores noise, so dropping after it is dropping before
        cloud, original = cloud.subset(~flagged), (original[~flagged] if original is not None else None)
    source = stage.survey.ground
    used = {"class 2": "file", "CSF": "csf", "class 2 where present, else CSF": "file" if had_ground else "csf"}
    return cloud, original, {"outliers_flagged": int(flagged.sum()), "ground_from": used.get(source, source)}


MAX_RASTER_CELLS = limits.MAX_RASTER_CELLS


def inputs_name(inputs) -> str:
    """How a message names a run's inputs: the file, or how many there are."""
    return str(inputs[0]) if len(inputs) == 1 else f"{len(inputs)} inputs"


def check_not_all_noise(all_noise: bool, inputs) -> None:
    """Inputs of noise only have nothing to measure: an error (exit 2), not a run of empty products."""
    if all_noise:
        raise EmptyCloudError(f"{inputs_name(inputs)}: every point is noise")


def _check_raster(clouds, cell) -> None:
    """Refuse a raster cell that makes the CHM / DTM grids too large, before the stages run."""
    check_raster_bounds(np.min([c.xyz[:, :2].min(axis=0) for c in clouds], axis=0),
                         np.max([c.xyz[:, :2].max(axis=0) for c in clouds], axis=0), cell)


def check_raster_bounds(lo, hi, cell) -> None:
    if not isinstance(cell, (int, float)) or isinstance(cell, bool):
        return  # "auto": derived later from the point spacing (at least 0.25 m), checked again then
    cells = float(np.prod(np.floor((hi - lo) / float(cell)) + 1))
    if cells > MAX_RASTER_CELLS:
        raise InvalidParameterError(f"raster.cell {cell:g} m over {hi[0] - lo[0]:.6g} x {hi[1] - lo[1]:.6g} m makes "
                                    f"about {cells:.3g} cells (at most {MAX_RASTER_CELLS:.3g}); use a larger cell")


def _found_noise(cloud: PointCloud, classes: np.ndarray) -> np.ndarray:
    """The points `classes` call noise that the file does not."""
    original = np.asarray(cloud.attrs["classification"]) if "classification" in cloud.attrs else 0
    return (classes == NOISE) & ~np.isin(original, NOISE_CLASSES)


def coarse_cloth(ground, coarse) -> tuple:
    """(`coarse`, the run's CSF with the cloth of the area it covers at a time, and the derived key when that
    cloth is coarser than `ground`'s)"""
    changed = coarse.cloth_resolution != ground.cloth_resolution
    return coarse, ({"ground.cloth_resolution": coarse.cloth_resolution} if changed else {})


def classify_stage(outliers, ground, decided: Survey):
    """The run's first stage (:class:`forestseg.stages.ClassifyStage`)."""
    return ClassifyStage(outliers, ground, decided)


def height_stage(config: dict, decided: Survey):
    """The run's second stage (:class:`forestseg.stages.HeightStage`) from the configuration."""
    return HeightStage(decided, config["ground"]["dtm_cell"])


def layers_stage(resolved: dict, lowest: float = 0.0, n_jobs: int = 1):
    """The run's per-point layers (:class:`forestseg.stages.LayersStage`) from the resolved configuration; the
    cloud it sees has heights already (no ground margin). `n_jobs`: the feature kernel's threads (a tile's
    worker has one core's share, the in-memory run every core)."""
    lc, fc = resolved["layers"], resolved["features"]
    return LayersStage(float(fc["radius"]), tuple(fc["features"]), tuple(lc["heights"]), lc["height_ref"],
                       float(lowest), 0.0, n_jobs)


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
    """The :class:`forestseg.layers.vegetation.LayersResult` of the run (no cloud: its points are in the run's clouds),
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

    `config` is a resolved configuration (:func:`forestseg.products.config.load_config`); its "auto" values are
    derived from the data. `keep`: names of entries of `out_dir` that are part of the result set but written
    by the caller (the demo's ``input`` folder); they stay in the folder.

    With any of `tile_size`, `buffer`, `workers`, `scheduler` (as :func:`forestseg.engine.tiling.run_tiled`) the
    same stages run over tiles instead of on the merged inputs in memory: see :func:`run_tiles`.
    """
    with _run_lock(out_dir):  # in memory or over tiles: one run at a time writes these results
        if any(v is not None for v in (tile_size, buffer, workers, scheduler)):
            from .tiled import run_tiles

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
    from ..engine.tiling import lock_work_folder

    root = work_folder(out_dir)
    if root.is_dir() and not (root / WORK_MARKER).exists() and any(root.iterdir()):
        raise InvalidParameterError(f"{root}: holds files forestseg did not write (a run's work folder is "
                                    "replaced); move them or choose another -o")
    if root.exists() and not root.is_dir():
        raise InvalidParameterError(f"{root}: exists and is not a folder (a run's work folder goes there)")
    output_files.check_writable(root.parent)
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
    # read, classes per input, height, layers, trees, write
    bar = Progress(quiet=quiet, label="run", total=len(inputs) + 5)
    with bar:
        bar.stage("read")
        clouds = [io.read(p).check(min_points=3) for p in inputs]
        # an input field forestseg writes too (lidR's treeID) is kept as NAME_input where the run changes it
        stashed = [stash_inputs(c, written_fields(config)) for c in clouds]
        clouds, copies = [s[0] for s in stashed], stashed[0][1]
        _check_raster(clouds, config["raster"]["cell"])
        # outliers first: the survey's test of trees alone looks at the lowest points, which noise would be
        flagged = [flag_outliers(c, outliers) for c in clouds]
        decided = survey(clouds, config["run"]["platform"], config["ground"]["use_existing"],
                         [_found_noise(c, f) for c, f in zip(clouds, flagged)])
        coarse = {}
        if ("ground", "cloth_resolution") not in given:
            ground_algorithm, coarse = coarse_cloth(ground_algorithm, cloth_for(ground_algorithm, clouds))
        classify = classify_stage(None, ground_algorithm, decided)  # the outliers are flagged already
        prepared, originals, per_input = [], [], []
        for cloud, classes in zip(clouds, flagged):
            work, original, facts = _prepare_input(cloud, classes, classify, config["outliers"]["action"], bar)
            prepared.append(work)
            originals.append(original)
            per_input.append({"input": str(cloud.source), **facts})
        check_not_all_noise(all(np.isin(work["classification"], NOISE_CLASSES).all() for work in prepared), inputs)
        bar.stage("height")
        cloud = _merge(prepared)
        # one TIN over the ground of every input: an input's own TIN would extrapolate at its seams
        cloud = cloud.with_fields(**run_whole(height_stage(config, decided), cloud))
        original = (np.concatenate(originals) if all(o is not None for o in originals) else None)
        cls = cloud["classification"]
        height = np.asarray(cloud["HeightAboveGround"], dtype=np.float64)
        vegetation = vegetation_classes(cls)
        derived = {**derive_defaults(decided, len(cloud), height, vegetation, config), **coarse}
        resolved = apply_derived(config, derived)
        _check_raster(clouds, resolved["raster"]["cell"])
        counts = {"points": len(cloud), "noise": int(np.count_nonzero(np.isin(cls, NOISE_CLASSES))),
                  "ground": int(np.count_nonzero(cls == GROUND))}

        bar.stage("features and layers")
        layers = None
        lc, fc = resolved["layers"], resolved["features"]
        # the layers stage on the whole cloud as one region, the tables from its accumulators (as over tiles)
        lowest = lowest_z(cloud.xyz[:, 2], cls) if lc["height_ref"] == "lowest" else 0.0
        values = run_whole(layers_stage(resolved, lowest, kernel_threads()), cloud)
        values.pop("forestseg_class")  # unchanged: the cloud has ground classes and heights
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
            cloud, table, info = segment_trees(cloud, tree_algorithm, return_info=True, survey=decided)
        except ForestsegError as error:
            skipped["trees"] = str(error)
            log.warning("trees skipped: %s", error)
        counts["trees"] = 0 if table is None else len(table["treeID"])
        counts["small_crown_points"] = int(info.get("n_small_crown_points_dropped", 0))

        evaluation = None
        if reference:
            from ..evaluation.matching import TREE_LISTS, evaluate_cloud

            try:
                evaluation = evaluate_cloud(cloud, reference, positions=Path(reference).suffix.lower() in TREE_LISTS)
            except ForestsegError as error:
                if "treeID" not in cloud.attrs:
                    skipped["evaluation"] = str(error)
                    log.warning("evaluation skipped: %s", error)
                else:
                    raise

        bar.stage("write")
        out_cloud = _output_cloud(cloud, original, layers, resolved["run"]["write_classes"])
        # the feature fields as written (float32 by default): the tables above were summed from the float64 values
        features = {f: out_cloud[f] for f in resolved["features"]["features"] if f in out_cloud.attrs}
        out_cloud = settle_inputs(out_cloud.with_fields(**written_features(features, resolved["features"]["dtype"])),
                                  copies, "run")
        settings = {"inputs": [str(p) for p in inputs], **resolved,
                    "derived": {**derived, "inputs": per_input},
                    **({"skipped": skipped} if skipped else {})}
        if reference:
            settings["reference"] = str(Path(reference).resolve())
        work = output_files.temp_dir(out_dir)  # beside the output folder: the final renames stay on one file system
        try:
            _write_products(out_cloud, cloud, table, info, layers, evaluation, work, resolved, settings,
                            bar.timings, counts, inputs)
            finish_folder(work, out_dir, keep)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    elapsed = round(time.perf_counter() - start, 1)
    for line in closing_summary(out_dir, counts, run_facts(settings["derived"], resolved, layers, skipped, counts),
                                elapsed):
        log.info("%s", line)
    return {"out_dir": str(out_dir), "timings": bar.timings, "counts": counts, "derived": derived,
            "skipped": skipped, "report": str(out_dir / "report.html"), "time_s": elapsed}


def finish_folder(work: Path, out_dir: Path, keep) -> None:
    """List the run's files (with the caller's `keep` entries) in its marker and move `work` into place."""
    files = _files_in(work) + [f for k in keep for f in
                               ([k] if (out_dir / k).is_file() else
                                [str(Path(k) / g) for g in _files_in(out_dir / k)]
                                if (out_dir / k).is_dir() else [])]
    (work / RUN_MARKER).write_text(json.dumps({"files": sorted(files)}, indent=1))
    output_files.replace_dir(work, out_dir, keep)


def written_fields(config: dict) -> tuple:
    """The point fields a run writes (an input's field of such a name is kept as NAME_input)."""
    return ("treeID", "HeightAboveGround", "forestseg_class", "layer", "density_class", "original_classification",
            *config["features"]["features"])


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


def rounded_table(table: dict) -> dict:
    """Tree table to the centimetre (float32 heights would print as 30.309999465942383)."""
    return {k: (np.round(np.asarray(v, dtype=np.float64), 2) if np.asarray(v).dtype.kind == "f" else v)
            for k, v in table.items()}


def write_trees(work: Path, table: dict, crowns, crs) -> None:
    """trees.csv and trees.gpkg (points at the stems, with the apex columns; crown polygons) of the table."""
    written = written_trees(table)
    io.write_table_csv(written, work / "trees.csv")
    write_gpkg(work / "trees.gpkg", {"trees": {"geometry": stem_positions(written), **written},
                                     **({"crowns": crowns} if crowns else {})}, crs)


def _write_products(out_cloud, cloud, table, info, layers, evaluation, work: Path, config, settings, timings,
                    counts, inputs):
    crs = crs_wkt(cloud.header) if cloud.header is not None else None
    io.write(out_cloud, work / "cloud.laz")
    if table is None:
        table = empty_tree_table()
    table = rounded_table(table)
    crowns = crown_polygons(cloud.xyz[:, :2], np.asarray(out_cloud["treeID"]))
    write_trees(work, table, crowns, crs)
    cell = config["raster"]["cell"]
    extent = grid_extent(cloud.xyz[:, :2], cell)  # CHM and DTM on one grid
    signal = ~np.isin(cloud["classification"], NOISE_CLASSES)
    chm = chm_grid(cloud.xyz[signal], cloud["HeightAboveGround"][signal], cell, extent=extent,
                          fill_passes=CHM_FILL_PASSES)
    chm = (np.where(np.isnan(chm[0]), np.nan, np.maximum(chm[0], 0.0)).astype(np.float32), chm[1], chm[2])
    write_geotiff(work / "chm.tif", chm[0], chm[1], chm[2], cell, crs)
    ground = cloud["classification"] == GROUND
    dtm = None
    if ground.any():
        dtm = dtm_grid(cloud.xyz[ground], cell, extent=extent)
        write_geotiff(work / "dtm.tif", dtm[0], dtm[1], dtm[2], cell, crs)
    stand = write_stand(work, table, area_of(settings["derived"]), chm[0])
    profile_png = None
    if layers is not None:
        written = write_outputs(dataclasses.replace(layers, cloud=None), work)  # the points are in cloud.laz
        profile_png = written["profile.png"].read_bytes()
        (work / "layers.config.toml").unlink(missing_ok=True)  # config.toml holds the layer settings

    (work / "config.toml").write_text(to_toml({"forestseg_version": __version__, "command": "run", **settings,
                                               "results": counts}))
    view_fields = {n: out_cloud[n] for n in ("treeID", "layer", "HeightAboveGround", "forestseg_class",
                                            "classification", *config["features"]["features"])
                   if n in out_cloud.attrs}
    cells = crown_cells(cloud.xyz[:, :2], cloud["HeightAboveGround"], out_cloud["treeID"], extent, cell)
    spec = profile_slice(cloud.xyz[:, :2].min(axis=0), cloud.xyz[:, :2].max(axis=0))
    side = _profile_points(out_cloud.xyz, out_cloud["forestseg_class"], spec)
    report.write_report(work / "report.html", title="forestseg run", inputs=[str(p) for p in inputs],
                        params=plain(settings), timings=timings, counts=counts, chm=(*chm, cell),
                        trees=internal_columns(table),
                        crowns=crowns, layers_result=layers, loss_curve=info.get("loss_history"),
                        evaluation=evaluation, cloud_view=(out_cloud.xyz, view_fields), stand=stand,
                        facts=run_facts(settings["derived"], config, layers, settings.get("skipped", {}), counts),
                        dtm=(*dtm, cell) if dtm is not None else None, crown_cells=cells,
                        profile={"slice": spec, **side}, profile_png=profile_png)


PROFILE_POINTS = 80_000  # the report's side profile strip draws at most this many points


def _profile_points(xyz, cls, spec, step: int = 1) -> dict:
    """The points of the side profile's slice (every `step`-th, at most :data:`PROFILE_POINTS`)."""
    inside = np.flatnonzero(in_slice(xyz, spec))[::step]
    inside = inside[::max(1, -(-len(inside) // PROFILE_POINTS))]
    return {"xyz": np.asarray(xyz)[inside], "class": np.asarray(cls)[inside]}


# ----------------------------------------------------------------------------------------------- over tiles
TILED_CLOUDS = "clouds"  # a tiled run writes the cloud of each input as clouds/NAME
# TIN nodes taken around a tile for its DTM cells: the TIN's edge (and the nearest-node fill outside the
# nodes' hull) stays that far from them (with 5 m, 2 of 5772 cells of the test's DTM differed, by 9 cm)
DTM_MARGIN = 10.0
CHM_FILL_PASSES = 2  # chm.tif's gap filling (forestseg.grid.raster.chm_grid), in memory and over tiles


def scan_files(files, chunk_points: int, platform, use_existing: bool, outliers=None, client=None,
               retries: int = 2, scheduler=None, worker_timeout: float = 120.0) -> dict:
    """The inputs' exact bounds, their points and those the files do not call noise (``signal_points``), and the
    run's survey (:class:`~forestseg.preprocessing.survey.SurveyScan`, as the in-memory run measures it, the
    outliers flagged chunk by chunk where the test of trees alone needs the lowest points), streamed: one pass
    over the points, on the workers of `client` (ranges of each file) or here. The density grid is laid on the
    headers' bounds; a header whose bounds are not the points' exact ones costs a second pass."""
    lo = np.min([f.bounds[:2] for f in files], axis=0).astype(np.float64)
    hi = np.max([f.bounds[2:] for f in files], axis=0).astype(np.float64)
    jobs = {f"scan-{i}-{a}": {"file": i, "path": item.path, "start": a, "stop": b, "n_inputs": len(files),
                              "lo": lo, "hi": hi, "chunk_points": chunk_points, "outliers": outliers}
            for i, item in enumerate(files) for a, b in _scan_ranges(item.n_points, chunk_points)}
    for _ in range(2):
        merged = {"scan": None, "lo": np.full(2, np.inf), "hi": np.full(2, -np.inf), "worker_peak_mb": 0.0}

        def fold(part, merged=merged):  # in job order, each part dropped once merged (they hold the cell bitmaps)
            merged["lo"], merged["hi"] = np.minimum(merged["lo"], part["lo"]), np.maximum(merged["hi"], part["hi"])
            merged["worker_peak_mb"] = max(merged["worker_peak_mb"], part["worker_peak_mb"])
            if merged["scan"] is None:
                merged["scan"] = part["scan"]
            else:
                merged["scan"].merge(part["scan"])

        if client is None:
            for job in jobs.values():
                fold(scan_part(job))
        else:
            from ..engine.tiling import run_on_cluster

            run_on_cluster(client, scan_part, jobs, retries, scheduler, worker_timeout, fold=fold)
        if np.array_equal(merged["lo"], lo) and np.array_equal(merged["hi"], hi):
            break
        lo, hi = merged["lo"], merged["hi"]
        for job in jobs.values():
            job.update(lo=lo, hi=hi)
    n = sum(item.n_points for item in files)
    return {"lo": lo, "hi": hi, "points": n, "signal_points": merged["scan"].n_signal,
            "survey": merged["scan"].survey(platform, use_existing), "worker_peak_mb": merged["worker_peak_mb"]}


SCAN_CHUNKS = 4  # chunks of a file per scanning task


def _scan_ranges(n_points: int, chunk_points: int):
    step = SCAN_CHUNKS * chunk_points
    return [(a, min(a + step, n_points)) for a in range(0, max(n_points, 1), step)]


def scan_part(job: dict) -> dict:
    """One task of :func:`scan_files`: a range of one input's points, in chunks (the chunks of a whole-file
    scan: the outliers are judged per chunk)."""
    scan = SurveyScan(job["lo"], job["hi"], job["n_inputs"])
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    # the classes are all the scan reads of a point besides its coordinates
    for chunk in io.iter_chunks(job["path"], job["chunk_points"], job["start"], job["stop"], ("classification",)):
        if len(chunk):  # a column at a time: numpy reduces a contiguous column many times faster than an axis
            x, y = np.ascontiguousarray(chunk.xyz[:, 0]), np.ascontiguousarray(chunk.xyz[:, 1])
            lo, hi = np.minimum(lo, [x.min(), y.min()]), np.maximum(hi, [x.max(), y.max()])
        classes = np.asarray(chunk.attrs.get("classification", np.zeros(len(chunk), np.uint8)))
        has_height = "HeightAboveGround" in chunk.header.point_format.dimension_names
        found = None  # the lowest points are looked at only where the chunk has no ground and no heights
        if not (has_height or np.any(classes == GROUND)):
            found = _found_noise(chunk, flag_outliers(chunk, job["outliers"]))
        scan.add(job["file"], chunk.xyz, classes, has_height, found)
    return {"scan": scan, "lo": lo, "hi": hi, "worker_peak_mb": peak_mb()}


def survey_files(paths, platform=AUTO, use_existing: bool = True, chunk_points: int = 1_000_000) -> Survey:
    """The survey of LAS/LAZ files, streamed (as :func:`run_tiles` makes it before any tile runs)."""
    return scan_files(scan_inputs([Path(p) for p in paths]), chunk_points, platform, use_existing,
                 IsolatedOutliers())["survey"]
