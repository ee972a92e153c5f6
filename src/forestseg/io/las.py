"""LAS/LAZ through laspy + lazrs: whole files, chunks of large files, and streamed writes."""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..core.outputs import atomic_path
from ..core.cloud import PointCloud
from ..core.errors import InputError
from .filetypes import LAS_SUFFIXES, file_type
from .las_header import check_las_file, check_las_header, extra_no_data


# New fields are extra bytes, which every LAS version carries (lidR writes them in 1.2): the input's version
# and point format stay. A field the old formats cannot hold (classification above 31: 5 bits) moves the file to
# the LAS 1.4 format that carries the same standard fields (and RGB / waveform where the old one had them).
_FORMAT_FOR_EXTRA_FIELDS = {0: 6, 1: 6, 2: 7, 3: 7, 4: 9, 5: 10}
_OLD_FORMAT_CLASSES = 31
_XYZ_RAW = ("X", "Y", "Z")


def _las_error(path: Path, error: Exception) -> InputError:
    message = str(error).splitlines()[0] if str(error) else type(error).__name__
    return InputError(f"{path}: not a readable LAS/LAZ file ({message})")


def las_to_cloud(points, header, path: Path, fields=None) -> PointCloud:
    """A PointCloud from laspy point records (missing "no data" values as NaN), with `header` attached; only the
    dimensions named in `fields` besides the coordinates, when given."""
    attrs = {}
    no_data = extra_no_data(header)
    for name in points.point_format.dimension_names:
        if name not in _XYZ_RAW and (fields is None or name in fields):
            values = np.asarray(points[name]).copy()
            if name in no_data:  # "no data" reads as missing: NaN (integers become float64 to hold it)
                missing = values == no_data[name]
                if missing.any():
                    values = values.astype(np.float64) if values.dtype.kind != "f" else values
                    values[missing] = np.nan
            attrs[name] = values
    xyz = np.column_stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z)])
    return PointCloud(xyz, attrs, header, str(path))


def read_las(path: Path) -> PointCloud:
    import laspy

    try:
        check_las_file(path)  # before laspy: a damaged record count or chunk table would hang or abort it
        with laspy.open(path) as reader:
            check_las_header(path, reader.header)
            las = reader.read()
    except InputError:
        raise
    except Exception as error:  # laspy, lazrs and numpy all raise their own types for broken files
        raise _las_error(path, error) from None
    except BaseException as error:  # a panic in lazrs (pyo3's PanicException) is no Exception
        if isinstance(error, (KeyboardInterrupt, SystemExit, GeneratorExit)):
            raise
        raise _las_error(path, error) from None
    if len(las.points) != las.header.point_count:
        raise InputError(f"{path}: truncated file ({len(las.points)} of {las.header.point_count} points)")
    return las_to_cloud(las.points, las.header, path)


def iter_chunks(path, chunk_size: int = 2_000_000, start: int = 0, stop: int | None = None,
                fields=None) -> Iterator[PointCloud]:
    """Read a LAS/LAZ file piece by piece, for files larger than memory: the points ``start:stop`` (a LAZ
    file is entered at the compressed chunk holding `start`, through its chunk table); only the dimensions
    named in `fields` besides the coordinates, when given."""
    import laspy

    path = Path(path)
    if file_type(path) not in LAS_SUFFIXES:
        raise InputError(f"{path}: chunked reading needs a LAS/LAZ file")
    try:
        check_las_file(path)
        with laspy.open(path) as reader:
            check_las_header(path, reader.header)
            stop = reader.header.point_count if stop is None else min(int(stop), reader.header.point_count)
            if start:
                reader.seek(int(start))
            left = stop - int(start)
            while left > 0:
                points = reader.read_points(min(chunk_size, left))
                if len(points) == 0:
                    break
                left -= len(points)
                yield las_to_cloud(points, reader.header, path, fields)
    except InputError:
        raise
    except Exception as error:
        raise _las_error(path, error) from None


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
        classes = np.asarray(cloud.attrs.get("classification", np.zeros(0, np.uint8)))
        if fmt_id < 6 and classes.size and int(classes.max()) > _OLD_FORMAT_CLASSES:
            fmt_id, version = _FORMAT_FOR_EXTRA_FIELDS[fmt_id], "1.4"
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
    """The point record of `cloud` for `header`, written into laspy's structured array directly: a LAS bit
    field (return number, classification flags...) is packed with the others of its byte at once, instead
    of laspy's read-modify-write of the byte per field."""
    import laspy

    record = laspy.ScaleAwarePointRecord.zeros(len(cloud), header=header)
    array = record.array
    raw = np.round((cloud.xyz - header.offsets) / header.scales)
    if len(cloud) and (raw.min() < -(2**31) or raw.max() >= 2**31):
        raise InputError(f"{where}: coordinates do not fit the LAS scale/offset of the source file")
    for axis, name in enumerate(_XYZ_RAW):
        array[name] = raw[:, axis]
    target = set(record.point_format.dimension_names)
    bit_fields = record.sub_fields_dict  # name -> (the byte's field, SubField(name, mask))
    packed: dict[str, np.ndarray] = {}
    no_data = extra_no_data(cloud.header)
    for name, values in cloud.attrs.items():
        if name in _XYZ_RAW:  # laspy's raw coordinates: written from cloud.xyz only
            raise InputError(f"{where}: field {name!r} has the name of a LAS raw coordinate; rename it")
        if name in no_data and np.asarray(values).dtype.kind == "f":
            values = np.where(np.isnan(values), no_data[name], values)
        if name == "scan_angle_rank" and "scan_angle" in target and name not in target:
            # degrees to LAS 1.4 units of 0.006 degree, refused (not wrapped) outside int16
            steps = np.round(np.asarray(values, dtype=np.float64) / 0.006)
            array["scan_angle"] = _fitting(steps, np.dtype(np.int16), name, where)
        elif name in bit_fields:
            byte, sub = bit_fields[name]
            dtype = array.dtype[byte]
            values = _fitting(values, dtype, name, where)
            shift = (sub.mask & -sub.mask).bit_length() - 1
            if len(values) and int(values.max()) > sub.mask >> shift:  # classification 0-31 in formats < 6
                raise InputError(f"{where}: field {name!r} does not fit LAS (value {int(values.max())} is greater "
                                 f"than allowed (max: {sub.mask >> shift}))")
            bits = values.astype(dtype, copy=False) << dtype.type(shift)
            packed[byte] = packed[byte] | bits if byte in packed else bits
        elif name in target:
            dim = record.point_format.dimension_by_name(name)
            if not dim.is_standard and dim.is_scaled:  # extra bytes with a scale: laspy scales them
                record[name] = values
                continue
            array[name] = _fitting(values, array.dtype[name], name, where)
    for byte, bits in packed.items():
        array[byte] = bits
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


def write_las(cloud: PointCloud, tmp: Path) -> None:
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
