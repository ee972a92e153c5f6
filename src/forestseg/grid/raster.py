"""The one grid of forestseg: cells on multiples of the cell size, the canopy height model (CHM), the
digital terrain model (DTM) and the convex hulls of trees in plan view.

One definition of each, shared by the tree segmenters (:mod:`forestseg.trees`), the run's ``chm.tif`` and
``dtm.tif`` and the crown polygons of ``trees.gpkg``, so that the CHM written is the CHM that was segmented
and a crown's area is the area of the polygon drawn.

Conventions: cell ``(row, col)`` of :func:`canopy_height_model` covers ``[x0 + col·c, x0 + (col+1)·c) ×
[y0 + row·c, y0 + (row+1)·c)``, row 0 in the south; the map grids (:func:`chm_grid`, :func:`forestseg.preprocessing.dtm_grid`) are
the same cells with row 0 in the north, as GeoTIFF stores them.
"""
from __future__ import annotations

import math

import numpy as np

from ..core import limits
from ..core.errors import EmptyCloudError, InputError, InvalidParameterError
from ..core.lazy import lazy_import, njit
from .cells import argmax_per_group

ndimage = lazy_import("scipy.ndimage")

__all__ = ["cell_size", "grid_extent", "grid_cells", "CanopyAccumulator", "canopy_height_model", "fill_gaps",
           "chm_grid", "hull_rings", "ring_area", "hull_areas", "crown_polygons", "crown_cells", "highest_per_cell",
           "highest_of_each"]


def cell_size(cell) -> float:
    """`cell` as a float, or a one-line error when it is not a finite number > 0."""
    try:
        value = float(cell)
    except (TypeError, ValueError):
        value = float("nan")
    if isinstance(cell, bool) or not (math.isfinite(value) and value > 0):
        raise InvalidParameterError(f"report: cell must be a number > 0 (metres), got {cell!r}")
    return value


def grid_extent(xy: np.ndarray, cell: float = 0.5) -> tuple[float, float, int, int]:
    """``(xmin, ymax, rows, cols)`` of the grid of `cell`-sized cells aligned on multiples of `cell` that
    covers the points; pass it as ``extent`` so that several grids (CHM, DTM) share one geotransform.

    >>> grid_extent(np.array([[0.2, 0.3], [1.7, 2.1]]), 1.0)
    (0.0, 3.0, 3, 2)
    """
    cell = cell_size(cell)
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) == 0:
        raise EmptyCloudError("report: no points to grid")
    xmin = math.floor(float(xy[:, 0].min()) / cell) * cell
    ymax = (math.floor(float(xy[:, 1].max()) / cell) + 1) * cell
    cols = int(math.floor((float(xy[:, 0].max()) - xmin) / cell)) + 1
    rows = int(math.floor((ymax - float(xy[:, 1].min())) / cell)) + 1
    return xmin, ymax, max(rows, 1), max(cols, 1)


# ================================================================================================ CHM
def grid_cells(xy: np.ndarray, origin, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) int64 of every point's cell on the grid of `origin` (x, y) and `resolution`; row = y index,
    negative or beyond the grid for points outside it."""
    rows = np.floor((xy[:, 1] - origin[1]) / resolution).astype(np.int64)
    cols = np.floor((xy[:, 0] - origin[0]) / resolution).astype(np.int64)
    return rows, cols


class CanopyAccumulator:
    """The highest height per cell of the grid of `origin` (x, y), `shape` (rows, cols; row = y index) and
    `resolution`, fed part by part (points outside the grid and NaN heights are left out): the binning of
    :func:`canopy_height_model`, for clouds read in chunks."""

    def __init__(self, origin, shape, resolution: float):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.shape = (int(shape[0]), int(shape[1]))
        self.resolution = float(resolution)
        limits.check_grid(self.shape[0], self.shape[1], self.resolution, "CHM")
        self.top = np.full(self.shape[0] * self.shape[1], -np.inf)

    def add_cells(self, rows: np.ndarray, cols: np.ndarray, height: np.ndarray) -> None:
        """Bin points already placed in cells (row = y index; those outside the grid are left out)."""
        np.maximum.at(self.top, *self.binned(rows, cols, height))

    def binned(self, rows: np.ndarray, cols: np.ndarray, height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flat cell index, height) of the points inside the grid with a finite height."""
        height = np.asarray(height, dtype=np.float64)
        keep = (rows >= 0) & (rows < self.shape[0]) & (cols >= 0) & (cols < self.shape[1]) & np.isfinite(height)
        return rows[keep] * self.shape[1] + cols[keep], height[keep]

    def grid(self, fill_passes: int = 2) -> np.ndarray:
        """The (rows, cols) float64 grid, NaN where empty, gaps filled (:func:`fill_gaps`)."""
        chm = self.top.reshape(self.shape).copy()
        chm[~np.isfinite(chm)] = np.nan
        return fill_gaps(chm, fill_passes)


def canopy_height_model(xy: np.ndarray, height: np.ndarray, resolution: float = 0.5, fill_passes: int = 2,
                        origin=None, shape=None, keep: float = 1.0):
    """Grid of the highest ``height`` per cell; empty cells with >= 3 filled 8-neighbours take their mean,
    `fill_passes` times (small gaps only). Returns ``(chm, origin, cell_rc)``: the (rows, cols) float64
    grid (NaN where empty, row = y index), the grid origin (x, y) and the (row, col) of every input point.

    `origin` defaults to the points' minimum floored to a multiple of `resolution` (the same grid in every
    tile); `shape` (rows, cols) defaults to the cells the points reach, and points outside it must not exist.
    `keep` < 1: a cell holds the expected highest height of its points when each is kept with that
    probability (an empty draw 0 m): the CHM of the cloud thinned to `keep` x its density, without a draw.

    >>> chm, origin, rc = canopy_height_model(np.array([[0.2, 0.2], [1.2, 0.4]]), np.array([3.0, 5.0]), 1.0)
    >>> chm.tolist(), origin.tolist(), rc.tolist()
    ([[3.0, 5.0]], [0.0, 0.0], [[0, 0], [0, 1]])
    """
    xy = np.asarray(xy, dtype=np.float64)
    if origin is None:  # cells on multiples of the resolution: the same grid in every tile
        origin = np.floor(xy.min(axis=0) / resolution) * resolution
    origin = np.asarray(origin, dtype=np.float64)
    rows, cols = grid_cells(xy, origin, resolution)
    if shape is None:
        shape = (int(rows.max()) + 1, int(cols.max()) + 1)
    canopy = CanopyAccumulator(origin, shape, resolution)
    if keep < 1.0:
        canopy.top = expected_highest(*canopy.binned(rows, cols, height), keep, canopy.top.size)
    else:
        canopy.add_cells(rows, cols, height)
    return canopy.grid(fill_passes), origin, np.column_stack([rows, cols])


def expected_highest(cells: np.ndarray, height: np.ndarray, keep: float, n_cells: int) -> np.ndarray:
    """Per flat cell index below `n_cells` the expected highest height of its points (`cells`, `height`) when
    each is kept with probability `keep`: the k-th highest weighs keep x (1 - keep)^(k - 1), a cell left empty
    0 m. Cells without points are -inf, as the unthinned CHM's."""
    order = np.lexsort((-height, cells))
    flat = cells[order]
    first = np.r_[True, flat[1:] != flat[:-1]]
    position = np.arange(len(flat))
    rank = position - np.maximum.accumulate(np.where(first, position, 0))
    weight = keep * (1.0 - keep) ** rank
    expected = np.bincount(flat, weights=weight * height[order], minlength=n_cells)
    return np.where(np.bincount(flat, minlength=n_cells) > 0, expected, -np.inf)


def fill_gaps(chm: np.ndarray, passes: int = 2) -> np.ndarray:
    """Fill, in place, the empty (NaN) cells of `chm` that have >= 3 filled 8-neighbours with their mean,
    `passes` times (small gaps only); returns `chm`."""
    kernel = np.ones((3, 3))
    kernel[1, 1] = 0
    for _ in range(passes):
        empty = np.isnan(chm)
        if not empty.any():
            break
        valid = (~empty).astype(np.float64)
        total = ndimage.convolve(np.where(empty, 0.0, chm), kernel, mode="constant")
        count = ndimage.convolve(valid, kernel, mode="constant")
        fill = empty & (count >= 3)
        chm[fill] = total[fill] / count[fill]
    return chm


def chm_grid(xyz: np.ndarray, height: np.ndarray | None = None, cell: float = 0.5, *, fill_holes: bool = True,
             extent: tuple | None = None, fill_passes: int = 2) -> tuple[np.ndarray, float, float]:
    """Canopy height model as a map: :func:`canopy_height_model` (the CHM the tree segmenters use) on the
    grid `extent`, north up.

    Parameters
    ----------
    xyz : (n, 2+) array
        Point coordinates (only x, y are used when `height` is given).
    height : (n,) array, optional
        Height above ground of every point (``HeightAboveGround``); default: ``xyz[:, 2]`` (a normalised
        cloud).
    cell : float, default=0.5
        Cell size (m).
    fill_holes : bool, default=True
        Fill small gaps as the segmenters do (`fill_passes` passes of :func:`canopy_height_model`); False:
        no filling.
    extent : (xmin, ymax, rows, cols), optional
        Grid to use (see :func:`grid_extent`); points outside it are ignored. Default: the points' extent.
    fill_passes : int, default=2
        Filling passes when `fill_holes` (the default of :class:`~forestseg.trees.CHMSegmenter`).

    Returns
    -------
    grid : (rows, cols) float32 array
        Row 0 is the northern edge. Empty cells are NaN (GeoTIFF writers write them as nodata).
    xmin, ymax : float
        Coordinates of the grid's north-west corner.
    """
    cell = cell_size(cell)
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] < (2 if height is not None else 3):
        raise InputError(f"chm: coordinates must have shape (n, 3) or (n, 2) with heights, got {xyz.shape}")
    values = xyz[:, 2] if height is None else np.asarray(height, dtype=np.float64)
    if len(values) != len(xyz):
        raise InputError(f"chm: {len(values)} heights for {len(xyz)} points")
    if len(xyz) == 0:
        raise EmptyCloudError("chm: no points")
    xmin, ymax, rows, cols = grid_extent(xyz[:, :2], cell) if extent is None else extent
    rows, cols = int(rows), int(cols)
    limits.check_grid(rows, cols, cell, "CHM")
    origin = (float(xmin), float(ymax) - rows * cell)
    r, c = grid_cells(xyz, origin, cell)
    keep = (r >= 0) & (r < rows) & (c >= 0) & (c < cols) & np.isfinite(values)
    if keep.any():
        chm, _, _ = canopy_height_model(xyz[keep, :2], values[keep], cell, fill_passes if fill_holes else 0,
                                        origin=origin, shape=(rows, cols))
    else:
        chm = np.full((rows, cols), np.nan)
    return chm[::-1].astype(np.float32), float(xmin), float(ymax)


# ============================================================================================== hulls
def hull_rings(xy: np.ndarray, labels: np.ndarray, box: float | None = None) -> dict[int, np.ndarray | None]:
    """Convex hull in plan view of the points of every label > 0.

    Returns, per label in increasing order, the closed counter-clockwise ring (first vertex repeated last).
    A label with fewer than 3 distinct points, or only collinear ones, has no hull: None, or with `box` its
    bounding box grown by ``box / 2`` on every side.

    >>> ring = hull_rings(np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 1]]), np.array([1, 1, 1, 1, 1]))[1]
    >>> len(ring), ring_area(ring)
    (5, 4.0)
    """
    label, hull, first, size, area, bounds = _hulls(xy, labels)
    out: dict[int, np.ndarray | None] = {}
    for lab, k, m, a, lo in zip(label.tolist(), first.tolist(), size.tolist(), area.tolist(), bounds):
        if a > 1e-12:
            out[lab] = hull[k:k + m].copy()
        elif box is not None:
            out[lab] = _ring_of_box(lo[:2] - box / 2.0, lo[2:] + box / 2.0)
        else:
            out[lab] = None
    return out


def _hulls(xy, labels):
    """The hulls of :func:`hull_rings` as arrays: the labels > 0 in increasing order, their rings one after
    another (with each one's first row and length), their areas and their points' bounds (xmin, ymin, xmax,
    ymax)."""
    xy = np.asarray(xy, dtype=np.float64)
    ids = np.asarray(labels)
    if len(ids) != len(xy):
        raise InputError(f"crowns: {len(ids)} tree ids for {len(xy)} points")
    keep = np.flatnonzero(ids > 0)
    order = keep[np.argsort(ids[keep], kind="stable")]
    sorted_ids = ids[order]
    starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]]) if len(order) else \
        np.zeros(0, np.int64)
    stops = np.append(starts[1:], len(order)).astype(np.int64)
    x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    hull, first, size, area, bounds = _monotone_chains(x, y, order.astype(np.int64), starts.astype(np.int64),
                                                       stops)
    return sorted_ids[starts].astype(np.int64), hull, first, size, area, bounds


@njit(cache=True)
def _monotone_chains(x, y, order, starts, stops):
    """Andrew's monotone chain on the points ``order[starts[g]:stops[g]]`` of each group g, sorted by x, then
    y, duplicates dropped: the closed counter-clockwise hulls, collinear points left out, one after another in
    one array, with each one's first row and length, its area (shoelace) and its points' bounds."""
    n_groups = len(starts)
    hull = np.empty((len(order) + n_groups, 2))
    first = np.empty(n_groups, np.int64)
    size = np.empty(n_groups, np.int64)
    area = np.zeros(n_groups)
    bounds = np.empty((n_groups, 4))
    pts = np.empty((len(order), 2))  # one group's distinct points, in chain order
    at = 0
    for g in range(n_groups):
        idx = order[starts[g]:stops[g]]
        idx = idx[np.argsort(y[idx], kind="mergesort")]
        idx = idx[np.argsort(x[idx], kind="mergesort")]  # stable: by x, then y
        n = 0
        ylo, yhi = np.inf, -np.inf
        for j in idx:
            if n == 0 or x[j] != pts[n - 1, 0] or y[j] != pts[n - 1, 1]:
                pts[n, 0], pts[n, 1] = x[j], y[j]
                n += 1
                ylo, yhi = min(ylo, y[j]), max(yhi, y[j])
        bounds[g, 0], bounds[g, 1], bounds[g, 2], bounds[g, 3] = pts[0, 0], ylo, pts[n - 1, 0], yhi
        k = 0
        for chain in range(2):  # the lower chain left to right, then the upper one back
            i, stop, step = (0, n, 1) if chain == 0 else (n - 2, -1, -1)
            floor = 2 if chain == 0 else k + 1
            while i != stop:
                px, py = pts[i, 0], pts[i, 1]
                while k >= floor:
                    ox, oy = hull[at + k - 2, 0], hull[at + k - 2, 1]
                    if (hull[at + k - 1, 0] - ox) * (py - oy) - (hull[at + k - 1, 1] - oy) * (px - ox) > 0:
                        break
                    k -= 1
                hull[at + k, 0], hull[at + k, 1] = px, py
                k += 1
                i += step
        if n == 1:  # one point: no upper chain closes it
            hull[at + 1] = hull[at]
            k = 2
        if k >= 4:  # at least 3 distinct vertices, the first repeated last
            twice = 0.0
            for v in range(at, at + k - 1):
                twice += hull[v, 0] * hull[v + 1, 1] - hull[v + 1, 0] * hull[v, 1]
            area[g] = abs(0.5 * twice)
        first[g], size[g] = at, k
        at += k
    return hull, first, size, area, bounds


def ring_area(ring: np.ndarray | None) -> float:
    """Area of a closed ring (shoelace formula); 0 for None."""
    if ring is None:
        return 0.0
    x, y = ring[:, 0], ring[:, 1]
    return float(abs(0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1])))


def hull_areas(xy: np.ndarray, group: np.ndarray, n: int) -> np.ndarray:
    """Area of the convex hull of the points of each group ``0..n-1`` (0 where there is no area)."""
    label, _, _, _, area, _ = _hulls(xy, np.asarray(group, dtype=np.int64) + 1)
    out = np.zeros(n)
    out[label - 1] = area
    return out


def _ring_of_box(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], [lo[0], lo[1]]])


def crown_polygons(xy: np.ndarray, tree_ids: np.ndarray, min_size: float = 0.2) -> dict[int, np.ndarray]:
    """Crown outline of every tree: the convex hull of its points in plan view (:func:`hull_rings`).

    Parameters
    ----------
    xy : (n, 2+) array
        Point coordinates (only x, y are used).
    tree_ids : (n,) int array
        Tree id of every point; ids <= 0 (not a tree) are ignored.
    min_size : float, default=0.2
        Trees with fewer than 3 distinct points, or only collinear ones, get their bounding box grown by
        ``min_size / 2`` on every side (a small square for a single point), so the polygon still holds them.

    Returns
    -------
    dict of int -> (k, 2) float64 array
        Closed ring (first vertex repeated last), counter-clockwise, per tree id, in increasing id order.
    """
    return hull_rings(xy, tree_ids, box=float(min_size))


def highest_per_cell(xy: np.ndarray, height: np.ndarray, tree_ids: np.ndarray, extent, cell: float):
    """(cell key ``row * cols + col``, height, tree id) of the highest tree point in each cell of the map grid
    `extent` (:func:`grid_extent`, row 0 north) that holds one, sparse and in key order; of equal heights the
    earlier point. Points with an id of 0 are ignored."""
    xmin, ymax, rows, cols = extent
    ids = np.asarray(tree_ids)
    mine = ids > 0
    xy, h, ids = np.asarray(xy)[mine], np.asarray(height, dtype=np.float64)[mine], ids[mine]
    r = np.floor((ymax - xy[:, 1]) / cell).astype(np.int64)
    c = np.floor((xy[:, 0] - xmin) / cell).astype(np.int64)
    keep = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    key, h, ids = r[keep] * cols + c[keep], h[keep], ids[keep]
    first = highest_of_each(key, h)
    return key[first], h[first], ids[first]


def highest_of_each(key: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Index of the highest `value` of each distinct `key` (integers >= 0), in key order; of equal values
    the earlier (:func:`~forestseg.grid.cells.argmax_per_group` over the keys' range, or over the distinct keys
    where they lie far apart)."""
    key = np.asarray(key, dtype=np.int64)
    if not len(key):
        return np.zeros(0, np.int64)
    lo = int(key.min())
    span = int(key.max()) - lo + 1
    if span <= 4 * len(key) + (1 << 22):
        best = argmax_per_group(key - lo, value, span)
        return best[best >= 0]
    distinct, group = np.unique(key, return_inverse=True)
    return argmax_per_group(group.ravel(), value, len(distinct))


def crown_cells(xy: np.ndarray, height: np.ndarray, tree_ids: np.ndarray, extent, cell: float) -> np.ndarray:
    """The tree id holding each cell of the map grid `extent` (:func:`grid_extent`, row 0 north): the id of
    the highest tree point in the cell, 0 where no tree point falls: the crowns as the CHM segments they
    are (the report's crown map). Points with an id of 0 are ignored."""
    _, _, rows, cols = extent
    key, _, ids = highest_per_cell(xy, height, tree_ids, extent, cell)
    out = np.zeros(rows * cols, np.int64)
    out[key] = ids
    return out.reshape(rows, cols)
