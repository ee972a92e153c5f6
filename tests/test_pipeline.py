import tomllib

import laspy
import numpy as np
import pytest

from forestseg import PointCloud
from forestseg import io
from forestseg.products.config import default_config, load_config
from forestseg.cli.main import main
from forestseg.products.run import OUTPUT_FILES
from forestseg.testing.synth import make_plot
from _stands import STRAY, dome_with


def test_default_config_round_trips(capsys):
    assert main(["config", "--default"]) == 0
    text = capsys.readouterr().out
    assert tomllib.loads(text) == default_config()
    assert load_config(None)[0]["trees"]["method"] == "gae"


@pytest.mark.parametrize("text, message", [
    ("[ground]\nrigidness = 2\n\n[trees]\nmethod = 'chm'\nepochs = 3\n", r":6: unknown key 'epochs' in trees.method=chm"),
    ("[ground]\nrigidness = 'soft'\n", r":2: \[ground\] rigidness must be one of 1, 2, 3, got 'soft'"),
    ("[grund]\nrigidness = 2\n", r":1: unknown section \[grund\]"),
    ("[ground\n", "not valid TOML"),
])
def test_bad_config_names_key_and_line(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(Exception, match=message):
        load_config(path)


@pytest.fixture(scope="module")
def small_plot(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    cloud, stems = make_plot(seed=4, density=40)
    attrs = {k: v for k, v in cloud.attrs.items() if k != "treeID"}
    plot = io.write(PointCloud(cloud.xyz, attrs), root / "plot.laz")
    reference = io.write(cloud, root / "reference.laz")
    config = root / "chm.toml"
    config.write_text("[trees]\nmethod = \"chm\"\n\n[layers]\nmin_points = 200\n")
    return plot, reference, config


def test_run_writes_every_product_and_refuses_to_overwrite(small_plot, tmp_path, capsys):
    plot, reference, config = small_plot
    out = tmp_path / "out"
    assert main(["run", str(plot), "-o", str(out), "--config", str(config), "--reference", str(reference), "-q"]) == 0
    for name in OUTPUT_FILES + ("layers.csv", "height_slices.csv", "vertical_slices.csv", "profile.png"):
        assert (out / name).exists(), name
    las = laspy.read(out / "cloud.laz")
    assert set(np.unique(las.classification)) <= {2, 3, 4, 5, 7, 1}
    for name in ("HeightAboveGround", "treeID", "layer", "planarity"):
        assert name in las.point_format.dimension_names, name
    resolved = tomllib.loads((out / "config.toml").read_text())
    assert resolved["trees"]["method"] == "chm" and "forestseg_version" in resolved
    capsys.readouterr()
    assert main(["run", str(plot), "-o", str(out), "--config", str(config), "-q"]) == 2
    assert "another run's results" in capsys.readouterr().err


def test_the_in_memory_run_gives_the_feature_kernel_every_thread(small_plot, tmp_path, monkeypatch):
    """Over tiles each worker takes one core's share; in memory the run's features take them all, as the
    features verb does."""
    from forestseg.features.geometric import kernel_threads
    from forestseg.layers import vegetation

    threads, compute = [], vegetation.compute_features

    def recording(*args, **kwargs):
        threads.append(kwargs.get("n_jobs"))
        return compute(*args, **kwargs)

    monkeypatch.setattr(vegetation, "compute_features", recording)
    plot, _, config = small_plot
    assert main(["run", str(plot), "-o", str(tmp_path / "out"), "--config", str(config), "-q"]) == 0
    assert threads == [kernel_threads()]
    vegetation.vegetation_layers(io.read(plot), 0.5, min_points=200, quiet=True)
    assert threads[1:] in ([None], [kernel_threads()])  # None: compute_features' every thread


def test_run_with_a_broken_config_leaves_nothing(small_plot, tmp_path, capsys):
    plot, _, _ = small_plot
    bad = tmp_path / "bad.toml"
    bad.write_text("[features]\nradius = \"big\"\n")
    out = tmp_path / "never"
    assert main(["run", str(plot), "-o", str(out), "--config", str(bad), "-q"]) == 2
    err = capsys.readouterr().err
    assert "radius" in err and ":2:" in err and not out.exists()


def test_view_command(small_plot, tmp_path, capsys):
    plot, _, _ = small_plot
    out = tmp_path / "view.html"
    assert main(["view", str(plot), "-o", str(out), "--color-by", "intensity", "-q"]) == 0
    html = out.read_text()
    assert "<canvas" in html and "Content-Security-Policy" in html and "https://" not in html
    assert main(["view", str(plot), "-o", str(tmp_path / "v2.html"), "--color-by", "colour"]) == 2
    assert "no field 'colour'" in capsys.readouterr().err and not (tmp_path / "v2.html").exists()


def _classified(tmp_path, name="classified.laz", seed=5):
    """A plot with vendor classes: ground 2, water 9 on some ground, vegetation 3/4/5 by height, 7 on a few."""
    from forestseg import classify_ground, normalize_height

    cloud, _ = make_plot(seed=seed, density=40)
    attrs = {k: v for k, v in cloud.attrs.items() if k != "treeID"}
    cloud = normalize_height(classify_ground(PointCloud(cloud.xyz, attrs)))
    h = np.asarray(cloud["HeightAboveGround"])
    cls = np.where(cloud["classification"] == 2, 2, np.where(h < 0.5, 3, np.where(h < 2, 4, 5))).astype(np.uint8)
    cls[np.flatnonzero(cls == 2)[:50]] = 9
    cls[np.flatnonzero(cls == 5)[:20]] = 7
    attrs = {k: v for k, v in cloud.attrs.items() if k != "HeightAboveGround"}
    attrs["classification"] = cls
    return io.write(PointCloud(cloud.xyz, attrs, cloud.header), tmp_path / name)


def test_run_keeps_vendor_classes_unless_asked(small_plot, tmp_path):
    _, _, config = small_plot
    source = _classified(tmp_path)
    vendor = laspy.read(source).classification
    out = tmp_path / "keep"
    assert main(["run", str(source), "-o", str(out), "--config", str(config), "-q"]) == 0
    las = laspy.read(out / "cloud.laz")
    assert np.array_equal(las.classification, vendor)  # water stays water, 3/4/5 stay as the vendor set them
    ours = np.asarray(las["forestseg_class"])
    assert set(np.unique(ours)) <= {1, 2, 3, 4, 5, 7, 9} and (ours[np.asarray(vendor) == 7] == 7).all()
    rewritten = tmp_path / "rewrite"
    assert main(["run", str(source), "-o", str(rewritten), "--config", str(config), "--write-classes", "-q"]) == 0
    las = laspy.read(rewritten / "cloud.laz")
    assert np.array_equal(np.asarray(las["original_classification"]), vendor)
    assert np.array_equal(las.classification, np.asarray(las["forestseg_class"]))


def test_ground_is_decided_per_input(small_plot, tmp_path):
    plot, _, config = small_plot
    cloud = io.read(plot)
    plot = io.write(cloud.with_fields(classification=np.ones(len(cloud), np.uint8)), tmp_path / "unclassified.laz")
    classified = _classified(tmp_path, seed=6)
    out = tmp_path / "both"
    assert main(["run", str(classified), str(plot), "-o", str(out), "--config", str(config), "-q"]) == 0
    settings = tomllib.loads((out / "config.toml").read_text())
    assert [i["ground_from"] for i in settings["derived"]["inputs"]] == ["file", "csf"]
    las = laspy.read(out / "cloud.laz")
    n_first = len(laspy.read(classified).points)
    assert (np.asarray(las["forestseg_class"])[n_first:] == 2).mean() > 0.05  # the second input got ground


def test_outliers_action_is_read(small_plot, tmp_path):
    plot, _, config = small_plot
    cloud = io.read(plot)  # its 72 noise points unlabelled: the filter has to find them
    cls = np.where(cloud["classification"] == 7, 1, cloud["classification"]).astype(np.uint8)
    plot = io.write(cloud.with_fields(classification=cls), tmp_path / "unlabelled.laz")
    kept, dropped = tmp_path / "kept", tmp_path / "dropped"
    base = ["--config", str(config), "--set", "outliers.method=statistical", "-q"]
    assert main(["run", str(plot), "-o", str(kept), *base]) == 0
    assert main(["run", str(plot), "-o", str(dropped), *base, "--set", "outliers.action=drop"]) == 0
    n_kept, n_dropped = len(laspy.read(kept / "cloud.laz").points), len(laspy.read(dropped / "cloud.laz").points)
    flagged = int((np.asarray(laspy.read(kept / "cloud.laz")["forestseg_class"]) == 7).sum())
    assert n_kept == len(laspy.read(plot).points) and flagged > 0 and n_dropped == n_kept - flagged
    assert np.array_equal(laspy.read(kept / "cloud.laz").classification, cls)  # flagged in forestseg_class only


def test_a_stage_that_cannot_run_is_skipped_with_a_warning(small_plot, tmp_path, capsys):
    plot, _, config = small_plot
    out = tmp_path / "skip"
    code = main(["run", str(plot), "-o", str(out), "--config", str(config), "--set", "layers.min_points=10000000",
                 "--set", "trees.min_height=500"])
    assert code == 0
    err = capsys.readouterr().err
    # no canopy above the minimum height is a result: no trees, one warning; no height slice skips the layers
    assert "layers skipped" in err and "no vegetation point above 500 m: no trees" in err
    settings = tomllib.loads((out / "config.toml").read_text())
    assert set(settings["skipped"]) == {"layers"}
    assert (out / "trees.csv").read_text().count("\n") == 1  # the header alone
    assert (out / "report.html").exists() and (out / "cloud.laz").exists() and (out / "trees.csv").exists()


@pytest.mark.parametrize("tiles", [[], ["--tile-size", "50"]], ids=["in-memory", "tiled"])
def test_run_on_noise_only_is_one_line_and_writes_nothing(tiles, tmp_path, capsys):
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 30, 2000), rng.uniform(0, 30, 2000), rng.uniform(0, 20, 2000)])
    noise = io.write(PointCloud(xyz, {"classification": np.full(2000, 7, np.uint8)}), tmp_path / "noise.laz")
    out = tmp_path / "out"
    assert main(["run", str(noise), "-o", str(out), "-q", *tiles]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("forestseg")]
    assert err == [f"forestseg run: error: {noise}: every point is noise"]
    assert not out.exists()


def test_tiled_run_on_a_stand_too_sparse_for_its_density_to_round_above_zero_runs(tmp_path):
    rng = np.random.default_rng(1)
    xyz = np.column_stack([rng.uniform(0, 4000, 400), rng.uniform(0, 4000, 400), rng.uniform(0, 20, 400)])
    cls = np.where(xyz[:, 2] < 2, 2, 1).astype(np.uint8)  # under 0.005 points per m²: 0.0 to two decimals
    sparse = io.write(PointCloud(xyz, {"classification": cls}), tmp_path / "sparse.laz")
    assert main(["run", str(sparse), "-o", str(tmp_path / "out"), "-q", "--tile-size", "2000"]) == 0


@pytest.mark.parametrize("tiles", [[], ["--tile-size", "30"]], ids=["in-memory", "tiled"])
def test_run_on_a_stand_too_sparse_for_the_chm_says_so_once(tiles, tmp_path, capsys):
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 60, (3000, 2))  # under one point per m²: CHM cells of 0.5 m would be mostly empty
    height = np.maximum(12.0 - 0.5 * np.hypot(*(xy - 30.0).T), 0.0)
    cls = np.where(height > 0, 1, 2).astype(np.uint8)
    sparse = io.write(PointCloud(np.column_stack([xy, height]), {"classification": cls}), tmp_path / "sparse.laz")
    assert main(["run", str(sparse), "-o", str(tmp_path / "out"), "-q", "--set", "run.platform=als", *tiles]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if "sparse for a 0.5 m CHM" in line]
    # the tiles' workers log nowhere: their warning comes back with the tiles, and is said once for all four
    assert len(said) == 1 and "points per m²" in said[0] and "CHM cells of" in said[0]
    assert said[0].endswith("(every tile)") == bool(tiles)


@pytest.mark.parametrize("tiles", [[], ["--tile-size", "10"]], ids=["in-memory", "tiled"])
def test_the_points_of_crowns_too_small_for_a_tree_are_reported_once(tiles, tmp_path, capsys):
    # a 15 m crown, and a dozen returns of something small 11 m from its top, in a tile of their own
    stand = io.write(dome_with(STRAY)[0], tmp_path / "stand.laz")
    out = tmp_path / "out"
    assert main(["run", str(stand), "-o", str(out), "--set", "run.platform=als", *tiles]) == 0
    results = tomllib.loads((out / "config.toml").read_text())["results"]
    assert results["trees"] == 1 and results["small_crown_points"] == 12
    said = [line for line in capsys.readouterr().err.splitlines() if "crowns too small for a tree" in line]
    assert len(said) == 1 and said[0].startswith("forestseg: small crowns: 12 points")
    assert main(["trees", str(stand), "-o", str(tmp_path / "trees.laz"), "-q", "--platform", "als", *tiles]) == 0
    results = tomllib.loads((tmp_path / "trees.config.toml").read_text())["results"]
    assert results["n_small_crown_points_dropped"] == 12


def test_outputs_one_cloud_chm_not_negative_table_to_the_cm_and_reproducible(small_plot, tmp_path):
    import rasterio

    plot, _, config = small_plot
    out = tmp_path / "first"
    assert main(["run", str(plot), "-o", str(out), "--config", str(config), "-q"]) == 0
    assert not (out / "layers.laz").exists() and not (out / "layers.config.toml").exists()
    with rasterio.open(out / "chm.tif") as chm:
        grid = chm.read(1, masked=True)
    assert grid.min() >= 0
    text = (out / "trees.csv").read_text().splitlines()
    assert all(len(cell.split(".")[1]) <= 2 for row in text[1:] for cell in row.split(",") if "." in cell)
    settings = tomllib.loads((out / "config.toml").read_text())
    assert settings["inputs"] == [str(plot.resolve())] and ".tmp" not in (out / "config.toml").read_text()
    again = tmp_path / "again"
    assert main(["run", str(plot), "-o", str(again), "--config", str(out / "config.toml"), "-q"]) == 0
    assert (again / "trees.csv").read_text() == (out / "trees.csv").read_text()
    first, second = laspy.read(out / "cloud.laz"), laspy.read(again / "cloud.laz")
    for name in ("treeID", "layer", "forestseg_class"):
        assert np.array_equal(np.asarray(first[name]), np.asarray(second[name])), name


def _tree_ids(path):
    return np.asarray(io.read(path)["treeID"])


def test_the_platform_decides_how_run_finds_trees(tmp_path):
    """A dense plot: as tls its stems seed the trees, as als its crowns are taken from above."""
    cloud, _ = make_plot(seed=2, size=15.0, density=400, n_trees=5)
    plot = io.write(PointCloud(cloud.xyz, {"classification": cloud["classification"]}), tmp_path / "plot.laz")
    ids = {}
    for platform in ("tls", "als"):
        out = tmp_path / platform
        assert main(["run", str(plot), "-o", str(out), "--platform", platform, "-q"]) == 0
        settings = tomllib.loads((out / "config.toml").read_text())
        assert settings["derived"]["platform"] == platform and settings["run"]["platform"] == platform
        ids[platform] = _tree_ids(out / "cloud.laz")
        assert main(["trees", str(plot), "-o", str(tmp_path / f"{platform}.laz"), "--platform", platform,
                     "-q"]) == 0
        np.testing.assert_array_equal(_tree_ids(tmp_path / f"{platform}.laz"), ids[platform])  # the verb agrees
    assert not np.array_equal(ids["tls"], ids["als"])


def test_the_layer_and_feature_commands_derive_what_run_derives(tmp_path):
    """An airborne-density plot, sparser than the radius of dense data and too small for the paper's 1000
    points per slice: `layers` and `features` without --radius / --min-points take the values `run` derives."""
    cloud, _ = make_plot(seed=5, size=20.0, density=3, platform="als")
    plot = io.write(PointCloud(cloud.xyz, {"classification": cloud["classification"]}), tmp_path / "plot.laz")
    assert main(["run", str(plot), "-o", str(tmp_path / "run"), "--set", "trees.method=chm", "-q"]) == 0
    derived = tomllib.loads((tmp_path / "run" / "config.toml").read_text())["derived"]
    assert derived["features.radius"] > 1.0 and derived["layers.min_points"] < 1000  # neither the fixed default
    assert main(["layers", str(plot), "-o", str(tmp_path / "layers"), "-q"]) == 0
    layers = tomllib.loads((tmp_path / "layers" / "layers.config.toml").read_text())
    assert layers["features"]["radius"] == derived["features.radius"]
    assert layers["layers"]["min_points"] == derived["layers.min_points"]
    assert layers["derived"]["features.radius"] == derived["features.radius"]  # and says it derived them
    assert layers["derived"]["density_per_m2"] == pytest.approx(derived["density_per_m2"], abs=1e-3)  # one survey
    assert main(["features", str(plot), "-o", str(tmp_path / "f.laz"), "-q"]) == 0
    features = tomllib.loads((tmp_path / "f.config.toml").read_text())
    assert features["features"]["radius"] == derived["features.radius"]
    tiled = tmp_path / "tiled"
    assert main(["layers", str(plot), "-o", str(tiled), "--tile-size", "10", "-q"]) == 0
    settings = tomllib.loads((tiled / "layers.config.toml").read_text())
    assert settings["features"]["radius"] == derived["features.radius"]
    assert settings["layers"]["min_points"] == derived["layers.min_points"]


def test_a_tiled_run_takes_one_platform_for_every_tile(tmp_path):
    """A dense patch beside a sparse one, over tiles that alone would measure different platforms: the run
    measures the platform once, on both, and each tile's trees are the trees of that platform."""
    dense, _ = make_plot(seed=3, size=10.0, density=250, n_trees=3)  # 10 m tiles: about one patch each
    sparse, _ = make_plot(seed=4, size=10.0, density=20, n_trees=3, platform="als")
    xyz = np.vstack([dense.xyz, sparse.xyz + [10.0, 0.0, 0.0]])
    classes = np.concatenate([dense["classification"], sparse["classification"]])
    plot = io.write(PointCloud(xyz, {"classification": classes}), tmp_path / "plot.laz")
    runs = {}
    for name, extra in (("auto", []), ("tls", ["--platform", "tls"]), ("als", ["--platform", "als"])):
        out = tmp_path / name
        assert main(["run", str(plot), "-o", str(out), "--set", "trees.method=gae", "--tile-size", "10",
                     "--workers", "1", "-q", *extra]) == 0
        runs[name] = (tomllib.loads((out / "config.toml").read_text())["derived"]["platform"],
                      _tree_ids(out / "clouds" / "plot.laz"))
    platform, ids = runs["auto"]
    assert platform == "tls"  # 110 points/m2 over both patches; the sparse one alone has 16: airborne
    np.testing.assert_array_equal(ids, runs["tls"][1])
    assert not np.array_equal(ids, runs["als"][1])
