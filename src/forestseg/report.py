"""Reporting and GIS outputs: CRS of LAS headers, CHM / DTM grids, GeoTIFF, GeoPackage, a self-contained
interactive 3D point viewer and the one-page HTML report.

Every function works on plain numpy arrays (or a :class:`~forestseg.cloud.PointCloud` for
:func:`write_viewer`) and every file goes through :func:`forestseg.io.atomic_path`.

The HTML pages (viewer and report) are single files with no external resource at all: figures are embedded
PNGs, the viewer's points are embedded base64 float32 arrays drawn by a small hand-written JavaScript
renderer on a 2D ``<canvas>`` (no WebGL needed), and a Content-Security-Policy forbids any network access.
They work from ``file://``, offline.

Optional dependencies, imported where used: ``pyproj`` (CRS from GeoKeys, EPSG codes of a WKT) and
``rasterio`` (GeoTIFF). The GeoPackage writer only needs the standard library's :mod:`sqlite3`.
"""
from __future__ import annotations

import base64
import datetime
import html
import io as _io
import json
import math
import re
import sqlite3
import struct
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .errors import EmptyCloudError, ForestsegError, InputError, InvalidParameterError, MissingDimensionError
from .io import atomic_path
from .raster import cell_size, chm_grid, crown_polygons, dtm_grid, grid_extent

__all__ = [
    "crs_wkt", "grid_extent", "chm_grid", "dtm_grid", "write_geotiff", "crown_polygons", "write_gpkg",
    "viewer_html", "write_viewer", "write_report", "CSP",
]

#: Content-Security-Policy of every page: nothing may be fetched; inline script/style and data: images only.
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'"

NODATA = -9999.0
PRIVATE_SRS_ID = 100000  # first srs_id used for a CRS that has no EPSG code (GeoPackage allows any)


def _require(module: str, what: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ForestsegError(f"report: {what} needs the {module} package (pip install {module})") from None


# ================================================================================================== CRS
def crs_wkt(header, horizontal: bool = False) -> str | None:
    """The coordinate reference system of a LAS header as WKT, or None when the file declares none.

    Looks, in order, for a ``WktCoordinateSystemVlr`` (LAS 1.4, returned as stored), then a
    ``GeoKeyDirectoryVlr`` (ProjectedCSTypeGeoKey 3072, else GeographicTypeGeoKey 2048: the EPSG code is
    turned into WKT with pyproj; the vertical key is ignored, grids and vectors being 2D), then liblas's
    WKT record (user id ``liblas``, record 2112) that LAS 1.2 files written by liblas/PDAL carry.

    Parameters
    ----------
    header : laspy.LasHeader or None
    horizontal : bool, default=False
        Return only the horizontal part of a compound CRS (e.g. ``NAD83(2011) / UTM zone 12N`` of
        ``... + NAVD88 height``), which has an EPSG code more often; grids and vector layers are 2D.
    """
    wkt = _header_wkt(header)
    if wkt and horizontal:
        crs = _pyproj_crs(wkt)
        if crs.is_compound and crs.sub_crs_list:
            return crs.sub_crs_list[0].to_wkt()
    return wkt


def _header_wkt(header) -> str | None:
    if header is None:
        return None
    vlrs = list(getattr(header, "vlrs", []) or []) + list(getattr(header, "evlrs", None) or [])
    for vlr in vlrs:
        if type(vlr).__name__ == "WktCoordinateSystemVlr":
            text = (vlr.string or "").strip("\x00 \r\n\t")
            if text:
                return text
    for vlr in vlrs:
        if type(vlr).__name__ == "GeoKeyDirectoryVlr":
            keys = {k.id: k.value_offset for k in vlr.geo_keys if k.tiff_tag_location == 0}
            for key in (3072, 2048):
                code = keys.get(key)
                if code and code not in (0, 32767):  # 32767: user-defined, not an EPSG code
                    pyproj = _require("pyproj", "reading the CRS from GeoTIFF keys")
                    return pyproj.CRS.from_epsg(int(code)).to_wkt()
    for vlr in vlrs:
        if getattr(vlr, "user_id", "").strip("\x00") == "liblas" and getattr(vlr, "record_id", None) == 2112:
            data = getattr(vlr, "record_data", b"") or b""
            text = data.decode("utf-8", "replace").strip("\x00 \r\n\t")
            if text:
                return text
    return None


def _pyproj_crs(wkt: str):
    pyproj = _require("pyproj", "handling coordinate reference systems")
    try:
        return pyproj.CRS.from_user_input(wkt)
    except pyproj.exceptions.CRSError as error:
        raise InputError(f"report: not a valid CRS definition ({str(error).splitlines()[0]})") from None


# ============================================================================================== GeoTIFF
def write_geotiff(path, grid: np.ndarray, xmin: float, ymax: float, cell: float, crs_wkt: str | None = None,
                  nodata: float = NODATA) -> Path:
    """Write a single-band float32 GeoTIFF (deflate-compressed) with rasterio.

    Parameters
    ----------
    path : str or Path
    grid : (rows, cols) array
        Row 0 is the northern edge; NaN and infinite cells are written as `nodata`.
    xmin, ymax : float
        North-west corner of the grid (m).
    cell : float
        Cell size (m); square cells.
    crs_wkt : str or None
        WKT (any form GDAL reads: WKT1, WKT2, PROJJSON...) or None for a raster without CRS.
    nodata : float, default=-9999.0
    """
    rasterio = _require("rasterio", "writing GeoTIFF")
    from affine import Affine  # a rasterio dependency

    cell = cell_size(cell)
    grid = np.asarray(grid)
    if grid.ndim != 2 or grid.size == 0:
        raise InputError(f"geotiff: the grid must be a non-empty 2D array, got shape {grid.shape}")
    data = np.where(np.isfinite(grid), grid, nodata).astype(np.float32)
    rows, cols = data.shape
    profile = {"driver": "GTiff", "width": cols, "height": rows, "count": 1, "dtype": "float32",
               "transform": Affine(cell, 0.0, float(xmin), 0.0, -cell, float(ymax)), "nodata": float(nodata),
               "compress": "deflate", "predictor": 3}
    if rows >= 256 and cols >= 256:
        profile.update(tiled=True, blockxsize=256, blockysize=256)
    if crs_wkt:
        try:
            profile["crs"] = rasterio.crs.CRS.from_wkt(crs_wkt)
        except Exception:  # PROJJSON, "EPSG:xxxx" and other forms GDAL understands
            profile["crs"] = rasterio.crs.CRS.from_user_input(crs_wkt)
    path = Path(path)
    with atomic_path(path) as tmp:
        with rasterio.Env(GDAL_PAM_ENABLED="NO"):  # no .aux.xml beside the temporary file
            with rasterio.open(tmp, "w", **profile) as dst:
                dst.write(data, 1)
    return path


# ============================================================================================ GeoPackage
def _srs_record(crs_wkt: str | None):
    """(srs_id, srs_name, organization, organization_coordsys_id, definition) for gpkg_spatial_ref_sys."""
    if not crs_wkt:
        return None
    crs = _pyproj_crs(crs_wkt)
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
    srs = _srs_record(crs_wkt)
    srs_id = srs[0] if srs else -1
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.unlink()  # sqlite3 must create the file itself
        con = sqlite3.connect(str(tmp))
        try:
            cur = con.cursor()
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
            for name, (columns, geoms, wkb) in tables.items():
                type_name = "POINT" if wkb == 1 else "POLYGON"
                safe = {k: v for k, v in columns.items() if k.lower() not in ("fid", "geom")}
                defs = ", ".join(f"{_sql_name(k)} {_column_type(v)}" for k, v in safe.items())
                cur.execute(f"CREATE TABLE {_sql_name(name)} (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "
                            f"geom {type_name}{', ' + defs if defs else ''})")
                blobs = [_gpkg_blob(srs_id, wkb, [g]) for g in geoms]
                values = [_python_values(v) for v in safe.values()]
                marks = ", ".join("?" * (1 + len(safe)))
                names = ", ".join(["geom", *(_sql_name(k) for k in safe)])
                cur.executemany(f"INSERT INTO {_sql_name(name)} ({names}) VALUES ({marks})",
                                zip(blobs, *values))
                if geoms:
                    allpts = np.vstack(geoms)
                    (x0, y0), (x1, y1) = allpts.min(axis=0).tolist(), allpts.max(axis=0).tolist()
                else:
                    x0 = y0 = x1 = y1 = None
                cur.execute("INSERT INTO gpkg_contents (table_name, data_type, identifier, description, min_x, "
                            "min_y, max_x, max_y, srs_id) VALUES (?, 'features', ?, '', ?, ?, ?, ?, ?)",
                            (name, name, x0, y0, x1, y1, srs_id))
                cur.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)",
                            (name, type_name, srs_id))
            con.commit()
        finally:
            con.close()
    return path


# ========================================================================================= colours
_ID_LIKE = re.compile(r"(id|class|classification|layer|label|segment|cluster|instance|species)$", re.I)


def _is_categorical(name: str, values: np.ndarray) -> bool:
    if values.dtype.kind == "b":
        return True
    if values.dtype.kind not in "iu":
        return False
    return bool(_ID_LIKE.search(name)) or len(np.unique(values[: 200_000])) <= 32


#: The continuous colour ramp (viridis stops, 0-255) of the viewer; the JavaScript gets it as data.
RAMP = ((68, 1, 84), (71, 45, 123), (59, 82, 139), (44, 114, 142), (33, 145, 140), (40, 174, 128),
        (94, 201, 98), (173, 220, 48), (253, 231, 37))


def _category_rgb(values: np.ndarray, id_like: bool = True) -> np.ndarray:
    """The one categorical palette (golden-ratio hues) as (n, 3) floats in [0, 1]; 0 is grey for id
    fields. The figures use it, and the viewer gets each category's colour from it as data."""
    v = np.asarray(values, dtype=np.float64)
    hue = np.mod(v * 0.618033988749895 + 0.13, 1.0)
    light = np.where(np.mod(v, 2) == 0, 0.50, 0.62)
    sat = 0.72
    c = (1 - np.abs(2 * light - 1)) * sat
    hp = hue * 6.0
    x = c * (1 - np.abs(np.mod(hp, 2) - 1))
    zero = np.zeros_like(c)
    sector = np.floor(hp).astype(int) % 6
    table = [(c, x, zero), (x, c, zero), (zero, c, x), (zero, x, c), (x, zero, c), (c, zero, x)]
    rgb = np.zeros((len(v), 3))
    for s, (r, g, b) in enumerate(table):
        m = sector == s
        rgb[m] = np.column_stack([r[m], g[m], b[m]])
    rgb += (light - c / 2)[:, None]
    if id_like:
        rgb[v == 0] = (0.62, 0.64, 0.68)
    return np.clip(rgb, 0, 1)


# ========================================================================================== viewer
def _b64(values: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(values, dtype="<f4").tobytes()).decode("ascii")


def _viewer_payload(xyz, fields: Mapping[str, np.ndarray], max_points: int, seed: int, color_by: str | None):
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"viewer: coordinates must have shape (n, 3), got {xyz.shape}")
    n = len(xyz)
    fields = {str(k): np.asarray(v) for k, v in fields.items()}
    for name, values in fields.items():
        if values.shape != (n,):
            raise InputError(f"viewer: field {name!r} has shape {values.shape} for {n} points")
    if color_by is not None and color_by not in fields:
        raise MissingDimensionError(f"viewer: no field {color_by!r} to colour by (fields: {', '.join(fields)})")
    max_points = int(max_points)
    if max_points < 1:
        raise InvalidParameterError(f"viewer: max_points must be an integer >= 1, got {max_points!r}")
    if n > max_points:
        index = np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))
    else:
        index = np.arange(n)
    pts = xyz[index]
    if len(pts):  # a robust extent, so that a few far outliers do not shrink the plot to a dot
        lo, hi = np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)
    else:
        lo = hi = np.zeros(3)
    centre = (lo + hi) / 2.0
    radius = float(max(np.linalg.norm(hi - lo) / 2.0 * 1.05, 1e-6))
    out_fields = []
    for name, values in fields.items():
        sub = values[index]
        if sub.dtype.kind not in "biuf":
            continue
        finite = sub[np.isfinite(sub.astype(np.float64))] if len(sub) else sub
        item = {"name": name, "kind": "category" if _is_categorical(name, sub) else "continuous",
                "idLike": bool(_ID_LIKE.search(name)), "data": _b64(sub.astype(np.float64))}
        if item["kind"] == "category":
            cats, counts = np.unique(sub, return_counts=True)
            item["categories"] = cats[np.argsort(-counts, kind="stable")][:24].astype(float).tolist()
            item["nCategories"] = int(len(cats))
            rgb = np.rint(_category_rgb(cats, bool(_ID_LIKE.search(name))) * 255).astype(np.uint8)
            item["palette"] = _b64(cats.astype(np.float64))  # category values, as the points' data
            item["paletteRGB"] = base64.b64encode(rgb.tobytes()).decode("ascii")
        if len(finite):
            lo_v, hi_v = np.percentile(finite.astype(np.float64), [2, 98]) if item["kind"] == "continuous" else \
                (float(finite.min()), float(finite.max()))
            if hi_v <= lo_v:
                lo_v, hi_v = float(finite.min()), float(finite.max()) + 1e-9
            item["lo"], item["hi"] = float(lo_v), float(hi_v)
        else:
            item["lo"], item["hi"] = 0.0, 1.0
        out_fields.append(item)
    names = [f["name"] for f in out_fields]
    if color_by is None:
        color_by = next((c for c in ("treeID", "layer", "HeightAboveGround", "z") if c in names),
                        names[0] if names else None)
    return {"xyz": _b64(pts - centre), "n": int(len(pts)), "total": int(n), "radius": radius,
            "centre": centre.tolist(), "fields": out_fields, "colorBy": color_by, "ramp": [list(c) for c in RAMP]}


_VIEWER_CSS = """
.fsv{position:relative;border-radius:8px;overflow:hidden;background:#161b24;color:#e6e9ef;
 font:13px/1.4 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif}
.fsv canvas{display:block;width:100%;background:#161b24;cursor:grab;touch-action:none}
.fsv canvas:active{cursor:grabbing}
.fsv-bar{display:flex;flex-wrap:wrap;gap:14px;align-items:center;padding:8px 12px;background:#1f2633;
 border-bottom:1px solid #2c3545}
.fsv-bar label{display:flex;gap:6px;align-items:center}
.fsv-bar select,.fsv-bar button{background:#2a3344;color:#e6e9ef;border:1px solid #3b475c;border-radius:4px;
 padding:3px 6px;font:inherit}
.fsv-info{margin-left:auto;color:#9aa4b5}
.fsv-legend{position:absolute;left:12px;bottom:10px;background:rgba(22,27,36,.82);padding:6px 9px;
 border-radius:6px;max-width:60%}
.fsv-ramp{width:180px;height:10px;border-radius:2px;margin:3px 0}
.fsv-ramp-labels{display:flex;justify-content:space-between;width:180px;color:#b8c0cc;font-size:11px}
.fsv-sw{display:inline-flex;align-items:center;gap:4px;margin:1px 8px 1px 0;font-size:11px;color:#cfd5de}
.fsv-sw i{display:inline-block;width:10px;height:10px;border-radius:2px}
.fsv-help{position:absolute;right:12px;bottom:10px;color:#7f8a9c;font-size:11px}
"""

# A small orthographic/perspective point renderer on a 2D canvas: per-pixel depth buffer in an ImageData,
# so it runs anywhere (headless, no GPU). Written for forestseg.
_VIEWER_JS = r"""
(function () {
  "use strict";
  var VIRIDIS = [[128, 128, 128], [128, 128, 128]];  // replaced by the page's ramp (forestseg.report.RAMP)
  function ramp(t) {
    if (!(t >= 0)) t = 0; if (t > 1) t = 1;
    var s = t * (VIRIDIS.length - 1), i = Math.min(Math.floor(s), VIRIDIS.length - 2), f = s - i;
    var a = VIRIDIS[i], b = VIRIDIS[i + 1];
    return [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f, a[2] + (b[2] - a[2]) * f];
  }
  function bytes(b64) {
    var bin = atob(b64), n = bin.length, u = new Uint8Array(n);
    for (var i = 0; i < n; i++) u[i] = bin.charCodeAt(i);
    return u;
  }
  function decode(b64) { return new Float32Array(bytes(b64).buffer); }
  // The colour of every category comes with the field, from Python's palette (forestseg.report).
  function palette(f) {
    if (!f.colors) {
      var vals = decode(f.palette), rgb = bytes(f.paletteRGB);
      f.colors = {};
      for (var j = 0; j < vals.length; j++) f.colors[vals[j]] = [rgb[3 * j], rgb[3 * j + 1], rgb[3 * j + 2]];
    }
    return f.colors;
  }
  function catColor(f, v) { return palette(f)[v] || [200, 200, 200]; }
  function fmt(v) {
    var a = Math.abs(v);
    return (a !== 0 && (a >= 1e5 || a < 1e-2)) ? v.toExponential(2) : (+v.toFixed(2)).toString();
  }
  function rgbCss(c) { return "rgb(" + Math.round(c[0]) + "," + Math.round(c[1]) + "," + Math.round(c[2]) + ")"; }

  function Viewer(root) {
    var data = JSON.parse(root.querySelector("script.fsv-data").textContent);
    var canvas = root.querySelector("canvas"), ctx = canvas.getContext("2d");
    var select = root.querySelector("select.fsv-field"), sizeSel = root.querySelector("select.fsv-size");
    var legend = root.querySelector(".fsv-legend"), info = root.querySelector(".fsv-info");
    var pos = decode(data.xyz), n = data.n, R = data.radius;
    if (data.ramp && data.ramp.length > 1) VIRIDIS = data.ramp;
    var fields = data.fields;
    var col = new Uint8Array(n * 3);
    var Z0 = 1.3, view = { yaw: -0.65, elev: 0.45, zoom: Z0, panX: 0, panY: 0 };
    var W = 0, H = 0, img = null, buf32 = null, depth = null, dirty = true, BG = [22, 27, 36];

    fields.forEach(function (f, k) {
      var o = document.createElement("option"); o.value = k; o.textContent = f.name; select.appendChild(o);
      if (f.name === data.colorBy) select.value = String(k);
    });
    info.textContent = n.toLocaleString("en") + (n < data.total ? " of " + data.total.toLocaleString("en") : "")
      + " points";

    function colorize() {
      var k = parseInt(select.value, 10), f = fields[k];
      legend.textContent = "";
      if (!f) { col.fill(200); return; }
      if (!f.values) f.values = decode(f.data);
      var v = f.values, i, c;
      if (f.kind === "category") {
        var cache = {};
        for (i = 0; i < n; i++) {
          c = cache[v[i]]; if (!c) c = cache[v[i]] = catColor(f, v[i]);
          col[3 * i] = c[0]; col[3 * i + 1] = c[1]; col[3 * i + 2] = c[2];
        }
        var title = document.createElement("div");
        title.textContent = f.name + " (" + f.nCategories + " values)"; legend.appendChild(title);
        var shown = f.categories.slice(0, 12).sort(function (a, b) { return a - b; });
        shown.forEach(function (val) {
          var s = document.createElement("span"), sw = document.createElement("i");
          s.className = "fsv-sw"; sw.style.background = rgbCss(catColor(f, Math.fround(val)));
          s.appendChild(sw); s.appendChild(document.createTextNode(fmt(val))); legend.appendChild(s);
        });
        if (f.nCategories > shown.length) legend.appendChild(document.createTextNode(" …"));
      } else {
        var lo = f.lo, span = (f.hi - f.lo) || 1;
        for (i = 0; i < n; i++) {
          c = ramp((v[i] - lo) / span);
          col[3 * i] = c[0]; col[3 * i + 1] = c[1]; col[3 * i + 2] = c[2];
        }
        var t = document.createElement("div"); t.textContent = f.name; legend.appendChild(t);
        var bar = document.createElement("div"); bar.className = "fsv-ramp";
        bar.style.background = "linear-gradient(to right," + VIRIDIS.map(rgbCss).join(",") + ")";
        legend.appendChild(bar);
        var labels = document.createElement("div"); labels.className = "fsv-ramp-labels";
        [f.lo, (f.lo + f.hi) / 2, f.hi].forEach(function (x) {
          var s = document.createElement("span"); s.textContent = fmt(x); labels.appendChild(s);
        });
        legend.appendChild(labels);
      }
      request();
    }

    function resize() {
      var dpr = Math.min(window.devicePixelRatio || 1, 2);
      var w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (w === W && h === H) return;
      W = canvas.width = w; H = canvas.height = h;
      img = ctx.createImageData(W, H); buf32 = new Uint32Array(img.data.buffer); depth = new Float32Array(W * H);
      request();
    }

    function draw() {
      dirty = false;
      if (!img) return;
      var bg = (255 << 24) | (BG[2] << 16) | (BG[1] << 8) | BG[0];
      buf32.fill(bg); depth.fill(Infinity);
      var cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), ce = Math.cos(view.elev), se = Math.sin(view.elev);
      var scale = view.zoom * 0.92 * Math.min(W, H) / (2 * R), dist = 3 * R;
      var ox = W / 2 + view.panX, oy = H / 2 + view.panY;
      var s = parseInt(sizeSel.value, 10) * (Math.min(window.devicePixelRatio || 1, 2) > 1.5 ? 2 : 1);
      var half = s >> 1, i, x, y, z, x1, y1, up, d, f, px, py, r, g, b, shade, packed, a, q, row, idx;
      for (i = 0; i < n; i++) {
        x = pos[3 * i]; y = pos[3 * i + 1]; z = pos[3 * i + 2];
        x1 = x * cy - y * sy; y1 = x * sy + y * cy;
        up = z * ce + y1 * se; d = y1 * ce - z * se;
        f = dist / (dist + d);
        if (f <= 0) continue;
        px = Math.round(ox + x1 * scale * f) - half; py = Math.round(oy - up * scale * f) - half;
        if (px < -s || py < -s || px >= W || py >= H) continue;
        shade = 1.08 - 0.38 * (d + R) / (2 * R);
        if (shade > 1) shade = 1; else if (shade < 0.55) shade = 0.55;
        r = col[3 * i] * shade; g = col[3 * i + 1] * shade; b = col[3 * i + 2] * shade;
        packed = (255 << 24) | ((b & 255) << 16) | ((g & 255) << 8) | (r & 255);
        for (q = 0; q < s; q++) {
          row = py + q; if (row < 0 || row >= H) continue;
          for (a = 0; a < s; a++) {
            var cx = px + a; if (cx < 0 || cx >= W) continue;
            idx = row * W + cx;
            if (d < depth[idx]) { depth[idx] = d; buf32[idx] = packed; }
          }
        }
      }
      ctx.putImageData(img, 0, 0);
    }
    function request() {
      if (dirty) return; dirty = true;
      if (window.requestAnimationFrame) window.requestAnimationFrame(draw); else setTimeout(draw, 16);
    }

    var drag = null;
    canvas.addEventListener("pointerdown", function (e) {
      drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 || e.button === 1 };
      try { canvas.setPointerCapture(e.pointerId); } catch (err) { /* synthetic or finished pointer */ }
      e.preventDefault();
    });
    canvas.addEventListener("pointermove", function (e) {
      if (!drag) return;
      var dx = e.clientX - drag.x, dy = e.clientY - drag.y, dpr = W / Math.max(canvas.clientWidth, 1);
      drag.x = e.clientX; drag.y = e.clientY;
      if (drag.pan) { view.panX += dx * dpr; view.panY += dy * dpr; }
      else {
        view.yaw += dx * 0.008;
        view.elev = Math.max(-Math.PI / 2, Math.min(Math.PI / 2, view.elev + dy * 0.008));
      }
      request();
    });
    function end() { drag = null; }
    canvas.addEventListener("pointerup", end); canvas.addEventListener("pointercancel", end);
    canvas.addEventListener("contextmenu", function (e) { e.preventDefault(); });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      view.zoom = Math.max(0.05, Math.min(200, view.zoom * Math.exp(-e.deltaY * 0.0015)));
      request();
    }, { passive: false });
    canvas.addEventListener("dblclick", function () {
      view.yaw = -0.65; view.elev = 0.45; view.zoom = Z0; view.panX = 0; view.panY = 0; request();
    });
    root.querySelectorAll("button[data-view]").forEach(function (btn) {
      btn.addEventListener("click", function () {
        var v = btn.getAttribute("data-view");
        view.panX = 0; view.panY = 0; view.zoom = Z0;
        if (v === "top") { view.yaw = 0; view.elev = Math.PI / 2; }
        else if (v === "side") { view.yaw = 0; view.elev = 0; }
        else { view.yaw = -0.65; view.elev = 0.45; }
        request();
      });
    });
    select.addEventListener("change", colorize);
    sizeSel.addEventListener("change", request);
    window.addEventListener("resize", resize);
    resize(); colorize(); draw();
  }
  function start() {
    var roots = document.querySelectorAll(".fsv");
    for (var i = 0; i < roots.length; i++) {
      try { Viewer(roots[i]); }
      catch (err) { var p = roots[i].querySelector(".fsv-info"); if (p) p.textContent = "viewer error: " + err; }
    }
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start); else start();
})();
"""


def _json_script(payload) -> str:
    text = json.dumps(payload, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _viewer_block(payload, height: str) -> str:
    return (f'<div class="fsv"><div class="fsv-bar"><label>colour by <select class="fsv-field"></select></label>'
            '<label>point size <select class="fsv-size"><option value="1">1</option>'
            '<option value="2" selected>2</option><option value="3">3</option><option value="4">4</option>'
            '</select></label><span><button type="button" data-view="persp">3D</button> '
            '<button type="button" data-view="top">top</button> <button type="button" data-view="side">side'
            '</button></span><span class="fsv-info"></span></div>'
            f'<canvas style="height:{height}"></canvas><div class="fsv-legend"></div>'
            '<div class="fsv-help">drag: rotate · shift-drag: pan · wheel: zoom · double-click: reset</div>'
            f'<script type="application/json" class="fsv-data">{_json_script(payload)}</script></div>')


def _page(title: str, body: str, css: str) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{html.escape(title)}</title><style>{css}{_VIEWER_CSS}</style></head>\n<body>{body}"
            f"<script>{_VIEWER_JS}</script></body></html>\n")


def viewer_html(xyz: np.ndarray, fields: Mapping[str, np.ndarray], title: str = "forestseg point viewer",
                max_points: int = 200_000, seed: int = 0, color_by: str | None = None) -> str:
    """A self-contained HTML page with an interactive 3D view of the points.

    Parameters
    ----------
    xyz : (n, 3) array
    fields : dict of str -> (n,) numeric array
        Fields to colour by. Integer fields named like ids or classes (``treeID``, ``layer``,
        ``classification``...) or with <= 32 distinct values get a categorical palette (0 grey for ids);
        the others a continuous colour map over their 2-98 % range.
    title : str
    max_points : int, default=200000
        At most this many points, drawn uniformly without replacement with `seed` (deterministic).
    seed : int, default=0
    color_by : str, optional
        Initial field; default ``treeID``, ``layer``, ``HeightAboveGround`` or ``z``, the first present.

    Coordinates are centred and embedded as base64 float32; nothing is loaded from anywhere.
    """
    payload = _viewer_payload(xyz, fields, max_points, seed, color_by)
    css = ("html,body{margin:0;height:100%;background:#10141b;color:#e6e9ef;font:14px system-ui,sans-serif}"
           "h1{font-size:17px;font-weight:600;margin:0;padding:10px 14px}")
    body = f"<h1>{html.escape(title)}</h1>" + _viewer_block(payload, "calc(100vh - 100px)")
    return _page(title, body, css)


def _cloud_fields(cloud) -> dict[str, np.ndarray]:
    fields = {name: np.asarray(v) for name, v in cloud.attrs.items()
              if np.asarray(v).ndim == 1 and np.asarray(v).dtype.kind in "biuf"}
    fields["z"] = cloud.xyz[:, 2]
    return fields


def write_viewer(cloud, path, color_by: str | None = None, *, title: str | None = None,
                 max_points: int = 200_000, seed: int = 0) -> Path:
    """Write :func:`viewer_html` for a PointCloud: its numeric fields plus ``z`` can colour the points.

    An unknown `color_by` raises :class:`~forestseg.errors.MissingDimensionError` listing the fields.
    """
    fields = _cloud_fields(cloud)
    if color_by is not None and color_by not in fields:
        raise MissingDimensionError(f"viewer: no field {color_by!r} to colour by (fields: {', '.join(fields)})")
    page = viewer_html(cloud.xyz, fields, title or f"forestseg · {Path(str(cloud.source)).name}",
                       max_points=max_points, seed=seed, color_by=color_by)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path


# ========================================================================================== report
_REPORT_CSS = """
:root{--fg:#1f2430;--muted:#667085;--line:#e4e7ec;--card:#fff;--bg:#f4f6f9;--accent:#2f6f4f}
*{box-sizing:border-box}
body{margin:0;background:var(--bg);color:var(--fg);font:14px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif}
header{background:#1f3b2d;color:#fff;padding:18px 32px}
header h1{margin:0;font-size:22px;font-weight:600}
header p{margin:4px 0 0;color:#c9d9cf;font-size:13px}
main{max-width:1240px;margin:0 auto;padding:18px 24px 40px}
section{background:var(--card);border:1px solid var(--line);border-radius:10px;padding:16px 20px;margin:0 0 18px}
h2{font-size:16px;margin:0 0 10px;color:var(--accent)}
h3{font-size:13px;margin:6px 0 6px;color:var(--muted);text-transform:uppercase;letter-spacing:.04em}
.grid{display:grid;grid-template-columns:repeat(auto-fit,minmax(260px,1fr));gap:16px}
table{border-collapse:collapse;width:100%;font-size:13px}
td,th{padding:3px 8px;border-bottom:1px solid var(--line);text-align:left;vertical-align:top}
th{color:var(--muted);font-weight:600}
td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
tr:last-child td{border-bottom:none}
.kv td:first-child{color:var(--muted);word-break:break-word}
.kv td:last-child{word-break:break-all;text-align:right}
.scroll{max-height:320px;overflow:auto;border:1px solid var(--line);border-radius:6px}
.scroll th{position:sticky;top:0;background:#f8f9fb}
figure{margin:0;text-align:center}
figure img{max-width:100%;height:auto}
figcaption{color:var(--muted);font-size:12px;margin-top:4px}
.muted{color:var(--muted)}
.two{display:grid;grid-template-columns:minmax(0,1.15fr) minmax(0,1fr);gap:16px;align-items:start}
@media (max-width:900px){.two{grid-template-columns:1fr}}
details summary{cursor:pointer;color:var(--accent);margin:8px 0}
.pill{display:inline-block;background:#eef4f0;color:var(--accent);border-radius:12px;padding:2px 10px;
 margin:0 6px 6px 0;font-size:12px}
footer{color:var(--muted);font-size:12px;text-align:center;margin-top:10px}
"""


def _esc(value) -> str:
    return html.escape(str(value))


def _num(value, digits: int = 3) -> str:
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}"
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) >= 1e6 or abs(v) < 10 ** -digits):
            return f"{v:.{digits}g}"
        return f"{v:,.{digits}f}".rstrip("0").rstrip(".") if v != int(v) else f"{v:,.0f}"
    return str(value)


def _flatten(d: Mapping, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.extend(_flatten(value, name + "."))
        else:
            out.append((name, value))
    return out


def _cell_value(value) -> tuple[str, bool]:
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
        return _num(value), True
    if isinstance(value, (list, tuple)):
        return ", ".join(_num(v) if isinstance(v, (int, float, np.number)) else str(v) for v in value), False
    if isinstance(value, np.ndarray):
        return np.array2string(value, precision=3, threshold=12), False
    return str(value), False


def _kv_table(d: Mapping | None, unit: str = "") -> str:
    if not d:
        return '<p class="muted">none</p>'
    rows = []
    for key, value in _flatten(d):
        text, numeric = _cell_value(value)
        if unit and numeric:
            text += f" {unit}"
        rows.append(f'<tr><td>{_esc(key)}</td><td{" class=num" if numeric else ""}>{_esc(text)}</td></tr>')
    return f'<table class="kv">{"".join(rows)}</table>'


def _columns_table(table: Mapping[str, np.ndarray], max_rows: int = 2000) -> str:
    names = list(table)
    if not names:
        return ""
    n = len(np.asarray(table[names[0]]))
    head = "".join(f"<th>{_esc(k)}</th>" for k in names)
    cols = [np.asarray(table[k]) for k in names]
    body = []
    for i in range(min(n, max_rows)):
        cells = []
        for c in cols:
            v = c[i]
            if c.dtype.kind == "f":
                cells.append(f'<td class="num">{float(v):.2f}</td>' if math.isfinite(float(v)) else "<td></td>")
            elif c.dtype.kind in "iub":
                cells.append(f'<td class="num">{int(v)}</td>')
            else:
                cells.append(f"<td>{_esc(v)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    more = f'<p class="muted">first {max_rows} of {n} rows</p>' if n > max_rows else ""
    return f'<div class="scroll"><table><tr>{head}</tr>{"".join(body)}</table></div>{more}'


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _img(fig, caption: str = "", dpi: int = 100) -> str:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    w = int(round(fig.get_figwidth() * dpi))
    cap = f"<figcaption>{_esc(caption)}</figcaption>" if caption else ""
    return (f'<figure><img alt="{_esc(caption or "figure")}" style="width:{w}px" '
            f'src="data:image/png;base64,{data}">{cap}</figure>')


def _plain_axes(ax):
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.tick_params(labelsize=8)
    for label in ax.get_xticklabels():
        label.set_rotation(0)


def _chm_background(ax, chm, fig, alpha: float = 1.0):
    grid, xmin, ymax, cell = chm
    grid = np.asarray(grid, dtype=np.float64)
    grid = np.where(np.isfinite(grid) & (grid > NODATA + 1), grid, np.nan)
    rows, cols = grid.shape
    finite = grid[np.isfinite(grid)]
    vmax = float(np.percentile(finite, 99.5)) if len(finite) else 1.0  # outliers do not wash out the map
    image = ax.imshow(grid, extent=(xmin, xmin + cols * cell, ymax - rows * cell, ymax), cmap="Greys",
                      interpolation="nearest", origin="upper", vmin=0.0, vmax=max(vmax, 1e-6) * 1.25, alpha=alpha)
    bar = fig.colorbar(image, ax=ax, shrink=0.75, pad=0.01)
    bar.set_label("canopy height [m]", fontsize=8)
    bar.ax.tick_params(labelsize=8)


def _top_view(chm, trees, crowns) -> str:
    fig = _figure(7.6, 6.4)
    ax = fig.subplots()
    if chm is not None:
        _chm_background(ax, chm, fig)
    if crowns:
        from matplotlib.collections import PolyCollection

        ids = np.array(list(crowns.keys()))
        colours = _category_rgb(ids)
        polys = PolyCollection([np.asarray(r) for r in crowns.values()], facecolors=np.column_stack(
            [colours, np.full(len(ids), 0.35)]), edgecolors=colours, linewidths=1.0)
        ax.add_collection(polys)
        ax.autoscale_view()
    if trees is not None and len(trees.get("treeID", [])):
        ids = np.asarray(trees["treeID"])
        colours = _category_rgb(ids)
        ax.scatter(trees["x"], trees["y"], s=22, c=colours, edgecolors="black", linewidths=0.6, zorder=3)
        if "apex_x" in trees and "apex_y" in trees:
            ax.scatter(trees["apex_x"], trees["apex_y"], s=14, marker="+", c="white", linewidths=0.9, zorder=4)
        if len(ids) <= 80:
            for t, x, y in zip(ids.tolist(), np.asarray(trees["x"]).tolist(), np.asarray(trees["y"]).tolist()):
                ax.annotate(str(t), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6.5, zorder=5,
                            color="#102030")
    _plain_axes(ax)
    ax.set_title("Trees over the canopy height model", fontsize=10)
    return _img(fig, "Crowns (convex hulls, filled) and stem positions (dots) coloured by tree id, apexes (+), "
                "over the CHM (darker: taller).")


def _histograms(trees) -> str:
    fig = _figure(4.8, 5.4)
    axes = fig.subplots(2, 1)
    for ax, key, label in zip(axes, ("height", "crown_area"), ("tree height [m]", "crown area [m²]")):
        values = np.asarray(trees.get(key, []), dtype=np.float64)
        values = values[np.isfinite(values)]
        if len(values):
            ax.hist(values, bins=min(30, max(5, int(np.sqrt(len(values))) * 2)), color="#3d8a5f",
                    edgecolor="white")
            ax.axvline(np.median(values), color="#b5462f", lw=1.2, ls="--", label=f"median {np.median(values):.1f}")
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, "not computed", ha="center", va="center", transform=ax.transAxes, color="grey")
        ax.set_xlabel(label, fontsize=9)
        ax.set_ylabel("trees", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    return _img(fig, "Distributions of tree height and crown area.")


def _loss_figure(loss) -> str:
    values = np.asarray(loss, dtype=np.float64)
    fig = _figure(6.0, 3.0)
    ax = fig.subplots()
    ax.plot(np.arange(1, len(values) + 1), values, color="#2f6f9f", lw=1.4)
    if np.all(values[np.isfinite(values)] > 0) and np.nanmax(values) / max(np.nanmin(values), 1e-300) > 20:
        ax.set_yscale("log")
    ax.set_xlabel("epoch", fontsize=9)
    ax.set_ylabel("loss", fontsize=9)
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=8)
    ax.set_title(f"Autoencoder training loss (final {values[-1]:.4g})", fontsize=10)
    return _img(fig)


def _evaluation_map(evaluation, chm) -> str | None:
    keys = ("matched_xy", "missed_xy", "false_xy")
    if not any(evaluation.get(k) is not None and len(evaluation.get(k)) for k in keys):
        return None
    fig = _figure(7.0, 6.4)
    ax = fig.subplots()
    if chm is not None:
        _chm_background(ax, chm, fig, alpha=0.45)
    styles = {"matched_xy": ("matched", "o", "#2e9e57"), "missed_xy": ("missed (false negative)", "x", "#d1352b"),
              "false_xy": ("false positive", "^", "#f09a1a")}
    for key in keys:
        pts = evaluation.get(key)
        if pts is None or not len(pts):
            continue
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        label, marker, colour = styles[key]
        edge = "black" if marker != "x" else None
        ax.scatter(pts[:, 0], pts[:, 1], marker=marker, s=60, c=colour, edgecolors=edge, linewidths=0.8 if edge
                   else 2.2, label=f"{label}: {len(pts)}", zorder=3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=8, frameon=False)
    _plain_axes(ax)
    ax.set_title("Detection against the reference trees", fontsize=10)
    return _img(fig)


def _section(sid: str, title: str, content: str | None) -> str:
    body = content if content else '<p class="muted">not computed</p>'
    return f'<section id="{sid}"><h2>{_esc(title)}</h2>{body}</section>'


def _inputs_html(inputs) -> str:
    if not inputs:
        return '<p class="muted">none</p>'
    if isinstance(inputs, Mapping):
        return _kv_table(inputs)
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    return "<table>" + "".join(f"<tr><td>{_esc(p)}</td></tr>" for p in inputs) + "</table>"


def _trees_summary(trees) -> str:
    n = len(np.asarray(trees.get("treeID", [])))
    pills = [f"{n:,} trees"]
    for key, label, unit in (("height", "height", "m"), ("crown_area", "crown area", "m²"),
                             ("crown_diameter", "crown diameter", "m")):
        if key in trees and n:
            v = np.asarray(trees[key], dtype=np.float64)
            v = v[np.isfinite(v)]
            if len(v):
                pills.append(f"{label}: median {np.median(v):.1f} {unit} (range {v.min():.1f}–{v.max():.1f})")
    return "".join(f'<span class="pill">{_esc(p)}</span>' for p in pills)


def write_report(path, *, title: str = "forestseg report", inputs=None, params: Mapping | None = None,
                 timings: Mapping | None = None, counts: Mapping | None = None, chm=None, trees=None,
                 crowns=None, layers_result=None, loss_curve: Sequence[float] | None = None,
                 evaluation: Mapping | None = None, cloud_view=None, max_points: int = 150_000,
                 seed: int = 0) -> Path:
    """Write the one-page, self-contained HTML report of a run.

    Parameters
    ----------
    path : str or Path
    title : str
    inputs : list of paths, or dict
        The input files (or a name -> value mapping).
    params, timings, counts : dict
        Resolved parameters (nested dicts become dotted names), step durations in seconds, counts (points,
        ground points, trees...).
    chm : (grid, xmin, ymax, cell), optional
        Canopy height model (:func:`chm_grid`), the background of the tree and evaluation maps.
    trees : dict of str -> array, optional
        Per-tree table (:func:`forestseg.trees.tree_table`: treeID, x, y, apex_x, apex_y, height,
        crown_area...).
    crowns : dict of int -> ring, optional
        Crown polygons (:func:`crown_polygons`).
    layers_result : LayersResult, optional
        Vegetation layers: height profiles with the layer borders (:func:`forestseg.layers.profile_figure`).
    loss_curve : list of float, optional
        The autoencoder's training loss per epoch.
    evaluation : dict, optional
        ``table`` (dict of metrics, may be nested) and optional ``matched_xy``, ``missed_xy``, ``false_xy``
        (n, 2) arrays of tree positions.
    cloud_view : (xyz, fields), optional
        Points and fields of the interactive 3D viewer (as :func:`viewer_html`).
    max_points, seed : int
        Subsampling of the viewer's points.

    Sections without data say "not computed". The page loads nothing from the network (CSP
    ``default-src 'none'``).
    """
    from . import __version__

    created = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts = [f"<header><h1>{_esc(title)}</h1><p>forestseg {_esc(__version__)} · {created}</p></header><main>"]

    total = sum(float(v) for v in (timings or {}).values() if isinstance(v, (int, float, np.number)))
    timings_rows = dict(timings or {})
    if timings_rows:
        timings_rows["total"] = total
    parts.append('<section id="run"><h2>Run</h2><div class="grid">'
                 f"<div><h3>Inputs</h3>{_inputs_html(inputs)}</div>"
                 f"<div><h3>Counts</h3>{_kv_table(counts)}</div>"
                 f"<div><h3>Timings</h3>{_kv_table(timings_rows, 's')}</div></div>"
                 f"<h3>Parameters</h3>{_kv_table(params)}</section>")

    if cloud_view is not None:
        xyz, fields = cloud_view
        payload = _viewer_payload(xyz, fields, max_points, seed, None)
        parts.append(_section("viewer", "3D point cloud", _viewer_block(payload, "620px")))
    else:
        parts.append(_section("viewer", "3D point cloud", None))

    if trees is not None or crowns or chm is not None:
        content = ""
        if trees is not None:
            content += f"<p>{_trees_summary(trees)}</p>"
        top = _top_view(chm, trees, crowns)
        if trees is not None and len(np.asarray(trees.get("treeID", []))):
            content += f'<div class="two"><div>{top}</div><div>{_histograms(trees)}'
            content += f"<details><summary>Tree table</summary>{_columns_table(trees)}</details></div></div>"
        else:
            content += top
        parts.append(_section("trees", "Trees", content))
    else:
        parts.append(_section("trees", "Trees", None))

    if layers_result is not None:
        from .layers import profile_figure

        content = _img(profile_figure(layers_result), "Height profiles of the metrics; solid: fixed borders, "
                       "dashed: detected borders.", dpi=90)
        fixed = ", ".join(f"{b:g} m" for b in layers_result.borders_fixed)
        found = ", ".join(f"{b:.2f} m" for b in layers_result.borders_detected) or "none"
        content = f'<p><span class="pill">fixed borders: {_esc(fixed)}</span><span class="pill">' \
                  f"detected borders: {_esc(found)}</span></p>" + content
        if layers_result.layers:
            content += f"<h3>Layers</h3>{_columns_table(layers_result.layers)}"
        parts.append(_section("layers", "Vegetation layers", content))
    else:
        parts.append(_section("layers", "Vegetation layers", None))

    if loss_curve is not None and len(loss_curve):
        parts.append(_section("training", "Autoencoder training", _loss_figure(loss_curve)))
    else:
        parts.append(_section("training", "Autoencoder training", None))

    if evaluation:
        table = evaluation.get("table") or {}
        figure = _evaluation_map(evaluation, chm)
        content = f'<div class="two"><div>{figure}</div><div>{_kv_table(table)}</div></div>' if figure \
            else _kv_table(table)
        parts.append(_section("evaluation", "Evaluation", content))
    else:
        parts.append(_section("evaluation", "Evaluation", None))

    parts.append("<footer>Self-contained report: no external resources are loaded.</footer></main>")
    page = _page(title, "".join(parts), _REPORT_CSS)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path
