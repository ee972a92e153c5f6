"""Individual tree segmentation: ``segment_trees(cloud, algorithm)``.

Two families of methods behind one verb (lidR style, algorithm objects with ``family = "its"``):

* :class:`GAESegmenter` -- the graph autoencoder of Fekry et al. (2023): a graph of voxel centroids is
  encoded by a two-layer GCN, the inner-product decoder gives the probability of every graph edge, and
  trees are read off the decoded graph. ``preset="paper"`` follows the paper (2D KNN with K=250, global
  0.5 threshold, connected components); ``preset="default"`` is the configuration measured on real
  scans (``benchmarks/real_trees.py``): understory removed, 3D KNN graph with geometric node features,
  decoded probabilities scaling the edge costs of a seeded shortest-path cut whose seeds are the stems
  seen 0.5-2 m above ground and the canopy-height-model tree tops that no stem explains.

  Why not the paper's partition: a graph autoencoder trained to reconstruct the KNN graph learns to give
  every graph edge a high probability -- on the synthetic plots > 0.5 for all edges, same-tree and
  cross-tree alike (AUC 0.61 between the two) -- so thresholding leaves one connected component.
* :class:`CHMSegmenter` -- the raster baseline: canopy height model, variable-window local maxima
  (lidR ``lmf``) and seeded region growing of crowns (lidR ``dalponte2016``).

The verb owns the shared work: noise classes (7, 18) and isolated points (:func:`isolated_points`: raw
scans arrive with their noise unclassified) are never trees; ground comes from class 2 when the cloud has
it; a cloud of trees alone (:func:`lower_envelope`) is measured from its lowest points; else ground comes
from :class:`~forestseg.preprocessing.CSF`; ``HeightAboveGround`` is taken from the cloud when present.
What it measured (density, platform, ground source) is in the returned info. It returns a new cloud with ``treeID``
(int32, 0 = not a tree) and ``HeightAboveGround`` (float32) and a per-tree table (dict of columns).

References
----------
Fekry, R., Yao, W., Cao, L., Shen, X. (2023). Individual tree segmentation from LiDAR point clouds based on
a convolutional graph autoencoder. ISPRS Annals X-1/W1-2023, 547-553.
Dalponte, M., Coomes, D. A. (2016). Tree-centric mapping of forest carbon density from airborne laser
scanning and hyperspectral data. Methods Ecol. Evol. 7, 1236-1245.
Popescu, S. C., Wynne, R. H. (2004). Seeing the trees in the forest (variable window filter). PE&RS 70.
"""
from __future__ import annotations

import logging
import time
import warnings

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from ._params import Configurable, Param, check_family, check_values
from .cloud import PointCloud
from .errors import EmptyCloudError, InvalidParameterError
from .preprocessing import CSF, GROUND, NOISE_CLASSES, RadiusOutliers, ground_model, point_classes, voxel_downsample
from .raster import canopy_height_model, hull_areas  # noqa: F401 -- canopy_height_model re-exported here

logger = logging.getLogger(__name__)

__all__ = ["segment_trees", "GAESegmenter", "CHMSegmenter", "tree_table", "canopy_height_model",
           "locate_tops", "locate_tops_points", "TABLE_FIELDS"]

#: Columns of the per-tree table returned by :func:`segment_trees` (and :func:`tree_table`).
TABLE_FIELDS = ("treeID", "x", "y", "apex_x", "apex_y", "apex_z", "height", "dbh", "crown_base_height",
                "crown_area", "crown_diameter", "n_points")


# ====================================================================================== what the data holds
_OFFSETS_3D = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)]
_OFFSETS_2D = [(dx, dy) for dx in (-2, -1, 0, 1, 2) for dy in (-2, -1, 0, 1, 2) if (dx, dy) > (0, 0)]
DENSE_POINTS_PER_M2 = 100.0  # ground-based and dense drone scans; below it, airborne


def _cells(coords: np.ndarray, size: float):
    """Integer cell of every point and one int64 key per cell (a row-major index over the cells' box
    with a one-cell margin, so that neighbour keys are key + offset)."""
    ijk = np.floor(coords / size).astype(np.int64)
    ijk -= ijk.min(axis=0) - 1
    dims = ijk.max(axis=0) + 2
    key = ijk[:, 0]
    for a in range(1, coords.shape[1]):
        key = key * dims[a] + ijk[:, a]
    return key, dims


def _cell_components(key: np.ndarray, dims: np.ndarray, offsets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Connected components of the occupied cells (keys) under the given neighbour offsets.
    Returns (unique keys, component of every unique key, component of every input key)."""
    ukey, inv = np.unique(key, return_inverse=True)
    rows, cols = [], []
    for off in offsets:
        step = 0
        for a, d in enumerate(off):
            step = step * dims[a] + d
        pos = np.minimum(np.searchsorted(ukey, ukey + step), len(ukey) - 1)
        hit = ukey[pos] == ukey + step
        rows.append(np.flatnonzero(hit))
        cols.append(pos[hit])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    m = len(ukey)
    _, comp = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(m, m)), directed=False)
    return ukey, comp, comp[inv.ravel()]


def measure_cloud(xyz: np.ndarray) -> dict:
    """What tree segmentation needs to know of a cloud, measured from it: points per m² of the area it
    covers (occupied 1 m cells), the mean point spacing that implies, and the platform class it suggests
    (``"dense"`` -- ground-based or dense drone scans, stems visible -- or ``"airborne"``)."""
    key, _ = _cells(xyz[:, :2], 1.0)
    density = len(xyz) / max(len(np.unique(key)), 1)
    return {"points_per_m2": float(density), "spacing_m": float(1.0 / np.sqrt(max(density, 1e-9))),
            "platform": "dense" if density >= DENSE_POINTS_PER_M2 else "airborne"}


def isolated_points(xyz: np.ndarray, cell: float, min_points: int = 10) -> np.ndarray:
    """Points of small groups apart from everything else: connected components of the occupied voxels of
    edge `cell` (26-neighbourhood) holding fewer than `min_points` points. Catches the unclassified noise
    of raw scans (single returns in the air, birds, multipath clusters above the canopy) at any density."""
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    key, dims = _cells(xyz, cell)
    _, _, comp = _cell_components(key, dims, _OFFSETS_3D)
    return np.bincount(comp)[comp] < min_points


def lower_envelope(xyz: np.ndarray, cell: float = 2.0, window: float = 10.0, rise: float = 2.0,
                   max_slope: float = 1.0):
    """Whether a cloud holds its ground, from its lowest points. Per `cell` the lowest z; a cell is
    *raised* when a cell within `window` metres has a lowest point more than ``rise + max_slope x
    distance`` below it -- no terrain climbs like that (45 degrees by default), crowns over stem bases do.

    Returns (elevation under every point of a TIN through the lowest points of the cells that are not
    raised, share of the occupied cells that are raised). A cloud that has its ground has a small share:
    the lowest point of nearly every cell is ground, on steep slopes too. A cloud of trees alone (no ground
    scanned, or ground removed) has a large one -- under crowns the lowest point is the crown's underside --
    and its TIN passes through the stems' bases."""
    key, _ = _cells(xyz[:, :2], cell)
    ukey, inv = np.unique(key, return_inverse=True)
    inv = inv.ravel()
    first = np.full(len(ukey), -1, dtype=np.int64)
    order = np.lexsort((xyz[:, 2], inv))
    starts = np.concatenate([[True], inv[order][1:] != inv[order][:-1]])
    first[inv[order][starts]] = order[starts]  # index of the lowest point of each cell
    low = xyz[first, 2]
    ij = np.floor(xyz[first, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    grid = np.full(tuple(ij.max(axis=0) + 1), np.inf)
    grid[ij[:, 0], ij[:, 1]] = low
    reach = int(np.floor(window / cell))
    padded = np.pad(grid, reach, constant_values=np.inf)
    floor = np.full(grid.shape, np.inf)  # lowest "neighbour + slope allowance" of every cell
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            dist = cell * np.hypot(dx, dy)
            if 0 < dist <= window:
                shifted = padded[reach + dx:reach + dx + grid.shape[0], reach + dy:reach + dy + grid.shape[1]]
                np.minimum(floor, shifted + max_slope * dist, out=floor)
    raised = grid[ij[:, 0], ij[:, 1]] - floor[ij[:, 0], ij[:, 1]] > rise
    base = xyz[first[~raised]]
    return ground_model(base, cell)(xyz[:, :2]), float(raised.mean())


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
    ckey, dims = _cells(xyz[sel, :2], cell)
    col_layer = np.unique(ckey * n_layers + lay)
    cols, fill = np.unique(col_layer // n_layers, return_counts=True)
    stem_cols = cols[fill >= min_fill * n_layers]
    if len(stem_cols) == 0:
        return labels, np.zeros((0, 2))
    ukey, comp, _ = _cell_components(stem_cols, dims, _OFFSETS_2D)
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

# ================================================================================================ CHM
def _disk(radius_cells: float) -> np.ndarray:
    r = int(np.floor(radius_cells))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy) <= radius_cells * radius_cells + 1e-9


def locate_tops(chm: np.ndarray, resolution: float, min_height: float = 2.0, window=None,
                ws_slope: float = 0.07, ws_intercept: float = 3.0) -> np.ndarray:
    """Local maxima of a CHM (lidR ``lmf`` on a raster): a cell at least `min_height` high that is the
    highest within a disc of diameter ``window`` metres (fixed) or ``ws_slope * h + ws_intercept``
    (variable, ``window=None``). Plateaus of equal maxima give one top (their first cell in raster order).
    Returns (n, 2) int (row, col) of the tops."""
    h = np.where(np.isnan(chm), -np.inf, chm)
    is_max = np.zeros(chm.shape, dtype=bool)
    if window is not None:
        radii = np.full(chm.shape, 0.5 * float(window) / resolution)
    else:
        radii = 0.5 * (ws_slope * np.maximum(h, 0.0) + ws_intercept) / resolution
    candidates = h >= min_height
    if not candidates.any():
        return np.zeros((0, 2), dtype=np.int64)
    # one maximum filter per distinct disc (radii rounded to a tenth of a cell)
    key = np.round(radii * 10.0).astype(np.int64)
    for k in np.unique(key[candidates]):
        sel = candidates & (key == k)
        filtered = ndimage.maximum_filter(h, footprint=_disk(k / 10.0), mode="constant", cval=-np.inf)
        is_max |= sel & (h >= filtered)
    labels, n = ndimage.label(is_max, structure=np.ones((3, 3)))
    if n == 0:
        return np.zeros((0, 2), dtype=np.int64)
    flat = np.flatnonzero(labels.ravel())
    lab = labels.ravel()[flat]
    _, first = np.unique(lab, return_index=True)
    cells = flat[first]
    return np.column_stack(np.unravel_index(cells, chm.shape)).astype(np.int64)


def locate_tops_points(xy: np.ndarray, height: np.ndarray, min_height: float = 2.0, window=None,
                       ws_slope: float = 0.07, ws_intercept: float = 3.0) -> np.ndarray:
    """Local maxima of the points themselves (lidR ``locate_trees(las, lmf(...))``): a point at least
    `min_height` high that is the highest of the points within a disc of diameter ``window`` (fixed, m) or
    ``ws_slope * h + ws_intercept`` around it. Of equal maxima within one window the first point is kept.
    Returns the indices of the tops. Memory grows with the points per window: meant for airborne
    densities (a few to tens of points per m²)."""
    xy = np.asarray(xy, dtype=np.float64)
    h = np.asarray(height, dtype=np.float64)
    cand = np.flatnonzero(h >= min_height)
    if not len(cand):
        return np.zeros(0, dtype=np.int64)
    radius = 0.5 * (np.full(len(cand), float(window)) if window is not None else ws_slope * h[cand] + ws_intercept)
    tree = cKDTree(xy)
    tops = []
    for i, nbrs in zip(cand.tolist(), tree.query_ball_point(xy[cand], radius).tolist()):
        nbrs = np.asarray(nbrs, dtype=np.int64)
        hn = h[nbrs]
        if h[i] >= hn.max() and not np.any((hn == h[i]) & (nbrs < i)):
            tops.append(i)
    return np.asarray(tops, dtype=np.int64)


def _grow_crowns(chm: np.ndarray, tops: np.ndarray, resolution: float, min_height: float, th_seed: float,
                 th_crown: float, max_crown_diameter: float) -> np.ndarray:
    """dalponte2016-like seeded region growing on the CHM. Returns a label grid (0 = no crown)."""
    h = np.where(np.isnan(chm), -np.inf, chm)
    labels = np.zeros(chm.shape, dtype=np.int64)
    n = len(tops)
    if n == 0:
        return labels
    labels[tops[:, 0], tops[:, 1]] = np.arange(1, n + 1)
    seed_h = np.concatenate([[np.inf], h[tops[:, 0], tops[:, 1]]])
    seed_r = np.concatenate([[0], tops[:, 0]])
    seed_c = np.concatenate([[0], tops[:, 1]])
    total = np.concatenate([[0.0], seed_h[1:]])
    count = np.concatenate([[1.0], np.ones(n)])
    rr, cc = np.indices(chm.shape)
    max_r2 = (0.5 * max_crown_diameter / resolution) ** 2
    shifts = ((1, 0), (-1, 0), (0, 1), (0, -1))
    while True:
        best_label = np.zeros(chm.shape, dtype=np.int64)
        best_h = np.full(chm.shape, -np.inf)
        free = (labels == 0) & (h > min_height)
        for dr, dc in shifts:
            nl = np.zeros_like(labels)
            nh = np.full(chm.shape, -np.inf)
            src_r = slice(max(0, -dr), chm.shape[0] - max(0, dr))
            dst_r = slice(max(0, dr), chm.shape[0] - max(0, -dr))
            src_c = slice(max(0, -dc), chm.shape[1] - max(0, dc))
            dst_c = slice(max(0, dc), chm.shape[1] - max(0, -dc))
            nl[dst_r, dst_c] = labels[src_r, src_c]
            nh[dst_r, dst_c] = h[src_r, src_c]
            ok = free & (nl > 0)
            lab = np.where(ok, nl, 0)
            sh = seed_h[lab]
            mean = total[lab] / count[lab]
            d2 = (rr - seed_r[lab]) ** 2 + (cc - seed_c[lab]) ** 2
            ok &= (h > th_seed * sh) & (h > th_crown * mean) & (h <= 1.05 * sh) & (d2 <= max_r2)
            better = ok & (nh > best_h)  # the region reaching from the highest neighbour wins
            best_label[better] = nl[better]
            best_h[better] = nh[better]
        grown = best_label > 0
        if not grown.any():
            break
        labels[grown] = best_label[grown]
        total += np.bincount(best_label[grown], weights=h[grown], minlength=n + 1)
        count += np.bincount(best_label[grown], minlength=n + 1)
    return labels


class CHMSegmenter(Configurable):
    """Raster tree segmentation: CHM, variable-window local maxima, dalponte2016-like region growing.

    Parameters: :attr:`PARAMS`. The variable window is lidR's example ``f(h) = 0.07 h + 3``; a crown cell
    must be higher than ``th_seed`` x its tree-top height and ``th_crown`` x the mean height of the crown
    grown so far (dalponte2016).
    """

    PARAMS = (
        Param("resolution", float, 0.5, "CHM cell size; the CHM is the highest HeightAboveGround per cell, small "
              "gaps filled", unit="m", low=0, low_open=True),
        Param("min_height", float, 2.0, "lowest tree top and lowest crown cell; points below it are not trees "
              "(lidR hmin, th_tree)", unit="m", low=0),
        Param("window", float, None, "fixed local-maximum window diameter; none: variable window "
              "ws_slope * h + ws_intercept", unit="m", low=0, low_open=True, none_ok=True),
        Param("ws_slope", float, 0.07, "slope of the variable window's diameter over the height", low=0),
        Param("ws_intercept", float, 3.0, "the variable window's diameter at height 0", unit="m", low=0),
        Param("th_seed", float, 0.45, "a crown cell is higher than th_seed x its tree-top height", low=0, high=1),
        Param("th_crown", float, 0.55, "... and higher than th_crown x the mean height of the crown so far",
              low=0, high=1),
        Param("max_crown_diameter", float, 10.0, "largest crown diameter: cells farther than half of it from the "
              "top are not added", unit="m", low=0, low_open=True),
        Param("fill_passes", int, 2, "gap-filling passes on the CHM", low=0),
        Param("smoothing", float, 0.0, "sigma of the gaussian that smooths the CHM before tops and crowns; 0: "
              "none (0.5 m: fewer tops on broad crowns, fewer trees found in dense stands, README)", unit="m",
              low=0),
        Param("join_distance", float, 3.0, "CHM cells of min_height or more that no crown grew into join the "
              "nearest crown within this distance; 0: they stay no tree", unit="m", low=0),
    )
    family = "its"

    def tops(self, xy, height):
        """(row, col) tops, the CHM, its origin and each point's cell, for points (xy, height)."""
        chm, origin, cell = canopy_height_model(xy, height, self.resolution, self.fill_passes)
        if self.smoothing > 0:
            empty = np.isnan(chm)
            chm = np.where(empty, np.nan, ndimage.gaussian_filter(np.where(empty, 0.0, chm),
                                                                  self.smoothing / self.resolution))
        tops = locate_tops(chm, self.resolution, self.min_height, self.window, self.ws_slope, self.ws_intercept)
        return tops, chm, origin, cell

    def lowest_tree_height(self) -> float:
        """Points lower than this (m) are no tree: :func:`segment_trees` refuses a cloud with none higher."""
        return float(self.min_height)

    def segment(self, ctx: "SegmentContext") -> np.ndarray:
        """Tree label per point of the cloud :func:`segment_trees` prepared (0: no tree; any numbering)."""
        veg = ctx.vegetation(self.min_height)
        xy, hag = ctx.xyz[veg, :2], ctx.hag[veg]
        tops, chm, _, cell = self.tops(xy, hag)
        crowns = _grow_crowns(chm, tops, self.resolution, self.min_height, self.th_seed, self.th_crown,
                              self.max_crown_diameter)
        if self.join_distance > 0 and crowns.any():
            # vegetation cells the growing rules left out take the nearest crown's label
            lost = (crowns == 0) & (np.nan_to_num(chm, nan=-np.inf) >= self.min_height)
            dist, (rr, cc) = ndimage.distance_transform_edt(crowns == 0, return_indices=True)
            near = lost & (dist * self.resolution <= self.join_distance)
            crowns = crowns.copy()
            crowns[near] = crowns[rr[near], cc[near]]
        labels = np.zeros(len(ctx.xyz), dtype=np.int64)
        labels[veg] = crowns[cell[:, 0], cell[:, 1]]
        ctx.info.update(n_tops=len(tops))
        return labels


# ================================================================================================ GAE
_GAE_PRESETS = {
    # Fekry et al. 2023, as published: every non-ground point, radius outlier filter, 2D KNN (K=250) on
    # voxel centroids, XYZ node features, GCN(ReLU)-GCN encoder, inner-product decoder, BCE with logits,
    # Adam lr=0.01, 250 epochs, edges kept where p > 0.5, trees = connected components.
    "paper": dict(voxel_size=0.5, outliers=True, understory_height=None, graph="2d", k=250,
                  max_edge_length=None, node_features="xyz", hidden_channels=32, out_channels=16,
                  lr=0.01, epochs=250, max_train_edges=2_000_000, partition="components", threshold=0.5,
                  edge_cost="gae", horizontal_weight=1.0, cost_floor=0.05, stem_seeds=False, max_stem_offset=3.0,
                  crown_ratio=0.35, join_distance=0.0, negatives="uniform", merge_tops=False,
                  airborne_crowns=False, min_stem_share=0.0, min_relative_height=0.0,
                  min_tree_height=2.0,
                  min_tree_voxels=5, attach_low_points=False),
    # Measured best on real scans (benchmarks/real_trees.py): the seeded geodesic cut on edge lengths.
    # The autoencoder's decoded probabilities did not help there (with uniform or crown negatives,
    # README "Trees on real data"), so the default does not train it; "learned" does.
    "default": dict(voxel_size=0.25, outliers=False, understory_height=1.5, graph="3d", k=12,
                    max_edge_length=1.0, node_features="geometric", hidden_channels=32, out_channels=16,
                    lr=0.01, epochs=30, max_train_edges=1_000_000, partition="seeded", threshold=0.5,
                    edge_cost="length", horizontal_weight=8.0, cost_floor=0.05, stem_seeds=True,
                    max_stem_offset=3.0, crown_ratio=0.5, join_distance=3.0, negatives="crowns", merge_tops=True,
                    airborne_crowns=True, min_stem_share=0.15, min_relative_height=0.25,
                    min_tree_height=2.0, min_tree_voxels=5, attach_low_points=True),
}
# The default with the autoencoder: edge costs scaled by the decoded probabilities, learned against the
# edges that join two different trees of the seeds' first cut.
_GAE_PRESETS["learned"] = dict(_GAE_PRESETS["default"], edge_cost="gae")

_OFF_LENGTHS = ("understory_height", "max_edge_length")  # False (off_ok) switches these off


def _preset(help_text: str, kind, **bounds) -> dict:
    """The keyword arguments of a Param whose default None means "the preset's value"."""
    return dict(type=kind, default=None, help=help_text + "; none: the preset's", none_ok=True, **bounds)


class GAESegmenter(Configurable):
    """Graph-autoencoder tree segmentation (Fekry et al. 2023), on PyTorch Geometric.

    Parameters: :attr:`PARAMS`. Every parameter left at None takes the preset's value; :meth:`config`
    gives the resolved set, which :meth:`params` reports. ``preset="paper"``: the published method;
    ``"default"``: the configuration measured best on real scans (seeded geodesic cut on edge lengths, no
    training); ``"learned"``: the default with edge costs scaled by the autoencoder's decoded
    probabilities.

    Notes
    -----
    ``partition="components"`` keeps edges with p > `threshold`, trees = connected components (the paper);
    ``"seeded"``: tree tops from the CHM local maxima seed a shortest-path cut of the graph, an edge costing
    ``L * (1 - p + cost_floor)`` with ``L = horizontal_weight * |dxy| + |dz|`` and p its decoded probability
    (``edge_cost="length"``: L alone, the ablation without the autoencoder).

    ``stem_seeds``: on dense data (ground-based or dense drone scans, measured or given as ``platform``) the
    stems of :func:`find_stems` (columns filled 0.5-2 m above ground) seed the cut: every tree whose stem is
    seen gets exactly one seed, however many tops its crown has. A CHM top reached from a stem and within
    ``max(max_stem_offset, crown_ratio x top height)`` of it belongs to that stem's tree; the other tops
    (trees whose stem was not seen) seed trees of their own, and with ``merge_tops`` two of one graph piece
    closer than `crown_ratio` x the higher one's height seed one tree (a broad crown whose stem is hidden
    has several tops). Airborne data keep the tops, and with ``airborne_crowns`` their trees are the CHM
    crowns of :class:`CHMSegmenter` grown from the same tops: a scan from above shows crowns, not the stems
    and branches the graph follows. Dense data whose stems are hidden are treated the same way: when
    :func:`find_stems` finds fewer stems than `min_stem_share` of the CHM tops (a drone over a closed canopy:
    spanner's UAS clip, 1 stem for 20 tops, where the ground-based scans of the same plot show 10 for 22),
    the trees are the CHM crowns; the share measured is ``stem_share`` in the info.

    ``negatives="crowns"``: half of the autoencoder's negative pairs are the graph edges that join two
    different trees when the seeds grow without the decoder (those edges are then no positives); "uniform":
    uniform random node pairs (the paper).
    """

    PARAMS = (
        Param("preset", str, "default", "parameter set: paper (published), default (measured best on real scans), "
              "learned (default + autoencoder edge costs)", choices=tuple(_GAE_PRESETS)),
        Param("seed", int, 0, "seeds torch and numpy; the same seed gives the same treeID", low=0),
        Param("voxel_size", **_preset("voxel edge; the graph nodes are voxel centroids", float, unit="m", low=0,
                                      low_open=True)),
        Param("outliers", **_preset("radius outlier filter (the paper's) on the voxel centroids", bool)),
        Param("understory_height", **_preset("drop points lower than this above ground before the graph; false: "
                                             "keep every non-ground point", float, unit="m", off_ok=True)),
        Param("graph", **_preset("K nearest neighbours in xy (the paper) or in xyz", str, choices=("2d", "3d"))),
        Param("k", **_preset("neighbours per node (paper: 250)", int, low=1)),
        Param("max_edge_length", **_preset("drop graph edges longer than this (3D); false: no limit", float,
                                           unit="m", low=0, low_open=True, off_ok=True)),
        Param("node_features", **_preset("xyz: standardised coordinates (the paper); geometric: also height, "
                                         "verticality, linearity", str, choices=("xyz", "geometric"))),
        Param("hidden_channels", **_preset("width of the first GCN layer", int, low=1)),
        Param("out_channels", **_preset("width of the second GCN layer (the embedding)", int, low=1)),
        Param("lr", **_preset("Adam learning rate (paper: 0.01)", float, low=0, low_open=True)),
        Param("epochs", **_preset("training epochs (paper: 250)", int, low=1)),
        Param("max_train_edges", **_preset("positive edges drawn per epoch (as many negatives): bounds memory",
                                           int, low=1)),
        Param("partition", **_preset("components: edges with p > threshold, trees = connected components; "
                                     "seeded: a shortest-path cut from the tree tops", str,
                                     choices=("components", "seeded"))),
        Param("threshold", **_preset("edge probability kept by partition=components", float, low=0, high=1)),
        Param("edge_cost", **_preset("cost of an edge in the seeded cut: gae (length x decoded probability) or "
                                     "length", str, choices=("gae", "length"))),
        Param("horizontal_weight", **_preset("weight of an edge's horizontal part in the seeded cut", float,
                                             low=0)),
        Param("cost_floor", **_preset("added to 1 - p so that sure edges still cost their length", float, low=0)),
        Param("stem_seeds", **_preset("on dense data, stems seed the cut (one seed per seen stem)", bool)),
        Param("max_stem_offset", **_preset("a top within this of a stem belongs to its tree", float, unit="m",
                                           low=0)),
        Param("crown_ratio", **_preset("... or within crown_ratio x the top's height", float, low=0)),
        Param("negatives", **_preset("the autoencoder's negative pairs: uniform or crowns", str,
                                     choices=("uniform", "crowns"))),
        Param("merge_tops", **_preset("tops no stem explains, close in one graph piece, seed one tree", bool)),
        Param("airborne_crowns", **_preset("on airborne data the trees are the CHM crowns", bool)),
        Param("min_stem_share", **_preset("with airborne_crowns, dense data with fewer stems than this share of "
                                          "the CHM tops take the CHM crowns too", float, low=0)),
        Param("min_relative_height", **_preset("segments lower than this share of the median segment height are "
                                               "understorey, not trees", float, low=0, high=1)),
        Param("join_distance", **_preset("graph nodes no seed reaches, min_tree_height or higher, join the tree "
                                         "of the nearest reached node within this; 0: no tree", float, unit="m",
                                         low=0)),
        Param("min_tree_height", **_preset("segments lower than this are not trees; also the lowest tree top",
                                           float, unit="m", low=0)),
        Param("min_tree_voxels", **_preset("segments with fewer voxels are not trees", int, low=1)),
        Param("attach_low_points", **_preset("points under understory_height right below a tree's lowest voxels "
                                             "(stems) join that tree", bool)),
        Param("n_jobs", int, None, "torch threads; none: torch's default", low=1, none_ok=True),
        Param("verbose", bool, False, "log the training loss every 25 epochs (logger forestseg.trees, INFO)"),
    )
    family = "its"

    def config(self) -> dict:
        """The preset's values with this object's overrides (None = preset value)."""
        cfg = dict(_GAE_PRESETS[self.preset])
        for name in cfg:
            value = getattr(self, name)
            if value is not None:
                cfg[name] = None if (value is False and name in _OFF_LENGTHS) else value
        return cfg

    def params(self) -> dict:
        """Every parameter, the preset's values resolved (:meth:`config`; a length switched off is False):
        what the run used, and what gives the same segmenter again."""
        resolved = {k: (False if v is None and k in _OFF_LENGTHS else v) for k, v in self.config().items()}
        return {p.name: getattr(self, p.name) for p in self.PARAMS} | resolved

    def replace(self, **changes):
        raw = {p.name: getattr(self, p.name) for p in self.PARAMS}  # unresolved: a new preset still applies
        return type(self)(**{**raw, **changes})

    # ------------------------------------------------------------------------------------------ work
    def lowest_tree_height(self) -> float:
        """Points lower than this (m) are no tree: :func:`segment_trees` refuses a cloud with none higher."""
        return float(self.config()["min_tree_height"])

    def segment(self, ctx: "SegmentContext") -> np.ndarray:
        """Tree label per point of the cloud :func:`segment_trees` prepared (0: no tree; any numbering)."""
        cfg = self.config()
        low = cfg["understory_height"]
        veg = ctx.vegetation(low if low is not None else -np.inf)
        if not (ctx.hag[veg] >= cfg["min_tree_height"]).any():
            raise EmptyCloudError(f"segment_trees: no vegetation point above min_tree_height="
                                  f"{cfg['min_tree_height']:g} m")
        if cfg["partition"] == "seeded" and cfg["airborne_crowns"] and ctx.info.get("platform") == "airborne":
            # airborne scans see crowns from above, not the stems and branches a graph would follow: the
            # CHM crowns are the trees (MixedConifer: graph 64 % of the canopy points in a tree, CHM 100 %)
            ctx.info.update(crowns="CHM (airborne)")
            return CHMSegmenter(min_height=cfg["min_tree_height"]).segment(ctx)
        stem_of = np.zeros(len(ctx.xyz), dtype=np.int64)
        use_stems = cfg["stem_seeds"] and ctx.info.get("platform") == "dense"
        if use_stems:
            # stems are searched low, where even small trees with low crowns show them; their points join
            # the graph below the understorey cut, so each stem reaches up into its crown
            stem_of, _ = find_stems(ctx.xyz, np.where(ctx.vegetation(-np.inf), ctx.hag, -1.0))
            if cfg["airborne_crowns"] and cfg["min_stem_share"] > 0:
                tall = ctx.vegetation(cfg["min_tree_height"])
                n_tops = len(CHMSegmenter(min_height=cfg["min_tree_height"]).tops(ctx.xyz[tall, :2],
                                                                                  ctx.hag[tall])[0])
                share = len(np.unique(stem_of[stem_of > 0])) / max(n_tops, 1)
                ctx.info.update(stem_share=round(share, 3))
                if share < cfg["min_stem_share"]:
                    # the scan sees the crowns but (almost) none of their stems: crowns from above, as airborne
                    ctx.info.update(crowns="CHM (stems hidden)")
                    return CHMSegmenter(min_height=cfg["min_tree_height"]).segment(ctx)
            veg = veg | (stem_of > 0)
        idx = np.flatnonzero(veg)
        centroids, vox, counts = voxel_downsample(ctx.xyz[idx], cfg["voxel_size"])
        vhag = np.bincount(vox, weights=ctx.hag[idx]) / counts
        vstem = np.zeros(len(centroids), dtype=np.int64)
        np.maximum.at(vstem, vox, stem_of[idx])
        keep = np.ones(len(centroids), dtype=bool)
        if cfg["outliers"] and len(centroids) > 2:
            keep = ~RadiusOutliers(radius=4.0 * cfg["voxel_size"], multiplier=2.0).mask(centroids)
        nodes = np.flatnonzero(keep)
        k = cfg["k"]
        if len(nodes) <= k:
            raise EmptyCloudError(f"segment_trees: {len(nodes)} voxel(s) of vegetation, more than k={k} needed "
                                  f"(lower k or voxel_size)")
        xyz, hag, node_stem = centroids[nodes], vhag[nodes], vstem[nodes]
        src, dst, length = _knn_edges(xyz, k, cfg["graph"], cfg["max_edge_length"])
        x = _node_features(xyz, hag, cfg["node_features"], cfg["voxel_size"])
        n = len(xyz)
        if cfg["partition"] == "components":
            prob = self._learn(x, src, dst, n, None, ctx)
            on = prob > cfg["threshold"]
            adj = coo_matrix((np.ones(int(on.sum())), (src[on], dst[on])), shape=(n, n))
            _, node_label = connected_components(adj, directed=False)
            node_label = node_label + 1
        else:
            d = xyz[dst] - xyz[src]
            cost = cfg["horizontal_weight"] * np.hypot(d[:, 0], d[:, 1]) + np.abs(d[:, 2]) + 1e-9  # csgraph drops 0
            graph = csr_matrix((cost, (src, dst)), shape=(n, n))
            seeds, seed_label = self._seeds(xyz, hag, graph, node_stem, cfg, ctx)
            if cfg["edge_cost"] == "gae" and len(seeds):
                cross = None
                if cfg["negatives"] == "crowns":
                    # the trees the seeds grow without the decoder say which neighbours lie in different
                    # crowns: those edges are the negatives that matter, the others the positives
                    first = _multi_source(graph, seeds, seed_label, n)
                    cross = (first[src] != first[dst]) & (first[src] > 0) & (first[dst] > 0)
                prob = self._learn(x, src, dst, n, cross, ctx)
                graph = csr_matrix((cost * (1.0 - prob + cfg["cost_floor"]), (src, dst)), shape=(n, n))
            node_label = np.zeros(n, dtype=np.int64)
            if len(seeds):
                node_label = _multi_source(graph, seeds, seed_label, n)
                node_label = _join_nearest(xyz, hag, node_label, cfg["min_tree_height"], cfg["join_distance"])
        node_label = _filter_segments(node_label, hag, cfg["min_tree_height"], cfg["min_tree_voxels"],
                                      cfg["min_relative_height"])

        voxel_label = np.zeros(len(centroids), dtype=np.int64)
        voxel_label[nodes] = node_label
        labels = np.zeros(len(ctx.xyz), dtype=np.int64)
        labels[idx] = voxel_label[vox]  # every point takes its voxel's label
        if cfg["attach_low_points"] and low is not None:
            labels = _attach_low_points(ctx, labels, low, cfg["voxel_size"])
        return labels

    def _learn(self, x, src, dst, n, cross, ctx):
        """Train the autoencoder on the graph and decode every graph edge's probability. `cross` (bool per
        edge, or None for uniform random negatives) marks the edges to learn as negatives."""
        t0 = time.perf_counter()
        prob, stats = _train_and_decode(x, src, dst, n, self.config(), self.seed, self.n_jobs, self.verbose,
                                        cross)
        ctx.info.update(stats, n_nodes=n, n_edges=len(src), train_time_s=time.perf_counter() - t0)
        return prob

    def _seeds(self, xyz, hag, graph, node_stem, cfg, ctx):
        """Seed nodes and their tree labels: the stems found, and the CHM tree tops that no stem explains."""
        veg = ctx.vegetation(cfg["min_tree_height"])
        top_nodes = _top_nodes(ctx.xyz[veg], ctx.hag[veg], xyz, cfg["min_tree_height"])
        n = len(xyz)
        stem_nodes = np.flatnonzero(node_stem > 0)
        n_stems = len(np.unique(node_stem[stem_nodes]))
        ctx.info.update(n_tops=len(top_nodes), n_stems=n_stems)
        if not n_stems:
            return top_nodes, np.arange(1, len(top_nodes) + 1)
        # a top reached from a stem, no farther from it than a crown reaches, is that stem's tree (broad
        # and many-topped crowns stay one tree); the others are trees whose stem was not seen
        _, stem_label = np.unique(node_stem[stem_nodes], return_inverse=True)
        stem_label = stem_label.ravel() + 1
        of_stem = _multi_source(graph, stem_nodes, stem_label, n)
        count = np.maximum(np.bincount(stem_label), 1)
        centre = np.column_stack([np.bincount(stem_label, weights=xyz[stem_nodes, a]) / count for a in range(2)])
        owner = of_stem[top_nodes]
        offset = np.hypot(*(xyz[top_nodes, :2] - centre[owner]).T)
        reach = np.maximum(cfg["max_stem_offset"], cfg["crown_ratio"] * hag[top_nodes])
        # a top no stem reaches is a tree only if its graph piece comes down to where stems are seen; a
        # floating piece of crown (a gap in the scan) joins the nearest tree instead
        _, piece = connected_components(graph, directed=False)
        piece_low = np.full(piece.max() + 1, np.inf)
        np.minimum.at(piece_low, piece, hag)
        grounded = piece_low[piece[top_nodes]] <= STEM_BAND[1] + 1.0
        extra = top_nodes[((owner == 0) & grounded) | ((owner > 0) & (offset > reach))]
        group = _one_crown(xyz[extra], hag[extra], piece[extra], cfg["crown_ratio"]) if cfg["merge_tops"] \
            else np.arange(len(extra))
        ctx.info.update(n_tops_without_stem=len(extra), n_trees_without_stem=len(np.unique(group)))
        return np.concatenate([stem_nodes, extra]), np.concatenate([stem_label, n_stems + 1 + group])


for _name, _values in _GAE_PRESETS.items():  # a preset is checked where it is defined, like PRESETS
    check_values(f"GAESegmenter preset {_name!r}", GAESegmenter.PARAMS, _values, fill=False)


def _one_crown(xyz, hag, piece, crown_ratio):
    """Group tops of one crown: two tops of one graph piece closer than `crown_ratio` x the higher one's
    height are one tree (transitively). Returns a group 0..g-1 per top."""
    n = len(xyz)
    if n < 2:
        return np.zeros(n, dtype=np.int64)
    pairs = cKDTree(xyz[:, :2]).query_pairs(crown_ratio * float(hag.max()), output_type="ndarray")
    d = np.hypot(*(xyz[pairs[:, 0], :2] - xyz[pairs[:, 1], :2]).T)
    ok = (d <= crown_ratio * np.maximum(hag[pairs[:, 0]], hag[pairs[:, 1]])) & \
        (piece[pairs[:, 0]] == piece[pairs[:, 1]])
    pairs = pairs[ok]
    _, group = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)),
                                    directed=False)
    return group.astype(np.int64)


def _top_nodes(pts_xyz, pts_hag, node_xyz, min_height):
    """Graph nodes of the CHM tree tops: the node nearest to the highest point of each top's cell."""
    if not len(pts_xyz):
        return np.zeros(0, dtype=np.int64)
    tops, chm, _, cell = CHMSegmenter(min_height=min_height).tops(pts_xyz[:, :2], pts_hag)
    cell_key = cell[:, 0] * chm.shape[1] + cell[:, 1]
    top_key = tops[:, 0] * chm.shape[1] + tops[:, 1]
    order = np.lexsort((-pts_hag, cell_key))
    first = np.ones(len(order), dtype=bool)
    first[1:] = cell_key[order[1:]] != cell_key[order[:-1]]
    highest = np.full(int(cell_key.max()) + 1, -1, dtype=np.int64)
    highest[cell_key[order[first]]] = order[first]
    apex = highest[top_key]
    if not len(apex):
        return np.zeros(0, dtype=np.int64)
    _, nodes = cKDTree(node_xyz).query(pts_xyz[apex])
    return np.unique(np.asarray(nodes, dtype=np.int64))


def _join_nearest(xyz, hag, label, min_height, max_distance):
    """Nodes no seed reached (graph pieces cut off by gaps in sparse or occluded scans) take the label of
    the nearest labelled node within `max_distance` (m), so no crown is left without a tree."""
    lost = np.flatnonzero((label == 0) & (hag >= min_height))
    done = np.flatnonzero(label > 0)
    if not len(lost) or not len(done):
        return label
    dist, near = cKDTree(xyz[done]).query(xyz[lost], distance_upper_bound=max_distance)
    hit = np.isfinite(dist)
    out = label.copy()
    out[lost[hit]] = label[done[near[hit]]]
    return out


def _multi_source(graph, nodes, labels, n):
    """Label every node with the label of its nearest source (shortest path); 0 where unreachable."""
    _, _, sources = dijkstra(graph, directed=False, indices=nodes, min_only=True, return_predecessors=True)
    of = np.zeros(n, dtype=np.int64)
    of[nodes] = labels
    return np.where(sources >= 0, of[np.maximum(sources, 0)], 0)


def _knn_edges(xyz, k, graph, max_edge_length):
    """Undirected KNN graph as unique pairs (src < dst), with 3D lengths."""
    pts = xyz[:, :2] if graph == "2d" else xyz
    _, nbr = cKDTree(pts).query(pts, k=k + 1)
    n = len(xyz)
    src = np.repeat(np.arange(n, dtype=np.int64), k)
    dst = nbr[:, 1:].astype(np.int64).ravel()
    a, b = np.minimum(src, dst), np.maximum(src, dst)
    keep = a != b
    key = np.unique(a[keep] * n + b[keep])
    src, dst = key // n, key % n
    length = np.linalg.norm(xyz[src] - xyz[dst], axis=1)
    if max_edge_length is not None:
        ok = length <= max_edge_length
        src, dst, length = src[ok], dst[ok], length[ok]
    return src, dst, length


def _node_features(xyz, hag, kind, voxel_size):
    centred = xyz - xyz.mean(axis=0)
    scale = centred.std() or 1.0
    cols = [centred / scale]
    if kind == "geometric":
        from .features import compute_features

        feats = compute_features(xyz, radius=max(3.0 * voxel_size, 0.5), features=("verticality", "linearity"))
        extra = np.column_stack([np.nan_to_num(feats["verticality"]), np.nan_to_num(feats["linearity"])])
        cols += [(hag / max(hag.max(), 1e-9))[:, None], extra]
    return np.column_stack(cols).astype(np.float32)


def _train_and_decode(x, src, dst, n, cfg, seed, n_jobs, verbose, cross=None):
    """Train the GAE on the graph (src, dst) and decode the probability of every graph edge.

    Positives are the graph's edges; negatives uniform random node pairs, or, where `cross` (bool per
    edge) is given, half of them the edges it marks (which are then no positives). Torch's thread count
    and deterministic-algorithms flag are restored afterwards."""
    import torch

    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    try:
        with warnings.catch_warnings():  # torch's and PyG's notices to developers are no news to users
            for notice in (r".*[Ss]parse CSR tensor support is in beta", r"Sparse invariant checks are implicitly",
                           r"`torch\.jit\.script` is deprecated"):
                warnings.filterwarnings("ignore", message=notice)
            return _train_and_decode_impl(x, src, dst, n, cfg, seed, n_jobs, verbose, cross)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


def _train_and_decode_impl(x, src, dst, n, cfg, seed, n_jobs, verbose, cross):
    try:
        import torch
        import torch.nn.functional as F
        from torch_geometric.nn import GAE, GCNConv
    except ImportError as exc:  # pragma: no cover
        raise ImportError("GAESegmenter needs PyTorch and PyTorch Geometric: "
                          "pip install torch==2.13.0 torch_geometric") from exc

    if n_jobs is not None:
        torch.set_num_threads(int(n_jobs))
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    gen = torch.Generator().manual_seed(seed)

    # symmetric normalised adjacency with self loops, D^-1/2 (A + I) D^-1/2, as a sparse CSR tensor:
    # GCNConv(normalize=False) then runs one sparse-dense product per layer, O(N K) memory.
    rows = np.concatenate([src, dst, np.arange(n)])
    cols = np.concatenate([dst, src, np.arange(n)])
    deg = np.bincount(rows, minlength=n).astype(np.float64)
    dinv = 1.0 / np.sqrt(deg)
    adj = csr_matrix((dinv[rows] * dinv[cols], (rows, cols)), shape=(n, n))
    adj.sort_indices()
    adj_t = torch.sparse_csr_tensor(torch.from_numpy(adj.indptr.astype(np.int64)),
                                    torch.from_numpy(adj.indices.astype(np.int64)),
                                    torch.from_numpy(adj.data.astype(np.float32)), size=(n, n))

    class SymmetricSpMM(torch.autograd.Function):
        """A @ h for a constant symmetric sparse A: the backward pass reuses A (A^T = A) instead of
        transposing the CSR tensor, 4-8x faster on the CPU."""

        @staticmethod
        def forward(ctx, a, h):
            ctx.a = a
            return a @ h

        @staticmethod
        def backward(ctx, grad):
            return None, ctx.a @ grad

    class SymmetricGCNConv(GCNConv):
        """GCNConv on a precomputed, symmetric, normalised sparse adjacency."""

        def message_and_aggregate(self, adj_t, x):
            return SymmetricSpMM.apply(adj_t, x)

    class Encoder(torch.nn.Module):
        def __init__(self, fin, hidden, out):
            super().__init__()
            self.conv1 = SymmetricGCNConv(fin, hidden, normalize=False)
            self.conv2 = SymmetricGCNConv(hidden, out, normalize=False)

        def forward(self, feat, a):
            return self.conv2(F.relu(self.conv1(feat, a)), a)

    model = GAE(Encoder(x.shape[1], cfg["hidden_channels"], cfg["out_channels"]))
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    feat = torch.from_numpy(x)
    pos_all = torch.from_numpy(np.stack([src, dst]))
    e = pos_all.shape[1]
    cross = np.zeros(e, dtype=bool) if cross is None else np.asarray(cross, dtype=bool)
    pos_train = pos_all[:, torch.from_numpy(np.flatnonzero(~cross))]
    neg_pool = pos_all[:, torch.from_numpy(np.flatnonzero(cross))]
    e_pos = pos_train.shape[1]
    m = min(e_pos, cfg["max_train_edges"])
    losses = []
    t0 = time.perf_counter()
    for epoch in range(cfg["epochs"]):
        model.train()
        opt.zero_grad()
        z = model.encode(feat, adj_t)
        pos = pos_train if m == e_pos else pos_train[:, torch.randint(0, e_pos, (m,), generator=gen)]
        neg = torch.randint(0, n, (2, m), generator=gen)  # uniform pairs: ~k/n of them are true edges
        if neg_pool.shape[1]:  # half of the negatives from the pairs that matter
            half = m // 2
            neg[:, :half] = neg_pool[:, torch.randint(0, neg_pool.shape[1], (half,), generator=gen)]
        logits = torch.cat([model.decode(z, pos, sigmoid=False), model.decode(z, neg, sigmoid=False)])
        target = torch.cat([torch.ones(m), torch.zeros(m)])
        loss = F.binary_cross_entropy_with_logits(logits, target)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if verbose and (epoch % 25 == 0 or epoch == cfg["epochs"] - 1):
            logger.info("GAE epoch %4d loss %.4f", epoch, losses[-1])
    train_s = time.perf_counter() - t0
    model.eval()
    prob = np.empty(e, dtype=np.float64)
    with torch.no_grad():
        z = model.encode(feat, adj_t)
        for start in range(0, e, 1_000_000):  # decode the candidate edges only, in chunks
            stop = min(e, start + 1_000_000)
            prob[start:stop] = model.decode(z, pos_all[:, start:stop], sigmoid=True).double().numpy()
    stats = {"final_loss": losses[-1] if losses else float("nan"), "epochs": cfg["epochs"],
             "train_edges_per_s": 2.0 * m * cfg["epochs"] / max(train_s, 1e-9), "loss_history": losses,
             "edge_probability": prob}
    return prob, stats


def _filter_segments(label, hag, min_height, min_voxels, relative_height=0.0):
    """Zero the segments that are too low or too small -- lower than `min_height`, or than
    `relative_height` x the median height of the others (shrubs and understorey under a canopy) -- and
    renumber the others 1..n."""
    if not label.any():
        return label
    top = np.zeros(label.max() + 1)
    np.maximum.at(top, label, hag)
    size = np.bincount(label, minlength=label.max() + 1)
    good = (top >= min_height) & (size >= min_voxels)
    good[0] = False
    if relative_height > 0 and good.any():
        good &= top >= relative_height * float(np.median(top[good]))
    new = np.zeros(len(good), dtype=np.int64)
    new[good] = np.arange(1, int(good.sum()) + 1)
    return new[label]


def _attach_low_points(ctx, labels, low, voxel_size):
    """Points under the understory cut, within one voxel (xy) of a tree point in the 1.5 m above the cut
    (the stem continuing downwards), take that tree's id."""
    band = (labels > 0) & (ctx.hag >= low) & (ctx.hag < low + 1.5)
    below = ctx.vegetation(-np.inf) & (ctx.hag < low)
    if not band.any() or not below.any():
        return labels
    tree = cKDTree(ctx.xyz[band, :2])
    dist, nearest = tree.query(ctx.xyz[below, :2], distance_upper_bound=voxel_size)
    hit = np.isfinite(dist)
    out = labels.copy()
    target = np.flatnonzero(below)[hit]
    out[target] = labels[np.flatnonzero(band)[nearest[hit]]]
    return out


# ================================================================================================ verb
class SegmentContext:
    """What the verb prepared for an algorithm: coordinates, noise/ground masks, height above ground, and
    what was measured of the data (``info``: density, platform, ground source, isolated points)."""

    def __init__(self, xyz, noise, ground, hag, info=None):
        self.xyz, self.noise, self.ground, self.hag = xyz, noise, ground, hag
        self.info: dict = dict(info or {})

    def vegetation(self, min_height: float) -> np.ndarray:
        return ~self.noise & ~self.ground & (self.hag >= min_height)


#: Points of a height-normalised cloud without ground class that lie lower than this (m) are its ground.
GROUND_HEIGHT = 0.1
#: Share of raised cells (see :func:`lower_envelope`) above which a cloud is taken as trees without ground.
TREE_ONLY_SHARE = 0.45


def _prepare(cloud: PointCloud, platform: str | None = None) -> SegmentContext:
    """Noise, ground and heights for the segmenters, from what the cloud holds.

    Noise: classes 7 and 18, and the isolated points of :func:`isolated_points` (raw scans arrive with
    their noise unclassified; tree tops must not be found on it). Ground: class 2 when present; else a
    cloud of trees alone (:func:`lower_envelope`) has no ground and its heights are measured from its
    lowest points; else CSF. The cloud's own ``HeightAboveGround`` is used when present (without class 2,
    its points under :data:`GROUND_HEIGHT` are the ground)."""
    classification = point_classes(cloud)
    xyz = cloud.xyz
    noise = np.isin(classification, NOISE_CLASSES)
    measured = measure_cloud(xyz[~noise]) if (~noise).any() else measure_cloud(xyz)
    if platform is not None:
        measured["platform"] = platform
    ground = classification == GROUND
    cand = np.flatnonzero(~noise & ~ground)
    cell = 0.5 if measured["platform"] == "dense" else float(np.clip(2.5 * measured["spacing_m"], 0.5, 2.0))
    isolated = np.zeros(len(cloud), dtype=bool)
    isolated[cand] = isolated_points(xyz[cand], cell)
    noise = noise | isolated
    measured.update(n_isolated=int(isolated.sum()), isolation_cell_m=cell)
    hag = None
    if "HeightAboveGround" in cloud.attrs:
        hag = np.asarray(cloud.attrs["HeightAboveGround"], dtype=np.float64)
        measured["ground"] = "HeightAboveGround field"
    if not ground.any() and hag is not None:
        ground = ~noise & (hag < GROUND_HEIGHT)  # height-normalised: the ground is at 0, no need to find it
        measured["ground"] = f"HeightAboveGround < {GROUND_HEIGHT:g} m"
    if not ground.any():
        cand = np.flatnonzero(~noise)
        if len(cand) < 3:
            raise EmptyCloudError(f"segment_trees: {cloud.source}: fewer than 3 points that are not noise")
        surface, raised = lower_envelope(xyz[cand])
        measured["raised_cell_share"] = round(raised, 3)
        if raised > TREE_ONLY_SHARE:
            measured.setdefault("ground", "none (trees alone): heights above the stem bases")
            if hag is None:
                hag = np.full(len(cloud), -1.0)  # noise: below every tree
                hag[cand] = np.maximum(xyz[cand, 2] - surface, 0.0)
        else:
            ground = np.zeros(len(cloud), dtype=bool)
            ground[cand] = CSF().ground_mask(xyz[cand])
            measured.setdefault("ground", "CSF")
    else:
        measured.setdefault("ground", "class 2")
    if hag is None:
        if not ground.any():
            raise EmptyCloudError(f"segment_trees: {cloud.source}: no ground point found")
        hag = xyz[:, 2] - ground_model(xyz[ground])(xyz[:, :2])
    return SegmentContext(xyz, noise, ground, hag, measured)


def _renumber(labels: np.ndarray, xyz: np.ndarray, hag: np.ndarray) -> np.ndarray:
    """Tree ids 1..n by decreasing tree height (ties by apex x, y): independent of internal numbering."""
    out = np.zeros(len(labels), dtype=np.int32)
    ids, inv = np.unique(labels, return_inverse=True)
    inv = inv.ravel()
    if ids[0] != 0:
        ids = np.concatenate([[0], ids])
        inv = inv + 1
    top = np.full(len(ids), -np.inf)
    np.maximum.at(top, inv, hag)
    apex = _apex_index(inv, hag, len(ids))
    ax = np.where(apex >= 0, xyz[np.maximum(apex, 0), 0], 0.0)
    ay = np.where(apex >= 0, xyz[np.maximum(apex, 0), 1], 0.0)
    order = np.lexsort((ay[1:], ax[1:], -top[1:])) + 1
    new = np.zeros(len(ids), dtype=np.int32)
    new[order] = np.arange(1, len(order) + 1, dtype=np.int32)
    out[:] = new[inv]
    return out


def _apex_index(group: np.ndarray, hag: np.ndarray, n_groups: int) -> np.ndarray:
    """Index of the highest point of every group (-1 for an empty group)."""
    order = np.lexsort((-hag, group))
    first = np.ones(len(order), dtype=bool)
    first[1:] = group[order[1:]] != group[order[:-1]]
    apex = np.full(n_groups, -1, dtype=np.int64)
    apex[group[order[first]]] = order[first]
    return apex


def _circle_fits(xy: np.ndarray, group: np.ndarray, n: int):
    """Least-squares circle (Kasa fit: x² + y² + D x + E y + F = 0) through the points of each group,
    all groups at once from per-group sums. Returns centres (n, 2), radii (n,) and the RMS distance of the
    points to their circle (n,); NaN where a group has fewer than 3 points or a degenerate fit."""
    count = np.bincount(group, minlength=n).astype(np.float64)
    safe = np.maximum(count, 1.0)
    mean = np.column_stack([np.bincount(group, weights=xy[:, a], minlength=n) / safe for a in range(2)])
    u, v = (xy - mean[group]).T  # centred per group: well conditioned
    w = u * u + v * v

    def s(values):
        return np.bincount(group, weights=values, minlength=n)

    suu, svv, suv, su, sv = s(u * u), s(v * v), s(u * v), s(u), s(v)
    a = np.stack([np.stack([suu, suv, su], -1), np.stack([suv, svv, sv], -1), np.stack([su, sv, count], -1)], 1)
    rhs = -np.stack([s(u * w), s(v * w), s(w)], -1)
    centre = np.full((n, 2), np.nan)
    radius = np.full(n, np.nan)
    ok = count >= 3
    ok[ok] = np.abs(np.linalg.det(a[ok])) > 1e-12
    if ok.any():
        d, e, f = np.linalg.solve(a[ok], rhs[ok][..., None])[..., 0].T
        cu, cv = -d / 2.0, -e / 2.0
        r2 = cu * cu + cv * cv - f
        centre[ok] = mean[ok] + np.column_stack([cu, cv])
        radius[ok] = np.sqrt(np.where(r2 > 0, r2, np.nan))
    dist = np.hypot(*(xy - centre[group]).T) - radius[group]
    rms = np.sqrt(np.bincount(group, weights=np.nan_to_num(dist * dist, nan=0.0), minlength=n) / safe)
    rms[~np.isfinite(radius)] = np.nan
    return centre, radius, rms


def tree_table(xyz: np.ndarray, hag: np.ndarray, tree_id: np.ndarray, stem_band=(0.3, 2.0),
               min_stem_points: int = 3, dbh_band=(1.2, 1.4), crown_offset: float = 1.0) -> dict[str, np.ndarray]:
    """Per-tree attributes, as a dict of columns (:data:`TABLE_FIELDS`), one row per tree id > 0, lengths
    in metres rounded to the centimetre.

    ``dbh`` is the diameter of the circle fitted to the tree's points between `dbh_band` metres above
    ground (breast height, 1.3 m), where at least 5 points are there and the fit is plausible (points
    within 20 % of the radius of the circle on average, diameter under 3 m); NaN where the stem is not
    seen (airborne data). ``x, y`` is the stem position: that circle's centre, else the mean xy of the
    tree's points between ``stem_band`` metres above ground when it has at least `min_stem_points`
    there, else the centroid of its points (the crown seen from above). ``apex_*`` is the highest point (``apex_z`` absolute), ``height`` its height
    above ground, ``crown_base_height`` the height of the tree's lowest point more than `crown_offset`
    (m) plus the stem radius from the stem axis, ``crown_area`` the area of the convex hull of the tree's
    xy (m²), ``crown_diameter`` the diameter of the disc of that area.
    """
    tree_id = np.asarray(tree_id)
    mask = tree_id > 0
    ids, group = np.unique(tree_id[mask], return_inverse=True)
    group = group.ravel()
    n = len(ids)
    pts, h = xyz[mask], hag[mask]
    apex = _apex_index(group, h, n) if n else np.zeros(0, dtype=np.int64)
    stem = (h >= stem_band[0]) & (h <= stem_band[1])
    n_stem = np.bincount(group[stem], minlength=n)
    sx = np.bincount(group[stem], weights=pts[stem, 0], minlength=n)
    sy = np.bincount(group[stem], weights=pts[stem, 1], minlength=n)
    has_stem = n_stem >= min_stem_points
    # no stem seen (airborne): the crown's centroid, nearer the stem than the apex of a broad or leaning
    # crown (ALS views of the composed real trees, reference crowns: stems within 3 m F1 0.78 against 0.65)
    count = np.maximum(np.bincount(group, minlength=n), 1)
    cx, cy = (np.bincount(group, weights=pts[:, a], minlength=n) / count for a in (0, 1))
    x = np.where(has_stem, sx / np.maximum(n_stem, 1), cx)
    y = np.where(has_stem, sy / np.maximum(n_stem, 1), cy)
    breast = (h >= dbh_band[0]) & (h <= dbh_band[1])
    centre, radius, rms = _circle_fits(pts[breast, :2], group[breast], n)
    n_breast = np.bincount(group[breast], minlength=n)
    fitted = (n_breast >= 5) & (radius < 1.5) & (rms <= 0.2 * radius)
    dbh = np.where(fitted, 2.0 * radius, np.nan)
    x = np.where(fitted, centre[:, 0], x)
    y = np.where(fitted, centre[:, 1], y)
    off = np.hypot(pts[:, 0] - x[group], pts[:, 1] - y[group]) if n else np.zeros(0)
    in_crown = off > crown_offset + np.nan_to_num(dbh / 2.0)[group] if n else np.zeros(0, dtype=bool)
    crown_base = np.full(n, np.inf)
    np.minimum.at(crown_base, group[in_crown], h[in_crown])
    crown_base[~np.isfinite(crown_base)] = np.nan
    area = hull_areas(pts[:, :2], group, n)  # the area of the crown polygon of trees.gpkg
    cm = lambda v: np.round(v, 2)  # noqa: E731 -- centimetres: the precision of a field measurement
    return {
        "treeID": ids.astype(np.int32), "x": cm(x), "y": cm(y),
        "apex_x": cm(pts[apex, 0]) if n else np.zeros(0), "apex_y": cm(pts[apex, 1]) if n else np.zeros(0),
        "apex_z": cm(pts[apex, 2]) if n else np.zeros(0), "height": cm(h[apex]) if n else np.zeros(0),
        "dbh": cm(dbh), "crown_base_height": cm(crown_base),
        "crown_area": cm(area), "crown_diameter": cm(2.0 * np.sqrt(area / np.pi)),
        "n_points": np.bincount(group, minlength=n).astype(np.int64),
    }


#: ``platform`` choices of :func:`segment_trees`, and the data class each one means.
PLATFORMS = {"als": "airborne", "uls": "dense", "mls": "dense", "tls": "dense"}


def segment_trees(cloud: PointCloud, algorithm=None, attribute: str = "treeID", return_info: bool = False,
                  platform: str | None = None):
    """Segment individual trees.

    Parameters
    ----------
    cloud : PointCloud
        Any cloud; Classification 2 = ground is used when present (else CSF finds the ground), classes
        7 and 18 (noise) are never trees, ``HeightAboveGround`` is used when present.
    algorithm : GAESegmenter or CHMSegmenter, default=GAESegmenter()
    attribute : str, default="treeID"
        Name of the output field.
    return_info : bool, default=False
        Also return a dict of diagnostics: what was measured of the data (``points_per_m2``,
        ``spacing_m``, ``platform``, ``ground``, ``n_isolated``), number of stems and tops, graph size...
    platform : {"als", "uls", "mls", "tls"} or None, default=None
        The scanner, when known; None measures it from the point density (airborne below
        :data:`DENSE_POINTS_PER_M2` points per m², else ground-based or dense drone, whose stems are seen).

    Returns
    -------
    cloud : PointCloud
        A new cloud with `attribute` (int32, 1..n by decreasing tree height, 0 = not a tree) and
        ``HeightAboveGround`` (float32) for every input point.
    table : dict of str -> ndarray
        One row per tree, columns :data:`TABLE_FIELDS` (see :func:`tree_table`).
    info : dict
        Only with ``return_info=True``.

    Raises
    ------
    InvalidParameterError
        Not a tree-segmentation algorithm.
    EmptyCloudError
        No point, no vegetation above the minimum tree height, fewer voxels than the graph's K.
    """
    algorithm = GAESegmenter() if algorithm is None else algorithm
    check_family(algorithm, "its", "segment_trees")
    if not isinstance(attribute, str) or not attribute:
        raise InvalidParameterError(f"segment_trees: attribute must be a non-empty string, got {attribute!r}")
    if platform is not None and platform not in PLATFORMS:
        raise InvalidParameterError(f"segment_trees: platform must be one of {', '.join(PLATFORMS)}, "
                                    f"got {platform!r}")
    cloud.check()
    t0 = time.perf_counter()
    ctx = _prepare(cloud, None if platform is None else PLATFORMS[platform])
    min_h = algorithm.lowest_tree_height()
    if not ctx.vegetation(min_h).any():
        raise EmptyCloudError(f"segment_trees: {cloud.source}: no vegetation point above {min_h:g} m")
    labels = algorithm.segment(ctx)
    tree_id = _renumber(labels, ctx.xyz, ctx.hag)
    out = cloud.with_fields(**{attribute: tree_id, "HeightAboveGround": ctx.hag.astype(np.float32)})
    table = tree_table(ctx.xyz, ctx.hag, tree_id)
    if return_info:
        ctx.info.update(n_trees=len(table["treeID"]), time_s=time.perf_counter() - t0)
        return out, table, ctx.info
    return out, table
