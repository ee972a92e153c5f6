"""The grid of square tiles a tiled run works on: keys, cores and buffered regions, one arithmetic for all.

The grid starts at the inputs' south-west corner (a metre outside it, on whole metres: a point a rounding
below a header's minimum still lies in the first tile), not at multiples of the tile size from zero: a survey
that does not start on such a multiple would otherwise begin and end with thin tiles, each read with a whole
buffer around it. A tile owns its points half-open (``x0 <= x < x1``, ``y0 <= y < y1``); its region (core and
buffer) is inclusive.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TileGrid:
    """Tiles of side `size` m; tile ``(ix, iy)`` has its south-west corner at ``(x0 + ix * size, y0 + iy * size)``."""

    size: float
    x0: float = 0.0
    y0: float = 0.0

    @classmethod
    def over(cls, inputs, size: float) -> "TileGrid":
        """The grid of `size` m tiles from the south-west corner of the inputs' bounds."""
        return cls(float(size), float(math.floor(min(i.bounds[0] for i in inputs)) - 1),
                   float(math.floor(min(i.bounds[1] for i in inputs)) - 1))

    def core(self, key) -> tuple:
        """(xmin, ymin, xmax, ymax) of the tile `key`."""
        ix, iy = key
        return (self.x0 + ix * self.size, self.y0 + iy * self.size, self.x0 + (ix + 1) * self.size,
                self.y0 + (iy + 1) * self.size)

    def region(self, key, buffer: float) -> tuple:
        """The region (inclusive) that the tile `key` reads: its core and the buffer."""
        x0, y0, x1, y1 = self.core(key)
        return (x0 - buffer, y0 - buffer, x1 + buffer, y1 + buffer)

    def _span(self, lo: float, hi: float, origin: float) -> range:
        return range(math.floor((lo - origin) / self.size), math.floor((hi - origin) / self.size) + 1)

    def keys(self, inputs) -> list[tuple[int, int]]:
        """The tiles that the inputs' bounds touch, sorted."""
        keys = set()
        for item in inputs:
            xmin, ymin, xmax, ymax = item.bounds
            keys.update((ix, iy) for ix in self._span(xmin, xmax, self.x0) for iy in self._span(ymin, ymax, self.y0))
        return sorted(keys)

    def count(self, inputs) -> int:
        """How many tiles the inputs' bounds span (an upper bound of ``len(keys)``), without listing them."""
        return sum(len(self._span(b[0], b[2], self.x0)) * len(self._span(b[1], b[3], self.y0))
                   for b in (i.bounds for i in inputs))

    def holding(self, x: np.ndarray, y: np.ndarray, buffer: float):
        """(point index, ix, iy) of every pair where the tile's region holds the point, by the arithmetic of
        :meth:`region`: a point is in a tile's piece exactly when a scan with that region would find it."""
        if len(x) == 0:
            empty = np.zeros(0, np.int64)
            return empty, empty, empty
        reach = math.ceil(buffer / self.size) + 1  # the tiles, either side of the point's own, that may hold it
        size, x0, y0 = self.size, self.x0, self.y0
        fx = np.floor((x - x0) / size).astype(np.int64)
        fy = np.floor((y - y0) / size).astype(np.int64)
        steps = range(-reach, reach + 1)
        in_x = [(fx + d, (x >= x0 + (fx + d) * size - buffer) & (x <= x0 + (fx + d + 1) * size + buffer))
                for d in steps]
        in_y = [(fy + d, (y >= y0 + (fy + d) * size - buffer) & (y <= y0 + (fy + d + 1) * size + buffer))
                for d in steps]
        points, txs, tys = [], [], []
        for tx, mx in in_x:
            for ty, my in in_y:
                hit = np.flatnonzero(mx & my)
                points.append(hit)
                txs.append(tx[hit])
                tys.append(ty[hit])
        return np.concatenate(points), np.concatenate(txs), np.concatenate(tys)
