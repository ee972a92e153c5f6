"""What a cloud holds before trees are looked for: density and platform, isolated points, the lowest
surface of a cloud of trees alone."""
from __future__ import annotations

import numpy as np

from ..preprocessing import ground_model
from .cells import OFFSETS_3D, cell_components, cell_keys

DENSE_POINTS_PER_M2 = 100.0  # ground-based and dense drone scans; below it, airborne


def measure_cloud(xyz: np.ndarray) -> dict:
    """What tree segmentation needs to know of a cloud, measured from it: points per m² of the area it
    covers (occupied 1 m cells), the mean point spacing that implies, and the platform class it suggests
    (``"dense"`` -- ground-based or dense drone scans, stems visible -- or ``"airborne"``)."""
    key, _ = cell_keys(xyz[:, :2], 1.0)
    density = len(xyz) / max(len(np.unique(key)), 1)
    return {"points_per_m2": float(density), "spacing_m": float(1.0 / np.sqrt(max(density, 1e-9))),
            "platform": "dense" if density >= DENSE_POINTS_PER_M2 else "airborne"}


def isolated_points(xyz: np.ndarray, cell: float, min_points: int = 10) -> np.ndarray:
    """Points of small groups apart from everything else: connected components of the occupied voxels of
    edge `cell` (26-neighbourhood) holding fewer than `min_points` points. Catches the unclassified noise
    of raw scans (single returns in the air, birds, multipath clusters above the canopy) at any density."""
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    key, dims = cell_keys(xyz, cell)
    _, _, comp = cell_components(key, dims, OFFSETS_3D)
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
    key, _ = cell_keys(xyz[:, :2], cell)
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
