"""The classes of input issue 16 says already work (huge headers, missing files, bad magic,
SIGINT...) and the same hostile values across every plugin, format and subcommand: one case each,
no duplicates of ``hostile_cases.issue_cases``. Good controls (``expect="ok"``) check that every
format, model and subcommand still writes a complete, valid file.
"""
import gzip
import json
import zlib

import numpy as np

from benchmarks.hostile_cases import GRID, VOL, cli_case, scene_xml
from benchmarks.hostile_inputs import (RAW8, TF_OK, directory, fifo, field, npy_bytes, nrrd_text, symlink_to,
                                       tf_text, vol_bytes)

FORMATS = {"vol": "v.vol", "nrrd": "v.nrrd", "nhdr": "v.nhdr", "raw": "v_8x8x8_uint8.raw", "npy": "w.npy",
           "rawgz": "v_8x8x8_uint8.raw.gz"}
GOOD = {"vol": vol_bytes(field()), "nrrd": (nrrd_text(datafile=None) + "\n").encode() + RAW8,
        "nhdr": nrrd_text(), "raw": RAW8, "npy": npy_bytes(field()), "rawgz": gzip.compress(RAW8)}
GARBAGE = {"vol": b"XYZ" + bytes(60), "nrrd": b"this is not an nrrd header\n", "nhdr": b"NRRD0004\nnot a field\n",
           "raw": bytes(100), "npy": b"\x93NUMPX" + bytes(100), "rawgz": b"\x1f\x8b" + bytes(50)}
DVR = ("dvr_absorption", "dvr_emission", "dvr_emission_absorption", "dvr_single_scatter", "dvr_multiple_mc",
       "dvr_zonal", "dvr_discrete_ordinates", "dvr_pn", "dvr_auto")
MARCHED = ("dvr_absorption", "dvr_emission", "dvr_emission_absorption", "dvr_zonal", "dvr_discrete_ordinates",
           "dvr_pn")
NAN, INF = float("nan"), float("inf")


def render_volume(path, *extra, out="o.png"):
    return ["render", "--volume", path, "-o", out, *VOL, *extra]


def volume_cases():
    cases = []
    for kind, name in FORMATS.items():
        files = {"v.raw": RAW8} if kind == "nhdr" else {}
        good, cut = GOOD[kind], GOOD[kind]
        cut = good[:len(good) // 2] if isinstance(good, bytes) else (nrrd_text(), {"v.raw": RAW8[:300]})
        variants = {"missing": {}, "empty": {name: b""}, "garbage": {name: GARBAGE[kind]},
                    "directory": {name: directory}, "fifo": {name: fifo}, "dev_zero": {name: symlink_to("/dev/zero")},
                    "symlink_loop": {name: symlink_to(name)}}
        variants["truncated"] = {name: cut} if kind != "nhdr" else dict(cut[1], **{name: cut[0]})
        skip = {"nhdr": ("directory", "symlink_loop"), "raw": ("fifo", "dev_zero")}.get(kind, ())
        for variant, content in variants.items():
            if variant in skip:
                continue   # in the issue's list
            both = dict(files, **content) if variant != "truncated" else content
            cases.append(cli_case("vol_%s_%s" % (kind, variant), "volume", "%s file: %s" % (kind, variant),
                                  render_volume(name), both, frag=(name,)))
        cases.append(cli_case("ok_volume_%s" % kind, "control", "render a valid %s volume" % kind,
                              render_volume(name, out="o.exr"), dict(files, **{name: good}), expect="ok",
                              outputs=("o.exr",)))
    one = field()
    vols = {"huge_header": dict(x=100000, y=100000, z=100000), "version_2": dict(version=2),
            "encoding_2": dict(encoding=2), "channels_0": dict(c=0), "negative_sizes": dict(x=-8),
            "empty_bbox": dict(box=(1, 1, 1, 1, 1, 1))}
    for variant, header in vols.items():
        cases.append(cli_case("vol_vol_" + variant, "volume", ".vol " + variant, render_volume("v.vol"),
                              {"v.vol": vol_bytes(one, header)}, frag=("v.vol",)))
    for variant, value in (("nan", NAN), ("inf", INF)):
        bad = one.copy()
        bad[1, 2, 3] = value
        for kind, blob in (("vol", vol_bytes(bad)), ("npy", npy_bytes(bad))):
            cases.append(cli_case("vol_%s_%s_voxel" % (kind, variant), "volume", "%s with a %s voxel" % (kind, variant),
                                  render_volume("b." + kind), {"b." + kind: blob}, frag=("b." + kind, "data", "(1, 2, 3)")))
    nrrds = {"huge_sizes": dict(sizes="100000 100000 100000"), "dimension_4": dict(extra="", sizes="8 8 8 1"),
             "type_bogus": dict(dtype="quaternion"), "encoding_bogus": dict(encoding="zip"),
             "sizes_0": dict(sizes="0 8 8"), "sizes_negative": dict(sizes="-8 8 8"),
             "sizes_text": dict(sizes="eight 8 8"), "spacings_0": dict(extra="spacings: 0 1 1\n"),
             "spacings_nan": dict(extra="spacings: nan 1 1\n"), "missing_type": dict(drop=("type",)),
             "missing_sizes": dict(drop=("sizes",)), "gzip_corrupt": dict(encoding="gzip"),
             "ascii_short": dict(encoding="ascii"), "endian_bogus": dict(dtype="int16", extra="endian: middle\n"),
             "data_file_missing": dict(datafile="nope.raw"), "data_file_list": dict(datafile="LIST"),
             "data_file_dir": dict(datafile="."), "line_skip_negative": dict(extra="line skip: -1\n"),
             "byte_skip_huge": dict(extra="byte skip: 100000000\n"), "space_directions_bad":
             dict(extra="space directions: (1,0) (0,1,0) (0,0,1)\n")}
    for variant, kw in nrrds.items():
        text = nrrd_text(**kw)
        if variant == "dimension_4":
            text = text.replace("dimension: 3", "dimension: 4")
        data = {"gzip_corrupt": b"\x1f\x8b\x08" + bytes(40), "ascii_short": b"1 2 3"}.get(variant, RAW8)
        cases.append(cli_case("vol_nhdr_" + variant, "volume", "NRRD header: " + variant, render_volume("h.nhdr"),
                              {"h.nhdr": text, "v.raw": data}, frag=("h.nhdr",)))
    cases.append(cli_case("vol_nhdr_huge_line", "volume", "a 4 MB NRRD header line", render_volume("h.nhdr"),
                          {"h.nhdr": "NRRD0004\n" + "x" * (4 << 20)}, frag=("h.nhdr",)))
    cases.append(cli_case("vol_nrrd_huge_header", "volume", "NRRD sizes 1e5^3 in an attached header",
                          render_volume("h.nrrd"), {"h.nrrd": nrrd_text(sizes="100000 100000 100000", datafile=None)
                                                    + "\n"}, frag=("h.nrrd",)))
    npys = {"object_dtype": np.array([{"a": 1}] * 8, dtype=object), "complex": np.ones((8, 8, 8), np.complex64),
            "one_d": np.ones(8, np.float32), "two_d": np.ones((8, 8), np.float32),
            "zero_size": np.ones((0, 8, 8), np.float32), "strings": np.array(["a"] * 8)}
    for variant, arr in npys.items():
        blob = npy_bytes(arr) if variant != "object_dtype" else _pickled(arr)
        cases.append(cli_case("vol_npy_" + variant, "volume", ".npy " + variant, render_volume("n.npy"),
                              {"n.npy": blob}, frag=("n.npy",)))
    cases.append(cli_case("vol_npz_archive", "volume", "an .npz renamed .npy", render_volume("n.npy"),
                          {"n.npy": _npz()}, frag=("n.npy",)))
    cases.append(cli_case("vol_npy_short_data", "volume", ".npy with half its data", render_volume("n.npy"),
                          {"n.npy": npy_bytes(field())[:-1000]}, frag=("n.npy",)))
    raws = {"sizes_mismatch": ["--sizes", "5", "5", "5", "--dtype", "uint8"],
            "dtype_bogus": ["--sizes", "8", "8", "8", "--dtype", "complex"],
            "sizes_0": ["--sizes", "0", "8", "8", "--dtype", "uint8"],
            "sizes_negative": ["--sizes", "-8", "8", "8", "--dtype", "uint8"],
            "spacing_0": ["--sizes", "8", "8", "8", "--dtype", "uint8", "--spacing", "0", "1", "1"],
            "spacing_nan": ["--sizes", "8", "8", "8", "--dtype", "uint8", "--spacing", "nan", "1", "1"],
            "no_layout": []}
    for variant, extra in raws.items():
        cases.append(cli_case("vol_raw_" + variant, "volume", ".raw " + variant, render_volume("data.raw", *extra),
                              {"data.raw": RAW8}, frag=("data.raw",) if variant != "dtype_bogus" else ("complex",)))
    cases += [
        cli_case("vol_raw_name_huge", "volume", "a .raw named 100000x100000x100000",
                 render_volume("v_100000x100000x100000_uint8.raw"), {"v_100000x100000x100000_uint8.raw": RAW8},
                 frag=("v_100000x100000x100000_uint8.raw",)),
        cli_case("vol_rawgz_bomb", "volume", "a 1 GiB gzip bomb named .raw.gz",
                 render_volume("v_1024x1024x1024_uint8.raw.gz", "--max-voxels", "1000"),
                 {"v_1024x1024x1024_uint8.raw.gz": _bomb}, frag=("v_1024x1024x1024_uint8.raw.gz",)),
        cli_case("vol_max_voxels_budget", "volume", "a volume over --max-voxels 100", render_volume("v.npy",
                 "--max-voxels", "100"), frag=("v.npy", "--max-voxels")),
        cli_case("vol_sizes_with_npy", "volume", "--sizes with an .npy", render_volume("v.npy", "--sizes", "8", "8",
                 "8"), frag=("sizes",)),
        cli_case("vol_vdb_garbage", "volume", "a garbage .vdb", render_volume("g.vdb"), {"g.vdb": bytes(64)},
                 frag=("g.vdb",)),
        cli_case("vol_unknown_extension", "volume", "a .tiff volume", render_volume("v.tiff"), {"v.tiff": RAW8},
                 frag=("v.tiff",)),
    ]
    return cases


def _pickled(arr):
    import io
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=True)
    return buf.getvalue()


def _npz():
    import io
    buf = io.BytesIO()
    np.savez(buf, a=field())
    return buf.getvalue()


def _bomb(path):
    """1 GiB of zeros gzip-compressed (~1 MB), written in chunks."""
    c = zlib.compressobj(1, zlib.DEFLATED, 16 + zlib.MAX_WBITS)
    with open(path, "wb") as f:
        zeros = bytes(1 << 24)
        for _ in range(64):
            f.write(c.compress(zeros))
        f.write(c.flush())


def tf_cases():
    def tf(variant, text, frag=("tf.json",), **kw):
        files = {"tf.json": text} if text is not None else {}
        return cli_case("tf_" + variant, "tf", "TF JSON: " + variant,
                        render_volume("v.npy", "--transfer-function", "tf.json"), files, frag=frag, **kw)
    pts = TF_OK["points"]
    many_pad = json.dumps(TF_OK)[:-1] + " " * (20 << 20) + "}"
    cases = [
        tf("missing", None), tf("empty", ""), tf("not_json", "{tau: 1"), tf("list", "[1, 2, 3]"),
        tf("null", "null"), tf("no_points", json.dumps({"field_range": [0, 1]}), ("tf.json", "points")),
        tf("empty_points", tf_text(points=[]), ("tf.json", "points")),
        tf("unsorted_x", tf_text(points=pts[::-1]), ("tf.json", "x")),
        tf("duplicate_x", tf_text(points=[pts[0], dict(pts[1], x=0.0)]), ("tf.json", "x")),
        tf("x_nan_literal", tf_text().replace('"x": 0.0', '"x": NaN'), ("tf.json", "x")),
        tf("tau_infinity_literal", tf_text().replace('"tau": 0.5', '"tau": Infinity'), ("tf.json", "tau")),
        tf("tau_negative", tf_text(p0_tau=-1.0), ("tf.json", "tau", "-1")),
        tf("tau_string", tf_text(p0_tau="abc"), ("tf.json", "tau", "abc")),
        tf("tau_null", tf_text(p0_tau=None), ("tf.json", "tau")),
        tf("albedo_2", tf_text(p0_albedo=2.0), ("tf.json", "albedo", "2")),
        tf("emission_negative", tf_text(p0_emission=-1.0), ("tf.json", "emission", "-1")),
        tf("emission_rgb_2", tf_text(p0_emission=[1.0, 2.0]), ("tf.json", "emission")),
        tf("emission_rgb_nested", tf_text(p0_emission=[[1.0], 2.0, 3.0]), ("tf.json", "emission")),
        tf("field_range_reversed", tf_text(field_range=[1, 0]), ("tf.json", "field_range")),
        tf("field_range_text", tf_text(field_range="0..1"), ("tf.json", "field_range")),
        tf("unit_bogus", tf_text(unit="furlongs"), ("tf.json", "unit", "furlongs")),
        tf("opacity_no_distance", tf_text(unit="opacity"), ("tf.json", "opacity_distance")),
        tf("directory", directory), tf("fifo", fifo), tf("dev_zero", symlink_to("/dev/zero")),
        tf("symlink_loop", symlink_to("tf.json")),
        tf("padded_20MB", many_pad, ("tf.json",)),
        tf("bom_utf16", "\ufeff".encode("utf-16") + tf_text().encode("utf-16")),
        cli_case("tf_preset_unknown", "tf", "medium transfer_function = an unknown preset",
                 ["render", "s.xml", "-o", "o.exr", "-q"],
                 {"s.xml": scene_xml(medium_body=GRID % ("field", "f.vol") + '<string name="transfer_function" '
                                     'value="no_such_preset"/>'), "f.vol": vol_bytes(field())},
                 frag=("no_such_preset",)),
        cli_case("tf_preset_traversal", "tf", "medium transfer_function = ../../etc/passwd",
                 ["render", "s.xml", "-o", "o.exr", "-q"],
                 {"s.xml": scene_xml(medium_body=GRID % ("field", "f.vol") + '<string name="transfer_function" '
                                     'value="../../etc/passwd"/>'), "f.vol": vol_bytes(field())},
                 frag=("../../etc/passwd",)),
        cli_case("tf_inline_bad_json", "tf", "medium transfer_function = broken JSON text",
                 ["render", "s.xml", "-o", "o.exr", "-q"],
                 {"s.xml": scene_xml(medium_body=GRID % ("field", "f.vol") + '<string name="transfer_function" '
                                     'value="{&quot;points&quot;: [}"/>'), "f.vol": vol_bytes(field())},
                 frag=("transfer_function",)),
    ]
    cases.append(cli_case("tf_max_points_budget", "tf", "a 2-point TF over --max-tf-points 1",
                         render_volume("v.npy", "--transfer-function", "tf.json", "--max-tf-points", "1"),
                         {"tf.json": tf_text()}, frag=("tf.json", "--max-tf-points")))
    cases.append(cli_case("ok_tf_render", "control", "render a volume through a valid TF",
                          render_volume("v.npy", "--transfer-function", "tf.json", out="o.exr"), {"tf.json": tf_text()},
                          expect="ok", outputs=("o.exr",)))
    return cases


def more_cases():
    from benchmarks.hostile_scenes import scene_cases
    return volume_cases() + tf_cases() + scene_cases()
