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
Jacobian (one forward-mode render per unknown) and a QR solve up to
LM_DENSE_MAX unknowns, matrix-free normal-equations CG above. Grids may be
fitted coarse to fine (``dr.resample`` between levels). Steps run one by one, so a
progress bar shows the loss and Ctrl-C stops with the best result so far.
"""
import dataclasses
import functools
import json
import os
import pathlib
import signal
import time

import numpy as np

from optical_models.errors import InputError

OPTIMISERS = ("lbfgs", "adam", "lm")
PARAMETERISATIONS = ("log", "softplus")
LOSSES = ("l2", "l1")
LM_MAX_PARAMS = 256          # default to Levenberg-Marquardt up to this many unknowns
LM_DENSE_MAX = 64            # up to this many: dense Jacobian (n forward renders) + QR, else normal CG
LM_SOLVERS = ("qr", "cg")
ALIASES = {"sigma_t": (".sigma_t.data", ".sigma_t.value.value", ".sigma_t"),
           "albedo": (".albedo.data", ".albedo.value.value", ".albedo"),
           "emission": (".emission.data", ".emission.value.value", ".emission"),
           "g": (".phase_function.g",),
           "tf.tau": (".transfer_function.tau",), "tf.albedo": (".transfer_function.albedo",),
           "tf.emission": (".transfer_function.emission",)}
_TINY = 1e-6
HUTCHINSON_PROBES = 4        # random probes estimating the Jacobian's column norms (LM scaling)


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


def _kind(key):
    if key.endswith(".g"):
        return "tanh"
    return "logit" if "albedo" in key else "positive"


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


def _load_targets(targets):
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


def _integrator(scene, model):
    from optical_models.app.render import make_integrator
    integrator = make_integrator(model) if isinstance(model, str) else (model or scene.integrator())
    # Mitsuba's Python AD integrators (path replay) derive from ADIntegrator; the class is
    # matched by name since mitsuba.ad and mitsuba.python.ad load the module twice
    if not any(c.__name__ == "ADIntegrator" for c in type(integrator).__mro__):
        name = model if isinstance(model, str) else integrator.to_string().split("[")[0].strip()
        raise InputError("integrator %r is not differentiable (use a dvr_* model or prbvolpath)" % name)
    return integrator


# -- parameterisation ----------------------------------------------------------------------
def _forward(kind, z, positive):
    import jax
    import jax.numpy as jnp
    if kind == "tanh":
        return jnp.tanh(z)
    if kind == "logit":
        return jax.nn.sigmoid(z)
    return jnp.exp(z) if positive == "log" else jax.nn.softplus(z)


def _inverse(kind, x, positive):
    x = np.asarray(x, np.float64)
    if kind == "tanh":
        return np.arctanh(np.clip(x, -1 + 1e-4, 1 - 1e-4)).astype(np.float32)
    if kind == "logit":
        x = np.clip(x, 1e-4, 1 - 1e-4)
        return np.log(x / (1 - x)).astype(np.float32)
    x = np.maximum(x, _TINY)
    z = np.log(x) if positive == "log" else x + np.log(-np.expm1(-x))
    return z.astype(np.float32)


def total_variation(x, eps=1e-3):
    """Smoothed isotropic TV of a [z, y, x, C] grid: mean sqrt(|grad x|^2 + eps^2)."""
    import jax.numpy as jnp
    dz, dy, dx = (jnp.diff(x, axis=a)[tuple(slice(0, n - 1) for n in x.shape[:3])]
                  for a in range(3))
    return jnp.mean(jnp.sqrt(dx ** 2 + dy ** 2 + dz ** 2 + eps ** 2))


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
        cg_steps=None, eval_spp=None, lm_solver=None, render_full_grid=False):
    """Fit scene parameters so that renders from ``sensors`` match ``targets``.

    scene:    ``mi.Scene`` or a scene dict.
    targets:  one image per sensor (arrays [h, w, C] or EXR/PNG paths).
    sensors:  list of ``mi.Sensor`` (default: the scene's sensors).
    params:   {name or key: initial value or None}; names may be aliases
              (sigma_t, albedo, emission, g, tf.tau, tf.albedo, tf.emission).
              A scalar initial value fills the parameter's current shape.
    model:    integrator name or object (default: the scene's integrator).
    optimiser: 'lbfgs' | 'adam' | 'lm'; None picks adam for Monte Carlo
              renders, lm for <= LM_MAX_PARAMS unknowns, else lbfgs.
    coarse_to_fine: grid resolutions (largest axis) fitted before the full one.
    max_steps: solver steps per level; time_budget_s caps the whole fit.
    held_out: (sensor, target image) scored after the fit (PSNR, RMSE).
    lm_solver: Levenberg-Marquardt's linear solve: 'qr' (the dense Jacobian, one
              forward-mode render per unknown, solved exactly) or 'cg' (matrix-free
              CG on the normal equations); default qr up to LM_DENSE_MAX unknowns.
    render_full_grid: coarse-to-fine levels are upsampled (linearly, in JAX) to the
              full grid before rendering, so the scene's grids keep one resolution
              (for media that cannot change it, e.g. the dvr medium's majorant under
              dvr_multiple_mc); default False renders each level at its own resolution.
    cg_steps: CG iterations per Levenberg-Marquardt step (default: the number of
              unknowns, where CG on the normal equations terminates exactly).
    """
    import mitsuba as mi
    from optical_models.fitting.bridge import SceneRenderer
    t_setup = time.perf_counter()
    if isinstance(scene, dict):
        scene = mi.load_dict(scene)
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
    integrator = _integrator(scene, model)
    sensors = list(sensors) if sensors is not None else list(scene.sensors())
    arrays, names = _load_targets(targets)
    target = _check_targets(arrays, sensors, names)
    if held_out is not None:
        (ho_arrays, ho_names) = _load_targets([held_out[1]])
        ho_target = _check_targets(ho_arrays, [held_out[0]], ["held-out " + ho_names[0]])
    keys = resolve_keys(mi.traverse(scene), list(params))
    renderer = SceneRenderer(scene, keys, sensors, integrator, spp)
    init = _initial_values(renderer, keys, list(params.values()))
    if target.shape[1:] != renderer.image_shape[1:]:
        raise InputError("%s: %d channels but the renders have %d"
                         % (names[0], target.shape[-1], renderer.image_shape[-1]))
    renderer.set(init)
    stochastic = is_monte_carlo(integrator)
    n_unknowns = sum(v.size for v in init.values())
    if optimiser is None:
        optimiser = "adam" if stochastic else ("lm" if n_unknowns <= LM_MAX_PARAMS else "lbfgs")
    if cg_steps is None:
        cg_steps = int(min(n_unknowns, LM_MAX_PARAMS))
    if lm_solver is None:
        lm_solver = "qr" if n_unknowns <= LM_DENSE_MAX else "cg"
    elif lm_solver not in LM_SOLVERS:
        raise InputError("lm_solver %r: not one of %s" % (lm_solver, ", ".join(LM_SOLVERS)))
    renderer.fresh_seeds = stochastic and optimiser == "adam"
    renderer._next_seed = int(seed)

    run = _Run(renderer, target, keys, loss, parameterisation, tv_weight, time_budget_s, progress)
    run.dense = optimiser == "lm" and lm_solver == "qr"
    levels = _levels(init, coarse_to_fine)
    run.render_shape = dict(levels[-1]) if render_full_grid else None
    values = {k: init[k] for k in keys}
    setup_s = time.perf_counter() - t_setup
    with _catch_sigint(run):
        for li, shapes in enumerate(levels):
            values = {k: resample(values[k], shapes[k]) for k in keys}
            solver = _solver(optimiser, learning_rate, cg_steps, lm_solver)
            values = run.level(li, len(levels), values, solver, optimiser, max_steps, stochastic)
            if run.stop:
                break
    # at the final shapes (an interrupted coarse level is resampled up)
    values = {k: resample(values[k], levels[-1][k]) for k in keys}
    renderer.fresh_seeds = False
    images = _render_eval(renderer, values, eval_spp, seed)
    from optical_models.app.compare import psnr, rmse
    result = FitResult(values=values, history=run.history,
                       initial_loss=run.history[0]["loss"] if run.history else float("nan"),
                       final_loss=run.loss_of_result(), optimiser=optimiser, stochastic=stochastic,
                       interrupted=run.interrupted, levels=[{k: list(s[k]) for k in keys} for s in levels],
                       timings={"setup_s": setup_s, "first_step_s": run.first_step_s,
                                "optimise_s": run.optimise_s, "renders": renderer.renders,
                                "steps": run.steps},
                       images=images, train_psnr=psnr(images, target))
    if held_out is not None:
        ho = SceneRenderer(scene, keys, [held_out[0]], integrator, spp)
        image = _render_eval(ho, values, eval_spp, seed)
        result.held_out = {"psnr_db": psnr(image, ho_target), "rmse": rmse(image, ho_target)}
        result.held_out_image = image[0]
    return result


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


def _solver(optimiser, learning_rate, cg_steps, lm_solver="cg"):
    import lineax as lx
    import optax
    import optimistix as optx
    if optimiser == "adam":
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=0.0, atol=0.0)
    if optimiser == "lm" and lm_solver == "qr":
        return optx.LevenbergMarquardt(rtol=1e-9, atol=1e-12, linear_solver=lx.QR())
    if optimiser == "lm":
        return optx.LevenbergMarquardt(rtol=1e-9, atol=1e-12,
                                       linear_solver=lx.Normal(lx.CG(rtol=1e-8, atol=1e-14, max_steps=cg_steps)))
    return optx.LBFGS(rtol=1e-7, atol=1e-10)


class _Run:
    """One fit's state across levels: the objective, the history and the best point so far."""

    def __init__(self, renderer, target, keys, loss, positive, tv_weight, budget, progress):
        self.renderer, self.keys, self.loss, self.positive = renderer, keys, loss, positive
        self.target, self.tv_weight, self.budget, self.progress = target, float(tv_weight), budget, progress
        self.kinds = {k: _kind(k) for k in keys}
        self.history, self.best, self.last = [], None, None
        self.stop = self.interrupted = False
        self.first_step_s, self.optimise_s, self.steps = None, 0.0, 0
        self.t0, self.level_index, self.scale, self.unit = time.perf_counter(), 0, 1.0, None
        self.dense, self.render_shape = False, None

    def _physical(self, y):
        """Physical float32 values of the solver's unknowns y (y = z * unit, z unconstrained)."""
        import jax.numpy as jnp
        z = {k: y[k] / self.unit[k] for k in self.keys} if self.unit else y
        return {k: _forward(self.kinds[k], z[k], self.positive).astype(jnp.float32) for k in self.keys}

    def _record(self, loss, mse, x):
        entry = {"evaluation": len(self.history), "level": self.level_index, "loss": float(loss),
                 "data_loss": float(mse), "time_s": time.perf_counter() - self.t0}
        self.history.append(entry)
        x = {k: np.asarray(v) for k, v in x.items()}
        self.last = (entry["loss"], x)
        if self.best is None or entry["loss"] < self.best[0] or self.best[2] != self.level_index:
            self.best = (entry["loss"], x, self.level_index)

    def _terms(self, z, render):
        import jax
        import jax.numpy as jnp
        x = self._physical(z)
        shown = x if not self.render_shape else {
            k: v if v.shape == tuple(self.render_shape[k]) else
            jax.image.resize(v, tuple(self.render_shape[k]), "linear") for k, v in x.items()}
        diff = render(shown) - self.target
        grids = [x[k] for k in self.keys if x[k].ndim == 4]
        return x, diff, grids, jax, jnp

    def objective(self, z, args):
        x, diff, grids, jax, jnp = self._terms(z, args)
        data = jnp.mean(diff ** 2) if self.loss == "l2" else jnp.mean(jnp.abs(diff))
        tv = sum((total_variation(g) for g in grids), jnp.float32(0)) if self.tv_weight else jnp.float32(0)
        total = data + self.tv_weight * tv
        jax.debug.callback(self._record, total, data, x)
        return total * self.scale, None

    def residuals(self, z, args):
        x, diff, grids, jax, jnp = self._terms(z, args)
        parts = [diff.ravel() / np.sqrt(diff.size)]
        if self.tv_weight:
            for g in grids:
                d = [jnp.diff(g, axis=a)[tuple(slice(0, n - 1) for n in g.shape[:3])] for a in range(3)]
                tv_r = jnp.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2 + 1e-6).ravel()
                parts.append(jnp.sqrt(self.tv_weight / tv_r.size) * jnp.sqrt(tv_r))
        r = jnp.concatenate(parts).astype(jax.tree_util.tree_leaves(z)[0].dtype)
        data = jnp.mean(diff ** 2)
        jax.debug.callback(self._record, jnp.sum(r ** 2), data, x)
        return r * np.sqrt(self.scale), None

    def level(self, li, n_levels, values, solver, optimiser, max_steps, stochastic):
        """Run ``solver`` from ``values`` for up to ``max_steps``; returns the level's result.

        Levenberg-Marquardt runs in float64 (renders stay float32; the normal equations
        J^T J + lambda I accumulate in float64) on unknowns scaled by the Jacobian's
        column norms (Marquardt's scaling, estimated with Hutchinson probes), so that
        CG sees a unit diagonal and the damping acts alike on every parameter.
        """
        import jax
        if optimiser != "lm":
            return self._level(li, n_levels, values, solver, optimiser, max_steps, stochastic)
        with jax.enable_x64(True):
            return self._level(li, n_levels, values, solver, optimiser, max_steps, stochastic)

    def _column_norms(self, z, render, probes=HUTCHINSON_PROBES):
        """sqrt(diag(J^T J)) of the residuals at z: E[(J^T w)^2] over Rademacher w."""
        import jax
        import jax.numpy as jnp
        r, pullback = jax.vjp(lambda y: self.residuals(y, render)[0], z)
        rng = np.random.default_rng(12345)
        acc = {k: 0.0 for k in self.keys}
        for _ in range(probes):
            w = jnp.asarray(rng.choice([-1.0, 1.0], r.shape), r.dtype)
            (g,) = pullback(w)
            acc = {k: acc[k] + np.asarray(g[k], np.float64) ** 2 for k in self.keys}
        d = {k: np.sqrt(acc[k] / probes) for k in self.keys}
        peak = max(float(v.max()) for v in d.values())
        return {k: np.maximum(v, 1e-3 * peak if peak > 0 else 1.0) for k, v in d.items()}

    def _level(self, li, n_levels, values, solver, optimiser, max_steps, stochastic):
        import equinox as eqx
        import jax
        import jax.numpy as jnp
        self.level_index = li
        render = self.renderer.jax_function(dense=self.dense)
        fn = self.residuals if optimiser == "lm" else self.objective
        dtype = jnp.float64 if optimiser == "lm" else jnp.float32
        z = {k: jnp.asarray(_inverse(self.kinds[k], values[k], self.positive), dtype) for k in self.keys}
        tags, options = frozenset(), {}
        self.scale, self.unit = 1.0, None
        if optimiser == "lm":
            # a dense Jacobian makes probes free: take enough for near-exact norms
            unit = self._column_norms(z, render, 256 if self.dense else HUTCHINSON_PROBES)
            self.unit = {k: jnp.asarray(v, dtype) for k, v in unit.items()}
            z = {k: z[k] * self.unit[k] for k in self.keys}
        elif optimiser == "lbfgs":
            # L-BFGS starts from the identity Hessian: scale the loss so that a first
            # step changes the unconstrained parameters by at most ~1
            g = jax.grad(lambda y: self.objective(y, render)[0])(z)
            peak = max(float(jnp.max(jnp.abs(v))) for v in g.values())
            self.scale = 1.0 / peak if peak > 0 else 1.0
        f_struct = jax.eval_shape(lambda y: fn(y, render)[0], z)
        state = solver.init(fn, z, render, options, f_struct, None, tags)
        step = eqx.filter_jit(functools.partial(solver.step, fn=fn, args=render, options=options, tags=tags))
        terminate = eqx.filter_jit(functools.partial(solver.terminate, fn=fn, args=render,
                                                     options=options, tags=tags))
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=max_steps, unit="step", leave=False,
                       desc="fit %s level %d/%d" % (optimiser, li + 1, n_levels))
        deadline = None
        if self.budget:
            remaining = self.budget - (time.perf_counter() - self.t0)
            deadline = time.perf_counter() + remaining / (n_levels - li)
        try:
            for _ in range(int(max_steps)):
                t = time.perf_counter()
                z, state, _ = step(y=z, state=state)
                jax.block_until_ready(z)
                dt = time.perf_counter() - t
                self.first_step_s = dt if self.first_step_s is None else self.first_step_s
                self.optimise_s += dt
                self.steps += 1
                if bar:
                    bar.update(1)
                    bar.set_postfix(loss="%.4g" % self.best[0] if self.best else "-")
                done, _ = terminate(y=z, state=state)
                if self.stop or bool(done) or (deadline and time.perf_counter() > deadline):
                    break
        finally:
            if bar:
                bar.close()
        if stochastic and optimiser == "adam":
            return {k: np.asarray(v) for k, v in self._physical(z).items()}
        return dict(self.best[1]) if self.best and self.best[2] == li else values

    def loss_of_result(self):
        level = [h["loss"] for h in self.history if h["level"] == self.level_index]
        return float(min(level)) if level else float("nan")


class _catch_sigint:
    """Ctrl-C sets ``run.stop`` (the current step finishes, the best result is kept)."""

    def __init__(self, run):
        self.run = run

    def __enter__(self):
        def handler(signum, frame):
            self.run.stop = self.run.interrupted = True
        try:
            self.old = signal.signal(signal.SIGINT, handler)
        except ValueError:   # not the main thread
            self.old = None

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)


# -- views ------------------------------------------------------------------------------------
def orbit_views(n, elevation_deg=25.0, azimuth0_deg=0.0):
    """``n`` view directions evenly spaced in azimuth around +y at one elevation."""
    az = np.radians(azimuth0_deg + 360.0 * np.arange(n) / n)
    el = np.radians(elevation_deg)
    return np.stack([np.cos(el) * np.sin(az), np.full(n, np.sin(el)), np.cos(el) * np.cos(az)], axis=1)


def held_out_view(n):
    """The held-out direction for an orbit of ``n``: between two training views, higher up."""
    return orbit_views(1, elevation_deg=50.0, azimuth0_deg=180.0 / max(n, 1))[0]


def orbit_sensors(vol, views, width, height, spp=16):
    """Perspective sensors framing ``vol``'s bounding box from each direction in ``views``."""
    import mitsuba as mi
    from optical_models.app.scene import DEFAULT_FOV, orbit_origin
    lo, hi = (np.asarray(b, float) for b in vol.bbox)
    center, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    sensors = []
    for v in np.atleast_2d(views):
        origin = orbit_origin(center, radius, v)
        up = [0, 0, 1] if abs(v[1]) > 0.99 * np.linalg.norm(v) else [0, 1, 0]
        sensors.append(mi.load_dict({
            "type": "perspective", "fov": DEFAULT_FOV,
            "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(), target=center.tolist(), up=up),
            "sampler": {"type": "independent", "sample_count": int(spp)},
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"}}))
    return sensors


def render_views(scene, sensors, integrator=None, spp=None, seed=0):
    """Render ``scene`` from each sensor: numpy [N, h, w, C] (targets of a known volume)."""
    import drjit as dr
    integrator = integrator or scene.integrator()
    with dr.suspend_grad():
        return np.stack([np.array(integrator.render(scene, s, seed=seed + i, spp=int(spp or 0)), np.float32)
                         for i, s in enumerate(sensors)])


# -- command line -------------------------------------------------------------------------------
def add_fit_parser(subparsers):
    """Add the ``fit`` subcommand (``func=cmd_fit``) to an argparse ``subparsers``."""
    f = subparsers.add_parser("fit", help="fit extinction, albedo, emission or a transfer function to images")
    f.add_argument("scene", nargs="?", help="Mitsuba scene XML (its sensors view the targets)")
    f.add_argument("--volume", help="volume file: fit inside a generated scene, seen by an orbit of views")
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
    f.add_argument("--optimiser", choices=OPTIMISERS, help="default: adam for Monte Carlo models, "
                                                           "lm for few unknowns, else lbfgs")
    f.add_argument("--lm-solver", choices=LM_SOLVERS, help="Levenberg-Marquardt's linear solve: qr (dense "
                                                           "Jacobian) or cg (matrix-free); default qr up to "
                                                           "%d unknowns" % LM_DENSE_MAX)
    f.add_argument("--parameterisation", choices=PARAMETERISATIONS, default="log")
    f.add_argument("--loss", choices=LOSSES, default="l2")
    f.add_argument("--coarse-to-fine", type=int, nargs="+", metavar="RES", help="grid resolutions fitted first")
    f.add_argument("--tv-weight", type=float, default=0.0)
    f.add_argument("--steps", type=int, default=50, help="solver steps per level")
    f.add_argument("--time-budget", type=float, default=None, metavar="S")
    f.add_argument("--lr", type=float, default=0.05, help="Adam learning rate")
    f.add_argument("--spp", type=int, default=4)
    f.add_argument("--render-targets", type=int, metavar="N",
                   help="with --volume: render it as given from an orbit of N views (+ the held-out one) "
                        "into --out as target_XX.exr and held_out.exr, and stop")
    f.add_argument("--size", type=int, default=64, help="image size of --render-targets views")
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
    """(scene, training sensors, held-out sensor or None, volume or None, TF or None)."""
    import mitsuba as mi
    from optical_models.app.render import load_scene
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
        return scene, sensors[:n], sensors[n] if args.held_out else None, None, None
    from optical_models.physics.transfer import TransferFunction
    from optical_models.io.volumes import load_volume
    vol = load_volume(args.volume)
    tf = TransferFunction.from_json(args.transfer_function) if args.transfer_function else None
    model = args.model or "dvr_emission_absorption"
    from optical_models.app.render import check_integrator
    check_integrator(model)
    ip = {"max_depth": -1} if model == "dvr_multiple_mc" else None
    scene = mi.load_dict(scene_for_volume(vol, transfer_function=tf, model=model,
                                          width=8, height=8, spp=args.spp, integrator_params=ip))
    from optical_models.io.imageio import read_image
    if args.render_targets:
        n, width, height = args.render_targets, args.size, args.size
    else:
        height, width = read_image(args.targets[0]).shape[:2]
    sensors = orbit_sensors(vol, orbit_views(n), width, height, args.spp)
    held = orbit_sensors(vol, held_out_view(n), width, height, args.spp)[0]
    return scene, sensors, held if (args.held_out or args.render_targets) else None, vol, tf


def cmd_fit(args):
    """The ``optical-models fit`` command; returns the exit code."""
    from optical_models.io import imageio
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError("%s: --out is a file, not a folder" % out)
    init = _parse_init(args.init)
    unknown = set(init) - set(args.fit)
    if unknown:
        raise InputError("--init %s: not one of the fitted parameters (%s)" % (sorted(unknown)[0], " ".join(args.fit)))
    scene, sensors, held, vol, tf = _cli_scene(args)
    out.mkdir(parents=True, exist_ok=True)
    model = args.model if args.scene else (args.model or "dvr_emission_absorption")
    if args.render_targets:
        from optical_models.app.render import make_integrator
        integrator = make_integrator(model) if model else None
        images = render_views(scene, sensors + ([held] if held else []), integrator, args.spp)
        for i, image in enumerate(images[:len(sensors)]):
            imageio.write_image(out / ("target_%02d.exr" % i), image)
        if held:
            imageio.write_image(out / "held_out.exr", images[-1])
        print("wrote %d target views%s to %s" % (len(sensors), " + held_out.exr" if held else "", out))
        return 0
    result = fit(scene, args.targets, sensors, params={name: init.get(name) for name in args.fit},
                 model=model, loss=args.loss, optimiser=args.optimiser, parameterisation=args.parameterisation,
                 coarse_to_fine=args.coarse_to_fine, tv_weight=args.tv_weight, max_steps=args.steps,
                 spp=args.spp, learning_rate=args.lr, held_out=(held, args.held_out) if held else None,
                 time_budget_s=args.time_budget, progress=not args.quiet, lm_solver=args.lm_solver)
    write_outputs(out, result, scene, vol, tf, args.targets)
    score = (", held-out PSNR %.2f dB" % result.held_out["psnr_db"]) if result.held_out else ""
    print("%s: loss %.4g -> %.4g in %d steps (%s, %.1f s), training PSNR %.2f dB%s; wrote %s"
          % ("interrupted" if result.interrupted else "fit", result.initial_loss, result.final_loss,
             result.timings["steps"], result.optimiser, result.timings["optimise_s"], result.train_psnr,
             score, out))
    return 130 if result.interrupted else 0


def write_outputs(out, result, scene, vol, tf, target_paths):
    """Fitted grids (.vol), TF JSON, fit.json, loss.png and fitted-vs-target renders in ``out``."""
    from optical_models.io import imageio
    from optical_models.io.files import atomic_write_text
    from optical_models.io.volumes import Volume, save_volume
    from optical_models.physics.transfer import TransferFunction
    lo, hi = (vol.bbox if vol is not None else (np.asarray(scene.bbox().min), np.asarray(scene.bbox().max)))
    scalars, written = {}, []
    for key, value in result.values.items():
        if value.ndim == 4:
            name = "fitted_%s.vol" % key.split(".")[-2 if key.endswith(".data") else -1]
            spacing = (np.asarray(hi) - np.asarray(lo)) / np.asarray(value.shape[2::-1])
            save_volume(out / name, Volume(value, spacing=tuple(spacing), origin=tuple(lo)))
            written.append(name)
        else:
            scalars[key] = value.tolist()
    tf_keys = {k.rsplit(".", 1)[1]: v for k, v in result.values.items() if ".transfer_function." in k}
    if tf is not None and tf_keys:
        vals = dict(tf.values(), **tf_keys)
        TransferFunction(tf.x, vals["tau"], vals["albedo"], vals["emission"], tf.field_range,
                         name=tf.name + "_fitted").to_json(out / "transfer_function.json")
        written.append("transfer_function.json")
    summary = {"optimiser": result.optimiser, "stochastic": result.stochastic, "interrupted": result.interrupted,
               "initial_loss": result.initial_loss, "final_loss": result.final_loss,
               "train_psnr_db": result.train_psnr, "held_out": result.held_out, "timings": result.timings,
               "levels": result.levels, "values": scalars, "files": written}
    atomic_write_text(out / "fit.json", json.dumps(summary, indent=1))
    atomic_write_text(out / "loss.json", json.dumps(result.history, indent=0))
    _loss_plot(out / "loss.png", result.history)
    targets, _ = _load_targets(target_paths)
    for i, (fitted, target) in enumerate(zip(result.images, targets)):
        imageio.write_image(out / ("fit_vs_target_%02d.png" % i),
                            np.concatenate([fitted, np.asarray(target)[..., :fitted.shape[-1]]], axis=1))
    if result.held_out_image is not None:
        imageio.write_image(out / "held_out_fitted.png", result.held_out_image)


def _loss_plot(path, history):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    loss = [max(h["loss"], 1e-30) for h in history]
    ax.semilogy(range(len(loss)), loss, lw=1)
    for i in range(1, len(history)):
        if history[i]["level"] != history[i - 1]["level"]:
            ax.axvline(i, color="grey", ls=":", lw=0.8)
    ax.set_xlabel("loss evaluation")
    ax.set_ylabel("loss")
    ax.set_title("fit loss (dotted: coarse-to-fine levels)")
    fig.tight_layout()
    from optical_models.io.imageio import save_figure
    save_figure(fig, path)
