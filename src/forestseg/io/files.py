"""Read and write a point-cloud file, the format chosen by the extension; every write all or nothing."""
from __future__ import annotations

import logging
from pathlib import Path

from ..core.outputs import atomic_path
from ..core.cloud import PointCloud
from ..core.errors import InputError
from . import las
from . import npy
from . import ply
from . import text
from .filetypes import LAS_SUFFIXES, file_type

log = logging.getLogger(__name__)


def read(path, *, check: bool = True) -> PointCloud:
    """Read a point cloud from LAS/LAZ, PLY, x y z text/CSV or .npy.

    Parameters
    ----------
    path : str or Path
    check : bool, default=True
        Reject clouds with no points or with NaN / infinite coordinates (one-line `InputError`).
    """
    path = Path(path)
    suffix = file_type(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: the file is empty")
    reader = {".ply": ply.read_ply, ".npy": npy.read_npy}.get(suffix, text.read_text)
    if suffix in LAS_SUFFIXES:
        reader = las.read_las
    cloud = reader(path)
    if suffix not in LAS_SUFFIXES:
        _rename_reserved(cloud, path)
    cloud.source = str(path)
    return cloud.check() if check else cloud


# laspy's raw integer coordinates: a field of that name would be written over them (every x 1.005)
RESERVED_FIELDS = ("X", "Y", "Z")


def _rename_reserved(cloud: PointCloud, path: Path) -> None:
    """A field of a text, PLY or .npy file named as a LAS raw coordinate is renamed, with a warning."""
    for name in [n for n in cloud.attrs if n in RESERVED_FIELDS]:
        new, number = f"{name}_1", 1
        while new in cloud.attrs or new.lower() in ("x", "y", "z"):
            number += 1
            new = f"{name}_{number}"
        cloud.attrs = {(new if n == name else n): v for n, v in cloud.attrs.items()}
        log.warning("%s: field %r renamed %r (X, Y and Z are the raw coordinates of LAS files)", path, name, new)


def write(cloud: PointCloud, path) -> Path:
    """Write a cloud; the format follows the file extension. Returns the path written.

    LAS/LAZ keeps the source header (scales, offsets, VLRs with the CRS) and every original dimension
    bit-exact; fields the point format lacks become extra bytes, moving the file to LAS 1.4 and point
    format 6 or above when needed.
    """
    path = Path(path)
    suffix = file_type(path)
    # looked up at every call: a test may replace a module's writer
    writer = {".ply": ply.write_ply, ".npy": npy.write_npy, ".las": las.write_las, ".laz": las.write_las}.get(suffix)
    with atomic_path(path) as tmp:
        (writer or text.write_text)(cloud, tmp)
    return path
