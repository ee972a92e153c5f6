"""The spanner patch's stems as its backpack scan shows them, and how many of them each platform's trees find.

    PYTHONPATH=src python benchmarks/spanner_stems.py [--plot stems.png]

spanner_4platforms/ holds one ponderosa pine patch scanned from the air (ALS, drone) and the ground (MLS, TLS);
ALS, drone and MLS share one map frame. The reference is the stems the MLS clip shows as rings: hollow circles
of points (a circle Hough transform, then a fit whose inside is empty and whose arc covers at least half the
circle) in at least two of the slices 1.0-1.3, 1.3-1.6 and 1.6-1.9 m above ground. It is found independently
of forestseg's stem finder and checked by eye (--plot). It is incomplete: the backpack's passes leave parts of
the patch, and the stems inside dense saplings, without a ring, so it measures recall only: the share of these
stems that a tree of each platform's `forestseg trees` (default) stands within 3 m of (Hungarian matching),
and for the MLS the share that the stem finder finds within 0.6 m.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
sys.path.insert(0, str(HERE))

import _realdata as R  # noqa: E402

RADII = np.arange(0.06, 0.52, 0.02)  # m: saplings to the patch's biggest pines
SLICES = (1.0, 1.3, 1.6)  # m above ground, 0.3 m thick
N_ANGLES = 32


def _fit(p):
    q = p - p.mean(axis=0)
    (a, b, c), *_ = np.linalg.lstsq(np.column_stack([2 * q, np.ones(len(q))]), (q ** 2).sum(axis=1), rcond=None)
    return np.array([a, b]) + p.mean(axis=0), np.sqrt(max(c + a * a + b * b, 1e-12))


def rings(p: np.ndarray) -> np.ndarray:
    """Hollow circles among the points p (n, 2) of one slice: rows (x, y, radius)."""
    origin = p.min(axis=0)
    q = p - origin
    angle = np.arange(N_ANGLES) * 2 * np.pi / N_ANGLES
    candidates = []
    for r in RADII:  # every point votes for the centres at distance r; a centre needs votes from 9 of 16 sectors
        cell = np.floor((q[:, None, :] + r * np.column_stack([np.cos(angle), np.sin(angle)])[None]) / 0.04)
        key = (cell[..., 0].astype(np.int64) * 100000 + cell[..., 1].astype(np.int64)) * 16 + np.arange(N_ANGLES) // 2
        centre, votes = np.unique(np.unique(key) // 16, return_counts=True)
        candidates += [((k // 100000 + 0.5) * 0.04, (k % 100000 + 0.5) * 0.04, r) for k in centre[votes >= 9]]
    tree = cKDTree(q)
    found = []
    for cx, cy, r in candidates:
        near = np.asarray(tree.query_ball_point((cx, cy), r + 0.15))
        tol = max(0.03, 0.2 * r)
        on = near[np.abs(np.hypot(*(q[near] - (cx, cy)).T) - r) <= tol] if len(near) >= 8 else []
        if len(on) < 8:
            continue
        centre, radius = _fit(q[on])
        d = np.hypot(*(q[near] - centre).T)
        ring = np.abs(d - radius) <= tol
        sector = np.floor((np.arctan2(*(q[near][ring] - centre).T[::-1]) + np.pi) / (np.pi / 8)).astype(int) % 16
        cover = len(np.unique(sector)) / 16
        if 0.05 <= radius <= 0.55 and cover >= 0.5 and (d < radius - tol).sum() <= 0.1 * ring.sum() \
                and (d > radius + tol).sum() <= 0.6 * ring.sum():
            found.append((*(centre + origin), radius, cover, ring.sum()))
    found.sort(key=lambda f: (-f[3], -f[4]))
    kept = []
    for f in found:  # the best circle of each place
        if all(np.hypot(f[0] - k[0], f[1] - k[1]) > 0.5 for k in kept):
            kept.append(f)
    return np.array(kept)[:, :3].reshape(-1, 3)


def stem_rings(xyz: np.ndarray, hag: np.ndarray) -> np.ndarray:
    """Stems: rings found in at least two of the SLICES within 0.3 m of each other. Rows (x, y, radius)."""
    found = []
    for lo in SLICES:
        p = xyz[(hag >= lo) & (hag < lo + 0.3), :2]
        _, first = np.unique(np.floor(p / 0.01).astype(np.int64), axis=0, return_index=True)  # 1 cm thinning
        found += [(lo, *r) for r in rings(p[first])]
    found = np.array(found)
    pairs = cKDTree(found[:, 1:3]).query_pairs(0.3, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(found), len(found)))
    _, group = connected_components(graph, directed=False)
    return np.array([found[group == g, 1:].mean(axis=0) for g in np.unique(group)
                     if len(np.unique(found[group == g, 0])) >= 2])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plot", help="write a picture of the MLS stem band, the rings and each platform's trees")
    args = ap.parse_args(argv)
    from forestseg import read
    from forestseg.evaluation.matching import match_positions
    from forestseg.trees import GAESegmenter, find_stems, segment_context, segment_trees

    clouds = {p: read(str(R.SHARED / "spanner_4platforms" / f"{p}_Clip.laz")) for p in ("ALS", "UAS", "MLS")}
    mls = segment_context(clouds["MLS"])
    ref = stem_rings(mls.xyz[~mls.noise], mls.hag[~mls.noise])
    print(f"MLS stem rings: {len(ref)} (radius {ref[:, 2].min():.2f}-{ref[:, 2].max():.2f} m)")
    _, stems = find_stems(mls.xyz, np.where(mls.vegetation(-np.inf), mls.hag, -1.0))
    near = cKDTree(stems).query(ref[:, :2])[0] if len(stems) else np.full(len(ref), np.inf)
    print(f"MLS stem finder: {len(stems)} stems, {int((near < 0.6).sum())} of the {len(ref)} rings within 0.6 m")
    print("| platform | trees | trees >= 10 m | rings with a tree within 3 m |\n|---|---|---|---|")
    tables = {}
    for name, cloud in clouds.items():
        _, table = segment_trees(cloud, GAESegmenter())
        tables[name] = table
        tall = table["height"] >= 10.0
        m = match_positions(np.column_stack([table["x"], table["y"]])[tall], None, ref[:, :2], max_distance=3.0)
        print(f"| {name} | {len(table['x'])} | {int(tall.sum())} | {m['recall']:.2f} ({round(m['recall'] * len(ref))}"
              f"/{len(ref)}) |")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(27, 9))
        band = (mls.hag >= 1.0) & (mls.hag < 1.9) & ~mls.noise
        for ax, (name, table) in zip(axes, tables.items()):
            ax.scatter(mls.xyz[band, 0], mls.xyz[band, 1], s=0.2, c="k")
            ax.scatter(ref[:, 0], ref[:, 1], s=300, facecolors="none", edgecolors="r")
            ax.scatter(table["x"], table["y"], marker="x", s=120, c="b")
            ax.set_title(f"{name} trees (x) over the MLS stem band and its stem rings (o)")
            ax.set_aspect("equal")
        fig.savefig(args.plot, dpi=50, bbox_inches="tight")


if __name__ == "__main__":
    main()
