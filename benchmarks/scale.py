"""Throughput and peak memory per worker of tiled features and trees on a large synthetic forest.

Builds a synthetic forest of `--points` points (default 20 M) as a grid of LAZ files, then runs the
features stage and the trees stage with 1 and 2 local workers. Prints points/s and the peak resident memory
of a worker process.
    python benchmarks/scale.py [--points 20000000] [--tile-size 50] [--trees-method chm]
"""
import argparse
import math
import shutil
import tempfile
import time
from pathlib import Path

from forestseg import io
from forestseg.synth import make_plot
from forestseg.stages import FeaturesStage, TreesStage
from forestseg.tiling import run_tiled


def build_forest(root: Path, points: int, density: float, file_size: float = 50.0):
    """Square forest of `points` points at `density` pts/m², cut into files of `file_size` m."""
    side = math.sqrt(points / density)
    n = max(1, math.ceil(side / file_size))
    paths = []
    for i in range(n):
        for j in range(n):
            cloud, _ = make_plot(seed=1000 + i * n + j, size=file_size, density=density, kind="natural",
                                 origin=(500000.0 + i * file_size, 4000000.0 + j * file_size, 100.0))
            paths.append(io.write(cloud, root / f"tile_{i}_{j}.laz"))
    return paths


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=20_000_000)
    parser.add_argument("--density", type=float, default=400.0)
    parser.add_argument("--tile-size", type=float, default=50.0)
    parser.add_argument("--radius", type=float, default=0.3)
    parser.add_argument("--trees-method", choices=["chm", "gae"], default="chm")
    parser.add_argument("--workers", default="1,2")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="forestseg-scale-"))
    try:
        start = time.perf_counter()
        paths = build_forest(root / "in", args.points, args.density)
        total = sum(len(io.read(p)) for p in paths)
        print(f"forest: {len(paths)} files, {total} points, built in {time.perf_counter() - start:.0f} s")
        from forestseg.trees import CHMSegmenter, GAESegmenter

        algorithm = CHMSegmenter() if args.trees_method == "chm" else GAESegmenter()
        stages = [("features", FeaturesStage(args.radius)), (f"trees ({args.trees_method})", TreesStage(algorithm))]
        print(f"{'stage':<14} {'workers':>7} {'tiles':>6} {'seconds':>8} {'points/s':>10} {'worker peak MB':>15}")
        for label, stage in stages:
            for workers in map(int, args.workers.split(",")):
                out = root / f"out_{stage.name}_{workers}"
                outputs = [out / p.name for p in paths]
                start = time.perf_counter()
                summary = run_tiled(stage, paths, outputs, tile_size=args.tile_size, workers=workers, quiet=True,
                                    work_dir=out / ".work")
                seconds = time.perf_counter() - start
                print(f"{label:<14} {workers:>7} {summary['tiles']:>6} {seconds:8.1f} {total / seconds:10.0f} "
                      f"{summary['worker_peak_mb']:15.0f}", flush=True)
                shutil.rmtree(out)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
