"""The primitives every layer stands on: the point cloud, the errors that exit 2, declared parameters
(:class:`Param`, :class:`Configurable`), outputs written all together or not at all."""
from .cloud import PointCloud
from .errors import (EmptyCloudError, ForestsegError, InputError, InvalidParameterError, MissingDimensionError,
                     NoGroundError)
from .params import AUTO, Configurable, Param

__all__ = ["PointCloud", "ForestsegError", "InputError", "EmptyCloudError", "InvalidParameterError",
           "MissingDimensionError", "NoGroundError", "Param", "Configurable", "AUTO"]
