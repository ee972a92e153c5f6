"""Synthetic forest plots with exact per-point tree ids, for tests and segmentation benchmarks.

A plot is built from surfaces a scanner would see: a sloping, gently undulating terrain, tapering stems,
crown shells (ellipsoid, cone or paraboloid envelopes with random lobes), branches, shrubs, grass and
noise. Candidate points are drawn with a uniform density per m² of surface, then thinned with a
platform-dependent keep probability (ground-based scanners lose points with height, airborne ones with
depth below the canopy top) and scaled to the requested plot density.

Every random draw comes from child streams of ``np.random.SeedSequence(seed)`` (one per component), so the
same seed always gives identical arrays, and the terrain alone can be rebuilt with :func:`make_terrain`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..core.cloud import PointCloud
from ..core.errors import InvalidParameterError
from ..io import write_table_csv

__all__ = ["make_plot", "make_terrain", "write_stems_csv", "Terrain", "STEM_FIELDS", "COMPONENTS"]

#: Column order of the stems table (and of the CSV written by :func:`write_stems_csv`).
STEM_FIELDS = ("treeID", "x", "y", "z_ground", "height", "dbh", "crown_radius", "crown_base")

#: Codes of the optional ``component`` field (``make_plot(..., components=True)``).
COMPONENTS = {"ground": 1, "grass": 2, "shrub": 3, "stem": 4, "branch": 5, "crown": 6, "noise": 7}

DEFAULT_ORIGIN = (500000.0, 4000000.0, 100.0)

# Ground-based platforms: keep probability exp(-h / decay), decay in metres above ground.
_GROUND_BASED = {"mls": 12.0, "tls": 15.0}
# Aerial platforms: keep probability decays with depth below the local canopy top (metres).
_AERIAL = {"als": 3.0, "uls": 5.0}
_AERIAL_FLOOR = 0.02  # some pulses always reach stems and ground
_AERIAL_CELL = 1.0  # canopy-top raster cell (m)

# Relative sampling weight per m² of surface: close-range scanners see stems and branches densely.
_WEIGHTS_GROUND_BASED = {"ground": 1.0, "grass": 0.6, "shrub": 1.0, "stem": 6.0, "branch": 3.0, "crown": 1.0}
_WEIGHTS_AERIAL = {"ground": 1.0, "grass": 0.6, "shrub": 1.0, "stem": 1.0, "branch": 1.0, "crown": 1.0}
# Candidates drawn per expected kept point, so that the thinning rarely falls short.
_OVERSAMPLE = 1.15

_BRANCH_WIDTH = 0.3  # effective visible width of a branch (m), for its point count
_SHAPES = {"broadleaf": "ellipsoid", "conifer": "cone"}
_INTENSITY = {"ground": 24000, "grass": 17000, "shrub": 15000, "stem": 30000, "branch": 26000, "crown": 13000}
_MAX_POINTS = 50_000_000

# Child stream indices: one stream per component keeps them independent of each other's draw counts.
_S_TERRAIN, _S_LAYOUT, _S_TREES, _S_UNDER, _S_THIN, _S_NOISE, _S_INTENSITY, _S_ORDER = range(8)


def _streams(seed) -> list[np.random.Generator]:
    try:
        seq = np.random.SeedSequence(seed)
    except (TypeError, ValueError) as exc:
        raise InvalidParameterError(f"seed must be a non-negative integer, got {seed!r}") from exc
    return [np.random.default_rng(s) for s in seq.spawn(8)]


# --------------------------------------------------------------------------------------------- terrain


@dataclass(frozen=True, eq=False)
class Terrain:
    """Planar slope plus a few smooth sinusoids; call it with absolute x, y to get the ground z.

    Attributes
    ----------
    origin : tuple of float
        ``(x0, y0, z0)``: the plot's south-west corner and the mean ground elevation.
    size : float
        Side of the square plot (m); the slope pivots about the plot centre.
    gradient : tuple of float
        ``(dz/dx, dz/dy)`` of the planar part.
    waves : (k, 4) ndarray
        Rows ``(kx, ky, amplitude, phase)`` of the undulation ``sum(a * sin(kx*x + ky*y + phase))``.
    """

    origin: tuple[float, float, float]
    size: float
    gradient: tuple[float, float]
    waves: np.ndarray = field(repr=False)

    def local(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground z (absolute) at plot-local coordinates (metres from the south-west corner)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        half = 0.5 * self.size
        z = self.origin[2] + self.gradient[0] * (x - half) + self.gradient[1] * (y - half)
        for kx, ky, amp, phase in self.waves:
            z = z + amp * np.sin(kx * x + ky * y + phase)
        return z

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground z at absolute coordinates."""
        return self.local(np.asarray(x, dtype=np.float64) - self.origin[0],
                          np.asarray(y, dtype=np.float64) - self.origin[1])


def make_terrain(seed=0, size: float = 30.0, slope_deg: float = 8.0, *,
                 origin: tuple[float, float, float] = DEFAULT_ORIGIN) -> Terrain:
    """The terrain that :func:`make_plot` uses for the same ``seed``, ``size``, ``slope_deg`` and ``origin``.

    Parameters
    ----------
    seed : int
        Seed of the plot.
    size : float
        Side of the square plot (m).
    slope_deg : float
        Slope of the planar part, in degrees; its direction is random.
    origin : tuple of float
        ``(x0, y0, z0)`` of the plot.

    Returns
    -------
    Terrain
        Callable ``terrain(x, y) -> z`` on absolute coordinates.
    """
    _check_number("size", size, low=0.0, low_open=True)
    _check_number("slope_deg", slope_deg, low=0.0, high=60.0)
    return _terrain(_streams(seed)[_S_TERRAIN], float(size), float(slope_deg), _origin(origin))


def _terrain(rng: np.random.Generator, size: float, slope_deg: float, origin) -> Terrain:
    aspect = rng.uniform(0.0, 2.0 * np.pi)
    g = math.tan(math.radians(slope_deg))
    n_waves = 3
    wavelength = rng.uniform(12.0, 40.0, n_waves)
    direction = rng.uniform(0.0, 2.0 * np.pi, n_waves)
    amp = rng.uniform(0.5, 1.0, n_waves)
    amp *= 0.3 / amp.sum()  # peak undulation at most 0.3 m
    phase = rng.uniform(0.0, 2.0 * np.pi, n_waves)
    k = 2.0 * np.pi / wavelength
    waves = np.column_stack([k * np.cos(direction), k * np.sin(direction), amp, phase])
    return Terrain(origin, size, (g * math.cos(aspect), g * math.sin(aspect)), waves)


# ------------------------------------------------------------------------------------------ stand layout


def _layout(rng: np.random.Generator, kind: str, n: int, size: float) -> np.ndarray:
    """Stem positions (n, 2) in plot-local coordinates."""
    if n == 0:
        return np.empty((0, 2))
    if kind == "plantation":
        nx = math.ceil(math.sqrt(n))
        ny = math.ceil(n / nx)
        dx, dy = size / nx, size / ny
        gx, gy = np.meshgrid((np.arange(nx) + 0.5) * dx, (np.arange(ny) + 0.5) * dy)
        xy = np.column_stack([gx.ravel(), gy.ravel()])
        if len(xy) > n:  # incomplete last row: leave random grid positions empty
            xy = xy[np.sort(rng.choice(len(xy), n, replace=False))]
        step = min(dx, dy)
        return xy + np.clip(rng.normal(0.0, 0.04 * step, xy.shape), -0.1 * step, 0.1 * step)
    # Natural stand: greedy dart throwing (random sequential Poisson disc), relaxing the minimum
    # distance until n stems fit.
    d_min = 0.6 * size / math.sqrt(n)
    while True:
        cand = rng.uniform(0.0, size, (max(30 * n, 300), 2))
        neighbours = cKDTree(cand).query_ball_point(cand, d_min)
        blocked = np.zeros(len(cand), dtype=bool)
        chosen = []
        for i, near in enumerate(neighbours):
            if not blocked[i]:
                chosen.append(i)
                if len(chosen) == n:
                    return cand[chosen]
                blocked[near] = True
        d_min *= 0.85


def _tree_sizes(rng, kind, xy, size, mean_height, mean_dbh_cm):
    """Height, dbh (m), crown radius and crown base height (all m) for each stem."""
    n = len(xy)
    if n == 0:
        return (np.empty(0),) * 4
    if kind == "plantation":
        rel = 1.0 + np.clip(rng.normal(0.0, 0.06, n), -0.12, 0.12)
    else:  # a mix of (co)dominant trees and ~20 % suppressed ones
        suppressed = rng.random(n) < 0.2
        rel = np.where(suppressed, rng.uniform(0.35, 0.65, n), 1.0 + np.clip(rng.normal(0.0, 0.1, n), -0.2, 0.25))
    height = mean_height * rel / rel.mean()
    dbh_rel = rel**1.2 * (1.0 + np.clip(rng.normal(0.0, 0.08, n), -0.2, 0.2))
    dbh = mean_dbh_cm / 100.0 * dbh_rel / dbh_rel.mean()

    # Crown radius from the local spacing so that neighbouring crowns touch and overlap.
    nominal = size / math.sqrt(n)
    if n > 1:
        dist, _ = cKDTree(xy).query(xy, k=min(4, n))
        local = dist[:, 1:].mean(axis=1)
    else:
        local = np.full(n, nominal)
    local = np.clip(local, 0.5 * nominal, 1.5 * nominal)
    crown_radius = rng.uniform(0.55, 0.7, n) * local
    if kind == "natural":  # suppressed trees have narrower crowns
        crown_radius *= np.sqrt(np.clip(height / mean_height, 0.0, 1.0))
    crown_base = rng.uniform(0.4, 0.6, n) * height
    crown_radius = np.clip(crown_radius, np.maximum(0.4, dbh / 2 + 0.2), 0.45 * height)
    return height, dbh, crown_radius, crown_base


# ------------------------------------------------------------------------------------ surface sampling


def _crown_profile(shape: str, cb: float, top: float, radius: float, k: int = 48):
    """Meridian polyline (z, r) of the crown envelope, from the bottom centre to the apex."""
    length = top - cb
    if shape == "ellipsoid":
        t = np.linspace(0.0, np.pi, k + 1)
        return cb + 0.5 * length * (1.0 - np.cos(t)), radius * np.sin(t)
    # Cone and paraboloid: a shallow bowl underneath (axis 15 % of the crown length above the rim).
    q = np.linspace(0.0, 1.0, 9)
    z_bowl, r_bowl = cb + 0.15 * length * (1.0 - q**2), radius * q
    s = np.linspace(1.0, 0.0, k + 1)[1:]
    if shape == "cone":
        z_side, r_side = top - length * s, radius * s
    else:  # paraboloid r = R sqrt((top - z) / L)
        z_side, r_side = top - length * s**2, radius * s
    return np.concatenate([z_bowl, z_side]), np.concatenate([r_bowl, r_side])


def _envelope_radius(shape: str, z, cb: float, top: float, radius: float):
    """Envelope radius at height z (ignoring the bowl under cones and paraboloids)."""
    length = top - cb
    z = np.clip(z, cb, top)
    if shape == "ellipsoid":
        return radius * np.sqrt(np.clip(1.0 - ((z - cb - 0.5 * length) / (0.5 * length)) ** 2, 0.0, 1.0))
    if shape == "cone":
        return radius * (top - z) / length
    return radius * np.sqrt((top - z) / length)


def _profile_area(z: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Area of each frustum between consecutive profile vertices."""
    return np.pi * (r[:-1] + r[1:]) * np.hypot(np.diff(z), np.diff(r))


def _sample_revolution(rng, z: np.ndarray, r: np.ndarray, n: int):
    """n points uniform by area on the surface of revolution of the (z, r) polyline: (z, r, theta)."""
    area = _profile_area(z, r)
    seg = np.searchsorted(np.cumsum(area), rng.random(n) * area.sum(), side="right")
    seg = np.minimum(seg, len(area) - 1)
    r0, r1 = r[seg], r[seg + 1]
    dr = r1 - r0
    u = rng.random(n)
    flat = np.abs(dr) < 1e-9
    # Along a frustum the area density is proportional to r: invert its linear CDF.
    s = np.where(flat, u, (np.sqrt(r0**2 + u * (r1**2 - r0**2)) - r0) / np.where(flat, 1.0, dr))
    return z[seg] + s * (z[seg + 1] - z[seg]), r0 + s * dr, rng.uniform(0.0, 2.0 * np.pi, n)


class _Lobes:
    """Low-frequency azimuthal lobes: a horizontal shrink factor in [1 - depth, 1]."""

    def __init__(self, rng):
        self.depth = rng.uniform(0.1, 0.25)
        w = rng.uniform(0.2, 1.0, 3)
        self.w = w / w.sum()
        self.phase = rng.uniform(0.0, 2.0 * np.pi, 3)
        self.twist = rng.uniform(-1.0, 1.0, 3) * 2.0 * np.pi  # lobes rotate with height

    def __call__(self, theta, zn):
        wave = sum(self.w[i] * np.cos((i + 1) * theta + self.phase[i] + self.twist[i] * zn) for i in range(3))
        return 1.0 - self.depth * (0.5 + 0.5 * wave)


def _tree_points(rng, shape, species, h_top, dbh, radius, cb, s_stem, s_crown, s_branch):
    """Stem, crown and branch points of one tree in tree-local coordinates (base at 0, 0, 0)."""
    out = {}
    # Stem: linear taper, radius dbh/2 at 1.3 m and 0 at the top.
    r_base = dbh / 2 * h_top / max(h_top - 1.3, 0.1)
    zs, rs = np.array([0.0, h_top]), np.array([r_base, 0.0])
    n = rng.poisson(s_stem * _profile_area(zs, rs).sum())
    z, r, th = _sample_revolution(rng, zs, rs, n)
    r = np.maximum(r + rng.normal(0.0, 0.004, n), 0.0)  # bark roughness
    out["stem"] = np.column_stack([r * np.cos(th), r * np.sin(th), z])

    # Crown: shell of the lobed envelope, denser at the outside (foliage faces the light).
    zc_prof, rc_prof = _crown_profile(shape, cb, h_top, radius)
    lobes = _Lobes(rng)
    length = h_top - cb
    n = rng.poisson(s_crown * _profile_area(zc_prof, rc_prof).sum())
    z, r, th = _sample_revolution(rng, zc_prof, rc_prof, n)
    r = r * lobes(th, (z - cb) / length)
    p = np.column_stack([r * np.cos(th), r * np.sin(th), z])
    centre_z = cb + (0.5 if shape == "ellipsoid" else 0.35) * length
    v = p - np.array([0.0, 0.0, centre_z])
    d = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    thick = rng.uniform(0.3, 0.8)
    depth = np.minimum(thick * rng.random(n) ** 2, 0.9 * d)
    out["crown"] = p - v * (depth / d)[:, None]

    # Branches: straight segments from the stem to just inside the envelope.
    if species == "conifer":
        nb = int(rng.integers(10, 21))
        z0 = rng.uniform(cb + 0.1 * length, cb + 0.8 * length, nb)
        z1 = np.maximum(z0 - rng.uniform(0.0, 0.05 * length, nb), cb + 0.15 * length)  # drooping
    else:
        nb = int(rng.integers(4, 10))
        z1 = rng.uniform(cb + 0.25 * length, cb + 0.85 * length, nb)
        z0 = np.maximum(z1 - rng.uniform(0.15, 0.45, nb) * length, cb - 0.05 * length)  # rising
    az = rng.uniform(0.0, 2.0 * np.pi, nb)
    reach = 0.85 * _envelope_radius(shape, z1, cb, h_top, radius) * lobes(az, (z1 - cb) / length)
    start = np.column_stack([np.zeros(nb), np.zeros(nb), z0])
    end = np.column_stack([reach * np.cos(az), reach * np.sin(az), z1])
    # Leader: a leafy top shoot along the last metre or so, so that the tree top is seen even where the
    # envelope is a sharp apex with little surface.
    lead = min(1.5, 0.2 * length)
    start = np.vstack([start, [0.0, 0.0, h_top - lead]])
    end = np.vstack([end, [0.0, 0.0, h_top]])
    nb += 1
    seg_len = np.linalg.norm(end - start, axis=1)
    width = np.full(nb, _BRANCH_WIDTH)
    width[-1] *= 3.0  # the leader's foliage
    counts = rng.poisson(s_branch * width * seg_len)
    which = np.repeat(np.arange(nb), counts)
    t = rng.random(len(which))
    t = np.where(which == nb - 1, np.sqrt(t), t)[:, None]  # leader foliage thickens towards the tip
    pts = start[which] + t * (end - start)[which] + rng.normal(0.0, 0.02, (len(which), 3))
    pts[:, 2] = np.minimum(pts[:, 2], h_top)
    out["branch"] = pts
    return out


def _shrubs(rng, size, density_per_m2, s):
    """Small ellipsoidal blobs as (x, y, h above ground)."""
    n = rng.poisson(density_per_m2 * size * size)
    if n == 0:
        return np.empty((0, 3))
    cx, cy = rng.uniform(0.0, size, n), rng.uniform(0.0, size, n)
    height, radius = rng.uniform(0.3, 2.0, n), rng.uniform(0.3, 1.2, n)
    a, c, p = radius, height / 2, 1.6075  # Knud Thomsen's ellipsoid area approximation
    area = 4 * np.pi * (((a * a) ** p + 2 * (a * c) ** p) / 3) ** (1 / p)
    counts = rng.poisson(s * area)
    which = np.repeat(np.arange(n), counts)
    m = len(which)
    u = rng.normal(size=(m, 3))
    u /= np.maximum(np.linalg.norm(u, axis=1), 1e-12)[:, None]
    fill = 1.0 - 0.5 * rng.random(m) ** 2  # leafy blob: mostly near its surface
    x = cx[which] + u[:, 0] * a[which] * fill
    y = cy[which] + u[:, 1] * a[which] * fill
    h = c[which] * (1.0 + u[:, 2] * fill)
    keep = (x >= 0) & (x <= size) & (y >= 0) & (y <= size)
    return np.column_stack([x, y, np.maximum(h, 0.02)])[keep]


def _grass(rng, size, cover, s):
    """Grass patches: points 0.02-0.3 m above ground as (x, y, h)."""
    if cover <= 0:
        return np.empty((0, 3))
    radius_mean = 2.75
    n = rng.poisson(cover * size * size / (np.pi * radius_mean**2)) + 1
    cx, cy = rng.uniform(0.0, size, n), rng.uniform(0.0, size, n)
    radius = rng.uniform(1.5, 4.0, n)
    counts = rng.poisson(s * np.pi * radius**2)
    which = np.repeat(np.arange(n), counts)
    m = len(which)
    rr = radius[which] * np.sqrt(rng.random(m))
    th = rng.uniform(0.0, 2.0 * np.pi, m)
    x, y = cx[which] + rr * np.cos(th), cy[which] + rr * np.sin(th)
    keep = (x >= 0) & (x <= size) & (y >= 0) & (y <= size)
    return np.column_stack([x, y, rng.uniform(0.02, 0.3, m)])[keep]


def _envelope_surfaces(shape: str, r, cb: float, top: float, radius: float):
    """Upper and lower crown envelope at distance r from the stem axis: ((z_up, slope_up), (z_low, slope_low)).

    Heights are above the tree's ground, slopes are |dz/dr| (capped at 10 where the surface is vertical).
    """
    length = top - cb
    q = np.clip(np.asarray(r, dtype=np.float64) / radius, 0.0, 1.0)
    if shape == "ellipsoid":
        a = 0.5 * length
        sq = np.sqrt(1.0 - q**2)
        slope = np.minimum(a * q / (radius * np.maximum(sq, 1e-3)), 10.0)
        return (cb + a + a * sq, slope), (cb + a - a * sq, slope)
    bowl = (cb + 0.15 * length * (1.0 - q**2), 0.3 * length * q / radius)
    if shape == "cone":
        return (top - length * q, np.full_like(q, length / radius)), bowl
    return (top - length * q**2, 2.0 * length * q / radius), bowl


def _aerial_kept_area(keep, shape, size, terrain, trees):
    """Emulate the aerial occlusion on the analytic crown envelopes, sampled on 1/4-cell sub-cells.

    Returns the mean keep probability of the ground in the plot and the kept area of all crown surfaces
    (upper and lower, every tree), both judged against the highest envelope point of each 1 m cell.
    """
    xy, z_ground, height, _, radius, cb = trees
    c, sub = _AERIAL_CELL, 4
    f = c / sub
    margin = math.ceil(float(radius.max(initial=0.0)) / c) + 1
    n = (max(1, math.ceil(size / c)) + 2 * margin) * sub
    centres = (np.arange(n) + 0.5) * f - margin * c
    cx, cy = np.meshgrid(centres, centres, indexing="ij")
    ground = terrain.local(cx, cy)

    windows = []
    for i in range(len(xy)):
        lo = np.clip(np.floor((xy[i] - radius[i] + margin * c) / f).astype(int), 0, n)
        hi = np.clip(np.ceil((xy[i] + radius[i] + margin * c) / f).astype(int) + 1, 0, n)
        win = (slice(lo[0], hi[0]), slice(lo[1], hi[1]))
        r = np.hypot(cx[win] - xy[i, 0], cy[win] - xy[i, 1])
        inside = r < radius[i]
        windows.append((win, inside, _envelope_surfaces(shape, r[inside], cb[i], height[i], radius[i])))

    top = ground.copy()
    for i, (win, inside, ((z_up, _), _)) in enumerate(windows):
        view = top[win]
        view[inside] = np.maximum(view[inside], z_ground[i] + z_up)
    cell_top = top.reshape(n // sub, sub, n // sub, sub).max(axis=(1, 3))
    cell_top = np.repeat(np.repeat(cell_top, sub, axis=0), sub, axis=1)

    in_plot = (cx > 0) & (cx < size) & (cy > 0) & (cy < size)
    under = float(keep(cell_top - ground)[in_plot].mean()) if in_plot.any() else 1.0
    crown = 0.0
    for i, (win, inside, surfaces) in enumerate(windows):
        ref = cell_top[win][inside]
        for z, slope in surfaces:
            crown += float((f * f * np.sqrt(1.0 + slope**2) * keep(ref - z_ground[i] - z)).sum())
    return under, crown


def _expected_kept_area(aerial, decay, weights, shape, species, size, terrain, trees, grass_area, shrub_area):
    """Expected sum of keep probability x weight x area over all surfaces, to size the candidate density.

    Ignores lobes and shells: an estimate within ~15 %, which the oversampling covers.
    """
    xy, z_ground, height, dbh, radius, cb = trees
    if aerial:
        def keep(depth):
            return _AERIAL_FLOOR + (1 - _AERIAL_FLOOR) * np.exp(-np.maximum(depth, 0.0) / decay)

        under, crown_kept = _aerial_kept_area(keep, shape, size, terrain, trees)
        k_ground = k_grass = k_shrub = under
    else:
        def keep(h):
            return np.exp(-np.maximum(h, 0.0) / decay)

        k_ground, k_grass, k_shrub = 1.0, float(keep(0.16)), float(keep(1.0))
        crown_kept = 0.0
    total = (weights["ground"] * size * size * k_ground + weights["grass"] * grass_area * k_grass
             + weights["shrub"] * shrub_area * k_shrub + weights["crown"] * crown_kept)
    n_branch = 15.0 if species == "conifer" else 6.5
    for i in range(len(xy)):
        h_top, length = height[i], height[i] - cb[i]
        # Stems and branches: aerial depth measured from the tree top.
        zs = np.linspace(0.0, h_top, 17)
        a = _profile_area(zs, dbh[i] / 2 * (h_top - zs) / max(h_top - 1.3, 0.1))
        zm = 0.5 * (zs[1:] + zs[:-1])
        total += weights["stem"] * float((a * keep(h_top - zm if aerial else zm)).sum())
        mid = cb[i] + 0.5 * length
        total += weights["branch"] * _BRANCH_WIDTH * n_branch * 0.7 * radius[i] * float(
            keep(h_top - mid if aerial else mid))
        lead = min(1.5, 0.2 * length)
        total += weights["branch"] * 3.0 * _BRANCH_WIDTH * lead * float(keep(0.5 * lead if aerial else h_top))
        if not aerial:
            zc, rc = _crown_profile(shape, cb[i], h_top, radius[i])
            total += weights["crown"] * float((_profile_area(zc, rc) * keep(0.5 * (zc[1:] + zc[:-1]))).sum())
    return total


def _candidates(rng, s, weights, shape, species, size, terrain, trees, shrub_density, grass_cover):
    """Candidate points (plot-local xyz, component code, treeID) at s points per m² of weighted surface."""
    xy, z_ground, height, dbh, radius, cb = trees
    parts_xyz, parts_comp, parts_tree = [], [], []

    def add(points, comp, tree=0):
        parts_xyz.append(points)
        parts_comp.append(np.full(len(points), COMPONENTS[comp], np.uint8))
        parts_tree.append(np.full(len(points), tree, np.int32))

    rt = rng[_S_TREES]
    for i in range(len(xy)):
        pts = _tree_points(rt, shape, species, height[i], dbh[i], radius[i], cb[i],
                           s * weights["stem"], s * weights["crown"], s * weights["branch"])
        base = np.array([xy[i, 0], xy[i, 1], z_ground[i]])
        for comp in ("stem", "crown", "branch"):
            add(pts[comp] + base, comp, i + 1)

    ru = rng[_S_UNDER]
    n_ground = ru.poisson(s * weights["ground"] * size * size)
    gx, gy = ru.uniform(0.0, size, n_ground), ru.uniform(0.0, size, n_ground)
    gz = terrain.local(gx, gy) + np.clip(ru.normal(0.0, 0.01, n_ground), -0.03, 0.03)
    add(np.column_stack([gx, gy, gz]), "ground")
    for comp, pts in (("shrub", _shrubs(ru, size, shrub_density, s * weights["shrub"])),
                      ("grass", _grass(ru, size, grass_cover, s * weights["grass"]))):
        add(pts + np.column_stack([np.zeros((len(pts), 2)), terrain.local(pts[:, 0], pts[:, 1])]), comp)
    return np.concatenate(parts_xyz), np.concatenate(parts_comp), np.concatenate(parts_tree)


def _keep_probability(xyz, aerial, decay, terrain, size, crown_radius):
    """Unscaled keep probability of each candidate, and (aerial) its depth below the canopy top."""
    if not aerial:
        hag = xyz[:, 2] - terrain.local(xyz[:, 0], xyz[:, 1])
        return np.exp(-np.maximum(hag, 0.0) / decay), None
    margin = math.ceil(float(crown_radius.max(initial=0.0)) / _AERIAL_CELL) + 2  # crowns overhang the plot
    width = max(1, math.ceil(size / _AERIAL_CELL)) + 2 * margin
    ij = np.clip(np.floor(xyz[:, :2] / _AERIAL_CELL).astype(np.int64) + margin, 0, width - 1)
    cell = ij[:, 0] * width + ij[:, 1]
    top = np.full(width * width, -np.inf)
    np.maximum.at(top, cell, xyz[:, 2])
    depth = top[cell] - xyz[:, 2]
    return _AERIAL_FLOOR + (1 - _AERIAL_FLOOR) * np.exp(-depth / decay), depth


# ------------------------------------------------------------------------------------------------ checks


def _check_number(name, value, low=None, high=None, low_open=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or (low is not None and (v < low or (low_open and v == low))) or (
        high is not None and v > high
    ):
        lo = "" if low is None else f"{'>' if low_open else '>='} {low}"
        hi = "" if high is None else f"<= {high}"
        raise InvalidParameterError(f"{name} must be finite and {' and '.join(x for x in (lo, hi) if x)}, got {value!r}")
    return v


def _check_choice(name, value, choices):
    if value not in choices:
        raise InvalidParameterError(f"{name} must be one of {', '.join(sorted(choices))}; got {value!r}")
    return value


def _origin(origin):
    try:
        o = tuple(float(v) for v in origin)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"origin must be three numbers (x0, y0, z0), got {origin!r}") from None
    if len(o) != 3 or not all(math.isfinite(v) for v in o):
        raise InvalidParameterError(f"origin must be three finite numbers (x0, y0, z0), got {origin!r}")
    return o


# -------------------------------------------------------------------------------------------- make_plot


def make_plot(seed=0, kind: str = "plantation", platform: str = "mls", size: float = 30.0,
              density: float = 400.0, n_trees: int | None = None, slope_deg: float = 8.0,
              noise_fraction: float = 0.002, species: str = "broadleaf", *,
              stems_per_ha: float | None = None, mean_height: float = 20.0, mean_dbh: float | None = None,
              crown_shape: str | None = None, shrub_density: float = 0.02, grass_cover: float = 0.25,
              origin: tuple[float, float, float] = DEFAULT_ORIGIN, components: bool = False,
              ) -> tuple[PointCloud, dict[str, np.ndarray]]:
    """Generate a synthetic forest plot with exact per-point tree ids.

    Parameters
    ----------
    seed : int or None
        Seed of every random draw; the same arguments always give identical arrays. None draws a fresh
        seed, recorded in ``cloud.source``.
    kind : {"plantation", "natural"}
        ``"plantation"``: stems on a regular grid with small jitter and similar sizes (heights within
        ±12 %). ``"natural"``: Poisson-disc spacing (minimum distance ~0.6 × mean spacing), varied sizes
        and ~20 % suppressed trees (35-65 % of the mean height, narrower crowns).
    platform : {"mls", "tls", "als", "uls"}
        Ground-based platforms keep a candidate point with probability ``exp(-h / 12 m)`` (15 m for
        ``"tls"``), h being its height above ground, and see stems densely. Aerial ones keep it with
        probability ``0.02 + 0.98 * exp(-depth / 3 m)`` (5 m for ``"uls"``), depth being its distance below
        the highest candidate in its 1 m cell: points lie mainly on the upper crown surface, stems and
        ground under the canopy are sparse.
    size : float
        Side of the square plot (m). The plot covers ``[x0, x0 + size] × [y0, y0 + size]``; crowns of edge
        trees may reach slightly beyond it.
    density : float
        Approximate total number of points per m² of plot (noise included).
    n_trees : int, optional
        Number of trees; overrides ``stems_per_ha``. Default: ``round(stems_per_ha * size² / 10⁴)`` when
        ``stems_per_ha`` is given, else ``round(size / 6)²`` (25 trees at ~6 m spacing for a 30 m plot).
    slope_deg : float
        Slope of the planar terrain (degrees) in a random direction; a smooth undulation of at most
        0.3 m is added. :func:`make_terrain` rebuilds this terrain.
    noise_fraction : float
        Fraction of the points that are noise (class 7): uniform in the plot from 0.5 m below ground to
        1.3 × the tallest tree, of which up to 6 are far outliers (3-40 m below ground or 20-200 m above that volume).
    species : {"broadleaf", "conifer"}
        ``"broadleaf"`` (e.g. poplar): ellipsoid crowns, rising branches. ``"conifer"`` (e.g. dawn redwood):
        conical crowns, more, near-horizontal branches.
    stems_per_ha : float, optional
        Stand density, used when ``n_trees`` is not given.
    mean_height : float
        Mean tree height (m); the generated heights have exactly this mean.
    mean_dbh : float, optional
        Mean diameter at breast height (cm); the generated diameters have exactly this mean. Default
        ``1.25 * mean_height`` (25 cm for 20 m trees).
    crown_shape : {"ellipsoid", "cone", "paraboloid"}, optional
        Crown envelope; default by species (ellipsoid for broadleaf, cone for conifer).
    shrub_density : float
        Understory shrubs per m² (0.3-2 m tall, 0.3-1.2 m radius).
    grass_cover : float
        Approximate fraction of the plot covered by grass patches (points 0.02-0.3 m above ground).
    origin : tuple of float
        ``(x0, y0, z0)``: projected coordinates of the plot's south-west corner and mean ground elevation.
    components : bool
        Also return a ``component`` field (uint8, codes in :data:`COMPONENTS`): ground, grass, shrub, stem,
        branch, crown or noise.

    Returns
    -------
    cloud : PointCloud
        Points in random (seeded) order, fields ``classification`` (uint8: 2 ground, 1 vegetation and
        other, 7 noise), ``treeID`` (int32: 1..n for stem, crown and branch points of tree n, 0 otherwise)
        and ``intensity`` (uint16); ``source`` is ``"synth(seed=...)"``.
    stems : dict of str -> ndarray
        One entry per tree, ordered by treeID, keys :data:`STEM_FIELDS`: ``treeID`` (int32), ``x``, ``y``
        (stem base, absolute), ``z_ground`` (terrain z at the stem), ``height`` (m above ``z_ground``),
        ``dbh`` (m), ``crown_radius`` (m; no point of the tree is farther from the stem axis) and
        ``crown_base`` (crown base height, m above ``z_ground``).

    Raises
    ------
    InvalidParameterError
        A parameter is out of range or of the wrong type.
    """
    _check_choice("kind", kind, {"plantation", "natural"})
    _check_choice("platform", platform, set(_GROUND_BASED) | set(_AERIAL))
    _check_choice("species", species, set(_SHAPES))
    shape = _SHAPES[species] if crown_shape is None else _check_choice(
        "crown_shape", crown_shape, {"ellipsoid", "cone", "paraboloid"})
    size = _check_number("size", size, low=0.0, low_open=True)
    density = _check_number("density", density, low=0.0, low_open=True)
    slope_deg = _check_number("slope_deg", slope_deg, low=0.0, high=60.0)
    noise_fraction = _check_number("noise_fraction", noise_fraction, low=0.0, high=0.5)
    mean_height = _check_number("mean_height", mean_height, low=2.0)
    mean_dbh = 1.25 * mean_height if mean_dbh is None else _check_number("mean_dbh", mean_dbh, low=0.0, low_open=True)
    shrub_density = _check_number("shrub_density", shrub_density, low=0.0)
    grass_cover = _check_number("grass_cover", grass_cover, low=0.0, high=1.0)
    origin = _origin(origin)
    if n_trees is None:
        if stems_per_ha is None:
            n_trees = round(size / 6.0) ** 2
        else:
            n_trees = round(_check_number("stems_per_ha", stems_per_ha, low=0.0) * size * size / 1e4)
    elif isinstance(n_trees, bool) or not isinstance(n_trees, (int, np.integer)) or n_trees < 0:
        raise InvalidParameterError(f"n_trees must be a non-negative integer, got {n_trees!r}")
    n_trees = int(n_trees)
    n_target = density * size * size
    if n_target > _MAX_POINTS:
        raise InvalidParameterError(f"density * size² asks for {n_target:.0f} points; at most {_MAX_POINTS} allowed")

    if seed is None:  # fresh entropy, but recorded in the source so the plot can be rebuilt
        seed = int(np.random.SeedSequence().entropy)
    rng = _streams(seed)
    terrain = _terrain(rng[_S_TERRAIN], size, slope_deg, origin)
    aerial = platform in _AERIAL
    weights = _WEIGHTS_AERIAL if aerial else _WEIGHTS_GROUND_BASED

    # ---- stand
    xy = _layout(rng[_S_LAYOUT], kind, n_trees, size)
    height, dbh, crown_radius, crown_base = _tree_sizes(rng[_S_LAYOUT], kind, xy, size, mean_height, mean_dbh)
    z_ground = terrain.local(xy[:, 0], xy[:, 1])

    # ---- candidates at a surface density s, thinned to the requested count. s comes from an estimate
    # of the kept fraction; should the thinning still fall short, regenerate once at a higher density.
    n_noise = round(noise_fraction * n_target)
    n_body = max(n_target - n_noise, 0.0)
    trees = (xy, z_ground, height, dbh, crown_radius, crown_base)
    decay = _AERIAL[platform] if aerial else _GROUND_BASED[platform]
    expected = _expected_kept_area(aerial, decay, weights, shape, species, size, terrain, trees,
                                   grass_cover * size * size, shrub_density * size * size * 5.5)
    s = _OVERSAMPLE * n_body / max(expected, 1e-9)
    for attempt in range(2):
        rng = _streams(seed)  # fresh streams: a retry is as deterministic as the first pass
        xyz, comp, tree_id = _candidates(rng, s, weights, shape, species, size, terrain, trees,
                                         shrub_density, grass_cover)
        keep_p, depth = _keep_probability(xyz, aerial, decay, terrain, size, crown_radius)
        total = float(keep_p.sum())
        if total >= 0.9 * n_body or attempt == 1 or total == 0:
            break
        s *= _OVERSAMPLE * n_body / total
    if total > 0:
        keep_p = np.minimum(keep_p * (n_body / total), 1.0)
    keep = rng[_S_THIN].random(len(keep_p)) < keep_p
    xyz, comp, tree_id = xyz[keep], comp[keep], tree_id[keep]
    depth = None if depth is None else depth[keep]
    not_ground = comp != COMPONENTS["ground"]
    xyz[not_ground] += rng[_S_THIN].normal(0.0, 0.005, (int(not_ground.sum()), 3))  # ranging noise
    hag = xyz[:, 2] - terrain.local(xyz[:, 0], xyz[:, 1])

    # ---- intensity: material reflectance, range / depth attenuation, speckle
    ri = rng[_S_INTENSITY]
    base_int = np.zeros(len(comp))
    for name, value in _INTENSITY.items():
        base_int[comp == COMPONENTS[name]] = value
    atten = 0.3 + 0.7 * np.exp(-depth / 8.0) if aerial else 0.6 + 0.4 * np.exp(-np.maximum(hag, 0.0) / 25.0)
    intensity = base_int * atten * ri.lognormal(0.0, 0.2, len(comp))

    # ---- noise
    rn = rng[_S_NOISE]
    h_max = float(height.max(initial=2.0))
    nx_, ny_ = rn.uniform(0.0, size, n_noise), rn.uniform(0.0, size, n_noise)
    nh = rn.uniform(-0.5, 1.3 * h_max, n_noise)
    n_far = min(n_noise, 6)
    below = np.arange(n_far) % 2 == 0
    nh[:n_far] = np.where(below, -rn.uniform(3.0, 40.0, n_far), 1.3 * h_max + rn.uniform(20.0, 200.0, n_far))
    noise_xyz = np.column_stack([nx_, ny_, terrain.local(nx_, ny_) + nh])
    noise_int = rn.uniform(500.0, 8000.0, n_noise)

    xyz = np.concatenate([xyz, noise_xyz])
    comp = np.concatenate([comp, np.full(n_noise, COMPONENTS["noise"], np.uint8)])
    tree_id = np.concatenate([tree_id, np.zeros(n_noise, np.int32)])
    intensity = np.clip(np.rint(np.concatenate([intensity, noise_int])), 1, 65535).astype(np.uint16)
    classification = np.where(comp == COMPONENTS["ground"], 2, np.where(comp == COMPONENTS["noise"], 7, 1))

    order = rng[_S_ORDER].permutation(len(xyz))
    xyz = xyz[order] + np.asarray(origin[:2] + (0.0,))
    attrs = {"classification": classification.astype(np.uint8)[order], "treeID": tree_id[order],
             "intensity": intensity[order]}
    if components:
        attrs["component"] = comp[order]
    cloud = PointCloud(xyz, attrs, source=f"synth(seed={seed})")

    stems = {
        "treeID": np.arange(1, n_trees + 1, dtype=np.int32),
        "x": xy[:, 0] + origin[0],
        "y": xy[:, 1] + origin[1],
        "z_ground": z_ground,
        "height": height,
        "dbh": dbh,
        "crown_radius": crown_radius,
        "crown_base": crown_base,
    }
    return cloud, stems


# ------------------------------------------------------------------------------------------- stems CSV


def write_stems_csv(stems: dict[str, np.ndarray], path) -> Path:
    """Write a stems table as CSV (:func:`forestseg.io.write_table_csv`, all or nothing), to 0.1 mm.

    Parameters
    ----------
    stems : dict of str -> ndarray
        Equal-length arrays under the keys :data:`STEM_FIELDS` (as returned by :func:`make_plot`).
    path : str or path-like
        Destination; its folder must exist.

    Returns
    -------
    pathlib.Path
        The written path. The header is ``treeID,x,y,z_ground,height,dbh,crown_radius,crown_base``.

    Raises
    ------
    InvalidParameterError
        A column is missing or the columns differ in length.
    """
    missing = [k for k in STEM_FIELDS if k not in stems]
    if missing:
        raise InvalidParameterError(f"stems table lacks column(s) {', '.join(missing)}")
    cols = [np.asarray(stems[k]).ravel() for k in STEM_FIELDS]
    if len({len(c) for c in cols}) > 1:
        raise InvalidParameterError("stems table columns differ in length")
    table = {k: (c.astype(np.int64) if k == "treeID" else np.round(c.astype(np.float64), 4))  # 0.1 mm
             for k, c in zip(STEM_FIELDS, cols)}
    return write_table_csv(table, Path(path))
