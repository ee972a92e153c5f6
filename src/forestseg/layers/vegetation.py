"""Vegetation layers from slice-averaged geometric features (Goebel, Schmidt & Iwaszczuk, "Segmentation of
forest vegetation layers based on geometric features extracted from 3D point clouds").

The method of the paper, made reproducible:

1. **Height** of every point: above a ground model (``height_ref="ground"``, the default: the cloud's
   ``HeightAboveGround`` field, else a TIN over its ground points, class 2, else CSF ground filtering
   first) or above the lowest point of the cloud (``height_ref="lowest"``, the paper's choice; the lowest
   point that is not noise, classes 7 / 18).
2. **Features** (default the paper's eight, :data:`forestseg.features.geometric.PAPER_FEATURES`) in a sphere of radius
   ``radius``, computed on the *vegetation points*: every point that is neither ground (class 2) nor noise
   (classes 7, 18). The paper excludes "points with fewer than two neighbours"; ``number_of_neighbors``
   counts the point itself, so a point is used only when ``number_of_neighbors >= 3`` (at least two
   *other* points within the radius). Such points are the *valid* points; all means are over them, and
   NaN feature values (undefined eigen features) are ignored (``np.nanmean`` semantics).
3. **Horizontal slices** ``k`` cover heights ``[k w, (k + 1) w)``; **vertical slices** along X and along Y
   cover ``[min + k w, min + (k + 1) w)`` from the cloud's minimum coordinate. Slices with fewer than
   ``min_points`` points are dropped (for vertical slices the count is of all non-noise points, ground
   included, because a meadow slice is mostly ground; the means are still over valid vegetation points).
4. **Layers** (fixed thresholds ``heights = (h1, h2)``, the paper's 0.5 m and 2 m after Krieg 2020):
   low ``h <= h1``, medium ``h1 < h < h2``, high ``h >= h2``.
5. **Density classes** of the vertical slices (the paper's meadow / medium-dense / dense vegetation): the
   slice's *vegetation fraction* ``f`` = share of its non-noise points (ground included) that are
   vegetation above ``h1`` (medium or high layer). ``f < 1/3``: meadow (none to minor vegetation, mostly
   ground and grass); ``1/3 <= f < 2/3``: medium-dense (shrubs, scattered trees); ``f >= 2/3``: dense.
   The thresholds are :data:`DENSITY_THRESHOLDS`. Each non-noise point gets the class of the X-slice and of
   the Y-slice through it, the lower of the two (a point is "dense" only when both slices are dense;
   a dropped slice does not vote); 0 where neither slice is kept.
6. **Detected layer borders**: the per-slice feature means (horizontal slices, in height order) are
   standardised per feature and split into three segments minimising the within-segment sum of squares
   (an exact search over all pairs of slice boundaries, i.e. the optimal 2-change-point segmentation);
   the two borders are the lower edges of the first slices of the 2nd and 3rd segments.

Every table is summed from additive per-group accumulators (:class:`LayerStats`: per slice / layer / density
class the point counts and, per feature, the sum and the number of its finite values; for vertical slices also
the non-noise and the above-``h1`` vegetation counts), so that the points can be fed in any split: the
untiled :func:`vegetation_layers` feeds the whole cloud at once, :func:`forestseg.engine.tiling.tiled_layers` feeds
the per-input outputs of a tiled run chunk by chunk, and both give the same tables (means to rounding).
"""
from __future__ import annotations

import io as _io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import limits
from ..core.cloud import PointCloud
from ..core.fields import settle_inputs, stash_inputs
from ..core.errors import EmptyCloudError, InvalidParameterError
from ..core.params import AUTO, Param, check_values
from ..features.geometric import COMMAND_RADIUS, compute_features, feature_names, feature_radius
from ..io.settings import write_config
from ..io import atomic_path, table_csv, write
from ..io.tables import rounded
from ..preprocessing import NOISE_CLASSES, ensure_height, flagged_survey, lowest_z, point_classes, vegetation_mask

LAYER_NAMES = ("low", "medium", "high")  # codes 1, 2, 3 in the per-point field ``layer``
DENSITY_NAMES = ("meadow", "medium-dense", "dense")  # codes 1, 2, 3 in ``density_class``
DENSITY_THRESHOLDS = (1.0 / 3.0, 2.0 / 3.0)  # vegetation fraction limits meadow|medium-dense|dense
ASPRS_VEGETATION = (3, 4, 5)  # low, medium, high vegetation
MIN_NEIGHBORS = 3  # number_of_neighbors (the point itself included) needed to be used: >= 2 other points
MAX_SLICES = limits.MAX_SLICES

#: Options of the layers stage (``forestseg layers``, ``[layers]`` of ``forestseg run``); the feature radius
#: and names are :data:`forestseg.features.geometric.COMMAND_RADIUS` and ``FEATURES_PARAMS``.
LAYERS_PARAMS = (
    Param("width", float, 0.5, "slice width, horizontal and vertical", unit="m", low=0, low_open=True),
    Param("min_points", int, AUTO, "slices with fewer points are dropped (the paper's 1000); auto: 10 % of an "
          "average height slice's vegetation points, within 10-1000", low=1, auto=True),
    Param("heights", list, [0.5, 2.0], "low|medium and medium|high layer borders", unit="m", item=float,
          length=2, increasing=True),
    Param("height_ref", str, "ground", "ground: height above ground; lowest: above the lowest point (the paper)",
          choices=("ground", "lowest")),
)


def slice_min_points(n_vegetation: int, h_min: float, h_max: float, width: float) -> int:
    """The min_points "auto" stands for: 10 % of the vegetation points of an average height slice (the
    vegetation's `h_min`..`h_max` in slices of `width`), within [10, 1000]. The paper's 1000 suits its dense
    scans; a sparse or small cloud would keep no slice."""
    slices = max(1.0, (h_max - h_min) / width) if n_vegetation else 1.0
    return int(np.clip(round(0.1 * n_vegetation / slices), 10, 1000))


#: the columns of the written tables that are lengths (m: to the centimetre, :func:`forestseg.io.tables.rounded`);
#: the features, roughness (m) included, are measures: 4 decimals (a mean roughness of 0.0099 m is no 0.01)
TABLE_LENGTHS = ("z_min", "z_max", "h_min", "h_max", "start", "end")
OUTPUT_FILES = ("height_slices.csv", "vertical_slices.csv", "layers.csv", "layers.laz", "profile.png",
                "profile.svg", "summary.md", "layers.config.toml")


@dataclass
class LayersResult:
    """Everything :func:`vegetation_layers` computes.

    Tables are dicts of column name -> numpy array (one entry per row), in the column order of the CSVs.
    """

    height_slices: dict[str, np.ndarray]
    vertical_slices: dict[str, np.ndarray]
    layers: dict[str, np.ndarray]
    density: dict[str, np.ndarray]
    borders_fixed: tuple[float, float]
    borders_detected: tuple[float, ...]
    cloud: PointCloud | None  # None from the tiled run (forestseg.engine.tiling.tiled_layers)
    features: tuple[str, ...]
    params: dict = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------- checks
def check_params(radius, width, min_points, heights, height_ref):
    """(radius, width, min_points, heights as a tuple) checked against COMMAND_RADIUS and LAYERS_PARAMS ("auto"
    stays "auto")."""
    radius = COMMAND_RADIUS.check(radius, "layers")
    v = check_values("layers", LAYERS_PARAMS, dict(width=width, min_points=min_points,
                                                   heights=list(heights) if isinstance(heights, tuple) else heights,
                                                   height_ref=height_ref))
    return radius, v["width"], v["min_points"], tuple(v["heights"])


# ----------------------------------------------------------------------------------------------- helpers
log = logging.getLogger(__name__)


def _log(quiet: bool, message: str) -> None:
    if not quiet:
        log.info("layers: %s", message)


#: The per-point fields the layers add, beside the height and the features.
LAYER_FIELDS = ("layer", "density_class", "forestseg_class")


def _heights(cloud: PointCloud, height_ref: str, quiet: bool):
    """(cloud, height, name of the height field, working classes, whether they hold the noise of the run's
    outlier filter); the cloud may have gained ``HeightAboveGround``, its Classification is left as it is."""
    if height_ref == "lowest":
        cls = point_classes(cloud)
        return cloud, cloud.xyz[:, 2] - lowest_z(cloud.xyz[:, 2], cls), "HeightAboveLowest", cls, False
    prepared = "HeightAboveGround" not in cloud.attrs  # else the file's heights and classes are taken as they are
    cloud, cls, source = ensure_height(cloud)
    _log(quiet, f"height above ground from: {source}")
    return cloud, np.asarray(cloud.attrs["HeightAboveGround"], dtype=np.float64), "HeightAboveGround", cls, prepared


def _counted(cls, height) -> np.ndarray:
    """The points the density of a vertical slice counts: every point but noise, with a finite height."""
    return ~np.isin(cls, NOISE_CLASSES) & np.isfinite(np.asarray(height, dtype=np.float64))


def detect_borders(values: np.ndarray, edges: np.ndarray, n_borders: int = 2) -> tuple[float, ...]:
    """Change points of a multivariate profile: the optimal split into ``n_borders + 1`` segments.

    Parameters
    ----------
    values : (m, f) array
        One row per slice (in height order), one column per feature; NaN allowed.
    edges : (m,) array
        Lower edge (height) of every slice; a border is the lower edge of a segment's first slice.
    n_borders : {1, 2}

    Each column is standardised (NaN-aware z-score; constant or all-NaN columns are dropped, remaining NaN
    set to the column mean, 0); the segmentation minimises the total within-segment sum of squares, by
    exhaustive search over all boundary positions. Fewer than ``n_borders + 1`` slices: no border (empty).
    """
    values = np.asarray(values, dtype=np.float64)
    m = len(values)
    if n_borders not in (1, 2):
        raise InvalidParameterError(f"n_borders must be 1 or 2, got {n_borders!r}")
    if m < n_borders + 1:
        return ()
    values = np.where(np.isfinite(values), values, np.nan)
    finite = np.isfinite(values)
    count = finite.sum(axis=0)
    filled = np.where(finite, values, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = filled.sum(axis=0) / count
        std = np.sqrt(np.where(finite, (values - mean) ** 2, 0.0).sum(axis=0) / count)
    keep = np.isfinite(std) & (std > 0)
    z = (values[:, keep] - mean[keep]) / std[keep]
    z = np.where(np.isfinite(z), z, 0.0)
    # cost(a, b) = SSE of rows a..b-1 = S2[b]-S2[a] - |S1[b]-S1[a]|^2 / (b-a)
    s1 = np.vstack([np.zeros((1, z.shape[1])), np.cumsum(z, axis=0)])
    s2 = np.concatenate([[0.0], np.cumsum((z * z).sum(axis=1))])

    def cost(a, b):  # arrays of start (inclusive) and end (exclusive) row indices
        d = s1[b] - s1[a]
        return s2[b] - s2[a] - (d * d).sum(axis=-1) / (b - a)

    if n_borders == 1:
        i = np.arange(1, m)
        total = cost(np.zeros_like(i), i) + cost(i, np.full_like(i, m))
        best = int(i[np.argmin(total)])
        return (float(edges[best]),)
    i, j = np.meshgrid(np.arange(1, m), np.arange(1, m), indexing="ij")
    ok = i < j
    i, j = i[ok], j[ok]
    total = cost(np.zeros_like(i), i) + cost(i, j) + cost(j, np.full_like(j, m))
    best = int(np.argmin(total))  # first minimum: ties go to the lowest borders
    return float(edges[i[best]]), float(edges[j[best]])


# ----------------------------------------------------------------------------------------------- accumulators
class _GroupSums:
    """Additive per-group sums over integer group numbers (slice numbers), growing as groups appear.

    Columns: ``n`` (points), per feature ``sum:<f>`` (sum of the finite values) and ``fin:<f>`` (number of
    finite values), plus any extra count / sum columns and min / max columns. Adding the same points in any
    split (chunks, tiles) gives the same counts and sums up to floating-point summation order.
    """

    def __init__(self, what: str, width: float, fixed: int | None = None):
        self.what, self.width = what, width
        self.k0 = 0 if fixed is not None else None  # group number of row 0
        self.cols: dict[str, np.ndarray] = {}
        self.size = fixed or 0
        self.fixed = fixed is not None

    def _column(self, name: str, kind: str) -> np.ndarray:
        if name not in self.cols:
            fill = {"count": 0, "sum": 0.0, "min": np.inf, "max": -np.inf}[kind]
            self.cols[name] = np.full(self.size, fill, dtype=np.int64 if kind == "count" else np.float64)
        return self.cols[name]

    def ensure(self, k: np.ndarray) -> np.ndarray:
        """Make room for group numbers `k`; returns the row of every value."""
        if len(k) == 0 or self.fixed:
            return np.asarray(k, dtype=np.int64) - (self.k0 or 0)
        lo, hi = int(k.min()), int(k.max())
        if self.k0 is not None:
            lo, hi = min(lo, self.k0), max(hi, self.k0 + self.size - 1)
        if hi - lo + 1 > MAX_SLICES:
            raise InvalidParameterError(f"width {self.width:g} gives {hi - lo + 1} {self.what} slices; "
                                        f"use a larger width")
        if self.k0 is None:
            self.k0, self.size = lo, hi - lo + 1
        elif lo < self.k0 or hi - lo + 1 > self.size:
            before, size = self.k0 - lo, hi - lo + 1
            for name, c in self.cols.items():
                fill = np.inf if name.startswith("min:") else -np.inf if name.startswith("max:") else 0
                new = np.full(size, fill, dtype=c.dtype)
                new[before:before + len(c)] = c
                self.cols[name] = new
            self.k0, self.size = lo, size
        for name, c in list(self.cols.items()):  # columns made before the first rows
            if len(c) != self.size:
                kind = "min" if name.startswith("min:") else "max" if name.startswith("max:") else \
                    "count" if c.dtype.kind == "i" else "sum"
                del self.cols[name]
                self._column(name, kind)
        return np.asarray(k, dtype=np.int64) - self.k0

    def count(self, name: str, rows: np.ndarray) -> None:
        self._column(name, "count")[:] += np.bincount(rows, minlength=self.size)[:self.size]

    def add_sum(self, name: str, rows: np.ndarray, values: np.ndarray) -> None:
        self._column(name, "sum")[:] += np.bincount(rows, weights=values, minlength=self.size)[:self.size]

    def add_min_max(self, name: str, rows: np.ndarray, values: np.ndarray) -> None:
        np.minimum.at(self._column(f"min:{name}", "min"), rows, values)
        np.maximum.at(self._column(f"max:{name}", "max"), rows, values)

    def add_features(self, rows: np.ndarray, values: dict) -> None:
        """Count the points and sum each feature's finite values (NaN ignored, ``np.nanmean`` semantics)."""
        self.count("n", rows)
        for name, v in values.items():
            v = np.asarray(v, dtype=np.float64)
            finite = np.isfinite(v)
            self.add_sum(f"sum:{name}", rows[finite], v[finite])
            self.count(f"fin:{name}", rows[finite])

    def merge(self, other: "_GroupSums") -> None:
        """Add another accumulator's sums (e.g. of another tile)."""
        if other.k0 is None or other.size == 0:
            return
        rows = self.ensure(np.array([other.k0, other.k0 + other.size - 1]))
        sl = slice(int(rows[0]), int(rows[0]) + other.size)
        for name, c in other.cols.items():
            mine = self._column(name, "min" if name.startswith("min:") else "max" if name.startswith("max:")
                                else "count" if c.dtype.kind == "i" else "sum")
            if name.startswith("min:"):
                mine[sl] = np.minimum(mine[sl], c)
            elif name.startswith("max:"):
                mine[sl] = np.maximum(mine[sl], c)
            else:
                mine[sl] += c

    def get(self, name: str) -> np.ndarray:
        if name in self.cols:
            return self.cols[name]
        if name.startswith("min:") or name.startswith("max:"):
            return np.full(self.size, np.inf if name.startswith("min:") else -np.inf)
        return np.zeros(self.size, dtype=np.int64)

    def means(self, names) -> dict[str, np.ndarray]:
        out = {}
        for name in names:
            sums, counts = self.get(f"sum:{name}").astype(np.float64), self.get(f"fin:{name}")
            with np.errstate(invalid="ignore", divide="ignore"):
                out[name] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        return out

    def numbers(self) -> np.ndarray:
        return (self.k0 or 0) + np.arange(self.size, dtype=np.int64)


def layer_codes(height: np.ndarray, heights) -> np.ndarray:
    """Layer code of each (valid vegetation) point: 1 low ``h <= h1``, 2 medium, 3 high ``h >= h2``."""
    return np.where(height <= heights[0], 1, np.where(height < heights[1], 2, 3)).astype(np.uint8)


class LayerStats:
    """Additive accumulators behind every table of :func:`vegetation_layers`.

    Feed the points in any split (one cloud, file chunks, tiles) with :meth:`add`; :meth:`tables` then gives
    the height-slice, layer and vertical-slice tables and fixes the vertical slices' density classes;
    a second feed with :meth:`point_density` / :meth:`add_density` gives the per-point density classes and
    the density table. ``origin`` is the (x, y) the vertical slices count from (the minimum coordinate of
    all points, noise included).
    """

    def __init__(self, names, width: float, heights, origin):
        self.names, self.width, self.heights = tuple(names), float(width), tuple(heights)
        self.origin = (float(origin[0]), float(origin[1]))
        self.h = _GroupSums("height", self.width)
        self.lay = _GroupSums("layer", self.width, fixed=3)
        self.v = [_GroupSums(axis, self.width) for axis in "xy"]
        self.dens = _GroupSums("density", self.width, fixed=4)
        self.n_points = self.n_vegetation = self.n_valid = 0
        self.vegetation_lo, self.vegetation_hi = np.inf, -np.inf  # the vegetation's heights: min_points auto
        self.classes = None  # per axis: (k0, density class per vertical slice, 0 = dropped)

    def min_points(self) -> int:
        """What min_points "auto" stands for on the points added: :func:`slice_min_points` of their vegetation."""
        return slice_min_points(self.n_vegetation, self.vegetation_lo, self.vegetation_hi, self.width)

    def merge(self, other: "LayerStats") -> None:
        for a, b in [(self.h, other.h), (self.lay, other.lay), (self.v[0], other.v[0]), (self.v[1], other.v[1]),
                     (self.dens, other.dens)]:
            a.merge(b)
        self.n_points += other.n_points
        self.n_vegetation += other.n_vegetation
        self.n_valid += other.n_valid
        self.vegetation_lo = min(self.vegetation_lo, other.vegetation_lo)
        self.vegetation_hi = max(self.vegetation_hi, other.vegetation_hi)

    def add(self, xyz, cls, height, valid_idx, values) -> None:
        """Add points: coordinates, classification, height (float64, NaN allowed), the indices of the valid
        vegetation points and each feature's values on them."""
        height = np.asarray(height, dtype=np.float64)
        veg = vegetation_mask(cls, height)
        self.n_points += len(xyz)
        self.n_vegetation += int(veg.sum())
        self.n_valid += len(valid_idx)
        if veg.any():
            self.vegetation_lo = min(self.vegetation_lo, float(height[veg].min()))
            self.vegetation_hi = max(self.vegetation_hi, float(height[veg].max()))
        h_valid = height[valid_idx]
        # horizontal slices
        rows = self.h.ensure(np.floor(h_valid / self.width).astype(np.int64))
        self.h.add_features(rows, values)
        # layers
        li = layer_codes(h_valid, self.heights).astype(np.int64) - 1
        self.lay.add_features(li, values)
        self.lay.add_min_max("h", li, h_valid)
        # vertical slices
        usable = _counted(cls, height)
        above = veg & (height > self.heights[0])
        for axis_no, acc in enumerate(self.v):
            k = np.floor((xyz[:, axis_no] - self.origin[axis_no]) / self.width).astype(np.int64)
            rows = acc.ensure(k)
            acc.count("n_all", rows[usable])
            acc.count("n_above", rows[above])
            acc.add_features(rows[valid_idx], values)

    def tables(self, min_points: int, source: str = "<memory>"):
        """(height_slices, layers, vertical_slices); fixes the density class of every vertical slice."""
        names, width = self.names, self.width
        h_counts = self.h.get("n")
        h_keep = np.flatnonzero(h_counts >= min_points)
        if len(h_keep) == 0:
            best = int(h_counts.max()) if len(h_counts) else 0
            raise EmptyCloudError(
                f"{source}: no height slice has {min_points} valid vegetation points (the fullest has {best}); "
                f"use a lower --min-points or a wider --width"
            )
        h_means = self.h.means(names)
        slice_no = self.h.numbers()[h_keep]
        height_slices = {"z_min": slice_no * width, "z_max": (slice_no + 1) * width,
                         "n_points": h_counts[h_keep].astype(np.int64)}
        height_slices.update({f: h_means[f][h_keep] for f in names})

        l_lo, l_hi = self.lay.get("min:h").copy(), self.lay.get("max:h").copy()
        l_lo[~np.isfinite(l_lo)] = np.nan
        l_hi[~np.isfinite(l_hi)] = np.nan
        l_means = self.lay.means(names)
        layers = {"layer": np.array(LAYER_NAMES), "h_min": l_lo, "h_max": l_hi,
                  "n_points": self.lay.get("n").astype(np.int64)}
        layers.update({f: l_means[f] for f in names})

        v_tables, self.classes = [], []
        for axis_no, (axis, acc) in enumerate(zip("xy", self.v)):
            n_all, n_above, n_valid = acc.get("n_all"), acc.get("n_above"), acc.get("n")
            means = acc.means(names)
            with np.errstate(invalid="ignore", divide="ignore"):
                frac = np.where(n_all > 0, n_above / np.maximum(n_all, 1), np.nan)
            dclass = np.where(frac < DENSITY_THRESHOLDS[0], 1, np.where(frac < DENSITY_THRESHOLDS[1], 2, 3))
            keep = n_all >= min_points
            dclass = np.where(keep, dclass, 0).astype(np.uint8)
            self.classes.append((acc.k0 or 0, dclass))
            kk = np.flatnonzero(keep)
            number = acc.numbers()[kk]
            origin = self.origin[axis_no]
            table = {"axis": np.full(len(kk), axis), "start": origin + number * width,
                     "end": origin + (number + 1) * width, "n_points": n_all[kk].astype(np.int64),
                     "n_vegetation": n_valid[kk].astype(np.int64), "vegetation_fraction": frac[kk],
                     "density_class": np.array([DENSITY_NAMES[c - 1] for c in dclass[kk]], dtype=object).astype(str)}
            table.update({f: means[f][kk] for f in names})
            v_tables.append(table)
        vertical_slices = {key: np.concatenate([t[key] for t in v_tables]) for key in v_tables[0]}
        if len(vertical_slices["axis"]) == 0:
            vertical_slices["axis"] = vertical_slices["axis"].astype("<U1")
            vertical_slices["density_class"] = vertical_slices["density_class"].astype("<U12")
        return height_slices, layers, vertical_slices

    def point_density(self, xyz, cls, height) -> np.ndarray:
        """Density class of each point (after :meth:`tables`): the lower of its X- and Y-slice's classes, a
        dropped slice not voting; 0 on noise and where neither slice is kept."""
        usable = _counted(cls, height)
        point_class = []
        for axis_no, (k0, dclass) in enumerate(self.classes):
            k = np.floor((xyz[:, axis_no] - self.origin[axis_no]) / self.width).astype(np.int64) - k0
            inside = (k >= 0) & (k < len(dclass))
            c = np.zeros(len(k), dtype=np.uint8)
            c[inside] = dclass[k[inside]]
            point_class.append(np.where(usable, c, 0).astype(np.uint8))
        cx, cy = point_class
        return np.where((cx > 0) & (cy > 0), np.minimum(cx, cy), np.maximum(cx, cy)).astype(np.uint8)

    def add_density(self, density_class, cls, height, valid_idx, values) -> None:
        """Add points to the per-density-class table (the paper's Tab. 3)."""
        usable = _counted(cls, height)
        self.dens.count("n_all", density_class[usable].astype(np.int64))
        self.dens.add_features(density_class[valid_idx].astype(np.int64), values)

    def density_table(self) -> dict[str, np.ndarray]:
        means = self.dens.means(self.names)
        density = {"density_class": np.array(DENSITY_NAMES),
                   "n_points_all": self.dens.get("n_all")[1:].astype(np.int64),
                   "n_points": self.dens.get("n")[1:].astype(np.int64)}
        density.update({f: means[f][1:] for f in self.names})
        return density


def region_features(xyz, radius, names, n_jobs=None):
    """compute_features, also where no point of a (small) region has 3 neighbours (not strict: a sparse
    region is no mistake) or there is no point at all."""
    if len(xyz) == 0:
        return {f: np.zeros(0, np.int64 if f == "number_of_neighbors" else np.float64) for f in names}
    return compute_features(xyz, radius, names, n_jobs=n_jobs, strict=False)


@dataclass
class PointLayers:
    """The per-point part of the method on a cloud (or a region): the vegetation points (`veg_idx`), their
    features (`features`, with ``number_of_neighbors``), the points with enough neighbours that every table
    averages (`valid_idx`) and the layer code of every point (`layer`, 0 off them)."""

    veg_idx: np.ndarray
    features: dict
    valid_idx: np.ndarray
    layer: np.ndarray


def point_layers(xyz: np.ndarray, cls: np.ndarray, height: np.ndarray, radius: float, names, heights,
                 n_jobs: int | None = None) -> PointLayers:
    """Features on the vegetation points (neither ground, 2, nor noise, 7 / 18, with a height) and the layer of
    every point; the one code path of :func:`vegetation_layers` and of the tiled stage."""
    veg_idx = np.flatnonzero(vegetation_mask(cls, height))
    wanted = tuple(names) if "number_of_neighbors" in names else (*names, "number_of_neighbors")
    feats = region_features(xyz[veg_idx], radius, wanted, n_jobs)
    valid_idx = veg_idx[feats["number_of_neighbors"] >= MIN_NEIGHBORS]
    layer = np.zeros(len(xyz), dtype=np.uint8)
    layer[valid_idx] = layer_codes(height[valid_idx], heights)
    return PointLayers(veg_idx, feats, valid_idx, layer)


# ----------------------------------------------------------------------------------------------- main
def vegetation_layers(cloud: PointCloud, radius=AUTO, width=0.5, min_points=AUTO, heights=(0.5, 2.0),
                      height_ref="ground", features=None, out_dir=None, asprs_classes=False,
                      quiet=True) -> LayersResult:
    """Slice a cloud into height / vertical slices, average geometric features, and label vegetation layers.

    Parameters
    ----------
    cloud : PointCloud
    radius : float or "auto", default="auto"
        Neighbourhood radius of the features (m); the paper uses 0.5 m for MLS / ULS and 1 m for ALS. "auto":
        :func:`forestseg.features.geometric.feature_radius` of the cloud's survey, as ``forestseg run`` takes it.
    width : float, default=0.5
        Slice width (m), horizontal and vertical.
    min_points : int or "auto", default="auto"
        Slices with fewer points are dropped (the paper's 1 000). "auto": :func:`slice_min_points` of the
        vegetation points, as ``forestseg run`` takes it.
    heights : (float, float), default=(0.5, 2.0)
        Fixed layer borders: low ``h <= heights[0]``, medium in between, high ``h >= heights[1]``.
    height_ref : {"ground", "lowest"}
        ``"ground"``: height above ground (the ``HeightAboveGround`` field if present, else as
        ``forestseg run`` makes it: :func:`forestseg.preprocessing.ensure_height`). ``"lowest"``: ``z - min(z)``.
    features : sequence of str, optional
        Feature names (default the paper's eight).
    out_dir : path, optional
        Write ``height_slices.csv``, ``vertical_slices.csv``, ``layers.csv``, ``layers.laz``,
        ``profile.png``, ``profile.svg``, ``summary.md`` and ``layers.config.toml`` there (each atomically,
        after everything is computed).
    asprs_classes : bool, default=False
        Also set ``classification`` to 3 / 4 / 5 (ASPRS low / medium / high vegetation) on the points of the
        low / medium / high layer.
    quiet : bool, default=True
        False: progress messages on stderr.

    Returns
    -------
    LayersResult
        Tables (dicts of arrays), fixed and detected borders, and the cloud with the new fields ``layer``
        (uint8: 1 low, 2 medium, 3 high, 0 ground / noise / excluded), ``density_class`` (uint8: 1 meadow,
        2 medium-dense, 3 dense, 0 none), the height (``HeightAboveGround`` or, with
        ``height_ref="lowest"``, ``HeightAboveLowest``; float32) and one float32 field per feature (NaN on
        points that are not vegetation).

    Raises
    ------
    InvalidParameterError
        Bad width, min_points, heights, radius, height_ref or feature names.
    EmptyCloudError
        No vegetation point, or no horizontal slice with ``min_points`` valid points.
    NoGroundError
        (Not raised in practice: ground is classified when missing.)
    """
    radius, width, min_points, heights = check_params(radius, width, min_points, heights, height_ref)
    names = feature_names(features)
    cloud.check()
    n = len(cloud)
    # an input field of a name written here (another program's linearity) is kept as NAME_input
    cloud, copies = stash_inputs(cloud, (*LAYER_FIELDS, "HeightAboveGround", "HeightAboveLowest", *names))

    cloud, height, height_field, cls, flagged = _heights(cloud, height_ref, quiet)
    n_veg = int(vegetation_mask(cls, height).sum())
    if n_veg == 0:
        raise EmptyCloudError(f"{cloud.source}: no vegetation points (every point is ground or noise)")
    derived = {}
    if radius == AUTO:
        decided = flagged_survey(cloud, cls if flagged else None)  # the survey of forestseg run
        radius = derived["features.radius"] = feature_radius(decided.airborne, decided.spacing_m)
        derived.update(density_per_m2=round(decided.points_per_m2, 3), spacing_m=round(decided.spacing_m, 3),
                       platform=decided.platform)

    # --- features on the vegetation points, layer codes
    _log(quiet, f"features {', '.join(names)} on {n_veg} vegetation points, r = {radius:g}")
    points = point_layers(cloud.xyz, cls, height, radius, names, heights)
    veg_idx, feats, valid_idx, layer = points.veg_idx, points.features, points.valid_idx, points.layer
    nnb = feats["number_of_neighbors"]
    values = {f: feats[f][nnb >= MIN_NEIGHBORS] for f in names}

    # --- every table from the additive accumulators (the code path of the tiled run, forestseg.engine.tiling)
    origin = (float(cloud.xyz[:, 0].min()), float(cloud.xyz[:, 1].min()))
    stats = LayerStats(names, width, heights, origin)
    stats.add(cloud.xyz, cls, height, valid_idx, values)
    if min_points == AUTO:
        min_points = derived["layers.min_points"] = stats.min_points()
    if derived:
        _log(quiet, "derived: " + ", ".join(f"{k} {v}" for k, v in derived.items()))
    height_slices, layers, vertical_slices = stats.tables(min_points, cloud.source)
    density_class = stats.point_density(cloud.xyz, cls, height)
    stats.add_density(density_class, cls, height, valid_idx, values)
    density = stats.density_table()

    # --- detected borders
    borders_detected = profile_borders(height_slices, names)

    # --- the output cloud
    # forestseg's classes in a field of their own, as forestseg run writes them: the file's stay as they are
    new = {"layer": layer, "density_class": density_class, height_field: height.astype(np.float32),
           "forestseg_class": asprs_classification(cls, layer).astype(np.uint8)}
    for f in names:
        if f == "number_of_neighbors":
            full = np.zeros(n, dtype=np.int32)
            full[veg_idx] = nnb
        else:
            full = np.full(n, np.nan, dtype=np.float32)
            full[veg_idx] = feats[f]
        new[f] = full
    if asprs_classes:
        new["classification"] = asprs_classification(point_classes(cloud), layer)  # the file's, not the working ones
    out_cloud = settle_inputs(cloud.with_fields(**new), copies, "layers")

    params = {"radius": radius, "width": width, "min_points": min_points, "heights": list(heights),
              "height_ref": height_ref, "features": list(names), "asprs_classes": bool(asprs_classes),
              "min_neighbors": MIN_NEIGHBORS, "density_thresholds": list(DENSITY_THRESHOLDS),
              "source": cloud.source, "n_points": n, "n_vegetation": n_veg, "n_valid": int(len(valid_idx))}
    if derived:
        params["derived"] = derived
    result = LayersResult(height_slices, vertical_slices, layers, density, tuple(heights), borders_detected,
                          out_cloud, tuple(names), params)
    _log(quiet, f"{len(height_slices['z_min'])} height slices, {len(vertical_slices['axis'])} vertical slices kept; "
                f"detected borders {', '.join(f'{b:g}' for b in borders_detected) or 'none'}")
    if out_dir is not None:
        result.files = write_outputs(result, out_dir)
        _log(quiet, f"wrote {len(result.files)} files to {out_dir}")
    return result


def profile_borders(height_slices, names, n_borders: int = 2) -> tuple[float, ...]:
    """:func:`detect_borders` on the mean features `names` of the height slices table."""
    rows = len(height_slices["z_min"])
    profile = np.column_stack([height_slices[f] for f in names]) if names else np.zeros((rows, 0))
    return detect_borders(profile, height_slices["z_min"], n_borders)


def asprs_classification(cls: np.ndarray, layer: np.ndarray) -> np.ndarray:
    """Classification with ASPRS 3 / 4 / 5 (low / medium / high vegetation) on the points of layers 1 / 2 / 3."""
    out_cls = np.array(cls, copy=True)
    if out_cls.dtype.kind not in "iu":
        out_cls = out_cls.astype(np.uint8)
    for code, asprs in zip((1, 2, 3), ASPRS_VEGETATION):
        out_cls[layer == code] = asprs
    return out_cls


# ----------------------------------------------------------------------------------------------- outputs
def _fmt(value, digits=3) -> str:
    if isinstance(value, (float, np.floating)):
        return "–" if not math.isfinite(float(value)) else f"{float(value):.{digits}f}"
    return str(value)


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _md_text(text: str) -> str:
    """Any text (a file name) as literal Markdown: HTML characters as entities, Markdown punctuation escaped,
    one line. A name with backticks could otherwise leave a code span and inject HTML."""
    text = " ".join(str(text).split())
    text = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return "".join("\\" + ch if ch in "\\`*_{}[]()#+-.!|~" else ch for ch in text)


def summary_markdown(result: LayersResult) -> str:
    """The paper's Tab. 2 (layers) and Tab. 3 (density classes) as Markdown, with the borders."""
    p, names = result.params, result.features
    lay, den = result.layers, result.density
    h1, h2 = result.borders_fixed
    ranges = [f"≤ {h1:g} m", f"{h1:g} – {h2:g} m", f"≥ {h2:g} m"]
    lines = ["# Vegetation layers", "",
             f"Source: {_md_text(p['source'])} — {p['n_points']} points, {p['n_vegetation']} vegetation points "
             f"(not ground / noise), {p['n_valid']} with at least {MIN_NEIGHBORS - 1} neighbours within "
             f"r = {p['radius']:g} m.  ",
             f"Height reference: {p['height_ref']}; slice width {p['width']:g} m; slices with fewer than "
             f"{p['min_points']} points dropped.", "", "## Layers (mean per layer)", ""]
    header = ["", *(f"{name} ({rng})" for name, rng in zip(LAYER_NAMES, ranges))]
    rows = [["Height up to [m]", *(_fmt(v, 2) for v in lay["h_max"])],
            ["Number of points", *(str(int(v)) for v in lay["n_points"])]]
    rows += [[f, *(_fmt(v) for v in lay[f])] for f in names]
    lines += [_md_table(header, rows), "", "## Layer borders", "",
              f"- fixed: {h1:g} m, {h2:g} m",
              "- detected (largest change of the standardised slice means): "
              + (", ".join(f"{b:g} m" for b in result.borders_detected) or "none (fewer than 3 slices)"),
              "", "## Vegetation density (mean per density class, vertical slices)", ""]
    vs = result.vertical_slices
    widths = {c: {a: int(((vs["density_class"] == c) & (vs["axis"] == a)).sum()) for a in "xy"}
              for c in DENSITY_NAMES}
    header = ["", *DENSITY_NAMES]
    rows = [["Width X [m]", *(_fmt(widths[c]["x"] * p["width"], 1) for c in DENSITY_NAMES)],
            ["Width Y [m]", *(_fmt(widths[c]["y"] * p["width"], 1) for c in DENSITY_NAMES)],
            ["Number of points", *(str(int(v)) for v in den["n_points_all"])],
            ["Vegetation points used", *(str(int(v)) for v in den["n_points"])]]
    rows += [[f, *(_fmt(v) for v in den[f])] for f in names]
    lo, hi = DENSITY_THRESHOLDS
    lines += [_md_table(header, rows), "",
              f"Density class of a vertical slice from its share of non-noise points that are vegetation above "
              f"{h1:g} m: meadow < {lo:.3g} ≤ medium-dense < {hi:.3g} ≤ dense.", ""]
    return "\n".join(lines)


PROFILE_DPI = 150  # profile.png's resolution


def profile_figure(result: LayersResult):
    """Matplotlib figure: one panel per feature, slice mean vs height, fixed (solid) and detected (dashed)
    borders as horizontal lines (the paper's Fig. 5 / 6)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # Agg, whatever pyplot's backend is
    from matplotlib.figure import Figure

    names = result.features
    hs = result.height_slices
    centre = (hs["z_min"] + hs["z_max"]) / 2.0
    cols = min(4, max(1, len(names)))
    rows = max(1, math.ceil(len(names) / cols))
    width, height = 3.0 * cols, 4.0 * rows
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    # margins fixed in inches: equal panels need no layout engine, the costliest part of drawing the figure
    bottom, top, gap = 0.45, 0.65, 0.6  # inches: tick labels, the titles, tick labels and a title between rows
    panel = (height - bottom - top - gap * (rows - 1)) / rows
    fig.subplots_adjust(left=0.75 / width, right=1 - 0.25 / width, bottom=bottom / height, top=1 - top / height,
                        wspace=0.16, hspace=gap / panel)
    axes = fig.subplots(rows, cols, squeeze=False, sharey=True)
    for ax, name in zip(axes.ravel(), names):
        ax.plot(hs[name], centre, marker=".", lw=1.0)
        for b in result.borders_fixed:
            ax.axhline(b, color="k", lw=0.8)
        for b in result.borders_detected:
            ax.axhline(b, color="tab:red", lw=0.8, ls="--")
        ax.set_title(name.replace("_", " "), fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("height [m]")
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    fig.suptitle("Mean metric per horizontal slice (solid: fixed borders, dashed: detected)", fontsize=10)
    return fig


def profile_images(result: LayersResult) -> dict[str, bytes]:
    """``profile.png`` and ``profile.svg`` of :func:`profile_figure`: name -> bytes."""
    fig = profile_figure(result)
    images = {}
    for fmt in ("png", "svg"):
        buffer = _io.BytesIO()
        fig.savefig(buffer, format=fmt, dpi=PROFILE_DPI)
        images[f"profile.{fmt}"] = buffer.getvalue()
    return images


def write_outputs(result: LayersResult, out_dir, images: dict[str, bytes] | None = None) -> dict[str, Path]:
    """Write every output file of :func:`vegetation_layers` into ``out_dir``; returns name -> path.

    ``layers.laz`` only when ``result.cloud`` is set (the tiled run leaves it None: its per-point fields are
    in one output per input file instead). `images`: :func:`profile_images` of `result`, when drawn already.
    """

    out_dir = Path(out_dir)
    # render everything before the first file is written
    texts = {"height_slices.csv": table_csv(rounded(result.height_slices, TABLE_LENGTHS)),
             "vertical_slices.csv": table_csv(rounded(result.vertical_slices, TABLE_LENGTHS)),
             "layers.csv": table_csv(rounded(result.layers, TABLE_LENGTHS)), "summary.md": summary_markdown(result)}
    images = profile_images(result) if images is None else images
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {}
    if result.cloud is not None:  # the tiled run (forestseg.engine.tiling.tiled_layers) writes its points per input
        files["layers.laz"] = write(result.cloud, out_dir / "layers.laz")  # the likeliest to fail: first
    for name, text in texts.items():
        with atomic_path(out_dir / name) as tmp:
            Path(tmp).write_text(text, encoding="utf-8")
        files[name] = out_dir / name
    for name, data in images.items():
        with atomic_path(out_dir / name) as tmp:
            Path(tmp).write_bytes(data)
        files[name] = out_dir / name
    # the sections of `forestseg run` (so that `run --config layers.config.toml` takes these settings), then
    # what was measured
    p = result.params
    source = p.get("source")
    config = {"input": str(Path(source).resolve()) if source and Path(source).exists() else source,
              "output": str(out_dir.resolve()),
              "features": {"radius": p["radius"], "features": list(p["features"])},
              "layers": {k: p[k] for k in ("width", "min_points", "heights", "height_ref") if k in p},
              "results": {**{k: v for k, v in p.items() if k not in ("radius", "features", "width", "min_points",
                                                                     "heights", "height_ref", "source", "derived")},
                          "borders_detected": list(result.borders_detected)}}
    if p.get("derived"):
        config["derived"] = p["derived"]
    files["layers.config.toml"] = write_config(out_dir / "layers.config.toml", "layers", config)
    return files
