"""forestseg: individual trees and vegetation layers from forest LiDAR point clouds."""
from .cloud import PointCloud
from .errors import (EmptyCloudError, ForestsegError, InputError, InvalidParameterError, MissingDimensionError,
                     NoGroundError)
from .features import FEATURE_NAMES, PAPER_FEATURES, compute_features
from .io import iter_chunks, read, write
from .preprocessing import (CSF, RadiusOutliers, StatisticalOutliers, classify_ground, classify_outliers,
                            height_above_ground, normalize_height, voxel_downsample, voxelize)
from .evaluation import match_instances, match_positions
from .synth import make_plot
from .trees import CHMSegmenter, GAESegmenter, segment_trees

try:  # one version string: the package metadata's (pyproject.toml)
    from importlib.metadata import PackageNotFoundError, version as _version

    __version__ = _version("forestseg")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = [
    "PointCloud", "compute_features", "FEATURE_NAMES", "PAPER_FEATURES", "read", "write", "iter_chunks",
    "StatisticalOutliers", "RadiusOutliers", "classify_outliers", "CSF", "classify_ground",
    "height_above_ground", "normalize_height", "voxel_downsample", "voxelize", "make_plot",
    "segment_trees", "GAESegmenter", "CHMSegmenter", "match_positions", "match_instances",
    "ForestsegError", "InputError", "EmptyCloudError", "InvalidParameterError", "MissingDimensionError",
    "NoGroundError", "__version__",
]
