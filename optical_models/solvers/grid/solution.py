"""A grid solve's result (``Solution``), the phase functions the solvers evaluate, and the
convergence bookkeeping (``finish``) every solver ends with.
"""
import dataclasses
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from optical_models.errors import InputError

from .medium import GridMedium


def phase_eval(phase, cos):
    """Phase function p(cos θ) normalised to 1 over the sphere; θ between propagation directions.
    ('legendre', chi): the series Σ_l (2l+1)/4π·chi_l·P_l(cos θ) (a delta-M truncated phase function)."""
    if phase == "isotropic":
        return jnp.full_like(cos, 1.0 / (4 * np.pi))
    if phase == "blinn":
        th = jnp.arccos(jnp.clip(cos, -1.0, 1.0))
        return (8.0 / (3 * np.pi)) * (jnp.sin(th) - th * jnp.cos(th)) / (4 * np.pi)
    if isinstance(phase, (tuple, list)) and len(phase) == 2 and phase[0] == "hg":
        g = float(phase[1])
        if not -1 < g < 1:
            raise InputError("phase: HG g = %r is not in (-1, 1)" % (g,))
        return (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * cos) ** 1.5)
    if isinstance(phase, (tuple, list)) and len(phase) == 2 and phase[0] == "legendre":
        chi = np.asarray(phase[1], np.float64)        # a truncated series (solvers.delta_m)
        p, p_prev, p_cur = 0.0, jnp.ones_like(cos), cos
        for l, c in enumerate(chi):
            p_l = p_prev if l == 0 else p_cur
            p = p + (2 * l + 1) * float(c) / (4 * np.pi) * p_l
            if l >= 1:
                p_prev, p_cur = p_cur, ((2 * l + 1) * cos * p_cur - l * p_prev) / (l + 1)
        return p
    raise InputError("phase: %r is not 'isotropic', ('hg', g), 'blinn' or ('legendre', moments)" % (phase,))


def legendre_moments(phase, lmax=3, n=128):
    """g_l = 2π ∫ p(μ) P_l(μ) dμ, l = 0..lmax (g_0 = 1, g_1 the mean cosine), by Gauss-Legendre on phase_eval."""
    if phase == "isotropic":
        return np.eye(lmax + 1)[0]
    if isinstance(phase, (tuple, list)) and phase[0] == "hg":
        return float(phase[1]) ** np.arange(lmax + 1)
    if isinstance(phase, (tuple, list)) and phase[0] == "legendre":
        chi = np.zeros(lmax + 1)
        k = min(len(phase[1]), lmax + 1)
        chi[:k] = np.asarray(phase[1], np.float64)[:k]
        return chi
    mu, w = np.polynomial.legendre.leggauss(n)
    p = np.asarray(phase_eval(phase, jnp.asarray(mu, jnp.float32)), np.float64)
    return np.array([2 * np.pi * np.sum(w * p * np.polynomial.legendre.Legendre.basis(l)(mu))
                     for l in range(lmax + 1)])


@dataclasses.dataclass
class Solution:
    """A grid solve: fields [z, y, x, C] (see the module docstring) and diagnostics."""
    medium: GridMedium
    emission: object
    direct: object
    scatter: object
    method: str
    iterations: object = 0
    residual: object = 0.0
    converged: object = True
    solve_time: float = 0.0
    info: dict = dataclasses.field(default_factory=dict)
    radiance: object = None            # ordinates: [K, z, y, x, C] collided + sky radiance
    directions: object = None          # ordinates: [K, 3]
    weights: object = None             # ordinates: [K]
    phase: object = "isotropic"
    direct_components: list = None
    sky: object = 0.0                  # a·tau·phi_sky/4π (see the module docstring)
    flux_ms: object = None             # net flux of the collided radiance, [3 (x, y, z), z, y, x, C]
                                       # (ordinates: Σ_k w_k Ω_k psi_k; P-N: Fick's law)

    @property
    def g(self):
        """Isotropic source E_C + S of eq16 (radiance per unit length)."""
        return self.emission + self.scatter

    def source(self, omega):
        """g(X, ω) = E_C + S(X, ω) for light propagating along ``omega`` (unit 3-vector), [z, y, x, C]."""
        if self.radiance is None or self.phase == "isotropic":
            return self.g
        w = jnp.asarray(omega, jnp.float32)
        w = w / jnp.linalg.norm(w)
        m = self.medium
        scat = m.albedo * m.sigma_t
        p = phase_eval(self.phase, jnp.asarray(self.directions) @ w)           # [K]
        p = p / jnp.sum(jnp.asarray(self.weights) * p)
        total = jnp.einsum("k,kzyxc->zyxc", jnp.asarray(self.weights) * p, self.radiance)
        for dirs, phi in self.direct_components or []:
            cos = (dirs @ w) if dirs.ndim == 1 else jnp.sum(dirs * w, -1)
            pc = phase_eval(self.phase, cos)
            total = total + (jnp.reshape(pc, (-1, 1)) * phi).reshape(m.shape + (m.channels,))
        return self.emission + scat * total

    def summary(self):
        return ("%s: %s iterations, residual %.3g, converged %s, %.3f s"
                % (self.method, self.iterations, float(self.residual), bool(self.converged), self.solve_time))


THICK_CELL = 1.0


def first_scattering_depth(medium, first, thick=THICK_CELL):
    """(tau_first, thick_share, tau_max) of a GridMedium and its first-scattering source ``first``
    [z, y, x, C] (a Solution's ``direct + sky``): the optical depth of its cells (extinction times the
    longest side) averaged with the weight of the first scattering each holds (all channels), the
    share of that first scattering in cells deeper than ``thick``, and the deepest cell. Cell-averaged
    moments misstate S_ms where the share is large (the collided radiance falls steeply inside such
    cells; ``benchmarks/grid_thick_cells.py``). (0, 0, tau_max) with no light."""
    tau = np.asarray(medium.sigma_t, np.float64) * max(medium.spacing)
    first = np.broadcast_to(np.asarray(first, np.float64), tau.shape)
    total = float(first.sum())
    if not total > 0:
        return 0.0, 0.0, float(tau.max())
    return float((first * tau).sum() / total), float(first[tau > thick].sum() / total), float(tau.max())


def concrete(x):
    return not isinstance(x, jax.core.Tracer)


def finish(sol, t0, max_iter, hint="raise max_iter or use method='gmres'"):
    """Time the solve and warn (never silently) on non-convergence when values are concrete.

    ``hint``: the advice the warning gives (the default is zonal's: fixed point -> GMRES).
    """
    if concrete(sol.scatter):
        jax.block_until_ready(sol.scatter)
        sol.solve_time = time.perf_counter() - t0
        sol.iterations = int(np.max(np.asarray(sol.iterations)))
        sol.residual = float(np.max(np.asarray(sol.residual)))
        sol.converged = bool(np.all(np.asarray(sol.converged)))
        if not np.all(np.isfinite(np.asarray(sol.scatter))):
            raise FloatingPointError("%s: non-finite values in the solution" % sol.method)
        if not sol.converged:
            warnings.warn("%s did not converge (%d iterations, at most %d; relative residual %.3g); "
                          "%s" % (sol.method, sol.iterations, max_iter, sol.residual, hint),
                          RuntimeWarning, stacklevel=3)
    return sol
