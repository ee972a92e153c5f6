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
