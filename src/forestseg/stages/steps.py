"""The stages of the verbs and of ``forestseg run``: classes, height, features, layers, trees (the protocol:
:mod:`.protocol`)."""
from __future__ import annotations

import numpy as np

from ..core.cloud import PointCloud
from ..core.errors import EmptyCloudError, InvalidParameterError
from ..core.params import Param, check_family
from ..features.geometric import (FEATURE_DTYPE, FEATURE_NAMES, FEATURES_PARAMS, PAPER_FEATURES, compute_features,
                                  feature_names, written_features)
from ..layers.vegetation import LAYERS_PARAMS, point_layers
from ..preprocessing import (CSF, HEIGHT_PARAMS, Survey, ensure_height, heights, point_classes, survey,
                             working_classes)
from ..trees import segment_trees
from .protocol import ConfigurableStage, TileOutput


_SURVEY = Param("survey", object, None, "the run's decisions (forestseg.preprocessing.survey); None: the region's own",
                none_ok=True)
_N_JOBS = Param("n_jobs", int, 1, "threads of the feature kernel", low=1)
# A point this far inside a region has the k nearest neighbours it has in the whole cloud unless the k-th lies
# farther, which alone makes it noise for the isolated filter (k-th beyond 2 m and 10 x the median); a radius
# filter needs its radius
OUTLIERS_MARGIN = 5.0


def _check_algorithm(stage, name: str, family: str) -> None:
    value = getattr(stage, name)
    if value is not None:
        check_family(value, family, type(stage).__name__)


def _check_survey(stage) -> None:
    if stage.survey is not None and not isinstance(stage.survey, Survey):
        raise InvalidParameterError(f"{type(stage).__name__}: survey must be a Survey or None, "
                                    f"got {type(stage.survey).__name__}")


class ClassifyStage(ConfigurableStage):
    """forestseg's working classes of a region (the first stage of ``forestseg run``):
    :func:`forestseg.preprocessing.working_classes` with the run's `survey` (outliers become 7, ground is the
    file's class 2 or CSF's as the survey decided). Reports ``classification`` (the working classes).

    The in-memory run applies it to each input as a whole (:func:`run_whole`). Over tiles it runs on each
    tile and its `margin`, so outliers are judged against the region's own median spacing and CSF's cloth is
    the region's: CSF is not tile-invariant, so classes near a tile border can differ from the in-memory run.
    """

    PARAMS = (
        Param("outliers", object, None, "the outlier filter (family outliers); None: no outliers", none_ok=True),
        Param("ground", object, None, "the ground filter (family ground) where CSF finds the ground; None: CSF()",
              none_ok=True),
        _SURVEY,
        Param("margin", float, 10.0, "margin around a tile for its cloth (CSF); the outliers alone need at most "
              f"{OUTLIERS_MARGIN:g} m", unit="m", low=0),
    )
    name = "classify"
    fields = ("classification",)
    id_fields = ()

    @property
    def buffer(self) -> float:
        if self.survey is not None and "CSF" not in self.survey.ground:
            return min(float(self.margin), max(OUTLIERS_MARGIN, float(getattr(self.outliers, "radius", 0.0))))
        return float(self.margin)

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        work = working_classes(cloud, self.outliers, CSF() if self.ground is None else self.ground,
                               self.survey or survey([cloud]))
        index = np.flatnonzero(owned)
        return TileOutput(index, {"classification": work[index]})

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _check_algorithm(self, "outliers", "outliers")
        _check_algorithm(self, "ground", "ground")
        _check_survey(self)


class HeightStage(ConfigurableStage):
    """``HeightAboveGround`` of a region: :func:`forestseg.preprocessing.heights` with the run's `survey` (the
    file's own heights, heights above the stem bases of trees alone, or a TIN over the ground points thinned
    to `dtm_cell` cells).

    On the merged inputs (the in-memory run) the TIN spans the ground of every input. Over tiles it is the TIN
    over the ground of the tile and its `margin`, which differs from the whole TIN only near the region's
    edge (the triangles there, and the nearest-point extrapolation outside the hull): the points the tile
    owns are `margin` metres inside, so their heights are equal except where the ground is sparser than that.
    A region without any ground point gets NaN heights (no tree, no layer there) rather than failing the run.
    """

    PARAMS = (
        _SURVEY,
        HEIGHT_PARAMS[0],
        Param("margin", float, 5.0, "margin around a tile for its ground TIN", unit="m", low=0),
    )
    name = "height"
    fields = ("classification", "HeightAboveGround")
    id_fields = ()

    @property
    def buffer(self) -> float:
        if self.survey is not None and self.survey.ground == "HeightAboveGround field":
            return 0.0  # the file's own heights
        return float(self.margin)

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        index = np.flatnonzero(owned)
        decided = self.survey or survey([cloud])
        return TileOutput(index, {"HeightAboveGround": heights(cloud, point_classes(cloud), decided,
                                                               self.dtm_cell, at=index)})

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _check_survey(self)


class FeaturesStage(ConfigurableStage):
    """Geometric features (forestseg.compute_features) as a tiled stage: needs a buffer of one radius."""

    PARAMS = (
        FEATURES_PARAMS[0],
        Param("features", list, [], "feature names; empty: the paper's eight", choices=FEATURE_NAMES),
        _N_JOBS,
        FEATURE_DTYPE,  # of the written fields
    )
    name = "features"
    fields = ()
    id_fields = ()

    @property
    def buffer(self) -> float:
        return float(self.radius)

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        names = list(self.features) or list(PAPER_FEATURES)
        values = compute_features(cloud.xyz, self.radius, names, n_jobs=self.n_jobs)
        index = np.flatnonzero(owned)
        return TileOutput(index, {n: v[index] for n, v in written_features(values, self.dtype).items()})


class TreesStage(ConfigurableStage):
    """Tree segmentation (forestseg.segment_trees) as a tiled stage.

    A tree belongs to the tile whose core holds its apex; the tile reports all the points of its trees,
    buffer included, so a tree that crosses a tile border stays whole. Where two tiles claim a point, a claim
    by a tree wins over "no tree", and the tile that owns the point wins among trees. Its products: the
    table rows of its trees (``"trees"``, ids 1..n as in the values), measured on the points the tile sees, and
    how many of its owned points were in crowns too small for a tree (``"small_crown_points"``).
    """

    PARAMS = (
        Param("algorithm", object, help="the tree segmenter (family its)"),
        _SURVEY,
        Param("class_field", str, "classification", "the field of the classes to read (ground 2, noise 7 / 18)"),
    )
    name = "trees"
    id_fields = ("treeID",)

    @property
    def fields(self) -> tuple:
        return (self.class_field, "HeightAboveGround")

    @property
    def buffer(self) -> float:
        diameter = getattr(self.algorithm, "max_crown_diameter", 10.0) or 10.0
        # a crown anchored in the core reaches half a diameter out of it, and the tops of the neighbours that
        # shape its border lie within another half
        return float(diameter)

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        if self.class_field != "classification" and self.class_field in cloud.attrs:
            cloud = cloud.with_fields(classification=cloud.attrs[self.class_field])
        try:
            labelled, table, info = segment_trees(cloud, self.algorithm, return_info=True, survey=self.survey)
        except EmptyCloudError:  # a tile of noise alone: no tree, and no ground to measure heights from
            index = np.flatnonzero(owned)
            return TileOutput(index, {"treeID": np.zeros(len(index), np.int32),
                                      "HeightAboveGround": np.full(len(index), np.nan, np.float32)},
                              np.full(len(index), 2, np.uint8))
        label = labelled["treeID"]
        x0, y0, x1, y1 = core
        ax, ay = table["apex_x"], table["apex_y"]
        anchored = (ax >= x0) & (ax < x1) & (ay >= y0) & (ay < y1)
        local = np.zeros(len(table["treeID"]) + 1, np.int32)
        local[table["treeID"][anchored]] = np.arange(1, int(anchored.sum()) + 1)
        tree = local[label]
        index = np.flatnonzero((tree > 0) | owned)
        tree = tree[index]
        priority = np.where(tree > 0, np.where(owned[index], 0, 1), 2).astype(np.uint8)
        rows = {k: np.asarray(v)[anchored] for k, v in table.items()}
        rows["treeID"] = np.arange(1, int(anchored.sum()) + 1, dtype=np.asarray(table["treeID"]).dtype)
        small = int(np.count_nonzero(owned[info.get("small_crown_points", [])]))
        height = np.asarray(labelled["HeightAboveGround"], np.float32)[index]  # written as the in-memory verb does
        return TileOutput(index, {"treeID": tree, "HeightAboveGround": height}, priority, int(anchored.sum()),
                          {"trees": rows, "small_crown_points": small})

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _check_algorithm(self, "algorithm", "its")
        _check_survey(self)


class LayersStage(ConfigurableStage):
    """The per-point part of :func:`forestseg.layers.vegetation.vegetation_layers` as a tiled stage.

    Per tile (and its buffer) it computes the height, the features on the vegetation points (neither ground,
    class 2, nor noise, 7 / 18), ``number_of_neighbors`` and the per-point ``layer``, and reports them for the
    points the tile owns (with the working classes, ``forestseg_class``). The tables are summed from the outputs by
    :func:`forestseg.engine.tiling.tiled_layers`.

    Height: ``height_ref="lowest"``: ``z - lowest`` (``lowest``: the lowest non-noise z of all inputs, found
    before the run). ``"ground"``: the region's ``HeightAboveGround`` when it has it (``forestseg run`` chains
    :class:`HeightStage` before this stage); else the region is prepared as the verbs prepare a cloud
    (:func:`forestseg.preprocessing.prepare` with `survey`, or the region's own survey when None): a TIN over
    the ground points of the tile and its buffer (``dtm_margin`` metres around the tile: equal to the TIN over
    all ground points except where the triangulation near the region's edge differs, i.e. very nearly, not
    bit-for-bit); CSF where the survey says so, which is *not* tile-invariant (CSF's cloth depends on the
    region), so such heights and classes depend on the tiling.

    Features of an owned point are exact (equal to the untiled run) when the buffer is at least ``radius``,
    since its sphere then lies inside the region; the buffer is ``max(radius, dtm_margin)`` with
    ``height_ref="ground"`` (``dtm_margin=0`` when the files carry ``HeightAboveGround``), else ``radius``.
    Unlike the untiled ``layers.laz`` (float32), the feature fields are written as float64, so that the
    tables summed from the outputs equal the untiled ones to rounding.
    """

    PARAMS = (
        FEATURES_PARAMS[0],
        Param("features", list, [], "feature names; empty: the paper's eight", choices=FEATURE_NAMES),
        *(p for p in LAYERS_PARAMS if p.name in ("heights", "height_ref")),
        Param("lowest", float, 0.0, "zero of height_ref lowest: the lowest non-noise z of all inputs", unit="m"),
        Param("dtm_margin", float, 5.0, "margin around a tile for its ground TIN (0: the inputs carry heights)",
              unit="m", low=0),
        _N_JOBS,
        _SURVEY,
        HEIGHT_PARAMS[0],
    )
    name = "layers"
    fields = ("classification", "HeightAboveGround")
    id_fields = ()

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _check_survey(self)

    @property
    def buffer(self) -> float:
        if self.height_ref == "ground":
            return max(float(self.radius), float(self.dtm_margin))
        return float(self.radius)

    def _height(self, cloud: PointCloud):
        """(height as float64, the array to report, its field name, classification)"""
        if self.height_ref == "lowest":
            h = cloud.xyz[:, 2] - float(self.lowest)
            return h, h.astype(np.float32), "HeightAboveLowest", point_classes(cloud)
        # without heights, prepared as the verbs prepare a cloud: not tile-invariant, see the class docstring
        cloud, cls, _ = ensure_height(cloud, dtm_cell=self.dtm_cell, decided=self.survey)
        hag = np.asarray(cloud.attrs["HeightAboveGround"])
        return hag.astype(np.float64), hag, "HeightAboveGround", cls

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        names = feature_names(list(self.features) or None)
        height, reported, height_field, cls = self._height(cloud)
        # the features of the owned points need their spheres only: the points one radius around the core
        x0, y0, x1, y1 = core
        x, y, r = cloud.xyz[:, 0], cloud.xyz[:, 1], float(self.radius)
        near = np.flatnonzero((x >= x0 - r) & (x <= x1 + r) & (y >= y0 - r) & (y <= y1 + r))
        points = point_layers(cloud.xyz[near], np.asarray(cls)[near], height[near], self.radius, names, self.heights,
                              self.n_jobs)
        n = len(cloud)
        index = np.flatnonzero(owned)
        layer = np.zeros(n, np.uint8)
        layer[near] = points.layer
        # the working classes (ground, noise) apart from the file's classification, which stays the user's
        values = {"layer": layer[index], height_field: reported[index],
                  "forestseg_class": np.asarray(cls)[index].astype(np.uint8)}
        for f in names:
            full = np.zeros(n, np.int32) if f == "number_of_neighbors" else np.full(n, np.nan)
            full[near[points.veg_idx]] = points.features[f]
            values[f] = full[index]
        return TileOutput(index, values)
