"""The GAE paper preset's documented outcome (trees.py, module docstring): a graph autoencoder trained to
reconstruct the KNN graph gives (almost) every graph edge a probability > 0.5, so thresholding at 0.5
leaves one connected component: the whole plot is one tree."""
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("torch_geometric")

from forestseg.trees import GAESegmenter, segment_trees  # noqa: E402


def test_paper_preset_gives_one_component(synthetic_plot):
    cloud, stems = synthetic_plot
    assert len(stems["treeID"]) == 4
    algorithm = GAESegmenter(preset="paper", epochs=3)  # the published method, briefly trained
    assert algorithm.params()["partition"] == "components" and algorithm.params()["threshold"] == 0.5
    out, table, info = segment_trees(cloud, algorithm, return_info=True)
    assert info["n_trees"] == 1 and len(table["treeID"]) == 1
    assert np.mean(info["edge_probability"] > 0.5) > 0.95, "the decoder no longer keeps (almost) every edge"
    truth = cloud["treeID"] > 0
    assert np.mean(out["treeID"][truth] == 1) > 0.95  # the four true trees all in that one
