import tomllib

import laspy
import numpy as np
import pytest

from forestseg import PointCloud, io
from forestseg._config import default_config, load_config
from forestseg.cli import main
from forestseg.pipeline import OUTPUT_FILES
from forestseg.synth import make_plot


def test_default_config_round_trips(capsys):
    assert main(["config", "--default"]) == 0
    text = capsys.readouterr().out
    assert tomllib.loads(text) == default_config()
    assert load_config(None)[0]["trees"]["method"] == "gae"


@pytest.mark.parametrize("text, message", [
    ("[ground]\nrigidness = 2\n\n[trees]\nmethod = 'chm'\nepochs = 3\n", r":6: unknown key 'epochs' in trees.method=chm"),
    ("[ground]\nrigidness = 'soft'\n", r":2: \[ground\] rigidness must be one of 1, 2, 3, got 'soft'"),
    ("[grund]\nrigidness = 2\n", r":1: unknown section \[grund\]"),
    ("[ground\n", "not valid TOML"),
])
def test_bad_config_names_key_and_line(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(Exception, match=message):
        load_config(path)


@pytest.fixture(scope="module")
def small_plot(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    cloud, stems = make_plot(seed=4, density=40)
    attrs = {k: v for k, v in cloud.attrs.items() if k != "treeID"}
    plot = io.write(PointCloud(cloud.xyz, attrs), root / "plot.laz")
    reference = io.write(cloud, root / "reference.laz")
    config = root / "chm.toml"
    config.write_text("[trees]\nmethod = \"chm\"\n\n[layers]\nmin_points = 200\n")
    return plot, reference, config


def test_run_writes_every_product_and_refuses_to_overwrite(small_plot, tmp_path, capsys):
    plot, reference, config = small_plot
    out = tmp_path / "out"
    assert main(["run", str(plot), "-o", str(out), "--config", str(config), "--reference", str(reference), "-q"]) == 0
    for name in OUTPUT_FILES + ("layers.csv", "height_slices.csv", "vertical_slices.csv", "profile.png"):
        assert (out / name).exists(), name
    las = laspy.read(out / "cloud.laz")
    assert set(np.unique(las.classification)) <= {2, 3, 4, 5, 7, 1}
    for name in ("HeightAboveGround", "treeID", "layer", "planarity"):
        assert name in las.point_format.dimension_names, name
    resolved = tomllib.loads((out / "config.toml").read_text())
    assert resolved["trees"]["method"] == "chm" and "forestseg_version" in resolved
    capsys.readouterr()
    assert main(["run", str(plot), "-o", str(out), "--config", str(config), "-q"]) == 2
    assert "another run's results" in capsys.readouterr().err


def test_run_with_a_broken_config_leaves_nothing(small_plot, tmp_path, capsys):
    plot, _, _ = small_plot
    bad = tmp_path / "bad.toml"
    bad.write_text("[features]\nradius = \"big\"\n")
    out = tmp_path / "never"
    assert main(["run", str(plot), "-o", str(out), "--config", str(bad), "-q"]) == 2
    err = capsys.readouterr().err
    assert "radius" in err and ":2:" in err and not out.exists()


def test_view_command(small_plot, tmp_path, capsys):
    plot, _, _ = small_plot
    out = tmp_path / "view.html"
    assert main(["view", str(plot), "-o", str(out), "--color-by", "intensity", "-q"]) == 0
    html = out.read_text()
    assert "<canvas" in html and "Content-Security-Policy" in html and "https://" not in html
    assert main(["view", str(plot), "-o", str(tmp_path / "v2.html"), "--color-by", "colour"]) == 2
    assert "no field 'colour'" in capsys.readouterr().err and not (tmp_path / "v2.html").exists()
