"""Integer cells of points, the connected groups of occupied cells, and per-group picks."""
from __future__ import annotations

import numpy as np

from ..core.lazy import njit

OFFSETS_3D = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)]


OFFSETS_2D = [(dx, dy) for dx in (-2, -1, 0, 1, 2) for dy in (-2, -1, 0, 1, 2) if (dx, dy) > (0, 0)]


def cell_keys(coords: np.ndarray, size: float):
    """Integer cell of every point and one int64 key per cell (a row-major index over the cells' box
    with a one-cell margin, so that neighbour keys are key + offset)."""
    # column by column: numpy reduces an (n, 3) array along its first axis several times slower
    ijk = [np.floor(coords[:, a] / size).astype(np.int64) for a in range(coords.shape[1])]
    low = [c.min() - 1 for c in ijk]
    dims = np.array([c.max() - lo + 2 for c, lo in zip(ijk, low)], dtype=np.int64)
    key = ijk[0] - low[0]
    for a in range(1, len(ijk)):
        key = key * dims[a] + (ijk[a] - low[a])
    return key, dims


def unique_keys(keys: np.ndarray) -> np.ndarray:
    """np.unique of integer keys, by a sort: numpy sorts integers by radix, and its unique hashes them, several
    times slower for a million keys."""
    keys = np.sort(keys)
    return keys[np.r_[True, keys[1:] != keys[:-1]]] if len(keys) else keys


def cell_components(key: np.ndarray, dims: np.ndarray, offsets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Connected components of the occupied cells (keys) under the given neighbour offsets, numbered in the
    order of their first cell in key order.
    Returns (unique keys, component of every unique key, component of every input key)."""
    ukey, inv = np.unique(key, return_inverse=True)
    steps = []
    for off in offsets:
        step = 0
        for a, d in enumerate(off):
            step = step * dims[a] + d
        steps.append(step)
    # the steps as runs of consecutive integers: one merge over the keys per run
    steps = np.unique(np.asarray(steps, dtype=np.int64))
    cut = np.flatnonzero(np.diff(steps) != 1) + 1
    runs = np.column_stack([steps[np.r_[0, cut]], steps[np.r_[cut - 1, len(steps) - 1]]]) if len(steps) else \
        np.zeros((0, 2), dtype=np.int64)
    comp = _sorted_components(ukey.astype(np.int64, copy=False), runs)
    return ukey, comp, comp[inv.ravel()]


@njit(cache=True)
def _sorted_components(ukey, runs):
    """Union-find over the sorted keys, each key joined to the keys within key + [lo, hi] of every run (one
    linear merge per run); each component's root is its first key, and components are numbered in that order."""
    m = len(ukey)
    parent = np.arange(m)
    for r in range(len(runs)):
        lo, hi = runs[r, 0], runs[r, 1]
        j = 0
        for i in range(m):
            t = ukey[i] + lo
            while j < m and ukey[j] < t:
                j += 1
            if j == m:
                break
            q = j
            while q < m and ukey[q] <= ukey[i] + hi:
                a, b = i, q
                q += 1
                while parent[a] != a:
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                while parent[b] != b:
                    parent[b] = parent[parent[b]]
                    b = parent[b]
                if a < b:
                    parent[b] = a
                elif b < a:
                    parent[a] = b
    comp = np.empty(m, np.int64)
    n = 0
    for i in range(m):
        r = i
        while parent[r] != r:
            r = parent[r]
        if r == i:
            comp[i] = n
            n += 1
        else:
            comp[i] = comp[r]
    return comp


def argmax_per_group(group: np.ndarray, value: np.ndarray, n_groups: int) -> np.ndarray:
    """Index of the largest `value` of every group 0..n_groups-1 (-1 for an empty group; ties: the first)."""
    group, value = np.asarray(group), np.asarray(value)
    exact = value.dtype.kind == "f" and not np.isnan(value).any() or \
        value.dtype.kind in "iub" and (not len(value) or np.abs(value).max() < 2 ** 53)
    if exact:  # no sort: each group's maximum, then the first point that reaches it
        v = value.astype(np.float64, copy=False)
        top = np.full(n_groups, -np.inf)
        np.maximum.at(top, group, v)
        at = np.flatnonzero(v == top[group])
        best = np.full(n_groups, len(value), dtype=np.int64)
        np.minimum.at(best, group[at], at)
        best[best == len(value)] = -1
        return best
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
