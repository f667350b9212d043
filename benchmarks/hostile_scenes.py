"""Cases of ``benchmarks.hostile`` for scenes, plugins and subcommands: every dvr integrator's
parameters, the dvr medium and Mitsuba's media, scene XML, the argument surface of render,
compare and fit, the Python API, good controls and SIGINT.
"""
from benchmarks.hostile_cases import (DVR_CONST, GRID, QUIET, SIGINT_SCENE, VOL, Case, cli_case, disk_case, py_case, scene_xml, xml_case)
from benchmarks.hostile_inputs import (directory, fifo, field, image, symlink_to, tf_text, vol_bytes)
from benchmarks.hostile_more import DVR, INF, MARCHED, NAN

GRID_SOLVERS = ("dvr_zonal", "dvr_discrete_ordinates", "dvr_pn")


def short(name):
    return name.replace("dvr_", "").replace("discrete_ordinates", "ordinates").replace("emission_absorption", "ea")


def integrator_cases():
    cases = []
    for name in MARCHED:   # the step_size cases were dvr_single_scatter's
        for label, value in (("-1", -1.0), ("nan", NAN), ("1e-12", 1e-12), ("0", 0.0)):
            cases.append(xml_case("int_%s_step_size_%s" % (short(name), label), "integrator",
                                  "%s step_size=%s" % (name, label), scene_xml(name, {"step_size": value}),
                                  frag=("step_size", label)))
    for name in DVR:
        cases.append(xml_case("int_%s_unknown_param" % short(name), "integrator", name + " with an unknown parameter",
                              scene_xml(name, {"stepsize": 0.1}), frag=("stepsize",)))
        cases.append(Case("ok_%s" % short(name), "control", "render the cube with " + name, expect="ok",
                          outputs=("o.exr",), setup=xml_case("", "", "", scene_xml(name)).setup))
    for name in GRID_SOLVERS:
        for param, value in (("resolution", -1), ("resolution", "1 2"), ("method", "bogus"), ("tol", 0.0),
                             ("max_iter", 0), ("emitter_samples", 0), ("max_cells", 0)):
            label = str(value).replace(" ", "_")
            cases.append(xml_case("int_%s_%s_%s" % (short(name), param, label), "integrator",
                                  "%s %s=%s" % (name, param, value), scene_xml(name, {param: value}),
                                  frag=(param,)))
    cases += [
        xml_case("int_ordinates_order_3", "integrator", "dvr_discrete_ordinates order=3",
                 scene_xml("dvr_discrete_ordinates", {"order": 3}), frag=("order", "3")),
        xml_case("int_pn_order_2", "integrator", "dvr_pn order=2", scene_xml("dvr_pn", {"order": 2}),
                 frag=("order", "2")),
        xml_case("int_zonal_export_missing_dir", "integrator", "dvr_zonal export into a missing folder",
                 scene_xml("dvr_zonal", {"export": "no/ms.vol"}), frag=("ms.vol",)),
    ]
    for param, value in (("shadow_mode", "bogus"), ("quadrature", "simpson"), ("surfaces", "shiny"),
                         ("jitter", "maybe"), ("max_steps", 0), ("cache_resolution", 1), ("shadows", 3)):
        cases.append(xml_case("int_ss_%s_%s" % (param, value), "integrator", "dvr_single_scatter %s=%s" % (param, value),
                              scene_xml("dvr_single_scatter", {param: value}), frag=(param,)))
    for param, value in (("max_depth", -5), ("rr_depth", 0), ("majorant_resolution", 0), ("majorant_margin", -1.0),
                         ("majorant_margin", NAN), ("hide_emitters", "x")):
        cases.append(xml_case("int_mc_%s_%s" % (param, value), "integrator", "dvr_multiple_mc %s=%s" % (param, value),
                              scene_xml("dvr_multiple_mc", {param: value}), frag=(param,)))
    for param, value in (("tolerance", 0.0), ("tolerance", INF), ("probe_spp", 0), ("probe_size", -1)):
        cases.append(xml_case("int_auto_%s_%s" % (param, value), "integrator", "dvr_auto %s=%s" % (param, value),
                              scene_xml("dvr_auto", {param: value}), frag=(param,)))
    return cases


def medium_cases():
    cases = []
    for q, values in (("sigma_t", (-1.0, NAN, INF)), ("albedo", (1.5, -0.5, NAN)), ("emission", (-1.0, INF)),
                      ("scale", (INF, "abc"))):
        for value in values:
            cases.append(xml_case("med_%s_%s" % (q, value), "medium", "dvr medium %s=%s" % (q, value),
                                  scene_xml(medium=dict(DVR_CONST, **{q: value})), frag=("s.xml", q)))
    bad = field()
    bad[2, 3, 4] = -1.0
    cases += [
        xml_case("med_unknown_param", "medium", "dvr medium with an unknown parameter",
                 scene_xml(medium=dict(DVR_CONST, density=1.0)), frag=("density",)),
        xml_case("med_field_without_tf", "medium", "a field without a transfer function",
                 scene_xml(medium_body=GRID % ("field", "f.vol")), files={"f.vol": vol_bytes(field())},
                 frag=("transfer_function",)),
        xml_case("med_tf_without_field", "medium", "a transfer function without a field",
                 scene_xml(medium_body='<string name="transfer_function" value="tf.json"/>'),
                 files={"tf.json": tf_text()}, frag=("field",)),
        xml_case("med_grid_negative_voxel", "medium", "a sigma_t grid with a negative voxel",
                 scene_xml(medium_body=GRID % ("sigma_t", "g.vol")), files={"g.vol": vol_bytes(bad)},
                 frag=("s.xml", "sigma_t", "-1")),
        xml_case("med_grid_mismatch", "medium", "sigma_t 8^3 and albedo 4^3 grids",
                 scene_xml(medium_body=GRID % ("sigma_t", "g.vol") + GRID % ("albedo", "a.vol")),
                 files={"g.vol": vol_bytes(field()), "a.vol": vol_bytes(field(4) * 0.5)}, frag=("albedo",)),
        xml_case("med_grid_missing_file", "medium", "a gridvolume naming a missing file",
                 scene_xml(medium_body=GRID % ("sigma_t", "nope.vol")), frag=("nope.vol",)),
        xml_case("med_grid_fifo", "medium", "a gridvolume naming a FIFO",
                 scene_xml(medium_body=GRID % ("sigma_t", "p.vol")), files={"p.vol": fifo}, frag=("p.vol",)),
        xml_case("med_rgb_negative", "medium", "an rgb sigma_t with a negative channel",
                 scene_xml(medium_body='<rgb name="sigma_t" value="1, -1, 1"/>'), frag=("sigma_t",)),
        xml_case("med_phase_microflake", "medium", "a microflake phase function",
                 scene_xml(medium_body=GRID % ("sigma_t", "g.vol") + '<phase type="sggx"><volume type="constvolume" '
                           'name="S"><float name="value" value="1"/></volume></phase>'),
                 files={"g.vol": vol_bytes(field())}, frag=("phase",)),
    ]
    for q, value in (("sigma_t", "-1"), ("albedo", "2")):
        cases.append(xml_case("mitsuba_homogeneous_%s_%s" % (q, value), "medium", "homogeneous %s=%s" % (q, value),
                              scene_xml("volpath", media_type="homogeneous",
                                        medium_body='<rgb name="%s" value="%s"/>' % (q, value)), frag=("s.xml", q)))
    nan = field()
    nan[1, 1, 1] = NAN
    cases.append(xml_case("mitsuba_heterogeneous_nan", "medium", "heterogeneous with a NaN voxel",
                          scene_xml("volpath", media_type="heterogeneous", medium_body=GRID % ("sigma_t", "n.vol")),
                          files={"n.vol": vol_bytes(nan)}, frag=("s.xml", "sigma_t")))
    return cases


def xml_cases():
    render = ["render", "s.xml", "-o", "o.exr", "-q"]
    x = scene_xml()
    cases = [cli_case("xml_" + variant, "xml", "scene XML: " + variant, render, files, frag=("s.xml",))
             for variant, files in (("missing", {}), ("empty", {"s.xml": ""}), ("not_xml", {"s.xml": "hello"}),
                                    ("truncated", {"s.xml": x[:len(x) // 2]}), ("directory", {"s.xml": directory}),
                                    ("fifo", {"s.xml": fifo}), ("dev_zero", {"s.xml": symlink_to("/dev/zero")}),
                                    ("binary", {"s.xml": bytes(range(256))}))]
    cases += [
        xml_case("xml_unknown_plugin", "xml", "an unknown plugin type", x.replace('"cube"', '"dodecahedron"'),
                 frag=("dodecahedron",)),
        xml_case("xml_entity_bomb", "xml", "a billion-laughs entity bomb",
                 '<?xml version="1.0"?><!DOCTYPE s [<!ENTITY a "aaaaaaaaaa">' + "".join(
                     '<!ENTITY %s "%s">' % (chr(98 + i), ("&%s;" % chr(97 + i)) * 10) for i in range(8)) +
                 ']><scene version="3.0.0"><string name="x" value="&i;"/></scene>', frag=("s.xml",)),
        xml_case("xml_include_self", "xml", "a scene that includes itself", scene_xml(extra='<include filename="s.xml"/>'),
                 frag=("s.xml",)),
        xml_case("xml_huge_film", "xml", "a 100000x100000 film", scene_xml(width=100000, height=100000),
                 frag=("s.xml", "--max-pixels")),
        xml_case("xml_film_height_0", "xml", "film height 0", scene_xml(height=0), frag=("s.xml", "height")),
        xml_case("xml_width_overflow", "xml", "film width 99999999999999999999",
                 scene_xml(width="99999999999999999999"), frag=("s.xml",)),
        xml_case("xml_no_version", "xml", "a scene without version", scene_xml().replace(' version="3.0.0"', ""),
                 frag=("s.xml",)),
        xml_case("xml_deep_nesting", "xml", "100000 nested elements",
                 "<scene version='3.0.0'>" + "<shape type='cube'>" * 100000 + "</shape>" * 100000 + "</scene>",
                 frag=("s.xml",)),
        xml_case("xml_sampler_negative", "xml", "sample_count=-4", scene_xml(spp=-4), frag=("sample_count",)),
        xml_case("xml_vol_huge_header_in_grid", "xml", "a gridvolume .vol whose header claims 1e5^3",
                 scene_xml(medium_body=GRID % ("sigma_t", "h.vol")),
                 files={"h.vol": vol_bytes(field(), dict(x=100000, y=100000, z=100000))}, frag=("h.vol",)),
    ]
    return cases


def argument_cases():
    xml = ["render", "scene.xml", "-o", "o.exr"]
    vol = ["render", "--volume", "v.npy", "-o", "o.png"]
    rows = {"no_args": ([], ("optical-models",)), "render_no_output": (["render", "scene.xml"], ("-o",)),
            "render_tiff": (["render", "scene.xml", "-o", "o.tiff", *QUIET], ("o.tiff",)),
            "spp_negative": (xml + ["--spp", "-1"], ("--spp",)), "spp_abc": (xml + ["--spp", "abc"], ("--spp", "abc")),
            "spp_fraction": (xml + ["--spp", "1.5"], ("--spp", "1.5")),
            "width_negative": (vol + ["--width", "-1", "--height", "16"], ("--width",)),
            "width_abc": (vol + ["--width", "abc"], ("--width", "abc")),
            "film_over_max_pixels": (vol + ["--width", "100000", "--height", "100000", *QUIET], ("--max-pixels",)),
            "max_pixels_budget": (xml + ["--max-pixels", "10", *QUIET], ("--max-pixels",)),
            "max_pixels_0": (xml + ["--max-pixels", "0"], ("--max-pixels",)),
            "max_render_hours_negative": (xml + ["--max-render-hours", "-1"], ("--max-render-hours",)),
            "max_render_hours_nan": (xml + ["--max-render-hours", "nan"], ("--max-render-hours",)),
            "max_voxels_0": (vol + ["--max-voxels", "0"], ("--max-voxels",)),
            "max_tf_points_0": (vol + ["--max-tf-points", "0"], ("--max-tf-points",)),
            "unknown_option": (xml + ["--bogus"], ("--bogus",)),
            "define_no_equals": (xml + ["-D", "res", *QUIET], ("-D", "res")),
            "define_with_volume": (vol + ["-D", "a=1", *VOL], ("-D",)),
            "tf_with_xml": (xml + ["--transfer-function", "tf.json", *QUIET], ("--transfer-function",)),
            "sizes_with_xml": (xml + ["--sizes", "8", "8", "8", *QUIET], ("--sizes",)),
            "scene_and_volume": (xml + ["--volume", "v.npy", *QUIET], ("--volume",)),
            "neither_scene_nor_volume": (["render", "-o", "o.exr", *QUIET], ("--volume",)),
            "model_unknown": (vol + ["--model", "dvr_nonsense", *VOL], ("dvr_nonsense",)),
            "integrator_unknown": (xml + ["--integrator", "nope_int", *QUIET], ("nope_int",)),
            "sizes_not_integers": (vol + ["--sizes", "8", "x", "8"], ("--sizes",)),
            "spacing_abc": (vol + ["--spacing", "abc", "1", "1"], ("--spacing",)),
            "variant_bogus": (["--variant", "nonsense_rgb", *xml, *QUIET], ("nonsense_rgb",)),
            "compare_against_unknown": (["compare", "scene.xml", "--against", "nope_int", *QUIET], ("nope_int",)),
            "compare_A_bad_value": (["compare", "scene.xml", "--against", "volpath", "-A", "max_depth=abc", *QUIET],
                                    ("max_depth",)),
            "compare_A_unknown_param": (["compare", "scene.xml", "--against", "dvr_single_scatter", "-A", "foo=1",
                                         *QUIET], ("foo",)),
            "compare_ladder_with_against": (["compare", "scene.xml", "--ladder", "--against", "volpath", *QUIET],
                                            ("--against",)),
            "compare_o_jpg": (["compare", "scene.xml", "-o", "r.jpg", *QUIET], ("r.jpg",)),
            "compare_json_txt": (["compare", "scene.xml", "--json", "r.txt", *QUIET], ("r.txt",)),
            "compare_missing_scene": (["compare", "nope.xml", *QUIET], ("nope.xml",)),
            "compare_o_directory": (["compare", "scene.xml", "-o", "d.png", *QUIET], ("d.png",)),
            "demo_out_is_file": (["demo", "--out", "scene.xml", "--size", "16", "--spp", "1"], ("scene.xml",)),
            "demo_size_0": (["demo", "--out", "d", "--size", "0"], ("--size",))}
    files = {"tf.json": tf_text(), "d.png": directory}
    return [cli_case("arg_" + k, "arguments", " ".join(a[:6]), a, files, frag=f) for k, (a, f) in rows.items()]


def fit_cases():
    fit = ["fit", "--volume", "v.npy", "--targets", "t.exr", "--steps", "2", "--spp", "1", "-q"]
    rows = {"no_targets": (["fit", "--volume", "v.npy", "-o", "out", "-q"], ("--targets",)),
            "target_wrong_size": (fit + ["--targets", "t.exr", "s8.exr", "-o", "out"], ()),
            "target_nan": (["fit", "--volume", "v.npy", "--targets", "n.exr", "-q", "-o", "out"], ("n.exr",)),
            "target_garbage": (["fit", "--volume", "v.npy", "--targets", "g.exr", "-q", "-o", "out"], ("g.exr",)),
            "target_fifo": (["fit", "--volume", "v.npy", "--targets", "p.exr", "-q", "-o", "out"], ("p.exr",)),
            "lr_0": (fit + ["--lr", "0", "-o", "out"], ("--lr",)), "lr_inf": (fit + ["--lr", "inf", "-o", "out"],
                                                                            ("--lr",)),
            "steps_0": (fit + ["--steps", "0", "-o", "out"], ("--steps",)),
            "tv_weight_nan": (fit + ["--tv-weight", "nan", "-o", "out"], ("--tv-weight",)),
            "tv_weight_negative": (fit + ["--tv-weight", "-1", "-o", "out"], ("--tv-weight",)),
            "init_not_number": (fit + ["--init", "sigma_t=abc", "-o", "out"], ("--init", "sigma_t=abc")),
            "init_not_fitted": (fit + ["--init", "albedo=0.5", "-o", "out"], ("--init", "albedo")),
            "fit_unknown_name": (fit + ["--fit", "colour", "-o", "out"], ("colour",)),
            "render_targets_0": (["fit", "--volume", "v.npy", "--render-targets", "0", "-o", "out"],
                                 ("--render-targets",)),
            "render_targets_with_scene": (["fit", "scene.xml", "--render-targets", "2", "-o", "out", "-q"],
                                          ("--render-targets",)),
            "out_is_file": (fit + ["-o", "scene.xml"], ("scene.xml",)),
            "spp_0": (fit + ["--spp", "0", "-o", "out"], ("--spp",)),
            "optimiser_bogus": (fit + ["--optimiser", "sgd9", "-o", "out"], ("sgd9",)),
            "model_unknown": (fit + ["--model", "dvr_nonsense", "-o", "out"], ("dvr_nonsense",)),
            "volume_missing": (["fit", "--volume", "nope.npy", "--targets", "t.exr", "-q", "-o", "out"], ("nope.npy",)),
            "scene_and_volume": (["fit", "scene.xml", "--volume", "v.npy", "--targets", "t.exr", "-o", "out", "-q"],
                                 ("--volume",)),
            "size_without_render_targets": (fit + ["--size", "16", "-o", "out"], ("--size",)),
            "max_voxels_budget": (fit + ["--max-voxels", "10", "-o", "out"], ("v.npy", "--max-voxels")),
            "scene_sensor_count": (["fit", "scene.xml", "--targets", "t.exr", "t.exr", "-q", "-o", "out"],
                                   ("scene.xml", "sensors"))}
    files = {"t.exr": image, "s8.exr": lambda p: image(p, size=8), "n.exr": lambda p: image(p, nan=True),
             "g.exr": b"\x76\x2f\x31\x01" + bytes(100), "p.exr": fifo}
    return [cli_case("fit_" + k, "fit", " ".join(a[:8]), a, files, frag=f) for k, (a, f) in rows.items()]


def api_cases():
    rows = {"load_volume_none": ("om.load_volume(None)", ("path",)), "load_volume_int": ("om.load_volume(123)", ("123",)),
            "volume_strings": ('om.Volume(np.array([["a"]]))', ("data",)),
            "tf_length_mismatch": ("om.TransferFunction([0, 1], [1.0, 2.0, 3.0])", ("tau",)),
            "tf_equal_x": ("om.TransferFunction([0, 0], [1.0, 2.0])", ("x",)),
            "tf_tau_nan": ("om.TransferFunction([0, 1], [1.0, float('nan')])", ("tau", "nan")),
            "preset_unknown": ('om.TransferFunction.preset("no_such_preset")', ("no_such_preset",)),
            "preset_absolute": ('om.TransferFunction.preset("/etc/passwd")', ("/etc/passwd",)),
            "from_json_directory": ('om.TransferFunction.from_json(".")', (".",)),
            "loads_broken": ('om.TransferFunction.loads("{")', ("json",)),
            "loads_list": ('om.TransferFunction.loads("[]")', ("json",)),
            "load_volume_spacing_0": ('om.load_volume("v.npy", spacing=0)', ("spacing",)),
            "load_volume_spacing_nan": ('om.load_volume("v.npy", spacing=float("nan"))', ("spacing",)),
            "load_volume_max_voxels_0": ('om.load_volume("v.npy", max_voxels=0)', ("max_voxels",)),
            "save_volume_missing_dir": ('om.save_volume("no/v.vol", om.load_volume("v.npy"))', ("v.vol",)),
            "write_image_nan": ("from optical_models.io.imageio import write_image\n"
                                "write_image('o.exr', np.full((4, 4, 3), np.nan, np.float32))", ("o.exr",)),
            "render_spp_negative": ("import mitsuba as mi\nfrom optical_models.app.render import render\n"
                                    "render(mi.load_file('scene.xml'), spp=-1)", ("spp", "-1")),
            "render_spp_fraction": ("import mitsuba as mi\nfrom optical_models.app.render import render\n"
                                    "render(mi.load_file('scene.xml'), spp=1.5)", ("spp", "1.5")),
            "render_spp_bool": ("import mitsuba as mi\nfrom optical_models.app.render import render\n"
                                "render(mi.load_file('scene.xml'), spp=True)", ("spp", "True")),
            "eval_numpy_none": ("om.TransferFunction([0, 1], [1.0, 2.0]).eval_numpy(None)", ("None",)),
            "from_histogram_nan": ("om.TransferFunction.from_histogram(np.full((4, 4, 4), np.nan))", ("nan",))}
    return [py_case("api_" + k, "api", code.splitlines()[-1], code, frag=f) for k, (code, f) in rows.items()]


def control_cases():
    return [
        cli_case("ok_render_volume_png", "control", "render --volume v.npy -o o.png", ["render", "--volume", "v.npy",
                 "-o", "o.png", *VOL], expect="ok", outputs=("o.png",)),
        cli_case("ok_compare", "control", "compare with report PNG and JSON",
                 ["compare", "scene.xml", "--against", "dvr_single_scatter", "-o", "r.png", "--json", "r.json", *QUIET],
                 expect="ok", outputs=("r.png", "r.json")),
        cli_case("ok_compare_ladder", "control", "compare --ladder -o l.png", ["compare", "scene.xml", "--ladder",
                 "--spp", "1", "-o", "l.png", "-q"], expect="ok", outputs=("l.png",)),
        cli_case("ok_fit_render_targets", "control", "fit --render-targets 1 --size 16",
                 ["fit", "--volume", "v.npy", "--render-targets", "1", "--size", "16", "--spp", "1", "-q", "-o", "out"],
                 expect="ok", outputs=("out/target_00.exr", "out/held_out.exr")),
        cli_case("ok_volpath", "control", "render the cube with volpath", ["render", "s.xml", "-o", "o.exr", "-q"],
                 {"s.xml": scene_xml("volpath", media_type="homogeneous", medium_body='<rgb name="sigma_t" value="1"/>')},
                 expect="ok", outputs=("o.exr",)),
        disk_case("disk_full_render_png", "render -o full/x.png on a full tmpfs", ["render", "scene.xml", "-o",
                  "full/x.png", *QUIET], frag=("x.png",)),
        disk_case("disk_full_compare_json", "compare --json full/r.json on a full tmpfs",
                  ["compare", "scene.xml", "--against", "dvr_single_scatter", "--json", "full/r.json", *QUIET],
                  frag=("r.json",)),
        disk_case("disk_full_compare_png", "compare -o full/r.png on a full tmpfs",
                  ["compare", "scene.xml", "--against", "dvr_single_scatter", "-o", "full/r.png", *QUIET],
                  frag=("r.png",)),
        cli_case("sigint_single_scatter_256", "sigint", "SIGINT 4 s into a 256x256 dvr_single_scatter render (its "
                 "first passes were 4 spp each)", [("256" if a == "64" else a) for a in SIGINT_SCENE] +
                 ["--model", "dvr_single_scatter"], expect="sigint", sigint_after=4.0, serial=True),
        cli_case("sigint_render_ea", "sigint", "SIGINT during a long dvr_emission_absorption render",
                 SIGINT_SCENE + ["--model", "dvr_emission_absorption"], expect="sigint",
                 sigint_after=8.0, serial=True),
        cli_case("sigint_multiple_mc", "sigint", "SIGINT during a long dvr_multiple_mc render",
                 SIGINT_SCENE + ["--model", "dvr_multiple_mc"], expect="sigint",
                 sigint_after=8.0, serial=True),
        cli_case("sigint_fit", "sigint", "SIGINT during fit --render-targets 64",
                 ["fit", "--volume", "v.npy", "--render-targets", "64", "--size", "64", "--spp", "1024", "-q", "-o",
                  "out"], expect="sigint", sigint_after=6.0, serial=True),
    ]


def scene_cases():
    return (integrator_cases() + medium_cases() + xml_cases() + argument_cases() + fit_cases() + api_cases()
            + control_cases())
