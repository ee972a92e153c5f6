"""The verb: noise, ground and heights from what the cloud holds, then the algorithm, renumbered trees
and their table."""
from __future__ import annotations

import logging
import time

import numpy as np

from .._params import check_family
from ..cloud import PointCloud
from ..errors import EmptyCloudError, InvalidParameterError
from ..preprocessing import CSF, GROUND, NOISE_CLASSES, ground_model, point_classes
from ..preprocessing.ground import terrain_plane
from .gae import GAESegmenter
from .measure import isolated_points, lower_envelope, measure_cloud
from .cells import argmax_per_group
from .table import tree_table


log = logging.getLogger(__name__)


class SegmentContext:
    """What the verb prepared for an algorithm: coordinates, noise/ground masks, height above ground, and
    what was measured of the data (``info``: density, platform, ground source, isolated points)."""

    def __init__(self, xyz, noise, ground, hag, info=None):
        self.xyz, self.noise, self.ground, self.hag = xyz, noise, ground, hag
        self.info: dict = dict(info or {})

    def vegetation(self, min_height: float) -> np.ndarray:
        return ~self.noise & ~self.ground & (self.hag >= min_height)


#: Points of a height-normalised cloud without ground class that lie lower than this (m) are its ground.
GROUND_HEIGHT = 0.1


#: Share of raised cells (see :func:`lower_envelope`) above which a cloud is taken as trees without ground.
TREE_ONLY_SHARE = 0.45


def prepare(cloud: PointCloud, platform: str | None = None) -> SegmentContext:
    """Noise, ground and heights for the segmenters, from what the cloud holds.

    Noise: classes 7 and 18, and the isolated points of :func:`isolated_points` (raw scans arrive with
    their noise unclassified; tree tops must not be found on it). Ground: class 2 when present; else a
    cloud of trees alone (:func:`lower_envelope`) has no ground and its heights are measured from its
    lowest points; else CSF. The cloud's own ``HeightAboveGround`` is used when present (without class 2,
    its points under :data:`GROUND_HEIGHT` are the ground)."""
    classification = point_classes(cloud)
    xyz = cloud.xyz
    noise = np.isin(classification, NOISE_CLASSES)
    measured = measure_cloud(xyz[~noise]) if (~noise).any() else measure_cloud(xyz)
    if platform is not None:
        measured["platform"] = platform
    ground = classification == GROUND
    cand = np.flatnonzero(~noise & ~ground)
    cell = 0.5 if measured["platform"] == "dense" else float(np.clip(2.5 * measured["spacing_m"], 0.5, 2.0))
    isolated = np.zeros(len(cloud), dtype=bool)
    isolated[cand] = isolated_points(xyz[cand], cell)
    noise = noise | isolated
    measured.update(n_isolated=int(isolated.sum()), isolation_cell_m=cell)
    hag = None
    if "HeightAboveGround" in cloud.attrs:
        hag = np.asarray(cloud.attrs["HeightAboveGround"], dtype=np.float64)
        measured["ground"] = "HeightAboveGround field"
    if not ground.any() and hag is not None:
        ground = ~noise & (hag < GROUND_HEIGHT)  # height-normalised: the ground is at 0, no need to find it
        measured["ground"] = f"HeightAboveGround < {GROUND_HEIGHT:g} m"
    if not ground.any():
        cand = np.flatnonzero(~noise)
        if len(cand) < 3:
            raise EmptyCloudError(f"segment_trees: {cloud.source}: fewer than 3 points that are not noise")
        surface, raised = lower_envelope(xyz[cand])
        measured["raised_cell_share"] = round(raised, 3)
        if raised > TREE_ONLY_SHARE:
            measured.setdefault("ground", "none (trees alone): heights above the stem bases")
            if hag is None:
                hag = np.full(len(cloud), -1.0)  # noise: below every tree
                hag[cand] = np.maximum(xyz[cand, 2] - surface, 0.0)
        else:
            ground = np.zeros(len(cloud), dtype=bool)
            ground[cand] = CSF().ground_mask(xyz[cand])
            measured.setdefault("ground", "CSF")
            slope_x, slope_y, _ = terrain_plane(xyz[cand] - xyz[cand].min(axis=0))
            measured["terrain_slope_percent"] = round(100.0 * float(np.hypot(slope_x, slope_y)), 1)
    else:
        measured.setdefault("ground", "class 2")
    if hag is None:
        if not ground.any():
            raise EmptyCloudError(f"segment_trees: {cloud.source}: no ground point found")
        hag = xyz[:, 2] - ground_model(xyz[ground])(xyz[:, :2])
    return SegmentContext(xyz, noise, ground, hag, measured)


def _renumber(labels: np.ndarray, xyz: np.ndarray, hag: np.ndarray) -> np.ndarray:
    """Tree ids 1..n by decreasing tree height (ties by apex x, y): independent of internal numbering."""
    out = np.zeros(len(labels), dtype=np.int32)
    ids, inv = np.unique(labels, return_inverse=True)
    inv = inv.ravel()
    if ids[0] != 0:
        ids = np.concatenate([[0], ids])
        inv = inv + 1
    top = np.full(len(ids), -np.inf)
    np.maximum.at(top, inv, hag)
    apex = argmax_per_group(inv, hag, len(ids))
    ax = np.where(apex >= 0, xyz[np.maximum(apex, 0), 0], 0.0)
    ay = np.where(apex >= 0, xyz[np.maximum(apex, 0), 1], 0.0)
    order = np.lexsort((ay[1:], ax[1:], -top[1:])) + 1
    new = np.zeros(len(ids), dtype=np.int32)
    new[order] = np.arange(1, len(order) + 1, dtype=np.int32)
    out[:] = new[inv]
    return out


#: ``platform`` choices of :func:`segment_trees`, and the data class each one means.
PLATFORMS = {"als": "airborne", "uls": "dense", "mls": "dense", "tls": "dense"}


def segment_trees(cloud: PointCloud, algorithm=None, attribute: str = "treeID", return_info: bool = False,
                  platform: str | None = None):
    """Segment individual trees.

    Parameters
    ----------
    cloud : PointCloud
        Any cloud; Classification 2 = ground is used when present (else CSF finds the ground), classes
        7 and 18 (noise) are never trees, ``HeightAboveGround`` is used when present.
    algorithm : GAESegmenter or CHMSegmenter, default=GAESegmenter()
    attribute : str, default="treeID"
        Name of the output field.
    return_info : bool, default=False
        Also return a dict of diagnostics: what was measured of the data (``points_per_m2``,
        ``spacing_m``, ``platform``, ``ground``, ``n_isolated``), number of stems and tops, graph size...
    platform : {"als", "uls", "mls", "tls"} or None, default=None
        The scanner, when known; None measures it from the point density (airborne below
        :data:`DENSE_POINTS_PER_M2` points per m², else ground-based or dense drone, whose stems are seen).

    Returns
    -------
    cloud : PointCloud
        A new cloud with `attribute` (int32, 1..n by decreasing tree height, 0 = not a tree) and
        ``HeightAboveGround`` (float32) for every input point.
    table : dict of str -> ndarray
        One row per tree, columns :data:`TABLE_FIELDS` (see :func:`tree_table`).
    info : dict
        Only with ``return_info=True``.

    Raises
    ------
    InvalidParameterError
        Not a tree-segmentation algorithm.
    EmptyCloudError
        No point, only noise, fewer voxels than the graph's K. A cloud with no vegetation above the
        minimum tree height gives no trees and one warning (logger ``forestseg.trees.segment``).
    """
    algorithm = GAESegmenter() if algorithm is None else algorithm
    check_family(algorithm, "its", "segment_trees")
    if not isinstance(attribute, str) or not attribute:
        raise InvalidParameterError(f"segment_trees: attribute must be a non-empty string, got {attribute!r}")
    if platform is not None and platform not in PLATFORMS:
        raise InvalidParameterError(f"segment_trees: platform must be one of {', '.join(PLATFORMS)}, "
                                    f"got {platform!r}")
    cloud.check()
    t0 = time.perf_counter()
    ctx = prepare(cloud, None if platform is None else PLATFORMS[platform])
    min_h = algorithm.lowest_tree_height()
    if ctx.noise.all():
        raise EmptyCloudError(f"segment_trees: {cloud.source}: every point is noise")
    if ctx.vegetation(min_h).any():
        labels = algorithm.segment(ctx)
    else:  # a clearing, a field, bare ground: no tree is a result
        log.warning("trees: %s: no vegetation point above %g m: no trees", cloud.source, min_h)
        labels = np.zeros(len(ctx.xyz), dtype=np.int64)
        ctx.info.update(no_canopy=True)
    tree_id = _renumber(labels, ctx.xyz, ctx.hag)
    out = cloud.with_fields(**{attribute: tree_id, "HeightAboveGround": ctx.hag.astype(np.float32)})
    table = tree_table(ctx.xyz, ctx.hag, tree_id, airborne=ctx.info.get("platform") == "airborne")
    if return_info:
        ctx.info.update(n_trees=len(table["treeID"]), time_s=time.perf_counter() - t0)
        return out, table, ctx.info
    return out, table
