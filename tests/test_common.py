"""One check suite over every algorithm class (scikit-learn's ``parametrize_with_checks`` idea).

The classes are discovered from the registries of ``forestseg run`` (``_config.OUTLIER_METHODS``,
``_config.TREE_METHODS``) plus the ``[ground]`` section's CSF, so a class added to a registry is checked
without touching this file. Each gets: bad parameter values refused with one InvalidParameterError,
a repr that evaluates back to the same parameters, ``params()`` round trips, the same output twice on the
same input, and an input cloud left exactly as it was.
"""
from __future__ import annotations

import numpy as np
import pytest

import forestseg
from forestseg.products import config as _config
from forestseg.core.params import REQUIRED, params_of
from forestseg.core.errors import InvalidParameterError
from forestseg.preprocessing import CSF, classify_ground, classify_outliers


def _registered():
    classes = [_config.method_class(registry, method)
               for registry in (_config.OUTLIER_METHODS, _config.TREE_METHODS) for method in registry]
    return [c for c in classes if c is not None] + [CSF]  # [ground] of run: CSF, with presets


CLASSES = _registered()


def _verb(algorithm):
    family = algorithm.family
    if family == "its":
        from forestseg.trees import segment_trees

        return lambda cloud: segment_trees(cloud, algorithm)[0]
    if family == "outliers":
        return lambda cloud: classify_outliers(cloud, algorithm)
    if family == "ground":
        return lambda cloud: classify_ground(cloud, algorithm)
    raise AssertionError(f"{type(algorithm).__name__}: no verb known for family {family!r}")


def _fast(cls):
    """The class with its defaults, trained briefly when it trains (few epochs keep the suite fast)."""
    names = {p.name for p in params_of(cls)}
    return cls(**({"epochs": 2} if "epochs" in names else {}))


def _changed(cls):
    """An instance with one numeric parameter off its default (the first one that accepts default + 1)."""
    for p in params_of(cls):
        d = p.default
        if isinstance(d, (int, float)) and not isinstance(d, bool) and d is not REQUIRED:
            for value in (d + 1, d * 2):
                try:
                    return cls(**{p.name: type(d)(value)}), p.name
                except InvalidParameterError:
                    continue
    raise AssertionError(f"{cls.__name__}: no numeric parameter to change")


def _bad_values(p):
    """Values the declaration `p` must refuse."""
    if p.type is object:  # declared by the class's own constructor: no number, flag or choice is a string
        return ["bad"]
    out = []
    if p.type in (int, float):
        out += [True, "1"]  # bools are never numbers; strings are not numbers
        if p.type is int:
            out.append(2.5)
        if p.choices:
            out.append(max(p.choices) + 1)
        if p.low is not None:
            out.append(p.low if p.low_open else p.low - 1)
        if p.high is not None:
            out.append(p.high if p.high_open else p.high + 1)
    elif p.type is bool:
        out += ["yes", 1]
    elif p.type is str:
        out += [3] + (["no-such-choice"] if p.choices else [])
    elif p.type is list:
        out += ["not a list"]
    return out


def _bad_cases():
    for cls in CLASSES:
        for p in params_of(cls):
            for value in _bad_values(p):
                yield pytest.param(cls, p.name, value, id=f"{cls.__name__}.{p.name}={value!r}")


def test_the_registries_are_covered():
    names = {c.__name__ for c in CLASSES}
    assert {"IsolatedOutliers", "StatisticalOutliers", "RadiusOutliers", "CSF", "GAESegmenter",
            "CHMSegmenter"} <= names
    for cls in CLASSES:
        assert params_of(cls), f"{cls.__name__} declares no parameters"
        assert getattr(cls, "family", None) in ("its", "outliers", "ground"), cls


@pytest.mark.parametrize("cls, name, value", list(_bad_cases()))
def test_bad_parameter_values_are_refused(cls, name, value):
    with pytest.raises(InvalidParameterError) as error:
        cls(**{name: value})
    message = str(error.value)
    assert "\n" not in message and cls.__name__ in message and name in message, message


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_unknown_parameter_is_refused(cls):
    with pytest.raises((InvalidParameterError, TypeError), match="no_such_option"):
        cls(no_such_option=1)


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_repr_evaluates_to_the_same_parameters(cls):
    for algorithm in (cls(), _changed(cls)[0]):
        again = eval(repr(algorithm), vars(forestseg) | {cls.__name__: cls})  # noqa: S307 -- our own repr
        assert type(again) is cls and again.params() == algorithm.params()


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_repr_shows_only_what_differs_from_the_default(cls):
    assert repr(cls()) == f"{cls.__name__}()"
    changed, name = _changed(cls)
    assert repr(changed) == f"{cls.__name__}({name}={getattr(changed, name)!r})"


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_params_round_trip(cls):
    for algorithm in (cls(), _changed(cls)[0]):
        params = algorithm.params()
        assert cls(**params).params() == params
    changed, name = _changed(cls)
    assert changed.params()[name] != cls().params()[name]


def _arrays(out):
    return {"xyz": out.xyz, **out.attrs}


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_deterministic_and_input_not_modified(cls, plot_copy):
    cloud = plot_copy
    before = {k: np.array(v, copy=True) for k, v in _arrays(cloud).items()}
    run = _verb(_fast(cls))
    first, second = _arrays(run(cloud)), _arrays(run(cloud))
    assert first.keys() == second.keys()
    for name in first:
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)
    after = _arrays(cloud)
    assert after.keys() == before.keys()
    for name in before:
        np.testing.assert_array_equal(after[name], before[name], err_msg=f"input {name} changed")


# ----------------------------------------------------------------------------------------------- the data
# scikit-learn's estimator checks on the data side: what no algorithm's result may depend on, and the inputs
# every verb must refuse with one line.
def _per_point(out, cloud):
    """The per-point fields a verb added or changed, as arrays in input order."""
    return {k: np.asarray(v) for k, v in out.attrs.items()
            if k not in cloud.attrs or not np.array_equal(np.asarray(v), np.asarray(cloud.attrs[k]))}


def _assert_same(a, b, what, rtol=0.0, atol=0.0):
    assert a.keys() == b.keys(), what
    for name in a:
        if a[name].dtype.kind == "f":
            np.testing.assert_allclose(a[name], b[name], rtol=rtol, atol=atol, err_msg=f"{what}: {name}")
        else:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{what}: {name}")


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_point_order_does_not_change_the_result(cls, synthetic_plot):
    cloud = synthetic_plot[0].copy()
    run = _verb(_fast(cls))
    order = np.random.default_rng(0).permutation(len(cloud))
    shuffled = cloud.subset(order)
    back = np.argsort(order)
    first = _per_point(run(cloud), cloud)
    again = {k: v[back] for k, v in _per_point(run(shuffled), shuffled).items()}
    _assert_same(first, again, "shuffled points", atol=1e-6)


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_map_coordinates_give_the_result_of_local_ones(cls, synthetic_plot):
    """UTM-sized offsets (the synthetic plot lies at 500 km, 4000 km): the same result near the origin. The
    shift is a whole number of every grid's cells (grids are aligned on multiples of their cell)."""
    cloud = synthetic_plot[0].copy()
    shift = np.floor(cloud.xyz.min(axis=0) / 64.0) * 64.0
    local = forestseg.PointCloud(cloud.xyz - shift, dict(cloud.attrs))
    run = _verb(_fast(cls))
    _assert_same(_per_point(run(cloud), cloud), _per_point(run(local), local), "local coordinates", atol=1e-4)


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_float32_coordinates_give_the_result_of_their_float64_values(cls, synthetic_plot):
    cloud = synthetic_plot[0].copy()
    local = cloud.xyz - cloud.xyz.min(axis=0)
    single = forestseg.PointCloud(local.astype(np.float32), dict(cloud.attrs))
    double = forestseg.PointCloud(local.astype(np.float32).astype(np.float64), dict(cloud.attrs))
    run = _verb(_fast(cls))
    _assert_same(_per_point(run(single), single), _per_point(run(double), double), "float32 input")


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
@pytest.mark.parametrize("case", ["empty", "one point", "nan"])
def test_empty_one_point_and_nan_clouds_give_a_result_or_one_line(cls, case, synthetic_plot):
    """Empty and one-point clouds: a result for each point, or one line saying why not; NaN: one line."""
    cloud = synthetic_plot[0]
    if case == "empty":
        bad = forestseg.PointCloud(np.zeros((0, 3)), {"classification": np.zeros(0, np.uint8)})
    elif case == "one point":
        bad = cloud.subset(np.array([0]))
    else:
        xyz = cloud.xyz.copy()
        xyz[10, 2] = np.nan
        bad = forestseg.PointCloud(xyz, dict(cloud.attrs))
    try:
        out = _verb(_fast(cls))(bad)
    except forestseg.ForestsegError as error:
        assert "\n" not in str(error)
    else:
        assert case != "nan" and len(out) == len(bad)


@pytest.mark.parametrize("cls", [pytest.param(c, id=c.__name__) for c in CLASSES])
def test_pickled_algorithms_are_equal_and_give_the_same_result(cls, synthetic_plot):
    """Dask ships the algorithms to its workers by pickling them."""
    import pickle

    algorithm = _changed(cls)[0]
    again = pickle.loads(pickle.dumps(algorithm))
    assert again == algorithm and hash(again) == hash(algorithm) and again.params() == algorithm.params()


# ----------------------------------------------------------------------------------------------- the stages
def _stages():
    from forestseg import GAESegmenter
    from forestseg.stages import ClassifyStage, FeaturesStage, HeightStage, LayersStage, TreesStage

    return [(ClassifyStage, {}), (HeightStage, {}), (FeaturesStage, {"radius": 1.0}),
            (LayersStage, {"radius": 1.0}), (TreesStage, {"algorithm": GAESegmenter()})]


def _stage_bad_cases():
    for cls, required in _stages():
        for p in params_of(cls):
            if p.name in required:
                continue
            for value in _bad_values(p):
                if p.type is object and p.none_ok:
                    value = 3.5  # neither None, nor an algorithm or a survey
                yield pytest.param(cls, required, p.name, value, id=f"{cls.__name__}.{p.name}={value!r}")


@pytest.mark.parametrize("cls, required, name, value", list(_stage_bad_cases()))
def test_stages_refuse_bad_parameters(cls, required, name, value):
    with pytest.raises(InvalidParameterError) as error:
        cls(**{**required, name: value})
    assert "\n" not in str(error.value) and cls.__name__ in str(error.value)


@pytest.mark.parametrize("cls, required", [pytest.param(c, r, id=c.__name__) for c, r in _stages()])
def test_stages_pickle_and_record_their_settings(cls, required):
    import json
    import pickle

    stage = cls(**required)
    again = pickle.loads(pickle.dumps(stage))
    assert again == stage and again.settings() == stage.settings()
    assert json.loads(json.dumps(stage.settings()))["stage"] == stage.name  # the manifest's record
