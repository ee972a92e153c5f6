"""Reports: the self-contained HTML viewer and run report (:mod:`.html`, with ``viewer.js``,
``viewer.css`` and ``report.css`` as package data).

The GIS and grid functions that lived here before are importable from here still (``report.chm_grid``,
``report.write_gpkg``...); they are defined in :mod:`forestseg.raster` and :mod:`forestseg.gis`.
"""
from ..gis import NODATA, PRIVATE_SRS_ID, crs_wkt, write_geotiff, write_gpkg
from ..raster import chm_grid, crown_polygons, dtm_grid, grid_extent
from .html import CSP, RAMP, category_rgb, viewer_html, viewer_payload, write_report, write_viewer

__all__ = [
    "crs_wkt", "grid_extent", "chm_grid", "dtm_grid", "write_geotiff", "crown_polygons", "write_gpkg",
    "viewer_html", "write_viewer", "write_report", "CSP", "RAMP", "category_rgb", "viewer_payload",
    "NODATA", "PRIVATE_SRS_ID",
]
