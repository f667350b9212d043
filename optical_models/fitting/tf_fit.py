"""Transfer functions fitted from a generic start under emission-absorption (``optimiser='tf'``).

Under Max's emission-absorption model (§4, ``dvr_emission_absorption``) a pixel is

    I = I0 T(0, D) + int_0^D C(f(s)) tau(f(s)) T(s, D) ds,    T(a, b) = exp(-int_a^b tau),

and a piecewise-linear TF has C(f) = sum_j C_j phi_j(f) (hat functions phi_j on the control
positions), so at fixed tau the image is linear in the emission:

    I = b(tau) + sum_j C_j A_j(tau),    b = I(tau, C = 0),    A_j = I(tau, C = phi_j) - b.

C given tau is then a non-negative linear least-squares problem, solved exactly (``_emission``).
What is left is a problem in tau alone (variable projection, Golub and Pereyra
1973): r(tau) = min_{C >= 0} |I(tau, C) - T|, minimised by Levenberg-Marquardt on Kaufman's
Jacobian (the derivative in tau at the optimal C, projected off the span of the A_j),
with tau >= 0 kept by freezing the unknowns a step would push below 0 (no log or softplus: the
background's tau = 0 is reached exactly, and the scaling does not change as tau shrinks). Each RGB
channel's pixels depend only on that channel's tau and C, so the three channels are three
independent problems sharing every render: one JVP with tangent phi_j in all three channels gives
three Jacobian columns, and each channel accepts or rejects its own steps and damping.

Opacity is separated from colour: tau is first fitted grey (one tau shared by the three channels,
their residuals stacked), the emission in RGB; each channel's own tau is freed only at the end,
from the grey fit. Fitted alone, a channel whose emission is bright where tau is small can settle
in the optically thin limit, where the image depends on the product C tau alone (hydrogen_atom's
blue channel went to tau ~1e-4 and C ~100 everywhere, 36 dB); the grey stage ties it to the
channels that see the absorption.

Stages (``TFRun.fit``):

1. **Scale search** (the robust first stage): the start's tau, made grey, at the coarsest
   control points, scaled so that the optical depth across the volume is each of ``DEPTHS`` (and
   the start itself), the emission solved for each; the best candidate is kept. A uniform
   start of tau = 1 is opaque (optical depth ~100 across neghip): the image is then the
   emission of the outer shell only, every inner control value has a zero derivative, and
   plain LM on (tau, C) creeps out of that plateau.
2. **Continuation**: the control points nested coarse to fine (the two ends, then the midpoints,
   then all of them); each level's tau and C are the TF of the level before evaluated at its
   points (piecewise linear on a subset is piecewise linear on the full set, so a level is a
   linear subspace of the one scene's TF: fine values = P u, P the hat functions of the level's
   points at all the control positions).
3. **Variable-projection LM** at each level until every channel's loss stops falling by RTOL or
   reaches FLOOR (a PSNR above ~100 dB). The scale search and the levels render COARSE_SPP samples
   per pixel (a quarter of the targets' 4: their pixel positions differ, a misfit of the size of
   the edges' aliasing) with at most COARSE_STEPS steps each; the full set of points is then
   fitted once more at the renderer's own spp, then with each channel's own tau (at most
   ``max_steps`` steps each).

Where the renderer has the one-pass Jacobian (``SceneRenderer.one_pass``: the bridge's one
wavefront, ``fitting.tf_jacobian``), b and every A_j come from one march at C = 0 (A_j = sum_k P_kj
dI/dC_k, exact as the image is linear in C) and Kaufman's columns from one march at (tau, C); elsewhere
from m + 1 renders and 1 + m forward-mode renders (J v). Same fit either way (tests/test_fit_tf.py).

Emission that no view sees (a control point whose tau and its neighbours' are ~0) is kept near its
previous value by a tiny ridge (RIDGE); such a value does not change any image.
"""
import time

import numpy as np

from optical_models.errors import InputError

DEPTHS = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0)   # optical depths across the volume the scale search tries
RIDGE = 1e-6        # emission pulled towards its start, relative to the largest |A_j|^2
COARSE_STEPS = 8    # LM steps at most on each coarse level
RTOL = 1e-3         # a channel has converged when an accepted step lowers its loss by less than this
COARSE_RTOL = 3e-2  # the same on the coarse levels (their floor is the coarse TF's own misfit)
FLOOR = 1e-10       # a channel whose loss is below this fraction of the target's mean square has converged
CHORD = 0.25        # a step that cut a channel's loss below this fraction keeps the Jacobian (chord step)
COARSE_SPP = 1      # samples per pixel of the scale search and the coarse levels
MODELS = ("dvr_emission_absorption",)


def applies(integrator, keys, image_channels):
    """Whether the staged fit serves these keys: one TF's tau and emission under a deterministic
    emission-absorption model, RGB renders (the channels then separate)."""
    import mitsuba as mi
    tf_keys = [k for k in keys if k.endswith((".transfer_function.tau", ".transfer_function.emission"))]
    return (getattr(type(integrator), "name", None) in MODELS and not getattr(integrator, "jitter", False)
            and mi.is_rgb and image_channels == 3 and len(tf_keys) == len(keys)
            and len(tf_keys) == 2 and len({k.rsplit(".", 1)[0] for k in keys}) == 1)


def control_positions(scene, key):
    """The control positions x [K] of the TF whose traversal key is ``key``."""
    for shape in scene.shapes():
        medium = shape.interior_medium()
        tf = getattr(medium, "transfer_function", None)
        if tf is not None and key.startswith(shape.id() + ".interior_medium."):
            return np.asarray(tf.x, np.float64)
    raise InputError("parameter %r: no dvr medium with a transfer function holds it" % key)


def nested_levels(k):
    """Index sets of the control points, coarse to fine: the ends, the midpoints, then all."""
    levels, current = [], sorted({0, k - 1})
    while len(current) < k and len(levels) < 2:
        levels.append(current)
        mids = {(a + b) // 2 for a, b in zip(current, current[1:]) if b - a > 1}
        current = sorted(set(current) | mids)
    return levels + [list(range(k))]


def prolongation(x, subset):
    """P [K, m]: the hat functions of the points ``subset`` evaluated at all positions x."""
    xs = x[subset]
    return np.stack([np.interp(x, xs, np.eye(len(subset))[j]) for j in range(len(subset))], axis=1)


def _nnls(R, z):
    from scipy.optimize import nnls
    return nnls(R, z, maxiter=50 * R.shape[1])[0]


class TFRun:
    """One staged TF fit; the attributes ``fit()`` reads (history, steps, timings, stop) as ``optimise.Run``."""

    def __init__(self, renderer, target, keys, x, scene_length, budget=None, progress=False, seed=0):
        self.renderer, self.keys, self.x, self.seed = renderer, list(keys), np.asarray(x, np.float64), int(seed)
        self.target = np.asarray(target, np.float64)
        self.tau_key = next(k for k in keys if k.endswith(".tau"))
        self.em_key = next(k for k in keys if k.endswith(".emission"))
        self.length, self.budget, self.progress = float(scene_length), budget, progress
        self.history, self.levels = [], []
        self.stop = self.interrupted = False
        self.first_step_s, self.optimise_s, self.steps, self.level_index = None, 0.0, 0, 0
        self.t0 = time.perf_counter()

    # -- renders ---------------------------------------------------------------------------------
    def _values(self, tau, emission):
        return {self.tau_key: np.asarray(tau, np.float32), self.em_key: np.asarray(emission, np.float32)}

    def _basis(self, tau, P):
        """b = I(tau, 0) and A_j = I(tau, phi_j) - b for the level's hat functions: one march where the
        renderer has the one-pass Jacobian (the image is linear in C, so A_j = sum_k P_kj dI/dC_k),
        else m + 1 renders."""
        zero = self._values(tau, np.zeros_like(tau))
        if self.renderer.one_pass([self.em_key]):
            b, D = self.renderer.columns(zero, self.seed, [self.em_key])
            return b.astype(np.float64), np.tensordot(P.T, D[0], axes=1)
        b = self.renderer.render(zero, self.seed).astype(np.float64)
        A = [self.renderer.render(self._values(tau, np.repeat(P[:, j:j + 1], 3, 1)), self.seed) - b
             for j in range(P.shape[1])]
        return b, np.stack(A)

    def _emission(self, b, A, c, w0):
        """Channel c's optimal emission w >= 0 at the level's points, its residual and the span of
        the columns it uses (for the projected Jacobian)."""
        M = A[..., c].reshape(len(A), -1).T.astype(np.float64)
        t = (self.target[..., c] - b[..., c]).ravel()
        Q, R = np.linalg.qr(M)
        lam = RIDGE * max(float(np.max(np.sum(M * M, axis=0))), 1e-30)
        m = M.shape[1]
        w = _nnls(np.vstack([R, np.sqrt(lam) * np.eye(m)]), np.concatenate([Q.T @ t, np.sqrt(lam) * w0]))
        r = (M @ w - t) / np.sqrt(self.target.size)
        free = w > 0
        span = np.linalg.qr(M[:, free])[0] if free.any() else np.zeros((M.shape[0], 0))
        return w, r, span

    def _evaluate(self, u, w0, P):
        """Per channel: (w, r, span, loss) with tau = P u and the emission eliminated."""
        tau = P @ u
        b, A = self._basis(tau, P)
        out = [self._emission(b, A, c, w0[:, c]) for c in range(3)]
        return [(w, r, span, float(r @ r)) for w, r, span in out]

    def _jacobian(self, u, w, P, spans):
        """Kaufman's Jacobian per channel [pixels, m]: d r / d u at the optimal emission, projected."""
        tau, em = P @ u, P @ w
        if self.renderer.one_pass([self.tau_key]):     # every column from one march
            d = np.tensordot(P.T, self.renderer.columns(self._values(tau, em), self.seed, [self.tau_key])[1][0], axes=1)
        else:
            # the primal at this point first: bridge's Wavefront keeps its radiance, and every JVP at
            # the same point then marches only its derivative pass (neghip, 8 views at 64²: 0.7 s, not 1.25 s)
            self.renderer.render(self._values(tau, em), self.seed)
            cols = []
            for j in range(P.shape[1]):
                tangent = {self.em_key: np.zeros_like(em, np.float32)}
                tangent[self.tau_key] = np.repeat(P[:, j:j + 1], 3, 1).astype(np.float32)
                cols.append(self.renderer.jvp(self._values(tau, em), self.seed, tangent))
            d = np.stack(cols).astype(np.float64)
        d = d / np.sqrt(self.target.size)
        out = []
        for c in range(3):
            J = d[..., c].reshape(len(d), -1).T
            out.append(J - spans[c] @ (spans[c].T @ J))
        return out

    # -- bookkeeping -----------------------------------------------------------------------------
    def _record(self, loss):
        self.history.append({"evaluation": len(self.history), "level": self.level_index, "loss": float(loss),
                             "data_loss": float(loss), "time_s": time.perf_counter() - self.t0})

    def _out_of_time(self):
        return self.stop or (self.budget is not None and time.perf_counter() - self.t0 > self.budget)

    def loss_of_result(self):
        level = [h["loss"] for h in self.history if h["level"] == self.level_index]
        return float(min(level)) if level else float("nan")

    # -- the stages ------------------------------------------------------------------------------
    def fit(self, init, max_steps):
        """Fitted values {key: [K, 3] float32} from the start ``init`` (keys -> arrays)."""
        K = len(self.x)
        em0 = np.maximum(np.asarray(init[self.em_key], np.float64).reshape(K, 3), 0)
        tau0 = np.maximum(np.asarray(init[self.tau_key], np.float64).reshape(K, 3), 0)
        levels = nested_levels(K)
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=max_steps, unit="step", leave=False, desc="fit tf (variable projection)")
        from optical_models.fitting.bridge import SceneRenderer
        full = self.renderer
        start = full.render(self._values(tau0, em0), self.seed) - self.target   # the start's loss, recorded
        self._record(float(np.mean(start ** 2)))
        spp = full.spp or full.sensors[0].sampler().sample_count()
        coarse = SceneRenderer(full.scene, full.keys, full.sensors, full.integrator, COARSE_SPP) \
            if spp > COARSE_SPP else full
        self.renderer = coarse
        # (points, renderer, grey): all points again at the full spp, unless that is COARSE_SPP, then
        # with each channel's own tau
        stages = [(subset, coarse, True) for subset in levels] + [(levels[-1], full, True),
                                                                  (levels[-1], full, False)]
        if coarse is full:
            del stages[-2]
        try:
            P = prolongation(self.x, levels[0])
            u, w, state = self._scale_search(tau0[levels[0]], em0[levels[0]], P)
            for li, (subset, self.renderer, grey) in enumerate(stages):
                final = self.renderer is full
                self.level_index = li
                self.levels.append(len(subset))
                if li:
                    P_new = prolongation(self.x, subset)
                    u, w = (P @ u)[subset], (P @ w)[subset]
                    P = P_new
                    state = self._evaluate(u, w, P)
                    self._record(sum(s[3] for s in state))
                u, w = self._lm(u, w, P, state, max_steps if final else min(max_steps, COARSE_STEPS),
                                RTOL if final else COARSE_RTOL, bar, grey)
                if self._out_of_time():
                    break
        finally:
            if coarse is not full:
                full.renders += coarse.renders
            self.renderer = full
            if bar:
                bar.close()
        self.level_index = len(self.levels) - 1
        return {self.tau_key: (P @ u).astype(np.float32), self.em_key: (P @ w).astype(np.float32)}

    def _scale_search(self, tau0, em0, P):
        """The start's tau, made grey, scaled to each optical depth of DEPTHS (and as given): the best."""
        tau0 = np.repeat(np.mean(tau0, axis=1, keepdims=True), 3, 1)
        peak = float(np.max(tau0))
        shape = tau0 / peak if peak > 0 else np.ones_like(tau0)
        candidates = ([tau0] if peak > 0 else []) + [shape * (d / self.length) for d in DEPTHS]
        best = None
        for u in candidates:
            state = self._evaluate(u, em0, P)
            if best is None or sum(s[3] for s in state) < sum(s[3] for s in best[1]):
                best = (u, state)
            if self._out_of_time():
                break
        u, state = best
        self._record(sum(s[3] for s in state))
        return u, np.stack([s[0] for s in state], axis=1), state

    def _lm(self, u, w, P, state, steps, rtol, bar, grey):
        """Levenberg-Marquardt on tau (emission eliminated): one grey tau shared by the three channels,
        or each channel's own (three problems in lockstep, each with its own damping)."""
        m = P.shape[1]
        groups = [[0, 1, 2]] if grey else [[0], [1], [2]]
        lam = np.full(len(groups), 1e-3)
        floor = FLOOR * float(np.mean(self.target ** 2)) / 3   # per channel
        loss = lambda st, g: sum(st[c][3] for c in g)
        done = [loss(state, g) < floor * len(g) for g in groups]
        J, stale = None, False
        for _ in range(int(steps)):
            if all(done) or self._out_of_time():
                break
            t = time.perf_counter()
            if J is None:
                J = self._jacobian(u, w, P, [s[2] for s in state])
            trial = u.copy()
            for i, g in enumerate(groups):
                if done[i]:
                    continue
                grad = sum(J[c].T @ state[c][1] for c in g)
                H = sum(J[c].T @ J[c] for c in g)
                diag = np.maximum(np.diag(H), 1e-9 * max(float(np.max(np.diag(H))), 1e-30))
                free = ~((u[:, g[0]] <= 0) & (grad > 0))   # at the bound and pushed below it: frozen
                step = np.zeros(m)
                step[free] = np.linalg.solve(H[np.ix_(free, free)] + lam[i] * np.diag(diag[free]), -grad[free])
                trial[:, g] = np.maximum(u[:, g[0]] + step, 0.0)[:, None]
            new = self._evaluate(trial, w, P)
            moved, fast, refused = False, True, False
            for i, g in enumerate(groups):
                if done[i]:
                    continue
                old, now = loss(state, g), loss(new, g)
                if now < old:
                    for c in g:
                        u[:, c], w[:, c], state[c] = trial[:, c], new[c][0], new[c]
                    lam[i] = max(lam[i] / 3, 1e-9)
                    moved, fast = True, fast and now < CHORD * old
                    done[i] = (old - now) / old < rtol or now < floor * len(g)
                else:
                    lam[i] *= 5
                    refused = True
                    done[i] = lam[i] > 1e8 and not stale
            # a fast step keeps J for the next one (a chord step); a step refused on an old J renews it
            if moved and not fast or refused and stale:
                J = None
            stale = J is not None and (moved or stale)
            self._record(sum(s[3] for s in state))
            dt = time.perf_counter() - t
            self.first_step_s = dt if self.first_step_s is None else self.first_step_s
            self.optimise_s += dt
            self.steps += 1
            if bar:
                bar.update(1)
                bar.set_postfix(level=self.level_index + 1, loss="%.4g" % self.history[-1]["loss"])
        return u, w
