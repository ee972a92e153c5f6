"""forestseg: individual trees and vegetation layers from forest LiDAR point clouds.

The public names are imported on first use (PEP 562): ``import forestseg`` and ``forestseg --help`` stay
light, and a name's module (numba, scipy, torch behind it) loads only when the name is used.
"""
from __future__ import annotations

import importlib

from .core.version import __version__

#: public name -> the module that defines it
_PUBLIC = {
    **dict.fromkeys(("PointCloud",), ".core.cloud"),
    **dict.fromkeys(("EmptyCloudError", "ForestsegError", "InputError", "InvalidParameterError",
                     "MissingDimensionError", "NoGroundError"), ".core.errors"),
    **dict.fromkeys(("FEATURE_NAMES", "PAPER_FEATURES", "compute_features"), ".features.geometric"),
    **dict.fromkeys(("iter_chunks", "read", "write"), ".io"),
    **dict.fromkeys(("CSF", "RadiusOutliers", "StatisticalOutliers", "classify_ground", "classify_outliers",
                     "height_above_ground", "normalize_height", "voxel_downsample", "voxelize"), ".preprocessing"),
    **dict.fromkeys(("match_instances", "match_positions"), ".evaluation.matching"),
    **dict.fromkeys(("make_plot",), ".testing.synth"),
    **dict.fromkeys(("CHMSegmenter", "GAESegmenter", "segment_trees"), ".trees"),
}

__all__ = [
    "PointCloud", "compute_features", "FEATURE_NAMES", "PAPER_FEATURES", "read", "write", "iter_chunks",
    "StatisticalOutliers", "RadiusOutliers", "classify_outliers", "CSF", "classify_ground",
    "height_above_ground", "normalize_height", "voxel_downsample", "voxelize", "make_plot",
    "segment_trees", "GAESegmenter", "CHMSegmenter", "match_positions", "match_instances",
    "ForestsegError", "InputError", "EmptyCloudError", "InvalidParameterError", "MissingDimensionError",
    "NoGroundError", "__version__",
]


def __getattr__(name: str):
    if name not in _PUBLIC:
        raise AttributeError(f"module 'forestseg' has no attribute {name!r}")
    value = getattr(importlib.import_module(_PUBLIC[name], __name__), name)
    globals()[name] = value  # the next access is a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))
