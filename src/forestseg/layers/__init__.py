"""The vegetation-layer paper: height and vertical slice profiles, low / medium / high layers, density
classes, their tables and figures (:mod:`.vegetation`)."""
from .vegetation import LAYERS_PARAMS, LayersResult, LayerStats, vegetation_layers, write_outputs

__all__ = ["vegetation_layers", "LayersResult", "LayerStats", "LAYERS_PARAMS", "write_outputs"]
