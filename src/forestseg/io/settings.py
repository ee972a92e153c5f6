"""The TOML settings written beside every result: the resolved configuration, the version, the command."""
from __future__ import annotations

import datetime
import math
from pathlib import Path

import numpy as np

from ..core.outputs import atomic_path
from ..core.version import __version__
from .tables import VALUE_DECIMALS


def plain(value):
    """`value` as TOML-writable Python: numpy scalars and arrays, tuples and paths converted; None left out
    of dicts (TOML has no null: a missing key means the default)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [plain(v) for v in value if v is not None]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return value  # TOML has nan and inf
    if isinstance(value, (bool, int, float, str, datetime.datetime, datetime.date)):
        return value
    return str(value)


#: the sections of written settings that hold measurements, not options: their floats are rounded (as the
#: tables, :data:`forestseg.io.tables.VALUE_DECIMALS`), where an option keeps every digit it was given
MEASURED_SECTIONS = ("results", "timings_s", "derived", "tiling")


def _rounded(value, decimals: int = VALUE_DECIMALS):
    if isinstance(value, dict):
        return {k: _rounded(v, decimals) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v, decimals) for v in value]
    if isinstance(value, float) and math.isfinite(value):
        return round(value, decimals) + 0.0  # + 0.0: no -0.0
    return value


def to_toml(config: dict) -> str:
    """TOML text of a dict of scalars, lists and sections (tomli-w); the floats of :data:`MEASURED_SECTIONS`
    rounded (``time_s = 12.7042``, not ``12.704200477000086``)."""
    import tomli_w

    data = plain(config)
    data = {k: (_rounded(v) if k in MEASURED_SECTIONS else v) for k, v in data.items()}
    # scalars first, then the sections (TOML needs top-level keys before any table)
    ordered = {k: v for k, v in data.items() if not isinstance(v, dict)}
    ordered.update({k: v for k, v in data.items() if isinstance(v, dict)})
    return tomli_w.dumps(ordered)


def write_config(path, command: str, config: dict) -> Path:
    """Write `config` with the forestseg version, the command and the time, atomically."""
    head = {"forestseg_version": __version__, "command": command,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    with atomic_path(path) as tmp:
        Path(tmp).write_text(to_toml({**head, **config}))
    return Path(path)
