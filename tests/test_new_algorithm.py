"""A new tree algorithm is one class and one registry line: it appears in the CLI, the TOML and the tiles."""
from __future__ import annotations

import tomllib

import numpy as np
import pytest

from forestseg import make_plot
from forestseg.products import config as _config
from forestseg import io
from forestseg.core.params import Configurable, Param
from forestseg.cli.main import main
from forestseg.trees import segment_trees


class GridSegmenter(Configurable):
    """Every vegetation point above `min_height` is the tree of its `grid_cell` square (a stand-in for a
    third-party method: what it computes does not matter here, only that the project carries it)."""

    PARAMS = (Param("grid_cell", float, 5.0, "side of the squares that are trees", unit="m", low=0, low_open=True),
              Param("min_height", float, 2.0, "lowest tree point", unit="m", low=0))
    family = "its"

    def lowest_tree_height(self) -> float:
        return float(self.min_height)

    def segment(self, ctx) -> np.ndarray:
        veg = ctx.vegetation(self.min_height)
        cell = np.floor(ctx.xyz[:, :2] / self.grid_cell).astype(np.int64)
        _, square = np.unique(cell, axis=0, return_inverse=True)
        return np.where(veg, square.ravel() + 1, 0)


@pytest.fixture
def registered(monkeypatch):
    monkeypatch.setitem(_config.TREE_METHODS, "grid", f"{__name__}:GridSegmenter")  # the one registry line


def _partition(labels):
    """The groups of points, whatever their numbering."""
    ids = np.asarray(labels)
    return {frozenset(np.flatnonzero(ids == i).tolist()) for i in np.unique(ids[ids > 0])}


def test_a_registered_class_runs_from_the_cli_the_toml_and_the_tiles(registered, tmp_path, capsys):
    cloud, _ = make_plot(seed=3, size=20.0, density=40.0, n_trees=4)
    path = io.write(cloud, tmp_path / "plot.laz")
    expected = _partition(segment_trees(io.read(path), GridSegmenter(grid_cell=10.0))[0]["treeID"])
    assert len(expected) >= 4  # the 10 m squares the 20 m plot and its crowns reach

    # the CLI: --method and the class's own flag, and its settings in the TOML next to the output
    assert main(["trees", str(path), "-o", str(tmp_path / "cli.laz"), "--method", "grid", "--grid-cell", "10",
                 "-q"]) == 0
    assert _partition(io.read(tmp_path / "cli.laz")["treeID"]) == expected
    settings = tomllib.loads((tmp_path / "cli.config.toml").read_text())
    assert settings["trees"]["method"] == "grid" and settings["trees"]["grid_cell"] == 10.0

    # the TOML of `run`: the method's keys are checked against its declaration, with file and line
    bad = tmp_path / "bad.toml"
    bad.write_text('[trees]\nmethod = "grid"\ngrid_cell = -1.0\n')
    capsys.readouterr()
    assert main(["run", str(path), "-o", str(tmp_path / "bad_run"), "--config", str(bad), "-q"]) == 2
    assert "bad.toml:3" in capsys.readouterr().err
    assert not (tmp_path / "bad_run").exists()

    # the tiles: the same stage protocol carries it (10 m tiles, aligned with its squares: the same trees)
    out = tmp_path / "tiled"
    assert main(["trees", str(path), "-o", str(out), "--method", "grid", "--grid-cell", "10", "--tile-size", "10",
                 "--workers", "1", "-q"]) == 0
    tiled = [p for p in out.iterdir() if p.suffix == ".laz"]
    assert len(tiled) == 1 and _partition(io.read(tiled[0])["treeID"]) == expected


def test_its_parameters_are_validated_like_the_shipped_ones(registered):
    from forestseg.core.errors import InvalidParameterError

    with pytest.raises(InvalidParameterError, match="grid_cell"):
        GridSegmenter(grid_cell=0.0)
    assert repr(GridSegmenter(grid_cell=2.0)) == "GridSegmenter(grid_cell=2.0)"
