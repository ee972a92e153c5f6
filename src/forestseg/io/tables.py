"""Tables (dicts of equal-length columns) as CSV: the one CSV format forestseg writes."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.outputs import atomic_path


def table_csv(table: dict) -> str:
    """The CSV text of a dict of equal-length columns, the one CSV format forestseg writes: a header line,
    one line per row ending in "\\n", floats at full (round-trip) precision (nan, inf as words), integers
    as integers. Round before for fewer digits."""
    import csv
    import io as text_io

    columns = [np.asarray(values).tolist() for values in table.values()]  # Python numbers: repr round-trips
    if len({len(c) for c in columns}) > 1:
        raise ValueError(f"table columns differ in length: {dict(zip(table, map(len, columns)))}")
    buffer = text_io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(list(table))
    writer.writerows(zip(*columns))
    return buffer.getvalue()


def write_table_csv(table: dict, path) -> Path:
    """:func:`table_csv` written to `path`, all or nothing."""
    text = table_csv(table)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8", newline="")
    return Path(path)
