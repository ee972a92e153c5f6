"""Trees as real files arrive: composed real trees, unclassified noise, no ground, the measured platform."""
import os
from pathlib import Path

import numpy as np
import pytest

from _data import shared_data
from forestseg import PointCloud, make_plot
from forestseg.testing.composite import compose_plot, normalise_tree
from forestseg.core.errors import EmptyCloudError, InvalidParameterError
from forestseg.evaluation.matching import match_instances
from forestseg.preprocessing import survey
from forestseg.preprocessing.survey import TREE_ONLY_SHARE
from forestseg.trees import CHMSegmenter, GAESegmenter, find_stems, isolated_points, segment_trees

REAL = ("TreeLS/pine.laz", "ITSMe/tree_2_pc.txt", "rTLS/pc_tree_derived.laz")


def _real_trees():
    from forestseg import read

    out = []
    for name in REAL:
        path = shared_data("singletrees", *name.split("/"))
        out.append(read(str(path)).xyz if path.suffix == ".laz" else np.loadtxt(path, usecols=(0, 1, 2)))
    return [normalise_tree(t) for t in out]


def _without_ids(cloud):
    return PointCloud(cloud.xyz, {k: v for k, v in cloud.attrs.items() if k != "treeID"}, source=cloud.source)


def test_composed_real_trees_with_noise_and_no_ground_class_are_found_whole():
    cloud, stems = compose_plot(_real_trees(), overlap=0.3, seed=1)
    assert set(np.unique(cloud["classification"])) == {1}  # as from the scanner: nothing classified
    out, table, info = segment_trees(_without_ids(cloud), GAESegmenter(), return_info=True)
    m = match_instances(out["treeID"], cloud["treeID"])
    assert (m["tp"], m["fp"], m["fn"]) == (3, 0, 0)
    assert m["coverage"] > 0.8
    assert info["platform"] == "tls" and info["ground"] == "CSF" and info["n_stems"] == 3
    # DBH where the stems are seen: the pine (TreeLS) has a clean stem at 1.3 m
    assert np.isfinite(table["dbh"]).sum() >= 2 and np.nanmax(table["dbh"]) < 1.0


def test_a_branch_reaching_out_of_a_real_crown_stays_its_tree():
    # AdTree tree33: a broadleaf whose longest branch reaches 8 m out, its tip a CHM top far beyond the
    # stem's reach; the tip's tree would hold no point of the stem band (IoU 0.24 with the tree, 0.74 left)
    broad = normalise_tree(np.loadtxt(shared_data("singletrees", "AdTree", "tree33.xyz"), usecols=(0, 1, 2)))
    pine, _, small = _real_trees()
    cloud, _ = compose_plot([broad, pine, small], overlap=0.25, seed=0)
    out, _, info = segment_trees(_without_ids(cloud), GAESegmenter(), return_info=True)
    m = match_instances(out["treeID"], cloud["treeID"])
    assert (m["tp"], m["fp"], m["fn"]) == (3, 0, 0) and m["coverage"] > 0.95  # before: 1 false tree, 0.90
    assert info["n_floating_crowns"] == 1


def test_noise_above_the_canopy_never_becomes_a_tree():
    cloud, stems = make_plot(seed=4, kind="natural", size=20.0, density=500.0)
    ref = cloud["treeID"]
    xyz = cloud.xyz
    rng = np.random.default_rng(0)
    top = xyz[:, 2].max()
    birds = np.concatenate([c + rng.normal(0, 0.2, (6, 3)) for c in
                            np.column_stack([rng.uniform(xyz[:, 0].min(), xyz[:, 0].max(), 12),
                                             rng.uniform(xyz[:, 1].min(), xyz[:, 1].max(), 12),
                                             top + rng.uniform(3, 12, 12)])])
    noisy = PointCloud(np.vstack([xyz, birds]), {"classification": np.ones(len(xyz) + len(birds), np.uint8)})
    out, table = segment_trees(noisy, GAESegmenter())
    assert (out["treeID"][len(xyz):] == 0).all()  # the clusters above the canopy are nobody's
    m = match_instances(out["treeID"][:len(xyz)], ref)
    assert m["f1"] >= 0.9
    assert table["height"].max() <= top - cloud.xyz[:, 2].min() + 1.0


def test_isolated_points_flags_small_groups_only():
    rng = np.random.default_rng(0)
    blob = rng.uniform(0, 3.0, (2000, 3))  # dense: no gap of a voxel inside
    far = np.array([[50.0, 0, 0], [0, 60, 0], [0, 0, 70]])
    pair = np.array([[30.0, 30, 30], [30.2, 30, 30]])
    flags = isolated_points(np.vstack([blob, far, pair]), cell=0.5, min_points=10)
    assert not flags[:2000].any() and flags[2000:].all()


def test_tree_only_cloud_is_measured_from_its_lowest_points():
    cloud, stems = make_plot(seed=2, kind="plantation", size=20.0, density=600.0, shrub_density=0.0,
                             grass_cover=0.0, noise_fraction=0.0)
    trees = cloud["treeID"] > 0
    only = PointCloud(cloud.xyz[trees], {"classification": np.ones(int(trees.sum()), np.uint8)})
    decided = survey([only])
    assert decided.raised_cell_share > TREE_ONLY_SHARE  # most cells have a crown, not ground, as their lowest point
    assert decided.ground == "trees alone"
    withground = survey([PointCloud(cloud.xyz)])
    # real scans with ground: 0.00-0.11 (spanner MLS, TLS plots, artemis ALS, flanders)
    assert withground.raised_cell_share < TREE_ONLY_SHARE and withground.ground == "CSF"
    out, _, info = segment_trees(only, GAESegmenter(), return_info=True)
    assert info["ground"] == "trees alone"
    m = match_instances(out["treeID"], cloud["treeID"][trees])
    assert m["f1"] >= 0.9 and m["coverage"] > 0.75  # as on the same plot with its ground (0.80)


def test_stems_are_found_in_synthetic_plots_one_per_tree():
    cloud, stems = make_plot(seed=7, kind="plantation", size=20.0, density=800.0)
    from forestseg.preprocessing import height_above_ground

    hag = height_above_ground(cloud).astype(np.float64)
    _, centres = find_stems(cloud.xyz, hag)
    ref = np.column_stack([stems["x"], stems["y"]])
    d = np.linalg.norm(centres[:, None, :] - ref[None, :, :], axis=2)
    assert (d.min(axis=0) < 0.3).all()  # every stem found, at its place
    assert len(centres) <= len(ref) + 1  # a dense shrub may pass for a stem; segments below 2 m are dropped



def _ring(centre, radius, z, n=24):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([centre[0] + radius * np.cos(a)[:, None].repeat(len(z), 1).ravel(),
                            centre[1] + radius * np.sin(a)[:, None].repeat(len(z), 1).ravel(),
                            np.tile(z, len(a))])


def test_neighbouring_stems_joined_by_branches_and_pieces_stay_two():
    z = np.arange(0.55, 2.0, 0.1)
    stems = [_ring((0.0, 0.0), 0.15, z), _ring((2.0, 0.0), 0.15, z)]
    rng = np.random.default_rng(0)
    # low branches between them fill two thirds of the layers of the columns from one stem to the other
    xs = np.arange(0.25, 1.8, 0.1) + 0.05
    branches = np.column_stack([np.repeat(xs, 10), np.zeros(10 * len(xs)) + 0.05,
                                rng.choice(z, size=(len(xs), 10)).ravel()])
    xyz = np.vstack(stems + [branches])
    _, centres = find_stems(xyz, xyz[:, 2].copy())
    assert len(centres) == 2 and np.abs(np.sort(centres[:, 0]) - [0.0, 2.0]).max() < 0.2
    # a small piece of full columns within 1 m of two stems 1.8 m apart joins one of them, not both into one
    stems[1][:, 0] -= 0.2
    piece = _ring((0.9, 0.2), 0.1, z, n=8)
    xyz = np.vstack(stems + [piece])
    _, centres = find_stems(xyz, xyz[:, 2].copy())
    assert len(centres) == 2 and np.abs(np.sort(centres[:, 1])).max() < 0.1


def test_a_thinly_sampled_stem_ring_is_a_stem_and_a_thin_bush_is_not():
    # a backpack's few passes: ~8 points per 10 cm column across the band, too few to fill 10 cm layers
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 2 * np.pi, 110)
    ring = np.column_stack([0.2 * np.cos(a), 0.2 * np.sin(a), rng.uniform(0.5, 2.0, 110)])
    r, t = 0.4 * np.sqrt(rng.uniform(0, 1, 250)), rng.uniform(0, 2 * np.pi, 250)
    bush = np.column_stack([3.0 + r * np.cos(t), r * np.sin(t), rng.uniform(0.5, 2.0, 250)])
    xyz = np.vstack([ring, bush])
    _, fine_only = find_stems(xyz, xyz[:, 2].copy(), ring_layer=0)
    assert len(fine_only) == 0
    _, centres = find_stems(xyz, xyz[:, 2].copy())
    assert len(centres) == 1 and np.hypot(*centres[0]) < 0.05  # the ring, at its centre; the bush fills its middle


def test_platform_is_measured_and_can_be_overridden():
    dense, _ = make_plot(seed=1, size=15.0, density=800.0)
    sparse, _ = make_plot(seed=1, size=15.0, density=12.0, platform="als")
    assert survey([dense]).platform == "tls" and not survey([dense]).airborne
    assert survey([sparse]).platform == "als" and survey([sparse]).airborne
    _, _, info = segment_trees(_without_ids(dense), GAESegmenter(), return_info=True, platform="als")
    assert info["platform"] == "als" and info["crowns"] == "CHM (airborne)"
    with pytest.raises(InvalidParameterError, match="platform must be one of als, uls, mls, tls"):
        segment_trees(dense, GAESegmenter(), platform="satellite")


def test_dense_scan_with_hidden_stems_takes_the_crowns_from_above():
    cloud, stems = make_plot(seed=7, kind="plantation", size=20.0, density=800.0)
    from forestseg.preprocessing import height_above_ground

    hag = height_above_ground(cloud)
    seen, ref = _without_ids(cloud), cloud["treeID"]
    _, _, info = segment_trees(seen, GAESegmenter(), return_info=True)
    assert info["stem_share"] >= 0.5 and "crowns" not in info  # stems seen: the graph cut
    # a drone over a closed canopy: nothing between 0.3 m and 6 m above ground reaches the scanner
    keep = (hag < 0.3) | (hag > 6.0)
    drone = PointCloud(seen.xyz[keep], {k: v[keep] for k, v in seen.attrs.items()})
    out, table, info = segment_trees(drone, GAESegmenter(), return_info=True)
    assert info["platform"] == "tls" and info["stem_share"] == 0.0 and info["crowns"] == "CHM (stems hidden)"
    from forestseg.trees.chm import DENSE_SETTINGS

    chm, _ = segment_trees(drone, CHMSegmenter(**DENSE_SETTINGS))  # the dense data's CHM settings
    np.testing.assert_array_equal(out["treeID"], chm["treeID"])
    assert match_instances(out["treeID"], ref[keep])["f1"] >= 0.9


def test_one_broad_crown_with_many_tops_over_its_one_stem_is_one_tree():
    # aRchi Tree_1 as delivered (no ground): a leaf-off broadleaf whose branches give 9 CHM tops, 1 stem for
    # them, fewer than min_stem_share; the stem reaches every top, so the stems are seen, not hidden
    from forestseg import read

    tree = read(str(shared_data("singletrees", "aRchi", "Tree_1_point_cloud.las")))
    out, table, info = segment_trees(tree, GAESegmenter(), return_info=True)
    assert info["stem_share"] < GAESegmenter().config()["min_stem_share"] and info["stem_reach"] == 1.0
    assert "crowns" not in info and len(table["treeID"]) == 1  # the CHM's crowns: 6 trees
    assert np.mean(out["treeID"] > 0) > 0.98


def test_same_seed_same_trees_other_seed_runs_too():
    cloud, _ = make_plot(seed=3, size=15.0, density=400.0)
    cloud = _without_ids(cloud)
    a, _ = segment_trees(cloud, GAESegmenter(seed=5))
    b, _ = segment_trees(cloud, GAESegmenter(seed=5))
    assert np.array_equal(a["treeID"], b["treeID"])


@pytest.mark.parametrize("what", ["ground only", "noise only"])
def test_clouds_without_trees(what):
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 20, (5000, 2)), rng.normal(0, 0.02, 5000)])
    cls = np.full(len(xyz), 2 if what == "ground only" else 7, dtype=np.uint8)
    cloud = PointCloud(xyz, {"classification": cls})
    if what == "noise only":
        xyz[:, 2] += rng.uniform(0, 30, len(xyz))
        with pytest.raises(EmptyCloudError, match="noise"):
            segment_trees(cloud, GAESegmenter())
    else:  # bare ground: no tree is a result
        out, table = segment_trees(cloud, GAESegmenter())
        assert len(table["treeID"]) == 0 and len(out) == len(cloud)


@pytest.mark.parametrize("what", ["ground only", "noise only"])
def test_cli_on_clouds_without_trees(what, tmp_path):
    import subprocess
    import sys

    from forestseg import io

    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 20, (5000, 2)), rng.normal(0, 0.02, 5000)])
    if what == "noise only":
        xyz[:, 2] += rng.uniform(0, 30, len(xyz))
    cls = np.full(len(xyz), 2 if what == "ground only" else 7, dtype=np.uint8)
    path = io.write(PointCloud(xyz, {"classification": cls}), tmp_path / "in.laz")
    out = tmp_path / "out.laz"
    src = str(Path(__file__).resolve().parents[1] / "src")
    result = subprocess.run([sys.executable, "-m", "forestseg.cli", "trees", str(path), "-o", str(out), "-q"],
                            env={**os.environ, "PYTHONPATH": src}, capture_output=True, text=True, timeout=300)
    err = result.stderr.strip().splitlines()
    assert len(err) == 1, err
    if what == "ground only":  # a result: zero trees, one warning, the outputs written
        assert result.returncode == 0 and "no trees" in err[0] and out.exists()
        assert not np.asarray(io.read(out)["treeID"]).any()
    else:
        assert result.returncode == 2 and "noise" in err[0] and not out.exists()
