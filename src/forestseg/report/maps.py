"""The report's maps: crowns as the CHM cells they hold, a DTM hillshade and a side profile strip.

The figures a forester checks first: whether the crowns follow the canopy (the crown map), whether the ground
is right (the hillshade shows pits and spikes, the profile strip shows points below the ground line or a
ground line through the canopy). Every map keeps the plot's true aspect, so a long strip stays readable.
"""
from __future__ import annotations

import numpy as np

from ..grid.cells import unique_keys

#: Crown colours: qualitative and distinct side by side (neighbouring crowns never share one, see
#: :func:`crown_colours`); Okabe-Ito and Tableau hues, no grey (grey is the CHM).
CROWN_PALETTE = np.array([(230, 159, 0), (86, 180, 233), (0, 158, 115), (240, 228, 66), (148, 103, 189),
                          (213, 94, 0), (204, 121, 167), (0, 114, 178), (140, 86, 75), (188, 189, 34)]) / 255.0
# (the greedy colouring takes the first free colour, so the first five, the most distinct, do most crowns)
#: Point colours of the profile strip by forestseg class (ASPRS codes).
CLASS_COLOURS = {1: ("unclassified", "#9aa0a6"), 2: ("ground", "#8c5a2b"), 3: ("low vegetation", "#b8e186"),
                 4: ("medium vegetation", "#4dac26"), 5: ("high vegetation", "#1b6b2f"), 7: ("noise", "#d7301f")}


def crown_adjacency(cells: np.ndarray) -> np.ndarray:
    """(k, 2) unique pairs (a < b) of tree ids whose cells touch (8-neighbours) on the crown grid."""
    pairs = []
    for a, b in ((cells[:, :-1], cells[:, 1:]), (cells[:-1, :], cells[1:, :]),
                 (cells[:-1, :-1], cells[1:, 1:]), (cells[:-1, 1:], cells[1:, :-1])):
        touch = (a != b) & (a > 0) & (b > 0)
        pairs.append(np.column_stack([a[touch], b[touch]]))
    pairs = np.sort(np.vstack(pairs).astype(np.int64), axis=1)
    if not len(pairs):
        return pairs.reshape(0, 2)
    # one integer per pair: numpy's unique of rows sorts them as records, many times slower
    span = int(pairs[:, 1].max()) + 1
    keys = unique_keys(pairs[:, 0] * span + pairs[:, 1])
    return np.column_stack([keys // span, keys % span])


def crown_colours(cells: np.ndarray, n_colours: int = len(CROWN_PALETTE)) -> dict[int, int]:
    """A colour index per tree id of the crown grid such that touching crowns differ: greedy graph colouring,
    most-connected crown first (Welsh-Powell; crown maps are near-planar, so a handful of colours do). Only
    a crown with `n_colours` or more coloured neighbours can repeat one of theirs."""
    ids = np.unique(cells[cells > 0])
    pairs = crown_adjacency(cells)
    if len(pairs):
        both = np.vstack([pairs, pairs[:, ::-1]])
        both = both[np.argsort(both[:, 0], kind="stable")]
        src = np.searchsorted(ids, both[:, 0])
        dst = np.searchsorted(ids, both[:, 1])
        starts = np.searchsorted(src, np.arange(len(ids) + 1))
    else:
        dst, starts = np.zeros(0, np.int64), np.zeros(len(ids) + 1, np.int64)
    degree = np.diff(starts)
    colour = [-1] * len(ids)
    neighbours, bounds = dst.tolist(), starts.tolist()
    # a loop over trees, not cells, on Python lists: a numpy call per tree costs more than the tree's few neighbours
    for node in np.argsort(-degree, kind="stable").tolist():
        used = [colour[j] for j in neighbours[bounds[node]:bounds[node + 1]]]
        free = next((c for c in range(n_colours) if c not in used), None)
        if free is None:  # every colour beside it: the one its neighbours use least
            free = min(range(n_colours), key=used.count)
        colour[node] = free
    return dict(zip(ids.tolist(), colour))


def crown_image(cells: np.ndarray, chm: np.ndarray | None) -> np.ndarray:
    """(rows, cols, 4) RGBA: the CHM in grey (darker: taller), each tree's cells in its colour
    (:func:`crown_colours`) shaded by the CHM (tops lighter) so the canopy's texture shows, crown borders darkened;
    empty cells transparent."""
    rows, cols = cells.shape
    grey = np.full((rows, cols), np.nan)
    if chm is not None and np.shape(chm) == cells.shape:
        grid = np.asarray(chm, dtype=np.float64)
        finite = grid[np.isfinite(grid)]
        top = float(np.percentile(finite, 99.5)) if len(finite) else 1.0
        grey = 0.95 - 0.65 * np.clip(grid / max(top, 1e-6), 0.0, 1.0)
    rgb = np.repeat(np.nan_to_num(grey, nan=1.0)[..., None], 3, axis=2)
    alpha = np.where(np.isfinite(grey) | (cells > 0), 1.0, 0.0)
    colours = crown_colours(cells)
    if colours:
        lut_ids = np.fromiter(colours, np.int64)
        lut = np.zeros(int(lut_ids.max()) + 1, np.int64)
        lut[lut_ids] = np.fromiter(colours.values(), np.int64)
        tree = cells > 0
        tint = CROWN_PALETTE[lut[cells[tree]]]
        height = np.clip((0.95 - rgb[tree, 0]) / 0.65, 0.0, 1.0)  # the CHM, 0..1
        rgb[tree] = np.clip(tint * (0.45 + 0.65 * height[:, None]), 0.0, 1.0)  # shaded by the CHM: tops lighter
        edge = np.zeros_like(tree)
        edge[:, 1:] |= cells[:, 1:] != cells[:, :-1]
        edge[1:, :] |= cells[1:, :] != cells[:-1, :]
        rgb[edge & tree] *= 0.45
    return np.dstack([rgb, alpha])


def hillshade(dtm: np.ndarray, cell: float, azimuth: float = 315.0, altitude: float = 45.0) -> np.ndarray:
    """Hillshade (0 dark .. 1 lit) of a north-up grid, light from `azimuth` (degrees from north, clockwise)
    and `altitude`; NaN where the DTM is empty."""
    z = np.asarray(dtm, dtype=np.float64)
    filled = np.where(np.isfinite(z), z, np.nanmean(z) if np.isfinite(z).any() else 0.0)
    dzdy, dzdx = np.gradient(filled, cell)  # rows run south: d/d(north) is -d/d(row)
    slope = np.arctan(np.hypot(dzdx, dzdy))
    aspect = np.arctan2(-dzdy, dzdx)
    az, alt = np.radians(90.0 - azimuth), np.radians(altitude)
    shade = np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect)
    return np.where(np.isfinite(z), np.clip(shade, 0.0, 1.0), np.nan)


def profile_slice(lo, hi, width: float | None = None) -> dict:
    """The side profile strip's slice: through the middle of the bounds `lo`..`hi` (x, y), along their long
    axis, `width` m thick (by default a 50th of the short side, within 1..5 m): ``axis`` (0 along x, 1 along
    y), ``at`` (the slice's centre on the other axis), ``width``."""
    lo, hi = np.asarray(lo, dtype=np.float64)[:2], np.asarray(hi, dtype=np.float64)[:2]
    span = hi - lo
    axis = int(span[1] > span[0])
    if width is None:
        width = float(np.clip(span[1 - axis] / 50.0, 1.0, 5.0))
    return {"axis": axis, "at": float((lo[1 - axis] + hi[1 - axis]) / 2.0), "width": float(width)}


def in_slice(xyz: np.ndarray, spec: dict) -> np.ndarray:
    """Mask of the points of `xyz` inside the slice :func:`profile_slice` describes."""
    return np.abs(np.asarray(xyz)[:, 1 - spec["axis"]] - spec["at"]) <= spec["width"] / 2.0


def ground_line(dtm, spec: dict) -> tuple[np.ndarray, np.ndarray]:
    """(position along the slice, DTM elevation) along the slice's centre line, from a north-up DTM map
    ``(grid, xmin, ymax, cell)``; empty arrays where the line misses the grid."""
    grid, xmin, ymax, cell = dtm
    grid = np.asarray(grid, dtype=np.float64)
    rows, cols = grid.shape
    if spec["axis"] == 0:
        r = int(np.floor((ymax - spec["at"]) / cell))
        if not 0 <= r < rows:
            return np.zeros(0), np.zeros(0)
        return xmin + (np.arange(cols) + 0.5) * cell, grid[r]
    c = int(np.floor((spec["at"] - xmin) / cell))
    if not 0 <= c < cols:
        return np.zeros(0), np.zeros(0)
    return ymax - (np.arange(rows) + 0.5) * cell, grid[:, c]
