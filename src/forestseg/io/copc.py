"""COPC (cloud-optimised point cloud) inputs of a tiled run: a tile decompresses only the octree nodes that
its region overlaps, so such files need no retiling pass.

A COPC file is a LAZ file whose chunks are the nodes of an octree, listed in its hierarchy (laspy's
``CopcReader`` reads the header and the hierarchy). The file's point order, the one a plain LAZ reader and
the outputs use, is the chunks' order in the file, so a point's index is its node's first index (nodes in
file order) plus its place in the node: a tile reads the same points, in the same order, with the same
indices as from the same data in a plain LAZ file.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import io
from ..core.errors import InputError

SUFFIX = ".copc.laz"


def is_copc(path) -> bool:
    return str(path).lower().endswith(SUFFIX)


@dataclass(frozen=True)
class Node:
    offset: int
    byte_size: int
    point_count: int
    first: int  # index in the file of the node's first point
    bounds: tuple  # xmin, ymin, xmax, ymax


def _open(handle, path):
    import laspy

    try:
        return laspy.CopcReader(handle, close_fd=False)
    except Exception as error:  # laspy and struct errors alike
        raise InputError(f"{path}: not a readable COPC file ({str(error).splitlines()[0] if str(error) else type(error).__name__})") from None


def nodes(path) -> list[Node]:
    """The octree nodes that hold points, in file order, checked against the header and the file size (a
    truncated or damaged file is one InputError naming it)."""
    from laspy.copc import Bounds, HierarchyPage

    path = Path(path)
    size = os.path.getsize(path)
    with open(path, "rb") as handle:
        reader = _open(handle, path)
        info, header = reader.copc_info, reader.header
        if info.hierarchy_root_offset + info.hierarchy_root_size > size:
            raise InputError(f"{path}: truncated COPC file (its hierarchy ends at byte "
                             f"{info.hierarchy_root_offset + info.hierarchy_root_size}, the file at {size})")
        entries = dict(reader.root_page.entries)
        pages = [e for e in entries.values() if e.point_count == -1]
        while pages:  # pages of the hierarchy that the root page points to
            page = pages.pop()
            if page.offset + page.byte_size > size:
                raise InputError(f"{path}: truncated COPC file (a hierarchy page ends past the end of the file)")
            handle.seek(page.offset)
            more = HierarchyPage.from_bytes(handle.read(page.byte_size)).entries
            pages += [e for e in more.values() if e.point_count == -1]
            entries.update(more)
    root = Bounds(mins=info.center - info.halfsize, maxs=info.center + info.halfsize)
    data = sorted((e for e in entries.values() if e.point_count > 0), key=lambda e: e.offset)
    out, first = [], 0
    for entry in data:
        if entry.offset + entry.byte_size > size:
            raise InputError(f"{path}: truncated COPC file (node {entry.key} ends at byte "
                             f"{entry.offset + entry.byte_size}, the file at {size})")
        b = entry.key.bounds(root)
        out.append(Node(entry.offset, entry.byte_size, entry.point_count, first,
                        (float(b.mins[0]), float(b.mins[1]), float(b.maxs[0]), float(b.maxs[1]))))
        first += entry.point_count
    if first != header.point_count:
        raise InputError(f"{path}: damaged COPC file (its nodes hold {first} points, its header says "
                         f"{header.point_count})")
    return out


def read_region(path, region, fields=()):
    """The points of a COPC file inside ``region`` (xmin, ymin, xmax, ymax, inclusive): (xyz, attrs with
    the requested `fields` it has, point indices in the file, points decompressed)."""
    import lazrs
    from laspy.point.record import PackedPointRecord, ScaleAwarePointRecord

    path = Path(path)
    all_nodes = nodes(path)
    # a node's bounds, widened by a little more than a coordinate step: points on its faces belong to it
    with open(path, "rb") as handle:
        reader = _open(handle, path)
        header = reader.header
        pad = 2 * float(np.max(header.scales))
        wanted = [n for n in all_nodes if not (n.bounds[2] + pad < region[0] or n.bounds[0] - pad > region[2]
                                               or n.bounds[3] + pad < region[1] or n.bounds[1] - pad > region[3])]
        if not wanted:
            return np.zeros((0, 3)), {}, np.zeros(0, np.int64), 0
        compressed = bytearray()
        for node in wanted:
            handle.seek(node.offset)
            compressed += handle.read(node.byte_size)
        count = sum(n.point_count for n in wanted)
        raw = np.zeros(count * header.point_format.size, np.uint8)
        try:
            lazrs.decompress_points_with_chunk_table(bytes(compressed), reader.laszip_vlr.record_data, raw,
                                                     [(n.point_count, n.byte_size) for n in wanted],
                                                     reader.decompression_selection)
        except Exception as error:
            raise InputError(f"{path}: damaged COPC file ({str(error).splitlines()[0]})") from None
    record = PackedPointRecord.from_buffer(raw, header.point_format)
    cloud = io.las_to_cloud(ScaleAwarePointRecord(record.array, record.point_format, header.scales, header.offsets),
                            header, path)
    index = np.concatenate([np.arange(n.first, n.first + n.point_count) for n in wanted])  # nodes in file order
    x, y = cloud.xyz[:, 0], cloud.xyz[:, 1]
    inside = np.flatnonzero((x >= region[0]) & (x <= region[2]) & (y >= region[1]) & (y <= region[3]))
    attrs = {n: cloud.attrs[n][inside] for n in fields if n in cloud.attrs}
    return cloud.xyz[inside], attrs, index[inside], count
