"""The grid of square tiles a tiled run works on: keys, cores and buffered regions, one arithmetic for all.

The grid spans the inputs' bounds, a metre outside them on whole metres (a point a rounding beyond a header's
minimum or maximum still lies in a tile). It starts at their south-west corner, not at multiples of the tile
size from zero, and a remainder of less than :data:`LAST_TILE_MIN` of a tile at the east or north end joins the
tile before it: a survey would otherwise begin or end with thin tiles, each read with a whole buffer around it.
A tile owns its points half-open (``x0 <= x < x1``, ``y0 <= y < y1``); its region (core and buffer) is
inclusive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LAST_TILE_MIN = 0.25  # the last column or row is at most 1.25 tiles wide: its points stay near the budget


@dataclass(frozen=True)
class TileGrid:
    """Tiles of side `size` m; tile ``(ix, iy)`` has its south-west corner at ``(x0 + ix * size, y0 + iy * size)``.
    `nx` columns and `ny` rows (None: unbounded); the last ones reach to `x1` and `y1`."""

    size: float
    x0: float = 0.0
    y0: float = 0.0
    x1: float = math.inf
    y1: float = math.inf

    @classmethod
    def over(cls, inputs, size: float) -> "TileGrid":
        """The grid of `size` m tiles over the inputs' bounds."""
        return cls(float(size), float(math.floor(min(i.bounds[0] for i in inputs)) - 1),
                   float(math.floor(min(i.bounds[1] for i in inputs)) - 1),
                   float(math.ceil(max(i.bounds[2] for i in inputs)) + 1),
                   float(math.ceil(max(i.bounds[3] for i in inputs)) + 1))

    def record(self) -> dict:
        """The grid as the manifest and the summary record it."""
        return {"tile_size": self.size, "origin": [self.x0, self.y0], "end": [self.x1, self.y1]}

    def _count(self, lo: float, hi: float):
        """Tiles along one axis from `lo` to `hi` (None when unbounded)."""
        if math.isinf(hi):
            return None
        n = max(1, math.ceil((hi - lo) / self.size))
        return n - 1 if n > 1 and hi - lo - (n - 1) * self.size < LAST_TILE_MIN * self.size else n

    @property
    def nx(self):
        return self._count(self.x0, self.x1)

    @property
    def ny(self):
        return self._count(self.y0, self.y1)

    def _edges(self, i, origin: float, n, end: float):
        """(low, high) edges of tiles `i` along one axis: the last tile's high edge is the grid's end."""
        high = origin + (i + 1) * self.size
        return origin + i * self.size, high if n is None else np.where(i == n - 1, end, high)

    def core(self, key) -> tuple:
        """(xmin, ymin, xmax, ymax) of the tile `key`."""
        ix, iy = key
        (ax, bx), (ay, by) = self._edges(ix, self.x0, self.nx, self.x1), self._edges(iy, self.y0, self.ny, self.y1)
        return float(ax), float(ay), float(bx), float(by)

    def region(self, key, buffer: float) -> tuple:
        """The region (inclusive) that the tile `key` reads: its core and the buffer."""
        x0, y0, x1, y1 = self.core(key)
        return (x0 - buffer, y0 - buffer, x1 + buffer, y1 + buffer)

    def _index(self, v, origin: float, n):
        """The tile index along one axis of the coordinates `v` (scalar or array)."""
        i = np.floor((np.asarray(v, dtype=np.float64) - origin) / self.size).astype(np.int64)
        return i if n is None else np.minimum(i, n - 1)

    def _span(self, lo: float, hi: float, origin: float, n) -> range:
        return range(int(self._index(lo, origin, n)), int(self._index(hi, origin, n)) + 1)

    def keys(self, inputs) -> list[tuple[int, int]]:
        """The tiles that the inputs' bounds touch, sorted."""
        keys = set()
        nx, ny = self.nx, self.ny
        for item in inputs:
            xmin, ymin, xmax, ymax = item.bounds
            keys.update((ix, iy) for ix in self._span(xmin, xmax, self.x0, nx)
                        for iy in self._span(ymin, ymax, self.y0, ny))
        return sorted(keys)

    def count(self, inputs) -> int:
        """How many tiles the inputs' bounds span (an upper bound of ``len(keys)``), without listing them."""
        nx, ny = self.nx, self.ny
        return sum(len(self._span(b[0], b[2], self.x0, nx)) * len(self._span(b[1], b[3], self.y0, ny))
                   for b in (i.bounds for i in inputs))

    def holding(self, x: np.ndarray, y: np.ndarray, buffer: float):
        """(point index, ix, iy) of every pair where the tile's region holds the point, by the arithmetic of
        :meth:`region`: a point is in a tile's piece exactly when a scan with that region would find it."""
        if len(x) == 0:
            empty = np.zeros(0, np.int64)
            return empty, empty, empty
        reach = math.ceil(buffer / self.size) + 1  # the tiles, either side of the point's own, that may hold it
        axes = []
        for v, origin, n, end in ((x, self.x0, self.nx, self.x1), (y, self.y0, self.ny, self.y1)):
            own = self._index(v, origin, n)
            axis = []
            for d in range(-reach, reach + 1):
                tile = own + d
                lo, hi = self._edges(tile, origin, n, end)
                inside = (v >= lo - buffer) & (v <= hi + buffer)
                if n is not None:
                    inside &= (tile >= 0) & (tile < n)  # no tile there
                axis.append((tile, inside))
            axes.append(axis)
        points, txs, tys = [], [], []
        for tx, mx in axes[0]:
            for ty, my in axes[1]:
                hit = np.flatnonzero(mx & my)
                points.append(hit)
                txs.append(tx[hit])
                tys.append(ty[hit])
        return np.concatenate(points), np.concatenate(txs), np.concatenate(tys)
