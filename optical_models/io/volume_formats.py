"""Volume file formats: the readers behind `volumes.load_volume`, with their budgets.

Each ``read_*`` returns (data, spacing, origin, stored dtype name) with data
indexed [z, y, x(, C)] and x fastest (conventions: ``volumes``). Budgets are
checked from the header and the file's size before anything is allocated or
read: at most ``max_voxels`` values (voxels times channels, default
``MAX_VOXELS``, 512 MiB as float32) and files of at most ``BYTES_PER_VOXEL``
bytes per allowed value (ASCII NRRD included); compressed data are inflated
only up to the size the header calls for. Only regular files are read (no
directories, FIFOs or devices such as /dev/zero; a symlink loop is named).
Every message says how to raise the budget (``max_voxels=``, ``--max-voxels``).
"""
import bz2
import os
import re
import stat
import struct
import zlib

import numpy as np

from optical_models.errors import InputError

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
VOL_HEADER = struct.Struct("<3sB5i6f")   # 'VOL', version 3, encoding, X, Y, Z, C, bbox min, max
MAX_VOXELS = 2 ** 27          # values (voxels x channels) a file may hold: 512 MiB as float32
BYTES_PER_VOXEL = 16          # file-size budget per allowed value (float64 is 8, ASCII ~10)
_HOW_TO_RAISE = "raise it with --max-voxels (max_voxels= in load_volume)"
_ASCII_CHUNK = 1 << 24        # ASCII data are parsed in pieces of this many bytes (bounded memory)


def error(name, field, value, problem):
    return InputError("%s: field '%s': %s %s" % (name, field, value, problem))


def check_spacing(name, spacing, field="spacing"):
    try:
        s = np.asarray(spacing, dtype=np.float64)
    except (TypeError, ValueError):
        s = np.zeros(0)
    s = np.full(3, s) if s.ndim == 0 else s.ravel()
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise error(name, field, " ".join(map(str, np.ravel(spacing))),
                     "is not three positive finite numbers")
    return tuple(float(v) for v in s)


def check_count(name, field, shape, max_voxels):
    """Refuse more than ``max_voxels`` values before anything is allocated."""
    count = 1
    for n in shape:
        count *= int(n)
    if count > max_voxels:
        raise error(name, field, " ".join(map(str, shape)), "make %d values, over the budget of %d (%s)"
                     % (count, max_voxels, _HOW_TO_RAISE))
    return count


def file_size(name, path, field, max_voxels):
    """Size of a regular file within the file-size budget (no read happens before this check)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(name, field, path, "not found") from None
    except OSError as e:
        raise error(name, field, path, "cannot be read (%s)" % e.strerror) from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a plain file")
        raise error(name, field, path, "is %s, not a regular file" % kind)
    limit = BYTES_PER_VOXEL * max_voxels + 65536
    if st.st_size > limit:
        raise error(name, field, path, "has %d bytes, over the file budget of %d (%s)"
                     % (st.st_size, limit, _HOW_TO_RAISE))
    return st.st_size


def read_bytes(name, path, max_voxels, field="path"):
    file_size(name, path, field, max_voxels)
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError as e:
        raise error(name, field, path, "cannot be read (%s)" % e.strerror) from None


def gunzip(name, field, blob, limit):
    """gzip data (several members allowed) inflated to at most ``limit`` + 1 bytes."""
    out = []
    try:
        while blob and sum(map(len, out)) <= limit:
            d = zlib.decompressobj(16 + zlib.MAX_WBITS)
            out.append(d.decompress(blob, limit + 1 - sum(map(len, out))))
            if not d.eof and not d.unconsumed_tail:
                raise EOFError("compressed data end before the end-of-stream marker")
            blob = d.unused_data if d.eof else b""
    except (OSError, EOFError, zlib.error) as e:
        raise error(name, field, "gzip", "data does not decompress (%s)" % e) from None
    return b"".join(out)


def frombytes(name, blob, dtype, shape, what):
    need = int(np.prod(shape)) * dtype.itemsize
    if len(blob) != need:
        raise error(name, "sizes", " ".join(map(str, what)),
                     "need %d bytes of %s but the data has %d bytes" % (need, dtype.name, len(blob)))
    return np.frombuffer(blob, dtype).reshape(shape)


def read_vol_header(name, path, max_voxels=MAX_VOXELS):
    """(X, Y, Z, C, bbox) of a Mitsuba .vol file, checked against its size; reads 48 bytes."""
    size = file_size(name, path, "path", max_voxels)
    with open(path, "rb") as f:
        blob = f.read(VOL_HEADER.size)
    if blob[:3] != b"VOL":
        raise error(name, "header", repr(blob[:3]), "is not 'VOL' (not a Mitsuba volume)")
    if len(blob) < VOL_HEADER.size:
        raise error(name, "header", "%d bytes" % len(blob), "is shorter than the %d-byte .vol header"
                     % VOL_HEADER.size)
    _, version, encoding, nx, ny, nz, nc, *box = VOL_HEADER.unpack_from(blob)
    if version != 3:
        raise error(name, "version", version, "is not 3")
    if encoding != 1:
        raise error(name, "encoding", encoding, "is not 1 (float32), the only one Mitsuba 3 reads")
    if min(nx, ny, nz, nc) <= 0:
        raise error(name, "sizes", "%d %d %d %d" % (nx, ny, nz, nc), "are not positive")
    need = 4 * check_count(name, "sizes", (nx, ny, nz, nc), max_voxels)
    if size != VOL_HEADER.size + need:
        raise error(name, "sizes", "%d %d %d %d" % (nx, ny, nz, nc), "need %d bytes of float32 but the "
                     "data has %d bytes" % (need, size - VOL_HEADER.size))
    return nx, ny, nz, nc, box


def read_vol(name, path, max_voxels):
    nx, ny, nz, nc, box = read_vol_header(name, path, max_voxels)
    blob = read_bytes(name, path, max_voxels)
    data = frombytes(name, blob[VOL_HEADER.size:], np.dtype("<f4"), (nz, ny, nx, nc),
                      (nx, ny, nz, nc))
    lo, hi = np.asarray(box[:3], np.float64), np.asarray(box[3:], np.float64)
    if not np.all(hi > lo):
        raise error(name, "bbox", " ".join(map(str, box)), "is empty")
    spacing = tuple((hi - lo) / (nx, ny, nz))
    return data[..., 0] if nc == 1 else data, spacing, tuple(lo), "float32"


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


def _nrrd_header(name, path, max_voxels):
    import nrrd
    file_size(name, path, "path", max_voxels)
    try:
        with open(path, "rb") as f:
            header = nrrd.read_header(f)
            offset = f.tell()
    except FileNotFoundError:
        raise error(name, "path", path, "not found") from None
    except StopIteration:
        raise error(name, "header", "(empty file)", "is not an NRRD header") from None
    except (nrrd.NRRDError, ValueError, TypeError, UnicodeDecodeError) as e:
        line = _bad_nrrd_line(path)
        raise (error(name, "header", line, "is not 'field: value'") if line else
               error(name, "header", "NRRD", "cannot be parsed (%s)" % e)) from None
    for field in ("type", "dimension", "sizes", "encoding"):
        if field not in header:
            raise error(name, field, "(missing)", "is required")
    return header, offset


def _skip_field(name, header, field, alias, lowest):
    value = header.get(field, header.get(alias, 0))
    try:
        number = int(value)
        if number != float(value):
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise error(name, field, value, "is not an integer") from None
    if number < lowest:
        raise error(name, field, number, "is negative" if lowest == 0 else "is not -1 or >= 0")
    return number


def _skip_lines(name, blob, lines):
    """``blob`` after its first ``lines`` newlines, in time linear in the bytes skipped."""
    pos, chunk = 0, 1 << 20
    while lines > 0:
        if pos >= len(blob):
            raise error(name, "line skip", lines, "more lines than the data has")
        end = min(pos + chunk, len(blob))
        count = blob.count(b"\n", pos, end)
        if count < lines:
            lines, pos = lines - count, end
            continue
        for _ in range(lines):
            pos = blob.index(b"\n", pos, end) + 1
        lines = 0
    return blob[pos:]


def _parse_ascii(name, blob, dtype, count):
    """Whitespace-separated numbers as ``dtype`` bytes, parsed in pieces (no list of every word)."""
    out, n, pos = np.empty(count, dtype), 0, 0
    while pos < len(blob):
        end = min(pos + _ASCII_CHUNK, len(blob))
        if end < len(blob):   # cut at the last whitespace of the piece
            cut = max(blob.rfind(c, pos, end) for c in (b" ", b"\n", b"\t", b"\r"))
            end = cut + 1 if cut > pos else end
        words = blob[pos:end].split()
        if n + len(words) > count:
            raise error(name, "sizes", count, "values expected, but the ASCII data hold more")
        try:
            out[n:n + len(words)] = np.array(words, dtype=dtype)
        except (ValueError, OverflowError) as e:
            raise error(name, "encoding", "ascii", "data is not numbers (%s)" % e) from None
        n, pos = n + len(words), end
    return out[:n].tobytes()


def _nrrd_data(name, path, header, offset, dtype, shape, max_voxels):
    """The data bytes of an NRRD file (attached or detached), decoded to ``dtype``."""
    line_skip = _skip_field(name, header, "line skip", "lineskip", 0)
    skip = _skip_field(name, header, "byte skip", "byteskip", -1)
    datafile = header.get("data file", header.get("datafile"))
    if datafile is None:
        blob = read_bytes(name, path, max_voxels)[offset:]
    elif datafile.startswith("LIST") or "%" in datafile:
        raise error(name, "data file", datafile, "lists several files, which is not supported")
    else:
        blob = read_bytes(name, os.path.join(os.path.dirname(path), datafile), max_voxels, "data file")
    if line_skip > len(blob):
        raise error(name, "line skip", line_skip, "is more than the %d bytes of data" % len(blob))
    blob = _skip_lines(name, blob, line_skip)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    limit = nbytes + skip if skip >= 0 else BYTES_PER_VOXEL * max_voxels
    encoding = header["encoding"].lower()
    if encoding in _TEXT:
        return _parse_ascii(name, blob, dtype, int(np.prod(shape)))
    if encoding in ("gzip", "gz"):
        blob = gunzip(name, "encoding", blob, limit)
    elif encoding in ("bzip2", "bz2"):
        try:
            blob = bz2.BZ2Decompressor().decompress(blob, max_length=limit + 1)
        except (OSError, ValueError, EOFError) as e:
            raise error(name, "encoding", "bzip2", "data does not decompress (%s)" % e) from None
    elif encoding != "raw":
        raise error(name, "encoding", header["encoding"], "is not raw, gzip, bzip2 or ascii")
    return blob[-nbytes:] if skip == -1 and len(blob) >= nbytes else blob[max(skip, 0):]


def read_nrrd(name, path, spacing, max_voxels):
    header, offset = _nrrd_header(name, path, max_voxels)
    dim, sizes = int(header["dimension"]), [int(n) for n in header["sizes"]]
    if dim not in (3, 4) or len(sizes) != dim:
        raise error(name, "sizes", " ".join(map(str, sizes)),
                     "are not 3 spatial axes (plus a first channel axis) for dimension %d" % dim)
    if min(sizes) <= 0:
        raise error(name, "sizes", " ".join(map(str, sizes)), "are not positive")
    check_count(name, "sizes", sizes, max_voxels)
    type_name = _NRRD_DTYPE.get(str(header["type"]).strip().lower())
    if type_name is None:
        raise error(name, "type", header["type"], "is not a supported NRRD scalar type")
    dtype = np.dtype(type_name)
    if dtype.itemsize > 1 and str(header["encoding"]).lower() not in _TEXT:
        endian = header.get("endian")
        if endian not in ("little", "big"):
            raise error(name, "endian", endian, "is not little or big")
        dtype = dtype.newbyteorder("<" if endian == "little" else ">")
    shape = tuple(sizes[::-1])
    # sizes (C,) X Y Z with x fastest: C order of the reversed sizes is [z, y, x(, C)]
    data = frombytes(name, _nrrd_data(name, path, header, offset, dtype, shape, max_voxels), dtype, shape,
                      sizes)
    field = "spacing"
    if spacing is None and "spacings" in header:
        field, spacing = "spacings", np.asarray(header["spacings"], np.float64)[-3:]
    elif spacing is None and "space directions" in header:
        directions = np.asarray(header["space directions"], np.float64)[-3:]
        field, spacing = "space directions", np.linalg.norm(directions, axis=1)
    spacing = check_spacing(name, (1.0, 1.0, 1.0) if spacing is None else spacing, field)
    origin = None
    if "space origin" in header:
        centre = np.asarray(header["space origin"], np.float64).ravel()
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise error(name, "space origin", header["space origin"], "is not three finite numbers")
        origin = tuple(centre - 0.5 * np.asarray(spacing))
    return data, spacing, origin, type_name


def read_raw(name, path, sizes, dtype, endian, compressed, max_voxels):
    match = _RAW_NAME.search(os.path.basename(path))
    if sizes is None:
        if match is None:
            raise error(name, "sizes", "(not given)", "is required for .raw files: pass sizes=(X, Y, Z) "
                         "or name the file like name_XxYxZ_dtype.raw")
        sizes = tuple(int(n) for n in match.groups()[:3])
    if dtype is None:
        if match is None:
            raise error(name, "dtype", "(not given)", "is required for .raw files: pass dtype= "
                         "or name the file like name_XxYxZ_dtype.raw")
        dtype = match.group(4)
    try:
        exact = tuple(int(n) for n in sizes)
        if isinstance(sizes, (str, bytes)) or any(isinstance(n, bool) or float(n) != m
                                                  for n, m in zip(sizes, exact)):
            raise ValueError
        sizes = exact
    except (TypeError, ValueError, OverflowError):
        raise error(name, "sizes", sizes, "are not three integers") from None
    if len(sizes) != 3 or min(sizes) <= 0:
        raise error(name, "sizes", " ".join(map(str, sizes)), "are not three positive integers")
    try:
        dtype_name = np.dtype(dtype).name
    except (TypeError, ValueError, SyntaxError):
        dtype_name = str(dtype)
    if dtype_name not in RAW_DTYPES:
        raise error(name, "dtype", dtype, "is not one of " + ", ".join(RAW_DTYPES))
    if endian not in ("little", "big"):
        raise error(name, "endian", endian, "is not little or big")
    need = check_count(name, "sizes", sizes, max_voxels) * np.dtype(dtype_name).itemsize
    size = file_size(name, path, "path", max_voxels)
    if not compressed and size != need:
        raise error(name, "sizes", " ".join(map(str, sizes)), "need %d bytes of %s but the data has %d bytes"
                     % (need, dtype_name, size))
    blob = read_bytes(name, path, max_voxels)
    if compressed:
        blob = gunzip(name, "data", blob, need)
        if len(blob) > need:
            raise error(name, "sizes", " ".join(map(str, sizes)), "need %d bytes of %s but the data inflate to "
                        "more" % (need, dtype_name))
    order = "<" if endian == "little" else ">"
    data = frombytes(name, blob, np.dtype(dtype_name).newbyteorder(order), sizes[::-1], sizes)
    return data, (1.0, 1.0, 1.0), None, dtype_name


def _npy_header(name, path, size, max_voxels):
    """Shape and dtype from a .npy header, checked against the budget and the file size."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            version = fmt.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise ValueError("format version %d.%d" % version)
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, _, dtype = read(f)
            offset = f.tell()
    except Exception as e:   # numpy parses the header with ast and tokenize: any of their errors
        if str(e).startswith("the magic string") and open(path, "rb").read(2) == b"PK":
            raise error(name, "header", "npz", "is an archive, not a single array") from None
        raise error(name, "header", "npy", "cannot be read (%s)" % str(e).splitlines()[0]) from None
    if dtype.kind not in "biuf" or dtype.hasobject:
        raise error(name, "dtype", dtype, "is not a numeric type")
    need = check_count(name, "shape", shape, max_voxels) * dtype.itemsize
    if size - offset != need:
        raise error(name, "shape", shape, "needs %d bytes of %s but the data has %d bytes"
                     % (need, dtype, size - offset))


def read_npy(name, path, max_voxels):
    _npy_header(name, path, file_size(name, path, "path", max_voxels), max_voxels)
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise error(name, "header", "npy", "cannot be read (%s)" % e) from None
    if not isinstance(data, np.ndarray):
        raise error(name, "header", "npz", "is an archive, not a single array")
    return data, (1.0, 1.0, 1.0), None, data.dtype.name


def write_vol(f, vol):
    lo, hi = vol.bbox
    f.write(VOL_HEADER.pack(b"VOL", 3, 1, *vol.sizes, vol.channels, *lo, *hi))
    f.write(vol.data.astype("<f4", copy=False).tobytes())
