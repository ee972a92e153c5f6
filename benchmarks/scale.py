"""Tiled runs at forest size: throughput per stage, read amplification, peak memory per worker, cost per tile size.

Two synthetic forests (forestseg.testing.synth, cached in benchmarks/.cache): airborne (ALS, `--als-density`
pts/m², `--als-files` files of `--als-file-size` m, each a grid of 100 m plots) and backpack (`--mls-density`,
`--mls-files` files of `--mls-file-size` m). Defaults: 4 ALS files of 400 m at 30 pts/m² (19.2 M points) and
2 backpack files of 50 m at 1600 pts/m² (8 M points, one 4 M-point tile per file): 27 M points.

Rows (every run writes one output per input, then the outputs are removed):
- features in process (read all, compute_features on one thread, write), the reference of tiled features;
- tiled features, 1 worker, tiles of 50, 100 and 250 m (the stage's buffer, one radius): cost per tile size;
- tiled features, 100 m tiles and a 20 m buffer: read amplification (points decompressed / input points);
- tiled features with 2 workers; tiled trees (CHM) with 1 and 2 workers on the first ALS file;
- backpack: tiled features, one tile per file (4 M points per tile): peak memory per worker.

    python benchmarks/scale.py                      # full size (tens of minutes on 2 cores)
    python benchmarks/scale.py --scale 0.25         # a quarter of every file's side: 1/16 of the points
"""
import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from forestseg import io
from forestseg.stages import FeaturesStage, TreesStage
from forestseg.testing.synth import make_plot
from forestseg.engine.tiling import run_tiled

CACHE = Path(__file__).parent / ".cache"
PLOT = 100.0  # side of one synthetic plot (m); a file is a grid of them


def build(name, n_files, file_size, density, platform, seed):
    """`n_files` files side by side along x, each `file_size` m square; cached by their parameters."""
    folder = CACHE / f"{name}-{n_files}x{file_size:g}m-{density:g}"
    paths = [folder / f"{name}_{i}.laz" for i in range(n_files)]
    if all(p.exists() for p in paths):
        return paths
    folder.mkdir(parents=True, exist_ok=True)
    plot = min(PLOT, file_size)
    per_side = max(1, round(file_size / plot))
    for i, path in enumerate(paths):
        parts = []
        for a in range(per_side):
            for b in range(per_side):
                cloud, _ = make_plot(seed=seed + 1000 * i + per_side * a + b, size=plot, density=density,
                                     kind="natural", platform=platform,
                                     origin=(500000.0 + i * file_size + a * plot, 4000000.0 + b * plot, 100.0))
                parts.append(cloud)
        merged = _concat(parts)
        io.write(merged, path)
        print(f"  built {path.name}: {len(merged)} points", file=sys.stderr, flush=True)
    return paths


def _concat(parts):
    from forestseg.core.cloud import PointCloud

    names = set.intersection(*(set(p.attrs) for p in parts))
    return PointCloud(np.vstack([p.xyz for p in parts]), {n: np.concatenate([p.attrs[n] for p in parts]) for n in names},
                      parts[0].header, "synthetic forest")


def in_process_features(paths, radius, out):
    from forestseg.features.geometric import compute_features

    clouds = [io.read(p) for p in paths]
    values = compute_features(np.vstack([c.xyz for c in clouds]), radius, n_jobs=1)
    start = 0
    for path, cloud in zip(paths, clouds):
        stop = start + len(cloud)
        io.write(cloud.with_fields(**{n: v[start:stop] for n, v in values.items()}), out / path.name)
        start = stop


def row(label, points, seconds, summary=None):
    s = summary or {}
    tiles = s.get("tiles", "")
    per_tile = f"{s['largest_tile'] / 1e6:.2f}" if tiles else ""
    amp = f"{s['read_amplification']:.2f}" if "read_amplification" in s else ""
    peak = f"{s['worker_peak_mb']:.0f}" if s.get("worker_peak_mb") else ""
    print(f"| {label} | {points / 1e6:.1f} | {tiles} | {per_tile} | {seconds:.1f} | {points / seconds / 1e3:.0f} | "
          f"{amp} | {peak} |", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--als-files", type=int, default=4)
    parser.add_argument("--als-file-size", type=float, default=400.0)
    parser.add_argument("--als-density", type=float, default=30.0)
    parser.add_argument("--mls-files", type=int, default=2)
    parser.add_argument("--mls-file-size", type=float, default=50.0)
    parser.add_argument("--mls-density", type=float, default=1600.0)
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every file's side by this")
    parser.add_argument("--radius", type=float, default=1.0, help="feature radius on ALS (m); backpack: a third")
    parser.add_argument("--tile-sizes", default="50,100,250")
    parser.add_argument("--skip", default="", help="comma-separated row groups to skip: inprocess,sizes,buffer,"
                                                    "workers,trees,mls")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    start = time.perf_counter()
    als = build("als", args.als_files, args.als_file_size * args.scale, args.als_density, "als", 1)
    mls = build("mls", args.mls_files, args.mls_file_size * args.scale, args.mls_density, "mls", 2)
    from forestseg.engine.tiling import scan_inputs

    n_als = sum(f.n_points for f in scan_inputs(als))
    n_mls = sum(f.n_points for f in scan_inputs(mls))
    print(f"ALS: {len(als)} files, {n_als} points; backpack: {len(mls)} files, {n_mls} points "
          f"(ready in {time.perf_counter() - start:.0f} s)", flush=True)
    print("| run | M points | tiles | largest tile, M pts | s | k pts/s | read ampl. | worker peak MB |")
    print("|---|---|---|---|---|---|---|---|")
    root = Path(tempfile.mkdtemp(prefix="forestseg-scale-"))

    def tiled(label, stage, paths, points, **options):
        out = root / "out"
        outputs = [out / p.name for p in paths]
        t0 = time.perf_counter()
        summary = run_tiled(stage, paths, outputs, quiet=True, work_dir=root / "work", **options)
        row(label, points, time.perf_counter() - t0, summary)
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(root / "work", ignore_errors=True)

    try:
        r = args.radius
        if "inprocess" not in skip:
            out = root / "out"
            out.mkdir()
            t0 = time.perf_counter()
            in_process_features(als, r, out)
            row(f"ALS features r={r:g}, in process, 1 thread", n_als, time.perf_counter() - t0)
            shutil.rmtree(out)
        if "sizes" not in skip:
            for size in map(float, args.tile_sizes.split(",")):
                tiled(f"ALS features r={r:g}, 1 worker, {size:g} m tiles", FeaturesStage(r), als, n_als,
                      tile_size=size, workers=1)
        if "buffer" not in skip:
            tiled(f"ALS features r={r:g}, 1 worker, 100 m tiles, buffer 20 m", FeaturesStage(r), als, n_als,
                  tile_size=100.0, buffer=20.0, workers=1)
        if "workers" not in skip:  # the 1-worker row is the 100 m one above
            tiled(f"ALS features r={r:g}, 2 workers, 100 m tiles", FeaturesStage(r), als, n_als, tile_size=100.0,
                  workers=2)
        if "trees" not in skip:
            from forestseg.trees import CHMSegmenter

            n_first = scan_inputs(als[:1])[0].n_points  # one file: the CHM stage is the slow one
            for workers in (1, 2):
                tiled(f"ALS trees (CHM), {workers} worker(s), 100 m tiles, first file", TreesStage(CHMSegmenter()),
                      als[:1], n_first, tile_size=100.0, workers=workers)
        if "mls" not in skip:
            size = args.mls_file_size * args.scale  # one tile per file
            tiled(f"backpack features r={r / 3:.2f}, 1 worker, {size:g} m tiles", FeaturesStage(r / 3), mls, n_mls,
                  tile_size=size, workers=1)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"total {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    main()
