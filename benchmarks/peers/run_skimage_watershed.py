"""CHM + marker-controlled watershed with scikit-image and scipy: the classic lidR-style method.

Rasterise the maximum height above ground at 0.5 m, smooth with a gaussian, take local maxima at least
`min_distance` apart and above 2 m as markers, run the watershed on -CHM inside the mask CHM > 2 m, and
give each point the label of its cell. Run with the skimage-watershed venv's python:
    run_skimage_watershed.py IN.npz OUT.npz
    run_skimage_watershed.py IN.npz OUT.npz --window 3            # markers: maxima of a fixed 3 m disc
    run_skimage_watershed.py IN.npz OUT.npz --window variable --ws-slope 0.07 --ws-intercept 2
                                          # markers: maxima of a disc of diameter 0.07 h + 2 m (lidR lmf)
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage.feature import peak_local_max
from skimage.segmentation import watershed

from _runner_io import fail, load_input, parse_args, relabel, save_output

PARAMS = dict(resolution=0.5, sigma_cells=1.0, min_distance_m=2.5, min_height=2.0, min_point_height=0.3)


def height_above_ground(xyz, cls, hag, resolution):
    """hag as given; else from class-2 ground (lowest ground point of the nearest ground cell); else z - min z."""
    if hag is not None:
        return hag, "given"
    if cls is not None and (cls == 2).sum() >= 3:
        ground = xyz[cls == 2]
        origin = xyz[:, :2].min(0)
        gij = np.floor((ground[:, :2] - origin) / resolution).astype(np.int64)
        shape = gij.max(0) + 1
        dem = np.full(shape, np.inf)
        np.minimum.at(dem, (gij[:, 0], gij[:, 1]), ground[:, 2])
        # nearest filled cell for cells without ground (distance transform indices, no loops)
        _, (ii, jj) = ndimage.distance_transform_edt(~np.isfinite(dem), return_indices=True)
        dem = dem[ii, jj]
        pij = np.floor((xyz[:, :2] - origin) / resolution).astype(np.int64)
        pij = np.minimum(pij, shape - 1)
        return xyz[:, 2] - dem[pij[:, 0], pij[:, 1]], "class 2 ground"
    return xyz[:, 2] - xyz[:, 2].min(), "z - min z (no ground known)"


def _options(parser):
    parser.add_argument("--window", help="local-maximum disc diameter (m) or 'variable'; default: peak_local_max "
                        "with min_distance 2.5 m")
    parser.add_argument("--ws-slope", type=float, default=0.07)
    parser.add_argument("--ws-intercept", type=float, default=3.0)


def _disc(radius_cells):
    r = int(np.floor(radius_cells))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy) <= radius_cells * radius_cells + 1e-9


def disc_maxima(smooth, resolution, min_height, window, ws_slope, ws_intercept):
    """(row, col) of the cells that are the highest in a disc of the window's diameter around them (one per
    plateau), as lidR's lmf on a raster."""
    if window == "variable":
        diameter = ws_slope * np.maximum(smooth, 0.0) + ws_intercept
    else:
        diameter = np.full(smooth.shape, float(window))
    key = np.round(0.5 * diameter / resolution * 10.0).astype(np.int64)  # radius in tenths of a cell
    cand = smooth > min_height
    is_max = np.zeros(smooth.shape, dtype=bool)
    for k in np.unique(key[cand]):
        sel = cand & (key == k)
        is_max |= sel & (smooth >= ndimage.maximum_filter(smooth, footprint=_disc(k / 10.0), mode="constant",
                                                          cval=-np.inf))
    labels, n = ndimage.label(is_max, structure=np.ones((3, 3)))
    if n == 0:
        return np.zeros((0, 2), dtype=np.int64)
    flat = np.flatnonzero(labels.ravel())
    _, first = np.unique(labels.ravel()[flat], return_index=True)
    return np.column_stack(np.unravel_index(flat[first], smooth.shape))


def main() -> None:
    args = parse_args(__doc__.splitlines()[0], _options)
    if args.retuned:
        fail("skimage-watershed has no documented retune; run it without --retuned")
    xyz, cls, hag = load_input(args.input)
    p = dict(PARAMS)
    if args.window is not None:
        del p["min_distance_m"]
        p["window"] = args.window
        if args.window == "variable":
            p.update(ws_slope=args.ws_slope, ws_intercept=args.ws_intercept)
    hag, hag_source = height_above_ground(xyz, cls, hag, p["resolution"])
    origin = xyz[:, :2].min(0)
    ij = np.floor((xyz[:, :2] - origin) / p["resolution"]).astype(np.int64)
    shape = tuple(ij.max(0) + 1)
    chm = np.zeros(shape)  # empty cells stay 0 m (below the mask)
    np.maximum.at(chm, (ij[:, 0], ij[:, 1]), np.maximum(hag, 0.0))
    smooth = ndimage.gaussian_filter(chm, sigma=p["sigma_cells"])
    if args.window is None:
        min_distance = max(1, int(round(p["min_distance_m"] / p["resolution"])))
        peaks = peak_local_max(smooth, min_distance=min_distance, threshold_abs=p["min_height"],
                               exclude_border=False)
    else:
        peaks = disc_maxima(smooth, p["resolution"], p["min_height"], args.window, args.ws_slope,
                            args.ws_intercept)
    markers = np.zeros(shape, dtype=np.int64)
    markers[peaks[:, 0], peaks[:, 1]] = np.arange(1, len(peaks) + 1)
    cells = watershed(-smooth, markers, mask=smooth > p["min_height"])
    raw = cells[ij[:, 0], ij[:, 1]]
    ground = hag < p["min_point_height"]
    if cls is not None:
        ground |= cls == 2
    raw[ground] = 0
    labels = relabel(raw, invalid=0)
    save_output(args.output, labels, dict(peer="skimage-watershed", params=p, hag_source=hag_source,
                                          n_markers=int(len(peaks))))


if __name__ == "__main__":
    main()
