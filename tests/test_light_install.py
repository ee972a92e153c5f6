"""A light install and a fast command line: torch is the optional extra ``forestseg[gae]``, and importing
forestseg or printing any command's help loads none of the heavy libraries."""
import subprocess
import sys

import pytest

HEAVY = ("scipy", "numba", "torch", "torch_geometric", "dask", "distributed", "matplotlib", "rasterio", "laspy",
         "pyproj")
COMMANDS = ("run", "trees", "features", "layers", "ground", "height", "evaluate", "outliers", "voxelize", "synth",
            "info", "config", "view", "demo")


def _loaded_after(code: str) -> list[str]:
    probe = (f"import sys\n{code}\n"
             f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return [m for m in (done.stdout.strip().splitlines() or [""])[-1].split(",") if m]


def test_import_forestseg_loads_no_heavy_library():
    assert _loaded_after("import forestseg") == []


def test_a_public_name_loads_its_module_on_first_use():
    assert _loaded_after("import forestseg; forestseg.PointCloud; forestseg.read") == []
    assert "numba" not in _loaded_after("import forestseg; forestseg.compute_features")  # compiled at first call
    assert "scipy" in _loaded_after("import forestseg, numpy as np; "
                                    "forestseg.match_positions(np.zeros((1, 2)), ref_xy=np.zeros((1, 2)))")
    with pytest.raises(AttributeError):
        import forestseg

        forestseg.no_such_name  # noqa: B018


def test_every_help_builds_without_heavy_libraries():
    code = ("import contextlib, io\nfrom forestseg.cli.main import main\n"
            f"for command in ((),) + tuple((c,) for c in {COMMANDS!r}):\n"
            "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
            "        main([*command, '--help'])")
    assert _loaded_after(code) == []


def test_the_default_tree_method_runs_without_torch(synthetic_plot):
    """With torch unimportable, the default GAE preset segments; paper and learned refuse in one line."""
    code = ("import sys\nsys.modules['torch'] = None\nsys.modules['torch_geometric'] = None\n"
            "from forestseg.testing.synth import make_plot\nfrom forestseg.trees import GAESegmenter, segment_trees\n"
            "from forestseg.core.errors import InvalidParameterError\n"
            "cloud, _ = make_plot(seed=3, size=12.0, density=40, n_trees=4)\n"
            "_, table = segment_trees(cloud, GAESegmenter())\nprint('trees', len(table['treeID']))\n"
            "for preset in ('paper', 'learned'):\n"
            "    try:\n        GAESegmenter(preset=preset)\n    except InvalidParameterError as error:\n"
            "        print('refused', error)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    lines = done.stdout.strip().splitlines()
    assert int(lines[0].split()[1]) >= 3
    assert len(lines) == 3 and all(line.startswith("refused") and 'pip install "forestseg[gae]"' in line
                                   for line in lines[1:])


def test_the_cli_refuses_the_learned_preset_without_torch(tmp_path, synthetic_plot):
    from forestseg import io

    path = io.write(synthetic_plot[0], tmp_path / "plot.laz")
    code = ("import sys\nsys.modules['torch'] = None\nfrom forestseg.cli.main import main\n"
            f"sys.exit(main(['trees', {str(path)!r}, '-o', {str(tmp_path / 'out.laz')!r}, '--preset', 'learned', "
            "'-q']))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "forestseg[gae]" in done.stderr
    assert not (tmp_path / "out.laz").exists()


def test_the_dev_extra_pulls_the_gae_extra():
    import tomllib
    from pathlib import Path

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith("torch") for d in project["dependencies"])
    extras = project["optional-dependencies"]
    assert extras["gae"] == ["torch==2.13.0", "torch-geometric>=2.5"]
    assert "forestseg[gae]" in extras["dev"]
