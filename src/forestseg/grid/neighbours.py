"""Exact distances to the k nearest neighbours of every point, over plan-view columns of points sorted by z.

A k-d tree spends most of a forest cloud's query descending the tree; here a point looks at the columns of
the cells around its own, ring by ring, and in each column only at the points within its current k-th
distance in z (a binary search), and stops once no cell farther out can hold a nearer point. The few points
that find fewer than k neighbours within :data:`RINGS` rings (birds, isolated returns) are left to a k-d tree,
so the cost stays linear in the points whatever the gaps.
"""
from __future__ import annotations

import numpy as np

from ..core.lazy import lazy_import, njit

cKDTree = lazy_import("scipy.spatial", "cKDTree")

RINGS = 6  # rings of cells searched before a point is left to the k-d tree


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
    by_z = np.argsort(xyz[:, 2], kind="stable")
    for attempt in range(2):
        nx, ny = int((hi[0] - lo[0]) // cell) + 1, int((hi[1] - lo[1]) // cell) + 1
        if nx * ny > 8 * n + 1_000_000:  # points in a few clumps far apart: no dense grid
            return _kd_tree(xyz, np.arange(n), k, reduce, chunk, np.empty((n, k)) if reduce is None else np.empty(n))
        key = ((xyz[:, 0] - lo[0]) // cell).astype(np.int64) * ny + ((xyz[:, 1] - lo[1]) // cell).astype(np.int64)
        order = by_z[np.argsort(key[by_z], kind="stable")]  # by cell, then z
        sorted_key = key[order]
        occupied = int(np.count_nonzero(sorted_key[1:] != sorted_key[:-1])) + 1
        if attempt == 1 or n / occupied <= 4 * (k + 1):
            break
        # the points fill a small part of their bounding box (a plot and a few birds far off): cells of the
        # size that holds about k + 1 points where there are points
        cell = max(cell * float(np.sqrt((k + 1) * occupied / n)), 1e-6)
    starts = np.searchsorted(sorted_key, np.arange(nx * ny + 1))
    sorted_xyz = np.ascontiguousarray(xyz[order])
    del key, sorted_key
    out = np.empty((n, k)) if reduce is None else np.empty(n)
    left = []
    for begin in range(0, n, chunk):  # in cell order: the neighbours just read stay in the cache
        found = np.empty((min(chunk, n - begin), k))
        done = _search(sorted_xyz, begin, starts, nx, ny, lo[0], lo[1], cell, found, k, RINGS)
        rows = order[begin:begin + len(found)]
        out[rows[done]] = found[done] if reduce is None else reduce(found[done])
        left.append(rows[~done])
    left = np.concatenate(left)
    return _kd_tree(xyz, left, k, reduce, chunk, out) if len(left) else out


def _kd_tree(xyz, rows, k, reduce, chunk, out):
    """`out` with the rows `rows` from a k-d tree of every point."""
    tree = cKDTree(xyz, balanced_tree=False)
    for begin in range(0, len(rows), chunk):
        part = rows[begin:begin + chunk]
        distance = tree.query(xyz[part], k=k + 1)[0][:, 1:]  # the first neighbour is the point itself
        out[part] = distance if reduce is None else reduce(distance)
    return out


@njit(cache=True)
def _search(pts, first, starts, nx, ny, x0, y0, cell, out, k, rings):
    """The k nearest distances of the points ``first, first + 1, ...`` of `pts` (sorted by cell, then z) into
    the rows of `out`; True where found within `rings` rings."""
    done = np.zeros(len(out), dtype=np.bool_)
    best = np.empty(k)
    for t in range(len(out)):
        i = first + t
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
