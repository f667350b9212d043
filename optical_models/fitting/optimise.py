"""The optimiser core of ``fit``: the objective, its parameterisation and one solver run per level.

Unknowns are unconstrained: positive grids (tau, C) through exp (``log``) or softplus, albedo
through the logistic function, HG g through tanh. The objective is

    L(theta) = 1/(N P) sum_k sum_pixels rho(I_k(theta) - T_k) + lambda TV(theta)

(``Run.objective``); Levenberg-Marquardt minimises the same sum of squares written as
residuals (``Run.residuals``). ``Run.level`` runs an optimistix solver step by step (a progress
bar, a time budget, Ctrl-C through ``catch_sigint``) and keeps the best point of the level.
"""
import contextlib
import functools
import signal
import time

import numpy as np

_TINY = 1e-6
HUTCHINSON_PROBES = 4        # random probes estimating the Jacobian's column norms (LM scaling)
_STEP_HOOKS = []


@contextlib.contextmanager
def step_hook(fn):
    """Call ``fn(seconds)`` after every solver step of every ``Run`` inside the block
    (how ``benchmarks/fit_gn.py`` times and counts single steps of ``fit()``)."""
    _STEP_HOOKS.append(fn)
    try:
        yield fn
    finally:
        _STEP_HOOKS.remove(fn)


def parameter_kind(key):
    """How a traversal key is kept in range: tanh (HG g), logit (albedo) or positive."""
    if key.endswith(".g"):
        return "tanh"
    return "logit" if "albedo" in key else "positive"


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


def make_solver(optimiser, learning_rate, cg_steps, lm_solver="cg"):
    """The optimistix solver; ``lm_solver``: 'cholesky' (dense, ``normal_cholesky``), 'qr' (dense,
    lineax's QR), 'cg' (``normal_cg``: CGLS, ``cg_steps`` iterations at most) or 'lineax-cg'
    (lineax's Normal(CG), one product pair more per solve)."""
    import lineax as lx
    import optax
    import optimistix as optx
    if optimiser == "adam":
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol=0.0, atol=0.0)
    if optimiser == "lm" and lm_solver == "qr":
        return optx.LevenbergMarquardt(rtol=1e-9, atol=1e-12, linear_solver=lx.QR())
    if optimiser == "lm" and lm_solver == "cholesky":
        return optx.LevenbergMarquardt(rtol=1e-9, atol=1e-12, linear_solver=normal_cholesky())
    if optimiser == "lm" and lm_solver == "lineax-cg":
        return optx.LevenbergMarquardt(rtol=1e-9, atol=1e-12,
                                       linear_solver=lx.Normal(lx.CG(rtol=1e-8, atol=1e-14, max_steps=cg_steps)))
    if optimiser == "lm":
        return optx.LevenbergMarquardt(rtol=1e-9, atol=1e-12, linear_solver=normal_cg(cg_steps))
    return optx.LBFGS(rtol=1e-7, atol=1e-10)


def normal_cholesky():
    """A lineax solver for a dense least-squares problem min |A x - b|: A materialised (n columns),
    then A^T A x = A^T b by Cholesky, in A's dtype (float64 under Levenberg-Marquardt, whose damping
    keeps A^T A = J^T J + lambda I positive definite). It squares A's condition number, which the
    Marquardt-scaled, damped float64 system affords (J itself is float32-accurate), and it avoids
    LAPACK's QR of the tall [m + n, n] matrix: on 2 cores that QR's OpenBLAS threads spun against
    Dr.Jit's and the other processes, 0.2-2.5 s per 36-unknown step for a 0.05 s Jacobian
    (``benchmarks/fit_gn.py``). Full rank is assumed (a damped system is)."""
    import lineax as lx
    return lx.Normal(lx.Cholesky())


def normal_cg(max_steps, rtol=1e-8):
    """A lineax solver: CG on the normal equations A^T A x = A^T b run on A itself (CGLS).

    From x0 = 0: s = A^T b, then per iteration q = A p, x += alpha p, r -= alpha q and, unless it
    is the last, s = A^T r: k iterations cost k products A p (J v: one forward-mode pass) and k
    products A^T r (J^T w: one reverse-mode pass); lineax's Normal(CG) spends one more pair on
    A^T A x0. It stops after ``max_steps`` or once |A^T r| <= rtol |A^T b|. A truncated solve is
    an inexact Gauss-Newton step (Steihaug: the first iterate is the Cauchy step, each next one
    lowers the model) and is returned as a success. In exact arithmetic it is Normal(CG)'s x_k.
    """
    return _normal_cg_class()(max_steps=int(max_steps), rtol=float(rtol))


@functools.lru_cache(maxsize=None)
def _normal_cg_class():
    """``normal_cg``'s solver class, made once (lineax and JAX are imported lazily)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import lineax as lx
    tree = jax.tree_util

    def dot(a, b):
        return sum(jnp.vdot(u, v) for u, v in zip(tree.tree_leaves(a), tree.tree_leaves(b)))

    def axpy(alpha, a, b):
        return tree.tree_map(lambda u, v: alpha * u + v, a, b)

    class NormalCG(lx.AbstractLinearSolver):
        max_steps: int = eqx.field(static=True)
        rtol: float = eqx.field(static=True)

        def init(self, operator, options):
            return operator

        def compute(self, state, vector, options):
            A, max_steps, rtol = state, self.max_steps, self.rtol
            s = A.transpose().mv(vector)
            g0 = dot(s, s)
            x = tree.tree_map(jnp.zeros_like, s)

            def cond(c):
                _, _, _, g, k = c
                return (k < max_steps) & (g > rtol ** 2 * g0) & (g > 0)

            def body(c):
                x, r, p, g, k = c
                q = A.mv(p)
                qq = dot(q, q)
                alpha = jnp.where(qq > 0, g / jnp.where(qq > 0, qq, 1), 0)
                x, r, k = axpy(alpha, p, x), axpy(-alpha, q, r), k + 1
                s = jax.lax.cond(k < max_steps, lambda r: A.transpose().mv(r),
                                 lambda r: tree.tree_map(jnp.zeros_like, x), r)
                g_next = dot(s, s)
                return x, r, axpy(g_next / g, p, s), g_next, k

            x, _, _, _, k = jax.lax.while_loop(cond, body, (x, vector, s, g0, jnp.asarray(0)))
            return x, lx.RESULTS.successful, {"num_steps": k, "max_steps": max_steps}

        def transpose(self, state, options):
            return state.transpose(), options

        def conj(self, state, options):
            return lx.conj(state), options

        def assume_full_rank(self):
            return False

    return NormalCG


class Run:
    """One fit's state across levels: the objective, the history and the best point so far."""

    def __init__(self, renderer, target, keys, loss, positive, tv_weight, budget, progress):
        self.renderer, self.keys, self.loss, self.positive = renderer, keys, loss, positive
        self.target, self.tv_weight, self.budget, self.progress = target, float(tv_weight), budget, progress
        self.kinds = {k: parameter_kind(k) for k in keys}
        self.history, self.best, self.last = [], None, None
        self.stop = self.interrupted = False
        self.first_step_s, self.optimise_s, self.steps = None, 0.0, 0
        self.t0, self.level_index, self.scale, self.unit = time.perf_counter(), 0, 1.0, None
        self.dense, self.render_shape, self.pooled = False, None, False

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

    def _shown(self, x):
        """The physical values as rendered (upsampled to ``render_shape`` if set)."""
        import jax
        return x if not self.render_shape else {
            k: v if v.shape == tuple(self.render_shape[k]) else
            jax.image.resize(v, tuple(self.render_shape[k]), "linear") for k, v in x.items()}

    def _terms(self, z, render):
        import jax
        import jax.numpy as jnp
        x = self._physical(z)
        diff = render(self._shown(x)) - self.target
        grids = [x[k] for k in self.keys if x[k].ndim == 4]
        return x, diff, grids, jax, jnp

    def objective(self, z, args):
        """The loss; ``args`` renders images, or (``pooled``) is the data term itself (``parallel``)."""
        import jax
        import jax.numpy as jnp
        x = self._physical(z)
        grids = [x[k] for k in self.keys if x[k].ndim == 4]
        if self.pooled:
            data = args(self._shown(x))
        else:
            diff = args(self._shown(x)) - self.target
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

    def _column_norms(self, z, render):
        """sqrt(diag(J^T J)) of the residuals at z: exact from the dense Jacobian (``dense``), else
        E[(J^T w)^2] over HUTCHINSON_PROBES Rademacher w."""
        import jax
        import jax.numpy as jnp
        residuals = lambda y: self.residuals(y, render)[0]
        if self.dense:      # one linearisation, every column
            jac = jax.jacfwd(residuals)(z)
            d = {k: np.sqrt(np.sum(np.asarray(jac[k], np.float64) ** 2, axis=0)) for k in self.keys}
        else:
            r, pullback = jax.vjp(residuals, z)
            rng = np.random.default_rng(12345)
            acc = {k: 0.0 for k in self.keys}
            for _ in range(HUTCHINSON_PROBES):
                w = jnp.asarray(rng.choice([-1.0, 1.0], r.shape), r.dtype)
                (g,) = pullback(w)
                acc = {k: acc[k] + np.asarray(g[k], np.float64) ** 2 for k in self.keys}
            d = {k: np.sqrt(acc[k] / HUTCHINSON_PROBES) for k in self.keys}
        peak = max(float(v.max()) for v in d.values())
        return {k: np.maximum(v, 1e-3 * peak if peak > 0 else 1.0) for k, v in d.items()}

    def _level(self, li, n_levels, values, solver, optimiser, max_steps, stochastic):
        import equinox as eqx
        import jax
        import jax.numpy as jnp
        self.level_index = li
        # a pool of actors sums the data term and its gradient itself (one round trip per evaluation)
        self.pooled = optimiser != "lm" and hasattr(self.renderer, "loss_function")
        render = (self.renderer.loss_function(self.loss) if self.pooled
                  else self.renderer.jax_function(dense=self.dense))
        fn = self.residuals if optimiser == "lm" else self.objective
        dtype = jnp.float64 if optimiser == "lm" else jnp.float32
        z = {k: jnp.asarray(_inverse(self.kinds[k], values[k], self.positive), dtype) for k in self.keys}
        tags, options = frozenset(), {}
        self.scale, self.unit = 1.0, None
        if optimiser == "lm":
            unit = self._column_norms(z, render)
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
                for hook in _STEP_HOOKS:
                    hook(dt)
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


class catch_sigint:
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
