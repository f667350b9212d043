"""Read and write volumes: Mitsuba .vol, NRRD (.nrrd / detached .nhdr), raw, numpy, OpenVDB, NanoVDB.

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
  the first sample) minus half a voxel; for OpenVDB, the grid's transform (`vdb`);
  otherwise the volume is centred on the world origin. NRRD orientation (signs and rotations of ``space directions``)
  is not applied: file axes are world x, y, z.
- A ``.raw`` file has no header: pass ``sizes=(X, Y, Z)`` and ``dtype``, or name
  it like ``bucky_32x32x32_uint8.raw`` (``_XxYxZ_dtype`` before ``.raw``) and
  they are read from the name; ``.raw.gz`` is gzip-compressed raw.
- Mitsuba's gridvolume ignores the bbox stored in a .vol file; `to_mitsuba`
  passes the placement as ``to_world`` instead.

- A ``.vdb`` (``.nvdb``) file gives one float grid (``grid=``, default "density"
  or its only float grid), its active bounding box made dense (`vdb`, `nvdb`);
  ``.vdb`` is also written.

Bad input raises `optical_models.errors.InputError` naming file, field and value.

Budgets (voxel count, file size, regular files only): `volume_formats`.
"""
import dataclasses
import importlib.resources
import os

import numpy as np

from optical_models.errors import InputError
from optical_models.io.files import atomic_write
from optical_models.io.nvdb import read_nvdb
from optical_models.io.vdb import read_vdb, write_vdb
from optical_models.io.volume_formats import (EXTENSIONS, MAX_VOXELS, check_spacing, error, read_npy, read_nrrd,
                                             read_raw, read_vol, write_vol)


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
            raise error(name, "data", "shape %s" % (data.shape,), "is not [z, y, x] or [z, y, x, C]")
        if data.dtype.kind not in "biuf":
            raise error(name, "dtype", data.dtype.name, "is not a numeric type")
        self.dtype = self.dtype or data.dtype.name
        self.data = np.ascontiguousarray(data, dtype=np.float32)
        if not self.data.flags.writeable:   # read straight from file bytes
            self.data = self.data.copy()
        bad = ~np.isfinite(self.data)
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise error(name, "data", "%d non-finite values (NaN or Inf)" % bad.sum(),
                         "found, the first at [z, y, x%s] = %s"
                         % (", c" if data.ndim == 4 else "", first))
        self.spacing = check_spacing(name, self.spacing)
        origin = -0.5 * self.extent if self.origin is None else np.asarray(self.origin, np.float64)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise error(name, "origin", self.origin, "is not three finite numbers")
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


def _volume(parts, path):
    data, spacing, origin, dtype = parts
    return Volume(data, spacing, origin, path, dtype)


def load_volume(path, *, sizes=None, dtype=None, spacing=None, endian="little", max_voxels=None, grid=None):
    """Read a volume from .vol, .nrrd, .nhdr, .raw, .raw.gz, .npy, .vdb or .nvdb (by extension).

    ``sizes`` (X, Y, Z), ``dtype`` and ``endian`` describe headerless .raw data
    only; ``spacing`` (a number or (sx, sy, sz)) overrides the file's spacing.
    ``max_voxels`` (default ``MAX_VOXELS``) is the budget of values the file may hold.
    ``grid`` names the grid of an OpenVDB or NanoVDB file.
    """
    try:
        path = os.fsdecode(os.fspath(path))
    except TypeError:
        raise InputError("load_volume: field 'path': %r is not a file path" % (path,)) from None
    name, ext = os.path.basename(path.rstrip("/" + os.sep)) or path, _extension(path)
    max_voxels = MAX_VOXELS if max_voxels is None else max_voxels
    if isinstance(max_voxels, bool) or not isinstance(max_voxels, (int, np.integer)) or max_voxels < 1:
        raise error(name, "max_voxels", max_voxels, "is not a positive integer")
    if ext not in EXTENSIONS + (".vdb", ".nvdb"):
        raise error(name, "extension", repr(ext), "is not one of " + " ".join(EXTENSIONS + (".vdb", ".nvdb")))
    if grid is not None and ext not in (".vdb", ".nvdb"):
        raise error(name, "grid", grid, "is only used for .vdb and .nvdb files")
    if ext not in (".raw", ".raw.gz"):
        for field, value in (("sizes", sizes), ("dtype", dtype)):
            if value is not None:
                raise error(name, field, value, "is only used for headerless .raw files")
    if ext in (".nrrd", ".nhdr"):
        return _volume(read_nrrd(name, path, spacing, max_voxels), path)
    if ext == ".vol":
        vol = _volume(read_vol(name, path, max_voxels), path)
    elif ext in (".vdb", ".nvdb"):
        vol = _volume((read_vdb if ext == ".vdb" else read_nvdb)(name, path, grid, max_voxels), path)
    elif ext == ".npy":
        vol = _volume(read_npy(name, path, max_voxels), path)
    else:
        vol = _volume(read_raw(name, path, sizes, dtype, endian, ext == ".raw.gz", max_voxels), path)
    if spacing is None:
        return vol
    origin = vol.origin if ext in (".vol", ".vdb", ".nvdb") else None
    return dataclasses.replace(vol, spacing=check_spacing(name, spacing), origin=origin)


def save_volume(path, vol):
    """Write ``vol`` as Mitsuba .vol (data, channels, bbox), .npy (data only) or OpenVDB .vdb, atomically."""
    path = os.fspath(path)
    name, ext = os.path.basename(path), _extension(path)
    if ext not in (".vol", ".npy", ".vdb"):
        raise error(name, "extension", repr(ext), "is not .vol, .npy or .vdb")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise error(name, "path", path, "is in a folder that does not exist")
    def write(tmp):
        with open(tmp, "wb") as f:
            if ext == ".vol":
                write_vol(f, vol)
            elif ext == ".vdb":
                write_vdb(f, vol)
            else:
                np.save(f, vol.data)

    def verify(tmp):   # the header reads back and the size is the header's
        back = (read_vol(name, str(tmp), vol.data.size)[0] if ext == ".vol" else
                read_vdb(name, str(tmp), None, int(np.prod(np.add(vol.sizes, 7))))[0] if ext == ".vdb" else
                np.load(tmp, mmap_mode="r"))   # (a .vdb holds whole 8^3 leaves)
        if back.shape[:3] != vol.data.shape[:3] or back.size != vol.data.size:
            raise ValueError("shape %s read back, not %s" % (back.data.shape, vol.data.shape))
    atomic_write(path, write, verify)


def default_volume():
    """The embedded default: NVIDIA's 32^3 uint8 buckyball (see optical_models/data/README.md)."""
    raw = importlib.resources.files("optical_models.data") / "bucky_32x32x32_uint8.raw"
    with importlib.resources.as_file(raw) as path:   # sizes and dtype from the name, spacing 1
        return load_volume(path)
