"""Pre-processing: outlier removal, cloth-simulation ground filter, height above ground, voxel downsampling.

Verbs take an algorithm object (lidR style): ``classify_outliers(cloud, StatisticalOutliers(k=8))``,
``classify_ground(cloud, CSF.preset("steep"))``. Verbs return a new cloud and never modify their input.
One job per file: :mod:`.classes` (ASPRS classes, the vegetation mask), :mod:`.outliers`, :mod:`.ground`
(CSF), :mod:`.height` (the ground TIN, ``HeightAboveGround``), :mod:`.voxels`, :mod:`.survey` (the
decisions a run makes once: density, platform, ground source) and :mod:`.prepare` (working classes and heights
as decided).
"""
from .classes import (GROUND, NOISE, NOISE_CLASSES, NOT_VEGETATION, UNCLASSIFIED, lowest_z, point_classes,
                      vegetation_classes, vegetation_mask)
from .ground import CSF, classify_ground, lowest_per_cell
from .height import HEIGHT_PARAMS, dtm_grid, ground_model, height_above_ground, normalize_height
from .outliers import IsolatedOutliers, RadiusOutliers, StatisticalOutliers, classify_outliers
from .prepare import (add_ground, cloth_for, cloth_for_area, ensure_height, flag_outliers, flagged_survey, heights,
                      prepare, working_classes)
from .survey import GROUND_SOURCES, PLATFORMS, Survey, point_density, survey
from .voxels import VOXEL_PARAMS, voxel_downsample, voxelize

__all__ = ["classify_outliers", "IsolatedOutliers", "StatisticalOutliers", "RadiusOutliers", "classify_ground", "CSF",
           "height_above_ground", "normalize_height", "ensure_height", "ground_model", "dtm_grid", "lowest_per_cell",
           "HEIGHT_PARAMS", "voxel_downsample", "voxelize", "VOXEL_PARAMS", "point_classes", "vegetation_mask",
           "vegetation_classes", "lowest_z", "NOISE", "GROUND", "UNCLASSIFIED", "NOISE_CLASSES", "NOT_VEGETATION",
           "Survey", "survey", "PLATFORMS", "GROUND_SOURCES", "point_density", "prepare", "working_classes",
           "flag_outliers", "flagged_survey", "add_ground", "heights", "cloth_for", "cloth_for_area"]
