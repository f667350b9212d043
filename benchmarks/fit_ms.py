"""The Monte Carlo problems of ``benchmarks.fit`` (``--problems multiple albedo``): the smoke under
multiple scattering, targets by dvr_multiple_mc; the held-out score and its noise ceiling, the
grid-solver fit (the exact model at 8^3 and 16^3, then its solve held between rounds), MC + Adam as before, MC + Adam coarse to fine
with the decorrelated adjoint of ``integrators.mc_adjoint`` and a rate per level, and Mitsuba's
tutorial. See ``benchmarks.fit``'s docstring for the rows.

The extinction fit's levers, 290 s each (load 3-8; the first and 36.4 dB from the benchmark): as before (4 spp, the path-replay
adjoint correlated with the primal, lr 0.1 at every level) 19.0 dB held out; at 16 spp 26.0 dB; with
the decorrelated adjoint 35.9 dB but volume error 1.65; with a rate per level 36.4-37.6 dB, volume
error 0.58-0.63. At 32^3 the per-voxel gradient is almost pure noise (8 views 32^2: two independent
4-spp gradients have cosine 0.001 at the flat start, 0.004 at the truth; 64 spp: 0.03 and 0.01), and
Adam, normalising each voxel by its own gradient scale, moves every voxel by about the learning rate
in a random direction per step: hence a tenth of the rate at 32^3. Coarse levels pool the gradient of
the fine voxels they span and hold what the held-out view needs (the truth resampled to 8^3 and back
scores 31.8 dB, 16^3 41.0 dB).
"""
import time

import numpy as np

from benchmarks.fit import SIZE, SMOKE_TAU, VIEWS, rel_err, smoke_scene, views

ALBEDO_MS = 0.9    # the smoke's albedo under multiple scattering (sun + sky: scene_for_volume's light)
TARGET_SPP = 1024  # training targets (dvr_multiple_mc)
SCORE_SPP = 4096   # held-out target and every held-out score (noise ceiling ~45 dB at 32^2)
TARGET_SEED, HELD_SEED, SCORE_SEED = 10 ** 6, 2 * 10 ** 6, 3 * 10 ** 6
GRID_MODEL = "dvr_discrete_ordinates"
GRID_PARAMS = {"order": 4, "resolution": 16, "gather": "trilinear"}  # deterministic lookups for L-BFGS
GRID_LEVELS = (8, 16)  # L-BFGS rounds at these resolutions first, then at 32^3 (the march's cost ~ resolution)
TAU_CAP = 4 * SMOKE_TAU  # a prior bound on the grid fit's extinction (opaque voxels are unconstrained)
ROUND_STEPS = 25   # L-BFGS steps between re-solves (each round recompiles the solver step)
GRID_EXACT = (8, 16)  # levels fit with the exact model (re-solved per step, gradient through the solve): the held
                     # solve's first 8^3 round from the flat start ends at volume error 3.7, the exact one at 0.67;
                     # exact at 8^3 only, then held: 34.0 dB (volume error 0.82); at 8^3 and 16^3: 36.0 dB (0.75)
GRID_SPP = 1       # the grid model's spp (fixed seed: a deterministic loss)
TV_WEIGHT = 1e-5   # chosen by benchmarks/fit_views.py for this smoke at 8 orbit views (EA model, same held-out direction)
TOTAL_S = 300      # each fit of the multiple-scattering problem (the 5 minutes)
TUTORIAL_LR = 0.02 # the tutorial's Adam learning rate (grid values in [0, 1], medium scale SMOKE_TAU)
MC_LR = 0.1        # MC + Adam as before: learning rate on log(sigma_t), 4 spp
EVAL_S = 10        # of an MC fit's TOTAL_S: its setup, the step past the deadline, the 16-spp training-view render
EXTINCTION = {"learning_rate": [0.1, 0.05, 0.01], "spp": 16, "c2f": [8, 16]}   # a rate per level: 8^3, 16^3, 32^3
ALBEDO = {"learning_rate": 0.1, "end": 0.01, "decay": 0.99, "spp": 4, "seconds": TOTAL_S - EVAL_S, "c2f": [8, 16]}


class MCProblem:
    """Targets of the smoke under multiple scattering by dvr_multiple_mc, the held-out score and
    its noise ceiling (the true volume scored the same way)."""

    def __init__(self, om, mi, vol, albedo):
        from optical_models.fitting import views as V
        self.om, self.mi, self.vol, self.albedo = om, mi, vol, albedo
        self.sensors, self.held = views(om, vol, 4)
        ref = smoke_scene(om, mi, vol, "dvr_multiple_mc", albedo=albedo)
        t = time.perf_counter()
        self.targets = V.render_views(ref, self.sensors, spp=TARGET_SPP, seed=TARGET_SEED)
        self.held_target = V.render_views(ref, [self.held], spp=SCORE_SPP, seed=HELD_SEED)[0]
        self.target_s = time.perf_counter() - t
        self.ceiling = self.score(sigma_t=vol.data, albedo=albedo)

    def score(self, sigma_t, albedo):
        """PSNR of the held-out view of (sigma_t, albedo) by dvr_multiple_mc at SCORE_SPP."""
        import drjit as dr
        from optical_models.fitting import views as V
        from optical_models.io.metrics import psnr
        scene = smoke_scene(self.om, self.mi, self.vol, "dvr_multiple_mc", sigma_t=sigma_t, albedo=albedo)
        image = V.render_views(scene, [self.held], spp=SCORE_SPP, seed=SCORE_SEED)[0]
        dr.flush_kernel_cache()
        dr.flush_malloc_cache()
        return psnr(image, self.held_target)

    def row(self, problem, model, method, sigma_t, albedo, wall, truth, mask=None, fit=None, **extra):
        fitted = sigma_t if truth is self.vol.data else albedo
        m = np.ones(np.shape(truth), bool) if mask is None else mask
        out = {"problem": problem, "model": model, "method": method,
               "targets": "dvr_multiple_mc, %d spp (held-out view %d spp)" % (TARGET_SPP, SCORE_SPP),
               "held_out_psnr_db": self.score(sigma_t, albedo), "noise_ceiling_db": self.ceiling,
               "score": "dvr_multiple_mc at %d spp vs the held-out target" % SCORE_SPP,
               "rel_volume_error": rel_err(np.asarray(fitted)[m], np.asarray(truth)[m]), "wall_s": wall}
        if fit is not None:
            out.update(train_psnr_db=fit.train_psnr, first_step_s=fit.timings["first_step_s"],
                       steps=fit.timings["steps"], renders=fit.timings["renders"],
                       loss_initial=fit.initial_loss, loss_final=fit.final_loss)
        out.update(extra)
        print(out, flush=True)
        return out


class HeldSolve:
    """A grid solver whose multiply scattered radiance L_ms is held fixed between ``resolve`` calls.

    The exact adjoint of the S_N solve (``integrators.grid_solvers``, dr.wrap op by op) cost
    ~100 s per L-BFGS step on the shared machine (3 steps in 353 s at load ~10). Held, a render
    reuses the last solve and its gradient drops the solve's own derivative, keeping the
    attenuation, S_1 and the local a·tau of S_ms = a·tau·L_ms: L-BFGS then costs
    dvr_single_scatter's renders, and re-solving between rounds is the fixed-source iteration of
    cloud tomography (Levis et al. 2015), whose fixed point is the exact model's fit.
    ``release`` restores the exact model (re-solve on every parameter change, the implicit adjoint
    through the solve): ~6 s per L-BFGS step at 8^3 (load ~1-2) against ~1 s held, but from the flat
    start the held gradient, ignoring how L_ms grows with tau, leads the first round astray.
    (Instance attributes only: ``grid_solvers`` has no public switch for this.)
    """

    def __init__(self, integrator):
        self.integrator, self._solve, self.held, self.solves = integrator, integrator.solve_scene, False, 0
        self._attached = integrator.attached_radiance
        integrator.solve_scene = self._solve_scene

    def release(self):
        """The exact model: re-solve at every new parameter value, gradients through the solve."""
        self.held = False
        self.integrator.attached_radiance = self._attached

    def _solve_scene(self, scene):
        if self.held:
            return self.integrator.radiance, self.integrator._geometry[2]
        return self._solve(scene)

    def resolve(self, scene):
        """Solve at the scene's current parameter values, then hold."""
        self.held = False
        self._solve(scene)
        self.solves += 1
        self.held = True
        self.integrator.attached_radiance = lambda scene: None


def set_sigma_t(mi, scene, grid):
    from optical_models.fitting import fit as F
    params = mi.traverse(scene)
    (key,) = F.resolve_keys(params, ["sigma_t"])
    params[key] = mi.TensorXf(np.ascontiguousarray(grid[..., None], np.float32))
    params.update()


def grid_fit(P, start, budget, exact=()):
    """L-BFGS on the grid solver's model from ``start``, in rounds of ROUND_STEPS between re-solves
    (at the resolutions in ``exact``: the exact model, re-solved at every step with the gradient
    through the solve); also returns each round's resolution, steps, loss and time."""
    from optical_models.fitting import fit as F
    om, mi, vol = P.om, P.mi, P.vol
    grid = np.minimum(start, TAU_CAP)
    scene = smoke_scene(om, mi, vol, GRID_MODEL, sigma_t=grid, albedo=P.albedo, integrator_params=GRID_PARAMS)
    integrator = scene.integrator()
    held = HeldSolve(integrator)
    t0, rounds, steps = time.perf_counter(), [], 0
    levels = list(GRID_LEVELS)
    while time.perf_counter() - t0 < budget:
        n = levels.pop(0) if levels else vol.data.shape[0]
        shape = tuple(max(2, int(round(n * s / vol.data.shape[0]))) for s in vol.data.shape)
        grid = np.maximum(F.resample(grid[..., None], shape + (1,))[..., 0], 0)
        set_sigma_t(mi, scene, grid)
        held.resolve(scene)    # (also in exact rounds: a first solve in the main thread, not the fit's callback)
        if n in exact:
            held.release()
        left = budget - (time.perf_counter() - t0)
        r = F.fit(scene, list(P.targets), P.sensors, params={"sigma_t": grid}, model=integrator,
                  optimiser="lbfgs", max_steps=ROUND_STEPS, spp=GRID_SPP, time_budget_s=max(left, 1),
                  tv_weight=TV_WEIGHT, progress=False)
        # opaque voxels have no gradient: L-BFGS may push them anywhere; the solve needs finite ones
        grid = np.minimum(r.values[next(iter(r.values))][..., 0], TAU_CAP)
        steps += r.timings["steps"]
        rounds.append({"resolution": list(shape), "exact": n in exact, "steps": r.timings["steps"], "loss": r.final_loss,
                       "train_psnr_db": r.train_psnr,
                       "rel_volume_error": rel_err(F.resample(grid[..., None], vol.data.shape + (1,))[..., 0], vol.data),
                       "t_s": time.perf_counter() - t0})
        print("grid fit round", rounds[-1], flush=True)
    grid = np.maximum(F.resample(grid[..., None], vol.data.shape + (1,))[..., 0], 0)
    return grid, time.perf_counter() - t0, rounds, steps, held.solves


def grid_row(P, problem, start):
    """The grid solver's row: ``grid_fit`` from ``start`` in TOTAL_S, exact at GRID_EXACT, held after."""
    grid, gwall, rounds, steps, solves = grid_fit(P, start, TOTAL_S, exact=GRID_EXACT)
    return P.row(problem, "%s S%d" % (GRID_MODEL, GRID_PARAMS["order"]),
                 "optimistix lbfgs from the flat start, in rounds of %d steps: %s exact (the %d^3 S4 solve re-solved "
                 "per step, gradient through it), then the solve held between rounds (%d solves), %s then 32^3, "
                 "%d spp, TV %g" % (ROUND_STEPS, "-".join("%d^3" % n for n in GRID_EXACT), GRID_PARAMS["resolution"],
                                    solves, "-".join("%d^3" % n for n in GRID_LEVELS), GRID_SPP, TV_WEIGHT),
                 grid, P.albedo, gwall, P.vol.data, steps=steps, rounds=rounds,
                 held_out_psnr_own_model_db=grid_own_score(P, grid), target_s=P.target_s)


def grid_own_score(P, grid):
    """The held-out view of ``grid`` rendered by the grid model itself (at 16 spp)."""
    import drjit as dr
    from optical_models.fitting import views as V
    from optical_models.io.metrics import psnr
    scene = smoke_scene(P.om, P.mi, P.vol, GRID_MODEL, sigma_t=grid, albedo=P.albedo, integrator_params=GRID_PARAMS)
    image = V.render_views(scene, [P.held], spp=16, seed=SCORE_SEED)[0]
    dr.flush_kernel_cache()
    return psnr(image, P.held_target)


def decaying(cfg):
    import optax
    return optax.exponential_decay(cfg["learning_rate"], 1, cfg["decay"], end_value=cfg["end"])


def mc_adam(P, key, start, budget, cfg, coarse_to_fine=None, sigma_t=None, tv_weight=0.0):
    """MC + Adam with the decorrelated adjoint (``integrators.mc_adjoint``): a rate per level
    (``cfg["learning_rate"]`` a list) or one decaying rate."""
    from integrators.mc_adjoint import decorrelated
    from optical_models.fitting import fit as F
    fitted_albedo = key == "albedo"
    scene = smoke_scene(P.om, P.mi, P.vol, "dvr_multiple_mc", sigma_t=sigma_t if fitted_albedo else start,
                        albedo=start if fitted_albedo else P.albedo)
    model = decorrelated(max_depth=-1, majorant_margin=cfg.get("majorant_margin", 0.05))
    t = time.perf_counter()
    r = F.fit(scene, list(P.targets), P.sensors, params={key: None}, model=model, optimiser="adam",
              max_steps=100000, spp=cfg["spp"], time_budget_s=budget,
              learning_rate=cfg["learning_rate"] if isinstance(cfg["learning_rate"], list) else decaying(cfg),
              coarse_to_fine=coarse_to_fine, render_full_grid=bool(coarse_to_fine), progress=False,
              seed=7, eval_spp=16, tv_weight=tv_weight)
    return r.values[next(iter(r.values))][..., 0], time.perf_counter() - t, r


def mc_cold(P, budget):
    """MC + Adam as in the previous benchmark: flat start, lr 0.1 on log(sigma_t), 4 spp, coarse to fine."""
    from optical_models.fitting import fit as F
    init = np.full(P.vol.data.shape, 0.1 * SMOKE_TAU, np.float32)
    scene = smoke_scene(P.om, P.mi, P.vol, "dvr_multiple_mc", sigma_t=init, albedo=P.albedo)
    t = time.perf_counter()
    r = F.fit(scene, list(P.targets), P.sensors, params={"sigma_t": None}, optimiser="adam",
              coarse_to_fine=[8, 16], render_full_grid=True, max_steps=100000, spp=4, learning_rate=MC_LR,
              time_budget_s=budget, progress=False, eval_spp=16)
    return r.values[next(iter(r.values))][..., 0], time.perf_counter() - t, r


def multiple_scattering(om, mi, dr, vol):
    P = MCProblem(om, mi, vol, ALBEDO_MS)
    problem = "smoke extinction 32^3 under multiple scattering (albedo %g, sun + sky), %d views %dx%d" % (
        ALBEDO_MS, VIEWS, SIZE, SIZE)
    flat = np.full(vol.data.shape, 0.1 * SMOKE_TAU, np.float32)
    rows = [grid_row(P, problem, flat)]
    cold, cwall, r = mc_cold(P, TOTAL_S)
    rows.append(P.row(problem, "dvr_multiple_mc (as before)", "optimistix adam, lr %g, 4 spp, flat start, "
                      "coarse-to-fine 8-16-32" % MC_LR, cold, P.albedo, cwall, vol.data, fit=r))
    base, twall, iters = tutorial_baseline(om, mi, dr, P, TOTAL_S, 4)
    rows.append(P.row(problem, "prbvolpath (heterogeneous)", "Mitsuba tutorial: mi.ad.Adam lr %g, upsample "
                      "8-16-32" % TUTORIAL_LR, base, P.albedo, twall, vol.data, steps=iters))
    c2f, mwall, r = mc_adam(P, "sigma_t", flat, TOTAL_S - EVAL_S, EXTINCTION, coarse_to_fine=EXTINCTION["c2f"])
    rows.append(P.row(problem, "dvr_multiple_mc", "optimistix adam on log(sigma_t), decorrelated adjoint (mc_adjoint), "
                      "flat start, coarse-to-fine 8-16-32 (rendered at 32^3), lr %s per level, %d spp"
                      % ("/".join("%g" % x for x in EXTINCTION["learning_rate"]), EXTINCTION["spp"]),
                      c2f, P.albedo, mwall, vol.data, fit=r))
    return rows


def tutorial_baseline(om, mi, dr, P, budget, spp):
    """Mitsuba's volume-optimisation tutorial as written: prbvolpath, a heterogeneous medium with
    ``scale`` = SMOKE_TAU over a grid in [0, 1] starting at 0.1 (our start), mi.ad.Adam(lr=0.02),
    values clipped to [1e-6, 1], upsampling 8 -> 16 -> 32 at 1/3 and 2/3 of the time budget; the
    same 8 views and target images as our fits."""
    vol, sensors, targets = P.vol, P.sensors, P.targets
    scene = smoke_scene(om, mi, vol, "prbvolpath", sigma_t=np.full((8, 8, 8), 0.1, np.float32),
                        albedo=P.albedo, scale=SMOKE_TAU)
    params = mi.traverse(scene)
    key = "volume_box.interior_medium.sigma_t.data"
    opt = mi.ad.Adam(lr=TUTORIAL_LR)
    opt[key] = params[key]
    params.update(opt)
    t0, it, res = time.perf_counter(), 0, 8
    levels = [(budget / 3, 16), (2 * budget / 3, 32)]
    while time.perf_counter() - t0 < budget:
        if levels and time.perf_counter() - t0 > levels[0][0]:
            res = levels.pop(0)[1]
            opt[key] = dr.resample(opt[key], (res, res, res, 1))
            params.update(opt)
        loss = 0
        for i, s in enumerate(sensors):
            img = mi.render(scene, params, sensor=s, spp=spp, seed=it * VIEWS + i)
            loss = loss + dr.mean(dr.square(img - mi.TensorXf(targets[i])), axis=None)
        dr.backward(loss / len(sensors))
        opt.step()
        opt[key] = dr.clip(opt[key], 1e-6, 1.0)
        params.update(opt)
        it += 1
    wall = time.perf_counter() - t0
    grid = np.array(params[key])[..., 0] * SMOKE_TAU
    if grid.shape != vol.data.shape:
        grid = np.array(dr.resample(mi.TensorXf(grid[..., None]), vol.data.shape + (1,)))[..., 0]
    return grid, wall, it


def albedo_grid(om, mi, vol):
    zz, yy, xx = np.meshgrid(*(np.linspace(0, 1, n) for n in vol.data.shape), indexing="ij")
    true = (0.35 + 0.6 * yy).astype(np.float32)            # albedo rising with height
    P = MCProblem(om, mi, vol, true)
    grid, wall, r = mc_adam(P, "albedo", np.full_like(true, 0.5), ALBEDO["seconds"], ALBEDO,
                            coarse_to_fine=ALBEDO["c2f"], sigma_t=vol.data)
    mask = vol.data > 0.05 * SMOKE_TAU                       # albedo is unobservable where tau ~ 0
    return [P.row("albedo grid 32^3 (known extinction), %d views" % VIEWS, "dvr_multiple_mc",
                  "optimistix adam on logit(albedo), decorrelated adjoint (mc_adjoint), lr %g decaying x%g per "
                  "step to %g, %d spp, coarse-to-fine 8-16-32 (rendered at 32^3)"
                  % (ALBEDO["learning_rate"], ALBEDO["decay"], ALBEDO["end"], ALBEDO["spp"]),
                  vol.data, grid, wall, true, mask=mask, fit=r, target_s=P.target_s)]


