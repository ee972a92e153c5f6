"""The stand table of a run (``stand.csv``, ``stand_classes.csv``): what an inventory reports per hectare.

Computed from the tree table, the occupied area of the inputs and the CHM only, so that the in-memory run
and the tiled run (which has its tables, not its points, at the end) give the same stand.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import io

STAND_FILE, CLASSES_FILE = "stand.csv", "stand_classes.csv"
COVER_HEIGHT = 2.0  # m: a CHM cell above it is canopy (the FAO forest definition's 5 m is for stands, not cells)
TOP_TREES_PER_HA = 100  # top height: the mean height of the 100 tallest trees per hectare
DBH_CLASS_CM, HEIGHT_CLASS_M = 5.0, 5.0

#: The columns of stand.csv, in order, with what each is (the report's stand card shows them).
STAND_FIELDS = {
    "area_ha": "occupied area of the inputs (cells holding a point)",
    "trees": "trees segmented",
    "stems_per_ha": "trees per hectare",
    "trees_with_dbh": "trees whose DBH was measured (a stem ring at 1.3 m; none in airborne data)",
    "basal_area_m2_per_ha": "basal area of the trees with a DBH, per hectare",
    "mean_dbh_cm": "mean DBH of the trees with a DBH",
    "mean_height_m": "mean tree height",
    "top_height_m": f"mean height of the {TOP_TREES_PER_HA} tallest trees per hectare",
    "max_height_m": "tallest tree",
    "canopy_cover_percent": f"share of the CHM cells above {COVER_HEIGHT:g} m",
}


#: The tree table's keys, from the written column names with their units too (trees.csv's ``height_m``,
#: ``dbh_cm``): internal key -> (written name, factor to the internal unit).
WRITTEN_NAMES = {"height": ("height_m", 1.0), "dbh": ("dbh_cm", 0.01), "crown_area": ("crown_area_m2", 1.0),
                 "x": ("stem_x", 1.0), "y": ("stem_y", 1.0)}


def internal_columns(trees: dict) -> dict:
    """`trees` with the internal keys (``height``, ``dbh`` in metres...), whether it holds them or the
    written names of trees.csv."""
    out = dict(trees)
    for key, (name, factor) in WRITTEN_NAMES.items():
        if key not in out and name in out:
            out[key] = np.asarray(out[name], dtype=np.float64) * factor
    return out


def _finite(values) -> np.ndarray:
    v = np.asarray(values if values is not None else [], dtype=np.float64)
    return v[np.isfinite(v)]


def cover_cells(chm) -> tuple[int, int]:
    """(CHM cells with a value, those above :data:`COVER_HEIGHT`): the canopy cover's counts, additive over
    the blocks of a CHM."""
    cells = np.asarray(chm, dtype=np.float64)
    cells = cells[np.isfinite(cells)]
    return len(cells), int(np.count_nonzero(cells > COVER_HEIGHT))


def stand_row(trees: dict, area_m2: float, chm) -> dict:
    """The stand's values (:data:`STAND_FIELDS`), lengths to the centimetre; NaN where there is nothing to
    average (no tree, no DBH). `chm`: the CHM grid, its :func:`cover_cells` counts, or None."""
    area_ha = float(area_m2) / 1e4
    trees = internal_columns(trees)
    heights = _finite(trees.get("height"))
    dbh = _finite(trees.get("dbh"))  # metres in the tree table
    n = len(np.asarray(trees.get("treeID", [])))
    per_ha = (lambda v: v / area_ha) if area_ha > 0 else (lambda v: np.nan)  # noqa: E731
    top = np.sort(heights)[::-1][:max(1, int(round(TOP_TREES_PER_HA * area_ha)))]
    cover = np.nan
    if chm is not None:
        n_cells, above = chm if isinstance(chm, tuple) else cover_cells(chm)
        cover = 100.0 * above / n_cells if n_cells else np.nan
    mean = lambda v: float(v.mean()) if len(v) else np.nan  # noqa: E731
    return {
        "area_ha": round(area_ha, 4),
        "trees": n,
        "stems_per_ha": round(per_ha(n), 1),
        "trees_with_dbh": int(len(dbh)),
        "basal_area_m2_per_ha": round(per_ha(float(np.sum(np.pi * (dbh / 2.0) ** 2))), 2) if len(dbh) else np.nan,
        "mean_dbh_cm": round(100.0 * mean(dbh), 1),
        "mean_height_m": round(mean(heights), 2),
        "top_height_m": round(mean(top), 2),
        "max_height_m": round(float(heights.max()), 2) if len(heights) else np.nan,
        "canopy_cover_percent": round(float(cover), 1),
    }


def _classes(values: np.ndarray, width: float) -> np.ndarray:
    """Lower bounds of the classes of `width` from 0 to the largest value (every class, empty ones too)."""
    top = int(np.floor(values.max() / width)) + 1 if len(values) else 0
    return np.arange(top) * width


def stand_classes(trees: dict, area_m2: float) -> dict:
    """The DBH (5 cm) and height (5 m) distributions as one long table: ``quantity`` (``dbh_cm`` or
    ``height_m``), the class ``from`` (inclusive) ``to`` (exclusive) in that unit, ``trees``, ``stems_per_ha``
    and ``basal_area_m2_per_ha`` (DBH classes only, NaN for height classes)."""
    area_ha = float(area_m2) / 1e4
    trees = internal_columns(trees)
    rows = {"quantity": [], "from": [], "to": [], "trees": [], "stems_per_ha": [], "basal_area_m2_per_ha": []}
    for name, values, width in (("dbh_cm", 100.0 * _finite(trees.get("dbh")), DBH_CLASS_CM),
                                ("height_m", _finite(trees.get("height")), HEIGHT_CLASS_M)):
        lows = _classes(values, width)
        index = np.floor(values / width).astype(np.int64) if len(values) else np.zeros(0, np.int64)
        count = np.bincount(index, minlength=len(lows))
        basal = np.bincount(index, weights=np.pi * (values / 200.0) ** 2, minlength=len(lows))
        rows["quantity"] += [name] * len(lows)
        rows["from"] += lows.tolist()
        rows["to"] += (lows + width).tolist()
        rows["trees"] += count.tolist()
        rows["stems_per_ha"] += np.round(count / area_ha, 1).tolist() if area_ha > 0 else [np.nan] * len(lows)
        rows["basal_area_m2_per_ha"] += (np.round(basal / area_ha, 3).tolist() if name == "dbh_cm" and area_ha > 0
                                         else [np.nan] * len(lows))
    return {k: np.asarray(v, dtype=object if k == "quantity" else None) for k, v in rows.items()}


def area_of(derived: dict) -> float:
    """The occupied area (m2) of a run's inputs, from its derived values (points / density when an older
    settings file has no ``area_m2``)."""
    if derived.get("area_m2"):
        return float(derived["area_m2"])
    return float(derived["points"]) / float(derived["density_per_m2"])


def write_stand(folder, trees: dict, area_m2: float, chm) -> dict:
    """Write stand.csv (one row) and stand_classes.csv into `folder`; returns the row."""
    folder = Path(folder)
    row = stand_row(trees, area_m2, chm)
    io.write_table_csv({k: [v] for k, v in row.items()}, folder / STAND_FILE)
    io.write_table_csv(stand_classes(trees, area_m2), folder / CLASSES_FILE)
    return row
