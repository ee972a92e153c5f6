"""Per-point geometric features in a sphere, CloudCompare's definitions (:mod:`.geometric`)."""
from .geometric import (FEATURE_DTYPE, FEATURE_NAMES, FEATURES_PARAMS, PAPER_FEATURES, compute_features,
                        feature_names, written_features)

__all__ = ["compute_features", "feature_names", "FEATURE_NAMES", "PAPER_FEATURES", "FEATURES_PARAMS", "FEATURE_DTYPE",
           "written_features"]
