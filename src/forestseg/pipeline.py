"""`forestseg run`: outliers -> ground -> height -> features and layers -> trees, with GIS outputs and a report.

The user's data is theirs: every input point and field is kept and the vendor classes are not touched;
forestseg's own classes go into ``forestseg_class`` (Classification is rewritten only with
``run.write_classes``, the originals then kept in ``original_classification``). Defaults that depend on the
data (feature radius, slice minimum, raster cell) are derived from it (:func:`derive_defaults`) and written
into the run's ``config.toml`` with the measurements behind them. A stage that cannot make its product is
skipped with a warning; the run goes on and the report and summary say what was skipped and why.

Everything is built in a temporary directory beside the output directory and moved into place at the end,
so a failed run leaves nothing half-written. The folder lists what it wrote in ``.forestseg-run.json``; a
later run replaces only such a folder (with ``overwrite``) and refuses one holding any other file.
"""
from __future__ import annotations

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

from . import _outputs, io
from ._config import AUTO, build, plain, to_toml
from .cloud import PointCloud
from .errors import ForestsegError, InputError, InvalidParameterError
from .gis.crs import crs_mismatch

log = logging.getLogger(__name__)

OUTPUT_FILES = ("cloud.laz", "trees.csv", "trees.gpkg", "chm.tif", "dtm.tif", "report.html", "config.toml")
RUN_MARKER = ".forestseg-run.json"  # the files an earlier run wrote in its folder
NOISE, GROUND, UNCLASSIFIED = 7, 2, 1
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
STAGES = ("read", "outliers", "ground", "height", "features and layers", "trees", "write")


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
    xy = xyz[:, :2] - xyz[:, :2].min(axis=0)
    span = xy.max(axis=0)
    cell = max(1.0, 2.0 * math.sqrt(max(float(span[0] * span[1]), 1e-12) / len(xy)))
    cells = np.floor(xy / cell).astype(np.int64)
    keys = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    area = len(np.unique(keys)) * cell * cell
    density = len(xy) / area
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
    density, spacing = point_density(cloud.xyz)
    platform = config["run"]["platform"]
    if platform == AUTO:
        platform = "als" if density < SPARSE_DENSITY else "dense"
    derived = {"points": len(cloud), "density_per_m2": round(density, 2), "spacing_m": round(spacing, 3),
               "platform": platform}
    if config["features"]["radius"] == AUTO:
        radius = 1.0 if platform == "als" else 0.5
        if radius < 2.0 * spacing:
            radius = next((r for r in SPARSE_RADII if r >= 2.0 * spacing), SPARSE_RADII[-1])
        derived["features.radius"] = radius
    if config["layers"]["min_points"] == AUTO:
        h = height[vegetation & np.isfinite(height)]
        width = config["layers"]["width"]
        slices = max(1.0, (float(h.max()) - float(h.min())) / width) if len(h) else 1.0
        derived["layers.min_points"] = int(np.clip(round(0.1 * len(h) / slices), 10, 1000))
    if config["raster"]["cell"] == AUTO:
        derived["raster.cell"] = next((c for c in RASTER_CELLS if c >= 2.0 * spacing), RASTER_CELLS[-1])
    return derived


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
def _prepare_input(cloud: PointCloud, outliers, action: str, ground, use_existing: bool, dtm_cell: float,
                   bar: _Bar):
    """One input: forestseg's classes (vendor noise and ground kept, isolated points 7, ground from the file or
    CSF) and its height above ground. Ground is decided per input: one classified file does not make the
    others classified."""
    from .preprocessing import NOISE_CLASSES, classify_ground, classify_outliers, normalize_height

    original = np.asarray(cloud.attrs["classification"]) if "classification" in cloud.attrs else None
    work = (original.astype(np.uint8) if original is not None else np.full(len(cloud), UNCLASSIFIED, np.uint8))
    cloud = cloud.with_fields(classification=work)
    bar.stage("outliers")
    n_flagged = 0
    if outliers is not None and len(cloud) > getattr(outliers, "k", 0) + 1:
        flagged = classify_outliers(cloud, outliers)["classification"] == NOISE
        flagged &= ~np.isin(work, NOISE_CLASSES)
        n_flagged = int(flagged.sum())
        if action == "drop":
            cloud, original = cloud.subset(~flagged), (original[~flagged] if original is not None else None)
        else:
            cloud = cloud.with_fields(classification=np.where(flagged, NOISE, cloud["classification"]).astype(np.uint8))
    bar.stage("ground")
    has_ground = bool(np.any(cloud["classification"] == GROUND))
    used = "file" if (use_existing and has_ground) else "csf"
    if used == "csf":
        classified = classify_ground(cloud, ground)
        # the vendor's other classes stay in forestseg_class; only ground / not ground comes from CSF
        cls = cloud["classification"].copy()
        cls[cls == GROUND] = UNCLASSIFIED
        cls[classified["classification"] == GROUND] = GROUND
        cloud = cloud.with_fields(classification=cls)
    bar.stage("height")
    cloud = normalize_height(cloud, dtm_cell)
    return cloud, original, {"outliers_flagged": n_flagged, "ground_from": used}


MAX_RASTER_CELLS = 200_000_000  # CHM / DTM grids: 1.6 GB of float64 each


def _check_raster(clouds, cell) -> None:
    """Refuse a raster cell that makes the CHM / DTM grids too large, before the stages run."""
    if not isinstance(cell, (int, float)) or isinstance(cell, bool):
        return  # "auto": derived later from the point spacing (at least 0.25 m), checked again then
    lo = np.min([c.xyz[:, :2].min(axis=0) for c in clouds], axis=0)
    hi = np.max([c.xyz[:, :2].max(axis=0) for c in clouds], axis=0)
    cells = float(np.prod(np.floor((hi - lo) / float(cell)) + 1))
    if cells > MAX_RASTER_CELLS:
        raise InvalidParameterError(f"raster.cell {cell:g} m over {hi[0] - lo[0]:.6g} x {hi[1] - lo[1]:.6g} m makes "
                                    f"about {cells:.3g} cells (at most {MAX_RASTER_CELLS:.3g}); use a larger cell")


def run(inputs, out_dir, config: dict, given: set = frozenset(), reference=None, overwrite: bool = False,
        quiet: bool = False, keep=()) -> dict:
    """Run the whole chain on `inputs` and write every product into `out_dir`. Returns a summary.

    `config` is a resolved configuration (:func:`forestseg._config.load_config`); its "auto" values are
    derived from the data. `keep`: names of entries of `out_dir` that are part of the result set but written
    by the caller (the demo's ``input`` folder); they stay in the folder.
    """
    from .layers import vegetation_layers
    from .trees import segment_trees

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
        bar.bar.total = 3 * len(inputs) + 4  # read, 3 stages per input, layers, trees, write
        bar.stage("read")
        clouds = [io.read(p).check(min_points=3) for p in inputs]
        _check_raster(clouds, config["raster"]["cell"])
        coarse = {}
        if ("ground", "cloth_resolution") not in given:
            resolution = cloth_resolution(clouds, ground_algorithm.cloth_resolution)
            if resolution != ground_algorithm.cloth_resolution:
                ground_algorithm = ground_algorithm.replace(cloth_resolution=resolution)
                coarse["ground.cloth_resolution"] = resolution
        prepared, originals, per_input = [], [], []
        for cloud in clouds:
            work, original, facts = _prepare_input(cloud, outliers, config["outliers"]["action"], ground_algorithm,
                                                   config["ground"]["use_existing"], config["ground"]["dtm_cell"],
                                                   bar)
            prepared.append(work)
            originals.append(original)
            per_input.append({"input": str(cloud.source), **facts})
        cloud = _merge(prepared)
        original = (np.concatenate(originals) if all(o is not None for o in originals) else None)
        cls = cloud["classification"]
        height = np.asarray(cloud["HeightAboveGround"], dtype=np.float64)
        vegetation = ~np.isin(cls, (NOISE, 18, GROUND))
        derived = {**derive_defaults(cloud, height, vegetation, config), **coarse}
        resolved = _apply(config, derived)
        _check_raster(clouds, resolved["raster"]["cell"])
        counts = {"points": len(cloud), "noise": int(np.count_nonzero(np.isin(cls, (NOISE, 18)))),
                  "ground": int(np.count_nonzero(cls == GROUND))}

        bar.stage("features and layers")
        layers = None
        lc, fc = resolved["layers"], resolved["features"]
        try:
            layers = vegetation_layers(cloud, fc["radius"], width=lc["width"], min_points=lc["min_points"],
                                       heights=tuple(lc["heights"]), height_ref=lc["height_ref"],
                                       features=fc["features"], asprs_classes=False, quiet=True)
            n_slices = len(layers.height_slices["z_min"])
            if n_slices < 3:
                log.warning("layers: only %d height slice(s) hold %d points: the profiles are thin "
                            "(lower layers.min_points)", n_slices, lc["min_points"])
            cloud = layers.cloud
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
            files = _files_in(work) + [f for k in keep for f in
                                       ([k] if (out_dir / k).is_file() else
                                        [str(Path(k) / g) for g in _files_in(out_dir / k)]
                                        if (out_dir / k).is_dir() else [])]
            (work / RUN_MARKER).write_text(json.dumps({"files": sorted(files)}, indent=1))
            _outputs.replace_dir(work, out_dir, keep)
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


def _output_cloud(cloud: PointCloud, original, layers, write_classes: bool) -> PointCloud:
    """The cloud as written: the input's fields and classes, forestseg's results in fields of their own."""
    from .layers import asprs_classification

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
    from . import report
    from .layers import write_outputs
    from .trees import TABLE_FIELDS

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
    signal = ~np.isin(cloud["classification"], (NOISE, 18))
    chm = report.chm_grid(cloud.xyz[signal], cloud["HeightAboveGround"][signal], cell, extent=extent)
    chm = (np.where(np.isnan(chm[0]), np.nan, np.maximum(chm[0], 0.0)).astype(np.float32), chm[1], chm[2])
    report.write_geotiff(work / "chm.tif", chm[0], chm[1], chm[2], cell, crs)
    ground = cloud["classification"] == GROUND
    if ground.any():
        dtm = report.dtm_grid(cloud.xyz[ground], cell, extent=extent)
        report.write_geotiff(work / "dtm.tif", dtm[0], dtm[1], dtm[2], cell, crs)
    if layers is not None:
        write_outputs(dataclasses.replace(layers, cloud=None), work)  # the points are in cloud.laz
        (work / "layers.config.toml").unlink(missing_ok=True)  # config.toml holds the layer settings
    from . import __version__

    (work / "config.toml").write_text(to_toml({"forestseg_version": __version__, "command": "run", **settings}))
    view_fields = {n: out_cloud[n] for n in ("treeID", "layer", "HeightAboveGround", "forestseg_class",
                                            "classification", *config["features"]["features"])
                   if n in out_cloud.attrs}
    report.write_report(work / "report.html", title="forestseg run", inputs=[str(p) for p in inputs],
                        params=plain(settings), timings=timings, counts=counts, chm=(*chm, cell), trees=table,
                        crowns=crowns, layers_result=layers, loss_curve=info.get("loss_history"),
                        evaluation=evaluation, cloud_view=(out_cloud.xyz, view_fields))
