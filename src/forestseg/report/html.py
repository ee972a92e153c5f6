"""The self-contained HTML pages: an interactive 3D point viewer and the one-page run report.

The pages are single files with no external resource at all: figures are embedded PNGs, the viewer's
points are embedded base64 float32 arrays drawn by a small hand-written JavaScript renderer on a 2D
``<canvas>`` (no WebGL needed; ``viewer.js``), and a Content-Security-Policy forbids any network access.
They work from ``file://``, offline. The script and the style sheets (``viewer.js``, ``viewer.css``,
``report.css``) are package data next to this module, inlined into every page. Colours are defined here
once (:data:`RAMP`, :func:`category_rgb`) and given to the script as data.
"""
from __future__ import annotations

import base64
import datetime
import functools
import html
import importlib.resources
import io as _io
import json
import math
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..core.outputs import atomic_path
from ..core.errors import InputError, InvalidParameterError, MissingDimensionError
from ..core.version import __version__
from ..gis.geotiff import NODATA
from ..layers.vegetation import PROFILE_DPI, profile_figure

__all__ = ["viewer_html", "write_viewer", "write_report", "viewer_payload", "category_rgb", "RAMP", "CSP"]

#: Content-Security-Policy of every page: nothing may be fetched; inline script/style and data: images only.
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'"


@functools.lru_cache(maxsize=None)
def _asset(name: str) -> str:
    """A file of the package data beside this module (the viewer script, the style sheets)."""
    return importlib.resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


_ID_LIKE = re.compile(r"(id|class|classification|layer|label|segment|cluster|instance|species)$", re.I)


def _is_categorical(name: str, values: np.ndarray) -> bool:
    if values.dtype.kind == "b":
        return True
    if values.dtype.kind not in "iu":
        return False
    return bool(_ID_LIKE.search(name)) or len(np.unique(values[: 200_000])) <= 32


#: The continuous colour ramp (viridis stops, 0-255) of the viewer; the JavaScript gets it as data.
RAMP = ((68, 1, 84), (71, 45, 123), (59, 82, 139), (44, 114, 142), (33, 145, 140), (40, 174, 128),
        (94, 201, 98), (173, 220, 48), (253, 231, 37))


def category_rgb(values: np.ndarray, id_like: bool = True) -> np.ndarray:
    """The one categorical palette (golden-ratio hues) as (n, 3) floats in [0, 1]; 0 is grey for id
    fields. The figures use it, and the viewer gets each category's colour from it as data."""
    v = np.asarray(values, dtype=np.float64)
    hue = np.mod(v * 0.618033988749895 + 0.13, 1.0)
    light = np.where(np.mod(v, 2) == 0, 0.50, 0.62)
    sat = 0.72
    c = (1 - np.abs(2 * light - 1)) * sat
    hp = hue * 6.0
    x = c * (1 - np.abs(np.mod(hp, 2) - 1))
    zero = np.zeros_like(c)
    sector = np.floor(hp).astype(int) % 6
    table = [(c, x, zero), (x, c, zero), (zero, c, x), (zero, x, c), (x, zero, c), (c, zero, x)]
    rgb = np.zeros((len(v), 3))
    for s, (r, g, b) in enumerate(table):
        m = sector == s
        rgb[m] = np.column_stack([r[m], g[m], b[m]])
    rgb += (light - c / 2)[:, None]
    if id_like:
        rgb[v == 0] = (0.62, 0.64, 0.68)
    return np.clip(rgb, 0, 1)


# ========================================================================================== viewer
def _b64(values: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(values, dtype="<f4").tobytes()).decode("ascii")


def viewer_payload(xyz, fields: Mapping[str, np.ndarray], max_points: int, seed: int, color_by: str | None,
                   max_bytes: int | None = None):
    """The viewer's data: at most `max_points` points drawn with `seed`, and at most `max_bytes` of embedded
    point data (base64 float32 coordinates and fields) when given. A categorical field's legend counts the
    values of all the points, not of the sample."""
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"viewer: coordinates must have shape (n, 3), got {xyz.shape}")
    n = len(xyz)
    fields = {str(k): np.asarray(v) for k, v in fields.items()}
    for name, values in fields.items():
        if values.shape != (n,):
            raise InputError(f"viewer: field {name!r} has shape {values.shape} for {n} points")
    if color_by is not None and color_by not in fields:
        raise MissingDimensionError(f"viewer: no field {color_by!r} to colour by (fields: {', '.join(fields)})")
    max_points = int(max_points)
    if max_points < 1:
        raise InvalidParameterError(f"viewer: max_points must be an integer >= 1, got {max_points!r}")
    if max_bytes is not None:  # 4 bytes per value, 4/3 for base64
        arrays = 1 + sum(v.dtype.kind in "biuf" for v in fields.values())
        per_point = 4 * (arrays + 2) * 4 / 3
        max_points = max(1, min(max_points, int((max_bytes - 4 * arrays) // per_point)))  # 4: base64 padding
    if n > max_points:
        index = np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))
    else:
        index = np.arange(n)
    pts = xyz[index]
    if len(pts):  # a robust extent, so that a few far outliers do not shrink the plot to a dot
        lo, hi = np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)
    else:
        lo = hi = np.zeros(3)
    centre = (lo + hi) / 2.0
    radius = float(max(np.linalg.norm(hi - lo) / 2.0 * 1.05, 1e-6))
    out_fields = []
    for name, values in fields.items():
        sub = values[index]
        if sub.dtype.kind not in "biuf":
            continue
        finite = sub[np.isfinite(sub.astype(np.float64))] if len(sub) else sub
        item = {"name": name, "kind": "category" if _is_categorical(name, sub) else "continuous",
                "idLike": bool(_ID_LIKE.search(name)), "data": _b64(sub.astype(np.float64))}
        if item["kind"] == "category":
            cats, counts = np.unique(values, return_counts=True)  # every point's, not the sample's
            item["categories"] = cats[np.argsort(-counts, kind="stable")][:24].astype(float).tolist()
            item["nCategories"] = int(len(cats))
            rgb = np.rint(category_rgb(cats, bool(_ID_LIKE.search(name))) * 255).astype(np.uint8)
            item["palette"] = _b64(cats.astype(np.float64))  # category values, as the points' data
            item["paletteRGB"] = base64.b64encode(rgb.tobytes()).decode("ascii")
        if len(finite):
            lo_v, hi_v = np.percentile(finite.astype(np.float64), [2, 98]) if item["kind"] == "continuous" else \
                (float(finite.min()), float(finite.max()))
            if hi_v <= lo_v:
                lo_v, hi_v = float(finite.min()), float(finite.max()) + 1e-9
            item["lo"], item["hi"] = float(lo_v), float(hi_v)
        else:
            item["lo"], item["hi"] = 0.0, 1.0
        out_fields.append(item)
    names = [f["name"] for f in out_fields]
    if color_by is None:
        color_by = next((c for c in ("treeID", "layer", "HeightAboveGround", "z") if c in names),
                        names[0] if names else None)
    return {"xyz": _b64(pts - centre), "n": int(len(pts)), "total": int(n), "radius": radius,
            "centre": centre.tolist(), "fields": out_fields, "colorBy": color_by, "ramp": [list(c) for c in RAMP]}





def _json_script(payload) -> str:
    text = json.dumps(payload, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _viewer_block(payload, height: str) -> str:
    return (f'<div class="fsv"><div class="fsv-bar"><label>colour by <select class="fsv-field"></select></label>'
            '<label>point size <select class="fsv-size"><option value="1">1</option>'
            '<option value="2" selected>2</option><option value="3">3</option><option value="4">4</option>'
            '</select></label><span><button type="button" data-view="persp">3D</button> '
            '<button type="button" data-view="top">top</button> <button type="button" data-view="side">side'
            '</button></span><span class="fsv-info"></span></div>'
            f'<canvas style="height:{height}"></canvas><div class="fsv-legend"></div>'
            '<div class="fsv-help">drag: rotate · shift-drag: pan · wheel: zoom · double-click: reset</div>'
            f'<script type="application/json" class="fsv-data">{_json_script(payload)}</script></div>')


def _page(title: str, body: str, css: str) -> str:
    return "".join(_page_parts(title, [body], css))


def _page_parts(title: str, body: list, css: str) -> list:
    """The page as a list of strings, so that a large one is written piece by piece, never joined."""
    return ["<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{html.escape(title)}</title><style>{css}{_asset('viewer.css')}</style></head>\n<body>",
            *body, f"<script>{_asset('viewer.js')}</script></body></html>\n"]


def viewer_html(xyz: np.ndarray, fields: Mapping[str, np.ndarray], title: str = "forestseg point viewer",
                max_points: int = 200_000, seed: int = 0, color_by: str | None = None) -> str:
    """A self-contained HTML page with an interactive 3D view of the points.

    Parameters
    ----------
    xyz : (n, 3) array
    fields : dict of str -> (n,) numeric array
        Fields to colour by. Integer fields named like ids or classes (``treeID``, ``layer``,
        ``classification``...) or with <= 32 distinct values get a categorical palette (0 grey for ids);
        the others a continuous colour map over their 2-98 % range.
    title : str
    max_points : int, default=200000
        At most this many points, drawn uniformly without replacement with `seed` (deterministic).
    seed : int, default=0
    color_by : str, optional
        Initial field; default ``treeID``, ``layer``, ``HeightAboveGround`` or ``z``, the first present.

    Coordinates are centred and embedded as base64 float32; nothing is loaded from anywhere.
    """
    payload = viewer_payload(xyz, fields, max_points, seed, color_by)
    css = ("html,body{margin:0;height:100%;background:#10141b;color:#e6e9ef;font:14px system-ui,sans-serif}"
           "h1{font-size:17px;font-weight:600;margin:0;padding:10px 14px}")
    body = f"<h1>{html.escape(title)}</h1>" + _viewer_block(payload, "calc(100vh - 100px)")
    return _page(title, body, css)


def _cloud_fields(cloud) -> dict[str, np.ndarray]:
    fields = {name: np.asarray(v) for name, v in cloud.attrs.items()
              if np.asarray(v).ndim == 1 and np.asarray(v).dtype.kind in "biuf"}
    fields["z"] = cloud.xyz[:, 2]
    return fields


def write_viewer(cloud, path, color_by: str | None = None, *, title: str | None = None,
                 max_points: int = 200_000, seed: int = 0) -> Path:
    """Write :func:`viewer_html` for a PointCloud: its numeric fields plus ``z`` can colour the points.

    An unknown `color_by` raises :class:`~forestseg.core.errors.MissingDimensionError` listing the fields.
    """
    fields = _cloud_fields(cloud)
    if color_by is not None and color_by not in fields:
        raise MissingDimensionError(f"viewer: no field {color_by!r} to colour by (fields: {', '.join(fields)})")
    page = viewer_html(cloud.xyz, fields, title or f"forestseg · {Path(str(cloud.source)).name}",
                       max_points=max_points, seed=seed, color_by=color_by)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path


# ========================================================================================== report


def _esc(value) -> str:
    return html.escape(str(value))


def _num(value, digits: int = 3) -> str:
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}"
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) >= 1e6 or abs(v) < 10 ** -digits):
            return f"{v:.{digits}g}"
        return f"{v:,.{digits}f}".rstrip("0").rstrip(".") if v != int(v) else f"{v:,.0f}"
    return str(value)


def _flatten(d: Mapping, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.extend(_flatten(value, name + "."))
        else:
            out.append((name, value))
    return out


def _cell_value(value) -> tuple[str, bool]:
    if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)):
        return _num(value), True
    if isinstance(value, (list, tuple)):
        return ", ".join(_num(v) if isinstance(v, (int, float, np.number)) else str(v) for v in value), False
    if isinstance(value, np.ndarray):
        return np.array2string(value, precision=3, threshold=12), False
    return str(value), False


def _kv_table(d: Mapping | None, unit: str = "") -> str:
    if not d:
        return '<p class="muted">none</p>'
    rows = []
    for key, value in _flatten(d):
        text, numeric = _cell_value(value)
        if unit and numeric:
            text += f" {unit}"
        rows.append(f'<tr><td>{_esc(key)}</td><td{" class=num" if numeric else ""}>{_esc(text)}</td></tr>')
    return f'<table class="kv">{"".join(rows)}</table>'


def _columns_table(table: Mapping[str, np.ndarray], max_rows: int = 2000, digits: Mapping | None = None) -> str:
    """An HTML table of columns; floats with 2 decimals, or `digits` [column] of them."""
    names = list(table)
    if not names:
        return ""
    n = len(np.asarray(table[names[0]]))
    head = "".join(f"<th>{_esc(k)}</th>" for k in names)
    cols = [np.asarray(table[k]) for k in names]
    places = [int((digits or {}).get(k, 2)) for k in names]
    body = []
    for i in range(min(n, max_rows)):
        cells = []
        for c, d in zip(cols, places):
            v = c[i]
            if c.dtype.kind == "f":
                cells.append(f'<td class="num">{float(v):.{d}f}</td>' if math.isfinite(float(v)) else "<td></td>")
            elif c.dtype.kind in "iub":
                cells.append(f'<td class="num">{int(v)}</td>')
            else:
                cells.append(f"<td>{_esc(v)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    more = f'<p class="muted">first {max_rows} of {n} rows</p>' if n > max_rows else ""
    return f'<div class="scroll"><table><tr>{head}</tr>{"".join(body)}</table></div>{more}'


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _img(fig, caption: str = "", dpi: int = 100) -> str:
    buf = _io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    return _png(buf.getvalue(), int(round(fig.get_figwidth() * dpi)), caption)


def _png(png: bytes, width: int, caption: str = "") -> str:
    """A PNG shown `width` pixels wide."""
    data = base64.b64encode(png).decode("ascii")
    cap = f"<figcaption>{_esc(caption)}</figcaption>" if caption else ""
    return (f'<figure><img alt="{_esc(caption or "figure")}" style="width:{width}px" '
            f'src="data:image/png;base64,{data}">{cap}</figure>')


def _plain_axes(ax):
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.tick_params(labelsize=8)
    for label in ax.get_xticklabels():
        label.set_rotation(0)


def _chm_background(ax, chm, fig, alpha: float = 1.0):
    grid, xmin, ymax, cell = chm
    grid = np.asarray(grid, dtype=np.float64)
    grid = np.where(np.isfinite(grid) & (grid > NODATA + 1), grid, np.nan)
    rows, cols = grid.shape
    finite = grid[np.isfinite(grid)]
    vmax = float(np.percentile(finite, 99.5)) if len(finite) else 1.0  # outliers do not wash out the map
    image = ax.imshow(grid, extent=(xmin, xmin + cols * cell, ymax - rows * cell, ymax), cmap="Greys",
                      interpolation="nearest", origin="upper", vmin=0.0, vmax=max(vmax, 1e-6) * 1.25, alpha=alpha)
    bar = fig.colorbar(image, ax=ax, shrink=0.75, pad=0.01)
    bar.set_label("canopy height [m]", fontsize=8)
    bar.ax.tick_params(labelsize=8)


def map_size(extent_w: float, extent_h: float, long_side: float, bar: float = 1.3) -> tuple[float, float]:
    """Figure inches of a map of `extent_w` x `extent_h` m whose long side is `long_side` inches: the true
    aspect, so a 200 x 1060 m strip is a tall narrow map, not a square one squeezing it."""
    ratio = extent_h / max(extent_w, 1e-9)
    if ratio >= 1:
        return float(np.clip(long_side / ratio, 2.2, long_side)) + bar, long_side
    return long_side + bar, float(np.clip(long_side * ratio, 2.2, long_side)) + 0.6


def map_layout(chm) -> str:
    """"side" (maps side by side: a square plot or a north-south strip) or "stacked" (an east-west strip)."""
    grid = np.asarray(chm[0])
    return "stacked" if grid.shape[1] >= 1.6 * grid.shape[0] else "side"


def _marker_size(n: int) -> float:
    return 16.0 if n <= 200 else 5.0 if n <= 2000 else 1.5


def _crown_map(chm, cells, trees, crowns, long_side: float) -> str:
    """The crowns as the CHM cells each tree holds, neighbouring crowns in different colours, over the grey
    CHM; stem positions (dots) and apexes (+)."""
    from .maps import crown_image

    grid, xmin, ymax, cell = chm
    rows, cols = np.shape(grid)
    extent = (xmin, xmin + cols * cell, ymax - rows * cell, ymax)
    fig = _figure(*map_size(cols * cell, rows * cell, long_side))
    ax = fig.subplots()
    chm_values = np.where(np.asarray(grid, np.float64) > NODATA + 1, grid, np.nan)
    if cells is not None:
        ax.imshow(crown_image(np.asarray(cells), chm_values), extent=extent, interpolation="nearest",
                  origin="upper")
        caption = ("Crowns: each CHM cell coloured by the tree that holds it (neighbouring crowns in different "
                   "colours, shaded by height: tops lighter, darker edges); cells of no tree show the CHM in grey "
                   "(darker: taller); stem positions (dots), apexes (+).")
    else:
        _chm_background(ax, chm, fig)
        caption = "Canopy height model (darker: taller)."
        if crowns:
            from matplotlib.collections import PolyCollection

            ax.add_collection(PolyCollection([np.asarray(r) for r in crowns.values()], facecolors="none",
                                             edgecolors="#2f6f4f", linewidths=0.8))
            caption = "Crown outlines (convex hulls) over the canopy height model (darker: taller)."
    n = len(np.asarray(trees.get("treeID", []))) if trees is not None else 0
    if n:
        size = _marker_size(n)
        ax.scatter(trees["x"], trees["y"], s=size, c="black", edgecolors="white" if n <= 2000 else "none",
                   linewidths=0.4, zorder=3)  # thousands of trees: the crowns, not white rings, fill the map
        if "apex_x" in trees and "apex_y" in trees and n <= 2000:
            ax.scatter(trees["apex_x"], trees["apex_y"], s=size, marker="+", c="white", linewidths=0.7, zorder=4)
        if n <= 80:
            for t, x, y in zip(np.asarray(trees["treeID"]).tolist(), np.asarray(trees["x"]).tolist(),
                               np.asarray(trees["y"]).tolist()):
                ax.annotate(str(t), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=6.5, zorder=5,
                            color="#102030")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    _plain_axes(ax)
    ax.set_title(f"{n:,} tree crowns" if cells is not None else "Canopy height model", fontsize=10)
    return _img(fig, caption)


def _dtm_map(dtm, long_side: float) -> str:
    """The DTM as a hillshade with its elevations tinted: pits, spikes and terraces of a wrong ground show."""
    from .maps import hillshade

    grid, xmin, ymax, cell = dtm
    grid = np.where(np.asarray(grid, np.float64) > NODATA + 1, grid, np.nan)
    rows, cols = grid.shape
    extent = (xmin, xmin + cols * cell, ymax - rows * cell, ymax)
    fig = _figure(*map_size(cols * cell, rows * cell, long_side))
    ax = fig.subplots()
    ax.imshow(hillshade(grid, cell), extent=extent, cmap="gray", vmin=0, vmax=1, interpolation="nearest",
              origin="upper")
    image = ax.imshow(grid, extent=extent, cmap="terrain", alpha=0.25, interpolation="nearest", origin="upper")
    bar = fig.colorbar(image, ax=ax, shrink=0.75, pad=0.01)
    bar.set_label("ground elevation [m]", fontsize=8)
    bar.ax.tick_params(labelsize=8)
    _plain_axes(ax)
    finite = grid[np.isfinite(grid)]
    relief = f" (relief {np.ptp(finite):.1f} m)" if len(finite) else ""
    ax.set_title(f"Ground model{relief}", fontsize=10)
    return _img(fig, "DTM hillshade (light from the north-west), tinted by elevation: the ground should look "
                     "like terrain, without pits, spikes or steps.")


def _profile_strip(profile, dtm) -> str:
    """A thin slice through the plot's middle along its long axis, points coloured by class, with the ground
    model's line: points under the line or a line through the canopy show a wrong ground."""
    from .maps import CLASS_COLOURS, ground_line

    spec = profile["slice"]
    xyz, cls = np.asarray(profile["xyz"], np.float64), np.asarray(profile["class"])
    along = xyz[:, spec["axis"]]
    fig = _figure(11.5, 3.4)
    ax = fig.subplots()
    for code, (label, colour) in CLASS_COLOURS.items():
        mine = cls == code
        if mine.any():
            ax.scatter(along[mine], xyz[mine, 2], s=2.5 if code == 2 else 1.2, c=colour, linewidths=0,
                       label=f"{label}: {mine.sum():,}", rasterized=True)
    other = ~np.isin(cls, list(CLASS_COLOURS))
    if other.any():
        codes = ", ".join(str(int(c)) for c in np.unique(cls[other])[:6])
        ax.scatter(along[other], xyz[other, 2], s=1.2, c="#c0c4ca", linewidths=0,
                   label=f"classes {codes}: {other.sum():,}", rasterized=True)
    if dtm is not None:
        s, z = ground_line(dtm, spec)
        ax.plot(s, z, color="black", lw=1.0, label="ground model (DTM)")
    names = "xy"
    ax.set_xlabel(f"{names[spec['axis']]} [m]", fontsize=9)
    ax.set_ylabel("z [m]", fontsize=9)
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=8)
    ax.grid(alpha=0.25)
    ax.legend(fontsize=7, markerscale=5, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    ax.set_title(f"Side profile: the {spec['width']:.3g} m slice at {names[1 - spec['axis']]} = {spec['at']:.1f} m, "
                 f"along {names[spec['axis']]} (vertical scale exaggerated)", fontsize=10)
    return _img(fig)


def _histograms(trees) -> str:
    dbh = np.asarray(trees.get("dbh", []), dtype=np.float64)
    panels = [p for p in (("dbh", "DBH [cm]", 100.0, 5.0), ("height", "tree height [m]", 1.0, 2.0))
              if p[0] != "dbh" or np.isfinite(dbh).any()]  # no DBH (airborne): the note below says so
    fig = _figure(4.8, 2.7 * len(panels))
    axes = np.atleast_1d(fig.subplots(len(panels), 1))
    for ax, (key, label, scale, width) in zip(axes, panels):
        values = np.asarray(trees.get(key, []), dtype=np.float64) * scale
        values = values[np.isfinite(values)]
        if len(values):
            bins = np.arange(0.0, np.floor(values.max() / width) * width + 2 * width, width)
            ax.hist(values, bins=bins, color="#3d8a5f", edgecolor="white")
            ax.axvline(np.median(values), color="#b5462f", lw=1.2, ls="--", label=f"median {np.median(values):.1f}")
            ax.legend(fontsize=8)
            ax.set_title(f"{len(values):,} trees", fontsize=9)
        else:
            why = "no DBH measured (no stem ring seen at 1.3 m:\nairborne data)" if key == "dbh" else "no trees"
            ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, color="grey", fontsize=9)
        ax.set_xlabel(label, fontsize=9)
        ax.set_ylabel("trees", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    if len(panels) == 2:
        return _img(fig, "DBH in 5 cm classes and height in 2 m classes.")
    return _img(fig, "Height in 2 m classes. No DBH was measured: no stem ring is seen at 1.3 m (airborne data).")


def _loss_figure(loss) -> str:
    values = np.asarray(loss, dtype=np.float64)
    fig = _figure(6.0, 3.0)
    ax = fig.subplots()
    ax.plot(np.arange(1, len(values) + 1), values, color="#2f6f9f", lw=1.4)
    if np.all(values[np.isfinite(values)] > 0) and np.nanmax(values) / max(np.nanmin(values), 1e-300) > 20:
        ax.set_yscale("log")
    ax.set_xlabel("epoch", fontsize=9)
    ax.set_ylabel("loss", fontsize=9)
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=8)
    ax.set_title(f"Autoencoder training loss (final {values[-1]:.4g})", fontsize=10)
    return _img(fig)


def _evaluation_map(evaluation, chm) -> str | None:
    keys = ("matched_xy", "missed_xy", "false_xy")
    if not any(evaluation.get(k) is not None and len(evaluation.get(k)) for k in keys):
        return None
    fig = _figure(7.0, 6.4)
    ax = fig.subplots()
    if chm is not None:
        _chm_background(ax, chm, fig, alpha=0.45)
    styles = {"matched_xy": ("matched", "o", "#2e9e57"), "missed_xy": ("missed (false negative)", "x", "#d1352b"),
              "false_xy": ("false positive", "^", "#f09a1a")}
    for key in keys:
        pts = evaluation.get(key)
        if pts is None or not len(pts):
            continue
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        label, marker, colour = styles[key]
        edge = "black" if marker != "x" else None
        ax.scatter(pts[:, 0], pts[:, 1], marker=marker, s=60, c=colour, edgecolors=edge, linewidths=0.8 if edge
                   else 2.2, label=f"{label}: {len(pts)}", zorder=3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=8, frameon=False)
    _plain_axes(ax)
    ax.set_title("Detection against the reference trees", fontsize=10)
    return _img(fig)


def _section(sid: str, title: str, content: str | None) -> str:
    body = content if content else '<p class="muted">not computed</p>'
    return f'<section id="{sid}"><h2>{_esc(title)}</h2>{body}</section>'


def _inputs_html(inputs) -> str:
    if not inputs:
        return '<p class="muted">none</p>'
    if isinstance(inputs, Mapping):
        return _kv_table(inputs)
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    return "<table>" + "".join(f"<tr><td>{_esc(p)}</td></tr>" for p in inputs) + "</table>"


#: The stand card's figures: stand.csv's column -> (label, unit, digits).
STAND_CARD = {"area_ha": ("area", "ha", 2), "trees": ("trees", "", 0), "stems_per_ha": ("stems", "/ha", 0),
              "basal_area_m2_per_ha": ("basal area", "m²/ha", 1), "mean_height_m": ("mean height", "m", 1),
              "top_height_m": ("top height", "m", 1), "max_height_m": ("tallest tree", "m", 1),
              "mean_dbh_cm": ("mean DBH", "cm", 1), "canopy_cover_percent": ("canopy cover", "%", 0)}


def _stand_card(stand: Mapping, facts: Mapping | None) -> str:
    cards = []
    for key, (label, unit, digits) in STAND_CARD.items():
        if key not in stand:
            continue
        value = stand[key]
        finite = isinstance(value, (int, float, np.number)) and math.isfinite(float(value))
        if key == "area_ha" and finite and float(value) < 1:
            digits = 3  # a small plot: 0.010 ha, not 0.01
        text = f"{float(value):,.{digits}f}" if finite else "–"
        note = ""
        if key == "basal_area_m2_per_ha":
            with_dbh = int(stand.get("trees_with_dbh", 0))
            note = f"from the {with_dbh:,} trees with a DBH" if with_dbh else "no DBH measured"
        if key == "top_height_m":
            note = "100 tallest trees per ha"
        if key == "canopy_cover_percent":
            note = "CHM cells above 2 m"
        shown_unit = f"<small> {_esc(unit)}</small>" if finite and unit else ""
        cards.append(f'<div class="stat"><div class="v">{_esc(text)}{shown_unit}</div>'
                     f'<div class="k">{_esc(label)}</div>' + (f'<div class="n">{_esc(note)}</div>' if note else "")
                     + "</div>")
    pills = "".join(f'<span class="pill">{_esc(k)}: {_esc(v)}</span>' for k, v in (facts or {}).items())
    return (f'<div class="stats">{"".join(cards)}</div>' + (f"<p>{pills}</p>" if pills else "") +
            '<p class="muted">stand.csv holds these values, stand_classes.csv the DBH and height classes.</p>')


#: The tree table's columns in the report: table key -> (heading, scale, decimals: lengths to the cm).
TREE_COLUMNS = {"treeID": ("tree", 1, 0), "x": ("x [m]", 1, 2), "y": ("y [m]", 1, 2), "height": ("height [m]", 1, 2),
                "dbh": ("DBH [cm]", 100, 0), "crown_base_height": ("crown base [m]", 1, 2),
                "crown_area": ("crown area [m²]", 1, 1), "n_points": ("points", 1, 0)}


def _tree_rows(trees, rows: int = 25) -> str:
    """The first `rows` trees, tallest first, with units in the headings (all of them are in trees.csv)."""
    n = len(np.asarray(trees.get("treeID", [])))
    order = np.argsort(-np.nan_to_num(np.asarray(trees.get("height", np.zeros(n)), np.float64), nan=-1.0),
                       kind="stable")[:rows]
    shown, digits = {}, {}
    for key, (heading, scale, places) in TREE_COLUMNS.items():
        if key in trees:
            values = np.asarray(trees[key])[order]
            shown[heading] = values * scale if values.dtype.kind == "f" else values
            digits[heading] = places
    more = f'<p class="muted">the {len(order)} tallest of {n:,} trees; every tree is in trees.csv and trees.gpkg</p>'
    return _columns_table(shown, digits=digits) + more


def _params_text(params: Mapping) -> str:
    """The parameters as ``section.key = value`` lines, folded (they are in config.toml too)."""
    lines = []
    for key, value in _flatten(params):
        text, _ = _cell_value(value)
        lines.append(f"{key} = {text}")
    return (f"<details><summary>Parameters ({len(lines)}, as in config.toml)</summary>"
            f'<pre class="params">{_esc(chr(10).join(lines))}</pre></details>')


VIEW_BYTES = 6_000_000  # the report's 3D sample: at most this many bytes of embedded point data


def write_report(path, *, title: str = "forestseg report", inputs=None, params: Mapping | None = None,
                 timings: Mapping | None = None, counts: Mapping | None = None, chm=None, trees=None,
                 crowns=None, layers_result=None, loss_curve: Sequence[float] | None = None,
                 evaluation: Mapping | None = None, cloud_view=None, max_points: int = 150_000,
                 seed: int = 0, stand: Mapping | None = None, facts: Mapping | None = None, dtm=None,
                 crown_cells=None, profile: Mapping | None = None, max_bytes: int = VIEW_BYTES,
                 profile_png: bytes | None = None) -> Path:
    """Write the one-page, self-contained HTML report of a run: results first, settings last.

    Sections, in order: the stand (`stand`: stand.csv's row, with `facts`: where the ground came from, the
    platform, the detected layer borders...), the maps (crowns, ground), the trees (table, histograms), the
    vegetation layers, the 3D points, the evaluation and training (only when given), the run (inputs,
    counts, timings, the parameters folded).

    Parameters
    ----------
    path : str or Path
    title : str
    inputs : list of paths, or dict
        The input files (or a name -> value mapping).
    params, timings, counts : dict
        Resolved parameters (nested dicts become dotted names), step durations in seconds, counts (points,
        ground points, trees...).
    chm, dtm : (grid, xmin, ymax, cell), optional
        Canopy height and terrain models (north-up maps, :func:`chm_grid`, :func:`dtm_grid`).
    trees : dict of str -> array, optional
        Per-tree table (:func:`forestseg.trees.tree_table`: treeID, x, y, apex_x, apex_y, height, dbh...).
    crown_cells : (rows, cols) int array, optional
        The tree id holding each CHM cell (:func:`forestseg.grid.raster.crown_cells`), the crown map;
        without it, `crowns` (polygons) are outlined over the CHM.
    profile : dict, optional
        The side profile strip: ``slice`` (:func:`forestseg.report.maps.profile_slice`), ``xyz`` and
        ``class`` of the points in it.
    layers_result : LayersResult, optional
        Vegetation layers: height profiles with the layer borders (:func:`forestseg.layers.vegetation.profile_figure`).
    profile_png : bytes, optional
        That figure as ``profile.png`` holds it (:data:`~forestseg.layers.vegetation.PROFILE_DPI`), shown
        instead of drawing it again.
    loss_curve : list of float, optional
        The autoencoder's training loss per epoch (its section only when given).
    evaluation : dict, optional
        ``table`` (dict of metrics, may be nested) and optional ``matched_xy``, ``missed_xy``, ``false_xy``
        (n, 2) arrays of tree positions.
    cloud_view : (xyz, fields), optional
        Points and fields of the interactive 3D viewer (as :func:`viewer_html`).
    max_points, max_bytes, seed : int
        Subsampling of the viewer's points: at most `max_points` and at most `max_bytes` of point data.

    The page loads nothing from the network (CSP ``default-src 'none'``).
    """
    created = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts = [f"<header><h1>{_esc(title)}</h1><p>forestseg {_esc(__version__)} · {created}</p></header><main>"]

    if stand is not None:
        parts.append(_section("stand", "Stand", _stand_card(stand, facts)))

    maps = []
    if chm is not None:
        layout = map_layout(chm)
        long_side = 11.0 if layout == "stacked" else 7.0
        rows, cols = np.shape(chm[0])
        if max(rows, cols) >= 4 * min(rows, cols):
            long_side = 12.0
        figures = [_crown_map(chm, crown_cells, trees, crowns, long_side)]
        if dtm is not None and np.isfinite(np.asarray(dtm[0], np.float64)).any():
            figures.append(_dtm_map(dtm, long_side))
        cls = "two" if layout == "side" and len(figures) == 2 else "stack"
        maps.append(f'<div class="{cls}">' + "".join(f"<div>{f}</div>" for f in figures) + "</div>")
    if profile is not None and len(np.asarray(profile.get("xyz", []))):
        maps.append(_profile_strip(profile, dtm))
    parts.append(_section("maps", "Crowns and ground", "".join(maps) or None))

    n_trees = len(np.asarray(trees.get("treeID", []))) if trees is not None else 0
    if n_trees:
        content = f'<div class="two"><div>{_tree_rows(trees)}</div><div>{_histograms(trees)}</div></div>'
        parts.append(_section("trees", "Trees", content))
    else:
        parts.append(_section("trees", "Trees", '<p class="muted">no trees found</p>' if trees is not None else None))

    if layers_result is not None:
        caption = "Height profiles of the metrics; solid: fixed borders, dashed: detected borders."
        if profile_png is not None:  # PNG's IHDR: the width in pixels, big-endian, at bytes 16-20
            content = _png(profile_png, round(int.from_bytes(profile_png[16:20], "big") * 90 / PROFILE_DPI), caption)
        else:
            content = _img(profile_figure(layers_result), caption, dpi=90)
        fixed = ", ".join(f"{b:g} m" for b in layers_result.borders_fixed)
        found = ", ".join(f"{b:.2f} m" for b in layers_result.borders_detected) or "none"
        content = f'<p><span class="pill">detected borders: {_esc(found)}</span><span class="pill">' \
                  f"fixed borders: {_esc(fixed)}</span></p>" + content
        if layers_result.layers:
            content += f"<h3>Layers</h3>{_columns_table(layers_result.layers)}"
        parts.append(_section("layers", "Vegetation layers", content))
    else:
        parts.append(_section("layers", "Vegetation layers", None))

    if cloud_view is not None:
        xyz, fields = cloud_view
        payload = viewer_payload(xyz, fields, max_points, seed, None, max_bytes=max_bytes)
        parts.append(_section("viewer", "3D point cloud", _viewer_block(payload, "620px")))

    if evaluation:
        table = evaluation.get("table") or {}
        figure = _evaluation_map(evaluation, chm)
        content = f'<div class="two"><div>{figure}</div><div>{_kv_table(table)}</div></div>' if figure \
            else _kv_table(table)
        parts.append(_section("evaluation", "Evaluation", content))

    if loss_curve is not None and len(loss_curve):
        parts.append(_section("training", "Autoencoder training", _loss_figure(loss_curve)))

    total = sum(float(v) for v in (timings or {}).values() if isinstance(v, (int, float, np.number)))
    timings_rows = dict(timings or {})
    if timings_rows:
        timings_rows["total"] = total
    parts.append('<section id="run"><h2>Run</h2><div class="grid">'
                 f"<div><h3>Inputs</h3>{_inputs_html(inputs)}</div>"
                 f"<div><h3>Counts</h3>{_kv_table(counts)}</div>"
                 f"<div><h3>Timings</h3>{_kv_table(timings_rows, 's')}</div></div>"
                 f"{_params_text(params) if params else ''}</section>")

    parts.append("<footer>Self-contained report: no external resources are loaded.</footer></main>")
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as handle:
        handle.writelines(_page_parts(title, parts, _asset("report.css")))
    return path
