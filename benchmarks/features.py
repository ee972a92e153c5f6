"""Benchmark forestseg.features.geometric.compute_features against pgeof and jakteristics on a synthetic cloud.

    PYTHONPATH=src python benchmarks/features.py                 # 1M points, r = 1, ~30 neighbours
    PYTHONPATH=src python benchmarks/features.py --cloud surface --points 500000

Rows:
  forestseg cold (new process, empty numba cache)  first call with JIT compilation, in a child process
  forestseg first call (this process)              first call here: loads numba's on-disk cache if present
  forestseg warm                                   best of --repeat calls, the eight paper features
  pgeof.compute_features_selected                  six features, same radius, max_knn = largest neighbour count
  jakteristics.compute_features                    eight features, same radius
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def make_cloud(kind: str, n: int, radius: float, neighbours: float, seed: int = 0) -> np.ndarray:
    """Uniform random points sized so that a sphere of ``radius`` holds ``neighbours`` points on average."""
    rng = np.random.default_rng(seed)
    if kind == "volume":
        density = neighbours / (4.0 / 3.0 * math.pi * radius**3)  # points per unit volume
        side = (n / density) ** (1.0 / 3.0)
        return rng.uniform(0.0, side, (n, 3))
    # a wavy terrain-like surface with a little noise
    density = neighbours / (math.pi * radius**2)  # points per unit area
    side = math.sqrt(n / density)
    xy = rng.uniform(0.0, side, (n, 2))
    z = 2.0 * np.sin(xy[:, 0] / 7.0) * np.cos(xy[:, 1] / 11.0) + rng.normal(0.0, 0.05, n)
    return np.column_stack([xy, z])


def timed(fn, repeat: int = 1):
    best, result = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


_CHILD = """
import sys, time, numpy as np
sys.path.insert(0, {src!r})
xyz = np.load({path!r})
t0 = time.perf_counter()
from forestseg.features.geometric import compute_features
compute_features(xyz, {radius!r})
print(time.perf_counter() - t0)
"""


def cold_in_child(xyz: np.ndarray, radius: float) -> float:
    """Import + first call in a fresh interpreter with an empty numba cache (so the JIT really compiles)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "xyz.npy")
        np.save(path, xyz)
        env = {**os.environ, "NUMBA_CACHE_DIR": os.path.join(tmp, "numba_cache")}
        code = _CHILD.format(src=str(ROOT / "src"), path=path, radius=radius)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
        return float(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--radius", type=float, default=1.0)
    parser.add_argument("--neighbours", type=float, default=30.0, help="mean neighbours per sphere")
    parser.add_argument("--cloud", choices=("volume", "surface"), default="volume")
    parser.add_argument("--repeat", type=int, default=2, help="warm repetitions (best is kept)")
    parser.add_argument("--threads", type=int, default=None, help="threads for every library (default: all)")
    parser.add_argument("--no-cold", action="store_true", help="skip the child process with an empty JIT cache")
    parser.add_argument("--skip", nargs="*", default=(), choices=("pgeof", "jakteristics"))
    args = parser.parse_args(argv)

    xyz = make_cloud(args.cloud, args.points, args.radius, args.neighbours)
    n, r = len(xyz), args.radius
    rows = []

    if not args.no_cold:
        rows.append(("forestseg cold (new process, empty numba cache)", cold_in_child(xyz, r), "8 paper", ""))

    t0 = time.perf_counter()
    from forestseg.features.geometric import compute_features

    first, _ = timed(lambda: compute_features(xyz, r, n_jobs=args.threads))
    rows.append(("forestseg first call (this process, import incl.)", time.perf_counter() - t0, "8 paper", ""))
    del first, _
    warm, _ = timed(lambda: compute_features(xyz, r, n_jobs=args.threads), args.repeat)
    del _
    tracemalloc.start()  # numpy reports its buffers to tracemalloc: peak of one call, result included
    compute_features(xyz, r, n_jobs=args.threads)
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    rows.append(("forestseg warm", warm, "8 paper", f"peak {peak:.0f} MiB of arrays"))
    nnb = compute_features(xyz, r, "number_of_neighbors")["number_of_neighbors"]
    max_knn = int(nnb.max())

    if "pgeof" not in args.skip:
        try:
            import pgeof

            ids = [pgeof.EFeatureID.Linearity, pgeof.EFeatureID.Planarity, pgeof.EFeatureID.Scattering,
                   pgeof.EFeatureID.Verticality, pgeof.EFeatureID.Curvature, pgeof.EFeatureID.Eigentropy]
            t, _ = timed(lambda: pgeof.compute_features_selected(xyz, r, max_knn, ids), args.repeat)
            rows.append(("pgeof.compute_features_selected", t, "6", f"max_knn={max_knn}"))
        except ImportError as exc:
            rows.append(("pgeof (not installed)", math.nan, "", str(exc)))

    if "jakteristics" not in args.skip:
        try:
            import jakteristics

            names = ["planarity", "linearity", "sphericity", "surface_variation", "PCA1", "PCA2", "anisotropy",
                     "verticality"]
            kw = {} if args.threads is None else {"num_threads": args.threads}
            t, _ = timed(lambda: jakteristics.compute_features(xyz, r, feature_names=names, **kw), args.repeat)
            rows.append(("jakteristics.compute_features", t, "8", ""))
        except ImportError as exc:
            rows.append(("jakteristics (not installed)", math.nan, "", str(exc)))

    import numba

    print(f"{n:,} points ({args.cloud}), r = {r:g}, mean neighbours {nnb.mean():.1f} (max {max_knn}), "
          f"{numba.get_num_threads()} numba threads, {os.cpu_count()} CPUs")
    print(f"{'':50s} {'seconds':>9s} {'points/s':>12s}  features  notes")
    for name, seconds, feats, note in rows:
        rate = n / seconds if seconds and math.isfinite(seconds) else math.nan
        print(f"{name:50s} {seconds:9.3f} {rate:12,.0f}  {feats:8s}  {note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
