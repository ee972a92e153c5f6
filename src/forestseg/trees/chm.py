"""The raster method: CHM tree tops (lidR ``lmf``) and seeded crown growing (lidR ``dalponte2016``)."""
from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np

from ..core.params import Configurable, Param
from ..grid.raster import canopy_height_model, grid_cells
from ..core.lazy import lazy_import, njit

ndimage = lazy_import("scipy.ndimage")
cKDTree = lazy_import("scipy.spatial", "cKDTree")

if TYPE_CHECKING:
    from .segment import SegmentContext

log = logging.getLogger(__name__)


def _disk(radius_cells: float) -> np.ndarray:
    r = int(np.floor(radius_cells))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy) <= radius_cells * radius_cells + 1e-9


def locate_tops(chm: np.ndarray, resolution: float, min_height: float = 2.0, window=None,
                ws_slope: float = 0.07, ws_intercept: float = 3.0, windows=None) -> np.ndarray:
    """Local maxima of a CHM (lidR ``lmf`` on a raster): a cell at least `min_height` high that is the
    highest within a disc of diameter ``window`` metres (fixed), ``ws_slope * h + ws_intercept`` (variable,
    ``window=None``) or, where `windows` is given, its own cell's diameter there (m). Plateaus of equal
    maxima give one top (their first cell in raster order). Returns (n, 2) int (row, col) of the tops."""
    h = np.where(np.isnan(chm), -np.inf, chm)
    if windows is not None:
        radii = 0.5 * np.asarray(windows, dtype=np.float64) / resolution
    elif window is not None:
        radii = np.full(chm.shape, 0.5 * float(window) / resolution)
    else:
        radii = 0.5 * (ws_slope * np.maximum(h, 0.0) + ws_intercept) / resolution
    candidates = h >= min_height
    if not candidates.any():
        return np.zeros((0, 2), dtype=np.int64)
    # discs rounded to a tenth of a cell; a cell highest in its own disc is highest in the smallest disc (one
    # maximum filter), and the few cells that are get their own disc checked
    key = np.round(radii * 10.0).astype(np.int64)
    smallest = int(key[candidates].min())
    filtered = ndimage.maximum_filter(h, footprint=_disk(smallest / 10.0), mode="constant", cval=-np.inf)
    rows, cols = np.nonzero(candidates & (h >= filtered))
    wide = key[rows, cols] > smallest
    if wide.any():
        keep = np.ones(len(rows), dtype=bool)
        keep[wide] = _highest_in_disc(h, rows[wide], cols[wide], key[rows[wide], cols[wide]] / 10.0)
        rows, cols = rows[keep], cols[keep]
    is_max = np.zeros(chm.shape, dtype=bool)
    is_max[rows, cols] = True
    labels, n = ndimage.label(is_max, structure=np.ones((3, 3)))
    if n == 0:
        return np.zeros((0, 2), dtype=np.int64)
    flat = np.flatnonzero(labels.ravel())
    lab = labels.ravel()[flat]
    _, first = np.unique(lab, return_index=True)
    cells = flat[first]
    return np.column_stack(np.unravel_index(cells, chm.shape)).astype(np.int64)


@njit(cache=True)
def _highest_in_disc(h, rows, cols, radii):
    """Per cell (rows[i], cols[i]): no cell of the disc of radius radii[i] (cells) around it is higher (the
    disc of :func:`_disk`; outside the grid counts as lower)."""
    out = np.ones(len(rows), dtype=np.bool_)
    n_rows, n_cols = h.shape
    for i in range(len(rows)):
        r, c, radius = rows[i], cols[i], radii[i]
        reach = int(np.floor(radius))
        limit = radius * radius + 1e-9
        v = h[r, c]
        for dr in range(-reach, reach + 1):
            rr = r + dr
            if rr < 0 or rr >= n_rows:
                continue
            for dc in range(-reach, reach + 1):
                cc = c + dc
                if cc < 0 or cc >= n_cols or dr * dr + dc * dc > limit:
                    continue
                if h[rr, cc] > v:
                    out[i] = False
                    break
            if not out[i]:
                break
    return out


#: blob_window: the crown radii (m) among which each CHM cell's strongest blob is chosen, and the side (m) of the
#: median that smooths the chosen radii (one bumpy crown shows blobs of several sizes)
BLOB_RADII = (0.75, 1.0, 1.5, 2.0, 3.0)
BLOB_MEDIAN = 2.5


def blob_radius(chm: np.ndarray, resolution: float) -> np.ndarray:
    """Per cell of a CHM (NaN: empty, counted as 0 m) the radius (m) of the strongest blob there: the radius r
    of :data:`BLOB_RADII` whose scale-normalised Laplacian of Gaussian (sigma = r / sqrt 2 m, the scale at which
    it answers most to a disc of radius r; the 5-point Laplacian of the CHM smoothed by that gaussian, cut at 3
    sigma) is the largest, then the median of those radii over :data:`BLOB_MEDIAN` m."""
    h = np.nan_to_num(np.asarray(chm, dtype=np.float64), nan=0.0)
    sigmas = np.array([radius / resolution / math.sqrt(2.0) for radius in BLOB_RADII])
    smoothed = np.empty((len(sigmas),) + h.shape)
    for k, sigma in enumerate(sigmas):
        ndimage.gaussian_filter(h, sigma, output=smoothed[k], mode="constant", truncate=3.0)
    best = strongest_blob(smoothed, sigmas)
    half = max(0, int(round((BLOB_MEDIAN / resolution - 1.0) / 2.0)))
    if half:
        best = _median_index(np.pad(best, half, mode="symmetric"), half, len(BLOB_RADII))
    return np.asarray(BLOB_RADII)[best]


@njit(cache=True)
def strongest_blob(smoothed, sigmas):
    """Per cell, the index k of the largest -sigma_k² x the 5-point Laplacian of smoothed[k] (cells outside the
    grid count as 0; ties: the smaller k), in one pass instead of a Laplacian grid per scale."""
    n, rows, cols = smoothed.shape
    out = np.zeros((rows, cols), np.int64)
    for r in range(rows):
        for c in range(cols):
            best = -np.inf
            for k in range(n):
                g = smoothed[k]
                up = g[r - 1, c] if r > 0 else 0.0
                down = g[r + 1, c] if r + 1 < rows else 0.0
                left = g[r, c - 1] if c > 0 else 0.0
                right = g[r, c + 1] if c + 1 < cols else 0.0
                response = -(sigmas[k] * sigmas[k]) * (up + down + left + right - 4.0 * g[r, c])
                if response > best:
                    best = response
                    out[r, c] = k
    return out


@njit(cache=True)
def _median_index(padded, half, n_values):
    """The median of the (2 half + 1)² window around every cell of a grid of small integers 0..n_values - 1,
    padded by `half` on each side: a histogram of the window, slid along each row (scipy's median_filter
    sorts every window: 11.5 against 0.8 ms on a 180 x 180 grid)."""
    side = 2 * half + 1
    rows, cols = padded.shape[0] - 2 * half, padded.shape[1] - 2 * half
    out = np.empty((rows, cols), np.int64)
    counts = np.zeros(n_values, np.int64)
    middle = side * side // 2
    for r in range(rows):
        counts[:] = 0
        for rr in range(r, r + side):
            for cc in range(side):
                counts[padded[rr, cc]] += 1
        for c in range(cols):
            if c:
                for rr in range(r, r + side):
                    counts[padded[rr, c - 1]] -= 1
                    counts[padded[rr, c + side - 1]] += 1
            seen = 0
            for v in range(n_values):
                seen += counts[v]
                if seen > middle:
                    out[r, c] = v
                    break
    return out


@njit(cache=True)
def _peak_dynamics(h: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The dynamic of every regional maximum of the grid `h` (-inf = no data): how far one descends from it
    to the saddle where it meets a higher peak, flooding the cells from the highest down (`order`: the cells
    holding data, highest first; union-find, 8-connected). Inf for the highest peak of a patch, 0 for cells
    that are no peak."""
    rows, cols = h.shape
    flat = h.ravel()
    parent = np.full(flat.size, -1, np.int64)
    peak = np.zeros(flat.size, np.int64)  # per root: the cell of its highest peak
    dynamic = np.zeros(flat.size)
    for i in order:
        parent[i] = i
        peak[i] = i
        r, c = i // cols, i % cols
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr == 0 and dc == 0) or rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                    continue
                j = rr * cols + cc
                if parent[j] < 0:
                    continue
                a, b = i, j
                while parent[a] != a:
                    a = parent[a]
                while parent[b] != b:
                    b = parent[b]
                while parent[j] != b:  # path compression
                    parent[j], j = b, parent[j]
                if a == b:
                    continue
                if flat[peak[a]] < flat[peak[b]] or (flat[peak[a]] == flat[peak[b]] and peak[a] > peak[b]):
                    a, b = b, a
                dynamic[peak[b]] = flat[peak[b]] - flat[i]  # b's peak is the lower: it meets a higher one here
                parent[b] = a
    for i in range(flat.size):
        if parent[i] == i:
            dynamic[peak[i]] = np.inf
    return dynamic.reshape(rows, cols)


def top_dynamics(chm: np.ndarray, tops: np.ndarray) -> np.ndarray:
    """The dynamic (m) of each (row, col) top of a CHM: how far below it lies the saddle towards a higher
    top (inf for the highest of a patch). A second top of one broad crown sits behind a shallow saddle;
    neighbouring trees are parted by a deeper one."""
    if not len(tops):
        return np.zeros(0)
    h = np.where(np.isnan(chm), -np.inf, chm).astype(np.float64)
    filled = np.flatnonzero(h.ravel() > -np.inf)
    order = filled[np.argsort(-h.ravel()[filled], kind="stable")]  # ties in raster order, as locate_tops keeps
    return _peak_dynamics(h, order)[tops[:, 0], tops[:, 1]]


def locate_tops_points(xy: np.ndarray, height: np.ndarray, min_height: float = 2.0, window=None,
                       ws_slope: float = 0.07, ws_intercept: float = 3.0) -> np.ndarray:
    """Local maxima of the points themselves (lidR ``locate_trees(las, lmf(...))``): a point at least
    `min_height` high that is the highest of the points within a disc of diameter ``window`` (fixed, m) or
    ``ws_slope * h + ws_intercept`` around it. Of equal maxima within one window the first point is kept.
    Returns the indices of the tops, ascending. Memory grows with the points per window (the pairs of a block
    of points are held at once): meant for airborne densities (a few to tens of points per m²)."""
    xy = np.asarray(xy, dtype=np.float64)
    h = np.asarray(height, dtype=np.float64)
    cand = np.flatnonzero(h >= min_height)  # a lower point beats no candidate
    if not len(cand):
        return np.zeros(0, dtype=np.int64)
    radius = 0.5 * (np.full(len(cand), float(window)) if window is not None else ws_slope * h[cand] + ws_intercept)
    hc, tree = h[cand], cKDTree(xy[cand])
    beaten = np.zeros(len(cand), dtype=bool)
    for start in range(0, len(cand), TOPS_BLOCK):  # a block's pairs at once: memory bounded by the block
        stop = start + TOPS_BLOCK
        pairs = cKDTree(xy[cand[start:stop]]).sparse_distance_matrix(tree, float(radius[start:stop].max()),
                                                                     output_type="ndarray")
        a, b = pairs["i"] + start, pairs["j"]
        # b beats a when it lies within a's disc and is higher, or as high and first
        beats = (pairs["v"] <= radius[a]) & ((hc[b] > hc[a]) | ((hc[b] == hc[a]) & (b < a)))
        beaten[a[beats]] = True
    return cand[~beaten]


#: locate_tops_points: candidates whose neighbour pairs are taken at once
TOPS_BLOCK = 1 << 14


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


@njit(cache=True)
def flood_crowns(h: np.ndarray, tops: np.ndarray, floor: float, climb: float) -> np.ndarray:
    """Marker-controlled watershed of the CHM `h` (-inf = no data): from the (row, col) `tops`, the highest
    unclaimed 8-neighbour above `floor` of any crown is claimed next (priority flood; ties by order of
    reaching); a crown does not claim cells higher than `climb` x its top. Label grid, 0 = no crown; top i
    gets label i + 1."""
    rows, cols = h.shape
    flat = h.ravel()
    labels = np.zeros(flat.size, np.int64)
    # a binary heap of the claimed cells not yet flooded from, highest first, then first claimed: a cell enters
    # it once, when claimed (a top, or a cell above the floor)
    capacity = len(tops) + np.count_nonzero(flat > floor)
    heap_h = np.empty(capacity)
    heap_n = np.empty(capacity, np.int64)
    heap_cell = np.empty(capacity, np.int64)
    size = 0
    count = 0
    ceiling = np.zeros(len(tops) + 1)
    for k in range(len(tops)):
        i = tops[k, 0] * cols + tops[k, 1]
        ceiling[k + 1] = climb * flat[i]
        if labels[i] == 0:
            labels[i] = k + 1
            size = _heap_push(heap_h, heap_n, heap_cell, size, flat[i], count, i)
            count += 1
    while size:
        i = heap_cell[0]
        size = _heap_pop(heap_h, heap_n, heap_cell, size)
        r, c = i // cols, i % cols
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr == 0 and dc == 0) or rr < 0 or rr >= rows or cc < 0 or cc >= cols:
                    continue
                j = rr * cols + cc
                if labels[j] != 0 or not flat[j] > floor or flat[j] > ceiling[labels[i]]:
                    continue
                labels[j] = labels[i]
                size = _heap_push(heap_h, heap_n, heap_cell, size, flat[j], count, j)
                count += 1
    return labels.reshape(rows, cols)


@njit(cache=True, inline="always")
def _heap_before(h_a, n_a, h_b, n_b) -> bool:
    return h_a > h_b or (h_a == h_b and n_a < n_b)


@njit(cache=True, inline="always")
def _heap_push(heap_h, heap_n, heap_cell, size, h, n, cell):
    q = size
    while q > 0:
        p = (q - 1) >> 1
        if _heap_before(heap_h[p], heap_n[p], h, n):
            break
        heap_h[q], heap_n[q], heap_cell[q] = heap_h[p], heap_n[p], heap_cell[p]
        q = p
    heap_h[q], heap_n[q], heap_cell[q] = h, n, cell
    return size + 1


@njit(cache=True, inline="always")
def _heap_pop(heap_h, heap_n, heap_cell, size):
    size -= 1
    h, n, cell = heap_h[size], heap_n[size], heap_cell[size]
    q = 0
    while True:
        c = 2 * q + 1
        if c >= size:
            break
        if c + 1 < size and _heap_before(heap_h[c + 1], heap_n[c + 1], heap_h[c], heap_n[c]):
            c += 1
        if _heap_before(h, n, heap_h[c], heap_n[c]):
            break
        heap_h[q], heap_n[q], heap_cell[q] = heap_h[c], heap_n[c], heap_cell[c]
        q = c
    heap_h[q], heap_n[q], heap_cell[q] = h, n, cell
    return size


@njit(cache=True)
def _highest_gaps(labels, height, descending, gap, n):
    base = np.full(n, -np.inf)
    last = np.full(n, np.nan)  # per label, the lowest of its points seen so far, going down
    done = np.zeros(n, np.bool_)
    for i in descending:
        lab = labels[i]
        if lab <= 0 or done[lab]:
            continue
        if last[lab] - height[i] > gap:  # the first gap met going down is the highest
            base[lab] = last[lab]
            done[lab] = True
        else:
            last[lab] = height[i]
    return base


def crown_base_gaps(labels: np.ndarray, height: np.ndarray, gap: float, by_height=None) -> np.ndarray:
    """Per label (index = label; 0 and labels without such a gap: -inf) the height of the lowest point above
    the highest vertical gap of more than `gap` m between a tree's points sorted by height: below such a gap
    lie understorey or ground returns in the crown's cells, not the crown. `by_height`: the points' order by
    height, when known (``np.argsort(height)``); one pass over the points."""
    n = int(labels.max()) + 1 if len(labels) else 1
    if by_height is None:
        by_height = np.argsort(height)
    return _highest_gaps(np.asarray(labels, dtype=np.int64), np.asarray(height, dtype=np.float64),
                         by_height[::-1].astype(np.int64), float(gap), n)


#: A watershed crown claims no cell higher than this times its top: a higher cell is another tree's (its
#: top hidden by the window or the dynamic), and climbing into it would move the crown's apex off its stem.
CLIMB = 1.05

#: The CHM tops that seed the graph, and the crowns of dense scans that show no stems, on ground-based and
#: dense drone data (:class:`GAESegmenter`): the settings the ground-based benchmark was measured with.
DENSE_SETTINGS = dict(window=None, smoothing=0.0, fill_passes=2, min_dynamic=0.75, relative_dynamic=0.0,
                      crowns="dalponte", crown_gap=False, crown_reassign=False)

#: crown_reassign: a point weighs this many of the tops nearest to it in plan
REASSIGN_TOPS = 8

#: The fewest points of a tree when min_crown_area is set: one or two returns have no crown outline (area and
#: diameter 0), which the area's own count allows below 2 points per m².
MIN_TREE_POINTS = 3


def min_tree_points(min_crown_area: float, points_per_m2: float) -> int:
    """The fewest points a tree holds: `min_crown_area` (m²) at the cloud's density, at least
    :data:`MIN_TREE_POINTS`; every crown (1) when `min_crown_area` is 0."""
    if min_crown_area <= 0:
        return 1
    return max(int(np.ceil(min_crown_area * points_per_m2)), MIN_TREE_POINTS)


def reassign_to_nearer_tops(xy: np.ndarray, height: np.ndarray, labels: np.ndarray, top_xyh: np.ndarray,
                            ratio: float) -> np.ndarray:
    """Crown labels (top index + 1, 0 none) of points (`xy`, `height`) after each labelled point moved to the
    top nearest to it in plan among the :data:`REASSIGN_TOPS` nearest that are not lower than it, when that
    top lies closer than `ratio` x the distance to its own crown's top (`top_xyh`: (n, 3) x, y, height)."""
    out = np.array(labels, dtype=np.int64)
    n = len(top_xyh)
    if n < 2 or not out.any():
        return out
    # the tops in a plan grid of about one top per cell; a point looks only at the cells within ratio x the
    # distance to its own top, since a top farther than that cannot take it
    txy = np.ascontiguousarray(top_xyh[:, :2], dtype=np.float64)
    lo, span = txy.min(axis=0), np.ptp(txy, axis=0)
    cell = max(float(np.sqrt(max(span[0] * span[1], 0.0) / n)), float(span.max()) / (2.0 * np.sqrt(n)), 1e-9)
    nx, ny = int(span[0] // cell) + 1, int(span[1] // cell) + 1
    key = ((txy[:, 0] - lo[0]) // cell).astype(np.int64) * ny + ((txy[:, 1] - lo[1]) // cell).astype(np.int64)
    order = np.argsort(key, kind="stable")
    starts = np.zeros(nx * ny + 1, np.int64)
    np.cumsum(np.bincount(key, minlength=nx * ny), out=starts[1:])
    _reassign(np.asarray(xy, dtype=np.float64), np.asarray(height, dtype=np.float64), out, txy,
              np.asarray(top_xyh[:, 2], dtype=np.float64), order, starts, nx, ny, float(lo[0]), float(lo[1]), cell,
              min(REASSIGN_TOPS, n), float(ratio))
    return out


@njit(cache=True)
def _reassign(xy, height, out, txy, th, order, starts, nx, ny, x0, y0, cell, k, ratio):
    """:func:`reassign_to_nearer_tops` in place on `out`: per labelled point, the k nearest tops within ratio x
    its own top's distance, nearest first; the first of them not lower than the point takes it."""
    near_d = np.empty(k)
    near_j = np.empty(k, np.int64)
    for i in range(len(out)):
        lab = out[i]
        if lab <= 0:
            continue
        px, py = xy[i, 0], xy[i, 1]
        reach = ratio * math.hypot(px - txy[lab - 1, 0], py - txy[lab - 1, 1])
        if not reach > 0:
            continue
        gx0, gx1 = max(int((px - reach - x0) // cell), 0), min(int((px + reach - x0) // cell), nx - 1)
        gy0, gy1 = max(int((py - reach - y0) // cell), 0), min(int((py + reach - y0) // cell), ny - 1)
        m = 0
        for gx in range(gx0, gx1 + 1):
            for gy in range(gy0, gy1 + 1):
                c = gx * ny + gy
                for s in range(starts[c], starts[c + 1]):
                    j = order[s]
                    dx, dy = txy[j, 0] - px, txy[j, 1] - py
                    d = math.sqrt(dx * dx + dy * dy)
                    if not d < reach or (m == k and (d > near_d[k - 1] or d == near_d[k - 1] and j > near_j[k - 1])):
                        continue
                    q = min(m, k - 1)  # insertion into the k nearest so far, by distance then top
                    while q > 0 and (near_d[q - 1] > d or near_d[q - 1] == d and near_j[q - 1] > j):
                        near_d[q], near_j[q] = near_d[q - 1], near_j[q - 1]
                        q -= 1
                    near_d[q], near_j[q] = d, j
                    m = min(m + 1, k)
        for q in range(m):
            if th[near_j[q]] >= height[i]:  # a top lower than the point is not its tree's
                out[i] = near_j[q] + 1
                break


class CHMSegmenter(Configurable):
    """Raster tree segmentation: CHM, local maxima (lidR ``lmf``), crowns grown from them.

    Parameters: :attr:`PARAMS`. The tops are the cells highest within a disc of ``window`` m (or the
    variable window ``ws_slope * h + ws_intercept``) on the CHM smoothed by a gaussian of ``smoothing`` m.
    A local maximum whose saddle towards a higher one is less than ``min_dynamic`` m, or less than
    ``relative_dynamic`` x its height, below it is a second top of that crown, not a tree (the "dynamic" of
    watershed segmentation). ``crowns="watershed"``: each crown floods the CHM from its top (marker-controlled
    watershed), down to ``min_height`` and to ``th_seed`` x its top's height; ``"dalponte"``: the seeded
    region growing of lidR's ``dalponte2016`` (``th_seed``, ``th_crown``, ``max_crown_diameter``,
    ``join_distance``). A crown's points below a vertical gap of more than ``crown_gap`` m are the
    understorey under it, not the tree. A crown's point goes to another tree whose top lies closer to it in plan
    than ``crown_reassign`` x the distance to its own top (the flood gives a taller crown the flank of a lower
    neighbour). The defaults were chosen on the mean over the real airborne references
    (benchmarks/airborne_trees.py, README "Trees on real data").
    """

    PARAMS = (
        Param("resolution", float, 0.5, "CHM cell size; the CHM is the highest HeightAboveGround per cell; a "
              "cloud whose mean point spacing is larger gets cells of its spacing (with a warning)", unit="m",
              low=0.01),  # finer than 1 cm is a unit mistake (mm for m), and no cloud is that dense
        Param("min_height", float, 2.0, "lowest tree top and lowest crown cell; points below it are not trees "
              "(lidR hmin, th_tree)", unit="m", low=0),
        Param("max_density", float, 34.0, "an airborne cloud denser than this gets the CHM of itself thinned to "
              "this density (each cell the expected highest return), so that its saddles and the pits that part "
              "crowns look as on the airborne plots the settings were chosen on (4-34 points/m²); false: the "
              "highest return at any density", unit="points/m²", low=0, low_open=True, off_ok=True),
        Param("window", float, 3.0, "fixed local-maximum window diameter; none: variable window "
              "ws_slope * h + ws_intercept", unit="m", low=0, low_open=True, none_ok=True),
        Param("blob_window", float, 0.8, "with a fixed window, a cell's window shrinks to this share of the "
              "diameter of the CHM's strongest blob there (the scale-normalised Laplacian of Gaussian over crown "
              "radii of 0.75-3 m, their median over 2.5 m): narrow crowns get narrow windows; false: the fixed "
              "window everywhere", low=0, low_open=True, off_ok=True),
        Param("ws_slope", float, 0.07, "slope of the variable window's diameter over the height", low=0),
        Param("ws_intercept", float, 3.0, "the variable window's diameter at height 0", unit="m", low=0),
        Param("crowns", str, "watershed", "how crowns claim their cells: watershed (flooding the CHM from the "
              "tops) or dalponte (lidR dalponte2016 region growing)", choices=("watershed", "dalponte")),
        Param("th_seed", float, 0.45, "a crown cell is higher than th_seed x its tree-top height", low=0, high=1),
        Param("th_crown", float, 0.55, "dalponte: ... and higher than th_crown x the mean height of the crown so "
              "far", low=0, high=1),
        Param("max_crown_diameter", float, 14.0, "dalponte: largest crown diameter: cells farther than half of it "
              "from the top are not added", unit="m", low=0, low_open=True),
        Param("fill_passes", int, 0, "gap-filling passes on the CHM (an empty cell with >= 3 filled neighbours "
              "takes their mean); 0: the pits of empty cells stay, and part neighbouring crowns", low=0),
        Param("smoothing", float, 0.25, "sigma of the gaussian that smooths the CHM before tops and crowns; 0: "
              "none", unit="m", low=0),
        Param("min_dynamic", float, 0.75, "a top behind a saddle shallower than this towards a higher top is a "
              "second top of that crown, not a tree (its crown grows from the first); 0: no absolute minimum",
              unit="m", low=0),
        Param("relative_dynamic", float, 0.0, "... or shallower than this share of the top's height (the bumps "
              "of a tall crown are deeper than those of a small one); 0: none", low=0, high=1),
        Param("join_distance", float, 6.0, "dalponte: CHM cells of min_height or more that no crown grew into "
              "join the nearest crown within this distance; 0: they stay no tree", unit="m", low=0),
        Param("low_points_from", float, 0.5, "vegetation points from this height up to min_height (not ground, "
              "not noise) belong to the crown above them: its stem and low branches (grass below it does not); "
              "false: they stay no tree", unit="m", low=0, off_ok=True),
        Param("min_crown_area", float, 1.0, "a tree holding fewer points than the cloud's points per m² times "
              "this area, or fewer than 3, is no tree (its points stay no tree); 0: every crown", unit="m²", low=0),
        Param("crown_gap", float, 2.5, "a crown's points below a vertical gap of more than this are the "
              "understorey under it, not the tree; false: every point of its cells", unit="m", low=0,
              low_open=True, off_ok=True),
        Param("crown_reassign", float, 0.7, "a crown's point goes to another tree whose top, not lower than the "
              "point, lies closer to it in plan than this share of the distance to its own top (flooding the CHM "
              "hands the flank of a lower neighbour to the taller crown); false: every point keeps the crown of "
              "its cell", low=0, high=1, low_open=True, off_ok=True),
    )
    family = "its"

    def tops(self, xy, height, raw: bool = False, density: float = 0.0):
        """(row, col) tops, the (smoothed) CHM, its origin and each point's cell, for points (xy, height) of a
        cloud of `density` points per m² (0: unknown, the highest return per cell); with `raw`, also the CHM
        before smoothing."""
        keep = 1.0
        if self.max_density is not False and density > self.max_density:
            keep = self.max_density / density
        chm, origin, cell = canopy_height_model(xy, height, self.resolution, self.fill_passes, keep=keep)
        unsmoothed = chm
        if self.smoothing > 0:
            empty = np.isnan(chm)
            sigma = self.smoothing / self.resolution
            # empty cells count as 0 m: they lower the cells beside them, and the pits part neighbouring crowns
            chm = np.where(empty, np.nan, ndimage.gaussian_filter(np.where(empty, 0.0, chm), sigma))
        windows = None
        if self.window is not None and self.blob_window is not False:
            windows = np.minimum(float(self.window), self.blob_window * 2.0 * blob_radius(chm, self.resolution))
        tops = locate_tops(chm, self.resolution, self.min_height, self.window, self.ws_slope, self.ws_intercept,
                           windows)
        return (tops, chm, origin, cell, unsmoothed) if raw else (tops, chm, origin, cell)

    def lowest_tree_height(self) -> float:
        """Points lower than this (m) are no tree: :func:`segment_trees` refuses a cloud with none higher."""
        return float(self.min_height)

    def segment(self, ctx: "SegmentContext") -> np.ndarray:
        """Tree label per point of the cloud :func:`segment_trees` prepared (0: no tree; any numbering)."""
        spacing = float(ctx.info.get("spacing_m", 0.0))
        if spacing > self.resolution:
            # most cells of a CHM finer than the point spacing would be empty, and every empty cell a pit
            cell = math.ceil(spacing * 100.0) / 100.0  # to the centimetre, never finer than the spacing
            log.warning("trees: %.2g points per m² (mean spacing %.2f m) is sparse for a %g m CHM: CHM cells of "
                        "%.2f m", ctx.info.get("points_per_m2", 0.0), spacing, self.resolution, cell)
            ctx.info.update(chm_cell_m=cell)
            return type(self)(**{**self.params(), "resolution": cell}).segment(ctx)
        ctx.info.setdefault("chm_cell_m", self.resolution)
        veg = ctx.vegetation(self.min_height)
        xy, hag = ctx.xyz[veg, :2], ctx.hag[veg]
        # dense ground-based and drone scans keep the highest return: their settings were chosen on it
        density = ctx.info.get("points_per_m2", 0.0) if ctx.airborne else 0.0
        tops, chm, origin, cell, raw = self.tops(xy, hag, raw=True, density=density)
        n_maxima = len(tops)
        if (self.min_dynamic > 0 or self.relative_dynamic > 0) and n_maxima:
            # second tops of one crown: the crown grows from its first
            top_h = chm[tops[:, 0], tops[:, 1]]
            tops = tops[top_dynamics(chm, tops) >= np.maximum(self.min_dynamic, self.relative_dynamic * top_h)]
        crown_of = self._crown_points(ctx, veg, tops, chm, raw, origin, cell)
        min_points = min_tree_points(self.min_crown_area, ctx.info.get("points_per_m2", 0.0))
        # per top, its understorey included
        small = np.bincount(crown_of, minlength=len(tops) + 1)[1:len(tops) + 1] < min_points
        n_small = int(small.sum())
        top_xyh = self._top_points(ctx, veg, tops, cell, origin, chm.shape) \
            if self.crown_reassign is not False and len(tops) > 1 else None
        unclaimed = np.zeros(len(crown_of), dtype=bool)  # points of small crowns that no other crown takes
        if n_small:
            # a crown of a handful of points is a bump of its neighbour's or a stray return: without its top
            # its cells go to the crowns around it
            in_small = np.r_[False, small][crown_of]
            tops = tops[~small]
            top_xyh = None if top_xyh is None else top_xyh[~small]
            crown_of = self._crown_points(ctx, veg, tops, chm, raw, origin, cell)
            unclaimed = in_small & (crown_of == 0)
        cut, n_under = self._cut_understorey(ctx, crown_of)
        labels = cut if top_xyh is None else reassign_to_nearer_tops(ctx.xyz[:, :2], ctx.hag, cut, top_xyh,
                                                                       self.crown_reassign)
        # crowns still too small once their neighbours grew again, their understorey was cut and their points
        # went to nearer tops are no trees: the points they took go to the next nearer top or back
        too_few = np.bincount(labels, minlength=len(tops) + 1) < min_points
        too_few[0] = False
        if top_xyh is not None and too_few.any():
            top_xyh[too_few[1:], 2] = -np.inf  # a top lower than every point takes none
            # only the points these tops took can move: to every other point they were out of reach or lower
            moved = np.flatnonzero(too_few[labels])
            labels[moved] = reassign_to_nearer_tops(ctx.xyz[moved, :2], ctx.hag[moved], cut[moved], top_xyh,
                                                    self.crown_reassign)
        left = too_few[labels]
        labels[left] = 0
        left |= unclaimed & (labels == 0)
        n_dropped = int(left.sum())
        if n_dropped:
            log.info("trees: %d points in crowns of fewer than %d points (%g m² at %.3g points per m²) are no tree",
                     n_dropped, min_points, self.min_crown_area, ctx.info.get("points_per_m2", 0.0))
        ctx.info.update(n_tops=len(tops), n_second_tops=n_maxima - len(tops) - n_small, n_understorey_points=n_under,
                        min_tree_points=min_points, n_small_crowns=n_small, n_small_crown_points_dropped=n_dropped,
                        small_crown_points=np.flatnonzero(left))  # a tile counts those it owns
        return labels

    def _crowns(self, tops, chm, raw):
        """The crown label grid of the (row, col) `tops` (label = index + 1) on the CHM."""
        if self.crowns == "watershed":
            h = np.where(np.isnan(chm), -np.inf, chm)
            crowns = flood_crowns(h, tops.astype(np.int64), float(self.min_height), CLIMB)
            if self.th_seed > 0 and len(tops):
                # a crown's low cells are its neighbours' or the understorey's (measured on the CHM before
                # smoothing, which lowers a crown's edge towards the empty cells beside it)
                top_h = np.concatenate([[0.0], np.nan_to_num(raw[tops[:, 0], tops[:, 1]], nan=0.0)])
                crowns[~(raw >= self.th_seed * top_h[crowns])] = 0  # empty cells too
            return crowns
        crowns = _grow_crowns(chm, tops, self.resolution, self.min_height, self.th_seed, self.th_crown,
                              self.max_crown_diameter)
        if self.join_distance > 0 and crowns.any():
            # vegetation cells the growing rules left out take the nearest crown's label
            lost = (crowns == 0) & (np.nan_to_num(chm, nan=-np.inf) >= self.min_height)
            dist, (rr, cc) = ndimage.distance_transform_edt(crowns == 0, return_indices=True)
            near = lost & (dist * self.resolution <= self.join_distance)
            crowns[near] = crowns[rr[near], cc[near]]
        return crowns

    def _crown_points(self, ctx, veg, tops, chm, raw, origin, cell):
        """Per point of the cloud the crown of its cell (label = top index + 1, 0 none), the low points under a
        crown included."""
        crowns = self._crowns(tops, chm, raw)
        labels = np.zeros(len(ctx.xyz), dtype=np.int64)
        labels[veg] = crowns.ravel()[cell[:, 0] * crowns.shape[1] + cell[:, 1]]
        if self.low_points_from is not False and self.low_points_from < self.min_height:
            # a crown is a tree down to its stem's foot, as lidR's raster methods give a crown the points of its
            # cells (they give it the ground too; forestseg keeps ground, grass and noise out of trees)
            low = np.flatnonzero(ctx.vegetation(self.low_points_from) & ~veg)
            rows, cols = grid_cells(ctx.xyz[low], origin, self.resolution)
            inside = (rows >= 0) & (rows < crowns.shape[0]) & (cols >= 0) & (cols < crowns.shape[1])
            labels[low[inside]] = crowns[rows[inside], cols[inside]]
        return labels

    def _cut_understorey(self, ctx, crown_of):
        """The crown labels of the points after the understorey cut, and how many points fell below a crown gap."""
        labels, n_under = crown_of.copy(), 0
        if self.crown_gap is not False:
            held = np.flatnonzero(labels > 0)
            base = crown_base_gaps(labels, ctx.hag, self.crown_gap, held[np.argsort(ctx.hag[held])])
            below = held[ctx.hag[held] < base[labels[held]]]
            labels[below] = 0
            n_under = len(below)
        return labels, n_under

    def _top_points(self, ctx, veg, tops, cell, origin, shape) -> np.ndarray:
        """(n, 3) x, y and height of each (row, col) top: its cell's highest point (the cell's centre where it
        holds none)."""
        vi = np.flatnonzero(veg)
        flat = cell[:, 0] * shape[1] + cell[:, 1]
        top_flat = tops[:, 0] * shape[1] + tops[:, 1]
        is_top = np.zeros(shape[0] * shape[1], dtype=bool)
        is_top[top_flat] = True
        sel = np.flatnonzero(is_top[flat])  # the points of the tops' cells: the sort is over these only
        order = sel[np.lexsort((-ctx.hag[vi[sel]], flat[sel]))]
        pos = np.minimum(np.searchsorted(flat[order], top_flat), max(len(order) - 1, 0))
        held = flat[order[pos]] == top_flat if len(order) else np.zeros(len(tops), dtype=bool)
        hit = vi[order[pos]] if len(order) else np.zeros(len(tops), dtype=np.int64)
        out = np.column_stack([ctx.xyz[hit, 0], ctx.xyz[hit, 1], ctx.hag[hit]])
        centre = np.column_stack([origin[0] + (tops[:, 1] + 0.5) * self.resolution,
                                  origin[1] + (tops[:, 0] + 0.5) * self.resolution, np.full(len(tops), np.inf)])
        return np.where(held[:, None], out, centre)
