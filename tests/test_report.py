"""Reporting and GIS outputs: CRS, CHM/DTM grids, GeoTIFF, GeoPackage, the 3D viewer and the HTML report."""
from __future__ import annotations

import base64
import json
from html import unescape as html_unescape
import re
import shutil
import socket
import sqlite3
import struct
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from _data import shared_data
from forestseg import report
from forestseg.gis import GeoPackageWriter, crs_wkt, write_geotiff, write_gpkg
from forestseg.grid.raster import chm_grid, crown_polygons, grid_extent
from forestseg.preprocessing import dtm_grid
from forestseg.core.errors import MissingDimensionError

pyproj = pytest.importorskip("pyproj")

CHROMIUM = "/usr/bin/chromium"
UTM11 = pyproj.CRS.from_epsg(32611).to_wkt()
# a CRS with no EPSG code: a local transverse Mercator on WGS 84
LOCAL_TM = pyproj.CRS.from_proj4("+proj=tmerc +lat_0=45 +lon_0=-117.3 +k=1 +x_0=1000 +y_0=2000 "
                                 "+ellps=WGS84 +units=m +no_defs").to_wkt()
EXTERNAL = re.compile(r"""(?:src|href|action|poster|data)\s*=\s*["']?\s*(?:https?:)?//""", re.I)


# ------------------------------------------------------------------------------------------------- data
@pytest.fixture(scope="module")
def plot():
    from forestseg.preprocessing import ground_model
    from forestseg.testing.synth import make_plot
    from forestseg.trees import tree_table

    cloud, stems = make_plot(seed=0, density=50)
    cls = cloud["classification"]
    cloud = cloud.subset(cls != 7)  # drop the synthetic noise points
    cls = cloud["classification"]
    ground = cloud.xyz[cls == 2]
    hag = (cloud.xyz[:, 2] - ground_model(ground, 0.5)(cloud.xyz[:, :2])).astype(np.float32)
    cloud = cloud.with_fields(HeightAboveGround=hag)
    trees = tree_table(cloud.xyz, hag.astype(np.float64), cloud["treeID"])
    crowns = crown_polygons(cloud.xyz, cloud["treeID"])
    chm = chm_grid(cloud.xyz, hag, 0.5)
    return {"cloud": cloud, "stems": stems, "hag": hag, "ground": ground, "trees": trees, "crowns": crowns,
            "chm": chm}


def _covers(ring: np.ndarray, pts: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """Points inside or on a closed counter-clockwise convex ring."""
    a, b = ring[:-1], ring[1:]
    edge = b - a
    rel = pts[:, None, :] - a[None, :, :]
    cross = edge[None, :, 0] * rel[..., 1] - edge[None, :, 1] * rel[..., 0]
    return (cross >= -tol * np.maximum(1.0, np.linalg.norm(edge, axis=1))[None, :]).all(axis=1)


# -------------------------------------------------------------------------------------------------- CRS
def test_crs_wkt_from_geokeys():
    import laspy

    with laspy.open(shared_data("lasR_bcts", "bcts_1.laz")) as reader:
        wkt = crs_wkt(reader.header)
    assert wkt is not None
    assert pyproj.CRS.from_wkt(wkt).to_epsg() == 3005  # NAD83 / BC Albers


def test_crs_wkt_from_wkt_vlr():
    import laspy

    with laspy.open(shared_data("spanner_4platforms", "UAS_Clip.laz")) as reader:
        wkt = crs_wkt(reader.header)
    crs = pyproj.CRS.from_wkt(wkt)
    assert "UTM zone 12N" in crs.name
    assert crs.sub_crs_list[0].to_epsg() == 6341
    with laspy.open(shared_data("spanner_4platforms", "UAS_Clip.laz")) as reader:
        assert pyproj.CRS.from_wkt(crs_wkt(reader.header, horizontal=True)).to_epsg() == 6341


def test_crs_wkt_none():
    import laspy

    assert crs_wkt(None) is None
    assert crs_wkt(laspy.LasHeader(point_format=6, version="1.4")) is None


def _headers(*crss):
    """LAS headers declaring each CRS: "wkt:<epsg>" (LAS 1.4 record), "keys:<epsg>" (GeoTIFF keys),
    "liblas:<epsg>" (liblas's WKT record) or None (no CRS)."""
    import laspy

    out = []
    for spec in crss:
        if spec is None:
            out.append(laspy.LasHeader(point_format=3, version="1.2"))
            continue
        kind, code = spec.split(":")
        crs = pyproj.CRS.from_epsg(int(code))
        if kind == "wkt":
            header = laspy.LasHeader(point_format=6, version="1.4")
            header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(crs.to_wkt()))
        elif kind == "keys":
            header = laspy.LasHeader(point_format=3, version="1.2")
            header.add_crs(crs)
        else:
            header = laspy.LasHeader(point_format=3, version="1.2")
            header.vlrs.append(laspy.vlrs.VLR("liblas", 2112, "", crs.to_wkt(version="WKT1_GDAL").encode()))
        out.append(header)
    return out


def test_same_crs_reads_the_records():
    from forestseg.gis import same_crs

    wkt, keys, liblas, other_keys, other_liblas = _headers("wkt:32611", "keys:32611", "liblas:32611",
                                                           "keys:32612", "liblas:32612")
    assert same_crs(wkt, keys) and same_crs(keys, liblas)  # one CRS written three ways
    assert not same_crs(keys, other_keys)
    assert not same_crs(liblas, other_liblas)  # liblas's records were not compared at all


def test_crs_mismatch_no_crs_joins_any_but_not_two():
    from forestseg.gis import crs_mismatch

    none, a, b = _headers(None, "keys:32611", "keys:32612")
    assert crs_mismatch([none, a, None, a]) is None  # no CRS (LAS without records, PLY) takes the other's
    assert crs_mismatch([none, a, b]) == (1, 2)
    assert crs_mismatch([]) is None


def test_one_crs_rule_for_run_tiles_and_evaluate(tmp_path, capsys):
    from forestseg import io
    from forestseg.cli.main import main
    from forestseg.core.cloud import PointCloud
    from forestseg.core.errors import InputError
    from forestseg.evaluation.matching import evaluate_cloud
    from forestseg.engine.tiling import scan_inputs

    xyz = np.column_stack([np.arange(20.0), np.zeros(20), np.arange(20.0) % 5])
    ids = {"treeID": np.repeat([1, 2], 10).astype(np.int32), "HeightAboveGround": xyz[:, 2].astype(np.float32)}
    files = {}
    for name, header in zip(("keys", "wkt", "other", "none"), _headers("keys:32611", "wkt:32611", "liblas:32612", None)):
        files[name] = io.write(PointCloud(xyz + [100.0 * len(files), 0, 0], ids, header), tmp_path / f"{name}.las")
    ply = io.write(PointCloud(xyz, ids), tmp_path / "plain.ply")
    scan_inputs([files["keys"], files["wkt"], files["none"]])  # one CRS as GeoTIFF keys and as WKT
    with pytest.raises(InputError, match="other.las: its CRS differs from that of .*keys.las"):
        scan_inputs([files["none"], files["keys"], files["other"]])
    assert main(["run", str(files["keys"]), str(files["other"]), "-o", str(tmp_path / "out"), "-q"]) == 2
    assert "other.las: its CRS differs" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    # a reference without CRS (PLY) is compared with a prediction that has one
    prediction = io.read(io.write(PointCloud(xyz, ids, _headers("keys:32611")[0]), tmp_path / "pred.las"))
    assert evaluate_cloud(prediction, ply)["table"]["f1"] == 1.0
    with pytest.raises(InputError, match="another CRS"):
        evaluate_cloud(prediction, io.write(PointCloud(xyz, ids, _headers("liblas:32612")[0]),
                                            tmp_path / "ref.las"))


# ------------------------------------------------------------------------------------------------ grids
def test_chm_grid_known_answer():
    xyz = np.array([[0.1, 0.1, 1.0], [0.2, 0.3, 5.0], [1.6, 0.2, 2.0], [1.6, 1.9, 7.0], [0.4, 1.8, 3.0]])
    grid, xmin, ymax = chm_grid(xyz, cell=1.0, fill_holes=False)
    assert (xmin, ymax) == (0.0, 2.0) and grid.shape == (2, 2) and grid.dtype == np.float32
    np.testing.assert_array_equal(grid, [[3.0, 7.0], [5.0, 2.0]])  # row 0 = north
    # explicit heights, a hole in the middle of a 3x3 block gets filled
    xy = np.array([[x + 0.5, y + 0.5] for x in range(3) for y in range(3) if (x, y) != (1, 1)])
    grid, _, _ = chm_grid(xy, np.full(len(xy), 4.0), cell=1.0)
    assert np.isfinite(grid).all() and grid[1, 1] == 4.0
    grid, _, _ = chm_grid(xy, np.full(len(xy), 4.0), cell=1.0, fill_holes=False)
    assert np.isnan(grid[1, 1]) and np.isfinite(grid).sum() == 8


def test_chm_grid_is_the_segmenters_chm(plot):
    # chm.tif is drawn from chm_grid: cell for cell the CHM that the tree segmenters (trees.CHMSegmenter,
    # the GAE's tops) use, filling included, only north up (342 of 4420 cells differed with a second CHM)
    from forestseg.trees import canopy_height_model

    cloud, hag = plot["cloud"], plot["hag"]
    grid, xmin, ymax = chm_grid(cloud.xyz, hag, 0.5)
    chm, origin, _ = canopy_height_model(cloud.xyz[:, :2], hag, 0.5)
    row0 = int(round((origin[1] - (ymax - grid.shape[0] * 0.5)) / 0.5))
    col0 = int(round((origin[0] - xmin) / 0.5))
    inner = grid[::-1][row0:row0 + chm.shape[0], col0:col0 + chm.shape[1]]
    assert inner.shape == chm.shape and np.isfinite(chm).sum() > 1000
    np.testing.assert_array_equal(inner, chm.astype(np.float32))


def test_dtm_grid_plane_and_shared_extent():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 20, (2000, 2)) + [500000.0, 4000000.0]
    z = 0.1 * (xy[:, 0] - 500000) + 0.2 * (xy[:, 1] - 4000000) + 100
    extent = grid_extent(xy, 1.0)
    dtm, xmin, ymax = dtm_grid(np.column_stack([xy, z]), 1.0, extent=extent)
    assert dtm.shape == extent[2:] and (xmin, ymax) == extent[:2]
    cx = xmin + (np.arange(dtm.shape[1]) + 0.5)
    cy = ymax - (np.arange(dtm.shape[0]) + 0.5)
    expect = 0.1 * (cx[None, :] - 500000) + 0.2 * (cy[:, None] - 4000000) + 100
    inner = (slice(2, -2), slice(2, -2))  # the TIN covers the inner cells
    np.testing.assert_allclose(dtm[inner], expect[inner], atol=1e-3)


def test_bad_input_one_line_errors(tmp_path):
    from forestseg.core.errors import EmptyCloudError, InputError, InvalidParameterError

    with pytest.raises(EmptyCloudError, match="chm: no points"):
        chm_grid(np.zeros((0, 3)))
    with pytest.raises(InvalidParameterError, match="cell must be a number > 0"):
        chm_grid(np.zeros((3, 3)), cell=0)
    with pytest.raises(InputError, match="column 'a' has"):
        write_gpkg(tmp_path / "x.gpkg", {"t": {"a": np.arange(3), "geometry": np.zeros((2, 2))}})
    with pytest.raises(InputError, match="2D array"):
        write_geotiff(tmp_path / "x.tif", np.zeros(4), 0, 0, 1.0)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------------- GeoTIFF
def test_geotiff_round_trip(plot, tmp_path):
    rasterio = pytest.importorskip("rasterio")
    grid, xmin, ymax = plot["chm"]
    assert np.isnan(grid).any()  # some empty cells, written as nodata
    path = write_geotiff(tmp_path / "chm.tif", grid, xmin, ymax, 0.5, UTM11)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chm.tif"]  # no temporary or .aux.xml left
    with rasterio.open(path) as src:
        assert src.crs.to_epsg() == 32611
        assert src.transform.almost_equals(rasterio.Affine(0.5, 0.0, xmin, 0.0, -0.5, ymax))
        assert src.nodata == -9999.0 and src.dtypes == ("float32",)
        data = src.read(1)
        bounds = src.bounds
    np.testing.assert_array_equal(data == -9999.0, np.isnan(grid))
    np.testing.assert_array_equal(data[np.isfinite(grid)], grid[np.isfinite(grid)])
    # every point lies inside the raster's bounds
    xy = plot["cloud"].xyz[:, :2]
    assert bounds.left <= xy[:, 0].min() and xy[:, 0].max() < bounds.right
    assert bounds.bottom < xy[:, 1].min() and xy[:, 1].max() <= bounds.top


def test_geotiff_crs_without_epsg_code(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    grid = np.arange(12, dtype=np.float32).reshape(3, 4)
    path = write_geotiff(tmp_path / "g.tif", grid, 10.0, 20.0, 2.0, LOCAL_TM, nodata=-1.0)
    with rasterio.open(path) as src:
        assert pyproj.CRS.from_wkt(src.crs.to_wkt()).equals(pyproj.CRS.from_wkt(LOCAL_TM), ignore_axis_order=True)
        assert src.nodata == -1.0
        np.testing.assert_array_equal(src.read(1), grid)
    path = write_geotiff(tmp_path / "nocrs.tif", grid, 10.0, 20.0, 2.0, None)
    with rasterio.open(path) as src:
        assert src.crs is None


# -------------------------------------------------------------------------------------------- GeoPackage
def test_crown_polygons_contain_points():
    rng = np.random.default_rng(3)
    xy = np.vstack([rng.normal([0, 0], 2.0, (300, 2)), rng.normal([10, 0], 1.0, (50, 2)),
                    [[5.0, 5.0]], [[6.0, 6.0], [6.0, 6.0]], [[7, 7], [8, 8], [9, 9]], [[20.0, 0.0]]])
    ids = np.concatenate([np.full(300, 1), np.full(50, 2), [3], [4, 4], [5, 5, 5], [0]])
    crowns = crown_polygons(xy, ids)
    assert list(crowns) == [1, 2, 3, 4, 5]  # id 0 is not a tree
    for tree, ring in crowns.items():
        assert np.array_equal(ring[0], ring[-1]) and len(ring) >= 4
        x, y = ring[:, 0], ring[:, 1]
        assert 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) > 0  # counter-clockwise, non-degenerate
        assert _covers(ring, xy[ids == tree]).all(), tree



def test_hulls_equal_qhull():
    """The monotone chain's hulls against Qhull's (an independent reference): the same vertices and areas, on
    groups given in any order, with duplicate, collinear and rounded (tied x) points."""
    from scipy.spatial import ConvexHull

    from forestseg.grid.raster import hull_areas, hull_rings, ring_area

    rng = np.random.default_rng(11)
    centres = rng.uniform(0, 200, (300, 2))
    ids = rng.integers(1, 301, 60_000)
    xy = np.round(centres[ids - 1] + rng.normal(0, 1.5, (60_000, 2)), 2)  # cm: many equal x
    xy[:50] = xy[50:100]  # duplicates
    rings = hull_rings(xy, ids)
    for tree in range(1, 301):
        pts = xy[ids == tree]
        reference = ConvexHull(pts)
        ring = rings[tree]
        assert np.array_equal(np.unique(ring[:-1], axis=0), np.unique(pts[reference.vertices], axis=0)), tree
        assert ring_area(ring) == pytest.approx(reference.volume, rel=1e-12)
    area = hull_areas(xy, ids - 1, 302)
    assert np.allclose(area[:300], [ConvexHull(xy[ids == t]).volume for t in range(1, 301)], rtol=1e-12)
    assert area[300] == area[301] == 0.0  # groups with no point
    line = hull_rings(np.c_[np.arange(5.0), np.arange(5.0)], np.ones(5, int))
    assert line == {1: None}  # collinear: no hull

def _polygon_from_wkb(wkb: bytes) -> np.ndarray:
    order, kind, n_rings = struct.unpack_from("<BII", wkb)
    assert order == 1 and kind == 3 and n_rings == 1
    (n,) = struct.unpack_from("<I", wkb, 9)
    return np.frombuffer(wkb, "<f8", count=2 * n, offset=13).reshape(n, 2)


def test_gpkg_structure(plot, tmp_path):
    path = write_gpkg(tmp_path / "trees.gpkg", {"trees": plot["trees"], "crowns": plot["crowns"]}, UTM11)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trees.gpkg"]
    con = sqlite3.connect(path)
    try:
        assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
        assert con.execute("PRAGMA user_version").fetchone()[0] == 10200
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        srs = dict(con.execute("SELECT srs_id, organization FROM gpkg_spatial_ref_sys").fetchall())
        assert srs[32611] == "EPSG" and {-1, 0, 4326} <= set(srs)
        rows = con.execute("SELECT table_name, data_type, srs_id, min_x, max_y FROM gpkg_contents "
                           "ORDER BY table_name").fetchall()
        assert [r[:3] for r in rows] == [("crowns", "features", 32611), ("trees", "features", 32611)]
        geom = dict(con.execute("SELECT table_name, geometry_type_name FROM gpkg_geometry_columns").fetchall())
        assert geom == {"trees": "POINT", "crowns": "POLYGON"}
        n = con.execute("SELECT count(*) FROM trees").fetchone()[0]
        assert n == len(plot["trees"]["treeID"]) == 25
        blob, tree = con.execute("SELECT geom, treeID FROM crowns ORDER BY fid LIMIT 1").fetchone()
    finally:
        con.close()
    assert blob[:2] == b"GP" and blob[2] == 0 and blob[3] == 0b11
    assert struct.unpack_from("<i", blob, 4)[0] == 32611
    minx, maxx, miny, maxy = struct.unpack_from("<4d", blob, 8)
    ring = _polygon_from_wkb(blob[40:])
    np.testing.assert_allclose([minx, maxx, miny, maxy], [ring[:, 0].min(), ring[:, 0].max(),
                                                          ring[:, 1].min(), ring[:, 1].max()])
    np.testing.assert_array_equal(ring, plot["crowns"][tree])


def test_gpkg_read_back_with_gdal(plot, tmp_path):
    pyogrio = pytest.importorskip("pyogrio", reason="pyogrio (GDAL) is the GeoPackage reader of this test")
    path = write_gpkg(tmp_path / "trees.gpkg", {"trees": plot["trees"], "crowns": plot["crowns"]}, UTM11)
    layers = dict(map(tuple, pyogrio.list_layers(path)))
    assert layers == {"trees": "Point", "crowns": "Polygon"}
    meta, _, geoms, values = pyogrio.raw.read(path, layer="trees")
    assert meta["crs"] == "EPSG:32611"
    fields = dict(zip(meta["fields"], values))
    np.testing.assert_array_equal(fields["treeID"], plot["trees"]["treeID"])
    np.testing.assert_allclose(fields["height"], plot["trees"]["height"])
    points = np.array([struct.unpack_from("<2d", g, 5) for g in geoms])
    np.testing.assert_allclose(points, np.column_stack([plot["trees"]["x"], plot["trees"]["y"]]))
    meta, _, geoms, values = pyogrio.raw.read(path, layer="crowns")
    assert meta["crs"] == "EPSG:32611" and len(geoms) == 25
    cloud = plot["cloud"]
    tree_ids = cloud["treeID"]
    for tree, wkb in zip(values[0], geoms):
        assert _covers(_polygon_from_wkb(wkb), cloud.xyz[tree_ids == tree, :2]).all()


def test_gpkg_private_srs_and_plain_tables(tmp_path):
    layers = {"plots": {"name": np.array(["a", "b"]), "area": np.array([1.5, np.nan]),
                        "geometry": np.array([[1.0, 2.0], [3.0, 4.0]])},
              "empty": {"treeID": np.zeros(0, dtype=int), "geometry": []}}
    path = write_gpkg(tmp_path / "p.gpkg", layers, LOCAL_TM)
    con = sqlite3.connect(path)
    try:
        assert con.execute("SELECT srs_id FROM gpkg_contents WHERE table_name='plots'").fetchone()[0] == 100000
        assert con.execute("SELECT name, area FROM plots ORDER BY fid").fetchall() == [("a", 1.5), ("b", None)]
    finally:
        con.close()
    pyogrio = pytest.importorskip("pyogrio")
    meta, _, geoms, _ = pyogrio.raw.read(path, layer="plots")
    assert pyproj.CRS.from_user_input(meta["crs"]).equals(pyproj.CRS.from_wkt(LOCAL_TM), ignore_axis_order=True)


def test_gpkg_written_in_parts_equals_one_write_and_a_failed_write_leaves_no_file(plot, tmp_path, monkeypatch):
    trees, crowns = plot["trees"], plot["crowns"]
    whole = write_gpkg(tmp_path / "whole.gpkg", {"trees": trees, "crowns": crowns}, UTM11)
    ids = sorted(crowns)
    with GeoPackageWriter(tmp_path / "parts.gpkg", UTM11) as gpkg:
        for part in (slice(0, 7), slice(7, 8), slice(8, None)):
            gpkg.append("trees", {k: np.asarray(v)[part] for k, v in trees.items()})
            gpkg.append("crowns", {t: crowns[t] for t in ids[part]})

    def content(path):
        con = sqlite3.connect(path)
        try:
            return [con.execute(f"SELECT * FROM {t} ORDER BY fid").fetchall() for t in ("trees", "crowns")] + \
                [con.execute("SELECT table_name, min_x, min_y, max_x, max_y, srs_id FROM gpkg_contents "
                             "ORDER BY table_name").fetchall()]
        finally:
            con.close()

    assert content(tmp_path / "parts.gpkg") == content(whole)
    with pytest.raises(RuntimeError), GeoPackageWriter(tmp_path / "failed.gpkg", UTM11) as gpkg:
        gpkg.append("trees", trees)
        raise RuntimeError("the run stopped")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["parts.gpkg", "whole.gpkg"]

    opened = sqlite3.connect

    class FullDisk:  # the GeoPackage's first table is written, its second one no longer fits
        def __init__(self, path):
            self.con, self.statements = opened(path), 0

        def cursor(self):
            return self

        def execute(self, sql, *args):
            self.statements += 1
            if self.statements > 3:
                raise sqlite3.OperationalError("database or disk is full")
            return self.con.execute(sql, *args)

        def executemany(self, sql, rows):
            return self.con.executemany(sql, rows)

        def close(self):
            self.con.close()

    monkeypatch.setattr(sqlite3, "connect", FullDisk)
    with pytest.raises(sqlite3.OperationalError), GeoPackageWriter(tmp_path / "full.gpkg", UTM11):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["parts.gpkg", "whole.gpkg"]


# ----------------------------------------------------------------------------------------------- viewer
def _payload(page: str) -> dict:
    match = re.search(r'<script type="application/json" class="fsv-data">(.*?)</script>', page, re.S)
    return json.loads(match.group(1))


def _decode(b64: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), dtype="<f4")


def _assert_offline(page: str) -> None:
    assert f'content="{report.CSP}"' in page and "default-src 'none'" in page
    assert not EXTERNAL.search(page), EXTERNAL.search(page).group(0)
    assert "http://" not in page and "https://" not in page
    for api in ("fetch(", "XMLHttpRequest", "WebSocket", "import(", "sendBeacon"):
        assert api not in page


def test_viewer_html_is_self_contained_and_deterministic(plot):
    cloud = plot["cloud"]
    fields = {"treeID": cloud["treeID"], "HeightAboveGround": plot["hag"], "classification": cloud["classification"]}
    page = report.viewer_html(cloud.xyz, fields, "plot <1>", max_points=5000, seed=4)
    _assert_offline(page)
    assert "plot &lt;1&gt;" in page
    assert page == report.viewer_html(cloud.xyz, fields, "plot <1>", max_points=5000, seed=4)
    data = _payload(page)
    assert data["n"] == 5000 and data["total"] == len(cloud) and data["colorBy"] == "treeID"
    xyz = _decode(data["xyz"]).reshape(-1, 3)
    assert len(xyz) == 5000 and np.abs(np.median(xyz, axis=0)).max() < data["radius"]
    kinds = {f["name"]: f["kind"] for f in data["fields"]}
    assert kinds == {"treeID": "category", "HeightAboveGround": "continuous", "classification": "category"}
    tree = next(f for f in data["fields"] if f["name"] == "treeID")
    assert set(np.unique(_decode(tree["data"]))) <= set(np.unique(cloud["treeID"]).astype(float))


def test_write_viewer_fields_and_unknown_field(plot, tmp_path):
    path = report.write_viewer(plot["cloud"], tmp_path / "v.html", color_by="HeightAboveGround")
    data = _payload(path.read_text())
    assert data["colorBy"] == "HeightAboveGround"
    assert {"treeID", "classification", "intensity", "HeightAboveGround", "z"} <= {f["name"] for f in data["fields"]}
    with pytest.raises(MissingDimensionError, match=r"no field 'nope'.*fields: .*treeID.*z") as info:
        report.write_viewer(plot["cloud"], tmp_path / "w.html", color_by="nope")
    assert "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.html"]


# ----------------------------------------------------------------------------------------------- report
def _full_report(plot, path: Path) -> Path:
    cloud, trees, stems = plot["cloud"], plot["trees"], plot["stems"]
    grid, xmin, ymax = plot["chm"]
    ref = np.column_stack([stems["x"], stems["y"]])
    fields = {"treeID": cloud["treeID"], "HeightAboveGround": plot["hag"], "classification": cloud["classification"]}
    return report.write_report(
        path, title="Synthetic plot", inputs=["plot_0.laz"], params={"ground": {"csf": {"cloth_resolution": 0.5}},
                                                                    "trees": {"algorithm": "chm"}},
        timings={"ground": 1.25, "trees": 3.5}, counts={"points": len(cloud), "trees": len(trees["treeID"])},
        chm=(grid, xmin, ymax, 0.5), trees=trees, crowns=plot["crowns"],
        loss_curve=list(np.exp(-np.arange(60) / 12.0) + 0.05),
        evaluation={"table": {"detection": {"precision": 0.92, "recall": 0.88, "f1": 0.9}},
                    "matched_xy": ref[:22], "missed_xy": ref[22:], "false_xy": np.array([[xmin + 3, ymax - 3]])},
        cloud_view=(cloud.xyz, fields), max_points=60_000, **_maps(plot))


def _maps(plot) -> dict:
    """The stand, crown cells, DTM and profile strip of the synthetic plot, as `forestseg run` passes them."""
    from forestseg.grid.raster import crown_cells
    from forestseg.products.stand import stand_row
    from forestseg.report.maps import in_slice, profile_slice

    cloud, (grid, xmin, ymax) = plot["cloud"], plot["chm"]
    extent = (xmin, ymax, *grid.shape)
    dtm = dtm_grid(plot["ground"], 0.5, extent=extent)
    spec = profile_slice(cloud.xyz[:, :2].min(axis=0), cloud.xyz[:, :2].max(axis=0))
    inside = in_slice(cloud.xyz, spec)
    return {"stand": stand_row(plot["trees"], 900.0, grid), "facts": {"platform": "mls", "ground": "CSF"},
            "dtm": (*dtm, 0.5), "crown_cells": crown_cells(cloud.xyz[:, :2], plot["hag"], cloud["treeID"], extent, 0.5),
            "profile": {"slice": spec, "xyz": cloud.xyz[inside], "class": cloud["classification"][inside]}}


def _section_ids(page: str) -> list[str]:
    return re.findall(r'<section id="([^"]+)">', page)


def test_report_sections(plot, tmp_path):
    page = _full_report(plot, tmp_path / "report.html").read_text()
    _assert_offline(page)
    # results first (the stand card), the run's settings last
    assert _section_ids(page) == ["stand", "maps", "trees", "layers", "viewer", "evaluation", "training", "run"]
    assert page.count("not computed") == 1  # only the vegetation layers are missing
    # crown map, DTM hillshade, profile strip, histograms, evaluation map, loss
    assert page.count("data:image/png;base64,") == 6
    assert "detection.precision" in page
    # the parameters: folded, as key = value text, not a table or a Python dict
    folded = re.search(r"<details><summary>Parameters.*?</summary><pre class=\"params\">(.*?)</pre></details>", page,
                       re.S)
    assert folded and "ground.csf.cloth_resolution = 0.5" in folded.group(1) and "{" not in folded.group(1)
    assert "stems" in page and "top height" in page
    bare = report.write_report(tmp_path / "bare.html", title="nothing").read_text()
    _assert_offline(bare)
    # no loss curve, no evaluation: no such sections ("Autoencoder training: not computed" on default runs)
    assert _section_ids(bare) == ["maps", "trees", "layers", "run"]
    assert "Autoencoder" not in bare and "data:image/png" not in bare


def test_crown_colours_differ_between_neighbours():
    from forestseg.report.maps import crown_adjacency, crown_colours

    rng = np.random.default_rng(3)
    # a Voronoi-like crown map of 400 crowns on a 200 x 200 grid: each cell takes its nearest seed
    seeds = rng.uniform(0, 200, (400, 2))
    rr, cc = np.mgrid[0:200, 0:200]
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(seeds).query(np.column_stack([rr.ravel(), cc.ravel()]))
    cells = (nearest + 1).reshape(200, 200)
    cells[rng.random(cells.shape) < 0.05] = 0  # gaps
    colours = crown_colours(cells)
    pairs = crown_adjacency(cells)
    assert len(pairs) > 800
    assert all(colours[a] != colours[b] for a, b in pairs.tolist())
    assert len(set(colours.values())) <= 7  # a near-planar map needs few colours
    # id modulo a palette would give touching crowns the same colour: the check above can fail
    assert any((a % 7) == (b % 7) for a, b in pairs.tolist())


def test_crown_cells_take_the_highest_tree_point():
    from forestseg.grid.raster import crown_cells

    xy = np.array([[0.2, 0.2], [0.3, 0.3], [1.5, 0.5], [1.6, 0.4], [0.5, 1.5]])
    h = np.array([5.0, 9.0, 3.0, 4.0, 2.0])
    ids = np.array([1, 2, 3, 0, 4])  # the highest point of cell (0, 1) has no tree: the tree's point counts
    cells = crown_cells(xy, h, ids, (0.0, 2.0, 2, 2), 1.0)
    assert cells.tolist() == [[4, 0], [2, 3]]



@pytest.mark.parametrize("spread", [1_000, 10**9])  # keys in a dense range or far apart
def test_highest_of_each_equals_a_lexsort(spread):
    from forestseg.grid.raster import highest_of_each

    rng = np.random.default_rng(5)
    key = rng.integers(0, spread, 20_000)
    value = np.round(rng.uniform(0, 3, 20_000), 1)  # many ties: the earlier point wins
    order = np.lexsort((-value, key))
    reference = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    assert np.array_equal(highest_of_each(key, value), reference)
    assert len(highest_of_each(key[:0], value[:0])) == 0

def test_profile_slice_is_along_the_long_axis():
    from forestseg.report.maps import in_slice, profile_slice

    spec = profile_slice((0, 0), (200, 1060))
    assert spec["axis"] == 1 and spec["at"] == 100 and 1 <= spec["width"] <= 5
    xyz = np.array([[100.0, 5, 0], [100 + spec["width"], 5, 0], [99.5, 1000, 3]])
    assert in_slice(xyz, spec).tolist() == [True, False, True]


def test_viewer_sample_is_bounded_in_bytes_and_legend_counts_every_point():
    rng = np.random.default_rng(0)
    n = 200_000
    fields = {"treeID": rng.integers(0, 300, n), **{f"f{i}": rng.normal(size=n) for i in range(9)}}
    payload = report.viewer_payload(rng.normal(size=(n, 3)), fields, 150_000, 0, None, max_bytes=2_000_000)
    size = len(payload["xyz"]) + sum(len(f["data"]) for f in payload["fields"])
    assert size <= 2_000_000 and payload["n"] > 20_000
    tree = next(f for f in payload["fields"] if f["name"] == "treeID")
    assert tree["nCategories"] == len(np.unique(fields["treeID"]))  # 300, not the sample's count
    few = {"treeID": np.r_[np.zeros(n - 5, int), np.arange(1, 6)]}  # 5 rare trees the sample misses
    payload = report.viewer_payload(rng.normal(size=(n, 3)), few, 1000, 0, None)
    assert payload["fields"][0]["nCategories"] == 6


def test_report_with_layers(plot, tmp_path):
    from forestseg.layers.vegetation import vegetation_layers, write_outputs

    cloud = plot["cloud"]
    small = cloud.subset(np.random.default_rng(0).choice(len(cloud), 8000, replace=False))
    result = vegetation_layers(small, radius=1.0, min_points=50, quiet=True)
    page = report.write_report(tmp_path / "r.html", layers_result=result).read_text()
    assert '<section id="layers"><h2>Vegetation layers</h2><p>' in page and "detected borders" in page
    # the figure profile.png holds, shown as drawn at the report's 90 dpi instead of drawn again
    png = write_outputs(result, tmp_path / "layers")["profile.png"].read_bytes()
    again = report.write_report(tmp_path / "r2.html", layers_result=result, profile_png=png).read_text()
    layers = again[again.index('<section id="layers">'):]
    drawn = page[page.index('<section id="layers">'):]
    width = re.search(r'style="width:(\d+)px"', drawn).group(1)
    assert f'style="width:{width}px" src="data:image/png;base64,{base64.b64encode(png).decode()}"' in layers


# ------------------------------------------------------------------------------------- headless browser
class _Listener:
    """A local TCP listener standing in as the browser's proxy: it records every connection."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.requests: list[bytes] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(1.0)
                try:
                    self.requests.append(conn.recv(2048) or b"<connected>")
                except OSError:
                    self.requests.append(b"<connected>")
                try:
                    conn.sendall(b"HTTP/1.1 502 Bad Gateway\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
                except OSError:
                    pass

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()


# Chromium's own traffic, which is not the page's: the network-time query (clients2.google.com), the
# account list (accounts.google.com) and the component updater (update.googleapis.com). The last two are sent
# to a closed loopback port, which bypasses the proxy, so that whatever reaches the listener came from the page.
_QUIET_BROWSER = ("--disable-features=NetworkTimeServiceQuerying,OptimizationHints,Translate,MediaRouter,"
                  "AutofillServerCommunication,CertificateTransparencyComponentUpdater",
                  "--gaia-url=http://127.0.0.1:9", "--component-updater=url-source=http://127.0.0.1:9")


def _screenshot(page: Path, png: Path, tmp_path: Path, port: int, height: int = 2400) -> None:
    profile = tmp_path / f"profile-{png.stem}"
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-default-apps",
               "--disable-extensions", "--disable-domain-reliability", "--no-pings", "--metrics-recording-only",
               *_QUIET_BROWSER, f"--user-data-dir={profile}", f"--proxy-server=http://127.0.0.1:{port}",
               "--virtual-time-budget=5000", f"--screenshot={png}", f"--window-size=1400,{height}",
               page.resolve().as_uri()]
    result = subprocess.run(command, capture_output=True, text=True, timeout=180)
    assert png.is_file(), f"chromium wrote no screenshot (exit {result.returncode}): {result.stderr[-2000:]}"


def _rgb(png: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(png) as image:
        return np.asarray(image.convert("RGB"))


def _packed(rgb: np.ndarray) -> np.ndarray:
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).is_file() or shutil.which(CHROMIUM) is None:
        pytest.skip(f"headless browser test needs {CHROMIUM} (apt-get install -y chromium)")
    return CHROMIUM


def test_report_renders_offline_in_chromium(browser, plot, tmp_path):
    page = _full_report(plot, tmp_path / "report.html")
    control = tmp_path / "control.html"  # proves the listener sees a page that does fetch something
    control.write_text('<!DOCTYPE html><html><body><img src="http://forestseg.invalid/x.png"></body></html>')
    listener = _Listener()
    try:
        _screenshot(page, tmp_path / "report.png", tmp_path, listener.port, height=6000)
        seen_by_report = list(listener.requests)
        _screenshot(control, tmp_path / "control.png", tmp_path, listener.port)
    finally:
        listener.close()
    assert seen_by_report == [], seen_by_report
    assert any(b"forestseg.invalid" in r for r in listener.requests), listener.requests

    rgb = _rgb(tmp_path / "report.png").astype(np.int32)
    # the 3D canvas: the largest block of the viewer's background colour, with drawn points in it
    bg = (rgb == (22, 27, 36)).all(axis=2)
    rows, cols = np.nonzero(bg)
    assert len(rows) > 50_000, "no 3D viewer canvas on the screenshot"
    r0, r1 = np.percentile(rows, [1, 99]).astype(int)
    c0, c1 = np.percentile(cols, [1, 99]).astype(int)
    assert r1 - r0 > 400 and c1 - c0 > 800, (r0, r1, c0, c1)
    box = rgb[r0:r1, c0:c1]
    drawn = ~(box == (22, 27, 36)).all(axis=2)
    assert drawn.mean() > 0.03, "the viewer drew (almost) no points"
    colours = np.unique(_packed(box[drawn]))
    assert len(colours) > 100, len(colours)
    # the figures: many saturated colours outside the canvas (crowns, colour maps, markers)
    outside = rgb.copy()
    outside[r0:r1, c0:c1] = 255
    saturated = (outside.max(axis=2) - outside.min(axis=2)) > 60
    assert len(np.unique(_packed(outside[saturated]))) > 300
    # the page is laid out (not a blank or error page): ink in most horizontal bands of the viewport
    packed = _packed(rgb)
    page_bg = np.bincount(packed.ravel()).argmax()
    ink = packed != page_bg
    bands = ink.reshape(60, 100, -1).mean(axis=(1, 2)) > 0.01
    assert bands.sum() >= 40, bands


_HARNESS_HEAD = """<script>window.addEventListener("error", function (e) {
  document.documentElement.setAttribute("data-errors", (document.documentElement.getAttribute("data-errors") || "")
    + e.message + ";"); });</script>"""
_HARNESS_TAIL = """<script>document.addEventListener("DOMContentLoaded", function () {
  var root = document.querySelector(".fsv"), c = root.querySelector("canvas");
  var sel = root.querySelector("select.fsv-field");
  var seen = [];
  for (var k = 0; k < sel.options.length; k++) {
    sel.value = sel.options[k].value; sel.dispatchEvent(new Event("change"));
    seen.push(root.querySelector(".fsv-legend").textContent.slice(0, 40));
  }
  var p = {clientX: 300, clientY: 300, bubbles: true, pointerId: 7, button: 0, buttons: 1};
  c.dispatchEvent(new PointerEvent("pointerdown", p));
  p.clientX = 380; p.clientY = 340; c.dispatchEvent(new PointerEvent("pointermove", p));
  c.dispatchEvent(new PointerEvent("pointerup", p));
  c.dispatchEvent(new WheelEvent("wheel", {deltaY: -240, bubbles: true, cancelable: true}));
  root.querySelectorAll("button[data-view]").forEach(function (b) { b.click(); });
  c.dispatchEvent(new MouseEvent("dblclick", {bubbles: true}));
  setTimeout(function () {
    var d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data, drawn = 0;
    for (var i = 0; i < d.length; i += 4) if (d[i] !== 22 || d[i + 1] !== 27 || d[i + 2] !== 36) drawn++;
    var out = document.createElement("pre"); out.id = "harness";
    out.textContent = JSON.stringify({drawn: drawn, pixels: d.length / 4, legends: seen,
                                      info: root.querySelector(".fsv-info").textContent});
    document.body.appendChild(out);
  }, 400);
});</script>"""


def test_viewer_interaction_in_chromium(browser, plot, tmp_path):
    cloud = plot["cloud"]
    fields = {"treeID": cloud["treeID"], "HeightAboveGround": plot["hag"], "intensity": cloud["intensity"]}
    page = report.viewer_html(cloud.xyz, fields, "interaction", max_points=20_000)
    page = page.replace("<body>", "<body>" + _HARNESS_HEAD, 1).replace("</body>", _HARNESS_TAIL + "</body>", 1)
    path = tmp_path / "viewer.html"
    path.write_text(page)
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-extensions",
               *_QUIET_BROWSER, f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000",
               "--window-size=1000,700", "--dump-dom", path.as_uri()]
    dom = subprocess.run(command, capture_output=True, text=True, timeout=180).stdout
    errors = re.search(r'<html[^>]*data-errors="([^"]*)"', dom)
    assert errors is None, errors.group(1)
    match = re.search(r'<pre id="harness">(.*?)</pre>', dom, re.S)
    assert match, dom[-2000:]
    result = json.loads(html_unescape(match.group(1)))
    assert result["drawn"] > 0.02 * result["pixels"], result
    assert result["info"] == f"20,000 of {len(cloud):,} points"
    legends = result["legends"]  # one per field: categorical (value count) or a colour ramp with its range
    assert len(legends) == 3 and legends[0].startswith("treeID (26 values)"), legends
    assert legends[1].startswith("HeightAboveGround") and legends[2].startswith("intensity"), legends


# A DOM just big enough for the viewer script, so that node runs it without a browser.
_NODE_DOM = r"""
function El(tag) { this.tag = tag; this.children = []; this.style = {}; this.textContent = ""; this.value = "0";
  this.listeners = {}; this.clientWidth = 64; this.clientHeight = 48; }
El.prototype.appendChild = function (c) { this.children.push(c); return c; };
El.prototype.addEventListener = function (k, f) { this.listeners[k] = f; };
El.prototype.getContext = function () { return { createImageData: function (w, h) {
  return { data: new Uint8ClampedArray(w * h * 4) }; }, putImageData: function () {} }; };
Object.defineProperty(El.prototype, "textContent", { get: function () { return this._t || ""; },
  set: function (v) { this._t = v; if (v === "") this.children = []; } });
var payload = require("fs").readFileSync(process.argv[2], "utf8");
var parts = { "script.fsv-data": Object.assign(new El("script"), { textContent: payload }),
  "canvas": new El("canvas"), "select.fsv-field": new El("select"), "select.fsv-size": new El("select"),
  ".fsv-legend": new El("div"), ".fsv-info": new El("span") };
parts["select.fsv-size"].value = "2";
var root = { querySelector: function (s) { return parts[s]; }, querySelectorAll: function () { return []; } };
global.window = { devicePixelRatio: 1, addEventListener: function () {}, requestAnimationFrame: function () {} };
global.document = { readyState: "complete", createElement: function (t) { return new El(t); },
  createTextNode: function (t) { return { textContent: t }; }, querySelectorAll: function () { return [root]; } };
global.atob = function (b) { return Buffer.from(b, "base64").toString("binary"); };
"""


def _viewer_js() -> str:
    from importlib.resources import files

    return files("forestseg.report").joinpath("viewer.js").read_text(encoding="utf-8")


def test_viewer_colours_come_from_the_python_palette(tmp_path):
    # the one palette: the legend swatches the script draws are the colours Python's palette gives
    node = shutil.which("node")
    if node is None:
        pytest.skip("needs node to run the viewer script")
    rng = np.random.default_rng(2)
    ids = rng.integers(0, 7, 500)
    payload = report.viewer_payload(rng.normal(size=(500, 3)), {"treeID": ids}, 1000, 0, "treeID")
    (tmp_path / "payload.json").write_text(json.dumps(payload))
    script = tmp_path / "run.js"
    script.write_text(_NODE_DOM + _viewer_js() +
                      'console.log(JSON.stringify(parts[".fsv-legend"].children.slice(1).map(function (s) {'
                      ' return [s.children[1].textContent, s.children[0].style.background]; })));')
    out = subprocess.run([node, str(script), str(tmp_path / "payload.json")], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    swatches = json.loads(out.stdout)
    assert [int(v) for v, _ in swatches] == sorted(np.unique(ids).tolist())
    expect = np.rint(report.category_rgb(np.unique(ids)) * 255).astype(int)
    assert [c for _, c in swatches] == [f"rgb({r},{g},{b})" for r, g, b in expect]
    assert expect[0].tolist() == [158, 163, 173]  # id 0 (no tree) is grey


# ------------------------------------------------------------------------------- real runs in a real browser
_SECTIONS_HARNESS = """<script>window.addEventListener("load", function () {
  var out = document.createElement("pre"); out.id = "harness";
  out.textContent = JSON.stringify(Array.prototype.map.call(document.querySelectorAll("main > section"),
    function (s) { var r = s.getBoundingClientRect();
      return {id: s.id, top: r.top + window.scrollY, height: r.height,
              images: s.querySelectorAll("img").length, title: s.querySelector("h2").textContent}; }));
  document.body.appendChild(out);
});</script>"""


@pytest.mark.parametrize("parts", [("spanner_4platforms", "ALS_Clip.laz"), ("lidR", "MixedConifer.laz"),
                                   ("TreeLS", "pine_plot.laz")], ids=["spanner-ALS", "MixedConifer", "TreeLS-TLS"])
def test_real_run_reports_lead_with_the_stand_in_chromium(browser, parts, tmp_path):
    import csv

    from forestseg.products.config import load_config
    from forestseg.products.run import run

    source = shared_data(*parts)
    config, given = load_config(None, ["trees.method=chm"])
    run([source], tmp_path / "out", config, given, quiet=True)
    stand = next(csv.DictReader((tmp_path / "out" / "stand.csv").open()))
    assert float(stand["area_ha"]) > 0 and int(stand["trees"]) > 0 and float(stand["top_height_m"]) > 2
    page = (tmp_path / "out" / "report.html").read_text()
    probe = tmp_path / "probe.html"
    probe.write_text(page.replace("</body>", _SECTIONS_HARNESS + "</body>", 1))
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-extensions",
               *_QUIET_BROWSER, f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000",
               "--window-size=1400,1000", "--dump-dom", probe.as_uri()]
    dom = subprocess.run(command, capture_output=True, text=True, timeout=180).stdout
    match = re.search(r'<pre id="harness">(.*?)</pre>', dom, re.S)
    assert match, dom[-2000:]
    sections = json.loads(html_unescape(match.group(1)))
    ids = [s["id"] for s in sections]
    # as laid out in the browser: the stand card first and in the first screen, the run's settings last
    assert ids[0] == "stand" and sections[0]["top"] < 200 and sections[0]["height"] > 80, sections[:2]
    assert ids[-1] == "run" and {"maps", "trees", "layers", "viewer"} <= set(ids), ids
    assert "training" not in ids and "evaluation" not in ids  # a default run has neither
    assert [s["top"] for s in sections] == sorted(s["top"] for s in sections)
    maps = next(s for s in sections if s["id"] == "maps")
    assert maps["images"] == 3  # crowns, DTM hillshade, side profile
    # what a user sees: the stand card's tiles in the top of the screenshot
    listener = _Listener()
    try:
        _screenshot(tmp_path / "out" / "report.html", tmp_path / "report.png", tmp_path, listener.port)
    finally:
        listener.close()
    assert listener.requests == []
    top = _rgb(tmp_path / "report.png")[:400]
    assert (top == (244, 248, 245)).all(axis=2).sum() > 20_000  # the stat tiles' background


def test_maps_keep_a_long_strip_readable(tmp_path):
    from forestseg.report.html import map_layout, map_size

    # a north-south strip of 200 x 1060 m (the four bcts files): a tall narrow map, maps side by side
    width, height = map_size(200, 1060, 12.0, bar=0.0)
    assert height == 12.0 and abs(width - 12.0 * 200 / 1060) < 0.1
    assert map_layout((np.zeros((1060, 200)), 0, 0, 1)) == "side"
    # an east-west strip: a wide map, the maps stacked
    width, height = map_size(1060, 200, 12.0, bar=0.0)
    assert width == 12.0 and height < 3.5
    assert map_layout((np.zeros((200, 1060)), 0, 0, 1)) == "stacked"
    rng = np.random.default_rng(1)
    chm = rng.uniform(0, 30, (100, 530))
    cells = np.repeat(np.repeat(np.arange(1, 2651).reshape(50, 53), 2, axis=0), 10, axis=1)  # 2650 crowns
    trees = {"treeID": np.arange(1, 2651), "x": rng.uniform(0, 1060, 2650), "y": rng.uniform(0, 200, 2650),
             "height": rng.uniform(5, 30, 2650)}
    page = report.write_report(tmp_path / "strip.html", chm=(chm, 0.0, 200.0, 2.0), dtm=(chm, 0.0, 200.0, 2.0),
                               crown_cells=cells, trees=trees).read_text()
    maps = page[page.index('<section id="maps">'):page.index('<section id="trees">')]
    assert '<div class="stack">' in maps and maps.count("data:image/png;base64,") == 2
