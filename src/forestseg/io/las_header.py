"""What a LAS/LAZ header declares, and whether the file agrees with it before any point is decoded."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import InputError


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
