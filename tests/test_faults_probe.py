"""Fault probe 2 (issue 21): inputs never touched, outputs all or nothing, no crash on any byte. Each case
failed before its fix."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import forestseg
from forestseg import PointCloud, io
from forestseg.cli import main

SRC = str(Path(forestseg.__file__).resolve().parents[1])  # the forestseg under test, for subprocesses


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def _cloud(n=300, seed=0, **fields) -> PointCloud:
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 20, n), rng.uniform(0, 10, n)])
    return PointCloud(xyz, {k: v for k, v in fields.items()})


# ----------------------------------------------------------------------------------------------- fuzz
_FUZZ_RUNNER = r"""
import faulthandler, io as _io, json, sys
from forestseg.cli import main
for path in sys.argv[1:]:
    faulthandler.dump_traceback_later(30, exit=True)  # a hang, even inside compiled code, ends the run
    out, err = _io.StringIO(), _io.StringIO()
    sys.stdout, sys.stderr = out, err
    try:
        code = main(["info", path])
    except BaseException as error:
        code = f"raised {type(error).__name__}: {error}"
    finally:
        sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    faulthandler.cancel_dump_traceback_later()
    print(json.dumps({"path": path, "code": code, "err": err.getvalue()}), flush=True)
"""


def _fuzz_sources(root: Path) -> list[Path]:
    import laspy

    rng = np.random.default_rng(3)
    n = 400
    cloud = _cloud(n, intensity=rng.integers(0, 500, n).astype(np.uint16),
                   classification=rng.integers(1, 6, n).astype(np.uint8))
    sources = [io.write(cloud, root / "v14.las"), io.write(cloud, root / "v14.laz")]
    old = laspy.create(point_format=1, file_version="1.2")  # a LAS 1.2 file: no point count per chunk
    old.header.scales, old.header.offsets = [0.01] * 3, [0.0] * 3
    old.x, old.y, old.z = cloud.xyz.T
    old.intensity = cloud["intensity"]
    old.gps_time = np.arange(n, dtype=float)
    for suffix in (".las", ".laz"):
        path = root / f"v12{suffix}"
        old.write(str(path))
        sources.append(path)
    return sources


def test_fuzzed_las_and_laz_are_read_or_refused_in_one_line(tmp_path):
    """Seeded truncations and byte flips of small LAS/LAZ files (1.2 and 1.4, plain and compressed): every
    one is read (exit 0) or refused with one line (exit 2); never a signal, a traceback or a hang."""
    rng = np.random.default_rng(21)
    cases = []
    for source in _fuzz_sources(tmp_path):
        data = source.read_bytes()
        size = len(data)
        for number in range(100):
            damaged = bytearray(data)
            if number < 20:  # truncated, mostly inside the header, the records and the first points
                cut = int(rng.integers(0, min(size, 600))) if number < 12 else int(rng.integers(0, size))
                damaged = damaged[:cut]
            else:  # bytes flipped: the header and records most often, anywhere else too
                for _ in range(int(rng.integers(1, 4))):
                    at = int(rng.integers(0, min(size, 400))) if rng.random() < 0.7 else int(rng.integers(0, size))
                    damaged[at] ^= int(rng.integers(1, 256))
            path = tmp_path / f"{source.stem}_{number}{source.suffix}"
            path.write_bytes(bytes(damaged))
            cases.append(path)
    result = subprocess.run([sys.executable, "-c", _FUZZ_RUNNER, *map(str, cases)], capture_output=True,
                            text=True, timeout=240, env={**os.environ, "PYTHONPATH": SRC})
    assert result.returncode == 0, (result.returncode, result.stderr[-3000:])
    seen = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert [s["path"] for s in seen] == [str(c) for c in cases]
    refused = 0
    for item in seen:
        assert item["code"] in (0, 2), item
        if item["code"] == 2:
            refused += 1
            lines = item["err"].strip().splitlines()
            assert len(lines) == 1 and "Traceback" not in lines[0] and Path(item["path"]).name in lines[0], item
    assert refused > len(cases) // 4  # most damage is noticed


# ----------------------------------------------------------------------------------------------- 3-5: headers
def _isprs(name: str) -> Path:
    from _data import shared_data

    return shared_data("isprs_filtertest", name)


@pytest.mark.parametrize("offset, what", [(296, "chunks of"), (103, "VLRs")])
def test_one_flipped_byte_of_samp54_is_one_line_not_an_abort_or_a_hang(offset, what, tmp_path):
    """b[296]: the LAZ chunk size (lazrs allocated 119 GB and aborted); b[103]: the VLR count (laspy walked
    four billion records)."""
    data = bytearray(_isprs("samp54.laz").read_bytes())
    data[offset] ^= 0xFF
    bad = tmp_path / "flip.laz"
    bad.write_bytes(bytes(data))
    result = subprocess.run([sys.executable, "-m", "forestseg", "ground", str(bad), "-o", str(tmp_path / "g.laz")],
                            capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": SRC})
    assert result.returncode == 2, result.stderr[-2000:]
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "flip.laz" in lines[0] and what in lines[0], lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flip.laz"]


def _with_count(source: Path, target: Path, count: int) -> Path:
    import struct

    data = bytearray(source.read_bytes())
    struct.pack_into("<I", data, 107, count)
    target.write_bytes(bytes(data))
    return target


def test_an_undercounting_las12_laz_header_is_refused(tmp_path, capsys):
    """samp11.laz (LAS 1.2, no per-return counts) with its count halved read 19,005 of 38,010 points."""
    source = _isprs("samp11.laz")
    assert len(io.read(source)) == 38010
    for count in (19005, 37900):
        bad = _with_count(source, tmp_path / "under.laz", count)
        assert main(["ground", str(bad), "-o", str(tmp_path / "g.laz"), "-q"]) == 2
        assert "under.laz" in _one_error_line(capsys)
        assert not (tmp_path / "g.laz").exists()


@pytest.mark.parametrize("missing", [1000, 40])
def test_an_undercount_within_the_last_chunk_of_a_generated_laz_is_refused(missing, tmp_path, capsys):
    import laspy

    n = 3000
    las = laspy.create(point_format=1, file_version="1.2")
    rng = np.random.default_rng(5)
    las.x, las.y, las.z = rng.uniform(0, 50, n), rng.uniform(0, 50, n), rng.uniform(0, 20, n)
    las.write(str(tmp_path / "p.laz"))
    assert len(io.read(tmp_path / "p.laz")) == n
    bad = _with_count(tmp_path / "p.laz", tmp_path / "under.laz", n - missing)
    assert main(["info", str(bad)]) == 2
    assert "the header says" in _one_error_line(capsys)


def test_binary_ply_with_more_vertices_than_its_count_is_refused(tmp_path, capsys):
    path = tmp_path / "p.ply"
    io.write(_cloud(2000), path)
    text = path.read_bytes().replace(b"element vertex 2000", b"element vertex 1000")
    path.write_bytes(text)
    assert main(["info", str(path)]) == 2
    assert "p.ply" in _one_error_line(capsys)


def test_huge_scale_is_refused(tmp_path, capsys):
    import struct

    path = io.write(_cloud(), tmp_path / "p.laz")
    data = bytearray(path.read_bytes())
    struct.pack_into("<d", data, 131, 1e300)
    path.write_bytes(bytes(data))
    assert main(["info", str(path)]) == 2
    assert "invalid header scale" in _one_error_line(capsys)


def test_nan_header_bounds_in_a_tiled_run_is_one_line(tmp_path, capsys):
    import struct

    path = io.write(_cloud(), tmp_path / "p.laz")
    data = bytearray(path.read_bytes())
    struct.pack_into("<d", data, 187, float("nan"))  # min x
    path.write_bytes(bytes(data))
    assert main(["features", str(path), "-o", str(tmp_path / "f.laz"), "--radius", "1", "--tile-size", "10",
                 "--workers", "1", "-q"]) == 2
    assert "damaged header bounds" in _one_error_line(capsys)


# ----------------------------------------------------------------------------------------------- 6: names
def test_a_text_column_named_X_does_not_overwrite_the_coordinates(tmp_path, caplog):
    path = tmp_path / "p.txt"
    path.write_text("x y z X\n" + "".join(f"{i} {2 * i} {3 + i % 5} 5\n" for i in range(50)))
    assert main(["voxelize", str(path), "-o", str(tmp_path / "p.las"), "--voxel-size", "0.001", "-q"]) == 0
    out = io.read(tmp_path / "p.las")
    order = np.argsort(out.xyz[:, 0])
    assert np.allclose(out.xyz[order, 0], np.arange(50))
    assert np.allclose(out["X_1"], 5)
    assert "renamed" in caplog.text


def test_the_las_writer_refuses_a_field_named_as_a_raw_coordinate(tmp_path):
    from forestseg.core.errors import InputError

    with pytest.raises(InputError, match="raw coordinate"):
        io.write(_cloud(10, Y=np.ones(10)), tmp_path / "p.las")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("suffix", [".npy", ".ply"])
def test_fields_named_like_parts_of_xyz_are_kept(suffix, tmp_path):
    n = 20
    cloud = _cloud(n, xy=np.arange(n, dtype=np.float64), yz=np.full(n, 2.0), a=np.ones(n))
    path = io.write(cloud, tmp_path / f"p{suffix}")
    back = io.read(path)
    assert set(back.attrs) == {"xy", "yz", "a"}
    assert np.array_equal(back["xy"], np.arange(n))


def test_duplicate_text_header_names_keep_every_column(tmp_path, caplog):
    path = tmp_path / "p.csv"
    path.write_text("x,y,z,a,a,x\n" + "".join(f"{i},{i},{i},1,2,3\n" for i in range(10)))
    cloud = io.read(path)
    assert sorted(cloud.attrs) == ["a", "a_2", "x_2"]
    assert [float(cloud[n][0]) for n in ("a", "a_2", "x_2")] == [1.0, 2.0, 3.0]
    assert "more than once" in caplog.text


@pytest.mark.parametrize("header", ["x y z a", "x y z a b c"])
def test_a_text_header_that_does_not_match_the_rows_is_refused(header, tmp_path, capsys):
    path = tmp_path / "p.txt"
    path.write_text(header + "\n" + "".join(f"{i} {i} {i} 1 2\n" for i in range(10)))
    assert main(["info", str(path)]) == 2
    assert "p.txt" in _one_error_line(capsys)


# ----------------------------------------------------------------------------------------------- 10: scan angle
@pytest.mark.parametrize("value", [200.0, -250.0])
def test_scan_angle_rank_outside_las_is_refused_not_wrapped(value, tmp_path, capsys):
    path = tmp_path / "p.txt"
    path.write_text("x y z scan_angle_rank\n" + "".join(f"{i} {i} {i} {value}\n" for i in range(10)))
    assert main(["voxelize", str(path), "-o", str(tmp_path / "o.las"), "--voxel-size", "0.01", "-q"]) == 2
    assert "scan_angle_rank" in _one_error_line(capsys)
    assert not (tmp_path / "o.las").exists()


def test_scan_angle_rank_inside_las_is_written(tmp_path):
    cloud = _cloud(10, scan_angle_rank=np.linspace(-90, 90, 10), extra=np.ones(10))
    back = io.read(io.write(cloud, tmp_path / "p.las"))
    assert np.allclose(back["scan_angle"] * 0.006, np.linspace(-90, 90, 10), atol=0.003)


# ----------------------------------------------------------------------------------------------- 2: renames
def _digests(folder) -> dict:
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(Path(folder).iterdir())}


@pytest.fixture
def voxelized(tmp_path):
    """An input and a first command's outputs (o.laz, o.config.toml) in tmp_path."""
    source = io.write(_cloud(500), tmp_path / "in.laz")
    assert main(["voxelize", str(source), "-o", str(tmp_path / "o.laz"), "--size", "1", "-q"]) == 0
    return source


def test_a_rename_failing_part_way_puts_the_old_outputs_back(voxelized, tmp_path, capsys, monkeypatch):
    from forestseg.core import outputs as _outputs

    before = _digests(tmp_path)
    real = os.replace

    def failing(src, dst, *args, **kwargs):
        if str(dst).endswith("o.config.toml") and ".tmp" in str(src):
            raise OSError(28, "No space left on device", str(dst))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(_outputs.os, "replace", failing)
    assert main(["voxelize", str(voxelized), "-o", str(tmp_path / "o.laz"), "--size", "2", "-q"]) == 2
    assert "o.config.toml" in _one_error_line(capsys)
    assert _digests(tmp_path) == before  # o.laz is the first run's again, and no temporary is left


def test_a_rename_failing_part_way_removes_outputs_that_were_new(tmp_path, capsys, monkeypatch):
    from forestseg.core import outputs as _outputs

    source = io.write(_cloud(500), tmp_path / "in.laz")
    real = os.replace

    def failing(src, dst, *args, **kwargs):
        if str(dst).endswith("o.config.toml"):
            raise OSError(5, "Input/output error", str(dst))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(_outputs.os, "replace", failing)
    assert main(["voxelize", str(source), "-o", str(tmp_path / "o.laz"), "--size", "1", "-q"]) == 2
    capsys.readouterr()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.laz"]


def test_an_immutable_settings_file_leaves_every_output_as_it_was(voxelized, tmp_path, capsys):
    settings = tmp_path / "o.config.toml"
    if subprocess.run(["chattr", "+i", str(settings)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available on this file system")
    try:
        before = _digests(tmp_path)
        assert main(["voxelize", str(voxelized), "-o", str(tmp_path / "o.laz"), "--size", "2", "-q"]) == 2
        assert "o.config.toml" in _one_error_line(capsys)
        assert _digests(tmp_path) == before
    finally:
        subprocess.run(["chattr", "-i", str(settings)], check=False)


def test_an_old_version_kept_by_a_killed_rename_is_restored(tmp_path):
    from forestseg.core import outputs as _outputs

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    (tmp_path / f".o.laz.{dead}-0123abcd.tmp.kept").write_text("old")
    (tmp_path / f".p.laz.{dead}-0123abcd.tmp.kept").write_text("old")
    (tmp_path / "p.laz").write_text("new")
    _outputs.clean_stale(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.laz", "p.laz"]
    assert (tmp_path / "o.laz").read_text() == "old" and (tmp_path / "p.laz").read_text() == "new"


# ----------------------------------------------------------------------------------------------- 1: log, config
def _xyz(path: Path, n=400) -> Path:
    np.savetxt(path, _cloud(n).xyz)
    return path


@pytest.mark.parametrize("which", ["input", "output", "settings", "in_folder"])
def test_log_file_naming_an_input_or_an_output_is_refused(which, tmp_path, capsys):
    import hashlib

    source = _xyz(tmp_path / "p.xyz")
    before = hashlib.sha256(source.read_bytes()).hexdigest()
    if which in ("input", "in_folder"):
        command = ["run", str(source), "-o", str(tmp_path / "r"), "--set", "trees.method=chm"]
    else:
        command = ["voxelize", str(source), "-o", str(tmp_path / "v.laz"), "--size", "1"]
    log_file = {"input": source, "output": tmp_path / "v.laz", "settings": tmp_path / "v.config.toml",
                "in_folder": tmp_path / "r" / "log.txt"}[which]
    if which == "in_folder":
        (tmp_path / "r").mkdir()
    assert main([*command, "-q", "--log-file", str(log_file)]) == 2
    assert "--log-file" in _one_error_line(capsys) or which == "input"
    assert hashlib.sha256(source.read_bytes()).hexdigest() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.xyz"] + (["r"] if which == "in_folder" else [])


def test_log_file_in_a_missing_folder_is_one_line(tmp_path, capsys):
    source = _xyz(tmp_path / "p.xyz")
    code = main(["voxelize", str(source), "-o", str(tmp_path / "v.laz"), "--size", "1",
                 "--log-file", str(tmp_path / "nonexistent" / "x.log")])
    assert code == 2
    assert "x.log" in _one_error_line(capsys)
    assert not (tmp_path / "v.laz").exists()


def test_log_file_elsewhere_gets_the_messages(tmp_path, capsys):
    source = _xyz(tmp_path / "p.xyz")
    assert main(["voxelize", str(source), "-o", str(tmp_path / "v.laz"), "--size", "1", "-q",
                 "--log-file", str(tmp_path / "x.log")]) == 0
    assert (tmp_path / "v.laz").exists() and (tmp_path / "x.log").exists()


def test_a_config_inside_the_output_folder_is_refused(tmp_path, capsys):
    source = _xyz(tmp_path / "p.xyz")
    folder = tmp_path / "r1"
    folder.mkdir()
    config = folder / "config.toml"
    config.write_text('[trees]\nmethod = "chm"\n')
    (folder / ".forestseg-run.json").write_text('{"files": ["config.toml"]}')  # an earlier run's settings
    assert main(["run", str(source), "-o", str(folder), "--config", str(config), "--overwrite", "-q"]) == 2
    assert "config.toml" in _one_error_line(capsys)
    assert config.read_text() == '[trees]\nmethod = "chm"\n'
    assert sorted(p.name for p in folder.iterdir()) == [".forestseg-run.json", "config.toml"]


# ----------------------------------------------------------------------------------------------- 7: limits
@pytest.fixture(scope="module")
def plot_file(tmp_path_factory):
    from forestseg.testing.synth import make_plot

    cloud, _ = make_plot(seed=2, size=12.0, density=40, n_trees=4)
    return io.write(cloud, tmp_path_factory.mktemp("plot") / "plot.laz")


def test_trees_chm_over_10_km_is_refused_before_the_grid(plot_file, tmp_path, capsys):
    cloud = io.read(plot_file)
    far = PointCloud(cloud.xyz + [10_000.0, 10_000.0, 0.0], cloud.attrs)
    both = PointCloud(np.vstack([cloud.xyz, far.xyz]), {k: np.concatenate([v, v]) for k, v in cloud.attrs.items()})
    path = io.write(both, tmp_path / "wide.laz")
    assert main(["trees", str(path), "-o", str(tmp_path / "t.laz"), "--method", "chm", "-q"]) == 2
    assert "cells" in _one_error_line(capsys)
    assert main(["trees", str(plot_file), "-o", str(tmp_path / "t.laz"), "--method", "chm", "--resolution",
                 "0.001", "-q"]) == 2  # a CHM of 1 mm cells: refused as an option, before reading
    assert "--resolution must be a number >= 0.01" in _one_error_line(capsys)
    assert not (tmp_path / "t.laz").exists()


@pytest.mark.parametrize("flag, value", [("--k", "5000"), ("--epochs", "100000000"), ("--hidden-channels", "10000000")])
def test_graph_method_runaway_options_are_refused_before_reading(flag, value, tmp_path, capsys):
    missing = tmp_path / "missing.laz"  # never read: the option is refused first
    assert main(["trees", str(missing), "-o", str(tmp_path / "t.laz"), flag, value, "-q"]) == 2
    assert flag in _one_error_line(capsys)


@pytest.mark.parametrize("text", ["[features]\nradius = 1e308\n", "[raster]\ncell = 1e300\n",
                                  "[ground]\ncloth_resolution = 1e200\n"])
def test_absurd_lengths_in_toml_are_one_line_before_reading(text, tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text(text)
    assert main(["run", str(tmp_path / "missing.laz"), "-o", str(tmp_path / "r"), "--config", str(config), "-q"]) == 2
    assert "c.toml:2" in _one_error_line(capsys)


# ----------------------------------------------------------------------------------------------- 13: inputs
@pytest.mark.parametrize("spec", ["folder", "glob"])
def test_a_single_folder_or_glob_is_expanded_without_tiling_options(spec, plot_file, tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    for name in ("a.laz", "b.laz"):
        cloud = io.read(plot_file)
        shift = 0.0 if name == "a.laz" else 12.0
        io.write(PointCloud(cloud.xyz + [shift, 0.0, 0.0], cloud.attrs, cloud.header), folder / name)
    given = str(folder) if spec == "folder" else str(folder / "*.laz")
    out = tmp_path / "out"
    assert main(["features", given, "-o", str(out), "--radius", "1", "--features", "linearity", "--workers",
                 "1", "-q"]) == 0  # with a tiling option: the known path
    assert sorted(p.name for p in out.iterdir() if p.suffix == ".laz") == ["a.laz", "b.laz"]
    out2 = tmp_path / "out2"
    assert main(["features", given, "-o", str(out2), "--radius", "1", "--features", "linearity", "-q"]) == 0
    assert sorted(p.name for p in out2.iterdir() if p.suffix == ".laz") == ["a.laz", "b.laz"]


def test_a_folder_with_one_cloud_runs_in_memory(plot_file, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    io.write(io.read(plot_file), folder / "a.laz")
    assert main(["voxelize", str(folder / "a.laz"), "-o", str(tmp_path / "v.laz"), "--size", "1", "-q"]) == 0
    assert main(["features", str(folder), "-o", str(tmp_path / "f.laz"), "--radius", "1", "--features",
                 "linearity", "-q"]) == 0
    assert len(io.read(tmp_path / "f.laz")) == len(io.read(plot_file))


# ----------------------------------------------------------------------------------------------- 14: options
@pytest.mark.parametrize("value", ["-5", "0", "nan"])
def test_worker_timeout_is_checked_without_tiling(value, tmp_path, capsys):
    missing = str(tmp_path / "missing.laz")
    for command in (["features", missing, "-o", str(tmp_path / "f.laz"), "--radius", "1"],
                    ["trees", missing, "-o", str(tmp_path / "t.laz")],
                    ["layers", missing, "-o", str(tmp_path / "l"), "--radius", "1"],
                    ["run", missing, "-o", str(tmp_path / "r")]):
        assert main([*command, "--worker-timeout", value, "-q"]) == 2
        assert "worker_timeout must be" in _one_error_line(capsys)


def test_evaluate_min_iou_above_one_is_refused_before_reading(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", str(tmp_path / "missing.laz"), "--reference", str(tmp_path / "m.laz"), "--min-iou", "2"])
    assert exit_.value.code == 2
    assert "min-iou" in capsys.readouterr().err


def test_evaluate_pairs_points_at_identical_coordinates_by_id(tmp_path, capsys):
    rng = np.random.default_rng(8)
    n = 600
    xyz = np.column_stack([rng.uniform(0, 20, n), rng.uniform(0, 20, n), rng.uniform(0, 15, n)])
    xyz = np.vstack([xyz, xyz])  # every position twice, each copy in another tree
    ids = np.concatenate([np.arange(n) % 5 + 1, (np.arange(n) + 2) % 5 + 1]).astype(np.int32)
    height = xyz[:, 2].astype(np.float32)
    cloud = PointCloud(xyz, {"treeID": ids, "HeightAboveGround": height})
    a = io.write(cloud, tmp_path / "a.laz")
    order = rng.permutation(len(ids))
    b = io.write(cloud.subset(order), tmp_path / "b.laz")
    assert main(["evaluate", str(a), "--reference", str(b), "--reference-field", "treeID"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["f1"] == 1.0, report


# ----------------------------------------------------------------------------------------------- 8, 11: run, demo
def test_an_in_memory_run_takes_the_lock_of_the_tiled_one(tmp_path, capsys):
    from forestseg.engine import tiling
    from forestseg.products import run as pipeline

    source = _xyz(tmp_path / "p.xyz")
    out = tmp_path / "r"
    root = pipeline.work_folder(out)
    root.mkdir()
    (root / pipeline.WORK_MARKER).touch()
    with tiling.lock_work_folder(root):  # another run holds the folder
        assert main(["run", str(source), "-o", str(out), "--set", "trees.method=chm", "-q"]) == 2
        assert "another forestseg run" in _one_error_line(capsys)
    assert not out.exists()


def test_two_in_memory_runs_into_one_new_folder_one_is_refused(plot_file, tmp_path):
    out = tmp_path / "r"
    command = [sys.executable, "-m", "forestseg", "run", str(plot_file), "-o", str(out), "--set",
               "trees.method=chm", "-q"]
    env = {**os.environ, "PYTHONPATH": SRC}
    runs = [subprocess.Popen(command, env=env, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(r.wait(timeout=300), r.stderr.read()) for r in runs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    assert "another forestseg run" in next(err for code, err in results if code == 2)
    assert (out / "report.html").exists()
    assert not pipeline_work(out).exists()  # removed by the run that finished


def pipeline_work(out):
    from forestseg.products import run as pipeline

    return pipeline.work_folder(out)


def test_a_work_folder_holding_user_files_is_refused_not_deleted(tmp_path, capsys):
    source = _xyz(tmp_path / "p.xyz")
    out = tmp_path / "w"
    root = pipeline_work(out)
    root.mkdir()
    (root / "notes.txt").write_text("mine")
    assert main(["run", str(source), "-o", str(out), "--set", "trees.method=chm", "--tile-size", "10", "-q"]) == 2
    assert "did not write" in _one_error_line(capsys)
    assert (root / "notes.txt").read_text() == "mine"


def test_demo_overwrite_keeps_user_files_in_its_input_folder(tmp_path, capsys):
    out = tmp_path / "d"
    (out / "input").mkdir(parents=True)
    (out / "input" / "reference.laz").write_text("the user's")
    (out / ".forestseg-run.json").write_text('{"files": []}')
    assert main(["demo", "-o", str(out), "--overwrite", "-q"]) == 2
    assert "did not write" in _one_error_line(capsys)
    assert (out / "input" / "reference.laz").read_text() == "the user's"


# ----------------------------------------------------------------------------------------------- 12: full disk
def test_a_full_disk_while_retiling_says_so_and_does_not_blame_the_input(tmp_path):
    from forestseg.testing.synth import make_plot

    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    mount = tmp_path / "small_disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        cloud, _ = make_plot(seed=1, size=30.0, density=60)
        big = io.write(cloud, tmp_path / "als.laz")
        result = subprocess.run([sys.executable, "-m", "forestseg", "features", str(big), "-o", str(mount / "f.laz"),
                                 "--radius", "0.5", "--features", "linearity", "--tile-size", "10", "--workers", "1",
                                 "-q"], env={**os.environ, "PYTHONPATH": SRC}, capture_output=True, text=True,
                                timeout=300)
        err = result.stderr.strip().splitlines()
        assert result.returncode == 2, result.stderr[-2000:]
        assert len(err) == 1 and "No space left on device" in err[0], err
        assert "als.laz:" not in err[0]
        assert not (mount / "f.laz").exists()
    finally:
        subprocess.run(["umount", str(mount)], check=False)


# ----------------------------------------------------------------------------------------------- 9: signals
def _ctrl_c_back():
    """In the child: SIGINT as a foreground command gets it (a test runner started in the background, `cmd &`
    in a script, hands its children SIGINT ignored, and Python keeps it ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


_SLOW_LAZ = r"""
import io, sys, time
import laspy

class Slow(io.FileIO):
    def write(self, data):  # the compressed points, written by lazrs (Rust) through this Python method
        if sys._getframe(1).f_code.co_name in ("write_points", "done") and len(data) > 1000:
            print("writing", flush=True)
            time.sleep(60)
        return super().write(data)

real = laspy.LasData.write

def write(self, dest, do_compress=None, laz_backend=None):
    with Slow(dest, "wb") as handle:
        real(self, handle, do_compress=do_compress)

laspy.LasData.write = write
from forestseg.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_inside_the_laz_writer_exits_130_or_143(signum, code, tmp_path):
    source = io.write(_cloud(20000), tmp_path / "in.laz")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_LAZ, "voxelize", str(source), "-o", str(out / "o.laz"),
                             "--size", "0.01", "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": SRC}, preexec_fn=_ctrl_c_back)
    assert proc.stdout.readline().strip() == "writing"
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    assert len(err.strip().splitlines()) == 1 and "error" not in err, err
    assert list(out.iterdir()) == []


def test_sigterm_during_a_fine_csf_cloth_ends_the_run_within_5_s(tmp_path):
    rng = np.random.default_rng(0)
    n = 60_000
    xyz = np.column_stack([rng.uniform(0, 60, n), rng.uniform(0, 60, n), rng.uniform(0, 1, n)])
    source = tmp_path / "p.xyz"
    np.savetxt(source, xyz, fmt="%.3f")
    out = tmp_path / "g.laz"
    proc = subprocess.Popen([sys.executable, "-m", "forestseg", "ground", str(source), "-o", str(out),
                             "--cloth-resolution", "0.03", "-q"], stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": SRC})
    from forestseg.preprocessing import ground

    deadline = time.time() + 120  # wait for the cloth simulation to start (its child process)
    while time.time() < deadline and not _children_running(proc.pid, "_csf_ground"):
        time.sleep(0.2)
    assert _children_running(proc.pid, "_csf_ground"), "the cloth simulation did not start"
    time.sleep(1.0)
    sent = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert time.time() - sent < 5, time.time() - sent
    assert proc.returncode == 143, err
    assert not out.exists() and not _children_running(proc.pid, "_csf_ground")
    assert ground.CHILD_CLOTH_CELLS < (60 / 0.03) ** 2


def _children_running(pid: int, text: str) -> bool:
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid and text in cmdline:
            return True
    return False


def test_ctrl_c_to_the_process_group_while_dask_workers_start_is_quiet(plot_file, tmp_path):
    """Ctrl-C reaches every process of the terminal's group; the Dask workers that were importing printed a
    traceback each (about 90 lines)."""
    proc = subprocess.Popen([sys.executable, "-m", "forestseg", "features", str(plot_file), "-o",
                             str(tmp_path / "f.laz"), "--radius", "1", "--features", "linearity", "--tile-size", "10",
                             "--workers", "2", "-q"], stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": SRC}, start_new_session=True, preexec_fn=_ctrl_c_back)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not _children_running(proc.pid, "spawn_main"):
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before its workers started"
    time.sleep(0.3)  # the workers are importing
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["forestseg features: interrupted"], err
    assert not (tmp_path / "f.laz").exists()


# ----------------------------------------------------------------------------------------------- extras
_NO_TOMLLIB = r"""
import importlib.abc, sys, tomllib
class Python310(importlib.abc.MetaPathFinder):  # no tomllib, as on Python 3.10; tomli stands in for it
    def find_spec(self, name, path=None, target=None):
        if name == "tomllib":
            raise ModuleNotFoundError("No module named 'tomllib'")
del sys.modules["tomllib"]
sys.meta_path.insert(0, Python310())
sys.modules["tomli"] = type(sys)("tomli")
sys.modules["tomli"].__dict__.update(loads=tomllib.loads, load=tomllib.load, TOMLDecodeError=tomllib.TOMLDecodeError)
from forestseg.products.config import load_config
config, given = load_config(sys.argv[1])
assert config["trees"]["method"] == "chm" and ("trees", "method") in given
print("ok")
"""


def test_the_configuration_loads_without_tomllib_as_on_python_310(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text('[trees]\nmethod = "chm"\n')
    result = subprocess.run([sys.executable, "-c", _NO_TOMLLIB, str(config)], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": SRC}, timeout=120)
    assert result.stdout.strip() == "ok", result.stderr[-2000:]
    pyproject = Path(SRC).parent / "pyproject.toml"
    if pyproject.exists():  # a source checkout: 3.10 installs get tomli
        assert "tomli>=1.1; python_version < '3.11'" in pyproject.read_text()
