"""Every bound on runaway work, in one place: what no run can mean, refused up front with the estimate.

Each bound is a unit mistake or a typo long before it is a real job (a radius in km given in m, a cell of
1 mm over 10 km). The modules that do the work check them where the work is sized (so every command and
the Python API get the same refusal): the declared options through :class:`~forestseg.core.params.Param`
(``high=``; every length in metres is at most :data:`MAX_LENGTH`), the grids through :func:`check_grid`.
"""
from __future__ import annotations

from .errors import InvalidParameterError

MAX_LENGTH = 1e6  # m: any length option (radius, cell, voxel, cloth spacing); 1000 km is no forest plot
MAX_K = 1000  # neighbours per point or graph node (outliers, the graph of the GAE method)
MAX_EPOCHS = 100_000  # training epochs of the graph autoencoder (the paper: 250)
MAX_CHANNELS = 4096  # width of a GCN layer
MAX_NEIGHBOR_PAIRS = 2e10  # all points' radius neighbourhoods together (features, radius outliers): hours
MAX_RASTER_CELLS = 200_000_000  # CHM / DTM grids: 1.6 GB of float64 each
MAX_CLOTH_CELLS = 25_000_000  # CSF's cloth: about 5 GB in the C++ library; larger extents are tiled instead
MAX_SLICES = 10_000_000  # height or vertical slices of the layer tables
MAX_TILES = 100_000  # tiles of a tiled run (a tile size in km for m)
MAX_WORKERS_PER_CORE = 4  # local Dask workers: more oversubscribes any machine


def check_grid(rows: float, cols: float, cell: float, what: str) -> None:
    """Refuse a grid of more than :data:`MAX_RASTER_CELLS` cells before it is allocated."""
    cells = float(rows) * float(cols)
    if not cells <= MAX_RASTER_CELLS:
        raise InvalidParameterError(f"{what}: a cell of {cell:g} m makes a grid of {float(cols):.6g} x "
                                    f"{float(rows):.6g} = {cells:.3g} cells (at most {MAX_RASTER_CELLS:.3g}); "
                                    "use a larger cell")
