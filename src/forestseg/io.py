"""Reading and writing point clouds: LAS/LAZ (laspy + lazrs), PLY, x y z text/CSV and .npy.

Every write goes to a temporary file beside the target and is renamed into place, so an interrupted or
failed write never leaves a partial output file.
"""
from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ._outputs import atomic_path  # the one atomic-write helper; re-exported for the writers
from .cloud import PointCloud
from .errors import InputError

LAS_SUFFIXES = (".las", ".laz")
TEXT_SUFFIXES = (".txt", ".xyz", ".csv", ".asc", ".pts")
SUFFIXES = (*LAS_SUFFIXES, *TEXT_SUFFIXES, ".ply", ".npy")

# When extra fields are added to a LAS file of an old point format, it moves to the LAS 1.4 format
# that carries the same standard fields (and RGB / waveform where the old one had them).
_FORMAT_FOR_EXTRA_FIELDS = {0: 6, 1: 6, 2: 7, 3: 7, 4: 9, 5: 10}
_XYZ_RAW = ("X", "Y", "Z")


def file_type(path) -> str:
    """The extension of `path`, lower case, when forestseg reads and writes that type; else a one-line
    InputError naming the known ones (so a bad output name fails before any work)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(f"{path}: unknown file type {path.suffix!r} (known: {', '.join(SUFFIXES)})")
    return suffix


# ----------------------------------------------------------------------------------------------- reading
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
    reader = {".ply": _read_ply, ".npy": _read_npy}.get(suffix, _read_text)
    if suffix in LAS_SUFFIXES:
        reader = _read_las
    cloud = reader(path)
    cloud.source = str(path)
    return cloud.check() if check else cloud


def _las_error(path: Path, error: Exception) -> InputError:
    message = str(error).splitlines()[0] if str(error) else type(error).__name__
    return InputError(f"{path}: not a readable LAS/LAZ file ({message})")


def extra_no_data(header) -> dict:
    """Extra-bytes field name -> its "no data" value, for the fields whose record declares one (LAS 1.4
    R15, options bit 0); lidR, for one, writes "no tree" as the largest float64."""
    out = {}
    for vlr in getattr(header, "vlrs", ()) if header is not None else ():
        for struct in getattr(vlr, "extra_bytes_structs", ()):
            if struct.options & 1:
                name = struct.name.decode("ascii", "replace") if isinstance(struct.name, bytes) else str(struct.name)
                out[name.rstrip("\x00")] = struct.no_data[0]
    return out


def check_las_header(path, header) -> None:
    """Refuse a LAS/LAZ header that the file contradicts, before any point is decoded.

    - scales must be positive and finite (a zero scale puts every point on the offset);
    - LAS 1.4: a non-zero legacy point count equals the 64-bit one; the points by return never sum to more
      than the point count (an edited count);
    - uncompressed: the point records between the header and the EVLRs are exactly the point count;
    - LAZ: the chunk table is sane (its offset inside the file, the chunk count that the point count needs,
      the chunk sizes summing to the compressed data) before lazrs reads any chunk: a damaged table would
      make it allocate without bound and abort the process.
    """
    import struct

    path = Path(path)
    scales, offsets = np.asarray(header.scales, float), np.asarray(header.offsets, float)
    if not (np.isfinite(scales).all() and (scales > 0).all() and np.isfinite(offsets).all()):
        raise InputError(f"{path}: invalid header scale {scales.tolist()} / offset {offsets.tolist()} "
                         "(scales must be positive)")
    count = int(header.point_count)
    size = path.stat().st_size
    start = int(header.offset_to_point_data)
    with open(path, "rb") as handle:
        raw = handle.read(375)
        if len(raw) < 227:
            raise InputError(f"{path}: truncated LAS header")
        minor = raw[25]
        legacy = struct.unpack_from("<I", raw, 107)[0]
        by_return = sum(struct.unpack_from("<5I", raw, 111))
        if minor >= 4 and len(raw) >= 375:
            count64 = struct.unpack_from("<Q", raw, 247)[0]
            if legacy and legacy != count64:
                raise InputError(f"{path}: the header's point counts disagree (legacy {legacy}, LAS 1.4 {count64})")
            by_return = sum(struct.unpack_from("<15Q", raw, 255))
        if by_return > count:
            raise InputError(f"{path}: the header counts {by_return} points by return but {count} points in all")
        if size < start:
            raise InputError(f"{path}: truncated file (point data would start at byte {start}, the file has {size})")
        record = int(header.point_format.size)
        evlr = int(getattr(header, "start_of_first_evlr", 0) or 0)
        compressed = header.point_format.id >= 128 or any(type(v).__name__ == "LasZipVlr" for v in header.vlrs) \
            or path.suffix.lower() == ".laz"
        if not compressed:
            end = evlr if start < evlr <= size else size
            held = (end - start) // record
            if held != count:
                raise InputError(f"{path}: the header says {count} points, the file holds {held}")
            return
        _check_chunk_table(path, header, handle, start, size, count)


def _check_chunk_table(path, header, handle, start, size, count) -> None:
    import struct

    import lazrs

    vlr = next((v for v in header.vlrs if type(v).__name__ == "LasZipVlr"), None)
    if vlr is None or count == 0:
        return
    try:
        laz = lazrs.LazVlr(vlr.record_data_bytes())
    except Exception as error:  # lazrs's own error type
        raise InputError(f"{path}: invalid LAZ record ({error})") from None
    handle.seek(start)
    head = handle.read(8)
    if len(head) < 8:
        raise InputError(f"{path}: truncated file (no LAZ data)")
    table_at = struct.unpack("<q", head)[0]
    if table_at == -1:  # written by a streaming compressor: no table, lazrs reads the chunks in sequence
        return
    if not start + 8 <= table_at <= size - 8:
        raise InputError(f"{path}: damaged LAZ chunk table (offset {table_at} outside the file of {size} bytes)")
    handle.seek(table_at)
    version, n_chunks = struct.unpack("<II", handle.read(8))
    fixed = not laz.uses_variable_size_chunks()
    chunk = laz.chunk_size()
    expected = -(-count // chunk) if fixed and chunk else None
    if version != 0 or n_chunks == 0 or n_chunks > size or (expected is not None and n_chunks != expected):
        raise InputError(f"{path}: damaged LAZ chunk table ({n_chunks} chunks for {count} points"
                         + (f" in chunks of {chunk}" if fixed else "") + ")")
    handle.seek(start)
    try:
        table = lazrs.read_chunk_table(handle, laz)
    except Exception as error:
        raise InputError(f"{path}: damaged LAZ chunk table ({error})") from None
    if table is None:
        return
    points = [int(p) for p, _ in table]
    sizes = [int(b) for _, b in table]
    if min(sizes) <= 0 or sum(sizes) != table_at - start - 8 or (not fixed and sum(points) != count):
        raise InputError(f"{path}: damaged LAZ chunk table (the chunk sizes do not match the compressed data)")
    if header.point_format.id >= 6:  # layered chunks (LAZ 1.4) begin with a raw point and their point count
        record = int(header.point_format.size)
        held, at = 0, start + 8
        for chunk_bytes in sizes:
            handle.seek(at + record)
            word = handle.read(4)
            if len(word) < 4:
                raise InputError(f"{path}: truncated LAZ chunk")
            held += struct.unpack("<I", word)[0]
            at += chunk_bytes
        if held != count:
            raise InputError(f"{path}: the header says {count} points, the file's chunks hold {held}")


def las_to_cloud(points, header, path: Path) -> PointCloud:
    """A PointCloud from laspy point records (missing "no data" values as NaN), with `header` attached."""
    attrs = {}
    no_data = extra_no_data(header)
    for name in points.point_format.dimension_names:
        if name not in _XYZ_RAW:
            values = np.asarray(points[name]).copy()
            if name in no_data:  # "no data" reads as missing: NaN (integers become float64 to hold it)
                missing = values == no_data[name]
                if missing.any():
                    values = values.astype(np.float64) if values.dtype.kind != "f" else values
                    values[missing] = np.nan
            attrs[name] = values
    xyz = np.column_stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z)])
    return PointCloud(xyz, attrs, header, str(path))


def _read_las(path: Path) -> PointCloud:
    import laspy

    try:
        with laspy.open(path) as reader:
            check_las_header(path, reader.header)
            las = reader.read()
    except InputError:
        raise
    except Exception as error:  # laspy, lazrs and numpy all raise their own types for broken files
        raise _las_error(path, error) from None
    if len(las.points) != las.header.point_count:
        raise InputError(f"{path}: truncated file ({len(las.points)} of {las.header.point_count} points)")
    return las_to_cloud(las.points, las.header, path)


def iter_chunks(path, chunk_size: int = 2_000_000) -> Iterator[PointCloud]:
    """Read a LAS/LAZ file piece by piece, for files larger than memory."""
    import laspy

    path = Path(path)
    if file_type(path) not in LAS_SUFFIXES:
        raise InputError(f"{path}: chunked reading needs a LAS/LAZ file")
    try:
        with laspy.open(path) as reader:
            check_las_header(path, reader.header)
            for points in reader.chunk_iterator(chunk_size):
                yield las_to_cloud(points, reader.header, path)
    except InputError:
        raise
    except Exception as error:
        raise _las_error(path, error) from None


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_text(path: Path) -> PointCloud:
    with open(path, "r", errors="replace") as handle:
        first = handle.readline()
    delimiter = "," if "," in first else (";" if ";" in first else None)
    tokens = [t.strip() for t in (first.split(delimiter) if delimiter else first.split())]
    has_names = bool(tokens) and not all(_is_number(t) for t in tokens if t)
    try:
        data = np.loadtxt(path, delimiter=delimiter, skiprows=int(has_names), ndmin=2, dtype=np.float64)
    except ValueError as error:
        raise InputError(f"{path}: not a point-cloud text file ({str(error).splitlines()[0]})") from None
    if data.size == 0:
        raise InputError(f"{path}: the file holds no points")
    if data.shape[1] < 3:
        raise InputError(f"{path}: needs at least 3 columns (x y z), found {data.shape[1]}")
    if has_names:
        names = [re.sub(r"\W", "_", t) or f"field_{i}" for i, t in enumerate(tokens)]
        if [n.lower() for n in names[:3]] != ["x", "y", "z"]:
            raise InputError(f"{path}: the first three columns must be x, y, z (found {', '.join(names[:3])})")
    else:
        names = ["x", "y", "z"] + [f"field_{i}" for i in range(3, data.shape[1])]
    attrs = {name: data[:, i].copy() for i, name in enumerate(names) if i >= 3}
    return PointCloud(data[:, :3], attrs, None, str(path))


def _read_npy(path: Path) -> PointCloud:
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
        attrs = {n: np.ascontiguousarray(data[n]) for n in data.dtype.names if n not in "xyz"}
        return PointCloud(xyz, attrs, None, str(path))
    if data.ndim != 2 or data.shape[1] < 3:
        raise InputError(f"{path}: expected an (n, 3+) array or a structured array, got shape {data.shape}")
    if data.dtype.kind not in "biuf":
        raise InputError(f"{path}: array of dtype {data.dtype}; point coordinates must be numbers")
    attrs = {f"field_{i}": data[:, i].copy() for i in range(3, data.shape[1])}
    return PointCloud(data[:, :3].astype(np.float64), attrs, None, str(path))


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _read_ply(path: Path) -> PointCloud:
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
            data = np.frombuffer(raw, dtype=dtype, count=count)
            columns = {name: data[name].astype(data[name].dtype.newbyteorder("=")) for name, _ in props}
        else:
            raise InputError(f"{path}: unknown PLY format {fmt!r}")
    if not all(n in columns for n in "xyz"):
        raise InputError(f"{path}: PLY vertices lack x, y, z")
    xyz = np.column_stack([columns[n].astype(np.float64) for n in "xyz"])
    attrs = {n: np.ascontiguousarray(v) for n, v in columns.items() if n not in "xyz"}
    return PointCloud(xyz, attrs, None, str(path))


# ----------------------------------------------------------------------------------------------- writing
def write(cloud: PointCloud, path) -> Path:
    """Write a cloud; the format follows the file extension. Returns the path written.

    LAS/LAZ keeps the source header (scales, offsets, VLRs with the CRS) and every original dimension
    bit-exact; fields the point format lacks become extra bytes, moving the file to LAS 1.4 and point
    format 6 or above when needed.
    """
    path = Path(path)
    suffix = file_type(path)
    writer = {".ply": _write_ply, ".npy": _write_npy, ".las": _write_las, ".laz": _write_las}.get(suffix)
    with atomic_path(path) as tmp:
        (writer or _write_text)(cloud, tmp)
    return path


def _extra_type(values: np.ndarray) -> np.dtype:
    dtype = np.asarray(values).dtype
    if dtype == np.bool_:
        return np.dtype(np.uint8)
    if dtype.kind not in "iuf":
        raise InputError(f"field of dtype {dtype} cannot be written to LAS")
    return dtype


def _las_header(cloud: PointCloud, new_fields: list[str]):
    import laspy

    source = cloud.header
    if source is None:
        header = laspy.LasHeader(point_format=6, version="1.4")
        mins = np.floor(cloud.xyz.min(axis=0)) if len(cloud) else np.zeros(3)
        header.offsets = mins
        header.scales = np.array([0.001, 0.001, 0.001])
    else:
        fmt_id = source.point_format.id
        version = str(source.version)
        if new_fields and fmt_id < 6:
            fmt_id, version = _FORMAT_FOR_EXTRA_FIELDS[fmt_id], "1.4"
        elif new_fields and version != "1.4":
            version = "1.4"
        header = laspy.LasHeader(point_format=fmt_id, version=version)
        header.scales, header.offsets = source.scales.copy(), source.offsets.copy()
        for name in ("file_source_id", "system_identifier", "generating_software", "creation_date", "uuid"):
            with contextlib.suppress(Exception):
                setattr(header, name, getattr(source, name))
        # laspy rewrites the extra-bytes and laszip records itself; COPC's describe the input's octree layout,
        # which a rewritten file does not have (it is plain LAZ)
        skip = ("ExtraBytesVlr", "LasZipVlr", "CopcInfoVlr", "CopcHierarchyVlr")
        for vlr in source.vlrs:
            if type(vlr).__name__ not in skip:
                header.vlrs.append(vlr)
        if source.evlrs:
            header.evlrs = [v for v in source.evlrs if type(v).__name__ not in skip]
        if header.version.minor >= 4 and any(type(v).__name__ == "WktCoordinateSystemVlr" for v in header.vlrs):
            header.global_encoding.wkt = True
        no_data = extra_no_data(source)
        for dim in source.point_format.extra_dimensions:
            if dim.name in cloud.attrs:  # a replaced field takes its new type (e.g. treeID -> int32)
                dtype = _extra_type(cloud.attrs[dim.name])
                keep = dim.name in no_data and dtype.kind == "f"  # missing values are written back as no data
                header.add_extra_dim(laspy.ExtraBytesParams(dim.name, dtype, description=dim.description,
                                                            no_data=[no_data[dim.name]] if keep else None))
    return header


def _las_header_for(cloud: PointCloud):
    import laspy

    standard = set(cloud.header.point_format.dimension_names) if cloud.header is not None else set()
    new_fields = [n for n in cloud.attrs if n not in standard]
    header = _las_header(cloud, new_fields)
    known = set(header.point_format.dimension_names)
    for name in new_fields:
        if name not in known and name != "scan_angle_rank":
            header.add_extra_dim(laspy.ExtraBytesParams(name, _extra_type(cloud.attrs[name])))
    return header


def _las_record(cloud: PointCloud, header, where):
    import laspy

    record = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
    raw = np.round((cloud.xyz - header.offsets) / header.scales)
    if len(cloud) and (raw.min() < -(2**31) or raw.max() >= 2**31):
        raise InputError(f"{where}: coordinates do not fit the LAS scale/offset of the source file")
    for axis, name in enumerate(_XYZ_RAW):
        record[name] = raw[:, axis].astype(np.int32)
    target = set(record.point_format.dimension_names)
    no_data = extra_no_data(cloud.header)
    for name, values in cloud.attrs.items():
        if name in no_data and np.asarray(values).dtype.kind == "f":
            values = np.where(np.isnan(values), no_data[name], values)
        if name == "scan_angle_rank" and "scan_angle" in target and name not in target:
            record["scan_angle"] = np.round(np.asarray(values, dtype=np.float64) / 0.006).astype(np.int16)
        elif name in target:
            values = _fitting(values, np.asarray(record[name]).dtype, name, where)
            try:
                record[name] = values
            except OverflowError as error:  # laspy's bound on bit fields (classification 0-31 in formats < 6)
                raise InputError(f"{where}: field {name!r} does not fit LAS ({error})") from None
    return record


def _fitting(values, dtype: np.dtype, name: str, where) -> np.ndarray:
    """`values` for a LAS field of integer `dtype`, refused (not wrapped or truncated) when they do not fit:
    classification 300 would become 44, -1 255, 2.7 2."""
    values = np.asarray(values)
    if dtype.kind not in "iu" or values.dtype.kind not in "iuf" or not values.size:
        return values
    if values.dtype.kind == "f":
        bad = ~np.isfinite(values) | (values != np.round(values))
        if bad.any():
            raise InputError(f"{where}: field {name!r} holds non-integer values (e.g. {values[bad][0]!r}); "
                             f"LAS stores it as {dtype}")
    info = np.iinfo(dtype)
    low, high = values.min(), values.max()
    if low < info.min or high > info.max:
        raise InputError(f"{where}: field {name!r} ranges {low:g} to {high:g}, outside what LAS stores "
                         f"({dtype}: {info.min} to {info.max})")
    return values.astype(dtype) if values.dtype != dtype else values


def _write_las(cloud: PointCloud, tmp: Path) -> None:
    import laspy

    header = _las_header_for(cloud)
    las = laspy.LasData(header)
    las.points = _las_record(cloud, header, cloud.source)
    if len(cloud):
        las.update_header()
    las.write(str(tmp), do_compress=tmp.suffix.lower() == ".laz")


def write_las_chunks(chunks: Iterable[PointCloud], path) -> Path:
    """Stream clouds with the same fields into one LAS/LAZ file (the first chunk sets the header).

    A chunk whose fields differ from the first chunk's is refused (InputError naming the fields, no file
    written): the header cannot gain a field later, and a field a chunk lacks would be written as 0."""
    import laspy

    path = Path(path)
    if file_type(path) not in LAS_SUFFIXES:
        raise InputError(f"{path}: chunked writing needs a .las or .laz file")
    with atomic_path(path) as tmp:
        writer, header, names = None, None, None
        try:
            for number, chunk in enumerate(chunks, 1):
                if writer is None:
                    header, names = _las_header_for(chunk), set(chunk.attrs)
                    writer = laspy.open(str(tmp), mode="w", header=header, do_compress=path.suffix.lower() == ".laz")
                elif set(chunk.attrs) != names:
                    extra, missing = sorted(set(chunk.attrs) - names), sorted(names - set(chunk.attrs))
                    what = "; ".join(([f"fields {extra} not in the first chunk"] if extra else [])
                                     + ([f"lacks fields {missing}"] if missing else []))
                    raise InputError(f"{path}: chunk {number} {what}")
                writer.write_points(_las_record(chunk, header, path))
        finally:
            if writer is not None:
                writer.close()
        if writer is None:
            raise InputError(f"{path}: nothing to write")
    return path


def _write_text(cloud: PointCloud, tmp: Path) -> None:
    names = cloud.field_names()
    columns = [cloud.xyz] + [np.asarray(cloud.attrs[n]).reshape(-1, 1) for n in cloud.attrs]
    data = np.hstack([c.astype(np.float64) for c in columns]) if len(cloud) else np.zeros((0, len(names)))
    delimiter = "," if tmp.suffix.lower() == ".csv" else " "
    formats = ["%.6f"] * 3 + [("%d" if cloud.attrs[n].dtype.kind in "iub" else "%.9g") for n in cloud.attrs]
    np.savetxt(tmp, data, fmt=formats, delimiter=delimiter, header=delimiter.join(names), comments="")


def _structured(cloud: PointCloud) -> np.ndarray:
    dtype = [("x", "f8"), ("y", "f8"), ("z", "f8")] + [(n, np.asarray(v).dtype) for n, v in cloud.attrs.items()]
    out = np.empty(len(cloud), dtype=dtype)
    for axis, name in enumerate("xyz"):
        out[name] = cloud.xyz[:, axis]
    for name, values in cloud.attrs.items():
        out[name] = values
    return out


def _write_npy(cloud: PointCloud, tmp: Path) -> None:
    with open(tmp, "wb") as handle:
        np.save(handle, _structured(cloud))


_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


def _write_ply(cloud: PointCloud, tmp: Path) -> None:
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


def table_csv(table: dict) -> str:
    """The CSV text of a dict of equal-length columns, the one CSV format forestseg writes: a header line,
    one line per row ending in "\\n", floats at full (round-trip) precision (nan, inf as words), integers
    as integers. Round before for fewer digits."""
    import csv
    import io as text_io

    columns = [np.asarray(values).tolist() for values in table.values()]  # Python numbers: repr round-trips
    if len({len(c) for c in columns}) > 1:
        raise ValueError(f"table columns differ in length: {dict(zip(table, map(len, columns)))}")
    buffer = text_io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(list(table))
    writer.writerows(zip(*columns))
    return buffer.getvalue()


def write_table_csv(table: dict, path) -> Path:
    """:func:`table_csv` written to `path`, all or nothing."""
    text = table_csv(table)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8", newline="")
    return Path(path)
