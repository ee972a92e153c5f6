"""Pre-processing: outlier removal, cloth-simulation ground filter, height above ground, voxel downsampling.

Verbs take an algorithm object (lidR style): ``classify_outliers(cloud, StatisticalOutliers(k=8))``,
``classify_ground(cloud, CSF.preset("steep"))``. Verbs return a new cloud and never modify their input.
"""
from __future__ import annotations

import contextlib
import ctypes
import glob
import os
import sys

import numpy as np
from scipy.spatial import cKDTree

from ._params import REQUIRED, Configurable, Param, check_family
from .cloud import PointCloud
from .errors import EmptyCloudError, InvalidParameterError, NoGroundError
from .features import check_neighbor_work

NOISE = 7
GROUND = 2
UNCLASSIFIED = 1
NOISE_CLASSES = (7, 18)  # ASPRS low and high noise


#: Options of the height-above-ground step (``forestseg height``, ``[ground]`` of ``forestseg run``).
HEIGHT_PARAMS = (
    Param("dtm_cell", float, 0.5, "ground thinning cell for the TIN behind HeightAboveGround", unit="m",
          low=0, low_open=True),
)
#: Options of voxel downsampling (``forestseg voxelize``).
VOXEL_PARAMS = (
    Param("voxel_size", float, REQUIRED, "voxel edge length", unit="m", low=0, low_open=True),
)


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield start, min(n, start + size)


# ----------------------------------------------------------------------------------------------- outliers
def _neighbour_distances(xyz: np.ndarray, k: int, reduce) -> np.ndarray:
    """``reduce`` of each point's distances to its `k` nearest neighbours (itself excluded), (m, k) -> (m,),
    queried in chunks of about 1 GB of results."""
    if len(xyz) <= k:
        raise EmptyCloudError(f"outliers: {len(xyz)} point(s), more than k={k} needed")
    tree = cKDTree(xyz)
    out = np.empty(len(xyz))
    for start, stop in _chunks(len(xyz), max(1, 2**26 // (k + 1))):
        distance, _ = tree.query(xyz[start:stop], k=k + 1)  # the first neighbour is the point itself
        out[start:stop] = reduce(distance[:, 1:])
    return out


class IsolatedOutliers(Configurable):
    """Isolated points only: a point is noise when its `k`-th nearest neighbour is farther than both
    `min_distance` and `spacing_factor` times the median `k`-th neighbour distance of the cloud.

    Birds, multipath returns far below ground and specks in the air are alone; canopy points, even at sparse
    crown tops, are not. The statistical filters of PDAL and lidR take the sparse tail of any cloud as noise:
    on the spanner ALS clip PDAL's defaults (mean_k 8, multiplier 2) flag 4.9 % of the points, 1 442 of them
    vendor vegetation, lidR's ``sor()`` (k 10, m 3) 2.3 %; this filter flags 0 there (3 of 391 k on the UAS
    clip, 0 on MixedConifer). Parameters: :attr:`PARAMS`.
    """

    PARAMS = (
        Param("k", int, 3, "neighbours that an inlier has nearby", low=1, high=1000),  # as StatisticalOutliers
        Param("min_distance", float, 2.0, "a point closer than this to its k-th neighbour is never noise",
              unit="m", low=0),
        Param("spacing_factor", float, 10.0, "... nor one closer than this many median k-th neighbour distances",
              low=0),
    )
    family = "outliers"

    def mask(self, xyz: np.ndarray) -> np.ndarray:
        kth = _neighbour_distances(xyz, self.k, lambda d: d[:, -1])
        return kth > max(self.min_distance, self.spacing_factor * float(np.median(kth)))


class StatisticalOutliers(Configurable):
    """k-NN statistical outlier filter, as in PCL, Open3D and PDAL's ``filters.outlier``.

    For every point the mean distance to its `k` nearest neighbours is computed; points whose mean exceeds
    the global mean of those means plus `multiplier` sample standard deviations (n - 1, as PDAL) are outliers.
    Parameters: :attr:`PARAMS`.
    """

    PARAMS = (
        # at most 1000: k neighbours of every point beyond that is memory and time that run away
        Param("k", int, 8, "neighbours per point (PDAL's mean_k)", low=1, high=1000),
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


def point_classes(cloud: PointCloud) -> np.ndarray:
    """The cloud's ASPRS Classification; 0 (created, never classified) for every point of a cloud without
    one (PLY, text), as LAS tools fill a new Classification."""
    if "classification" in cloud.attrs:
        return np.asarray(cloud.attrs["classification"])
    return np.zeros(len(cloud), dtype=np.uint8)


def vegetation_mask(classes: np.ndarray, height: np.ndarray, min_height: float = -np.inf) -> np.ndarray:
    """The points that may be vegetation: neither noise (7, 18) nor ground (2), with a finite height of at
    least `min_height`.

    >>> vegetation_mask(np.array([1, 2, 7, 18, 5, 1]), np.array([3.0, 0.0, 9.0, 9.0, np.nan, 0.5]), 0.2).tolist()
    [True, False, False, False, False, True]
    """
    height = np.asarray(height, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return ~np.isin(classes, NOISE_CLASSES) & (classes != GROUND) & np.isfinite(height) & (height >= min_height)


# ----------------------------------------------------------------------------------------------- ground
class CSF(Configurable):
    """Cloth simulation ground filter (Zhang et al. 2016) through the ``cloth-simulation-filter`` package.

    Parameters: :attr:`PARAMS`; ``CSF.preset("flat" | "steep" | "default")`` applies :attr:`PRESETS`.
    """

    PARAMS = (
        # finer than 1 cm only multiplies the cloth's cells (and crashes the C++ library)
        Param("cloth_resolution", float, 1.0, "cloth grid spacing", unit="m", low=0.01),
        Param("rigidness", int, 1, "cloth stiffness: 1 soft (follows slopes), 2 or 3 stiff (flat terrain)",
              choices=(1, 2, 3)),
        Param("class_threshold", float, 0.5, "points closer than this to the cloth are ground", unit="m",
              low=0, low_open=True),
        Param("time_step", float, 0.65, "simulation time step", low=0, low_open=True),
        Param("iterations", int, 500, "maximum simulation iterations", low=1),
        Param("slope_smooth", bool, True, "post-process the cloth on steep slopes"),
    )
    PRESETS = {
        # The defaults: a soft cloth with slope post-processing. On the ISPRS filter-test samples it gives
        # total errors of 4.2 % (samp12) and 10.3 % (samp54), against 7.7 % and 15.6 % without slope smoothing.
        "default": {},
        # Flat forest floor: the CSF authors' stiff cloth for flat terrain, finer grid.
        "flat": dict(cloth_resolution=0.5, rigidness=3, slope_smooth=False),
        # Steep terrain (lidR book settings): a larger time step lets the cloth follow slopes; 16 % on samp11
        # against 32 % for the defaults, at the cost of more vegetation taken as ground on gentle terrain.
        "steep": dict(class_threshold=1.0, time_step=1.0),
    }
    family = "ground"
    MAX_CLOTH_CELLS = 25_000_000  # about 5 GB in the C++ library; larger extents are tiled instead

    def ground_mask(self, xyz: np.ndarray) -> np.ndarray:
        # the C++ library aborts the process (bad_alloc, length_error) on a cloth it cannot allocate
        extent = np.ptp(xyz[:, :2], axis=0) if len(xyz) else np.zeros(2)
        cells = float(np.prod(extent / float(self.cloth_resolution) + 3.0))
        if cells > self.MAX_CLOTH_CELLS:
            raise InvalidParameterError(
                f"CSF: a cloth over {extent[0]:.6g} x {extent[1]:.6g} m at {self.cloth_resolution:g} m has about "
                f"{cells:.3g} cells (at most {self.MAX_CLOTH_CELLS:.3g}); use a coarser cloth_resolution or tiles")
        csf_module = _csf_single_threaded()
        csf = csf_module.CSF()
        csf.params.bSloopSmooth = bool(self.slope_smooth)
        csf.params.cloth_resolution = float(self.cloth_resolution)
        csf.params.rigidness = int(self.rigidness)
        csf.params.class_threshold = float(self.class_threshold)
        csf.params.time_step = float(self.time_step)
        csf.params.interations = int(self.iterations)  # sic: the package's spelling
        # The cloth is built in single precision internally: centre the coordinates first.
        csf.setPointCloud(np.ascontiguousarray(xyz - xyz.min(axis=0)))
        ground, other = csf_module.VecInt(), csf_module.VecInt()
        with _silenced_stdout(), _one_openmp_thread():  # the C++ library prints its progress on stdout
            csf.do_filtering(ground, other, False)  # False: do not write cloth_nodes.txt
        mask = np.zeros(len(xyz), dtype=bool)
        mask[np.asarray(ground, dtype=np.int64)] = True
        return mask


_CSF_MODULE = None
_OPENMP = []  # the OpenMP runtimes CSF may use (its bundled libgomp, else the system's)


@contextlib.contextmanager
def _silenced_stdout():
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _csf_single_threaded():
    """Import CSF and find its OpenMP runtime (see :func:`_one_openmp_thread`)."""
    global _CSF_MODULE
    if _CSF_MODULE is None:
        import CSF as csf_module

        libs = glob.glob(os.path.join(os.path.dirname(csf_module.__file__), "cloth_simulation_filter.libs", "libgomp*"))
        for lib in libs or ["libgomp.so.1"]:
            try:
                runtime = ctypes.CDLL(lib)
                runtime.omp_get_max_threads.restype = ctypes.c_int
                runtime.omp_set_num_threads.argtypes = [ctypes.c_int]
                _OPENMP.append(runtime)
            except (OSError, AttributeError):
                continue
        _CSF_MODULE = csf_module
    return _CSF_MODULE


def _openmp_runtimes() -> list:
    """CSF's bundled OpenMP runtime and the one the process's global scope resolves ``omp_*`` to. Once
    torch is imported its libgomp is global, and CSF's parallel loops bind to it, not to the bundled one:
    pinning only the bundled runtime left CSF on two threads (ground classes differed between calls)."""
    runtimes = list(_OPENMP)
    try:
        process = ctypes.CDLL(None)
        process.omp_get_max_threads.restype = ctypes.c_int
        process.omp_set_num_threads.argtypes = [ctypes.c_int]
        runtimes.append(process)
    except (OSError, AttributeError):  # no OpenMP runtime in the global scope
        pass
    return runtimes


@contextlib.contextmanager
def _one_openmp_thread():
    """CSF's parallel loop is racy: run it on one OpenMP thread. The OpenMP thread count is a per-thread
    setting, so it is set around every call, in the calling thread (a Dask worker thread, say), and put back;
    the runtimes are looked up at every call, as a library imported later (torch) can change them."""
    runtimes = _openmp_runtimes()
    previous = [runtime.omp_get_max_threads() for runtime in runtimes]
    for runtime in runtimes:
        runtime.omp_set_num_threads(1)
    try:
        yield
    finally:
        for runtime, threads in reversed(list(zip(runtimes, previous))):
            runtime.omp_set_num_threads(threads)


def classify_ground(cloud: PointCloud, algorithm=None) -> PointCloud:
    """Rewrite Classification: 2 ground, 1 other; points already flagged as noise (7, 18) stay noise."""
    algorithm = CSF() if algorithm is None else algorithm
    check_family(algorithm, "ground", "classify_ground")
    cloud.check()
    classification = point_classes(cloud)
    noise = np.isin(classification, NOISE_CLASSES)
    candidates = np.flatnonzero(~noise)
    if len(candidates) < 3:
        raise EmptyCloudError(f"{cloud.source}: ground filter needs at least 3 points that are not noise")
    ground = np.zeros(len(cloud), dtype=bool)
    ground[candidates] = algorithm.ground_mask(cloud.xyz[candidates])
    out = np.where(noise, classification, np.where(ground, GROUND, UNCLASSIFIED)).astype(np.uint8)
    return cloud.with_fields(classification=out)


# ----------------------------------------------------------------------------------------------- height
def lowest_per_cell(xyz: np.ndarray, cell: float) -> np.ndarray:
    """The lowest point of each `cell`-sized cell (cells on multiples of `cell`), in cell order: the nodes of
    :func:`ground_model`. The nodes of the parts of a cloud, thinned again, are the nodes of the cloud."""
    keys = np.floor(xyz[:, :2] / cell).astype(np.int64)
    order = np.lexsort((xyz[:, 2], keys[:, 1], keys[:, 0]))
    sorted_keys = keys[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(sorted_keys[1:] != sorted_keys[:-1], axis=1)
    return xyz[order[first]]


def ground_model(ground_xyz: np.ndarray, cell: float = 0.5):
    """A function (x, y) -> ground elevation: a TIN over the ground points thinned to one per grid cell.

    Thinning keeps the lowest ground point of each `cell` (robust to low vegetation misread as ground and
    bounded in size); outside the TIN's hull the nearest ground point's elevation is used.
    """
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    nodes = lowest_per_cell(ground_xyz, cell)
    nearest = cKDTree(nodes[:, :2])
    tin = None
    if len(nodes) >= 3:
        try:
            tin = LinearNDInterpolator(nodes[:, :2], nodes[:, 2])
        except QhullError:  # collinear ground points
            tin = None

    def elevation(xy: np.ndarray) -> np.ndarray:
        z = tin(xy) if tin is not None else np.full(len(xy), np.nan)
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


# ----------------------------------------------------------------------------------------------- voxels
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
