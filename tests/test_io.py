import glob
import os

import laspy
import numpy as np
import pytest

import forestseg
from forestseg import PointCloud
from forestseg import io
from forestseg.core.errors import InputError, MissingDimensionError

from _data import shared_data


def _cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([500000, 4000000, 100], [500030, 4000030, 130], size=(n, 3)).round(3)
    return PointCloud(xyz, {"intensity": rng.integers(0, 65535, n).astype(np.uint16),
                            "classification": rng.integers(1, 6, n).astype(np.uint8),
                            "treeID": rng.integers(0, 9, n).astype(np.int32),
                            "HeightAboveGround": rng.random(n).astype(np.float32)})


@pytest.mark.parametrize("suffix", [".las", ".laz", ".ply", ".npy", ".txt", ".csv", ".xyz"])
def test_write_read_round_trip(tmp_path, suffix):
    cloud = _cloud()
    path = io.write(cloud, tmp_path / f"c{suffix}")
    back = io.read(path)
    assert np.allclose(back.xyz, cloud.xyz, atol=1e-6)
    for name in ("intensity", "classification", "treeID", "HeightAboveGround"):
        assert np.allclose(back[name], cloud[name], atol=1e-6), name
    if suffix in (".las", ".laz", ".ply", ".npy"):  # typed formats keep dtypes
        assert back["treeID"].dtype == np.int32 and back["HeightAboveGround"].dtype == np.float32


def test_new_fields_keep_the_las_version_and_format_and_everything(tmp_path):
    src = tmp_path / "old.laz"
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.01] * 3, [500000, 4000000, 0]
    las = laspy.LasData(header)
    rng = np.random.default_rng(1)
    las.x, las.y, las.z = rng.uniform(500000, 500010, 100), rng.uniform(4000000, 4000010, 100), rng.uniform(0, 5, 100)
    las.intensity = rng.integers(0, 1000, 100)
    las.classification = rng.integers(1, 3, 100)
    las.gps_time = rng.random(100) * 1e5
    las.scan_angle_rank = rng.integers(-20, 20, 100)
    las.header.vlrs.append(laspy.VLR("forestseg", 1, "test crs", b"\x01\x02"))
    las.write(src)
    cloud = io.read(src)
    out = io.write(cloud.with_fields(treeID=np.arange(100, dtype=np.int32)), tmp_path / "new.laz")
    back = laspy.read(out)
    # extra bytes fit LAS 1.2 (lidR writes them so): the version and point format stay
    assert str(back.header.version) == "1.2" and back.header.point_format.id == 1
    for name in ("X", "Y", "Z", "intensity", "classification", "gps_time", "return_number", "scan_angle_rank"):
        assert np.array_equal(np.asarray(back[name]), np.asarray(las[name])), name
    assert np.array_equal(back["treeID"], np.arange(100))
    assert any(v.user_id == "forestseg" and v.record_data == b"\x01\x02" for v in back.header.vlrs)


@pytest.mark.parametrize("point_format, version", [(1, "1.2"), (3, "1.2"), (6, "1.4"), (8, "1.4")])
def test_bit_fields_are_written_exactly_and_values_that_do_not_fit_refused(tmp_path, point_format, version):
    from laspy.point.dims import DimensionKind

    rng = np.random.default_rng(point_format)
    n = 400
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.add_extra_dim(laspy.ExtraBytesParams("amplitude", np.uint16, scales=np.array([0.5]), offsets=[1.0]))
    las = laspy.LasData(header)
    las.x, las.y, las.z = rng.uniform(0, 50, (3, n))
    bits = {d.name: d.num_bits for d in las.point_format.dimensions if d.kind == DimensionKind.BitField}
    assert {"return_number", "number_of_returns", "synthetic", "withheld"} <= set(bits)
    for name, width in bits.items():  # every value a field can hold, so that one field's bits spill into none
        las[name] = rng.integers(0, 2**width, n)
    las.amplitude = rng.integers(0, 200, n) * 0.5 + 1.0
    las.write(str(tmp_path / "in.las"))
    cloud = io.read(tmp_path / "in.las")
    back = laspy.read(str(io.write(cloud.with_fields(treeID=np.arange(n, dtype=np.int32)), tmp_path / "out.laz")))
    source = laspy.read(str(tmp_path / "in.las"))
    for name in [*bits, "classification", "amplitude"]:
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(source[name]), err_msg=name)
    np.testing.assert_array_equal(back.treeID, np.arange(n))
    for name, value in (("return_number", 2 ** bits["return_number"]), ("synthetic", 2), ("classification", 300),
                        ("user_data", -1), ("classification", 2.5)):
        with pytest.raises(InputError, match=f"{name}"):
            io.write(cloud.with_fields(**{name: np.full(n, value)}), tmp_path / "bad.laz")
    assert not (tmp_path / "bad.laz").exists()


def test_existing_field_is_replaced_with_its_new_type(tmp_path):
    cloud = io.read(io.write(_cloud(), tmp_path / "a.laz"))
    cloud = cloud.with_fields(treeID=np.full(len(cloud), 7, dtype=np.int64))
    back = laspy.read(io.write(cloud, tmp_path / "b.laz"))
    assert back["treeID"].dtype == np.int64 and (back["treeID"] == 7).all()


def test_chunked_read_equals_full_read(tmp_path):
    path = io.write(_cloud(2000), tmp_path / "c.laz")
    chunks = list(io.iter_chunks(path, chunk_size=300))
    assert len(chunks) == 7
    whole = io.read(path)
    assert np.array_equal(np.vstack([c.xyz for c in chunks]), whole.xyz)
    assert np.array_equal(np.concatenate([c["treeID"] for c in chunks]), whole["treeID"])
    named = list(io.iter_chunks(path, chunk_size=300, fields=("classification",)))
    assert all(set(c.attrs) == {"classification"} for c in named)
    assert np.array_equal(np.vstack([c.xyz for c in named]), whole.xyz)
    assert np.array_equal(np.concatenate([c["classification"] for c in named]), whole["classification"])


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    def broken(cloud, tmp):
        tmp.write_bytes(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(io.las, "write_las", broken)
    with pytest.raises(RuntimeError):
        io.write(_cloud(), tmp_path / "out.las")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("content, message", [
    (b"", "empty"), (b"hello world", "not a readable LAS/LAZ"), (b"LASF" + b"\0" * 50, "not a readable LAS/LAZ"),
])
def test_bad_las_files_raise_one_line_errors(tmp_path, content, message):
    path = tmp_path / "bad.laz"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message) as info:
        io.read(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_truncated_laz_is_rejected(tmp_path):
    good = io.write(_cloud(5000), tmp_path / "good.laz")
    data = good.read_bytes()
    (tmp_path / "cut.laz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cut.laz"):
        io.read(tmp_path / "cut.laz")


def test_nan_coordinates_and_unknown_fields(tmp_path):
    (tmp_path / "nan.xyz").write_text("1 2 3\n4 nan 6\n")
    with pytest.raises(InputError, match="NaN"):
        io.read(tmp_path / "nan.xyz")
    with pytest.raises(MissingDimensionError, match="no field 'nope'"):
        _cloud()["nope"]
    with pytest.raises(InputError, match="unknown file type"):
        io.read(tmp_path / "cloud.e57")


def test_text_with_header_and_ascii_ply(tmp_path):
    (tmp_path / "pts.csv").write_text("X,Y,Z,Intensity\n1,2,3,10\n4,5,6,20\n")
    cloud = io.read(tmp_path / "pts.csv")
    assert cloud.xyz.tolist() == [[1, 2, 3], [4, 5, 6]] and cloud["intensity"].tolist() == [10, 20]
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                                    "property float z\nproperty uchar label\nend_header\n0 1 2 5\n3 4 5 6\n")
    ply = io.read(tmp_path / "a.ply")
    assert ply.xyz.tolist() == [[0, 1, 2], [3, 4, 5]] and ply["label"].tolist() == [5, 6]


@pytest.mark.parametrize("name, text, fields", [
    ("cc.txt", "//X,Y,Z,Intensity\n1,2,3,10\n4,5,6,20\n", {"intensity": [10, 20]}),  # CloudCompare's titles
    ("excel.csv", "\ufeffx;y;z;treeID\n1;2;3;7\n4;5;6;8\n", {"treeID": [7, 8]}),  # a byte order mark
    ("scan.pts", "2\n1 2 3 -5 10 20 30\n4 5 6 7 40 50 60\n",  # Leica PTS: the count, then x y z i r g b
     {"intensity": [-5, 7], "red": [10, 40], "green": [20, 50], "blue": [30, 60]}),
    ("plain.pts", "2\n1 2 3\n4 5 6\n", {}),
])
def test_text_as_other_programs_write_it(tmp_path, name, text, fields):
    (tmp_path / name).write_text(text, encoding="utf-8")
    cloud = io.read(tmp_path / name)
    assert cloud.xyz.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert {k: cloud[k].tolist() for k in cloud.attrs} == fields


def test_las_fields_under_other_programs_titles_are_read_as_las_fields(tmp_path):
    # CloudCompare's ASCII export titles LAS's fields; its PLY export prefixes them with scalar_
    (tmp_path / "cc.txt").write_text("//X,Y,Z,R,G,B,Classification,Return Number,Radius\n"
                                     "1,2,3,10,20,30,2,1,0.5\n4,5,6,40,50,60,5,2,0.7\n")
    cloud = io.read(tmp_path / "cc.txt")
    assert {k: (v.dtype.name, v.tolist()) for k, v in cloud.attrs.items()} == {
        "red": ("uint16", [10, 40]), "green": ("uint16", [20, 50]), "blue": ("uint16", [30, 60]),
        "classification": ("uint8", [2, 5]), "return_number": ("uint8", [1, 2]), "Radius": ("float64", [0.5, 0.7])}
    (tmp_path / "cc.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                                     "property float z\nproperty float scalar_Classification\n"
                                     "property float scalar_Intensity\nend_header\n0 1 2 2 100\n3 4 5 5 7.5\n")
    ply = io.read(tmp_path / "cc.ply")
    assert ply["classification"].dtype == np.uint8 and ply["classification"].tolist() == [2, 5]
    assert ply["intensity"].tolist() == [100, 7.5]  # not whole: left as it is, for the writer to refuse
    # a file holding both a field and another title of it keeps each
    (tmp_path / "both.csv").write_text("x,y,z,classification,Classification\n1,2,3,2,5\n")
    assert set(io.read(tmp_path / "both.csv").attrs) == {"classification", "Classification"}


def _las_files():
    root = shared_data()
    return sorted(glob.glob(str(root / "**" / "*.la[sz]"), recursive=True))


@pytest.mark.slow
def test_round_trip_of_every_shared_file_keeps_every_dimension(tmp_path):
    files = _las_files()
    assert files
    for path in files:
        original = laspy.read(path)
        out = io.write(io.read(path), tmp_path / os.path.basename(path))
        back = laspy.read(out)
        assert back.header.point_format.id == original.header.point_format.id, path
        assert str(back.header.version) == str(original.header.version), path
        for name in original.point_format.dimension_names:
            assert np.array_equal(np.asarray(back[name]), np.asarray(original[name])), (path, name)
        kept = [(v.user_id, v.record_id, bytes(v.record_data_bytes()) if hasattr(v, "record_data_bytes") else None)
                for v in back.header.vlrs if type(v).__name__ not in ("LasZipVlr", "ExtraBytesVlr")]
        wanted = [(v.user_id, v.record_id, bytes(v.record_data_bytes()) if hasattr(v, "record_data_bytes") else None)
                  for v in original.header.vlrs if type(v).__name__ not in ("LasZipVlr", "ExtraBytesVlr")]
        assert kept == wanted, path
        os.unlink(out)


def test_public_api_exports():
    assert forestseg.read is io.read and forestseg.write is io.write


def test_extra_bytes_no_data_reads_as_missing_and_writes_back(tmp_path):
    from _data import shared_data

    source = shared_data("lidR", "MixedConifer.laz")  # lidR writes "no tree" as the largest float64
    cloud = io.read(source)
    tree = cloud["treeID"]
    assert np.isnan(tree).sum() > 0 and np.nanmax(tree) == 205
    assert len(np.unique(tree[np.isfinite(tree)])) == 205
    out = io.write(cloud, tmp_path / "same.laz")
    original = laspy.read(source)
    assert np.array_equal(np.asarray(laspy.read(out)["treeID"]), np.asarray(original["treeID"]))  # bit-exact
    assert io.extra_no_data(laspy.read(out).header) == io.extra_no_data(original.header)


# ------------------------------------------------------------------------------------------------ tables
def test_one_csv_format_for_every_table(tmp_path):
    import csv

    from forestseg.testing.synth import write_stems_csv

    table = {"treeID": np.array([1, 2], np.int32), "height": np.array([0.1 + 0.2, np.nan], np.float64),
             "area": np.array([np.inf, 2.5], np.float32)}
    text = io.table_csv(table)
    assert text == "treeID,height,area\n1,0.30000000000000004,inf\n2,,2.5\n"  # "\n" ends, repr floats, NaN empty
    path = io.write_table_csv(table, tmp_path / "t.csv")
    assert path.read_bytes() == text.encode()
    rows = list(csv.DictReader(path.open()))
    assert float(rows[0]["height"]) == 0.1 + 0.2 and rows[1]["height"] == ""
    # the one rounding rule: lengths to the centimetre, other measures to 4 decimals, no -0.0
    from forestseg.io.tables import rounded

    assert io.table_csv(rounded({"z": np.array([-0.001, 2312.9700000000003]), "share": np.array([1 / 3, np.nan])},
                                ["z"])) == "z,share\n0.0,0.3333\n2312.97,\n"
    stems = {"treeID": np.array([7]), **{k: np.array([1.23456789]) for k in
                                         ("x", "y", "z_ground", "height", "dbh", "crown_radius", "crown_base")}}
    assert write_stems_csv(stems, tmp_path / "s.csv").read_bytes() == (
        b"treeID,x,y,z_ground,height,dbh,crown_radius,crown_base\n7" + b",1.2346" * 7 + b"\n")
    with pytest.raises(ValueError, match="differ in length"):
        io.table_csv({"a": [1, 2], "b": [1]})
