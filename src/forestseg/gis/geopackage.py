"""A GeoPackage writer (OGC GeoPackage 1.2) on the standard library's sqlite3: attribute tables, points and
polygons (tree positions, crown outlines), written all or nothing."""
from __future__ import annotations

import math
import sqlite3
import struct
from pathlib import Path
from typing import Mapping

import numpy as np

from ..core.outputs import atomic_path
from ..core.errors import InputError
from .crs import pyproj_crs

__all__ = ["write_gpkg", "GeoPackageWriter", "PRIVATE_SRS_ID"]

PRIVATE_SRS_ID = 100000  # first srs_id used for a CRS that has no EPSG code (GeoPackage allows any)


def _srs_record(crs_wkt: str | None):
    """(srs_id, srs_name, organization, organization_coordsys_id, definition) for gpkg_spatial_ref_sys."""
    if not crs_wkt:
        return None
    crs = pyproj_crs(crs_wkt)
    code = crs.to_epsg()
    try:
        definition = crs.to_wkt("WKT1_GDAL") or crs_wkt
    except Exception:  # CRSs WKT1 cannot express
        definition = crs_wkt
    if code:
        return int(code), crs.name, "EPSG", int(code), definition
    return PRIVATE_SRS_ID, crs.name or "unnamed", "NONE", PRIVATE_SRS_ID, definition


_WGS84_WKT1 = ('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
               'AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",'
               '0.0174532925199433,AUTHORITY["EPSG","9122"]],AXIS["Latitude",NORTH],AXIS["Longitude",EAST],'
               'AUTHORITY["EPSG","4326"]]')


def _gpkg_blob(srs_id: int, wkb_type: int, rings: list[np.ndarray]) -> bytes:
    """GeoPackage geometry: header ('GP', version 0, flags = little-endian + xy envelope, srs_id,
    envelope minx maxx miny maxy) then little-endian WKB (1 = Point, 3 = Polygon)."""
    allpts = np.vstack(rings)
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    head = b"GP" + struct.pack("<BBi4d", 0, 0b00000011, srs_id, lo[0], hi[0], lo[1], hi[1])
    if wkb_type == 1:
        body = struct.pack("<BI2d", 1, 1, float(allpts[0, 0]), float(allpts[0, 1]))
    else:
        parts = [struct.pack("<BII", 1, 3, len(rings))]
        for ring in rings:
            parts.append(struct.pack("<I", len(ring)))
            parts.append(np.ascontiguousarray(ring, dtype="<f8").tobytes())
        body = b"".join(parts)
    return head + body


def _sql_name(name: str) -> str:
    return '"' + str(name).replace('"', '""') + '"'


def _column_type(values: np.ndarray) -> str:
    kind = values.dtype.kind
    return {"b": "BOOLEAN", "i": "INTEGER", "u": "INTEGER", "f": "REAL"}.get(kind, "TEXT")


def _python_values(values: np.ndarray) -> list:
    kind = values.dtype.kind
    if kind == "f":
        return [None if not math.isfinite(v) else v for v in values.astype(np.float64).tolist()]
    if kind in "iub":
        return values.astype(np.int64).tolist()
    return [str(v) for v in values.tolist()]


def _layer_table(name: str, layer) -> tuple[dict[str, np.ndarray], list[np.ndarray], int]:
    """Normalise one layer to (attribute columns, geometries, WKB type)."""
    if isinstance(layer, Mapping) and layer and all(isinstance(k, (int, np.integer)) for k in layer):
        layer = {"treeID": np.array(list(layer.keys()), dtype=np.int64), "geometry": list(layer.values())}
    if not isinstance(layer, Mapping):
        raise InputError(f"gpkg: layer {name!r} must be a dict of columns or of tree id -> ring")
    columns = {k: v for k, v in layer.items() if k != "geometry"}
    if "geometry" in layer:
        geometry = layer["geometry"]
    elif "x" in layer and "y" in layer:
        geometry = np.column_stack([np.asarray(layer["x"], float), np.asarray(layer["y"], float)])
    else:
        raise InputError(f"gpkg: layer {name!r} has no 'geometry' column and no 'x', 'y' columns")
    if isinstance(geometry, np.ndarray) and geometry.ndim == 2 and geometry.shape[1] == 2:
        geoms, wkb = [geometry[i:i + 1].astype(np.float64) for i in range(len(geometry))], 1
    else:
        geoms, wkb = [np.asarray(g, dtype=np.float64).reshape(-1, 2) for g in geometry], 3
        for i, ring in enumerate(geoms):
            if len(ring) < 3:
                raise InputError(f"gpkg: layer {name!r}, feature {i}: a polygon ring needs >= 3 vertices")
            if not np.array_equal(ring[0], ring[-1]):
                geoms[i] = np.vstack([ring, ring[:1]])
    columns = {k: np.asarray(v) for k, v in columns.items()}
    for key, values in columns.items():
        if values.ndim != 1 or len(values) != len(geoms):
            raise InputError(f"gpkg: layer {name!r}: column {key!r} has {values.shape} values for "
                             f"{len(geoms)} features")
    return columns, geoms, wkb


def write_gpkg(path, layers: Mapping[str, object], crs_wkt: str | None = None) -> Path:
    """Write vector layers to a GeoPackage 1.2 file, with the standard library's sqlite3.

    Parameters
    ----------
    path : str or Path
    layers : dict of layer name -> layer
        A layer is either a table (dict of column -> 1D array, one row per feature) with a ``geometry``
        column -- an (n, 2) array of points, or a list of (k, 2) polygon rings -- or, without it, ``x`` and
        ``y`` columns (points, e.g. :func:`forestseg.trees.tree_table`); or a dict of tree id -> ring (e.g.
        :func:`crown_polygons`), written as polygons with a ``treeID`` column. Typical:
        ``{"trees": tree_table(...), "crowns": crown_polygons(...)}``.
    crs_wkt : str or None
        The layers' CRS. Its EPSG code (pyproj ``to_epsg``) is the ``srs_id`` when it has one, else the
        private id 100000; the definition is stored as WKT1 (GDAL flavour). None: srs_id -1 (undefined
        Cartesian).
    """
    tables = {str(name): _layer_table(str(name), layer) for name, layer in layers.items()}
    with GeoPackageWriter(path, crs_wkt) as gpkg:
        for name, table in tables.items():
            gpkg._append_table(name, *table)
    return Path(path)


class GeoPackageWriter:
    """A GeoPackage written a part at a time: ``append(name, layer)`` (a layer as :func:`write_gpkg` takes it)
    adds features to layer `name`, creating it with the first part's columns. Used as a context manager: the
    file appears when the block ends without an error, else not at all. Holds one part, not the layers."""

    def __init__(self, path, crs_wkt: str | None = None):
        self.path, self.crs_wkt = Path(path), crs_wkt
        self._extents: dict[str, list] = {}

    def __enter__(self) -> "GeoPackageWriter":
        srs = _srs_record(self.crs_wkt)
        self.srs_id = srs[0] if srs else -1
        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        self._con = None
        try:
            tmp.unlink()  # sqlite3 must create the file itself
            self._con = sqlite3.connect(str(tmp))
            self._create_metadata(srs)
        except BaseException as failure:  # the temporary file goes too, as from a failed block
            if self._con is not None:
                self._con.close()
            self._atomic.__exit__(type(failure), failure, failure.__traceback__)
            raise
        return self

    def _create_metadata(self, srs) -> None:
        """The GeoPackage's own tables: its reference systems, contents and geometry columns."""
        cur = self._con.cursor()
        cur.execute("PRAGMA application_id = 1196444487")  # 'GPKG'
        cur.execute("PRAGMA user_version = 10200")
        cur.execute("""CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL
            PRIMARY KEY, organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL,
            definition TEXT NOT NULL, description TEXT)""")
        rows = [("WGS 84 geodetic", 4326, "EPSG", 4326, _WGS84_WKT1, "longitude/latitude on WGS 84"),
                ("Undefined Cartesian SRS", -1, "NONE", -1, "undefined", "undefined Cartesian coordinate system"),
                ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate system")]
        if srs:
            rows = [r for r in rows if r[1] != srs[0]] + [(srs[1], srs[0], srs[2], srs[3], srs[4], None)]
        cur.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)", rows)
        cur.execute("""CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT
            NULL, identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL DEFAULT
            (strftime('%Y-%m-%dT%H:%M:%fZ','now')), min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE,
            srs_id INTEGER, CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES
            gpkg_spatial_ref_sys(srs_id))""")
        cur.execute("""CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT
            NULL, geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT
            NOT NULL, CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name), CONSTRAINT
            uk_gc_table_name UNIQUE (table_name), CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES
            gpkg_contents(table_name), CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES
            gpkg_spatial_ref_sys (srs_id))""")

    def append(self, name: str, layer) -> None:
        self._append_table(str(name), *_layer_table(str(name), layer))

    def _append_table(self, name: str, columns: dict, geoms: list, wkb: int) -> None:
        cur = self._con.cursor()
        safe = {k: v for k, v in columns.items() if k.lower() not in ("fid", "geom")}
        type_name = "POINT" if wkb == 1 else "POLYGON"
        if name not in self._extents:
            defs = ", ".join(f"{_sql_name(k)} {_column_type(v)}" for k, v in safe.items())
            cur.execute(f"CREATE TABLE {_sql_name(name)} (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "
                        f"geom {type_name}{', ' + defs if defs else ''})")
            cur.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, description, srs_id) "
                        "VALUES (?, 'features', ?, '', ?)", (name, name, self.srs_id))
            cur.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)",
                        (name, type_name, self.srs_id))
            self._extents[name] = [np.inf, np.inf, -np.inf, -np.inf]
        blobs = [_gpkg_blob(self.srs_id, wkb, [g]) for g in geoms]
        values = [_python_values(v) for v in safe.values()]
        marks = ", ".join("?" * (1 + len(safe)))
        names = ", ".join(["geom", *(_sql_name(k) for k in safe)])
        cur.executemany(f"INSERT INTO {_sql_name(name)} ({names}) VALUES ({marks})", zip(blobs, *values))
        if geoms:
            allpts = np.vstack(geoms)
            lo, hi = allpts.min(axis=0), allpts.max(axis=0)
            box = self._extents[name]
            self._extents[name] = [min(box[0], lo[0]), min(box[1], lo[1]), max(box[2], hi[0]), max(box[3], hi[1])]

    def __exit__(self, kind, error, trace):
        if kind is None:
            try:
                cur = self._con.cursor()
                for name, box in self._extents.items():
                    box = [float(v) for v in box] if np.isfinite(box[0]) else [None] * 4
                    cur.execute("UPDATE gpkg_contents SET min_x = ?, min_y = ?, max_x = ?, max_y = ? "
                                "WHERE table_name = ?", (*box, name))
                self._con.commit()
            except BaseException as failure:  # no half-written file
                kind, error, trace = type(failure), failure, failure.__traceback__
        self._con.close()
        return self._atomic.__exit__(kind, error, trace)
