"""Read and write a point-cloud file, the format chosen by the extension; every write all or nothing."""
from __future__ import annotations

from pathlib import Path

from ..core.outputs import atomic_path
from ..core.cloud import PointCloud
from ..core.errors import InputError
from . import las
from . import npy
from . import ply
from . import text
from .filetypes import LAS_SUFFIXES, file_type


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
    cloud.source = str(path)
    return cloud.check() if check else cloud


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
