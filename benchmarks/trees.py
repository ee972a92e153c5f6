"""Accuracy, time and memory of segment_trees: every method and ablation on every synthetic data set.

    PYTHONPATH=src python benchmarks/trees.py                       # all cases, 30 m plots, 400 pts/m²
    PYTHONPATH=src python benchmarks/trees.py --quick               # two data sets, fewer epochs
    PYTHONPATH=src python benchmarks/trees.py --methods chm gae-default --datasets plantation-backpack
    PYTHONPATH=src python benchmarks/trees.py --density 5000 --methods gae-default   # backpack density

Each case runs in its own process (peak memory = that process's max RSS, Python and torch included). The
reference is make_plot's exact treeID, removed from the cloud before segmenting. Columns: precision,
recall, F1 and coverage of the FOR-instance point matching (IoU >= 0.5), detection F1 of the stem
positions (Hungarian matching within 2 m), number of trees found / reference, time end to end (s),
peak memory (MB), GAE training throughput (positive + negative edges per second).

Rows (methods):
  chm                    CHMSegmenter(): CHM 0.5 m, variable-window lmf, dalponte2016-like growing
  gae-paper              GAESegmenter("paper"): 2D KNN K=250, threshold 0.5, connected components
  gae-default            GAESegmenter(): the default preset (seeded geodesic cut on edge lengths)
  gae-learned            GAESegmenter("learned"): the default + the autoencoder's decoded probabilities
Ablations of the default preset, one design choice switched off each:
  keep-understory        understory_height=False (every non-ground point in the graph)
  isotropic              horizontal_weight=1 (plain 3D edge length)
  xyz-features           the learned preset with node_features="xyz" (no HAG, verticality, linearity)
  2d-graph               graph="2d" (the paper's 2D KNN, k=12)
  components             the paper's partition (p > 0.5, connected components) on the default graph
  no-stems               stem_seeds=False (CHM tops are the only seeds)
  epochs-100             the learned preset with 100 training epochs instead of 30
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

METHODS = {
    "chm": ("chm", {}),
    "gae-paper": ("gae", {"preset": "paper"}),
    "gae-default": ("gae", {}),
    "gae-learned": ("gae", {"preset": "learned"}),
    "keep-understory": ("gae", {"understory_height": False}),
    "isotropic": ("gae", {"horizontal_weight": 1.0}),
    "xyz-features": ("gae", {"preset": "learned", "node_features": "xyz"}),
    "2d-graph": ("gae", {"graph": "2d"}),
    "components": ("gae", {"partition": "components"}),
    "no-stems": ("gae", {"stem_seeds": False}),
    "epochs-100": ("gae", {"preset": "learned", "epochs": 100}),
}
DATASETS = {  # name -> make_plot arguments (seed 7 plantation backpack is the target plot)
    "plantation-backpack": dict(seed=7, kind="plantation", platform="mls"),
    "plantation-airborne": dict(seed=7, kind="plantation", platform="als"),
    "natural-backpack": dict(seed=3, kind="natural", platform="mls"),
    "natural-airborne": dict(seed=3, kind="natural", platform="als"),
}

SINGLE_TREES = ROOT.parent / "shared" / "data" / "singletrees"
REAL_TREES = ("ITSMe/tree_1_pc.txt", "ITSMe/tree_2_pc.txt", "ITSMe/buttressed_tree_1_pc.txt", "TreeLS/pine.laz",
              "TreeLS/spruce.laz", "aRchi/Tree_1_point_cloud.las", "aRchi/Tree_2_point_cloud.las",
              "AdTree/tree1.xyz", "AdTree/tree7.xyz", "AdTree/tree13.xyz", "AdTree/tree33.xyz",
              "rTLS/pc_tree_derived.laz")
DATASETS["real-composed"] = None  # the real single trees of shared/data/singletrees placed on a flat plot


def compose_real_plot(seed: int = 0, overlap: float = 0.1):
    """The 12 real single trees (TLS, photogrammetry, models) on a flat, sampled ground: each tree's base
    (lowest point) at z = 0, its stem (mean xy of its lowest metre) at a position drawn so that
    neighbouring crowns overlap by about `overlap` of their half-widths. Exact treeID by construction."""
    import numpy as np

    from forestseg import PointCloud, read

    rng = np.random.default_rng(seed)
    clouds = []
    for name in REAL_TREES:
        path = SINGLE_TREES / name
        xyz = read(str(path)).xyz if path.suffix in (".las", ".laz") else np.loadtxt(path, usecols=(0, 1, 2))
        xyz = xyz - [0.0, 0.0, xyz[:, 2].min()]
        base = xyz[xyz[:, 2] < 1.0, :2].mean(axis=0)
        xyz[:, :2] -= base
        clouds.append(xyz)
    radius = [np.quantile(np.hypot(c[:, 0], c[:, 1]), 0.98) for c in clouds]
    placed: list[tuple[float, float, float]] = []
    parts, ids = [], []
    for t in np.argsort(radius)[::-1]:
        for _ in range(10000):  # grows the plot until a place fits
            side = 10.0 + 2.5 * len(placed) + 0.01 * _
            x, y = rng.uniform(0, side, 2)
            if all(np.hypot(x - px, y - py) >= (1 - overlap) * (radius[t] + pr) for px, py, pr in placed):
                break
        placed.append((x, y, radius[t]))
        parts.append(clouds[t] + [x, y, 0.0])
        ids.append(np.full(len(clouds[t]), len(placed), dtype=np.int32))
    xyz = np.concatenate(parts)
    lo, hi = xyz[:, :2].min(axis=0) - 2.0, xyz[:, :2].max(axis=0) + 2.0
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], 0.25), np.arange(lo[1], hi[1], 0.25))
    ground = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0.0, 0.02, gx.size)])
    xyz = np.concatenate([xyz, ground])
    tree_id = np.concatenate(ids + [np.zeros(len(ground), dtype=np.int32)])
    classification = np.where(tree_id > 0, 1, 2).astype(np.uint8)
    stems = {"x": np.array([p[0] for p in placed]), "y": np.array([p[1] for p in placed])}
    return PointCloud(xyz, {"classification": classification, "treeID": tree_id}, source="real-composed"), stems


def run_case(method: str, dataset: str, density: float, size: float, epochs: int | None) -> dict:
    import numpy as np

    from forestseg import PointCloud, make_plot
    from forestseg.evaluation.matching import match_instances, match_positions
    from forestseg.trees import CHMSegmenter, GAESegmenter, segment_trees

    if dataset == "real-composed":
        cloud, stems = compose_real_plot()
    else:
        cloud, stems = make_plot(density=density, size=size, **DATASETS[dataset])
    ref = cloud["treeID"]
    cloud = PointCloud(cloud.xyz, {k: v for k, v in cloud.attrs.items() if k != "treeID"}, source=cloud.source)
    kind, kw = METHODS[method]
    if kind == "chm":
        algo = CHMSegmenter(**kw)
    else:
        kw = dict(kw)
        if epochs is not None and "epochs" not in kw:
            kw["epochs"] = epochs
        algo = GAESegmenter(**kw)
    t0 = time.perf_counter()
    out, table, info = segment_trees(cloud, algo, return_info=True)
    elapsed = time.perf_counter() - t0
    inst = match_instances(out["treeID"], ref)
    pos = match_positions(np.column_stack([table["x"], table["y"]]), None,
                          np.column_stack([stems["x"], stems["y"]]), max_distance=2.0)
    return {"method": method, "dataset": dataset, "points": len(cloud), "precision": inst["precision"],
            "recall": inst["recall"], "f1": inst["f1"], "coverage": inst["coverage"], "pos_f1": pos["f1"],
            "trees": len(table["treeID"]), "ref": len(stems["x"]), "time_s": elapsed,
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "edges_per_s": info.get("train_edges_per_s"), "nodes": info.get("n_nodes"),
            "edges": info.get("n_edges"), "epochs": info.get("epochs")}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--datasets", nargs="+", default=[d for d in DATASETS if d != "real-composed"],
                        choices=list(DATASETS), help="default: the synthetic ones")
    parser.add_argument("--density", type=float, default=400.0, help="points per m² (default 400)")
    parser.add_argument("--size", type=float, default=30.0, help="plot side, m (default 30)")
    parser.add_argument("--epochs", type=int, default=None, help="override every GAE's epochs")
    parser.add_argument("--quick", action="store_true", help="two data sets, 30 epochs")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    parser.add_argument("--case", nargs=2, help=argparse.SUPPRESS)  # child mode: METHOD DATASET
    args = parser.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(args.case[0], args.case[1], args.density, args.size, args.epochs)))
        return
    if args.quick:
        args.datasets = [d for d in args.datasets if d in ("plantation-backpack", "natural-backpack")]
        args.epochs = args.epochs or 30
    rows = []
    head = (f"{'method':18s} {'dataset':20s} {'points':>8s} {'P':>6s} {'R':>6s} {'F1':>6s} {'cover':>6s} "
            f"{'posF1':>6s} {'trees':>7s} {'time s':>7s} {'peak MB':>8s} {'edges/s':>9s}")
    print(head)
    print("-" * len(head))
    for dataset in args.datasets:
        for method in args.methods:
            cmd = [sys.executable, __file__, "--case", method, dataset, "--density", str(args.density),
                   "--size", str(args.size)] + ([] if args.epochs is None else ["--epochs", str(args.epochs)])
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["?"])[-1]
                print(f"{method:18s} {dataset:20s} FAILED: {last}")
                continue
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            rows.append(r)
            eps = f"{r['edges_per_s'] / 1e6:8.2f}M" if r["edges_per_s"] else f"{'-':>9s}"
            print(f"{method:18s} {dataset:20s} {r['points']:8d} {r['precision']:6.3f} {r['recall']:6.3f} "
                  f"{r['f1']:6.3f} {r['coverage']:6.3f} {r['pos_f1']:6.3f} {r['trees']:3d}/{r['ref']:<3d} "
                  f"{r['time_s']:7.1f} {r['peak_mb']:8.0f} {eps}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
