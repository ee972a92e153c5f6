import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

from forestseg import compute_features
from forestseg import io
from forestseg.cli.main import main
from forestseg.core.errors import InputError
from forestseg.testing.synth import make_plot
from forestseg.core.params import Param
from forestseg.stages import FeaturesStage
from forestseg.engine.tilegrid import TileGrid
from forestseg.engine.tiling import TileError, expand_inputs, run_tiled, scan_inputs

RADIUS = 0.6


@pytest.fixture(scope="module")
def four_files(tmp_path_factory):
    """A synthetic 40 m plot cut into four adjacent files along x."""
    root = tmp_path_factory.mktemp("inputs")
    cloud, _ = make_plot(seed=5, size=40.0, density=40, n_trees=16)
    x = cloud.xyz[:, 0]
    edges = np.quantile(x, [0, 0.25, 0.5, 0.75, 1.0])
    part = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 3)
    paths = []
    for i in range(4):
        paths.append(io.write(cloud.subset(part == i), root / f"part_{i}.laz"))
    return paths


def _merged_features(paths):
    xyz = np.vstack([io.read(p).xyz for p in paths])
    return compute_features(xyz, RADIUS)


def _assert_equal_to_untiled(paths, outputs):
    reference = _merged_features(paths)
    outs = [laspy.read(o) for o in outputs]
    for path, out in zip(paths, outs):  # exactly that file's points, in order, every dimension kept
        original = laspy.read(path)
        assert np.array_equal(out.X, original.X) and np.array_equal(out.treeID, original.treeID)
    for name, expected in reference.items():
        got = np.concatenate([np.asarray(o[name]) for o in outs])
        assert np.array_equal(np.isnan(got), np.isnan(expected)), name
        # written as float32 to 13 significant bits (features.dtype): the untiled float64 values to that rounding
        assert got.dtype == (np.int32 if name == "number_of_neighbors" else np.float32), name
        assert np.allclose(got, expected, rtol=2.0 ** -13, atol=1e-9, equal_nan=True), name


def test_the_grid_starts_at_the_inputs_corner_and_its_tiles_own_every_point_once(four_files):
    inputs = scan_inputs(four_files)
    grid = TileGrid.over(inputs, 7.0)
    assert (grid.x0, grid.y0) == (np.floor(min(i.bounds[0] for i in inputs)) - 1,
                                  np.floor(min(i.bounds[1] for i in inputs)) - 1)
    keys = grid.keys(inputs)
    assert min(k[0] for k in keys) == 0 and min(k[1] for k in keys) == 0
    assert grid.count(inputs) >= len(keys) and TileGrid.over(inputs, 7.0).keys(inputs) == keys  # stable
    xyz = np.vstack([io.read(p).xyz for p in four_files])
    owners = np.zeros(len(xyz), np.int64)
    for key in keys:
        x0, y0, x1, y1 = grid.core(key)
        owners += (xyz[:, 0] >= x0) & (xyz[:, 0] < x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] < y1)
    assert np.all(owners == 1)


def test_a_point_a_rounding_below_the_header_minimum_still_gets_a_tile(tmp_path):
    rng = np.random.default_rng(4)
    xyz = rng.uniform([23.0, 3.0, 0.0], [40.0, 20.0, 10.0], (3000, 3))
    xyz[0, :2] = [22.9995, 2.9995]  # the header below says 23.0, 3.0: a writer rounding its bounds
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.0001] * 3, [0.0, 0.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    path = tmp_path / "rounded.las"
    las.write(str(path))
    with open(path, "r+b") as handle:  # LAS 1.2 header: min x at byte 187, min y at 203
        for offset, value in ((187, 23.0), (203, 3.0)):
            handle.seek(offset)
            handle.write(np.float64(value).tobytes())
    assert scan_inputs([path])[0].bounds[:2] == (23.0, 3.0)
    summary = run_tiled(FeaturesStage(RADIUS), [path], [tmp_path / "out.las"], tile_size=5.0, workers=1, quiet=True)
    assert summary["tiles"] == len(TileGrid.over(scan_inputs([path]), 5.0).keys(scan_inputs([path])))
    assert len(io.read(tmp_path / "out.las")) == len(xyz)


@pytest.mark.parametrize("size, east, north, columns, rows", [
    (10.0, 1020.0, 2045.0, 2, 5),  # the grid spans 22 x 47 m: a last column of 2 m joins the one before
    (10.0, 1024.0, 2040.0, 3, 4),  # 26 x 42 m: a 6 m column stays, a 2 m row joins
    (20.0, 1008.0, 2008.0, 1, 1),  # 10 x 10 m: one tile, smaller than the size
])
def test_a_thin_last_column_or_row_joins_the_tile_before_it(size, east, north, columns, rows):
    from forestseg.engine.tiling import InputFile

    item = InputFile("a.las", 1, (1000.0, 2000.0, east, north), "")
    grid = TileGrid.over([item], size)
    assert (grid.x0, grid.y0, grid.x1, grid.y1) == (999.0, 1999.0, east + 1, north + 1)
    assert (grid.nx, grid.ny) == (columns, rows)
    keys = grid.keys([item])
    assert keys == [(ix, iy) for ix in range(columns) for iy in range(rows)]
    cores = np.array([grid.core(k) for k in keys])
    for lo, hi, n, end in ((0, 2, columns, grid.x1), (1, 3, rows, grid.y1)):
        last = end - (grid.x0 if lo == 0 else grid.y0) - (n - 1) * size
        assert last < 1.25 * size
        assert sorted(set(cores[:, hi] - cores[:, lo])) == sorted({size, last} if n > 1 else {last})
    rng = np.random.default_rng(int(size))
    x, y = rng.uniform(1000.0, east, 4000), rng.uniform(2000.0, north, 4000)
    owners = [(x >= c[0]) & (x < c[2]) & (y >= c[1]) & (y < c[3]) for c in cores]
    assert np.all(np.sum(owners, axis=0) == 1)  # the cores partition the inputs
    point, tx, ty = grid.holding(x, y, 3.0)
    assert set(zip(tx.tolist(), ty.tolist())) <= set(keys)
    for key in keys:
        x0, y0, x1, y1 = grid.region(key, 3.0)
        expected = np.flatnonzero((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
        assert np.array_equal(np.sort(point[(tx == key[0]) & (ty == key[1])]), expected)


def test_tiled_features_equal_untiled_on_two_local_workers(four_files, tmp_path):
    outputs = [tmp_path / p.name for p in four_files]
    summary = run_tiled(FeaturesStage(RADIUS), four_files, outputs, tile_size=10.0, buffer=1.0, workers=2,
                        quiet=True)
    assert summary["tiles"] > 4
    _assert_equal_to_untiled(four_files, outputs)


def test_small_buffer_warns_and_is_raised_to_the_need(four_files, tmp_path):
    with pytest.warns(UserWarning, match="smaller than"):
        summary = run_tiled(FeaturesStage(RADIUS), four_files[:1], [tmp_path / "a.laz"], tile_size=15.0,
                            buffer=0.1, workers=1, quiet=True)
    assert summary["buffer"] == RADIUS


class FailWhileMarked(FeaturesStage):
    """Fails on the tiles that hold the marker's x while the marker file exists."""

    PARAMS = FeaturesStage.PARAMS + (Param("marker", str, "", "the file whose presence makes tiles fail"),
                                     Param("fail_x", float, 0.0, "the x of the failing tiles"))

    def run(self, cloud, owned, core):
        x = cloud.xyz[:, 0]
        if os.path.exists(self.marker) and x.min() <= self.fail_x <= x.max():
            raise RuntimeError("simulated failure")
        return super().run(cloud, owned, core)


def test_failed_tile_is_reported_by_key_and_the_rerun_resumes(four_files, tmp_path):
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker = tmp_path / "fail-now"
    marker.write_text("x")
    inputs = four_files[:2]
    fail_x = float(io.read(inputs[0]).xyz[:, 0].min()) + 1.0
    stage = FailWhileMarked(RADIUS, marker=str(marker), fail_x=fail_x)
    outputs = [tmp_path / p.name for p in inputs]
    with pytest.raises(TileError, match=r"tile -?\d+_-?\d+: RuntimeError: simulated failure"):
        run_tiled(stage, inputs, outputs, tile_size=10.0, workers=1, retries=0, quiet=True, work_dir=tmp_path / "w")
    assert not any(o.exists() for o in outputs)
    finished = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "w" / "tiles").glob("*.npz")}
    assert finished
    marker.unlink()
    run_tiled(stage, inputs, outputs, tile_size=10.0, workers=1, quiet=True, work_dir=tmp_path / "w")
    for name, mtime in finished.items():  # finished tiles were not redone
        assert (tmp_path / "w" / "tiles" / name).stat().st_mtime_ns == mtime
    _assert_equal_to_untiled(inputs, outputs)


class LogTiles(FeaturesStage):
    """Appends the core of every tile it runs to a log file."""

    PARAMS = FeaturesStage.PARAMS + (Param("log", str, "", "the file each tile's core is appended to"),)

    def run(self, cloud, owned, core):
        with open(self.log, "a") as handle:
            handle.write(f"{core[0]!r}_{core[1]!r}\n")
        return super().run(cloud, owned, core)


def test_a_tile_file_already_written_is_not_computed_again(four_files, tmp_path):
    """A tile whose worker died after writing its file (its result lost with the worker), or whose client died
    before recording it, is taken from its file when Dask runs the task again."""
    import json

    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    log = tmp_path / "tiles.log"
    stage, inputs = LogTiles(RADIUS, log=str(log)), four_files[:2]
    first = [tmp_path / "a" / p.name for p in inputs]
    run_tiled(stage, inputs, first, tile_size=10.0, workers=1, quiet=True, work_dir=tmp_path / "w")
    ran = log.read_text().split()
    assert len(ran) == len(set(ran)) > 1
    manifest = tmp_path / "w" / "manifest.json"
    state = json.loads(manifest.read_text())
    state["done"] = {}  # as if no result had reached the client
    manifest.write_text(json.dumps(state))
    second = [tmp_path / "b" / p.name for p in inputs]
    run_tiled(stage, inputs, second, tile_size=10.0, workers=1, quiet=True, work_dir=tmp_path / "w")
    assert log.read_text().split() == ran  # no tile ran again
    _assert_equal_to_untiled(inputs, second)


def test_bad_inputs(four_files, tmp_path):
    with pytest.raises(InputError, match="duplicates"):
        scan_inputs([four_files[0], Path(io.write(io.read(four_files[0]), tmp_path / "copy.laz"))])
    declared = []
    for name, part in (("one", four_files[1]), ("other", four_files[2])):
        cloud = io.read(part)
        cloud.header = laspy.LasHeader(point_format=6, version="1.4")
        cloud.header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(f'PROJCS["{name}"]'))
        declared.append(io.write(cloud, tmp_path / f"{name}_crs.laz"))
    scan_inputs([four_files[0], declared[0]])  # a file without CRS is taken to be in the other's
    with pytest.raises(InputError, match="other_crs.laz: its CRS differs"):
        scan_inputs([four_files[0], *declared])
    with pytest.raises(InputError, match="matches no file"):
        expand_inputs([str(tmp_path / "*.nothing")])


def test_unreachable_scheduler_is_one_line_exit_2(four_files, tmp_path, capsys):
    code = main(["features", *map(str, four_files[:2]), "-o", str(tmp_path / "out"), "--radius", "0.6",
                 "--scheduler", "tcp://127.0.0.1:9", "-q"])
    assert code == 2 and "does not answer" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").glob("*.laz"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_real_cluster_gives_the_same_output_as_the_local_run(four_files, tmp_path):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    scheduler = subprocess.Popen([str(bin_dir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    workers = []
    try:
        time.sleep(2)
        for _ in range(2):
            workers.append(subprocess.Popen([str(bin_dir / "dask"), "worker", address, "--nthreads", "1",
                                             "--no-dashboard"], stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL, env=env))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        remote_dir, local_dir = tmp_path / "remote", tmp_path / "local"
        files = list(map(str, four_files))
        assert main(["features", *files, "-o", str(remote_dir), "--radius", "0.6", "--tile-size", "10",
                     "--scheduler", address, "-q"]) == 0
        assert main(["features", *files, "-o", str(local_dir), "--radius", "0.6", "--tile-size", "10",
                     "--workers", "2", "-q"]) == 0
        for path in four_files:
            remote, local = laspy.read(remote_dir / path.name), laspy.read(local_dir / path.name)
            for name in local.point_format.dimension_names:
                assert np.array_equal(np.asarray(remote[name]), np.asarray(local[name]), equal_nan=True), name
    finally:
        for proc in [*workers, scheduler]:
            proc.terminate()
        for proc in [*workers, scheduler]:
            proc.wait(timeout=30)


@pytest.mark.slow
def test_bcts_features_in_100m_tiles_equal_untiled(tmp_path):
    from _data import shared_data

    paths = sorted(shared_data("lasR_bcts").glob("bcts_*.laz"))
    outputs = [tmp_path / p.name for p in paths]
    run_tiled(FeaturesStage(2.0), paths, outputs, tile_size=100.0, buffer=2.0, workers=2, quiet=True)
    xyz = np.vstack([io.read(p).xyz for p in paths])
    reference = compute_features(xyz, 2.0)
    outs = [laspy.read(o) for o in outputs]
    for name, expected in reference.items():
        got = np.concatenate([np.asarray(o[name]) for o in outs])
        assert np.array_equal(np.isnan(got), np.isnan(expected)), name
        # written as float32 to 13 significant bits (features.dtype): the untiled float64 values to that rounding
        assert got.dtype == (np.int32 if name == "number_of_neighbors" else np.float32), name
        assert np.allclose(got, expected, rtol=2.0 ** -13, atol=1e-9, equal_nan=True), name


# ----------------------------------------------------------------------------------------------------------
# vegetation layers, tiled
# ----------------------------------------------------------------------------------------------------------
LAYERS_MIN_POINTS = 50


@pytest.fixture(scope="module")
def three_files_with_height(tmp_path_factory):
    """A synthetic 40 m plot with HeightAboveGround computed once on the whole cloud, cut into three files."""
    from forestseg.preprocessing import normalize_height

    root = tmp_path_factory.mktemp("layers_inputs")
    cloud, _ = make_plot(seed=5, size=40.0, density=40, n_trees=16)
    cloud = normalize_height(cloud)
    y = cloud.xyz[:, 1]
    part = np.clip(np.searchsorted(np.quantile(y, [0, 1 / 3, 2 / 3, 1.0]), y, side="right") - 1, 0, 2)
    return [io.write(cloud.subset(part == i), root / f"hag_{i}.laz") for i in range(3)]


def _merged_cloud(paths):
    from forestseg.core.cloud import PointCloud

    clouds = [io.read(p) for p in paths]
    return PointCloud(np.vstack([c.xyz for c in clouds]),
                      {k: np.concatenate([c.attrs[k] for c in clouds]) for k in clouds[0].attrs}, source="merged")


def _table_differences(reference, tiled):
    """Largest absolute difference of every float column, and whether every other column is equal."""
    out = {}
    for name in ("height_slices", "vertical_slices", "layers", "density"):
        a, b = getattr(reference, name), getattr(tiled, name)
        assert list(a) == list(b), name
        for key in a:
            if a[key].dtype.kind == "f":
                if a[key].shape != b[key].shape:
                    out[f"{name}.{key}"] = np.inf
                    continue
                assert np.array_equal(np.isnan(a[key]), np.isnan(b[key])), (name, key)
                diff = np.abs(a[key] - b[key])
                out[f"{name}.{key}"] = float(np.nanmax(diff)) if np.isfinite(diff).any() else 0.0
            else:
                out[f"{name}.{key}"] = 0.0 if np.array_equal(a[key], b[key]) else np.inf
    return out


def test_tiled_layers_equal_untiled_with_height_field(three_files_with_height, tmp_path):
    from forestseg.layers.vegetation import OUTPUT_FILES, vegetation_layers
    from forestseg.engine.tiling import tiled_layers

    paths = three_files_with_height
    reference = vegetation_layers(_merged_cloud(paths), RADIUS, min_points=LAYERS_MIN_POINTS, asprs_classes=True)
    outputs = [tmp_path / p.name for p in paths]
    result = tiled_layers(paths, outputs, tmp_path / "tables", RADIUS, min_points=LAYERS_MIN_POINTS,
                          asprs_classes=True, tile_size=10.0, workers=2, quiet=True)
    assert result.cloud is None and result.params["tiling"]["tiles"] > 4
    assert result.params["tiling"]["buffer"] == RADIUS  # heights from the files: no DTM margin needed
    for key, diff in _table_differences(reference, result).items():
        assert diff <= 1e-9, (key, diff)  # counts and strings equal, means to rounding
    assert result.borders_detected == reference.borders_detected
    for key in ("n_points", "n_vegetation", "n_valid"):
        assert result.params[key] == reference.params[key]
    # the per-point fields: exactly each file's points, in order
    outs = [laspy.read(o) for o in outputs]
    for path, out in zip(paths, outs):
        assert np.array_equal(out.X, laspy.read(path).X)
    for name in ("layer", "density_class", "classification", "HeightAboveGround"):
        got = np.concatenate([np.asarray(o[name]) for o in outs])
        assert np.array_equal(got, np.asarray(reference.cloud[name])), name
    for name in reference.features:  # float64 in the tiled outputs, float32 in layers.laz
        got = np.concatenate([np.asarray(o[name]) for o in outs])
        expected = np.asarray(reference.cloud[name])
        assert np.array_equal(np.isnan(got), np.isnan(expected)), name
        assert np.nanmax(np.abs(got.astype(np.float32) - expected)) <= 1e-6 * max(1.0, np.nanmax(np.abs(expected)))
    written = sorted(p.name for p in (tmp_path / "tables").iterdir())
    assert written == sorted(set(OUTPUT_FILES) - {"layers.laz"})


def test_tiled_layers_heights_from_ground_class_agree_closely(four_files, tmp_path):
    """Without a height field each tile triangulates its own ground points (+ 5 m): the TIN differs from the
    one over all ground points near the regions' edges, so heights, and through them counts and means, agree
    only closely. Features depend on the classification only: they stay equal."""
    from forestseg.layers.vegetation import vegetation_layers
    from forestseg.engine.tiling import tiled_layers

    inputs = four_files[:2]
    reference = vegetation_layers(_merged_cloud(inputs), RADIUS, min_points=LAYERS_MIN_POINTS)
    outputs = [tmp_path / p.name for p in inputs]
    result = tiled_layers(inputs, outputs, None, RADIUS, min_points=LAYERS_MIN_POINTS, tile_size=10.0,
                          workers=2, quiet=True)
    assert result.params["tiling"]["buffer"] == 5.0
    outs = [laspy.read(o) for o in outputs]
    hag = np.concatenate([np.asarray(o["HeightAboveGround"], dtype=np.float64) for o in outs])
    dh = np.abs(hag - reference.cloud["HeightAboveGround"])
    # measured: median 7e-4 m, 99 % 0.02 m, max 0.2 m; 35-40 % of the points bit-equal
    assert np.median(dh) < 5e-3 and np.quantile(dh, 0.99) < 0.1 and dh.max() < 1.0
    layer = np.concatenate([np.asarray(o["layer"]) for o in outs])
    assert (layer != reference.cloud["layer"]).mean() < 1e-3  # measured 2e-4
    for name in reference.features:
        got = np.concatenate([np.asarray(o[name]) for o in outs])
        expected = np.asarray(reference.cloud[name])
        assert np.array_equal(np.isnan(got), np.isnan(expected)), name
    hs_ref, hs = reference.height_slices, result.height_slices
    assert np.array_equal(hs["z_min"], hs_ref["z_min"])
    assert np.abs(hs["n_points"] - hs_ref["n_points"]).max() <= 0.05 * hs_ref["n_points"].max()
    assert np.array_equal(result.layers["n_points"].sum(), reference.layers["n_points"].sum())
    assert np.abs(result.layers["n_points"] - reference.layers["n_points"]).max() <= 0.01 * len(layer)
    vs_ref, vs = reference.vertical_slices, result.vertical_slices
    assert np.array_equal(vs["start"], vs_ref["start"]) and np.array_equal(vs["n_points"], vs_ref["n_points"])
    assert np.abs(vs["vegetation_fraction"] - vs_ref["vegetation_fraction"]).max() < 0.02
    for name in reference.features:
        scale = np.nanmax(np.abs(reference.layers[name])) or 1.0
        assert np.nanmax(np.abs(result.layers[name] - reference.layers[name])) <= 0.02 * scale, name


def test_tiled_trees_are_whole_unique_and_match_the_untiled_run(tmp_path):
    from forestseg import PointCloud
    from forestseg.evaluation.matching import match_instances
    from forestseg.stages import TreesStage
    from forestseg.trees import CHMSegmenter, segment_trees

    cloud, _ = make_plot(seed=2, size=60.0, density=30, kind="natural", platform="als")
    x = cloud.xyz[:, 0]
    halves = [x < np.median(x), x >= np.median(x)]
    paths = [io.write(cloud.subset(h), tmp_path / f"half_{i}.laz") for i, h in enumerate(halves)]
    outputs = [tmp_path / "out" / p.name for p in paths]
    algorithm = CHMSegmenter()
    run_tiled(TreesStage(algorithm), paths, outputs, tile_size=20.0, workers=2, quiet=True)
    tiled = np.concatenate([laspy.read(o).treeID for o in outputs])
    ids = np.unique(tiled[tiled > 0])
    assert ids[0] == 1 and ids[-1] == len(ids)  # unique and dense across both outputs
    merged = PointCloud(np.vstack([io.read(p).xyz for p in paths]),
                        {"classification": np.concatenate([io.read(p)["classification"] for p in paths])})
    untiled, _ = segment_trees(merged, algorithm)
    again = match_instances(tiled, untiled["treeID"])
    assert again["recall"] >= 0.95 and again["precision"] >= 0.95, again


def test_local_workers_share_the_cores_for_laz_unless_the_user_chose(monkeypatch):
    from forestseg.engine import tiling

    monkeypatch.delenv("RAYON_NUM_THREADS", raising=False)
    monkeypatch.setattr(tiling.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4}, raising=False)
    assert tiling.worker_threads(2) == {"RAYON_NUM_THREADS": "2"}
    assert tiling.worker_threads(8) == {"RAYON_NUM_THREADS": "1"}
    monkeypatch.setenv("RAYON_NUM_THREADS", "3")
    assert tiling.worker_threads(2) == {}


def test_a_tiles_expected_points_spread_each_file_over_its_bounds():
    from forestseg.engine.tiling import InputFile, expected_points

    files = [InputFile("a.laz", 100, (0.0, 0.0, 10.0, 10.0), ""), InputFile("b.laz", 40, (10.0, 0.0, 20.0, 10.0), "")]
    assert expected_points(files, (0.0, 0.0, 5.0, 5.0)) == pytest.approx(25.0)
    assert expected_points(files, (5.0, 0.0, 15.0, 10.0)) == pytest.approx(50.0 + 20.0)  # half of each
    assert expected_points(files, (30.0, 0.0, 40.0, 10.0)) == 0.0


def test_tile_warnings_are_said_once_with_the_tiles_that_gave_them(caplog):
    import logging
    import threading

    from forestseg.engine import tile_warnings

    tile_log = logging.getLogger("forestseg.trees.chm")
    with tile_warnings.recorded() as first:
        tile_log.warning("trees: %.2g points per m² is sparse", 0.8)
        tile_log.warning("trees: %.2g points per m² is sparse", 0.8)  # twice in one tile: one tile
        tile_log.warning("trees: %s: no canopy", "region (0, 0, 10, 10)")
        tile_log.info("trees: %d points dropped", 3)  # information, not a warning
        other = threading.Thread(target=tile_log.warning, args=("another tile's thread",))
        other.start()
        other.join()
    with tile_warnings.recorded() as second:
        tile_log.warning("trees: %.2g points per m² is sparse", 0.8)
        tile_log.warning("trees: %s: no canopy", "region (10, 0, 20, 10)")
    assert [m for _, _, m in first] == ["trees: 0.8 points per m² is sparse"] * 2 + \
        ["trees: region (0, 0, 10, 10): no canopy"]
    caplog.clear()
    with caplog.at_level("WARNING"):
        tile_warnings.say_once([first, second, []], 3)
    assert [r.getMessage() for r in caplog.records] == [
        "trees: 0.8 points per m² is sparse (2 of 3 tiles)",
        "trees: region (0, 0, 10, 10): no canopy (and 1 more tile alike)"]
    caplog.clear()
    with caplog.at_level("WARNING"):
        tile_warnings.say_once([second], 1)  # a run of one tile says it as the in-memory run does
    assert [r.getMessage() for r in caplog.records] == ["trees: 0.8 points per m² is sparse",
                                                        "trees: region (10, 0, 20, 10): no canopy"]
