"""A tiled run (a stage, and `forestseg run`) on a Dask scheduler and workers started by hand (loopback): killed
workers, no workers."""
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import laspy
import numpy as np
import pytest

from forestseg import PointCloud, io
from forestseg.cli.main import main
from forestseg.core.params import Param
from forestseg.stages import FeaturesStage
from forestseg.testing.synth import make_plot
from forestseg.engine.tiling import TileError, run_tiled

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def plot_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cluster")
    cloud, _ = make_plot(seed=8, size=20.0, density=30, n_trees=5)
    west = cloud.xyz[:, 0] < np.median(cloud.xyz[:, 0])
    return [io.write(cloud.subset(west), root / "w.laz"), io.write(cloud.subset(~west), root / "e.laz")]


@pytest.fixture(scope="module")
def undisturbed(plot_files, tmp_path_factory):
    outputs = [tmp_path_factory.mktemp("undisturbed") / p.name for p in plot_files]
    run_tiled(FeaturesStage(0.6), plot_files, outputs, tile_size=5.0, workers=1, quiet=True)
    return outputs


class Cluster:
    """`dask scheduler` and `dask worker` processes on the loopback interface, as a user starts them."""

    def __init__(self):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.address = f"tcp://127.0.0.1:{port}"
        # the scheduler and the workers import this module's stage, as a user's own code must be importable
        path = os.pathsep.join(p for p in (str(Path(__file__).parent), os.environ.get("PYTHONPATH")) if p)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path}
        self.procs = [self._start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")]

    def _start(self, *args):
        return subprocess.Popen([str(BIN / "dask"), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=self.env)

    def add_workers(self, n, *options):
        from distributed import Client

        with Client(self.address, timeout="30s") as client:
            before = len(client.scheduler_info()["workers"])
            for _ in range(n):
                self.procs.append(self._start("worker", self.address, "--nthreads", "1", "--no-dashboard", *options))
            client.wait_for_workers(before + n, timeout=60)

    def close(self):
        # the workers first, while the scheduler still answers their goodbye (else each waits for it: 8 s)
        for group in (self.procs[1:], self.procs[:1]):
            for proc in group:
                proc.terminate()
            for proc in group:
                proc.wait(timeout=30)


@pytest.fixture
def cluster():
    c = Cluster()
    try:
        yield c
    finally:
        c.close()


class KillOnce(FeaturesStage):
    """Kills its worker process by PID on the first tile it runs while the marker exists; logs every tile."""

    PARAMS = FeaturesStage.PARAMS + (Param("marker", str, "", "while this file exists, the first tile kills its worker"),
                                     Param("log", str, "", "the file each tile's core is appended to"))

    def run(self, cloud, owned, core):
        with open(self.log, "a") as handle:
            handle.write(f"{core[0]!r}_{core[1]!r}\n")
        if os.path.exists(self.marker):
            os.unlink(self.marker)
            os.kill(os.getpid(), signal.SIGKILL)
        return super().run(cloud, owned, core)


def _assert_same(outputs, reference):
    for out, ref in zip(outputs, reference):
        a, b = laspy.read(out), laspy.read(ref)
        assert list(a.point_format.dimension_names) == list(b.point_format.dimension_names)
        for name in b.point_format.dimension_names:
            assert np.array_equal(np.asarray(a[name]), np.asarray(b[name]), equal_nan=True), name


def _stage(tmp_path):
    marker = tmp_path / "kill-now"
    marker.write_text("x")
    return KillOnce(0.6, marker=str(marker), log=str(tmp_path / "tiles.log")), marker


def test_a_worker_killed_by_pid_costs_only_its_tile(plot_files, undisturbed, cluster, tmp_path):
    cluster.add_workers(2)  # with their nannies, as `dask worker` starts them: the killed one comes back
    stage, marker = _stage(tmp_path)
    outputs = [tmp_path / "out" / p.name for p in plot_files]
    summary = run_tiled(stage, plot_files, outputs, tile_size=5.0, scheduler=cluster.address, quiet=True)
    assert not marker.exists()
    _assert_same(outputs, undisturbed)
    runs = (tmp_path / "tiles.log").read_text().split()
    assert len(runs) == len(set(runs)) + 1  # one tile run twice (the one its worker died in), every other once
    assert summary["read_amplification"] == 1.0  # no input decompressed again


def test_a_scheduler_that_lost_every_worker_stops_with_one_line_then_resumes(plot_files, undisturbed, cluster,
                                                                             tmp_path, capsys):
    cluster.add_workers(1, "--no-nanny")  # killed, it stays dead: the scheduler has no worker left
    stage, marker = _stage(tmp_path)
    outputs = [tmp_path / "out" / p.name for p in plot_files]
    start = time.monotonic()
    with pytest.raises(TileError, match=r"no worker for 3 s with \d+ tasks left"):
        run_tiled(stage, plot_files, outputs, tile_size=5.0, scheduler=cluster.address, quiet=True,
                  worker_timeout=3, work_dir=tmp_path / "work")
    assert time.monotonic() - start < 60
    assert not any(o.exists() for o in outputs)
    cluster.add_workers(1)
    run_tiled(stage, plot_files, outputs, tile_size=5.0, scheduler=cluster.address, quiet=True,
              work_dir=tmp_path / "work")
    _assert_same(outputs, undisturbed)


def test_no_worker_on_the_command_line_is_exit_2_and_one_line(plot_files, cluster, tmp_path, capsys):
    code = main(["features", *map(str, plot_files), "-o", str(tmp_path / "out"), "--radius", "0.6",
                 "--scheduler", cluster.address, "--worker-timeout", "2", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "no worker for 2 s" in err[0]
    assert not list((tmp_path / "out").glob("*.laz"))


# `forestseg run` over tiles on the same kind of cluster: the README's recipe, compared by its written outputs
# only (clouds/NAME, trees.csv, stand.csv, chm.tif, config.toml), not by how the run computes them.

RUN_TILE = 7.0  # the plot spans about 17 m each way: 3 x 3 tiles


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cluster_run")
    cloud, _ = make_plot(seed=8, size=14.0, density=30, n_trees=4)
    cloud = PointCloud(cloud.xyz, {k: v for k, v in cloud.attrs.items() if k != "treeID"})  # as from a scanner
    west = cloud.xyz[:, 0] < np.median(cloud.xyz[:, 0])
    return [io.write(cloud.subset(west), root / "w.laz"), io.write(cloud.subset(~west), root / "e.laz")]


def _run_args(files, out, *tiling):
    return ["run", *map(str, files), "-o", str(out), "--tile-size", str(RUN_TILE), *tiling, "-q"]


@pytest.fixture(scope="module")
def local_run(run_files, tmp_path_factory):
    out = tmp_path_factory.mktemp("local_run") / "results"
    assert main(_run_args(run_files, out, "--workers", "1")) == 0
    return out


def _grid(path):
    import rasterio

    with rasterio.open(path) as src:
        return src.read(), src.transform, src.crs


def _assert_same_run(out, ref):
    names = sorted(p.name for p in (ref / "clouds").glob("*.laz"))
    assert names == ["e.laz", "w.laz"]
    assert sorted(p.name for p in (out / "clouds").glob("*.laz")) == names
    for name in names:
        a, b = laspy.read(out / "clouds" / name), laspy.read(ref / "clouds" / name)
        assert list(a.point_format.dimension_names) == list(b.point_format.dimension_names)
        for field in ("treeID", "forestseg_class", "HeightAboveGround", "layer", "density_class"):
            assert field in b.point_format.dimension_names, field
        for field in b.point_format.dimension_names:  # the tree ids too: the same tiling numbers them the same
            assert np.array_equal(np.asarray(a[field]), np.asarray(b[field]), equal_nan=True), (name, field)
    for table in ("trees.csv", "stand.csv"):
        assert (out / table).read_text() == (ref / table).read_text(), table
    (a, ta, ca), (b, tb, cb) = _grid(out / "chm.tif"), _grid(ref / "chm.tif")
    assert np.array_equal(a, b, equal_nan=True) and ta == tb and ca == cb
    mine, theirs = (tomllib.loads((d / "config.toml").read_text()) for d in (out, ref))
    tiling, ref_tiling = mine.pop("tiling"), theirs.pop("tiling")
    assert mine == theirs  # the inputs, every setting and the derived values
    for key in ("tile_size", "buffer", "tiles"):
        assert tiling[key] == ref_tiling[key], key
    assert ref_tiling["tiles"] >= 4


def _forestseg(cluster, files, out):
    return subprocess.Popen([str(BIN / "forestseg"), *_run_args(files, out, "--scheduler", cluster.address)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=cluster.env)


def test_run_on_a_hand_started_cluster_equals_the_local_run(run_files, local_run, cluster, tmp_path):
    cluster.add_workers(2)
    out = tmp_path / "results"
    assert main(_run_args(run_files, out, "--scheduler", cluster.address)) == 0
    _assert_same_run(out, local_run)
    assert tomllib.loads((out / "config.toml").read_text())["tiling"]["scheduler"] == cluster.address


def test_run_with_a_worker_killed_by_pid_mid_run_equals_the_undisturbed_run(run_files, local_run, cluster,
                                                                            tmp_path):
    from distributed import Client

    cluster.add_workers(2, "--no-nanny")  # the killed worker stays dead: the run ends on the other one
    out = tmp_path / "results"
    with Client(cluster.address, timeout="30s") as client:
        pids = client.run(os.getpid)
        assert sorted(pids.values()) == sorted(p.pid for p in cluster.procs[1:])
        victim = min(pids)
        proc = _forestseg(cluster, run_files, out)
        try:
            # killed while it runs a task, once the first tasks of the run (files indexed, tiles) have finished
            deadline, killed = time.monotonic() + 120, False
            while proc.poll() is None and time.monotonic() < deadline:
                done = sum(client.run(lambda dask_worker: dask_worker.state.executed_count).values())
                if done >= 4 and client.processing(workers=[victim])[victim]:
                    os.kill(pids[victim], signal.SIGKILL)
                    killed = True
                    break
                time.sleep(0.05)
            _, stderr = proc.communicate(timeout=180)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert killed, "the run ended before a worker could be killed"
        assert proc.returncode == 0, stderr
        assert {p.pid: p for p in cluster.procs}[pids[victim]].wait(timeout=30) == -signal.SIGKILL
        assert list(client.scheduler_info()["workers"]) == [a for a in pids if a != victim]
    _assert_same_run(out, local_run)
