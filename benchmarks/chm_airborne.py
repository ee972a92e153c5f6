"""CHMSegmenter settings on the airborne references: how its defaults were chosen.

    PYTHONPATH=src python benchmarks/chm_airborne.py                          # the README's sweep (a few minutes)
    PYTHONPATH=src python benchmarks/chm_airborne.py --set min_dynamic=1.0 --set smoothing=0.5

Each --set (or, without any, each row of SWEEP) is one CHMSegmenter; one line per setting: the Flanders ALS
single trees (IoU F1, manual ids), the mean stem-position F1 (trees >= 10 m within 3 m, Hungarian) over seven
ALS views of composed real trees (benchmarks/_realdata.py: the 36-tree stand at three overlaps and seeds, one
at 5 pulses/m², the mixed and broadleaf groups), MixedConifer's agreement with lidR, the trees found on the
spanner ALS clip (its drone scan shows 20 tops), the least share of vegetation above 2 m in a tree over those,
and the synthetic airborne plots (exact ids; tests of correctness, not of quality). The data sets are cached
in benchmarks/.cache.
"""
from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
sys.path.insert(0, str(HERE))

import _realdata as R  # noqa: E402
import real_trees as RT  # noqa: E402

CACHE = HERE / ".cache" / "chm_airborne"
COMPOSITES = {
    "forest-0.1": lambda: R.composed_airborne("forest", 0.1),
    "forest-0.3": lambda: R.composed_airborne("forest", 0.3),
    "forest-0.2-s1": lambda: R.composed_airborne("forest", 0.2, seed=1),
    "forest-0.2-s2": lambda: R.composed_airborne("forest", 0.2, seed=2),
    "forest-0.2-s3-5pulses": lambda: R.composed_airborne("forest", 0.2, pulse_density=5.0, seed=3),
    "mixed-0.25": lambda: R.composed_airborne("mixed", 0.25),
    "broadleaf-0.25": lambda: R.composed_airborne("broadleaf", 0.25),
}


def _synthetic(seed, kind):
    from forestseg import PointCloud, make_plot

    cloud, _ = make_plot(density=400, size=30.0, seed=seed, kind=kind, platform="als")
    return PointCloud(cloud.xyz, {k: v for k, v in cloud.attrs.items() if k != "treeID"}), cloud["treeID"], None


OTHERS = {
    "flanders-SA2": lambda: RT._flanders(2),
    "flanders-SA3": lambda: RT._flanders(3),
    "mixedconifer": RT._mixedconifer,
    "spanner-ALS": RT._unlabelled("spanner_4platforms", "ALS_Clip.laz"),
    "plantation-airborne": lambda: _synthetic(7, "plantation"),
    "natural-airborne": lambda: _synthetic(3, "natural"),
}
# the defaults before (min_dynamic 0, max_crown_diameter 10, join_distance 3, no low points), then the sweep
SWEEP = [dict(min_dynamic=0.0, max_crown_diameter=10.0, join_distance=3.0, low_points_from=False)] + \
    [dict(min_dynamic=d) for d in (0.0, 0.5, 0.75, 1.0, 1.5)] + [dict(low_points_from=False)]


def _load(name, loader):
    path = CACHE / f"{name}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    data = loader()
    CACHE.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(data))
    return data


def _row(settings, data) -> dict:
    from forestseg.trees import CHMSegmenter

    row, positions, in_tree = {}, [], []
    for name, (cloud, ref, stems, ctx) in data.items():
        # the algorithm on the context prepared once per data set (what segment_trees does, without preparing
        # noise, ground and heights again for every setting; the scores do not depend on the tree numbering)
        pred = CHMSegmenter(**settings).segment(ctx)
        scorer = "IoU+pos" if name in COMPOSITES else "IoU, single trees" if "flanders" in name else "IoU"
        scored = RT._score(pred, ref, stems, scorer, cloud.xyz, ctx.hag, ~ctx.noise & ~ctx.ground)
        if name in COMPOSITES:
            positions.append(scored["pos_f1"])
        else:
            row[name] = scored.get("f1", scored["trees"])
        if "airborne" not in name:
            in_tree.append(scored["in_tree"])
    row["stems F1 (7 ALS composites)"] = float(np.mean(positions))
    row["least in tree"] = min(in_tree)
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="one CHMSegmenter setting (repeat); without any, the README's sweep")
    args = parser.parse_args(argv)
    from forestseg.core.params import parse_text
    from forestseg.trees import CHMSegmenter, segment_context

    data = {}
    for name, loader in {**COMPOSITES, **OTHERS}.items():
        cloud, ref, stems = _load(name, loader)
        data[name] = (cloud, ref, stems, segment_context(cloud))
    declared = {p.name: p for p in CHMSegmenter.PARAMS}
    settings = [dict((k, parse_text(declared[k], v)) for k, v in (s.split("=", 1) for s in args.set))] \
        if args.set else SWEEP
    header = None
    for s in settings:
        row = _row(s, data)
        if header is None:
            header = list(row)
            print("| settings | " + " | ".join(header) + " |")
            print("|---" * (len(header) + 1) + "|")
        cells = [f"{row[k]:.2f}" if isinstance(row[k], float) else str(row[k]) for k in header]
        name = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in s.items())
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
