"""Isolated points: the unclassified noise of raw scans that tree tops must not be found on."""
from __future__ import annotations

import numpy as np

from ..grid.cells import OFFSETS_3D, cell_components, cell_keys


def isolated_points(xyz: np.ndarray, cell: float, min_points: int = 10) -> np.ndarray:
    """Points of small groups apart from everything else: connected components of the occupied voxels of
    edge `cell` (26-neighbourhood) holding fewer than `min_points` points. Catches the unclassified noise
    of raw scans (single returns in the air, birds, multipath clusters above the canopy) at any density."""
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    key, dims = cell_keys(xyz, cell)
    _, _, comp = cell_components(key, dims, OFFSETS_3D)
    return np.bincount(comp)[comp] < min_points
