"""Integer cells of points, the connected groups of occupied cells, and per-group picks."""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

OFFSETS_3D = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)]


OFFSETS_2D = [(dx, dy) for dx in (-2, -1, 0, 1, 2) for dy in (-2, -1, 0, 1, 2) if (dx, dy) > (0, 0)]


def cell_keys(coords: np.ndarray, size: float):
    """Integer cell of every point and one int64 key per cell (a row-major index over the cells' box
    with a one-cell margin, so that neighbour keys are key + offset)."""
    ijk = np.floor(coords / size).astype(np.int64)
    ijk -= ijk.min(axis=0) - 1
    dims = ijk.max(axis=0) + 2
    key = ijk[:, 0]
    for a in range(1, coords.shape[1]):
        key = key * dims[a] + ijk[:, a]
    return key, dims


def cell_components(key: np.ndarray, dims: np.ndarray, offsets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def argmax_per_group(group: np.ndarray, value: np.ndarray, n_groups: int) -> np.ndarray:
    """Index of the largest `value` of every group 0..n_groups-1 (-1 for an empty group; ties: the first)."""
    order = np.lexsort((-value, group))
    first = np.ones(len(order), dtype=bool)
    first[1:] = group[order[1:]] != group[order[:-1]]
    best = np.full(n_groups, -1, dtype=np.int64)
    best[group[order[first]]] = order[first]
    return best


def follow_to_root(target: np.ndarray) -> np.ndarray:
    """Each index's last one along ``i -> target[i]`` (chains without cycles but fixed points)."""
    for _ in range(len(target)):
        nxt = target[target]
        if np.array_equal(nxt, target):
            break
        target = nxt
    return target
