"""Outlier filters (isolated, statistical, radius) and the verb ``classify_outliers``."""
from __future__ import annotations

import numpy as np

from ..core import limits
from ..core.params import Configurable, Param, check_family
from ..core.cloud import PointCloud
from ..core.errors import EmptyCloudError, InvalidParameterError
from ..features.geometric import check_neighbor_work
from ..grid.neighbours import Columns
from .classes import NOISE, point_classes
from ..core.lazy import lazy_import

cKDTree = lazy_import("scipy.spatial", "cKDTree")

#: The isolated filter's median k-th neighbour distance is that of an even sample of about this many points
#: (about 0.4 % from the whole cloud's on the bcts files): the points whose flag it moves lie at the threshold
MEDIAN_SAMPLE = 1 << 15


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield start, min(n, start + size)


def _columns(xyz: np.ndarray, k: int) -> Columns:
    """The k-NN columns of `xyz`; a cloud of no more than k points is an error of the input."""
    if len(xyz) <= k:
        raise EmptyCloudError(f"outliers: {len(xyz)} point(s), more than k={k} needed")
    return Columns(xyz, k)


def _neighbour_distances(xyz: np.ndarray, k: int, reduce) -> np.ndarray:
    """``reduce`` of each point's distances to its `k` nearest neighbours (itself excluded), (m, k) -> (m,)."""
    return _columns(xyz, k).distances(reduce)


class IsolatedOutliers(Configurable):
    """Isolated points only: a point is noise when its `k`-th nearest neighbour is farther than both
    `min_distance` and `spacing_factor` times the median `k`-th neighbour distance of the cloud (of an even
    sample of :data:`MEDIAN_SAMPLE` points in a larger one).

    Birds, multipath returns far below ground and specks in the air are alone; canopy points, even at sparse
    crown tops, are not. The statistical filters of PDAL and lidR take the sparse tail of any cloud as noise,
    canopy included (README, "Pre-processing defaults", compares them on real clips). Parameters:
    :attr:`PARAMS`.
    """

    PARAMS = (
        Param("k", int, 3, "neighbours that an inlier has nearby", low=1, high=limits.MAX_K),  # as StatisticalOutliers
        Param("min_distance", float, 2.0, "a point closer than this to its k-th neighbour is never noise",
              unit="m", low=0),
        Param("spacing_factor", float, 10.0, "... nor one closer than this many median k-th neighbour distances",
              low=0),
    )
    family = "outliers"

    def mask(self, xyz: np.ndarray) -> np.ndarray:
        # the median from an even sample of the points; then only whether k neighbours lie within the threshold,
        # which most points show in their own column, without their nearest ones
        columns = _columns(xyz, self.k)
        kth = columns.distances(lambda d: d[:, -1], sample=MEDIAN_SAMPLE)
        return ~columns.within(max(self.min_distance, self.spacing_factor * float(np.median(kth))))


class StatisticalOutliers(Configurable):
    """k-NN statistical outlier filter, as in PCL, Open3D and PDAL's ``filters.outlier``.

    For every point the mean distance to its `k` nearest neighbours is computed; points whose mean exceeds
    the global mean of those means plus `multiplier` sample standard deviations (n - 1, as PDAL) are outliers.
    Parameters: :attr:`PARAMS`.
    """

    PARAMS = (
        # at most 1000: k neighbours of every point beyond that is memory and time that run away
        Param("k", int, 8, "neighbours per point (PDAL's mean_k)", low=1, high=limits.MAX_K),
        Param("multiplier", float, 2.0, "threshold in standard deviations (PDAL's multiplier)", low=0, low_open=True),
    )
    family = "outliers"

    def mask(self, xyz: np.ndarray) -> np.ndarray:
        mean_distance = _neighbour_distances(xyz, self.k, lambda d: d.mean(axis=1))
        threshold = mean_distance.mean() + self.multiplier * mean_distance.std(ddof=1)  # PDAL: sample std
        return mean_distance > threshold


class RadiusOutliers(Configurable):
    """The GAE paper's outlier filter (Section 2.1.1): statistics of distances within a radius.

    For every point the mean distance µd to the neighbours within `radius` is computed; with µ and σ the
    mean and standard deviation of µd over the cloud, points with µd > µ + `multiplier`·σ are outliers,
    and so are points with fewer than `min_neighbors` neighbours in the radius. Parameters: :attr:`PARAMS`.
    """

    PARAMS = (
        Param("radius", float, 1.0, "neighbourhood radius", unit="m", low=0, low_open=True),
        Param("multiplier", float, 2.0, "the paper's n: threshold in standard deviations", low=0, low_open=True),
        Param("min_neighbors", int, 1, "points with fewer neighbours (itself excluded) are outliers", low=0),
    )
    family = "outliers"

    def mask(self, xyz: np.ndarray) -> np.ndarray:
        mean = check_neighbor_work(xyz, self.radius, "RadiusOutliers")
        tree = cKDTree(xyz)
        total = np.zeros(len(xyz))
        count = np.zeros(len(xyz), dtype=np.int64)
        for start, stop in _chunks(len(xyz), int(np.clip(2**25 / max(mean, 1.0), 1, 100_000))):  # bounded pairs
            pairs = cKDTree(xyz[start:stop]).sparse_distance_matrix(tree, self.radius, output_type="ndarray")
            rows, cols = pairs["i"], pairs["j"]
            keep = cols != rows + start  # the point itself
            total[start:stop] = np.bincount(rows[keep], weights=pairs["v"][keep], minlength=stop - start)
            count[start:stop] = np.bincount(rows[keep], minlength=stop - start)
        isolated = count < max(self.min_neighbors, 1)
        mean_distance = np.where(isolated, np.nan, total / np.maximum(count, 1))
        valid = mean_distance[~isolated]
        if len(valid) == 0:
            return np.ones(len(xyz), dtype=bool)
        threshold = valid.mean() + self.multiplier * valid.std()
        return isolated | (np.nan_to_num(mean_distance, nan=np.inf) > threshold)


def classify_outliers(cloud: PointCloud, algorithm=None, action: str = "flag") -> PointCloud:
    """Find outliers; ``action="flag"`` sets their Classification to 7 (noise), ``"drop"`` removes them."""
    algorithm = IsolatedOutliers() if algorithm is None else algorithm
    check_family(algorithm, "outliers", "classify_outliers")
    if action not in ("flag", "drop"):
        raise InvalidParameterError(f"classify_outliers: action must be 'flag' or 'drop', got {action!r}")
    cloud.check()
    outlier = algorithm.mask(cloud.xyz)
    if action == "drop":
        return cloud.subset(~outlier)
    classification = point_classes(cloud).copy()
    classification[outlier] = NOISE
    return cloud.with_fields(classification=classification)
