"""`forestseg run` over tiles: one tiled pass on Dask, memory held by the tile, not by the forest.

Each tile task (:class:`RunTileStage`) runs the classes, heights, features, layers and trees of
:func:`forestseg.products.run.run` on its tile and buffer, and reports two groups of points (the points it owns
with their classes, heights, features and layers; the points of the trees whose apex it holds) and its
products: the additive layer accumulators of its points, the CHM and DTM cells it owns, its trees' table rows
and crown outlines. The submitting process folds the products in (the rasters written block by block into
Cloud-Optimised GeoTIFFs), and one task per input on the workers writes that input's cloud
(:class:`RunFinish`: forestseg's classes, density classes, the report's samples). The trees' rows and crowns
go to a spool on disk, a tile at a time, and trees.csv and trees.gpkg are streamed from it: what the submitter
holds is the tables, bounded samples and :data:`SUMMARY_COLUMNS` of each tree, whatever the number of points.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np

from .. import io, report
from ..core import outputs as output_files
from ..core.errors import ForestsegError, InvalidParameterError
from ..core.fields import kept_fields, with_input_copies
from ..core.progress import Progress
from ..core.version import __version__
from ..engine.tiling import TILING_PARAMS, check_tiling, cluster, default_tile_size, run_tiled, scan_inputs
from ..features.geometric import written_features
from ..gis import BlockWriter, GeoPackageWriter, crs_wkt, read_coarse
from ..grid.raster import CanopyAccumulator, crown_polygons, grid_extent, highest_of_each, highest_per_cell
from ..io.settings import plain, to_toml
from ..layers.vegetation import LayerStats, asprs_classification, profile_images, write_outputs
from ..preprocessing import GROUND, NOISE, NOISE_CLASSES, cloth_for_area, dtm_grid, lowest_per_cell
from ..preprocessing.height import cells_of
from ..report.maps import in_slice, profile_slice
from ..stages import TreesStage, run_whole
from ..trees import empty_tree_table
from ..trees.columns import stem_positions, written_trees
from .config import build
from .run import (CHM_FILL_PASSES, DTM_MARGIN, PROFILE_POINTS, TILED_CLOUDS, apply_derived, check_not_all_noise,
                  check_out_dir, check_raster_bounds, classify_stage, coarse_cloth, derive_from_survey,
                  derive_min_points, finish_folder, height_stage, inputs_name, layer_tables,
                  layers_result, layers_stage, rounded_table, scan_files, work_folder, written_fields)
from .stand import area_of, cover_cells, internal_columns, write_stand
from .summary import closing_summary, counted, run_facts

log = logging.getLogger(__name__)

VIEW_POINTS = 150_000  # the report's 3D viewer shows at most this many points
# the report's maps (CHM, DTM, crowns) read at most this many cells, and this many along their long side: a
# map is drawn about 1,000 pixels long, so more cells would only be held and resampled away
REPORT_CELLS = 4_000_000
REPORT_SIDE = 2_000
# A run's tile does everything at once on its tile and a wide buffer: a quarter of the features' budget keeps a
# worker near 1 GB on ALS
POINTS_PER_TILE = 1_000_000


@dataclass(frozen=True)
class RunTileStage:
    """The per-tile work of ``forestseg run`` (the stage protocol, :mod:`forestseg.stages.protocol`): classes
    and heights on the whole region, then layers (reported for the owned points) and trees (reported for
    their points, anchored by apex), and the tile's products (see the module docstring).

    `grid` is the run's raster grid ``(xmin, ymax, rows, cols, cell)``; `origin` the vertical slices' origin.
    The buffer is the classes' and heights' margins plus the larger of the layers' and the trees' buffers,
    so that every point the later stages look at has the classes and heights the tile would give it anyway.
    """

    classify: object
    height: object
    layers: object
    trees: object
    grid: tuple
    origin: tuple
    width: float
    name = "run"
    id_fields = ("treeID",)

    @property
    def fields(self) -> tuple:
        stages = (self.classify, self.height, self.layers, self.trees)
        return tuple(dict.fromkeys(f for s in stages for f in s.fields))

    @property
    def buffer(self) -> float:
        return float(self.classify.buffer + self.height.buffer + self.after_height)

    def settings(self) -> dict:
        return {"stage": self.name, "stages": [s.settings() for s in (self.classify, self.height, self.layers,
                                                                       self.trees)],
                "grid": list(self.grid), "origin": list(self.origin), "width": self.width}

    def run(self, cloud, owned, core):
        # each stage on the part of the region whose classes and heights are exact: the region shrinks by the
        # margin of each stage before (the heights' TIN needs classes, the layers and trees need heights)
        cloud = cloud.with_fields(**run_whole(self.classify, cloud))
        inner = np.flatnonzero(_within(cloud.xyz, core, self.height.buffer + self.after_height))
        region = cloud.subset(inner)
        # the heights over the region's ground, of the points the later stages and the DTM's nodes look at
        heights = self.height.run(region, _within(region.xyz, core, max(self.after_height, DTM_MARGIN)), core)
        region = region.subset(heights.index).with_fields(**heights.values)
        inner = inner[heights.index]
        owned = owned[inner]
        points = self.layers.run(region, owned, core)
        near = np.flatnonzero(_within(region.xyz, core, self.trees.buffer))
        trees = self.trees.run(region.subset(near), owned[near], core)
        trees.index = near[trees.index]
        points.products = self._products(region, points, trees, core)
        points.index, trees.index = inner[points.index], inner[trees.index]
        return points, trees

    @property
    def after_height(self) -> float:
        return float(max(self.layers.buffer, self.trees.buffer))

    def _products(self, cloud, points, trees, core) -> dict:
        v = points.values
        cls, height = v["forestseg_class"], np.asarray(v["HeightAboveGround"], dtype=np.float64)
        valid = np.flatnonzero(np.asarray(v["layer"]) > 0)
        stats = LayerStats(self.feature_names(), self.width, self.layers.heights, self.origin)
        stats.add(cloud.xyz[points.index], cls, height, valid, {f: v[f][valid] for f in stats.names})
        chm, dtm, at = self._rasters(cloud, core)
        tree = trees.values["treeID"]
        mine = tree > 0
        return {"stats": stats, "chm": chm, "dtm": dtm, "at": at, "cover": cover_cells(chm),
                "trees": trees.products["trees"] if trees.products else None,
                "small_crown_points": trees.products["small_crown_points"] if trees.products else 0,
                "crowns": crown_polygons(cloud.xyz[trees.index[mine], :2], tree[mine])}

    def feature_names(self):
        from ..features.geometric import feature_names

        return tuple(feature_names(list(self.layers.features) or None))

    def _rasters(self, cloud, core):
        """The CHM and DTM cells whose centres the core holds (row 0 north) and their first (row, col) on the
        run's grid: the CHM from the region's points (its gap filling reaches a few cells across the core's
        edge), the DTM from the region's ground nodes within :data:`DTM_MARGIN` of the core."""
        xmin, ymax, rows, cols, cell = self.grid
        x0, y0, x1, y1 = core
        c0, c1 = cells_of(x0, x1, xmin, cell, cols)
        r0, r1 = cells_of(y0, y1, ymax, cell, rows, down=True)
        if c0 >= c1 or r0 >= r1:
            empty = np.zeros((max(r1 - r0, 0), max(c1 - c0, 0)), np.float32)
            return empty, empty, (r0, c0)
        cls = np.asarray(cloud["classification"])
        height = np.asarray(cloud["HeightAboveGround"], dtype=np.float64)
        reach = CHM_FILL_PASSES + 1
        R0, R1, C0, C1 = max(r0 - reach, 0), min(r1 + reach, rows), max(c0 - reach, 0), min(c1 + reach, cols)
        canopy = CanopyAccumulator((xmin + C0 * cell, ymax - R1 * cell), (R1 - R0, C1 - C0), cell)
        signal = ~np.isin(cls, NOISE_CLASSES)
        xy = cloud.xyz[signal, :2]
        # the cells of the whole grid, shifted: the same binning as the whole grid's, to the last bit
        row = np.floor((xy[:, 1] - (ymax - rows * cell)) / cell).astype(np.int64) - (rows - R1)
        col = np.floor((xy[:, 0] - xmin) / cell).astype(np.int64) - C0
        canopy.add_cells(row, col, height[signal])
        chm = canopy.grid(CHM_FILL_PASSES)[::-1][r0 - R0:r1 - R0, c0 - C0:c1 - C0]
        chm = np.where(np.isnan(chm), np.nan, np.maximum(chm, 0.0)).astype(np.float32)
        dtm = np.full((r1 - r0, c1 - c0), np.nan, np.float32)
        ground = cloud.xyz[cls == GROUND]
        if len(ground):
            nodes = lowest_per_cell(ground, cell)
            near = ((nodes[:, 0] >= x0 - DTM_MARGIN) & (nodes[:, 0] <= x1 + DTM_MARGIN)
                    & (nodes[:, 1] >= y0 - DTM_MARGIN) & (nodes[:, 1] <= y1 + DTM_MARGIN))
            if near.any():
                dtm = dtm_grid(nodes[near], cell, extent=(xmin + c0 * cell, ymax - r0 * cell, r1 - r0, c1 - c0))[0]
        return chm, dtm, (r0, c0)


def _within(xyz, core, margin: float) -> np.ndarray:
    """The points of a region within `margin` of the rectangle `core`."""
    x0, y0, x1, y1 = core
    x, y = xyz[:, 0], xyz[:, 1]
    return (x >= x0 - margin) & (x <= x1 + margin) & (y >= y0 - margin) & (y <= y1 + margin)


class RunFinish:
    """How each input's cloud is written (one task per input, :func:`forestseg.engine.assemble.write_file`):
    the input's fields (a field the run writes too kept as NAME_input), forestseg's ASPRS classes, the
    features as written (``features.dtype``), the density classes (from the layer tables, summing the
    density table), the file's classes when ``write_classes``; and what the report needs from the points:
    counts, a sample for the 3D view, the side profile's points, the crown map's cells."""

    def __init__(self, stats, features, dtype, write_classes, kept, view_step, profile, profile_step, crown_grid):
        self.stats, self.features, self.dtype, self.write_classes = stats, tuple(features), dtype, write_classes
        self.kept, self.view_step, self.profile, self.crown_grid = kept, view_step, profile, crown_grid
        self.profile_step = profile_step
        self._reset()

    def _reset(self):
        self.counts = {"points": 0, "noise": 0, "ground": 0, "flagged": 0}
        self.view, self.side, self.crowns = [], [], _HighestPerCell()
        if self.stats is not None:
            self.density = LayerStats(self.stats.names, self.stats.width, self.stats.heights, self.stats.origin)
            self.density.classes = self.stats.classes

    def __getstate__(self):  # a task gets the settings, not another task's accumulators
        state = dict(self.__dict__)
        for name in ("counts", "view", "side", "crowns", "density"):
            state.pop(name, None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._reset()

    def chunk(self, file_index, chunk, values):
        chunk = with_input_copies(chunk, self.kept[file_index])
        cls = np.asarray(values["forestseg_class"])
        height = np.asarray(values["HeightAboveGround"], dtype=np.float64)
        layer = np.asarray(values["layer"])
        ours = asprs_classification(cls, layer).astype(np.uint8)
        original = np.asarray(chunk.attrs["classification"]) if "classification" in chunk.attrs \
            else np.zeros(len(chunk), np.uint8)
        c = self.counts
        c["points"] += len(chunk)
        c["noise"] += int(np.count_nonzero(np.isin(cls, NOISE_CLASSES)))
        c["ground"] += int(np.count_nonzero(cls == GROUND))
        c["flagged"] += int(np.count_nonzero((cls == NOISE) & ~np.isin(original, NOISE_CLASSES)))
        features = {f: np.asarray(values[f]) for f in self.features if f in values}
        new = {**values, "forestseg_class": ours, **written_features(features, self.dtype)}
        if self.stats is not None:
            valid = np.flatnonzero(layer > 0)
            new["density_class"] = self.stats.point_density(chunk.xyz, cls, height)
            self.density.add_density(new["density_class"], cls, height, valid,
                                     {f: features[f][valid] for f in self.stats.names})
        if self.write_classes:
            new.update(classification=ours, original_classification=original)
        chunk = chunk.with_fields(**new)
        shown = ("treeID", "layer", "HeightAboveGround", "forestseg_class", "classification", *self.features)
        # copies: a strided view would keep the whole chunk alive in the task's result on the worker
        self.view.append((chunk.xyz[::self.view_step].copy(),
                          {f: np.asarray(chunk[f])[::self.view_step].copy() for f in shown if f in chunk.attrs}))
        inside = np.flatnonzero(in_slice(chunk.xyz, self.profile))[::self.profile_step]
        self.side.append((chunk.xyz[inside], ours[inside]))
        tree = np.asarray(chunk["treeID"])
        self.crowns.add(chunk.xyz[:, :2], height, tree, self.crown_grid)
        return chunk

    def result(self) -> dict:
        side = (np.concatenate([s[0] for s in self.side]), np.concatenate([s[1] for s in self.side]))
        thin = max(1, -(-len(side[0]) // PROFILE_POINTS))
        return {"counts": self.counts, "view": self.view, "profile": (side[0][::thin].copy(), side[1][::thin].copy()),
                "density": getattr(self, "density", None), "crowns": self.crowns.cells()}


class _HighestPerCell:
    """The id of the highest tree point per cell of a map grid (:func:`forestseg.grid.raster.crown_cells`),
    kept sparse (the cells holding a tree point) and fed chunk by chunk; earlier points win ties."""

    def __init__(self):
        self.key, self.h, self.id = np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)

    def add(self, xy, height, ids, grid) -> None:
        xmin, ymax, rows, cols, cell = grid
        self.merge(*highest_per_cell(xy, height, ids, (xmin, ymax, rows, cols), cell))

    def merge(self, key, h, ids) -> None:
        key, h, ids = np.r_[self.key, key], np.r_[self.h, h], np.r_[self.id, np.asarray(ids, np.int64)]
        first = highest_of_each(key, h)  # the earlier of equal heights: the cells kept so far
        self.key, self.h, self.id = key[first], h[first], ids[first]

    def cells(self):
        return self.key, self.h, self.id


#: the tree columns the submitting process keeps of every tree, for the stand table and the report; trees.csv and
#: trees.gpkg get every column, streamed from the spool
SUMMARY_COLUMNS = ("treeID", "x", "y", "apex_x", "apex_y", "height", "dbh", "crown_base_height", "crown_area",
                   "n_points")


def _dense_ids(ids, dense) -> tuple[np.ndarray, np.ndarray]:
    """(kept, new ids): which of the tile-offset `ids` kept a point in the written clouds (are in the sorted
    `dense`), and their ids 1..N there."""
    where = np.searchsorted(dense, ids)
    kept = (where < len(dense)) & (dense[np.minimum(where, len(dense) - 1)] == ids)
    return kept, (where + 1).astype(np.int32)


def _made_dense(rows: dict, dense) -> dict:
    """The rows of `rows` whose tree kept a point, by their new ids 1..N, with those ids."""
    kept, new = _dense_ids(rows["treeID"], dense)
    order = np.argsort(new[kept], kind="stable")
    out = {k: v[kept][order] for k, v in rows.items()}
    out["treeID"] = new[kept][order]
    return out


class TreeSpool:
    """The tiles' tree rows and crown rings, on disk one file a tile in the order of their ids, and the
    :data:`SUMMARY_COLUMNS` of every tree in memory: the submitting process holds a tile's trees at a time."""

    def __init__(self, folder: Path):
        self.folder, self.n_parts, self.summary = Path(folder), 0, []

    def add(self, rows: dict, crowns: dict) -> None:
        ids = np.fromiter(crowns.keys(), np.int64, len(crowns))
        rings = [np.asarray(r, np.float64).reshape(-1, 2) for r in crowns.values()]
        np.savez(self.folder / f"{self.n_parts:06d}.npz", **{f"row.{k}": np.asarray(v) for k, v in rows.items()},
                 crown_id=ids, crown_size=np.array([len(r) for r in rings], np.int64),
                 crown_xy=np.concatenate(rings) if rings else np.zeros((0, 2)))
        self.summary.append({k: np.asarray(rows[k]) for k in SUMMARY_COLUMNS if k in rows})
        self.n_parts += 1

    def parts(self, dense):
        """(rows, crowns) of each tile with the dense ids, the trees that kept no point left out."""
        for part in range(self.n_parts):
            with np.load(self.folder / f"{part:06d}.npz") as archive:
                rows = {k[4:]: archive[k] for k in archive.files if k.startswith("row.")}
                ids, sizes, xy = archive["crown_id"], archive["crown_size"], archive["crown_xy"]
            kept, new = _dense_ids(ids, dense)
            rings = np.split(xy, np.cumsum(sizes)[:-1]) if len(sizes) else []
            crowns = {int(new[i]): rings[i] for i in np.flatnonzero(kept)[np.argsort(ids[kept], kind="stable")]}
            yield _made_dense(rows, dense), crowns

    def summary_table(self, dense) -> dict:
        if not self.summary:
            return empty_tree_table(SUMMARY_COLUMNS)
        return _made_dense({k: np.concatenate([s[k] for s in self.summary]) for k in self.summary[0]}, dense)

    def written(self, dense):
        """(the written columns, the crowns) of each tile's trees with the dense ids; one empty part when no
        tile holds a tree."""
        empty = True
        for rows, crowns in self.parts(np.asarray(dense, dtype=np.int64)):
            if len(rows["treeID"]) or crowns:
                empty = False
                yield written_trees(rounded_table(rows)), crowns
        if empty:
            yield written_trees(empty_tree_table()), {}

    def write(self, work: Path, dense, crs) -> dict:
        """trees.csv and trees.gpkg, a tile at a time, as :func:`forestseg.products.run.write_trees` writes
        them; returns the summary columns of the trees written (ids 1..N, rounded like the files)."""
        with GeoPackageWriter(work / "trees.gpkg", crs) as gpkg:
            def written_parts():
                for written, crowns in self.written(dense):
                    gpkg.append("trees", {"geometry": stem_positions(written), **written})
                    if crowns:
                        gpkg.append("crowns", crowns)
                    yield written

            io.write_table_parts_csv(written_parts(), work / "trees.csv")
        return rounded_table(self.summary_table(np.asarray(dense, dtype=np.int64)))

    def write_csv(self, path: Path, dense) -> None:
        """The tree table alone (``forestseg trees --trees-csv`` over tiles), a tile at a time."""
        io.write_table_parts_csv((written for written, _ in self.written(dense)), path)


class _Products:
    """What the submitting process gathers from the tiles, one tile at a time: the layer accumulators (the
    vegetation's height range among them), the canopy cover counts, the points of crowns too small for a tree
    (each counted by the tile that owns it); the CHM and DTM blocks go straight into their GeoTIFFs, the tree
    rows (ids made unique by the tile's offset) and crowns into the spool."""

    def __init__(self, stats, chm_writer, dtm_writer, trees: TreeSpool):
        self.stats, self.chm, self.dtm, self.trees = stats, chm_writer, dtm_writer, trees
        self.cover = [0, 0]
        self.small_crown_points = 0

    def add(self, name, products, offset) -> None:
        if products is None:
            return
        self.stats.merge(products["stats"])
        self.small_crown_points += products["small_crown_points"]
        row, col = products["at"]
        self.chm.write(products["chm"], row, col)
        self.dtm.write(products["dtm"], row, col)
        self.cover = [a + b for a, b in zip(self.cover, products["cover"])]
        rows = products["trees"] if products["trees"] is not None else empty_tree_table()
        if len(rows["treeID"]) or products["crowns"]:
            self.trees.add({**rows, "treeID": np.asarray(rows["treeID"], np.int64) + offset},
                           {int(k) + offset: ring for k, ring in products["crowns"].items()})


def run_tiles(inputs, out_dir, config: dict, given: set = frozenset(), reference=None, overwrite: bool = False,
              quiet: bool = False, keep=(), *, tile_size=None, buffer=None, workers=None, scheduler=None,
              keep_work: bool = False, chunk_points: int = 1_000_000, worker_timeout=None) -> dict:
    """:func:`forestseg.products.run.run` over tiles (:func:`forestseg.engine.tiling.run_tiled` with
    :class:`RunTileStage`). Returns a summary like the in-memory run's.

    Equal to the in-memory run where the maths allows: the derived defaults (the density is counted over all
    points), features and layer tables given the same heights, trees whose crowns the buffer holds, the
    CHM, the heights and the DTM away from sparse ground (a TIN over the ground of the tile and its buffer).
    Not equal: outlier thresholds and CSF ground are the tile's (see :class:`~forestseg.stages.ClassifyStage`),
    so classes, and what depends on them, can differ near tile borders where the files have no ground class;
    the tree ids are numbered by tile, not by height, and a tree's table row is measured on the points of the
    tile that holds its apex. Needs LAS/LAZ inputs with ``outliers.action = "flag"`` and
    ``layers.height_ref = "ground"``; ``reference`` (evaluation) is not available over tiles.
    """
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
    source = inputs_name(inputs)  # what the layers' messages name
    if len(set(names)) != len(names):
        raise InvalidParameterError("run over tiles: inputs with the same file name would write the same "
                                    f"{TILED_CLOUDS}/NAME")
    bar = Progress(quiet=quiet, label="run", total=4)
    skipped: dict[str, str] = {}
    work_root = work_folder(out_dir)
    if worker_timeout is None:
        worker_timeout = next(p.default for p in TILING_PARAMS if p.name == "worker_timeout")
    with contextlib.ExitStack() as stack:
        stack.enter_context(bar)
        bar.stage("scan")
        files = scan_inputs(inputs)
        client = stack.enter_context(cluster(None, workers, scheduler, quiet))
        scan = scan_files(files, chunk_points, config["run"]["platform"], config["ground"]["use_existing"], outliers,
                          client, scheduler=scheduler, worker_timeout=worker_timeout)
        decided = scan["survey"]
        check_not_all_noise(scan["signal_points"] == 0, inputs)
        check_raster_bounds(scan["lo"], scan["hi"], config["raster"]["cell"])
        derived = derive_from_survey(decided, scan["points"], config)
        resolved = apply_derived(config, derived)
        check_raster_bounds(scan["lo"], scan["hi"], resolved["raster"]["cell"])
        lc, fc = resolved["layers"], resolved["features"]
        features = tuple(fc["features"])
        cell = resolved["raster"]["cell"]
        xmin, ymax, rows, cols = grid_extent(np.vstack([scan["lo"], scan["hi"]]), cell)  # CHM and DTM on one grid
        layers = layers_stage(resolved)
        stage = RunTileStage(classify_stage(outliers, ground_algorithm, decided), height_stage(config, decided),
                             layers, TreesStage(tree_algorithm, decided), (xmin, ymax, rows, cols, cell),
                             tuple(scan["lo"]), float(lc["width"]))
        if tile_size is None:
            tile_size = default_tile_size(files, POINTS_PER_TILE)
        if ("ground", "cloth_resolution") not in given:
            # CSF runs on a tile and its buffer at a time: the cloth of such a region, as the in-memory run's
            # of its largest input
            side = tile_size + 2.0 * max(stage.buffer, buffer or 0.0)
            region = float(np.prod(np.minimum(side, np.subtract(scan["hi"], scan["lo"])[:2])))
            ground_algorithm, coarse = coarse_cloth(ground_algorithm, cloth_for_area(ground_algorithm, region))
            if coarse:
                derived.update(coarse)
                resolved = apply_derived(config, derived)
                stage = dataclasses.replace(stage, classify=classify_stage(outliers, ground_algorithm, decided))
        with laspy.open(files[0].path) as reader:
            crs = crs_wkt(reader.header)
        work = output_files.temp_dir(out_dir)
        try:
            (work / TILED_CLOUDS).mkdir()
            stats = LayerStats(stage.feature_names(), lc["width"], lc["heights"], tuple(scan["lo"]))
            # in the tiles' work folder: removed with it, and as stale by the next run if this one is killed
            spool = output_files.temp_dir(work_root / "tiles" / "trees")
            stack.callback(shutil.rmtree, spool, True)
            gathered = _Products(stats, BlockWriter(work / "chm.tif", rows, cols, xmin, ymax, cell, crs),
                                 BlockWriter(work / "dtm.tif", rows, cols, xmin, ymax, cell, crs), TreeSpool(spool))
            report_step = max(1, math.ceil(math.sqrt(rows * cols / REPORT_CELLS)), -(-max(rows, cols) // REPORT_SIDE))
            crown_grid = (xmin, ymax, -(-rows // report_step), -(-cols // report_step), cell * report_step)
            kept = kept_fields(inputs, [f for f in written_fields(config) if f != "HeightAboveGround"])
            spec = profile_slice(scan["lo"], scan["hi"])
            # every n-th point of the slice in each input, n from the slice's share of the extent: the inputs'
            # profile points add up to about PROFILE_POINTS however many there are
            short_side = float(np.min(np.subtract(scan["hi"], scan["lo"])[:2]))
            in_profile = scan["points"] * min(1.0, spec["width"] / short_side) if short_side > 0 else scan["points"]
            profile_step = max(1, math.ceil(in_profile / PROFILE_POINTS))
            tables = None

            def finish():
                nonlocal resolved, tables
                derived.update(derive_min_points(stats.n_vegetation, stats.vegetation_lo, stats.vegetation_hi, config))
                resolved = apply_derived(config, derived)
                try:
                    tables = layer_tables(stats, resolved["layers"]["min_points"], source)
                except ForestsegError as error:
                    skipped["layers"] = str(error)
                    log.warning("layers skipped: %s", error)
                return RunFinish(None if "layers" in skipped else stats, features, fc["dtype"],
                                 resolved["run"]["write_classes"], kept, max(1, scan["points"] // VIEW_POINTS),
                                 spec, profile_step, crown_grid)

            def while_writing(ids):  # the rasters, the trees' files and the height profiles need no output point
                written = (gathered.chm.close(), gathered.dtm.close(),
                           gathered.trees.write(work, ids.get("treeID", []), crs))
                # the profiles are of the height slices, known once the tiles are: the density classes the
                # outputs add change the layer tables' density table only
                images = None if "layers" in skipped else profile_images(
                    layers_result(stats, tables, resolved, source))
                return written, images

            bar.stage("tiles")
            summary = run_tiled(stage, inputs, [work / TILED_CLOUDS / n for n in names], tile_size=tile_size,
                                buffer=buffer, workers=workers, scheduler=scheduler, quiet=quiet,
                                worker_timeout=worker_timeout, work_dir=work_root / "tiles",
                                on_products=gathered.add, finish=finish, client=client, while_writing=while_writing)
            bar.stage("tables")
            finished = summary["finished"]
            counts = {k: sum(f["counts"][k] for f in finished) for k in ("points", "noise", "ground")}
            cells = _crown_cells(finished, crown_grid)
            (chm_path, dtm_path, table), images = summary["while_writing"]
            layers_out = profile_png = None
            if "layers" not in skipped:
                for f in finished:
                    stats.dens.merge(f["density"].dens)
                layers_out = layers_result(stats, tables, resolved, source)
                profile_png = write_outputs(layers_out, work, images)["profile.png"].read_bytes()
                (work / "layers.config.toml").unlink(missing_ok=True)  # config.toml holds the layer settings

            bar.stage("write")
            tiling = {"tile_size": summary["tile_size"], "origin": summary["origin"], "end": summary["end"],
                      "buffer": summary["buffer"],
                      "tiles": summary["tiles"], "workers": workers, "scheduler": scheduler,
                      "worker_peak_mb": summary["worker_peak_mb"],
                      "read_amplification": summary["read_amplification"], "seconds": summary["seconds"],
                      "worker_peak_mb_by_phase": {"scan": scan["worker_peak_mb"], **summary["phase_peak_mb"]}}
            settings = {"inputs": [str(p) for p in inputs], **resolved,
                        "derived": {**derived, "inputs": [{"input": str(p), "outliers_flagged": f["counts"]["flagged"]}
                                                          for p, f in zip(inputs, finished)]},
                        "tiling": {k: v for k, v in tiling.items() if v is not None},
                        **({"skipped": skipped} if skipped else {})}
            counts["trees"] = len(table["treeID"])
            counts["small_crown_points"] = gathered.small_crown_points
            stand = write_stand(work, table, area_of(settings["derived"]), tuple(gathered.cover))
            (work / "config.toml").write_text(to_toml({"forestseg_version": __version__, "command": "run",
                                                       **settings, "results": counts}))
            chm = read_coarse(chm_path, report_step) if chm_path else None
            dtm = read_coarse(dtm_path, report_step) if dtm_path else None
            view = [v for f in finished for v in f["view"]]
            side = (np.concatenate([f["profile"][0] for f in finished]),
                    np.concatenate([f["profile"][1] for f in finished]))
            thin = max(1, -(-len(side[0]) // PROFILE_POINTS))
            report.write_report(
                work / "report.html", title="forestseg run (tiles)", inputs=[str(p) for p in inputs],
                params=plain(settings), timings=bar.timings, counts=counts, chm=chm, trees=internal_columns(table),
                layers_result=layers_out,
                cloud_view=(np.concatenate([v[0] for v in view]),
                            {n: np.concatenate([v[1][n] for v in view]) for n in view[0][1]}),
                stand=stand, facts=run_facts(derived, resolved, layers_out, skipped, counts), dtm=dtm,
                crown_cells=cells,
                profile={"slice": spec, "xyz": side[0][::thin], "class": side[1][::thin]}, profile_png=profile_png)
            finish_folder(work, out_dir, keep)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    if keep_work:
        log.info("tiles' work folder kept: %s", work_root)
    else:
        shutil.rmtree(work_root / "tiles", ignore_errors=True)
    elapsed = round(time.perf_counter() - start, 1)
    where = f" in {counted(summary['tiles'], 'tile')} of {summary['tile_size']:g} m"
    for line in closing_summary(out_dir, counts, run_facts(derived, resolved, layers_out, skipped, counts), elapsed,
                                where):
        log.info("%s", line)
    return {"out_dir": str(out_dir), "timings": bar.timings, "counts": counts, "derived": derived,
            "skipped": skipped, "report": str(out_dir / "report.html"), "time_s": elapsed,
            "tiling": settings["tiling"]}


def _crown_cells(finished, grid) -> np.ndarray:
    """The report's crown map (the id of the highest tree point per cell of `grid`) from the inputs' cells."""
    _, _, rows, cols, _ = grid
    cells = _HighestPerCell()
    for f in finished:
        cells.merge(*f["crowns"])
    out = np.zeros(rows * cols, np.int64)
    out[cells.key] = cells.id
    return out.reshape(rows, cols)
