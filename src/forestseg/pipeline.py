"""`forestseg run`: outliers -> ground -> height -> features and layers -> trees, with GIS outputs and a report.

Everything is built in a temporary directory beside the output directory and moved into place at the end,
so a failed run leaves nothing half-written. The folder lists what it wrote in ``.forestseg-run.json``; a
later run replaces only such a folder (with ``overwrite``) and refuses one holding any other file.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from . import _outputs, io
from ._config import to_toml
from .cloud import PointCloud
from .errors import InputError, InvalidParameterError

OUTPUT_FILES = ("cloud.laz", "trees.csv", "trees.gpkg", "chm.tif", "dtm.tif", "report.html", "config.toml")
RUN_MARKER = ".forestseg-run.json"  # the files an earlier run wrote in its folder
NOISE, GROUND = 7, 2


def _merge(clouds: list[PointCloud]) -> PointCloud:
    if len(clouds) == 1:
        return clouds[0]
    first = clouds[0]
    for other in clouds[1:]:
        if (first.header is None) != (other.header is None) or (
                first.header is not None and io.crs_key(first.header) != io.crs_key(other.header)):
            raise InputError(f"{other.source}: its CRS differs from that of {first.source}")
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


CSF_KEYS = ("cloth_resolution", "rigidness", "class_threshold", "time_step", "iterations", "slope_smooth")


def outlier_algorithm(method: str, k: int, multiplier: float, radius: float, min_neighbors: int):
    from .preprocessing import RadiusOutliers, StatisticalOutliers

    if method == "statistical":
        return StatisticalOutliers(k=k, multiplier=multiplier)
    if method == "radius":
        return RadiusOutliers(radius=radius, multiplier=multiplier, min_neighbors=min_neighbors)
    raise InvalidParameterError(f"outliers: method must be 'statistical' or 'radius', got {method!r}")


def tree_algorithm(method: str, preset: str, seed: int):
    from .trees import CHMSegmenter, GAESegmenter

    if method == "chm":
        return CHMSegmenter()
    if method == "gae":
        return GAESegmenter(preset=preset, seed=seed)
    raise InvalidParameterError(f"trees: method must be 'gae' or 'chm', got {method!r}")


def _algorithms(config: dict, given: set):
    from .preprocessing import CSF

    o, g, t = config["outliers"], config["ground"], config["trees"]
    outliers = outlier_algorithm(o["method"], o["k"], o["multiplier"], o["radius"], o["min_neighbors"])
    ground = CSF.preset(g["preset"], **{k: g[k] for k in CSF_KEYS if ("ground", k) in given})
    return outliers, ground, tree_algorithm(t["method"], t["preset"], t["seed"])


def run(inputs, out_dir, config: dict, given: set = frozenset(), reference=None, overwrite: bool = False,
        quiet: bool = False, keep=()) -> dict:
    """Run the whole chain on `inputs` and write every product into `out_dir`. Returns a summary.

    `keep`: names of entries of `out_dir` that are part of the result set but written by the caller (the
    demo's ``input`` folder); they stay in the folder."""
    from . import __version__
    from .layers import vegetation_layers
    from .preprocessing import classify_ground, classify_outliers, normalize_height
    from .trees import segment_trees

    out_dir = Path(out_dir)
    check_out_dir(out_dir, overwrite, [*inputs, *([reference] if reference else [])], keep)
    outliers, ground_algorithm, tree_algorithm = _algorithms(config, given)
    timings, counts = {}, {}

    def timed(name, func, *a, **k):
        start = time.perf_counter()
        value = func(*a, **k)
        timings[name] = round(time.perf_counter() - start, 2)
        return value

    def say(message):
        if not quiet:
            print(message, file=sys.stderr)

    clouds = [io.read(p).check(min_points=3) for p in inputs]
    cloud = _merge(clouds)
    counts["points"] = len(cloud)
    say(f"run: {len(cloud)} points from {len(inputs)} file(s)")
    cloud = timed("outliers", classify_outliers, cloud, outliers, action="flag")
    counts["noise"] = int(np.count_nonzero(cloud["classification"] == NOISE))
    has_ground = "classification" in clouds[0].attrs and np.any(clouds[0]["classification"] == GROUND)
    if not (config["ground"]["use_existing"] and has_ground):
        cloud = timed("ground", classify_ground, cloud, ground_algorithm)
    counts["ground"] = int(np.count_nonzero(cloud["classification"] == GROUND))
    cloud = timed("height", normalize_height, cloud, config["ground"]["dtm_cell"])
    say("run: features and layers")
    work = _outputs.temp_dir(out_dir)  # beside the output folder: the final renames stay on one file system
    try:
        lc = config["layers"]
        layers = timed("features and layers", vegetation_layers, cloud, config["features"]["radius"],
                       width=lc["width"], min_points=lc["min_points"], heights=tuple(lc["heights"]),
                       height_ref=lc["height_ref"], features=config["features"]["features"], out_dir=work,
                       asprs_classes=True, quiet=True)
        cloud = layers.cloud
        say("run: trees")
        labelled, table, info = timed("trees", segment_trees, cloud, tree_algorithm, return_info=True)
        cloud = labelled
        counts["trees"] = len(table["treeID"])
        evaluation = None
        if reference:
            from .evaluation import evaluate_cloud

            evaluation = evaluate_cloud(cloud, reference, positions=Path(reference).suffix.lower() == ".csv")
        _write_products(cloud, table, info, layers, evaluation, work, config, timings, counts, inputs, __version__)
        files = _files_in(work) + [f for k in keep for f in
                                   ([k] if (out_dir / k).is_file() else
                                    [str(Path(k) / g) for g in _files_in(out_dir / k)] if (out_dir / k).is_dir()
                                    else [])]
        (work / RUN_MARKER).write_text(json.dumps({"files": sorted(files)}, indent=1))
        _outputs.replace_dir(work, out_dir, keep)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    say(f"run: report at {out_dir / 'report.html'}")
    return {"out_dir": str(out_dir), "timings": timings, "counts": counts,
            "report": str(out_dir / "report.html")}


def _write_products(cloud, table, info, layers, evaluation, work: Path, config, timings, counts, inputs, version):
    from . import report

    crs = report.crs_wkt(cloud.header) if cloud.header is not None else None
    io.write(cloud, work / "cloud.laz")
    io.write_table_csv(table, work / "trees.csv")
    crowns = report.crown_polygons(cloud.xyz[:, :2], cloud["treeID"])
    report.write_gpkg(work / "trees.gpkg", {"trees": table, "crowns": crowns}, crs)
    cell = config["raster"]["cell"]
    extent = report.grid_extent(cloud.xyz[:, :2], cell)  # CHM and DTM on one grid
    signal = cloud["classification"] != NOISE
    chm = report.chm_grid(cloud.xyz[signal], cloud["HeightAboveGround"][signal], cell, extent=extent)
    report.write_geotiff(work / "chm.tif", chm[0], chm[1], chm[2], cell, crs)
    dtm = report.dtm_grid(cloud.xyz[cloud["classification"] == GROUND], cell, extent=extent)
    report.write_geotiff(work / "dtm.tif", dtm[0], dtm[1], dtm[2], cell, crs)
    resolved = {"forestseg_version": version, "inputs": [str(p) for p in inputs], **config}
    (work / "config.toml").write_text(to_toml(resolved))
    view_fields = {n: cloud[n] for n in ("treeID", "layer", "HeightAboveGround", "classification",
                                        *config["features"]["features"]) if n in cloud.attrs}
    report.write_report(work / "report.html", title="forestseg run", inputs=[str(p) for p in inputs],
                        params=resolved, timings=timings, counts=counts, chm=(*chm, cell), trees=table,
                        crowns=crowns, layers_result=layers, loss_curve=info.get("loss_history"),
                        evaluation=evaluation, cloud_view=(cloud.xyz, view_fields))
