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


class Columns:
    """The plan-view columns of a cloud for k-NN queries, built once: cells of about k + 1 points, the points
    sorted by cell then z (or, where they lie in a few clumps so far apart that no dense grid fits them,
    none: the queries go to a k-d tree). Needs more than k points."""

    def __init__(self, xyz: np.ndarray, k: int):
        self.xyz = xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        self.k = k
        n = len(xyz)
        if n <= k:
            raise ValueError(f"k nearest neighbours: {n} point(s), more than k={k} needed")
        self.grid = None
        lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
        area = max(float(np.prod(np.maximum(hi - lo, 1e-9))), 1e-12)
        cell = max(float(np.sqrt(area * (k + 1) / n)), 1e-6)  # about k + 1 points per column on average
        for attempt in range(2):
            nx, ny = int((hi[0] - lo[0]) // cell) + 1, int((hi[1] - lo[1]) // cell) + 1
            if nx * ny > 8 * n + 1_000_000:
                return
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
        self.order, self.sorted_xyz = _by_cell_then_z(xyz, key, starts)
        self.grid = (starts, nx, ny, float(lo[0]), float(lo[1]), cell)

    def _search(self, queries, rings, limit=np.inf, settle=False):
        found = np.empty((len(queries), self.k))
        done = _search(self.sorted_xyz, queries, *self.grid, found, self.k, rings, limit, settle)
        return found, done

    def distances(self, reduce=None, chunk: int = 2**22, sample: int | None = None) -> np.ndarray:
        """The Euclidean distances from every point to its k nearest other points, ascending (a point at the
        same place counts, at distance 0): (n, k) float64, or ``reduce`` of them, (m, k) -> (m,), per point,
        computed `chunk` points at a time so that only the reduced values are held. Equal to a k-d tree's.
        `sample`: of every n-th point in the columns' order only, a spatially even sample of about that many
        (n = points // `sample`)."""
        xyz, k = self.xyz, self.k
        n = len(xyz)
        step = max(1, n // sample) if sample else 1
        out = np.empty((n, k)) if reduce is None else np.empty(n)
        if self.grid is None:
            rows = np.arange(0, n, step)
            return _kd_tree(xyz, rows, k, reduce, chunk, out)[rows]
        _, nx, ny, _, _, _ = self.grid
        order = self.order
        left = []
        for begin in range(0, n, chunk):  # in cell order: the neighbours just read stay in the cache
            queries = np.arange(begin + (-begin) % step, min(begin + chunk, n), step)
            found, done = self._search(queries, RINGS)
            out[order[queries[done]]] = found[done] if reduce is None else reduce(found[done])
            left.append(queries[~done])
        queries = np.concatenate(left)
        # on to FAR_RINGS rings, then to the grid's edge, each only while its cells in all stay within FAR_CELLS
        for rings in (FAR_RINGS, max(nx, ny)):
            if not len(queries) or len(queries) * (2 * rings + 1) ** 2 > FAR_CELLS:  # rings visit cells off the grid
                break
            found, done = self._search(queries, rings)
            out[order[queries[done]]] = found[done] if reduce is None else reduce(found[done])
            queries = queries[~done]
        if len(queries):
            out = _kd_tree(xyz, order[queries], k, reduce, chunk, out)
        return out if step == 1 else out[order[::step]]

    def within(self, radius: float) -> np.ndarray:
        """True where a point has at least k other points within `radius` (a point at the same place counts):
        ``distances()[:, -1] <= radius``, without finding the nearest ones where k nearer than `radius` turn
        up first (in a forest cloud, in a point's own column)."""
        xyz, k = self.xyz, self.k
        n = len(xyz)
        within = np.zeros(n, dtype=bool)
        # the search counts squared distances a little past the radius; a k-th one past the radius itself is
        # checked again by the k-d tree, whose distances are the ones compared (as distances')
        limit = np.nextafter((float(radius) * (1 + 1e-9)) ** 2, np.inf)
        queries = np.arange(n)
        again = []
        if self.grid is not None:
            _, nx, ny, _, _, cell = self.grid
            rings = min(int(radius // cell) + 1, max(nx, ny))  # past the radius
            for first, reach in ((True, min(rings, RINGS)), (False, rings)):
                if not len(queries) or not first and len(queries) * (2 * reach + 1) ** 2 > FAR_CELLS:
                    break
                found, done = self._search(queries, reach, limit, True)
                kth = found[done, -1]
                within[self.order[queries[done]]] = kth <= radius
                again.append(queries[done][np.isfinite(kth) & (kth > radius)])
                queries = queries[~done]
            queries = self.order[np.concatenate([queries, *again])]
        if len(queries):
            distance = cKDTree(xyz, balanced_tree=False).query(xyz[queries], k=k + 1,  # its bound is exclusive
                                                               distance_upper_bound=np.nextafter(radius, np.inf))[0]
            within[queries] = distance[:, -1] <= radius
        return within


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
def _search(pts, queries, starts, nx, ny, x0, y0, cell, out, k, rings, limit, settle):
    """The k nearest distances of the points `queries` of `pts` (sorted by cell, then z) into the rows of
    `out`, counting only squared distances below `limit` (inf where fewer lie within); True where found within
    `rings` rings. `settle`: done as soon as k points lie within `limit` (their distances then bound the
    nearest ones from above)."""
    done = np.zeros(len(out), dtype=np.bool_)
    best = np.empty(k)
    for t in range(len(out)):
        i = queries[t]
        px, py, pz = pts[i, 0], pts[i, 1], pts[i, 2]
        cx, cy = int((px - x0) // cell), int((py - y0) // cell)
        best[:] = limit
        settled = False
        r = 0
        while not settled:
            for gx in range(cx - r, cx + r + 1):
                if gx < 0 or gx >= nx or settled:
                    continue
                dx = max(0.0, x0 + gx * cell - px, px - (x0 + (gx + 1) * cell))
                step = 1 if gx == cx - r or gx == cx + r else 2 * r  # inside the ring: its two end cells
                gy = cy - r
                while gy <= cy + r and not settled:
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
                                        if settle and best[k - 1] < limit:
                                            settled = True
                                            break
                                s += 1
                    gy += step
            if settled:
                done[t] = True
                break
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
                out[t, m] = np.sqrt(best[m]) if best[m] < limit else np.inf
    return done
