"""Airborne speed (issue 18): tree detection and crowns of the default method on real airborne files, once
heights exist, single thread.

    PYTHONPATH=src python benchmarks/airborne_speed.py                      # every file, best of 3
    PYTHONPATH=src python benchmarks/airborne_speed.py --save-ids DIR       # keep every file's tree ids
    PYTHONPATH=src python benchmarks/airborne_speed.py --check-ids DIR      # assert the same trees as DIR's

Per file: :func:`forestseg.preprocessing.prepare` (classes and heights, outside the timing, cached in
benchmarks/.cache/airborne_speed), then ``segment_trees(cloud, survey=...)`` on the cloud holding those classes
and ``HeightAboveGround`` (the default GAESegmenter: the CHM crowns of CHMSegmenter on airborne data). Timed:
``segment_trees`` whole, best of --repeat runs; "detect+crowns" is it less the per-tree table (``tree_table``),
i.e. noise masks and isolated points, CHM binning, smoothing, the blobs of the windows, tops, dynamics, flood,
understorey cut, crown_reassign, small crowns, renumbering. The breakdown is exclusive time per step (explicit
timers around the functions named in STEPS) of the best run. Rows "bcts_1 x2 / x4": the file beside shifted copies
of itself (cost linear in points: the same points/s).
"""
from __future__ import annotations

import os

for _v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # one core: the rate is points/s per core

import argparse  # noqa: E402
import functools  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
SHARED = Path(os.environ.get("FORESTSEG_SHARED_DATA", HERE.parent.parent / "shared" / "data"))
CACHE = HERE / ".cache" / "airborne_speed"

FILES = [f"lasR_bcts/bcts_{i}.laz" for i in range(1, 5)] + \
    [f"artemis_als/{p}_als_veg.laz" for p in ("LPine1", "LPine3", "LPine5", "RPine", "SMaple")] + \
    [f"neon_teak/TEAK_0{i}.laz" for i in (43, 44, 45, 46)] + ["lidR/MixedConifer.laz"]
COPIES = {"bcts_1 x2": ("lasR_bcts/bcts_1.laz", 2), "bcts_1 x4": ("lasR_bcts/bcts_1.laz", 4)}

#: (module, attribute, step): the functions timed; a step's time excludes the steps called inside it
STEPS = [
    ("forestseg.trees.segment", "context", "noise masks"),
    ("forestseg.trees.segment", "isolated_points", "isolated points"),
    ("forestseg.trees.chm.CHMSegmenter", "segment", "segment (rest)"),
    ("forestseg.trees.chm.CHMSegmenter", "tops", "smoothing"),
    ("forestseg.trees.chm", "canopy_height_model", "CHM binning"),
    ("forestseg.trees.chm", "blob_radius", "blobs"),
    ("forestseg.trees.chm", "locate_tops", "tops"),
    ("forestseg.trees.chm", "top_dynamics", "dynamics"),
    ("forestseg.trees.chm.CHMSegmenter", "_labels", "point labels"),  # before the change: both passes whole
    ("forestseg.trees.chm.CHMSegmenter", "_crown_points", "point labels"),
    ("forestseg.trees.chm.CHMSegmenter", "_cut", "cut (rest)"),  # before the change: the cut and crown_reassign
    ("forestseg.trees.chm.CHMSegmenter", "_cut_understorey", "cut (rest)"),
    ("forestseg.trees.chm.CHMSegmenter", "_crowns", "th_seed cut"),
    ("forestseg.trees.chm", "flood_crowns", "flood"),
    ("forestseg.trees.chm", "crown_base_gaps", "understorey cut"),
    ("forestseg.trees.chm", "reassign_to_nearer_tops", "crown_reassign"),
    ("forestseg.trees.chm.CHMSegmenter", "_top_points", "top points"),
    ("forestseg.trees.segment", "_renumber", "renumber"),
    ("forestseg.trees.segment", "tree_table", "tree table"),
]


class Timers:
    """Exclusive seconds per step of the functions of STEPS, while installed."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._stack: list[float] = []  # per open step, the time of the steps inside it
        self._saved = []

    def _wrap(self, fn, step):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            self._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                inner = self._stack.pop()
                self.seconds[step] = self.seconds.get(step, 0.0) + dt - inner
                if self._stack:
                    self._stack[-1] += dt
        return timed

    def __enter__(self):
        import importlib

        for module, attr, step in STEPS:
            path, _, cls = module.rpartition(".") if module.endswith("CHMSegmenter") else (module, "", "")
            owner = getattr(importlib.import_module(path), cls) if cls else importlib.import_module(path)
            if hasattr(owner, attr):
                fn = owner.__dict__[attr] if cls else getattr(owner, attr)
                self._saved.append((owner, attr, fn))
                setattr(owner, attr, self._wrap(fn, step))
        return self

    def __exit__(self, *exc):
        for owner, attr, fn in reversed(self._saved):
            setattr(owner, attr, fn)


def prepared(rel: str):
    """(cloud with working classes and HeightAboveGround, survey), prepared once and cached."""
    import pickle

    from forestseg import read
    from forestseg.preprocessing import prepare

    cloud = read(str(SHARED / rel))
    path = CACHE / (rel.replace("/", "__") + ".pkl")
    if path.exists():
        classes, hag, decided = pickle.loads(path.read_bytes())
    else:
        classes, hag, decided = prepare(cloud)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps((classes, hag, decided)))
    return cloud.with_fields(classification=classes, HeightAboveGround=hag), decided


def side_by_side(cloud, copies: int):
    """`copies` of the cloud in a row along x, each shifted by its width rounded up to 10 m."""
    from forestseg import PointCloud

    width = float(np.ceil((np.ptp(cloud.xyz[:, 0]) + 10.0) / 10.0) * 10.0)
    xyz = np.concatenate([cloud.xyz + [k * width, 0.0, 0.0] for k in range(copies)])
    attrs = {k: np.concatenate([np.asarray(v)] * copies) for k, v in cloud.attrs.items()}
    return PointCloud(xyz, attrs)


def same_trees(a: np.ndarray, b: np.ndarray) -> bool:
    """The same partition of the points into trees (0 = no tree in both), whatever the numbering."""
    if a.shape != b.shape or not np.array_equal(a == 0, b == 0):
        return False
    pairs = np.unique(np.column_stack([a, b]), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def measure(cloud, decided, repeat: int):
    from forestseg.trees import segment_trees

    segment_trees(cloud, survey=decided)  # numba's compile and caches out of the timing
    best = None
    for _ in range(repeat):
        with Timers() as timers:
            t0 = time.perf_counter()
            out, table = segment_trees(cloud, survey=decided)
            seconds = time.perf_counter() - t0
        if best is None or seconds < best[0]:
            best = (seconds, dict(timers.seconds), np.asarray(out["treeID"]), table)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", action="append", help="rows whose name contains this (repeatable)")
    ap.add_argument("--save-ids", type=Path, help="write each row's tree ids and table here")
    ap.add_argument("--check-ids", type=Path, help="assert each row's trees (and, ids identical, table) are DIR's")
    args = ap.parse_args()
    rows = [(Path(f).stem, f, 1) for f in FILES if (SHARED / f).exists()] + \
        [(name, f, k) for name, (f, k) in COPIES.items() if (SHARED / f).exists()]
    if args.only:
        rows = [r for r in rows if any(o in r[0] for o in args.only)]
    steps = list(dict.fromkeys(s for _, _, s in STEPS))
    print("| file | points | trees | total s | detect+crowns s | M pts/s per core | table s | "
          + " | ".join(steps) + " | other |")
    print("|---" * (8 + len(steps)) + "|")
    failed = []
    for name, rel, copies in rows:
        cloud, decided = prepared(rel)
        if copies > 1:
            cloud = side_by_side(cloud, copies)
        seconds, parts, ids, table = measure(cloud, decided, args.repeat)
        n_trees = len(table["treeID"])
        detect = seconds - parts.get("tree table", 0.0)
        rate = len(cloud) / detect / 1e6
        cells = [name, f"{len(cloud):,}", n_trees, f"{seconds:.3f}", f"{detect:.3f}", f"{rate:.2f}",
                 f"{parts.get('tree table', 0.0):.3f}"] + [f"{parts.get(s, 0.0):.3f}" for s in steps] + \
            [f"{seconds - sum(parts.values()):.3f}"]
        print("| " + " | ".join(map(str, cells)) + " |", flush=True)
        key = name.replace(" ", "_")
        if args.save_ids:
            args.save_ids.mkdir(parents=True, exist_ok=True)
            np.save(args.save_ids / f"{key}.npy", ids)
            np.savez(args.save_ids / f"{key}-table.npz", **table)
        if args.check_ids:
            ref = np.load(args.check_ids / f"{key}.npy")
            same = np.array_equal(ref, ids)
            if not same and not same_trees(ref, ids):
                failed.append(name)
            ref_table = np.load(args.check_ids / f"{key}-table.npz")
            if same and not all(np.array_equal(ref_table[c], table[c], equal_nan=True) for c in table):
                failed.append(name + " (table)")
            print(f"  {name}: ids {'identical' if same else 'same partition' if name not in failed else 'DIFFER'}, "
                  f"table {'DIFFERS' if name + ' (table)' in failed else 'identical' if same else 'not compared'}",
                  flush=True)
    if args.check_ids:
        assert not failed, f"tree ids differ from {args.check_ids}: {failed}"
        print(f"ids: every file the same trees as {args.check_ids}")


if __name__ == "__main__":
    main()
