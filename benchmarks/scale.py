"""Tiled runs at forest and survey size: throughput per stage, read amplification, peak memory per worker and of
the submitting process, cost per tile size.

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

Survey rows (opt-in with --rows; `forestseg run IN... -o DIR --tile-size S --workers N --quiet` as a subprocess,
its config.toml's [tiling] read back, "n/a" for a key it lacks): a synthetic ALS survey at `--survey-density`
pts/m² (15), files side by side along x, each a grid of 100 m `make_plot` plots written plot by plot (one plot
in memory however large the survey), cached file by file in benchmarks/.cache. Each row: points, wall s,
points/s (and per worker), the submitting process's peak RSS (VmRSS sampled every 0.2 s, and its VmHWM as last
seen), each worker's peak (tiling.worker_peak_mb), read amplification when reported.
- run: `--run-points` (100 M) in files of `--run-file-size` m (500), `--run-workers` workers (2);
- flat: 1, 4 and 16 files of `--flat-file-size` m (200): the submitter's peak RSS should not grow with the
  file count (16 files / 1 file within 1.25 x);
- run-workers: `--workers-files` of those files (4) with 1 and 2 workers: the speedup (target >= 1.8 x).

    python benchmarks/scale.py                      # full size (tens of minutes on 2 cores)
    python benchmarks/scale.py --scale 0.25         # a quarter of every file's side: 1/16 of the points
    python benchmarks/scale.py --rows flat          # one series (groups: inprocess,sizes,buffer,workers,trees,
                                                    # mls,run,flat,run-workers; survey = the last three)
    python benchmarks/scale.py --rows survey --scale 0.1   # a quick try of the survey rows (1/100 of the points)
"""
import argparse
import os
import resource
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


# ------------------------------------------------------------------ survey-scale `forestseg run` rows
#
# These rows drive the public CLI only (a subprocess) and read its config.toml: the tiled run's internals
# are being rewritten, and the benchmark must keep measuring whatever they become.

SURVEY_ORIGIN = (500000.0, 4000000.0)
FEATURE_ROWS = ["inprocess", "sizes", "buffer", "workers", "trees", "mls"]
SURVEY_ROWS = ["bcts", "run", "flat", "run-workers"]


def build_survey(n_files, file_size, density, seed=3):
    """The first `n_files` files of an ALS survey: `file_size` m squares side by side along x, each a grid of
    <= 100 m `make_plot` plots, written plot by plot (one plot in memory). Files are cached one by one by
    (file size, density, seed) and file i depends on nothing else, so 1, 4 and 16 files share the first ones."""
    import laspy

    folder = CACHE / f"survey-{file_size:g}m-{density:g}-seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    per_side = max(1, int(np.ceil(file_size / PLOT - 1e-9)))
    plot = file_size / per_side  # plots tile the file exactly
    paths = []
    for i in range(n_files):
        path = folder / f"survey_{i:03d}.laz"
        paths.append(path)
        if path.exists():
            continue
        x0, y0 = SURVEY_ORIGIN[0] + i * file_size, SURVEY_ORIGIN[1]
        # one header for the whole file, so every plot shares scales and offsets (no CRS, as build())
        header = laspy.LasHeader(point_format=6, version="1.4")
        header.scales = np.array([0.001, 0.001, 0.001])
        header.offsets = np.array([x0, y0, 0.0])
        header.add_extra_dim(laspy.ExtraBytesParams("treeID", np.int32))
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            n = _write_plots(tmp, header, per_side, plot, x0, y0, density, seed, i)
        except BaseException:  # no half-written temp file left in the cache
            tmp.unlink(missing_ok=True)
            raise
        tmp.replace(path)  # complete files only: an interrupted build leaves no cached file
        print(f"  built {path.relative_to(CACHE)}: {n} points", file=sys.stderr, flush=True)
    return paths


def _write_plots(tmp, header, per_side, plot, x0, y0, density, seed, i):
    """File i's plots appended one by one through laspy's chunked writer; returns the point count."""
    import laspy

    n = 0
    with laspy.open(str(tmp), mode="w", header=header, do_compress=True) as writer:
        for a in range(per_side):
            for b in range(per_side):
                # a seed per (survey seed, file, plot): deterministic, whatever the number of files
                plot_seed = int(np.random.SeedSequence([seed, i, a, b]).generate_state(1)[0])
                cloud, _ = make_plot(seed=plot_seed, size=plot, density=density, kind="natural", platform="als",
                                     origin=(x0 + a * plot, y0 + b * plot, 100.0))
                record = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
                record.x, record.y, record.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
                ones = np.ones(len(cloud), np.uint8)  # valid single returns, not 0
                record.return_number, record.number_of_returns = ones, ones
                for name in ("classification", "intensity", "treeID"):
                    if name in cloud.attrs:
                        record[name] = cloud.attrs[name]
                writer.write_points(record)
                n += len(cloud)
    return n


def count_points(paths):
    import laspy

    total = 0
    for path in paths:
        with laspy.open(str(path)) as reader:
            total += reader.header.point_count
    return total


def _proc_status_mb(pid, keys=("VmRSS", "VmHWM")):
    """{key: MB} from /proc/PID/status; {} once the process is gone (or without /proc)."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                key = line.split(":", 1)[0]
                if key in keys:
                    out[key] = int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return out


def forestseg_run(paths, tile_size, workers, root):
    """`forestseg run PATHS -o DIR --tile-size S --workers N --quiet` in a subprocess: wall s, the submitting
    process's peak RSS (VmRSS sampled every 0.2 s; its VmHWM, the kernel's high-water mark, as last seen
    before exit, catches peaks between samples), config.toml's [tiling] section and the exit status."""
    import subprocess
    import tomllib

    try:
        import psutil  # only where /proc is missing (not Linux)
    except ImportError:
        psutil = None
    out = Path(tempfile.mkdtemp(prefix="run-", dir=root)) / "out"
    exe = shutil.which("forestseg") or str(Path(sys.executable).with_name("forestseg"))
    # neither: the in-memory run; "auto": over tiles of the default size
    tiling = ([] if tile_size in (None, "auto") else ["--tile-size", f"{tile_size:g}"]) + \
        ([] if workers is None else ["--workers", str(workers)])
    cmd = [exe, "run", *map(str, paths), "-o", str(out), *tiling, "--quiet"]
    log = out.with_name("stderr.txt")
    peak_rss = peak_hwm = 0.0
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with open(log, "wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        while proc.poll() is None:
            mem = _proc_status_mb(proc.pid)
            if not mem and psutil is not None:
                try:
                    mem = {"VmRSS": psutil.Process(proc.pid).memory_info().rss / 2**20}
                except psutil.Error:
                    pass
            peak_rss = max(peak_rss, mem.get("VmRSS", 0.0))
            peak_hwm = max(peak_hwm, mem.get("VmHWM", 0.0))
            time.sleep(0.2)
    seconds = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # the command and every process it waited for (the local cluster's nannies and workers)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    tiling = {}
    if proc.returncode == 0 and (out / "config.toml").exists():
        with open(out / "config.toml", "rb") as handle:
            tiling = tomllib.load(handle).get("tiling", {})
    lines = log.read_text(errors="replace").strip().splitlines() if proc.returncode else []
    shutil.rmtree(out.parent, ignore_errors=True)
    return {"s": seconds, "rc": proc.returncode, "error": lines[-1] if lines else "", "tiling": tiling,
            "submitter_mb": max(peak_rss, peak_hwm), "sampled_rss_mb": peak_rss, "hwm_mb": peak_hwm, "cpu_s": cpu}


RUN_HEADER = ("| run | files | M points | tiles | workers | s | k pts/s | k pts/s/worker | submitter peak MB "
              "(sampled RSS / HWM) | worker peak MB | read ampl. |\n|---|---|---|---|---|---|---|---|---|---|---|")


def _k(rate):
    """k pts/s: whole numbers, but 3 significant digits for the slow rates of tiny tries."""
    return f"{rate / 1e3:.0f}" if rate >= 1e5 else f"{rate / 1e3:.3g}"


PHASES = []  # (row, {phase: s}) of the rows printed, listed under the table


def run_row(label, n_files, points, workers, result):
    def key(name, fmt):
        value = result["tiling"].get(name)
        return "n/a" if value is None else format(value, fmt)

    s = result["s"]
    if result["rc"]:
        print(f"| {label} | {n_files} | {points / 1e6:.2f} | failed (exit {result['rc']}): {result['error']} "
              f"| {workers} | {s:.1f} | | | | | |", flush=True)
        return
    print(f"| {label} | {n_files} | {points / 1e6:.2f} | {key('tiles', 'd')} | {workers} | {s:.1f} | "
          f"{_k(points / s)} | {_k(points / s / workers)} | {result['submitter_mb']:.0f} "
          f"({result['sampled_rss_mb']:.0f} / {result['hwm_mb']:.0f}) | {key('worker_peak_mb', '.0f')} | "
          f"{key('read_amplification', '.2f')} |", flush=True)
    PHASES.append((f"{label}, {n_files} files, {workers} workers",
                   {**result["tiling"].get("seconds", {}), "cpu": round(result["cpu_s"], 1)}))


def survey_rows(args, rows, root):
    """The `run`, `flat` and `run-workers` series."""
    density, tile, scale = args.survey_density, args.survey_tile_size, args.scale
    print(RUN_HEADER, flush=True)
    if "bcts" in rows:  # issue 22's own table: the four lasR_bcts files, 100 m tiles, 2 workers
        from _realdata import SHARED

        bcts = sorted((SHARED / "lasR_bcts").glob("bcts_*.laz"))
        if len(bcts) < 4:
            print(f"bcts: skipped ({SHARED / 'lasR_bcts'} lacks the four bcts files)", flush=True)
        else:
            # the 100 m tiles, the default tile size ("auto": run's budget of points per tile), in memory
            for paths, tiling, workers in ((bcts[:1], 100.0, 2), (bcts, 100.0, 2), (bcts, "auto", 2),
                                           (bcts, None, None)):
                label = "bcts, " + ("in memory" if tiling is None else "default tiles" if tiling == "auto"
                                    else f"{tiling:g} m tiles")
                result = forestseg_run(paths, tiling, workers, root)
                run_row(label, len(paths), count_points(paths), workers or 1, result)
    if "run" in rows:
        size = args.run_file_size * scale
        n_files = max(1, int(np.ceil(args.run_points * scale**2 / (density * size**2))))
        paths = build_survey(n_files, size, density)
        points = count_points(paths)
        run_tile = None if args.run_tile_size == "auto" else float(args.run_tile_size)
        run_row(f"survey run, {size:g} m files, {args.run_tile_size} tiles", n_files, points, args.run_workers,
                forestseg_run(paths, run_tile, args.run_workers, root))
    peaks = {}
    if "flat" in rows:
        size = args.flat_file_size * scale
        counts = [int(c) for c in args.flat_files.split(",")]
        build_survey(max(counts), size, density)
        for n in counts:
            paths = build_survey(n, size, density)
            result = forestseg_run(paths, tile, args.run_workers, root)
            run_row(f"flat submitter, {size:g} m files, {tile:g} m tiles", n, count_points(paths), args.run_workers,
                    result)
            if not result["rc"]:
                peaks[n] = result["submitter_mb"]
    times = {}
    if "run-workers" in rows:
        size = args.flat_file_size * scale
        paths = build_survey(args.workers_files, size, density)
        points = count_points(paths)
        for workers in (1, 2):
            result = forestseg_run(paths, tile, workers, root)
            run_row(f"workers, {size:g} m files, {tile:g} m tiles", len(paths), points, workers, result)
            if not result["rc"]:
                times[workers] = result["s"], result["cpu_s"]
    for label, seconds in PHASES:
        print(f"phases of {label} (s): " + ", ".join(f"{k} {v:g}" for k, v in seconds.items() if k != "cluster"),
              flush=True)
    if len(peaks) > 1:
        lo, hi = min(peaks), max(peaks)
        print(f"submitter peak RSS by file count: " + ", ".join(f"{n}: {mb:.0f} MB" for n, mb in peaks.items())
              + f"; {hi} files / {lo}: {peaks[hi] / peaks[lo]:.2f} x (target <= 1.25)", flush=True)
    if len(times) == 2:
        (one, cpu_one), (two, cpu_two) = times[1], times[2]
        print(f"2 workers vs 1: {one:.1f} s / {two:.1f} s = {one / two:.2f} x speedup (target >= 1.8)", flush=True)
        # however the work is spread, the cores cannot finish the 2-worker run's CPU seconds sooner than this
        cores = os.cpu_count() or 1
        print(f"CPU seconds: 1 worker {cpu_one:.1f} ({cpu_one / one:.2f} cores busy on average), 2 workers "
              f"{cpu_two:.1f} ({cpu_two / two:.2f} of {cores}); the most speedup {cores} cores allow this work: "
              f"{one:.1f} / ({cpu_two:.1f} / {cores}) = {one * cores / cpu_two:.2f} x", flush=True)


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
    parser.add_argument("--rows", default=",".join(FEATURE_ROWS),
                        help="comma-separated row groups to run: " + ",".join(FEATURE_ROWS + SURVEY_ROWS)
                             + "; 'survey' = " + ",".join(SURVEY_ROWS) + ", 'all' = every group [%(default)s]")
    parser.add_argument("--skip", default="", help="comma-separated row groups to leave out of --rows")
    survey = parser.add_argument_group("survey rows (`forestseg run` as a subprocess)")
    survey.add_argument("--survey-density", type=float, default=15.0, help="ALS pts/m² [%(default)s]")
    survey.add_argument("--survey-tile-size", type=float, default=100.0,
                        help="--tile-size (m) of the flat and run-workers series [%(default)s]")
    survey.add_argument("--run-tile-size", default="auto",
                        help="--tile-size (m) of the run row; auto: forestseg's default [%(default)s]")
    survey.add_argument("--run-points", type=float, default=100_000_000,
                        help="run: survey size in points (times scale²) [%(default)d]")
    survey.add_argument("--run-file-size", type=float, default=500.0, help="run: file side (m) [%(default)s]")
    survey.add_argument("--run-workers", type=int, default=2, help="run and flat: --workers [%(default)s]")
    survey.add_argument("--flat-files", default="1,4,16", help="flat: file counts [%(default)s]")
    survey.add_argument("--flat-file-size", type=float, default=200.0,
                        help="flat and run-workers: file side (m) [%(default)s]")
    survey.add_argument("--workers-files", type=int, default=4, help="run-workers: files [%(default)s]")
    args = parser.parse_args()
    rows = set(filter(None, args.rows.split(",")))
    rows |= set(SURVEY_ROWS) if "survey" in rows else set()
    rows |= set(FEATURE_ROWS + SURVEY_ROWS) if "all" in rows else set()
    rows -= {"survey", "all"} | set(filter(None, args.skip.split(",")))
    unknown = rows - set(FEATURE_ROWS + SURVEY_ROWS)
    if unknown:
        parser.error(f"unknown row groups: {', '.join(sorted(unknown))}")
    skip = set(FEATURE_ROWS) - rows
    start = time.perf_counter()
    if rows & set(SURVEY_ROWS):
        root = Path(tempfile.mkdtemp(prefix="forestseg-scale-"))
        try:
            survey_rows(args, rows, root)
        finally:
            shutil.rmtree(root, ignore_errors=True)
        if not rows & set(FEATURE_ROWS):
            print(f"total {time.perf_counter() - start:.0f} s", flush=True)
            return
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
