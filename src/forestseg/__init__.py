"""forestseg: individual trees and vegetation layers from forest LiDAR point clouds."""
from .core.cloud import PointCloud
from .core.errors import (EmptyCloudError, ForestsegError, InputError, InvalidParameterError,
                          MissingDimensionError, NoGroundError)
from .core.version import __version__
from .features.geometric import FEATURE_NAMES, PAPER_FEATURES, compute_features
from .io import iter_chunks, read, write
from .preprocessing import (CSF, RadiusOutliers, StatisticalOutliers, classify_ground, classify_outliers,
                            height_above_ground, normalize_height, voxel_downsample, voxelize)
from .evaluation.matching import match_instances, match_positions
from .testing.synth import make_plot
from .trees import CHMSegmenter, GAESegmenter, segment_trees


__all__ = [
    "PointCloud", "compute_features", "FEATURE_NAMES", "PAPER_FEATURES", "read", "write", "iter_chunks",
    "StatisticalOutliers", "RadiusOutliers", "classify_outliers", "CSF", "classify_ground",
    "height_above_ground", "normalize_height", "voxel_downsample", "voxelize", "make_plot",
    "segment_trees", "GAESegmenter", "CHMSegmenter", "match_positions", "match_instances",
    "ForestsegError", "InputError", "EmptyCloudError", "InvalidParameterError", "MissingDimensionError",
    "NoGroundError", "__version__",
]
