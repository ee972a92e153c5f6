"""Tables (dicts of equal-length columns) as CSV: the one CSV format forestseg writes, and its one rounding rule."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..core.outputs import atomic_path

#: The one rounding rule of every table forestseg writes: lengths (coordinates, heights, widths, areas) to the
#: centimetre, other measures (features, shares, densities) to 4 decimals. The values are means of float32
#: fields or float32 themselves: more digits are noise (30.309999465942383).
LENGTH_DECIMALS = 2
VALUE_DECIMALS = 4


def rounded(table: dict, lengths=(), decimals: int = VALUE_DECIMALS) -> dict:
    """`table` with its float columns rounded by the rule: the columns named in `lengths` (or all, with
    ``lengths=True``) to :data:`LENGTH_DECIMALS`, the other float columns to `decimals`; -0.0 becomes 0.0.

    >>> rounded({"h": np.array([-0.001, 2.3456]), "share": np.array([0.123456, 1.0]), "n": np.array([3, 4])}, ["h"])
    {'h': array([0.  , 2.35]), 'share': array([0.1235, 1.    ]), 'n': array([3, 4])}
    """
    out = {}
    for name, values in table.items():
        values = np.asarray(values)
        if values.dtype.kind == "f":
            places = LENGTH_DECIMALS if (lengths is True or name in lengths) else decimals
            values = np.round(values.astype(np.float64), places) + 0.0  # + 0.0: no "-0.0"
        out[name] = values
    return out


def _cell(value):
    if isinstance(value, float):
        return "" if math.isnan(value) else value  # a missing value is an empty cell, as spreadsheets read it
    return value


def table_csv(table: dict, header: bool = True) -> str:
    """The CSV text of a dict of equal-length columns, the one CSV format forestseg writes: a header line
    (unless not `header`), one line per row ending in "\\n", floats at round-trip precision (:func:`rounded`
    first for the rule), NaN as an empty field, inf as the word, integers as integers."""
    import csv
    import io as text_io

    columns = [np.asarray(values).tolist() for values in table.values()]  # Python numbers: repr round-trips
    if len({len(c) for c in columns}) > 1:
        raise ValueError(f"table columns differ in length: {dict(zip(table, map(len, columns)))}")
    buffer = text_io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    if header:
        writer.writerow(list(table))
    writer.writerows([_cell(v) for v in row] for row in zip(*columns))
    return buffer.getvalue()


def write_table_csv(table: dict, path) -> Path:
    """:func:`table_csv` written to `path`, all or nothing."""
    text = table_csv(table)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8", newline="")
    return Path(path)


def write_table_parts_csv(parts, path) -> Path:
    """The tables of the iterable `parts` (the same columns in the same order; at least one, which may be
    empty) as one CSV file, written a part at a time, all or nothing."""
    columns = None
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="") as out:
        for part in parts:
            if columns is not None and list(part) != columns:
                raise ValueError(f"table parts differ in their columns: {columns} and {list(part)}")
            out.write(table_csv(part, header=columns is None))
            columns = list(part)
        if columns is None:
            raise ValueError(f"{path}: no table to write")
    return Path(path)
