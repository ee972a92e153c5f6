import subprocess
import sys

import laspy
import numpy as np
import pytest

from forestseg import io
from forestseg.cli.main import main
from forestseg.testing.synth import make_plot, make_terrain


@pytest.fixture(scope="module")
def plot(tmp_path_factory):
    cloud, _ = make_plot(seed=3, density=60)
    path = tmp_path_factory.mktemp("plot") / "plot.laz"
    io.write(cloud, path)
    return path


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    good = io.write(make_plot(seed=1, density=20)[0], root / "good.laz").read_bytes()
    files = {
        "empty": root / "empty.laz",
        "not_a_cloud": root / "notes.laz",
        "truncated": root / "truncated.laz",
        "one_point": root / "one.xyz",
        "nan": root / "nan.xyz",
        "inf": root / "inf.csv",
    }
    files["empty"].write_bytes(b"")
    files["not_a_cloud"].write_text("these are field notes, not points\n")
    files["truncated"].write_bytes(good[: len(good) // 3])
    files["one_point"].write_text("1 2 3\n")
    files["nan"].write_text("1 2 3\nnan 2 3\n4 5 6\n")
    files["inf"].write_text("x,y,z\n1,2,3\n1,inf,3\n4,5,6\n")
    return files


COMMANDS = {
    "ground": [],
    "height": [],
    "outliers": [],
    "voxelize": ["--size", "0.5"],
    "features": ["--radius", "0.5"],
    "layers": ["--radius", "0.5"],
    "trees": ["--method", "chm"],
    "run": [],
    "view": [],
}


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", ["empty", "not_a_cloud", "truncated", "one_point", "nan", "inf"])
def test_bad_input_exit_2_one_line_no_output(command, case, bad_inputs, tmp_path, capsys):
    source = bad_inputs[case]
    out = tmp_path / ("out.html" if command == "view" else "out.laz" if command not in ("layers", "run") else "out")
    code = main([command, str(source), "-o", str(out), "-q", *COMMANDS[command]])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and source.name in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_no_ground_where_ground_is_needed(plot, tmp_path, capsys):
    cloud = io.read(plot)
    no_ground = io.write(cloud.with_fields(classification=np.ones(len(cloud), np.uint8)), tmp_path / "ng.laz")
    out = tmp_path / "h.laz"
    assert main(["height", str(no_ground), "-o", str(out), "-q"]) == 2
    assert "no ground points" in capsys.readouterr().err and not out.exists()


def test_unknown_field_and_feature_names(plot, tmp_path, capsys):
    assert main(["info", str(plot), "--field", "treeid_typo"]) == 2
    assert "no field 'treeid_typo'" in capsys.readouterr().err
    out = tmp_path / "f.laz"
    assert main(["features", str(plot), "-o", str(out), "--radius", "0.5", "--features", "planarity,flatness", "-q"]) == 2
    assert "flatness" in capsys.readouterr().err and not out.exists()


def test_ground_command_writes_classes_height_and_config(plot, tmp_path):
    out = tmp_path / "ground.laz"
    assert main(["ground", str(plot), "-o", str(out), "-q"]) == 0
    las = laspy.read(out)
    original = laspy.read(plot)
    assert set(np.unique(las.classification)) <= {1, 2, 7}
    assert las["HeightAboveGround"].dtype == np.float32
    truth, ground = original.classification == 2, las.classification == 2
    assert ground[truth].mean() > 0.98
    # what else is called ground lies near the true terrain: grass and stem feet within the class threshold
    # (0.5 m) of a cloth that itself rests a little high where it drapes over stems
    terrain = make_terrain(seed=3)
    above = np.abs(las.z - terrain(np.asarray(las.x), np.asarray(las.y)))[ground]
    assert np.percentile(above, 99.5) < 0.5 and above.max() < 1.0
    for name in ("X", "Y", "Z", "intensity", "treeID"):
        assert np.array_equal(np.asarray(las[name]), np.asarray(original[name]))
    config = (tmp_path / "ground.config.toml").read_text()
    assert 'command = "ground"' in config and "cloth_resolution = 1.0" in config


def test_outliers_and_voxelize_commands(plot, tmp_path):
    flagged = tmp_path / "flag.laz"
    assert main(["outliers", str(plot), "-o", str(flagged), "-q"]) == 0
    assert (laspy.read(flagged).classification == 7).any()
    dropped = tmp_path / "drop.laz"
    assert main(["outliers", str(plot), "-o", str(dropped), "--method", "radius", "--action", "drop", "-q"]) == 0
    assert len(laspy.read(dropped).points) < len(laspy.read(plot).points)
    voxels = tmp_path / "vox.laz"
    assert main(["voxelize", str(plot), "-o", str(voxels), "--size", "1.0", "-q"]) == 0
    assert laspy.read(voxels)["n_points"].sum() == len(laspy.read(plot).points)


def test_synth_and_demo_through_the_console_script(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "forestseg.cli", *a], capture_output=True, text=True)
    result = run("synth", "-o", str(tmp_path / "p.laz"), "--seed", "2", "--density", "30", "-q")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "p_stems.csv").read_text().startswith("treeID,x,y")
    result = run("demo", "-o", str(tmp_path / "demo"), "-q")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str(tmp_path / "demo" / "report.html")
    from forestseg.products.run import OUTPUT_FILES

    for name in OUTPUT_FILES:
        assert (tmp_path / "demo" / name).exists(), name
    assert "Evaluation" in (tmp_path / "demo" / "report.html").read_text()


def test_unknown_option_exits_2(capsys):
    with pytest.raises(SystemExit) as info:
        main(["ground", "x.laz"])
    assert info.value.code == 2


def test_trees_and_evaluate_commands(tmp_path, capsys):
    import json

    cloud, stems = make_plot(seed=7, density=40)
    source = io.write(cloud.with_fields(truth=cloud["treeID"]), tmp_path / "plot.laz")
    from forestseg.testing.synth import write_stems_csv

    stems_csv = write_stems_csv(stems, tmp_path / "stems.csv")
    out, table = tmp_path / "trees.laz", tmp_path / "trees.csv"
    assert main(["trees", str(source), "-o", str(out), "--method", "chm", "--trees-csv", str(table), "-q"]) == 0
    las = laspy.read(out)
    assert las["treeID"].dtype == np.int32 and las["HeightAboveGround"].dtype == np.float32
    assert np.array_equal(las["truth"], cloud["treeID"])  # every input field kept
    rows = table.read_text().splitlines()
    assert rows[0] == ("treeID,stem_x,stem_y,apex_x,apex_y,apex_z,height_m,dbh_cm,crown_base_height_m,crown_area_m2,"
                       "crown_diameter_m,n_points")  # units in the names, stem and apex positions
    assert len(rows) - 1 == len(np.unique(las["treeID"])) - 1
    assert "nan" not in table.read_text()  # no DBH from an airborne-like view is an empty cell
    capsys.readouterr()
    assert main(["evaluate", str(out), "--reference", str(out), "--reference-field", "treeID"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["f1"] == 1.0 and same["coverage"] == 1.0
    assert main(["evaluate", str(out), "--reference", str(stems_csv)]) == 0
    by_position = json.loads(capsys.readouterr().out)
    assert by_position["method"] == "positions" and by_position["tp"] + by_position["fn"] == len(stems["treeID"])
    assert main(["evaluate", str(table), "--reference", str(stems_csv)]) == 0  # the tree table the command wrote
    by_table = json.loads(capsys.readouterr().out)
    assert {k: by_table[k] for k in ("tp", "fp", "fn")} == {k: by_position[k] for k in ("tp", "fp", "fn")}
    assert main(["evaluate", str(table), "--reference", str(source), "--reference-field", "treeID"]) == 2
    assert "a list of trees is scored against stem positions" in capsys.readouterr().err
    assert main(["evaluate", str(out), "--reference", str(source), "--reference-field", "nope"]) == 2
    assert "no field 'nope'" in capsys.readouterr().err


def test_evaluate_checks_its_plot_circle_before_reading(tmp_path, capsys):
    missing = str(tmp_path / "missing.laz")
    assert main(["evaluate", missing, "--reference", str(tmp_path / "stems.csv"), "--plot-radius", "10"]) == 2
    assert "needs both --plot-center and --plot-radius" in capsys.readouterr().err
    assert main(["evaluate", missing, "--reference", missing, "--reference-field", "treeID", "--plot-center", "0,0",
                 "--plot-radius", "10"]) == 2
    assert "apply to position matching" in capsys.readouterr().err


def test_global_options_anywhere_and_python_dash_m(plot, tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "forestseg", *a], capture_output=True, text=True)
    log = tmp_path / "log.txt"
    cloud = io.read(plot)  # without its true treeID, which trees would keep as treeID_input with a warning
    plot = io.write(cloud.__class__(cloud.xyz, {k: v for k, v in cloud.attrs.items() if k != "treeID"}, cloud.header),
                    tmp_path / "plot.laz")
    result = run("-q", "--log-file", str(log), "trees", str(plot), "-o", str(tmp_path / "t.laz"), "--method", "chm")
    assert result.returncode == 0, result.stderr
    assert result.stdout == "" and result.stderr == ""  # -q before the command is honoured
    result = run("outliers", str(plot), "-o", str(tmp_path / "o.laz"), "-q")
    assert result.returncode == 0 and result.stdout == ""
    result = run("--debug", "info", str(tmp_path / "missing.laz"))
    assert result.returncode != 0 and "Traceback" in result.stderr  # --debug before the command shows it


def test_options_checked_before_reading(tmp_path, capsys):
    missing = tmp_path / "never_read.laz"  # not there: a bad option must be reported first
    for argv, word in ((["features", str(missing), "-o", str(tmp_path / "f.laz"), "--radius", "-1"], "--radius"),
                       (["layers", str(missing), "-o", str(tmp_path / "l"), "--radius", "1", "--heights", "2,1"], "--heights"),
                       (["outliers", str(missing), "-o", str(tmp_path / "o.laz"), "--method", "statistical",
                         "--radius", "1"], "--radius"),
                       (["run", str(missing), "-o", str(tmp_path / "r"), "--set", "features.radius=-1"], "features.radius"),
                       (["ground", str(missing), "-o", str(tmp_path / "g.laz"), "--iterations", "2.5"], "--iterations")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert word in err and "never_read" not in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []


def test_info_reads_like_pdal_summary(capsys):
    from _data import shared_data

    source = shared_data("lidR", "MixedConifer.laz")
    assert main(["info", str(source)]) == 0
    out = capsys.readouterr().out
    assert "EPSG:26912" in out and "LAS 1.2, point format 1" in out and "3812921.09" in out
    assert "2 ground 5820" in out and "points/m2" in out and "1.79769e+308" not in out
    assert "treeID" in out and "extra bytes" in out and "max 205" in out


def test_evaluate_counts_trees_without_no_data(capsys):
    import json

    from _data import shared_data

    source = shared_data("lidR", "MixedConifer.laz")
    assert main(["evaluate", str(source), "--reference", str(source), "--reference-field", "treeID"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["tp"] == 205 and "Warning" not in captured.err


def test_demo_refuses_a_non_empty_folder(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("mine")
    assert main(["demo", "-o", str(tmp_path), "-q"]) == 2
    assert "--overwrite" in capsys.readouterr().err and (tmp_path / "keep.txt").read_text() == "mine"


def test_every_help_has_an_example(capsys):
    from forestseg.cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    for name, p in sub.items():
        assert "example:" in (p.epilog or "") and f"forestseg {name}" in p.epilog, name
        for action in p._actions:
            if action.dest in ("input", "output"):
                assert action.help, (name, action.dest)


def test_tiled_work_folder_removed_after_success_unless_kept(plot, tmp_path, capsys):
    out = tmp_path / "t.laz"
    assert main(["trees", str(plot), "-o", str(out), "--method", "chm", "--tile-size", "15", "--workers", "1"]) == 0
    assert not list(tmp_path.glob(".forestseg-trees*"))
    assert " trees, " in capsys.readouterr().out  # the closing line counts the trees
    kept = tmp_path / "kept"
    assert main(["features", str(plot), "-o", str(kept / "f.laz"), "--radius", "0.5", "--tile-size", "15",
                 "--workers", "1", "--keep-work", "-q"]) == 0
    assert len(list(kept.glob(".forestseg-features-*/manifest.json"))) == 1


def test_tiled_trees_command_writes_the_table_of_the_trees_in_its_clouds(plot, tmp_path, capsys):
    import csv

    out, table = tmp_path / "t.laz", tmp_path / "t.csv"
    assert main(["trees", str(plot), "-o", str(out), "--method", "chm", "--tile-size", "15", "--workers", "1",
                 "--trees-csv", str(table), "-q"]) == 0
    las = laspy.read(out)
    ids, height = np.asarray(las["treeID"]), np.asarray(las["HeightAboveGround"], np.float64)
    found, counts = np.unique(ids[ids > 0], return_counts=True)
    rows = list(csv.DictReader(table.open()))
    assert [int(r["treeID"]) for r in rows] == found.tolist()  # every tree of the clouds, once, in id order
    assert [int(r["n_points"]) for r in rows] == counts.tolist()
    tallest = np.maximum.reduceat(height[ids > 0][np.argsort(ids[ids > 0], kind="stable")],
                                  np.r_[0, np.cumsum(counts)[:-1]])
    np.testing.assert_allclose([float(r["height_m"]) for r in rows], tallest, atol=0.006)


def test_every_command_writes_settings_that_run_accepts(plot, tmp_path):
    import tomllib

    from forestseg.products.config import load_config

    commands = {
        "ground": (["ground", str(plot), "-o", str(tmp_path / "g.laz")], tmp_path / "g.config.toml"),
        "height": (["height", str(tmp_path / "g.laz"), "-o", str(tmp_path / "h.laz")], tmp_path / "h.config.toml"),
        "outliers": (["outliers", str(plot), "-o", str(tmp_path / "o.laz")], tmp_path / "o.config.toml"),
        "voxelize": (["voxelize", str(plot), "-o", str(tmp_path / "v.laz"), "--voxel-size", "1"], tmp_path / "v.config.toml"),
        "features": (["features", str(plot), "-o", str(tmp_path / "f.laz"), "--radius", "0.7"], tmp_path / "f.config.toml"),
        "layers": (["layers", str(plot), "-o", str(tmp_path / "l"), "--radius", "0.7", "--min-points", "50"],
                   tmp_path / "l" / "layers.config.toml"),
        "trees": (["trees", str(plot), "-o", str(tmp_path / "t.laz"), "--method", "chm", "--th-seed", "0.4"],
                  tmp_path / "t.config.toml"),
        "synth": (["synth", "-o", str(tmp_path / "s.laz"), "--density", "20"], tmp_path / "s.config.toml"),
    }
    for name, (argv, settings) in commands.items():
        assert main([*argv, "-q"]) == 0, name
        data = tomllib.loads(settings.read_text())
        assert data["forestseg_version"] and data["command"] == name
        for key in ("input", "output"):
            if key in data:
                assert data[key].startswith("/") and ".tmp" not in data[key], (name, data[key])
        config, given = load_config(settings)  # `run --config` takes it
        if name == "features":
            assert config["features"]["radius"] == 0.7
        if name == "layers":
            assert config["layers"]["min_points"] == 50 and config["features"]["radius"] == 0.7
        if name == "trees":
            assert config["trees"]["method"] == "chm" and config["trees"]["th_seed"] == 0.4


@pytest.mark.parametrize("option", [["--workers", "1.5"], ["--workers", "0"], ["--tile-size", "-3"],
                                    ["--buffer", "nan"], ["--scheduler", "localhost"]])
def test_tiling_options_are_checked_before_reading_in_one_line(option, plot, tmp_path, capsys):
    """argparse would print its usage block; a declared option is one line, like every other bad value."""
    out = tmp_path / "out"
    assert main(["run", str(plot), "-o", str(out), "-q", *option]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and option[0].lstrip("-").replace("-", "_")[:5] in err.replace("-", "_")
    assert not out.exists()
