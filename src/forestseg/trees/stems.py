"""Stems seen in a height band: narrow columns of space filled from bottom to top."""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .cells import OFFSETS_2D, cell_components, cell_keys

STEM_BAND = (0.5, 2.0)  # m above ground: below most crowns, above grass and most shrubs


def find_stems(xyz: np.ndarray, hag: np.ndarray, band=STEM_BAND, cell: float = 0.1, layer: float = 0.1,
               min_fill: float = 0.6, max_width: float = 3.0, min_cells: int = 3, merge_distance: float = 1.0):
    """Stems seen in a height band: a stem is the one thing in a forest that fills a narrow column of
    space from bottom to top. Points between `band` metres above ground are binned into `cell`-wide
    columns and `layer`-thick layers; columns with at least `min_fill` of their layers occupied are stem
    columns (grass and shrubs fill the lowest layers only, foliage and branches a few), and stem columns
    within two cells of each other form one stem when it is at most `max_width` across; stems whose
    centres are within `merge_distance` of each other are one stem.

    Returns (stem label of every point, 0 = none; centres (n, 2) of the stems)."""
    sel = np.flatnonzero((hag >= band[0]) & (hag < band[1]))
    labels = np.zeros(len(xyz), dtype=np.int64)
    if len(sel) == 0:
        return labels, np.zeros((0, 2))
    n_layers = int(np.ceil((band[1] - band[0]) / layer))
    lay = np.minimum(((hag[sel] - band[0]) / layer).astype(np.int64), n_layers - 1)
    ckey, dims = cell_keys(xyz[sel, :2], cell)
    col_layer = np.unique(ckey * n_layers + lay)
    cols, fill = np.unique(col_layer // n_layers, return_counts=True)
    stem_cols = cols[fill >= min_fill * n_layers]
    if len(stem_cols) == 0:
        return labels, np.zeros((0, 2))
    ukey, comp, _ = cell_components(stem_cols, dims, OFFSETS_2D)
    of_point = np.full(len(sel), -1, dtype=np.int64)
    pos = np.minimum(np.searchsorted(ukey, ckey), len(ukey) - 1)
    on = ukey[pos] == ckey
    of_point[on] = comp[pos[on]]
    nc = int(comp.max()) + 1
    pts = xyz[sel[on], :2]
    c = of_point[on]
    lo = np.full((nc, 2), np.inf)
    hi = np.full((nc, 2), -np.inf)
    for a in range(2):
        np.minimum.at(lo[:, a], c, pts[:, a])
        np.maximum.at(hi[:, a], c, pts[:, a])
    n_cells = np.bincount(comp, minlength=nc)
    good = (n_cells >= min_cells) & (np.hypot(*(hi - lo).T) <= max_width)
    new = np.zeros(nc + 1, dtype=np.int64)
    new[np.flatnonzero(good)] = np.arange(1, int(good.sum()) + 1)
    labels[sel] = new[of_point]  # of_point = -1 maps to new[-1] = 0
    centres = _centres(xyz[sel, :2], labels[sel])
    if len(centres) > 1 and merge_distance > 0:
        # pieces of one stem (an occluded ring seen as arcs, a branch whorl beside the stem) are one stem
        pairs = cKDTree(centres).query_pairs(merge_distance, output_type="ndarray")
        m = len(centres)
        _, group = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                                                   shape=(m, m)), directed=False)
        labels[sel] = np.concatenate([[0], group + 1])[labels[sel]]
        centres = _centres(xyz[sel, :2], labels[sel])
    return labels, centres


def _centres(xy: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Mean xy of each label 1..max (rows 0..max-1)."""
    count = np.maximum(np.bincount(label), 1)
    return np.column_stack([np.bincount(label, weights=xy[:, a], minlength=len(count)) / count
                            for a in range(2)])[1:]
