"""Single-band float32 GeoTIFF rasters (CHM, DTM) through rasterio, written all or nothing."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.outputs import atomic_path
from ..core.errors import InputError
from ..grid.raster import cell_size
from .crs import require_package

__all__ = ["write_geotiff", "NODATA"]

#: The nodata value of the rasters forestseg writes.
NODATA = -9999.0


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
    rasterio = require_package("rasterio", "writing GeoTIFF")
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
