"""Fixtures shared by the test modules: one small synthetic plot, and the shared (not versioned) data."""
from __future__ import annotations

import os

# Scipy's Delaunay (the TIN behind every DTM and height) makes one small LAPACK call per triangle; OpenBLAS's
# threads make each a hand-over between busy cores: 2-16 s instead of 0.02 s per TIN on a loaded machine, the
# same numbers. Set before numpy or scipy load OpenBLAS; subprocesses inherit it. (OpenMP is left alone: the
# CSF tests check its pin.)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402

if sys.version_info < (3, 11):  # the tests read TOML with tomllib; on 3.10 it is tomli (forestseg's fallback too)
    import tomli  # noqa: E402

    sys.modules.setdefault("tomllib", tomli)

import pytest  # noqa: E402

from _data import shared_data


@pytest.fixture(scope="session")
def synthetic_plot():
    """``(cloud, stems)``: a 12 m plantation plot of 4 trees, about 5 700 points, classes 2 / 1 / 7 and the
    true ``treeID`` (seeded: the same arrays on every run). Tests must not modify it; ``plot_copy`` gives
    a private copy."""
    from forestseg.testing.synth import make_plot

    cloud, stems = make_plot(seed=3, size=12.0, density=40, n_trees=4)
    cloud.xyz.setflags(write=False)  # a test that writes into the shared plot fails at once
    for values in cloud.attrs.values():
        values.setflags(write=False)
    return cloud, stems


@pytest.fixture
def plot_copy(synthetic_plot):
    """A writable copy of the synthetic plot's cloud."""
    return synthetic_plot[0].copy()


@pytest.fixture(scope="session")
def shared():
    """``shared("lidR", "MixedConifer.laz")``: the path of a shared data file, or skip the test."""
    return shared_data

