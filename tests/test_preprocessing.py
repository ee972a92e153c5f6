import numpy as np
import pytest
from scipy.spatial.distance import cdist

from forestseg import CSF, PointCloud, RadiusOutliers, StatisticalOutliers, classify_ground, classify_outliers, height_above_ground, voxel_downsample, voxelize
from forestseg import io
from forestseg.core.errors import EmptyCloudError, InvalidParameterError, NoGroundError
from forestseg.testing.synth import make_plot, make_terrain

from _data import shared_data


def _blob(n=400, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3))
    xyz[:5] += 12.0  # a few far points
    return xyz


def test_statistical_outliers_match_brute_force():
    xyz = _blob()
    d = np.sort(cdist(xyz, xyz), axis=1)[:, 1:9]
    mean = d.mean(axis=1)
    expected = mean > mean.mean() + 2.0 * mean.std(ddof=1)  # PDAL: sample standard deviation
    got = StatisticalOutliers(k=8, multiplier=2.0).mask(xyz)
    assert np.array_equal(got, expected)
    assert got[:5].all()  # the far points are found


def test_radius_outliers_match_the_papers_rule_by_brute_force():
    xyz = _blob(seed=3)
    d = cdist(xyz, xyz)
    np.fill_diagonal(d, np.inf)
    within = d <= 1.0
    count = within.sum(axis=1)
    mean = np.where(count > 0, np.where(within, d, 0).sum(axis=1) / np.maximum(count, 1), np.nan)
    valid = mean[count > 0]
    expected = (count == 0) | (np.nan_to_num(mean, nan=np.inf) > valid.mean() + 2.0 * valid.std())
    assert np.array_equal(RadiusOutliers(radius=1.0, multiplier=2.0).mask(xyz), expected)


def test_outliers_flag_or_drop_without_touching_the_input():
    cloud = PointCloud(_blob(), {"classification": np.ones(400, np.uint8)})
    flagged = classify_outliers(cloud, StatisticalOutliers())
    assert (cloud["classification"] == 1).all()
    assert (flagged["classification"][:5] == 7).all()
    dropped = classify_outliers(cloud, StatisticalOutliers(), action="drop")
    assert len(dropped) == int((flagged["classification"] != 7).sum())
    with pytest.raises(InvalidParameterError, match="expected a outliers algorithm"):
        classify_outliers(cloud, CSF())
    with pytest.raises(InvalidParameterError, match="k must be"):
        StatisticalOutliers(k=0)


def test_voxel_centroids_match_a_dictionary_reference():
    rng = np.random.default_rng(2)
    xyz = rng.uniform(0, 3, size=(2000, 3))
    centroids, index, counts = voxel_downsample(xyz, 0.5)
    groups = {}
    for i, key in enumerate(map(tuple, np.floor(xyz / 0.5).astype(int))):
        groups.setdefault(key, []).append(i)
    assert len(centroids) == len(groups) and counts.sum() == len(xyz)
    for members in groups.values():
        v = index[members[0]]
        assert (index[members] == v).all() and counts[v] == len(members)
        assert np.allclose(centroids[v], xyz[members].mean(axis=0))
    labels = np.arange(len(centroids))
    assert np.array_equal(labels[index], index)  # labels on voxels carry back to every point


def test_voxelize_keeps_fields_of_a_member_point():
    rng = np.random.default_rng(4)
    cloud = PointCloud(rng.uniform(0, 2, size=(500, 3)), {"intensity": np.arange(500, dtype=np.uint16)})
    voxels, index = voxelize(cloud, 1.0)
    assert len(voxels) == 8 and voxels["n_points"].sum() == 500
    assert all(index[voxels["intensity"][v]] == v for v in range(len(voxels)))
    with pytest.raises(InvalidParameterError):
        voxel_downsample(cloud.xyz, 0)


def _synthetic(seed=0, density=150):
    cloud, stems = make_plot(seed=seed, density=density)
    return cloud, stems


def test_csf_is_deterministic_and_finds_synthetic_ground():
    cloud, _ = _synthetic()
    truth = cloud["classification"] == 2
    unlabelled = cloud.with_fields(classification=np.ones(len(cloud), np.uint8))
    first = classify_ground(unlabelled)["classification"]
    second = classify_ground(unlabelled)["classification"]
    assert np.array_equal(first, second)
    error = np.mean((first == 2) != truth)
    assert error < 0.05, error


def test_height_above_ground_on_known_terrain():
    cloud, _ = _synthetic(seed=1)
    terrain = make_terrain(seed=1)
    hag = height_above_ground(cloud)
    assert hag.dtype == np.float32
    expected = cloud.xyz[:, 2] - terrain(cloud.xyz[:, 0], cloud.xyz[:, 1])
    inside = (np.abs(cloud.xyz[:, :2] - cloud.xyz[:, :2].mean(axis=0)) < 13).all(axis=1)
    assert np.percentile(np.abs(hag - expected)[inside], 99) < 0.1
    with pytest.raises(NoGroundError, match="no ground points"):
        height_above_ground(cloud.with_fields(classification=np.ones(len(cloud), np.uint8)))


def test_ground_heights_do_not_depend_on_map_coordinates_or_query_order():
    # lowest points of 0.5 m cells at LAS precision (1 cm): near-cocircular nodes, where Qhull in UTM
    # coordinates leaves overlapping triangles and a point's height depended on the walk that reached it
    from forestseg.preprocessing import ground_model

    rng = np.random.default_rng(1)
    gx, gy = np.meshgrid(np.arange(60) * 0.5, np.arange(60) * 0.5)
    xy = np.column_stack([gx.ravel(), gy.ravel()]) + np.round(rng.uniform(0, 0.5, (3600, 2)), 2)
    nodes = np.column_stack([xy, 2280 + 0.1 * xy[:, 0] + np.round(rng.normal(0, 0.2, 3600), 2)])
    query = np.round(rng.uniform(0.5, 29.5, (50_000, 2)), 2)
    local = ground_model(nodes)(query)
    utm = np.array([470627.0, 3810222.0])
    mapped = ground_model(nodes + np.r_[utm, 0.0])
    assert np.abs(mapped(query + utm) - local).max() < 1e-6
    half = len(query) // 2
    parts = np.concatenate([mapped(query[half:] + utm), mapped(query[:half] + utm)])
    assert np.abs(parts - np.concatenate([local[half:], local[:half]])).max() < 1e-6


def test_ground_filter_rejects_tiny_clouds():
    with pytest.raises(EmptyCloudError):
        classify_ground(PointCloud(np.zeros((2, 3))))


def test_the_cloth_reaches_the_upper_side_of_a_slope():
    rng = np.random.default_rng(1)
    ground = np.column_stack([rng.uniform(0, 40, 4000), rng.uniform(0, 30, 4000)])
    ground = np.column_stack([ground, 0.2 * ground[:, 0] + rng.normal(0, 0.03, len(ground))])  # 20 % slope
    trees = np.column_stack([rng.uniform(0, 40, 20000), rng.uniform(0, 30, 20000)])
    trees = np.column_stack([trees, 0.2 * trees[:, 0] + rng.uniform(0.5, 20, len(trees))])
    xyz = np.vstack([ground, trees])
    upper = ground[:, 0] > 30
    flat_cloth = CSF(detrend=False).ground_mask(xyz)
    assert flat_cloth[:len(ground)][upper].mean() < 0.1  # a cloth falling on the slope hangs above its top
    found = CSF().ground_mask(xyz)
    assert found[:len(ground)].mean() > 0.99 and found[len(ground):].mean() < 0.01
    from forestseg.preprocessing import prepare

    assert prepare(PointCloud(xyz))[2].terrain_slope_percent == pytest.approx(20.0, abs=0.5)  # reported


def test_stand_ins_fill_only_the_cells_far_from_every_point_at_the_nearest_lowest_height():
    from scipy.spatial import cKDTree
    from forestseg.preprocessing.ground import stand_ins

    rng = np.random.default_rng(4)
    west = np.column_stack([rng.uniform(0, 10, 2000), rng.uniform(0, 10, 2000), rng.uniform(1.0, 3.0, 2000)])
    east = np.column_stack([rng.uniform(50, 60, 2000), rng.uniform(0, 10, 2000), rng.uniform(5.0, 9.0, 2000)])
    xyz = np.vstack([west, east])
    added = stand_ins(xyz, 1.0, 5.0)
    # the 1 m cells (from the points' minimum) whose centre lies more than 5 m from every occupied cell's, by a
    # k-d tree over the occupied cells
    lo = xyz[:, :2].min(axis=0)
    occupied = np.unique(np.floor((xyz[:, :2] - lo) / 1.0), axis=0) + 0.5
    grid = np.stack(np.meshgrid(np.arange(60), np.arange(10), indexing="ij"), axis=-1).reshape(-1, 2) + 0.5
    far = grid[cKDTree(occupied).query(grid)[0] > 5.0]
    assert len(far) > 250  # the gap, less 5 m on either side
    np.testing.assert_allclose(np.sort(added[:, 0]), np.sort(far[:, 0] + lo[0]))
    assert set(map(tuple, np.round(added[:, :2] - lo, 6))) == set(map(tuple, np.round(far, 6)))
    # each at the lowest point of the nearest occupied cell (the one in its row at the patch's edge)
    cell_of = np.floor((xyz[:, :2] - lo) / 1.0)
    _, nearest = cKDTree(occupied).query(added[:, :2] - lo)
    lowest = [xyz[(cell_of == occupied[i] - 0.5).all(axis=1), 2].min() for i in nearest]
    np.testing.assert_array_equal(added[:, 2], lowest)
    assert len(stand_ins(west, 1.0, 5.0)) == 0  # no gap, no stand-in


def test_csf_across_a_wide_gap_finds_the_ground_of_both_sides_and_no_stand_in():
    rng = np.random.default_rng(5)
    patches = []
    for x0 in (0.0, 200.0):  # two fields 190 m apart: the gap's cells are stand-ins for the cloth
        g = np.column_stack([rng.uniform(x0, x0 + 10, 3000), rng.uniform(0, 10, 3000), rng.normal(0, 0.03, 3000)])
        v = np.column_stack([rng.uniform(x0, x0 + 10, 3000), rng.uniform(0, 10, 3000), rng.uniform(2, 15, 3000)])
        patches += [g, v]
    xyz = np.vstack(patches)
    truth = np.concatenate([np.full(3000, True), np.full(3000, False)] * 2)
    found = CSF().ground_mask(xyz)
    assert found.shape == (len(xyz),)
    assert found[truth].mean() > 0.99 and found[~truth].mean() < 0.01


def test_backpack_ground_on_a_slope_agrees_with_the_vendor_ground_of_the_airborne_scan():
    # spanner's patch rises 7 m across; its MLS clip has no classes, its ALS clip the vendor's ground
    from forestseg.preprocessing import ground_model

    mls = io.read(shared_data("spanner_4platforms", "MLS_Clip.laz")).xyz
    als = io.read(shared_data("spanner_4platforms", "ALS_Clip.laz"))
    vendor = als.xyz[als["classification"] == 2]
    inner = np.all((vendor[:, :2] > mls[:, :2].min(axis=0) + 1) & (vendor[:, :2] < mls[:, :2].max(axis=0) - 1), axis=1)
    dtm = ground_model(mls[CSF().ground_mask(mls)])(vendor[inner, :2])
    assert np.mean(np.abs(dtm - vendor[inner, 2]) > 0.5) < 0.1  # 0.38 with the cloth falling on the slope


def _total_error(name, algorithm):
    cloud = io.read(shared_data("isprs_filtertest", f"{name}.laz"))
    reference = cloud["classification"] == 2
    wiped = cloud.with_fields(classification=np.ones(len(cloud), np.uint8))
    ground = classify_ground(wiped, algorithm)["classification"] == 2
    return np.mean(ground != reference)


@pytest.mark.slow
@pytest.mark.parametrize("name, limit", [("samp12", 0.05), ("samp54", 0.11)])
def test_isprs_total_error_with_defaults(name, limit):
    assert _total_error(name, CSF()) <= limit


@pytest.mark.slow
def test_steep_preset_helps_on_steep_isprs_sample():
    assert _total_error("samp11", CSF.preset("steep")) < _total_error("samp11", CSF())


_CSF_AFTER_TORCH = """
import sys
import numpy as np
import torch  # noqa: F401 -- its OpenMP runtime becomes the process's global one
from forestseg.preprocessing import CSF
from forestseg.testing.synth import make_plot

cloud, _ = make_plot(seed=3, size=12.0, density=40, n_trees=4)
xyz = cloud.xyz[cloud["classification"] != 7]
masks = [CSF().ground_mask(xyz) for _ in range(12)]
print(sum(int((m != masks[0]).sum()) for m in masks))
"""


def test_csf_is_deterministic_after_torch_is_imported():
    # torch's libgomp is global once imported and CSF's parallel loop binds to it; with only CSF's own
    # runtime pinned, the ground classes of repeated calls differed (2 runs in 4, up to 184 points)
    import os
    import subprocess
    import sys

    pytest.importorskip("torch")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", _CSF_AFTER_TORCH], capture_output=True, text=True, env=env,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "0"
