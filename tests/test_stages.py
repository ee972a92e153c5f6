"""The stage protocol on one region (run_whole, Chain) and the tree-algorithm protocol the stages call."""
import numpy as np

from forestseg import PointCloud
from forestseg.preprocessing import height_above_ground
from forestseg.stages import Chain, ClassifyStage, HeightStage, TreesStage, run_whole
from forestseg.testing.synth import make_plot
from forestseg.trees import segment_trees


class OneTree:
    """A third-party segmenter: every vegetation point of 2 m or more is one tree."""

    family = "its"

    def lowest_tree_height(self) -> float:
        return 2.0

    def segment(self, ctx) -> np.ndarray:
        return ctx.vegetation(2.0).astype(np.int64)

    def params(self) -> dict:
        return {}


def _plot():
    cloud, _ = make_plot(seed=3, size=20.0, density=20, platform="als")
    return PointCloud(cloud.xyz, {"classification": cloud["classification"]})


def test_an_algorithm_with_the_public_protocol_segments_through_the_verb_and_the_stage():
    cloud = _plot()
    labelled, table = segment_trees(cloud, OneTree())
    tree, hag = np.asarray(labelled["treeID"]), np.asarray(labelled["HeightAboveGround"])
    assert len(table["treeID"]) == 1 and tree.max() == 1
    assert (hag[tree > 0] >= 2.0).all() and not (np.asarray(cloud["classification"])[tree > 0] == 2).any()
    assert np.mean(tree[hag >= 3.0] > 0) > 0.9  # the canopy is the tree
    values = run_whole(TreesStage(OneTree()), cloud.with_fields(HeightAboveGround=labelled["HeightAboveGround"]))
    assert np.array_equal(values["treeID"], tree)


def test_a_chain_gives_each_stage_the_fields_of_the_ones_before_and_adds_their_buffers():
    cloud = _plot()
    chain = Chain((ClassifyStage(margin=10.0), HeightStage(dtm_cell=0.5, margin=5.0)),
                  rename=(("HeightAboveGround", "hag"),))
    assert chain.buffer == 15.0 and chain.fields == ("classification", "HeightAboveGround")
    values = run_whole(chain, cloud)
    # the file's ground is kept (the survey's "class 2"), so the heights are the TIN over it
    assert np.array_equal(values["hag"], height_above_ground(cloud, 0.5))
    ground = run_whole(ClassifyStage(), cloud)["classification"] == 2
    assert np.array_equal(ground, np.asarray(cloud["classification"]) == 2)


def test_a_region_of_a_few_stray_points_gets_no_ground_and_no_height_instead_of_an_error():
    stray = PointCloud(np.array([[0.0, 0.0, 100.0], [50.0, 3.0, 140.0]]), {"classification": np.ones(2, np.uint8)})
    assert run_whole(ClassifyStage(), stray)["classification"].tolist() == [1, 1]  # CSF needs 3 points
    assert np.isnan(run_whole(Chain((ClassifyStage(), HeightStage())), stray)["HeightAboveGround"]).all()


def test_the_classes_margin_is_the_cloths_only_where_csf_runs_and_five_metres_give_the_whole_clouds_outliers():
    from dataclasses import replace

    from forestseg.preprocessing import CSF, IsolatedOutliers, RadiusOutliers, survey

    cloud, _ = make_plot(seed=5, size=40.0, density=20, platform="als")
    rng = np.random.default_rng(5)
    birds = np.column_stack([rng.uniform(0, 40, (30, 2)) + cloud.xyz[:, :2].min(axis=0),
                             np.full(30, cloud.xyz[:, 2].max() + 30.0)])
    cloud = PointCloud(np.vstack([cloud.xyz, birds]),
                       {"classification": np.r_[np.asarray(cloud["classification"]), np.ones(30, np.uint8)]})
    decided = survey([cloud])
    assert decided.ground == "class 2"
    stage = ClassifyStage(IsolatedOutliers(), CSF(), decided)
    assert stage.buffer == 5.0
    assert ClassifyStage(IsolatedOutliers(), CSF(), replace(decided, ground="CSF")).buffer == 10.0
    assert ClassifyStage(RadiusOutliers(radius=8.0), CSF(), decided).buffer == 8.0
    assert HeightStage(replace(decided, ground="HeightAboveGround field")).buffer == 0.0
    whole = run_whole(stage, cloud)["classification"]
    lo = cloud.xyz[:, :2].min(axis=0)
    x0, y0, x1, y1 = lo[0] + 10.0, lo[1] + 10.0, lo[0] + 30.0, lo[1] + 30.0
    x, y = cloud.xyz[:, 0], cloud.xyz[:, 1]
    region = np.flatnonzero((x >= x0 - 5.0) & (x <= x1 + 5.0) & (y >= y0 - 5.0) & (y <= y1 + 5.0))
    owned = (x[region] >= x0) & (x[region] < x1) & (y[region] >= y0) & (y[region] < y1)
    tile = stage.run(cloud.subset(region), owned, (x0, y0, x1, y1))
    expected = whole[region[owned]]
    assert np.count_nonzero(expected == 7) >= 5  # the birds over the core
    assert np.array_equal(tile.values["classification"], expected)
