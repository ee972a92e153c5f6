"""A small COPC writer for tests (laspy reads COPC but does not write it; lazrs writes variable-size chunks).

The octree: every point goes to a node of level 2, the first of each level-2 voxel to its parent (level 1),
the first point to the root, as COPC builders keep a sample on the coarse levels; one LAZ chunk per node, in node
order, and the hierarchy as one page in an EVLR. Enough for laspy's CopcReader and any LAZ reader.
"""
import io as _io
import struct

import laspy
import lazrs
import numpy as np


def write_copc(las: laspy.LasData, path) -> None:
    """Write the points of `las` (LAS 1.4, point format 6, 7 or 8) as a COPC file, reordered by node."""
    header = las.header
    xyz = np.column_stack([las.x, las.y, las.z])
    mins, maxs = xyz.min(axis=0), xyz.max(axis=0)
    center = (mins + maxs) / 2
    halfsize = float((maxs - mins).max() / 2) * 1.001 + 1e-6
    n = len(xyz)
    fine = np.clip(np.floor((xyz - (center - halfsize)) / (halfsize / 2)), 0, 3).astype(np.int64)
    _, first = np.unique(fine[1:] @ [16, 4, 1], return_index=True)
    level = np.full(n, 2)
    level[first + 1] = 1  # every level-2 voxel's parent holds a point: COPC readers walk the tree from the root
    level[0] = 0
    cell = np.where(level[:, None] == 2, fine, fine // 2) * (level[:, None] > 0)
    keys = np.column_stack([level, cell])
    order = np.lexsort((cell[:, 2], cell[:, 1], cell[:, 0], level))
    keys = keys[order]
    records = las.points.array[order]
    starts = np.r_[0, np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1, n]

    fmt = header.point_format
    vlr = lazrs.LazVlr.new_for_compression(fmt.id, fmt.num_extra_bytes, True)
    out = laspy.LasHeader(point_format=fmt, version="1.4")
    out.scales, out.offsets = header.scales, header.offsets
    info = laspy.vlrs.vlr.VLR("copc", 1, "copc info", b"\0" * 160)
    out.vlrs = [info, laspy.vlrs.vlr.VLR("laszip encoded", 22204, "lazrs", vlr.record_data())]
    out.vlrs.extend(v for v in header.vlrs if v.user_id not in ("copc", "laszip encoded")
                    and not isinstance(v, laspy.vlrs.known.ExtraBytesVlr))  # laspy writes that one itself
    out.point_count = n
    out.mins, out.maxs = mins, maxs
    head = _io.BytesIO()
    out.write_to(head)
    data = bytearray(head.getvalue())
    data[104] |= 0x80  # point format id with the compression bit, as LAZ readers expect

    body = _io.BytesIO()
    compressor = lazrs.LasZipCompressor(body, vlr)
    compressor.reserve_offset_to_chunk_table()
    base = len(data)
    for i, (lo, hi) in enumerate(zip(starts[:-1], starts[1:])):
        if i:
            compressor.finish_current_chunk()
        compressor.compress_many(records[lo:hi].tobytes())
    compressor.done()  # ends the last chunk and writes the chunk table
    body = bytearray(body.getvalue())
    struct.pack_into("<q", body, 0, struct.unpack_from("<q", body, 0)[0] + base)  # the chunk table's offset, in the file
    data += body
    stream = _io.BytesIO(bytes(data))
    stream.seek(base)
    sizes = [int(b) for _, b in lazrs.read_chunk_table(stream, vlr)]  # what the compressor wrote
    offsets = base + 8 + np.r_[0, np.cumsum(sizes)[:-1]]
    entries = [(tuple(int(v) for v in keys[lo]), int(off), size, int(hi - lo))
               for lo, hi, off, size in zip(starts[:-1], starts[1:], offsets, sizes)]

    page = b"".join(struct.pack("<iiiiQii", *key, offset, size, count) for key, offset, size, count in entries)
    evlr_start = len(data)
    data += struct.pack("<H16sHQ32s", 0, b"copc", 1000, len(page), b"copc hierarchy") + page
    struct.pack_into("<QI", data, 235, evlr_start, 1)  # start of the first EVLR, their number
    root_offset = evlr_start + 60
    spacing = 2 * halfsize / 16
    gps = np.asarray(las.gps_time) if "gps_time" in fmt.dimension_names else np.zeros(1)
    info_bytes = struct.pack("<5d2Q2d", *center, halfsize, spacing, root_offset, len(page), gps.min(), gps.max())
    struct.pack_into("<160s", data, _info_offset(bytes(data)), info_bytes.ljust(160, b"\0"))
    with open(path, "wb") as handle:
        handle.write(bytes(data))


def _info_offset(data: bytes) -> int:
    """Where the first VLR's payload starts (the header size, then the 54-byte VLR header)."""
    (header_size,) = struct.unpack_from("<H", data, 94)
    return header_size + 54
