"""`forestseg run` over tiles against the in-memory run on the same two files (four tiles)."""
import tomllib

import laspy
import numpy as np
import pytest
import rasterio

from forestseg import PointCloud
from forestseg import io
from forestseg.grid import raster
from forestseg.products.config import load_config
from forestseg.cli.main import main
from forestseg.evaluation.matching import match_instances
from forestseg.products.run import run
from forestseg.testing.synth import make_plot

TILE = 20.0  # the plot spans x 23..57, y 3..37: four tiles from its corner


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("run_tiles")
    cloud, _ = make_plot(seed=2, size=30.0, density=30, kind="natural", platform="als",
                         origin=(25.0, 5.0, 100.0))
    cloud = PointCloud(cloud.xyz, {k: v for k, v in cloud.attrs.items() if k != "treeID"})
    west = cloud.xyz[:, 0] < 40.0
    paths = [io.write(cloud.subset(west), root / "west.laz"), io.write(cloud.subset(~west), root / "east.laz")]
    config, given = load_config(None, ["trees.method=chm"])
    memory = run(paths, root / "memory", config, given, quiet=True)
    # the command line, so that its tiling options are what is tested
    assert main(["run", *map(str, paths), "-o", str(root / "tiles"), "--set", "trees.method=chm",
                 "--tile-size", str(TILE), "--workers", "1", "-q"]) == 0
    tiles = tomllib.loads((root / "tiles" / "config.toml").read_text())
    return root, paths, memory, tiles


def _cat(clouds, name):
    return np.concatenate([np.asarray(c[name]) for c in clouds])


def _grid(path):
    with rasterio.open(path) as src:
        band = src.read(1)
        return np.where(band == src.nodata, np.nan, band), src.transform


def test_tiled_run_keeps_every_input_point_and_field(two_runs):
    root, paths, _, tiles = two_runs
    assert tiles["tiling"]["tiles"] == 4
    for path in paths:
        source, out = laspy.read(path), laspy.read(root / "tiles" / "clouds" / path.name)
        for name in source.point_format.dimension_names:  # vendor classes included, bit for bit
            assert np.array_equal(source[name], out[name]), name
        for name in ("HeightAboveGround", "forestseg_class", "layer", "density_class", "treeID", "planarity"):
            assert name in out.point_format.dimension_names, name


def test_tiled_run_equals_the_in_memory_run_where_the_maths_allows(two_runs):
    root, paths, memory, tiles = two_runs
    # the density is counted over all points, as in memory
    assert {k: v for k, v in tiles["derived"].items() if k != "inputs"} == memory["derived"]
    mem = laspy.read(root / "memory" / "cloud.laz")
    outs = [laspy.read(root / "tiles" / "clouds" / p.name) for p in paths]
    xyz = np.vstack([o.xyz for o in outs])
    assert np.allclose(xyz, mem.xyz, rtol=0, atol=1e-9)  # the same points (offsets differ: float rounding)
    cls, hag = _cat(outs, "forestseg_class"), _cat(outs, "HeightAboveGround")
    assert np.count_nonzero(cls == 2) == memory["counts"]["ground"]  # the files' ground class
    noise = np.count_nonzero(np.isin(cls, (7, 18)))
    assert abs(noise - memory["counts"]["noise"]) <= 2  # outlier thresholds are per region
    assert np.mean(cls != np.asarray(mem.forestseg_class)) < 1e-3
    # heights: a TIN over the ground of the tile and its buffer, the TIN over all ground in memory
    assert np.abs(hag - np.asarray(mem.HeightAboveGround)).max() < 1e-4
    for name in ("roughness", "planarity", "linearity", "pca1"):  # float32 written both ways (features.dtype)
        assert np.allclose(_cat(outs, name), np.asarray(mem[name]), rtol=2.0 ** -12, atol=1e-6, equal_nan=True), name
    # trees: anchored by apex, whole, ids dense over both files, the same trees as in memory
    tree = _cat(outs, "treeID")
    ids = np.unique(tree[tree > 0])
    assert ids[0] == 1 and ids[-1] == len(ids)
    scores = match_instances(tree, np.asarray(mem.treeID))
    assert scores["precision"] >= 0.95 and scores["recall"] >= 0.95, scores
    assert len((root / "tiles" / "trees.csv").read_text().splitlines()) == 1 + len(ids)
    # rasters: one grid; the DTM from the same ground; the stitched CHM is the CHM of the whole tiled cloud
    chm, transform = _grid(root / "tiles" / "chm.tif")
    chm_memory, transform_memory = _grid(root / "memory" / "chm.tif")
    assert transform == transform_memory and chm.shape == chm_memory.shape
    signal = ~np.isin(cls, (7, 18))
    whole = raster.chm_grid(xyz[signal], hag[signal], 0.5, extent=raster.grid_extent(xyz[:, :2], 0.5))[0]
    assert np.array_equal(np.maximum(whole, 0), chm, equal_nan=True)
    dtm, _ = _grid(root / "tiles" / "dtm.tif")
    dtm_memory, _ = _grid(root / "memory" / "dtm.tif")
    assert np.array_equal(np.isnan(dtm), np.isnan(dtm_memory))
    assert np.mean(np.abs(dtm - dtm_memory) > 1e-3) < 1e-3  # the TIN of a tile and 10 m around it (measured: 0)
    # layer tables: the same accumulators over the same per-point values (one noise point, judged per
    # region, moves one point of one vertical slice)
    for name in ("layers.csv", "height_slices.csv", "vertical_slices.csv"):
        got, expected = [np.genfromtxt(root / d / name, delimiter=",", names=True, dtype=None, encoding="utf-8")
                         for d in ("tiles", "memory")]
        assert len(got) == len(expected), name
        assert np.abs(got["n_points"] - expected["n_points"]).max() <= (1 if name == "vertical_slices.csv" else 0)
        assert np.allclose(got["planarity"], expected["planarity"], rtol=0, atol=1e-3, equal_nan=True), name


def test_tiled_run_writes_its_settings_report_and_gis_outputs(two_runs):
    root, _, _, settings = two_runs
    out = root / "tiles"
    for name in ("trees.gpkg", "report.html", "chm.tif", "dtm.tif", "layers.csv", "summary.md", "config.toml"):
        assert (out / name).is_file(), name
    assert settings["tiling"]["tile_size"] == TILE and settings["tiling"]["tiles"] == 4
    assert settings["trees"]["method"] == "chm"
    assert not list(root.glob(".tiles.forestseg-work"))  # the work folder is gone after success
    config, _ = load_config(out / "config.toml")  # a tiled run's settings reproduce it
    assert config["layers"]["min_points"] == settings["layers"]["min_points"]


def test_tiled_run_refuses_what_it_cannot_do_before_reading(two_runs, tmp_path, capsys):
    _, paths, _, _ = two_runs
    for extra in (["--set", "outliers.action=drop"], ["--set", "layers.height_ref=lowest"],
                  ["--reference", str(paths[0])]):
        assert main(["run", *map(str, paths), "-o", str(tmp_path / "out"), "--tile-size", "40", *extra, "-q"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("forestseg run: error: run over tiles:") and err.count("\n") == 1, err
    assert main(["run", *map(str, paths), "-o", str(tmp_path / "out"), "--workers", "0", "-q"]) == 2
    assert "workers must be" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_stand_table_over_tiles_equals_the_in_memory_one(two_runs):
    import csv

    root = two_runs[0]
    memory, tiles = (next(csv.DictReader((root / d / "stand.csv").open())) for d in ("memory", "tiles"))
    assert float(memory["area_ha"]) == float(tiles["area_ha"]) > 0.08  # the 30 x 30 m plot
    assert abs(int(memory["trees"]) - int(tiles["trees"])) <= 2
    assert abs(float(memory["canopy_cover_percent"]) - float(tiles["canopy_cover_percent"])) < 1.0
    assert abs(float(memory["top_height_m"]) - float(tiles["top_height_m"])) < 0.5


def _gpkg_rows(path):
    import sqlite3

    con = sqlite3.connect(str(path))
    try:
        layers = [r[0] for r in con.execute("SELECT table_name FROM gpkg_contents ORDER BY table_name")]
        return {name: (con.execute(f'SELECT * FROM "{name}" ORDER BY fid').fetchall(),
                       con.execute("SELECT min_x, min_y, max_x, max_y FROM gpkg_contents WHERE table_name = ?",
                                   (name,)).fetchone()) for name in layers}
    finally:
        con.close()


def test_trees_written_tile_by_tile_equal_the_whole_table_written_at_once(tmp_path):
    """The submitter spools each tile's trees and streams trees.csv and trees.gpkg from the spool; the files hold
    what the table of every tile, made dense and written at once, gives (the in-memory run's writer)."""
    from forestseg.products.run import rounded_table, write_trees
    from forestseg.products.tiled import SUMMARY_COLUMNS, TreeSpool
    from forestseg.trees import TABLE_FIELDS

    rng = np.random.default_rng(5)
    spool, rows_all, crowns_all, offset = TreeSpool(tmp_path), [], {}, 0
    for n in (3, 0, 5, 2, 4):  # a tile without trees is not spooled
        rows = {name: rng.uniform(0.0, 30.0, n) for name in TABLE_FIELDS}
        rows["treeID"], rows["n_points"] = np.arange(1, n + 1) + offset, rng.integers(5, 50, n)
        rows["dbh"][::2] = np.nan
        crowns = {int(i): rng.uniform(0.0, 10.0, (int(rng.integers(3, 7)), 2)) for i in rows["treeID"]}
        if n:
            spool.add(rows, crowns)
        rows_all.append(rows)
        crowns_all.update(crowns)
        offset += n
    raw = np.concatenate([r["treeID"] for r in rows_all])
    dense = np.sort(rng.choice(raw, size=10, replace=False))  # four trees kept no point
    (tmp_path / "streamed").mkdir()
    (tmp_path / "whole").mkdir()
    summary = spool.write(tmp_path / "streamed", dense, None)

    table = {k: np.concatenate([r[k] for r in rows_all]) for k in TABLE_FIELDS}
    kept = np.isin(table["treeID"], dense)
    table = {k: v[kept] for k, v in table.items()}
    table["treeID"] = (np.searchsorted(dense, table["treeID"]) + 1).astype(np.int32)
    crowns = {int(np.searchsorted(dense, k)) + 1: ring for k, ring in sorted(crowns_all.items()) if k in dense}
    write_trees(tmp_path / "whole", rounded_table(table), crowns, None)

    assert (tmp_path / "streamed" / "trees.csv").read_text() == (tmp_path / "whole" / "trees.csv").read_text()
    assert _gpkg_rows(tmp_path / "streamed" / "trees.gpkg") == _gpkg_rows(tmp_path / "whole" / "trees.gpkg")
    assert list(summary) == list(SUMMARY_COLUMNS)
    assert summary["treeID"].tolist() == list(range(1, 11))
    np.testing.assert_array_equal(summary["height"], rounded_table(table)["height"])
    assert len(list(tmp_path.glob("*.npz"))) == 4


def test_no_tree_in_any_tile_writes_empty_tree_files(tmp_path):
    from forestseg.products.tiled import TreeSpool

    summary = TreeSpool(tmp_path).write(tmp_path, [], None)
    assert len(summary["treeID"]) == 0
    assert (tmp_path / "trees.csv").read_text().splitlines()[0].startswith("treeID,stem_x,stem_y")
    assert _gpkg_rows(tmp_path / "trees.gpkg")["trees"] == ([], (None, None, None, None))


def test_a_tiled_run_gets_the_cloth_of_its_tiles_as_the_in_memory_run_gets_its_inputs(tmp_path):
    # a sparse unclassified stand wider than CSF's cloth of 1 m covers quickly: both runs make it coarser
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 400, (8000, 2))
    z = np.where(rng.random(8000) < 0.5, 0.0, rng.uniform(2, 20, 8000))
    stand = io.write(PointCloud(np.column_stack([xy, z]), {}), tmp_path / "stand.laz")

    def cloth(*tiles):
        out = tmp_path / f"out{len(tiles)}"
        assert main(["run", str(stand), "-o", str(out), "-q", *tiles]) == 0
        settings = tomllib.loads((out / "config.toml").read_text())
        assert settings["derived"]["ground.cloth_resolution"] == settings["ground"]["cloth_resolution"]
        return settings["ground"]["cloth_resolution"], settings.get("tiling")

    whole, _ = cloth()
    tiled, tiling = cloth("--tile-size", "200")
    side = min(400.0, 200.0 + 2 * tiling["buffer"])
    # the coarsest cloth of 0.5 m steps that keeps the region CSF sees within 40,000 nodes, no coarser
    assert (side / tiled) ** 2 <= 40_000 < (side / (tiled - 0.5)) ** 2
    assert (400.0 / whole) ** 2 <= 40_000 < (400.0 / (whole - 0.5)) ** 2 and tiled < whole
