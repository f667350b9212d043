"""Volume I/O: every volume shipped in optical_models/data, round trips, Mitsuba interop, bad input.

Oracles: the data README's table (sizes, type, spacing, range), pynrrd's own reader, the raw bytes
via numpy, and Mitsuba (mi.VolumeGrid.write for the .vol byte layout, gridvolume for reading).
Formats no shipped file has (gzip-encoded raw, attached float32 NRRD) are written here in
tmp_path. All checks are deterministic; float tolerances are float32 rounding of the .vol bbox
(rtol 1e-6). OpenVDB and NanoVDB files are tested in test_vdb.py.
"""
import errno
import gzip
import os

import mitsuba as mi
import numpy as np
import pytest

import optical_models as om
from optical_models.io import volumes

# file -> (sizes X Y Z, stored dtype, spacing, (min, max)) as given in optical_models/data/README.md
README = {
    "bucky_32x32x32_uint8.nhdr": ((32, 32, 32), "uint8", (1, 1, 1), (0, 255)),
    "neghip_64x64x64_uint8.nhdr": ((64, 64, 64), "uint8", (1, 1, 1), (0, 255)),
    "headsq_64x64x93_int16.nhdr": ((64, 64, 93), "int16", (3.2, 3.2, 1.5), (0, 3926)),
}
SMOKE = "smoke_density_55x111x56_float16.raw"
NOT_READ = {"README.md", "__init__.py", "__pycache__"}


@pytest.fixture(scope="module")
def loaded(data_dir):
    """Each shipped file loaded once."""
    cache = {}

    def get(name, **kw):
        key = (name, tuple(sorted(kw.items())))
        if key not in cache:
            cache[key] = om.load_volume(data_dir / name, **kw)
        return cache[key]
    return get


def expect_error(call, name, field, *fragments):
    with pytest.raises(om.InputError) as info:
        call()
    msg = str(info.value)
    assert name in msg and ("field '%s'" % field) in msg, msg
    for fragment in fragments:
        assert fragment in msg, msg
    assert "\n" not in msg
    return msg


def test_every_shipped_file_is_covered(data_dir):
    headered = {n[:-5] for n in README if n.endswith(".nhdr")}
    for path in data_dir.iterdir():
        name = path.name
        stem = name.split(".")[0]
        assert name in README or name in NOT_READ or name == SMOKE or stem in headered, name


@pytest.mark.parametrize("name", sorted(README))
def test_shipped_file_matches_readme(loaded, name):
    sizes, dtype, spacing, (lo, hi) = README[name]
    vol = loaded(name)
    assert vol.sizes == sizes and vol.data.shape == sizes[::-1] and vol.channels == 1
    assert vol.data.dtype == np.float32 and vol.dtype == dtype
    np.testing.assert_allclose(vol.spacing, spacing, rtol=1e-12)
    assert vol.value_range == (lo, hi)
    np.testing.assert_allclose(vol.extent, np.multiply(sizes, spacing), rtol=1e-12)
    assert vol.voxel_size == min(spacing)


@pytest.mark.parametrize("name", sorted(n for n in README if n.endswith(".nhdr")))
def test_raw_name_inference_matches_header(loaded, data_dir, name):
    """The .raw next to each .nhdr reads the same by its name alone."""
    header_vol = loaded(name)
    raw = next(p.name for p in data_dir.glob(name[:-5] + ".raw*"))
    raw_vol = loaded(raw)
    assert raw_vol.dtype == header_vol.dtype and raw_vol.spacing == (1.0, 1.0, 1.0)
    np.testing.assert_array_equal(raw_vol.data, header_vol.data)
    # no origin in the file: the volume is centred on the world origin
    np.testing.assert_allclose(sum(header_vol.bbox), 0, atol=1e-12)


def test_nrrd_against_pynrrd_and_numpy(loaded, data_dir, tmp_path):
    import nrrd
    # an attached gzip float32 NRRD, as pynrrd writes it (the layout of the catalogue's stent)
    data = np.random.default_rng(5).random((9, 7, 6)).astype(np.float32)          # [z, y, x]
    nrrd.write(str(tmp_path / "f.nrrd"), data, {"encoding": "gzip", "space dimension": 3,
               "space origin": [0, 0, 0], "space directions": np.eye(3)}, index_order="C")
    vol = om.load_volume(tmp_path / "f.nrrd")
    reference, _ = nrrd.read(str(tmp_path / "f.nrrd"), index_order="C")
    np.testing.assert_array_equal(vol.data, reference)
    assert vol.dtype == "float32" and vol.sizes == (6, 7, 9)
    # 'space origin: (0, 0, 0)' is the first sample's centre: the bbox starts half a voxel below
    np.testing.assert_allclose(vol.bbox[0], -0.5)
    # a detached header over a gzip-encoded raw, also read by its name alone (the catalogue's lidc2)
    neghip = loaded("neghip_64x64x64_uint8.nhdr")
    raw = (data_dir / "neghip_64x64x64_uint8.raw").read_bytes()
    write(tmp_path, "n_64x64x64_uint8.raw.gz", gzip.compress(raw))
    header = (data_dir / "neghip_64x64x64_uint8.nhdr").read_text().replace("encoding: raw", "encoding: gzip")
    path = write(tmp_path, "n.nhdr", header.replace("neghip_64x64x64_uint8.raw", "n_64x64x64_uint8.raw.gz"))
    np.testing.assert_array_equal(om.load_volume(path).data, neghip.data)
    np.testing.assert_array_equal(om.load_volume(tmp_path / "n_64x64x64_uint8.raw.gz").data, neghip.data)
    np.testing.assert_array_equal(neghip.data, np.frombuffer(raw, np.uint8).reshape(64, 64, 64))
    head = loaded("headsq_64x64x93_int16.nhdr")
    raw = np.fromfile(data_dir / "headsq_64x64x93_int16.raw", "<i2").reshape(93, 64, 64)
    np.testing.assert_array_equal(head.data, raw)


@pytest.mark.parametrize("encoding", ["raw", "gzip", "bzip2", "ascii"])
def test_nrrd_written_by_pynrrd(tmp_path, encoding):
    """Attached NRRD, 4-D (channel axis first), spacing from 'space directions', origin = centre - s/2."""
    import nrrd
    data = np.random.default_rng(4).random((4, 5, 6, 2)).astype(np.float32)     # [z, y, x, C]
    header = {"space dimension": 3, "space origin": [1, 2, 3], "encoding": encoding,
              "space directions": [[np.nan] * 3, [0.5, 0, 0], [0, 2, 0], [0, 0, -3]]}
    nrrd.write(str(tmp_path / "v.nrrd"), data, header, index_order="C")
    vol = om.load_volume(tmp_path / "v.nrrd")
    assert vol.sizes == (6, 5, 4) and vol.channels == 2 and vol.dtype == "float32"
    np.testing.assert_array_equal(vol.data, data)
    assert vol.spacing == (0.5, 2.0, 3.0) and vol.origin == (0.75, 1.0, 1.5)


def test_smoke_raw_with_given_layout(loaded):
    vol = loaded(SMOKE, sizes=(55, 111, 56), dtype="float16", spacing=0.95238)
    assert vol.sizes == (55, 111, 56) and vol.dtype == "float16"
    assert vol.spacing == (0.95238,) * 3
    lo, hi = vol.value_range
    assert lo == 0 and abs(hi - 5.39) < 0.01          # README: range 0-5.39
    np.testing.assert_array_equal(vol.data, loaded(SMOKE).data)   # same as inferred from the name


def test_vol_round_trip_real_volume(loaded, tmp_path):
    vol = dataclass_copy(loaded("headsq_64x64x93_int16.nhdr"), origin=(1.25, -3.0, 7.5))
    path = tmp_path / "headsq.vol"
    om.save_volume(path, vol)
    assert sorted(os.listdir(tmp_path)) == ["headsq.vol"]
    back = om.load_volume(path)
    np.testing.assert_array_equal(back.data, vol.data)
    np.testing.assert_allclose(back.spacing, vol.spacing, rtol=1e-6)
    for a, b in zip(back.bbox, vol.bbox):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert back.dtype == "float32" and back.data.flags.writeable


def dataclass_copy(vol, **changes):
    import dataclasses
    return dataclasses.replace(vol, **changes)


def test_vol_multichannel_round_trip_and_mitsuba_layout(tmp_path):
    rng = np.random.default_rng(1)
    data = rng.random((4, 5, 6, 3), dtype=np.float32)      # [z, y, x, C]
    # spacing 1/sizes and origin 0: the bbox Mitsuba's VolumeGrid.write stores (the unit cube)
    vol = om.Volume(data, spacing=(1 / 6, 1 / 5, 1 / 4), origin=(0, 0, 0))
    ours, theirs = tmp_path / "ours.vol", tmp_path / "theirs.vol"
    om.save_volume(ours, vol)
    mi.VolumeGrid(data).write(str(theirs))
    assert ours.read_bytes() == theirs.read_bytes()
    back = om.load_volume(theirs)
    assert back.channels == 3 and back.sizes == (6, 5, 4)
    np.testing.assert_array_equal(back.data, data)


def test_vol_readable_by_gridvolume(loaded, tmp_path):
    vol = loaded("neghip_64x64x64_uint8.nhdr")
    path = tmp_path / "neghip.vol"
    om.save_volume(path, vol)
    grid = mi.load_dict({"type": "gridvolume", "filename": str(path)})
    np.testing.assert_array_equal(np.array(mi.traverse(grid)["data"]), vol.data[..., None])


def test_to_mitsuba_places_voxel_cells(loaded):
    vol = dataclass_copy(loaded("headsq_64x64x93_int16.nhdr"), origin=(10.0, -20.0, 5.0))
    grid = mi.load_dict(vol.to_mitsuba(filter_type="nearest"))
    box = grid.bbox()
    np.testing.assert_allclose([box.min, box.max], vol.bbox, rtol=1e-6)
    np.testing.assert_array_equal(np.array(mi.traverse(grid)["data"])[..., 0], vol.data)
    # points anywhere inside voxel cell (i, j, k) read data[k, j, i] (nearest filter)
    rng = np.random.default_rng(3)
    ijk = rng.integers(0, vol.sizes, size=(200, 3))
    p = vol.bbox[0] + (ijk + rng.uniform(0.02, 0.98, size=(200, 3))) * np.asarray(vol.spacing)
    it = mi.Interaction3f()
    it.p = mi.Point3f(*(mi.Float(c) for c in p.T.astype(np.float32)))
    np.testing.assert_array_equal(np.array(grid.eval_1(it)), vol.data[ijk[:, 2], ijk[:, 1], ijk[:, 0]])


def test_npy_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    for data in (rng.random((3, 4, 5), dtype=np.float32), rng.random((3, 4, 5, 2), dtype=np.float32)):
        path = tmp_path / "v.npy"
        om.save_volume(path, om.Volume(data))
        back = om.load_volume(path, spacing=(0.5, 1, 2))
        np.testing.assert_array_equal(back.data, data)
        assert back.spacing == (0.5, 1.0, 2.0)
        np.testing.assert_allclose(back.bbox[0], [-1.25, -2.0, -3.0])
    np.save(tmp_path / "i.npy", np.arange(60, dtype=np.int16).reshape(3, 4, 5))
    ints = om.load_volume(tmp_path / "i.npy")
    assert ints.dtype == "int16" and ints.value_range == (0, 59)


def test_normalized_keeps_data_units(loaded):
    vol = loaded("headsq_64x64x93_int16.nhdr")
    unit = vol.normalized()
    assert unit.value_range == (0.0, 1.0) and unit.data_range == (0.0, 3926.0)
    assert vol.data_range is None and unit.spacing == vol.spacing and unit.origin == vol.origin
    np.testing.assert_allclose(unit.data * 3926.0, vol.data, atol=1e-3)
    assert unit.normalized().data_range == (0.0, 3926.0)


def test_default_volume_is_the_packaged_bucky(loaded):
    vol = om.default_volume()
    np.testing.assert_array_equal(vol.data, loaded("bucky_32x32x32_uint8.nhdr").data)
    assert vol.spacing == (1.0, 1.0, 1.0) and vol.dtype == "uint8"
    assert os.path.dirname(vol.path) == os.path.dirname(os.path.dirname(volumes.__file__)) + os.sep + "data"


# ---------------------------------------------------------------- bad input


def write(folder, name, content):
    path = folder / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


NHDR = "NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4 4 4\nspacings: 1 1 1\nencoding: %s\ndata file: %s\n"


def test_missing_files(tmp_path):
    for name in ("a.nhdr", "a.nrrd", "a.vol", "a_4x4x4_uint8.raw", "a.npy"):
        expect_error(lambda: om.load_volume(tmp_path / name), name, "path", "not found")
    path = write(tmp_path, "b.nhdr", NHDR % ("raw", "missing.raw"))
    expect_error(lambda: om.load_volume(path), "b.nhdr", "data file", "missing.raw", "not found")


def test_garbled_and_truncated_headers(tmp_path):
    cases = [
        ("a.nrrd", b"NOT AN NRRD\n\n", "header"),
        ("b.nhdr", "NRRD0004\ntype uint8\n", "header"),
        ("c.nhdr", "NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4 x 4\n", "header"),
        ("d.nhdr", "NRRD0004\ntype: uint8\ndimension: 3\n", "sizes"),          # truncated
        ("e.nhdr", "NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4 4\nencoding: raw\n", "sizes"),
        ("f.nrrd", b"", "header"),
        ("g.vol", b"VOL\x03" + b"\x01\x00\x00\x00" * 3, "header"),                 # truncated
        ("h.vol", b"XYZ\x03" + bytes(44), "header"),
        ("i.vol", b"VOL\x02" + bytes(44), "version"),
        ("j.npy", b"\x93NUMPY garbage", "header"),
        ("k.nhdr", NHDR.replace("uint8", "uint16") % ("raw", "x.raw"), "endian"),
    ]
    for name, content, field in cases:
        path = write(tmp_path, name, content)
        expect_error(lambda: om.load_volume(path), name, field)


def test_unknown_extension(tmp_path):
    path = write(tmp_path, "volume.foo", b"1234")
    expect_error(lambda: om.load_volume(path), "volume.foo", "extension", "'.foo'", ".nhdr")


def test_sizes_must_match_file_length(tmp_path, data_dir):
    path = write(tmp_path, "r.raw", bytes(100))
    expect_error(lambda: om.load_volume(path, sizes=(4, 5, 6), dtype="uint8"), "r.raw", "sizes",
                 "4 5 6", "120 bytes", "100 bytes")
    path = write(tmp_path, "s_4x4x4_uint16.raw", bytes(64))
    expect_error(lambda: om.load_volume(path), "s_4x4x4_uint16.raw", "sizes", "128 bytes", "64 bytes")
    header = (data_dir / "neghip_64x64x64_uint8.nhdr").read_text().replace("64 64 64", "64 64 63")
    header = header.replace("data file: ", "data file: %s/" % data_dir)
    path = write(tmp_path, "neghip.nhdr", header)
    expect_error(lambda: om.load_volume(path), "neghip.nhdr", "sizes", "64 64 63", "258048", "262144")
    full = tmp_path / "full.vol"
    om.save_volume(full, om.Volume(np.ones((2, 3, 4), np.float32)))
    path = write(tmp_path, "cut.vol", full.read_bytes()[:-8])
    expect_error(lambda: om.load_volume(path), "cut.vol", "sizes", "4 3 2 1", "96 bytes", "88 bytes")
    path = write(tmp_path, "att.nrrd", (NHDR % ("raw", "x")).split("data file")[0] + "\n" + "x" * 60)
    expect_error(lambda: om.load_volume(path), "att.nrrd", "sizes", "64 bytes", "60 bytes")


def test_unknown_dtype(tmp_path):
    path = write(tmp_path, "r.raw", bytes(64))
    expect_error(lambda: om.load_volume(path, sizes=(4, 4, 4), dtype="complex64"), "r.raw", "dtype",
                 "complex64")
    expect_error(lambda: om.load_volume(path, sizes=(4, 4, 4), dtype="bogus"), "r.raw", "dtype", "bogus")
    path = write(tmp_path, "n_4x4x4_uint7.raw", bytes(64))
    expect_error(lambda: om.load_volume(path), "n_4x4x4_uint7.raw", "dtype", "uint7")
    path = write(tmp_path, "b.nhdr", (NHDR % ("raw", "r.raw")).replace("uint8", "block"))
    expect_error(lambda: om.load_volume(path), "b.nhdr", "type", "block")
    path = write(tmp_path, "r.raw", bytes(64))
    expect_error(lambda: om.load_volume(path, sizes=(4, 4, 4), dtype="uint8", endian="middle"),
                 "r.raw", "endian", "middle")


def test_non_finite_data(tmp_path):
    data = np.zeros((3, 4, 5), np.float32)
    data[1, 2, 3], data[2, 0, 0] = np.nan, np.inf
    np.save(tmp_path / "nan.npy", data)
    expect_error(lambda: om.load_volume(tmp_path / "nan.npy"), "nan.npy", "data",
                 "2 non-finite", "[z, y, x] = (1, 2, 3)")
    path = write(tmp_path, "inf_5x4x3_float32.raw", data.tobytes())
    expect_error(lambda: om.load_volume(path), "inf_5x4x3_float32.raw", "data", "2 non-finite")


def test_non_positive_spacing(tmp_path):
    path = write(tmp_path, "r.raw", bytes(64))
    for spacing in (0, -1, (1, 1, 0), (1, 2), float("nan")):
        expect_error(lambda: om.load_volume(path, sizes=(4, 4, 4), dtype="uint8", spacing=spacing),
                     "r.raw", "spacing")
    path = write(tmp_path, "n.nhdr", (NHDR % ("raw", "r.raw")).replace("spacings: 1 1 1", "spacings: 1 -1 1"))
    expect_error(lambda: om.load_volume(path), "n.nhdr", "spacings", "1.0 -1.0 1.0")
    assert om.load_volume(path, spacing=2).spacing == (2.0, 2.0, 2.0)    # an override wins
    good = tmp_path / "g.vol"
    om.save_volume(good, om.Volume(np.ones((2, 2, 2), np.float32)))
    blob = bytearray(good.read_bytes())
    blob[36:40] = blob[24:28]                                     # bbox max x = min x
    path = write(tmp_path, "flat.vol", bytes(blob))
    expect_error(lambda: om.load_volume(path), "flat.vol", "bbox", "is empty")


def test_gzip_that_does_not_decompress(tmp_path, data_dir):
    write(tmp_path, "plain.raw", bytes(64))
    path = write(tmp_path, "g.nhdr", NHDR % ("gzip", "plain.raw"))
    expect_error(lambda: om.load_volume(path), "g.nhdr", "encoding", "gzip", "does not decompress")
    cut = gzip.compress((data_dir / "neghip_64x64x64_uint8.raw").read_bytes())[:4000]
    path = write(tmp_path, "cut_64x64x64_uint8.raw.gz", cut)
    expect_error(lambda: om.load_volume(path), "cut_64x64x64_uint8.raw.gz", "data", "does not decompress")


def test_raw_only_arguments_are_refused_elsewhere(data_dir):
    expect_error(lambda: om.load_volume(data_dir / "bucky_32x32x32_uint8.nhdr", sizes=(32, 32, 32)),
                 "bucky_32x32x32_uint8.nhdr", "sizes", "only used")
    path = data_dir / "bucky_32x32x32_uint8.raw"
    expect_error(lambda: om.load_volume(path, sizes=(32, 32)), path.name, "sizes", "32 32")


def test_volume_constructor_checks():
    expect_error(lambda: om.Volume(np.zeros((4, 4))), "<array>", "data", "shape (4, 4)")
    expect_error(lambda: om.Volume(np.zeros((2, 2, 2)), spacing=(1, 0, 1)), "<array>", "spacing")


def test_failed_save_leaves_no_file(tmp_path, monkeypatch):
    vol = om.Volume(np.ones((2, 2, 2), np.float32))
    expect_error(lambda: om.save_volume(tmp_path / "v.nrrd", vol), "v.nrrd", "extension")
    expect_error(lambda: om.save_volume(tmp_path / "no" / "v.vol", vol), "v.vol", "path", "does not exist")
    assert os.listdir(tmp_path) == []

    def broken(f, vol):
        f.write(b"VOL\x03partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(volumes, "write_vol", broken)
    with pytest.raises(om.InputError, match="v.vol: cannot be written: No space left on device"):
        om.save_volume(tmp_path / "v.vol", vol)
    assert os.listdir(tmp_path) == []
    monkeypatch.undo()
    om.save_volume(tmp_path / "v.vol", vol)
    before = (tmp_path / "v.vol").read_bytes()
    monkeypatch.setattr(volumes, "write_vol", broken)
    with pytest.raises(om.InputError):
        om.save_volume(tmp_path / "v.vol", om.Volume(np.zeros((3, 3, 3), np.float32)))
    assert os.listdir(tmp_path) == ["v.vol"] and (tmp_path / "v.vol").read_bytes() == before


# ---- issue 16: hostile files are refused in one line, before anything is read or allocated

def _nhdr(path, **fields):
    head = {"type": "uint8", "dimension": 3, "sizes": "2 2 2", "encoding": "raw"}
    head.update({k.replace("_", " "): v for k, v in fields.items()})
    path.write_text("NRRD0004\n" + "".join("%s: %s\n" % kv for kv in head.items()) + "\n")
    return path


def _npy_claiming(path, shape):
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": shape})
        f.write(b"\0" * 64)
    return path


def test_hostile_files_refused_without_reading(tmp_path):
    import time
    (tmp_path / "d.raw").write_bytes(b"\0" * 8)
    cases = [
        (_nhdr(tmp_path / "zero.nhdr", data_file="/dev/zero"), "zero.nhdr", "data file", "a device"),
        (_nhdr(tmp_path / "skip.nhdr", data_file="d.raw", line_skip=100000000), "skip.nhdr", "line skip",
         "100000000"),
        (_nhdr(tmp_path / "bskip.nhdr", data_file="d.raw", byte_skip=-5), "bskip.nhdr", "byte skip", "-5"),
        (_nhdr(tmp_path / "huge.nhdr", sizes="2000 2000 2000", data_file="d.raw"), "huge.nhdr", "sizes",
         "--max-voxels"),
        (_npy_claiming(tmp_path / "huge.npy", (2000, 2000, 2000)), "huge.npy", "shape", "--max-voxels"),
        (_npy_claiming(tmp_path / "short.npy", (4, 4, 4)), "short.npy", "shape", "64 bytes"),
    ]
    os.symlink("/dev/zero", tmp_path / "z_4x4x4_uint8.raw")
    cases.append((tmp_path / "z_4x4x4_uint8.raw", "z_4x4x4_uint8.raw", "path", "a device"))
    os.mkfifo(tmp_path / "f_4x4x4_uint8.raw")
    cases.append((tmp_path / "f_4x4x4_uint8.raw", "f_4x4x4_uint8.raw", "path", "a FIFO"))
    (tmp_path / "dir.nhdr").mkdir()
    cases.append((tmp_path / "dir.nhdr", "dir.nhdr", "path", "a directory"))
    os.symlink("loop.nhdr", tmp_path / "loop.nhdr")
    cases.append((tmp_path / "loop.nhdr", "loop.nhdr", "path", "symbolic links"))
    for path, name, field, fragment in cases:
        t0 = time.perf_counter()
        expect_error(lambda: om.load_volume(path), name, field, fragment)
        assert time.perf_counter() - t0 < 2.0, path   # no read of /dev/zero, no 1e8-step loop


def test_budget_is_raisable_and_named(tmp_path):
    np.save(tmp_path / "v.npy", np.ones((4, 4, 4), np.float32))
    expect_error(lambda: om.load_volume(tmp_path / "v.npy", max_voxels=63), "v.npy", "shape", "64 values",
                 "budget of 63", "--max-voxels")
    assert om.load_volume(tmp_path / "v.npy", max_voxels=64).sizes == (4, 4, 4)
    np.zeros(64, np.uint8).tofile(tmp_path / "r_4x4x4_uint8.raw")
    expect_error(lambda: om.load_volume(tmp_path / "r_4x4x4_uint8.raw", max_voxels=10), "r_4x4x4_uint8.raw",
                 "sizes", "budget of 10")
    with gzip.open(tmp_path / "bomb_64x64x64_uint8.raw.gz", "wb") as f:   # 1 MB of zeros, a 4x4x4 claim
        f.write(b"\0" * (1 << 20))
    expect_error(lambda: om.load_volume(tmp_path / "bomb_64x64x64_uint8.raw.gz", sizes=(4, 4, 4)),
                 "bomb_64x64x64_uint8.raw.gz", "sizes", "need 64 bytes", "inflate to more")
    expect_error(lambda: om.load_volume(tmp_path / "v.npy", max_voxels=0), "v.npy", "max_voxels")


def test_api_arguments_refused_as_input_errors(tmp_path):
    np.zeros(64, np.uint8).tofile(tmp_path / "r.raw")
    vol = om.load_volume(os.fsencode(tmp_path / "r.raw"), sizes=(4, 4, 4), dtype="uint8")   # bytes path
    assert vol.sizes == (4, 4, 4)
    expect_error(lambda: om.load_volume(tmp_path / "r.raw", sizes=(4.5, 4, 4), dtype="uint8"), "r.raw", "sizes",
                 "4.5")
    expect_error(lambda: om.load_volume(tmp_path / "r.raw", sizes="444", dtype="uint8"), "r.raw", "sizes")
    expect_error(lambda: om.load_volume(None), "load_volume", "path", "None")
    (tmp_path / "sub").mkdir()
    expect_error(lambda: om.load_volume(str(tmp_path / "sub") + "/"), "sub", "extension")


def test_save_is_verified_and_gets_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        om.save_volume(tmp_path / "v.vol", om.Volume(np.ones((2, 3, 4), np.float32)))
    finally:
        os.umask(old)
    assert (tmp_path / "v.vol").stat().st_mode & 0o777 == 0o640
    assert om.load_volume(tmp_path / "v.vol").sizes == (4, 3, 2)
