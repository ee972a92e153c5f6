"""COPC inputs: read by bounds, the same results as the same data in a plain LAZ file."""
import laspy
import numpy as np
import pytest

from _copc import write_copc
from forestseg.io import copc
from forestseg import io
from forestseg.cli.main import main
from forestseg.stages import FeaturesStage
from forestseg.testing.synth import make_plot
from forestseg.engine.tiling import read_region, run_tiled, scan_inputs


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """West half as COPC and as plain LAZ (the same points in the same order), east half as plain LAZ."""
    root = tmp_path_factory.mktemp("copc")
    cloud, _ = make_plot(seed=4, size=20.0, density=30, n_trees=5)
    west = cloud.xyz[:, 0] < np.median(cloud.xyz[:, 0])
    io.write(cloud.subset(west), root / "source.laz")
    write_copc(laspy.read(root / "source.laz"), root / "west.copc.laz")
    io.write(io.read(root / "west.copc.laz"), root / "west.laz")  # plain LAZ, in the COPC file's order
    east = io.write(cloud.subset(~west), root / "east.laz")
    return root / "west.copc.laz", root / "west.laz", east


def test_a_copc_file_is_what_laspy_reads_in_it(pair):
    cop, plain, _ = pair
    assert copc.is_copc(cop) and not copc.is_copc(plain)
    with laspy.CopcReader.open(cop) as reader:
        assert len(reader.copc_info.center) == 3 and len(reader.query()) == len(laspy.read(plain).points)
    assert sum(n.point_count for n in copc.nodes(cop)) == scan_inputs([cop])[0].n_points


def test_regions_read_by_bounds_equal_a_scan_of_the_plain_file(pair):
    cop, plain, _ = pair
    (item,) = scan_inputs([plain])
    xmin, ymin, xmax, ymax = item.bounds
    total = 0
    for region in [(xmin, ymin, xmax, ymax), (xmin + 2, ymin + 3, xmin + 6.5, ymin + 9), (xmax - 1, ymax - 1, xmax, ymax),
                   (xmax + 1, ymin, xmax + 5, ymax)]:
        xyz, attrs, index, decompressed = copc.read_region(cop, region, ("classification", "treeID"))
        ref, _, ref_index = read_region([item], region, ("classification", "treeID"))
        assert np.array_equal(xyz, ref.xyz) and np.array_equal(index, ref_index), region
        assert set(attrs) == {"classification", "treeID"} and all(np.array_equal(attrs[n], ref.attrs[n])
                                                                   for n in ref.attrs)
        assert decompressed >= len(xyz)
        total += decompressed
    assert total < 4 * item.n_points  # by bounds: the empty region decompressed nothing


def _values(path):
    las = laspy.read(path)
    return {n: np.asarray(las[n]) for n in las.point_format.dimension_names}


def test_tiled_copc_and_plain_laz_give_identical_outputs(pair, tmp_path):
    cop, plain, east = pair
    a = [tmp_path / "a" / "west.laz", tmp_path / "a" / "east.laz"]
    b = [tmp_path / "b" / "west.laz", tmp_path / "b" / "east.laz"]
    summary = run_tiled(FeaturesStage(0.6), [cop, east], a, tile_size=4.0, workers=1, quiet=True)
    run_tiled(FeaturesStage(0.6), [plain, east], b, tile_size=4.0, workers=1, quiet=True)
    for x, y in zip(a, b):
        vx, vy = _values(x), _values(y)
        assert list(vx) == list(vy)
        for name in vy:
            assert np.array_equal(vx[name], vy[name], equal_nan=True), name
    with laspy.open(a[0]) as reader:  # a plain LAZ: the input's octree records do not describe it
        assert not any("Copc" in type(v).__name__ for v in [*reader.header.vlrs, *reader.header.evlrs])
    assert summary["decompressed"] >= summary["points"]


@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_copc_is_exit_2_and_one_line(pair, tmp_path, capsys, keep):
    cop, _, east = pair
    data = cop.read_bytes()
    broken = tmp_path / "broken.copc.laz"
    broken.write_bytes(data[: int(len(data) * keep)])
    code = main(["features", str(broken), str(east), "-o", str(tmp_path / "out"), "--radius", "0.6",
                 "--tile-size", "5", "--workers", "1", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(broken) in err[0]
    assert not list((tmp_path / "out").glob("*.laz"))
