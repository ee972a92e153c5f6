"""The verb: noise, ground and heights from what the cloud holds, then the algorithm, renumbered trees
and their table."""
from __future__ import annotations

import logging
import time

import numpy as np

from ..core.params import check_family
from ..core.cloud import PointCloud
from ..core.errors import EmptyCloudError, InvalidParameterError
from ..preprocessing import GROUND, NOISE_CLASSES, NOT_VEGETATION, Survey, point_classes, prepare
from ..preprocessing import survey as measure
from ..preprocessing.survey import check_platform
from .gae import GAESegmenter
from .measure import isolated_points
from ..grid.cells import argmax_per_group
from .table import tree_table


log = logging.getLogger(__name__)


class SegmentContext:
    """What the verb prepared for an algorithm: coordinates, noise/ground masks, height above ground, and
    what was measured of the data (``info``: density, platform, ground source, isolated points), and whether
    the data is airborne."""

    def __init__(self, xyz, noise, ground, hag, info=None, airborne: bool = False):
        self.xyz, self.noise, self.ground, self.hag = xyz, noise, ground, hag
        self.info: dict = dict(info or {})
        self.airborne = airborne  # crowns seen from above only: no stem is looked for

    def vegetation(self, min_height: float) -> np.ndarray:
        return ~self.noise & ~self.ground & (self.hag >= min_height)


#: Points of a height-normalised cloud without ground class that lie lower than this (m) are its ground.
GROUND_HEIGHT = 0.1
#: Isolation cells (m) of sparse airborne data: 2.5 point spacings, within these bounds; dense data: the lower.
ISOLATION_CELL = (0.5, 2.0)
ISOLATION_SPACINGS = 2.5


def context(cloud: PointCloud, decided: Survey) -> SegmentContext:
    """What the segmenters see of a cloud that has its working classes and ``HeightAboveGround`` (the stages
    of ``forestseg run``, or :func:`forestseg.preprocessing.prepare` inside the verb).

    Noise: classes 7 and 18, and the isolated points of :func:`isolated_points` (raw scans arrive with their
    noise unclassified; tree tops must not be found on it). Ground: class 2; a height-normalised cloud without
    it has its points under :data:`GROUND_HEIGHT` as ground, a cloud of trees alone none."""
    classification = point_classes(cloud)
    xyz = cloud.xyz
    hag = np.asarray(cloud.attrs["HeightAboveGround"], dtype=np.float64)
    noise = np.isin(classification, NOISE_CLASSES) | ~np.isfinite(hag)
    ground = (classification == GROUND) & ~noise
    info = {"points_per_m2": decided.points_per_m2, "spacing_m": decided.spacing_m, "platform": decided.platform,
            "ground": decided.ground}
    cand = np.flatnonzero(~noise & ~ground)
    cell = ISOLATION_CELL[0] if not decided.airborne else \
        float(np.clip(ISOLATION_SPACINGS * decided.spacing_m, *ISOLATION_CELL))
    isolated = np.zeros(len(cloud), dtype=bool)
    isolated[cand] = isolated_points(xyz[cand], cell)
    noise = noise | isolated
    info.update(n_isolated=int(isolated.sum()), isolation_cell_m=cell)
    if not ground.any() and decided.ground != "trees alone":
        ground = ~noise & (hag < GROUND_HEIGHT)  # height-normalised: the ground is at 0
    # a vendor's water, buildings, wires (NOT_VEGETATION) are never trees: the segmenters skip them as noise
    return SegmentContext(xyz, noise | np.isin(classification, NOT_VEGETATION), ground, hag, info, decided.airborne)


def _renumber(labels: np.ndarray, xyz: np.ndarray, hag: np.ndarray) -> np.ndarray:
    """Tree ids 1..n by decreasing tree height (ties by apex x, y): independent of internal numbering."""
    out = np.zeros(len(labels), dtype=np.int32)
    labels = np.asarray(labels)
    if len(labels) and np.can_cast(labels.dtype, np.intp) and 0 <= labels.min() and labels.max() <= 4 * len(labels):
        present = np.bincount(labels) > 0  # the labels of a segmenter are small: no sort
        present[0] = True
        ids = np.flatnonzero(present)
        inv = (np.cumsum(present) - 1)[labels]
    else:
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


def segment_context(cloud: PointCloud, platform: str | None = None, survey: Survey | None = None) -> SegmentContext:
    """What :func:`segment_trees` gives its algorithm: the cloud prepared as ``forestseg run`` prepares it when
    it has no heights (:func:`forestseg.preprocessing.prepare`), then :func:`context` (for benchmarks that
    run several algorithms on one preparation)."""
    if platform is not None:
        check_platform(platform)
    cloud.check()
    work = cloud
    if "HeightAboveGround" not in cloud.attrs:
        classes, hag, decided = prepare(cloud, survey)
        work = cloud.with_fields(classification=classes, HeightAboveGround=hag)
    else:
        decided = measure([cloud]) if survey is None else survey
    return context(work, decided.with_platform(platform))


def segment_trees(cloud: PointCloud, algorithm=None, attribute: str = "treeID", return_info: bool = False,
                  platform: str | None = None, survey: Survey | None = None):
    """Segment individual trees.

    Parameters
    ----------
    cloud : PointCloud
        Any cloud. Without a ``HeightAboveGround`` field it is prepared as ``forestseg run`` prepares it
        (:func:`forestseg.preprocessing.prepare`: isolated outliers, the file's ground class or CSF's, or
        trees alone, then heights); with one, its Classification (2 ground, 7 / 18 noise) and heights are
        used as they are. Its Classification is never changed.
    algorithm : GAESegmenter or CHMSegmenter, default=GAESegmenter()
    attribute : str, default="treeID"
        Name of the output field.
    return_info : bool, default=False
        Also return a dict of diagnostics: the survey's decisions (``points_per_m2``, ``spacing_m``,
        ``platform``, ``ground``), ``n_isolated``, number of stems and tops, graph size...
    platform : {"als", "uls", "mls", "tls"} or None, default=None
        The scanner, when known; None: the survey's (airborne below
        :data:`forestseg.preprocessing.survey.AIRBORNE_MAX_DENSITY` points per m², else dense: stems are seen).
    survey : Survey, optional
        The run's decisions (:func:`forestseg.preprocessing.survey`), when the caller made them on all its
        inputs together; default: measured on `cloud`.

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
        Not a tree-segmentation algorithm, or an unknown platform.
    EmptyCloudError
        No point, only noise, fewer voxels than the graph's K. A cloud with no vegetation above the
        minimum tree height gives no trees and one warning (logger ``forestseg.trees.segment``).
    """
    algorithm = GAESegmenter() if algorithm is None else algorithm
    check_family(algorithm, "its", "segment_trees")
    if not isinstance(attribute, str) or not attribute:
        raise InvalidParameterError(f"segment_trees: attribute must be a non-empty string, got {attribute!r}")
    t0 = time.perf_counter()
    ctx = segment_context(cloud, platform, survey)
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
    table = tree_table(ctx.xyz, ctx.hag, tree_id, airborne=ctx.airborne)
    if return_info:
        ctx.info.update(n_trees=len(table["treeID"]), time_s=time.perf_counter() - t0)
        return out, table, ctx.info
    return out, table
