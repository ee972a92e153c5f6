"""The graph autoencoder of Fekry et al. (2023) and the seeded geodesic cut of the default preset."""
from __future__ import annotations

import dataclasses
import logging
import time
import warnings
from typing import TYPE_CHECKING

import numpy as np

from ..core import limits
from ..core.params import Configurable, Param, check_values
from ..core.errors import EmptyCloudError, InvalidParameterError
from ..preprocessing import RadiusOutliers, voxel_downsample
from ..grid.cells import argmax_per_group, follow_to_root
from .chm import DENSE_SETTINGS, CHMSegmenter

#: The CHMSegmenter settings of the airborne crowns (airborne_crowns), under the same names: what shapes
#: airborne trees is set the same way under either method. Its min_height is min_tree_height here; its
#: join_distance (dalponte's) keeps its default, the name being the graph's own.
AIRBORNE_PARAMS = tuple(dataclasses.replace(p, help="airborne crowns (CHMSegmenter): " + p.help)
                        for p in CHMSegmenter.PARAMS if p.name not in ("min_height", "join_distance"))
from .stems import STEM_BAND, find_stems
from ..core.lazy import lazy_import

coo_matrix = lazy_import("scipy.sparse", "coo_matrix")
csr_matrix = lazy_import("scipy.sparse", "csr_matrix")
connected_components = lazy_import("scipy.sparse.csgraph", "connected_components")
dijkstra = lazy_import("scipy.sparse.csgraph", "dijkstra")
cKDTree = lazy_import("scipy.spatial", "cKDTree")

if TYPE_CHECKING:
    from .segment import SegmentContext

logger = logging.getLogger(__name__)


_GAE_PRESETS = {
    # Fekry et al. 2023, as published: every non-ground point, radius outlier filter, 2D KNN (K=250) on
    # voxel centroids, XYZ node features, GCN(ReLU)-GCN encoder, inner-product decoder, BCE with logits,
    # Adam lr=0.01, 250 epochs, edges kept where p > 0.5, trees = connected components.
    "paper": dict(voxel_size=0.5, outliers=True, understory_height=None, graph="2d", k=250,
                  max_edge_length=None, node_features="xyz", hidden_channels=32, out_channels=16,
                  lr=0.01, epochs=250, max_train_edges=2_000_000, partition="components", threshold=0.5,
                  edge_cost="gae", horizontal_weight=1.0, cost_floor=0.05, stem_seeds=False, max_stem_offset=3.0,
                  crown_ratio=0.35, join_distance=0.0, negatives="uniform", merge_tops=False,
                  airborne_crowns=False, min_stem_share=0.0, min_stem_reach=0.0, min_relative_height=0.0,
                  min_tree_height=2.0,
                  min_tree_voxels=5, attach_low_points=False),
    # Measured best on real scans (benchmarks/real_trees.py): the seeded geodesic cut on edge lengths.
    # The autoencoder's decoded probabilities did not help there (with uniform or crown negatives,
    # README "Trees on real data"), so the default does not train it; "learned" does.
    "default": dict(voxel_size=0.25, outliers=False, understory_height=1.5, graph="3d", k=12,
                    max_edge_length=1.0, node_features="geometric", hidden_channels=32, out_channels=16,
                    lr=0.01, epochs=30, max_train_edges=1_000_000, partition="seeded", threshold=0.5,
                    edge_cost="length", horizontal_weight=8.0, cost_floor=0.05, stem_seeds=True,
                    max_stem_offset=3.0, crown_ratio=0.5, join_distance=3.0, negatives="crowns", merge_tops=True,
                    airborne_crowns=True, min_stem_share=0.15, min_stem_reach=0.8, min_relative_height=0.25,
                    min_tree_height=2.0, min_tree_voxels=5, attach_low_points=True),
}


# The default with the autoencoder: edge costs scaled by the decoded probabilities, learned against the
# edges that join two different trees of the seeds' first cut.
_GAE_PRESETS["learned"] = dict(_GAE_PRESETS["default"], edge_cost="gae")


#: The paper's radius outlier filter on the voxel centroids: neighbours within this many voxels, threshold mean
#: + this many standard deviations (Section 2.1.1).
PAPER_OUTLIER_VOXELS = 4.0
PAPER_OUTLIER_MULTIPLIER = 2.0
#: A graph piece whose lowest node is within this (m) above the stem band comes down to where stems are seen.
GROUNDED_MARGIN = 1.0
#: The band (m) above the understorey cut whose tree points pull the points below the cut into their tree.
LOW_POINTS_BAND = 1.5


_OFF_LENGTHS = ("understory_height", "max_edge_length")  # False (off_ok) switches these off


def _preset(help_text: str, kind, **bounds) -> dict:
    """The keyword arguments of a Param whose default None means "the preset's value"."""
    return dict(type=kind, default=None, help=help_text + "; none: the preset's", none_ok=True, **bounds)


class GAESegmenter(Configurable):
    """Graph-autoencoder tree segmentation (Fekry et al. 2023), on PyTorch Geometric.

    Parameters: :attr:`PARAMS`. Every parameter left at None takes the preset's value; :meth:`config`
    gives the resolved set, which :meth:`params` reports. ``preset="paper"``: the published method;
    ``"default"``: the configuration measured best on real scans (seeded geodesic cut on edge lengths, no
    training); ``"learned"``: the default with edge costs scaled by the autoencoder's decoded
    probabilities.

    Notes
    -----
    ``partition="components"`` keeps edges with p > `threshold`, trees = connected components (the paper);
    ``"seeded"``: tree tops from the CHM local maxima seed a shortest-path cut of the graph, an edge costing
    ``L * (1 - p + cost_floor)`` with ``L = horizontal_weight * |dxy| + |dz|`` and p its decoded probability
    (``edge_cost="length"``: L alone, the ablation without the autoencoder).

    ``stem_seeds``: on dense data (ground-based or dense drone scans, measured or given as ``platform``) the
    stems of :func:`find_stems` (columns filled 0.5-2 m above ground) seed the cut: every tree whose stem is
    seen gets exactly one seed, however many tops its crown has. A CHM top reached from a stem and within
    ``max(max_stem_offset, crown_ratio x top height)`` of it belongs to that stem's tree; the other tops
    (trees whose stem was not seen) seed trees of their own, and with ``merge_tops`` two of one graph piece
    closer than `crown_ratio` x the higher one's height seed one tree (a broad crown whose stem is hidden
    has several tops); a tree grown from such a top that holds (almost) no node in the stem band is a branch
    reaching out of a crown (AdTree tree33's, 8 m long) and joins the tree it shares most edges with.
    Airborne data keep the tops, and with ``airborne_crowns`` their trees are the CHM crowns of
    :class:`CHMSegmenter` grown from the same tops: a scan from above shows crowns, not the stems and
    branches the graph follows. Dense data whose stems are hidden are treated the same way: when
    :func:`find_stems` finds fewer stems than `min_stem_share` of the CHM tops (a drone over a closed canopy:
    spanner's UAS clip, 2 stems for 20 tops, where its backpack scan shows 28 for 23 and its TLS scan 10 for 7)
    and those stems reach fewer than `min_stem_reach` of the tops (the UAS clip's 2 reach 0.6; the one stem
    of aRchi's broad crown reaches its 9 tops), the trees are the CHM crowns; the share and the reach measured
    are ``stem_share`` and ``stem_reach`` in the info.

    ``negatives="crowns"``: half of the autoencoder's negative pairs are the graph edges that join two
    different trees when the seeds grow without the decoder (those edges are then no positives); "uniform":
    uniform random node pairs (the paper).
    """

    # the one preset mechanism (Configurable.preset): each named set is the preset parameter's value
    PRESETS = {name: {"preset": name} for name in _GAE_PRESETS}
    PARAMS = (
        Param("preset", str, "default", "parameter set: paper (published), default (measured best on real scans), "
              "learned (default + autoencoder edge costs)", choices=tuple(_GAE_PRESETS)),
        Param("seed", int, 0, "seeds torch and numpy; the same seed gives the same treeID", low=0),
        Param("voxel_size", **_preset("voxel edge; the graph nodes are voxel centroids", float, unit="m", low=0,
                                      low_open=True)),
        Param("outliers", **_preset("radius outlier filter (the paper's) on the voxel centroids", bool)),
        Param("understory_height", **_preset("drop points lower than this above ground before the graph; false: "
                                             "keep every non-ground point", float, unit="m", off_ok=True)),
        Param("graph", **_preset("K nearest neighbours in xy (the paper) or in xyz", str, choices=("2d", "3d"))),
        Param("k", **_preset("neighbours per node (paper: 250)", int, low=1, high=limits.MAX_K)),
        Param("max_edge_length", **_preset("drop graph edges longer than this (3D); false: no limit", float,
                                           unit="m", low=0, low_open=True, off_ok=True)),
        Param("node_features", **_preset("xyz: standardised coordinates (the paper); geometric: also height, "
                                         "verticality, linearity", str, choices=("xyz", "geometric"))),
        Param("hidden_channels", **_preset("width of the first GCN layer", int, low=1, high=limits.MAX_CHANNELS)),
        Param("out_channels", **_preset("width of the second GCN layer (the embedding)", int, low=1,
                                        high=limits.MAX_CHANNELS)),
        Param("lr", **_preset("Adam learning rate (paper: 0.01)", float, low=0, low_open=True)),
        Param("epochs", **_preset("training epochs (paper: 250)", int, low=1, high=limits.MAX_EPOCHS)),
        Param("max_train_edges", **_preset("positive edges drawn per epoch (as many negatives): bounds memory",
                                           int, low=1)),
        Param("partition", **_preset("components: edges with p > threshold, trees = connected components; "
                                     "seeded: a shortest-path cut from the tree tops", str,
                                     choices=("components", "seeded"))),
        Param("threshold", **_preset("edge probability kept by partition=components", float, low=0, high=1)),
        Param("edge_cost", **_preset("cost of an edge in the seeded cut: gae (length x decoded probability) or "
                                     "length", str, choices=("gae", "length"))),
        Param("horizontal_weight", **_preset("weight of an edge's horizontal part in the seeded cut", float,
                                             low=0)),
        Param("cost_floor", **_preset("added to 1 - p so that sure edges still cost their length", float, low=0)),
        Param("stem_seeds", **_preset("on dense data, stems seed the cut (one seed per seen stem)", bool)),
        Param("max_stem_offset", **_preset("a top within this of a stem belongs to its tree", float, unit="m",
                                           low=0)),
        Param("crown_ratio", **_preset("... or within crown_ratio x the top's height", float, low=0)),
        Param("negatives", **_preset("the autoencoder's negative pairs: uniform or crowns", str,
                                     choices=("uniform", "crowns"))),
        Param("merge_tops", **_preset("tops no stem explains, close in one graph piece, seed one tree", bool)),
        Param("airborne_crowns", **_preset("on airborne data the trees are the CHM crowns", bool)),
        Param("min_stem_share", **_preset("with airborne_crowns, dense data with fewer stems than this share of "
                                          "the CHM tops take the CHM crowns too", float, low=0)),
        Param("min_stem_reach", **_preset("... unless the stems seen reach this share of the tops or more (a top "
                                          "within max(max_stem_offset, crown_ratio x its height) of a stem: one "
                                          "broad crown has many tops over its stem)", float, low=0, high=1)),
        Param("min_relative_height", **_preset("segments lower than this share of the median segment height are "
                                               "understorey, not trees", float, low=0, high=1)),
        Param("join_distance", **_preset("graph nodes no seed reaches, min_tree_height or higher, join the tree "
                                         "of the nearest reached node within this; 0: no tree", float, unit="m",
                                         low=0)),
        Param("min_tree_height", **_preset("segments lower than this are not trees; also the lowest tree top",
                                           float, unit="m", low=0)),
        Param("min_tree_voxels", **_preset("segments with fewer voxels are not trees", int, low=1)),
        Param("attach_low_points", **_preset("points under understory_height right below a tree's lowest voxels "
                                             "(stems) join that tree", bool)),
        Param("n_jobs", int, None, "torch threads; none: torch's default", low=1, none_ok=True),
        Param("verbose", bool, False, "log the training loss every 25 epochs (logger forestseg.trees, INFO)"),
    ) + AIRBORNE_PARAMS
    family = "its"

    def config(self) -> dict:
        """The preset's values with this object's overrides (None = preset value)."""
        cfg = dict(_GAE_PRESETS[self.preset])
        for name in cfg:
            value = getattr(self, name)
            if value is not None:
                cfg[name] = None if (value is False and name in _OFF_LENGTHS) else value
        return cfg

    def params(self) -> dict:
        """Every parameter, the preset's values resolved (:meth:`config`; a length switched off is False):
        what the run used, and what gives the same segmenter again."""
        resolved = {k: (False if v is None and k in _OFF_LENGTHS else v) for k, v in self.config().items()}
        return {p.name: getattr(self, p.name) for p in self.PARAMS} | resolved

    def replace(self, **changes):
        raw = {p.name: getattr(self, p.name) for p in self.PARAMS}  # unresolved: a new preset still applies
        return type(self)(**{**raw, **changes})

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        cfg = self.config()
        # torch is the optional extra "gae": the default preset never trains the autoencoder, the others do
        if (cfg["partition"] == "components" or cfg["edge_cost"] == "gae") and not torch_available():
            raise InvalidParameterError(f"GAESegmenter preset {self.preset!r} trains the graph autoencoder, which "
                                        'needs PyTorch and PyTorch Geometric: pip install "forestseg[gae]"')

    def airborne_segmenter(self) -> CHMSegmenter:
        """The CHMSegmenter of the airborne crowns: this object's AIRBORNE_PARAMS and min_tree_height."""
        return CHMSegmenter(min_height=self.config()["min_tree_height"],
                            **{p.name: getattr(self, p.name) for p in AIRBORNE_PARAMS})

    # ------------------------------------------------------------------------------------------ work
    def lowest_tree_height(self) -> float:
        """Points lower than this (m) are no tree: :func:`segment_trees` refuses a cloud with none higher."""
        return float(self.config()["min_tree_height"])

    def segment(self, ctx: "SegmentContext") -> np.ndarray:
        """Tree label per point of the cloud :func:`segment_trees` prepared (0: no tree; any numbering)."""
        cfg = self.config()
        low = cfg["understory_height"]
        veg = ctx.vegetation(low if low is not None else -np.inf)
        if not (ctx.hag[veg] >= cfg["min_tree_height"]).any():
            raise EmptyCloudError(f"segment_trees: no vegetation point above min_tree_height="
                                  f"{cfg['min_tree_height']:g} m")
        if cfg["partition"] == "seeded" and cfg["airborne_crowns"] and ctx.airborne:
            # airborne scans see crowns from above, not the stems and branches a graph would follow: the
            # CHM crowns are the trees (MixedConifer: graph 64 % of the canopy points in a tree, CHM 100 %)
            ctx.info.update(crowns="CHM (airborne)")
            return self.airborne_segmenter().segment(ctx)
        stem_of = np.zeros(len(ctx.xyz), dtype=np.int64)
        use_stems = cfg["stem_seeds"] and not ctx.airborne
        share_rule = use_stems and cfg["airborne_crowns"] and cfg["min_stem_share"] > 0
        tall = ctx.vegetation(cfg["min_tree_height"])
        canopy = None  # the CHM tops of the points that can be trees: the stem share and the seeds use them
        if cfg["partition"] == "seeded" or share_rule:
            canopy = CHMSegmenter(min_height=cfg["min_tree_height"], **DENSE_SETTINGS).tops(ctx.xyz[tall, :2],
                                                                                           ctx.hag[tall])
        if use_stems:
            # stems are searched low, where even small trees with low crowns show them; their points join
            # the graph below the understorey cut, so each stem reaches up into its crown
            stem_of, stem_centres = find_stems(ctx.xyz, np.where(ctx.vegetation(-np.inf), ctx.hag, -1.0))
            if share_rule:
                share = len(np.unique(stem_of[stem_of > 0])) / max(len(canopy[0]), 1)
                ctx.info.update(stem_share=round(share, 3))
                if share < cfg["min_stem_share"]:
                    apex = _apexes(ctx.hag[tall], canopy)
                    reach = _stem_reach(stem_centres, ctx.xyz[tall][apex, :2], ctx.hag[tall][apex],
                                        cfg["max_stem_offset"], cfg["crown_ratio"])
                    ctx.info.update(stem_reach=round(reach, 3))
                    if reach < cfg["min_stem_reach"]:
                        # the scan sees the crowns but (almost) none of their stems: crowns from above, as
                        # airborne; a broad crown's many tops over the one stem seen are one tree (aRchi Tree_1)
                        ctx.info.update(crowns="CHM (stems hidden)")
                        return CHMSegmenter(min_height=cfg["min_tree_height"], **DENSE_SETTINGS).segment(ctx)
            veg = veg | (stem_of > 0)
        idx = np.flatnonzero(veg)
        centroids, vox, counts = voxel_downsample(ctx.xyz[idx], cfg["voxel_size"])
        vhag = np.bincount(vox, weights=ctx.hag[idx]) / counts
        vstem = np.zeros(len(centroids), dtype=np.int64)
        np.maximum.at(vstem, vox, stem_of[idx])
        keep = np.ones(len(centroids), dtype=bool)
        if cfg["outliers"] and len(centroids) > 2:
            keep = ~RadiusOutliers(radius=PAPER_OUTLIER_VOXELS * cfg["voxel_size"],
                                   multiplier=PAPER_OUTLIER_MULTIPLIER).mask(centroids)
        nodes = np.flatnonzero(keep)
        k = cfg["k"]
        if len(nodes) <= k:
            raise EmptyCloudError(f"segment_trees: {len(nodes)} voxel(s) of vegetation, more than k={k} needed "
                                  f"(lower k or voxel_size)")
        xyz, hag, node_stem = centroids[nodes], vhag[nodes], vstem[nodes]
        src, dst, length = _knn_edges(xyz, k, cfg["graph"], cfg["max_edge_length"])
        x = _node_features(xyz, hag, cfg["node_features"], cfg["voxel_size"])
        n = len(xyz)
        if cfg["partition"] == "components":
            prob = self._learn(x, src, dst, n, None, ctx)
            on = prob > cfg["threshold"]
            adj = coo_matrix((np.ones(int(on.sum())), (src[on], dst[on])), shape=(n, n))
            _, node_label = connected_components(adj, directed=False)
            node_label = node_label + 1
        else:
            d = xyz[dst] - xyz[src]
            cost = cfg["horizontal_weight"] * np.hypot(d[:, 0], d[:, 1]) + np.abs(d[:, 2]) + 1e-9  # csgraph drops 0
            graph = csr_matrix((cost, (src, dst)), shape=(n, n))
            seeds, seed_label = self._seeds(xyz, hag, graph, node_stem, cfg, ctx, tall, canopy)
            if cfg["edge_cost"] == "gae" and len(seeds):
                cross = None
                if cfg["negatives"] == "crowns":
                    # the trees the seeds grow without the decoder say which neighbours lie in different
                    # crowns: those edges are the negatives that matter, the others the positives
                    first = _multi_source(graph, seeds, seed_label, n)
                    cross = (first[src] != first[dst]) & (first[src] > 0) & (first[dst] > 0)
                prob = self._learn(x, src, dst, n, cross, ctx)
                graph = csr_matrix((cost * (1.0 - prob + cfg["cost_floor"]), (src, dst)), shape=(n, n))
            node_label = np.zeros(n, dtype=np.int64)
            if len(seeds):
                node_label = _multi_source(graph, seeds, seed_label, n)
                node_label = _join_nearest(xyz, hag, node_label, cfg["min_tree_height"], cfg["join_distance"])
                node_label = join_floating(node_label, hag, src, dst, ctx.info.get("n_stems", 0), ctx)
        node_label = _filter_segments(node_label, hag, cfg["min_tree_height"], cfg["min_tree_voxels"],
                                      cfg["min_relative_height"])

        voxel_label = np.zeros(len(centroids), dtype=np.int64)
        voxel_label[nodes] = node_label
        labels = np.zeros(len(ctx.xyz), dtype=np.int64)
        labels[idx] = voxel_label[vox]  # every point takes its voxel's label
        if cfg["attach_low_points"] and low is not None:
            labels = _attach_low_points(ctx, labels, low, cfg["voxel_size"])
        return labels

    def _learn(self, x, src, dst, n, cross, ctx):
        """Train the autoencoder on the graph and decode every graph edge's probability. `cross` (bool per
        edge, or None for uniform random negatives) marks the edges to learn as negatives."""
        t0 = time.perf_counter()
        prob, stats = _train_and_decode(x, src, dst, n, self.config(), self.seed, self.n_jobs, self.verbose,
                                        cross)
        ctx.info.update(stats, n_nodes=n, n_edges=len(src), train_time_s=time.perf_counter() - t0)
        return prob

    def _seeds(self, xyz, hag, graph, node_stem, cfg, ctx, tall, canopy):
        """Seed nodes and their tree labels: the stems found, and the CHM tree tops that no stem explains
        (`canopy`: CHMSegmenter.tops of the points `tall`)."""
        top_nodes = _top_nodes(ctx.xyz[tall], ctx.hag[tall], xyz, canopy)
        n = len(xyz)
        stem_nodes = np.flatnonzero(node_stem > 0)
        n_stems = len(np.unique(node_stem[stem_nodes]))
        ctx.info.update(n_tops=len(top_nodes), n_stems=n_stems)
        if not n_stems:
            return top_nodes, np.arange(1, len(top_nodes) + 1)
        # a top reached from a stem, no farther from it than a crown reaches, is that stem's tree (broad
        # and many-topped crowns stay one tree); the others are trees whose stem was not seen
        _, stem_label = np.unique(node_stem[stem_nodes], return_inverse=True)
        stem_label = stem_label.ravel() + 1
        of_stem = _multi_source(graph, stem_nodes, stem_label, n)
        count = np.maximum(np.bincount(stem_label), 1)
        centre = np.column_stack([np.bincount(stem_label, weights=xyz[stem_nodes, a]) / count for a in range(2)])
        owner = of_stem[top_nodes]
        offset = np.hypot(*(xyz[top_nodes, :2] - centre[owner]).T)
        reach = np.maximum(cfg["max_stem_offset"], cfg["crown_ratio"] * hag[top_nodes])
        # a top no stem reaches is a tree only if its graph piece comes down to where stems are seen; a
        # floating piece of crown (a gap in the scan) joins the nearest tree instead
        _, piece = connected_components(graph, directed=False)
        piece_low = np.full(piece.max() + 1, np.inf)
        np.minimum.at(piece_low, piece, hag)
        grounded = piece_low[piece[top_nodes]] <= STEM_BAND[1] + GROUNDED_MARGIN
        extra = top_nodes[((owner == 0) & grounded) | ((owner > 0) & (offset > reach))]
        group = _one_crown(xyz[extra], hag[extra], piece[extra], cfg["crown_ratio"]) if cfg["merge_tops"] \
            else np.arange(len(extra))
        ctx.info.update(n_tops_without_stem=len(extra), n_trees_without_stem=len(np.unique(group)))
        return np.concatenate([stem_nodes, extra]), np.concatenate([stem_label, n_stems + 1 + group])


for _name, _values in _GAE_PRESETS.items():  # a preset is checked where it is defined, like PRESETS
    check_values(f"GAESegmenter preset {_name!r}", GAESegmenter.PARAMS, _values, fill=False)


def _one_crown(xyz, hag, piece, crown_ratio):
    """Group tops of one crown: two tops of one graph piece closer than `crown_ratio` x the higher one's
    height are one tree (transitively). Returns a group 0..g-1 per top."""
    n = len(xyz)
    if n < 2:
        return np.zeros(n, dtype=np.int64)
    pairs = cKDTree(xyz[:, :2]).query_pairs(crown_ratio * float(hag.max()), output_type="ndarray")
    d = np.hypot(*(xyz[pairs[:, 0], :2] - xyz[pairs[:, 1], :2]).T)
    ok = (d <= crown_ratio * np.maximum(hag[pairs[:, 0]], hag[pairs[:, 1]])) & \
        (piece[pairs[:, 0]] == piece[pairs[:, 1]])
    pairs = pairs[ok]
    _, group = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)),
                                    directed=False)
    return group.astype(np.int64)


def _stem_reach(stem_centres, top_xy, top_height, max_stem_offset, crown_ratio) -> float:
    """The share of the tops (`top_xy`, `top_height`) within max(max_stem_offset, crown_ratio x their height) in
    plan of a stem's centre (:func:`find_stems`' centres): the reach in which a top belongs to a stem's tree
    when the seeds are placed."""
    if not len(top_xy) or not len(stem_centres):
        return 0.0
    distance, _ = cKDTree(stem_centres).query(top_xy)
    return float(np.mean(distance <= np.maximum(max_stem_offset, crown_ratio * top_height)))


def _apexes(pts_hag, canopy) -> np.ndarray:
    """The index of the highest point of each top's cell (`canopy`: CHMSegmenter.tops of the points)."""
    tops, chm, _, cell = canopy
    cell_key = cell[:, 0] * chm.shape[1] + cell[:, 1]
    top_key = tops[:, 0] * chm.shape[1] + tops[:, 1]
    return argmax_per_group(cell_key, pts_hag, int(cell_key.max()) + 1)[top_key]


def _top_nodes(pts_xyz, pts_hag, node_xyz, canopy):
    """Graph nodes of the CHM tree tops (`canopy`: CHMSegmenter.tops of the points): the node nearest to the
    highest point of each top's cell."""
    apex = _apexes(pts_hag, canopy)
    if not len(apex):
        return np.zeros(0, dtype=np.int64)
    _, nodes = cKDTree(node_xyz).query(pts_xyz[apex])
    return np.unique(np.asarray(nodes, dtype=np.int64))


def join_floating(label, hag, src, dst, n_stems, ctx, min_low_nodes=3):
    """A tree grown from a top no stem explains whose nodes do not come down into the stem band (fewer than
    `min_low_nodes` nodes below the band's top, 2 m) is a part of a crown reaching out, a long branch, not a
    tree: it joins the tree it shares most graph edges with. Labels 1..n_stems are the stems' trees."""
    if n_stems == 0 or label.max() <= n_stems:
        return label
    n_low = np.bincount(label[hag < STEM_BAND[1]], minlength=label.max() + 1)
    floating = np.flatnonzero(n_low < min_low_nodes)
    floating = floating[floating > n_stems]
    if not len(floating):
        return label
    a, b = label[src], label[dst]
    cross = (a != b) & (a > 0) & (b > 0)
    a, b = np.concatenate([a[cross], b[cross]]), np.concatenate([b[cross], a[cross]])
    on = np.isin(a, floating)
    pair, count = np.unique(np.column_stack([a[on], b[on]]), axis=0, return_counts=True)
    best = argmax_per_group(pair[:, 0], count, label.max() + 1)  # per floating tree, its most connected neighbour
    target = np.where(best >= 0, pair[np.maximum(best, 0), 1], np.arange(label.max() + 1))
    target = follow_to_root(target)  # a floating tree joined to another floating one follows it
    ctx.info.update(n_floating_crowns=int((target[floating] != floating).sum()))
    return target[label]


def _join_nearest(xyz, hag, label, min_height, max_distance):
    """Nodes no seed reached (graph pieces cut off by gaps in sparse or occluded scans) take the label of
    the nearest labelled node within `max_distance` (m), so no crown is left without a tree."""
    lost = np.flatnonzero((label == 0) & (hag >= min_height))
    done = np.flatnonzero(label > 0)
    if not len(lost) or not len(done):
        return label
    dist, near = cKDTree(xyz[done]).query(xyz[lost], distance_upper_bound=max_distance)
    hit = np.isfinite(dist)
    out = label.copy()
    out[lost[hit]] = label[done[near[hit]]]
    return out


def _multi_source(graph, nodes, labels, n):
    """Label every node with the label of its nearest source (shortest path); 0 where unreachable."""
    _, _, sources = dijkstra(graph, directed=False, indices=nodes, min_only=True, return_predecessors=True)
    of = np.zeros(n, dtype=np.int64)
    of[nodes] = labels
    return np.where(sources >= 0, of[np.maximum(sources, 0)], 0)


def _knn_edges(xyz, k, graph, max_edge_length):
    """Undirected KNN graph as unique pairs (src < dst), with 3D lengths."""
    pts = xyz[:, :2] if graph == "2d" else xyz
    _, nbr = cKDTree(pts).query(pts, k=k + 1)
    n = len(xyz)
    src = np.repeat(np.arange(n, dtype=np.int64), k)
    dst = nbr[:, 1:].astype(np.int64).ravel()
    a, b = np.minimum(src, dst), np.maximum(src, dst)
    keep = a != b
    key = np.unique(a[keep] * n + b[keep])
    src, dst = key // n, key % n
    length = np.linalg.norm(xyz[src] - xyz[dst], axis=1)
    if max_edge_length is not None:
        ok = length <= max_edge_length
        src, dst, length = src[ok], dst[ok], length[ok]
    return src, dst, length


def _node_features(xyz, hag, kind, voxel_size):
    centred = xyz - xyz.mean(axis=0)
    scale = centred.std() or 1.0
    cols = [centred / scale]
    if kind == "geometric":
        from ..features.geometric import compute_features

        feats = compute_features(xyz, radius=max(3.0 * voxel_size, 0.5), features=("verticality", "linearity"))
        extra = np.column_stack([np.nan_to_num(feats["verticality"]), np.nan_to_num(feats["linearity"])])
        cols += [(hag / max(hag.max(), 1e-9))[:, None], extra]
    return np.column_stack(cols).astype(np.float32)


def torch_available() -> bool:
    """Whether PyTorch and PyTorch Geometric can be imported (looked up, not imported: torch takes seconds)."""
    import importlib.util

    return all(importlib.util.find_spec(name) is not None for name in ("torch", "torch_geometric"))


def _train_and_decode(x, src, dst, n, cfg, seed, n_jobs, verbose, cross=None):
    """Train the GAE on the graph (src, dst) and decode the probability of every graph edge.

    Positives are the graph's edges; negatives uniform random node pairs, or, where `cross` (bool per
    edge) is given, half of them the edges it marks (which are then no positives). Torch's thread count
    and deterministic-algorithms flag are restored afterwards."""
    import torch

    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    try:
        with warnings.catch_warnings():  # torch's and PyG's notices to developers are no news to users
            for notice in (r".*[Ss]parse CSR tensor support is in beta", r"Sparse invariant checks are implicitly",
                           r"`torch\.jit\.script` is deprecated"):
                warnings.filterwarnings("ignore", message=notice)
            return _train_and_decode_impl(x, src, dst, n, cfg, seed, n_jobs, verbose, cross)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


def _train_and_decode_impl(x, src, dst, n, cfg, seed, n_jobs, verbose, cross):
    try:
        import torch
        import torch.nn.functional as F
        from torch_geometric.nn import GAE, GCNConv
    except ImportError as exc:  # pragma: no cover
        raise ImportError('GAESegmenter needs PyTorch and PyTorch Geometric: pip install "forestseg[gae]"') from exc

    if n_jobs is not None:
        torch.set_num_threads(int(n_jobs))
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    gen = torch.Generator().manual_seed(seed)

    # symmetric normalised adjacency with self loops, D^-1/2 (A + I) D^-1/2, as a sparse CSR tensor:
    # GCNConv(normalize=False) then runs one sparse-dense product per layer, O(N K) memory.
    rows = np.concatenate([src, dst, np.arange(n)])
    cols = np.concatenate([dst, src, np.arange(n)])
    deg = np.bincount(rows, minlength=n).astype(np.float64)
    dinv = 1.0 / np.sqrt(deg)
    adj = csr_matrix((dinv[rows] * dinv[cols], (rows, cols)), shape=(n, n))
    adj.sort_indices()
    adj_t = torch.sparse_csr_tensor(torch.from_numpy(adj.indptr.astype(np.int64)),
                                    torch.from_numpy(adj.indices.astype(np.int64)),
                                    torch.from_numpy(adj.data.astype(np.float32)), size=(n, n))

    class SymmetricSpMM(torch.autograd.Function):
        """A @ h for a constant symmetric sparse A: the backward pass reuses A (A^T = A) instead of
        transposing the CSR tensor, 4-8x faster on the CPU."""

        @staticmethod
        def forward(ctx, a, h):
            ctx.a = a
            return a @ h

        @staticmethod
        def backward(ctx, grad):
            return None, ctx.a @ grad

    class SymmetricGCNConv(GCNConv):
        """GCNConv on a precomputed, symmetric, normalised sparse adjacency."""

        def message_and_aggregate(self, adj_t, x):
            return SymmetricSpMM.apply(adj_t, x)

    class Encoder(torch.nn.Module):
        def __init__(self, fin, hidden, out):
            super().__init__()
            self.conv1 = SymmetricGCNConv(fin, hidden, normalize=False)
            self.conv2 = SymmetricGCNConv(hidden, out, normalize=False)

        def forward(self, feat, a):
            return self.conv2(F.relu(self.conv1(feat, a)), a)

    model = GAE(Encoder(x.shape[1], cfg["hidden_channels"], cfg["out_channels"]))
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    feat = torch.from_numpy(x)
    pos_all = torch.from_numpy(np.stack([src, dst]))
    e = pos_all.shape[1]
    cross = np.zeros(e, dtype=bool) if cross is None else np.asarray(cross, dtype=bool)
    pos_train = pos_all[:, torch.from_numpy(np.flatnonzero(~cross))]
    neg_pool = pos_all[:, torch.from_numpy(np.flatnonzero(cross))]
    e_pos = pos_train.shape[1]
    m = min(e_pos, cfg["max_train_edges"])
    losses = []
    t0 = time.perf_counter()
    for epoch in range(cfg["epochs"]):
        model.train()
        opt.zero_grad()
        z = model.encode(feat, adj_t)
        pos = pos_train if m == e_pos else pos_train[:, torch.randint(0, e_pos, (m,), generator=gen)]
        neg = torch.randint(0, n, (2, m), generator=gen)  # uniform pairs: ~k/n of them are true edges
        if neg_pool.shape[1]:  # half of the negatives from the pairs that matter
            half = m // 2
            neg[:, :half] = neg_pool[:, torch.randint(0, neg_pool.shape[1], (half,), generator=gen)]
        logits = torch.cat([model.decode(z, pos, sigmoid=False), model.decode(z, neg, sigmoid=False)])
        target = torch.cat([torch.ones(m), torch.zeros(m)])
        loss = F.binary_cross_entropy_with_logits(logits, target)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if verbose and (epoch % 25 == 0 or epoch == cfg["epochs"] - 1):
            logger.info("GAE epoch %4d loss %.4f", epoch, losses[-1])
    train_s = time.perf_counter() - t0
    model.eval()
    prob = np.empty(e, dtype=np.float64)
    with torch.no_grad():
        z = model.encode(feat, adj_t)
        for start in range(0, e, 1_000_000):  # decode the candidate edges only, in chunks
            stop = min(e, start + 1_000_000)
            prob[start:stop] = model.decode(z, pos_all[:, start:stop], sigmoid=True).double().numpy()
    stats = {"final_loss": losses[-1] if losses else float("nan"), "epochs": cfg["epochs"],
             "train_edges_per_s": 2.0 * m * cfg["epochs"] / max(train_s, 1e-9), "loss_history": losses,
             "edge_probability": prob}
    return prob, stats


def _filter_segments(label, hag, min_height, min_voxels, relative_height=0.0):
    """Zero the segments that are too low or too small -- lower than `min_height`, or than
    `relative_height` x the median height of the others (shrubs and understorey under a canopy) -- and
    renumber the others 1..n."""
    if not label.any():
        return label
    top = np.zeros(label.max() + 1)
    np.maximum.at(top, label, hag)
    size = np.bincount(label, minlength=label.max() + 1)
    good = (top >= min_height) & (size >= min_voxels)
    good[0] = False
    if relative_height > 0 and good.any():
        good &= top >= relative_height * float(np.median(top[good]))
    new = np.zeros(len(good), dtype=np.int64)
    new[good] = np.arange(1, int(good.sum()) + 1)
    return new[label]


def _attach_low_points(ctx, labels, low, voxel_size):
    """Points under the understory cut, within one voxel (xy) of a tree point in the :data:`LOW_POINTS_BAND`
    above the cut
    (the stem continuing downwards), take that tree's id."""
    band = (labels > 0) & (ctx.hag >= low) & (ctx.hag < low + LOW_POINTS_BAND)
    below = ctx.vegetation(-np.inf) & (ctx.hag < low)
    if not band.any() or not below.any():
        return labels
    tree = cKDTree(ctx.xyz[band, :2])
    dist, nearest = tree.query(ctx.xyz[below, :2], distance_upper_bound=voxel_size)
    hit = np.isfinite(dist)
    out = labels.copy()
    target = np.flatnonzero(below)[hit]
    out[target] = labels[np.flatnonzero(band)[nearest[hit]]]
    return out
