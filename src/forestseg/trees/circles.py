"""Least-squares circles through groups of points: stem sections."""
from __future__ import annotations

import numpy as np


def circle_fits(xy: np.ndarray, group: np.ndarray, n: int):
    """Least-squares circle (Kasa fit: x² + y² + D x + E y + F = 0) through the points of each group,
    all groups at once from per-group sums. Returns centres (n, 2), radii (n,) and the RMS distance of the
    points to their circle (n,); NaN where a group has fewer than 3 points or a degenerate fit."""
    count = np.bincount(group, minlength=n).astype(np.float64)
    safe = np.maximum(count, 1.0)
    mean = np.column_stack([np.bincount(group, weights=xy[:, a], minlength=n) / safe for a in range(2)])
    u, v = (xy - mean[group]).T  # centred per group: well conditioned
    w = u * u + v * v

    def s(values):
        return np.bincount(group, weights=values, minlength=n)

    suu, svv, suv, su, sv = s(u * u), s(v * v), s(u * v), s(u), s(v)
    a = np.stack([np.stack([suu, suv, su], -1), np.stack([suv, svv, sv], -1), np.stack([su, sv, count], -1)], 1)
    rhs = -np.stack([s(u * w), s(v * w), s(w)], -1)
    centre = np.full((n, 2), np.nan)
    radius = np.full(n, np.nan)
    ok = count >= 3
    ok[ok] = np.abs(np.linalg.det(a[ok])) > 1e-12
    if ok.any():
        d, e, f = np.linalg.solve(a[ok], rhs[ok][..., None])[..., 0].T
        cu, cv = -d / 2.0, -e / 2.0
        r2 = cu * cu + cv * cv - f
        centre[ok] = mean[ok] + np.column_stack([cu, cv])
        radius[ok] = np.sqrt(np.where(r2 > 0, r2, np.nan))
    dist = np.hypot(*(xy - centre[group]).T) - radius[group]
    rms = np.sqrt(np.bincount(group, weights=np.nan_to_num(dist * dist, nan=0.0), minlength=n) / safe)
    rms[~np.isfinite(radius)] = np.nan
    return centre, radius, rms
