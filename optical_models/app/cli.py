"""The ``optical-models`` command line.

    optical-models render SCENE.xml -o OUT.exr|OUT.png [--integrator NAME] [--spp N] [-D name=value ...]
    optical-models render --volume FILE [--transfer-function TF.json] [--model NAME] -o OUT.png
    optical-models render (SCENE.xml ... | --volume FILE) [--views N] [-D name=v1,v2,...] [--workers W]
                          [--address HOST:PORT] -o DIR/     (a batch render on Ray, see app/batch.py)
    optical-models compare SCENE.xml --against volpath [-A max_depth=2] [-o REPORT.png] [--ladder]
    optical-models fit ...     (see `optical-models fit --help`)
    optical-models bench [--quick]   (speed against accuracy for every model; writes benchmarks/)
    optical-models models
    optical-models demo [--out DIR]

Exit codes: 0 success, 2 bad input (one-line message, nothing written; argparse's
errors too), 1 internal error, 130 interrupted. ``--debug`` (before or after the
subcommand) shows the traceback of any error, bad input included.

Budgets, each named in the message that refuses it: ``--max-voxels`` (values a
volume file may hold), ``--max-tf-points`` (transfer-function control points),
``--max-pixels`` (film size) and ``--max-render-hours`` (estimated render time).
Options that do not apply to the chosen mode are refused, not ignored.
"""
import argparse
import os
import pathlib
import sys

from optical_models.app.arguments import count, positive, refuse
from optical_models.errors import InputError


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in one line (no usage block) and exit code 2."""

    def error(self, message):
        self.exit(2, "%s: error: %s (see %s --help)\n" % (self.prog, " ".join(message.split()), self.prog))


def _parse_defines(items, flag="-D"):
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise InputError("%s %r: expected NAME=VALUE with a non-empty name" % (flag, item))
        out[name.strip()] = value
    return out


def _volume_spec(args, model, absolute=False):
    from optical_models.app.batch import volume_spec
    path = (lambda p: p and os.path.abspath(p)) if absolute else (lambda p: p)
    return volume_spec(path(args.volume), model, path(args.transfer_function), args.width, args.height, args.spp,
                       sizes=args.sizes, dtype=args.dtype, spacing=args.spacing, max_voxels=args.max_voxels,
                       grid=args.grid)


def _batch_mode(args):
    """A batch render: an orbit, several scenes, Ray options, or ``-o`` naming a folder (``DIR/``)."""
    return bool(args.views or args.workers or args.address or len(args.scene) > 1
                or str(args.output).endswith(("/", os.sep)))


def _set_budgets(args):
    from optical_models.io import transfer_json
    if args.max_tf_points is not None:
        transfer_json.MAX_POINTS = args.max_tf_points


def cmd_render(args):
    from optical_models.io import imageio
    from optical_models.app import batch, render
    many = _batch_mode(args)
    out = batch.check_folder(args.output) if many else imageio.check_output_path(args.output)
    if bool(args.scene) == bool(args.volume):
        raise InputError("render: give either SCENE.xml (one or more) or --volume FILE")
    if args.model and args.integrator:
        raise InputError("render: --model %s and --integrator %s name the same thing; give one"
                         % (args.model, args.integrator))
    _set_budgets(args)
    integrator = None
    if args.volume:
        if args.define:
            raise InputError("-D %s: sets a $parameter of a scene XML; it does not apply with --volume" % args.define[0])
        model = args.model or args.integrator or "dvr_emission_absorption"
        render.check_integrator(model)
        if many:
            return _render_batch(args, {pathlib.Path(args.volume).stem: _volume_spec(args, model, absolute=True)},
                                 None, out)
        scene, _, _ = batch.build_scene(_volume_spec(args, model))
    else:
        refuse("to a scene XML, only with --volume (the XML sets its film and media; use -D for its $parameters)",
                transfer_function=args.transfer_function, width=args.width, height=args.height, sizes=args.sizes,
                dtype=args.dtype, spacing=args.spacing, max_voxels=args.max_voxels, grid=args.grid)
        name = args.integrator or args.model
        if many:
            if name:
                render.check_integrator(name)
            return _render_batch(args, batch.xml_specs(args.scene), name, out)
        scene = render.load_scene(args.scene[0], _parse_defines(args.define))
        if name:
            integrator = render.make_integrator(name)
    image, seconds = render.render(scene, integrator=integrator, spp=args.spp, progress=not args.quiet,
                                   max_hours=args.max_render_hours, max_pixels=args.max_pixels,
                                   where=args.scene[0] if args.scene else args.volume)
    imageio.write_image(out, image)
    used = integrator or scene.integrator()
    if getattr(used, "last_choice", None) is not None:
        print(used.last_choice)
    name = type(used).__name__ if type(used).__module__ != "mitsuba" else used.class_name()
    print("wrote %s (%dx%d, %s, %.2f s)" % (out, image.shape[1], image.shape[0], name, seconds))
    return 0


def _render_batch(args, scenes, integrator, folder):
    """Every task of ``scenes`` (x the -D sweep x the --views orbit) on Ray into ``folder``; see app/batch.py."""
    import mitsuba as mi
    from optical_models.app import batch
    budgets = dict(max_hours=args.max_render_hours, max_pixels=args.max_pixels, max_tf_points=args.max_tf_points)
    tasks = batch.plan(scenes, _parse_defines(args.define), args.views, integrator, args.spp, budgets)
    written, failures, seconds = batch.run(tasks, folder, args.workers or 1, args.address,
                                           progress=not args.quiet, variant=mi.variant())
    for name, why in failures.items():
        print("optical-models: error: %s: %s" % (name, why), file=sys.stderr)
    print("wrote %d of %d images to %s (%d worker%s, %.1f s)" % (len(written), len(tasks), folder, args.workers or 1,
                                                               "" if (args.workers or 1) == 1 else "s", seconds))
    if failures:
        return 2 if all(f.bad_input for f in failures.values()) else 1
    return 0


def _coerce(value):
    low = value.lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def cmd_compare(args):
    import json
    from optical_models.app import compare
    from optical_models.app import render
    from optical_models.io.files import atomic_write_text, check_output_path
    out = check_output_path(args.output, (".png",), "compare report") if args.output else None
    js = check_output_path(args.json, (".json",), "metrics") if args.json else None
    if args.ladder:
        refuse("with --ladder (it renders the fixed ladder of rungs)", against=args.against,
                against_param=args.against_param, against_spp=args.against_spp, integrator=args.integrator,
                json=args.json)
    _set_budgets(args)
    scene = render.load_scene(args.scene, _parse_defines(args.define))
    budgets = dict(max_hours=args.max_render_hours, max_pixels=args.max_pixels, where=args.scene)
    if args.ladder:
        rungs, shares = compare.ladder(scene, spp=args.spp or 64, progress=not args.quiet, **budgets)
        for label, image, seconds in rungs:
            print("%-36s mean %.5f  %.2f s" % (label, float(image.mean()), seconds))
        print("attribution of the final image (share of its mean):")
        for label, share in shares.items():
            print("  %-34s %+7.1f%%" % (label, 100 * share))
        if args.output:
            compare.report_png(out, [(l, i) for l, i, _ in rungs], rungs[-1][1] - rungs[-2][1],
                               "model ladder (heat map: multiple-scattering share)")
        return 0
    ours_name, against_name = args.integrator, args.against or "volpath"
    ours = render.make_integrator(ours_name) if ours_name else None
    against = render.make_integrator(against_name, {k: _coerce(v) for k, v in
                                                    _parse_defines(args.against_param, "-A").items()})
    img, t_ours = render.render(scene, integrator=ours, spp=args.spp, progress=not args.quiet, **budgets)
    ref, t_ref = render.render(scene, integrator=against, spp=args.against_spp or args.spp,
                               progress=not args.quiet, **budgets)
    label = ours_name or scene.integrator().class_name()
    m = compare.metrics(img, ref)
    print("%-28s %10s %12s %10s %9s" % ("", "RMSE", "relMSE", "PSNR dB", "time s"))
    print("%-28s %10.3g %12.3g %10.2f %9.2f" % (label, m["rmse"], m["rel_mse"], m["psnr_db"], t_ours))
    print("%-28s %10s %12s %10s %9.2f" % (against_name + " (reference)", "-", "-", "-", t_ref))
    if js:
        atomic_write_text(js, json.dumps(dict(m, time_s=t_ours, reference_time_s=t_ref, integrator=label,
                                              against=against_name), indent=2))
    if out:
        compare.report_png(out, [(label, img), (against_name, ref)], img - ref,
                           "%s vs %s: RMSE %.3g, PSNR %.1f dB" % (label, against_name, m["rmse"],
                                                                 m["psnr_db"]))
    return 0


def cmd_models(args):
    from optical_models.app import render
    available = set(render.available_models())
    for name, line in render.MODELS.items():
        if name in available:
            print("%-24s %s" % (name, line))
    for name in render.REFERENCE_INTEGRATORS:
        print("%-24s Mitsuba's reference integrator (no medium emission)" % name)
    return 0


def cmd_demo(args):
    from optical_models.app.demo import run_demo
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError("%s: --out is a file, not a folder" % out)
    run_demo(out, spp=args.spp, size=args.size)
    return 0


def _add_budgets(parser):
    parser.add_argument("--max-tf-points", type=count, default=None, metavar="N",
                        help="transfer-function control points allowed (default 4096)")
    parser.add_argument("--max-pixels", type=count, default=None, metavar="N",
                        help="film pixels allowed (default 8192x8192)")
    parser.add_argument("--max-render-hours", type=positive, default=None, metavar="H",
                        help="refuse a render estimated to take longer (default 2)")


def build_parser():
    p = _Parser(prog="optical-models", description=__doc__.split("\n")[0])
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.add_argument("--variant", default=None, help="Mitsuba variant (default llvm_ad_rgb or "
                                                    "$OPTICAL_MODELS_VARIANT)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a scene XML or a volume file")
    r.add_argument("scene", nargs="*", help="Mitsuba scene XML (several: a batch render)")
    r.add_argument("-o", "--output", required=True,
                   help="output image (.exr linear or .png sRGB), or a folder DIR/ for a batch render")
    r.add_argument("--volume", help="volume file (.vol .nrrd .nhdr .raw .npy .vdb .nvdb)")
    r.add_argument("--grid", metavar="NAME", help="grid of a .vdb/.nvdb volume (default: density or the only float grid)")
    r.add_argument("--transfer-function", help="transfer function JSON (with --volume)")
    r.add_argument("--model", help="model (integrator) name, see `optical-models models`")
    r.add_argument("--integrator", help="integrator plugin name (overrides the scene's)")
    r.add_argument("--spp", type=count, default=None, help="samples per pixel")
    r.add_argument("--width", type=count, default=None, help="image width with --volume (default 256)")
    r.add_argument("--height", type=count, default=None, help="image height with --volume (default 256)")
    r.add_argument("--sizes", type=int, nargs=3, metavar=("X", "Y", "Z"), help="raw volume sizes")
    r.add_argument("--dtype", help="raw volume dtype (uint8 int16 uint16 float16 float32)")
    r.add_argument("--spacing", type=float, nargs=3, metavar=("SX", "SY", "SZ"))
    r.add_argument("--max-voxels", type=count, default=None, metavar="N",
                   help="values a volume file may hold (default 2^27)")
    _add_budgets(r)
    r.add_argument("-D", "--define", action="append", metavar="NAME=VALUE",
                   help="scene parameter; in a batch render NAME=V1,V2,... sweeps it")
    r.add_argument("--views", type=count, default=None, metavar="N",
                   help="batch: an orbit of N views, DIR/view_000.exr ...")
    r.add_argument("--workers", type=count, default=None, metavar="W",
                   help="batch: Ray workers rendering at once (default 1), each on its share of the cores")
    r.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="batch: the Ray cluster to join (`ray start --head`; default: a local Ray)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_render)

    c = sub.add_parser("compare", help="render a scene with two integrators and compare")
    c.add_argument("scene", help="Mitsuba scene XML")
    c.add_argument("--against", default=None, help="reference integrator (default volpath)")
    c.add_argument("-A", "--against-param", action="append", metavar="NAME=VALUE",
                   help="parameter of the reference integrator, e.g. max_depth=2")
    c.add_argument("--integrator", help="our integrator (default: the scene's)")
    c.add_argument("--spp", type=count, default=None)
    c.add_argument("--against-spp", type=count, default=None)
    c.add_argument("--ladder", action="store_true",
                   help="render every rung and attribute the image to each physical effect")
    c.add_argument("-o", "--output", help="report PNG (side by side + error heat map)")
    c.add_argument("--json", help="write the metrics as JSON")
    c.add_argument("-D", "--define", action="append", metavar="NAME=VALUE", help="scene parameter")
    c.add_argument("-q", "--quiet", action="store_true")
    _add_budgets(c)
    c.set_defaults(func=cmd_compare)

    from optical_models.app.fit_cli import add_fit_parser
    add_fit_parser(sub)
    from optical_models.app.bench import add_bench_parser
    add_bench_parser(sub)

    m = sub.add_parser("models", help="list the registered models")
    m.set_defaults(func=cmd_models)

    d = sub.add_parser("demo", help="render the embedded default volume with every model")
    d.add_argument("--out", default="out")
    d.add_argument("--spp", type=count, default=16)
    d.add_argument("--size", type=count, default=256)
    d.set_defaults(func=cmd_demo)
    for command in sub.choices.values():   # --debug also after the subcommand
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        from optical_models.variant import use
        use(args.variant)
        return args.func(args)
    except InputError as e:
        if args.debug:
            import traceback
            traceback.print_exc()
        print("optical-models: error: %s" % e, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("optical-models: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if args.debug:
            raise
        from optical_models.variant import VariantError
        if isinstance(e, VariantError):
            print("optical-models: error: %s" % e, file=sys.stderr)
            return 2
        root, seen = e, {id(e)}   # the first cause (Dr.Jit's custom operations say only "see above")
        while (root.__cause__ or root.__context__) is not None and id(root.__cause__ or root.__context__) not in seen:
            root = root.__cause__ or root.__context__
            seen.add(id(root))
        if isinstance(root, KeyboardInterrupt):   # SIGINT inside a Dr.Jit callback, which wrapped it
            print("optical-models: interrupted", file=sys.stderr)
            return 130
        text = " ".join(str(root).split())
        print("optical-models: internal error: %s: %s (rerun with --debug for a traceback)"
              % (type(root).__name__, text[:300]), file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
