"""ASPRS classes that forestseg reads and writes, a cloud's classes, and the vegetation mask."""
from __future__ import annotations

import numpy as np

from ..core.cloud import PointCloud


NOISE = 7
GROUND = 2
UNCLASSIFIED = 1
NOISE_CLASSES = (7, 18)  # ASPRS low and high noise
#: ASPRS classes a vendor gives to what is no vegetation at any height: building 6, model key point 8, water 9,
#: rail 10, road surface 11, wire guard / conductor 13 / 14, transmission tower 15, wire connector 16, bridge
#: deck 17, and LAS 1.4's overhead structure 19, ignored ground 20, snow 21, temporal exclusion 22. Never
#: vegetation, a layer or a tree (Topography.laz: its water lies 0-1 m above the TIN, "low vegetation" else).
NOT_VEGETATION = (6, 8, 9, 10, 11, 13, 14, 15, 16, 17, 19, 20, 21, 22)


def point_classes(cloud: PointCloud) -> np.ndarray:
    """The cloud's ASPRS Classification; 0 (created, never classified) for every point of a cloud without
    one (PLY, text), as LAS tools fill a new Classification."""
    if "classification" in cloud.attrs:
        return np.asarray(cloud.attrs["classification"])
    return np.zeros(len(cloud), dtype=np.uint8)


def vegetation_mask(classes: np.ndarray, height: np.ndarray, min_height: float = -np.inf) -> np.ndarray:
    """The points that may be vegetation: neither noise (7, 18), ground (2) nor a class of
    :data:`NOT_VEGETATION` (water, buildings, wires...), with a finite height of at least `min_height`.

    >>> vegetation_mask(np.array([1, 2, 7, 18, 5, 1, 9, 6]), np.array([3.0, 0.0, 9.0, 9.0, np.nan, 0.5, 1, 8]),
    ...                 0.2).tolist()
    [True, False, False, False, False, True, False, False]
    """
    height = np.asarray(height, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return vegetation_classes(classes) & np.isfinite(height) & (height >= min_height)


def vegetation_classes(classes: np.ndarray) -> np.ndarray:
    """The points whose class allows vegetation: not noise, ground or :data:`NOT_VEGETATION`."""
    return ~np.isin(classes, (*NOISE_CLASSES, GROUND, *NOT_VEGETATION))


def lowest_z(z: np.ndarray, classes: np.ndarray, everything_if_noise: bool = True) -> float:
    """The lowest z of the points that are not noise (7, 18): the zero of heights above the lowest point,
    which a low noise point must not shift. When every point is noise: the lowest of all points, or inf
    without `everything_if_noise` (for the parts of a cloud: the whole's is the minimum of the parts')."""
    clean = ~np.isin(classes, NOISE_CLASSES)
    if clean.any():
        return float(z[clean].min())
    return float(z.min()) if everything_if_noise and len(z) else np.inf
