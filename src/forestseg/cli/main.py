"""The ``forestseg`` command line. Every ForestsegError becomes one line on stderr and exit code 2."""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
from pathlib import Path

import numpy as np

from ..core import outputs as output_files
from .. import io
from ..core.params import AUTO, add_arguments, given_arguments, params_of
from ..core.cloud import PointCloud
from ..core.fields import settle_inputs, stash_inputs
from ..core.errors import ForestsegError, InvalidParameterError
from ..core.progress import Progress
from ..products.summary import counted

log = logging.getLogger("forestseg")

_PARAMS_FILE = "{stem}.config.toml"


def _check_output(path) -> Path:
    path = Path(path)
    io.file_type(path)  # unknown extension: fail before any work
    return path


def _params_path(out: Path) -> Path:
    return out.with_name(_PARAMS_FILE.format(stem=out.stem))


def _writing(outputs, inputs, dirs=()):
    """Check the outputs against the inputs (before any work) and return the transaction in which the command
    writes them: all renamed into place at the end, or all removed."""
    outputs = [Path(p) for p in outputs if p is not None]
    output_files.check_outputs(outputs, inputs, dirs=dirs)
    return output_files.transaction(files=outputs, dirs=dirs)


def _read(path, min_points: int = 2):
    return io.read(path).check(min_points=min_points)


# ----------------------------------------------------------------------------------------------- commands
def _ground_algorithm(args):
    from ..preprocessing import CSF

    return CSF.preset(args.preset, **given_arguments(args, CSF.PARAMS, "ground"))


def cmd_ground(args):
    out = _check_output(args.output)
    algorithm = _ground_algorithm(args)
    dtm_cell = _height_cell(args)
    with _writing([out, _params_path(out)], [args.input]):
        _ground(args, out, algorithm, dtm_cell)


def _ground(args, out, algorithm, dtm_cell):
    from ..preprocessing import GROUND, classify_ground, normalize_height

    progress = Progress(["read", "ground filter", "height above ground", "write"], args.quiet)
    progress.step("read")
    cloud, copies = stash_inputs(_read(args.input, min_points=3), ("HeightAboveGround",))
    progress.step("ground filter")
    cloud = classify_ground(cloud, algorithm)
    n_ground = int((cloud["classification"] == GROUND).sum())
    progress.step("height above ground")
    cloud = normalize_height(cloud, cell=dtm_cell)
    progress.step("write")
    io.write(settle_inputs(cloud, copies, "ground"), out)
    progress.close()
    _write_params(out, args, {"ground": {"use_existing": False, "preset": args.preset, **algorithm.params(),
                                         "dtm_cell": dtm_cell}},
                  {"points": len(cloud), "ground_points": n_ground}, progress)
    _say(args, f"{out}: {n_ground} of {len(cloud)} points are ground")


def _height_cell(args) -> float:
    from ..preprocessing import HEIGHT_PARAMS

    return given_arguments(args, HEIGHT_PARAMS, args.command).get("dtm_cell", HEIGHT_PARAMS[0].default)


def cmd_height(args):
    out = _check_output(args.output)
    dtm_cell = _height_cell(args)
    with _writing([out, _params_path(out)], [args.input]):
        _height(args, out, dtm_cell)


def _height(args, out, dtm_cell):
    from ..preprocessing import normalize_height

    progress = Progress(["read", "height above ground", "write"], args.quiet)
    progress.step("read")
    cloud, copies = stash_inputs(_read(args.input), ("HeightAboveGround",))
    progress.step("height above ground")
    cloud = normalize_height(cloud, cell=dtm_cell)
    progress.step("write")
    io.write(settle_inputs(cloud, copies, "height"), out)
    progress.close()
    _write_params(out, args, {"ground": {"dtm_cell": dtm_cell}}, {"points": len(cloud)}, progress)
    _say(args, f"{out}: HeightAboveGround added to {len(cloud)} points")


def _tiling_requested(args) -> bool:
    """Whether the command runs over tiles: several inputs or a tiling option. Every tiling option is checked
    here, tiles or not, and a single folder or glob pattern becomes the files it names (args.input)."""
    from ..engine.tiling import check_tiling, expand_inputs

    check_tiling(args.tile_size, args.buffer, args.workers, args.scheduler, args.worker_timeout)
    if len(args.input) == 1 and not os.path.isfile(args.input[0]) and (
            os.path.isdir(args.input[0]) or any(ch in args.input[0] for ch in "*?[")):
        args.input = [str(p) for p in expand_inputs(args.input)]
    return len(args.input) > 1 or any(getattr(args, n) is not None for n in ("tile_size", "buffer", "workers",
                                                                            "scheduler"))


def _done_tiles(args, summary: dict) -> None:
    """A tiled run that succeeded removes its work folder (tile results, manifest) unless --keep-work."""
    import shutil

    work = summary.get("work_dir")
    if work and not args.keep_work:
        shutil.rmtree(work, ignore_errors=True)
    elif work:
        log.info("tiles' work folder kept: %s", work)


def _tiled_outputs(args) -> tuple[list[Path], list[Path]]:
    from ..engine.tiling import check_tiling, expand_inputs

    check_tiling(args.tile_size, args.buffer, args.workers, args.scheduler, args.worker_timeout)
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


def _command_features():
    from ..features.geometric import COMMAND_RADIUS, FEATURES_PARAMS

    return (COMMAND_RADIUS, *FEATURES_PARAMS[1:])


def _take_radius(args, decided) -> None:
    """args.radius "auto" in metres from the survey `decided`, as ``forestseg run`` derives it."""
    from ..features.geometric import feature_radius

    args.radius = feature_radius(decided.airborne, decided.spacing_m)
    _say(args, f"radius auto: {args.radius:g} m ({decided.points_per_m2:.3g} points/m², {decided.platform})")


def _files_radius(args, inputs) -> None:
    if args.radius == AUTO:
        from ..products.run import survey_files

        _take_radius(args, survey_files(inputs))


def cmd_features(args):
    from ..features.geometric import FEATURE_DTYPE, PAPER_FEATURES

    given = given_arguments(args, (*_command_features(), FEATURE_DTYPE), "features")
    names, args.radius = given.get("features", list(PAPER_FEATURES)), given.get("radius", AUTO)
    args.dtype = given.get("dtype", FEATURE_DTYPE.default)
    if _tiling_requested(args):
        from ..core.fields import InputFieldsKept, kept_fields
        from ..engine.tiling import run_tiled
        from ..stages import FeaturesStage

        inputs, outputs = _tiled_outputs(args)
        settings = [_params_path(o) for o in outputs]
        with _writing([*outputs, *settings], inputs):
            _files_radius(args, inputs)
            kept = InputFieldsKept(kept_fields(inputs, names, "features"))
            summary = run_tiled(FeaturesStage(args.radius, tuple(names), dtype=args.dtype), inputs, outputs,
                                tile_size=args.tile_size,
                                buffer=args.buffer, workers=args.workers, scheduler=args.scheduler, quiet=args.quiet,
                                worker_timeout=args.worker_timeout, finish=lambda: kept)
            _write_tiled_params(args, inputs, outputs, {"features": {"radius": args.radius, "features": names,
                                                                      "dtype": args.dtype}}, summary)
        _done_tiles(args, summary)
        _say(args, f"{counted(len(outputs), 'file')}, {counted(summary['points'], 'point')}, "
                   f"{counted(summary['tiles'], 'tile')} of {summary['tile_size']:g} m "
                   f"(buffer {summary['buffer']:g} m)")
        return
    args.input = args.input[0]
    out = _check_output(args.output)
    with _writing([out, _params_path(out)], [args.input]):
        _features(args, out, names)


def _features(args, out, names):
    from ..features.geometric import compute_features, written_features

    progress = Progress(["read", "features", "write"], args.quiet)
    progress.step("read")
    cloud, copies = stash_inputs(_read(args.input), names)
    if args.radius == AUTO:
        from ..preprocessing import flagged_survey

        _take_radius(args, flagged_survey(cloud))
    progress.step("features")
    # written as tiled runs write them (FeaturesStage): float32 unless --dtype float64
    fields = written_features(compute_features(cloud.xyz, args.radius, names), args.dtype)
    progress.step("write")
    io.write(settle_inputs(cloud.with_fields(**fields), copies, "features"), out)
    progress.close()
    undefined = {name: int(np.isnan(v).sum()) for name, v in fields.items() if v.dtype.kind == "f"}
    _write_params(out, args, {"features": {"radius": args.radius, "features": names, "dtype": args.dtype}},
                  {"points": len(cloud), "undefined": undefined}, progress)
    _say(args, f"{out}: {len(names)} features on {len(cloud)} points (radius {args.radius} m)")


def cmd_layers(args):
    from ..core.params import check_values
    from ..layers.vegetation import LAYERS_PARAMS, OUTPUT_FILES, vegetation_layers

    v = check_values("layers", LAYERS_PARAMS, given_arguments(args, LAYERS_PARAMS, "layers"))
    f = given_arguments(args, _command_features(), "layers")
    heights, names, args.radius = tuple(v["heights"]), f.get("features"), f.get("radius", AUTO)
    args.width, args.min_points, args.height_ref = v["width"], v["min_points"], v["height_ref"]
    if _tiling_requested(args):
        from ..engine.tiling import tiled_layers

        inputs, outputs = _tiled_outputs(args)
        if len(inputs) == 1:  # the file of the in-memory command
            outputs = [Path(args.output) / "layers.laz"]
        tables = [Path(args.output) / n for n in OUTPUT_FILES if n != "layers.laz"]
        with _writing([*outputs, *tables], inputs):
            _files_radius(args, inputs)
            result = tiled_layers(inputs, outputs, Path(args.output), args.radius, width=args.width,
                                  min_points=args.min_points, heights=heights, height_ref=args.height_ref,
                                  features=names, asprs_classes=args.asprs_classes, tile_size=args.tile_size,
                                  buffer=args.buffer, workers=args.workers, scheduler=args.scheduler, quiet=args.quiet,
                                  worker_timeout=args.worker_timeout)
        _done_tiles(args, result.params["tiling"])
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
    derived = result.params.get("derived", {})
    if "layers.min_points" in derived or "features.radius" in derived:
        _say(args, "auto: " + ", ".join(f"{k.split('.')[1]} {derived[k]:g}" for k in ("features.radius",
                                                                                    "layers.min_points") if k in derived))
    fixed = ", ".join(f"{h:g}" for h in result.borders_fixed)
    found = ", ".join(f"{h:g}" for h in result.borders_detected) or "none"
    _say(args, f"{args.output}: {len(result.height_slices['z_min'])} height slices; layer borders {fixed} m "
               f"(from the profiles: {found} m)")


def cmd_trees(args):
    algorithm = _method_algorithm(args, "trees")
    if _tiling_requested(args):
        import tempfile

        from ..core.fields import InputFieldsKept, kept_fields
        from ..engine.tiling import run_tiled
        from ..products.run import survey_files
        from ..products.tiled import TreeSpool
        from ..stages import TreesStage

        inputs, outputs = _tiled_outputs(args)
        trees_csv = Path(args.trees_csv) if args.trees_csv else None
        settings = [_params_path(o) for o in outputs]
        with _writing([*outputs, *settings, trees_csv], inputs), contextlib.ExitStack() as stack:
            decided = survey_files(inputs, args.platform or "auto")  # one platform for every tile
            small = 0
            # the tiles' tree rows wait on disk, a tile at a time in memory
            spool = TreeSpool(Path(stack.enter_context(tempfile.TemporaryDirectory()))) if trees_csv else None
            # the input's heights are the ones the trees use: only its tree ids need a copy
            kept = InputFieldsKept(kept_fields(inputs, ["treeID"], "trees"))

            def gather(name, products, offset):
                nonlocal small
                products = products or {}
                small += products.get("small_crown_points", 0)
                rows = products.get("trees")
                if spool is not None and rows is not None and len(rows["treeID"]):
                    spool.add({**rows, "treeID": np.asarray(rows["treeID"], np.int64) + offset}, {})

            summary = run_tiled(TreesStage(algorithm, decided), inputs, outputs, tile_size=args.tile_size,
                                buffer=args.buffer, workers=args.workers, scheduler=args.scheduler,
                                quiet=args.quiet, worker_timeout=args.worker_timeout, on_products=gather,
                                finish=lambda: kept)
            if spool is not None:
                spool.write_csv(trees_csv, summary["ids"].get("treeID", []))
            if small:
                log.info("trees: %d points in crowns too small for a tree are in none", small)
            _write_tiled_params(args, inputs, outputs, {"trees": {"method": args.method, **algorithm.params()}},
                                summary, {"n_small_crown_points_dropped": small})
        _done_tiles(args, summary)
        ids = set()
        for path in outputs:  # tree ids are unique across the tiles and the files
            ids.update(np.unique(np.asarray(io.read(path)["treeID"])).tolist())
        n_trees = len(ids - {0})
        _say(args, f"{counted(len(outputs), 'file')}, {counted(summary['points'], 'point')}, "
                   f"{counted(n_trees, 'tree')}, {counted(summary['tiles'], 'tile')} of {summary['tile_size']:g} m "
                   f"(buffer {summary['buffer']:g} m)")
        return
    args.input = args.input[0]
    out = _check_output(args.output)
    trees_csv = Path(args.trees_csv) if args.trees_csv else None
    with _writing([out, _params_path(out), trees_csv], [args.input]):
        _trees(args, out, trees_csv, algorithm)


def _trees(args, out, trees_csv, algorithm):
    from ..trees import segment_trees

    progress = Progress(["read", "segment trees", "write"], args.quiet)
    progress.step("read")
    cloud, copies = stash_inputs(_read(args.input), ("treeID", "HeightAboveGround"))
    progress.step("segment trees")
    labelled, table, info = segment_trees(cloud, algorithm, return_info=True, platform=args.platform)
    progress.step("write")
    io.write(settle_inputs(labelled, copies, "trees"), out)
    if trees_csv:
        from ..trees.columns import written_trees

        io.write_table_csv(written_trees(table), trees_csv)
    progress.close()
    results = {"points": len(cloud), "trees": len(table["treeID"]),
               **{k: v for k, v in info.items() if isinstance(v, (int, float, str, bool))}}
    _write_params(out, args, {"trees": {"method": args.method, **algorithm.params()}}, results, progress)
    _say(args, f"{out}: {len(table['treeID'])} trees")


def cmd_evaluate(args):
    import json

    from ..evaluation.matching import TREE_LISTS, evaluate_cloud, evaluate_tree_list, is_tree_list

    positions = args.positions or (Path(args.reference).suffix.lower() in TREE_LISTS and not args.reference_field)
    plot = None
    if args.plot_radius is not None or args.plot_center is not None:
        if args.plot_radius is None or args.plot_center is None:
            raise InvalidParameterError("evaluate: a plot circle needs both --plot-center and --plot-radius")
        if not positions:
            raise InvalidParameterError("evaluate: --plot-center and --plot-radius apply to position matching "
                                        "(a stem CSV reference), not to point IoU")
        plot = (*args.plot_center, args.plot_radius)
    tree_list = Path(args.prediction).suffix.lower() in TREE_LISTS and is_tree_list(args.prediction)
    if tree_list and not positions:
        raise InvalidParameterError(f"{args.prediction}: a list of trees is scored against stem positions "
                                    "(a CSV reference), not against the points of a reference cloud")
    matching = dict(max_distance=args.max_distance, max_height_diff=args.max_height_diff, plot=plot)
    if tree_list:
        report = evaluate_tree_list(args.prediction, args.reference, **matching)["table"]
    else:
        report = evaluate_cloud(io.read(args.prediction), args.reference, field=args.field,
                                reference_field=args.reference_field or "treeID", positions=positions,
                                min_iou=args.min_iou, **matching)["table"]
    if args.table:
        width = max(len(k) for k in report)
        print("\n".join(f"{k:<{width}}  {v:.4f}" if isinstance(v, float) else f"{k:<{width}}  {v}"
                        for k, v in report.items()))
    else:  # JSON has no NaN: an undefined score (no pair, no tree) is null
        print(json.dumps(_json_ready(report), indent=1, allow_nan=False))


def _json_ready(value):
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def cmd_run(args):
    from ..engine.tiling import check_tiling, expand_inputs
    from ..products.config import load_config
    from ..products.run import run

    check_tiling(args.tile_size, args.buffer, args.workers, args.scheduler, args.worker_timeout)
    sets = list(args.set or [])
    for name in ("platform", "write_classes"):  # shortcuts for [run] keys
        value = getattr(args, name)
        if value is not None and value is not False:
            sets.append(f"run.{name}={str(value).lower()}")
    if args.config:  # read before any output is written, but the user's file: never replaced with the folder
        output_files.check_outputs([], [args.config], dirs=[args.output])
    config, given = load_config(args.config, sets)  # every option checked before any data is read
    tiling = {name: getattr(args, name) for name in ("tile_size", "buffer", "workers", "scheduler")}
    if not args.input:  # `run --config results/config.toml`: the run that file lists, again
        listed, tiled = _listed_run(args.config)
        args.input = listed
        if all(v is None for v in tiling.values()):
            tiling.update(tiled)
    inputs = expand_inputs(args.input)
    run(inputs, args.output, config, given, reference=args.reference, overwrite=args.overwrite, quiet=args.quiet,
        keep_work=args.keep_work, worker_timeout=args.worker_timeout, **tiling)
    print(Path(args.output) / "report.html")


def _listed_run(config) -> tuple[list[str], dict]:
    """The inputs (and the tiling: tile size, workers, scheduler) of the run a written config.toml
    describes, for ``forestseg run --config FILE`` without inputs."""
    import tomllib

    if config is None:
        raise InvalidParameterError("run: no input; give point cloud files, or --config with a run's config.toml "
                                    "(it lists its inputs)")
    data = tomllib.loads(Path(config).read_text())  # load_config has read and checked it already
    inputs = data.get("inputs")
    if not inputs or not isinstance(inputs, list) or not all(isinstance(p, str) for p in inputs):
        raise InvalidParameterError(f"{config}: lists no inputs (a run's config.toml has inputs = [...]); give "
                                    "the point cloud files on the command line")
    tiling = data.get("tiling") if isinstance(data.get("tiling"), dict) else {}
    return inputs, {k: tiling[k] for k in ("tile_size", "workers", "scheduler") if k in tiling}


def cmd_config(args):
    from ..io.settings import to_toml
    from ..products.config import default_config, markdown

    print(markdown() if args.markdown else to_toml(default_config()), end="")


def cmd_view(args):
    from ..report import write_viewer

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
    out = _check_output(args.output)
    algorithm = _method_algorithm(args, "outliers")
    with _writing([out, _params_path(out)], [args.input]):
        _outliers(args, out, algorithm)


def _outliers(args, out, algorithm):
    from ..preprocessing import NOISE, classify_outliers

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
    _write_params(out, args, {"outliers": {"method": args.method, "action": args.action, **algorithm.params()}},
                  {"points": len(cloud), "outliers": n_outliers}, progress)
    verb = "removed" if args.action == "drop" else "flagged as class 7"
    _say(args, f"{out}: {n_outliers} of {len(cloud)} points {verb}")


def cmd_voxelize(args):
    from ..preprocessing import VOXEL_PARAMS

    out = _check_output(args.output)
    args.voxel_size = given_arguments(args, VOXEL_PARAMS, "voxelize")["voxel_size"]
    with _writing([out, _params_path(out)], [args.input]):
        _voxelize(args, out)


def _voxelize(args, out):
    from ..preprocessing import voxelize

    progress = Progress(["read", "voxelize", "write"], args.quiet)
    progress.step("read")
    cloud = _read(args.input)
    progress.step("voxelize")
    voxels, _ = voxelize(cloud, args.voxel_size)
    progress.step("write")
    io.write(voxels, out)
    progress.close()
    _write_params(out, args, {"voxelize": {"voxel_size": args.voxel_size}},
                  {"points": len(cloud), "voxels": len(voxels)}, progress)
    _say(args, f"{out}: {len(voxels)} voxels from {len(cloud)} points")


def cmd_synth(args):
    from ..testing.synth import make_plot, write_stems_csv

    out = _check_output(args.output)
    stems_csv = Path(args.stems_csv) if args.stems_csv else out.with_name(out.stem + "_stems.csv")
    settings = _params_path(out)
    with _writing([out, stems_csv, settings], []):
        cloud, stems = make_plot(seed=args.seed, kind=args.kind, platform=args.platform, size=args.size,
                                 density=args.density)
        io.write(cloud, out)
        write_stems_csv(stems, stems_csv)
        from ..io.settings import write_config

        write_config(settings, "synth", {"output": str(out.resolve()), "stems_csv": str(stems_csv.resolve()),
                                         "synth": {"seed": args.seed, "kind": args.kind, "platform": args.platform,
                                                   "size": args.size, "density": args.density},
                                         "results": {"points": len(cloud), "trees": len(stems["treeID"])}})
    _say(args, f"{out}: {len(cloud)} points, {len(stems['treeID'])} trees; stems in {stems_csv}")


ASPRS_CLASSES = {0: "never classified", 1: "unclassified", 2: "ground", 3: "low vegetation",
                 4: "medium vegetation", 5: "high vegetation", 6: "building", 7: "low noise",
                 8: "model key point", 9: "water", 10: "rail", 11: "road surface", 12: "overlap",
                 13: "wire guard", 14: "wire conductor", 15: "transmission tower", 16: "wire connector",
                 17: "bridge deck", 18: "high noise"}


def _crs_text(header) -> str:
    try:
        crs = header.parse_crs()
    except Exception as error:  # a broken CRS record must not hide the rest of the summary
        return f"unreadable ({type(error).__name__})"
    if crs is None:
        return "none"
    code = crs.to_epsg()
    return f"{crs.name}" + (f" (EPSG:{code})" if code else "")


def _decimals(scale) -> int:
    """Decimals that show a coordinate at its LAS scale (0.01 -> 2); 3 (mm) without a header."""
    return max(0, int(np.ceil(-np.log10(float(scale)) - 1e-9))) if scale else 3


def _number(value, decimals: int | None = None):
    """A printable number: ints as ints, floats to `decimals` places (or 6 significant digits), no -0.0."""
    if isinstance(value, (np.integer, int)) and not isinstance(value, bool):
        return int(value)
    value = float(value)
    if not np.isfinite(value):
        return None
    if decimals is not None:
        return round(value, decimals) + 0.0
    return float(f"{value:.6g}") + 0.0


def info_summary(cloud, path) -> dict:
    """What ``forestseg info`` prints, as a dict shaped like ``pdal info --summary``'s JSON (``summary``:
    ``num_points``, ``bounds``, ``dimensions``, ``srs``), with the LAS header, density, classes and the range of
    every field. Coordinates are rounded to the file's scale, other values to 6 significant digits."""
    from ..preprocessing import point_density

    header = cloud.header
    extra = set(header.point_format.extra_dimension_names) if header is not None else set()
    places = [_decimals(s) for s in header.scales] if header is not None else [3, 3, 3]
    lo, hi = cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)
    bounds = {f"{end}{axis}": _number(v[i], places[i]) for end, v in (("min", lo), ("max", hi))
              for i, axis in enumerate("xyz")}
    density, spacing = point_density(cloud.xyz)
    summary = {"num_points": len(cloud), "bounds": dict(sorted(bounds.items()))}  # pdal's order: maxx .. minz
    summary["dimensions"] = ", ".join(["X", "Y", "Z", *[n for n in cloud.field_names() if n not in ("x", "y", "z")]])
    if header is not None:
        summary["srs"] = {"name": _crs_text(header)}
        with contextlib.suppress(Exception):
            crs = header.parse_crs()
            if crs is not None:
                summary["srs"]["wkt"] = crs.to_wkt()
        summary["las"] = {"version": str(header.version), "point_format": int(header.point_format.id),
                          "scale": [float(v) for v in header.scales], "offset": [_number(v, 6) for v in header.offsets]}
    summary["density_per_m2"] = round(density, 2)
    summary["spacing_m"] = round(spacing, 3)
    if "classification" in cloud.attrs:
        codes, counts = np.unique(np.asarray(cloud["classification"]), return_counts=True)
        summary["classes"] = {str(int(c)): {"name": ASPRS_CLASSES.get(int(c), "user"), "count": int(n)}
                              for c, n in zip(codes, counts)}
    fields = {}
    for name in cloud.field_names():
        values = np.asarray(cloud[name])
        missing = int(np.isnan(values).sum()) if values.dtype.kind == "f" else 0
        finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values
        axis = "xyz".index(name) if name in ("x", "y", "z") else None
        row = {"dtype": str(values.dtype), "extra_bytes": name in extra}
        if len(finite):
            row.update(min=_number(finite.min(), places[axis] if axis is not None else None),
                       max=_number(finite.max(), places[axis] if axis is not None else None))
        row["missing"] = missing
        fields[name] = row
    summary["fields"] = fields
    return {"filename": str(path), "file_size": Path(path).stat().st_size, "reader": "forestseg", "summary": summary}


def cmd_info(args):
    """A summary like `pdal info --summary`: format, CRS, bounds at the file's precision, density, classes and
    the range of every field (no-data values of extra bytes count as missing); --json prints it as JSON."""
    import json

    cloud = io.read(args.input)
    if args.field and args.field not in cloud.field_names():
        cloud[args.field]  # one-line MissingDimensionError naming the known fields
    info = info_summary(cloud, args.input)
    summary = info["summary"]
    if args.field:
        summary["fields"] = {args.field: summary["fields"][args.field]}
        summary.pop("classes", None)
    if args.json:
        print(json.dumps(_json_ready(info), indent=1, allow_nan=False))
        return
    lines = [f"{args.input}: {len(cloud)} points"]
    if "las" in summary:
        las = summary["las"]
        lines.append(f"  LAS {las['version']}, point format {las['point_format']}, CRS {summary['srs']['name']}")
        lines.append(f"  scale {' '.join(f'{v:g}' for v in las['scale'])}, "
                     f"offset {' '.join(f'{v:.10g}' for v in las['offset'])}")
    for axis in "xyz":
        lines.append(f"  {axis}  {summary['bounds']['min' + axis]} .. {summary['bounds']['max' + axis]}")
    lines.append(f"  density {summary['density_per_m2']:.2f} points/m2 of the occupied area, "
                 f"spacing {summary['spacing_m']:.3f} m")
    if "classes" in summary:
        lines.append("  classes: " + ", ".join(f"{c} {v['name']} {v['count']}" for c, v in summary["classes"].items()))
    for name, row in summary["fields"].items():
        shown = f"min {row['min']}  max {row['max']}" if "min" in row else "no values"
        kind = "extra bytes" if row["extra_bytes"] else ""
        tail = f"  ({row['missing']} missing)" if row["missing"] else ""
        lines.append(f"  {name:<24} {row['dtype']:<8} {kind:<11} {shown}{tail}")
    print("\n".join(lines))


def cmd_demo(args):
    from ..products.config import load_config
    from ..products.run import check_out_dir, run
    from ..testing.synth import make_plot, write_stems_csv

    out_dir = Path(args.output)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())) and not args.overwrite:
        raise InvalidParameterError(f"{out_dir}: exists and is not an empty folder; use --overwrite to replace "
                                    "an earlier demo")
    check_out_dir(out_dir, True)  # a demo replaces an earlier demo (its input/ too), never the user's files
    config, given = load_config(None)
    cloud, stems = make_plot(seed=args.seed)
    inputs_dir = out_dir / "input"
    plot, reference = inputs_dir / "synthetic_plot.laz", inputs_dir / "reference.laz"
    # the reference keeps the true treeID; the cloud the stages see has no tree ids and no ground class
    io.write(cloud, reference)
    attrs = {name: values for name, values in cloud.attrs.items() if name != "treeID"}
    attrs["classification"] = np.ones(len(cloud), np.uint8)
    io.write(PointCloud(cloud.xyz, attrs), plot)
    write_stems_csv(stems, inputs_dir / "stems.csv")
    summary = run([plot], out_dir, config, given, reference=reference, overwrite=True, quiet=args.quiet,
                  keep=("input",))
    print(summary["report"])


def _method_algorithm(args, section: str):
    """The outliers or trees algorithm of `--method`, from the flags its class declares (a flag that
    belongs to another method is an error)."""
    from ..products.config import OUTLIER_METHODS, TREE_METHODS, method_class

    registry = OUTLIER_METHODS if section == "outliers" else TREE_METHODS
    cls = method_class(registry, args.method)
    own = [p for p in params_of(cls) if p.name not in _GLOBAL_NAMES]
    names = {p.name for p in own}
    for name in sorted({p.name for m in registry if registry[m] for p in params_of(method_class(registry, m))}
                       - names - _GLOBAL_NAMES):
        if getattr(args, name, None) is not None:
            raise InvalidParameterError(f"{section}: --{name.replace('_', '-')} is not an option of method "
                                        f"{args.method!r} ({cls.__name__}: {', '.join(sorted(names))})")
    return cls(**given_arguments(args, own, section))


def _write_params(out: Path, args, config: dict, results: dict, progress: Progress) -> None:
    from ..io.settings import write_config

    def absolute(path):
        return [str(Path(p).resolve()) for p in path] if isinstance(path, list) else str(Path(path).resolve())

    inputs = {"input": absolute(args.input), "output": absolute(out)}
    write_config(_params_path(out), args.command, {**inputs, **config, "results": results,
                                                   "timings_s": progress.timings})


def _write_tiled_params(args, inputs, outputs, config: dict, summary: dict, results: dict | None = None) -> None:
    """One settings file per output of a tiled run: what was computed, from which input, over which tiles,
    and the run's `results` (of all its inputs)."""
    from ..io.settings import write_config

    tiling = {k: v for k, v in summary.items() if v is not None}
    for path, out in zip(inputs, outputs):
        write_config(_params_path(out), args.command, {"input": str(Path(path).resolve()),
                                                      "output": str(Path(out).resolve()), **config,
                                                      "tiling": tiling, **({"results": results} if results else {})})


def _say(args, message: str) -> None:
    if not args.quiet:
        print(message)


class _TqdmHandler(logging.Handler):
    """Log records on their own line, above any progress bar."""

    def emit(self, record):
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # logging must never raise
            self.handleError(record)


def _setup_logging(args) -> None:
    """-q: warnings only; default: info; -v or --debug: debug. --log-file gets everything at debug level."""
    for handler in list(log.handlers):
        if getattr(handler, "_forestseg", False):
            log.removeHandler(handler)
            handler.close()
    from ..core.progress import set_quiet

    set_quiet(args.quiet)  # the bars inside the stages (features over millions of points)
    level = logging.WARNING if args.quiet else logging.DEBUG if (args.verbose or args.debug) else logging.INFO
    console = _TqdmHandler(level)
    console.setFormatter(logging.Formatter("forestseg: %(levelname)s: %(message)s" if level <= logging.DEBUG
                                           else "forestseg: %(message)s"))
    handlers = [console]
    if args.log_file:
        file_handler = logging.FileHandler(args.log_file, encoding="utf-8")
        file_handler.setLevel(logging.DEBUG)
        file_handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
        handlers.append(file_handler)
    for handler in handlers:
        handler._forestseg = True
        log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    log.propagate = False


# ----------------------------------------------------------------------------------------------- parser
def _positive_float(text: str) -> float:
    value = float(text)
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _point(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        x, y = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be two numbers X,Y, got {text}") from None
    if not np.isfinite([x, y]).all():
        raise argparse.ArgumentTypeError(f"must be two finite numbers X,Y, got {text}")
    return x, y


def _fraction(text: str) -> float:
    value = float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be a number > 0 and <= 1, got {text}")
    return value


def _tiling_options(p, title: str = "tiles (used with several inputs or any of these options)") -> None:
    from ..engine.tiling import TILING_PARAMS

    group = p.add_argument_group(title)
    add_arguments(group, TILING_PARAMS)
    group.add_argument("--keep-work", action="store_true",
                       help="keep the tiles' work folder (.forestseg-STAGE; run: .DIR.forestseg-work) after success, "
                            "to resume or inspect")


def _global_options(parser, suppress: bool) -> None:
    """-q, -v, --debug, --log-file: accepted before and after the command (after it, the default is
    SUPPRESS so that the sub-parser does not reset what was given before the command)."""
    default = argparse.SUPPRESS if suppress else None
    group = parser.add_argument_group("messages")
    group.add_argument("-q", "--quiet", action="store_true", default=default if suppress else False,
                       help="warnings and errors only: no progress bars or summaries")
    group.add_argument("-v", "--verbose", action="store_true", default=default if suppress else False,
                       help="more detail (debug messages)")
    group.add_argument("--debug", action="store_true", default=default if suppress else False,
                       help="debug messages and the traceback of errors")
    group.add_argument("--log-file", default=default, metavar="PATH", help="also write every message to this file")


_GLOBAL_NAMES = {"quiet", "verbose", "debug", "log_file"}  # taken by the message options
_INPUT_HELP = "point cloud file (.las, .laz, .ply, .xyz, .txt, .csv)"
_INPUTS_HELP = "point cloud file(s), folders (every cloud in them) or glob patterns"


def _examples(*lines) -> str:
    return "example:\n" + "\n".join(f"  {line}" for line in lines)


def _method_flags(p, registry: dict, title: str) -> None:
    """The flags of every method's declared Params; a flag that several methods declare appears once, its
    help saying what it means for each."""
    import dataclasses

    from ..core.params import REQUIRED, describe
    from ..products.config import method_class

    by_name: dict[str, list] = {}
    for method, target in registry.items():
        if target is None:
            continue
        for param in params_of(method_class(registry, method)):
            if param.name not in _GLOBAL_NAMES:
                by_name.setdefault(param.name, []).append((method, param))
    params = []
    for name, owners in by_name.items():
        if len(owners) == 1:
            params.append(owners[0][1])
            continue
        first = owners[0][1]
        kind = first.type if all(q.type is first.type for _, q in owners) else object
        text = "; ".join(f"{method}: {describe(q)}" for method, q in owners)
        params.append(dataclasses.replace(first, type=kind, default=None, none_ok=True, help=text, unit="",
                                          choices=None if kind is object else first.choices,
                                          low=None, high=None) if first.default is not REQUIRED else first)
    add_arguments(p.add_argument_group(title), params)


def build_parser() -> argparse.ArgumentParser:
    from ..core.version import __version__
    from ..products.config import OUTLIER_METHODS, RUN_PARAMS, TREE_METHODS
    from ..features.geometric import FEATURE_DTYPE
    from ..layers.vegetation import LAYERS_PARAMS
    from ..preprocessing import CSF, HEIGHT_PARAMS, VOXEL_PARAMS

    parser = argparse.ArgumentParser(prog="forestseg", formatter_class=argparse.RawDescriptionHelpFormatter,
                                     description="Individual trees and vegetation layers from forest LiDAR.",
                                     epilog=_examples("forestseg run plot.laz -o results",
                                                      "forestseg info plot.laz"))
    _global_options(parser, suppress=False)
    parser.add_argument("--version", action="version", version=f"forestseg {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name, func, help_text, *examples):
        p = sub.add_parser(name, help=help_text, description=help_text, epilog=_examples(*examples),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        _global_options(p, suppress=True)
        p.set_defaults(func=func)
        return p

    def output(p, what="output point cloud file (.laz, .las, .ply, .xyz, .txt, .csv); its settings are "
                       "written beside it as NAME.config.toml"):
        p.add_argument("-o", "--output", required=True, help=what)

    p = command("ground", cmd_ground, "Classify ground with the cloth simulation filter (2 ground, 1 other) "
                                      "and add HeightAboveGround.",
                "forestseg ground plot.laz -o ground.laz --preset steep")
    p.add_argument("input", help=_INPUT_HELP)
    output(p)
    p.add_argument("--preset", choices=list(CSF.PRESETS), default="default",
                   help="CSF parameter set; the options below override it [default]")
    add_arguments(p.add_argument_group("cloth simulation filter"), CSF.PARAMS)
    add_arguments(p, HEIGHT_PARAMS)

    p = command("height", cmd_height, "Add HeightAboveGround from the ground points (class 2) of the file.",
                "forestseg height classified.laz -o height.laz")
    p.add_argument("input", help=_INPUT_HELP)
    output(p)
    add_arguments(p, HEIGHT_PARAMS)

    p = command("features", cmd_features, "Per-point geometric features in a radius (CloudCompare definitions).",
                "forestseg features plot.laz -o features.laz",
                "forestseg features plot.laz -o features.laz --radius 0.5 --features planarity,linearity")
    p.add_argument("input", nargs="+", help=_INPUTS_HELP)
    output(p, "output file (one input) or folder (several inputs)")
    add_arguments(p, (*_command_features(), FEATURE_DTYPE))
    _tiling_options(p)

    p = command("layers", cmd_layers, "Vegetation layers: mean features per height and vertical slice, "
                                      "low / medium / high layers, profiles and tables in a directory.",
                "forestseg layers plot.laz -o layers",
                "forestseg layers plot.laz -o layers --radius 1 --min-points 200")
    p.add_argument("input", nargs="+", help=_INPUTS_HELP)
    output(p, "output folder (tables, profiles, layers.laz, summary.md)")
    add_arguments(p, _command_features() + LAYERS_PARAMS)
    p.add_argument("--asprs-classes", action="store_true", help="set Classification 3/4/5 for low/medium/high")
    _tiling_options(p)

    p = command("trees", cmd_trees, "Individual trees: treeID on every point (graph autoencoder or CHM baseline).",
                "forestseg trees plot.laz -o trees.laz --method chm --trees-csv trees.csv")
    p.add_argument("input", nargs="+", help=_INPUTS_HELP)
    output(p, "output file (one input) or folder (several inputs)")
    p.add_argument("--method", choices=list(TREE_METHODS), default="gae",
                   help="gae: graph-autoencoder link prediction; chm: CHM local maxima + region growing [gae]")
    p.add_argument("--trees-csv", help="write the per-tree table here")
    _method_flags(p, TREE_METHODS, "method options (each belongs to the method whose class declares it)")
    p.add_argument("--platform", choices=["als", "uls", "mls", "tls"], default=None,
                   help="the scanner; measured from the point density when not given")
    _tiling_options(p)

    p = command("evaluate", cmd_evaluate, "Score a segmentation against a reference (JSON on stdout).",
                "forestseg evaluate trees.laz --reference stems.csv --table")
    p.add_argument("prediction", help="segmented cloud (treeID), or a list of trees (a CSV of x, y[, height] "
                                      "columns as trees.csv, or a GeoPackage of points) to match to stem positions")
    p.add_argument("--reference", required=True,
                   help="reference cloud (with --reference-field), or stem positions (a CSV, a GeoPackage of points)")
    p.add_argument("--field", default="treeID", help="tree id field of the prediction [treeID]")
    p.add_argument("--reference-field", help="tree id field of the reference cloud (FOR-instance, point IoU)")
    p.add_argument("--positions", action="store_true",
                   help="the reference is a CSV of stem positions (x, y[, height]): the GAE paper's matching")
    p.add_argument("--max-distance", type=_positive_float, default=2.0, help="position matching: max distance, m [2]")
    p.add_argument("--max-height-diff", type=_positive_float, default=3.0,
                   help="position matching: max height difference, m [3]")
    p.add_argument("--plot-center", type=_point, metavar="X,Y",
                   help="position matching: centre of a circular field plot; trees outside it are not counted")
    p.add_argument("--plot-radius", type=_positive_float, metavar="R", help="position matching: its radius, m")
    p.add_argument("--min-iou", type=_fraction, default=0.5, help="instance matching: IoU threshold, 0 < t <= 1 [0.5]")
    p.add_argument("--table", action="store_true", help="a readable table instead of JSON")

    p = command("outliers", cmd_outliers, "Flag (class 7) or drop outliers.",
                "forestseg outliers plot.laz -o flagged.laz --method statistical --k 8 --multiplier 2")
    p.add_argument("input", help=_INPUT_HELP)
    output(p)
    p.add_argument("--method", choices=[m for m in OUTLIER_METHODS if OUTLIER_METHODS[m]], default="isolated",
                   help="isolated: points far from every other point; statistical: k-NN mean distance "
                        "(PDAL/PCL/Open3D); radius: the GAE paper's [isolated]")
    p.add_argument("--action", choices=["flag", "drop"], default="flag", help="flag as class 7 or drop [flag]")
    _method_flags(p, OUTLIER_METHODS, "method options (each belongs to the method whose class declares it)")

    p = command("voxelize", cmd_voxelize, "Voxel-centroid downsampling (one point per occupied voxel).",
                "forestseg voxelize plot.laz -o voxels.laz --voxel-size 0.25")
    p.add_argument("input", help=_INPUT_HELP)
    output(p)
    add_arguments(p, VOXEL_PARAMS, aliases={"voxel_size": ["--size"]})

    p = command("synth", cmd_synth, "Synthesise a forest plot with exact tree ids (treeID) and stem positions.",
                "forestseg synth -o plot.laz --kind natural --platform tls --seed 1")
    output(p, "output point cloud file; the stem table is written beside it")
    p.add_argument("--seed", type=int, default=0, help="random seed [0]")
    p.add_argument("--kind", choices=["plantation", "natural"], default="plantation", help="[plantation]")
    p.add_argument("--platform", choices=["mls", "tls", "als", "uls"], default="mls",
                   help="scanner-like density profile [mls]")
    p.add_argument("--size", type=_positive_float, default=30.0, help="plot side, m [30]")
    p.add_argument("--density", type=_positive_float, default=400.0, help="points per m2 [400]")
    p.add_argument("--stems-csv", help="stem table path [OUTPUT stem + _stems.csv]")

    p = command("info", cmd_info, "Summary of a point cloud file, like `pdal info --summary`: CRS, LAS version, "
                                  "point format, bounds, class counts, density and every field's range.",
                "forestseg info plot.laz", "forestseg info plot.laz --field treeID")
    p.add_argument("input", help=_INPUT_HELP)
    p.add_argument("--field", help="only this field")
    p.add_argument("--json", action="store_true", help="JSON shaped like `pdal info --summary` (summary: num_points, "
                                                         "bounds, dimensions, srs) with the LAS header and field ranges")

    p = command("run", cmd_run, "The whole chain: outliers, ground, height, features, layers, trees; GIS "
                                "outputs and an HTML report in a directory. Defaults that depend on the data "
                                "(feature radius, slice minimum, raster cell) are derived from it and reported.",
                "forestseg run plot.laz -o results",
                "forestseg run tiles/ -o results --set trees.method=chm --set layers.min_points=100",
                "forestseg run --config results/config.toml -o again",
                "forestseg run forest/*.laz -o results --tile-size 100 --workers 2")
    p.add_argument("input", nargs="*", help=_INPUTS_HELP + "; several inputs are merged into one plot; none "
                                            "with --config FILE: the inputs FILE lists (a run's config.toml)")
    output(p, "output folder (cloud.laz, trees.csv, trees.gpkg, chm.tif, dtm.tif, report.html, config.toml, "
              "layer tables)")
    p.add_argument("--config", help="TOML configuration (see `forestseg config --default`; a run's config.toml "
                                    "reproduces it)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="set one option, e.g. trees.method=chm (repeatable; overrides --config)")
    p.add_argument("--platform", choices=list(RUN_PARAMS[0].choices), default=None,
                   help="scanner platform, instead of the one guessed from the data (= --set run.platform=...)")
    p.add_argument("--write-classes", action="store_true", default=None,
                   help="also rewrite Classification with forestseg's classes (originals kept in "
                        "original_classification)")
    p.add_argument("--reference", help="reference trees: a cloud with treeID (same points) or a stem CSV")
    p.add_argument("--overwrite", action="store_true", help="replace another run's results in the directory")
    _tiling_options(p, "tiles (any of these runs the stages tile by tile instead of on the merged inputs; "
                       "a cloud per input in clouds/)")

    p = command("config", cmd_config, "Print the configuration of `forestseg run`.",
                "forestseg config --default > my.toml", "forestseg config --markdown")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--default", action="store_true", help="the full default configuration, as TOML")
    what.add_argument("--markdown", action="store_true", help="every option as Markdown tables (the docs)")

    p = command("view", cmd_view, "Interactive 3D viewer of a cloud, as one offline HTML file.",
                "forestseg view results/cloud.laz -o view.html --color-by treeID")
    p.add_argument("input", help=_INPUT_HELP)
    p.add_argument("-o", "--output", required=True, help="the .html file")
    p.add_argument("--color-by", help="field to colour by at first [treeID, else height]")

    p = command("demo", cmd_demo, "Synthesise a plot with its reference and run the whole chain on it "
                                  "(prints the report's path).",
                "forestseg demo -o demo")
    p.add_argument("-o", "--output", required=True, help="output folder (must be empty or new)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the plot [0]")
    p.add_argument("--overwrite", action="store_true", help="replace the folder's contents")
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


def _command_paths(args) -> tuple[list[Path], list[Path], list[Path]]:
    """The files a command reads, the files it writes and the folders it fills, from its arguments (for the
    checks of --log-file, which is opened before the command runs)."""
    import glob

    inputs = []
    for name in ("input", "prediction", "reference", "config"):
        value = getattr(args, name, None)
        for spec in (value if isinstance(value, list) else [value] if value else []):
            spec = str(spec)
            if os.path.isdir(spec):
                inputs += [p for p in Path(spec).iterdir() if p.is_file()]
            elif any(ch in spec for ch in "*?["):
                inputs += [Path(p) for p in glob.glob(spec)]
            else:
                inputs.append(Path(spec))
    outputs = [Path(v) for v in (getattr(args, n, None) for n in ("output", "trees_csv", "stems_csv")) if v]
    folders = []
    if outputs and (args.command in ("run", "demo", "layers") or outputs[0].is_dir() or not outputs[0].suffix):
        folders.append(outputs[0])
    elif outputs:
        outputs.append(_params_path(outputs[0]))
    return inputs, outputs, folders


def _check_log_file(args) -> None:
    """--log-file is an output like any other: never an input, never another output, never inside a folder
    the command replaces, and in a folder that exists."""
    if not args.log_file:
        return
    path = Path(args.log_file)
    inputs, outputs, folders = _command_paths(args)
    output_files.check_outputs([path], inputs, dirs=())
    key = output_files.identity(path)
    for out in outputs:
        if output_files.identity(out) == key:
            raise InvalidParameterError(f"{path}: --log-file names the output {out}")
    real = Path(os.path.realpath(path))
    for folder in folders:
        if Path(os.path.realpath(folder)) in real.parents:
            raise InvalidParameterError(f"{path}: --log-file lies in the output folder {folder}, whose contents "
                                        "are replaced; write the log elsewhere")
    if not path.parent.is_dir():
        raise InvalidParameterError(f"{path}: --log-file's folder {path.parent} does not exist")


def main(argv=None) -> int:
    try:
        parser = build_parser()  # imports most of forestseg: seconds, in which a Ctrl-C must not be a traceback
    except KeyboardInterrupt:
        print("forestseg: interrupted", file=sys.stderr)
        return 130
    args = parser.parse_args(argv)
    try:
        _check_log_file(args)
        _setup_logging(args)
    except Exception as error:  # before the command: one line, exit 2, nothing written
        print(f"forestseg {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    try:
        with output_files.signals_as_interrupts():
            args.func(args)
    except KeyboardInterrupt as error:  # Ctrl-C or SIGTERM: the temporaries are gone already
        if args.debug:
            raise
        terminated = isinstance(error, output_files.Terminated)
        print(f"forestseg {args.command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return 143 if terminated else 130
    except Exception as error:  # every error is one line and exit 2; --debug shows where it came from
        if args.debug:
            raise
        signum = output_files.received_signal()
        if signum is not None:  # a library turned the interrupt into its own error (lazrs: "Failed to call write")
            terminated = signum == signal.SIGTERM
            print(f"forestseg {args.command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
            return 143 if terminated else 130
        print(f"forestseg {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    except BaseException as error:  # a panic in a compiled library (pyo3's PanicException) is no Exception
        if args.debug or isinstance(error, (SystemExit, GeneratorExit)):
            raise
        if output_files.received_signal() is not None:
            terminated = output_files.received_signal() == signal.SIGTERM
            print(f"forestseg {args.command}: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
            return 143 if terminated else 130
        print(f"forestseg {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    return 0

