"""Smoke check of the peer segmenters: does each run, how many segments, time, peak memory.

    PYTHONPATH=src python benchmarks/peers/smoke.py [--peers NAME ...] [--max-points 300000]

Two clouds, both small: three real single trees from ../shared/data/singletrees/ shifted so that
neighbouring crowns overlap by about 30 % of their width, standing on flat ground of random points at the
lowest stem height (ground classified 2; hag known), and TreeLS/pine_plot.laz (TLS, no classes, no hag).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE.parents[1] / "tests"))

from _peers import PEERS, PeerError, available_peers, run_peer  # noqa: E402

TREES = ("TreeLS/pine.laz", "ITSMe/tree_1_pc.txt", "ITSMe/tree_2_pc.txt")


def _data_root() -> Path:
    from _data import shared_data  # tests/_data.py knows where shared/data is

    return Path(shared_data("singletrees")).parent


def _read(path: Path) -> np.ndarray:
    if path.suffix in (".las", ".laz"):
        import laspy

        las = laspy.read(path)
        return np.column_stack([las.x, las.y, las.z]).astype(np.float64)
    return np.loadtxt(path, usecols=(0, 1, 2))


def composed_plot(root: Path, overlap: float = 0.3, seed: int = 0):
    """Three trees in a row, crowns overlapping by `overlap` of their mean width; ground at z = 0."""
    rng = np.random.default_rng(seed)
    trees, widths = [], []
    for name in TREES:
        xyz = _read(root / "singletrees" / name)
        base = xyz[xyz[:, 2] < xyz[:, 2].min() + 0.5]
        xyz = xyz - np.r_[np.median(base[:, :2], axis=0), xyz[:, 2].min()]  # stem base at the origin
        trees.append(xyz)
        widths.append(float(np.mean(np.percentile(xyz[:, :2], 98, axis=0) - np.percentile(xyz[:, :2], 2, axis=0))))
    x, parts, ids = 0.0, [], []
    for k, (xyz, width) in enumerate(zip(trees, widths)):
        if k:
            x += (1.0 - overlap) * 0.5 * (widths[k - 1] + width)
        parts.append(xyz + [x, 0.0, 0.0])
        ids.append(np.full(len(xyz), k + 1))
    pts = np.concatenate(parts)
    lo, hi = pts[:, :2].min(0) - 2.0, pts[:, :2].max(0) + 2.0
    n_ground = int(np.prod(hi - lo) * 400)  # 400 ground points per m²
    ground = np.column_stack([rng.uniform(lo[0], hi[0], n_ground), rng.uniform(lo[1], hi[1], n_ground),
                              rng.normal(0.0, 0.01, n_ground)])
    xyz = np.concatenate([pts, ground])
    truth = np.concatenate(ids + [np.zeros(n_ground, dtype=np.int64)])
    cls = np.where(truth > 0, 1, 2).astype(np.uint8)
    hag = xyz[:, 2] - 0.0
    return xyz, cls, hag, truth


def pine_plot(root: Path):
    import laspy

    las = laspy.read(root / "TreeLS" / "pine_plot.laz")
    return np.column_stack([las.x, las.y, las.z]).astype(np.float64)


def _subsample(n: int, limit: int, seed: int = 0) -> np.ndarray:
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, limit, replace=False))


def matched(truth: np.ndarray, labels: np.ndarray) -> int:
    """Reference trees with a segment of IoU >= 0.5 (a quick sanity number, not the benchmark's scorer)."""
    t, p = truth > 0, labels > 0
    pairs, inter = np.unique(np.column_stack([truth[t & p], labels[t & p]]), axis=0, return_counts=True)
    n_t = np.bincount(truth[t], minlength=truth.max() + 1)
    n_p = np.bincount(labels[p], minlength=labels.max() + 1)
    iou = inter / (n_t[pairs[:, 0]] + n_p[pairs[:, 1]] - inter)
    return int(len(np.unique(pairs[iou >= 0.5, 0])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peers", nargs="*", default=None, help=f"default: every installed one of {', '.join(PEERS)}")
    parser.add_argument("--max-points", type=int, default=300_000)
    parser.add_argument("--timeout", type=int, default=900)
    args = parser.parse_args()
    names = args.peers or available_peers()
    root = _data_root()
    xyz, cls, hag, truth = composed_plot(root)
    keep = _subsample(len(xyz), args.max_points)
    clouds = {"composed-3-trees": (xyz[keep], cls[keep], hag[keep], truth[keep])}
    pine = pine_plot(root)
    keep = _subsample(len(pine), args.max_points)
    clouds["TreeLS-pine_plot"] = (pine[keep], None, None, None)
    print(f"{'cloud':18} {'peer':24} {'ok':3} {'points':>8} {'segments':>8} {'tree pts':>8} {'time s':>7} {'peak MB':>8} {'IoU>=.5':>7}")
    for cloud, (x, c, h, t) in clouds.items():
        for name in names:
            try:
                labels, seconds, rss, info = run_peer(name, x, classification=c, hag=h, timeout=args.timeout)
            except PeerError as exc:
                first = str(exc).splitlines()[0]
                print(f"{cloud:18} {name:24} no  {len(x):8d} {'-':>8} {'-':>8} {'-':>7} {'-':>8}  {first}")
                print("   " + "\n   ".join(str(exc).splitlines()[-6:]))
                continue
            print(f"{cloud:18} {name:24} yes {len(x):8d} {info['n_trees']:8d} {np.mean(labels > 0):8.2f} "
                  f"{seconds:7.1f} {rss / 2**20:8.0f} {'-' if t is None else f'{matched(t, labels)}/{t.max()}':>7}")
            sys.stdout.flush()


if __name__ == "__main__":
    main()
