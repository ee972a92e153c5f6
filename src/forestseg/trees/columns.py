"""The tree table as written (``trees.csv``, the ``trees`` layer of ``trees.gpkg``, ``forestseg trees
--trees-csv``): the unit in every column's name, both the stem and the apex positions, lengths to the
centimetre (:func:`forestseg.io.tables.rounded`). The in-memory table (:data:`TABLE_FIELDS`) keeps its names
and metres."""
from __future__ import annotations

import numpy as np

from ..io.tables import rounded

#: internal field -> (written column, factor from the internal unit). Coordinates are in the CRS's unit.
WRITTEN_COLUMNS = {
    "treeID": ("treeID", None), "x": ("stem_x", 1.0), "y": ("stem_y", 1.0),
    "apex_x": ("apex_x", 1.0), "apex_y": ("apex_y", 1.0), "apex_z": ("apex_z", 1.0),
    "height": ("height_m", 1.0), "dbh": ("dbh_cm", 100.0), "crown_base_height": ("crown_base_height_m", 1.0),
    "crown_area": ("crown_area_m2", 1.0), "crown_diameter": ("crown_diameter_m", 1.0), "n_points": ("n_points", None),
}


def _written_name(name: str):
    if name in WRITTEN_COLUMNS:
        return WRITTEN_COLUMNS[name]
    if name.startswith("dbh"):  # any other diameter at breast height (modelled, ...) is in metres too
        return f"{name}_cm", 100.0
    return name, None


def written_trees(table: dict) -> dict:
    """The columns written for the tree `table` (internal names, metres): renamed with their unit, DBH in
    cm, floats to the centimetre, NaN (no value: a DBH not measured) left NaN for the writer's empty cell.

    >>> t = written_trees({"treeID": np.array([1]), "x": np.array([2.0]), "dbh": np.array([0.234]),
    ...                    "crown_base_height": np.array([np.nan])})
    >>> {k: v.tolist() for k, v in t.items()}
    {'treeID': [1], 'stem_x': [2.0], 'dbh_cm': [23.4], 'crown_base_height_m': [nan]}
    """
    out = {}
    for name, values in table.items():
        column, factor = _written_name(name)
        values = np.asarray(values)
        out[column] = values * factor if (factor is not None and values.dtype.kind == "f") else values
    return rounded(out, lengths=True)


def stem_positions(table: dict) -> np.ndarray:
    """(n, 2) stem positions of a written (or in-memory) tree table: the point geometry of trees.gpkg."""
    x, y = ("stem_x", "stem_y") if "stem_x" in table else ("x", "y")
    return np.column_stack([np.asarray(table[x], np.float64), np.asarray(table[y], np.float64)])
