"""The survey's occupied cells: a bitmap united over parts counts what the union of the parts' keys counts."""

import numpy as np

from forestseg.preprocessing.survey import (CellBitmap, DENSITY_CELLS, SurveyScan, density_from_cells, grid_size,
                                            occupied_cells, point_density)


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
