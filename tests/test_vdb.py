"""OpenVDB input and output, NanoVDB input (optical_models/io/vdb.py, nvdb.py).

Oracles, independent of the reader under test: tinyvdb (PyPI) reads the files `write_vdb` makes (its
dense copy and transform; these files stay under its 64-leaves-per-node limit) and writes files of its
own (`replace_grid_from_sparse`, every compression) that the reader must decode; a file written by
OpenVDB 10 itself (tests/data/openvdb, tiles, half floats, blosc) whose contents are known in closed form,
and its NanoVDB conversions by nanovdb_convert 32.4 (zip, blosc; one segment per grid);
the vendored ``smoke.vdb`` must match the data catalogue's dense copy, made by another program, exactly
(its sha256, and the shipped 2x downsample of it).
Multi-grid files, other maps and broken files are made from written ones by editing their bytes.
All checks are deterministic.
"""
import hashlib
import io
import os
import pathlib
import struct
import time

import numpy as np
import pytest
import tinyvdb

import optical_models as om
from optical_models.io import vdb
from optical_models.io.volumes import Volume


def vdb_bytes(data, spacing=(0.5, 0.25, 2.0), origin=(1.0, -2.0, 3.0), grid="density", half=False):
    f = io.BytesIO()
    vdb.write_vdb(f, Volume(np.asarray(data, np.float32), spacing=spacing, origin=origin), grid, half)
    return f.getvalue()


def put(tmp_path, name, blob):
    path = tmp_path / name
    path.write_bytes(blob)
    return path


def refused(path, *fragments, **kw):
    with pytest.raises(om.InputError) as info:
        om.load_volume(path, **kw)
    msg = str(info.value)
    assert path.name in msg and "\n" not in msg, msg
    for fragment in fragments:
        assert fragment in msg, msg
    return msg


def tinyvdb_dense(path, sizes):
    """(name metadata, active voxel count, active bbox, dense copy [z, y, x], transform) as tinyvdb reads them."""
    with tinyvdb.open(str(path)) as f:      # (its objects die with the file: copy everything out)
        f.read_grids()
        g = f.grid(0)
        dense = np.frombuffer(g.materialize_dense((0, 0, 0), tuple(sizes)), np.float32).copy()
        dense = dense.reshape(tuple(sizes)[::-1])
        return g.metadata["name"], g.active_voxel_count(), g.active_bbox(), dense, g.transform


@pytest.mark.parametrize("half", [False, True])
def test_written_file_reads_back_and_tinyvdb_agrees(tmp_path, half):
    data = np.random.default_rng(1).random((9, 17, 20)).astype(np.float32)   # [z, y, x]: 3x3x2 leaves
    data[0, 0, :3] = 3e-5, 1e-6, 6e-8                                      # half-float subnormals
    path = put(tmp_path, "v.vdb", vdb_bytes(data, half=half))
    stored = data.astype(np.float16).astype(np.float32) if half else data
    vol = om.load_volume(path)
    np.testing.assert_array_equal(vol.data, stored)
    assert vol.spacing == (0.5, 0.25, 2.0) and vol.origin == (1.0, -2.0, 3.0)
    assert vol.dtype == ("float16" if half else "float32")
    name, count, bbox, dense, transform = tinyvdb_dense(path, (20, 17, 9))
    assert name == "density"                       # OpenVDB takes a grid's name from its metadata
    assert count == data.size and bbox == ((0, 0, 0), (24, 24, 16))
    np.testing.assert_array_equal(dense, stored)
    # world = scale * index + translation at voxel centres: voxel (0, 0, 0) is centred half a voxel in
    np.testing.assert_allclose(transform["scale"], (0.5, 0.25, 2.0))
    np.testing.assert_allclose(transform["translation"], (1.25, -1.875, 4.0))


def test_openvdb_written_file_with_tiles_and_half_floats():
    path = pathlib.Path(__file__).parent / "data" / "openvdb" / "openvdb_tiles.vdb"
    expect = np.zeros((50, 48, 61), np.float32)              # index box (-20, -7, -9) - (40, 40, 40), [z, y, x]
    lo = np.array((-20, -7, -9))
    expect[16 + 9:41 + 9, 16 + 7:41 + 7, 16 + 20:41 + 20] = 0.75   # fill((16,)*3, (40,)*3), pruned to tiles
    for value, p in zip((1.5, 3.0, 4.5), [(3, 4, 5), (10, -7, 2), (-20, 30, -9)]):
        x, y, z = np.array(p) - lo
        expect[z, y, x] = value
    for grid in (None, "density_half"):                     # "density" by default
        vol = om.load_volume(path, grid=grid)
        np.testing.assert_array_equal(vol.data, expect)
        assert vol.dtype == ("float16" if grid else "float32")
        np.testing.assert_allclose(vol.spacing, 0.2)
        np.testing.assert_allclose(vol.origin, 0.2 * (lo - 0.5))
    np.testing.assert_array_equal(om.load_volume(path, grid="temperature").data, [[[9.0]]])
    refused(path, "grid vel", "not a float grid", grid="vel")


@pytest.mark.parametrize("name", ["openvdb_tiles.nvdb", "openvdb_tiles_blosc.nvdb"])
def test_nanovdb_conversion_reads_as_the_openvdb_file(name):
    folder = pathlib.Path(__file__).parent / "data" / "openvdb"
    vol, ref = om.load_volume(folder / name), om.load_volume(folder / "openvdb_tiles.vdb")
    np.testing.assert_array_equal(vol.data, ref.data)                  # the closed form checked above
    assert vol.spacing == ref.spacing and vol.origin == ref.origin and vol.sizes == (61, 48, 50)
    if name == "openvdb_tiles.nvdb":                                   # four grids, one file segment each
        np.testing.assert_array_equal(om.load_volume(folder / name, grid="temperature").data, [[[9.0]]])
        refused(folder / name, "grid vel", "type 6", "not a float grid (Float)", grid="vel")


def test_bad_nanovdb_files_are_refused_in_one_line(tmp_path):
    good = (pathlib.Path(__file__).parent / "data" / "openvdb" / "openvdb_tiles.nvdb").read_bytes()
    for cut in np.linspace(1, len(good) - 1, 23).astype(int):
        refused(put(tmp_path, "cut.nvdb", good[:cut]))
    refused(put(tmp_path, "magic.nvdb", b"NanoVDBX" + good[8:]), "field 'magic'")
    refused(put(tmp_path, "small.nvdb", good), "over the budget of 100", "--max-voxels", max_voxels=100)


def test_save_volume_writes_vdb_atomically(tmp_path):
    vol = Volume(np.arange(60, dtype=np.float32).reshape(3, 4, 5, 1), spacing=0.1, origin=(0, 0, 0))   # [z, y, x, C]
    om.save_volume(tmp_path / "a.vdb", vol)
    assert os.listdir(tmp_path) == ["a.vdb"]
    back = om.load_volume(tmp_path / "a.vdb")
    np.testing.assert_array_equal(back.data, vol.data[..., 0])
    np.testing.assert_allclose(back.bbox, vol.bbox)
    with pytest.raises(om.InputError, match="channels"):
        om.save_volume(tmp_path / "rgb.vdb", Volume(np.zeros((2, 2, 2, 3), np.float32)))


@pytest.mark.parametrize("compression", ["COMPRESS_NONE", "COMPRESS_ZIP", "COMPRESS_BLOSC", "COMPRESS_ACTIVE_MASK"])
def test_tinyvdb_written_sparse_grid_box_and_background(tmp_path, compression):
    """tinyvdb builds the tree (two root nodes: a negative y), the reader must place every voxel."""
    f = tinyvdb.from_bytes(vdb_bytes(np.zeros((1, 1, 1)), spacing=0.5, origin=(0, 0, 0)))
    f.read_grids()
    coords = np.array([[3, 4, 5], [10, -7, 2], [300, 2, 9]], np.int32)
    values = np.array([1.5, 2.5, 3.5], np.float32)
    f.replace_grid_from_sparse(0, coords.tobytes(), values.tobytes(), "fog")
    path = put(tmp_path, "sparse.vdb", f.to_bytes(compression=getattr(tinyvdb, compression)))
    vol = om.load_volume(path, grid="fog")
    lo = coords.min(axis=0)
    assert vol.sizes == tuple(coords.max(axis=0) - lo + 1) == (298, 12, 8)
    x, y, z = (coords - lo).T
    np.testing.assert_array_equal(vol.data[z, y, x], values)
    assert np.count_nonzero(vol.data) == 3                     # the background (0) everywhere else
    assert vol.spacing == (0.5,) * 3
    np.testing.assert_allclose(vol.origin, 0.25 + 0.5 * (lo - 0.5))   # template translation 0.25


def _descriptor_end(blob):
    """Offset just past the grid count (the first descriptor starts there)."""
    c = vdb.Cursor("x", blob)
    c.unpack("qIIIB")
    c.take(36)
    c.metadata()
    c.unpack("I")
    return c.pos


def two_grids(a, b, type_b=None):
    """One file holding the grids of the one-grid files ``a`` then ``b`` (positions relocated)."""
    start = _descriptor_end(a)
    head = a[:start - 4] + struct.pack("<I", 2)
    c = vdb.Cursor("b", b)
    c.pos = start
    name, kind = c.string(), c.string()
    c.string()
    positions = np.array(c.unpack("3q")) + len(a) - start
    kind = type_b or kind
    desc_b = (struct.pack("<I", len(name)) + name.encode() + struct.pack("<I", len(kind)) + kind.encode()
              + struct.pack("<I", 0))
    shift = len(desc_b) + 24 - (c.pos - start)
    return head + a[start:] + desc_b + struct.pack("<3q", *(positions + shift)) + b[c.pos:]


def test_grid_selection(tmp_path):
    one, two = np.ones((2, 2, 2)), np.full((3, 3, 3), 2.0)
    path = put(tmp_path, "two.vdb", two_grids(vdb_bytes(one, grid="temperature"), vdb_bytes(two)))
    assert om.load_volume(path).sizes == (3, 3, 3)                       # "density" by default
    np.testing.assert_array_equal(om.load_volume(path, grid="temperature").data, one)
    refused(path, "field 'grid'", "flame", "not found", "--grid", "temperature (Tree_float_5_4_3)", "density",
            grid="flame")
    path = put(tmp_path, "vel.vdb", two_grids(vdb_bytes(one, grid="smoke"), vdb_bytes(two, grid="vel"),
                                              type_b="Tree_vec3s_5_4_3"))
    np.testing.assert_array_equal(om.load_volume(path).data, one)       # the only float grid
    refused(path, "grid vel", "Tree_vec3s_5_4_3", "not a float grid", grid="vel")
    path = put(tmp_path, "ab.vdb", two_grids(vdb_bytes(one, grid="a"), vdb_bytes(two, grid="b")))
    refused(path, "density", "not found", "a (Tree_float_5_4_3) b (Tree_float_5_4_3)")
    path = put(tmp_path, "dup.vdb", two_grids(vdb_bytes(one), vdb_bytes(two)))
    refused(path, "names 2 grids")
    refused(put(tmp_path, "a.npy", b""), "field 'grid'", "only used for .vdb", grid="density")


def with_map(blob, kind, doubles):
    """The one-grid file ``blob`` with its transform replaced (the descriptor's positions moved)."""
    c = vdb.Cursor("x", blob)
    grid, _, _, c.pos = vdb.choose_grid("x", vdb._descriptors(c), None, (vdb.TREE,))
    c.unpack("I")
    c.metadata()
    at = c.pos
    vdb._transform(c, grid)
    new = struct.pack("<I", len(kind)) + kind.encode() + struct.pack("<%dd" % len(doubles), *doubles)
    delta = len(new) - (c.pos - at)
    out = bytearray(blob[:at] + new + blob[c.pos:])
    d = vdb.Cursor("x", blob)
    d.pos = _descriptor_end(blob)
    for _ in range(3):
        d.string()
    grid_pos, block_pos, end_pos = d.unpack("3q")
    struct.pack_into("<3q", out, d.pos - 24, grid_pos, block_pos + delta, end_pos + delta)
    return bytes(out)


def test_transform_gives_spacing_and_placement(tmp_path):
    data = np.random.default_rng(2).random((2, 3, 4)).astype(np.float32)
    m = np.eye(4)
    m[0, 0], m[1, 1], m[2, 2], m[3, :3] = 2.0, 3.0, 4.0, (1.0, 2.0, 3.0)   # row vectors: translation in the last row
    vol = om.load_volume(put(tmp_path, "affine.vdb", with_map(vdb_bytes(data), "AffineMap", m.ravel())))
    np.testing.assert_array_equal(vol.data, data)
    assert vol.spacing == (2.0, 3.0, 4.0)
    np.testing.assert_allclose(vol.origin, (1.0 - 1.0, 2.0 - 1.5, 3.0 - 2.0))   # centre of voxel 0 minus half
    vol = om.load_volume(put(tmp_path, "scale.vdb", with_map(vdb_bytes(data), "ScaleMap",
                                                              [0.5, 0.5, 0.5] + [0.0] * 12)))
    assert vol.spacing == (0.5,) * 3 and vol.origin == (-0.25,) * 3
    rotated = np.array([[0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    refused(put(tmp_path, "rot.vdb", with_map(vdb_bytes(data), "AffineMap", rotated.ravel())), "rotates")
    refused(put(tmp_path, "frustum.vdb", with_map(vdb_bytes(data), "NonlinearFrustumMap", [1.0] * 4)),
            "NonlinearFrustumMap", "not an axis-aligned map")


def test_sparse_grid_over_the_budget_is_refused_before_allocating(tmp_path):
    f = tinyvdb.from_bytes(vdb_bytes(np.zeros((1, 1, 1))))
    f.read_grids()
    far = np.array([[0, 0, 0], [4000, 4000, 4000]], np.int32)          # a 4001^3 box: 2.6e11 bytes dense
    f.replace_grid_from_sparse(0, far.tobytes(), np.ones(2, np.float32).tobytes(), "density")
    path = put(tmp_path, "far.vdb", f.to_bytes(compression=tinyvdb.COMPRESS_ZIP))
    t0 = time.perf_counter()
    refused(path, "active box", "4001 4001 4001", "over the budget", "--max-voxels")
    assert time.perf_counter() - t0 < 5
    small = put(tmp_path, "small.vdb", vdb_bytes(np.ones((8, 8, 8))))
    refused(small, "over the budget of 100", "--max-voxels", max_voxels=100)
    assert om.load_volume(small, max_voxels=512).sizes == (8, 8, 8)
    from optical_models.app.cli import main
    assert main(["render", "--volume", str(path), "-o", str(tmp_path / "x.png"), "-q"]) == 2
    assert not (tmp_path / "x.png").exists()


def test_bad_files_are_refused_in_one_line(tmp_path):
    good = vdb_bytes(np.random.default_rng(3).random((9, 10, 11)))
    assert om.load_volume(put(tmp_path, "good.vdb", good)).sizes == (11, 10, 9)
    for cut in np.linspace(0, len(good) - 1, 23).astype(int):           # truncated anywhere
        refused(put(tmp_path, "cut.vdb", good[:cut]))
    refused(put(tmp_path, "magic.vdb", b"NOTAVDB!" + good[8:]), "field 'magic'", "not OpenVDB")
    refused(put(tmp_path, "old.vdb", good[:8] + struct.pack("<I", 219) + good[12:]), "file version", "219")
    zipped = vdb_bytes(np.ones((9, 10, 11)))                             # every leaf zip-compressed
    zipped = zipped[:-4] + bytes(4)                                      # the last leaf's zlib checksum
    refused(put(tmp_path, "corrupt.vdb", zipped), "zip block", "does not decompress")
    os.mkfifo(tmp_path / "fifo.vdb")
    refused(tmp_path / "fifo.vdb", "FIFO", "not a regular file")
    os.mkdir(tmp_path / "dir.vdb")
    refused(tmp_path / "dir.vdb", "directory")
    from optical_models.app.cli import main
    assert main(["render", "--volume", str(tmp_path / "magic.vdb"), "-o", str(tmp_path / "x.png"), "-q"]) == 2


def test_render_and_fit_read_the_named_grid(tmp_path, capsys):
    from optical_models.app.cli import main
    sigma = np.zeros((4, 4, 4))
    sigma[1:3, 1:3, 1:3] = 2.0
    path = put(tmp_path, "two.vdb", two_grids(vdb_bytes(sigma, grid="sigma", spacing=0.25, origin=(-0.5,) * 3),
                                              vdb_bytes(np.ones((2, 2, 2)))))
    assert main(["render", "--volume", str(path), "--grid", "sigma", "--width", "8", "--height", "8",
                 "--spp", "1", "-q", "-o", str(tmp_path / "s.exr")]) == 0
    assert main(["render", "--volume", str(path), "--grid", "nope", "--width", "8", "--height", "8",
                 "-q", "-o", str(tmp_path / "n.exr")]) == 2
    assert "nope is not found" in capsys.readouterr().err
    assert main(["fit", "--volume", str(path), "--grid", "sigma", "--render-targets", "1", "--size", "8",
                 "--spp", "1", "-q", "-o", str(tmp_path / "t")]) == 0
    assert main(["fit", "--volume", str(path), "--grid", "nope", "--render-targets", "1", "-q",
                 "-o", str(tmp_path / "u")]) == 2
    assert "nope is not found" in capsys.readouterr().err and not (tmp_path / "u").exists()


def test_fit_writes_its_fitted_grid_as_vdb(tmp_path):
    from optical_models.fitting.fit import FitResult
    from optical_models.fitting.outputs import write_outputs
    vol = Volume(np.ones((4, 4, 4)), spacing=0.25, origin=(-0.5, -0.5, -0.5))
    sigma_t = np.random.default_rng(4).random((4, 4, 4, 1)).astype(np.float32)
    result = FitResult({"medium.sigma_t.data": sigma_t}, [{"loss": 1.0, "level": 0}], 1.0, 1.0, "adam", True, False,
                       [], {}, np.zeros((0, 2, 2, 3)), 0.0)
    write_outputs(tmp_path, result, None, vol, None, [])
    fitted = om.load_volume(tmp_path / "fitted_sigma_t.vdb")
    np.testing.assert_array_equal(fitted.data, sigma_t[..., 0])
    np.testing.assert_allclose(fitted.bbox, vol.bbox)
    assert "fitted_sigma_t.vdb" in (tmp_path / "fit.json").read_text()


# sha256 of the data catalogue's dense copy smoke_density_111x222x112_float16.raw (made from smoke.vdb by
# another program; 5.5 MB, not vendored): `sha256sum smoke_density_111x222x112_float16.raw`
SMOKE_DENSE_SHA256 = "cd6deb61ab38f8b8c8e25ee8c4ba11b45467c7d84f83d368f6518f5caef749f6"


def test_smoke_vdb_equals_its_dense_copy():
    """tests/data/openvdb/smoke.vdb (vendored) read bit for bit as the catalogue's dense copy: the bytes'
    sha256, and the shipped 2x downsample of that copy (optical_models/data/README.md) recomputed."""
    folder = pathlib.Path(__file__).parent / "data" / "openvdb"
    t0 = time.perf_counter()
    vol = om.load_volume(folder / "smoke.vdb")
    seconds = time.perf_counter() - t0
    assert vol.sizes == (111, 222, 112) and vol.dtype == "float16"
    half = vol.data.astype("<f2")
    assert np.array_equal(half.astype(np.float32), vol.data)
    assert hashlib.sha256(half.tobytes()).hexdigest() == SMOKE_DENSE_SHA256   # same values, bit for bit
    shipped = np.fromfile(pathlib.Path(om.__file__).parent / "data" / "smoke_density_55x111x56_float16.raw", "<f2")
    down = half.astype(np.float64)[:, :, :110].reshape(56, 2, 111, 2, 55, 2).mean((1, 3, 5)).astype("<f2")
    np.testing.assert_array_equal(down.ravel(), shipped)
    np.testing.assert_allclose(vol.spacing, 0.47619, rtol=1e-5)
    # the data README: voxel (0, 0, 0) is VDB index (1, 2, 1), centred at world (-33.571, -12.143, -25.952)
    np.testing.assert_allclose(np.asarray(vol.origin) + 0.5 * np.asarray(vol.spacing), (-33.571, -12.143, -25.952),
                               atol=1e-3)
    print("smoke.vdb loaded in %.2f s" % seconds)
