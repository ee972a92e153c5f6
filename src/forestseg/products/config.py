"""The configuration of ``forestseg run`` and the TOML settings written beside every result.

Each section's keys are the declared Params of its stage (:mod:`forestseg.core.params`): ``[outliers]`` and
``[trees]`` take ``method`` plus the parameters of the class that :data:`OUTLIER_METHODS` /
:data:`TREE_METHODS` map the method to, so a new algorithm is one class and one registry line. A config file
is TOML; ``--set section.key=value`` overrides it; every error names the file and line (or the ``--set``).
"""
from __future__ import annotations

import difflib
import importlib
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: tomli is the same parser (a dependency there)
    import tomli as tomllib

from ..core.params import AUTO, REQUIRED, Param, markdown_table, params_of, parse_text
from ..core.errors import InvalidParameterError
from ..features.geometric import COMMAND_RADIUS, FEATURE_DTYPE, FEATURES_PARAMS
from ..layers.vegetation import LAYERS_PARAMS
from ..preprocessing import CSF, HEIGHT_PARAMS, PLATFORMS

#: run-wide options
RUN_PARAMS = (
    Param("platform", str, AUTO, "scanner platform; uls, mls and tls are processed alike (stems are looked for); "
          "auto: als below 100 points/m2, else tls", choices=(AUTO, *PLATFORMS)),
    Param("write_classes", bool, False, "also rewrite Classification (originals kept in original_classification)"),
)

#: method name -> "module:Class" of the outlier filters; "none" skips the stage
OUTLIER_METHODS = {
    "isolated": "forestseg.preprocessing:IsolatedOutliers",
    "statistical": "forestseg.preprocessing:StatisticalOutliers",
    "radius": "forestseg.preprocessing:RadiusOutliers",
    "none": None,
}
#: method name -> "module:Class" of the tree segmenters
TREE_METHODS = {
    "gae": "forestseg.trees:GAESegmenter",
    "chm": "forestseg.trees:CHMSegmenter",
}

SECTIONS = ("run", "outliers", "ground", "features", "layers", "trees", "raster")
#: informational keys and sections that written settings carry and that loading ignores
INFO_KEYS = ("forestseg_version", "command", "created", "inputs", "input", "output", "reference", "stems_csv")
INFO_SECTIONS = ("results", "timings_s", "derived", "skipped", "tiling", "synth", "voxelize")


def method_class(registry: dict, method: str):
    """The class a registry maps `method` to (imported on demand), None for a method that skips."""
    target = registry[method]
    if target is None:
        return None
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def section_params(section: str, method: str | None = None) -> tuple:
    """The declared Params of a section (for ``[outliers]`` / ``[trees]``: those of `method`)."""
    if section == "run":
        return RUN_PARAMS
    if section == "outliers":
        head = (Param("method", str, "isolated", "isolated: points far from every other point (birds, specks, multipath); "
                      "statistical: PDAL filters.outlier; radius: the GAE paper's; none: skip",
                      choices=tuple(OUTLIER_METHODS)),
                Param("action", str, "flag", "flag: forestseg_class 7 (and Classification with write_classes); "
                      "drop: leave them out of the outputs", choices=("flag", "drop")))
        cls = method_class(OUTLIER_METHODS, method or head[0].default)
        return head + (params_of(cls) if cls is not None else ())
    if section == "ground":
        return (Param("use_existing", bool, True, "use the file's ground class (2) when it has one, else CSF"),
                Param("preset", str, "default", "CSF parameter set; the keys below override it",
                      choices=tuple(CSF.PRESETS))) + CSF.PARAMS + HEIGHT_PARAMS
    if section == "features":
        return (COMMAND_RADIUS, *FEATURES_PARAMS[1:], FEATURE_DTYPE)
    if section == "layers":
        return LAYERS_PARAMS
    if section == "trees":
        head = (Param("method", str, "gae", "gae: graph autoencoder; chm: CHM local maxima + region growing",
                      choices=tuple(TREE_METHODS)),)
        return head + params_of(method_class(TREE_METHODS, method or head[0].default))
    if section == "raster":
        return (Param("cell", float, AUTO, "cell of chm.tif and dtm.tif (and of the CHM trees); auto: from the "
                      "point spacing", unit="m", low=0, low_open=True, auto=True),)
    raise InvalidParameterError(f"unknown section [{section}] (known: {', '.join(SECTIONS)})")


def default_config() -> dict:
    """Every section with its defaults (keys whose default is none are left out, as TOML has no null)."""
    return {s: {p.name: p.default for p in section_params(s) if p.default is not None and p.default is not REQUIRED}
            for s in SECTIONS}


# ----------------------------------------------------------------------------------------------- TOML text
def _split_key(text: str) -> tuple:
    """A TOML key (bare, quoted or dotted) as a tuple of parts."""
    parts, current, quote = [], "", None
    for ch in text.strip():
        if quote:
            if ch == quote:
                quote = None
            else:
                current += ch
        elif ch in "\"'":
            quote = ch
        elif ch == ".":
            parts.append(current.strip())
            current = ""
        else:
            current += ch
    parts.append(current.strip())
    return tuple(parts)


def key_lines(text: str) -> dict:
    """1-based line of every key path (tables, dotted keys and the tables they imply) in a TOML text."""
    lines, table = {}, ()
    for number, raw in enumerate(text.splitlines(), 1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.startswith("["):
            inner = stripped.lstrip("[")
            inner = inner[:inner.find("]")] if "]" in inner else inner
            table = _split_key(inner)
            for i in range(1, len(table) + 1):
                lines.setdefault(table[:i], number)
            continue
        if "=" in stripped:
            path = table + _split_key(stripped.split("=", 1)[0])
            for i in range(1, len(path) + 1):
                lines.setdefault(path[:i], number)
    return lines


class _Where:
    """Names the origin of a value in error messages: ``file:line:`` or ``--set section.key:``."""

    def __init__(self, path=None, text: str = ""):
        self.path, self.lines, self.sets = path, key_lines(text) if text else {}, {}

    def __call__(self, *key) -> str:
        if key in self.sets:
            return f"--set {'.'.join(key)}:"
        for i in range(len(key), 0, -1):
            if key[:i] in self.lines:
                return f"{self.path}:{self.lines[key[:i]]}:"
        return f"{self.path}:" if self.path else "config:"


def parse_sets(sets) -> list[tuple[str, str, str]]:
    """``section.key=value`` strings as (section, key, value text); a malformed one raises."""
    out = []
    for item in sets or ():
        head, sep, value = item.partition("=")
        section, dot, key = head.strip().partition(".")
        if not (sep and dot and section and key):
            raise InvalidParameterError(f"--set {item!r}: expected section.key=value, e.g. trees.method=chm")
        out.append((section, key.strip(), value))
    return out


def load_config(path=None, sets=()) -> tuple[dict, set]:
    """The resolved ``forestseg run`` configuration: defaults, then the TOML file `path`, then the
    ``--set section.key=value`` strings `sets`. Returns it and the set of (section, key) the user gave.

    Unknown sections or keys, wrong types and values out of range raise one InvalidParameterError naming
    the file and line (or the --set) and the key. Informational keys of written settings are ignored.
    """
    data, where = {}, _Where(path)
    if path is not None:
        path = Path(path)
        if path.exists() and not path.is_dir() and not path.is_file():  # a FIFO or device would block for ever
            raise InvalidParameterError(f"{path}: not a regular file, not a config file")
        try:
            text = path.read_text()
            data = tomllib.loads(text)
        except FileNotFoundError:
            raise InvalidParameterError(f"{path}: no such config file") from None
        except IsADirectoryError:
            raise InvalidParameterError(f"{path}: is a directory, not a config file") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
            raise InvalidParameterError(f"{path}: not valid TOML ({error})") from None
        where = _Where(path, text)
    raw: dict[str, dict] = {}
    for section, values in data.items():
        if section in INFO_KEYS or section in INFO_SECTIONS:
            continue
        if section not in SECTIONS:
            raise InvalidParameterError(f"{where(section)} unknown section [{section}] (known: {', '.join(SECTIONS)})")
        if not isinstance(values, dict):
            raise InvalidParameterError(f"{where(section)} {section} must be a [section]")
        raw[section] = dict(values)
    texts = {}
    for section, key, value in parse_sets(sets):
        if section not in SECTIONS:
            raise InvalidParameterError(f"--set {section}.{key}: unknown section [{section}] "
                                        f"(known: {', '.join(SECTIONS)})")
        where.sets[(section, key)] = True
        texts[(section, key)] = value
        raw.setdefault(section, {})[key] = None  # placeholder: parsed below, with its Param
    config, given = {}, set()
    for section in SECTIONS:
        values = raw.get(section, {})
        method = None
        if "method" in values:
            method = _checked(section_params(section)[0], values, section, "method", texts, where)
        params = section_params(section, method)
        by_name = {p.name: p for p in params}
        resolved = {p.name: p.default for p in params if p.default is not REQUIRED}
        for key in values:
            if key not in by_name:
                owner = f"{section}.method={method or by_name['method'].default}" if "method" in by_name else f"[{section}]"
                raise InvalidParameterError(f"{where(section, key)} unknown key {key!r} in {owner}"
                                            f"{_unknown_key_hint(section, key, by_name)} (known: {', '.join(by_name)})")
            resolved[key] = _checked(by_name[key], values, section, key, texts, where)
            given.add((section, key))
        config[section] = resolved
    _resolve_ground_preset(config, given)
    _check_classes(config, given, where)
    return config, given


def _unknown_key_hint(section: str, key: str, known) -> str:
    """What an unknown key was likely meant to be: a known key spelled alike, or the method it belongs to."""
    close = difflib.get_close_matches(key, list(known), n=1)
    if close:
        return f"; did you mean {close[0]!r}?"
    methods = section_params(section)[0].choices if "method" in known else ()
    owners = [m for m in methods if key in {p.name for p in section_params(section, m)}]
    return f"; it is a key of {section}.method={owners[0]}" if owners else ""


def _checked(param: Param, values: dict, section: str, key: str, texts: dict, where) -> object:
    try:
        if (section, key) in texts:
            return parse_text(param, texts[(section, key)])
        return param.check(values[key])
    except InvalidParameterError:
        shown = texts.get((section, key), values.get(key))
        raise InvalidParameterError(f"{where(section, key)} [{section}] {key} must be {param.allowed()}, "
                                    f"got {shown!r}") from None


def _resolve_ground_preset(config: dict, given: set) -> None:
    """CSF keys not given take the chosen preset's value, so the resolved config shows what runs."""
    preset = CSF.PRESETS[config["ground"]["preset"]]
    for p in CSF.PARAMS:
        if ("ground", p.name) not in given:
            config["ground"][p.name] = preset.get(p.name, p.default)


def _check_classes(config: dict, given: set, where) -> None:
    """Build the outlier and tree classes once, so that their own checks (the trees' adapter has none in
    _params) fail now, naming the key's line."""
    for section, registry in (("outliers", OUTLIER_METHODS), ("trees", TREE_METHODS)):
        values = dict(config[section])
        cls = method_class(registry, values.pop("method"))
        values.pop("action", None)
        if cls is None:
            continue
        try:
            cls(**{k: v for k, v in values.items() if v is not None})
        except InvalidParameterError as error:
            message = str(error)
            key = next((k for k in values if (section, k) in given and f" {k} " in f" {message} "), None)
            place = where(section, key) if key else where(section)
            raise InvalidParameterError(f"{place} [{section}] {message}") from None


def build(config: dict, section: str):
    """The algorithm object of `section` ("outliers", "ground" or "trees") from a resolved config."""
    values = dict(config[section])
    if section == "ground":
        return CSF(**{p.name: values[p.name] for p in CSF.PARAMS})
    registry = OUTLIER_METHODS if section == "outliers" else TREE_METHODS
    cls = method_class(registry, values.pop("method"))
    values.pop("action", None)
    return None if cls is None else cls(**{k: v for k, v in values.items() if v is not None})


def markdown() -> str:
    """The docs table of every ``forestseg run`` section (for every method of [outliers] and [trees])."""
    parts = ["## `forestseg run` configuration\n",
             "Set in a TOML file (`--config`) or with `--set section.key=value`; print the defaults with "
             "`forestseg config --default`.\n"]
    for section in SECTIONS:
        if section in ("outliers", "trees"):
            registry = OUTLIER_METHODS if section == "outliers" else TREE_METHODS
            head = section_params(section)[:2 if section == "outliers" else 1]
            parts.append(markdown_table(head, f"[{section}]"))
            for method in registry:
                cls = method_class(registry, method)
                if cls is not None:
                    parts.append(markdown_table(params_of(cls), f"[{section}] method = \"{method}\" "
                                                                 f"({cls.__name__})"))
        else:
            parts.append(markdown_table(section_params(section), f"[{section}]"))
    return "\n".join(parts)
