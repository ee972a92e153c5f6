"""The one rule of forestseg's working classes and heights, given the run's :class:`~.survey.Survey`.

:class:`forestseg.stages.ClassifyStage` (:func:`working_classes`) and :class:`forestseg.stages.HeightStage`
(:func:`heights`) are these functions on a region; the verbs (``segment_trees``, ``vegetation_layers``) call
:func:`prepare` on a whole cloud that has no heights yet, so that a verb and ``forestseg run`` give the same
classes and heights on the same file.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.cloud import PointCloud
from .classes import GROUND, NOISE, NOISE_CLASSES, UNCLASSIFIED, point_classes
from .ground import CSF, lowest_per_cell
from .height import HEIGHT_PARAMS, ground_model
from .outliers import IsolatedOutliers
from .survey import ENVELOPE_CELL, Survey, raised_cells, survey

#: CSF's time grows faster than its number of cloth nodes: a cloud spread over a large area gets a coarser
#: cloth.
CLOTH_NODES = 40_000
#: CSF needs this many points that are not noise.
CSF_MIN_POINTS = 3


def cloth_for(ground: CSF, clouds) -> CSF:
    """`ground`, or the same with the coarser multiple of 0.5 m that keeps the cloth of the largest input's
    bounding box within :data:`CLOTH_NODES` nodes."""
    return cloth_for_area(ground, max((float(np.prod(np.ptp(c.xyz[:, :2], axis=0))) for c in clouds if len(c)),
                                      default=0.0))


def cloth_for_area(ground: CSF, area: float) -> CSF:
    """`ground`, or the same with the coarser multiple of 0.5 m that keeps a cloth over `area` m² within
    :data:`CLOTH_NODES` nodes."""
    needed = math.ceil(2.0 * math.sqrt(area / CLOTH_NODES)) / 2.0
    return ground if needed <= ground.cloth_resolution else ground.replace(cloth_resolution=needed)


def flag_outliers(cloud: PointCloud, outliers) -> np.ndarray:
    """The file's classes (1 where there are none, uint8) with the outliers `outliers` finds as 7 (noise
    already in the file stays)."""
    work = point_classes(cloud).astype(np.uint8) if "classification" in cloud.attrs else \
        np.full(len(cloud), UNCLASSIFIED, np.uint8)
    if outliers is not None and len(cloud) > getattr(outliers, "k", 0) + 1:
        flagged = outliers.mask(cloud.xyz) & ~np.isin(work, NOISE_CLASSES)
        work = np.where(flagged, NOISE, work).astype(np.uint8)
    return work


def add_ground(cloud: PointCloud, classes: np.ndarray, ground, decided: Survey) -> np.ndarray:
    """`classes` with the ground the survey decided: the file's class 2 as it is, or CSF's where it finds the
    ground (the other vendor classes are kept; CSF only on a cloud of at least 3 points that are not noise)."""
    use_csf = decided.ground == "CSF" or (decided.ground == "class 2 where present, else CSF"
                                          and not np.any(classes == GROUND))
    candidates = np.flatnonzero(~np.isin(classes, NOISE_CLASSES))
    if not use_csf or len(candidates) < CSF_MIN_POINTS:
        return classes
    found = np.zeros(len(cloud), dtype=bool)
    found[candidates] = ground.ground_mask(cloud.xyz[candidates])
    work = classes.copy()
    work[work == GROUND] = UNCLASSIFIED  # only ground / not ground comes from CSF
    work[found] = GROUND
    return work


def working_classes(cloud: PointCloud, outliers, ground, decided: Survey) -> np.ndarray:
    """forestseg's classes of `cloud` (uint8): :func:`flag_outliers`, then :func:`add_ground`."""
    return add_ground(cloud, flag_outliers(cloud, outliers), ground, decided)


def heights(cloud: PointCloud, classes: np.ndarray, decided: Survey, dtm_cell: float = 0.5,
            at: np.ndarray | None = None) -> np.ndarray:
    """``HeightAboveGround`` of every point (float32) as `decided`: the cloud's own field; above the stem
    bases for trees alone (a TIN through the lowest points of the cells that are not raised, see
    :func:`~.survey.raised_cells`; never below 0 for points that are not noise); else a TIN over the ground
    points (`classes` 2). NaN everywhere where the cloud has no ground point: a region of a few stray points
    gets no height rather than failing the run. `at`: the heights of these points only (indices), the ground
    still that of the whole cloud."""
    pick = slice(None) if at is None else np.asarray(at)  # the whole cloud without a copy of it
    xyz = cloud.xyz[pick]
    if decided.ground == "HeightAboveGround field" and "HeightAboveGround" in cloud.attrs:
        return np.asarray(cloud.attrs["HeightAboveGround"], dtype=np.float32)[pick]
    if decided.ground == "trees alone":
        signal = ~np.isin(classes, NOISE_CLASSES)
        if signal.sum() < CSF_MIN_POINTS:
            return np.full(len(xyz), np.nan, np.float32)
        lowest = lowest_per_cell(cloud.xyz[signal], ENVELOPE_CELL)
        base = ground_model(lowest[~raised_cells(lowest)], ENVELOPE_CELL)
        h = xyz[:, 2] - base(xyz[:, :2])
        return np.where(signal[pick], np.maximum(h, 0.0), h).astype(np.float32)
    ground = classes == GROUND
    if not np.any(ground):
        return np.full(len(xyz), np.nan, np.float32)
    elevation = ground_model(cloud.xyz[ground], HEIGHT_PARAMS[0].check(dtm_cell, "heights"))
    return (xyz[:, 2] - elevation(xyz[:, :2])).astype(np.float32)


def prepare(cloud: PointCloud, decided: Survey | None = None, outliers=None, ground=None,
            dtm_cell: float = 0.5) -> tuple[np.ndarray, np.ndarray, Survey]:
    """(working classes, heights, survey) of a cloud as ``forestseg run`` makes them with its defaults
    (:class:`IsolatedOutliers`, :class:`CSF` with the cloth of :func:`cloth_for`), for the verbs. The survey,
    when not given, is measured after the outliers are flagged, as in the run."""
    outliers = IsolatedOutliers() if outliers is None else outliers
    ground = cloth_for(CSF() if ground is None else ground, [cloud])
    classes = flag_outliers(cloud, outliers)
    if decided is None:
        decided = flagged_survey(cloud, classes)
    classes = add_ground(cloud, classes, ground, decided)
    return classes, heights(cloud, classes, decided, dtm_cell), decided


def flagged_survey(cloud: PointCloud, classes: np.ndarray | None = None) -> Survey:
    """The survey of a cloud as ``forestseg run`` measures it: without the noise that its outlier filter found
    (`classes`: the cloud's classes with those flagged as 7; None: :class:`IsolatedOutliers`, the run's
    default, flags them here)."""
    classes = flag_outliers(cloud, IsolatedOutliers()) if classes is None else classes
    return survey([cloud], outliers=[(classes == NOISE) & ~np.isin(point_classes(cloud), NOISE_CLASSES)])


def ensure_height(cloud: PointCloud, ground=None, dtm_cell: float = 0.5,
                  decided: Survey | None = None) -> tuple[PointCloud, np.ndarray, str]:
    """(the cloud with ``HeightAboveGround``, its working classes, where the heights came from: one of
    :data:`~.survey.GROUND_SOURCES`). A cloud with a ``HeightAboveGround`` field is used as it is (its
    classes too, as ``forestseg run``'s stages after the height stage see it); else :func:`prepare` (with
    the survey `decided`, or the cloud's own). The
    input is not modified and its Classification is left as it is."""
    if "HeightAboveGround" in cloud.attrs:
        return cloud, point_classes(cloud), "HeightAboveGround field"
    classes, h, decided = prepare(cloud, decided, ground=ground, dtm_cell=dtm_cell)
    return cloud.with_fields(HeightAboveGround=h), classes, decided.ground
