"""The real references of ../shared/data for the tree benchmarks: composed plots and real files."""
from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FORESTSEG_SHARED_DATA", ROOT.parent / "shared" / "data"))
SINGLE = SHARED / "singletrees"

# name -> (file, scale): one real scan each; conifers appear rotated and rescaled to fill a stand
CONIFER = [("TreeLS/pine.laz", 1.0), ("TreeLS/spruce.laz", 1.0), ("TreeLS/pine.laz", 0.85),
           ("TreeLS/spruce.laz", 1.15), ("TreeLS/pine.laz", 1.1), ("TreeLS/spruce.laz", 0.9)]
BROADLEAF = [("ITSMe/tree_1_pc.txt", 1.0), ("ITSMe/tree_2_pc.txt", 1.0), ("ITSMe/buttressed_tree_1_pc.txt", 1.0),
             ("ITSMe/pc_tree_uav.txt", 1.0), ("aRchi/Tree_1_point_cloud.las", 1.0), ("AdTree/tree13.xyz", 1.0),
             ("AdTree/tree33.xyz", 1.0), ("rTLS/pc_tree_derived.laz", 1.0)]
MIXED = [("TreeLS/pine.laz", 1.0), ("TreeLS/spruce.laz", 1.0), ("ITSMe/tree_1_pc.txt", 1.0),
         ("ITSMe/tree_2_pc.txt", 1.0), ("aRchi/Tree_1_point_cloud.las", 1.0), ("AdTree/tree33.xyz", 1.0),
         ("rTLS/pc_tree_derived.laz", 1.0), ("aRchi/Tree_2_point_cloud.las", 1.0), ("AdTree/tree1.xyz", 1.0)]
SETS = {"conifer": CONIFER, "broadleaf": BROADLEAF, "mixed": MIXED}
OVERLAPS = (0.1, 0.25, 0.4)


@functools.lru_cache(maxsize=None)
def load_tree(name: str) -> np.ndarray:
    from forestseg import read

    path = SINGLE / name
    if path.suffix in (".las", ".laz"):
        return read(str(path)).xyz
    return np.loadtxt(path, usecols=(0, 1, 2))


def _forest(seed: int) -> list:
    """Every distinct tree of the sets three times, rescaled around 0.8, 1.0 and 1.2, in a seeded order:
    36 trees of 4-32 m, a stand rather than a group."""
    from forestseg.testing.composite import normalise_tree

    rng = np.random.default_rng(100 + seed)
    names = sorted({n for trees in SETS.values() for n, _ in trees})
    trees = [normalise_tree(load_tree(n)) * rng.uniform(s - 0.1, s + 0.1) for s in (0.8, 1.0, 1.2) for n in names]
    return [trees[i] for i in rng.permutation(len(trees))]


def composed(kind: str, overlap: float, seed: int = 0, **kw):
    """(cloud without treeID, reference treeID, stems) of one composed plot (`kind` a key of SETS, or
    "forest": :func:`_forest`)."""
    from forestseg import PointCloud
    from forestseg.testing.composite import compose_plot, normalise_tree

    trees = _forest(seed) if kind == "forest" else [normalise_tree(load_tree(n)) * s for n, s in SETS[kind]]
    cloud, stems = compose_plot(trees, overlap=overlap, seed=seed, source=f"{kind}-{overlap:g}", **kw)
    ref = cloud["treeID"]
    attrs = {k: v for k, v in cloud.attrs.items() if k != "treeID"}
    return PointCloud(cloud.xyz, attrs, source=cloud.source), ref, stems


def composed_airborne(kind: str, overlap: float, pulse_density: float = 10.0, seed: int = 0):
    """A composed plot as an airborne scanner would see it (:func:`forestseg.testing.composite.airborne_sample`)."""
    from forestseg.testing.composite import airborne_sample

    cloud, ref, stems = composed(kind, overlap, seed=seed)
    full = cloud.with_fields(treeID=ref)
    als = airborne_sample(full, pulse_density=pulse_density, seed=seed)
    ref = als["treeID"]
    from forestseg import PointCloud

    return PointCloud(als.xyz, {k: v for k, v in als.attrs.items() if k != "treeID"}, source=als.source + "-als"), \
        ref, stems


def tree_only(seed: int = 0):
    """Three neighbouring big broadleaf TLS trees with no ground, no understorey, no noise."""
    from forestseg import PointCloud
    from forestseg.testing.composite import compose_plot, normalise_tree

    names = ["ITSMe/tree_1_pc.txt", "ITSMe/tree_2_pc.txt", "ITSMe/buttressed_tree_1_pc.txt"]
    cloud, stems = compose_plot([normalise_tree(load_tree(n)) for n in names], overlap=0.25, seed=seed,
                                ground_density=0.0, understorey=False, noise=False, source="tree-only")
    ref = cloud["treeID"]
    keep = ref > 0
    return PointCloud(cloud.xyz[keep], {"classification": cloud["classification"][keep]}, source="tree-only"), \
        ref[keep], stems


def noisy_synthetic(seed: int = 11, density: float = 5500.0):
    """The synthetic natural plot with its Classification set to 1 everywhere (noise and ground unknown)."""
    from forestseg import PointCloud, make_plot

    cloud, stems = make_plot(seed=seed, kind="natural", density=density)
    ref = cloud["treeID"]
    attrs = {k: v for k, v in cloud.attrs.items() if k != "treeID"}
    attrs["classification"] = np.ones(len(cloud), dtype=np.uint8)
    return PointCloud(cloud.xyz, attrs, source="synthetic-noisy"), ref, stems
