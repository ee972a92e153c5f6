"""The grid k-nearest-neighbour distances against scipy's k-d tree (an independent reference)."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from forestseg.grid.neighbours import Columns


def _clouds():
    rng = np.random.default_rng(7)
    forest = rng.random((20_000, 3)) * [60, 40, 25]
    yield "uniform", forest
    yield "duplicates", np.repeat(rng.random((2_000, 3)) * 5, 3, axis=0)
    # a dense clump and points hundreds of metres away: the ones the k-d tree fallback takes
    yield "isolated", np.vstack([rng.random((5_000, 3)) * 10, [[500, 500, 0], [-300, 20, 5]],
                                 rng.random((40, 3)) * 1_000])
    yield "line", np.c_[np.arange(1_000.0), np.zeros(1_000), np.zeros(1_000)]
    # a few points on a line: cells of micrometres, neighbours ~10^4 rings away (left to the k-d tree)
    yield "short line", np.c_[np.arange(20.0), np.zeros(20), np.arange(20.0) % 5]
    # sparse tops over a dense canopy and a few birds: the points searched on past RINGS and to the edge
    canopy = rng.random((30_000, 3)) * [80, 80, 2]
    yield "tops and birds", np.vstack([canopy, rng.random((300, 3)) * [80, 80, 10] + [0, 0, 5],
                                       rng.random((5, 3)) * [80, 80, 0] + [0, 0, 60]])
    yield "column", np.c_[np.zeros(500), np.zeros(500), rng.random(500) * 30]  # one cell: a stem, in plan view
    yield "few", rng.random((5, 3))


@pytest.mark.parametrize("k", [1, 3, 8])
def test_equal_to_a_kd_tree(k):
    for name, xyz in _clouds():
        if len(xyz) <= k:
            continue
        reference = cKDTree(xyz).query(xyz, k=k + 1)[0][:, 1:]
        assert np.array_equal(Columns(xyz, k).distances(), reference), name
        # chunked and reduced: the same values
        assert np.array_equal(Columns(xyz, k).distances(lambda d: d[:, -1], chunk=997), reference[:, -1]), name


def test_needs_more_than_k_points():
    with pytest.raises(ValueError, match="more than k=3"):
        Columns(np.zeros((3, 3)), 3)


def test_a_plot_with_points_far_off_gets_cells_of_its_own_density():
    # a dense 20 m plot and two returns 2 km away: the cells follow the plot, not the bounding box
    rng = np.random.default_rng(3)
    xyz = np.vstack([rng.random((30_000, 3)) * [20, 20, 15], [[2_000, 0, 0], [0, 2_000, 40]]])
    reference = cKDTree(xyz).query(xyz, k=4)[0][:, 1:]
    assert np.array_equal(Columns(xyz, 3).distances(), reference)
    # clumps so far apart that no dense grid fits: the k-d tree alone, the same values
    far = np.vstack([xyz[:2_000], xyz[:2_000] + [1e7, 1e7, 0]])
    assert np.array_equal(Columns(far, 3).distances(), cKDTree(far).query(far, k=4)[0][:, 1:])


@pytest.mark.parametrize("k", [1, 3, 8])
def test_neighbours_within_a_radius_agree_with_the_kd_trees_kth_distance(k):
    for name, xyz in _clouds():
        if len(xyz) <= k:
            continue
        kth = cKDTree(xyz).query(xyz, k=k + 1)[0][:, -1]
        # radii at the cloud's own distances: a neighbour at the radius itself counts
        for radius in (0.05, float(np.median(kth)), float(np.percentile(kth, 99)), 40.0):
            assert np.array_equal(Columns(xyz, k).within(radius), kth <= radius), (name, radius)


def test_a_sample_of_the_distances_is_spread_over_the_cloud_and_exact():
    rng = np.random.default_rng(5)
    xyz = np.vstack([rng.random((40_000, 3)) * [50, 50, 20], rng.random((40_000, 3)) * [50, 50, 20] + [50, 0, 0]])
    reference = cKDTree(xyz).query(xyz, k=4)[0][:, -1]
    sample = Columns(xyz, 3).distances(lambda d: d[:, -1], sample=1000)
    assert 1000 <= len(sample) < 1100
    # each sampled value is some point's exact distance, and the sample's quantiles are the cloud's
    assert np.isin(sample, reference).all()
    assert abs(np.median(sample) / np.median(reference) - 1) < 0.05
    # clouds no larger than the sample: every point
    assert np.array_equal(Columns(xyz[:500], 3).distances(sample=1000), cKDTree(xyz[:500]).query(xyz[:500], k=4)[0][:, 1:])
