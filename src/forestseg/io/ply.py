"""PLY point files: vertices in ASCII or binary, written binary little-endian."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.cloud import PointCloud
from ..core.errors import InputError
from .names import standard_fields


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def read_ply(path: Path) -> PointCloud:
    try:
        return _parse_ply(path)
    except (ValueError, IndexError, UnicodeDecodeError) as error:  # a malformed header or body
        raise InputError(f"{path}: not a readable PLY file ({str(error).splitlines()[0] if str(error) else error!r})") from None


def _parse_ply(path: Path) -> PointCloud:
    with open(path, "rb") as handle:
        if handle.readline().strip() != b"ply":
            raise InputError(f"{path}: not a PLY file (no 'ply' magic line)")
        fmt, elements = None, []  # elements: [name, count, [(prop, dtype)]]
        while True:
            line = handle.readline()
            if not line:
                raise InputError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                if len(words) != 3 or not words[2].isdigit():
                    raise InputError(f"{path}: malformed PLY header line {line.strip()[:60]!r}")
                elements.append([words[1], int(words[2]), []])
            elif words[0] == "property" and elements:
                if len(words) < 3:
                    raise InputError(f"{path}: malformed PLY header line {line.strip()[:60]!r}")
                if words[1] == "list":
                    elements[-1][2].append((words[-1], None))
                elif words[1] in _PLY_TYPES:
                    elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
                else:
                    raise InputError(f"{path}: unknown PLY property type {words[1]!r}")
        if not elements or elements[0][0] != "vertex":
            raise InputError(f"{path}: PLY file has no vertex element first")
        _, count, props = elements[0]
        if any(dtype is None for _, dtype in props):
            raise InputError(f"{path}: list properties on PLY vertices are not supported")
        if fmt == "ascii":
            data = np.loadtxt(handle, max_rows=count, ndmin=2, dtype=np.float64) if count else np.zeros((0, 0))
            if len(data) != count:  # the header promised more vertices than the file has rows
                raise InputError(f"{path}: the PLY header says {count} vertices, the file has {len(data)} rows")
            if count and data.shape[1] != len(props):
                raise InputError(f"{path}: PLY rows have {data.shape[1]} values for {len(props)} properties")
            if len(elements) == 1 and handle.read().strip():
                raise InputError(f"{path}: the PLY file has more rows than the {count} vertices of its header")
            columns = {name: data[:, i] for i, (name, _) in enumerate(props)}
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            order = "<" if fmt == "binary_little_endian" else ">"
            dtype = np.dtype([(name, order + code) for name, code in props])
            if dtype.itemsize * count > path.stat().st_size:  # before reading: a lying count allocates
                raise InputError(f"{path}: the PLY header says {count} vertices, more than the file can hold")
            raw = handle.read(dtype.itemsize * count)
            if len(raw) < dtype.itemsize * count:
                raise InputError(f"{path}: truncated PLY file")
            if len(elements) == 1 and len(handle.read(dtype.itemsize)) == dtype.itemsize:
                raise InputError(f"{path}: the PLY file holds more vertices than the {count} of its header")
            data = np.frombuffer(raw, dtype=dtype, count=count)
            columns = {name: data[name].astype(data[name].dtype.newbyteorder("=")) for name, _ in props}
        else:
            raise InputError(f"{path}: unknown PLY format {fmt!r}")
    if not all(n in columns for n in "xyz"):
        raise InputError(f"{path}: PLY vertices lack x, y, z")
    xyz = np.column_stack([columns[n].astype(np.float64) for n in "xyz"])
    attrs = standard_fields({n: np.ascontiguousarray(v) for n, v in columns.items() if n not in ("x", "y", "z")})
    return PointCloud(xyz, attrs, None, str(path))


_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


def write_ply(cloud: PointCloud, tmp: Path) -> None:
    fields = {"x": cloud.xyz[:, 0], "y": cloud.xyz[:, 1], "z": cloud.xyz[:, 2]}
    for name, values in cloud.attrs.items():
        values = np.asarray(values)
        code = values.dtype.str[1:]
        if values.dtype == np.bool_:
            values = values.astype(np.uint8)
        elif code not in _PLY_NAMES:  # 64-bit integers have no PLY type
            values = values.astype(np.float64)
        fields[name] = values
    dtype = np.dtype([(n, "<" + v.dtype.str[1:]) for n, v in fields.items()])
    data = np.empty(len(cloud), dtype=dtype)
    for name, values in fields.items():
        data[name] = values
    lines = ["ply", "format binary_little_endian 1.0", "comment written by forestseg",
             f"element vertex {len(cloud)}"]
    lines += [f"property {_PLY_NAMES[dtype[n].str[1:]]} {n}" for n in fields]
    lines.append("end_header")
    with open(tmp, "wb") as handle:
        handle.write(("\n".join(lines) + "\n").encode("ascii"))
        handle.write(data.tobytes())
