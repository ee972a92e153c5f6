"""Height above ground: the ground TIN, ``HeightAboveGround``, and the one rule of where heights come from."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from threadpoolctl import threadpool_limits

from .._params import Param
from ..cloud import PointCloud
from ..errors import NoGroundError
from .classes import GROUND, point_classes
from .ground import classify_ground, lowest_per_cell


#: Options of the height-above-ground step (``forestseg height``, ``[ground]`` of ``forestseg run``).
HEIGHT_PARAMS = (
    Param("dtm_cell", float, 0.5, "ground thinning cell for the TIN behind HeightAboveGround", unit="m",
          low=0, low_open=True),
)


def _one_blas_thread():
    # the TIN makes one tiny LAPACK call per triangle; OpenBLAS's threads cost more than each call, the more
    # so on busy cores or beside Dask workers (20 k nodes, 200 k queries: 7.8 s -> 0.9 s; 40 s -> 2.9 s with
    # both cores busy), for the same values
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
            # a step or two (a 5 M-point plot stored tree by tree: 18.8 s -> 2.0 s, the same values)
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


def ensure_height(cloud: PointCloud, cell: float = 0.5, ground=None) -> tuple[PointCloud, str]:
    """The cloud with a ``HeightAboveGround`` field, and where its heights came from.

    The one rule "the cloud's own heights, else its ground points (class 2), else CSF ground, then a TIN":
    a field already there is kept as it is; without ground points `ground` (default :class:`CSF`) classifies
    them first, so the returned cloud may also have new ground classes. Never absolute z.

    Returns
    -------
    cloud : PointCloud
        A new cloud (the input is not modified) with ``HeightAboveGround``.
    source : str
        ``"HeightAboveGround field"``, ``"class 2"`` or ``"CSF"``.
    """
    if "HeightAboveGround" in cloud.attrs:
        return cloud, "HeightAboveGround field"
    source = "class 2"
    if not (point_classes(cloud) == GROUND).any():
        cloud, source = classify_ground(cloud, ground), "CSF"
    return normalize_height(cloud, cell), source
