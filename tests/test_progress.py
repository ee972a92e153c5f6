"""One progress display (core/progress.py): bars on a terminal, sparse log lines off it; the run's summary."""
import logging
import os
import subprocess
import sys
import tomllib

import pytest

from forestseg import io
from forestseg.core import progress
from forestseg.testing.synth import make_plot


def test_off_a_terminal_steps_are_one_log_line_each(caplog, monkeypatch):
    """A line when a step ends, with its time: a command that fails in its first step prints its error alone."""
    import re

    monkeypatch.setattr(progress, "on_terminal", lambda stream=None: False)
    with caplog.at_level(logging.INFO, logger="forestseg.progress"):
        steps = progress.Progress(["read", "ground", "write"], quiet=False, label="run")
        steps.step("read")
        assert caplog.records == []  # nothing while the first step runs
        for name in ("ground", "write"):
            steps.step(name)
        steps.close()
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 3
    for message, (i, name) in zip(messages, enumerate(("read", "ground", "write"), 1)):
        assert re.fullmatch(rf"run: {name} done in \d+\.\d s \(step {i} of 3\)", message), message
    assert set(steps.timings) == {"read", "ground", "write"}
    assert steps.bar is None


@pytest.mark.parametrize("tiles", [[], ["--tile-size", "30"]], ids=["in-memory", "tiled"])
def test_a_run_that_fails_in_its_first_step_prints_its_error_alone(tiles, tmp_path, capsys):
    from forestseg.cli.main import main

    damaged = tmp_path / "damaged.laz"
    plot, _ = make_plot(seed=1, size=10.0, density=20)
    damaged.write_bytes(io.write(plot, tmp_path / "plot.laz").read_bytes()[:500])
    assert main(["run", str(damaged), "-o", str(tmp_path / "out"), *tiles]) == 2
    said = [line for line in capsys.readouterr().err.splitlines() if line.startswith("forestseg")]
    assert len(said) == 1 and said[0].startswith("forestseg run: error: ") and str(damaged) in said[0]


def test_off_a_terminal_a_long_loop_logs_at_most_every_30_s(caplog, monkeypatch):
    monkeypatch.setattr(progress, "on_terminal", lambda stream=None: False)
    clock = iter(range(0, 10_000, 4))  # each tick 4 s later: 100 items over ~400 s
    monkeypatch.setattr(progress.time, "perf_counter", lambda: float(next(clock)))
    with caplog.at_level(logging.INFO, logger="forestseg.progress"):
        for _ in progress.bar(range(100), desc="trees tiles", unit="tile", quiet=False):  # whatever -q said before
            pass
    lines = [r.getMessage() for r in caplog.records]
    assert 8 <= len(lines) <= 14, lines  # ~400 s / 30 s, not one per item
    assert lines[0].startswith("trees tiles: 8 of 100 tiles, ETA ") and all("\r" not in m for m in lines)


def test_quiet_says_nothing(caplog, monkeypatch):
    monkeypatch.setattr(progress, "on_terminal", lambda stream=None: False)
    with caplog.at_level(logging.INFO, logger="forestseg.progress"):
        steps = progress.Progress(["a"], quiet=True)
        steps.step("a")
        steps.close()
        list(progress.bar(range(3), quiet=True))
    assert caplog.records == []


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("progress")
    cloud, _ = make_plot(seed=4, size=20.0, density=30, platform="als")
    path = io.write(cloud, root / "plot.laz")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    result = subprocess.run([sys.executable, "-m", "forestseg", "run", str(path), "-o", str(root / "out"),
                             "--set", "trees.method=chm"], capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr
    return root, path, result, env


def test_a_logged_run_has_no_carriage_returns_and_a_summary(small_run):
    root, _, result, _ = small_run
    log = result.stderr  # a pipe, not a terminal
    assert "\r" not in log
    lines = log.splitlines()
    assert sum("(step " in line for line in lines) >= 5  # one line per stage
    summary = "\n".join(lines[-8:])
    for what in ("platform: als", "ground: ", "layer borders from the profiles: ", "wrote ", "stand.csv",
                 "trees.csv", "report.html"):
        assert what in summary, (what, summary)
    assert "borders 0.5, 2 m" not in log  # the detected borders, not the defaults
    import csv

    stand = next(csv.DictReader((root / "out" / "stand.csv").open()))
    assert 0.04 <= float(stand["area_ha"]) <= 0.053  # the occupied cells of the 20 m plot (crowns reach out)


def test_run_config_alone_reruns_the_listed_inputs(small_run):
    root, path, _, env = small_run
    result = subprocess.run([sys.executable, "-m", "forestseg", "run", "--config", str(root / "out" / "config.toml"),
                             "-o", str(root / "again"), "-q"], capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stderr
    again = tomllib.loads((root / "again" / "config.toml").read_text())
    assert again["inputs"] == [str(path.resolve())] and again["trees"]["method"] == "chm"
    assert (root / "again" / "stand.csv").read_text() == (root / "out" / "stand.csv").read_text()
    none = subprocess.run([sys.executable, "-m", "forestseg", "run", "-o", str(root / "none")], capture_output=True,
                          text=True, env=env, timeout=120)
    assert none.returncode == 2 and len(none.stderr.strip().splitlines()) == 1 and "no input" in none.stderr


def test_on_a_terminal_a_long_loop_is_a_bar_with_an_eta(tmp_path):
    pty = pytest.importorskip("pty")
    import fcntl
    import struct
    import termios

    main_fd, child_fd = pty.openpty()
    fcntl.ioctl(child_fd, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))  # a 120-column terminal
    script = ("import time\nfrom forestseg.core.progress import Progress, bar\n"
              "steps = Progress(['tiles'], label='run')\nsteps.step('tiles')\n"
              "for _ in bar(range(4), desc='trees tiles', unit='tile'): time.sleep(0.05)\nsteps.close()\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    child = subprocess.Popen([sys.executable, "-c", script], stdout=child_fd, stderr=child_fd, env=env,
                             close_fds=True)
    os.close(child_fd)
    out = b""
    while True:
        try:
            data = os.read(main_fd, 4096)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        out += data
    assert child.wait(timeout=60) == 0
    text = out.decode(errors="replace")
    assert "trees tiles: 100%" in text and "4/4 [00:00<00:00" in text, text  # rate and ETA
    assert "run: tiles" in text and "(step " not in text  # a bar, not log lines
