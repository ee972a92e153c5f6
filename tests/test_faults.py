"""Fault and misuse cases (issue 12): outputs that name inputs, partial outputs, signals, stale temporaries,
values that do not fit LAS, OS errors; each case failed before its fix."""
from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import forestseg
from forestseg import io
from forestseg.cli.main import main
from forestseg.core.params import Param
from forestseg.stages import FeaturesStage
from forestseg.testing.synth import make_plot

SRC = str(Path(forestseg.__file__).resolve().parents[1])  # the forestseg under test, for subprocesses


def _digest(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def _temporaries(folder) -> list[str]:
    return sorted(p.name for p in Path(folder).rglob("*") if ".tmp" in p.name)


@pytest.fixture(scope="module")
def small_plot(tmp_path_factory):
    cloud, _ = make_plot(seed=7, size=12.0, density=40, n_trees=4)
    path = tmp_path_factory.mktemp("small") / "a.laz"
    io.write(cloud, path)
    return path


@pytest.fixture
def user_file(small_plot, tmp_path):
    """A private copy of the small plot (the user's file, whose bytes must never change)."""
    path = tmp_path / "a.laz"
    path.write_bytes(small_plot.read_bytes())
    return path


# ----------------------------------------------------------------------------------------------- 1: outputs
@pytest.mark.parametrize("spelling", ["same", "dot", "symlink", "hardlink"])
@pytest.mark.parametrize("command", [["voxelize", "--size", "2"], ["ground"], ["outliers", "--action", "drop"]])
def test_output_naming_the_input_is_refused(command, spelling, user_file, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = {"same": str(user_file), "dot": "./a.laz"}.get(spelling)
    if spelling == "symlink":
        os.symlink(user_file, tmp_path / "link.laz")
        out = str(tmp_path / "link.laz")
    elif spelling == "hardlink":
        os.link(user_file, tmp_path / "hard.laz")
        out = str(tmp_path / "hard.laz")
    before = _digest(user_file)
    code = main([command[0], str(user_file), "-o", out, "-q", *command[1:]])
    assert code == 2
    assert "is the input" in _one_error_line(capsys)
    assert _digest(user_file) == before
    assert _temporaries(tmp_path) == []


def test_side_outputs_naming_the_input_or_each_other_are_refused(user_file, tmp_path, capsys):
    before = _digest(user_file)
    assert main(["trees", str(user_file), "-o", str(tmp_path / "o.laz"), "--method", "chm",
                 "--trees-csv", str(user_file), "-q"]) == 2
    assert "is the input" in _one_error_line(capsys)
    assert _digest(user_file) == before and not (tmp_path / "o.laz").exists()
    assert main(["synth", "-o", str(tmp_path / "s.laz"), "--stems-csv", str(tmp_path / "s.laz"),
                 "--size", "5", "-q"]) == 2
    assert "same file" in _one_error_line(capsys)
    assert not (tmp_path / "s.laz").exists()


def test_tiled_output_folder_holding_the_inputs_is_refused(user_file, tmp_path, capsys):
    before = _digest(user_file)
    assert main(["features", str(tmp_path), "-o", str(tmp_path), "--radius", "1", "--workers", "1", "-q"]) == 2
    assert "is the input" in _one_error_line(capsys)
    assert _digest(user_file) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.laz"]


def test_run_refuses_a_folder_with_files_it_did_not_write(user_file, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.md").write_text("the user's own notes\n")
    for extra in ([], ["--overwrite"]):
        assert main(["run", str(user_file), "-o", str(out), "-q", *extra]) == 2
        assert "did not write" in _one_error_line(capsys)
    assert (out / "summary.md").read_text() == "the user's own notes\n"
    assert sorted(p.name for p in out.iterdir()) == ["summary.md"]


def test_run_refuses_an_input_inside_its_output_folder(user_file, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    inside = out / "b.laz"
    inside.write_bytes(user_file.read_bytes())
    assert main(["run", str(inside), "-o", str(out), "-q", "--overwrite"]) == 2
    assert "lies in the output folder" in _one_error_line(capsys)


def test_a_failing_later_write_leaves_no_output(user_file, tmp_path, capsys, monkeypatch):
    """The cloud is written, then the settings file fails (disk full): neither may stay behind."""
    import forestseg.io.settings as config

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device", str(tmp_path / "o.config.toml"))

    monkeypatch.setattr(config, "write_config", full_disk)
    out = tmp_path / "o.laz"
    assert main(["voxelize", str(user_file), "-o", str(out), "--size", "1", "-q"]) == 2
    line = _one_error_line(capsys)
    assert "No space left on device" in line and "o.config.toml" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.laz"]


def test_output_that_is_a_folder_is_one_line(user_file, tmp_path, capsys):
    (tmp_path / "o.laz").mkdir()
    assert main(["voxelize", str(user_file), "-o", str(tmp_path / "o.laz"), "--size", "1", "-q"]) == 2
    assert "is a folder" in _one_error_line(capsys)


def test_read_only_output_folder_is_one_line(user_file, tmp_path, capsys):
    """A folder without write permission; as root (who writes through permissions: CI runs as root), a
    read-only tmpfs mounted on it."""
    folder = tmp_path / "ro"
    folder.mkdir()
    mounted = os.geteuid() == 0
    if mounted:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(folder)], capture_output=True)
        if done.returncode != 0:
            pytest.skip(f"running as root and cannot mount a read-only tmpfs: {done.stderr.decode().strip()}")
    else:
        folder.chmod(0o555)
    try:
        assert main(["voxelize", str(user_file), "-o", str(folder / "o.laz"), "--size", "1", "-q"]) == 2
        assert "not writable" in _one_error_line(capsys)
        assert list(folder.iterdir()) == []
    finally:
        if mounted:
            subprocess.run(["umount", str(folder)], check=False)
        else:
            folder.chmod(0o755)


def test_stale_temporaries_of_a_dead_run_are_removed(user_file, tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".o.laz.{dead.pid}-0123abcd.tmp.laz"
    stale.write_bytes(b"half a file")
    killed = subprocess.Popen([sys.executable, "-c", "pass"])  # dead, not yet reaped: a zombie
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and b") Z" not in Path(f"/proc/{killed.pid}/stat").read_bytes():
        time.sleep(0.05)
    zombie = tmp_path / f".o.laz.{killed.pid}-0123abcd.tmp.laz"
    zombie.write_bytes(b"half a file")
    mine = tmp_path / f".o.laz.{os.getpid()}-0123abcd.tmp.laz"  # a live process's: left alone
    mine.write_bytes(b"in progress")
    assert main(["voxelize", str(user_file), "-o", str(tmp_path / "o.laz"), "--size", "1", "-q"]) == 0
    assert not stale.exists() and not zombie.exists() and mine.exists()
    killed.wait()


# ----------------------------------------------------------------------------------------------- signals
# A test runner started in the background (`cmd &` in a script) hands its children SIGINT ignored, and Python
# then keeps it ignored; a user's Ctrl-C reaches a foreground command, so the children here get it back.
_CTRL_C = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
_CLI = _CTRL_C + "import sys; from forestseg.cli import main; sys.exit(main(sys.argv[1:]))"

_SLOW_WRITER = _CTRL_C + """
import sys, time
import forestseg
from forestseg.io import las
real = las.write_las
def slow(cloud, tmp):
    real(cloud, tmp)
    print("written", flush=True)
    time.sleep(60)
las.write_las = slow
from forestseg.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_during_the_write_leaves_no_temporary(signum, code, user_file, tmp_path):
    out = tmp_path / "out" / "o.laz"
    env = {**os.environ, "PYTHONPATH": SRC}
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, "voxelize", str(user_file), "-o", str(out),
                             "--size", "1", "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    assert proc.stdout.readline().strip() == "written"
    assert _temporaries(out.parent)  # the temporary exists while the command runs
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert list(out.parent.iterdir()) == []


# ----------------------------------------------------------------------------------------------- LAS fields
@pytest.mark.parametrize("field, value", [("classification", 300), ("classification", -1),
                                          ("classification", 2.7), ("intensity", -5), ("intensity", 70000)])
def test_values_that_do_not_fit_a_las_field_are_an_error(field, value, tmp_path, capsys):
    text = tmp_path / "pts.csv"
    rows = [f"{x},{x % 3},{x % 5},{value if x == 4 else 1}" for x in range(10)]
    text.write_text(f"x,y,z,{field}\n" + "\n".join(rows) + "\n")
    out = tmp_path / "o.laz"
    assert main(["voxelize", str(text), "-o", str(out), "--size", "0.1", "-q"]) == 2
    line = _one_error_line(capsys)
    assert field in line and "pts.csv" in line
    assert not out.exists()


def test_values_that_fit_are_written_exactly(tmp_path):
    text = tmp_path / "pts.csv"
    text.write_text("x,y,z,classification,intensity\n" + "\n".join(
        f"{x},{x % 3},{x % 5},{255 if x == 4 else 2},{65535 if x == 5 else 0}" for x in range(10)) + "\n")
    assert main(["voxelize", str(text), "-o", str(tmp_path / "o.laz"), "--size", "0.1", "-q"]) == 0
    back = io.read(tmp_path / "o.laz")
    assert sorted(set(back["classification"].tolist())) == [2, 255]
    assert int(back["intensity"].max()) == 65535


# ----------------------------------------------------------------------------------------------- issue 10
def test_csf_runs_on_one_openmp_thread_in_any_thread(monkeypatch):
    """The OpenMP thread count is per thread: a pin made once in the importing thread does not hold in a Dask
    worker thread. Observe it from inside the filtering call, in a fresh thread."""
    from forestseg.preprocessing import CSF
    from forestseg.preprocessing import ground

    module = ground.csf_module()
    if not ground.OPENMP_RUNTIMES:
        pytest.skip("no OpenMP runtime found for CSF")
    if os.cpu_count() == 1:
        pytest.skip("one core: OpenMP uses one thread anyway")
    runtime = ground.OPENMP_RUNTIMES[0]
    seen = []
    real = module.CSF

    class Spy:
        def __init__(self):
            self._csf = real()
            self.params = self._csf.params

        def setPointCloud(self, xyz):
            self._csf.setPointCloud(xyz)

        def do_filtering(self, *args):
            seen.append(runtime.omp_get_max_threads())
            return self._csf.do_filtering(*args)

    monkeypatch.setattr(module, "CSF", Spy)
    xyz = np.random.default_rng(0).uniform(0, 10, (500, 3))
    thread = threading.Thread(target=CSF().ground_mask, args=(xyz,))
    thread.start()
    thread.join()
    assert seen == [1]


def test_csf_from_several_threads_gives_identical_classes():
    from concurrent.futures import ThreadPoolExecutor

    from forestseg.preprocessing import CSF

    cloud, _ = make_plot(seed=2, size=15.0, density=60, n_trees=5)
    csf = CSF()
    expected = csf.ground_mask(cloud.xyz)
    with ThreadPoolExecutor(4) as pool:
        masks = list(pool.map(csf.ground_mask, [cloud.xyz] * 8))
    assert all(np.array_equal(m, expected) for m in masks)


def test_sparse_tile_features_use_no_fake_points(monkeypatch):
    """A region where no point has 3 neighbours gets NaN features from the points it has, nothing added."""
    import forestseg.layers.vegetation as stages
    from forestseg.layers.vegetation import region_features

    sizes = []
    real = stages.compute_features

    def spy(xyz, *args, **kwargs):
        sizes.append(len(xyz))
        return real(xyz, *args, **kwargs)

    monkeypatch.setattr(stages, "compute_features", spy)
    xyz = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]])
    values = region_features(xyz, 1.0, ("planarity", "number_of_neighbors"), 1)
    assert sizes == [4]
    assert np.isnan(values["planarity"]).all() and values["number_of_neighbors"].tolist() == [1, 1, 1, 1]


# ----------------------------------------------------------------------------------------------- 2: tiles
TILED = ["--radius", "0.5", "--tile-size", "4", "--workers", "1", "-q", "--keep-work"]


def _values(path) -> dict:
    import laspy

    las = laspy.read(path)
    return {n: np.asarray(las[n]) for n in las.point_format.dimension_names}


def _assert_same_values(a, b):
    va, vb = _values(a), _values(b)
    assert list(va) == list(vb)
    for name in va:
        assert np.array_equal(va[name], vb[name], equal_nan=va[name].dtype.kind == "f"), name


@pytest.fixture(scope="module")
def clean_tiled(small_plot, tmp_path_factory):
    """The tiled features of the small plot from a clean run: what every interrupted run must end with."""
    out = tmp_path_factory.mktemp("clean") / "a.laz"
    assert main(["features", str(small_plot), "-o", str(out), *TILED]) == 0
    return out


def test_tiled_rerun_after_the_input_changed_recomputes(user_file, tmp_path, clean_tiled):
    out = tmp_path / "out" / "a.laz"
    assert main(["features", str(user_file), "-o", str(out), *TILED]) == 0
    # new z values, same point count and bounds (the extreme points keep theirs)
    cloud = io.read(user_file)
    z = cloud.xyz[:, 2]
    keep = (z == z.min()) | (z == z.max())
    cloud.xyz[~keep, 2] = z.min() + (z[~keep] - z.min()) * 0.5
    io.write(cloud, tmp_path / "changed.laz")
    os.replace(tmp_path / "changed.laz", user_file)
    assert main(["features", str(user_file), "-o", str(out), *TILED]) == 0
    fresh = tmp_path / "fresh" / "a.laz"
    assert main(["features", str(user_file), "-o", str(fresh), *TILED]) == 0
    _assert_same_values(out, fresh)


def test_a_second_run_on_the_same_outputs_stops_at_once(small_plot, tmp_path, capsys):
    from forestseg.stages import FeaturesStage
    from forestseg.engine.tiling import lock_work_folder, default_work_dir

    out = tmp_path / "a.laz"
    with lock_work_folder(default_work_dir(FeaturesStage(0.5), [out])):  # a run in progress on these outputs
        assert main(["features", str(small_plot), "-o", str(out), *TILED]) == 2
        assert "another forestseg run" in _one_error_line(capsys)
    assert not out.exists()
    # other outputs in the same folder have their own work folder: never shared, never mixed
    assert default_work_dir(FeaturesStage(0.5), [tmp_path / "b.laz"]) != default_work_dir(FeaturesStage(0.5), [out])


def test_work_folder_is_absolute_and_in_the_output_folder(tmp_path, monkeypatch):
    from forestseg.stages import FeaturesStage
    from forestseg.engine.tiling import default_work_dir

    monkeypatch.chdir(tmp_path)
    work = default_work_dir(FeaturesStage(0.5), ["rel/a.laz"])
    assert work.is_absolute() and work.parent == tmp_path / "rel"


@pytest.mark.parametrize("damage", ["manifest", "tile"])
def test_corrupt_manifest_or_truncated_tile_is_recomputed(damage, small_plot, tmp_path, clean_tiled, capsys):
    out = tmp_path / "a.laz"
    assert main(["features", str(small_plot), "-o", str(out), *TILED]) == 0
    (work,) = tmp_path.glob(".forestseg-features-*")
    if damage == "manifest":
        (work / "manifest.json").write_text('{"config": [1, 2')
    else:
        tile = sorted((work / "tiles").glob("*.npz"), key=lambda p: p.stat().st_size)[-1]
        tile.write_bytes(tile.read_bytes()[: tile.stat().st_size // 2])
    out.unlink()
    assert main(["features", str(small_plot), "-o", str(out), *TILED]) == 0
    assert "Traceback" not in capsys.readouterr().err
    _assert_same_values(out, clean_tiled)


@pytest.mark.parametrize("option, value", [("--workers", "-1"), ("--workers", "0"), ("--workers", "100000"),
                                           ("--tile-size", "0.001"), ("--buffer", "nan"),
                                           ("--scheduler", "foo")])
def test_tiling_options_refused_before_any_work(option, value, small_plot, tmp_path, capsys):
    args = ["features", str(small_plot), "-o", str(tmp_path / "a.laz"), "--radius", "0.5", "-q"]
    assert main([*args, option, value]) == 2
    line = _one_error_line(capsys)
    assert option.strip("-").replace("-", " ").split()[0] in line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_killed_tiled_run_then_rerun_equals_a_clean_run(signum, small_plot, tmp_path, clean_tiled):
    out = tmp_path / "a.laz"
    command = [sys.executable, "-c", _CLI, "features", str(small_plot), "-o", str(out), *TILED]
    env = {**os.environ, "PYTHONPATH": SRC}
    proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    # a moment of the run picked at random (seeded): after the first few finished tiles
    wait_for = int(np.random.default_rng(signum).integers(1, 4))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list(tmp_path.glob(".forestseg-features-*/tiles/*.npz"))) >= wait_for:
            break
        time.sleep(0.05)
    if signum == signal.SIGKILL:
        os.killpg(proc.pid, signum)  # the command and its Dask workers, as an OOM killer or `kill -9 -PGID`
    else:
        proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert b"Traceback" not in err
    assert main(["features", str(small_plot), "-o", str(out), *TILED]) == 0
    _assert_same_values(out, clean_tiled)
    assert _temporaries(tmp_path) == []


class KillWorkerOnce(FeaturesStage):
    """Kills its own worker process (SIGKILL by PID) on the first tile it runs while the marker exists."""

    PARAMS = FeaturesStage.PARAMS + (Param("marker", str, "", "while this file exists, the first tile kills its worker"),)

    def run(self, cloud, owned, core):
        if os.path.exists(self.marker):
            os.unlink(self.marker)
            os.kill(os.getpid(), signal.SIGKILL)
        return super().run(cloud, owned, core)


def test_a_dask_worker_killed_by_pid_mid_run(small_plot, tmp_path, clean_tiled):
    import cloudpickle

    from forestseg.engine.tiling import run_tiled

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    marker = tmp_path / "kill-now"
    marker.write_text("x")
    out = tmp_path / "a.laz"
    run_tiled(KillWorkerOnce(0.5, marker=str(marker)), [small_plot], [out], tile_size=4.0, workers=1, retries=2,
              quiet=True)
    assert not marker.exists()  # the worker was killed once
    _assert_same_values(out, clean_tiled)


# ----------------------------------------------------------------------------------------------- disk full
def test_full_disk_is_one_line_and_leaves_nothing(small_plot, tmp_path):
    mount = tmp_path / "small_disk"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        cloud, _ = make_plot(seed=1, size=30.0, density=100)
        big = io.write(cloud, tmp_path / "big.laz")
        env = {**os.environ, "PYTHONPATH": SRC}
        result = subprocess.run([sys.executable, "-m", "forestseg.cli", "voxelize", str(big), "-o",
                                 str(mount / "v.xyz"), "--size", "0.01", "-q"], env=env, capture_output=True,
                                text=True, timeout=300)
        assert result.returncode == 2
        err = result.stderr.strip().splitlines()
        assert len(err) == 1 and "No space left on device" in err[0], err
        assert list(mount.iterdir()) == []
    finally:
        subprocess.run(["umount", str(mount)], check=False)


# ----------------------------------------------------------------------------------------------- 3: headers
def _patched(source: Path, target: Path, offset: int, fmt: str, value) -> Path:
    import struct

    data = bytearray(source.read_bytes())
    struct.pack_into(fmt, data, offset, value)
    target.write_bytes(bytes(data))
    return target


@pytest.fixture(scope="module")
def las_and_laz(small_plot, tmp_path_factory):
    root = tmp_path_factory.mktemp("headers")
    cloud = io.read(small_plot)
    return io.write(cloud, root / "p.las"), io.write(cloud, root / "p.laz"), len(cloud)


@pytest.mark.parametrize("kind", ["las", "laz"])
def test_a_lying_point_count_is_refused(kind, las_and_laz, tmp_path, capsys):
    import laspy

    source = las_and_laz[0 if kind == "las" else 1]
    minor = laspy.open(source).header.version.minor
    offset = 247 if minor >= 4 else 107  # the point count the reader believes
    bad = _patched(source, tmp_path / f"lie.{kind}", offset, "<Q" if minor >= 4 else "<I", 1000)
    if minor >= 4:  # the legacy count too, as an editor would
        bad = _patched(bad, bad, 107, "<I", 1000)
    for command in (["voxelize", str(bad), "-o", str(tmp_path / "o.laz"), "--size", "1"],
                    ["features", str(bad), "-o", str(tmp_path / "t.laz"), *TILED]):
        assert main([*command, "-q"]) == 2
        assert "points" in _one_error_line(capsys)
    assert not (tmp_path / "o.laz").exists() and not (tmp_path / "t.laz").exists()


def test_zero_scale_is_refused(las_and_laz, tmp_path, capsys):
    bad = _patched(las_and_laz[1], tmp_path / "zero.laz", 131, "<d", 0.0)  # x scale factor
    assert main(["voxelize", str(bad), "-o", str(tmp_path / "o.laz"), "--size", "1", "-q"]) == 2
    assert "scale" in _one_error_line(capsys)


def test_damaged_laz_chunk_table_is_one_line_not_an_abort(tmp_path):
    """Flipped bytes in the chunk table once made lazrs panic (a BaseException, a traceback) or allocate
    without bound (exit 134): every byte of the table, and its offset, flipped in turn."""
    import struct

    import laspy

    from forestseg.core.errors import InputError

    cloud, _ = make_plot(seed=4, size=30.0, density=140)  # more than one 50 000-point chunk
    source = io.write(cloud, tmp_path / "multi.laz")
    data = source.read_bytes()
    start = laspy.open(source).header.offset_to_point_data
    table = struct.unpack_from("<q", data, start)[0]
    bad = tmp_path / "flip.laz"
    refused = 0
    for position in [*range(start, start + 8), *range(table, len(data))]:
        damaged = bytearray(data)
        damaged[position] ^= 0xFF
        bad.write_bytes(bytes(damaged))
        try:
            io.read(bad)
        except InputError:
            refused += 1
    assert refused >= len(data) - table  # nearly every flip is caught before lazrs decodes a chunk


@pytest.mark.parametrize("case", ["fewer_rows", "more_rows", "bad_count", "short_property", "huge_binary"])
def test_ply_header_checked_against_the_data(case, tmp_path, capsys):
    rows = "\n".join(f"{i} {i % 7} {i % 3}" for i in range(100)) + "\n"
    head = {"fewer_rows": "element vertex 500", "more_rows": "element vertex 50", "bad_count": "element vertex x",
            "short_property": "element vertex 100", "huge_binary": "element vertex 100000000000"}[case]
    fmt = "binary_little_endian 1.0" if case == "huge_binary" else "ascii 1.0"
    props = "property float x\nproperty float y\n" + ("property float\n" if case == "short_property"
                                                        else "property float z\n")
    path = tmp_path / "c.ply"
    path.write_text(f"ply\nformat {fmt}\n{head}\n{props}end_header\n{rows}")
    assert main(["voxelize", str(path), "-o", str(tmp_path / "o.laz"), "--size", "1", "-q"]) == 2
    assert "c.ply" in _one_error_line(capsys)


def test_npy_with_strings_or_sub_arrays_is_one_line(tmp_path, capsys):
    for name, array in [("s.npy", np.array([["a", "b", "c"]] * 5)),
                        ("sub.npy", np.zeros(5, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("v", "f8", (2,))])),
                        ("str_field.npy", np.zeros(5, dtype=[("x", "f8"), ("y", "f8"), ("z", "U3")]))]:
        np.save(tmp_path / name, array)
        assert main(["info", str(tmp_path / name)]) == 2
        assert name in _one_error_line(capsys)


# ----------------------------------------------------------------------------------------------- 4: limits
def test_csf_cloth_it_cannot_allocate_is_refused_not_an_abort(tmp_path):
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 1e6, 105), rng.uniform(0, 1e6, 105), rng.uniform(0, 5, 105)])
    path = tmp_path / "wide.xyz"
    np.savetxt(path, xyz)
    env = {**os.environ, "PYTHONPATH": SRC}
    for extra in ([], ["--cloth-resolution", "0.001"]):
        result = subprocess.run([sys.executable, "-m", "forestseg.cli", "ground", str(path), "-o",
                                 str(tmp_path / "g.laz"), "-q", *extra], env=env, capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 2, result.stderr[-300:]
        assert "cloth" in result.stderr and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("command", [["outliers", "--k", "30000"],
                                     ["outliers", "--method", "radius", "--radius", "1e6"],
                                     ["features", "--radius", "1000"]])
def test_runaway_neighbourhoods_are_refused_with_the_estimate(command, user_file, tmp_path, capsys, monkeypatch):
    import forestseg.features.geometric as features

    monkeypatch.setattr(features, "MAX_NEIGHBOR_PAIRS", 1e7)  # the small plot stands in for a large cloud
    assert main([command[0], str(user_file), "-o", str(tmp_path / "o.laz"), *command[1:], "-q"]) == 2
    line = _one_error_line(capsys)
    assert ("1000" in line) if "--k" in command else ("neighbours per point" in line)
    assert not (tmp_path / "o.laz").exists()


def test_feature_kernel_runs_in_interruptible_blocks(monkeypatch):
    """Signals are handled between compiled calls only: a large cloud must take several calls."""
    import forestseg.features.geometric as features

    calls = []
    real = features.feature_kernel

    def counting(*args):
        calls.append(len(args[7]) - 1)  # blocks in this call
        return real(*args)

    monkeypatch.setattr(features, "feature_kernel", counting)
    xyz = np.random.default_rng(0).uniform(0, 20, (400_000, 3))
    features.compute_features(xyz, 0.3, ["planarity"], n_jobs=1)
    assert len(calls) > 8


def test_tiny_raster_cell_is_refused_before_the_stages(user_file, tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text("[raster]\ncell = 0.0001\n")
    assert main(["run", str(user_file), "-o", str(tmp_path / "out"), "--config", str(config), "-q"]) == 2
    assert "raster.cell" in _one_error_line(capsys)
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------------------------- 6, 7
def test_evaluate_json_has_null_not_nan(tmp_path, capsys):
    import json

    cloud, stems = make_plot(seed=3, size=10.0, density=20, n_trees=2)
    prediction = io.write(cloud.with_fields(treeID=np.zeros(len(cloud), np.int32)), tmp_path / "p.laz")
    reference = tmp_path / "stems.csv"
    reference.write_text("x,y\n" + "\n".join(f"{x},{y}" for x, y in zip(stems["x"], stems["y"])) + "\n")
    assert main(["evaluate", str(prediction), "--reference", str(reference), "--positions"]) == 0
    text = capsys.readouterr().out
    assert "NaN" not in text
    report = json.loads(text)
    assert None in report.values()


def test_local_dask_cluster_listens_on_loopback_only(monkeypatch):
    import distributed

    from forestseg.engine import tiling

    seen = {}

    class Fake:
        def __init__(self, **kwargs):
            seen.update(kwargs)
            raise RuntimeError("stop here")

    monkeypatch.setattr(distributed, "LocalCluster", Fake)
    with pytest.raises(RuntimeError, match="stop here"):
        tiling.dask_client(1, None)
    assert seen["host"] == "127.0.0.1" and str(seen["dashboard_address"]).startswith("127.0.0.1")


def test_hostile_file_names_in_summary_and_settings(small_plot, tmp_path):
    import tomllib

    name = "a`<img src=x onerror=alert(1)>`\nb.laz"
    hostile = tmp_path / name
    hostile.write_bytes(small_plot.read_bytes())
    out = tmp_path / "layers"
    assert main(["layers", str(hostile), "-o", str(out), "--radius", "0.5", "--min-points", "10", "-q"]) == 0
    summary = (out / "summary.md").read_text()
    assert "<img" not in summary and "`<" not in summary
    settings = tomllib.loads((out / "layers.config.toml").read_text())
    assert name in json_dump(settings)
    voxels = tmp_path / "v.laz"
    assert main(["voxelize", str(hostile), "-o", str(voxels), "--size", "1", "-q"]) == 0
    assert tomllib.loads((tmp_path / "v.config.toml").read_text())["input"] == str(hostile)


def json_dump(value) -> str:
    import json

    return json.dumps(value, ensure_ascii=False).replace("\\n", "\n")


def test_a_fifo_as_config_is_refused_not_a_hang(user_file, tmp_path, capsys):
    fifo = tmp_path / "c.toml"
    os.mkfifo(fifo)
    assert main(["run", str(user_file), "-o", str(tmp_path / "out"), "--config", str(fifo), "-q"]) == 2
    assert "not a regular file" in _one_error_line(capsys)


@pytest.mark.parametrize("case", ["symlink_loop", "deep_toml", "long_toml_int"])
def test_parser_failures_are_one_line(case, user_file, tmp_path, capsys):
    if case == "symlink_loop":
        os.symlink(tmp_path / "loop.laz", tmp_path / "loop.laz")
        argv = ["features", str(tmp_path / "loop.laz"), str(user_file), "-o", str(tmp_path / "o"), "--radius", "1"]
    else:
        config = tmp_path / "c.toml"
        config.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n" if case == "deep_toml"
                          else "[raster]\ncell = " + "9" * 5000 + "\n")
        argv = ["run", str(user_file), "-o", str(tmp_path / "out"), "--config", str(config)]
    assert main([*argv, "-q"]) == 2
    _one_error_line(capsys)


def test_an_interrupt_that_lands_in_a_finaliser_is_raised_again(capsys):
    from forestseg.core.outputs import Terminated, signals_as_interrupts

    class Finalised:  # as a Dask future dropped while the run waits for its tiles
        def __del__(self):
            signal.raise_signal(signal.SIGTERM)  # its handler raises in here, where Python drops exceptions

    with pytest.raises(Terminated):
        with signals_as_interrupts():
            Finalised()
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                time.sleep(0.01)
    assert "Exception ignored" not in capsys.readouterr().err
