"""Coordinate reference systems of LAS headers, as pyproj CRSs and WKT.

laspy's ``LasHeader.parse_crs`` reads the LAS 1.4 WKT record and, else, the GeoTIFF keys (EPSG codes of the
projected, else geographic CRS); the WKT record that liblas and PDAL put in LAS 1.2 files (user id
``liblas``, record 2112) is read here, as laspy does not know it.
"""
from __future__ import annotations

import importlib

from ..core.errors import ForestsegError, InputError

__all__ = ["crs_key", "crs_wkt", "header_crs", "pyproj_crs", "require_package", "same_crs", "crs_mismatch"]

# the VLRs that declare a CRS: LAS 1.4 WKT, GeoTIFF keys, and liblas's WKT record (user id, record id)
_CRS_RECORDS = ("WktCoordinateSystemVlr", "GeoKeyDirectoryVlr", "GeoAsciiParamsVlr", "GeoDoubleParamsVlr")
_LIBLAS_WKT = ("liblas", 2112)


def require_package(module: str, what: str):
    """Import an optional dependency, or a one-line error naming the package to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ForestsegError(f"report: {what} needs the {module} package (pip install {module})") from None


def pyproj_crs(definition: str):
    """A pyproj CRS from WKT (or any form pyproj reads), or a one-line :class:`InputError`."""
    pyproj = require_package("pyproj", "handling coordinate reference systems")
    try:
        return pyproj.CRS.from_user_input(definition)
    except pyproj.exceptions.CRSError as error:
        raise InputError(f"report: not a valid CRS definition ({str(error).splitlines()[0]})") from None


def _records(header) -> list:
    return list(getattr(header, "vlrs", []) or []) + list(getattr(header, "evlrs", None) or [])


def _is_liblas_wkt(vlr) -> bool:
    return (getattr(vlr, "user_id", "").strip("\x00"), getattr(vlr, "record_id", None)) == _LIBLAS_WKT


def _liblas_wkt(header) -> str | None:
    for vlr in _records(header):
        if _is_liblas_wkt(vlr):
            data = getattr(vlr, "record_data", b"") or b""
            text = data.decode("utf-8", "replace").strip("\x00 \r\n\t")
            if text:
                return text
    return None


def header_crs(header):
    """The pyproj CRS a LAS header declares, or None.

    In order: the ``WktCoordinateSystemVlr`` (LAS 1.4), the ``GeoKeyDirectoryVlr`` (ProjectedCSTypeGeoKey,
    else GeographicTypeGeoKey; user-defined codes and the vertical key are ignored), both through laspy's
    ``parse_crs``; then liblas's WKT record.
    """
    if header is None:
        return None
    pyproj = require_package("pyproj", "reading the CRS of a LAS file")
    try:
        crs = header.parse_crs()
    except pyproj.exceptions.CRSError as error:
        raise InputError(f"report: the file's CRS record is not valid ({str(error).splitlines()[0]})") from None
    if crs is None:
        text = _liblas_wkt(header)
        crs = pyproj_crs(text) if text else None
    return crs


def crs_wkt(header, horizontal: bool = False) -> str | None:
    """The coordinate reference system of a LAS header (:func:`header_crs`) as WKT, or None when the file
    declares none.

    Parameters
    ----------
    header : laspy.LasHeader or None
    horizontal : bool, default=False
        Return only the horizontal part of a compound CRS (e.g. ``NAD83(2011) / UTM zone 12N`` of
        ``... + NAVD88 height``), which has an EPSG code more often; grids and vector layers are 2D.
    """
    crs = header_crs(header)
    if crs is None:
        return None
    if horizontal and crs.is_compound and crs.sub_crs_list:
        return crs.sub_crs_list[0].to_wkt()
    return crs.to_wkt()


def crs_key(header) -> str:
    """The CRS records of a LAS header (LAS 1.4 WKT, GeoTIFF keys, liblas's WKT) as one string; "" when the
    header declares no CRS or there is no header (PLY, text, NumPy files)."""
    if header is None:
        return ""
    parts = []
    for vlr in _records(header):
        if type(vlr).__name__ in _CRS_RECORDS:
            parts.append(bytes(vlr.record_data_bytes()).hex())
        elif _is_liblas_wkt(vlr):
            parts.append(bytes(getattr(vlr, "record_data", b"") or b"").hex())
    return ":".join(parts)


def same_crs(a, b) -> bool:
    """Whether two LAS headers (or None: a file without one) may be processed together as one CRS: the
    rule of ``run``'s inputs, tiled inputs and ``evaluate``'s reference.

    True when both declare the same CRS records, or records that pyproj reads as equivalent CRSs (the same
    CRS written by two programs: WKT or GeoTIFF keys), or when either declares none (its coordinates are
    taken to be in the other's CRS). Two declared CRSs that differ, or records that do not parse, are not
    the same.
    """
    key_a, key_b = crs_key(a), crs_key(b)
    if key_a == key_b or not key_a or not key_b:
        return True
    try:
        crs_a, crs_b = header_crs(a), header_crs(b)
    except Exception:  # a broken CRS record (pyproj's or laspy's error): nothing says it is the other's CRS
        return False
    return crs_a is not None and crs_b is not None and crs_a.equals(crs_b)


def crs_mismatch(headers) -> tuple[int, int] | None:
    """The first pair of indices (i, j) of `headers` that are not one CRS by :func:`same_crs`, each header
    compared with the first that declares a CRS (so no-CRS files cannot join two different CRSs); None
    when all are one CRS."""
    headers = list(headers)
    declared = next((i for i, h in enumerate(headers) if crs_key(h)), 0)
    for j, header in enumerate(headers):
        if not same_crs(headers[declared], header):
            return declared, j
    return None
