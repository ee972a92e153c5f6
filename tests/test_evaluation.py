"""Hand-worked examples for forestseg.evaluation."""
import numpy as np
import pytest

from forestseg.core.errors import InputError, InvalidParameterError
from forestseg.evaluation.matching import detection_scores, match_instances, match_positions


# ------------------------------------------------------------------------------------------ positions
def test_positions_counts_and_scores():
    pred = [[0, 0], [10, 0], [30, 30]]
    ref = [[0.5, 0], [10, 1.5], [50, 50], [60, 60]]
    r = match_positions(pred, None, ref, max_distance=2.0)
    assert (r["tp"], r["fp"], r["fn"]) == (2, 1, 2)
    assert r["precision"] == pytest.approx(2 / 3)
    assert r["recall"] == pytest.approx(2 / 4)
    assert r["f1"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert r["pairs"].tolist() == [[0, 0], [1, 1]]
    assert r["mean_distance"] == pytest.approx(1.0)


def test_positions_hungarian_beats_greedy():
    # Greedy nearest-first pairs pred 0 with ref 1 (0.5 m) and leaves ref 0 alone (pred 1 is 3 m away);
    # the optimal one-to-one matching pairs both.
    pred = [[0, 0], [1.5, 0]]
    ref = [[-1.5, 0], [0.5, 0]]
    r = match_positions(pred, None, ref, max_distance=1.6)
    assert r["tp"] == 2
    assert r["pairs"].tolist() == [[0, 0], [1, 1]]


def test_positions_one_to_one():
    # Two predictions on one reference tree: one TP, one FP (over-segmentation).
    r = match_positions([[0, 0], [0.2, 0]], None, [[0.1, 0]], max_distance=1.0)
    assert (r["tp"], r["fp"], r["fn"]) == (1, 1, 0)


def test_positions_distance_inclusive_and_height_tolerance():
    r = match_positions([[0, 0]], [20.0], [[2.0, 0]], [23.0], max_distance=2.0, max_height_diff=3.0)
    assert r["tp"] == 1
    r = match_positions([[0, 0]], [20.0], [[1.0, 0]], [23.5], max_distance=2.0, max_height_diff=3.0)
    assert r["tp"] == 0 and r["fp"] == 1 and r["fn"] == 1
    r = match_positions([[0, 0]], [20.0], [[1.0, 0]], [23.5], max_distance=2.0, max_height_diff=None)
    assert r["tp"] == 1
    # the height test removes the close pair, the farther one of the right height is matched instead
    r = match_positions([[0, 0]], [20.0], [[0.1, 0], [1.5, 0]], [10.0, 20.5], max_distance=2.0)
    assert r["pairs"].tolist() == [[0, 1]]


def test_positions_a_missing_height_rules_no_pair_out():
    r = match_positions([[0, 0], [5, 0]], [20.0, np.nan], [[0.5, 0], [5.5, 0]], [np.nan, 30.0], max_distance=2.0)
    assert r["pairs"].tolist() == [[0, 0], [1, 1]]
    r = match_positions([[0, 0]], [20.0], [[0.5, 0]], [30.0], max_distance=2.0)
    assert r["tp"] == 0


def test_positions_empty_and_errors():
    r = match_positions(np.zeros((0, 2)), None, [[0, 0]])
    assert (r["tp"], r["fp"], r["fn"], r["precision"], r["recall"], r["f1"]) == (0, 0, 1, 0.0, 0.0, 0.0)
    with pytest.raises(InvalidParameterError):
        match_positions([[0, 0]], None, [[0, 0]], max_distance=0)
    with pytest.raises(InputError):
        match_positions([[0, 0, 0]], None, [[0, 0]])
    with pytest.raises(InputError):
        match_positions([[0, 0]], [1.0, 2.0], [[0, 0]])


def test_detection_scores_eq5():
    # The paper's Table 3, plot 4: TP 18 of 20 reference trees... (P = TP / (TP+FP)).
    s = detection_scores(tp=18, fp=1, fn=2)
    assert s["precision"] == pytest.approx(18 / 19)
    assert s["recall"] == pytest.approx(0.9)
    assert s["f1"] == pytest.approx(2 * (18 / 19) * 0.9 / (18 / 19 + 0.9))


# ------------------------------------------------------------------------------------------ instances
def test_instances_hand_worked():
    # points:      0  1  2  3  4  5  6  7  8  9
    ref = np.array([1, 1, 1, 1, 2, 2, 2, 0, 3, 3])
    pred = np.array([7, 7, 7, 0, 8, 8, 9, 9, 0, 0])
    # P7={0,1,2} R1={0,1,2,3}: IoU 3/4 -> match
    # P8={4,5}   R2={4,5,6}:   IoU 2/3 -> match
    # P9={6,7}   R2:           IoU 1/4 ; R3={8,9} untouched -> FN, best IoU 0
    r = match_instances(pred, ref)
    assert (r["tp"], r["fp"], r["fn"]) == (2, 1, 1)
    assert (r["n_pred"], r["n_ref"]) == (3, 3)
    assert r["precision"] == pytest.approx(2 / 3)
    assert r["recall"] == pytest.approx(2 / 3)
    assert r["coverage"] == pytest.approx((3 / 4 + 2 / 3 + 0) / 3)
    assert r["mean_iou"] == pytest.approx((3 / 4 + 2 / 3) / 2)
    assert r["pairs"].tolist() == [[7, 1], [8, 2]]


def test_instances_iou_threshold_inclusive_and_undersegmentation():
    # One predicted tree covering two equal reference trees: IoU 0.5 with each, only one can match.
    ref = np.array([1, 1, 2, 2])
    pred = np.array([5, 5, 5, 5])
    r = match_instances(pred, ref)
    assert (r["tp"], r["fp"], r["fn"]) == (1, 0, 1)
    assert r["coverage"] == pytest.approx(0.5)
    r = match_instances(pred, ref, min_iou=0.51)
    assert r["tp"] == 0


def test_instances_perfect_and_relabelled():
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 20, 1000)
    perm = rng.permutation(np.arange(1, 20)) + 100
    pred = np.where(ref == 0, 0, perm[np.maximum(ref - 1, 0)])
    r = match_instances(pred, ref)
    assert r["f1"] == 1.0 and r["coverage"] == 1.0 and r["tp"] == 19


def test_instances_errors():
    with pytest.raises(InputError):
        match_instances([1, 2], [1])
    with pytest.raises(InvalidParameterError):
        match_instances([1], [1], min_iou=0)
    r = match_instances([0, 0], [0, 0])
    assert r["tp"] == 0 and r["f1"] == 0.0 and r["coverage"] == 0.0


# ------------------------------------------------------------------------------------------ evaluate_cloud
from forestseg.core.cloud import PointCloud  # noqa: E402
from forestseg.evaluation.matching import evaluate_cloud  # noqa: E402


def _las(cloud, path):
    """The cloud written to LAS and read back: the reference is a file, as on the command line."""
    from forestseg import io

    return io.write(cloud, path)


@pytest.fixture(scope="module")
def small_plot():
    from forestseg.testing.synth import make_plot

    return make_plot(seed=5, size=14.0, density=60, n_trees=4, noise_fraction=0.0)


def test_evaluate_cloud_pairs_points_by_coordinates(small_plot, tmp_path):
    cloud, _ = small_plot
    cloud = cloud.with_fields(HeightAboveGround=(cloud.xyz[:, 2] - 100.0).astype(np.float32))
    order = np.random.default_rng(1).permutation(len(cloud))
    reference = _las(cloud.subset(order), tmp_path / "ref.las")  # the same points in another order
    r = evaluate_cloud(cloud, reference)["table"]
    assert r["method"] == "instances"
    assert (r["tp"], r["fp"], r["fn"]) == (4, 0, 0) and r["f1"] == 1.0


def test_evaluate_cloud_rejects_other_points_of_the_same_count(small_plot, tmp_path):
    cloud, _ = small_plot
    moved = _las(PointCloud(cloud.xyz + [0.5, 0.0, 0.0], dict(cloud.attrs)), tmp_path / "moved.las")
    with pytest.raises(InputError, match="moved.las.*same points"):
        evaluate_cloud(cloud, moved)


def test_evaluate_cloud_reference_table_uses_reference_heights(tmp_path):
    xyz = np.array([[10.0, 0.0, 0.0], [10.0, 0.2, 0.1], [10.2, 0.0, 0.2], [12.0, 0.0, 0.3]])
    ids = np.array([1, 1, 1, 1])
    # the reference's heights put three points through the stem band (position: their mean); the prediction's
    # heights would make the centroid of all four points the position
    reference = _las(PointCloud(xyz, {"treeID": ids, "HeightAboveGround": np.array([0.4, 1.2, 1.9, 8.0])}),
                     tmp_path / "ref.las")
    cloud = PointCloud(xyz, {"treeID": np.zeros(4, int), "HeightAboveGround": np.array([4.0, 4.0, 4.0, 9.0])})
    out = evaluate_cloud(cloud, reference)
    assert out["table"]["fn"] == 1
    np.testing.assert_allclose(out["missed_xy"], [[30.2 / 3, 0.2 / 3]], atol=0.006)  # the table is in cm


@pytest.mark.parametrize("ground", ["class 2", "CSF"])
def test_evaluate_cloud_without_height_field_computes_heights(small_plot, tmp_path, ground):
    from forestseg.testing.synth import write_stems_csv

    cloud, stems = small_plot  # ground near z = 100 m, no HeightAboveGround field
    assert "HeightAboveGround" not in cloud.attrs
    if ground == "CSF":
        cloud = PointCloud(cloud.xyz, {"treeID": cloud["treeID"]})
    csv = write_stems_csv(stems, tmp_path / "stems.csv")
    r = evaluate_cloud(cloud, csv, positions=True)["table"]
    assert (r["tp"], r["fp"], r["fn"]) == (4, 0, 0)


# ------------------------------------------------------------------------------------------ read_positions
def test_read_positions_aliases_case_and_optional_height(tmp_path):
    from forestseg.evaluation.matching import read_positions

    path = tmp_path / "field.csv"
    path.write_text("TreeNo,Field_Xpj,FIELD_YPJ,dbh\n1,500010.5,4000020.25,0.3\n2,500011,4000021,0.4\n")
    found = read_positions(path)
    assert set(found) == {"x", "y"}  # no height column: none invented
    np.testing.assert_array_equal(found["x"], [500010.5, 500011.0])
    np.testing.assert_array_equal(found["y"], [4000020.25, 4000021.0])
    path.write_text("x,y,Ht\n1,2,17.5\n")
    np.testing.assert_array_equal(read_positions(path)["height"], [17.5])


@pytest.mark.parametrize("text", [
    "\ufeffTree;X;Y;Ht\n1;500010,5;4000020,25;17,5\n2;500011;4000021;\n",  # a spreadsheet's export: BOM, ; and ,
    "Tree\tX\tY\tHt\n1\t500010.5\t4000020.25\t17.5\n\n2\t500011\t4000021\t\n",
    "tree x y ht\n1 500010.5 4000020.25 17.5\n2 500011 4000021 nan\n",
])
def test_read_positions_as_spreadsheets_and_field_software_write_them(tmp_path, text):
    from forestseg.evaluation.matching import is_tree_list, read_positions

    path = tmp_path / "field.csv"
    path.write_text(text, encoding="utf-8")
    found = read_positions(path)
    np.testing.assert_array_equal(found["x"], [500010.5, 500011.0])
    np.testing.assert_array_equal(found["y"], [4000020.25, 4000021.0])
    np.testing.assert_array_equal(found["height"], [17.5, np.nan])
    assert is_tree_list(path)


@pytest.mark.parametrize("text, message", [
    ("", "no rows"),
    ("x,y\n", "no rows"),
    ("x,northing\n1,2\n", None),
    ("east,y\n1,2\n", "no x column"),
    ("x,y\n1,abc\n", "column 'y' is not numeric"),
])
def test_read_positions_errors_name_the_file(tmp_path, text, message):
    from forestseg.evaluation.matching import read_positions

    path = tmp_path / "stems.csv"
    path.write_text(text)
    if message is None:
        assert read_positions(path)["y"].tolist() == [2.0]
        return
    with pytest.raises(InputError, match=message) as error:
        read_positions(path)
    assert str(path) in str(error.value) and "\n" not in str(error.value)
    with pytest.raises(InputError, match="cannot read"):
        read_positions(tmp_path / "missing.csv")


# ------------------------------------------------------------------------------------------ tree lists
@pytest.mark.parametrize("header, expected", [
    ("treeID,stem_x,stem_y,apex_x,apex_y,apex_z,height_m", True),  # forestseg's trees.csv
    ("treeID,plotID,TH,DBH,X,Y,Z", True),  # a tree map with the ground elevation beside the height
    ("Plot,Tree,Field_Xpj,Field_Ypj", True),  # positions only, no z: not a cloud
    ("x,y,z", False),
    ("x,y,z,intensity,treeID", False),
    ("a,b,c", False),
])
def test_a_tree_list_is_told_from_a_cloud_as_text(tmp_path, header, expected):
    from forestseg.evaluation.matching import is_tree_list

    path = tmp_path / "f.csv"
    path.write_text(header + "\n" + ",".join("1" for _ in header.split(",")) + "\n")
    assert is_tree_list(path) is expected


def test_a_tree_list_counts_only_the_trees_inside_the_plot(tmp_path):
    from forestseg.evaluation.matching import evaluate_tree_list

    pred, ref = tmp_path / "pred.csv", tmp_path / "field.csv"
    pred.write_text("x,y,height\n0,0,20\n5,0,18\n20,0,25\n")  # the third lies outside the plot
    ref.write_text("Tree,Field_Xpj,Field_Ypj,Ht\n1,0.5,0,21\n2,19,0,25\n3,-3,4,\n")  # tree 3: no height
    out = evaluate_tree_list(pred, ref, plot=(0.0, 0.0, 10.0))
    table = out["table"]
    assert (table["tp"], table["fp"], table["fn"]) == (1, 1, 1)
    assert (table["n_pred_outside"], table["n_ref_outside"]) == (1, 1)
    np.testing.assert_allclose(out["false_xy"], [[5, 0]])
    np.testing.assert_allclose(out["missed_xy"], [[-3, 4]])
    whole = evaluate_tree_list(pred, ref)["table"]
    assert (whole["tp"], whole["fp"], whole["fn"]) == (2, 1, 1)
    ref.write_text("x,y\n1,\n")
    with pytest.raises(InputError, match="field.csv: line 2 has no y value"):
        evaluate_tree_list(pred, ref)


def test_a_real_tree_map_matches_as_many_trees_as_a_matching_can():
    """PRF025 (TreeMatching's example): a lidar tree map against the field plot of 11.28 m radius. The count of
    pairs is checked against scipy's maximum bipartite matching of the same feasible pairs."""
    import csv

    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_bipartite_matching

    from _data import shared_data
    from forestseg.evaluation.matching import evaluate_tree_list, read_positions

    field, lidar = shared_data("tree_matching", "PRF025_Field.csv"), shared_data("tree_matching", "PRF025_Lidar.csv")
    with open(field, newline="") as handle:
        first = next(csv.DictReader(handle))
    centre = (float(first["Easting"]), float(first["Northing"]))  # the plot centre, repeated on every row
    table = evaluate_tree_list(lidar, field, plot=(*centre, 11.28))["table"]
    f, m = read_positions(field), read_positions(lidar)
    inside = np.hypot(m["x"] - centre[0], m["y"] - centre[1]) <= 11.28
    assert (table["n_pred_outside"], table["n_ref_outside"]) == (int((~inside).sum()), 0) == (20, 0)
    gap = np.hypot(m["x"][inside, None] - f["x"], m["y"][inside, None] - f["y"])
    feasible = (gap <= 2.0) & (np.abs(m["height"][inside, None] - f["height"]) <= 3.0)
    most = int((maximum_bipartite_matching(csr_matrix(feasible), perm_type="column") >= 0).sum())
    assert table["tp"] == most
    assert table["tp"] + table["fn"] == 62 and table["tp"] + table["fp"] == 73
    assert table["mean_distance"] < 1.0


def test_a_stem_map_in_a_geopackage_reads_as_gdal_wrote_it(tmp_path):
    import struct

    raw = pytest.importorskip("pyogrio.raw")
    from forestseg.evaluation.matching import evaluate_tree_list, is_tree_list, read_positions
    from forestseg.gis.gpkg_points import read_gpkg_points

    xs, ys = np.array([500010.5, 500011.0, 500020.0]), np.array([4000020.25, 4000021.0, 4000030.0])
    wkb = np.array([struct.pack("<BI2d", 1, 1, x, y) for x, y in zip(xs, ys)], dtype=object)
    path = tmp_path / "field.gpkg"
    raw.write(path, wkb, [np.array([17.5, np.nan, 20.0]), np.array(["pine", "fir", "oak"], dtype=object)],
              ["Ht", "species"], geometry_type="Point", crs="EPSG:32612", driver="GPKG", layer="stems")
    layer = read_gpkg_points(path)
    assert layer["species"].tolist() == ["pine", "fir", "oak"]
    found = read_positions(path)
    np.testing.assert_array_equal(found["x"], xs)
    np.testing.assert_array_equal(found["y"], ys)
    np.testing.assert_array_equal(found["height"], [17.5, np.nan, 20.0])
    assert is_tree_list(path)
    listed = tmp_path / "found.csv"
    listed.write_text("x,y,height\n500010.6,4000020.2,17\n500025,4000030,20\n")
    table = evaluate_tree_list(listed, path)["table"]
    assert (table["tp"], table["fp"], table["fn"]) == (1, 1, 2)
    raw.write(path, wkb, [np.arange(3.0)], ["n"], geometry_type="Point", crs="EPSG:32612", driver="GPKG", layer="other",
              append=True)
    with pytest.raises(InputError, match="several point layers"):
        read_gpkg_points(path)
    assert read_gpkg_points(path, "other")["n"].tolist() == [0, 1, 2]
