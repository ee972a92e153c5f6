"""What a LAS/LAZ header declares, and whether the file agrees with it before any point is decoded."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import InputError

MAX_COORDINATE = 1e12  # m (or degrees, feet): what 2**31 * scale + |offset| may reach
# lazrs allocates a whole chunk of decompressed points up front: a fixed chunk size larger than the point
# count and than this many bytes of points is a damaged record, not a layout
MAX_CHUNK_BYTES = 2**28
_VLR_HEADER, _EVLR_HEADER = 54, 60
# LASzip item type -> its size in bytes (None: extra bytes, any size)
_ITEM_SIZES = {0: None, 6: 20, 7: 8, 8: 6, 9: 29, 10: 30, 11: 6, 12: 8, 13: 29, 14: None}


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


def check_las_file(path) -> None:
    """Refuse, from the raw bytes and before laspy or lazrs see the file, what would make them walk or
    allocate without bound: a VLR or EVLR count or length the file cannot hold (laspy would walk four billion
    records), and a LAZ record or chunk table that contradicts the file (lazrs would allocate the chunk
    size it declares, or a damaged table's, and abort the process). For LAZ files of point formats 0-5 with
    fixed-size chunks, whose last chunk does not store its point count, the last chunk is decoded with the
    header's count: a count below the chunk's points leaves its data unread and is refused (laspy would
    silently read the first points only)."""
    import struct

    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as handle:
        raw = handle.read(375)
        if len(raw) < 227 or raw[:4] != b"LASF":
            raise InputError(f"{path}: not a readable LAS/LAZ file (no LASF signature)")
        minor = raw[25]
        header_size, start, n_vlrs = struct.unpack_from("<HII", raw, 94)
        fmt, record = raw[104], struct.unpack_from("<H", raw, 105)[0]
        count = struct.unpack_from("<I", raw, 107)[0]
        if minor >= 4 and len(raw) >= 375:
            count = struct.unpack_from("<Q", raw, 247)[0] or count
        if not 227 <= header_size <= start <= size:
            raise InputError(f"{path}: damaged LAS header (header size {header_size}, point data at byte {start}, "
                             f"file of {size} bytes)")
        if n_vlrs * _VLR_HEADER > start - header_size:
            raise InputError(f"{path}: damaged LAS header ({n_vlrs} VLRs cannot fit in the {start - header_size} "
                             "bytes before the point data)")
        laszip, at = None, header_size
        for _ in range(n_vlrs):
            handle.seek(at)
            vlr = handle.read(_VLR_HEADER)
            length = struct.unpack_from("<H", vlr, 20)[0]
            if at + _VLR_HEADER + length > start:
                raise InputError(f"{path}: damaged LAS header (a VLR runs past the start of the point data)")
            if vlr[2:18].rstrip(b"\0") == b"laszip encoded" and struct.unpack_from("<H", vlr, 18)[0] == 22204:
                laszip = handle.read(length)
            at += _VLR_HEADER + length
        if minor >= 4 and len(raw) >= 375:
            evlr_at, n_evlrs = struct.unpack_from("<QI", raw, 235)
            if n_evlrs and not (start <= evlr_at and evlr_at + n_evlrs * _EVLR_HEADER <= size):
                raise InputError(f"{path}: damaged LAS header ({n_evlrs} EVLRs at byte {evlr_at} do not fit in the "
                                 f"file of {size} bytes)")
            at = evlr_at
            for _ in range(n_evlrs if n_evlrs else 0):
                handle.seek(at)
                length = struct.unpack_from("<Q", handle.read(_EVLR_HEADER), 20)[0]
                if at + _EVLR_HEADER + length > size:
                    raise InputError(f"{path}: damaged LAS header (an EVLR runs past the end of the file)")
                at += _EVLR_HEADER + length
        if laszip is not None and count:
            _check_chunk_table(path, laszip, fmt & 0x3F, record, handle, start, size, count)


def check_las_header(path, header) -> None:
    """Refuse a LAS/LAZ header that the file contradicts, before any point is decoded.

    - scales must be positive and finite (a zero scale puts every point on the offset);
    - LAS 1.4: a non-zero legacy point count equals the 64-bit one; the points by return never sum to more
      than the point count (an edited count);
    - uncompressed: the point records between the header and the EVLRs are exactly the point count;
    - LAZ: see :func:`check_las_file`, which runs before laspy opens the file.
    """
    import struct

    path = Path(path)
    scales, offsets = np.asarray(header.scales, float), np.asarray(header.offsets, float)
    # the largest coordinate a point can hold is 2**31 * scale + |offset|: beyond MAX_COORDINATE they are
    # not coordinates on Earth (scale 1e300 turns every point into garbage or infinity)
    if not (np.isfinite(scales).all() and (scales > 0).all() and np.isfinite(offsets).all()
            and (scales <= (MAX_COORDINATE - np.abs(offsets)) / 2.0**31).all()):
        raise InputError(f"{path}: invalid header scale {scales.tolist()} / offset {offsets.tolist()} "
                         f"(scales must be positive, and coordinates reach at most {MAX_COORDINATE:g})")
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


def _check_chunk_table(path, laszip: bytes, fmt: int, record: int, handle, start, size, count) -> None:
    import struct

    import lazrs

    try:
        laz = lazrs.LazVlr(laszip)
    except Exception as error:  # lazrs's own error type
        raise InputError(f"{path}: invalid LAZ record ({error})") from None
    # lazrs decodes each item into the record at the size the item declares: a size that is not the item's,
    # or items that do not add up to the header's record length, make it panic
    n_items = struct.unpack_from("<H", laszip, 32)[0] if len(laszip) >= 34 else 0
    items = [struct.unpack_from("<HHH", laszip, 34 + 6 * i) for i in range(n_items) if 40 + 6 * i <= len(laszip)]
    if (len(items) != n_items or not items or sum(size for _, size, _ in items) != record
            or any(_ITEM_SIZES.get(kind, -1) not in (size, None) for kind, size, _ in items)):
        raise InputError(f"{path}: invalid LAZ record (items {[(k, s) for k, s, _ in items]} for point records of "
                         f"{record} bytes)")
    fixed = not laz.uses_variable_size_chunks()
    chunk = laz.chunk_size()
    if fixed and not 0 < chunk <= max(count, MAX_CHUNK_BYTES // max(record, 1)):
        raise InputError(f"{path}: damaged LAZ record (chunks of {chunk} points for {count} points in all)")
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
    if not fixed and max(points) > MAX_CHUNK_BYTES // max(record, 1):
        raise InputError(f"{path}: damaged LAZ chunk table (a chunk of {max(points)} points)")
    if fmt < 6 and fixed:
        first = (len(sizes) - 1) * chunk
        _check_last_chunk(path, laszip, record, handle, start, first, count - first, table_at)
    if fmt >= 6:  # layered chunks (LAZ 1.4) begin with a raw point and their point count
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


class _Trickle:
    """A file view that hands lazrs a few bytes per read, so that its position after decoding tells how much
    of the compressed data the decoder used (to within one read)."""

    STEP = 16

    def __init__(self, handle):
        self.handle = handle

    def readinto(self, buffer) -> int:
        data = self.handle.read(min(len(buffer), self.STEP))
        buffer[:len(data)] = data
        return len(data)

    def read(self, n=-1) -> bytes:
        return self.handle.read(self.STEP if n is None or n < 0 else min(n, self.STEP))

    def seek(self, offset, whence=0):
        return self.handle.seek(offset, whence)

    def tell(self):
        return self.handle.tell()


def _check_last_chunk(path, laszip: bytes, record: int, handle, start: int, first: int, points: int,
                      chunk_end: int) -> None:
    """Decode the last chunk (points `first` on) with the point count the header leaves it (its own count is
    not stored in point formats 0-5): an undercount leaves compressed bytes unread, an overcount reads past
    the chunk."""
    import lazrs

    if points <= 0:
        raise InputError(f"{path}: damaged LAZ chunk table (no points left for the last chunk)")
    slack = 2 * _Trickle.STEP + 8  # one read of look-ahead, and the bytes the encoder flushes at the end
    handle.seek(start)
    try:
        decoder = lazrs.LasZipDecompressor(_Trickle(handle), laszip)
        decoder.seek(first)
        decoder.decompress_many(bytearray(points * record))
    except Exception as error:  # lazrs's own error type
        raise InputError(f"{path}: damaged LAZ data ({str(error).splitlines()[0] if str(error) else error!r})") \
            from None
    unread = chunk_end - handle.tell()
    if unread > slack:
        raise InputError(f"{path}: the header says {first + points} points, the file's chunks hold more "
                         f"({unread} compressed bytes after the last point it counts)")
    if unread < -slack:
        raise InputError(f"{path}: the header says {first + points} points, the file's chunks hold fewer")
