"""The outputs a forester reads first (issue #20): tree tables with units in the column names, the stem and the
apex, empty cells for missing values and one rounding rule; the user's fields, LAS version and vendor classes
kept; float32 feature fields."""
import csv
import re
import sqlite3
import tomllib

import laspy
import numpy as np
import pytest

from forestseg import io
from forestseg.cli.main import main
from forestseg.testing.synth import make_plot

TREE_COLUMNS = ["treeID", "stem_x", "stem_y", "apex_x", "apex_y", "apex_z", "height_m", "dbh_cm",
                "crown_base_height_m", "crown_area_m2", "crown_diameter_m", "n_points"]


def _las12(cloud, path, tree_id=None):
    """`cloud` as a LAS 1.2 point format 1 file (as lidR writes), optionally with lidR's treeID: float64, NaN
    where no tree."""
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = np.array([0.01, 0.01, 0.01]), np.floor(cloud.xyz.min(axis=0))
    if tree_id is not None:
        header.add_extra_dim(laspy.ExtraBytesParams("treeID", np.float64))
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.xyz.T
    las.classification = np.asarray(cloud["classification"], np.uint8)
    if tree_id is not None:
        las["treeID"] = tree_id
    las.write(str(path))
    return path


@pytest.fixture(scope="module")
def lidr_plot(tmp_path_factory):
    """A synthetic plot as lidR would hand it over: LAS 1.2 format 1, a float treeID with NaN, some water
    (class 9) on the ground and a building (class 6) as tall as the trees."""
    root = tmp_path_factory.mktemp("lidr")
    cloud, _ = make_plot(seed=4, density=40)
    cls = np.asarray(cloud["classification"]).copy()
    rng = np.random.default_rng(0)
    xy_lo = cloud.xyz[:, :2].min(axis=0)
    water = rng.uniform(0, 4, (400, 2)) + xy_lo
    ground_z = np.median(cloud.xyz[cls == 2, 2])
    building = np.column_stack([rng.uniform(0, 3, (600, 2)) + xy_lo + [20, 0], rng.uniform(0, 12, 600) + ground_z])
    xyz = np.vstack([cloud.xyz, np.column_stack([water, np.full(400, ground_z + 0.3)]), building])
    cls = np.concatenate([cls, np.full(400, 9, np.uint8), np.full(600, 6, np.uint8)])
    from forestseg.core.cloud import PointCloud

    plot = PointCloud(xyz, {"classification": cls})
    tree_id = np.where(np.arange(len(xyz)) % 3 == 0, np.nan, np.arange(len(xyz)) % 7 + 1.0)
    return _las12(plot, root / "plot.laz", tree_id), tree_id, cls


@pytest.fixture(scope="module")
def run_out(lidr_plot, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert main(["run", str(lidr_plot[0]), "-o", str(out), "--set", "trees.method=chm",
                 "--set", "layers.min_points=100", "-q"]) == 0
    return out


def test_trees_csv_has_units_stem_and_apex_and_empty_cells(run_out):
    text = (run_out / "trees.csv").read_text()
    rows = list(csv.DictReader(text.splitlines()))
    assert list(rows[0]) == TREE_COLUMNS and len(rows) >= 3
    assert "nan" not in text.lower()
    for row in rows:  # lengths to the centimetre, DBH in cm
        assert all(len(v.partition(".")[2]) <= 2 for k, v in row.items())
        assert row["dbh_cm"] == "" or 3.0 < float(row["dbh_cm"]) < 150.0
        assert float(row["apex_z"]) >= float(row["height_m"]) - 1e-9 or float(row["apex_z"]) > 0


def test_trees_gpkg_layer_has_the_apex_and_nulls(run_out):
    with sqlite3.connect(run_out / "trees.gpkg") as con:
        columns = [r[1] for r in con.execute('PRAGMA table_info("trees")')]
        assert [c for c in columns if c not in ("fid", "geom")] == TREE_COLUMNS
        rows = con.execute('SELECT dbh_cm, typeof(dbh_cm), apex_x FROM "trees"').fetchall()
    assert all(t in ("real", "null") for _, t, _ in rows)
    assert all(d is None or d == d for d, _, _ in rows)  # NULL, never a NaN


def test_trees_csv_reads_back_as_positions(run_out, capsys):
    from forestseg.evaluation.matching import read_positions

    found = read_positions(run_out / "trees.csv")
    assert set(found) == {"x", "y", "height"} and len(found["x"]) >= 3
    assert main(["evaluate", str(run_out / "cloud.laz"), "--reference", str(run_out / "trees.csv")]) == 0
    assert '"f1": 1.0' in capsys.readouterr().out  # the run's own trees, found where the table says
    # the GeoPackage's points are the same trees, as a prediction and as a reference
    assert main(["evaluate", str(run_out / "trees.gpkg"), "--reference", str(run_out / "trees.csv")]) == 0
    assert '"f1": 1.0' in capsys.readouterr().out
    assert main(["evaluate", str(run_out / "cloud.laz"), "--reference", str(run_out / "trees.gpkg")]) == 0
    assert '"f1": 1.0' in capsys.readouterr().out


def test_every_written_table_follows_one_rounding_rule(run_out):
    from forestseg.layers.vegetation import TABLE_LENGTHS

    for name in ("layers.csv", "height_slices.csv", "vertical_slices.csv"):
        for row in csv.DictReader((run_out / name).read_text().splitlines()):
            for key, value in row.items():
                if "." in value:
                    assert len(value.partition(".")[2]) <= (2 if key in TABLE_LENGTHS else 4), (name, key, value)
                assert value.lower() != "nan" and value != "-0.0"
    settings = tomllib.loads((run_out / "config.toml").read_text())
    for section in ("timings_s", "derived"):
        for value in settings.get(section, {}).values():
            if isinstance(value, float):
                assert value == round(value, 4)


def test_run_keeps_lidrs_tree_ids_and_the_las_version(lidr_plot, run_out):
    path, tree_id, _ = lidr_plot
    las = laspy.read(run_out / "cloud.laz")
    assert (str(las.header.version), las.point_format.id) == ("1.2", 1)  # extra bytes fit: no move to 1.4
    np.testing.assert_array_equal(las["treeID_input"], tree_id)
    assert las["treeID"].dtype == np.int32
    assert laspy.read(path)["treeID"].dtype == np.float64  # the input untouched


def test_a_tiled_run_keeps_lidrs_tree_ids(lidr_plot, tmp_path, capsys):
    path, tree_id, _ = lidr_plot
    out = tmp_path / "tiles"
    assert main(["run", str(path), "-o", str(out), "--set", "trees.method=chm", "--set", "layers.min_points=100",
                 "--tile-size", "20", "--workers", "1", "-q"]) == 0
    assert sum("treeID_input" in line for line in capsys.readouterr().err.splitlines()) == 1
    las = laspy.read(out / "clouds" / path.name)
    np.testing.assert_array_equal(las["treeID_input"], tree_id)
    assert (str(las.header.version), las.point_format.id) == ("1.2", 1) and las["treeID"].dtype == np.int32


@pytest.mark.parametrize("tiles", [[], ["--tile-size", "20", "--workers", "1"]], ids=["in-memory", "tiled"])
def test_trees_keeps_the_input_field_with_one_warning(lidr_plot, tmp_path, capsys, tiles):
    path, tree_id, _ = lidr_plot
    out = tmp_path / "trees.laz"
    assert main(["trees", str(path), "-o", str(out), "--method", "chm", "-q", *tiles]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "treeID_input" in line]
    assert len(warnings) == 1
    # the same line in memory and over tiles, naming the file
    assert warnings[0].endswith("trees: the input's field treeID is kept as treeID_input (forestseg writes its own "
                                f"treeID): {path.name}")
    las = laspy.read(out)
    np.testing.assert_array_equal(las["treeID_input"], tree_id)
    assert (str(las.header.version), las.point_format.id) == ("1.2", 1)


def test_tiled_features_keep_the_input_fields_of_their_names_with_one_warning(tmp_path, capsys):
    cloud, _ = make_plot(seed=4, density=40)
    user = np.arange(len(cloud), dtype=np.float64) % 5  # another program's "linearity" and "planarity"
    path = io.write(cloud.with_fields(linearity=user, planarity=-user), tmp_path / "plot.laz")
    out = tmp_path / "f.laz"
    assert main(["features", str(path), "-o", str(out), "--radius", "0.7", "--tile-size", "15", "--workers", "1",
                 "-q"]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "_input" in line]
    assert len(warnings) == 1 and "fields planarity, linearity are kept" in warnings[0]
    las = laspy.read(out)
    np.testing.assert_array_equal(las["linearity_input"], user)
    np.testing.assert_array_equal(las["planarity_input"], -user)
    assert np.nanmax(np.asarray(las["linearity"])) <= 1.0  # forestseg's own, in [0, 1]


@pytest.mark.parametrize("tiles", [[], ["--tile-size", "15", "--workers", "1"]], ids=["in-memory", "tiled"])
def test_layers_keep_the_files_classes_and_fields(tmp_path, capsys, tiles):
    cloud, _ = make_plot(seed=4, density=40)
    vendor = np.where(np.asarray(cloud["classification"]) == 2, 0, 5).astype(np.uint8)  # no class 2: CSF runs
    user = np.arange(len(cloud), dtype=np.float64) % 5  # another program's "linearity"
    path = io.write(cloud.with_fields(classification=vendor, linearity=user), tmp_path / "plot.laz")
    out = tmp_path / "layers"
    assert main(["layers", str(path), "-o", str(out), "--radius", "0.7", "-q", *tiles]) == 0
    assert sum("linearity_input" in line for line in capsys.readouterr().err.splitlines()) == 1
    las = laspy.read(out / "layers.laz")  # the same file in memory and over tiles
    np.testing.assert_array_equal(las.classification, vendor)
    np.testing.assert_array_equal(las["linearity_input"], user)
    working = np.asarray(las["forestseg_class"])
    assert (working == 2).mean() > 0.1 and set(np.unique(working[np.asarray(las["layer"]) > 0])) <= {3, 4, 5}


def test_a_field_forestseg_leaves_as_it_was_is_not_doubled(tmp_path):
    from forestseg.core.cloud import PointCloud
    from forestseg.core.fields import settle_inputs, stash_inputs

    cloud = PointCloud(np.zeros((3, 3)), {"HeightAboveGround": np.array([1.0, 2.0, 3.0])})
    stashed, copies = stash_inputs(cloud, ("HeightAboveGround", "treeID"))
    assert copies == {"HeightAboveGround": "HeightAboveGround_input"}
    same = settle_inputs(stashed.with_fields(HeightAboveGround=np.array([1, 2, 3], np.float32)), copies, "t")
    assert same.field_names() == ["x", "y", "z", "HeightAboveGround"]
    changed = settle_inputs(stashed.with_fields(HeightAboveGround=np.zeros(3)), copies, "t")
    assert "HeightAboveGround_input" in changed.field_names()


def test_vendor_classes_that_are_no_vegetation_stay_out_of_trees_and_layers(lidr_plot, run_out):
    _, _, cls = lidr_plot
    las = laspy.read(run_out / "cloud.laz")
    other = np.isin(cls, (6, 9))
    assert other.sum() == 1000
    np.testing.assert_array_equal(np.asarray(las.classification), cls)  # vendor classes untouched
    forestseg_class = np.asarray(las["forestseg_class"])
    assert set(np.unique(forestseg_class[other])) <= {6, 9}  # never low / medium / high vegetation
    assert not np.asarray(las["treeID"])[other].any() and not np.asarray(las["layer"])[other].any()


def test_vegetation_mask_excludes_every_non_vegetation_class():
    from forestseg.preprocessing import NOT_VEGETATION, vegetation_mask

    classes = np.arange(0, 23)
    mask = vegetation_mask(classes, np.full(len(classes), 5.0))
    assert set(classes[mask]) == {0, 1, 3, 4, 5, 12}
    assert {6, 9, 10, 11, 13, 14, 15, 17} <= set(NOT_VEGETATION)


def test_features_are_float32_unless_asked(lidr_plot, run_out, tmp_path):
    las = laspy.read(run_out / "cloud.laz")
    assert las["planarity"].dtype == np.float32
    source = io.write(make_plot(seed=1, size=10, density=30)[0], tmp_path / "p.laz")
    assert main(["features", str(source), "-o", str(tmp_path / "f32.laz"), "--radius", "1", "-q"]) == 0
    assert main(["features", str(source), "-o", str(tmp_path / "f64.laz"), "--radius", "1", "--dtype", "float64",
                 "-q"]) == 0
    f32, f64 = laspy.read(tmp_path / "f32.laz"), laspy.read(tmp_path / "f64.laz")
    assert f32["planarity"].dtype == np.float32 and f64["planarity"].dtype == np.float64
    np.testing.assert_allclose(f32["planarity"], f64["planarity"], rtol=2.0 ** -13)  # about 4 significant digits
    finite = np.asarray(f32["planarity"])[np.isfinite(f32["planarity"])]
    assert len(finite) and np.all((finite.view(np.uint32) & 0x7FF) == 0)  # low bits zero: LAZ compresses them
    assert (tmp_path / "f32.laz").stat().st_size < (tmp_path / "f64.laz").stat().st_size
    settings = tomllib.loads((tmp_path / "f32.config.toml").read_text())
    assert settings["features"]["dtype"] == "float32"


def test_las_moves_to_1_4_only_when_a_field_needs_it(tmp_path):
    from forestseg.core.cloud import PointCloud

    cloud = make_plot(seed=1, size=8, density=10)[0]
    source = _las12(PointCloud(cloud.xyz, {"classification": np.asarray(cloud["classification"])}), tmp_path / "a.laz")
    read = io.read(source)
    kept = io.write(read.with_fields(extra=np.ones(len(read), np.float32)), tmp_path / "b.laz")
    assert (str(laspy.read(kept).header.version), laspy.read(kept).point_format.id) == ("1.2", 1)
    classes = np.asarray(read["classification"]).copy()
    classes[0] = 40  # 5 bits in formats 0-5: only LAS 1.4's formats hold it
    moved = laspy.read(io.write(read.with_fields(classification=classes), tmp_path / "c.laz"))
    assert (str(moved.header.version), moved.point_format.id) == ("1.4", 6) and moved.classification[0] == 40


def test_info_prints_rounded_values_and_json(tmp_path, capsys):
    import json

    from forestseg.core.cloud import PointCloud

    path = io.write(PointCloud(np.array([[2312.97, 1.0, -0.001], [2312.5, 2.0, 0.0]]),
                               {"h": np.array([-0.0, 0.1 + 0.2])}), tmp_path / "a.xyz")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "2312.97" in out and "2312.9700000000003" not in out and "0.30000000000000004" not in out
    assert not re.search(r"-0\.0(?!\d)", out) and "min 0.0  max 0.3" in out
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["summary"]["num_points"] == 2 and info["summary"]["bounds"]["maxx"] == 2312.97
    assert list(info["summary"]["bounds"]) == ["maxx", "maxy", "maxz", "minx", "miny", "minz"]  # as pdal
    assert info["summary"]["dimensions"].startswith("X, Y, Z")


def test_settings_results_are_rounded(tmp_path):
    source = io.write(make_plot(seed=1, size=10, density=30)[0], tmp_path / "p.laz")
    assert main(["trees", str(source), "-o", str(tmp_path / "t.laz"), "--method", "chm", "-q"]) == 0
    settings = tomllib.loads((tmp_path / "t.config.toml").read_text())
    floats = [v for section in ("results", "timings_s") for v in settings[section].values() if isinstance(v, float)]
    assert floats and all(v == round(v, 4) for v in floats)
    assert "time_s" in settings["results"]


# ----------------------------------------------------------------------------------------------- real data
def test_mixedconifer_keeps_lidrs_tree_ids_and_las_1_2(tmp_path):
    from _data import shared_data

    source = shared_data("lidR", "MixedConifer.laz")
    out = tmp_path / "out"
    assert main(["run", str(source), "-o", str(out), "--set", "trees.method=chm", "-q"]) == 0
    las, original = laspy.read(out / "cloud.laz"), laspy.read(source)
    assert (str(las.header.version), las.point_format.id) == ("1.2", 1)
    np.testing.assert_array_equal(las["treeID_input"], io.read(source)["treeID"])  # NA (no data) as NaN
    assert len(las.points) == len(original.points)


def test_topography_water_is_no_vegetation(tmp_path):
    from _data import shared_data

    source = shared_data("lidR", "Topography.laz")
    out = tmp_path / "out"
    assert main(["run", str(source), "-o", str(out), "--set", "trees.method=chm", "-q"]) == 0
    las = laspy.read(out / "cloud.laz")
    water = np.asarray(las.classification) == 9
    assert water.sum() == 3897
    assert not np.asarray(las["treeID"])[water].any() and not np.asarray(las["layer"])[water].any()
    assert set(np.unique(np.asarray(las["forestseg_class"])[water])) == {9}
