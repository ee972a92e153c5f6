"""Parameters declared once (forestseg.core.params) and the run configuration built from them
(forestseg.products.config)."""
import tomllib

import pytest

from forestseg import CSF, InvalidParameterError, RadiusOutliers, StatisticalOutliers
from forestseg.io.settings import to_toml
from forestseg.products.config import SECTIONS, default_config, key_lines, load_config, markdown, section_params
from forestseg.core.params import Param, check_values, params_of
from forestseg.cli.main import build_parser, main
from forestseg.preprocessing import IsolatedOutliers

CLASSES = [CSF, StatisticalOutliers, RadiusOutliers, IsolatedOutliers]


@pytest.mark.parametrize("cls, kwargs, words", [
    (CSF, {"cloth_resolution": True}, ["CSF", "cloth_resolution", ">= 0.01", "True"]),
    (CSF, {"iterations": 2.5}, ["CSF", "iterations", "integer", "2.5"]),
    (CSF, {"rigidness": 4}, ["rigidness", "1, 2, 3", "4"]),
    (StatisticalOutliers, {"k": True}, ["StatisticalOutliers", "k", "integer >= 1", "True"]),
    (RadiusOutliers, {"radius": float("nan")}, ["RadiusOutliers", "radius", "nan"]),
    (IsolatedOutliers, {"min_distance": -1.0}, ["IsolatedOutliers", "min_distance", ">= 0", "-1.0"]),
    (CSF, {"cloth_resolutoin": 1.0}, ["unknown parameter", "cloth_resolutoin"]),
])
def test_one_error_names_owner_parameter_range_and_value(cls, kwargs, words):
    with pytest.raises(InvalidParameterError) as info:
        cls(**kwargs)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize("cls", CLASSES)
def test_params_round_trip_repr_and_immutability(cls):
    default = cls()
    assert repr(default) == f"{cls.__name__}()"  # only values that differ from the default are shown
    first = cls.PARAMS[0]
    changed = default.replace(**{first.name: first.default * 2 if first.type in (int, float) and first.default
                                 else 2 if first.choices is None else first.choices[-1]})
    assert changed != default and cls(**changed.params()) == changed and hash(cls(**changed.params())) == hash(changed)
    assert repr(changed).count("=") == 1 and first.name in repr(changed)
    import pickle

    assert pickle.loads(pickle.dumps(changed)) == changed  # Dask sends algorithms to its workers
    with pytest.raises(AttributeError):
        setattr(default, first.name, first.default)


def test_presets_are_overrides_of_the_defaults():
    assert CSF.preset("default") == CSF()
    flat = CSF.preset("flat")
    assert {k for k, v in flat.params().items() if v != CSF().params()[k]} == set(CSF.PRESETS["flat"])
    assert CSF.preset("steep", class_threshold=2.0).class_threshold == 2.0
    with pytest.raises(InvalidParameterError, match="unknown preset 'hilly'"):
        CSF.preset("hilly")


def test_check_values_fills_defaults_and_bools_are_not_numbers():
    params = (Param("n", int, 3, low=1), Param("x", float, 0.5, low=0, low_open=True), Param("on", bool, True))
    assert check_values("t", params, {"x": 2}) == {"n": 3, "x": 2.0, "on": True}
    for bad in ({"n": True}, {"x": False}, {"on": 1}, {"x": 0.0}):
        with pytest.raises(InvalidParameterError):
            check_values("t", params, bad)


def test_every_declared_parameter_is_a_cli_flag_and_in_the_docs():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    flags = {name: {o for a in p._actions for o in a.option_strings} for name, p in sub.items()}
    for p in CSF.PARAMS:
        assert p.flag in flags["ground"], p.name
    for cls in (StatisticalOutliers, RadiusOutliers, IsolatedOutliers):
        for p in cls.PARAMS:
            assert p.flag in flags["outliers"], p.name
    docs = markdown()
    for section in SECTIONS:
        assert f"[{section}]" in docs
        for p in section_params(section):
            assert f"`{p.name}`" in docs, (section, p.name)


def test_default_config_is_valid_toml_without_empty_strings(capsys):
    assert main(["config", "--default"]) == 0
    text = capsys.readouterr().out
    assert tomllib.loads(text) == default_config() and '""' not in text
    assert main(["config", "--markdown"]) == 0
    assert "| `cloth_resolution` |" in capsys.readouterr().out


def test_none_is_left_out_not_written_as_empty_string():
    text = to_toml({"trees": {"window": None, "k": 3}, "inputs": ["/a.laz"]})
    assert tomllib.loads(text) == {"inputs": ["/a.laz"], "trees": {"k": 3}}


@pytest.mark.parametrize("text, where, words", [
    ("[features]\nradius = -1.0\n", ":2:", ["radius", "> 0", "-1.0"]),
    ("[trees]\nmethod = 'magic'\n", ":2:", ["method", "'gae'", "'magic'"]),
    ("# comment\ntrees.method = 'magic'\n", ":2:", ["method", "'magic'"]),
    ("[ground]\npreset = 'flat'\n\n[layers]\nwidth = 0.5\nheights.low = 1\n", ":6:", ["heights"]),
    ("[outliers]\nmethod = 'radius'\nk = 8\n", ":3:", ["unknown key 'k'", "outliers.method=radius"]),
    ("[trees]\nmethod = 'chm'\nresolution = -2.0\n", ":3:", ["resolution"]),
    ("[run]\nplatform = 'satellite'\n", ":2:", ["platform", "'als'"]),
])
def test_config_errors_name_file_line_and_key(tmp_path, text, where, words):
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(InvalidParameterError) as info:
        load_config(path)
    message = str(info.value)
    assert message.startswith(f"{path}{where}"), message
    for word in words:
        assert word in message


@pytest.mark.parametrize("sets, hint", [
    (["trees.min_height=5"], "unknown key 'min_height' in trees.method=gae; did you mean 'min_tree_height'?"),
    (["trees.method=chm", "trees.epochs=5"], "unknown key 'epochs' in trees.method=chm; it is a key of "
                                             "trees.method=gae (known: "),
    (["layers.widht=1"], "unknown key 'widht' in [layers]; did you mean 'width'? (known: "),
    (["trees.foo=1"], "unknown key 'foo' in trees.method=gae (known: "),
])
def test_an_unknown_key_says_what_it_was_likely_meant_to_be(sets, hint):
    with pytest.raises(InvalidParameterError) as info:
        load_config(sets=sets)
    assert hint in str(info.value)


def test_set_overrides_the_file_and_names_itself(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[layers]\nmin_points = 50\n")
    config, given = load_config(path, ["layers.min_points=100", "trees.method=chm", "ground.slope_smooth=false"])
    assert config["layers"]["min_points"] == 100 and config["trees"]["method"] == "chm"
    assert config["ground"]["slope_smooth"] is False and ("layers", "min_points") in given
    assert "resolution" in config["trees"] and "epochs" not in config["trees"]  # the chm class's keys
    for sets, words in ((["features.radius=-1"], ["--set features.radius:", "-1"]),
                        (["trees.epochs"], ["section.key=value"]),
                        (["nosuch.key=1"], ["unknown section [nosuch]"])):
        with pytest.raises(InvalidParameterError) as info:
            load_config(None, sets)
        for word in words:
            assert word in str(info.value)


def test_ground_preset_resolves_keys_not_given():
    config, _ = load_config(None, ["ground.preset=flat", "ground.slope_smooth=true"])
    ground = config["ground"]
    assert ground["cloth_resolution"] == 0.5 and ground["rigidness"] == 3 and ground["slope_smooth"] is True


def test_key_lines_follow_tables_and_dotted_keys():
    lines = key_lines("a = 1\n[b]\nc.d = 2\n\n[e.f]\ng = 3\n")
    assert lines[("a",)] == 1 and lines[("b", "c", "d")] == 3 and lines[("b", "c")] == 3
    assert lines[("e", "f", "g")] == 6 and lines[("e", "f")] == 5


def test_tree_classes_params_come_from_the_registry():
    from forestseg.trees import CHMSegmenter

    names = [p.name for p in params_of(CHMSegmenter)]
    assert names[:2] == ["resolution", "min_height"]
    assert [p.name for p in section_params("trees", "chm")][1:] == names


def test_a_step_switched_off_is_false_in_the_api_the_toml_and_the_cli(tmp_path):
    from forestseg.trees import GAESegmenter

    p = Param("max_edge_length", float, None, low=0, low_open=True, none_ok=True, off_ok=True)
    assert p.check(False) is False and p.check(None) is None and p.check(2) == 2.0
    with pytest.raises(InvalidParameterError, match="a number > 0 or false or none, got True"):
        p.check(True)  # True is no length
    off = GAESegmenter(max_edge_length=False, understory_height=False)
    assert off.config()["max_edge_length"] is None and off.config()["understory_height"] is None
    assert GAESegmenter(**off.params()).config() == off.config()  # round trip: False, not None (the preset's)
    path = tmp_path / "c.toml"
    path.write_text("[trees]\nunderstory_height = false\nmax_edge_length = 0.8\n")
    config, _ = load_config(path, ["trees.max_edge_length=off"])
    assert config["trees"]["understory_height"] is False and config["trees"]["max_edge_length"] is False
    path.write_text("[trees]\nmax_edge_length = true\n")
    with pytest.raises(InvalidParameterError, match=":2:.*max_edge_length"):
        load_config(path)
    args = build_parser().parse_args(["trees", "in.laz", "-o", "out.laz", "--understory-height", "false"])
    assert args.understory_height is False
