"""The block-by-block GeoTIFF writer: the COG it makes holds exactly the blocks written, nodata elsewhere."""

import numpy as np
import pytest
import rasterio

from forestseg.gis.geotiff import NODATA, BlockWriter, overview_factors


def test_overview_levels_halve_until_one_block_holds_the_largest_side():
    assert overview_factors(512, 512) == []
    assert overview_factors(513, 10) == [2]
    assert overview_factors(1600, 6400) == [2, 4, 8, 16]


def test_blocks_make_a_cog_with_the_values_written_and_nodata_elsewhere(tmp_path):
    rng = np.random.default_rng(4)
    rows, cols = 700, 1300
    expected = np.full((rows, cols), np.nan, dtype=np.float32)
    writer = BlockWriter(tmp_path / "chm.tif", rows, cols, xmin=1000.0, ymax=2000.0, cell=0.5, crs_wkt=None)
    for row, col, h, w in ((0, 0, 300, 400), (300, 400, 400, 900), (0, 1000, 100, 300)):
        block = rng.uniform(0, 40, (h, w)).astype(np.float32)
        block[rng.random((h, w)) < 0.1] = np.nan
        writer.write(block, row, col)
        expected[row:row + h, col:col + w] = block
    path = writer.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chm.tif"]  # the scratch file is gone
    with rasterio.open(path) as cog:
        assert cog.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        assert cog.nodata == NODATA and cog.shape == (rows, cols)
        assert cog.transform.c == 1000.0 and cog.transform.f == 2000.0 and cog.transform.a == 0.5
        assert cog.overviews(1) == [2, 4]  # 1300 -> 650 -> 325 columns
        got = cog.read(1, masked=True)
        assert np.array_equal(got.mask, np.isnan(expected))
        assert np.array_equal(got.filled(np.nan), expected, equal_nan=True)
        # the first overview is the mean of the valid cells under each of its cells
        half = cog.read(1, out_shape=(rows // 2, cols // 2), masked=True)
    quads = expected[:rows // 2 * 2, :cols // 2 * 2].reshape(rows // 2, 2, cols // 2, 2)
    with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
        mean = np.nanmean(quads, axis=(1, 3))
    assert np.array_equal(half.mask, np.isnan(mean))
    assert np.allclose(half.filled(np.nan), mean, rtol=1e-5, equal_nan=True)


def test_a_writer_given_no_values_writes_nothing(tmp_path):
    writer = BlockWriter(tmp_path / "dtm.tif", 10, 10, xmin=0.0, ymax=10.0, cell=1.0)
    writer.write(np.full((5, 5), np.nan), 0, 0)
    assert writer.close() is None and list(tmp_path.iterdir()) == []
