"""Coordinate reference systems of LAS headers, as pyproj CRSs and WKT.

laspy's ``LasHeader.parse_crs`` reads the LAS 1.4 WKT record and, else, the GeoTIFF keys (EPSG codes of the
projected, else geographic CRS); the WKT record that liblas and PDAL put in LAS 1.2 files (user id
``liblas``, record 2112) is read here, as laspy does not know it.
"""
from __future__ import annotations

import importlib

from ..errors import ForestsegError, InputError

__all__ = ["crs_wkt", "header_crs", "pyproj_crs", "require_package"]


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


def _liblas_wkt(header) -> str | None:
    vlrs = list(getattr(header, "vlrs", []) or []) + list(getattr(header, "evlrs", None) or [])
    for vlr in vlrs:
        if getattr(vlr, "user_id", "").strip("\x00") == "liblas" and getattr(vlr, "record_id", None) == 2112:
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
