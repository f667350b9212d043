"""Read and write volumes: Mitsuba .vol, NRRD (.nrrd / detached .nhdr), raw, numpy.

A `Volume` is a grid of voxels *as cells*: N voxels of spacing s span N*s, and
voxel (i, j, k) covers origin + [i, i+1] x [j, j+1] x [k, k+1] * spacing. That is
how Mitsuba's ``gridvolume`` samples its data once ``to_world`` maps the unit
cube onto the volume's bounding box (which `Volume.to_mitsuba` builds).

Conventions of every reader:
- ``data`` is float32 indexed [z, y, x] (one channel) or [z, y, x, C]; x varies
  fastest in every file format. ``dtype`` keeps the name of the stored type.
- ``spacing`` (sx, sy, sz) comes from the file (NRRD ``spacings``, else the
  lengths of the ``space directions``; the .vol bounding box), default 1, and the
  ``spacing=`` argument of `load_volume` overrides it.
- ``origin`` (x, y, z) is the world position of the bounding box's minimum
  corner: a .vol file's bbox minimum; for NRRD, ``space origin`` (the centre of
  the first sample) minus half a voxel; otherwise the volume is centred on the
  world origin. NRRD orientation (signs and rotations of ``space directions``)
  is not applied: file axes are world x, y, z.
- A ``.raw`` file has no header: pass ``sizes=(X, Y, Z)`` and ``dtype``, or name
  it like ``bucky_32x32x32_uint8.raw`` (``_XxYxZ_dtype`` before ``.raw``) and
  they are read from the name; ``.raw.gz`` is gzip-compressed raw.
- Mitsuba's gridvolume ignores the bbox stored in a .vol file; `to_mitsuba`
  passes the placement as ``to_world`` instead.

Bad input raises `optical_models.errors.InputError` naming file, field and value.
OpenVDB (.vdb) is not read: convert it to a dense .raw or .npy first.
"""
import bz2
import dataclasses
import gzip
import importlib.resources
import os
import re
import struct
import zlib

import numpy as np

from optical_models.errors import InputError
from optical_models.io.files import atomic_write

RAW_DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float16", "float32", "float64")
EXTENSIONS = (".vol", ".nrrd", ".nhdr", ".raw", ".raw.gz", ".npy")
_RAW_NAME = re.compile(r"_(\d+)x(\d+)x(\d+)_([A-Za-z0-9]+)\.raw(\.gz)?$")
_NRRD_TYPES = {
    "int8": ("signed char", "int8", "int8_t"),
    "uint8": ("uchar", "unsigned char", "uint8", "uint8_t"),
    "int16": ("short", "short int", "signed short", "signed short int", "int16", "int16_t"),
    "uint16": ("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"),
    "int32": ("int", "signed int", "int32", "int32_t"),
    "uint32": ("uint", "unsigned int", "uint32", "uint32_t"),
    "int64": ("longlong", "long long", "long long int", "signed long long",
              "signed long long int", "int64", "int64_t"),
    "uint64": ("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"),
    "float32": ("float",),
    "float64": ("double",),
}
_NRRD_DTYPE = {alias: name for name, aliases in _NRRD_TYPES.items() for alias in aliases}
_TEXT = ("ascii", "text", "txt")   # NRRD's names of the text encoding
_VOL_HEADER = struct.Struct("<3sB5i6f")   # 'VOL', version 3, encoding, X, Y, Z, C, bbox min, max


def _error(name, field, value, problem):
    return InputError("%s: field '%s': %s %s" % (name, field, value, problem))


def _spacing(name, spacing, field="spacing"):
    try:
        s = np.asarray(spacing, dtype=np.float64)
    except (TypeError, ValueError):
        s = np.zeros(0)
    s = np.full(3, s) if s.ndim == 0 else s.ravel()
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise _error(name, field, " ".join(map(str, np.ravel(spacing))),
                     "is not three positive finite numbers")
    return tuple(float(v) for v in s)


@dataclasses.dataclass
class Volume:
    """A voxel grid placed in the world (see the module docstring for conventions).

    ``data_range`` is None while ``data`` holds the file's units; `normalized`
    sets it to the original (lo, hi) that its [0, 1] data maps back to.
    """
    data: np.ndarray
    spacing: tuple = (1.0, 1.0, 1.0)
    origin: tuple = None
    path: str = None
    dtype: str = None
    data_range: tuple = None

    def __post_init__(self):
        name = os.path.basename(self.path) if self.path else "<array>"
        data = np.asarray(self.data)
        if data.ndim not in (3, 4) or 0 in data.shape:
            raise _error(name, "data", "shape %s" % (data.shape,), "is not [z, y, x] or [z, y, x, C]")
        if data.dtype.kind not in "biuf":
            raise _error(name, "dtype", data.dtype.name, "is not a numeric type")
        self.dtype = self.dtype or data.dtype.name
        self.data = np.ascontiguousarray(data, dtype=np.float32)
        if not self.data.flags.writeable:   # read straight from file bytes
            self.data = self.data.copy()
        bad = ~np.isfinite(self.data)
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise _error(name, "data", "%d non-finite values (NaN or Inf)" % bad.sum(),
                         "found, the first at [z, y, x%s] = %s"
                         % (", c" if data.ndim == 4 else "", first))
        self.spacing = _spacing(name, self.spacing)
        origin = -0.5 * self.extent if self.origin is None else np.asarray(self.origin, np.float64)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise _error(name, "origin", self.origin, "is not three finite numbers")
        self.origin = tuple(float(v) for v in origin)

    @property
    def sizes(self):
        """(X, Y, Z) voxel counts."""
        return tuple(int(n) for n in self.data.shape[2::-1])

    @property
    def channels(self):
        return 1 if self.data.ndim == 3 else int(self.data.shape[3])

    @property
    def extent(self):
        """Physical size sizes * spacing (voxels are cells)."""
        return np.asarray(self.sizes, np.float64) * np.asarray(self.spacing)

    @property
    def bbox(self):
        """(min xyz, max xyz) of the volume in world units."""
        lo = np.asarray(self.origin, np.float64)
        return lo, lo + self.extent

    @property
    def value_range(self):
        return float(self.data.min()), float(self.data.max())

    @property
    def voxel_size(self):
        return min(self.spacing)

    def normalized(self):
        """A copy with data mapped linearly onto [0, 1]; ``data_range`` holds the original range."""
        lo, hi = self.value_range
        data = (self.data - lo) / (hi - lo) if hi > lo else np.zeros_like(self.data)
        if self.data_range is not None:
            a, b = self.data_range
            lo, hi = a + lo * (b - a), a + hi * (b - a)
        return dataclasses.replace(self, data=data, data_range=(lo, hi))

    def to_mitsuba(self, **props):
        """Dict for a Mitsuba ``gridvolume`` over the bbox; ``props`` add or override entries."""
        import mitsuba as mi
        data = self.data if self.data.ndim == 4 else self.data[..., None]
        lo, _ = self.bbox
        to_world = mi.ScalarTransform4f().translate(lo.tolist()).scale(self.extent.tolist())
        return dict({"type": "gridvolume", "data": mi.TensorXf(data), "to_world": to_world}, **props)


def _extension(path):
    lower = path.lower()
    return ".raw.gz" if lower.endswith(".raw.gz") else os.path.splitext(lower)[1]


def _read_bytes(name, path, field="path"):
    try:
        with open(path, "rb") as f:
            return f.read()
    except FileNotFoundError:
        raise _error(name, field, path, "not found") from None
    except OSError as e:
        raise _error(name, field, path, "cannot be read (%s)" % e.strerror) from None


def _gunzip(name, field, blob):
    try:
        return gzip.decompress(blob)
    except (OSError, EOFError, zlib.error) as e:
        raise _error(name, field, "gzip", "data does not decompress (%s)" % e) from None


def _frombytes(name, blob, dtype, shape, what):
    need = int(np.prod(shape)) * dtype.itemsize
    if len(blob) != need:
        raise _error(name, "sizes", " ".join(map(str, what)),
                     "need %d bytes of %s but the data has %d bytes" % (need, dtype.name, len(blob)))
    return np.frombuffer(blob, dtype).reshape(shape)


def _load_vol(name, path):
    blob = _read_bytes(name, path)
    if blob[:3] != b"VOL":
        raise _error(name, "header", repr(blob[:3]), "is not 'VOL' (not a Mitsuba volume)")
    if len(blob) < _VOL_HEADER.size:
        raise _error(name, "header", "%d bytes" % len(blob), "is shorter than the %d-byte .vol header"
                     % _VOL_HEADER.size)
    _, version, encoding, nx, ny, nz, nc, *box = _VOL_HEADER.unpack_from(blob)
    if version != 3:
        raise _error(name, "version", version, "is not 3")
    if encoding != 1:
        raise _error(name, "encoding", encoding, "is not 1 (float32), the only one Mitsuba 3 reads")
    if min(nx, ny, nz, nc) <= 0:
        raise _error(name, "sizes", "%d %d %d %d" % (nx, ny, nz, nc), "are not positive")
    data = _frombytes(name, blob[_VOL_HEADER.size:], np.dtype("<f4"), (nz, ny, nx, nc),
                      (nx, ny, nz, nc))
    lo, hi = np.asarray(box[:3], np.float64), np.asarray(box[3:], np.float64)
    if not np.all(hi > lo):
        raise _error(name, "bbox", " ".join(map(str, box)), "is empty")
    spacing = tuple((hi - lo) / (nx, ny, nz))
    return Volume(data[..., 0] if nc == 1 else data, spacing, tuple(lo), path, "float32")


def _bad_nrrd_line(path):
    """The first header line that is not 'field: value' (for error messages), or None."""
    with open(path, "rb") as f:
        lines = f.read(65536).split(b"\n")
    for number, line in enumerate(lines[1:], 2):
        text = line.decode("ascii", "replace").rstrip()
        if not text:
            return None
        if not text.startswith("#") and ":" not in text:
            return "line %d %r" % (number, text)
    return None


def _nrrd_header(name, path):
    import nrrd
    try:
        with open(path, "rb") as f:
            header = nrrd.read_header(f)
            offset = f.tell()
    except FileNotFoundError:
        raise _error(name, "path", path, "not found") from None
    except StopIteration:
        raise _error(name, "header", "(empty file)", "is not an NRRD header") from None
    except (nrrd.NRRDError, ValueError, TypeError) as e:
        line = _bad_nrrd_line(path)
        raise (_error(name, "header", line, "is not 'field: value'") if line else
               _error(name, "header", "NRRD", "cannot be parsed (%s)" % e)) from None
    for field in ("type", "dimension", "sizes", "encoding"):
        if field not in header:
            raise _error(name, field, "(missing)", "is required")
    return header, offset


def _nrrd_data(name, path, header, offset, dtype, shape):
    """The data bytes of an NRRD file (attached or detached), decoded to ``dtype``."""
    datafile = header.get("data file", header.get("datafile"))
    if datafile is None:
        blob = _read_bytes(name, path)[offset:]
    elif datafile.startswith("LIST") or "%" in datafile:
        raise _error(name, "data file", datafile, "lists several files, which is not supported")
    else:
        blob = _read_bytes(name, os.path.join(os.path.dirname(path), datafile), "data file")
    for _ in range(int(header.get("line skip", header.get("lineskip", 0)))):
        blob = blob[blob.find(b"\n") + 1:]
    encoding = header["encoding"].lower()
    if encoding in _TEXT:
        try:
            return np.array(blob.split(), dtype=dtype).tobytes()
        except ValueError as e:
            raise _error(name, "encoding", "ascii", "data is not numbers (%s)" % e) from None
    if encoding in ("gzip", "gz"):
        blob = _gunzip(name, "encoding", blob)
    elif encoding in ("bzip2", "bz2"):
        try:
            blob = bz2.decompress(blob)
        except (OSError, ValueError, EOFError) as e:
            raise _error(name, "encoding", "bzip2", "data does not decompress (%s)" % e) from None
    elif encoding != "raw":
        raise _error(name, "encoding", header["encoding"], "is not raw, gzip, bzip2 or ascii")
    skip = int(header.get("byte skip", header.get("byteskip", 0)))
    nbytes = int(np.prod(shape)) * dtype.itemsize
    return blob[-nbytes:] if skip == -1 and len(blob) >= nbytes else blob[max(skip, 0):]


def _load_nrrd(name, path, spacing):
    header, offset = _nrrd_header(name, path)
    dim, sizes = int(header["dimension"]), [int(n) for n in header["sizes"]]
    if dim not in (3, 4) or len(sizes) != dim:
        raise _error(name, "sizes", " ".join(map(str, sizes)),
                     "are not 3 spatial axes (plus a first channel axis) for dimension %d" % dim)
    type_name = _NRRD_DTYPE.get(str(header["type"]).strip().lower())
    if type_name is None:
        raise _error(name, "type", header["type"], "is not a supported NRRD scalar type")
    dtype = np.dtype(type_name)
    if dtype.itemsize > 1 and str(header["encoding"]).lower() not in _TEXT:
        endian = header.get("endian")
        if endian not in ("little", "big"):
            raise _error(name, "endian", endian, "is not little or big")
        dtype = dtype.newbyteorder("<" if endian == "little" else ">")
    shape = tuple(sizes[::-1])
    # sizes (C,) X Y Z with x fastest: C order of the reversed sizes is [z, y, x(, C)]
    data = _frombytes(name, _nrrd_data(name, path, header, offset, dtype, shape), dtype, shape, sizes)
    field = "spacing"
    if spacing is None and "spacings" in header:
        field, spacing = "spacings", np.asarray(header["spacings"], np.float64)[-3:]
    elif spacing is None and "space directions" in header:
        directions = np.asarray(header["space directions"], np.float64)[-3:]
        field, spacing = "space directions", np.linalg.norm(directions, axis=1)
    spacing = _spacing(name, (1.0, 1.0, 1.0) if spacing is None else spacing, field)
    origin = None
    if "space origin" in header:
        centre = np.asarray(header["space origin"], np.float64).ravel()
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise _error(name, "space origin", header["space origin"], "is not three finite numbers")
        origin = tuple(centre - 0.5 * np.asarray(spacing))
    return Volume(data, spacing, origin, path, type_name)


def _load_raw(name, path, sizes, dtype, endian, compressed):
    match = _RAW_NAME.search(os.path.basename(path))
    if sizes is None:
        if match is None:
            raise _error(name, "sizes", "(not given)", "is required for .raw files: pass sizes=(X, Y, Z) "
                         "or name the file like name_XxYxZ_dtype.raw")
        sizes = tuple(int(n) for n in match.groups()[:3])
    if dtype is None:
        if match is None:
            raise _error(name, "dtype", "(not given)", "is required for .raw files: pass dtype= "
                         "or name the file like name_XxYxZ_dtype.raw")
        dtype = match.group(4)
    try:
        sizes = tuple(int(n) for n in sizes)
    except (TypeError, ValueError):
        raise _error(name, "sizes", sizes, "are not three integers") from None
    if len(sizes) != 3 or min(sizes) <= 0:
        raise _error(name, "sizes", " ".join(map(str, sizes)), "are not three positive integers")
    try:
        dtype_name = np.dtype(dtype).name
    except TypeError:
        dtype_name = str(dtype)
    if dtype_name not in RAW_DTYPES:
        raise _error(name, "dtype", dtype, "is not one of " + ", ".join(RAW_DTYPES))
    if endian not in ("little", "big"):
        raise _error(name, "endian", endian, "is not little or big")
    blob = _read_bytes(name, path)
    if compressed:
        blob = _gunzip(name, "data", blob)
    order = "<" if endian == "little" else ">"
    data = _frombytes(name, blob, np.dtype(dtype_name).newbyteorder(order), sizes[::-1], sizes)
    return Volume(data, (1.0, 1.0, 1.0), None, path, dtype_name)


def _load_npy(name, path):
    if not os.path.isfile(path):
        raise _error(name, "path", path, "not found")
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise _error(name, "header", "npy", "cannot be read (%s)" % e) from None
    if not isinstance(data, np.ndarray):
        raise _error(name, "header", "npz", "is an archive, not a single array")
    return Volume(data, (1.0, 1.0, 1.0), None, path, data.dtype.name)


def load_volume(path, *, sizes=None, dtype=None, spacing=None, endian="little"):
    """Read a volume from .vol, .nrrd, .nhdr, .raw, .raw.gz or .npy (by extension).

    ``sizes`` (X, Y, Z), ``dtype`` and ``endian`` describe headerless .raw data
    only; ``spacing`` (a number or (sx, sy, sz)) overrides the file's spacing.
    """
    path = os.fspath(path)
    name, ext = os.path.basename(path), _extension(path)
    if ext not in EXTENSIONS:
        hint = "; convert OpenVDB to a dense .raw or .npy first" if ext == ".vdb" else ""
        raise _error(name, "extension", repr(ext), "is not one of " + " ".join(EXTENSIONS) + hint)
    if ext not in (".raw", ".raw.gz"):
        for field, value in (("sizes", sizes), ("dtype", dtype)):
            if value is not None:
                raise _error(name, field, value, "is only used for headerless .raw files")
    if ext in (".nrrd", ".nhdr"):
        return _load_nrrd(name, path, spacing)
    if ext == ".vol":
        vol = _load_vol(name, path)
    elif ext == ".npy":
        vol = _load_npy(name, path)
    else:
        vol = _load_raw(name, path, sizes, dtype, endian, ext == ".raw.gz")
    if spacing is None:
        return vol
    origin = vol.origin if ext == ".vol" else None
    return dataclasses.replace(vol, spacing=_spacing(name, spacing), origin=origin)


def _write_vol(f, vol):
    lo, hi = vol.bbox
    f.write(_VOL_HEADER.pack(b"VOL", 3, 1, *vol.sizes, vol.channels, *lo, *hi))
    f.write(vol.data.astype("<f4", copy=False).tobytes())


def save_volume(path, vol):
    """Write ``vol`` as Mitsuba .vol (data, channels, bbox) or .npy (data only), atomically."""
    path = os.fspath(path)
    name, ext = os.path.basename(path), _extension(path)
    if ext not in (".vol", ".npy"):
        raise _error(name, "extension", repr(ext), "is not .vol or .npy")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise _error(name, "path", path, "is in a folder that does not exist")
    def write(tmp):
        with open(tmp, "wb") as f:
            if ext == ".vol":
                _write_vol(f, vol)
            else:
                np.save(f, vol.data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
    atomic_write(path, write)


def default_volume():
    """The embedded default: NVIDIA's 32^3 uint8 buckyball (see optical_models/data/README.md)."""
    raw = importlib.resources.files("optical_models.data") / "bucky_32x32x32_uint8.raw"
    with importlib.resources.as_file(raw) as path:   # sizes and dtype from the name, spacing 1
        return load_volume(path)
