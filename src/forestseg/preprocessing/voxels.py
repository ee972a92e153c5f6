"""Voxel-centroid downsampling (the GAE paper's Eq. 1) and voxel clouds."""
from __future__ import annotations

import numpy as np

from ..core.params import REQUIRED, Param
from ..core.cloud import PointCloud
from ..core.errors import EmptyCloudError


#: Options of voxel downsampling (``forestseg voxelize``).
VOXEL_PARAMS = (
    Param("voxel_size", float, REQUIRED, "voxel edge length", unit="m", low=0, low_open=True),
)


def voxel_downsample(xyz: np.ndarray, voxel_size: float, origin=None):
    """Voxel-centroid downsampling (the GAE paper's Eq. 1).

    Voxels lie on a grid anchored at `origin` (default: multiples of `voxel_size`, so that tiles of one
    cloud share one grid).

    Returns
    -------
    centroids : (m, 3) float64
        Mean of the points in each occupied voxel, voxels in lexicographic (ix, iy, iz) order.
    index : (n,) int64
        Voxel of every input point, so labels found on voxels map back with ``labels[index]``.
    counts : (m,) int64
        Points per voxel.
    """
    voxel_size = VOXEL_PARAMS[0].check(voxel_size, "voxel_downsample")
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) == 0:
        raise EmptyCloudError("voxel_downsample: no points")
    if origin is None:  # voxels on multiples of the size: the same grid in every tile
        origin = np.floor(xyz.min(axis=0) / voxel_size) * voxel_size
    cells = np.floor((xyz - np.asarray(origin, dtype=np.float64)) / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    if np.prod(dims.astype(np.float64)) < 2**62:
        keys = np.ravel_multi_index(cells.T, dims)
        _, index = np.unique(keys, return_inverse=True)
    else:  # a grid too large for one integer key
        _, index = np.unique(cells, axis=0, return_inverse=True)
    index = index.ravel().astype(np.int64)
    counts = np.bincount(index)
    centroids = np.column_stack([np.bincount(index, weights=xyz[:, a]) for a in range(3)]) / counts[:, None]
    return centroids, index, counts


def voxelize(cloud: PointCloud, voxel_size: float) -> tuple[PointCloud, np.ndarray]:
    """A cloud of voxel centroids; each voxel keeps the fields of its point nearest to the centroid.

    Adds ``n_points`` (points per voxel). Returns the voxel cloud and the point -> voxel index.
    """
    cloud.check()
    centroids, index, counts = voxel_downsample(cloud.xyz, voxel_size)
    distance = np.linalg.norm(cloud.xyz - centroids[index], axis=1)
    order = np.lexsort((distance, index))
    first = np.ones(len(order), dtype=bool)
    first[1:] = index[order[1:]] != index[order[:-1]]
    representative = order[first]  # one point per voxel, in voxel order
    attrs = {name: values[representative] for name, values in cloud.attrs.items()}
    attrs["n_points"] = counts.astype(np.uint32)
    return PointCloud(centroids, attrs, cloud.header, cloud.source), index
