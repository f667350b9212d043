"""OpenVDB (.vdb) volumes: one float grid's active bounding box as a dense volume, and the writer.

Reading (`read_vdb`). The grid is ``grid=NAME``, else "density", else the file's only float grid. Its
active bounding box (around every active voxel and active tile) becomes the dense grid: leaves and tiles
keep their stored values, the space no node covers holds the background. OpenVDB's index-space voxel
(i, j, k) is centred at world ``scale * (i, j, k) + translation``, so the `Volume` (voxels as cells) gets
``spacing = scale`` and ``origin = world(box min) - scale / 2``. Read: axis-aligned maps (translation,
scale, scale-translate, an affine map without rotation or shear), OpenVDB's standard 5-4-3 float tree
(half floats included), files of format 222-224 (OpenVDB 3 to 12), zip (zlib) or blosc compression
(the ``blosc`` package, PyPI).

Why not tinyvdb, the registry's VDB reader (tinyvdb 0.9, the only one on PyPI that needs no OpenVDB C++
library; Debian's python3-openvdb serves the system Python only): on the Houdini smoke (``tests/data/openvdb/smoke.vdb``) its
``to_sparse`` and ``materialize_dense`` keep 21005 of the 1049275 active voxels (at most 64 leaves per
internal node), and its half-float decoding halves 52998 subnormal values; it also cannot write a grid
from scratch. The format is parsed here instead (OpenVDB's io/Compression.h layout); tinyvdb remains an
independent reader of the files `write_vdb` makes, in the tests. NanoVDB files: `nvdb`.

Refused in one line (`InputError`, file, field, value): a wrong magic number, a truncated file, other
versions, trees or grid types, rotated maps, instanced grids, and a box or leaf count over the
``max_voxels`` budget, checked before any leaf is decompressed or the dense grid allocated.

Writing (`write_vdb`): one float grid (``half=True``: stored as half floats), every voxel of the box
active, zip-compressed, background 0, the grid's name in its metadata (where OpenVDB looks for it).
OpenVDB 10.0.1 (Debian's python3-openvdb, checked by hand) reads such files back exactly, and reads the
files in tests/data/openvdb, which it wrote, exactly as this reader does.
"""
import struct
import uuid
import zlib

import numpy as np

from optical_models.io.volume_formats import check_count, error, read_bytes

MAGIC = 0x56444220                       # " BDV" as a little-endian int64
VERSIONS = range(222, 225)               # node-mask compression (222) to multi-pass I/O (224)
TREE = "Tree_float_5_4_3"
ZIP, ACTIVE_MASK, BLOSC = 1, 2, 4        # OpenVDB's compression flags
_ALL_VALUES = 6                          # per-node metadata: every value stored, no mask
_MAPS = {"TranslationMap": 3, "ScaleMap": 15, "UniformScaleMap": 15, "ScaleTranslateMap": 18,
         "UniformScaleTranslateMap": 18, "AffineMap": 16}   # doubles after the map's name


class Cursor:
    """Little-endian reads from the file's bytes; reading past the end names the truncation."""

    def __init__(self, name, blob):
        self.name, self.blob, self.pos = name, blob, 0

    def take(self, n):
        if n < 0 or self.pos + n > len(self.blob):
            raise error(self.name, "data", "%d bytes" % len(self.blob),
                        "end early: the file is truncated (%d bytes wanted at byte %d)" % (n, self.pos))
        self.pos += n
        return self.blob[self.pos - n:self.pos]

    def unpack(self, fmt):
        s = struct.Struct("<" + fmt)
        return s.unpack(self.take(s.size))

    def string(self):
        return self.take(self.unpack("I")[0]).decode("utf-8", "replace")

    def metadata(self):
        out = {}
        for _ in range(self.unpack("i")[0]):
            key, kind = self.string(), self.string()
            out[key] = (kind, self.take(self.unpack("I")[0]))
        return out


def _descriptors(c):
    """[(grid name, type name, instance parent, grid position)] from the file header."""
    magic, version = c.unpack("qI")
    if magic != MAGIC:
        raise error(c.name, "magic", "0x%x" % (magic & 0xFFFFFFFFFFFFFFFF), "is not OpenVDB's 0x%x" % MAGIC)
    if version not in VERSIONS:
        raise error(c.name, "file version", version, "is not one of 222-224 (OpenVDB 3 to 12)")
    c.unpack("II")                           # library version
    if not c.unpack("B")[0]:
        raise error(c.name, "grid offsets", 0, "are missing (a stream, not a file)")
    c.take(36)                               # uuid
    c.metadata()
    grids = []
    for _ in range(c.unpack("I")[0]):
        name, kind, parent = c.string().split("\x1e")[0], c.string(), c.string()
        grid_pos, _, end_pos = c.unpack("qqq")
        grids.append((name, kind, parent, grid_pos))
        if not c.pos <= grid_pos <= end_pos:
            raise error(c.name, "grid %s" % name, "offsets %d-%d" % (grid_pos, end_pos), "are not after its descriptor")
        c.pos = end_pos
    return grids


def choose_grid(name, grids, grid, floats):
    """The entry of ``grids`` [(name, type, ...)] named ``grid``, else "density", else the only float one."""
    listed = " ".join("%s (%s)" % (g[0], g[1]) for g in grids) or "none"
    named = [g for g in grids if g[0] == (grid or "density")]
    if grid is None and not named:
        named = [g for g in grids if g[1] in floats]
        named = named if len(named) == 1 else []
    if len(named) != 1:
        raise error(name, "grid", grid or "density", "%s; the grids are: %s" % (
            "names %d grids" % len(named) if named else "is not found (pick one with --grid)", listed))
    if named[0][1] not in floats:
        raise error(name, "grid %s" % named[0][0], named[0][1], "is not a float grid (%s)" % floats[0])
    return named[0]


def _transform(c, grid):
    kind = c.string()
    if kind not in _MAPS:
        raise error(c.name, "grid %s transform" % grid, kind, "is not an axis-aligned map (%s)" % " ".join(_MAPS))
    v = np.asarray(c.unpack("%dd" % _MAPS[kind]))
    if kind == "AffineMap":                  # row vectors: translation in the last row
        m = v.reshape(4, 4)
        if np.any(m[:3, :3] != np.diag(np.diag(m[:3, :3]))):
            raise error(c.name, "grid %s transform" % grid, kind, "rotates or shears (not read)")
        scale, translation = np.diag(m[:3, :3]), m[3, :3]
    else:
        translation = v[:3] if kind.endswith("TranslateMap") or kind == "TranslationMap" else np.zeros(3)
        scale = np.ones(3) if kind == "TranslationMap" else v[3:6] if kind.endswith("TranslateMap") else v[:3]
    if not (np.all(scale > 0) and np.all(np.isfinite(translation)) and np.all(np.isfinite(scale))):
        raise error(c.name, "grid %s scale" % grid, " ".join(map(str, scale)), "is not three positive numbers")
    return scale, translation


def inflate(c, packed, size, blosc_packed):
    """Decompress one zip or blosc block of at most ``size`` bytes (no more is ever inflated)."""
    if blosc_packed:
        try:
            import blosc
        except ImportError:
            raise error(c.name, "compression", "blosc", "needs the blosc package (pip install blosc)") from None
        if len(packed) < 16 or struct.unpack_from("<I", packed, 4)[0] > size:
            raise error(c.name, "data", "a blosc block", "at byte %d holds more than %d bytes" % (c.pos, size))
        try:
            return blosc.decompress(packed)
        except Exception as e:           # blosc raises bare errors for corrupt data
            raise error(c.name, "data", "a blosc block", "at byte %d does not decompress (%s)" % (c.pos, e)) from None
    try:
        return zlib.decompressobj().decompress(packed, size + 1)
    except zlib.error as e:
        raise error(c.name, "data", "a zip block", "at byte %d does not decompress (%s)" % (c.pos, e)) from None


def _stored(c, n, compression, half):
    """``n`` stored values (half or float, raw or compressed) as float32."""
    dtype = np.dtype("<f2" if half else "<f4")
    size = n * dtype.itemsize
    if half and n == 0:                      # OpenVDB's HalfReader stores nothing for no values
        return np.zeros(0, np.float32)
    if compression & (ZIP | BLOSC):
        packed = c.unpack("q")[0]
        blob = c.take(-packed) if packed <= 0 else inflate(c, c.take(packed), size, compression & BLOSC)
    else:
        blob = c.take(size)
    if len(blob) != size:
        raise error(c.name, "data", "%d bytes" % len(blob), "before byte %d are not %d values" % (c.pos, n))
    return np.frombuffer(blob, dtype).astype(np.float32)


def _values(c, mask, compression, half, background):
    """One node's values (OpenVDB's readCompressedValues), the unsaved inactive ones restored."""
    meta = c.unpack("b")[0]
    if not 0 <= meta <= _ALL_VALUES:
        raise error(c.name, "data", "node metadata %d" % meta, "at byte %d is not 0-6" % (c.pos - 1))
    inactive = [background if meta == 0 else -background, background]
    if meta in (2, 4, 5):
        inactive[0] = c.unpack("f")[0]
    if meta == 5:
        inactive[1] = c.unpack("f")[0]
    select = _bits(c, mask.size) if meta in (3, 4, 5) else np.zeros(mask.size, bool)
    stored = int(mask.sum()) if compression & ACTIVE_MASK and meta != _ALL_VALUES else mask.size
    data = _stored(c, stored, compression, half)
    if stored == mask.size:
        return data
    out = np.where(select, np.float32(inactive[1]), np.float32(inactive[0]))
    out[mask] = data
    return out


def _bits(c, n):
    return np.unpackbits(np.frombuffer(c.take(n // 8), np.uint8), bitorder="little").astype(bool)


def _internal(c, origin, log2, tree):
    """Walk one internal node's topology: its leaves (origin, mask) in file order and its tiles."""
    compression, half, background, leaves, tiles = tree
    child, active = _bits(c, 8 << 3 * log2 - 3), _bits(c, 8 << 3 * log2 - 3)
    values = _values(c, active, compression, half, background)
    below = 3 if log2 == 4 else 7            # log2 of a child's size in voxels
    corner = lambda offset: origin + (np.array(np.unravel_index(offset, (1 << log2,) * 3)) << below)
    for offset in np.flatnonzero(~child & (active | (values != background))):
        tiles.append((corner(offset), 1 << below, values[offset], active[offset]))
    for offset in np.flatnonzero(child):
        if log2 == 4:
            leaves.append((corner(offset), c.take(64)))
        else:
            _internal(c, corner(offset), 4, tree)


def _topology(c, compression, half):
    """(background, leaf origins [n, 3], leaf masks (bytes), tiles) with the leaves in buffer order."""
    c.unpack("i")                            # buffer count
    background, n_tiles, n_children = c.unpack("fII")
    tiles, nodes = [], []
    for _ in range(n_tiles):
        x, y, z, value, on = c.unpack("3ifB")
        if on or value != background:
            tiles.append((np.array((x, y, z)), 4096, value, bool(on)))
    for _ in range(n_children):
        origin, leaves = np.array(c.unpack("3i"), np.int64), []
        _internal(c, origin, 5, (compression, half, background, leaves, tiles))
        nodes.append((tuple(origin), leaves))
    leaves = [leaf for _, node in sorted(nodes, key=lambda n: n[0]) for leaf in node]   # OpenVDB's root order
    return background, np.array([o for o, _ in leaves], np.int64).reshape(-1, 3), [m for _, m in leaves], tiles


def box(name, grid, origins, masks, tiles, max_voxels):
    """(lo, hi) index bounds of the active voxels and active tiles, within the voxel budget."""
    cube = masks.reshape(-1, 8, 8, 8)
    rows = np.stack([cube.any(axis=(2, 3)), cube.any(axis=(1, 3)), cube.any(axis=(1, 2))], axis=1)   # [n, xyz, 8]
    used = masks.any(axis=1)
    lows = [(origins + rows.argmax(axis=2))[used]] + [[o] for o, _, _, on in tiles if on]
    highs = [(origins + 8 - rows[:, :, ::-1].argmax(axis=2))[used]] + [[o + n] for o, n, _, on in tiles if on]
    if not used.any() and not any(t[3] for t in tiles):
        raise error(name, "grid %s" % grid, "0 active voxels", "make no volume")
    lo, hi = np.concatenate(lows).min(axis=0), np.concatenate(highs).max(axis=0)
    check_count(name, "grid %s active box" % grid, tuple(hi - lo), max_voxels)
    return lo, hi


def fill(lo, hi, background, tiles, leaves):
    """The dense [z, y, x] box lo..hi: the background, then tiles (origin, size, value, active), then
    leaves (origin - lo, 512 values with x slowest)."""
    data = np.full(tuple((hi - lo)[::-1]), background, np.float32)
    for origin, n, value, _ in tiles:
        a, b = np.maximum(origin - lo, 0), np.minimum(origin + n - lo, hi - lo)
        if np.all(b > a):
            data[a[2]:b[2], a[1]:b[1], a[0]:b[0]] = value
    for origin, values in leaves:
        block = values.reshape(8, 8, 8).transpose(2, 1, 0)
        a, b = np.maximum(origin, 0), np.minimum(origin + 8, hi - lo)
        if np.all(b > a):
            data[a[2]:b[2], a[1]:b[1], a[0]:b[0]] = block[a[2] - origin[2]:b[2] - origin[2],
                                                          a[1] - origin[1]:b[1] - origin[1],
                                                          a[0] - origin[0]:b[0] - origin[0]]
    return data


def read_vdb(name, path, grid, max_voxels):
    """(data [z, y, x], spacing, origin, stored dtype) of one float grid's active box."""
    c = Cursor(name, read_bytes(name, path, max_voxels))
    grid, kind, parent, c.pos = choose_grid(name, _descriptors(c), grid, (TREE, TREE + "_HalfFloat"))
    if parent:
        raise error(name, "grid %s" % grid, parent, "is an instance of another grid (not read)")
    half = kind.endswith("_HalfFloat")
    compression = c.unpack("I")[0]
    c.metadata()
    scale, translation = _transform(c, grid)
    background, origins, topology_masks, tiles = _topology(c, compression, half)
    check_count(name, "grid %s leaves x 512 values" % grid, (len(origins), 512), max_voxels)
    masks = np.unpackbits(np.frombuffer(b"".join(topology_masks), np.uint8), bitorder="little")
    masks = masks.reshape(-1, 512).astype(bool)
    lo, hi = box(name, grid, origins, masks, tiles, max_voxels)

    def leaves():
        for origin, mask, bits in zip(origins - lo, topology_masks, masks):
            if c.take(64) != mask:
                raise error(name, "grid %s" % grid, "a leaf mask", "at byte %d differs from the topology's" % c.pos)
            yield origin, _values(c, bits, compression, half, background)
    data = fill(lo, hi, background, tiles, leaves())
    origin = translation + scale * (lo - 0.5)
    return data, tuple(scale), tuple(origin), "float16" if half else "float32"


def _zip(values, half):
    """Values as OpenVDB's zipToStream writes them (and nothing at all for no half floats)."""
    if half and not values.size:
        return b""
    raw = values.astype("<f2" if half else "<f4").tobytes()
    packed = zlib.compress(raw)
    return struct.pack("<q", len(packed)) + packed if len(packed) < len(raw) else struct.pack("<q", -len(raw)) + raw


def _string(text):
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def _meta(items):
    out = [struct.pack("<i", len(items))]
    for key, kind, value in items:
        out += [_string(key), _string(kind), struct.pack("<I", len(value)), value]
    return b"".join(out)


def _mask(bits):
    return np.packbits(np.asarray(bits, np.uint8).ravel(), bitorder="little").tobytes()


def _node(origin, log2, leaves, masks, half):
    """Topology of the internal node at ``origin`` over its leaves (origins [n, 3], in buffer order)."""
    below = 3 if log2 == 4 else 7
    offsets = np.ravel_multi_index(tuple(((leaves - origin) >> below).T), (1 << log2,) * 3)
    child = np.zeros(1 << 3 * log2, bool)
    child[offsets] = True
    out = [_mask(child), _mask(np.zeros_like(child)), bytes([0]), _zip(np.zeros(0), half)]
    if log2 == 4:
        return b"".join(out + masks)
    for offset in np.unique(offsets):
        inside = offsets == offset
        corner = origin + (np.array(np.unravel_index(offset, (32,) * 3)) << 7)
        out.append(_node(corner, 4, leaves[inside], [m for m, i in zip(masks, inside) if i], half))
    return b"".join(out)


def write_vdb(f, vol, grid="density", half=False):
    """Write a one-channel `Volume` as an OpenVDB float grid named ``grid``, its box at index 0."""
    if vol.channels != 1:
        raise error(grid, "channels", vol.channels, "are not 1 (a .vdb here holds one float grid)")
    if half and not np.all(np.isfinite(vol.data.astype(np.float16))):
        raise error(grid, "data", "max %g" % np.abs(vol.data).max(), "overflows half floats (65504)")
    sizes = np.array(vol.sizes)
    leaves = np.stack(np.indices(tuple((sizes + 7) // 8)), axis=-1).reshape(-1, 3) * 8
    upper, lower = leaves >> 12 << 12, leaves >> 7 & 31
    order = np.lexsort((np.ravel_multi_index(tuple((leaves >> 3 & 15).T), (16,) * 3),
                        np.ravel_multi_index(tuple(lower.T), (32,) * 3), upper[:, 2], upper[:, 1], upper[:, 0]))
    leaves, upper = leaves[order], upper[order]
    data = np.pad(vol.data.reshape(vol.data.shape[:3]).transpose(2, 1, 0), [(0, -n % 8) for n in sizes])   # [x, y, z]
    active = np.pad(np.ones(tuple(sizes), bool), [(0, -n % 8) for n in sizes])
    masks, buffers = [], []
    for x, y, z in leaves:
        mask = _mask(active[x:x + 8, y:y + 8, z:z + 8])
        masks.append(mask)
        buffers += [mask, bytes([_ALL_VALUES]), _zip(data[x:x + 8, y:y + 8, z:z + 8].ravel(), half)]
    roots = np.unique(upper, axis=0)              # sorted as OpenVDB's root table
    topology = [struct.pack("<ifII", 1, 0.0, 0, len(roots))]
    for root in roots:
        inside = np.all(upper == root, axis=1)
        topology += [struct.pack("<3i", *root),
                     _node(root, 5, leaves[inside], [m for m, i in zip(masks, inside) if i], half)]
    s = np.asarray(vol.spacing, np.float64)
    translation = np.asarray(vol.origin) + 0.5 * s   # the centre of voxel (0, 0, 0)
    transform = (_string("UniformScaleTranslateMap" if np.all(s == s[0]) else "ScaleTranslateMap")
                 + struct.pack("<18d", *translation, *s, *s, *1 / s, *1 / s ** 2, *0.5 / s))
    meta = _meta([("class", "string", b"fog volume"), ("name", "string", grid.encode()),
                  ("file_bbox_min", "vec3i", struct.pack("<3i", 0, 0, 0)),
                  ("file_bbox_max", "vec3i", struct.pack("<3i", *(sizes - 1))),
                  ("file_voxel_count", "int64", struct.pack("<q", int(sizes.prod()))),
                  ("is_saved_as_half_float", "bool", bytes([half]))])
    grid_part = b"".join([struct.pack("<I", ZIP | ACTIVE_MASK), meta, transform] + topology)
    blocks = b"".join(buffers)
    head = (struct.pack("<qIIIB", MAGIC, 224, 10, 0, 1) + str(uuid.uuid4()).upper().encode() + _meta([])
            + struct.pack("<I", 1) + _string(grid) + _string(TREE + "_HalfFloat" * half) + _string(""))
    start = len(head) + 24                        # grid, blocks and end positions follow the descriptor
    f.write(head + struct.pack("<3q", start, start + len(grid_part), start + len(grid_part) + len(blocks))
            + grid_part + blocks)
