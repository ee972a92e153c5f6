"""Height above ground: the ground TIN, ``HeightAboveGround``, the DTM."""
from __future__ import annotations

import math

import numpy as np
from threadpoolctl import threadpool_limits

from ..core import limits
from ..core.params import Param
from ..core.cloud import PointCloud
from ..core.errors import EmptyCloudError, InputError, NoGroundError
from ..grid.raster import cell_size, grid_extent
from .classes import GROUND, point_classes
from .ground import lowest_per_cell
from ..core.lazy import lazy_import

cKDTree = lazy_import("scipy.spatial", "cKDTree")


#: Options of the height-above-ground step (``forestseg height``, ``[ground]`` of ``forestseg run``).
HEIGHT_PARAMS = (
    Param("dtm_cell", float, 0.5, "ground thinning cell for the TIN behind HeightAboveGround", unit="m",
          low=0, low_open=True),
)


def _one_blas_thread():
    # the TIN makes one tiny LAPACK call per triangle; OpenBLAS's threads cost more than each call, the more
    # so on busy cores or beside Dask workers, for the same values
    return threadpool_limits(limits=1, user_api="blas")


def ground_model(ground_xyz: np.ndarray, cell: float = 0.5):
    """A function (x, y) -> ground elevation: a TIN over the ground points thinned to one per grid cell.

    Thinning keeps the lowest ground point of each `cell` (robust to low vegetation misread as ground and
    bounded in size); outside the TIN's hull the nearest ground point's elevation is used.
    """
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    nodes = lowest_per_cell(ground_xyz, cell)
    nearest = cKDTree(nodes[:, :2])
    # Qhull in map coordinates (UTM: 10^5-10^6 m) leaves overlapping slivers, so a point's height depended on
    # the order of the queries (up to 3.7 cm on the spanner drone clip); near the origin it does not
    origin = np.floor(nodes[:, :2].min(axis=0)) if len(nodes) else np.zeros(2)
    tin = None
    if len(nodes) >= 3:
        try:
            with _one_blas_thread():
                tin = LinearNDInterpolator(nodes[:, :2] - origin, nodes[:, 2])
        except QhullError:  # collinear ground points
            tin = None

    def elevation(xy: np.ndarray) -> np.ndarray:
        z = np.full(len(xy), np.nan)
        if tin is not None and len(xy):
            # Qhull walks from the last point's triangle to the next one's: queried in grid order, each walk is
            # a step or two, whatever the order the points are stored in
            local = xy - origin
            cells = np.floor(local / cell).astype(np.int64)
            order = np.lexsort((cells[:, 0], cells[:, 1]))
            with _one_blas_thread():
                z[order] = tin(local[order])
        outside = ~np.isfinite(z)
        if outside.any():
            z[outside] = nodes[nearest.query(xy[outside])[1], 2]
        return z

    return elevation


def height_above_ground(cloud: PointCloud, cell: float = 0.5) -> np.ndarray:
    """Height of every point above the ground points (class 2), float32."""
    cell = HEIGHT_PARAMS[0].check(cell, "height_above_ground")
    ground = point_classes(cloud) == GROUND
    if not ground.any():
        raise NoGroundError(f"{cloud.source}: no ground points (class 2); run `forestseg ground` first")
    elevation = ground_model(cloud.xyz[ground], cell)
    return (cloud.xyz[:, 2] - elevation(cloud.xyz[:, :2])).astype(np.float32)


def normalize_height(cloud: PointCloud, cell: float = 0.5) -> PointCloud:
    """Add the ``HeightAboveGround`` field."""
    return cloud.with_fields(HeightAboveGround=height_above_ground(cloud, cell))


def dtm_grid(ground_xyz: np.ndarray, cell: float = 0.5, *, extent: tuple | None = None
             ) -> tuple[np.ndarray, float, float]:
    """Digital terrain model: the ground TIN (:func:`ground_model`, nearest ground point outside its
    hull) sampled at every cell centre. Returns ``(grid float32, xmin, ymax)`` like
    :func:`chm_grid`; `extent` defaults to the ground points' extent."""
    cell = cell_size(cell)
    ground_xyz = np.asarray(ground_xyz, dtype=np.float64)
    if ground_xyz.ndim != 2 or ground_xyz.shape[1] < 3:
        raise InputError(f"dtm: ground coordinates must have shape (n, 3), got {ground_xyz.shape}")
    if len(ground_xyz) == 0:
        raise EmptyCloudError("dtm: no ground points")
    xmin, ymax, rows, cols = grid_extent(ground_xyz[:, :2], cell) if extent is None else extent
    rows, cols = int(rows), int(cols)
    limits.check_grid(rows, cols, cell, "DTM")
    elevation = ground_model(ground_xyz, cell)
    cx = xmin + (np.arange(cols) + 0.5) * cell
    cy = ymax - (np.arange(rows) + 0.5) * cell
    gx, gy = np.meshgrid(cx, cy)
    z = elevation(np.column_stack([gx.ravel(), gy.ravel()]))
    return np.asarray(z, dtype=np.float32).reshape(rows, cols), float(xmin), float(ymax)


def cells_of(a0: float, a1: float, origin: float, cell: float, n: int, down: bool = False) -> tuple[int, int]:
    """The cells (first, past the last) of a grid axis whose centres lie in [a0, a1); `down`: the axis counts
    from `origin` towards smaller coordinates (the rows of a north-up grid)."""
    if down:
        first, stop = math.floor((origin - a1) / cell - 0.5) + 1, math.floor((origin - a0) / cell - 0.5) + 1
    else:
        first, stop = math.ceil((a0 - origin) / cell - 0.5), math.ceil((a1 - origin) / cell - 0.5)
    return min(max(first, 0), n), min(max(stop, 0), n)
