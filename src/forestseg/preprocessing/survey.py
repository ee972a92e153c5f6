"""What a run decides once from its inputs, before any stage or tile runs: point density, platform, and where
the ground comes from.

One rule each, used by ``forestseg run`` (in memory and over tiles) and by the verbs (``segment_trees``,
``vegetation_layers``, ``forestseg trees`` / ``layers``), so that they take the same decisions on the same
file. The decision is a small frozen :class:`Survey` handed to every stage (and pickled to every Dask
worker).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..core.errors import InvalidParameterError
from ..core.params import AUTO
from ..grid.cells import unique_keys
from .classes import GROUND, NOISE_CLASSES
from .ground import lowest_per_cell, terrain_plane

#: The scanner platforms. ``uls``, ``mls`` and ``tls`` are treated alike (dense: stems are looked for).
PLATFORMS = ("als", "uls", "mls", "tls")
#: Points per m² of the occupied area below which a cloud is airborne (crowns seen from above, stems not);
#: the densest ALS of the shared data is 55 points/m², the sparsest drone and ground-based clips 400.
AIRBORNE_MAX_DENSITY = 100.0
#: What ``auto`` records for a cloud denser than that: uls, mls and tls cannot be told apart by density
#: and are processed alike.
DENSE_PLATFORM = "tls"

#: Where heights come from (:attr:`Survey.ground`).
GROUND_SOURCES = ("class 2", "CSF", "class 2 where present, else CSF", "HeightAboveGround field", "trees alone")
#: Share of raised cells (see :func:`raised_cells`) above which a cloud is taken as trees without ground.
TREE_ONLY_SHARE = 0.45
#: Cell (m) of the lowest points that :func:`raised_cells` compares.
ENVELOPE_CELL = 2.0


@dataclass(frozen=True)
class Survey:
    """The decisions of a run: ``platform`` (one of :data:`PLATFORMS`), ``ground`` (one of
    :data:`GROUND_SOURCES`) and the measurements behind them."""

    platform: str
    ground: str
    points_per_m2: float
    spacing_m: float
    raised_cell_share: float | None = None
    terrain_slope_percent: float | None = None
    platform_given: bool = False
    area_m2: float | None = None  # the occupied area (cells holding a point): the stand table's area

    @property
    def airborne(self) -> bool:
        return self.platform == "als"

    def results(self) -> dict:
        """The decisions and measurements for the settings file's ``[results]`` (TOML: no None)."""
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items() if v is not None}

    def with_platform(self, platform) -> "Survey":
        return self if platform in (None, AUTO) else replace(self, platform=check_platform(platform),
                                                              platform_given=True)


def check_platform(platform) -> str:
    if platform not in PLATFORMS:
        raise InvalidParameterError(f"platform must be one of {', '.join(PLATFORMS)} (or auto), got {platform!r}")
    return platform


# ----------------------------------------------------------------------------------------------- density
#: The cells (m) whose occupied area the density is measured on: the finest whose occupied cells hold at
#: least :data:`POINTS_PER_CELL` points on average. Fine cells leave out the gaps and the outline of a plot
#: (two dense patches far apart are dense); coarser ones keep a sparse cloud's empty cells between its
#: points from counting as gaps.
DENSITY_CELLS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
POINTS_PER_CELL = 4.0
#: Cells over the bounding box above which a density cell is not used (a bit per cell: 6 MB at this size).
MAX_DENSITY_GRID = 50_000_000


def density_cells(lo, hi) -> tuple:
    """The :data:`DENSITY_CELLS` whose grid over the bounds `lo`, `hi` stays within :data:`MAX_DENSITY_GRID`."""
    span = np.maximum(np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64), 0.0)
    usable = tuple(c for c in DENSITY_CELLS if (span[0] / c + 1) * (span[1] / c + 1) <= MAX_DENSITY_GRID)
    return usable or DENSITY_CELLS[-1:]


def _grid_shape(lo, hi, cell: float) -> tuple[int, int]:
    """(columns along x, rows along y) of the `cell`-sized grid from `lo` that holds `hi`."""
    return int(np.floor((hi[0] - lo[0]) / cell)) + 1, int(np.floor((hi[1] - lo[1]) / cell)) + 1


def occupied_cells(xy: np.ndarray, lo, hi, cell: float) -> np.ndarray:
    """The keys (unique, sorted) of the `cell`-sized cells from `lo` that hold a point of `xy`; the keys of
    any part of a cloud whose bounds are `lo`, `hi` can be united."""
    cells = np.floor((xy - lo) / cell).astype(np.int64)
    return unique_keys(cells[:, 0] * _grid_shape(lo, hi, cell)[1] + cells[:, 1])


def occupied_cells_by_size(xy: np.ndarray, lo, hi, cells) -> dict:
    """:func:`occupied_cells` for each of `cells` (m), from one pass over the points: a size that is the finest
    times a power of two gets its cells from the finest's occupied ones (floor division of their indices: a
    division by a power of two is exact in floating point, so the keys are those of the points themselves)."""
    fine = min(cells)
    if not len(xy):
        return {cell: np.zeros(0, np.int64) for cell in cells}
    # columns apart: numpy reduces a contiguous column many times faster than an axis of (n, 2)
    ix, iy = (np.floor((xy[:, a] - lo[a]) / fine).astype(np.int64) for a in (0, 1))
    # the occupied fine cells as (column, row), counted on indices shifted to start at 0 (a point off the bounds
    # has a negative index, which a key of the grid's own rows would mix with another cell's)
    x0, y0 = ix.min(), iy.min()
    span = int(iy.max() - y0) + 1
    col, row = np.divmod(unique_keys((ix - x0) * span + (iy - y0)), span)
    col, row = col + x0, row + y0
    out = {}
    for cell in cells:
        factor = cell / fine
        if factor == int(factor) and int(factor) & (int(factor) - 1) == 0:
            step = int(factor)
            out[cell] = unique_keys((col // step) * _grid_shape(lo, hi, cell)[1] + row // step)
        else:
            out[cell] = occupied_cells(xy, lo, hi, cell)
    return out


def grid_size(lo, hi, cell: float) -> int:
    """How many keys :func:`occupied_cells` can give over the bounds `lo`, `hi`."""
    nx, ny = _grid_shape(lo, hi, cell)
    return nx * ny


class CellBitmap:
    """The occupied cells of one grid as one bit per cell: parts of a survey are united by OR, in memory fixed
    by the grid (an eighth of a byte per cell), however many parts and points there are."""

    def __init__(self, size: int):
        self.size = int(size)
        self.bits = np.zeros((self.size + 7) // 8, dtype=np.uint8)

    def add(self, keys: np.ndarray) -> None:
        """Set the cells of `keys` (sorted, unique); keys outside the grid are left out (points outside the
        bounds the grid was laid on: the scan then lays it again on the points' own bounds)."""
        keys = keys[(keys >= 0) & (keys < self.size)]
        if len(keys):
            byte = keys >> 3
            starts = np.flatnonzero(np.r_[True, byte[1:] != byte[:-1]])
            self.bits[byte[starts]] |= np.bitwise_or.reduceat((1 << (keys & 7)).astype(np.uint8), starts)

    def merge(self, other: "CellBitmap") -> None:
        self.bits |= other.bits

    def count(self) -> int:
        return int(np.count_nonzero(np.unpackbits(self.bits)))


def density_of(n: int, area: float) -> tuple[float, float]:
    """(points per m², mean spacing 1/sqrt(density) in m)."""
    density = n / max(area, 1e-12)
    return float(density), float(1.0 / math.sqrt(max(density, 1e-12)))


def density_from_cells(n: int, occupied: dict) -> tuple[float, float, float]:
    """(points per m², spacing, occupied area m²) of `n` points from their occupied cells (cell -> count)."""
    if n == 0:
        return 0.0, math.inf, 0.0
    cell = next((c for c in sorted(occupied) if n / max(occupied[c], 1) >= POINTS_PER_CELL), max(occupied))
    area = occupied[cell] * cell * cell
    return (*density_of(n, area), area)


def point_density(xyz: np.ndarray) -> tuple[float, float]:
    """(points per m² of the occupied area, mean point spacing in m); see :data:`DENSITY_CELLS`."""
    if len(xyz) == 0:
        return 0.0, math.inf
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    occupied = {c: len(occupied_cells(xyz[:, :2], lo, hi, c)) for c in density_cells(lo, hi)}
    return density_from_cells(len(xyz), occupied)[:2]


def platform_of(points_per_m2: float) -> str:
    return "als" if points_per_m2 < AIRBORNE_MAX_DENSITY else DENSE_PLATFORM


# ----------------------------------------------------------------------------------------------- ground
def raised_cells(lowest: np.ndarray, cell: float = ENVELOPE_CELL, window: float = 10.0, rise: float = 2.0,
                 max_slope: float = 1.0) -> np.ndarray:
    """Which of the lowest points per `cell` (:func:`lowest_per_cell`) are *raised*: a cell within `window`
    metres has a lowest point more than ``rise + max_slope x distance`` below it. No terrain climbs like that
    (45 degrees by default); crowns over stem bases do. A cloud that holds its ground has few raised cells,
    on steep slopes too; a cloud of trees alone (no ground scanned, or ground removed) has many: under
    crowns the lowest point is the crown's underside."""
    if len(lowest) == 0:
        return np.zeros(0, dtype=bool)
    ij = np.floor(lowest[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    grid = np.full(tuple(ij.max(axis=0) + 1), np.inf)
    grid[ij[:, 0], ij[:, 1]] = lowest[:, 2]
    reach = int(np.floor(window / cell))
    padded = np.pad(grid, reach, constant_values=np.inf)
    floor = np.full(grid.shape, np.inf)  # lowest "neighbour + slope allowance" of every cell
    for dx in range(-reach, reach + 1):  # a loop over the window's offsets, not over points
        for dy in range(-reach, reach + 1):
            dist = cell * math.hypot(dx, dy)
            if 0 < dist <= window:
                shifted = padded[reach + dx:reach + dx + grid.shape[0], reach + dy:reach + dy + grid.shape[1]]
                np.minimum(floor, shifted + max_slope * dist, out=floor)
    return grid[ij[:, 0], ij[:, 1]] - floor[ij[:, 0], ij[:, 1]] > rise


def ground_source(has_ground: list, has_height: list, raised_share: float | None, use_existing: bool = True) -> str:
    """The one rule of where heights come from, for inputs that have (or not) ground points (class 2) and a
    ``HeightAboveGround`` field, and whose lowest points have `raised_share` raised cells: the inputs' own
    heights when every input has them; else their ground class when every input has one, and where some do
    (CSF on the others); else, when the lowest points are those of crowns (:data:`TREE_ONLY_SHARE`), trees
    alone (heights above the stem bases); else CSF."""
    if has_height and all(has_height):
        return "HeightAboveGround field"
    if use_existing and has_ground and any(has_ground):
        return "class 2" if all(has_ground) else "class 2 where present, else CSF"
    if raised_share is not None and raised_share > TREE_ONLY_SHARE:
        return "trees alone"
    return "CSF"


class SurveyScan:
    """The measurements behind a :class:`Survey`, added input by input and chunk by chunk (the tiled run
    streams its inputs through it; :func:`survey` feeds whole clouds): the occupied cells of
    :func:`point_density` over the bounds `lo`, `hi` of all the points, and the lowest points per
    :data:`ENVELOPE_CELL` of the parts that have neither ground points nor heights."""

    def __init__(self, lo, hi, n_inputs: int):
        self.lo, self.hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        self.occupied = {c: CellBitmap(grid_size(self.lo, self.hi, c)) for c in density_cells(self.lo, self.hi)}
        self.n_signal = 0
        self.has_ground = [False] * n_inputs
        self.has_height = [False] * n_inputs
        self.lowest = np.zeros((0, 3))

    def add(self, index: int, xyz: np.ndarray, classes: np.ndarray, has_height: bool, outliers=None) -> None:
        """A part of input `index`: its points, the file's `classes`, whether it carries heights and, for the
        test of trees alone, the mask of its `outliers` (noise the file does not mark, which would be the
        lowest points; the density counts every point the file does not call noise)."""
        signal = ~np.isin(classes, NOISE_CLASSES)
        self.n_signal += int(signal.sum())
        for cell, keys in occupied_cells_by_size(xyz[signal, :2], self.lo, self.hi, tuple(self.occupied)).items():
            self.occupied[cell].add(keys)
        ground = bool(np.any(classes == GROUND))
        self.has_ground[index] |= ground
        self.has_height[index] = has_height
        if outliers is not None:
            signal &= ~outliers
        if signal.any() and not ground and not has_height:  # the lowest points of the parts, thinned, are the whole's
            self.lowest = lowest_per_cell(np.vstack([self.lowest, lowest_per_cell(xyz[signal], ENVELOPE_CELL)]),
                                          ENVELOPE_CELL)

    def merge(self, other: "SurveyScan") -> None:
        """Add the measurements of another part of the same inputs (made with the same bounds)."""
        for cell, occupied in self.occupied.items():
            occupied.merge(other.occupied[cell])
        self.n_signal += other.n_signal
        self.has_ground = [a or b for a, b in zip(self.has_ground, other.has_ground)]
        self.has_height = [a or b for a, b in zip(self.has_height, other.has_height)]
        if len(other.lowest):
            self.lowest = lowest_per_cell(np.vstack([self.lowest, other.lowest]), ENVELOPE_CELL)

    def survey(self, platform=AUTO, use_existing: bool = True) -> Survey:
        density, spacing, area = density_from_cells(self.n_signal, {c: o.count() for c, o in self.occupied.items()})
        need_envelope = not (use_existing and any(self.has_ground)) and not all(self.has_height)
        share = float(raised_cells(self.lowest).mean()) if need_envelope and len(self.lowest) else None
        source = ground_source(self.has_ground, self.has_height, share, use_existing)
        slope = None
        if "CSF" in source and len(self.lowest) >= 3:  # the mean slope CSF's detrended cloth takes out
            slope_x, slope_y, _ = terrain_plane(self.lowest - self.lowest.min(axis=0))
            slope = round(100.0 * math.hypot(slope_x, slope_y), 1)
        decided = Survey(platform_of(density), source, round(density, 2), round(spacing, 3),
                         None if share is None else round(share, 3), slope,
                         area_m2=round(area, 1))
        return decided.with_platform(platform)


def survey(clouds, platform=AUTO, use_existing: bool = True, outliers=None) -> Survey:
    """The decisions of a run on `clouds` (all inputs together): :class:`SurveyScan` fed with each whole
    cloud (`outliers`: a mask per cloud of the noise that the run's outlier filter found, or None)."""
    clouds = list(clouds)
    if not any(len(c) for c in clouds):
        return Survey(platform_of(0.0), "CSF", 0.0, math.inf).with_platform(platform)
    lo = np.min([c.xyz[:, :2].min(axis=0) for c in clouds if len(c)], axis=0)
    hi = np.max([c.xyz[:, :2].max(axis=0) for c in clouds if len(c)], axis=0)
    scan = SurveyScan(lo, hi, len(clouds))
    for i, c in enumerate(clouds):
        scan.add(i, c.xyz, _classes(c), "HeightAboveGround" in c.attrs, None if outliers is None else outliers[i])
    return scan.survey(platform, use_existing)


def _classes(cloud) -> np.ndarray:
    return np.asarray(cloud.attrs["classification"]) if "classification" in cloud.attrs else \
        np.zeros(len(cloud), np.uint8)
