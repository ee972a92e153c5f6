"""segment_trees with GAESegmenter and CHMSegmenter on small synthetic plots (each test a few seconds)."""
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("torch_geometric")

from forestseg import PointCloud, make_plot  # noqa: E402
from _stands import STRAY, dome_with  # noqa: E402
from forestseg.core.errors import EmptyCloudError, InvalidParameterError  # noqa: E402
from forestseg.evaluation.matching import match_instances, match_positions  # noqa: E402
from forestseg.trees import (TABLE_FIELDS, CHMSegmenter, GAESegmenter, canopy_height_model, locate_tops,  # noqa: E402
                             segment_trees, top_dynamics, tree_table)

FAST = dict(epochs=15)


@pytest.fixture(scope="module")
def small_plot():
    cloud, stems = make_plot(seed=3, size=15.0, density=150.0, n_trees=4, kind="plantation")
    ref = cloud["treeID"].copy()
    attrs = {k: v for k, v in cloud.attrs.items() if k != "treeID"}
    return PointCloud(cloud.xyz, attrs, source=cloud.source), ref, stems


@pytest.fixture(scope="module")
def default_result(small_plot):
    cloud, _, _ = small_plot
    return segment_trees(cloud, GAESegmenter(**FAST), platform="mls")  # the graph path (150 pts/m² is sparse)


def test_default_preset_finds_the_trees(small_plot, default_result):
    cloud, ref, stems = small_plot
    out, table = default_result
    r = match_instances(out["treeID"], ref)
    assert r["f1"] >= 0.9, r
    pos = match_positions(np.column_stack([table["x"], table["y"]]), None,
                          np.column_stack([stems["x"], stems["y"]]), max_distance=2.0)
    assert pos["f1"] >= 0.9, pos


def test_labels_on_every_point_and_fields(small_plot, default_result):
    cloud, _, _ = small_plot
    out, table = default_result
    assert len(out) == len(cloud)
    assert out["treeID"].dtype == np.int32 and out["HeightAboveGround"].dtype == np.float32
    assert "treeID" not in cloud.attrs  # input unchanged
    ids = np.unique(out["treeID"])
    assert ids[0] == 0 and np.array_equal(ids[1:], np.arange(1, len(ids)))
    assert np.all(out["treeID"][np.isin(cloud["classification"], (2, 7))] == 0)  # ground, noise
    assert tuple(table) == TABLE_FIELDS
    assert np.array_equal(table["treeID"], ids[1:])
    assert np.array_equal(table["n_points"], np.bincount(out["treeID"])[1:])
    assert np.all(np.diff(table["height"]) <= 1e-9)  # ids by decreasing height


def test_points_of_one_voxel_share_a_label(small_plot, default_result):
    from forestseg import voxel_downsample

    cloud, _, _ = small_plot
    out, _ = default_result
    cfg = GAESegmenter(**FAST).config()
    tid = out["treeID"]
    sel = out["HeightAboveGround"] >= cfg["understory_height"]
    sel &= ~np.isin(cloud["classification"], (2, 7))
    _, index, _ = voxel_downsample(cloud.xyz[sel], cfg["voxel_size"])
    labels = tid[sel]
    lo = np.full(index.max() + 1, np.iinfo(np.int32).max)
    hi = np.full(index.max() + 1, -1)
    np.minimum.at(lo, index, labels)
    np.maximum.at(hi, index, labels)
    assert np.array_equal(lo, hi)


def test_same_seed_same_labels(small_plot, default_result):
    cloud, _, _ = small_plot
    out, _ = default_result
    again, _ = segment_trees(cloud, GAESegmenter(**FAST), platform="mls")
    assert np.array_equal(out["treeID"], again["treeID"])


def test_paper_preset_runs_and_is_deterministic(small_plot):
    cloud, ref, _ = small_plot
    algo = GAESegmenter(preset="paper", epochs=5, k=40, voxel_size=0.6)
    a, ta = segment_trees(cloud, algo)
    b, _ = segment_trees(cloud, algo)
    assert np.array_equal(a["treeID"], b["treeID"])
    assert len(a) == len(cloud) and a["treeID"].dtype == np.int32
    assert set(ta) == set(TABLE_FIELDS)


def test_chm_finds_tops_of_separated_trees():
    cloud, stems = make_plot(seed=5, size=24.0, density=120.0, n_trees=9, kind="plantation", platform="als")
    out, table = segment_trees(cloud, CHMSegmenter())
    assert len(table["treeID"]) == 9
    # the table's position (the crown's centroid when no stem is seen), not the apex: a flat broadleaf crown's
    # highest point can lie 4 m off its stem
    pos = match_positions(np.column_stack([table["x"], table["y"]]), table["height"],
                          np.column_stack([stems["x"], stems["y"]]), stems["height"], max_distance=3.0)
    assert pos["tp"] == 9
    assert match_instances(out["treeID"], cloud["treeID"])["f1"] == 1.0


def test_chm_smoothing_makes_one_top_of_a_crown_with_two_bumps():
    g = np.arange(-8.0, 8.0, 0.2)
    xy = np.column_stack([a.ravel() for a in np.meshgrid(g, g)])
    bump = lambda c: 0.5 * np.exp(-((xy - c) ** 2).sum(axis=1) / 0.1)  # noqa: E731
    height = 15.0 - 0.15 * (xy ** 2).sum(axis=1) + bump([-1.5, 0.0]) + bump([1.5, 0.0])  # 3 m apart
    assert len(CHMSegmenter().tops(xy, height)[0]) == 2  # both beyond the other's 2 m window radius
    assert len(CHMSegmenter(smoothing=0.5).tops(xy, height)[0]) == 1


def _dynamics_by_thresholds(chm, tops):
    """Independent reference: lower a threshold level by level until the top's 8-connected patch holds a
    higher cell; its dynamic is its height minus that level."""
    from scipy import ndimage

    levels = np.unique(chm)[::-1]
    out = []
    for r, c in tops:
        for level in levels[levels <= chm[r, c]]:
            patches, _ = ndimage.label(chm >= level, structure=np.ones((3, 3)))
            if (chm[patches == patches[r, c]] > chm[r, c]).any():
                out.append(chm[r, c] - level)
                break
        else:
            out.append(np.inf)
    return np.array(out)


def test_top_dynamics_agree_with_lowering_a_threshold():
    from scipy import ndimage

    rng = np.random.default_rng(3)
    chm = ndimage.gaussian_filter(rng.normal(size=(30, 30)) * 4.0, 1.5) + rng.uniform(0, 0.01, (30, 30))  # no ties
    tops = locate_tops(chm, 0.5, min_height=-np.inf, window=1.0)
    assert len(tops) > 5
    assert np.allclose(top_dynamics(chm, tops), _dynamics_by_thresholds(chm, tops))


def test_min_dynamic_joins_the_second_top_of_a_crown_and_keeps_its_neighbour():
    g = np.arange(-8.0, 18.0, 0.2)
    xy = np.column_stack([a.ravel() for a in np.meshgrid(g, np.arange(-8.0, 8.0, 0.2))])
    bump = lambda c: 0.5 * np.exp(-((xy - c) ** 2).sum(axis=1) / 0.1)  # noqa: E731
    dome = lambda c, top: top - 0.15 * ((xy - c) ** 2).sum(axis=1)  # noqa: E731
    broad = dome([0.0, 0.0], 15.0) + bump([-1.5, 0.0]) + bump([1.5, 0.0])  # two tops 3 m apart, saddle < 1 m
    height = np.maximum(np.maximum(broad, dome([10.0, 0.0], 14.0)), 0.0)  # a neighbour behind a 3 m saddle
    cloud = PointCloud(np.column_stack([xy, height]), {"classification": np.where(height > 0, 1, 2).astype(np.uint8)})
    truth = np.where(height < 2.0, 0, np.where(broad >= dome([10.0, 0.0], 14.0), 1, 2))
    assert len(segment_trees(cloud, CHMSegmenter(min_dynamic=0, relative_dynamic=0))[1]["treeID"]) == 3
    for algo in (CHMSegmenter(), CHMSegmenter(min_dynamic=0.75, relative_dynamic=0),
                 CHMSegmenter(crowns="dalponte")):
        out, table = segment_trees(cloud, algo)
        assert len(table["treeID"]) == 2
        assert match_instances(out["treeID"], truth)["f1"] == 1.0



def test_chm_crowns_take_the_stem_below_them_but_not_ground_or_noise():
    g = np.arange(-4.0, 4.0, 0.25)
    xy = np.column_stack([a.ravel() for a in np.meshgrid(g, g)])
    crown = np.column_stack([xy, 12.0 - 0.3 * (xy ** 2).sum(axis=1)])
    crown = crown[crown[:, 2] > 6.0]
    stem = np.column_stack([np.full(25, 0.1), np.full(25, 0.1), np.linspace(0.5, 6.5, 25)])
    shrub = np.array([[5.0, 5.0, 1.0], [5.1, 5.0, 1.2], [5.0, 5.1, 1.1]])  # under no crown
    ground = np.column_stack([xy * 1.5, np.zeros(len(xy))])
    xyz = np.vstack([crown, stem, shrub, [[0.2, 0.2, 1.0]], ground])
    cls = np.r_[np.ones(len(crown) + len(stem) + 3, np.uint8), [7], np.full(len(ground), 2, np.uint8)]
    cloud = PointCloud(xyz, {"classification": cls})
    out, table = segment_trees(cloud, CHMSegmenter())
    tree = np.asarray(out["treeID"])
    n_crown = len(crown)
    assert len(table["treeID"]) == 1 and (tree[:n_crown + len(stem)] == 1).all()
    assert (tree[n_crown + len(stem):] == 0).all()  # the lone shrub, the noise point and the ground
    assert (table["x"][0], table["y"][0]) == (0.1, 0.1)  # a stem through the band: its position
    off = np.asarray(segment_trees(cloud, CHMSegmenter(low_points_from=False))[0]["treeID"])
    assert np.array_equal(off, np.where((cls == 1) & (xyz[:, 2] >= 2.0) & (tree == 1), 1, 0))  # from 2 m up
    grass = np.asarray(segment_trees(cloud, CHMSegmenter(low_points_from=1.0))[0]["treeID"])
    assert np.array_equal(grass, np.where((cls == 1) & (xyz[:, 2] >= 1.0) & (tree == 1), 1, 0))


def test_tree_position_ignores_low_points_that_are_no_stem():
    crown = np.array([[0, 0, 10], [4, 0, 10], [4, 4, 10], [0, 4, 12.0]])
    spread = np.array([[0.2, 0.2, 1.0], [3.8, 0.2, 1.2], [3.8, 3.8, 0.9], [0.2, 3.8, 1.1]])  # over the footprint
    hanging = np.array([[0.5, 3.5, 1.8], [0.6, 3.4, 1.9], [0.4, 3.6, 1.7]])  # a crown's underside, at the top
    xyz = np.vstack([crown, spread, crown + [10, 0, 0], hanging + [10, 0, 0]]).astype(float)
    t = tree_table(xyz, xyz[:, 2].copy(), np.repeat([1, 2], [8, 7]))
    assert (t["x"][0], t["y"][0]) == (2.0, 2.0)  # the centroid of its points
    assert (t["x"][1], t["y"][1]) == (np.round(np.r_[crown[:, 0] + 10, hanging[:, 0] + 10].mean(), 2),
                                      np.round(np.r_[crown[:, 1], hanging[:, 1]].mean(), 2))


def test_locate_tops_fixed_and_variable_window():
    chm = np.zeros((40, 40))
    yy, xx = np.mgrid[0:40, 0:40]
    for (r, c, h) in ((10, 10, 20.0), (10, 30, 15.0), (30, 20, 25.0)):
        chm = np.maximum(chm, h - 0.8 * np.hypot(yy - r, xx - c))
    tops = locate_tops(chm, 0.5, min_height=2.0)
    assert sorted(map(tuple, tops.tolist())) == [(10, 10), (10, 30), (30, 20)]
    assert len(locate_tops(chm, 0.5, min_height=21.0)) == 1
    # a window wider than the spacing keeps only the highest
    assert locate_tops(chm, 0.5, window=40.0).tolist() == [[30, 20]]


def test_canopy_height_model_fills_small_gaps():
    xy = np.array([[x + 0.25, y + 0.25] for x in np.arange(0, 3, 0.5) for y in np.arange(0, 3, 0.5)
                   if not (x == 1.0 and y == 1.0)])
    chm, origin, cell = canopy_height_model(xy, np.full(len(xy), 5.0), resolution=0.5)
    assert chm.shape == (6, 6) and np.all(chm == 5.0)
    chm0, _, _ = canopy_height_model(xy, np.full(len(xy), 5.0), resolution=0.5, fill_passes=0)
    assert np.isnan(chm0[2, 2]) and np.isnan(chm0).sum() == 1


def test_the_thinned_chm_is_the_mean_highest_return_of_random_thinnings():
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 2, (60, 2))
    height = rng.uniform(2, 20, 60)
    keep = 0.3
    thinned, _, _ = canopy_height_model(xy, height, resolution=0.5, fill_passes=0, keep=keep)
    full, origin, cell = canopy_height_model(xy, height, resolution=0.5, fill_passes=0)
    flat = cell[:, 0] * full.shape[1] + cell[:, 1]
    # independent reference: the per-cell highest of many random thinnings, an empty draw 0 m
    draws = 20000
    total = np.zeros(full.size)
    for _ in range(draws):
        kept = rng.random(len(xy)) < keep
        top = np.zeros(full.size)
        np.maximum.at(top, flat[kept], height[kept])
        total += top
    filled = ~np.isnan(full.ravel())
    assert np.allclose(thinned.ravel()[filled], total[filled] / draws, atol=0.25)
    assert np.array_equal(np.isnan(thinned), np.isnan(full))  # no cell gains or loses points
    assert np.all(thinned.ravel()[filled] <= full.ravel()[filled])
    assert np.array_equal(canopy_height_model(xy, height, 0.5, 0, keep=1.0)[0], full, equal_nan=True)


def test_a_cloud_no_denser_than_max_density_keeps_the_highest_return():
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 20, (4000, 2))
    height = 15.0 - np.hypot(xy[:, 0] - 10, xy[:, 1] - 10) + rng.uniform(0, 1, 4000)
    seg = CHMSegmenter(max_density=20.0)
    plain = CHMSegmenter(max_density=False).tops(xy, height, density=10.0)[1]
    assert np.array_equal(seg.tops(xy, height, density=10.0)[1], plain, equal_nan=True)
    assert np.array_equal(seg.tops(xy, height)[1], plain, equal_nan=True)  # density unknown
    denser = seg.tops(xy, height, density=40.0)[1]
    assert np.nanmax(plain - denser) > 0 and np.all((plain - denser)[~np.isnan(plain)] >= 0)
    # in segment: airborne clouds only; dense ground-based and drone scans keep their highest return
    from forestseg.trees.segment import SegmentContext

    xyz = np.column_stack([xy, height])
    none = np.zeros(len(xyz), dtype=bool)
    for airborne, same in ((False, True), (True, False)):
        labels = [CHMSegmenter(max_density=m).segment(SegmentContext(xyz, none, none, height, {"points_per_m2": 400.0},
                                                                     airborne)) for m in (20.0, False)]
        assert np.array_equal(*labels) == same


def test_tree_table_stem_position_and_hull():
    # tree 1: square crown 2x2 m at 10 m plus stem points at (0.5, 0.5) in the stem band
    crown = np.array([[0, 0, 10], [2, 0, 10], [2, 2, 10], [0, 2, 12.0]])
    stem = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, 1.5], [0.5, 0.5, 0.5]])
    lone = np.array([[10, 10, 8.0], [11, 10, 7.0]])  # tree 2: no stem points
    xyz = np.vstack([crown, stem, lone]).astype(float)
    t = tree_table(xyz, xyz[:, 2].copy(), np.array([1, 1, 1, 1, 1, 1, 1, 2, 2]))
    assert t["treeID"].tolist() == [1, 2]
    assert (t["x"][0], t["y"][0]) == (0.5, 0.5)
    assert (t["x"][1], t["y"][1]) == (10.5, 10.0)  # no stem seen: the centroid of its points
    assert (t["apex_x"][0], t["apex_y"][0], t["apex_z"][0], t["height"][0]) == (0, 2, 12, 12)
    assert t["crown_area"][0] == pytest.approx(4.0) and t["crown_area"][1] == 0.0
    assert t["crown_diameter"][0] == round(2 * np.sqrt(4 / np.pi), 2)  # lengths to the centimetre
    assert t["n_points"].tolist() == [7, 2]
    # crown base: the lowest point more than 1 m from the stem axis; no DBH without points at 1.3 m
    assert t["crown_base_height"][0] == 10.0 and np.isnan(t["dbh"]).all()


def test_tree_table_stands_a_tree_at_its_stem_not_among_its_saplings():
    rng = np.random.default_rng(5)
    a, z = np.linspace(0, 2 * np.pi, 60, endpoint=False), np.arange(0.35, 2.0, 0.05)
    ring = np.column_stack([0.2 * np.cos(a).repeat(len(z)), 0.2 * np.sin(a).repeat(len(z)), np.tile(z, len(a))])
    # the same tree's crown and, 4 m off, a thicket of saplings through the stem band (spread of its low
    # points: 2 m RMS, more than max_stem_spread)
    crown = np.column_stack([rng.uniform(-1, 5, 3000), rng.uniform(-2, 2, 3000), rng.uniform(5, 10, 3000)])
    r, t = 0.6 * np.sqrt(rng.uniform(0, 1, 3000)), rng.uniform(0, 2 * np.pi, 3000)
    thicket = np.column_stack([4 + r * np.cos(t), r * np.sin(t), rng.uniform(0.3, 2.0, 3000)])
    # tree 2: a noisy ring of branch stubs 0.45 m round a hidden stem passes the 20 % misfit, not a stem's few cm
    b = rng.uniform(0, 2 * np.pi, 400)
    rb = 0.45 + rng.normal(0, 0.06, 400)
    whorl = np.column_stack([20 + rb * np.cos(b), rb * np.sin(b), rng.uniform(1.2, 1.4, 400)])
    top = np.array([[20.0, 0.0, 8.0]])
    xyz = np.vstack([ring, crown, thicket, whorl, top])
    tree = np.repeat([1, 2], [len(ring) + len(crown) + len(thicket), len(whorl) + 1])
    t = tree_table(xyz, xyz[:, 2].copy(), tree)
    assert np.hypot(t["x"][0], t["y"][0]) < 0.02 and t["dbh"][0] == pytest.approx(0.4, abs=0.01)
    assert np.isnan(t["dbh"][1])


def test_ground_by_csf_when_no_class_2():
    cloud, stems = make_plot(seed=5, size=24.0, density=120.0, n_trees=9, kind="plantation", platform="als")
    cls = cloud["classification"].copy()
    cls[cls == 2] = 1
    bare = cloud.with_fields(classification=cls)
    out, table = segment_trees(bare, CHMSegmenter())
    assert 8 <= len(table["treeID"]) <= 10  # CSF's ground differs a little from the exact one
    assert np.abs(np.median(out["HeightAboveGround"][cloud["classification"] == 2])) < 0.3


def test_bad_inputs(small_plot):
    cloud, _, _ = small_plot
    with pytest.raises(InvalidParameterError, match="preset must be one of"):
        GAESegmenter(preset="fancy")
    with pytest.raises(InvalidParameterError):
        GAESegmenter(k=0)
    with pytest.raises(InvalidParameterError):
        GAESegmenter(graph="4d")
    with pytest.raises(InvalidParameterError):
        CHMSegmenter(resolution=-1)
    with pytest.raises(InvalidParameterError, match="segment_trees"):
        from forestseg import CSF
        segment_trees(cloud, CSF())
    flat = cloud.subset(cloud["classification"] == 2)  # ground only: nothing above 2 m, no trees is a result
    for algo in (GAESegmenter(**FAST), CHMSegmenter()):
        out, table = segment_trees(flat, algo)
        assert len(table["treeID"]) == 0 and not np.asarray(out["treeID"]).any() and len(out) == len(flat)
    tiny = cloud.subset(np.r_[np.flatnonzero(cloud["classification"] == 2)[:200],
                              np.flatnonzero(cloud["z"] > np.median(cloud["z"]) + 8)[:60]])
    with pytest.raises(EmptyCloudError, match="k="):
        segment_trees(tiny, GAESegmenter(preset="paper", epochs=1))


def test_locate_tops_points():
    from forestseg.trees import locate_tops_points

    xy = np.array([[0, 0], [1, 0], [10, 0], [11, 0], [30, 0], [30.5, 0]], dtype=float)
    h = np.array([20, 15, 10, 12, 1.0, 1.5])
    assert locate_tops_points(xy, h, min_height=2.0).tolist() == [0, 3]  # 1.5 m: below min_height
    assert locate_tops_points(xy, h, min_height=2.0, window=30.0).tolist() == [0]
    # equal heights within a window: one top
    assert locate_tops_points(np.array([[0, 0], [1, 0.0]]), np.array([5.0, 5.0])).tolist() == [0]


@pytest.mark.parametrize("window", [None, 3.0])
def test_locate_tops_points_equal_the_point_by_point_definition(window, monkeypatch):
    from scipy.spatial import cKDTree

    from forestseg.trees import chm, locate_tops_points

    monkeypatch.setattr(chm, "TOPS_BLOCK", 1000)  # several blocks of candidates

    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 60, (6000, 2))
    h = np.round(rng.uniform(0, 25, len(xy)), 1)  # rounded: ties within a window
    radius = 0.5 * (np.full(len(xy), window) if window else 0.07 * h + 3.0)
    tree = cKDTree(xy)
    expected = [i for i in np.flatnonzero(h >= 2.0)
                if all(h[j] < h[i] or (h[j] == h[i] and j >= i) for j in tree.query_ball_point(xy[i], radius[i]))]
    assert locate_tops_points(xy, h, min_height=2.0, window=window).tolist() == expected


def test_a_stemless_tree_above_the_stem_band_joins_the_tree_it_touches_most():
    from forestseg.trees.gae import join_floating

    # nodes: stem trees 1 and 2 (labels <= n_stems); tree 3 (no stem) floats at 4-6 m beside tree 1;
    # tree 4 (no stem) comes down to the ground and stays
    label = np.array([1, 1, 1, 2, 2, 3, 3, 3, 4, 4, 4])
    hag = np.array([0.5, 3.0, 6.0, 0.5, 6.0, 4.0, 5.0, 6.0, 0.3, 0.8, 1.5])
    src = np.array([0, 1, 2, 2, 4, 5, 6, 8, 9, 10])
    dst = np.array([1, 2, 5, 6, 7, 6, 7, 9, 10, 4])
    info = {}
    ctx = type("Ctx", (), {"info": info})()
    out = join_floating(label, hag, src, dst, 2, ctx)
    assert out.tolist() == [1, 1, 1, 2, 2, 1, 1, 1, 4, 4, 4]  # tree 3: two edges to tree 1, one to tree 2
    assert info["n_floating_crowns"] == 1


def test_airborne_tree_table_measures_no_dbh_and_only_a_seen_crown_base():
    crown = np.array([[0, 0, 10], [2, 0, 10], [2, 2, 10], [0, 2, 12.0]])
    ring = np.column_stack([0.5 + 0.3 * np.cos(np.arange(8)), 0.5 + 0.3 * np.sin(np.arange(8)), np.full(8, 1.3)])
    high = np.array([[10, 10, 8.0], [11, 10, 7.0], [10, 11, 6.5]])  # a crown above a gap: base seen at 6.5 m
    xyz = np.vstack([crown, ring, high]).astype(float)
    tree = np.repeat([1, 2], [12, 3])
    dense = tree_table(xyz, xyz[:, 2].copy(), tree)
    assert np.isfinite(dense["dbh"][0])  # a ring of points at 1.3 m: a stem, from the ground
    t = tree_table(xyz, xyz[:, 2].copy(), tree, airborne=True)
    assert np.isnan(t["dbh"]).all()  # from above, points at 1.3 m are no stem section
    assert np.isnan(t["crown_base_height"][0]) and t["crown_base_height"][1] == 6.5


def test_chm_crowns_of_a_handful_of_points_are_no_trees():
    cloud, start = dome_with(STRAY)
    out, table, info = segment_trees(cloud, CHMSegmenter(), return_info=True)
    assert len(table["treeID"]) == 1 and info["min_tree_points"] > 12
    assert (np.asarray(out["treeID"])[start:start + 12] == 0).all()
    assert info["n_small_crowns"] == 1
    # no crown takes their cells once their top is gone: they are counted among the points dropped
    assert info["n_small_crown_points_dropped"] == 12
    assert len(segment_trees(cloud, CHMSegmenter(min_crown_area=0))[1]["treeID"]) == 2


def test_chm_tree_left_with_a_handful_of_points_above_its_understorey_is_no_tree():
    # a dozen returns at 20 m over shrubs at 3 m in the same cells: the crown holds enough points only with the
    # shrubs, and the crown gap leaves them out of the tree
    top = np.column_stack([8.0 + 0.1 * (np.arange(12) % 4), 8.0 + 0.1 * (np.arange(12) // 4), np.full(12, 20.0)])
    shrub = np.column_stack([8.0 + 0.05 * (np.arange(40) % 8), 8.0 + 0.05 * (np.arange(40) // 8),
                             3.0 + 0.01 * np.arange(40)])
    cloud, start = dome_with(np.vstack([top, shrub]))
    out, table, info = segment_trees(cloud, CHMSegmenter(), return_info=True)
    tree = np.asarray(out["treeID"])
    assert 12 < info["min_tree_points"] < 52 and info["n_small_crowns"] == 0
    assert len(table["treeID"]) == 1 and (tree[start:start + 52] == 0).all()
    # the three crown points the high top took by crown_reassign went back to their crown
    assert info["n_small_crown_points_dropped"] == 12
    assert len(segment_trees(cloud, CHMSegmenter(crown_gap=False))[1]["treeID"]) == 2


def test_sparse_cloud_gets_chm_cells_of_its_point_spacing(caplog):
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 60, (3000, 2))  # under one point per m²
    height = np.maximum(12.0 - 0.5 * np.hypot(*(xy - 30.0).T), 0.0)
    cls = np.where(height > 0, 1, 2).astype(np.uint8)
    cloud = PointCloud(np.column_stack([xy, height]), {"classification": cls})
    with caplog.at_level("WARNING"):
        _, table, info = segment_trees(cloud, CHMSegmenter(), return_info=True)
    assert info["chm_cell_m"] > 0.5 and len(table["treeID"]) >= 1
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and "points per m²" in warned[0] and "CHM cells of" in warned[0]


def test_a_tree_of_a_sparse_cloud_holds_three_points_or_more():
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 60, (3000, 2))  # 0.83 points per m²: 1 m² of crown would ask for 1 point
    height = np.maximum(12.0 - 0.5 * np.hypot(*(xy - 30.0).T), 0.0)
    cloud = PointCloud(np.column_stack([xy, height]), {"classification": np.where(height > 0, 1, 2).astype(np.uint8)})
    _, table, info = segment_trees(cloud, CHMSegmenter(), return_info=True)
    assert info["min_tree_points"] == 3 and np.min(table["n_points"]) >= 3
    _, every, _ = segment_trees(cloud, CHMSegmenter(min_crown_area=0), return_info=True)
    assert np.min(every["n_points"]) < 3  # the crowns the floor leaves out
    dropped = info["n_small_crown_points_dropped"]
    assert dropped > 0 and np.sum(every["n_points"]) - np.sum(table["n_points"]) == dropped


def test_airborne_crown_settings_are_reachable_under_the_default_method():
    from forestseg.products.config import load_config

    algo = GAESegmenter(min_dynamic=1.0, window=4.0, min_tree_height=3.0)
    chm = algo.airborne_segmenter()
    assert (chm.min_dynamic, chm.window, chm.min_height) == (1.0, 4.0, 3.0)
    assert GAESegmenter().airborne_segmenter().params() == CHMSegmenter().params()
    config, given = load_config(sets=["trees.min_dynamic=1", "trees.crown_gap=false"])
    assert config["trees"]["method"] == "gae" and config["trees"]["min_dynamic"] == 1.0
    assert config["trees"]["crown_gap"] is False


def test_crown_points_nearer_another_top_go_to_that_tree():
    from forestseg.trees.chm import reassign_to_nearer_tops

    tops = np.array([[0.0, 0.0, 20.0], [6.0, 0.0, 12.0]])  # a tall tree and a lower neighbour 6 m east
    xy = np.array([[1.0, 0.0], [4.0, 0.0], [5.0, 0.0], [5.0, 0.0], [3.2, 0.0]])
    height = np.array([19.0, 10.0, 11.0, 14.0, 9.0])
    labels = np.array([1, 1, 1, 1, 0])  # the flood gave the tall crown its neighbour's flank
    out = reassign_to_nearer_tops(xy, height, labels, tops, 0.7)
    # 4 m from its top, 2 m from the other: moves; 5 m / 1 m: moves; above the lower top: stays; no tree: stays
    assert out.tolist() == [1, 2, 2, 1, 0]
    assert reassign_to_nearer_tops(xy, height, labels, tops, 0.4).tolist() == [1, 1, 2, 1, 0]  # 2 / 4 = 0.5
    # two crowns, on by default and off, give the two trees
    g = np.arange(-9.0, 9.0, 0.25)
    pxy = np.column_stack([a.ravel() for a in np.meshgrid(g, g)])
    h = np.maximum(16.0 - 0.3 * np.hypot(pxy[:, 0] + 4, pxy[:, 1]) ** 2, 12.0 - 0.3 * np.hypot(pxy[:, 0] - 4,
                                                                                            pxy[:, 1]) ** 2)
    keep = h > 2.5
    cloud = PointCloud(np.column_stack([pxy[keep], h[keep]]), {"classification": np.ones(keep.sum(), np.uint8)})
    a = np.asarray(segment_trees(cloud, CHMSegmenter())[0]["treeID"])
    b = np.asarray(segment_trees(cloud, CHMSegmenter(crown_reassign=False))[0]["treeID"])
    assert len(np.unique(a[a > 0])) == len(np.unique(b[b > 0])) == 2
    with pytest.raises(InvalidParameterError):
        CHMSegmenter(crown_reassign=1.5)


def test_a_cells_own_window_decides_whether_it_is_a_top():
    from scipy import ndimage

    rng = np.random.default_rng(4)
    chm = ndimage.gaussian_filter(rng.normal(size=(60, 80)) * 5.0, 2.0) + 10.0
    fixed = {w: {tuple(t) for t in locate_tops(chm, 0.5, 2.0, w)} for w in (1.5, 3.0)}
    assert {tuple(t) for t in locate_tops(chm, 0.5, 2.0, 3.0, windows=np.full(chm.shape, 3.0))} == fixed[3.0]
    windows = np.where(np.arange(80) < 40, 1.5, 3.0)[None, :].repeat(60, axis=0)  # west narrow, east wide
    mixed = {tuple(t) for t in locate_tops(chm, 0.5, 2.0, 3.0, windows=windows)}
    assert mixed == {t for t in fixed[1.5] if t[1] < 40} | {t for t in fixed[3.0] if t[1] >= 40}
    assert len(fixed[1.5]) > len(fixed[3.0])


def test_a_narrow_crown_shows_a_smaller_blob_than_a_broad_one():
    from forestseg.trees.chm import BLOB_RADII, blob_radius

    g = np.arange(-8.0, 8.0, 0.5) + 0.25
    d = np.hypot(*np.meshgrid(g, g))
    apex = np.unravel_index(np.argmin(d), d.shape)
    found = []
    for radius in (1.0, 3.0):
        chm = 15.0 * np.maximum(0.0, 1.0 - d / radius)
        chm[chm <= 0] = np.nan  # empty cells around the crown
        found.append(blob_radius(chm, 0.5)[apex])
    assert found[0] < found[1] and set(found) <= set(BLOB_RADII)
    assert CHMSegmenter(blob_window=False).blob_window is False
    with pytest.raises(InvalidParameterError):
        CHMSegmenter(blob_window=0.0)
    assert GAESegmenter(blob_window=0.5).airborne_segmenter().blob_window == 0.5


def test_the_strongest_blob_agrees_with_scipys_laplacian_of_gaussian():
    from scipy import ndimage

    from forestseg.trees.chm import strongest_blob

    rng = np.random.default_rng(3)
    sigmas = np.array([1.0, 1.5, 2.5, 4.0])
    for shape in ((1, 1), (1, 7), (40, 3), (37, 52)):
        h = ndimage.gaussian_filter(rng.uniform(0, 25, shape), 2.0)
        smoothed = np.stack([ndimage.gaussian_filter(h, s, mode="constant") for s in sigmas])
        # the same 5-point Laplacian, by scipy's own filter on the smoothed grids (cells outside count as 0)
        laplace = np.stack([ndimage.laplace(g, mode="constant") for g in smoothed])
        expected = np.argmax(-(sigmas ** 2)[:, None, None] * laplace, axis=0)
        assert np.array_equal(strongest_blob(smoothed, sigmas), expected)


def _reassigned_by_brute_force(xy, height, labels, tops, ratio, k=8):
    """Independent reference: every top's distance to every point; of the k nearest tops (ties by index), the
    nearest not lower than the point, when nearer than ratio x the distance to its own top."""
    out = labels.copy()
    for i in np.flatnonzero(labels > 0):
        d = np.sqrt(((tops[:, :2] - xy[i]) ** 2).sum(axis=1))
        own = np.hypot(*(xy[i] - tops[labels[i] - 1, :2]))
        nearest = np.lexsort((np.arange(len(tops)), d))[:k]
        for j in nearest:
            if tops[j, 2] >= height[i] and d[j] < ratio * own:
                out[i] = j + 1
                break
    return out


def test_crown_reassignment_agrees_with_a_brute_force_search():
    from forestseg.trees.chm import reassign_to_nearer_tops

    rng = np.random.default_rng(5)
    for case in range(40):
        n_tops, side = int(rng.integers(2, 40)), float(rng.uniform(5, 80))
        squash = (1.0, 0.02, 0.0)[case % 3]  # a plot, a strip of tops, tops on a line
        tops = np.column_stack([rng.uniform(0, side, n_tops), rng.uniform(0, side * squash, n_tops),
                                rng.uniform(2, 30, n_tops)])
        tops[:, :2] = np.round(tops[:, :2], 1)  # coordinates on a 0.1 m grid: ties in distance occur
        tops[rng.integers(0, n_tops), 2] = np.inf  # a top without a point: above every point
        xy = np.round(rng.uniform(-5, side + 5, (500, 2)), 1)
        height = rng.uniform(0, 30, 500)
        labels = rng.integers(0, n_tops + 1, 500)
        for ratio in (0.3, 0.7, 0.95):
            assert np.array_equal(reassign_to_nearer_tops(xy, height, labels, tops, ratio),
                                  _reassigned_by_brute_force(xy, height, labels, tops, ratio))


def _flooded_with_heapq(h, tops, floor, climb):
    """Independent reference: the priority flood written with Python's heapq."""
    import heapq

    rows, cols = h.shape
    labels = np.zeros(h.shape, np.int64)
    heap, count = [], 0
    ceiling = [0.0] + [climb * h[r, c] for r, c in tops]
    for k, (r, c) in enumerate(tops):
        if labels[r, c] == 0:
            labels[r, c] = k + 1
            heapq.heappush(heap, (-h[r, c], count, r, c))
            count += 1
    while heap:
        _, _, r, c = heapq.heappop(heap)
        for rr in range(max(r - 1, 0), min(r + 2, rows)):
            for cc in range(max(c - 1, 0), min(c + 2, cols)):
                if labels[rr, cc] == 0 and h[rr, cc] > floor and h[rr, cc] <= ceiling[labels[r, c]]:
                    labels[rr, cc] = labels[r, c]
                    heapq.heappush(heap, (-h[rr, cc], count, rr, cc))
                    count += 1
    return labels


def test_the_crowns_flood_agrees_with_a_heapq_flood():
    from scipy import ndimage

    from forestseg.trees.chm import CLIMB, flood_crowns

    rng = np.random.default_rng(8)
    for case in range(6):
        h = ndimage.gaussian_filter(rng.normal(size=(40, 50)) * 6.0, 1.5) + 8.0
        if case % 2:
            h = np.round(h, 0)  # plateaus: ties decided by the order cells were reached
        h[rng.uniform(size=h.shape) < 0.1] = -np.inf  # empty cells
        tops = locate_tops(np.where(np.isinf(h), np.nan, h), 0.5, min_height=2.0, window=2.0)
        assert len(tops) > 10
        assert np.array_equal(flood_crowns(h, tops, 2.0, CLIMB), _flooded_with_heapq(h, tops, 2.0, CLIMB))
    # two tops on a plateau: their border is decided by the order of reaching alone
    h = np.full((301, 301), 10.0)
    tops = np.array([[100, 100], [200, 230]])
    assert np.array_equal(flood_crowns(h, tops, 2.0, CLIMB), _flooded_with_heapq(h, tops, 2.0, CLIMB))


def test_crown_base_gaps_is_the_top_of_each_trees_highest_gap():
    from forestseg.trees.chm import crown_base_gaps

    rng = np.random.default_rng(2)
    labels = np.where(rng.uniform(size=3000) < 0.3, 0, rng.integers(1, 40, 3000))
    height = rng.uniform(0, 30, 3000) ** 2 / 30.0
    base = crown_base_gaps(labels, height, 1.5)
    for lab in range(1, 40):
        h = np.sort(height[labels == lab])
        upper = h[1:][np.diff(h) > 1.5]
        assert base[lab] == (upper.max() if len(upper) else -np.inf)
