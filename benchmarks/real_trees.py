"""Trees on real data: every forestseg method and the peers a user would pick, on every real reference.

    PYTHONPATH=src python benchmarks/real_trees.py                      # everything (about an hour here)
    PYTHONPATH=src python benchmarks/real_trees.py --datasets mixed-0.25 tree-only --methods gae chm
    bash benchmarks/peers/setup.sh                                      # first, for the peer rows

Data (../shared/data, or $FORESTSEG_SHARED_DATA), scorer in the `scorer` column:
  {conifer,broadleaf,mixed}-{0.1,0.25,0.4}  real single-tree scans of singletrees/ composed at that crown
                        overlap, on a sloped undulating ground with grass, shrubs and unclassified noise;
                        every point class 1, as from the scanner (forestseg.testing.composite.compose_plot).
                        IoU: FOR-instance point matching, IoU >= 0.5, exact ids. With -s1 or -s2: laid
                        out with another seed (only when named in --datasets).
  {mixed,broadleaf}-0.25-als  the same plots seen by a simulated discrete-return ALS (10 pulses/m²,
                        ~14 pts/m²). IoU, and pos: stems >= 10 m matched within 3 m (Hungarian).
  forest-{0.1,0.3}-als  a stand of 36 trees (every distinct single tree three times, rescaled), ALS view.
  tree-only             three big broadleaf TLS trees (ITSMe), no ground, no understorey. IoU.
  synthetic-noisy       forestseg synth --kind natural --density 5500 --seed 11, classes set to 1. IoU.
  flanders-SA{2,3}      ALS, manual per-point element_id: single trees (element_type 1) are the reference;
                        a segment counts against precision only when most of its points are on them. IoU.
  mixedconifer          lidR/MixedConifer.laz against lidR's own treeID: agreement, not accuracy. IoU.
  lpine, pine-plot, spanner-{ALS,UAS,MLS,TLS}, megaplot, topography, pyfor, bcts-1   no reference:
                        counts, and the share of vegetation points above 2 m in a tree.
Every row: trees found / reference, precision, recall, F1, coverage (mean best IoU per reference tree),
share of the vegetation points above 2 m that belong to a tree, wall time and peak memory of the run (a
child process per row; the peers in their own venvs, see benchmarks/peers/).

Methods: gae (the default preset: seeded geodesic cut on edge lengths), gae-learned (edge costs scaled
by the autoencoder's decoded probabilities, trained against the edges between the seeds' first trees),
gae-uniform (the same with the paper's uniform random negatives), chm (CHMSegmenter), gae-paper (the
published preset; slow: 250 epochs on a K=250 graph, only with --with-paper), and the installed peers.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
sys.path.insert(0, str(HERE))

import _realdata as R  # noqa: E402

FORESTSEG = {
    "gae": {},  # the default: seeded geodesic cut, no training
    "gae-learned": {"preset": "learned"},  # + decoded probabilities, crown negatives
    "gae-uniform": {"preset": "learned", "negatives": "uniform"},  # + decoded probabilities, uniform negatives
    "chm": None,
    "gae-paper": {"preset": "paper"},
}
PEERS = ["pointtree-treex", "pointtree-coarsetofine", "3dfin", "3dfin-retuned", "skimage-watershed"]


def _file(*parts):
    from forestseg import read

    return read(str(R.SHARED.joinpath(*parts)))


def _flanders(area):
    """Vegetation points only (no ground): heights above the lowest points, as a user would give them."""
    import dataclasses

    from forestseg.preprocessing import prepare, survey

    cloud = _file("flanders_reference_trees", f"SA{area}_merged_reference.laz")
    ref = np.where(np.asarray(cloud["element_type"]) == 1, np.asarray(cloud["element_id"]), 0).astype(np.int64)
    keep = {k: v for k, v in cloud.attrs.items() if k not in ("element_id", "element_type")}
    alone = dataclasses.replace(survey([cloud]), ground="trees alone")
    keep["HeightAboveGround"] = prepare(cloud, alone)[1]
    from forestseg import PointCloud

    return PointCloud(cloud.xyz, keep, header=cloud.header, source=cloud.source), ref, None


def _mixedconifer():
    cloud = _file("lidR", "MixedConifer.laz")
    ref = np.asarray(cloud["treeID"], dtype=np.float64)
    ref = np.where(np.isfinite(ref) & (ref < 1e9), ref, 0).astype(np.int64)  # lidR's "no tree" no-data
    from forestseg import PointCloud

    attrs = {k: v for k, v in cloud.attrs.items() if k != "treeID"}
    return PointCloud(cloud.xyz, attrs, header=cloud.header, source=cloud.source), ref, None


def _unlabelled(*parts):
    return lambda: (_file(*parts), None, None)


DATASETS = {f"{kind}-{ov:g}": (lambda kind=kind, ov=ov: R.composed(kind, ov), "IoU")
            for kind in R.SETS for ov in R.OVERLAPS}
# the same composites laid out with other seeds (other neighbours, spacings and rotations): not in the default
# run, for how much one layout's score says
SEEDED = {f"{kind}-{ov:g}-s{seed}": (lambda kind=kind, ov=ov, seed=seed: R.composed(kind, ov, seed=seed), "IoU")
          for kind in R.SETS for ov in R.OVERLAPS for seed in (1, 2)}
DATASETS.update({
    "mixed-0.25-als": (lambda: R.composed_airborne("mixed", 0.25), "IoU+pos"),
    "broadleaf-0.25-als": (lambda: R.composed_airborne("broadleaf", 0.25), "IoU+pos"),
    **{f"forest-{ov:g}-als": (lambda ov=ov: R.composed_airborne("forest", ov), "IoU+pos") for ov in (0.1, 0.3)},
    "tree-only": (R.tree_only, "IoU"),
    "synthetic-noisy": (R.noisy_synthetic, "IoU"),
    "flanders-SA2": (lambda: _flanders(2), "IoU, single trees"),
    "flanders-SA3": (lambda: _flanders(3), "IoU, single trees"),
    "mixedconifer": (_mixedconifer, "agreement IoU"),
    "lpine": (_unlabelled("treeiso", "LPine1_demo.laz"), "counts"),
    "pine-plot": (_unlabelled("TreeLS", "pine_plot.laz"), "counts"),
    **{f"spanner-{p}": (_unlabelled("spanner_4platforms", f"{p}_Clip.laz"), "counts")
       for p in ("ALS", "UAS", "MLS", "TLS")},
    "megaplot": (_unlabelled("lidR", "Megaplot.laz"), "counts"),
    "topography": (_unlabelled("lidR", "Topography.laz"), "counts"),
    "pyfor": (_unlabelled("pyfor", "test.laz"), "counts"),
    "bcts-1": (_unlabelled("lasR_bcts", "bcts_1.laz"), "counts"),
}, **SEEDED)


def _score(pred, ref, stems, scorer, xyz, hag, veg):
    from forestseg.evaluation.matching import match_instances, match_positions

    row = {"trees": int(len(np.unique(pred[pred > 0])))}
    above = veg & (hag >= 2.0)
    row["in_tree"] = float(((pred > 0) & above).sum() / max(above.sum(), 1))
    if ref is None:
        return row
    pred = pred.copy()
    if scorer.endswith("single trees"):  # segments mostly off the single trees are not judged
        ids, inv = np.unique(pred, return_inverse=True)
        on = np.bincount(inv.ravel(), weights=(ref > 0).astype(float)) / np.bincount(inv.ravel())
        pred[on[inv.ravel()] < 0.5] = 0
    m = match_instances(pred, ref)
    row.update(ref=int(m["n_ref"]), precision=m["precision"], recall=m["recall"], f1=m["f1"],
               coverage=m["coverage"])
    if "pos" in scorer and stems is not None:
        from forestseg.trees import tree_table

        table = tree_table(xyz, hag, pred)
        tall_ref = stems["height"] >= 10.0
        tall = table["height"] >= 10.0
        p = match_positions(np.column_stack([table["x"], table["y"]])[tall], None,
                            np.column_stack([stems["x"], stems["y"]])[tall_ref], max_distance=3.0)
        row.update(pos_f1=p["f1"], pos_precision=p["precision"], pos_recall=p["recall"])
    return row


def picture(path: Path, xyz: np.ndarray, pred: np.ndarray, title: str, max_points: int = 150_000) -> None:
    """A top and a side view of the cloud, each tree in its own colour (no tree: grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    keep = np.sort(rng.choice(len(xyz), max_points, replace=False)) if len(xyz) > max_points else slice(None)
    p, t = xyz[keep] - xyz.min(axis=0), pred[keep]
    palette = rng.uniform(0.1, 0.9, (int(pred.max()) + 1, 3))
    colour = np.where((t > 0)[:, None], palette[t], 0.8)
    fig, axes = plt.subplots(1, 2, figsize=(16, 8))
    for ax, (a, b), label in zip(axes, ((0, 1), (0, 2)), ("top (x, y)", "side (x, z)")):
        order = np.argsort(p[:, 2]) if b == 1 else np.argsort(-p[:, 1])  # the nearest points drawn last
        ax.scatter(p[order, a], p[order, b], s=0.3, c=colour[order], linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(f"{title}: {label}, m")
    fig.savefig(path, dpi=60, bbox_inches="tight")
    plt.close(fig)


def run_case(method: str, dataset: str, pictures: Path | None = None) -> dict:
    from forestseg.trees import CHMSegmenter, GAESegmenter, segment_context, segment_trees

    load, scorer = DATASETS[dataset]
    cloud, ref, stems = load()
    ctx = segment_context(cloud)  # heights and vegetation for the in-tree share, the same for every method
    veg = ~ctx.noise & ~ctx.ground
    t0 = time.perf_counter()
    if method in FORESTSEG:
        kw = FORESTSEG[method]
        algo = CHMSegmenter() if kw is None else GAESegmenter(**kw)
        out, _, info = segment_trees(cloud, algo, return_info=True)
        pred = np.asarray(out["treeID"], dtype=np.int64)
        seconds = time.perf_counter() - t0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        extra = {k: info[k] for k in ("platform", "points_per_m2", "ground", "n_stems", "n_tops") if k in info}
    else:
        from _peers import run_peer

        cls = np.asarray(cloud["classification"]) if "classification" in cloud.attrs else None
        pred, seconds, peak, info = run_peer(method, cloud.xyz, classification=cls, hag=ctx.hag,
                                             retuned=method.endswith("retuned"))
        extra = {}
    row = {"method": method, "dataset": dataset, "scorer": scorer, "points": len(cloud), "time_s": seconds,
           "peak_mb": peak / 2**20, **extra}
    row.update(_score(pred, ref, stems, scorer, cloud.xyz, ctx.hag, veg))
    if pictures is not None:
        picture(pictures / f"{dataset}-{method}.png", cloud.xyz, pred, f"{dataset}, {method}, {row['trees']} trees")
    return row


def _fmt(r):
    def f(key, spec=".2f"):
        return format(r[key], spec) if key in r and r[key] is not None else "-"

    found = f"{r['trees']}/{r['ref']}" if "ref" in r else f"{r['trees']}"
    pos = f" (pos {f('pos_f1')})" if "pos_f1" in r else ""
    return (f"| {r['dataset']} | {r['method']} | {r['scorer']} | {found} | {f('precision')} | {f('recall')} | "
            f"{f('f1')}{pos} | {f('coverage')} | {f('in_tree')} | {r['time_s']:.1f} | {r['peak_mb']:.0f} |")


def matrix(rows) -> str:
    """One line per data set, one column per method: F1 / coverage (or the tree count), time of the row."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    cell = {(r["dataset"], r["method"]): r for r in rows}
    out = ["| data (scorer) | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    for d in datasets:
        parts = []
        for m in methods:
            r = cell.get((d, m))
            if r is None:
                parts.append("-")
            elif "f1" in r:
                pos = f", pos {r['pos_f1']:.2f}" if "pos_f1" in r else ""
                parts.append(f"{r['f1']:.2f} / {r['coverage']:.2f}{pos} ({r['trees']}/{r['ref']}, {r['time_s']:.0f} s)")
            else:
                parts.append(f"{r['trees']} trees, {100 * r['in_tree']:.0f} % ({r['time_s']:.0f} s)")
        scorer = next(r["scorer"] for r in rows if r["dataset"] == d)
        out.append(f"| {d} ({scorer}) | " + " | ".join(parts) + " |")
    return "\n".join(out)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", default=[d for d in DATASETS if d not in SEEDED],
                        choices=list(DATASETS), help="default: all but the composites with other seeds (-s1, -s2)")
    parser.add_argument("--methods", nargs="+", default=None, choices=list(FORESTSEG) + PEERS,
                        help="default: gae, gae-learned, gae-uniform, chm and every installed peer")
    parser.add_argument("--with-paper", action="store_true", help="also the paper preset (slow)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    parser.add_argument("--matrix", nargs="+", type=Path, metavar="JSON",
                        help="print the README's table (F1 / coverage per data set and method) from --json files")
    parser.add_argument("--pictures", type=Path, metavar="DIR",
                        help="also draw every row's trees, top and side view, as DIR/DATASET-METHOD.png")
    parser.add_argument("--case", nargs=2, help=argparse.SUPPRESS)  # child mode: METHOD DATASET
    args = parser.parse_args(argv)
    if args.matrix:
        print(matrix([r for path in args.matrix for r in json.loads(path.read_text())]))
        return
    if args.case:
        print(json.dumps(run_case(*args.case, pictures=args.pictures)))
        return
    if args.pictures:
        args.pictures.mkdir(parents=True, exist_ok=True)
    if args.methods is None:
        from _peers import available_peers

        args.methods = ["gae", "gae-learned", "gae-uniform", "chm"] + (["gae-paper"] if args.with_paper else []) + \
            [p for p in PEERS if p in available_peers()]
    print("| data | method | scorer | trees/ref | P | R | F1 | coverage | in tree | time s | peak MB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for dataset in args.datasets:
        for method in args.methods:
            more = ["--pictures", str(args.pictures)] if args.pictures else []
            proc = subprocess.run([sys.executable, __file__, "--case", method, dataset, *more], capture_output=True,
                                  text=True)
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["?"])[-1]
                print(f"| {dataset} | {method} | FAILED: {last[:150]} |", flush=True)
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(_fmt(rows[-1]), flush=True)
            if args.json:  # after every row: a long run stopped halfway keeps what it measured
                args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
