"""Single-band float32 GeoTIFF rasters (CHM, DTM) through rasterio, written all or nothing."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.outputs import atomic_path
from ..core.errors import InputError
from ..grid.raster import cell_size
from .crs import require_package

__all__ = ["write_geotiff", "BlockWriter", "read_coarse", "NODATA"]

#: The nodata value of the rasters forestseg writes.
NODATA = -9999.0
BLOCK_CACHE_MB = 64
COG_BLOCK = 512  # the COG driver's default block size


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
    cell = cell_size(cell)
    grid = np.asarray(grid)
    if grid.ndim != 2 or grid.size == 0:
        raise InputError(f"geotiff: the grid must be a non-empty 2D array, got shape {grid.shape}")
    data = np.where(np.isfinite(grid), grid, nodata).astype(np.float32)
    rows, cols = data.shape
    profile = _profile(rasterio, rows, cols, xmin, ymax, cell, crs_wkt, nodata)
    path = Path(path)
    with atomic_path(path) as tmp:
        with rasterio.Env(GDAL_PAM_ENABLED="NO"):  # no .aux.xml beside the temporary file
            with rasterio.open(tmp, "w", **profile) as dst:
                dst.write(data, 1)
    return path


def _profile(rasterio, rows, cols, xmin, ymax, cell, crs_wkt, nodata) -> dict:
    from affine import Affine  # a rasterio dependency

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
    return profile


def overview_factors(rows: int, cols: int, block: int = COG_BLOCK) -> list[int]:
    """The COG driver's own overview levels: halving until the largest side fits in one block."""
    factors, side = [], max(rows, cols)
    while side > block:
        factors.append(2 * (factors[-1] if factors else 1))
        side = -(-side // 2)
    return factors


class BlockWriter:
    """A GeoTIFF of (rows, cols) cells written block by block (a tile's cells at a time, memory bounded by the
    block), then made a Cloud-Optimised GeoTIFF (overviews, tiles) on :meth:`close`; all or nothing like
    :func:`write_geotiff`. Cells no block covers are nodata."""

    def __init__(self, path, rows: int, cols: int, xmin: float, ymax: float, cell: float, crs_wkt: str | None = None,
                 nodata: float = NODATA):
        self.rasterio = require_package("rasterio", "writing GeoTIFF")
        self.path, self.nodata = Path(path), float(nodata)
        self.profile = _profile(self.rasterio, int(rows), int(cols), xmin, ymax, cell_size(cell), crs_wkt, nodata)
        # the scratch uncompressed: a tile's block rarely fills whole GeoTIFF blocks, and a compressed block is read
        # back, decompressed and compressed again by every tile that touches it (the COG is compressed once)
        self.profile.update(tiled=True, blockxsize=256, blockysize=256, BIGTIFF="IF_SAFER")
        for key in ("compress", "predictor"):
            self.profile.pop(key, None)
        self.scratch = self.path.with_name(f".{self.path.name}.blocks.tif")
        # no .aux.xml beside the files; GDAL's block cache (5 % of the machine's memory by default) kept small
        self.env = dict(GDAL_PAM_ENABLED="NO", GDAL_CACHEMAX=BLOCK_CACHE_MB)
        with self.rasterio.Env(**self.env):
            self.dst = self.rasterio.open(self.scratch, "w", **self.profile)
        self.written = 0

    def write(self, block: np.ndarray, row: int, col: int) -> None:
        from rasterio.windows import Window

        block = np.asarray(block)
        if block.size:
            data = np.where(np.isfinite(block), block, self.nodata).astype(np.float32)
            with self.rasterio.Env(**self.env):
                self.dst.write(data, 1, window=Window(int(col), int(row), data.shape[1], data.shape[0]))
            self.written += int(np.count_nonzero(np.isfinite(block)))

    def close(self) -> Path:
        """Write the COG (only when some cell has a value); returns its path, or None."""
        from rasterio.enums import Resampling
        from rasterio.shutil import copy

        try:
            with self.rasterio.Env(**self.env):
                self.dst.close()
                if not self.written:
                    return None
                # the overviews built here, a band of block rows at a time: the COG driver's own held the whole
                # raster in memory (41 MB for 1600 x 6400 cells)
                with self.rasterio.open(self.scratch, "r+") as scratch:
                    scratch.build_overviews(overview_factors(scratch.height, scratch.width), Resampling.average)
                with atomic_path(self.path) as tmp:
                    copy(self.scratch, tmp, driver="COG", compress="DEFLATE", predictor="3", BIGTIFF="IF_SAFER",
                         OVERVIEWS="FORCE_USE_EXISTING")
            return self.path
        finally:
            self.scratch.unlink(missing_ok=True)


def read_coarse(path, step: int):
    """(grid, xmin, ymax, cell) of a GeoTIFF read `step` cells to one (the average of each block, NaN where
    it has no value): a map for a report, memory bounded by the coarse grid."""
    rasterio = require_package("rasterio", "reading GeoTIFF")
    from rasterio.enums import Resampling

    with rasterio.open(path) as src:
        shape = (max(1, -(-src.height // step)), max(1, -(-src.width // step)))
        band = src.read(1, out_shape=shape, resampling=Resampling.average if step > 1 else Resampling.nearest,
                        masked=True)
        t = src.transform
        return (np.ma.filled(band.astype(np.float32), np.nan), t.c, t.f, t.a * step)
