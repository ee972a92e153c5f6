"""The stage protocol: one piece of per-point work that runs on a whole cloud or on a tile with its buffer.

A stage is an object with

* ``name``: a short word (tile task keys, work folders, messages);
* ``fields``: the point fields it reads besides xyz (those the inputs have are read);
* ``buffer``: the margin (m) around a tile whose points it needs so that the points the tile owns get the
  values an untiled run gives them;
* ``id_fields``: the output fields whose values are ids (> 0) to make unique across tiles;
* ``run(cloud, owned, core) -> TileOutput``: ``cloud`` is a region (the tile and its buffer, or everything),
  ``owned`` marks the points the region owns, ``core`` is the owned rectangle ``(x0, y0, x1, y1)``
  (half-open; infinite for a single region); the result names the points it reports (by index into the
  region, at least the owned ones), their values and a priority per reported point (lower wins when several
  tiles report the same point; ties go to the first tile in key order);
* ``settings()``: the settings that make its results, as JSON-able values (recorded in the tiles' manifest).

:func:`forestseg.engine.tiling.run_tiled` runs a stage over tiles on Dask; :func:`run_whole` runs it on one cloud as a
single region covering everything, so the in-memory run and the tiles share the code of each stage.
:class:`Chain` runs several stages on one region (each sees the values of the ones before it, on every point of
the region); its buffer is the sum of theirs. ``forestseg run`` over tiles runs :class:`ClassifyStage`,
:class:`HeightStage`, :class:`LayersStage` and :class:`TreesStage` inside one stage
(:class:`forestseg.products.tiled.RunTileStage`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..core.cloud import PointCloud
from ..core.params import Configurable


@runtime_checkable
class Stage(Protocol):
    """What :func:`run_whole`, :class:`Chain` and the tiled engine need of a stage (see the module docstring)."""

    name: str
    fields: tuple
    id_fields: tuple

    @property
    def buffer(self) -> float: ...

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> "TileOutput": ...

    def settings(self) -> dict: ...


class ConfigurableStage(Configurable):
    """Base of the stages: parameters declared once (``PARAMS``: checked, frozen, picklable for Dask,
    ``params()``, ``replace()``), and :meth:`settings` derived from them."""

    name = ""
    fields: tuple = ()
    id_fields: tuple = ()

    def settings(self) -> dict:
        return {"stage": self.name, **{k: _record(v) for k, v in self.params().items()}}


def _record(value):
    """A parameter value as the manifest records it: algorithms by class and parameters, the survey by its
    decisions."""
    if isinstance(value, Configurable):
        return {"algorithm": type(value).__name__, **{k: _record(v) for k, v in value.params().items()}}
    if hasattr(value, "results"):
        return value.results()
    if isinstance(value, (list, tuple)):
        return [_record(v) for v in value]
    return value


WHOLE = (-np.inf, -np.inf, np.inf, np.inf)  # the core of a single region that covers everything


@dataclass
class TileOutput:
    """What a stage reports of a region: the points (`index` into the region), their `values` (name ->
    array), a `priority` per point (None: all 0), the number of new ids it numbered (`n_ids`) and its
    `products` (picklable, gathered by the caller of the tiled run). A stage may return a tuple of them:
    groups of points whose priorities are merged apart (the points a tile owns, the points of its trees)."""

    index: np.ndarray
    values: dict
    priority: np.ndarray | None = None
    n_ids: int = 0
    products: dict | None = None  # what the region makes beside the points' values (tables, raster blocks)


def run_whole(stage, cloud: PointCloud) -> dict:
    """`stage` on `cloud` as one region that owns every point: its values, one per point of `cloud`."""
    owned = np.ones(len(cloud), dtype=bool)
    result = stage.run(cloud, owned, WHOLE)
    values = {}
    for group in result if isinstance(result, tuple) else (result,):
        if not np.array_equal(group.index, np.arange(len(cloud))):
            raise AssertionError(f"{stage.name}: a single region must report each of its points once")
        values.update(group.values)
    return values


@dataclass(frozen=True)
class Chain:
    """Stages run one after the other on the same region; the fields each one reports (on every point of the
    region) are given to the next, the last one reports for the points the region owns.

    ``rename`` maps the last stage's field names to the names written (e.g. forestseg's working classes
    kept apart from the file's ``classification``)."""

    stages: tuple
    rename: tuple = ()  # (name, written name) pairs
    name = "chain"
    id_fields = ()

    @property
    def fields(self) -> tuple:
        return tuple(dict.fromkeys(f for s in self.stages for f in s.fields))

    @property
    def buffer(self) -> float:
        # a stage's values are exact on the points one buffer inside the region it saw; the next needs its own
        return float(sum(s.buffer for s in self.stages))

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        for stage in self.stages[:-1]:
            cloud = cloud.with_fields(**run_whole(stage, cloud))
        result = self.stages[-1].run(cloud, owned, core)
        names = dict(self.rename)
        result.values = {names.get(n, n): v for n, v in result.values.items()}
        return result

    def settings(self) -> dict:
        return {"stage": self.name, "stages": [s.settings() for s in self.stages],
                "rename": [list(r) for r in self.rename]}
