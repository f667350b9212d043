"""NanoVDB (.nvdb) volumes: one Float grid's active bounding box as a dense volume.

Same result as `vdb.read_vdb` (grid choice, active box, background, placement by the grid's map; see
there). A NanoVDB grid is one flat buffer (GridData, TreeData, then root, upper, lower and leaf nodes,
each kind an array of fixed-size nodes); the buffers follow file segments of a header and per-grid
metadata, raw, zip- or blosc-compressed. The node arrays are read directly: each leaf holds its origin and
512 values, each internal node its tiles. Read: format 32.x (tested on nanovdb_convert 32.4.2, OpenVDB 10),
Float grids, axis-aligned maps; active root tiles (4096^3 blocks) are refused, inactive root tiles taken
as the background.

Why not tinyvdb's NanoVDB reader: it sees only the first grid of a multi-grid file and crashed (SIGSEGV)
on 11 of 12 truncated files.
"""
import struct

import numpy as np

from optical_models.io.vdb import Cursor, box, choose_grid, fill, inflate
from optical_models.io.volume_formats import BYTES_PER_VOXEL, check_count, error, read_bytes

MAGIC = b"NanoVDB0"
_META = struct.Struct("<QQQQII6d6i3dI4I3IHHI")   # FileMetaData, 176 bytes: sizes, type, boxes, name size ...
_NODES = ((2144, 3, 8, 0), (33856, 7, 16, 3), (270400, 12, 32, 7))   # leaf, lower, upper: bytes, log2 size,
                                                                    # children per axis, log2 child size


def _grids(c, max_voxels):
    """[(name, grid type, buffer bytes)] of every segment of the file (header, metadata, buffers)."""
    grids = []
    while c.pos < len(c.blob):
        magic, version, count, codec = c.unpack("8sIHH")
        if magic != MAGIC:
            raise error(c.name, "magic", repr(magic), "is not NanoVDB's %r" % MAGIC)
        if version >> 21 != 32 or codec > 2:
            raise error(c.name, "version", "%d.%d codec %d" % (version >> 21, version >> 10 & 2047, codec),
                        "is not 32.x with no, zip or blosc compression")
        metas = [_META.unpack(c.take(_META.size)) for _ in range(count)]
        names = [c.take(m[21]).split(b"\0")[0].decode("utf-8", "replace") for m in metas]
        for m, name in zip(metas, names):
            size, stored, kind, start = m[0], m[1], m[4], c.pos
            check_count(name, "grid %s bytes" % name, (size,), BYTES_PER_VOXEL * max_voxels + (1 << 24))
            chunks = [c.take(size)] if codec == 0 else []
            while codec and sum(map(len, chunks)) < size and c.pos - start < stored:
                chunks.append(inflate(c, c.take(c.unpack("q")[0]), size - sum(map(len, chunks)), codec == 2))
            buffer = b"".join(chunks)
            if len(buffer) != size or c.pos - start != stored:
                raise error(c.name, "grid %s" % name, "%d bytes" % len(buffer), "are not its %d" % size)
            grids.append((name, "Float" if kind == 1 else "type %d" % kind, buffer))
    return grids


def _tiles(node, log2, dim, below, background):
    """(origin, size, value, active) of one internal node's tiles that are active or not the background."""
    bits = dim ** 3
    origin = node[:12].copy().view("<i4") >> log2 << log2
    value_mask, child_mask = (np.unpackbits(node[32 + i * bits // 8:32 + (i + 1) * bits // 8], bitorder="little")
                              .astype(bool) for i in (0, 1))
    table = node[-8 * bits:].copy().view("<f4")[::2]   # union {float value; int64 child offset}
    for i in np.flatnonzero(~child_mask & (value_mask | (table != background))):
        yield origin + (np.array(np.unravel_index(i, (dim,) * 3)) << below), 1 << below, table[i], value_mask[i]


def read_nvdb(name, path, grid, max_voxels):
    """(data [z, y, x], spacing, origin, stored dtype) of one Float grid's active box."""
    c = Cursor(name, read_bytes(name, path, max_voxels))
    grid, _, buffer = choose_grid(name, _grids(c, max_voxels), grid, ("Float",))
    g = Cursor(name, buffer)
    if g.take(672)[:8] != MAGIC:
        raise error(name, "grid %s" % grid, repr(buffer[:8]), "does not start with %r" % MAGIC)
    matrix = np.array(struct.unpack_from("<9d", buffer, 384)).reshape(3, 3)
    translation, scale = np.array(struct.unpack_from("<3d", buffer, 528)), np.diag(matrix)
    if np.any(matrix != np.diag(scale)) or not np.all(scale > 0) or not np.all(np.isfinite(translation)):
        raise error(name, "grid %s map" % grid, " ".join(map(str, matrix.ravel())), "is not an axis-aligned scale")
    offsets, counts, tile_counts = g.unpack("4Q"), g.unpack("3I"), g.unpack("3I")
    if tile_counts[2]:
        raise error(name, "grid %s" % grid, "%d active root tiles" % tile_counts[2], "(4096^3 blocks) are not read")
    check_count(name, "grid %s leaves x 512 values" % grid, (counts[0], 512), max_voxels)
    g.pos = 672 + offsets[3] + 28
    background = g.unpack("f")[0]
    arrays = []
    for offset, count, (size, *_) in zip(offsets, counts, _NODES):
        g.pos = 672 + offset
        arrays.append(np.frombuffer(g.take(count * size), np.uint8).reshape(count, size))
    leaves = arrays[0][:, :12].copy().view("<i4") >> 3 << 3
    masks = np.unpackbits(arrays[0][:, 16:80], axis=1, bitorder="little").astype(bool)
    tiles = [t for nodes, (_, *layout) in zip(arrays[1:], _NODES[1:]) for n in nodes
             for t in _tiles(n, *layout, background)]
    lo, hi = box(name, grid, leaves, masks, tiles, max_voxels)
    data = fill(lo, hi, background, tiles, zip(leaves - lo, arrays[0][:, 96:].copy().view("<f4")))
    return data, tuple(scale), tuple(translation + scale * (lo - 0.5)), "float32"
