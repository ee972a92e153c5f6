"""A tiled run on a Dask scheduler and workers started by hand (loopback): killed workers, no workers."""
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

from forestseg import io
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
        for proc in reversed(self.procs):
            proc.terminate()
        for proc in self.procs:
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
