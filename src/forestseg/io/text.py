"""x y z text and CSV point files: an optional header line of names, x, y, z first."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..core.cloud import PointCloud
from ..core.errors import InputError
from .names import standard_fields


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _unique(names: list[str], path) -> list[str]:
    """Header names made unique (a repeated name would drop a column), with a warning for each renamed."""
    import logging

    seen = {"x", "y", "z", *names[:3]}
    out = names[:3]
    for name in names[3:]:
        new, number = name, 1
        while new in seen:
            number += 1
            new = f"{name}_{number}"
        if new != name:
            logging.getLogger(__name__).warning("%s: column %r appears more than once: renamed %r", path, name, new)
        seen.add(new)
        out.append(new)
    return out


#: Leica PTS columns after x y z (CloudCompare reads them so): intensity, then the colour when present.
PTS_FIELDS = {4: ["intensity"], 7: ["intensity", "red", "green", "blue"]}


def read_text(path: Path) -> PointCloud:
    with open(path, "r", errors="replace", encoding="utf-8-sig") as handle:  # a spreadsheet's byte order mark
        first = handle.readline()
        second = handle.readline() if len(first.split()) == 1 else ""
    delimiter = "," if "," in first else (";" if ";" in first else None)
    tokens = [t.strip() for t in (first.split(delimiter) if delimiter else first.split())]
    if tokens and tokens[0].startswith(("//", "#")):  # CloudCompare's "//X,Y,Z,..." column titles
        tokens[0] = tokens[0].lstrip("/#").strip()
    # a PTS file opens with its point count on a line of its own
    count_line = len(tokens) == 1 and tokens[0].isdigit() and len(second.split()) >= 3
    has_names = bool(tokens) and not count_line and not all(_is_number(t) for t in tokens if t)
    if count_line:
        delimiter = "," if "," in second else (";" if ";" in second else None)
    try:
        data = np.loadtxt(path, delimiter=delimiter, skiprows=int(has_names or count_line), ndmin=2,
                          dtype=np.float64, encoding="utf-8-sig")
    except ValueError as error:
        raise InputError(f"{path}: not a point-cloud text file ({str(error).splitlines()[0]})") from None
    if data.size == 0:
        raise InputError(f"{path}: the file holds no points")
    if data.shape[1] < 3:
        raise InputError(f"{path}: needs at least 3 columns (x y z), found {data.shape[1]}")
    if has_names:
        names = [re.sub(r"\W", "_", t) or f"field_{i}" for i, t in enumerate(tokens)]
        if [n.lower() for n in names[:3]] != ["x", "y", "z"]:
            raise InputError(f"{path}: the first three columns must be x, y, z (found {', '.join(names[:3])})")
        if len(names) != data.shape[1]:  # a column without a name, or a name without a column
            raise InputError(f"{path}: the header names {len(names)} columns, the rows have {data.shape[1]}")
        names = _unique(names, path)
    elif Path(path).suffix.lower() == ".pts" and data.shape[1] in PTS_FIELDS:
        names = ["x", "y", "z"] + PTS_FIELDS[data.shape[1]]
    else:
        names = ["x", "y", "z"] + [f"field_{i}" for i in range(3, data.shape[1])]
    attrs = standard_fields({name: data[:, i].copy() for i, name in enumerate(names) if i >= 3})
    return PointCloud(data[:, :3], attrs, None, str(path))


def write_text(cloud: PointCloud, tmp: Path) -> None:
    names = cloud.field_names()
    columns = [cloud.xyz] + [np.asarray(cloud.attrs[n]).reshape(-1, 1) for n in cloud.attrs]
    data = np.hstack([c.astype(np.float64) for c in columns]) if len(cloud) else np.zeros((0, len(names)))
    delimiter = "," if tmp.suffix.lower() == ".csv" else " "
    formats = ["%.6f"] * 3 + [("%d" if cloud.attrs[n].dtype.kind in "iub" else "%.9g") for n in cloud.attrs]
    np.savetxt(tmp, data, fmt=formats, delimiter=delimiter, header=delimiter.join(names), comments="")
