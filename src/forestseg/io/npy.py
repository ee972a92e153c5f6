"""NumPy .npy point files: a structured array with x, y, z fields, or an (n, 3+) array."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.cloud import PointCloud
from ..core.errors import InputError


def read_npy(path: Path) -> PointCloud:
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as error:
        raise InputError(f"{path}: not a readable .npy file ({error})") from None
    if data.dtype.names:
        missing = [n for n in "xyz" if n not in data.dtype.names]
        if missing:
            raise InputError(f"{path}: structured array lacks field(s) {', '.join(missing)}")
        for name in data.dtype.names:  # strings, objects, sub-arrays: no point field
            field = data.dtype.fields[name][0]
            if field.shape or field.kind not in "biuf":
                raise InputError(f"{path}: field {name!r} has dtype {field}; point fields must be numbers")
        xyz = np.column_stack([data[n].astype(np.float64) for n in "xyz"])
        attrs = {n: np.ascontiguousarray(data[n]) for n in data.dtype.names if n not in ("x", "y", "z")}
        return PointCloud(xyz, attrs, None, str(path))
    if data.ndim != 2 or data.shape[1] < 3:
        raise InputError(f"{path}: expected an (n, 3+) array or a structured array, got shape {data.shape}")
    if data.dtype.kind not in "biuf":
        raise InputError(f"{path}: array of dtype {data.dtype}; point coordinates must be numbers")
    attrs = {f"field_{i}": data[:, i].copy() for i in range(3, data.shape[1])}
    return PointCloud(data[:, :3].astype(np.float64), attrs, None, str(path))


def _structured(cloud: PointCloud) -> np.ndarray:
    dtype = [("x", "f8"), ("y", "f8"), ("z", "f8")] + [(n, np.asarray(v).dtype) for n, v in cloud.attrs.items()]
    out = np.empty(len(cloud), dtype=dtype)
    for axis, name in enumerate("xyz"):
        out[name] = cloud.xyz[:, axis]
    for name, values in cloud.attrs.items():
        out[name] = values
    return out


def write_npy(cloud: PointCloud, tmp: Path) -> None:
    with open(tmp, "wb") as handle:
        np.save(handle, _structured(cloud))
