"""Trees on the real airborne references: forestseg against the CHM methods a user would pick.

    PYTHONPATH=src python benchmarks/airborne_trees.py                    # every plot, every method (~10 min)
    PYTHONPATH=src python benchmarks/airborne_trees.py --methods forestseg skimage-watershed-3m
    PYTHONPATH=src python benchmarks/airborne_trees.py --sweep --set min_dynamic=0 --set window=3
    bash benchmarks/peers/setup.sh skimage                                # first, for the watershed rows

Data (../shared/data, or $FORESTSEG_SHARED_DATA):
  artemis-{LPine1,LPine3,LPine5,RPine,SMaple}  airborne lidar of five Canadian plots with a per-point tree
        reference (`itc_ref`, from terrestrial scans): FOR-instance IoU >= 0.5, one to one. Summary: mean F1.
  flanders-SA{1,2,3}  ALS of Flanders farmland, manual per-point element_id: its single trees (element_type 1)
        are the reference; a segment counts against precision only when most of its points are on them (the
        other woody elements are hedges, groups, lines). IoU >= 0.5. Summary: mean F1.
  neon-TEAK_043..052  NEON airborne clips of ten 40 x 40 m plots with the NEON field stem map: live stems in
        the two mapped 20 x 20 m quadrants; a tree is its apex (highest point), scored when >= 5 m above the
        ground and inside a mapped quadrant; one to one (Hungarian) within 3 m. Summary: micro F1 (TP, trees
        and stems summed over the plots).
The artemis plots are also scored as stem maps, as issue 18's held-out stem-map plot is: each reference tree's
apex (its highest point) and each tree found's, both of 10 m or more, one to one (Hungarian) within 3 m ("apex
F1", reported beside the IoU F1; not in the objective).
Every method gets the cloud without its reference fields; the heights of the scoring (apex heights) are
forestseg's (`segment_context`) for every method, and the peers get them as their heights above ground. The defaults
are chosen on the mean of the three summaries (artemis mean, flanders mean, NEON micro F1).

Methods: forestseg (`segment_trees(cloud)`, the default a user runs), forestseg-chm (`CHMSegmenter()`),
lmf-dalponte (lidR's `lmf(0.07 h + 3)` + `dalponte2016` as forestseg's CHM method runs them: LMF_DALPONTE), and
the scikit-image CHM watershed (benchmarks/peers): `skimage-watershed` (peak_local_max 2.5 m),
`skimage-watershed-vwin` (maxima in a disc of 0.07 h + 2 m), `skimage-watershed-3m` (a fixed 3 m disc); and
forestutils (PyPI; trees as connected groups of canopy cells): `forestutils` (its 0.1 m cells),
`forestutils-retuned` (cells of 10 x the point spacing, as its help advises).
Each row runs in a child process: wall time of the segmentation (forestseg: `segment_trees`, heights
included) and the child's peak memory.

--sweep: CHMSegmenter settings (--set KEY=VALUE, repeatable) in this process on contexts prepared once, one
line of per-plot F1 per setting; for choosing defaults on the mean over all plots.
"""
from __future__ import annotations

import argparse
import csv
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
sys.path.insert(0, str(HERE))

import _realdata as R  # noqa: E402

ARTEMIS = ("LPine1", "LPine3", "LPine5", "RPine", "SMaple")
NEON = tuple(f"TEAK_{i:03d}" for i in range(43, 53))
FLANDERS = ("SA1", "SA2", "SA3")
DATASETS = [f"artemis-{p}" for p in ARTEMIS] + [f"flanders-{p}" for p in FLANDERS] + [f"neon-{p}" for p in NEON]
METHODS = ["forestseg", "forestseg-chm", "lmf-dalponte", "skimage-watershed", "skimage-watershed-vwin",
           "skimage-watershed-3m", "forestutils", "forestutils-retuned"]
# lidR's locate_trees(lmf(ws = 0.07 h + 3)) and dalponte2016 (th_seed 0.45, th_cr 0.55, max_cr 14 m): forestseg's
# CHM method with its lidR-style settings, no saddle rule, no understorey cut, no minimum crown, no crown_reassign
LMF_DALPONTE = dict(window=None, smoothing=0.0, fill_passes=2, min_dynamic=0.0, relative_dynamic=0.0,
                    crowns="dalponte", crown_gap=False, min_crown_area=0.0, join_distance=0.0,
                    crown_reassign=False)

STEM_MAP_MIN_HEIGHT = 10.0  # the held-out stem-map plot's scorer: trees of 10 m or more, apex within 3 m
NEON_MIN_HEIGHT = 5.0  # stems of the map are >= 15 cm DBH: trees of 5 m and more are scored
NEON_MAX_DISTANCE = 3.0  # apex to mapped stem: a leaning crown's apex lies metres from its stem
NEON_QUADRANTS = {"21": (0, 0), "23": (1, 0), "39": (0, 1), "41": (1, 1)}  # subplot id -> (column, row)


def load(dataset: str):
    """(cloud without reference fields, reference): per-point ids (artemis) or a stem map dict (NEON)."""
    from forestseg import PointCloud, read

    kind, plot = dataset.split("-", 1)
    if kind == "artemis":
        cloud = read(str(R.SHARED / "artemis_als" / f"{plot}_als_veg.laz"))
        ref = np.asarray(cloud["itc_ref"]).astype(np.int64)
        ref[ref < 0] = 0
        attrs = {k: v for k, v in cloud.attrs.items() if k not in ("itc_ref", "VegCls")}
        return PointCloud(cloud.xyz, attrs, header=cloud.header, source=cloud.source), ref
    if kind == "flanders":  # vegetation points only, heights above their lowest points (real_trees.py)
        import real_trees

        cloud, ref, _ = real_trees._flanders(int(plot[2:]))
        return cloud, {"single_trees": ref}
    cloud = read(str(R.SHARED / "neon_teak" / f"{plot}.laz"))
    return cloud, neon_stems(plot)


def neon_stems(plot: str) -> dict:
    """The plot's box, its mapped quadrants and the live mapped stems inside them."""
    folder = R.SHARED / "neon_teak"
    with open(folder / "plots.csv") as f:
        box = next(r for r in csv.DictReader(f) if r["plot"] == plot)
    x0, y0, x1, y1 = (float(box[k]) for k in ("xmin", "ymin", "xmax", "ymax"))
    quads = [NEON_QUADRANTS[s.split("(")[0]] for s in box["sampled_subplots"].split(",")]
    with open(folder / "stems.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["plotID"] == plot and r["plantStatus"].startswith("Live")]
    xy = np.array([[float(r["itcEasting"]), float(r["itcNorthing"])] for r in rows]).reshape(-1, 2)
    inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    stems = {"origin": (x0, y0), "quadrants": quads}
    stems["xy"] = xy[inside & _in_quadrants(xy, stems)]
    return stems


def _in_quadrants(xy, stems) -> np.ndarray:
    q = np.floor((xy - np.asarray(stems["origin"])) / 20.0).astype(np.int64)
    return np.any([(q[:, 0] == i) & (q[:, 1] == j) for i, j in stems["quadrants"]], axis=0) if len(xy) else \
        np.zeros(0, dtype=bool)


def score(pred: np.ndarray, ref, xyz: np.ndarray, hag: np.ndarray) -> dict:
    from forestseg.evaluation import match_instances, match_positions

    ids, inv = np.unique(pred, return_inverse=True)
    row = {"trees": int((ids > 0).sum())}
    single_trees = isinstance(ref, dict) and "single_trees" in ref
    if single_trees:
        # the reference holds the single trees of the farmland only (hedges, groups and woody edges are other
        # elements): a segment counts against precision only when most of its points are on single trees
        ref = ref["single_trees"]
        on = np.bincount(inv.ravel(), weights=(ref > 0).astype(float)) / np.bincount(inv.ravel())
        pred = np.where(on[inv.ravel()] >= 0.5, pred, 0)
    if isinstance(ref, np.ndarray):
        m = match_instances(pred, ref)
        row.update(ref=int(m["n_ref"]), tp=int(m["tp"]), n_pred=int(m["n_pred"]), precision=m["precision"],
                   recall=m["recall"], f1=m["f1"], coverage=m["coverage"])
        if not single_trees:
            found, mapped = _apexes(ids, inv, hag), _apexes(*np.unique(ref, return_inverse=True), hag)
            found, mapped = (xyz[a[hag[a] >= STEM_MAP_MIN_HEIGHT], :2] for a in (found, mapped))
            a = match_positions(found, None, mapped, max_distance=NEON_MAX_DISTANCE)
            row.update(apex_f1=a["f1"], apex_tp=int(a["tp"]), apex_pred=len(found), apex_ref=len(mapped))
        return row
    apex = _apexes(ids, inv, hag)
    axy = xyz[apex, :2]
    keep = (hag[apex] >= NEON_MIN_HEIGHT) & _in_quadrants(axy, ref)
    m = match_positions(axy[keep], None, ref["xy"], max_distance=NEON_MAX_DISTANCE)
    row.update(ref=len(ref["xy"]), tp=int(m["tp"]), n_pred=int(keep.sum()), precision=m["precision"],
               recall=m["recall"], f1=m["f1"])
    return row


def _apexes(ids: np.ndarray, inv: np.ndarray, hag: np.ndarray) -> np.ndarray:
    """The index of the highest point of every tree (`ids`, `inv`: np.unique of the labels, 0 none)."""
    from forestseg.grid.cells import argmax_per_group

    return argmax_per_group(inv.ravel(), hag, len(ids))[ids > 0]


def segment(method: str, cloud, ctx, settings=None):
    """Labels per point and the seconds it took."""
    from forestseg.trees import CHMSegmenter, segment_trees

    t0 = time.perf_counter()
    if method == "forestseg":
        out, _ = segment_trees(cloud)
        pred = np.asarray(out["treeID"], dtype=np.int64)
    elif method in ("forestseg-chm", "lmf-dalponte"):
        algo = CHMSegmenter(**(LMF_DALPONTE if method == "lmf-dalponte" else settings or {}))
        out, _ = segment_trees(cloud, algo)
        pred = np.asarray(out["treeID"], dtype=np.int64)
    else:
        from _peers import run_peer

        cls = np.where(ctx.ground, 2, 1).astype(np.uint8)
        pred, seconds, peak, _ = run_peer(method, cloud.xyz, classification=cls, hag=ctx.hag)
        return pred, seconds, peak
    return pred, time.perf_counter() - t0, None


def run_case(method: str, dataset: str, write: Path | None = None) -> dict:
    from forestseg.trees import segment_context

    cloud, ref = load(dataset)
    ctx = segment_context(cloud)
    pred, seconds, peak = segment(method, cloud, ctx)
    if peak is None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    row = {"method": method, "dataset": dataset, "points": len(cloud), "time_s": seconds, "peak_mb": peak / 2**20}
    row.update(score(pred, ref, cloud.xyz, ctx.hag))
    if write is not None:  # for the reference scorers (shared/tools/eval_*.py)
        from forestseg import write as write_cloud

        write_cloud(cloud.with_fields(treeID=pred.astype(np.int32), HeightAboveGround=ctx.hag.astype(np.float32)),
                    str(write / f"{dataset}-{method}.laz"))
    return row


def summary(rows) -> dict:
    """method -> (artemis mean F1, flanders mean F1, NEON micro F1, NEON TP/trees/stems, and the mean of the
    three: the objective the defaults are chosen on)."""
    out = {}
    for m in dict.fromkeys(r["method"] for r in rows):
        art = [r["f1"] for r in rows if r["method"] == m and r["dataset"].startswith("artemis")]
        fla = [r["f1"] for r in rows if r["method"] == m and r["dataset"].startswith("flanders")]
        neon = [r for r in rows if r["method"] == m and r["dataset"].startswith("neon")]
        tp, npred, nref = (sum(r[k] for r in neon) for k in ("tp", "n_pred", "ref"))
        p, rc = tp / max(npred, 1), tp / max(nref, 1)
        apex = [r["apex_f1"] for r in rows if r["method"] == m and "apex_f1" in r]
        out[m] = dict(artemis_mean_f1=float(np.mean(art)) if art else None,
                      artemis_mean_apex_f1=float(np.mean(apex)) if apex else None,
                      flanders_mean_f1=float(np.mean(fla)) if fla else None,
                      neon_micro_f1=(2 * p * rc / (p + rc) if p + rc else 0.0) if neon else None, neon_tp=tp,
                      neon_pred=npred, neon_ref=nref)
        parts = [v for v in (out[m]["artemis_mean_f1"], out[m]["flanders_mean_f1"], out[m]["neon_micro_f1"])
                 if v is not None]
        out[m]["objective"] = float(np.mean(parts)) if parts else None
    return out


def table(rows) -> str:
    methods = list(dict.fromkeys(r["method"] for r in rows))
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    cell = {(r["dataset"], r["method"]): r for r in rows}
    out = ["| plot | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    for d in datasets:
        parts = []
        for m in methods:
            r = cell.get((d, m))
            apex = "" if r is None or "apex_f1" not in r else \
                f"; apex {r['apex_f1']:.2f} ({r['apex_pred']}/{r['apex_ref']})"
            parts.append("-" if r is None else f"{r['f1']:.2f} ({r['n_pred']}/{r['ref']}{apex}, {r['time_s']:.1f} s, "
                         f"{r['peak_mb']:.0f} MB)")
        out.append(f"| {d} | " + " | ".join(parts) + " |")
    s = summary(rows)
    out.append("| **artemis mean F1** | " + " | ".join(
        "-" if s[m]["artemis_mean_f1"] is None else f"**{s[m]['artemis_mean_f1']:.3f}**" for m in methods) + " |")
    if any(s[m]["artemis_mean_apex_f1"] is not None for m in methods):
        out.append("| **artemis mean apex F1** (trees >= 10 m, apex within 3 m) | " + " | ".join(
            "-" if s[m]["artemis_mean_apex_f1"] is None else f"**{s[m]['artemis_mean_apex_f1']:.3f}**"
            for m in methods) + " |")
    out.append("| **flanders mean F1** | " + " | ".join(
        "-" if s[m]["flanders_mean_f1"] is None else f"**{s[m]['flanders_mean_f1']:.3f}**" for m in methods) + " |")
    out.append("| **NEON micro F1** (TP/trees/stems) | " + " | ".join(
        "-" if s[m]["neon_micro_f1"] is None else
        f"**{s[m]['neon_micro_f1']:.3f}** ({s[m]['neon_tp']}/{s[m]['neon_pred']}/{s[m]['neon_ref']})"
        for m in methods) + " |")
    out.append("| **mean of the three** | " + " | ".join(f"**{s[m]['objective']:.3f}**" for m in methods) + " |")
    return "\n".join(out)


def prepare(datasets) -> dict:
    """Per dataset (cloud, reference, context): what segment_trees prepares before its segmenter runs."""
    from forestseg.trees import segment_context

    data = {}
    for d in datasets:
        cloud, ref = load(d)
        data[d] = (cloud, ref, segment_context(cloud))
    return data


def score_settings(data: dict, settings: dict) -> tuple[list, dict]:
    """CHMSegmenter(**settings) on prepared contexts: the rows per dataset and their summary."""
    from forestseg.trees import CHMSegmenter

    rows = []
    for d, (cloud, ref, ctx) in data.items():
        pred = CHMSegmenter(**settings).segment(ctx)
        rows.append({"method": "x", "dataset": d, "time_s": 0.0, **score(pred, ref, cloud.xyz, ctx.hag)})
    return rows, summary(rows)["x"]


def sweep(settings_list, datasets) -> None:
    """CHMSegmenter settings on contexts prepared once (what segment_trees does after preparing)."""
    data = prepare(datasets)
    short = [d.split("-", 1)[1] for d in datasets]
    print("| settings | " + " | ".join(short) +
          " | artemis mean | flanders mean | NEON micro | mean of 3 | artemis apex | s |")
    for settings in settings_list:
        t0 = time.perf_counter()
        rows, s = score_settings(data, settings)
        name = ", ".join(f"{k}={v}" for k, v in settings.items()) or "defaults"
        f3 = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        print(f"| {name} | " + " | ".join(f"{r['f1']:.2f}" for r in rows) +
              f" | {f3(s['artemis_mean_f1'])} | {f3(s['flanders_mean_f1'])} | {f3(s['neon_micro_f1'])} | "
              f"{f3(s['objective'])} | {f3(s['artemis_mean_apex_f1'])} | {time.perf_counter() - t0:.1f} |", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", default=DATASETS, choices=DATASETS)
    parser.add_argument("--methods", nargs="+", default=None, choices=METHODS)
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    parser.add_argument("--table", nargs="+", type=Path, metavar="JSON", help="print the table from --json files")
    parser.add_argument("--write", type=Path, metavar="DIR", help="also write each prediction as DIR/DATA-METHOD.laz")
    parser.add_argument("--sweep", action="store_true", help="CHMSegmenter settings (--set), in this process")
    parser.add_argument("--set", action="append", default=[], metavar="K=V[,K=V]",
                        help="with --sweep: one setting per --set (comma-separated KEY=VALUE pairs)")
    parser.add_argument("--case", nargs=2, help=argparse.SUPPRESS)  # child mode: METHOD DATASET
    args = parser.parse_args(argv)
    if args.table:
        print(table([r for p in args.table for r in json.loads(p.read_text())]))
        return
    if args.case:
        print(json.dumps(run_case(*args.case, write=args.write)))
        return
    if args.sweep:
        from forestseg.core.params import parse_text
        from forestseg.trees import CHMSegmenter

        declared = {p.name: p for p in CHMSegmenter.PARAMS}
        settings = [dict((k, parse_text(declared[k], v)) for k, v in (kv.split("=", 1) for kv in s.split(",") if kv))
                    for s in (args.set or [""])]
        sweep(settings, args.datasets)
        return
    if args.methods is None:
        from _peers import available_peers

        args.methods = METHODS[:3] + [m for m in METHODS[3:] if m in available_peers()]
    if args.write:
        args.write.mkdir(parents=True, exist_ok=True)
    rows = []
    for dataset in args.datasets:
        for method in args.methods:
            more = ["--write", str(args.write)] if args.write else []
            proc = subprocess.run([sys.executable, __file__, "--case", method, dataset, *more], capture_output=True,
                                  text=True)
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["?"])[-1]
                print(f"{dataset} {method} FAILED: {last[:200]}", flush=True)
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"{dataset} {method}: F1 {r['f1']:.3f} ({r['n_pred']}/{r['ref']}) {r['time_s']:.2f} s "
                  f"{r['peak_mb']:.0f} MB", flush=True)
            if args.json:
                args.json.write_text(json.dumps(rows, indent=1))
    print(table(rows))


if __name__ == "__main__":
    main()
