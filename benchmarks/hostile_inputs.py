"""Small hostile inputs for ``benchmarks.hostile``: volumes (.vol, .npy, NRRD bytes), transfer-function
JSON, FIFOs, symlinks, folders and images, written into a case's folder by ``write_files``.
"""
import json
import os
import struct

import numpy as np


def field(n=8, seed=1):
    return np.random.default_rng(seed).random((n, n, n), dtype=np.float32)


def vol_bytes(data, header=None):
    """A Mitsuba .vol: 'VOL', 3, encoding 1, X Y Z C, bbox; ``header`` overrides those fields."""
    data = np.asarray(data, np.float32)
    nz, ny, nx = data.shape[:3]
    nc = data.shape[3] if data.ndim == 4 else 1
    h = dict(magic=b"VOL", version=3, encoding=1, x=nx, y=ny, z=nz, c=nc, box=(-1, -1, -1, 1, 1, 1))
    h.update(header or {})
    head = struct.pack("<3sB5i6f", h["magic"], h["version"], h["encoding"], h["x"], h["y"], h["z"], h["c"],
                       *h["box"])
    return head + data.astype("<f4").tobytes()


def npy_bytes(data):
    import io
    buf = io.BytesIO()
    np.save(buf, data)
    return buf.getvalue()


def nrrd_text(extra="", sizes="8 8 8", dtype="uint8", encoding="raw", datafile="v.raw", drop=()):
    fields = dict(type=dtype, dimension="3", sizes=sizes, encoding=encoding)
    for key in drop:
        fields.pop(key)
    head = "NRRD0004\n" + "".join("%s: %s\n" % kv for kv in fields.items()) + extra
    return head + ("data file: %s\n" % datafile if datafile else "")


RAW8 = (field() * 255).astype(np.uint8).tobytes()
TF_OK = {"field_range": [0, 1], "unit": "extinction",
         "points": [{"x": 0.0, "tau": 0.5, "albedo": 0.5, "emission": 1.0},
                    {"x": 1.0, "tau": 2.0, "albedo": 0.8, "emission": [1.0, 0.5, 0.2]}]}


def tf_text(**change):
    d = json.loads(json.dumps(TF_OK))
    for key, value in change.items():
        if key.startswith("p0_"):
            d["points"][0][key[3:]] = value
        else:
            d[key] = value
    return json.dumps(d)


def write_files(folder, files):
    """Write ``files`` {name: str | bytes | callable(path)} under ``folder`` (parents created)."""
    for name, content in (files or {}).items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if callable(content):
            content(path)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


def fifo(path):
    os.mkfifo(path)


def symlink_to(target):
    return lambda path: os.symlink(target, path)


def directory(path):
    path.mkdir()


def image(path, value=0.5, size=16, nan=False):
    import mitsuba as mi
    if mi.variant() is None:
        mi.set_variant("scalar_rgb")
    data = np.full((size, size, 3), value, np.float32)
    if nan:
        data[3, 4, 1] = np.nan
    mi.Bitmap(data).write(str(path))
