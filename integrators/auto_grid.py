"""``dvr_auto``'s model of the grid solvers: predicted error and cost of an S_N solve + gather.

A grid solver renders E + S_1 exactly and takes the multiply scattered share from the grid, so
its error is a fraction r of that share, whose size the probe already measures (it is the
predicted error of ``dvr_single_scatter``, e_ss):

    e_grid = e_ss · r,   r = R0 + R1·min(tau_cell, 1) + (1 - e^-T·max(tau_first - 1, 0)) + K·s + A·g^(N+2)

* tau_cell: the optical depth across one solver cell (the cells' mean extinction times their
  longest side, weighted by itself). R0, R1 from S4 on the isotropic homogeneous cube
  (grid_solvers.json, 359cc98, r = e / e_ss with e_ss = 0.568): r = 0.0498 at tau_cell 0.5 (8³),
  0.0345 at 0.33 (12³), 0.0225 at 0.125 (32³), a line through the first and last.
* tau_first: the cells' optical depth weighted by the first scattering they hold (the lights'
  uncollided fluence on the cells' means, ``first_scattering_depth``): above one optical depth per
  cell the cells' mean radiance misstates S_ms where the camera looks (the grid solvers warn). T by
  least squares over S8 on the isotropic homogeneous cube (``benchmarks/grid_thick_cells.py`` at
  229cc95, r = the relative L2 error of S_ms against Monte Carlo's): r = 0.19 / 0.58 / 0.96 at cells of
  depth 2 / 4 / 12 (32³), 0.87 at 8 (16³), 0.20 at 2 (64³); T = 0.198 predicts 0.27 / 0.53 / 0.97, 0.84,
  0.27. The smoke's tau_first is 0.38-0.60 at 16-32 voxels: no term.
* s: the structure the grid cannot hold, ||sigma_t - its cell means|| / ||sigma_t|| over
  4 x 4 x 4 samples per cell. K by least squares over the smoke (same file, e_ss = 0.504; S4
  r = 0.32 at 8, 0.27 at 12, 0.11 at 32³ voxels, where s = 0.80, 0.68, 0.33 and tau_cell 3-5,
  capped at 1: the cube measured the linear term only to 0.5): predicted 0.30, 0.27, 0.17.
  Checked against S8 at 32³ (grid_solvers_equal_error.json, not fitted): smoke r 0.148
  (predicted 0.173).
* A·g^(N+2) (the square of the delta-M residual f = g^(N/2+1)): the MCML slab, HG g = 0.75
  (grid_slab.json, 7012b0f, diffuse R error over its multiply scattered share 0.84): S4 -8.0%
  -> r 0.095 (A 0.53), S8 -2.2% -> r 0.026 (A 0.46); A = 0.53.

Cost: solve time = SOLVE_OVERHEAD + C_SWEEP · cells · N(N+2) directions · iterations, measured
(``python -m benchmarks.auto --solves``, auto.json's solve_costs, clean clone of b445e61, load 3.6-5.1:
S4/S8 at 16 and 32 voxels on the homogeneous cube of tests/test_auto.py, neghip_single and
smoke_multiple, the settings dvr_auto hands out): a compiled solve costs 4.6-9.2e-8 s per
cell·direction·sweep at 32 voxels (S8 32³: cube 3.0 s / 25 sweeps, neghip 4.2 s / 24, smoke 3.1 s /
80 at 16x32x16 cells; a scratch run before it 5.0-7.7e-8), the smoke's 3 channels no more than one
grey channel (the sweep is vectorised over them); the first solve of a configuration in a process
adds JAX tracing and compilation: 0.2-1.5 s over the compiled solve with the persistent JAX cache
warm, 0.8-6.9 s in the scratch run (SOLVE_OVERHEAD 3 s; a cold cache and the ~10 s JAX import are
not in it).  Predicted / measured first solve: S8 32³ cube 6.7 / 3.5 s, neghip 6.7 / 4.7, smoke
6.4 / 4.2; at 16 voxels 3.1-3.5 / 0.3-1.6 s (the overhead term).  Was (359cc98-era sweeps) C_SWEEP
7e-7 per channel and no overhead: S8 32³ on the cube 160 s predicted.
iterations = ln(SOLVE_TOL) / ln(rho), rho = a_max · tau_c / (1 + tau_c): source iteration's
contraction, the albedo times the chance a scattered photon collides again inside the medium
(Wigner's rational escape probability 1/(1 + tau_c), tau_c the extinction-weighted mean extinction
times the box's mean chord 4V/S; no constant fitted): predicted / measured sweeps: cube 21.7 / 25,
neghip 20.6-21.6 / 15-24, smoke 76-79 / 71-80 (was ln(1e-4)/ln(a_max): 87, 41, 87), those counts
before DSA.  Since S_N's 'auto' hands over to DSA-preconditioned GMRES above a probe rho of 0.6
(``solvers/ordinates.py``; source iteration at rho 0.6 takes 18 sweeps to 1e-4) the count is capped
at DSA_SWEEPS = 20: measured on the equal-error benchmark's 32³ smoke (S8, tol 1e-4, elementwise) 20
sweeps + matvecs, 78 without DSA; its HG cube (probe rho 0.54) keeps source iteration, 16 (a707a9b +
the 2-norm stop, one process at load ~8; the bench scenes' solves were not rerun);
gather = GATHER_FACTOR times ``dvr_single_scatter``'s time at the spp its noise needs
(grid_gather.json at ee3ac27: warm wall 1.00-1.05 x for S4 / S8 at equal spp, view-baked gather).

**Where it fails.** Four measured scenes ground it (one homogeneous cube, one smoke, one slab):
other structure (thin sheets, hard shadows cast inside the medium) can make r larger than
predicted; the escape estimate treats the medium as one convex body (a medium of separate clumps
leaks more, and converges in fewer sweeps, than its box's chord says); DSA-GMRES (method auto,
above probe rho 0.6) is costed as DSA_SWEEPS whatever the medium; fixed costs besides the sweeps are not modelled
(ct_emission, albedo 0, which dvr_auto's exact screen takes before any solve: 5 sweeps at 32
voxels cost 4.8-5.0 s compiled, the sky's transmittance walks and the resampling); the timings are of this 2-core machine at load
3-8, and a different CPU (or a GPU for JAX) moves every cost constant.
"""
import math

import drjit as dr
import numpy as np

R0, R1 = 0.0134, 0.0728
T_THICK = 0.198
SKY_DIRECTIONS = 8       # first_scattering_depth: the sky's escape walks (a sky alone, a cell deeper than 1)
K_STRUCTURE = 0.264
A_ANISO = 0.53
C_SWEEP = 6.5e-8
SOLVE_OVERHEAD = 3.0
GATHER_FACTOR = 1.05
SOLVE_TOL = 1e-4
DSA_SWEEPS = 20
RESOLUTIONS = (16, 32)
CANDIDATES = tuple(("dvr_discrete_ordinates", {"order": n, "resolution": r}) for n in (4, 8) for r in RESOLUTIONS)


def first_scattering_depth(scene, sigma, albedo, spacing, origin):
    """``grid.first_scattering_depth``'s tau_first of the cells' mean extinction and albedo ([z, y, x])
    under the scene's point and directional lights (the solver's, ``grid_scene.scene_lights``), or its
    sky where it has no other (its escape walks, SKY_DIRECTIONS of them, cost seconds at 32³: with a
    sun the sun's walk alone weights the cells)."""
    import jax.numpy as jnp
    from optical_models.solvers import grid
    from .grid_scene import scene_lights
    center = np.asarray(origin) + 0.5 * np.asarray(sigma.shape[::-1]) * np.asarray(spacing)
    lights = scene_lights(scene, "dvr_auto", center)
    local, sky = grid.split_lights(lights)
    nc = max((np.size(getattr(l, f)) for l in lights for f in ("irradiance", "intensity", "radiance")
              if hasattr(l, f)), default=1)
    channels = lambda v: jnp.asarray(np.repeat(v[..., None], nc, -1), jnp.float32)
    gm = grid.GridMedium(channels(sigma), channels(albedo), channels(0 * sigma), spacing, origin)
    if local:
        phi = np.asarray(grid.direct_fluence(gm, local).fluence, np.float64)
    else:
        phi = np.asarray(grid.sky_fluence(gm, sky, SKY_DIRECTIONS), np.float64)
    return grid.first_scattering_depth(gm, np.asarray(gm.albedo) * np.asarray(gm.sigma_t) * phi)[0]


def medium_structure(scene, medium, resolution):
    """(tau_cell, s, cells, grey, a_max, tau_chord, tau_first) of the medium on ``resolution`` voxels along
    its longest axis (or an (nx, ny, nz) tuple)."""
    from .grid_scene import fine_samples
    fine = tuple(2 * int(n) for n in resolution) if isinstance(resolution, tuple) else 2 * resolution
    with dr.suspend_grad():
        samples, (spacing, origin, _) = fine_samples(scene, medium, fine)     # 4 samples per cell axis
    sigma_t, albedo = (np.array(v, np.float32) for v in samples[:2])
    grey = bool(np.all(sigma_t[..., 1:] == sigma_t[..., :1]) and np.all(albedo[..., 1:] == albedo[..., :1]))
    sigma = sigma_t.mean(-1, dtype=np.float64)
    nz, ny, nx = (n // 4 for n in sigma.shape)
    blocks = sigma.reshape(nz, 4, ny, 4, nx, 4)
    means = blocks.mean(axis=(1, 3, 5))
    residual = blocks - means[:, None, :, None, :, None]
    s = float(np.sqrt(np.sum(residual ** 2) / max(np.sum(sigma ** 2), 1e-30)))
    tau = means * 4 * max(spacing)
    tau_cell = float(np.sum(tau ** 2) / max(np.sum(tau), 1e-30))
    sides = np.array(sigma.shape[::-1], np.float64) * np.asarray(spacing, np.float64)
    chord = 4 * np.prod(sides) / (2 * (sides[0] * sides[1] + sides[1] * sides[2] + sides[0] * sides[2]))
    tau_chord = float(np.sum(means ** 2) / max(np.sum(means), 1e-30) * chord)
    a_cell = albedo.mean(-1, dtype=np.float64).reshape(nz, 4, ny, 4, nx, 4).mean(axis=(1, 3, 5))
    from optical_models.solvers.grid import THICK_CELL       # (JAX, imported only once a medium is probed)
    # no cell deeper than THICK_CELL: the thick-cell term is 0 whatever the weights (no walk)
    tau_first = 0.0 if tau.max() <= THICK_CELL else first_scattering_depth(
        scene, means, a_cell, tuple(4 * float(v) for v in spacing), origin)
    return tau_cell, s, nx * ny * nz, grey, float(albedo.max()), tau_chord, tau_first


def phase_g(medium):
    """Henyey-Greenstein g of the medium's phase function (0 for isotropic and others)."""
    from .grid_scene import phase_spec
    try:
        spec = phase_spec(medium)
    except Exception:
        return 0.0
    return abs(spec[1]) if isinstance(spec, tuple) else 0.0


def predict(e_ss, structure, g, order):
    """Predicted relative L2 error of S_``order`` on a medium of ``structure`` (medium_structure)."""
    tau_cell, s, tau_first = structure[0], structure[1], structure[6]
    thick = 1.0 - math.exp(-T_THICK * max(tau_first - 1.0, 0.0))
    return e_ss * (R0 + R1 * min(tau_cell, 1.0) + thick + K_STRUCTURE * s + A_ANISO * g ** (order + 2))


def iterations(structure):
    """Sweeps to SOLVE_TOL: source iteration's ln(tol) / ln(rho), rho = a_max·tau_c/(1 + tau_c), at most
    DSA_SWEEPS (the DSA-preconditioned GMRES that method 'auto' hands over to; module docstring)."""
    a_max, tau_chord = structure[4], structure[5]
    rho = a_max * tau_chord / (1 + tau_chord)
    return min(math.log(SOLVE_TOL) / math.log(min(max(rho, 1e-3), 0.999)), DSA_SWEEPS)


def solve_seconds(structure, order):
    """Predicted seconds of an S_order solve (module docstring: three channels cost as one)."""
    return SOLVE_OVERHEAD + C_SWEEP * structure[2] * order * (order + 2) * iterations(structure)
