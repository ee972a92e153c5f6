"""The ``forestseg`` command line. Every ForestsegError becomes one line on stderr and exit code 2."""
from __future__ import annotations

import argparse
from dataclasses import asdict
import sys
import time
from pathlib import Path

import numpy as np

from . import _outputs, io
from .cloud import PointCloud
from .errors import ForestsegError, InvalidParameterError

_PARAMS_FILE = "{stem}.config.toml"


class Progress:
    """A tqdm bar over the named steps of a command (silent with --quiet)."""

    def __init__(self, steps, quiet: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=len(steps), disable=quiet, file=sys.stderr, leave=False,
                        bar_format="{desc:<28} {bar} {n_fmt}/{total_fmt} [{elapsed}]")
        self.timings: dict[str, float] = {}
        self._current = None
        self._start = time.perf_counter()

    def step(self, name: str):
        self._finish()
        self._current = name
        self.bar.set_description_str(name)

    def _finish(self):
        now = time.perf_counter()
        if self._current is not None:
            self.timings[self._current] = round(now - self._start, 3)
            self.bar.update(1)
        self._start = now

    def close(self):
        self._finish()
        self._current = None
        self.bar.close()


def _check_output(path) -> Path:
    path = Path(path)
    io._suffix(path)  # unknown extension: fail before any work
    return path


def _params_path(out: Path) -> Path:
    return out.with_name(_PARAMS_FILE.format(stem=out.stem))


def _writing(outputs, inputs, dirs=()):
    """Check the outputs against the inputs (before any work) and return the transaction in which the command
    writes them: all renamed into place at the end, or all removed."""
    outputs = [Path(p) for p in outputs if p is not None]
    _outputs.check_outputs(outputs, inputs, dirs=dirs)
    return _outputs.transaction(files=outputs, dirs=dirs)


def _read(path, min_points: int = 2):
    return io.read(path).check(min_points=min_points)


# ----------------------------------------------------------------------------------------------- commands
def _ground_algorithm(args):
    from .pipeline import CSF_KEYS
    from .preprocessing import CSF

    return CSF.preset(args.preset, **{k: getattr(args, k) for k in CSF_KEYS if getattr(args, k) is not None})


def cmd_ground(args):
    out = _check_output(args.output)
    algorithm = _ground_algorithm(args)
    with _writing([out, _params_path(out)], [args.input]):
        _ground(args, out, algorithm)


def _ground(args, out, algorithm):
    from .preprocessing import GROUND, classify_ground, normalize_height

    progress = Progress(["read", "ground filter", "height above ground", "write"], args.quiet)
    progress.step("read")
    cloud = _read(args.input, min_points=3)
    progress.step("ground filter")
    cloud = classify_ground(cloud, algorithm)
    n_ground = int((cloud["classification"] == GROUND).sum())
    progress.step("height above ground")
    cloud = normalize_height(cloud, cell=args.dtm_cell)
    progress.step("write")
    io.write(cloud, out)
    progress.close()
    _write_params(out, args, {"ground": {"csf": algorithm.params(), "dtm_cell": args.dtm_cell}},
                  {"points": len(cloud), "ground_points": n_ground}, progress)
    _say(args, f"{out}: {n_ground} of {len(cloud)} points are ground")


def cmd_height(args):
    out = _check_output(args.output)
    with _writing([out, _params_path(out)], [args.input]):
        _height(args, out)


def _height(args, out):
    from .preprocessing import normalize_height

    progress = Progress(["read", "height above ground", "write"], args.quiet)
    progress.step("read")
    cloud = _read(args.input)
    progress.step("height above ground")
    cloud = normalize_height(cloud, cell=args.dtm_cell)
    progress.step("write")
    io.write(cloud, out)
    progress.close()
    _write_params(out, args, {"height": {"dtm_cell": args.dtm_cell}}, {"points": len(cloud)}, progress)
    _say(args, f"{out}: HeightAboveGround added to {len(cloud)} points")


def _tiling_requested(args) -> bool:
    return len(args.input) > 1 or any(getattr(args, n) is not None for n in ("tile_size", "buffer", "workers",
                                                                            "scheduler"))


def _tiled_outputs(args) -> tuple[list[Path], list[Path]]:
    from .tiling import expand_inputs

    inputs = expand_inputs(args.input)
    if len(inputs) == 1 and not Path(args.output).is_dir() and Path(args.output).suffix:
        return inputs, [_check_output(args.output)]
    out_dir = Path(args.output)
    if out_dir.suffix.lower() in io.SUFFIXES:
        raise InvalidParameterError(f"{out_dir}: with several inputs, -o must be a directory")
    names = [p.name for p in inputs]
    if len(set(names)) != len(names):
        raise InvalidParameterError("inputs with the same file name would overwrite each other in the output directory")
    return inputs, [out_dir / name for name in names]


def cmd_features(args):
    from .features import PAPER_FEATURES

    names = [n.strip() for n in args.features.split(",") if n.strip()] if args.features else list(PAPER_FEATURES)
    if _tiling_requested(args):
        from .features import _check_features, _check_radius
        from .tiling import FeaturesStage, run_tiled

        _check_features(names), _check_radius(args.radius)  # fail before starting a cluster
        inputs, outputs = _tiled_outputs(args)
        settings = [_params_path(o) for o in outputs]
        with _writing([*outputs, *settings], inputs):
            summary = run_tiled(FeaturesStage(args.radius, tuple(names)), inputs, outputs, tile_size=args.tile_size,
                                buffer=args.buffer, workers=args.workers, scheduler=args.scheduler, quiet=args.quiet)
            _write_tiled_params(args, inputs, outputs, {"features": {"radius": args.radius, "features": names}},
                                summary)
        _say(args, f"{len(outputs)} file(s), {summary['points']} points, {summary['tiles']} tiles of "
                   f"{summary['tile_size']:g} m (buffer {summary['buffer']:g} m)")
        return
    args.input = args.input[0]
    out = _check_output(args.output)
    with _writing([out, _params_path(out)], [args.input]):
        _features(args, out, names)


def _features(args, out, names):
    from .features import compute_features

    progress = Progress(["read", "features", "write"], args.quiet)
    progress.step("read")
    cloud = _read(args.input)
    progress.step("features")
    values = compute_features(cloud.xyz, args.radius, names)
    # float64 so that tiled and untiled runs agree to the last digit
    fields = {name: (v.astype(np.int32) if name == "number_of_neighbors" else v) for name, v in values.items()}
    progress.step("write")
    io.write(cloud.with_fields(**fields), out)
    progress.close()
    undefined = {name: int(np.isnan(v).sum()) for name, v in fields.items() if v.dtype.kind == "f"}
    _write_params(out, args, {"features": {"radius": args.radius, "features": names}},
                  {"points": len(cloud), "undefined": undefined}, progress)
    _say(args, f"{out}: {len(names)} features on {len(cloud)} points (radius {args.radius} m)")


def cmd_layers(args):
    from .layers import vegetation_layers

    try:
        heights = tuple(float(h) for h in args.heights.split(","))
    except ValueError:
        raise InvalidParameterError(f"layers: --heights must be two numbers like 0.5,2, got {args.heights!r}") from None
    names = [n.strip() for n in args.features.split(",") if n.strip()] if args.features else None
    from .layers import OUTPUT_FILES

    if _tiling_requested(args):
        from .tiling import tiled_layers

        inputs, outputs = _tiled_outputs(args)
        tables = [Path(args.output) / n for n in OUTPUT_FILES if n != "layers.laz"]
        with _writing([*outputs, *tables], inputs):
            result = tiled_layers(inputs, outputs, Path(args.output), args.radius, width=args.width, min_points=args.min_points,
                                  heights=heights, height_ref=args.height_ref, features=names,
                                  asprs_classes=args.asprs_classes, tile_size=args.tile_size, buffer=args.buffer,
                                  workers=args.workers, scheduler=args.scheduler, quiet=args.quiet)
    else:
        args.input = args.input[0]
        if Path(args.output).exists() and not Path(args.output).is_dir():
            raise InvalidParameterError(f"{args.output}: exists and is not a folder")
        with _writing([Path(args.output) / n for n in OUTPUT_FILES], [args.input]):
            result = vegetation_layers(_read(args.input), args.radius, width=args.width, min_points=args.min_points,
                                       heights=heights, height_ref=args.height_ref, features=names,
                                       out_dir=args.output, asprs_classes=args.asprs_classes, quiet=args.quiet)
    _report_layers(args, result)


def _report_layers(args, result):
    fixed = ", ".join(f"{h:g}" for h in result.borders_fixed)
    found = ", ".join(f"{h:g}" for h in result.borders_detected) or "none"
    _say(args, f"{args.output}: {len(result.height_slices['z_min'])} height slices; layer borders {fixed} m "
               f"(from the profiles: {found} m)")


def cmd_trees(args):
    from .pipeline import tree_algorithm

    algorithm = tree_algorithm(args.method, args.preset, args.seed)
    if _tiling_requested(args):
        from .tiling import TreesStage, run_tiled

        inputs, outputs = _tiled_outputs(args)
        if args.trees_csv:
            raise InvalidParameterError("trees: --trees-csv is not available for tiled runs yet")
        settings = [_params_path(o) for o in outputs]
        with _writing([*outputs, *settings], inputs):
            summary = run_tiled(TreesStage(algorithm), inputs, outputs, tile_size=args.tile_size, buffer=args.buffer,
                                workers=args.workers, scheduler=args.scheduler, quiet=args.quiet)
            _write_tiled_params(args, inputs, outputs, {"trees": {"method": args.method, **algorithm.params()}},
                                summary)
        _say(args, f"{len(outputs)} file(s), {summary['points']} points, {summary['tiles']} tiles of "
                   f"{summary['tile_size']:g} m (buffer {summary['buffer']:g} m)")
        return
    args.input = args.input[0]
    out = _check_output(args.output)
    trees_csv = Path(args.trees_csv) if args.trees_csv else None
    with _writing([out, _params_path(out), trees_csv], [args.input]):
        _trees(args, out, trees_csv, algorithm)


def _trees(args, out, trees_csv, algorithm):
    from .trees import segment_trees

    progress = Progress(["read", "segment trees", "write"], args.quiet)
    progress.step("read")
    cloud = _read(args.input)
    progress.step("segment trees")
    labelled, table, info = segment_trees(cloud, algorithm, return_info=True)
    progress.step("write")
    io.write(labelled, out)
    if trees_csv:
        io.write_table_csv(table, trees_csv)
    progress.close()
    results = {"points": len(cloud), "trees": len(table["treeID"]),
               **{k: v for k, v in info.items() if isinstance(v, (int, float, str, bool))}}
    _write_params(out, args, {"trees": {"method": args.method, **algorithm.params()}}, results, progress)
    _say(args, f"{out}: {len(table['treeID'])} trees")


def cmd_evaluate(args):
    import json

    from .evaluation import evaluate_cloud

    positions = args.positions or (Path(args.reference).suffix.lower() == ".csv" and not args.reference_field)
    report = evaluate_cloud(io.read(args.prediction), args.reference, field=args.field,
                            reference_field=args.reference_field or "treeID", positions=positions,
                            max_distance=args.max_distance, max_height_diff=args.max_height_diff,
                            min_iou=args.min_iou)["table"]
    if args.table:
        width = max(len(k) for k in report)
        print("\n".join(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}"
                        for k, v in report.items()))
    else:
        print(json.dumps(report, indent=1))


def cmd_run(args):
    from ._config import load_config
    from .pipeline import run
    from .tiling import expand_inputs

    config, given = load_config(args.config)
    inputs = expand_inputs(args.input)
    run(inputs, args.output, config, given, reference=args.reference, overwrite=args.overwrite, quiet=args.quiet)
    print(Path(args.output) / "report.html")


def cmd_config(args):
    from ._config import DEFAULTS, to_toml

    print(to_toml(DEFAULTS), end="")


def cmd_view(args):
    from .report import write_viewer

    out = _check_html(args.output)
    with _writing([out], [args.input]):
        cloud = _read(args.input)
        write_viewer(cloud, out, color_by=args.color_by)
    _say(args, f"{out}: viewer of {len(cloud)} points")


def _check_html(path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in (".html", ".htm"):
        raise InvalidParameterError(f"{path}: the viewer is an .html file")
    return path


def cmd_outliers(args):
    from .pipeline import outlier_algorithm

    out = _check_output(args.output)

    algorithm = outlier_algorithm(args.method, args.k, args.multiplier, args.radius, args.min_neighbors)
    with _writing([out, _params_path(out)], [args.input]):
        _outliers(args, out, algorithm)


def _outliers(args, out, algorithm):
    from .preprocessing import NOISE, classify_outliers

    progress = Progress(["read", "outliers", "write"], args.quiet)
    progress.step("read")
    cloud = _read(args.input)
    progress.step("outliers")
    result = classify_outliers(cloud, algorithm, action=args.action)
    noise_before = int(np.count_nonzero(cloud.attrs.get("classification", np.zeros(0)) == NOISE))
    if args.action == "drop":
        n_outliers = len(cloud) - len(result)
    else:
        n_outliers = int(np.count_nonzero(result["classification"] == NOISE)) - noise_before
    progress.step("write")
    io.write(result, out)
    progress.close()
    _write_params(out, args, {"outliers": {"method": args.method, "action": args.action, **asdict(algorithm)}},
                  {"points": len(cloud), "outliers": n_outliers}, progress)
    verb = "removed" if args.action == "drop" else "flagged as class 7"
    _say(args, f"{out}: {n_outliers} of {len(cloud)} points {verb}")


def cmd_voxelize(args):
    out = _check_output(args.output)
    if not (np.isfinite(args.size) and args.size > 0):
        raise InvalidParameterError(f"voxelize: --size must be a positive number, got {args.size}")
    with _writing([out, _params_path(out)], [args.input]):
        _voxelize(args, out)


def _voxelize(args, out):
    from .preprocessing import voxelize

    progress = Progress(["read", "voxelize", "write"], args.quiet)
    progress.step("read")
    cloud = _read(args.input)
    progress.step("voxelize")
    voxels, _ = voxelize(cloud, args.size)
    progress.step("write")
    io.write(voxels, out)
    progress.close()
    _write_params(out, args, {"voxelize": {"voxel_size": args.size}},
                  {"points": len(cloud), "voxels": len(voxels)}, progress)
    _say(args, f"{out}: {len(voxels)} voxels from {len(cloud)} points")


def cmd_synth(args):
    from .synth import make_plot, write_stems_csv

    out = _check_output(args.output)
    stems_csv = Path(args.stems_csv) if args.stems_csv else out.with_name(out.stem + "_stems.csv")
    with _writing([out, stems_csv], []):
        cloud, stems = make_plot(seed=args.seed, kind=args.kind, platform=args.platform, size=args.size,
                                 density=args.density)
        io.write(cloud, out)
        write_stems_csv(stems, stems_csv)
    _say(args, f"{out}: {len(cloud)} points, {len(stems['treeID'])} trees; stems in {stems_csv}")


def cmd_info(args):
    cloud = io.read(args.input)
    fields = [args.field] if args.field else cloud.field_names()
    lines = [f"{args.input}: {len(cloud)} points"]
    for name in fields:
        values = np.asarray(cloud[name])
        finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values
        low, high = (finite.min(), finite.max()) if len(finite) else (np.nan, np.nan)
        lines.append(f"  {name:<24} {str(values.dtype):<8} min {low:.6g}  max {high:.6g}")
    print("\n".join(lines))


def cmd_demo(args):
    from ._config import load_config
    from .pipeline import run
    from .synth import make_plot, write_stems_csv

    from .pipeline import check_out_dir

    out_dir = Path(args.output)
    check_out_dir(out_dir, True, keep=("input",))  # a demo replaces an earlier demo, never the user's files
    cloud, stems = make_plot(seed=args.seed)
    inputs_dir = out_dir / "input"
    plot, reference = inputs_dir / "synthetic_plot.laz", inputs_dir / "reference.laz"
    # the reference keeps the true treeID; the cloud the stages see has no tree ids and no ground class
    io.write(cloud, reference)
    attrs = {name: values for name, values in cloud.attrs.items() if name != "treeID"}
    attrs["classification"] = np.ones(len(cloud), np.uint8)
    io.write(PointCloud(cloud.xyz, attrs), plot)
    write_stems_csv(stems, inputs_dir / "stems.csv")
    config, given = load_config(None)
    summary = run([plot], out_dir, config, given, reference=reference, overwrite=True, quiet=args.quiet,
                  keep=("input",))
    print(summary["report"])


def _write_params(out: Path, args, config: dict, results: dict, progress: Progress) -> None:
    from ._config import write_config

    inputs = {"input": str(args.input), "output": str(out)}
    write_config(_params_path(out), args.command, {**inputs, **config, "results": results,
                                                   "timings_s": progress.timings})


def _write_tiled_params(args, inputs, outputs, config: dict, summary: dict) -> None:
    """One settings file per output of a tiled run: what was computed, from which input, over which tiles."""
    from ._config import write_config

    tiling = {k: v for k, v in summary.items() if v is not None}
    for path, out in zip(inputs, outputs):
        write_config(_params_path(out), args.command, {"input": str(path), "output": str(out), **config,
                                                      "tiling": tiling})


def _say(args, message: str) -> None:
    if not args.quiet:
        print(message)


# ----------------------------------------------------------------------------------------------- parser
def _positive_float(text: str) -> float:
    value = float(text)
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _tiling_options(p) -> None:
    group = p.add_argument_group("tiles (used with several inputs or any of these options)")
    group.add_argument("--tile-size", type=_positive_float, help="tile side, m [from a 4 M points per tile budget]")
    group.add_argument("--buffer", type=float, help="margin read around each tile, m [what the stage needs]")
    group.add_argument("--workers", type=int, help="local worker processes [one per core]")
    group.add_argument("--scheduler", help="address of a running Dask scheduler, e.g. tcp://127.0.0.1:8786")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summaries")
    common.add_argument("--debug", action="store_true", help="show the traceback of errors")

    parser = argparse.ArgumentParser(prog="forestseg", parents=[common],
                                     description="Individual trees and vegetation layers from forest LiDAR.")
    parser.add_argument("--version", action="version", version=f"forestseg {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name, func, help_text):
        p = sub.add_parser(name, parents=[common], help=help_text, description=help_text)
        p.set_defaults(func=func)
        return p

    p = command("ground", cmd_ground, "Classify ground with the cloth simulation filter (2 ground, 1 other) "
                                      "and add HeightAboveGround.")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--preset", choices=["default", "flat", "steep"], default="default",
                   help="CSF parameter set [default]")
    p.add_argument("--cloth-resolution", type=_positive_float, help="cloth grid spacing, m [preset: 1.0]")
    p.add_argument("--rigidness", type=int, choices=[1, 2, 3], help="cloth stiffness [preset: 1]")
    p.add_argument("--class-threshold", type=_positive_float, help="max distance to the cloth for ground, m [0.5]")
    p.add_argument("--time-step", type=_positive_float, help="simulation time step [0.65]")
    p.add_argument("--iterations", type=int, help="max simulation iterations [500]")
    p.add_argument("--slope-smooth", action=argparse.BooleanOptionalAction, default=None,
                   help="post-process the cloth on steep slopes [preset: on]")
    p.add_argument("--dtm-cell", type=_positive_float, default=0.5,
                   help="ground thinning cell for the TIN behind HeightAboveGround, m [0.5]")

    p = command("height", cmd_height, "Add HeightAboveGround from the ground points (class 2) of the file.")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--dtm-cell", type=_positive_float, default=0.5,
                   help="ground thinning cell for the TIN, m [0.5]")

    p = command("features", cmd_features, "Per-point geometric features in a radius (CloudCompare definitions).")
    p.add_argument("input", nargs="+", help="file(s), directories or glob patterns")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--radius", type=float, required=True, help="neighbourhood radius, m")
    p.add_argument("--features", help="comma-separated names [the paper's eight: roughness, volume_density, "
                                      "normal_change_rate, planarity, linearity, sphericity, surface_variation, pca1]")
    _tiling_options(p)

    p = command("layers", cmd_layers, "Vegetation layers: mean features per height and vertical slice, "
                                      "low / medium / high layers, profiles and tables in a directory.")
    p.add_argument("input", nargs="+", help="file(s), directories or glob patterns")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--radius", type=float, required=True, help="feature neighbourhood radius, m")
    p.add_argument("--width", type=float, default=0.5, help="slice width, m [0.5]")
    p.add_argument("--min-points", type=int, default=1000, help="slices with fewer points are dropped [1000]")
    p.add_argument("--heights", default="0.5,2", help="low/medium and medium/high borders, m [0.5,2]")
    p.add_argument("--height-ref", choices=["ground", "lowest"], default="ground",
                   help="ground: HeightAboveGround (ground classes, else CSF); lowest: from the lowest point, "
                        "as in the paper [ground]")
    p.add_argument("--features", help="comma-separated feature names [the paper's eight]")
    p.add_argument("--asprs-classes", action="store_true", help="set Classification 3/4/5 for low/medium/high")
    _tiling_options(p)

    p = command("trees", cmd_trees, "Individual trees: treeID on every point (graph autoencoder or CHM baseline).")
    p.add_argument("input", nargs="+", help="file(s), directories or glob patterns")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--method", choices=["gae", "chm"], default="gae",
                   help="gae: graph-autoencoder link prediction; chm: CHM local maxima + region growing [gae]")
    p.add_argument("--preset", choices=["default", "paper"], default="default",
                   help="GAE configuration: the best measured here, or the published one [default]")
    p.add_argument("--trees-csv", help="write the per-tree table here")
    p.add_argument("--seed", type=int, default=0, help="random seed [0]")
    _tiling_options(p)

    p = command("evaluate", cmd_evaluate, "Score a segmentation against a reference (JSON on stdout).")
    p.add_argument("prediction", help="segmented cloud (treeID)")
    p.add_argument("--reference", required=True, help="reference cloud (with --reference-field) or stem CSV")
    p.add_argument("--field", default="treeID", help="tree id field of the prediction [treeID]")
    p.add_argument("--reference-field", help="tree id field of the reference cloud (FOR-instance, point IoU)")
    p.add_argument("--positions", action="store_true",
                   help="the reference is a CSV of stem positions (x, y[, height]): the GAE paper's matching")
    p.add_argument("--max-distance", type=_positive_float, default=2.0, help="position matching: max distance, m [2]")
    p.add_argument("--max-height-diff", type=_positive_float, default=3.0,
                   help="position matching: max height difference, m [3]")
    p.add_argument("--min-iou", type=_positive_float, default=0.5, help="instance matching: IoU threshold [0.5]")
    p.add_argument("--table", action="store_true", help="a readable table instead of JSON")

    p = command("outliers", cmd_outliers, "Flag (class 7) or drop statistical outliers.")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--method", choices=["statistical", "radius"], default="statistical",
                   help="statistical: k-NN mean distance (PDAL/PCL/Open3D); radius: the GAE paper's [statistical]")
    p.add_argument("--k", type=int, default=8, help="neighbours for the statistical method [8]")
    p.add_argument("--multiplier", type=_positive_float, default=2.0, help="threshold in standard deviations [2.0]")
    p.add_argument("--radius", type=_positive_float, default=1.0, help="neighbourhood radius of the radius method, m [1.0]")
    p.add_argument("--min-neighbors", type=int, default=1, help="radius method: fewer neighbours is an outlier [1]")
    p.add_argument("--action", choices=["flag", "drop"], default="flag", help="flag as class 7 or drop [flag]")

    p = command("voxelize", cmd_voxelize, "Voxel-centroid downsampling (one point per occupied voxel).")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--size", type=float, required=True, help="voxel edge length, m")

    p = command("synth", cmd_synth, "Synthesise a forest plot with exact tree ids (treeID) and stem positions.")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--seed", type=int, default=0, help="random seed [0]")
    p.add_argument("--kind", choices=["plantation", "natural"], default="plantation", help="[plantation]")
    p.add_argument("--platform", choices=["backpack", "tls", "mls", "airborne", "als", "uav"], default="backpack",
                   help="scanner-like density profile [backpack]")
    p.add_argument("--size", type=_positive_float, default=30.0, help="plot side, m [30]")
    p.add_argument("--density", type=_positive_float, default=400.0, help="points per m2 [400]")
    p.add_argument("--stems-csv", help="stem table path [OUTPUT stem + _stems.csv]")

    p = command("info", cmd_info, "Print the point count and the range of every field (or one field).")
    p.add_argument("input")
    p.add_argument("--field", help="only this field")

    p = command("run", cmd_run, "The whole chain: outliers, ground, height, features, layers, trees; GIS "
                                "outputs and an HTML report in a directory.")
    p.add_argument("input", nargs="+", help="file(s), directories or glob patterns")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--config", help="TOML configuration (see `forestseg config --default`)")
    p.add_argument("--reference", help="reference trees: a cloud with treeID (same points) or a stem CSV")
    p.add_argument("--overwrite", action="store_true", help="replace another run's results in the directory")

    p = command("config", cmd_config, "Print the configuration of `forestseg run`.")
    p.add_argument("--default", action="store_true", required=True, help="the full default configuration")

    p = command("view", cmd_view, "Interactive 3D viewer of a cloud, as one offline HTML file.")
    p.add_argument("input")
    p.add_argument("-o", "--output", required=True, help="the .html file")
    p.add_argument("--color-by", help="field to colour by at first [treeID, else height]")

    p = command("demo", cmd_demo, "Synthesise a plot with its reference and run the whole chain on it "
                                  "(prints the report's path).")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--seed", type=int, default=0)
    return parser


def _one_line(error: BaseException) -> str:
    """The message of any error as one line: the error boundary of the command line."""
    if isinstance(error, ForestsegError):
        text = str(error)
    elif isinstance(error, OSError):
        names = [str(n) for n in (error.filename, error.filename2) if n is not None]
        reason = error.strerror or str(error) or type(error).__name__
        text = f"{' -> '.join(names)}: {reason}" if names else reason
    elif isinstance(error, MemoryError):
        text = f"not enough memory ({error or 'allocation failed'}); try smaller tiles or a smaller input"
    elif isinstance(error, RecursionError):
        text = "input nested too deeply to parse"
    else:
        text = f"{type(error).__name__}: {error}"
    return " ".join(text.split()) or type(error).__name__


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with _outputs.signals_as_interrupts():
            args.func(args)
    except KeyboardInterrupt as error:  # Ctrl-C or SIGTERM: the temporaries are gone already
        if args.debug:
            raise
        terminated = isinstance(error, _outputs.Terminated)
        print(f"forestseg {args.command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return 143 if terminated else 130
    except Exception as error:  # every error is one line and exit 2; --debug shows where it came from
        if args.debug:
            raise
        print(f"forestseg {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
