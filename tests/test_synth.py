"""Tests of the synthetic forest plot generator (small plots, a few seconds in all)."""
import os

import numpy as np
import pytest

from forestseg.core.cloud import PointCloud
from forestseg.core.errors import InvalidParameterError
from forestseg.testing.synth import COMPONENTS, STEM_FIELDS, make_plot, make_terrain, write_stems_csv

SMALL = dict(size=20.0, density=150.0)


@pytest.fixture(scope="module")
def backpack():
    return make_plot(seed=1, **SMALL)


@pytest.fixture(scope="module")
def airborne():
    return make_plot(seed=1, platform="als", **SMALL)


@pytest.fixture(scope="module")
def natural():
    return make_plot(seed=2, kind="natural", species="conifer", size=30.0, density=100.0)


def _height_above_ground(cloud, seed, size, slope_deg=8.0):
    terrain = make_terrain(seed, size, slope_deg)
    return cloud.xyz[:, 2] - terrain(cloud.xyz[:, 0], cloud.xyz[:, 1])


def test_fields_and_types(backpack):
    cloud, stems = backpack
    assert isinstance(cloud, PointCloud)
    assert cloud.source.startswith("synth(seed=1")
    assert cloud.header is None
    assert cloud["classification"].dtype == np.uint8
    assert cloud["treeID"].dtype == np.int32
    assert cloud["intensity"].dtype == np.uint16
    assert "component" not in cloud
    assert set(np.unique(cloud["classification"])) == {1, 2, 7}
    assert (cloud["treeID"][cloud["classification"] != 1] == 0).all()
    assert cloud["intensity"].min() > 0
    # realistic projected coordinates
    x, y, z = cloud.xyz.T
    inside = cloud["classification"] == 2
    assert 500000 <= x[inside].min() and x[inside].max() <= 500020
    assert 4000000 <= y[inside].min() and y[inside].max() <= 4000020
    assert 95 < np.median(z[inside]) < 105
    assert tuple(stems) == STEM_FIELDS
    assert len({len(v) for v in stems.values()}) == 1
    assert stems["treeID"].dtype == np.int32


def test_same_seed_same_plot_other_seed_differs():
    a, sa = make_plot(seed=5, size=12.0, density=80.0, kind="natural")
    b, sb = make_plot(seed=5, size=12.0, density=80.0, kind="natural")
    c, sc = make_plot(seed=6, size=12.0, density=80.0, kind="natural")
    np.testing.assert_array_equal(a.xyz, b.xyz)
    for name in a.attrs:
        np.testing.assert_array_equal(a[name], b[name])
    for name in sa:
        np.testing.assert_array_equal(sa[name], sb[name])
    assert len(a) != len(c) or not np.array_equal(a.xyz, c.xyz)
    assert not np.array_equal(sa["x"], sc["x"])


@pytest.mark.parametrize("plot", ["backpack", "airborne", "natural"])
def test_tree_ids_exact_and_points_inside_crowns(plot, request):
    cloud, stems = request.getfixturevalue(plot)
    n = len(stems["treeID"])
    np.testing.assert_array_equal(stems["treeID"], np.arange(1, n + 1))
    tid = cloud["treeID"]
    np.testing.assert_array_equal(np.unique(tid[tid > 0]), np.arange(1, n + 1))
    order = np.argsort(tid, kind="stable")
    bounds = np.searchsorted(tid[order], np.arange(1, n + 2))
    for i in range(n):
        p = cloud.xyz[order[bounds[i]:bounds[i + 1]]]
        d = np.hypot(p[:, 0] - stems["x"][i], p[:, 1] - stems["y"][i])
        assert d.max() <= stems["crown_radius"][i] + 0.1
        h = p[:, 2] - stems["z_ground"][i]
        assert h.max() <= stems["height"][i] + 0.1
        assert h.min() >= -0.1
        assert abs(h.max() - stems["height"][i]) < 0.5  # the tree top is sampled


def test_ground_points_on_terrain_and_cover_plot(backpack):
    cloud, _ = backpack
    g = cloud["classification"] == 2
    terrain = make_terrain(1, 20.0, 8.0)
    x, y, z = cloud.xyz[g].T
    assert np.abs(z - terrain(x, y)).max() < 0.05
    counts, _, _ = np.histogram2d(x - 500000, y - 4000000, bins=10, range=[[0, 20], [0, 20]])
    assert counts.min() > 0.5 * counts.mean()  # uniform cover, no holes


def test_terrain_slope_and_undulation():
    terrain = make_terrain(3, 30.0, 8.0)
    xs, ys = np.meshgrid(np.linspace(0, 30, 31) + 500000, np.linspace(0, 30, 31) + 4000000)
    z = terrain(xs.ravel(), ys.ravel())
    design = np.column_stack([xs.ravel() - 500000, ys.ravel() - 4000000, np.ones(z.size)])
    coef, *_ = np.linalg.lstsq(design, z, rcond=None)
    slope = np.degrees(np.arctan(np.hypot(coef[0], coef[1])))
    assert abs(slope - 8.0) < 1.0
    residual = z - design @ coef
    assert 0.02 < np.abs(residual).max() <= 0.35
    assert abs(coef[2] - 100.0) < 3.0
    flat = make_terrain(3, 30.0, 0.0)
    assert np.ptp(flat(xs.ravel(), ys.ravel())) <= 0.61


def test_plantation_grid_and_overlapping_crowns(backpack):
    _, stems = backpack
    xy = np.column_stack([stems["x"], stems["y"]])
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    nearest = d.argmin(axis=1)
    rsum = stems["crown_radius"] + stems["crown_radius"][nearest]
    assert (d.min(axis=1) < rsum).all()  # every tree's crown overlaps its nearest neighbour's
    assert np.ptp(d.min(axis=1)) < 0.25 * d.min(axis=1).mean()  # regular spacing
    h = stems["height"]
    assert h.max() / h.min() < 1.3
    cb = stems["crown_base"] / h
    assert cb.min() >= 0.4 - 1e-9 and cb.max() <= 0.6 + 1e-9


def test_airborne_sees_more_of_the_top_than_backpack(backpack, airborne):
    fractions = []
    for cloud, stems in (backpack, airborne):
        hag = _height_above_ground(cloud, 1, 20.0)
        fractions.append(np.mean(hag > 2 / 3 * stems["height"].max()))
        stem_share = np.mean(cloud["treeID"] > 0)
        assert stem_share > 0.3
    assert fractions[1] > 2 * fractions[0]
    # stems are sparse from the air
    cb, _ = backpack
    ca, _ = airborne
    low_b = np.mean((cb["treeID"] > 0) & (_height_above_ground(cb, 1, 20.0) < 5))
    low_a = np.mean((ca["treeID"] > 0) & (_height_above_ground(ca, 1, 20.0) < 5))
    assert low_a < 0.2 * low_b


def test_density_noise_and_outliers():
    cloud, stems = make_plot(seed=4, size=20.0, density=200.0, noise_fraction=0.01)
    assert abs(len(cloud) - 200.0 * 400) < 0.05 * 200.0 * 400
    noise = cloud["classification"] == 7
    assert noise.sum() == round(0.01 * 200.0 * 400)
    hag = _height_above_ground(cloud, 4, 20.0)
    assert (hag[noise] < -2).sum() >= 2  # far outliers below ground
    assert (hag[noise] > stems["height"].max() * 1.3 + 10).sum() >= 2  # and high above
    clean, _ = make_plot(seed=4, size=20.0, density=200.0, noise_fraction=0.0)
    assert not (clean["classification"] == 7).any()


def test_stand_parameters():
    cloud, stems = make_plot(seed=7, size=20.0, density=60.0, stems_per_ha=1111, mean_height=15.0, mean_dbh=18.0)
    assert len(stems["treeID"]) == round(1111 * 400 / 1e4)
    assert stems["height"].mean() == pytest.approx(15.0)
    assert stems["dbh"].mean() == pytest.approx(0.18)
    assert 0.02 < stems["height"].std() / 15.0 < 0.12
    _, override = make_plot(seed=7, size=20.0, density=20.0, stems_per_ha=1111, n_trees=5)
    assert len(override["treeID"]) == 5


def test_natural_stand_spacing_and_sizes(natural):
    _, stems = natural
    n = len(stems["treeID"])
    assert n == 25
    xy = np.column_stack([stems["x"], stems["y"]])
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.3 * 30.0 / np.sqrt(n)  # Poisson-disc minimum distance
    h = stems["height"]
    assert h.std() / h.mean() > 0.1
    assert (h < 0.7 * h.mean()).any()  # some suppressed trees


def test_conifer_crowns_are_conical(natural):
    cloud, stems = natural
    tid = cloud["treeID"]
    for i in range(len(stems["treeID"])):
        p = cloud.xyz[tid == i + 1]
        h = p[:, 2] - stems["z_ground"][i]
        top, cb, r = stems["height"][i], stems["crown_base"][i], stems["crown_radius"][i]
        upper = h > cb + 0.85 * (top - cb)
        d = np.hypot(p[upper, 0] - stems["x"][i], p[upper, 1] - stems["y"][i])
        assert d.size == 0 or d.max() <= 0.15 * r + 0.1


def test_components_field():
    cloud, _ = make_plot(seed=8, size=10.0, density=50.0, components=True)
    comp = cloud["component"]
    assert comp.dtype == np.uint8
    assert set(np.unique(comp)) <= set(COMPONENTS.values())
    cls = cloud["classification"]
    assert ((comp == COMPONENTS["ground"]) == (cls == 2)).all()
    assert ((comp == COMPONENTS["noise"]) == (cls == 7)).all()
    tree = np.isin(comp, [COMPONENTS["stem"], COMPONENTS["branch"], COMPONENTS["crown"]])
    assert ((cloud["treeID"] > 0) == tree).all()


def test_no_trees():
    cloud, stems = make_plot(seed=0, size=10.0, density=30.0, n_trees=0)
    assert all(len(v) == 0 for v in stems.values())
    assert (cloud["treeID"] == 0).all()
    assert (cloud["classification"] == 2).mean() > 0.5


def test_write_stems_csv(tmp_path, backpack):
    _, stems = backpack
    path = tmp_path / "stems.csv"
    path.write_text("old contents\n")
    assert write_stems_csv(stems, path) == path
    lines = path.read_text().splitlines()
    assert lines[0] == "treeID,x,y,z_ground,height,dbh,crown_radius,crown_base"
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    assert table.shape == (len(stems["treeID"]), 8)
    for j, name in enumerate(STEM_FIELDS):
        np.testing.assert_allclose(table[:, j], stems[name], atol=1e-4)
    assert os.listdir(tmp_path) == ["stems.csv"]  # no temporary file left
    with pytest.raises(InvalidParameterError):
        write_stems_csv({k: v for k, v in stems.items() if k != "dbh"}, tmp_path / "bad.csv")
    assert not (tmp_path / "bad.csv").exists()


@pytest.mark.parametrize("kwargs", [
    dict(kind="orchard"), dict(platform="satellite"), dict(species="palm"), dict(crown_shape="cube"),
    dict(size=0.0), dict(density=-1.0), dict(n_trees=-1), dict(n_trees=2.5), dict(noise_fraction=0.9),
    dict(slope_deg=75.0), dict(seed=-1), dict(mean_height=float("nan")), dict(origin=(1.0, 2.0)),
])
def test_invalid_parameters(kwargs):
    with pytest.raises(InvalidParameterError):
        make_plot(**{"size": 10.0, "density": 10.0, **kwargs})


def test_seed_none_is_recorded_and_reproducible():
    cloud, _ = make_plot(seed=None, size=8.0, density=20.0)
    seed = int(cloud.source[len("synth(seed="):-1])
    again, _ = make_plot(seed=seed, size=8.0, density=20.0)
    np.testing.assert_array_equal(cloud.xyz, again.xyz)
