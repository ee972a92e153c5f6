"""Exact distances to the k nearest neighbours of every point, over plan-view columns of points sorted by z.

A k-d tree spends most of a forest cloud's query descending the tree; here a point looks at the columns of
the cells around its own, ring by ring, and in each column only at the points within its current k-th
distance in z (a binary search), and stops once no cell farther out can hold a nearer point. The few points
not settled within :data:`RINGS` rings (sparse crown tops, birds, isolated returns) search on, ring after
ring, while the cells they could visit stay within :data:`FAR_CELLS` in all; a k-d tree takes any left, so the
cost stays linear in the points whatever the gaps.
"""
from __future__ import annotations

import numpy as np

from ..core.lazy import lazy_import, njit

cKDTree = lazy_import("scipy.spatial", "cKDTree")

RINGS = 6  # rings of cells searched for every point
FAR_RINGS = 48  # the points these leave search on to this many rings, then to the grid's edge, ...
FAR_CELLS = 1 << 27  # ... while (points left) x (cells a search may visit) stays below this


def knn_distances(xyz: np.ndarray, k: int, reduce=None, chunk: int = 2**22) -> np.ndarray:
    """The Euclidean distances from every point to its k nearest other points, ascending (a point at the same
    place counts, at distance 0): (n, k) float64, or ``reduce`` of them, (m, k) -> (m,), per point, computed
    `chunk` points at a time so that only the reduced values are held. Equal to a k-d tree's. Needs more
    than k points."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n <= k:
        raise ValueError(f"knn_distances: {n} point(s), more than k={k} needed")
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    area = max(float(np.prod(np.maximum(hi - lo, 1e-9))), 1e-12)
    cell = max(float(np.sqrt(area * (k + 1) / n)), 1e-6)  # about k + 1 points per column on average
    for attempt in range(2):
        nx, ny = int((hi[0] - lo[0]) // cell) + 1, int((hi[1] - lo[1]) // cell) + 1
        if nx * ny > 8 * n + 1_000_000:  # points in a few clumps far apart: no dense grid
            return _kd_tree(xyz, np.arange(n), k, reduce, chunk, np.empty((n, k)) if reduce is None else np.empty(n))
        key = ((xyz[:, 0] - lo[0]) // cell).astype(np.int64) * ny + ((xyz[:, 1] - lo[1]) // cell).astype(np.int64)
        counts = np.bincount(key, minlength=nx * ny)
        occupied = int(np.count_nonzero(counts))
        if attempt == 1 or n / occupied <= 4 * (k + 1):
            break
        # the points fill a small part of their bounding box (a plot and a few birds far off): cells of the
        # size that holds about k + 1 points where there are points
        cell = max(cell * float(np.sqrt((k + 1) * occupied / n)), 1e-6)
    starts = np.zeros(nx * ny + 1, np.int64)
    np.cumsum(counts, out=starts[1:])
    order, sorted_xyz = _by_cell_then_z(xyz, key, starts)
    del key, counts
    out = np.empty((n, k)) if reduce is None else np.empty(n)
    left = []
    for begin in range(0, n, chunk):  # in cell order: the neighbours just read stay in the cache
        queries = np.arange(begin, min(begin + chunk, n))
        found = np.empty((len(queries), k))
        done = _search(sorted_xyz, queries, starts, nx, ny, lo[0], lo[1], cell, found, k, RINGS)
        rows = order[queries]
        out[rows[done]] = found[done] if reduce is None else reduce(found[done])
        left.append(queries[~done])
    queries = np.concatenate(left)
    # on to FAR_RINGS rings, then to the grid's edge, each only while its cells in all stay within FAR_CELLS
    for rings in (FAR_RINGS, max(nx, ny)):
        if not len(queries):
            return out
        if len(queries) * (2 * rings + 1) ** 2 > FAR_CELLS:  # a ring visits its cells off the grid too
            break
        found = np.empty((len(queries), k))
        done = _search(sorted_xyz, queries, starts, nx, ny, lo[0], lo[1], cell, found, k, rings)
        out[order[queries[done]]] = found[done] if reduce is None else reduce(found[done])
        queries = queries[~done]
    return _kd_tree(xyz, order[queries], k, reduce, chunk, out) if len(queries) else out


def _kd_tree(xyz, rows, k, reduce, chunk, out):
    """`out` with the rows `rows` from a k-d tree of every point."""
    tree = cKDTree(xyz, balanced_tree=False)
    for begin in range(0, len(rows), chunk):
        part = rows[begin:begin + chunk]
        distance = tree.query(xyz[part], k=k + 1)[0][:, 1:]  # the first neighbour is the point itself
        out[part] = distance if reduce is None else reduce(distance)
    return out


@njit(cache=True)
def _by_cell_then_z(xyz, key, starts):
    """The points' order by cell (a counting sort), then by z (stable), and the points in that order."""
    n = len(key)
    order = np.empty(n, np.int64)
    at = starts[:-1].copy()
    for i in range(n):
        order[at[key[i]]] = i
        at[key[i]] += 1
    z = xyz[:, 2]
    for c in range(len(starts) - 1):
        a, b = starts[c], starts[c + 1]
        if b - a > 32:
            part = order[a:b]
            order[a:b] = part[np.argsort(z[part], kind="mergesort")]
        else:  # insertion sort: the few points of a column
            for j in range(a + 1, b):
                i = order[j]
                m = j
                while m > a and z[order[m - 1]] > z[i]:
                    order[m] = order[m - 1]
                    m -= 1
                order[m] = i
    sorted_xyz = np.empty((n, 3))
    for j in range(n):
        sorted_xyz[j] = xyz[order[j]]
    return order, sorted_xyz


@njit(cache=True)
def _search(pts, queries, starts, nx, ny, x0, y0, cell, out, k, rings):
    """The k nearest distances of the points `queries` of `pts` (sorted by cell, then z) into the rows of
    `out`; True where found within `rings` rings."""
    done = np.zeros(len(out), dtype=np.bool_)
    best = np.empty(k)
    for t in range(len(out)):
        i = queries[t]
        px, py, pz = pts[i, 0], pts[i, 1], pts[i, 2]
        cx, cy = int((px - x0) // cell), int((py - y0) // cell)
        best[:] = np.inf
        r = 0
        while True:
            for gx in range(cx - r, cx + r + 1):
                if gx < 0 or gx >= nx:
                    continue
                dx = max(0.0, x0 + gx * cell - px, px - (x0 + (gx + 1) * cell))
                step = 1 if gx == cx - r or gx == cx + r else 2 * r  # inside the ring: its two end cells
                gy = cy - r
                while gy <= cy + r:
                    if 0 <= gy < ny:
                        dy = max(0.0, y0 + gy * cell - py, py - (y0 + (gy + 1) * cell))
                        if dx * dx + dy * dy < best[k - 1]:
                            c = gx * ny + gy
                            a, b = starts[c], starts[c + 1]
                            reach = np.sqrt(best[k - 1])
                            s = a + np.searchsorted(pts[a:b, 2], pz - reach) if reach < np.inf else a
                            while s < b:
                                z = pts[s, 2]
                                if z - pz > reach:
                                    break
                                if s != i:
                                    d = (pts[s, 0] - px) ** 2 + (pts[s, 1] - py) ** 2 + (z - pz) ** 2
                                    if d < best[k - 1]:
                                        m = k - 1  # insertion into the sorted k best
                                        while m > 0 and best[m - 1] > d:
                                            best[m] = best[m - 1]
                                            m -= 1
                                        best[m] = d
                                        reach = np.sqrt(best[k - 1])
                                s += 1
                    gy += step
            # no cell beyond ring r is nearer than the ring's nearest outer edge
            bound = min(px - (x0 + (cx - r) * cell), x0 + (cx + r + 1) * cell - px,
                        py - (y0 + (cy - r) * cell), y0 + (cy + r + 1) * cell - py)
            if best[k - 1] <= bound * bound or r > max(nx, ny):
                done[t] = True
                break
            r += 1
            if r > rings:
                break
        if done[t]:
            for m in range(k):
                out[t, m] = np.sqrt(best[m])
    return done
