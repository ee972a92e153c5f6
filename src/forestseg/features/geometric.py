"""Per-point geometric features in a spherical neighbourhood, with CloudCompare's definitions.

Every feature is computed from the points lying within ``radius`` of each point (distance ``<= radius``,
the point itself included), exactly as CloudCompare 2.11 does it (CCCoreLib ``GeometricalAnalysisTools.cpp``,
``Neighbourhood.cpp``, ``Jacobi.h``, ``DgmOctree.cpp``):

* ``N`` is the number of points at distance ``<= r`` (query point included), ``number_of_neighbors``.
* Eigen features use the covariance of the ``N`` points divided by ``N``, its eigenvalues taken in absolute
  value and sorted ``l1 >= l2 >= l3``; they are NaN unless ``N > 3`` (CC: ``neighborCount > 3``).
  ``planarity = (l2-l3)/l1``, ``linearity = (l1-l2)/l1``, ``sphericity = l3/l1``, ``anisotropy = (l1-l3)/l1``
  (NaN unless ``l1 > DBL_EPSILON``); ``surface_variation = l3/S``, ``pca1 = l1/S``, ``pca2 = l2/S`` with
  ``S = l1+l2+l3`` (NaN unless ``S > DBL_EPSILON``); ``omnivariance = (l1 l2 l3)^(1/3)``;
  ``eigenentropy = -(l1 ln l1 + l2 ln l2 + l3 ln l3)`` on the raw (unnormalised) eigenvalues, NaN where an
  eigenvalue is exactly 0 as in CC; ``verticality = 1 - |e3 . z|`` with ``e3`` the eigenvector of ``l3``.
* ``normal_change_rate = l3/S`` (same covariance), NaN unless ``N > 5`` (CC's curvature rule
  ``neighborCount > 5``) and NaN where ``S < FLT_EPSILON`` (CC's ``ZERO_TOLERANCE``).
* ``roughness`` is the distance from the point to the least-squares plane of its neighbours *without* the
  point itself (only the query index is dropped: duplicates at distance 0 stay), NaN unless ``N > 3``. With
  exactly 3 other neighbours CC builds the plane by a cross product and gives NaN when
  ``|AB x AC|^2 < FLT_EPSILON`` (collinear); the same rule is applied here.
* ``volume_density = N / (4/3 pi r^3)`` (CC's "Volume density": the point itself is counted).

Two deliberate departures from CC, both on fully degenerate neighbourhoods (all points coincident, which CC
handles with an arbitrary identity eigenbasis): ``verticality`` is NaN (CC: 0) where ``l1 <= DBL_EPSILON``,
and ``roughness`` is NaN (CC: distance along x) where the other neighbours all coincide.

CloudCompare stores coordinates as float32; this module works in float64 throughout, with every neighbour
offset taken relative to the query point, so results agree with CC to float32 precision except for points
lying within float32 rounding of the sphere boundary. In dense clouds the sums of a cell lying wholly inside a
point's sphere are taken as a whole (kept relative to the cell's centre, then shifted to the point): the same
neighbours, the sums to about 1e-9 of the walk's.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Iterable

import numpy as np

from ..core import limits
from ..core.params import AUTO, REQUIRED, Param
from ..core.errors import EmptyCloudError, InputError, InvalidParameterError
from ..core.lazy import lazy_import, njit, prange
from ..core.progress import bar as progress_bar

numba = lazy_import("numba")
PROGRESS_POINTS = 1_000_000  # compute_features shows a bar over the points from this many

FEATURE_NAMES = (
    "roughness",
    "volume_density",
    "normal_change_rate",
    "planarity",
    "linearity",
    "sphericity",
    "surface_variation",
    "pca1",
    "pca2",
    "anisotropy",
    "omnivariance",
    "eigenentropy",
    "verticality",
    "number_of_neighbors",
)
PAPER_FEATURES = FEATURE_NAMES[:8]

#: Options of the features stage and of :func:`compute_features` (a radius in metres).
FEATURES_PARAMS = (
    Param("radius", float, REQUIRED, "neighbourhood radius of the features", unit="m", low=0, low_open=True),
    Param("features", list, list(PAPER_FEATURES), "feature names (default: the paper's eight)",
          choices=FEATURE_NAMES),
)

SPARSE_RADII = (1.5, 2.0, 3.0, 5.0)  # feature radii for clouds sparser than the paper's ALS


def feature_radius(airborne: bool, spacing: float) -> float:
    """The radius "auto" stands for: 1 m for airborne data, 0.5 m for dense data (the vegetation-layer paper's
    choice for ALS and for MLS / ULS), raised to the first of :data:`SPARSE_RADII` that is at least twice the
    mean point `spacing` (m) where the points are sparser still (a sphere must hold a few points for the
    eigen features)."""
    radius = 1.0 if airborne else 0.5
    if radius < 2.0 * spacing:
        radius = next((r for r in SPARSE_RADII if r >= 2.0 * spacing), SPARSE_RADII[-1])
    return radius


#: The radius of the commands (``forestseg features``, ``forestseg layers``, ``[features]`` of ``forestseg run``),
#: "auto" by default: :func:`feature_radius` of the cloud's survey.
COMMAND_RADIUS = dataclasses.replace(FEATURES_PARAMS[0], default=AUTO, auto=True,
                                     help="neighbourhood radius of the features; auto: 1 m for airborne data, 0.5 m "
                                          "for dense data, larger where the points are more than half of it apart")


#: The type of the feature fields written to point files (``forestseg features``, ``[features]`` of ``forestseg
#: run``). float32 keeps :data:`FEATURE_BITS` mantissa bits (relative error under 2^-13 = 1.2e-4: about 4
#: significant digits, as the layer tables print), whose zero low bits LAZ compresses: LPine1's cloud.laz 89 MB
#: (float64) -> 45 MB (plain float32) -> 28 MB. float64 writes every digit. The layer tables are summed from the
#: float64 values in memory either way.
FEATURE_DTYPE = Param("dtype", str, "float32", "type of the written feature fields: float32 (to about 4 significant "
                      "digits, a third of the file size) or float64 (every digit); the layer tables are computed in "
                      "float64 either way", choices=("float32", "float64"))
FEATURE_BITS = 12  # of float32's 23 mantissa bits


def _float32(values: np.ndarray) -> np.ndarray:
    """float32 rounded to the nearest value with :data:`FEATURE_BITS` mantissa bits (NaN and inf kept)."""
    a = np.asarray(values, dtype=np.float32)
    drop = 23 - FEATURE_BITS
    bits = (a.view(np.uint32) + np.uint32(1 << (drop - 1))) & np.uint32((0xFFFFFFFF << drop) & 0xFFFFFFFF)
    return np.where(np.isfinite(a), bits.view(np.float32), a)


def written_features(values: dict, dtype: str = "float32") -> dict:
    """The feature fields as written: `number_of_neighbors` int32, the others `dtype` (see :data:`FEATURE_DTYPE`).

    >>> written_features({"planarity": np.array([0.123456789, np.nan])})["planarity"].tolist()
    [0.1234588623046875, nan]
    """
    return {name: (np.asarray(v).astype(np.int32) if name == "number_of_neighbors" else
                   _float32(v) if dtype == "float32" else np.asarray(v, dtype=np.float64))
            for name, v in values.items()}


# feature indices inside the kernel
(_ROUGH, _VDENS, _NCR, _PLAN, _LIN, _SPH, _SVAR, _PCA1, _PCA2, _ANI, _OMNI, _ENT, _VERT, _NNB) = range(14)
_EIGEN_FEATURES = frozenset(range(_NCR, _VERT + 1))

_DBL_EPS = float(np.finfo(np.float64).eps)  # CC: std::numeric_limits<double>::epsilon()
_FLT_EPS = float(np.finfo(np.float32).eps)  # CC: ZERO_TOLERANCE = FLT_EPSILON

_BITS = 21  # bits per axis in a cell key
_MAX_CELLS_PER_AXIS = (1 << _BITS) - 6  # leaves room for the neighbour cells, up to 4 away (a quarter of r)
_CELL_MARGIN = 1e-8  # cell size slightly above r so that rounding can never hide a neighbour 2 cells away
_BLOCK_POINTS = 4096  # points per parallel work item
# Cells of a half or a third of the radius (dense_feature_kernel) from these mean neighbour counts up: there
# whole cells' sums cost less than walking their points (benchmarks/features_dense.py)
DENSE_SPLITS = ((250.0, 2), (1500.0, 3))


# ----------------------------------------------------------------------------------------------------------
# 3x3 symmetric eigen solver (cyclic Jacobi, scalars only so that nothing is allocated per point)
# ----------------------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _rotate(app, aqq, apq, arp, arq, v0p, v0q, v1p, v1q, v2p, v2q):
    """One Jacobi rotation zeroing a_pq; r is the third index."""
    theta = (aqq - app) / (2.0 * apq)
    if abs(theta) > 1e150:
        t = 0.5 / theta
    else:
        t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
        if theta < 0.0:
            t = -t
    c = 1.0 / math.sqrt(t * t + 1.0)
    s = t * c
    tau = s / (1.0 + c)
    app2 = app - t * apq
    aqq2 = aqq + t * apq
    arp2 = arp - s * (arq + arp * tau)
    arq2 = arq + s * (arp - arq * tau)
    w0p = v0p - s * (v0q + v0p * tau)
    w0q = v0q + s * (v0p - v0q * tau)
    w1p = v1p - s * (v1q + v1p * tau)
    w1q = v1q + s * (v1p - v1q * tau)
    w2p = v2p - s * (v2q + v2p * tau)
    w2q = v2q + s * (v2p - v2q * tau)
    return app2, aqq2, arp2, arq2, w0p, w0q, w1p, w1q, w2p, w2q


@njit(cache=True)
def _eigh3(a00, a11, a22, a01, a02, a12):
    """Eigen-decomposition of a symmetric 3x3 matrix.

    Returns (l1, l2, l3, e1x, e1y, e1z, e3x, e3y, e3z): the absolute eigenvalues sorted in decreasing
    order (CC's Jacobi(absoluteValues=true) + SortEigenValuesAndVectors), the unit eigenvector of l1 and
    the unit eigenvector of l3.
    """
    # eigenvector matrix V (columns are eigenvectors)
    v00 = 1.0
    v01 = 0.0
    v02 = 0.0
    v10 = 0.0
    v11 = 1.0
    v12 = 0.0
    v20 = 0.0
    v21 = 0.0
    v22 = 1.0
    for _sweep in range(50):
        if a01 == 0.0 and a02 == 0.0 and a12 == 0.0:
            break
        # pair (0, 1), r = 2
        if a01 != 0.0:
            if abs(a01) <= 1e-18 * (abs(a00) + abs(a11)):
                a01 = 0.0
            else:
                a00, a11, a02, a12, v00, v01, v10, v11, v20, v21 = _rotate(
                    a00, a11, a01, a02, a12, v00, v01, v10, v11, v20, v21)
                a01 = 0.0
        # pair (0, 2), r = 1
        if a02 != 0.0:
            if abs(a02) <= 1e-18 * (abs(a00) + abs(a22)):
                a02 = 0.0
            else:
                a00, a22, a01, a12, v00, v02, v10, v12, v20, v22 = _rotate(
                    a00, a22, a02, a01, a12, v00, v02, v10, v12, v20, v22)
                a02 = 0.0
        # pair (1, 2), r = 0
        if a12 != 0.0:
            if abs(a12) <= 1e-18 * (abs(a11) + abs(a22)):
                a12 = 0.0
            else:
                a11, a22, a01, a02, v01, v02, v11, v12, v21, v22 = _rotate(
                    a11, a22, a12, a01, a02, v01, v02, v11, v12, v21, v22)
                a12 = 0.0
    w0 = abs(a00)
    w1 = abs(a11)
    w2 = abs(a22)
    # index of the largest and of the smallest (CC: selection sort, first max wins; min is what remains)
    imax = 0
    if w1 > w0:
        imax = 1
    if w2 > (w0 if imax == 0 else w1):
        imax = 2
    if imax == 0:
        jmax = 1 if w2 <= w1 else 2
    elif imax == 1:
        jmax = 0 if w2 <= w0 else 2
    else:
        jmax = 0 if w1 <= w0 else 1
    imin = 3 - imax - jmax
    ws = (w0, w1, w2)
    l1 = ws[imax]
    l2 = ws[jmax]
    l3 = ws[imin]
    if imax == 0:
        e1x, e1y, e1z = v00, v10, v20
    elif imax == 1:
        e1x, e1y, e1z = v01, v11, v21
    else:
        e1x, e1y, e1z = v02, v12, v22
    if imin == 0:
        e3x, e3y, e3z = v00, v10, v20
    elif imin == 1:
        e3x, e3y, e3z = v01, v11, v21
    else:
        e3x, e3y, e3z = v02, v12, v22
    return l1, l2, l3, e1x, e1y, e1z, e3x, e3y, e3z


# ----------------------------------------------------------------------------------------------------------
# the kernel
# ----------------------------------------------------------------------------------------------------------
@njit(cache=True)
def _point_features(sums, slot, out, dst, vdens_coef, need_eig):
    """Write the requested features of one point from its count and sums (relative to the point: _walk's)."""
    n, sx, sy, sz, sxx, syy, szz, sxy, sxz, syz = sums
    nan = np.nan
    if slot[_VDENS] >= 0:
        out[slot[_VDENS], dst] = n / vdens_coef

    if need_eig:
        if n > 3:
            inv = 1.0 / n
            mx = sx * inv
            my = sy * inv
            mz = sz * inv
            l1, l2, l3, _a, _b, _c, e3x, e3y, e3z = _eigh3(
                sxx * inv - mx * mx, syy * inv - my * my, szz * inv - mz * mz,
                sxy * inv - mx * my, sxz * inv - mx * mz, syz * inv - my * mz)
            ssum = l1 + l2 + l3
            ok1 = l1 > _DBL_EPS
            oks = ssum > _DBL_EPS
            if slot[_NCR] >= 0:
                out[slot[_NCR], dst] = l3 / ssum if (n > 5 and ssum >= _FLT_EPS) else nan
            if slot[_PLAN] >= 0:
                out[slot[_PLAN], dst] = (l2 - l3) / l1 if ok1 else nan
            if slot[_LIN] >= 0:
                out[slot[_LIN], dst] = (l1 - l2) / l1 if ok1 else nan
            if slot[_SPH] >= 0:
                out[slot[_SPH], dst] = l3 / l1 if ok1 else nan
            if slot[_ANI] >= 0:
                out[slot[_ANI], dst] = (l1 - l3) / l1 if ok1 else nan
            if slot[_SVAR] >= 0:
                out[slot[_SVAR], dst] = l3 / ssum if oks else nan
            if slot[_PCA1] >= 0:
                out[slot[_PCA1], dst] = l1 / ssum if oks else nan
            if slot[_PCA2] >= 0:
                out[slot[_PCA2], dst] = l2 / ssum if oks else nan
            if slot[_OMNI] >= 0:
                out[slot[_OMNI], dst] = (l1 * l2 * l3) ** (1.0 / 3.0)
            if slot[_ENT] >= 0:
                if l1 > 0.0 and l2 > 0.0 and l3 > 0.0:
                    out[slot[_ENT], dst] = -(l1 * math.log(l1) + l2 * math.log(l2) + l3 * math.log(l3))
                else:
                    out[slot[_ENT], dst] = nan  # CC: 0 * log(0) = NaN
            if slot[_VERT] >= 0:
                out[slot[_VERT], dst] = 1.0 - abs(e3z) if ok1 else nan
        else:
            for f in range(_NCR, _VERT + 1):
                if slot[f] >= 0:
                    out[slot[f], dst] = nan

    if slot[_ROUGH] >= 0:
        value = nan
        m = n - 1  # the query point (offset 0) leaves the sums unchanged, only the count drops
        if m >= 3:
            inv = 1.0 / m
            gx = sx * inv
            gy = sy * inv
            gz = sz * inv
            c00 = sxx * inv - gx * gx
            c11 = syy * inv - gy * gy
            c22 = szz * inv - gz * gz
            c01 = sxy * inv - gx * gy
            c02 = sxz * inv - gx * gz
            c12 = syz * inv - gy * gz
            l1, l2, l3, _a, _b, _c, e3x, e3y, e3z = _eigh3(c00, c11, c22, c01, c02, c12)
            valid = l1 > _DBL_EPS
            if m == 3:
                # CC: plane through the 3 points by cross product, rejected when |AB x AC|^2 < FLT_EPSILON.
                # For 3 points |AB x AC|^2 = 27 * e2(C), e2 = sum of the principal 2x2 minors of the covariance.
                e2 = (c00 * c11 - c01 * c01) + (c00 * c22 - c02 * c02) + (c11 * c22 - c12 * c12)
                valid = 27.0 * e2 >= _FLT_EPS
            if valid:
                value = abs(gx * e3x + gy * e3y + gz * e3z)
        out[slot[_ROUGH], dst] = value


NO_SUMS = (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # a point's count and sums before any neighbour


@njit(cache=True)
def _column_ranges(ukeys, ix, iy, iz, reach, lo_r, hi_r):
    """Into lo_r, hi_r: the ranges of `ukeys` holding the cells (ix + dx, iy + dy, iz - reach .. iz + reach) for
    |dx|, |dy| <= reach (consecutive in key order: one range per column); returns how many there are."""
    shift_x = np.int64(2 * _BITS)
    shift_y = np.int64(_BITS)
    izlo = iz - reach if iz >= reach else 0
    nr = 0
    for dx in range(-reach, reach + 1):
        jx = ix + dx
        if jx < 0:
            continue
        for dy in range(-reach, reach + 1):
            jy = iy + dy
            if jy < 0:
                continue
            base = (jx << shift_x) | (jy << shift_y)
            a = np.searchsorted(ukeys, base | izlo)
            e = np.searchsorted(ukeys, base | (iz + reach), side="right")
            if e > a:
                lo_r[nr] = a
                hi_r[nr] = e
                nr += 1
    return nr


@njit(cache=True)
def _walk(sxyz, first, last, px, py, pz, r2, sums):
    """`sums` (count, sums of the offsets from (px, py, pz) and of their products) with the points first..last
    lying within the radius (squared: r2)."""
    n, sx, sy, sz, sxx, syy, szz, sxy, sxz, syz = sums
    for j in range(first, last):
        dx = sxyz[j, 0] - px
        dy = sxyz[j, 1] - py
        dz = sxyz[j, 2] - pz
        if dx * dx + dy * dy + dz * dz <= r2:
            n += 1
            sx += dx
            sy += dy
            sz += dz
            sxx += dx * dx
            syy += dy * dy
            szz += dz * dz
            sxy += dx * dy
            sxz += dx * dz
            syz += dy * dz
    return n, sx, sy, sz, sxx, syy, szz, sxy, sxz, syz


@njit(parallel=True, cache=True, fastmath=False)
def feature_kernel(sxyz, order, ukeys, cell_start, cell_ix, cell_iy, cell_iz, block_start, r2, slot, out, counts,
            vdens_coef, need_eig):
    nblocks = len(block_start) - 1
    for b in prange(nblocks):
        lo_r = np.empty(9, dtype=np.int64)
        hi_r = np.empty(9, dtype=np.int64)
        for c in range(block_start[b], block_start[b + 1]):
            nr = _column_ranges(ukeys, cell_ix[c], cell_iy[c], cell_iz[c], 1, lo_r, hi_r)
            for i in range(cell_start[c], cell_start[c + 1]):
                px = sxyz[i, 0]
                py = sxyz[i, 1]
                pz = sxyz[i, 2]
                sums = NO_SUMS
                for k in range(nr):  # every point of the column's 3 cells
                    sums = _walk(sxyz, cell_start[lo_r[k]], cell_start[hi_r[k]], px, py, pz, r2, sums)
                dst = order[i]
                counts[dst] = sums[0]
                _point_features(sums, slot, out, dst, vdens_coef, need_eig)


@njit(parallel=True, cache=True)
def _cell_moments(sxyz, cell_start, cell_ix, cell_iy, cell_iz, lo, cell):
    """Per cell: its points' sums of (x - c), (y - c), ... and of the products, c the cell's centre."""
    ncell = len(cell_start) - 1
    mom = np.zeros((ncell, 9))
    for c in prange(ncell):
        ox = lo[0] + (cell_ix[c] + 0.5) * cell
        oy = lo[1] + (cell_iy[c] + 0.5) * cell
        oz = lo[2] + (cell_iz[c] + 0.5) * cell
        for i in range(cell_start[c], cell_start[c + 1]):
            dx = sxyz[i, 0] - ox
            dy = sxyz[i, 1] - oy
            dz = sxyz[i, 2] - oz
            mom[c, 0] += dx
            mom[c, 1] += dy
            mom[c, 2] += dz
            mom[c, 3] += dx * dx
            mom[c, 4] += dy * dy
            mom[c, 5] += dz * dz
            mom[c, 6] += dx * dy
            mom[c, 7] += dx * dz
            mom[c, 8] += dy * dz
    return mom


@njit(parallel=True, cache=True, fastmath=False)
def dense_feature_kernel(sxyz, order, ukeys, cell_start, cell_ix, cell_iy, cell_iz, block_start, lo, cell, reach,
                         r2, inside2, outside2, mom, slot, out, counts, vdens_coef, need_eig):
    """feature_kernel on cells of a fraction of the radius: a cell whose box lies wholly within the radius of
    the point adds its sums (shifted from its centre to the point), one wholly beyond it is skipped, and only
    the cells the sphere's surface crosses are walked point by point."""
    nblocks = len(block_start) - 1
    side = 2 * reach + 1
    for b in prange(nblocks):
        lo_r = np.empty(side * side, dtype=np.int64)
        hi_r = np.empty(side * side, dtype=np.int64)
        for c in range(block_start[b], block_start[b + 1]):
            nr = _column_ranges(ukeys, cell_ix[c], cell_iy[c], cell_iz[c], reach, lo_r, hi_r)
            for i in range(cell_start[c], cell_start[c + 1]):
                px = sxyz[i, 0]
                py = sxyz[i, 1]
                pz = sxyz[i, 2]
                n, sx, sy, sz, sxx, syy, szz, sxy, sxz, syz = NO_SUMS
                for k in range(nr):
                    # the column's nearest and farthest horizontal distances from the point, once for its cells
                    x0 = lo[0] + cell_ix[lo_r[k]] * cell - px
                    y0 = lo[1] + cell_iy[lo_r[k]] * cell - py
                    x1 = x0 + cell
                    y1 = y0 + cell
                    nx = x0 if x0 > 0.0 else (-x1 if x1 < 0.0 else 0.0)
                    ny = y0 if y0 > 0.0 else (-y1 if y1 < 0.0 else 0.0)
                    near2 = nx * nx + ny * ny
                    if near2 > outside2:
                        continue
                    fx = max(-x0, x1)
                    fy = max(-y0, y1)
                    far2 = fx * fx + fy * fy
                    ox = x0 + 0.5 * cell
                    oy = y0 + 0.5 * cell
                    for q in range(lo_r[k], hi_r[k]):
                        z0 = lo[2] + cell_iz[q] * cell - pz
                        z1 = z0 + cell
                        nz = z0 if z0 > 0.0 else (-z1 if z1 < 0.0 else 0.0)
                        if near2 + nz * nz > outside2:
                            continue
                        fz = max(-z0, z1)
                        if far2 + fz * fz > inside2:  # the sphere's surface crosses the cell
                            n, sx, sy, sz, sxx, syy, szz, sxy, sxz, syz = _walk(
                                sxyz, cell_start[q], cell_start[q + 1], px, py, pz, r2,
                                (n, sx, sy, sz, sxx, syy, szz, sxy, sxz, syz))
                            continue
                        m = cell_start[q + 1] - cell_start[q]
                        oz = z0 + 0.5 * cell
                        mx = mom[q, 0]
                        my = mom[q, 1]
                        mz = mom[q, 2]
                        n += m
                        sx += mx + m * ox
                        sy += my + m * oy
                        sz += mz + m * oz
                        sxx += mom[q, 3] + 2.0 * ox * mx + m * ox * ox
                        syy += mom[q, 4] + 2.0 * oy * my + m * oy * oy
                        szz += mom[q, 5] + 2.0 * oz * mz + m * oz * oz
                        sxy += mom[q, 6] + ox * my + oy * mx + m * ox * oy
                        sxz += mom[q, 7] + ox * mz + oz * mx + m * ox * oz
                        syz += mom[q, 8] + oy * mz + oz * my + m * oy * oz
                dst = order[i]
                counts[dst] = n
                _point_features((n, sx, sy, sz, sxx, syy, szz, sxy, sxz, syz), slot, out, dst, vdens_coef, need_eig)


# ----------------------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------------------
def feature_names(features) -> tuple[str, ...]:
    """The feature names asked for (a name or a list of names; None: :data:`PAPER_FEATURES`), each once,
    checked against :data:`FEATURE_NAMES`."""
    if features is None:
        return PAPER_FEATURES
    if isinstance(features, str):
        features = (features,)
    elif not isinstance(features, Iterable):
        raise InvalidParameterError(f"features must be a feature name or a list of names, got {features!r}")
    names = []
    for name in features:
        if not isinstance(name, str) or name not in FEATURE_NAMES:
            raise InvalidParameterError(
                f"unknown feature {name!r}; valid names: {', '.join(FEATURE_NAMES)}"
            )
        if name not in names:
            names.append(name)
    if not names:
        raise InvalidParameterError(f"no feature requested; valid names: {', '.join(FEATURE_NAMES)}")
    return tuple(names)


def kernel_threads() -> int:
    """The threads compute_features runs on with ``n_jobs=None``: every thread numba has."""
    return _check_n_jobs(None)


def _check_n_jobs(n_jobs) -> int:
    max_threads = numba.config.NUMBA_NUM_THREADS
    if n_jobs is None or n_jobs == -1:
        return max_threads
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, (numbers.Integral, np.integer)) or n_jobs < 1:
        raise InvalidParameterError(f"n_jobs must be None, -1 or a positive integer, got {n_jobs!r}")
    return min(int(n_jobs), max_threads)


def _check_xyz(xyz) -> np.ndarray:
    if hasattr(xyz, "xyz") and not isinstance(xyz, np.ndarray):  # a PointCloud
        xyz = xyz.xyz
    try:
        xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"coordinates must be an (n, 3) array of numbers: {exc}") from None
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"coordinates must have shape (n, 3), got {xyz.shape}")
    if len(xyz) == 0:
        raise EmptyCloudError("the cloud has no points")
    if not np.isfinite(xyz).all():
        bad = int((~np.isfinite(xyz).all(axis=1)).sum())
        raise InputError(f"{bad} point(s) have NaN or infinite coordinates")
    return xyz


@njit(parallel=True, cache=True)
def _cell_keys(xyz, lo, inv_cell, max_index):
    n = xyz.shape[0]
    keys = np.empty(n, dtype=np.int64)
    for i in prange(n):
        key = np.int64(0)
        for a in range(3):
            c = np.int64(math.floor((xyz[i, a] - lo[a]) * inv_cell))
            if c < 0:
                c = 0
            elif c > max_index:
                c = max_index
            key = (key << _BITS) | c
        keys[i] = key
    return keys


@njit(parallel=True, cache=True)
def _gather_rows(xyz, order):
    out = np.empty((len(order), 3), dtype=np.float64)
    for i in prange(len(order)):
        j = order[i]
        out[i, 0] = xyz[j, 0]
        out[i, 1] = xyz[j, 1]
        out[i, 2] = xyz[j, 2]
    return out


def _build_grid(xyz: np.ndarray, radius: float, split: int = 1):
    """Sort the points into cells of size >= radius / split; return everything the kernels need."""
    lo = xyz.min(axis=0)
    extent = float((xyz.max(axis=0) - lo).max())
    cell = max(radius / split * (1.0 + _CELL_MARGIN), extent / _MAX_CELLS_PER_AXIS * (1.0 + _CELL_MARGIN))
    keys = _cell_keys(xyz, lo, 1.0 / cell, _MAX_CELLS_PER_AXIS - 1)
    order = np.argsort(keys, kind="stable")  # stable: the result does not depend on the sort implementation
    skeys = keys[order]
    del keys
    sxyz = _gather_rows(xyz, order)
    first = np.flatnonzero(np.concatenate(([True], skeys[1:] != skeys[:-1])))
    ukeys = skeys[first]
    del skeys
    cell_start = np.append(first, len(xyz)).astype(np.int64)
    mask = (1 << _BITS) - 1
    cell_ix = ukeys >> (2 * _BITS)
    cell_iy = (ukeys >> _BITS) & mask
    cell_iz = ukeys & mask
    # work items: runs of whole cells holding about _BLOCK_POINTS points each
    targets = np.arange(_BLOCK_POINTS, len(xyz), _BLOCK_POINTS)
    cuts = np.searchsorted(cell_start[1:], targets, side="left") + 1
    block_start = np.unique(np.concatenate(([0], cuts, [len(ukeys)]))).astype(np.int64)
    return (sxyz, order.astype(np.int64, copy=False), ukeys, cell_start, cell_ix, cell_iy, cell_iz, block_start,
            lo, cell)


# Work refused up front: more neighbour pairs than this (all points' neighbourhoods together) is hours of
# compute, almost always a radius in the wrong unit.
MAX_NEIGHBOR_PAIRS = limits.MAX_NEIGHBOR_PAIRS


def mean_neighbors(xyz, radius: float, sample: int = 256, seed: int = 0) -> float:
    """Estimated mean number of points within `radius` of a point (itself included), from `sample` seeded
    query points against a subsample of at most 200 000 points: cheap, for refusing runaway radii."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    if n == 0:
        return 0.0
    rng = np.random.default_rng(seed)
    base = xyz if n <= 200_000 else xyz[rng.choice(n, 200_000, replace=False)]
    queries = xyz[rng.choice(n, min(sample, n), replace=False)]
    counts = cKDTree(base).query_ball_point(queries, float(radius), return_length=True)
    return float(np.mean(counts)) * n / len(base)


def check_neighbor_work(xyz, radius: float, what: str) -> float:
    """Refuse a radius whose neighbourhoods hold more than MAX_NEIGHBOR_PAIRS pairs; returns the mean."""
    mean = mean_neighbors(xyz, radius)
    pairs = mean * len(xyz)
    if pairs > MAX_NEIGHBOR_PAIRS:
        raise InvalidParameterError(
            f"{what}: radius {radius:g} gives about {mean:.3g} neighbours per point, {pairs:.3g} pairs over "
            f"{len(xyz)} points (limit {MAX_NEIGHBOR_PAIRS:.0e}); use a smaller radius or thin the cloud first")
    return mean


def compute_features(xyz, radius, features=None, n_jobs=None, *, strict: bool = True) -> dict[str, np.ndarray]:
    """Geometric features of every point in a sphere of radius ``radius``, as CloudCompare defines them.

    Parameters
    ----------
    xyz : (n, 3) array_like of float, or a PointCloud
        Coordinates (any float dtype; computed in float64).
    radius : float
        Neighbourhood radius, in the units of ``xyz``; neighbours are the points at distance ``<= radius``,
        the point itself included.
    features : str or sequence of str, optional
        Names from ``FEATURE_NAMES``; default ``PAPER_FEATURES``.
    n_jobs : int, optional
        Threads to use (``None`` or ``-1``: all numba threads).
    strict : bool, default=True
        Raise when no point has 3 neighbours (a radius too small for the cloud, almost surely a mistake).
        False returns the values anyway (all undefined, NaN): a small region of a tiled run may be that sparse.

    Returns
    -------
    dict
        ``name -> (n,) array`` in the input point order and in the requested order: float64 arrays, with NaN
        where a feature is undefined; ``number_of_neighbors`` is int64.

    Raises
    ------
    InvalidParameterError
        Bad radius, feature name or ``n_jobs``, or (with ``strict``) a radius so small that no point has 3
        neighbours (itself included).
    InputError, EmptyCloudError
        Coordinates of the wrong shape, non-finite, or no point at all.
    """
    names = feature_names(features)
    r = FEATURES_PARAMS[0].check(radius, "compute_features")
    threads = _check_n_jobs(n_jobs)
    xyz = _check_xyz(xyz)
    n = len(xyz)
    previous = numba.get_num_threads()
    # every parallel step on `n_jobs` threads, the grid's too: a tiled worker's small tiles paid ~60 ms each
    # for parallel regions on threads it had not asked for
    numba.set_num_threads(threads)
    try:
        return _features(xyz, r, names, threads, n, strict)
    finally:
        numba.set_num_threads(previous)


def _features(xyz, r, names, threads, n, strict):
    mean = check_neighbor_work(xyz, r, "features")

    wanted = [FEATURE_NAMES.index(name) for name in names]
    slot = np.full(len(FEATURE_NAMES), -1, dtype=np.int64)
    float_ids = [f for f in wanted if f != _NNB]
    for row, f in enumerate(float_ids):
        slot[f] = row
    need_eig = any(f in _EIGEN_FEATURES for f in float_ids)

    split = max((k for least, k in DENSE_SPLITS if mean >= least), default=1)
    sxyz, order, ukeys, cell_start, cell_ix, cell_iy, cell_iz, block_start, lo, cell = _build_grid(xyz, r, split)
    if split > 1:
        mom = _cell_moments(sxyz, cell_start, cell_ix, cell_iy, cell_iz, lo, cell)
        reach = int(math.ceil(r / cell))
        slack = 1e-7 * r + 1e-6  # box corners and cells rounded: such cells are walked point by point
        inside2, outside2 = max(r - slack, 0.0) ** 2, (r + slack) ** 2
    out = np.empty((len(float_ids), n), dtype=np.float64)
    counts = np.empty(n, dtype=np.int64)
    vdens_coef = 4.0 / 3.0 * math.pi * r ** 3

    # groups of blocks, one compiled call each: Ctrl-C / SIGTERM (handled between calls) stop a long run
    nblocks = len(block_start) - 1
    step = max(threads * 8, -(-nblocks // 64))
    # a bar over the points for the long calls only (a run's millions of points; not the many small calls)
    shown = progress_bar(total=n, desc="features", unit="point") if n >= PROGRESS_POINTS else None
    with numba.parallel_chunksize(1):
        for first in range(0, nblocks, step):
            blocks = block_start[first:first + step + 1]
            if split > 1:
                dense_feature_kernel(sxyz, order, ukeys, cell_start, cell_ix, cell_iy, cell_iz, blocks, lo, cell,
                                     reach, r * r, inside2, outside2, mom, slot, out, counts, vdens_coef, need_eig)
            else:
                feature_kernel(sxyz, order, ukeys, cell_start, cell_ix, cell_iy, cell_iz, blocks, r * r, slot, out,
                               counts, vdens_coef, need_eig)
            if shown is not None:
                last = block_start[min(first + step, nblocks)]
                shown.update(int(cell_start[last] - cell_start[block_start[first]]))
    if shown is not None:
        shown.close()

    if strict and counts.max() < 3:
        raise InvalidParameterError(
            f"radius {r:g} is too small for this cloud: no point has 3 neighbours (itself included) within it"
        )
    result = {}
    for name, f in zip(names, wanted):
        result[name] = counts if f == _NNB else out[slot[f]]
    return result
