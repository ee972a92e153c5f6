"""The survey's occupied cells: a bitmap united over parts counts what the union of the parts' keys counts."""

import numpy as np

from forestseg.preprocessing.survey import (CellBitmap, DENSITY_CELLS, SurveyScan, density_from_cells, grid_size,
                                            occupied_cells, occupied_cells_by_size, point_density)


def test_bitmap_of_parts_counts_the_union_of_their_cells():
    rng = np.random.default_rng(11)
    lo, hi = np.array([100.0, 200.0]), np.array([180.0, 235.0])
    xy = np.column_stack([rng.uniform(lo[0], hi[0], 5000), rng.uniform(lo[1], hi[1], 5000)])
    xy[:50] = hi  # points on the far edge of the bounds
    for cell in (1.0, 4.0):
        bitmap, union = CellBitmap(grid_size(lo, hi, cell)), np.zeros(0, np.int64)
        for part in np.array_split(rng.permutation(len(xy)), 7):
            keys = occupied_cells(xy[part], lo, hi, cell)
            other = CellBitmap(bitmap.size)
            other.add(keys)
            bitmap.merge(other)
            union = np.union1d(union, keys)
        assert union.max() < bitmap.size
        assert bitmap.count() == len(union)


def test_bitmap_leaves_out_keys_off_its_grid():
    bitmap = CellBitmap(20)
    bitmap.add(np.array([-3, 0, 7, 8, 19, 20, 64]))
    assert bitmap.count() == 4


def test_a_survey_scanned_in_parts_measures_the_whole_clouds_density():
    rng = np.random.default_rng(5)
    # two dense patches and a sparse strip: the density is that of the occupied cells
    xyz = np.vstack([rng.uniform([0, 0, 0], [30, 30, 20], (20000, 3)),
                     rng.uniform([200, 0, 0], [230, 30, 20], (20000, 3)),
                     rng.uniform([0, 100, 0], [230, 104, 20], (300, 3))])
    classes = np.ones(len(xyz), np.uint8)
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    scan = SurveyScan(lo, hi, 1)
    for part in np.array_split(rng.permutation(len(xyz)), 5):
        piece = SurveyScan(lo, hi, 1)
        piece.add(0, xyz[part], classes[part], False)
        scan.merge(piece)
    expected = {c: len(occupied_cells(xyz[:, :2], lo, hi, c)) for c in DENSITY_CELLS}
    assert {c: o.count() for c, o in scan.occupied.items()} == expected
    density = scan.survey().points_per_m2
    assert density == round(density_from_cells(len(xyz), expected)[0], 2)
    assert np.isclose(density, point_density(xyz)[0], rtol=1e-3)
    assert 15 < density < 25  # the patches hold 22 points per m², the bounding box 1.7


def test_cells_by_size_equal_each_size_counted_on_the_points():
    rng = np.random.default_rng(8)
    lo = np.array([512_345.25, 5_401_234.5])  # survey coordinates
    hi = lo + [300.0, 170.0]
    xy = lo + rng.uniform(0, 1, (30000, 2)) * (hi - lo)
    xy[:2000] = lo + np.floor(xy[:2000] - lo)  # points on the borders of the 1 m cells (and of every coarser one)
    xy[2000:2100] = hi
    xy[2100:2150] = lo - [3.0, 0.5]  # off the bounds: keys the bitmap leaves out, the same at every size
    cells = DENSITY_CELLS + (3.0,)  # 3 m is no power of two times 1 m: counted on the points
    for cell, keys in occupied_cells_by_size(xy, lo, hi, cells).items():
        index = np.floor((xy - lo) / cell).astype(np.int64)
        expected = np.unique(index[:, 0] * (int((hi[1] - lo[1]) // cell) + 1) + index[:, 1])
        assert np.array_equal(keys, expected), cell
        assert np.array_equal(occupied_cells(xy, lo, hi, cell), expected), cell
