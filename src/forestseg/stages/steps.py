"""The stages of the verbs and of ``forestseg run``: classes, height, features, layers, trees (the protocol:
:mod:`.protocol`)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..core.cloud import PointCloud
from ..core.errors import EmptyCloudError
from ..features.geometric import PAPER_FEATURES, compute_features, feature_names, written_features
from ..layers.vegetation import MIN_NEIGHBORS, layer_codes
from ..preprocessing import (GROUND, NOISE, NOISE_CLASSES, UNCLASSIFIED, classify_ground, classify_outliers,
                            height_above_ground, normalize_height, point_classes, vegetation_mask)
from ..trees import segment_trees
from .protocol import TileOutput


def _algorithm_params(algorithm):
    return None if algorithm is None else {"algorithm": type(algorithm).__name__, **algorithm.params()}


@dataclass(frozen=True)
class ClassifyStage:
    """forestseg's working classes of a region (the first stage of ``forestseg run``).

    The file's classes are the start (1 where there are none); outliers found by `outliers` become 7 (noise
    already in the file stays); ground is the file's class 2 when `use_existing` and the region has some,
    else CSF's ground (the other vendor classes are kept; a region of fewer than 3 points that are not noise
    gets none). Reports ``classification`` (the working classes).

    The in-memory run applies it to each input as a whole (:func:`run_whole`): ground is decided per input.
    Over tiles it runs on each tile and its `margin`, so outliers are judged against the region's own median
    spacing and ground is decided per region, and CSF's cloth is the region's: CSF is not tile-invariant, so
    classes near a tile border can differ from the in-memory run.
    """

    outliers: object = None
    ground: object = None
    use_existing: bool = True
    margin: float = 10.0
    name = "classify"
    fields = ("classification",)
    id_fields = ()

    @property
    def buffer(self) -> float:
        return float(self.margin)

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        if "classification" in cloud.attrs:
            work = np.asarray(cloud.attrs["classification"]).astype(np.uint8)
        else:
            work = np.full(len(cloud), UNCLASSIFIED, np.uint8)
        cloud = cloud.with_fields(classification=work)
        if self.outliers is not None and len(cloud) > getattr(self.outliers, "k", 0) + 1:
            flagged = classify_outliers(cloud, self.outliers)["classification"] == NOISE
            flagged &= ~np.isin(work, NOISE_CLASSES)
            work = np.where(flagged, NOISE, work).astype(np.uint8)
            cloud = cloud.with_fields(classification=work)
        enough = np.count_nonzero(~np.isin(work, NOISE_CLASSES)) >= 3  # CSF's minimum
        if not (self.use_existing and np.any(work == GROUND)) and enough:
            classified = classify_ground(cloud, self.ground)
            # the vendor's other classes stay; only ground / not ground comes from CSF
            work = work.copy()
            work[work == GROUND] = UNCLASSIFIED
            work[classified["classification"] == GROUND] = GROUND
        index = np.flatnonzero(owned)
        return TileOutput(index, {"classification": work[index]})

    def params(self) -> dict:
        return {"stage": self.name, "outliers": _algorithm_params(self.outliers),
                "ground": _algorithm_params(self.ground), "use_existing": self.use_existing, "margin": self.margin}


@dataclass(frozen=True)
class HeightStage:
    """``HeightAboveGround`` of a region: a TIN over its ground points (class 2) thinned to `dtm_cell` cells
    (:func:`forestseg.preprocessing.normalize_height`).

    On the merged inputs (the in-memory run) the TIN spans the ground of every input. Over tiles it is the TIN
    over the ground of the tile and its `margin`, which differs from the whole TIN only near the region's
    edge (the triangles there, and the nearest-point extrapolation outside the hull): the points the tile
    owns are `margin` metres inside, so their heights are equal except where the ground is sparser than that.
    A region without any ground point gets NaN heights (no tree, no layer there) rather than failing the run.
    """

    dtm_cell: float = 0.5
    margin: float = 5.0
    name = "height"
    fields = ("classification",)
    id_fields = ()

    @property
    def buffer(self) -> float:
        return float(self.margin)

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        index = np.flatnonzero(owned)
        if not np.any(point_classes(cloud) == GROUND):  # a region of a few stray points: no height, no error
            return TileOutput(index, {"HeightAboveGround": np.full(len(index), np.nan, np.float32)})
        return TileOutput(index, {"HeightAboveGround": height_above_ground(cloud, self.dtm_cell)[index]})

    def params(self) -> dict:
        return {"stage": self.name, "dtm_cell": self.dtm_cell, "margin": self.margin}


@dataclass(frozen=True)
class FeaturesStage:
    """Geometric features (forestseg.compute_features) as a tiled stage: needs a buffer of one radius."""

    radius: float
    features: tuple = ()
    n_jobs: int = 1
    dtype: str = "float32"  # of the written fields (features.FEATURE_DTYPE)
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

    def params(self) -> dict:
        return {"stage": self.name, **asdict(self)}


@dataclass(frozen=True)
class TreesStage:
    """Tree segmentation (forestseg.segment_trees) as a tiled stage.

    A tree belongs to the tile whose core holds its apex; the tile reports all the points of its trees,
    buffer included, so a tree that crosses a tile border stays whole. Where two tiles claim a point, a claim
    by a tree wins over "no tree", and the tile that owns the point wins among trees.
    """

    algorithm: object
    class_field: str = "classification"  # the classes to read (ground 2, noise 7 / 18)
    name = "trees"
    id_fields = ("treeID",)

    @property
    def fields(self) -> tuple:
        return (self.class_field, "HeightAboveGround")

    @property
    def buffer(self) -> float:
        diameter = getattr(self.algorithm, "max_crown_diameter", 10.0) or 10.0
        return 1.5 * float(diameter)  # the crown that leaves the core, and the neighbours that shape it

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        if self.class_field != "classification" and self.class_field in cloud.attrs:
            cloud = cloud.with_fields(classification=cloud.attrs[self.class_field])
        try:
            labelled, table = segment_trees(cloud, self.algorithm)
        except EmptyCloudError:  # a tile with no vegetation
            index = np.flatnonzero(owned)
            return TileOutput(index, {"treeID": np.zeros(len(index), np.int32)}, np.full(len(index), 2, np.uint8))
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
        return TileOutput(index, {"treeID": tree}, priority, int(anchored.sum()))

    def params(self) -> dict:
        return {"stage": self.name, "algorithm": type(self.algorithm).__name__, "class_field": self.class_field,
                **self.algorithm.params()}


@dataclass(frozen=True)
class LayersStage:
    """The per-point part of :func:`forestseg.layers.vegetation.vegetation_layers` as a tiled stage.

    Per tile (and its buffer) it computes the height, the features on the vegetation points (neither ground,
    class 2, nor noise, 7 / 18), ``number_of_neighbors`` and the per-point ``layer``, and reports them for the
    points the tile owns (with the classification, which only CSF changes). The tables are summed from the
    assembled outputs by :func:`tiled_layers`.

    Height: ``height_ref="lowest"``: ``z - lowest`` (``lowest``: the lowest non-noise z of all inputs, found
    before the run). ``"ground"``: the files' ``HeightAboveGround`` when they have it (exact); else a TIN over
    the ground points (class 2) of the tile and its buffer (``dtm_margin`` metres around the tile: equal to
    the TIN over all ground points except where the triangulation near the region's edge differs, i.e. very
    nearly, not bit-for-bit); a region with no ground point at all is first ground-filtered with CSF, which
    is *not* tile-invariant (CSF's cloth depends on the region), so such heights and classes depend on the
    tiling.

    Features of an owned point are exact (equal to the untiled run) when the buffer is at least ``radius``,
    since its sphere then lies inside the region; the buffer is ``max(radius, dtm_margin)`` with
    ``height_ref="ground"`` (``dtm_margin=0`` when the files carry ``HeightAboveGround``), else ``radius``.
    Unlike the untiled ``layers.laz`` (float32), the feature fields are written as float64, so that the
    tables summed from the outputs equal the untiled ones to rounding.
    """

    radius: float
    features: tuple = ()
    heights: tuple = (0.5, 2.0)
    height_ref: str = "ground"
    lowest: float = 0.0
    dtm_margin: float = 5.0
    n_jobs: int = 1
    name = "layers"
    fields = ("classification", "HeightAboveGround")
    id_fields = ()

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
        if "HeightAboveGround" not in cloud.attrs:
            if not (point_classes(cloud) == GROUND).any():
                try:
                    cloud = classify_ground(cloud)  # not tile-invariant: see the class docstring
                except EmptyCloudError:  # fewer than 3 points that are not noise: no height
                    nan = np.full(len(cloud), np.nan, np.float32)
                    return nan.astype(np.float64), nan, "HeightAboveGround", point_classes(cloud)
            cloud = normalize_height(cloud)
        hag = np.asarray(cloud.attrs["HeightAboveGround"])
        return hag.astype(np.float64), hag, "HeightAboveGround", point_classes(cloud)

    def run(self, cloud: PointCloud, owned: np.ndarray, core) -> TileOutput:
        names = feature_names(list(self.features) or None)
        height, reported, height_field, cls = self._height(cloud)
        veg = vegetation_mask(cls, height)
        veg_idx = np.flatnonzero(veg)
        wanted = tuple(names) if "number_of_neighbors" in names else (*names, "number_of_neighbors")
        feats = _features_or_none(cloud.xyz[veg_idx], self.radius, wanted, self.n_jobs)
        n = len(cloud)
        layer = np.zeros(n, dtype=np.uint8)
        nnb = np.zeros(n, dtype=np.int32)
        nnb[veg_idx] = feats["number_of_neighbors"]
        valid = veg & (nnb >= MIN_NEIGHBORS)
        layer[valid] = layer_codes(height[valid], self.heights)
        index = np.flatnonzero(owned)
        values = {"layer": layer[index], height_field: reported[index],
                  "classification": np.asarray(cls)[index].astype(np.uint8)}
        for f in names:
            if f == "number_of_neighbors":
                values[f] = nnb[index]
            else:
                full = np.full(n, np.nan)
                full[veg_idx] = feats[f]
                values[f] = full[index]
        return TileOutput(index, values)

    def params(self) -> dict:
        return {"stage": self.name, **asdict(self)}


def _features_or_none(xyz, radius, names, n_jobs):
    """compute_features, also where no point of a (small) region has 3 neighbours (not strict: a sparse
    region is no mistake) or there is no point at all."""
    if len(xyz) == 0:
        return {f: np.zeros(0, np.int64 if f == "number_of_neighbors" else np.float64) for f in names}
    return compute_features(xyz, radius, names, n_jobs=n_jobs, strict=False)


