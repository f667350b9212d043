"""Inverse rendering: fit optical properties to target images with optimistix.

Minimises, over scene parameters theta (extinction tau, albedo a and emission C
grids, transfer-function control values, HG g),

    L(theta) = 1/(N P) sum_k sum_pixels rho(I_k(theta) - T_k) + lambda TV(theta)

where I_k is Max's ray integral rendered from sensor k (``optical_models.fitting.bridge``
turns the Dr.Jit render and its adjoint into a JAX function), T_k the target
image, rho the L2 or L1 penalty and TV the smoothed total variation
mean sqrt(|grad theta|^2 + eps^2) of every grid. Positivity (tau, C) comes from
a log or softplus parameterisation, albedo from a logistic one (a in (0, 1)),
g from tanh (g in (-1, 1)).

Solvers (defaults chosen as measured in DESIGN.md): ``lbfgs`` for
deterministic models, ``adam`` (optax through ``optx.OptaxMinimiser``, a fresh
seed per step) for Monte Carlo ones, ``lm`` (Levenberg-Marquardt) when few
parameters are fitted: in float64 on Marquardt-scaled unknowns, with the dense
Jacobian and a Cholesky solve of the damped normal equations up to LM_DENSE_MAX
unknowns, matrix-free normal-equations CG above. The dense Jacobian of a transfer
function's tau and emission under the deterministic rungs comes from the primal march
itself (``tf_jacobian``: every column for about one render); of anything else, from one
forward-mode render per unknown (per control point for RGB values). Grids may be
fitted coarse to fine (``dr.resample`` between levels). A transfer function's tau and emission
under emission-absorption default to ``tf``, the staged fit of ``tf_fit`` (a scale search, coarse to
fine control points, the emission solved linearly), which needs no good start. Steps run one by one, so a
progress bar shows the loss and Ctrl-C stops with the best result so far.

This module checks the inputs and drives the levels; the objective and the solver runs are
in ``optimise``, camera views in ``views``, the output folder in ``outputs``, the views split
across Ray actors (``workers``) in ``parallel``, and the command line in
``optical_models.app.fit_cli``.
"""
import contextlib
import dataclasses
import os
import time

import numpy as np

from optical_models.errors import InputError
from optical_models.fitting import tf_fit
from optical_models.fitting.optimise import Run, catch_sigint, make_solver
from optical_models.io.metrics import psnr, rmse

OPTIMISERS = ("lbfgs", "adam", "lm", "tf")
PARAMETERISATIONS = ("log", "softplus")
LOSSES = ("l2", "l1")
LM_MAX_PARAMS = 256          # default to Levenberg-Marquardt up to this many unknowns
LM_DENSE_MAX = 64            # up to this many: dense Jacobian + Cholesky, else normal CG
LM_SOLVERS = ("cholesky", "qr", "cg")
ALIASES = {"sigma_t": (".sigma_t.data", ".sigma_t.value.value", ".sigma_t"),
           "albedo": (".albedo.data", ".albedo.value.value", ".albedo"),
           "emission": (".emission.data", ".emission.value.value", ".emission"),
           "g": (".phase_function.g",),
           "tf.tau": (".transfer_function.tau",), "tf.albedo": (".transfer_function.albedo",),
           "tf.emission": (".transfer_function.emission",)}


@dataclasses.dataclass
class FitResult:
    """Fitted values (physical units, numpy), loss history and scores of one fit."""
    values: dict
    history: list                 # one entry per loss evaluation: level, loss, time_s
    initial_loss: float
    final_loss: float
    optimiser: str
    stochastic: bool
    interrupted: bool
    levels: list                  # parameter shapes of each coarse-to-fine level
    timings: dict                 # setup_s, first_step_s (includes compilation), optimise_s, renders
    images: np.ndarray            # fitted renders of the training views [N, h, w, C]
    train_psnr: float
    held_out: dict = None         # psnr_db, rmse of the held-out view, or None
    held_out_image: np.ndarray = None


# -- inputs -------------------------------------------------------------------------------
def resolve_keys(scene_params, names):
    """Traversal keys for parameter names or aliases (sigma_t, albedo, emission, g, tf.tau, ...)."""
    import mitsuba as mi
    available = list(scene_params.keys())
    differentiable = [k for k in available
                      if not scene_params.properties[k][3] & int(mi.ParamFlags.NonDifferentiable)]
    keys = []
    for name in names:
        hits = [name] if name in available else []
        for suffix in ALIASES.get(name, ()) if not hits else ():
            hits = [k for k in differentiable if k.endswith(suffix)]
            if hits:
                break
        if len(hits) != 1:
            why = ("matches %d parameters (%s)" % (len(hits), ", ".join(hits)) if hits
                   else "is not a parameter of the scene")
            raise InputError("parameter %r: %s; differentiable ones include: %s"
                             % (name, why, ", ".join(differentiable[:12]) or "(none)"))
        keys.append(hits[0])
    return keys


def _check_targets(targets, sensors, names):
    if len(targets) != len(sensors):
        raise InputError("targets: %d images but %d sensors (one target per sensor)"
                         % (len(targets), len(sensors)))
    out = []
    for i, (t, s) in enumerate(zip(targets, sensors)):
        name = names[i]
        a = np.asarray(t, np.float32)
        if a.ndim == 2:
            a = a[..., None]
        w, h = (int(n) for n in s.film().crop_size())
        if a.ndim != 3 or a.shape[:2] != (h, w):
            raise InputError("%s: size %s does not match sensor %d's film %dx%d (width x height)"
                             % (name, "x".join(map(str, a.shape[1::-1])), i, w, h))
        bad = ~np.isfinite(a)
        if bad.any():
            raise InputError("%s: %d non-finite pixel values (NaN or Inf), the first at [y, x] = %s"
                             % (name, int(bad.sum()), tuple(int(v) for v in np.argwhere(bad)[0][:2])))
        out.append(a)
    return np.stack(out)


def load_targets(targets):
    """(arrays, names) of target images given as arrays or EXR/PNG paths."""
    from optical_models.io.imageio import read_image
    names, arrays = [], []
    for i, t in enumerate(targets):
        if isinstance(t, (str, os.PathLike)):
            names.append(os.path.basename(os.fspath(t)))
            arrays.append(read_image(t))
        else:
            names.append("targets[%d]" % i)
            arrays.append(t)
    return arrays, names


def differentiable_integrator(scene, model):
    """The integrator ``model`` names (or is; default the scene's); refused unless it has adjoints."""
    from optical_models.io.scenes import make_integrator
    integrator = make_integrator(model) if isinstance(model, str) else (model or scene.integrator())
    # Mitsuba's Python AD integrators (path replay) derive from ADIntegrator; the class is
    # matched by name since mitsuba.ad and mitsuba.python.ad load the module twice
    if not any(c.__name__ == "ADIntegrator" for c in type(integrator).__mro__):
        name = model if isinstance(model, str) else integrator.to_string().split("[")[0].strip()
        raise InputError("integrator %r is not differentiable (use a dvr_* model or prbvolpath)" % name)
    return integrator


def _level_shapes(shape, coarse_to_fine):
    if len(shape) != 4 or not coarse_to_fine:
        return [shape]
    n = max(shape[:3])
    levels = [tuple(max(2, int(round(r * s / n))) for s in shape[:3]) + shape[3:]
              for r in sorted(coarse_to_fine) if r < n]
    return levels + [shape]


def resample(x, shape):
    """A [z, y, x, C] grid resampled to ``shape`` (linear filter, ``dr.resample``)."""
    import drjit as dr
    import mitsuba as mi
    if tuple(np.shape(x)) == tuple(shape):
        return np.asarray(x, np.float32)
    return np.array(dr.resample(mi.TensorXf(np.asarray(x, np.float32)), tuple(shape)), np.float32)


# -- the fit --------------------------------------------------------------------------------
def fit(scene, targets, sensors=None, params=None, model=None, loss="l2", optimiser=None,
        parameterisation="log", coarse_to_fine=None, tv_weight=0.0, max_steps=50, spp=None,
        learning_rate=0.05, held_out=None, time_budget_s=None, progress=True, seed=0,
        cg_steps=None, eval_spp=None, lm_solver=None, render_full_grid=False, workers=None, address=None):
    """Fit scene parameters so that renders from ``sensors`` match ``targets``.

    scene:    ``mi.Scene``, a scene dict or a scene XML path.
    targets:  one image per sensor (arrays [h, w, C] or EXR/PNG paths).
    sensors:  list of ``mi.Sensor``s, sensor dicts or indices into the scene's sensors
              (default: the scene's sensors).
    params:   {name or key: initial value or None}; names may be aliases
              (sigma_t, albedo, emission, g, tf.tau, tf.albedo, tf.emission).
              A scalar initial value fills the parameter's current shape.
    model:    integrator name or object (default: the scene's integrator).
    optimiser: 'lbfgs' | 'adam' | 'lm' | 'tf'; None picks tf for a transfer function's
              tau and emission under dvr_emission_absorption (l2 loss, no TV, no workers),
              adam for Monte Carlo renders, lm for <= LM_MAX_PARAMS unknowns, else lbfgs.
    coarse_to_fine: grid resolutions (largest axis) fitted before the full one.
    max_steps: solver steps per level; time_budget_s caps the whole fit.
    learning_rate: Adam's rate (a float or an optax schedule), or a list of them, one per
              coarse-to-fine level (a fine level's per-voxel Monte Carlo gradient is noisier).
    held_out: (sensor, target image) scored after the fit (PSNR, RMSE).
    lm_solver: Levenberg-Marquardt's linear solve: 'cholesky' or 'qr' (the dense
              Jacobian, see above, solved exactly: Cholesky on the damped normal equations,
              ``optimise.normal_cholesky``, or lineax's QR) or 'cg' (matrix-free CG on the
              normal equations); default cholesky up to LM_DENSE_MAX unknowns.
    render_full_grid: coarse-to-fine levels are upsampled (linearly, in JAX) to the
              full grid before rendering, so the scene's grids keep one resolution
              (for media that cannot change it, e.g. the dvr medium's majorant under
              dvr_multiple_mc); default False renders each level at its own resolution.
    cg_steps: CG iterations per Levenberg-Marquardt step (default: the number of
              unknowns, where CG on the normal equations terminates exactly).
    workers:  split the views across this many Ray actors (``optical_models.fitting.parallel``);
              the scene is then a dict or XML path, the sensors dicts or indices, the model a name.
    address:  with ``workers``, the Ray cluster to run on (default: a local Ray).
    """
    import mitsuba as mi
    from optical_models.fitting.bridge import SceneRenderer
    from optical_models.fitting.views import load_views
    t_setup = time.perf_counter()
    if workers is not None:
        _check_portable(scene, sensors, model)
    described = (scene, sensors)
    scene, sensors = load_views(scene, sensors)
    if loss not in LOSSES:
        raise InputError("loss %r: not one of %s" % (loss, ", ".join(LOSSES)))
    if optimiser is not None and optimiser not in OPTIMISERS:
        raise InputError("optimiser %r: not one of %s" % (optimiser, ", ".join(OPTIMISERS)))
    if parameterisation not in PARAMETERISATIONS:
        raise InputError("parameterisation %r: not one of %s" % (parameterisation, ", ".join(PARAMETERISATIONS)))
    if not params:
        raise InputError("params: nothing to fit (name at least one parameter)")
    if not (max_steps >= 1):
        raise InputError("max_steps: %r is not a positive step count" % (max_steps,))
    integrator = differentiable_integrator(scene, model)
    arrays, names = load_targets(targets)
    target = _check_targets(arrays, sensors, names)
    if held_out is not None:
        held_sensor = load_views(scene, [held_out[0]])[1][0]
        (ho_arrays, ho_names) = load_targets([held_out[1]])
        ho_target = _check_targets(ho_arrays, [held_sensor], ["held-out " + ho_names[0]])
    keys = resolve_keys(mi.traverse(scene), list(params))
    renderer = SceneRenderer(scene, keys, sensors, integrator, spp)
    init = _initial_values(renderer, keys, list(params.values()))
    if target.shape[1:] != renderer.image_shape[1:]:
        raise InputError("%s: %d channels but the renders have %d"
                         % (names[0], target.shape[-1], renderer.image_shape[-1]))
    renderer.set(init)
    stochastic = is_monte_carlo(integrator)
    n_unknowns = sum(v.size for v in init.values())
    staged = tf_fit.applies(integrator, keys, renderer.image_shape[-1]) and loss == "l2" and not tv_weight
    if optimiser is None and staged and workers is None and not coarse_to_fine:
        optimiser = "tf"
    elif optimiser == "tf" and not (staged and workers is None):
        raise InputError("optimiser 'tf': fits one transfer function's tf.tau and tf.emission together under "
                         "%s (RGB, l2 loss, no TV, no workers)" % " or ".join(tf_fit.MODELS))
    if optimiser is None:
        optimiser = "adam" if stochastic else ("lm" if n_unknowns <= LM_MAX_PARAMS else "lbfgs")
    if cg_steps is None:
        cg_steps = int(min(n_unknowns, LM_MAX_PARAMS))
    if lm_solver is None:
        lm_solver = "cholesky" if n_unknowns <= LM_DENSE_MAX else "cg"
    elif lm_solver not in LM_SOLVERS:
        raise InputError("lm_solver %r: not one of %s" % (lm_solver, ", ".join(LM_SOLVERS)))
    if workers is None:
        views = contextlib.nullcontext(renderer)
    else:
        from optical_models.fitting.parallel import ViewPool
        order = list(mi.traverse(scene).keys())
        views = ViewPool(described[0], described[1] or list(range(len(sensors))), model, keys,
                         [order.index(k) for k in keys], target, spp, workers, address)
    with views as renderer:   # the same Run on either: SceneRenderer here, or the pool's actors
        renderer.fresh_seeds = stochastic and optimiser == "adam"
        renderer._next_seed = int(seed)
        setup_s = time.perf_counter() - t_setup
        if optimiser == "tf":
            run, values, levels = _staged_tf(renderer, target, keys, init, scene, max_steps, time_budget_s,
                                             progress, seed)
        else:
            run, values, levels = _levelled(renderer, target, keys, init, loss, parameterisation, tv_weight,
                                            time_budget_s, progress, optimiser, lm_solver, coarse_to_fine,
                                            render_full_grid, learning_rate, cg_steps, max_steps, stochastic)
        renderer.fresh_seeds = False
        images = _render_eval(renderer, values, eval_spp, seed)
        renders = renderer.renders
    result = FitResult(values=values, history=run.history,
                       initial_loss=run.history[0]["loss"] if run.history else float("nan"),
                       final_loss=run.loss_of_result(), optimiser=optimiser, stochastic=stochastic,
                       interrupted=run.interrupted, levels=[{k: list(s[k]) for k in keys} for s in levels],
                       timings={"setup_s": setup_s, "first_step_s": run.first_step_s,
                                "optimise_s": run.optimise_s, "renders": renders,
                                "steps": run.steps},
                       images=images, train_psnr=psnr(images, target))
    if held_out is not None:
        ho = SceneRenderer(scene, keys, [held_sensor], integrator, spp)
        image = _render_eval(ho, values, eval_spp, seed)
        result.held_out = {"psnr_db": psnr(image, ho_target), "rmse": rmse(image, ho_target)}
        result.held_out_image = image[0]
    return result


def _check_portable(scene, sensors, model):
    """Refuse, with ``workers``, what cannot be rebuilt in another process (loaded Mitsuba objects)."""
    if not isinstance(scene, (dict, str, os.PathLike)):
        raise InputError("workers: the scene must be a dict or an XML path (a loaded mi.Scene "
                         "cannot be sent to another process)")
    for i, s in enumerate(sensors or ()):
        if not isinstance(s, (dict, int, np.integer)) or isinstance(s, bool):
            raise InputError("workers: sensors[%d] must be a dict or an index into the scene's sensors "
                             "(a loaded mi.Sensor cannot be sent to another process)" % i)
    if model is not None and not isinstance(model, str):
        raise InputError("workers: model must be an integrator name (an integrator object cannot be sent)")


def _levelled(renderer, target, keys, init, loss, parameterisation, tv_weight, budget, progress, optimiser,
              lm_solver, coarse_to_fine, render_full_grid, learning_rate, cg_steps, max_steps, stochastic):
    """(run, values, levels): the grids' coarse-to-fine levels, one optimistix solver run each."""
    run = Run(renderer, target, keys, loss, parameterisation, tv_weight, budget, progress)
    run.dense = optimiser == "lm" and lm_solver in ("cholesky", "qr")
    levels = _levels(init, coarse_to_fine)
    rates = list(learning_rate) if isinstance(learning_rate, (list, tuple)) else [learning_rate] * len(levels)
    if len(rates) != len(levels):
        raise InputError("learning_rate: %d rates for %d coarse-to-fine levels (one per level, the full grid "
                         "last)" % (len(rates), len(levels)))
    run.render_shape = dict(levels[-1]) if render_full_grid else None
    values = {k: init[k] for k in keys}
    with catch_sigint(run):
        for li, shapes in enumerate(levels):
            values = {k: resample(values[k], shapes[k]) for k in keys}
            solver = make_solver(optimiser, rates[li], cg_steps, lm_solver)
            values = run.level(li, len(levels), values, solver, optimiser, max_steps, stochastic)
            if run.stop:
                break
    # at the final shapes (an interrupted coarse level is resampled up)
    return run, {k: resample(values[k], levels[-1][k]) for k in keys}, levels


def _staged_tf(renderer, target, keys, init, scene, max_steps, budget, progress, seed):
    """(run, values, levels): the staged transfer-function fit of ``tf_fit`` (its control-point levels)."""
    run = tf_fit.TFRun(renderer, target, keys, tf_fit.control_positions(scene, keys[0]), _diagonal(scene),
                       budget, progress, seed)
    with catch_sigint(run):
        values = run.fit(init, max_steps)
    return run, values, [{k: (n, init[k].shape[1]) for k in keys} for n in run.levels]


def _diagonal(scene):
    """Length of the scene's bounding-box diagonal (the scale search's optical depths are across it)."""
    bbox = scene.bbox()
    return float(np.linalg.norm(np.asarray(bbox.max) - np.asarray(bbox.min)))


def is_monte_carlo(integrator):
    """False for the project's deterministic ray marchers (jitter off), True otherwise.

    A deterministic model still draws pixel positions from the seed; with one
    fixed seed its loss is a smooth deterministic function (LBFGS, LM).
    """
    names = [c.__name__ for c in type(integrator).__mro__]
    return not ("DVRIntegrator" in names and not getattr(integrator, "jitter", False))


def _render_eval(renderer, values, spp, seed):
    old, renderer.spp = renderer.spp, int(spp or renderer.spp)
    try:
        return renderer.render(values, seed)
    finally:
        renderer.spp = old


def _initial_values(renderer, keys, given):
    current = renderer.values()
    out = {}
    for k, v in zip(keys, given):
        cur = current[k]
        if v is None:
            out[k] = cur
            continue
        a = np.asarray(v, np.float32)
        if a.ndim == 0:
            a = np.full(cur.shape, a, np.float32)
        elif cur.ndim == 4 and a.ndim == 3:
            a = a[..., None]
        if cur.ndim == 4 and (a.ndim != 4 or a.shape[3] != cur.shape[3]) or cur.ndim != 4 and a.size != cur.size:
            raise InputError("parameter %r: initial value of shape %s does not fit its shape %s"
                             % (k, a.shape, cur.shape))
        if not np.all(np.isfinite(a)):
            raise InputError("parameter %r: initial value has non-finite entries" % k)
        out[k] = a.reshape(cur.shape) if cur.ndim != 4 else a
    return out


def _levels(init, coarse_to_fine):
    per_key = {k: _level_shapes(v.shape, coarse_to_fine) for k, v in init.items()}
    n = max(len(s) for s in per_key.values())
    return [{k: s[max(0, len(s) - n + i)] for k, s in per_key.items()} for i in range(n)]
