"""The retiling pass: each point decompressed once, tile regions identical to a scan of the files."""
from types import SimpleNamespace

import numpy as np
import pytest

from forestseg import io
from forestseg.cli.main import main
from forestseg.engine.retile import file_parts, index_file
from forestseg.engine.tilegrid import TileGrid
from forestseg.testing.synth import make_plot
from forestseg.stages import FeaturesStage
from forestseg.engine.tiling import read_region, read_tile, run_tiled, scan_inputs


@pytest.fixture(scope="module")
def two_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("retile")
    cloud, _ = make_plot(seed=3, size=24.0, density=30, n_trees=6)
    left = cloud.xyz[:, 0] < np.median(cloud.xyz[:, 0])
    return [io.write(cloud.subset(left), root / "a.laz"), io.write(cloud.subset(~left), root / "b.laz")]


@pytest.mark.parametrize("tile_size, buffer, origin", [(5.0, 1.0, (0.0, 0.0)), (4.0, 9.0, (-7.0, 3.0)),
                                                       (10.0, 0.0, (2.0, -13.0))])
def test_tiles_holding_equals_the_region_test_of_every_tile(tile_size, buffer, origin):
    grid = TileGrid(tile_size, *origin)
    rng = np.random.default_rng(1)
    borders = np.arange(-20, 21) * tile_size
    x = np.r_[rng.uniform(-30, 30, 2000), borders + origin[0], borders + origin[0] + buffer]
    y = np.r_[rng.uniform(-30, 30, 2000), borders + origin[1] - buffer, np.zeros(41)]
    got = set(zip(*(a.tolist() for a in grid.holding(x, y, buffer))))
    expected = set()
    span = range(int(np.floor((min(x.min(), y.min()) - buffer - max(origin)) / tile_size)) - 1,
                 int(np.floor((max(x.max(), y.max()) + buffer - min(origin)) / tile_size)) + 2)
    for ix in span:  # every tile around the points, by the region a scan would use
        for iy in span:
            r = grid.region((ix, iy), buffer)
            hit = np.flatnonzero((x >= r[0]) & (x <= r[2]) & (y >= r[1]) & (y <= r[3]))
            expected |= {(int(p), ix, iy) for p in hit}
    assert got == expected


def test_tile_regions_from_the_pieces_equal_a_scan_of_the_files(two_files, tmp_path):
    files = scan_inputs(two_files)
    tile_size, buffer, fields = 7.0, 2.5, ("classification", "treeID", "missing_field")
    grid = TileGrid.over(files, tile_size)
    keys = grid.keys(files)
    digest = "d"
    n_parts = 3  # each file retiled by three tasks, over ranges of its points
    for i, item in enumerate(files):  # chunks far smaller than a file: pieces are appended chunk by chunk
        ranges = file_parts(item.n_points, -(-item.n_points // n_parts))
        assert len(ranges) == n_parts and ranges[0][0] == 0 and ranges[-1][1] == item.n_points
        decompressed = 0
        for part, (start, stop) in enumerate(ranges):
            info = index_file({"input": item, "file_index": i, "part": part, "start": start, "stop": stop,
                               "grid": grid, "buffer": buffer, "fields": fields, "keys": keys,
                               "pieces_dir": str(tmp_path), "digest": digest, "chunk_size": 997})
            decompressed += info["decompressed"]
        assert decompressed == item.n_points
    for key in keys:
        region = grid.region(key, buffer)
        job = {"key": key, "grid": grid, "buffer": buffer, "stage": SimpleNamespace(fields=fields),
               "sources": [0, 1], "parts": {0: n_parts, 1: n_parts}, "pieces_dir": str(tmp_path), "inputs": files}
        cloud, file_index, point_index, _ = read_tile(job)
        ref, ref_file, ref_point = read_region(files, region, fields)
        assert np.array_equal(cloud.xyz, ref.xyz) and cloud.xyz.shape == ref.xyz.shape, key
        assert np.array_equal(file_index, ref_file) and np.array_equal(point_index, ref_point), key
        assert sorted(cloud.attrs) == sorted(ref.attrs) == ["classification", "treeID"] or len(ref) == 0
        for name in ref.attrs:
            assert cloud.attrs[name].dtype == ref.attrs[name].dtype and np.array_equal(cloud.attrs[name],
                                                                                       ref.attrs[name])


@pytest.mark.parametrize("tile_size", [3.0, 12.0])
def test_each_point_is_decompressed_once_whatever_the_tile_size(two_files, tmp_path, tile_size):
    outputs = [tmp_path / p.name for p in two_files]
    summary = run_tiled(FeaturesStage(0.8), two_files, outputs, tile_size=tile_size, workers=1, quiet=True)
    assert summary["decompressed"] == summary["points"] and summary["read_amplification"] == 1.0
    assert summary["region_points"] > summary["points"]  # the buffers: read from the pieces, not decompressed


def test_work_folder_of_other_settings_is_refused_and_the_same_settings_resume(two_files, tmp_path, capsys):
    out = tmp_path / "o"
    args = ["features", *map(str, two_files), "-o", str(out), "--tile-size", "6", "--workers", "1", "-q",
            "--keep-work"]
    assert main([*args, "--radius", "0.8"]) == 0
    (work,) = out.glob(".forestseg-features-*")
    tiles = {p.name: p.stat().st_mtime_ns for p in (work / "tiles").glob("*.npz")}
    for p in out.glob("*.laz"):
        p.unlink()
    capsys.readouterr()
    assert main([*args, "--radius", "0.9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "other settings (buffer, stage)" in err[0] and str(work) in err[0]
    assert not list(out.glob("*.laz"))
    assert main([*args, "--radius", "0.8"]) == 0  # resumes: no tile recomputed
    assert {p.name: p.stat().st_mtime_ns for p in (work / "tiles").glob("*.npz")} == tiles


def test_truncated_input_is_one_line_naming_it(two_files, tmp_path, capsys):
    broken = tmp_path / "broken.laz"
    data = two_files[1].read_bytes()
    broken.write_bytes(data[: len(data) * 2 // 3])
    assert main(["features", str(two_files[0]), str(broken), "-o", str(tmp_path / "o"), "--radius", "0.8",
                 "--tile-size", "6", "--workers", "1", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(broken) in err[0]
    assert not list((tmp_path / "o").glob("*.laz"))

