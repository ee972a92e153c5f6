"""Features in dense clouds: the walk over cells of the radius against whole cells' sums on cells of r / 2, 3, 4.

    PYTHONPATH=src python benchmarks/features_dense.py                       # LPine1_demo (TLS), r = 0.5
    PYTHONPATH=src python benchmarks/features_dense.py --points 600000 300000 150000 75000

Each row: a seeded subsample of the file (or all of it), its mean neighbour count, the seconds of
compute_features (all fourteen features, numba warm) for each split (1: the walk, feature_kernel) and the split
that forestseg.features.geometric.DENSE_SPLITS picks; last, the largest difference of any feature from the
walk's, as a share of the feature's median value.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

SPLITS = (1, 2, 3, 4)


def features_with_split(xyz, radius, split):
    from forestseg.features import geometric

    chosen = geometric.DENSE_SPLITS
    geometric.DENSE_SPLITS = ((0.0, split),) if split > 1 else ()
    try:
        t0 = time.perf_counter()
        values = geometric.compute_features(xyz, radius, geometric.FEATURE_NAMES)
        return values, time.perf_counter() - t0
    finally:
        geometric.DENSE_SPLITS = chosen


def largest_difference(values, walked) -> float:
    """The largest |a - b| over the features, each as a share of its median |b| (inf where their NaNs differ):
    not of each value, which near 0 is rounding noise (a flat 4-point neighbourhood's l3 of 1e-18)."""
    worst = 0.0
    for name, a in values.items():
        b = walked[name]
        if not np.array_equal(np.isnan(a), np.isnan(b)):
            return float("inf")
        ok = ~np.isnan(b)
        if ok.any():
            scale = max(float(np.median(np.abs(b[ok]))), 1e-300)
            worst = max(worst, float(np.abs(a[ok] - b[ok]).max()) / scale)
    return worst


def main(argv=None):
    from _realdata import SHARED
    from forestseg import read
    from forestseg.features import geometric

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--file", default=str(SHARED / "treeiso" / "LPine1_demo.laz"))
    parser.add_argument("--radius", type=float, default=0.5)
    parser.add_argument("--points", type=int, nargs="*", default=[], help="subsample sizes (default: all points)")
    args = parser.parse_args(argv)
    xyz = read(args.file).xyz
    sizes = args.points or [len(xyz)]
    geometric.compute_features(xyz[:5000], args.radius)  # compile both kernels before timing
    features_with_split(xyz[:5000], args.radius, 2)
    print("| points | mean neighbours | " + " | ".join(f"split {k} s" for k in SPLITS) +
          " | picked | largest difference from the walk |")
    print("|---" * (len(SPLITS) + 4) + "|")
    for n in sizes:
        sample = xyz if n >= len(xyz) else xyz[np.random.default_rng(0).choice(len(xyz), n, replace=False)]
        mean = geometric.mean_neighbors(sample, args.radius)
        runs = {k: features_with_split(sample, args.radius, k) for k in SPLITS}
        picked = max((k for least, k in geometric.DENSE_SPLITS if mean >= least), default=1)
        worst = max(largest_difference(runs[k][0], runs[1][0]) for k in SPLITS[1:])
        print(f"| {len(sample)} | {mean:.0f} | " + " | ".join(f"{runs[k][1]:.2f}" for k in SPLITS) +
              f" | {picked} | {worst:.1e} |", flush=True)


if __name__ == "__main__":
    main()
