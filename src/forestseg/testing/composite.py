"""Plots composed from real single-tree scans: exact tree ids on real tree geometry.

Real per-point tree references are rare; scans of single trees are not. :func:`compose_plot` places such
trees on one plot with a chosen crown overlap, adds an undulating sloped ground, understorey (grass and
shrubs) and unclassified noise (isolated points, clusters above the canopy, points below the ground), the
way a cloud arrives from a scanner. Every point of tree ``i`` gets ``treeID = i + 1``; everything else 0.
Reading the trees from disk is the caller's job (see ``benchmarks/real_trees.py`` and the tests).
"""
from __future__ import annotations

import numpy as np

from ..core.cloud import PointCloud
from ..core.errors import InvalidParameterError

__all__ = ["compose_plot", "normalise_tree", "crown_radius"]


def normalise_tree(xyz: np.ndarray) -> np.ndarray:
    """The tree with its base at the origin: lowest point at z = 0, stem (mean xy of the lowest 0.5 m)
    at x = y = 0."""
    xyz = np.asarray(xyz, dtype=np.float64)
    out = xyz - [0.0, 0.0, xyz[:, 2].min()]
    base = out[out[:, 2] < 0.5, :2].mean(axis=0)
    out[:, :2] -= base
    return out


def crown_radius(xyz: np.ndarray) -> float:
    """Horizontal reach of a normalised tree: the 95th percentile of its points' distance to the stem axis."""
    return float(np.quantile(np.hypot(xyz[:, 0], xyz[:, 1]), 0.95))


def _terrain(x: np.ndarray, y: np.ndarray, slope: float) -> np.ndarray:
    return slope * (0.8 * x + 0.6 * y) + 0.25 * np.sin(x / 6.0) * np.cos(y / 8.0)


def _place(radii: np.ndarray, overlap: float, rng: np.random.Generator, min_spacing: float) -> np.ndarray:
    """Positions such that each tree's crown overlaps its nearest placed neighbour by `overlap` (distance
    ``(1 - overlap) (r_i + r_j)``, at least `min_spacing`) and no pair overlaps more; the plot is kept
    compact."""
    pos = np.zeros((len(radii), 2))
    angles = np.linspace(0.0, 2.0 * np.pi, 36, endpoint=False)
    for t in range(1, len(radii)):
        need = np.maximum((1.0 - overlap) * (radii[t] + radii[:t]), min_spacing)  # to each placed tree
        d = need[:, None]
        cand = (pos[:t, None, :] + d[..., None] * np.stack([np.cos(angles), np.sin(angles)], -1)).reshape(-1, 2)
        dist = np.linalg.norm(cand[:, None, :] - pos[None, :t, :], axis=2)
        ok = np.all(dist >= need[None, :] - 1e-6, axis=1)
        cand = cand[ok]
        centre = pos[:t].mean(axis=0)
        score = np.linalg.norm(cand - centre, axis=1) + rng.uniform(0.0, 0.5, len(cand))
        pos[t] = cand[np.argmin(score)]
    return pos


def compose_plot(trees, overlap: float = 0.2, seed: int = 0, slope: float = 0.05, ground_density: float = 400.0,
                 understorey: bool = True, noise: bool = True, classified: bool = False, margin: float = 3.0,
                 min_spacing: float = 2.0, source: str = "composed"):
    """Place real single trees on one plot.

    Parameters
    ----------
    trees : sequence of (n_i, 3) arrays
        One tree each, in metres (any origin; see :func:`normalise_tree`).
    overlap : float, default=0.2
        Crown overlap of each tree with its nearest neighbour, as a share of the sum of their crown radii
        (:func:`crown_radius`): 0 = crowns just touch, 0.3 = they reach 30 % into each other.
    seed : int, default=0
        Rotations about z, placement ties, ground, understorey and noise.
    slope : float, default=0.05
        Terrain gradient (m/m) under a gentle undulation of +-0.25 m.
    ground_density : float, default=400
        Ground points per m².
    understorey, noise : bool, default=True
        Grass and shrubs (id 0); isolated points, bird-like clusters above the canopy and points under the
        ground (id 0, never classified as noise).
    classified : bool, default=False
        True: ground points are class 2, the rest 1. False: every point is class 1, as a raw scan.
    margin : float, default=3.0
        Ground beyond the outermost crowns (m).
    min_spacing : float, default=2.0
        Smallest distance between two stems (m), whatever the crowns.

    Returns
    -------
    cloud : PointCloud
        ``classification`` and the reference ``treeID`` (int32).
    stems : dict
        ``x``, ``y``, ``z`` of every tree's base and its ``height`` (m), index i = treeID i + 1.
    """
    if not 0.0 <= overlap < 1.0:
        raise InvalidParameterError(f"compose_plot: overlap must be in [0, 1), got {overlap!r}")
    rng = np.random.default_rng(seed)
    shapes = []
    for xyz in trees:
        xyz = normalise_tree(xyz)
        a = rng.uniform(0.0, 2.0 * np.pi)
        c, s = np.cos(a), np.sin(a)
        shapes.append(np.column_stack([c * xyz[:, 0] - s * xyz[:, 1], s * xyz[:, 0] + c * xyz[:, 1], xyz[:, 2]]))
    radii = np.array([crown_radius(t) for t in shapes])
    pos = _place(radii, overlap, rng, min_spacing)
    base_z = _terrain(pos[:, 0], pos[:, 1], slope)
    parts = [t + [p[0], p[1], z] for t, p, z in zip(shapes, pos, base_z)]
    ids = [np.full(len(t), i + 1, dtype=np.int32) for i, t in enumerate(shapes)]
    trees_xyz = np.concatenate(parts)
    lo = trees_xyz[:, :2].min(axis=0) - margin
    hi = trees_xyz[:, :2].max(axis=0) + margin
    area = float(np.prod(hi - lo))

    n_ground = int(ground_density * area)
    gxy = rng.uniform(lo, hi, (n_ground, 2))
    ground = np.column_stack([gxy, _terrain(gxy[:, 0], gxy[:, 1], slope) + rng.normal(0.0, 0.02, n_ground)])
    others = [ground]
    is_ground = [np.ones(n_ground, dtype=bool)]
    if understorey:
        n_grass = int(0.25 * ground_density * area)
        sxy = rng.uniform(lo, hi, (n_grass, 2))
        grass = np.column_stack([sxy, _terrain(sxy[:, 0], sxy[:, 1], slope) + rng.uniform(0.05, 0.35, n_grass)])
        n_shrubs = max(1, int(area / 25.0))
        centres = rng.uniform(lo, hi, (n_shrubs, 2))
        size = rng.uniform(0.3, 0.8, n_shrubs)
        per = int(np.clip(ground_density * 0.5, 50, 600))
        d = rng.normal(size=(n_shrubs, per, 3))
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        d *= rng.uniform(0.7, 1.0, (n_shrubs, per, 1))
        shrub = d * np.stack([size, size, 1.2 * size], axis=1)[:, None, :]
        shrub[..., :2] += centres[:, None, :]
        shrub[..., 2] = np.abs(shrub[..., 2]) + _terrain(centres[:, 0], centres[:, 1], slope)[:, None]
        shrub = shrub.reshape(-1, 3)
        others += [grass, shrub]
        is_ground += [np.zeros(len(grass), dtype=bool), np.zeros(len(shrub), dtype=bool)]
    if noise:
        top = trees_xyz[:, 2].max()
        n_iso = max(20, int(2e-4 * (len(trees_xyz) + n_ground)))
        iso = np.column_stack([rng.uniform(lo, hi, (n_iso, 2)), rng.uniform(base_z.min() - 1.0, top + 8.0, n_iso)])
        birds = []
        for _ in range(8):  # small clusters well above the canopy
            c = np.concatenate([rng.uniform(lo, hi), [top + rng.uniform(2.0, 15.0)]])
            birds.append(c + rng.normal(0.0, 0.15, (int(rng.integers(3, 9)), 3)))
        bxy = rng.uniform(lo, hi, (n_iso // 2, 2))
        below = np.column_stack([bxy, _terrain(bxy[:, 0], bxy[:, 1], slope) - rng.uniform(0.5, 3.0, len(bxy))])
        extra = np.concatenate([iso, *birds, below])
        others.append(extra)
        is_ground.append(np.zeros(len(extra), dtype=bool))
    xyz = np.concatenate([trees_xyz, *others])
    tree_id = np.concatenate(ids + [np.zeros(len(o), dtype=np.int32) for o in others])
    ground_mask = np.concatenate([np.zeros(len(trees_xyz), dtype=bool), *is_ground])
    classification = np.where(ground_mask & classified, 2, 1).astype(np.uint8)
    heights = np.array([t[:, 2].max() for t in shapes])
    stems = {"x": pos[:, 0], "y": pos[:, 1], "z": base_z, "height": heights}
    return PointCloud(xyz, {"classification": classification, "treeID": tree_id}, source=source), stems


def airborne_sample(cloud: PointCloud, pulse_density: float = 10.0, footprint: float = 0.15, seed: int = 0,
                    max_returns: int = 3, return_gap: float = 1.0) -> PointCloud:
    """An airborne (ALS-like) view of a dense cloud: pulses at random xy (`pulse_density` per m²), each
    returning the highest point within `footprint` (m) of its axis, then up to `max_returns` - 1 further
    points at least `return_gap` m below the previous return (what a discrete-return scanner records of a
    crown: the top surface densely, the inside and the ground less). Keeps every attribute of the points
    it returns; pulses that hit nothing return nothing."""
    rng = np.random.default_rng(seed)
    xyz = cloud.xyz
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    n = int(pulse_density * float(np.prod(hi - lo)))
    pulses = rng.uniform(lo, hi, (n, 2))
    from scipy.spatial import cKDTree

    hits = cKDTree(xyz[:, :2]).query_ball_point(pulses, footprint)
    lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=n)
    idx = np.fromiter((i for h in hits for i in h), dtype=np.int64, count=int(lengths.sum()))
    pulse = np.repeat(np.arange(n), lengths)
    order = np.lexsort((-xyz[idx, 2], pulse))  # per pulse, highest first
    idx, pulse = idx[order], pulse[order]
    keep = np.zeros(len(idx), dtype=bool)
    start = np.searchsorted(pulse, np.arange(n))
    keep[start[lengths > 0]] = True  # first returns
    last_z = np.full(n, np.inf)
    last_z[lengths > 0] = xyz[idx[start[lengths > 0]], 2]
    for _ in range(max_returns - 1):  # few passes, each over all candidate points at once
        c_idx = np.flatnonzero(~keep & (xyz[idx, 2] <= last_z[pulse] - return_gap))
        if not len(c_idx):
            break
        c_pulse = pulse[c_idx]
        chosen = c_idx[np.concatenate([[True], c_pulse[1:] != c_pulse[:-1]])]  # highest below the gap
        keep[chosen] = True
        last_z[pulse[chosen]] = xyz[idx[chosen], 2]
    return cloud.subset(np.unique(idx[keep]))
