"""`forestseg run` with no options on the real files of shared/data: every run finishes with trees, layers and a
report, keeps the vendor classes bit-exact and reports the defaults it derived from the data.

The tree method is the CHM one (`--set trees.method=chm`) to keep the file fast; the default method (GAE) runs
on two small files.
"""
import tomllib

import laspy
import numpy as np
import pytest

from _data import shared_data
from forestseg import io
from forestseg.products.config import load_config
from forestseg.cli.main import main

pytestmark = pytest.mark.slow

REAL_FILES = [
    ("spanner_4platforms", "ALS_Clip.laz"), ("spanner_4platforms", "UAS_Clip.laz"),
    ("spanner_4platforms", "MLS_Clip.laz"), ("spanner_4platforms", "TLS_Clip.laz"),
    ("lidR", "MixedConifer.laz"), ("lidR", "Topography.laz"), ("lidR", "Megaplot.laz"),
    ("lasR_bcts", "bcts_1.laz"), ("treeiso", "LPine1_demo.laz"), ("TreeLS", "pine_plot.laz"),
    ("pyfor", "test.laz"), ("isprs_filtertest", "samp11.laz"), ("isprs_filtertest", "samp12.laz"),
    ("isprs_filtertest", "samp54.laz"), ("flanders_reference_trees", "SA1_merged_reference.laz"),
    ("singletrees", "TreeLS", "pine.laz"), ("singletrees", "AdTree", "tree1.xyz"),
]


def _run(source, out, *extra):
    code = main(["run", str(source), "-o", str(out), "-q", *extra])
    assert code == 0, f"{source}: exit {code}"
    return tomllib.loads((out / "config.toml").read_text())


def _check_products(source, out, settings):
    for name in ("cloud.laz", "trees.csv", "trees.gpkg", "chm.tif", "report.html", "config.toml", "stand.csv"):
        assert (out / name).exists(), name
    assert "layers" in settings.get("skipped", {}) or (out / "layers.csv").exists()
    assert not (out / "layers.laz").exists()  # one cloud per run
    written = laspy.read(out / "cloud.laz")
    original = io.read(source)
    assert len(written.points) == len(original)  # every point kept
    names = set(written.point_format.dimension_names)
    assert {"forestseg_class", "treeID", "layer", "HeightAboveGround"} <= names
    if "classification" in original.attrs:  # vendor classes untouched, bit-exact
        assert np.array_equal(np.asarray(written.classification), original["classification"])
    derived = settings["derived"]
    assert derived["platform"] in ("als", "tls") and derived["density_per_m2"] > 0
    radius = settings["features"]["radius"]
    assert radius == derived["features.radius"]
    if derived["spacing_m"] <= 0.5:  # the paper's radii, unless the points are sparser than 2 per radius
        assert radius == (1.0 if derived["platform"] == "als" else 0.5)
    else:
        assert radius >= 2 * derived["spacing_m"]
    assert settings["layers"]["min_points"] == derived["layers.min_points"]
    assert settings["raster"]["cell"] == derived["raster.cell"]
    assert settings["inputs"] == [str(source.resolve())]


@pytest.fixture(scope="module")
def chm_run(tmp_path_factory):
    """``chm_run(parts)``: (source, output folder, settings) of `forestseg run` with the CHM method on a real
    file, run once per file for the tests of this module."""
    done = {}

    def get(parts):
        if parts not in done:
            source, out = shared_data(*parts), tmp_path_factory.mktemp("run") / "out"
            done[parts] = (source, out, _run(source, out, "--set", "trees.method=chm"))
        return done[parts]

    return get


@pytest.mark.parametrize("parts", REAL_FILES, ids=lambda p: p[-1])
def test_run_with_no_options_finishes_on_real_files(parts, chm_run, tmp_path):
    source, out, settings = chm_run(parts)
    _check_products(source, out, settings)
    # the settings load as a configuration and name the same values (a rerun with them is the same run)
    config, _ = load_config(out / "config.toml")
    for section in ("features", "layers", "raster", "trees", "ground"):
        assert {k: v for k, v in config[section].items() if v is not None} == settings[section], section
    # `forestseg trees` takes the same decisions on the same file: the same trees, heights and classes
    verb = tmp_path / "trees.laz"
    assert main(["trees", str(source), "-o", str(verb), "--method", "chm", "-q"]) == 0
    by_verb, by_run, original = io.read(verb), io.read(out / "cloud.laz"), io.read(source)
    np.testing.assert_array_equal(by_verb["treeID"], by_run["treeID"])
    np.testing.assert_array_equal(by_verb["HeightAboveGround"], by_run["HeightAboveGround"])
    if "classification" in original.attrs:
        np.testing.assert_array_equal(by_verb["classification"], original["classification"])
    verb_results = tomllib.loads(verb.with_name("trees.config.toml").read_text())["results"]
    assert verb_results["platform"] == settings["derived"]["platform"]
    assert verb_results["ground"] == settings["derived"]["ground_source"]


def test_trees_alone_are_measured_from_their_stem_bases_in_run_and_trees(chm_run):
    """LPine1_demo is a TLS plot with its ground removed: CSF's ground model floated 2-7 m above the stem bases.
    (`forestseg trees` takes the same decision: test_run_with_no_options_finishes_on_real_files.)"""
    _, out, settings = chm_run(("treeiso", "LPine1_demo.laz"))
    assert settings["derived"]["ground_source"] == "trees alone"
    hag = np.asarray(io.read(out / "cloud.laz")["HeightAboveGround"])
    assert np.mean(hag < -0.5) < 0.001  # CSF left 6.9 % of the points more than 0.5 m below its ground
    trees = np.genfromtxt(out / "trees.csv", delimiter=",", names=True)
    assert np.median(trees["height_m"]) > 12.0  # the pines are 15-22 m tall; CSF's heights were 5 m too low


@pytest.mark.parametrize("parts", [("lidR", "MixedConifer.laz"), ("spanner_4platforms", "ALS_Clip.laz")],
                         ids=lambda p: p[-1])
def test_run_with_the_default_tree_method(parts, tmp_path):
    source = shared_data(*parts)
    out = tmp_path / "out"
    settings = _run(source, out)
    _check_products(source, out, settings)
    assert settings["trees"]["method"] == "gae" and "trees" not in settings.get("skipped", {})
    by_run = io.read(out / "cloud.laz")
    assert np.asarray(by_run["treeID"]).max() > 5
    # the verbs take the run's decisions: the same trees, heights and layers
    assert main(["trees", str(source), "-o", str(tmp_path / "trees.laz"), "-q"]) == 0
    by_trees = io.read(tmp_path / "trees.laz")
    np.testing.assert_array_equal(by_trees["treeID"], by_run["treeID"])
    np.testing.assert_array_equal(by_trees["HeightAboveGround"], by_run["HeightAboveGround"])
    assert main(["layers", str(source), "-o", str(tmp_path / "layers"), "-q"]) == 0  # radius, min_points: auto
    derived = tomllib.loads((tmp_path / "layers" / "layers.config.toml").read_text())
    assert derived["features"]["radius"] == settings["features"]["radius"]
    assert derived["layers"]["min_points"] == settings["layers"]["min_points"]
    by_layers = io.read(tmp_path / "layers" / "layers.laz")
    np.testing.assert_array_equal(by_layers["layer"], by_run["layer"])
    np.testing.assert_array_equal(by_layers["HeightAboveGround"], by_run["HeightAboveGround"])
