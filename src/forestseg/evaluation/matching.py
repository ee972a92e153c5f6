"""Accuracy of tree detection and segmentation against reference trees.

Two measures, both returning plain dicts:

* :func:`match_positions` -- tree *detection*: predicted tree positions (and heights) are matched one to
  one to reference positions with the Hungarian algorithm, within a distance and a height tolerance. The
  counts give recall, precision and F1 as in the GAE paper (Eq. 5)::

      R = TP / (TP + FN)      P = TP / (TP + FP)      F1 = 2 P R / (P + R)

* :func:`match_instances` -- tree *segmentation*, FOR-instance style: every point carries a predicted and a
  reference tree id (0 = not a tree); a predicted tree and a reference tree match when the intersection
  over union of their point sets is at least 0.5. Coverage is the mean, over reference trees, of the best
  IoU any predicted tree reaches with it.

Undefined ratios (0 / 0, e.g. precision with no prediction) are reported as 0.0.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .. import io
from ..core.errors import InputError, InvalidParameterError
from ..gis.crs import same_crs
from ..preprocessing import ensure_height, survey
from ..trees import tree_table
from ..core.lazy import lazy_import

linear_sum_assignment = lazy_import("scipy.optimize", "linear_sum_assignment")
coo_matrix = lazy_import("scipy.sparse", "coo_matrix")
cKDTree = lazy_import("scipy.spatial", "cKDTree")

__all__ = ["match_positions", "match_instances", "detection_scores", "evaluate_cloud", "evaluate_tree_list",
           "is_tree_list", "pair_points", "read_positions", "tree_ids", "TREE_LISTS"]

log = logging.getLogger(__name__)


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else 0.0


def detection_scores(tp: int, fp: int, fn: int) -> dict:
    """Precision, recall and F1 from the counts (the paper's Eq. 5, as fractions, not percentages)."""
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, tp + fn)
    f1 = _ratio(2 * precision * recall, precision + recall)
    return {"tp": int(tp), "fp": int(fp), "fn": int(fn), "precision": precision, "recall": recall, "f1": f1}


def _xy(name: str, values) -> np.ndarray:
    xy = np.asarray(values, dtype=np.float64)
    if xy.size == 0:
        return xy.reshape(0, 2)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise InputError(f"match_positions: {name} must have shape (n, 2), got {xy.shape}")
    if not np.isfinite(xy).all():
        raise InputError(f"match_positions: {name} has NaN or infinite coordinates")
    return xy


def _heights(name: str, values, n: int):
    if values is None:
        return None
    h = np.asarray(values, dtype=np.float64).ravel()
    if len(h) != n:
        raise InputError(f"match_positions: {name} has {len(h)} values for {n} positions")
    return h


def _assign(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray):
    """One-to-one assignment over the candidate pairs (rows[i], cols[i], cost[i]): the largest number of
    pairs, and among those the smallest total cost. Returns the chosen candidate indices."""
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    urow, r = np.unique(rows, return_inverse=True)
    ucol, c = np.unique(cols, return_inverse=True)
    big = (min(len(urow), len(ucol)) + 1) * (float(cost.max()) + 1.0)  # any feasible pair beats no pair
    dense = np.full((len(urow), len(ucol)), 2.0 * big)
    slot = np.full((len(urow), len(ucol)), -1, dtype=np.int64)
    dense[r, c] = cost
    slot[r, c] = np.arange(len(rows))
    ri, ci = linear_sum_assignment(dense)
    chosen = slot[ri, ci]
    return np.sort(chosen[chosen >= 0])


def match_positions(pred_xy, pred_h=None, ref_xy=None, ref_h=None, max_distance: float = 2.0,
                    max_height_diff: float | None = 3.0) -> dict:
    """Match predicted tree positions to reference positions, one to one (Hungarian algorithm).

    A predicted and a reference tree can be paired when their horizontal distance is at most
    `max_distance` and, when both heights are given, their heights differ by at most `max_height_diff`.
    Among all one-to-one pairings the one with the most pairs is chosen, and among those the one with the
    smallest total distance (``scipy.optimize.linear_sum_assignment``).

    Parameters
    ----------
    pred_xy : (n, 2) array_like
        Predicted tree positions (m).
    pred_h : (n,) array_like or None, default=None
        Predicted tree heights (m); None skips the height test, and so does a NaN for the pairs of that tree.
    ref_xy : (m, 2) array_like
        Reference (field) tree positions.
    ref_h : (m,) array_like or None, default=None
        Reference tree heights.
    max_distance : float, default=2.0
        Largest horizontal distance of a pair (m), inclusive.
    max_height_diff : float or None, default=3.0
        Largest height difference of a pair (m), inclusive; None: no height test.

    Returns
    -------
    dict
        ``tp``, ``fp``, ``fn`` (int), ``precision``, ``recall``, ``f1`` (float in [0, 1]), ``pairs``
        ((k, 2) int array of (predicted index, reference index), sorted by predicted index) and
        ``mean_distance`` of the pairs (m; NaN without pairs).

    Examples
    --------
    >>> r = match_positions([[0, 0], [10, 0]], None, [[0.5, 0], [20, 0]])
    >>> r["tp"], r["fp"], r["fn"]
    (1, 1, 1)
    """
    if ref_xy is None:
        raise InvalidParameterError("match_positions: ref_xy is required")
    if not (isinstance(max_distance, (int, float, np.number)) and np.isfinite(max_distance) and max_distance > 0):
        raise InvalidParameterError(f"match_positions: max_distance must be a positive number, got {max_distance!r}")
    if max_height_diff is not None and not (isinstance(max_height_diff, (int, float, np.number))
                                            and max_height_diff >= 0):
        raise InvalidParameterError(
            f"match_positions: max_height_diff must be a number >= 0 or None, got {max_height_diff!r}")
    pxy, rxy = _xy("pred_xy", pred_xy), _xy("ref_xy", ref_xy)
    ph, rh = _heights("pred_h", pred_h, len(pxy)), _heights("ref_h", ref_h, len(rxy))
    rows = cols = np.zeros(0, dtype=np.int64)
    dist = np.zeros(0)
    if len(pxy) and len(rxy):
        pairs = cKDTree(pxy).sparse_distance_matrix(cKDTree(rxy), max_distance, output_type="ndarray")
        rows, cols, dist = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64), pairs["v"]
        if ph is not None and rh is not None and max_height_diff is not None:
            ok = ~(np.abs(ph[rows] - rh[cols]) > max_height_diff)  # a missing height (NaN) rules no pair out
            rows, cols, dist = rows[ok], cols[ok], dist[ok]
    chosen = _assign(rows, cols, dist)
    tp = len(chosen)
    out = detection_scores(tp, len(pxy) - tp, len(rxy) - tp)
    pairs = np.column_stack([rows[chosen], cols[chosen]]).astype(np.int64) if tp else np.zeros((0, 2), np.int64)
    order = np.argsort(pairs[:, 0], kind="stable")
    out["pairs"] = pairs[order]
    out["mean_distance"] = float(dist[chosen].mean()) if tp else float("nan")
    return out


def _ids(name: str, values) -> np.ndarray:
    ids = np.asarray(values)
    if ids.ndim != 1:
        raise InputError(f"match_instances: {name} must be one-dimensional, got shape {ids.shape}")
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        if not np.all(np.isfinite(ids)) or np.any(ids != np.round(ids)):
            raise InputError(f"match_instances: {name} must hold integer tree ids")
    return ids.astype(np.int64)


def match_instances(pred_ids, ref_ids, min_iou: float = 0.5, background: int = 0) -> dict:
    """Match predicted trees to reference trees by the IoU of their points (FOR-instance style).

    For a predicted tree P and a reference tree R (point sets; id `background` belongs to no tree),
    ``IoU = |P ∩ R| / |P ∪ R|``. Pairs with IoU >= `min_iou` are candidates; a one-to-one assignment
    maximising the number of pairs, then the total IoU, gives the true positives (for IoU > 0.5 the
    candidates are already one to one). The IoUs come from a sparse contingency table of the
    (predicted, reference) id pairs, so the cost is O(n points + pairs).

    Parameters
    ----------
    pred_ids, ref_ids : (n,) array_like of int
        Predicted and reference tree id of every point.
    min_iou : float, default=0.5
        Smallest IoU of a match, inclusive.
    background : int, default=0
        The id of points that belong to no tree.

    Returns
    -------
    dict
        ``tp``, ``fp`` (predicted trees without a match), ``fn`` (reference trees without a match),
        ``precision``, ``recall``, ``f1``, ``coverage`` (mean over reference trees of the best IoU with
        any predicted tree, 0 for a reference tree no predicted tree touches), ``mean_iou`` (over the
        matches; NaN without any), ``n_pred``, ``n_ref`` and ``pairs`` ((k, 2) int array of
        (predicted id, reference id), sorted by reference id).

    Examples
    --------
    >>> r = match_instances([1, 1, 2, 2, 0], [5, 5, 5, 6, 6])
    >>> r["tp"], r["coverage"]
    (1, 0.5)
    """
    if not (isinstance(min_iou, (int, float, np.number)) and 0 < min_iou <= 1):
        raise InvalidParameterError(f"match_instances: min_iou must be in (0, 1], got {min_iou!r}")
    pred, ref = _ids("pred_ids", pred_ids), _ids("ref_ids", ref_ids)
    if len(pred) != len(ref):
        raise InputError(f"match_instances: {len(pred)} predicted ids for {len(ref)} reference ids")
    pred_labels, p = np.unique(pred, return_inverse=True)
    ref_labels, r = np.unique(ref, return_inverse=True)
    p, r = p.ravel(), r.ravel()
    p_tree = pred_labels != background
    r_tree = ref_labels != background
    p_size = np.bincount(p, minlength=len(pred_labels))
    r_size = np.bincount(r, minlength=len(ref_labels))
    both = p_tree[p] & r_tree[r]
    table = coo_matrix((np.ones(int(both.sum()), dtype=np.int64), (p[both], r[both])),
                       shape=(len(pred_labels), len(ref_labels))).tocsr().tocoo()  # sums duplicates
    inter = table.data.astype(np.float64)
    iou = inter / (p_size[table.row] + r_size[table.col] - inter)

    n_pred, n_ref = int(p_tree.sum()), int(r_tree.sum())
    best = np.zeros(len(ref_labels))
    if len(iou):
        np.maximum.at(best, table.col, iou)
    coverage = float(best[r_tree].mean()) if n_ref else 0.0

    cand = np.flatnonzero(iou >= min_iou)
    chosen = cand[_assign(table.row[cand], table.col[cand], 1.0 - iou[cand])]
    tp = len(chosen)
    out = detection_scores(tp, n_pred - tp, n_ref - tp)
    pairs = np.column_stack([pred_labels[table.row[chosen]], ref_labels[table.col[chosen]]]).astype(np.int64)
    pairs = pairs[np.argsort(pairs[:, 1], kind="stable")] if tp else np.zeros((0, 2), np.int64)
    out.update(coverage=coverage, mean_iou=float(iou[chosen].mean()) if tp else float("nan"),
               n_pred=n_pred, n_ref=n_ref, pairs=pairs)
    return out


# ----------------------------------------------------------------------------------------------- files
#: the files that hold one row per tree: stem maps, tree tables
TREE_LISTS = (".csv", ".gpkg")

_POSITION_COLUMNS = {"x": ("x", "stem_x", "field_xpj", "easting"), "y": ("y", "stem_y", "field_ypj", "northing"),
                     "height": ("height", "height_m", "ht", "h", "th", "tree_height")}  # stem_*, height_m: trees.csv


def _csv_rows(path, header_only: bool = False) -> tuple[list[str], list[list[str]]]:
    """The header (names stripped) and rows of a CSV as spreadsheets write them: comma, semicolon (then a
    decimal comma is read as a point), tab or blank separated, with or without a UTF-8 byte order mark."""
    import csv

    with open(path, newline="", encoding="utf-8-sig") as handle:
        first = handle.readline()
        delimiter = next((d for d in (",", ";", "\t") if d in first), None)
        rest = [] if header_only else handle.read().splitlines()
    lines = [first.rstrip("\r\n")] + [line for line in rest if line.strip()]
    if delimiter is None:
        table = [line.split() for line in lines]
    else:
        table = list(csv.reader(lines, delimiter=delimiter))
    if delimiter == ";":
        table = [table[0]] + [[v.replace(",", ".") for v in row] for row in table[1:]]
    return [c.strip() for c in table[0]], table[1:]


def _columns(path: Path) -> dict:
    """Every column of a positions table by name: a CSV's cells as text (empty: missing), a GeoPackage point
    layer's attributes with its geometry as ``x`` and ``y``."""
    if path.suffix.lower() == ".gpkg":
        from ..gis.gpkg_points import read_gpkg_points

        return read_gpkg_points(path)
    try:
        header, rows = _csv_rows(path)
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: cannot read the positions CSV ({error})") from None
    return {name: [row[i].strip() if i < len(row) else "" for row in rows] for i, name in enumerate(header)}


def read_positions(path) -> dict:
    """Stem positions from a CSV with x, y (or Field_Xpj/Easting...) and optionally height columns, or from
    the points of a GeoPackage layer (its height column likewise)."""
    path = Path(path)
    table = _columns(path)
    if not table or not len(next(iter(table.values()))):
        raise InputError(f"{path}: the positions table has no rows")
    columns = {c.lower(): c for c in table}
    found = {}
    for name, aliases in _POSITION_COLUMNS.items():
        key = next((a for a in aliases if a in columns), None)
        if key is None and name != "height":
            raise InputError(f"{path}: no {name} column (looked for {', '.join(aliases)})")
        if key is not None:
            column = columns[key]
            try:
                found[name] = np.array([np.nan if v is None or v == "" else float(v) for v in table[column]],
                                       dtype=np.float64)  # empty: missing
            except (TypeError, ValueError):
                raise InputError(f"{path}: column {column!r} is not numeric") from None
            if name != "height" and not np.isfinite(found[name]).all():
                row = int(np.flatnonzero(~np.isfinite(found[name]))[0])
                where = f"feature {row + 1}" if path.suffix.lower() == ".gpkg" else f"line {row + 2}"  # header: 1
                raise InputError(f"{path}: {where} has no {column} value")
    return found


def is_tree_list(path) -> bool:
    """Whether a file is a list of trees (one row per tree) rather than a point cloud: a GeoPackage, or a CSV
    whose header names x and y columns that :func:`read_positions` knows, and a tree height or no z column
    (forestseg's ``trees.csv``, a field inventory, another program's tree map)."""
    if Path(path).suffix.lower() == ".gpkg":
        return True
    try:
        header, _ = _csv_rows(path, header_only=True)
    except (OSError, UnicodeDecodeError):
        return False
    names = {c.lower() for c in header}
    has = {key: any(a in names for a in aliases) for key, aliases in _POSITION_COLUMNS.items()}
    return has["x"] and has["y"] and (has["height"] or "z" not in names)


def tree_ids(values) -> np.ndarray:
    """Tree ids as int64; missing values (NaN: a LAS "no data", e.g. lidR's "no tree") are 0, no tree."""
    values = np.asarray(values)
    if values.dtype.kind == "f":
        values = np.where(np.isfinite(values), values, 0)
    return values.astype(np.int64)


def _quantum(cloud) -> float:
    """The coordinate resolution of a cloud: its LAS scale, else 1 µm (text, PLY and arrays)."""
    header = cloud.header
    scales = getattr(header, "scales", None)
    return float(np.max(scales)) if scales is not None else 1e-6


def pair_points(cloud, reference, name="reference", labels=None) -> np.ndarray:
    """For every point of `cloud`, the index of the point of `reference` at the same coordinates.

    Coordinates are compared on the coarser of the two files' LAS scales, so the same points written with
    other scales or offsets still pair. Points at identical coordinates pair in the order of `labels`
    (the tree ids of `cloud` and of `reference`: a reordered copy pairs every point with its own id), then
    in their file order. Raises :class:`InputError` when the two clouds are not the same points.

    >>> from forestseg.core.cloud import PointCloud
    >>> a = PointCloud(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]))
    >>> pair_points(a, a.subset([2, 0, 1])).tolist()
    [1, 2, 0]
    """
    if len(reference) != len(cloud):
        raise InputError(f"{name}: {len(reference)} points, the prediction has {len(cloud)}; "
                         "instance matching needs the same points")
    if len(cloud) == 0:
        return np.zeros(0, dtype=np.int64)
    quantum = max(_quantum(cloud), _quantum(reference))
    origin = np.minimum(cloud.xyz.min(axis=0), reference.xyz.min(axis=0))
    keys = [np.rint((c.xyz - origin) / quantum).astype(np.int64) for c in (cloud, reference)]
    ties = [np.zeros(len(cloud), np.int64)] * 2 if labels is None else [np.asarray(v) for v in labels]
    orders = [np.lexsort((t, k[:, 2], k[:, 1], k[:, 0])) for k, t in zip(keys, ties)]  # stable
    differ = np.any(keys[0][orders[0]] != keys[1][orders[1]], axis=1)
    if differ.any():
        raise InputError(f"{name}: {int(differ.sum())} of {len(cloud)} points are not at the coordinates of a "
                         "prediction point; instance matching needs the same points")
    index = np.empty(len(cloud), dtype=np.int64)
    index[orders[0]] = orders[1]
    return index


def _tree_heights(cloud) -> np.ndarray:
    """Heights above ground: the cloud's own field, else as ``forestseg run`` makes them, never absolute z."""
    cloud, _, source = ensure_height(cloud)
    log.info("evaluate: %s: heights from %s", cloud.source, source)
    return np.asarray(cloud.attrs["HeightAboveGround"], dtype=np.float64)


def evaluate_cloud(cloud, reference, *, field: str = "treeID", reference_field: str = "treeID",
                   positions: bool = False, max_distance: float = 2.0, max_height_diff: float | None = 3.0,
                   min_iou: float = 0.5, plot: tuple[float, float, float] | None = None) -> dict:
    """Score the trees of a segmented cloud against a reference file.

    `reference` is a stem CSV (``positions=True``: the GAE paper's matching) or a cloud of the same points,
    in any order, with a `reference_field` of tree ids (point IoU matching; points are paired by their
    coordinates, :func:`pair_points`). Tree heights are each cloud's ``HeightAboveGround``, else computed
    from its ground points (class 2), else after CSF. With positions, `plot` (centre x, centre y, radius)
    leaves out the trees outside that circle on both sides. Returns ``table`` (the scalar scores and the
    method) and the positions of the matched and missed reference trees and of the false predicted ones.
    """
    if plot is not None and not positions:
        raise InvalidParameterError("evaluate: a plot circle applies to position matching, not to point IoU")
    predicted = tree_ids(cloud[field])
    if not positions:  # the cheap checks of the reference before any height is computed
        ref_cloud = io.read(reference)
        if not same_crs(ref_cloud.header, cloud.header):
            raise InputError(f"{reference}: the reference is in another CRS than the prediction")
        ref_ids = tree_ids(ref_cloud[reference_field])
        same = pair_points(cloud, ref_cloud, str(reference), labels=(predicted, ref_ids))
    # the positions a run's tree table gives: crown centroids on airborne data, stems on dense data
    pred = tree_table(cloud.xyz, _tree_heights(cloud), predicted, airborne=survey([cloud]).airborne)
    if positions:
        return _match_lists(pred, read_positions(reference), max_distance, max_height_diff, plot)
    pred_xy = np.column_stack([pred["x"], pred["y"]])
    result = match_instances(predicted, ref_ids[same], min_iou=min_iou)
    ref_table = tree_table(ref_cloud.xyz, _tree_heights(ref_cloud), ref_ids, airborne=survey([ref_cloud]).airborne)
    ref_xy = np.column_stack([ref_table["x"], ref_table["y"]])
    # pairs hold tree ids; table rows are in increasing id order
    pred_rows = np.searchsorted(pred["treeID"], result["pairs"][:, 0])
    ref_rows = np.searchsorted(ref_table["treeID"], result["pairs"][:, 1])
    return _report("instances", result, pred_xy, ref_xy, pred_rows, ref_rows)


def evaluate_tree_list(prediction, reference, *, max_distance: float = 2.0, max_height_diff: float | None = 3.0,
                       plot: tuple[float, float, float] | None = None) -> dict:
    """Score a list of trees (a CSV, :func:`is_tree_list`) against a reference list of stem positions.

    The lists are matched as :func:`evaluate_cloud` matches positions; `plot` (centre x, centre y, radius)
    leaves out the trees of either list outside that circle, as a fixed-area field plot counts them.
    """
    return _match_lists(read_positions(prediction), read_positions(reference), max_distance, max_height_diff, plot)


def _match_lists(pred: dict, ref: dict, max_distance, max_height_diff, plot) -> dict:
    pred_xy, ref_xy = (np.column_stack([t["x"], t["y"]]) for t in (pred, ref))
    pred_h, ref_h = pred.get("height"), ref.get("height")
    extra = {}
    if plot is not None:
        cx, cy, radius = plot
        if not (np.isfinite([cx, cy]).all() and np.isfinite(radius) and radius > 0):
            raise InvalidParameterError(f"evaluate: the plot needs a finite centre and a radius > 0, got {plot}")
        inside = [np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) <= radius for xy in (pred_xy, ref_xy)]
        extra = {"plot_radius": float(radius), "n_pred_outside": int((~inside[0]).sum()),
                 "n_ref_outside": int((~inside[1]).sum())}
        pred_xy, ref_xy = pred_xy[inside[0]], ref_xy[inside[1]]
        pred_h = None if pred_h is None else pred_h[inside[0]]
        ref_h = None if ref_h is None else ref_h[inside[1]]
    result = match_positions(pred_xy, pred_h, ref_xy, ref_h, max_distance=max_distance,
                             max_height_diff=max_height_diff)
    result.update(extra)
    return _report("positions", result, pred_xy, ref_xy, result["pairs"][:, 0], result["pairs"][:, 1])


def _report(method: str, result: dict, pred_xy, ref_xy, pred_rows, ref_rows) -> dict:
    matched_pred = np.zeros(len(pred_xy), bool)
    matched_pred[pred_rows] = True
    matched_ref = np.zeros(len(ref_xy), bool)
    matched_ref[ref_rows] = True
    scalars = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in result.items()
               if isinstance(v, (int, float, np.generic))}
    return {"table": {"method": method, **scalars}, "matched_xy": ref_xy[matched_ref],
            "missed_xy": ref_xy[~matched_ref], "false_xy": pred_xy[~matched_pred]}
