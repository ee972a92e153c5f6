"""Individual tree segmentation: ``segment_trees(cloud, algorithm)``.

Two families of methods behind one verb (lidR style, algorithm objects with ``family = "its"``):

* :class:`GAESegmenter` -- the graph autoencoder of Fekry et al. (2023): a graph of voxel centroids is
  encoded by a two-layer GCN, the inner-product decoder gives the probability of every graph edge, and
  trees are read off the decoded graph. ``preset="paper"`` follows the paper (2D KNN with K=250, global
  0.5 threshold, connected components); ``preset="default"`` is the configuration measured on real
  scans (``benchmarks/real_trees.py``): understory removed, 3D KNN graph with geometric node features,
  decoded probabilities scaling the edge costs of a seeded shortest-path cut whose seeds are the stems
  seen 0.5-2 m above ground and the canopy-height-model tree tops that no stem explains.

  Why not the paper's partition: a graph autoencoder trained to reconstruct the KNN graph learns to give
  every graph edge a high probability -- on the synthetic plots > 0.5 for all edges, same-tree and
  cross-tree alike (AUC 0.61 between the two) -- so thresholding leaves one connected component.
* :class:`CHMSegmenter` -- the raster baseline: canopy height model, variable-window local maxima
  (lidR ``lmf``) and seeded region growing of crowns (lidR ``dalponte2016``).

The verb owns the shared work: a cloud without heights is prepared as ``forestseg run`` prepares it
(:func:`forestseg.preprocessing.prepare`: the run's one decision of platform and ground source, outliers,
ground, heights); noise classes (7, 18) and isolated points (:func:`isolated_points`: raw scans arrive with
their noise unclassified) are never trees. The survey's decisions are in the returned info. It returns a new cloud with ``treeID``
(int32, 0 = not a tree) and ``HeightAboveGround`` (float32) and a per-tree table (dict of columns).

References
----------
Fekry, R., Yao, W., Cao, L., Shen, X. (2023). Individual tree segmentation from LiDAR point clouds based on
a convolutional graph autoencoder. ISPRS Annals X-1/W1-2023, 547-553.
Dalponte, M., Coomes, D. A. (2016). Tree-centric mapping of forest carbon density from airborne laser
scanning and hyperspectral data. Methods Ecol. Evol. 7, 1236-1245.
Popescu, S. C., Wynne, R. H. (2004). Seeing the trees in the forest (variable window filter). PE&RS 70.
"""
from ..grid.raster import canopy_height_model
from .chm import CHMSegmenter, locate_tops, locate_tops_points, top_dynamics
from .gae import GAESegmenter
from .measure import isolated_points
from .segment import GROUND_HEIGHT, SegmentContext, context, segment_context, segment_trees
from .stems import STEM_BAND, find_stems
from .table import TABLE_FIELDS, empty_tree_table, tree_table

__all__ = ["segment_trees", "GAESegmenter", "CHMSegmenter", "tree_table", "canopy_height_model", "locate_tops",
           "locate_tops_points", "top_dynamics", "TABLE_FIELDS", "empty_tree_table", "find_stems", "isolated_points",
           "context", "segment_context", "SegmentContext", "STEM_BAND", "GROUND_HEIGHT"]
