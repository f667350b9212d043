"""The ``optical-models fit`` command: arguments, the scene or generated orbit, and the run.

Counts and sizes are positive integers, the learning rate and time budget positive finite
numbers (argparse refuses others in one line); the output folder is created only after the
inputs are read, and removed again, when still empty, if the run fails.
"""
import math
import pathlib

from optical_models.app.arguments import count, positive, refuse
from optical_models.errors import InputError
from optical_models.fitting.fit import LM_DENSE_MAX, LM_SOLVERS, LOSSES, OPTIMISERS, PARAMETERISATIONS, fit
from optical_models.fitting.outputs import write_outputs
from optical_models.fitting.views import held_out_view, load_views, orbit_sensor_dicts, orbit_views, render_views


def add_fit_parser(subparsers):
    """Add the ``fit`` subcommand (``func=cmd_fit``) to an argparse ``subparsers``."""
    f = subparsers.add_parser("fit", help="fit extinction, albedo, emission or a transfer function to images")
    f.add_argument("scene", nargs="?", help="Mitsuba scene XML (its sensors view the targets)")
    f.add_argument("--volume", help="volume file: fit inside a generated scene, seen by an orbit of views")
    f.add_argument("--grid", metavar="NAME", help="grid of a .vdb/.nvdb --volume (default: density or the only float grid)")
    f.add_argument("--transfer-function", help="TF JSON (with --volume: the volume is a field classified by it)")
    f.add_argument("--model", default=None, help="integrator that renders the targets (default: the scene's, "
                                                  "or dvr_emission_absorption with --volume)")
    f.add_argument("--targets", nargs="+", default=[], metavar="IMG",
                   help="target images (EXR/PNG), one per sensor or orbit view")
    f.add_argument("--held-out", metavar="IMG", help="held-out target: the orbit's held-out view, or the "
                                                     "scene sensor after the training ones")
    f.add_argument("--fit", nargs="+", default=["sigma_t"], metavar="NAME",
                   help="what to fit: sigma_t albedo emission g tf.tau tf.albedo tf.emission, or traversal keys")
    f.add_argument("--init", action="append", default=[], metavar="NAME=VALUE",
                   help="constant start value of a fitted parameter")
    f.add_argument("--optimiser", choices=OPTIMISERS,
                   help="default: tf (the staged transfer-function fit: a scale search, coarse to fine control "
                        "points, the emission solved linearly; no good start needed) for --fit tf.tau "
                        "tf.emission under dvr_emission_absorption, adam for Monte Carlo models, lm for few "
                        "unknowns, else lbfgs")
    f.add_argument("--lm-solver", choices=LM_SOLVERS, help="Levenberg-Marquardt's linear solve: cholesky or "
                                                           "qr (dense Jacobian) or cg (matrix-free); default "
                                                           "cholesky up to %d unknowns, else cg" % LM_DENSE_MAX)
    f.add_argument("--parameterisation", choices=PARAMETERISATIONS, default="log")
    f.add_argument("--loss", choices=LOSSES, default="l2")
    f.add_argument("--coarse-to-fine", type=count, nargs="+", metavar="RES", help="grid resolutions fitted first")
    f.add_argument("--tv-weight", type=float, default=0.0)
    f.add_argument("--steps", type=count, default=50, help="solver steps per level")
    f.add_argument("--time-budget", type=positive, default=None, metavar="S")
    f.add_argument("--lr", type=positive, default=0.05, help="Adam learning rate")
    f.add_argument("--spp", type=count, default=4)
    f.add_argument("--render-targets", type=count, metavar="N",
                   help="with --volume: render it as given from an orbit of N views (+ the held-out one) "
                        "into --out as target_XX.exr and held_out.exr, and stop")
    f.add_argument("--size", type=count, default=None, help="image size of --render-targets views (default 64)")
    f.add_argument("--max-voxels", type=count, default=None, metavar="N",
                   help="values the --volume file may hold (default 2^27)")
    f.add_argument("--max-tf-points", type=count, default=None, metavar="N",
                   help="transfer-function control points allowed (default 4096)")
    f.add_argument("--workers", type=count, default=None, metavar="W",
                   help="split the views across W Ray actors (data-parallel fit; default: one process)")
    f.add_argument("--address", default=None, metavar="ADDR",
                   help="with --workers: the Ray cluster to run on (e.g. ray://head:10001; default: a local Ray)")
    f.add_argument("-o", "--out", required=True, help="output folder")
    f.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    f.set_defaults(func=cmd_fit)
    return f


def _parse_init(items):
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise InputError("--init %r: expected NAME=NUMBER" % item) from None
        if not sep:
            raise InputError("--init %r: expected NAME=NUMBER" % item)
    return out


def _cli_scene(args):
    """(scene, training sensors, held-out sensor or None, volume or None, TF or None, described).

    described: the scene and training sensors as --workers sends them to other processes
    (the XML path and sensor indices, or the generated scene dict and sensor dicts).
    """
    from optical_models.io.scenes import load_scene
    from optical_models.app.scene import scene_for_volume
    if bool(args.scene) == bool(args.volume):
        raise InputError("fit: give either SCENE.xml or --volume FILE")
    n = len(args.targets)
    if args.render_targets is not None and (args.scene or args.render_targets < 1):
        raise InputError("--render-targets %s: needs --volume and a positive view count" % args.render_targets)
    if not n and not args.render_targets:
        raise InputError("fit: --targets: no target images given")
    if args.scene:
        scene = load_scene(args.scene)
        sensors = list(scene.sensors())
        need = n + (1 if args.held_out else 0)
        if len(sensors) != need:
            raise InputError("%s: %d sensors but %d target images%s (one target per sensor)"
                             % (args.scene, len(sensors), n, " + 1 held-out" if args.held_out else ""))
        described = (str(pathlib.Path(args.scene).resolve()), list(range(n)))
        return scene, sensors[:n], sensors[n] if args.held_out else None, None, None, described
    from optical_models.physics.transfer import TransferFunction
    from optical_models.io.volumes import load_volume
    vol = load_volume(args.volume, max_voxels=args.max_voxels, grid=args.grid)
    tf = (TransferFunction.from_json(args.transfer_function, args.max_tf_points) if args.transfer_function
          else None)
    model = args.model or "dvr_emission_absorption"
    from optical_models.io.scenes import check_integrator
    check_integrator(model)
    ip = {"max_depth": -1} if model == "dvr_multiple_mc" else None
    scene_dict = scene_for_volume(vol, transfer_function=tf, model=model,
                                  width=8, height=8, spp=args.spp, integrator_params=ip)
    from optical_models.io.imageio import read_image
    if args.render_targets:
        n, width, height = args.render_targets, args.size or 64, args.size or 64
    else:
        height, width = read_image(args.targets[0]).shape[:2]
    sensor_dicts = orbit_sensor_dicts(vol, orbit_views(n), width, height, args.spp)
    scene, sensors = load_views(scene_dict, sensor_dicts + orbit_sensor_dicts(vol, held_out_view(n), width,
                                                                              height, args.spp))
    held = sensors.pop()
    return (scene, sensors, held if (args.held_out or args.render_targets) else None, vol, tf,
            (scene_dict, sensor_dicts))


def cmd_fit(args):
    """The ``optical-models fit`` command; returns the exit code."""
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError("%s: --out is a file, not a folder" % out)
    if args.scene:
        refuse("to a scene XML, only with --volume", transfer_function=args.transfer_function, size=args.size,
                max_voxels=args.max_voxels, grid=args.grid)
    elif not args.render_targets:
        refuse("without --render-targets (the target images set the size)", size=args.size)
    if not args.workers:
        refuse("without --workers", address=args.address)
    if args.render_targets:
        refuse("to --render-targets (use render --workers for batches of views)", workers=args.workers)
    if not (math.isfinite(args.tv_weight) and args.tv_weight >= 0):
        raise InputError("--tv-weight %r: must be finite and >= 0" % args.tv_weight)
    init = _parse_init(args.init)
    unknown = set(init) - set(args.fit)
    if unknown:
        raise InputError("--init %s: not one of the fitted parameters (%s)" % (sorted(unknown)[0], " ".join(args.fit)))
    scene, sensors, held, vol, tf, described = _cli_scene(args)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        return _run(args, out, init, scene, sensors, held, vol, tf, described)
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise


def _run(args, out, init, scene, sensors, held, vol, tf, described):
    from optical_models.io import imageio
    imageio.check_output_path(out / "held_out.exr")   # a writable folder, before any render
    model = args.model if args.scene else (args.model or "dvr_emission_absorption")
    if args.render_targets:
        from optical_models.io.scenes import make_integrator
        integrator = make_integrator(model) if model else None
        # view k with seed k, as fit renders it; the held-out view with seed 0, as fit scores it (seed N
        # moved its pixel samples: neghip at 16², a TF fit to 119 dB on 4 views scored 26.4 dB, now 116)
        for i, image in enumerate(render_views(scene, sensors, integrator, args.spp)):
            imageio.write_image(out / ("target_%02d.exr" % i), image)
        if held:
            imageio.write_image(out / "held_out.exr", render_views(scene, [held], integrator, args.spp)[0])
        print("wrote %d target views%s to %s" % (len(sensors), " + held_out.exr" if held else "", out))
        return 0
    # --workers: the actors build the scene and their views from the descriptions themselves
    fit_scene, fit_sensors = described if args.workers else (scene, sensors)
    result = fit(fit_scene, args.targets, fit_sensors, params={name: init.get(name) for name in args.fit},
                 model=model, loss=args.loss, optimiser=args.optimiser, parameterisation=args.parameterisation,
                 coarse_to_fine=args.coarse_to_fine, tv_weight=args.tv_weight, max_steps=args.steps,
                 spp=args.spp, learning_rate=args.lr, held_out=(held, args.held_out) if held else None,
                 time_budget_s=args.time_budget, progress=not args.quiet, lm_solver=args.lm_solver,
                 workers=args.workers, address=args.address)
    write_outputs(out, result, scene, vol, tf, args.targets)
    score = (", held-out PSNR %.2f dB" % result.held_out["psnr_db"]) if result.held_out else ""
    print("%s: loss %.4g -> %.4g in %d steps (%s, %.1f s), training PSNR %.2f dB%s; wrote %s"
          % ("interrupted" if result.interrupted else "fit", result.initial_loss, result.final_loss,
             result.timings["steps"], result.optimiser, result.timings["optimise_s"], result.train_psnr,
             score, out))
    return 130 if result.interrupted else 0
