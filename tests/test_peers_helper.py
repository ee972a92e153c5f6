"""benchmarks/_peers.py: how the benchmark runs a peer segmenter in its own venv.

The real peers need their venvs (benchmarks/peers/setup.sh); here a stand-in runner, run by this
interpreter through the same machinery, checks the contract: order of points, 0 = no tree, ids 1..k, wall
time, the child's own peak memory, a clear error for a missing venv, a failing runner and a timeout.
"""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "benchmarks" / "peers"))

import _peers  # noqa: E402
from _runner_io import relabel  # noqa: E402

FAKE_RUNNER = '''
import sys, time
import numpy as np
from _runner_io import load_input, parse_args, relabel, save_output
args = parse_args("fake peer")
xyz, cls, hag = load_input(args.input)
mode = {mode!r}
if mode == "fail":
    print("fake peer: something broke", file=sys.stderr)
    sys.exit(3)
if mode == "hang":
    time.sleep(60)
if mode == "big":
    block = np.ones(300_000_000, dtype=np.uint8)  # 300 MB touched
raw = np.where(xyz[:, 0] > 0, 7, -1)  # one tree (id 7) right of x = 0, nothing on the left
raw[(cls == 2) if cls is not None else np.zeros(len(xyz), bool)] = -1
save_output(args.output, relabel(raw, invalid=-1), dict(retuned=args.retuned, has_hag=hag is not None))
'''


@pytest.fixture
def fake_peers(tmp_path, monkeypatch):
    """A 'venv' whose python is this interpreter, and stand-in runners for three modes."""
    venvs, runners = tmp_path / "venvs", tmp_path / "runners"
    (venvs / "fake" / "bin").mkdir(parents=True)
    os.symlink(sys.executable, venvs / "fake" / "bin" / "python")
    (venvs / "fake" / ".installed").touch()
    runners.mkdir()
    shutil.copy(ROOT / "benchmarks" / "peers" / "_runner_io.py", runners)
    for mode in ("ok", "big", "fail", "hang"):
        (runners / f"run_{mode}.py").write_text(FAKE_RUNNER.format(mode=mode))
    monkeypatch.setattr(_peers, "VENVS_DIR", venvs)
    monkeypatch.setattr(_peers, "PEERS_DIR", runners)
    monkeypatch.setattr(_peers, "PEERS", {
        "fake-ok": ("fake", "run_ok.py", False), "fake-big": ("fake", "run_big.py", False), "fake-retuned": ("fake", "run_ok.py", True),
        "fake-fail": ("fake", "run_fail.py", False), "fake-hang": ("fake", "run_hang.py", False),
        "missing": ("not-installed", "run_ok.py", False)})


def test_run_peer_keeps_point_order_and_labels(fake_peers):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-5, 5, size=(2000, 3))
    cls = np.where(rng.random(2000) < 0.1, 2, 1).astype(np.uint8)
    labels, seconds, peak, info = _peers.run_peer("fake-ok", xyz, classification=cls, hag=xyz[:, 2] + 5)
    expected = ((xyz[:, 0] > 0) & (cls != 2)).astype(np.int64)
    np.testing.assert_array_equal(labels, expected)
    assert labels.dtype == np.int64
    assert info["n_trees"] == 1 and info["has_hag"] and not info["retuned"]
    assert seconds > 0 and peak > 0


def test_peak_memory_is_each_childs_own(fake_peers):
    xyz = np.zeros((10, 3))
    _, _, big, _ = _peers.run_peer("fake-big", xyz)
    parent = np.ones(400_000_000, dtype=np.uint8)  # this process grows by 400 MB ...
    _, _, small, _ = _peers.run_peer("fake-ok", xyz)  # ... and neither that nor the earlier child shows here
    del parent
    assert big > 300e6
    assert small < 200e6


def test_retuned_name_passes_the_flag(fake_peers):
    _, _, _, info = _peers.run_peer("fake-retuned", np.zeros((5, 3)))
    assert info["retuned"] and not info["has_hag"] and info["n_trees"] == 0


def test_missing_venv_names_setup_script(fake_peers):
    assert "missing" not in _peers.available_peers()
    assert "fake-ok" in _peers.available_peers()
    with pytest.raises(_peers.PeerError, match="setup.sh"):
        _peers.run_peer("missing", np.zeros((5, 3)))
    with pytest.raises(_peers.PeerError, match="unknown peer"):
        _peers.run_peer("nope", np.zeros((5, 3)))


def test_failing_and_hanging_runners_raise(fake_peers):
    with pytest.raises(_peers.PeerError, match="something broke"):
        _peers.run_peer("fake-fail", np.zeros((5, 3)))
    with pytest.raises(_peers.PeerError, match="ran past 2 s"):
        _peers.run_peer("fake-hang", np.zeros((5, 3)), timeout=2)


def test_relabel_makes_consecutive_ids_and_zero_for_no_tree():
    raw = np.array([5, -1, 5, 100000, 3, -1, 0])
    np.testing.assert_array_equal(relabel(raw, invalid=-1), [3, 0, 3, 4, 2, 0, 1])
    np.testing.assert_array_equal(relabel(raw, invalid=0), [2, 0, 2, 3, 1, 0, 0])
