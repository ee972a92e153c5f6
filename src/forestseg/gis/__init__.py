"""GIS outputs: the CRS of LAS files (:mod:`.crs`), GeoTIFF rasters (:mod:`.geotiff`) and GeoPackage
vector layers (:mod:`.geopackage`). The grids they hold come from :mod:`forestseg.grid.raster`."""
from .crs import crs_key, crs_mismatch, crs_wkt, header_crs, pyproj_crs, require_package, same_crs
from .geopackage import PRIVATE_SRS_ID, GeoPackageWriter, write_gpkg
from .geotiff import NODATA, BlockWriter, read_coarse, write_geotiff

__all__ = ["crs_key", "crs_mismatch", "crs_wkt", "header_crs", "pyproj_crs", "require_package", "same_crs", "write_geotiff", "BlockWriter", "read_coarse", "NODATA", "write_gpkg", "GeoPackageWriter",
           "PRIVATE_SRS_ID"]
