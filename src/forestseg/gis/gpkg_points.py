"""The points of a GeoPackage layer (a field stem map, forestseg's ``trees.gpkg``) with their attributes, read
with the standard library's sqlite3: the positions ``evaluate`` matches."""
from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from ..core.errors import InputError

#: bytes of a GeoPackage geometry header's envelope, by the flags' envelope code (bits 1-3)
_ENVELOPE = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}


def read_gpkg_points(path, layer: str | None = None) -> dict[str, np.ndarray]:
    """``x``, ``y`` (the points' geometry) and every attribute column of a point layer, as arrays (numbers
    as float64, NULL as NaN; text as objects). `layer`: None takes the file's one point layer, or its
    ``trees`` layer when it has several."""
    path = Path(path)
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            layers = dict(con.execute("SELECT table_name, column_name FROM gpkg_geometry_columns "
                                      "WHERE upper(geometry_type_name) IN ('POINT', 'GEOMETRY')").fetchall())
            name = _layer(path, layers, layer)
            cursor = con.execute(f'SELECT * FROM "{name}"')
            columns = [d[0] for d in cursor.description]
            rows = cursor.fetchall()
        finally:
            con.close()
    except sqlite3.Error as error:
        raise InputError(f"{path}: not a GeoPackage with a point layer ({error})") from None
    geom = columns.index(layers[name])
    out = {"x": np.zeros(0), "y": np.zeros(0)}
    if rows:
        out["x"], out["y"] = _point_xy(path, [r[geom] for r in rows])
    for i, column in enumerate(columns):
        if i != geom and column.lower() not in ("fid", "x", "y"):  # the geometry is the position
            values = [r[i] for r in rows]
            numeric = all(v is None or isinstance(v, (int, float)) for v in values)
            out[column] = (np.array([np.nan if v is None else v for v in values], dtype=np.float64) if numeric
                           else np.array(values, dtype=object))
    return out


def _layer(path: Path, layers: dict, wanted: str | None) -> str:
    if wanted is not None:
        if wanted not in layers:
            raise InputError(f"{path}: no point layer {wanted!r} (point layers: {', '.join(layers) or 'none'})")
        return wanted
    if len(layers) == 1:
        return next(iter(layers))
    if "trees" in layers:
        return "trees"
    raise InputError(f"{path}: " + (f"several point layers ({', '.join(layers)}): which one is the trees?"
                                    if layers else "no point layer"))


def _point_xy(path: Path, blobs: list) -> tuple[np.ndarray, np.ndarray]:
    """x and y of GeoPackage point geometries (header 'GP', version, flags, srs_id, envelope, then WKB), the
    blobs of one layout parsed together."""
    if any(b is None for b in blobs):
        raise InputError(f"{path}: a feature has no geometry")
    x, y = np.empty(len(blobs)), np.empty(len(blobs))
    lengths = np.array([len(b) for b in blobs])
    for length in np.unique(lengths):
        rows = np.flatnonzero(lengths == length)
        raw = np.frombuffer(b"".join(blobs[i] for i in rows), dtype=np.uint8).reshape(len(rows), int(length))
        if length < 8 or (raw[:, :2] != np.frombuffer(b"GP", np.uint8)).any():
            raise InputError(f"{path}: a geometry is not a GeoPackage geometry")
        for flags in np.unique(raw[:, 3]):
            mine = raw[raw[:, 3] == flags]
            start = 8 + _ENVELOPE.get((int(flags) >> 1) & 7, -1)
            if start < 8 or flags & 0b10000 or length < start + 21:
                raise InputError(f"{path}: a geometry is empty or not a point")
            for order in np.unique(mine[:, start]):
                part = mine[mine[:, start] == order]
                kind = np.dtype("<u4" if order == 1 else ">u4")
                if (part[:, start + 1:start + 5].copy().view(kind).ravel() % 1000 != 1).any():
                    raise InputError(f"{path}: a geometry is not a point")
                coords = part[:, start + 5:start + 21].copy().view("<f8" if order == 1 else ">f8")
                at = rows[raw[:, 3] == flags][mine[:, start] == order]
                x[at], y[at] = coords[:, 0], coords[:, 1]
    return x, y
