"""Per-tree measurements: stem position, DBH, height, crown base height, crown area and diameter."""
from __future__ import annotations

import numpy as np

from ..grid.raster import hull_areas
from ..grid.cells import argmax_per_group
from .circles import circle_fits
from .stems import find_stems

#: Columns of the per-tree table returned by :func:`segment_trees` (and :func:`tree_table`).
TABLE_FIELDS = ("treeID", "x", "y", "apex_x", "apex_y", "apex_z", "height", "dbh", "crown_base_height",
                "crown_area", "crown_diameter", "n_points")
#: Largest RMS distance (m) of a DBH section's points to their circle: a stem seen from the ground lies within
#: a few cm of it, a whorl of branch stubs around a hidden stem does not.
MAX_RING_RMS = 0.04
DBH_MAX_RELATIVE_RMS = 0.2  # ... and within this share of its radius: small stems are measured as closely
DBH_MIN_POINTS = 5  # a circle through fewer points is any three points' circle
DBH_MAX_RADIUS = 1.5  # m: no stem is wider than 3 m at breast height
DBH_MAX_INNER = 0.1  # share of the section's points in the circle's inner half: branches or foliage, no ring
#: On airborne data a tree's points below this height (m) come only from the low band under its crown cells
#: (stem foot, shrubs, low branches: CHMSegmenter's low_points_from), so a lowest point there measures no crown
#: base; a crown whose lowest point is higher hangs above a gap the scan saw.
AIRBORNE_CROWN_BASE_FROM = 2.0


def empty_tree_table(fields=TABLE_FIELDS) -> dict:
    """A tree table of no tree: the `fields`, integer ids and counts, float measures."""
    return {n: np.zeros(0, np.int32 if n in ("treeID", "n_points") else np.float64) for n in fields}


def _main_stem_points(pts: np.ndarray, h: np.ndarray, group: np.ndarray, n: int) -> np.ndarray:
    """Mask of the points of each tree's biggest stem (:func:`find_stems` on the trees' points)."""
    stem, _ = find_stems(pts, h)
    on = np.flatnonzero(stem > 0)
    if not len(on):
        return np.zeros(len(pts), dtype=bool)
    pair, size = np.unique(np.column_stack([group[on], stem[on]]), axis=0, return_counts=True)
    best = argmax_per_group(pair[:, 0], size, n)  # per tree, its biggest stem
    biggest = np.where(best >= 0, pair[np.maximum(best, 0), 1], 0)
    return (stem > 0) & (stem == biggest[group])


def tree_table(xyz: np.ndarray, hag: np.ndarray, tree_id: np.ndarray, stem_band=(0.3, 2.0),
               min_stem_points: int = 3, max_stem_spread: float = 1.5, dbh_band=(1.2, 1.4),
               crown_offset: float = 1.0, airborne: bool = False) -> dict[str, np.ndarray]:
    """Per-tree attributes, as a dict of columns (:data:`TABLE_FIELDS`), one row per tree id > 0, lengths
    in metres rounded to the centimetre.

    ``dbh`` is the diameter of the circle fitted to the tree's points between `dbh_band` metres above
    ground (breast height, 1.3 m) — those of its biggest stem when :func:`find_stems` sees one in it —
    where at least 5 points are there and they lie on a ring (RMS distance to the circle within 20 % of its
    radius and :data:`MAX_RING_RMS`, at most a tenth of them in its inner half, diameter under 3 m); NaN
    where the stem is not seen (airborne data). ``x, y`` is the stem position: that circle's centre, else
    the mean xy of its biggest stem's points, else of the tree's points between ``stem_band`` metres above
    ground when it has at least `min_stem_points` there, spanning at least half the band's height within
    `max_stem_spread` (m, RMS) of their mean, else the centroid of its points (the crown seen from above).
    ``apex_*`` is the highest point (``apex_z`` absolute), ``height`` its height above ground,
    ``crown_base_height`` the height of the tree's lowest point more than `crown_offset` (m) plus the stem
    radius from the stem axis, ``crown_area`` the area of the convex hull of the tree's xy (m²),
    ``crown_diameter`` the diameter of the disc of that area.
    """
    tree_id = np.asarray(tree_id)
    mask = tree_id > 0
    ids, group = np.unique(tree_id[mask], return_inverse=True)
    group = group.ravel()
    n = len(ids)
    pts, h = xyz[mask], hag[mask]
    apex = argmax_per_group(group, h, n) if n else np.zeros(0, dtype=np.int64)
    stem = (h >= stem_band[0]) & (h <= stem_band[1])
    n_stem = np.bincount(group[stem], minlength=n)
    sx = np.bincount(group[stem], weights=pts[stem, 0], minlength=n)
    sy = np.bincount(group[stem], weights=pts[stem, 1], minlength=n)
    # a stem is narrow and stands through the band: the low points of an airborne crown (its underside,
    # shrubs under it) spread over its footprint or hang at the band's top, and their mean is no position
    stem_mean = np.column_stack([sx, sy]) / np.maximum(n_stem, 1)[:, None]
    off2 = ((pts[stem, :2] - stem_mean[group[stem]]) ** 2).sum(axis=1)
    spread2 = np.bincount(group[stem], weights=off2, minlength=n) / np.maximum(n_stem, 1)
    low, high = np.full(n, np.inf), np.full(n, -np.inf)
    np.minimum.at(low, group[stem], h[stem])
    np.maximum.at(high, group[stem], h[stem])
    has_stem = (n_stem >= min_stem_points) & (spread2 <= max_stem_spread ** 2) & \
        (high - low >= 0.5 * (stem_band[1] - stem_band[0]))
    # no stem seen (airborne): the crown's centroid, nearer the stem than the apex of a broad or leaning
    # crown (ALS views of the composed real trees, reference crowns: stems within 3 m F1 0.78 against 0.65)
    count = np.maximum(np.bincount(group, minlength=n), 1)
    cx, cy = (np.bincount(group, weights=pts[:, a], minlength=n) / count for a in (0, 1))
    x = np.where(has_stem, stem_mean[:, 0], cx)
    y = np.where(has_stem, stem_mean[:, 1], cy)
    # a tree holding a stem the stem finder sees stands at it, and its DBH is that stem's: saplings, shrubs and
    # branches of the same tree spread its low points (a backpack plot's tree held a ring 5 m from their mean)
    # an airborne scan sees no stems to find (and the stem finder would cost more than the crowns)
    main = np.zeros(len(pts), dtype=bool) if airborne else _main_stem_points(pts, h, group, n)
    n_main = np.bincount(group[main], minlength=n)
    has_main = n_main > 0
    mx, my = (np.bincount(group[main], weights=pts[main, a], minlength=n) / np.maximum(n_main, 1) for a in (0, 1))
    x = np.where(has_main, mx, x)
    y = np.where(has_main, my, y)
    breast = (h >= dbh_band[0]) & (h <= dbh_band[1]) & (main | ~has_main[group])
    centre, radius, rms = circle_fits(pts[breast, :2], group[breast], n)
    n_breast = np.bincount(group[breast], minlength=n)
    # a stem's section is a ring: points in the middle of the circle are branches or foliage around the stem
    gb = group[breast]
    inner = np.hypot(*(pts[breast, :2] - centre[gb]).T) < 0.5 * radius[gb]
    inner_share = np.bincount(gb, weights=inner.astype(float), minlength=n) / np.maximum(n_breast, 1)
    fitted = ((n_breast >= DBH_MIN_POINTS) & (radius < DBH_MAX_RADIUS)
              & (rms <= np.minimum(DBH_MAX_RELATIVE_RMS * radius, MAX_RING_RMS)) & (inner_share <= DBH_MAX_INNER))
    dbh = np.where(fitted, 2.0 * radius, np.nan)
    x = np.where(fitted, centre[:, 0], x)
    y = np.where(fitted, centre[:, 1], y)
    off = np.hypot(pts[:, 0] - x[group], pts[:, 1] - y[group]) if n else np.zeros(0)
    in_crown = off > crown_offset + np.nan_to_num(dbh / 2.0)[group] if n else np.zeros(0, dtype=bool)
    crown_base = np.full(n, np.inf)
    np.minimum.at(crown_base, group[in_crown], h[in_crown])
    crown_base[~np.isfinite(crown_base)] = np.nan
    area = hull_areas(pts[:, :2], group, n)  # the area of the crown polygon of trees.gpkg
    if airborne:
        dbh = np.full(n, np.nan)
        lowest = np.full(n, np.inf)
        np.minimum.at(lowest, group, h)
        crown_base = np.where(lowest >= AIRBORNE_CROWN_BASE_FROM, lowest, np.nan)
    cm = lambda v: np.round(v, 2)  # noqa: E731 -- centimetres: the precision of a field measurement
    return {
        "treeID": ids.astype(np.int32), "x": cm(x), "y": cm(y),
        "apex_x": cm(pts[apex, 0]) if n else np.zeros(0), "apex_y": cm(pts[apex, 1]) if n else np.zeros(0),
        "apex_z": cm(pts[apex, 2]) if n else np.zeros(0), "height": cm(h[apex]) if n else np.zeros(0),
        "dbh": cm(dbh), "crown_base_height": cm(crown_base),
        "crown_area": cm(area), "crown_diameter": cm(2.0 * np.sqrt(area / np.pi)),
        "n_points": np.bincount(group, minlength=n).astype(np.int64),
    }
