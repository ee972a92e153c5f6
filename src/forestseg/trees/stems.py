"""Stems seen in a height band: narrow columns of space filled from bottom to top."""
from __future__ import annotations

import numpy as np

from ..grid.cells import OFFSETS_2D, argmax_per_group, cell_components, cell_keys, follow_to_root
from .circles import circle_fits
from ..core.lazy import lazy_import

cKDTree = lazy_import("scipy.spatial", "cKDTree")

STEM_BAND = (0.5, 2.0)  # m above ground: below most crowns, above grass and most shrubs

# What makes a column of points a stem ring when its layers are too thin to fill (sparse backpack scans):
RING_MIN_POINTS = 8  # a circle needs points all round it
RING_RADIUS = (0.05, 0.6)  # m: from a sapling's stem to a large trunk
RING_MAX_MISFIT = 0.15  # mean distance to the circle, as a share of its radius: points on it, not a blob
RING_MAX_INNER = 0.05  # share of the points in the circle's inner half: an empty centre, not a bush
RING_SECTORS = 16  # the circle's sectors ...
RING_MIN_SEEN = 0.5  # ... of which a ring covers at least this share: an arc seen from one side counts


def find_stems(xyz: np.ndarray, hag: np.ndarray, band=STEM_BAND, cell: float = 0.1, layer: float = 0.1,
               min_fill: float = 0.6, max_width: float = 3.0, min_cells: int = 3, merge_distance: float = 1.0,
               ring_layer: float = 0.2):
    """Stems seen in a height band: a stem is the one thing in a forest that fills a narrow column of
    space from bottom to top. Points between `band` metres above ground are binned into `cell`-wide
    columns and `layer`-thick layers; columns with at least `min_fill` of their layers occupied are stem
    columns (grass and shrubs fill the lowest layers only, foliage and branches a few), and stem columns
    within two cells of each other form one stem when it is at most `max_width` across, grown from the
    fullest columns down so that neighbouring stems joined by branches at lower fills stay two; a piece
    whose centre is within `merge_distance` of a bigger stem's is part of it.

    A sparse scan (a backpack's few passes: spanner's MLS clip, ~10 points per column across the band) samples
    a stem too thinly to fill `layer`-thick layers; columns filled at `ring_layer` then also make a stem, when
    its points lie on a circle around an empty centre, as only a stem's surface does (foliage and shrubs fill
    their middle), and no stem of the fine layers is within `merge_distance`. 0: no second pass.

    Returns (stem label of every point, 0 = none; centres (n, 2) of the stems)."""
    sel = np.flatnonzero((hag >= band[0]) & (hag < band[1]))
    labels = np.zeros(len(xyz), dtype=np.int64)
    if len(sel) == 0:
        return labels, np.zeros((0, 2))
    band_labels = _grow_stems(xyz[sel, :2], hag[sel], band, cell, layer, min_fill, max_width, min_cells)
    if ring_layer > layer:
        coarse = _grow_stems(xyz[sel, :2], hag[sel], band, cell, ring_layer, min_fill, max_width, min_cells)
        band_labels = _add_ring_stems(xyz[sel, :2], band_labels, coarse, merge_distance)
    labels[sel] = band_labels
    n_stems = int(band_labels.max())
    if n_stems == 0:
        return labels, np.zeros((0, 2))
    centres = _centres(xyz[sel, :2], labels[sel])
    if len(centres) > 1 and merge_distance > 0:
        # pieces of one stem (an occluded ring seen as arcs, a branch whorl beside the stem) join the biggest
        # stem within merge_distance, not a chain of pieces from stem to stem
        size = np.bincount(labels[sel], minlength=len(centres) + 1)[1:]
        pairs = cKDTree(centres).query_pairs(merge_distance, output_type="ndarray")
        target = np.arange(len(centres))
        if len(pairs):
            both = np.concatenate([pairs, pairs[:, ::-1]])
            best = argmax_per_group(both[:, 0], size[both[:, 1]], len(centres))  # per piece, its biggest neighbour
            big = both[best[best >= 0]]
            bigger = size[big[:, 1]] > size[big[:, 0]]
            target[big[bigger, 0]] = big[bigger, 1]
            target = follow_to_root(target)  # to the biggest (sizes rise along the way: few steps)
        _, group = np.unique(target, return_inverse=True)
        labels[sel] = np.concatenate([[0], group.ravel() + 1])[labels[sel]]
        centres = _centres(xyz[sel, :2], labels[sel])
    return labels, centres


def _grow_stems(xy, hag, band, cell, layer, min_fill, max_width, min_cells) -> np.ndarray:
    """Stem label (0 = none) of every point (xy, hag) of the band, stems grown from the fullest columns down."""
    n_layers = int(np.ceil((band[1] - band[0]) / layer))
    lay = np.minimum(((hag - band[0]) / layer).astype(np.int64), n_layers - 1)
    ckey, dims = cell_keys(xy, cell)
    col_layer = np.unique(ckey * n_layers + lay)
    cols, fill = np.unique(col_layer // n_layers, return_counts=True)
    # the fullest columns are stems' cores: from full down to min_fill, a group of columns grows the one
    # stem core it holds, becomes a stem when it holds none, and stays apart when it holds several (the
    # low branches of neighbouring conifers join their stems' columns at lower fills, not at full)
    point_col = np.searchsorted(cols, ckey)  # every point of the band is in one of the columns
    stem_of_col = np.zeros(len(cols), dtype=np.int64)
    n_stems = 0
    levels = np.arange(1.0, min_fill - 1e-9, -0.1)
    for level in levels:
        cand = np.flatnonzero(fill >= level * n_layers - 1e-9)
        if len(cand) == 0:
            continue
        _, comp, _ = cell_components(cols[cand], dims, OFFSETS_2D)
        nc = int(comp.max()) + 1
        of_cand = np.full(len(cols), -1, dtype=np.int64)
        of_cand[cand] = comp
        c = of_cand[point_col]
        on = c >= 0
        lo = np.full((nc, 2), np.inf)
        hi = np.full((nc, 2), -np.inf)
        for a in range(2):
            np.minimum.at(lo[:, a], c[on], xy[on, a])
            np.maximum.at(hi[:, a], c[on], xy[on, a])
        narrow = np.hypot(*(hi - lo).T) <= max_width
        held = stem_of_col[cand]
        pairs = np.unique(np.column_stack([comp[held > 0], held[held > 0]]), axis=0)
        n_held = np.bincount(pairs[:, 0], minlength=nc)
        its_stem = np.zeros(nc, dtype=np.int64)
        its_stem[pairs[:, 0]] = pairs[:, 1]  # meaningful where n_held == 1
        new = (n_held == 0) & narrow & (np.bincount(comp, minlength=nc) >= min_cells)
        its_stem[new] = n_stems + np.arange(1, int(new.sum()) + 1)
        n_stems += int(new.sum())
        grow = ((n_held == 1) & narrow) | new
        stem_of_col[cand] = np.where(grow[comp], its_stem[comp], held)
    return stem_of_col[point_col]


def _add_ring_stems(xy: np.ndarray, fine: np.ndarray, coarse: np.ndarray, merge_distance: float) -> np.ndarray:
    """`fine` stem labels plus the `coarse` stems that lie on a circle and have no fine stem within
    `merge_distance` (their points that no fine stem holds)."""
    n = int(coarse.max())
    if n == 0:
        return fine
    on = coarse > 0
    lab, q = coarse[on], xy[on]
    count = np.bincount(lab, minlength=n + 1).astype(float)
    centre, radius, _ = circle_fits(q, lab, n + 1)
    d = np.hypot(*(q - centre[lab]).T)
    misfit = np.bincount(lab, weights=np.abs(d - radius[lab]), minlength=n + 1) / np.maximum(count, 1)
    inside = np.bincount(lab, weights=(d < 0.5 * radius[lab]).astype(float), minlength=n + 1) / np.maximum(count, 1)
    width = 2 * np.pi / RING_SECTORS
    sector = np.floor((np.arctan2(*(q - centre[lab]).T[::-1]) + np.pi) / width).astype(np.int64) % RING_SECTORS
    seen = np.bincount(np.unique(lab * RING_SECTORS + sector) // RING_SECTORS, minlength=n + 1) / RING_SECTORS
    with np.errstate(invalid="ignore"):  # no circle (too few points, collinear): NaN radius, no ring
        ring = ((count >= RING_MIN_POINTS) & (radius >= RING_RADIUS[0]) & (radius <= RING_RADIUS[1])
                & (misfit <= RING_MAX_MISFIT * radius) & (inside <= RING_MAX_INNER) & (seen >= RING_MIN_SEEN))
    ring[0] = False
    cand = np.flatnonzero(ring)
    if len(cand):
        # hollow among all the band's points too: a few columns of a bush's surface can pass for an arc
        ring[cand] = cKDTree(xy).query_ball_point(centre[cand], 0.5 * radius[cand],
                                                  return_length=True) <= RING_MAX_INNER * count[cand]
        if fine.max() > 0:
            near, _ = cKDTree(_centres(xy, fine)).query(centre[cand], distance_upper_bound=merge_distance)
            ring[cand] &= ~np.isfinite(near)
    new_id = np.zeros(n + 1, dtype=np.int64)
    new_id[ring] = fine.max() + np.arange(1, int(ring.sum()) + 1)
    add = (fine == 0) & (new_id[coarse] > 0)
    out = fine.copy()
    out[add] = new_id[coarse[add]]
    return out


def _centres(xy: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Mean xy of each label 1..max (rows 0..max-1)."""
    count = np.maximum(np.bincount(label), 1)
    return np.column_stack([np.bincount(label, weights=xy[:, a], minlength=len(count)) / count
                            for a in range(2)])[1:]
