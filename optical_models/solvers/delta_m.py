"""Delta-M scaling of a peaked phase function for the grid solvers, and the multiply scattered
source that the renderer's final gather evaluates with the *unscaled* phase function.

Delta-M (Wiscombe 1977) at angular order L: the phase function's Legendre moments chi_l
(HG: g^l) are split into a forward delta of weight f = chi_{L+1} and a truncated series of
moments chi'_l = (chi_l - f)/(1 - f), l <= L; light scattered into the delta is treated as
unscattered. The scaled medium is

    sigma_t' = (1 - a f) sigma_t,   a' = (1 - f) a / (1 - a f),   C' = C / (1 - a f)

(emission E_C = C·tau unchanged), so a'·sigma_t' = (1 - f)·a·sigma_t. L = 1 is delta-Eddington
(f = g²), L = 0 the similarity relation (f = g, isotropic). The solvers solve the scaled medium
with the truncated phase function ('legendre', chi').

The gather (Nakajima & Tanaka 1988, in the renderer's terms): the march attenuates with the
real sigma_t and computes the first scattering exactly (real phase function, real shadow
transmittance), so what the grid must supply is the in-scattering of all light that has
scattered at least once in the *real* medium. That is the scaled solve's collided radiance L'_c
plus the light the scaled problem counts as unscattered although it went through the forward
peak, (phi'_d - phi_d)·δ(ω' - ω_light) per light (phi'_d, phi_d: the uncollided fluence in the
scaled and the real medium). With the real moments g_l:

    S_ms(X, ω) = a·sigma_t·Σ_{l<=L_s} g_l Σ_m c_lm(X) Y_lm(ω),
    c_lm = ∫ [L'_c(ω') + Σ_lights (phi'_d - phi_d) δ(ω' - ω_light)] Y_lm(ω') dω',

Y_lm Dr.Jit's real spherical harmonics (``dr.sh_eval``, passed in as ``basis``). c_lm by solver:
S_N projects its collided ordinates radiance (the LQn sets integrate Y_lm·Y_l'm' exactly up to
l = N/2, measured, so L_s <= N/2); P-N has c_00 from the collided fluence and c_1m = Y_1m(J_c)
from its collided net flux (the P1 form); zonal has c_00 only. The uniform sky's part of the
difference is kept isotropic (Y_00·(phi'_sky - phi_sky)).

With ``first`` (the integrators' ``direct = "grid"``, SHDOM's way) the grid supplies S_1 as well
and the march computes no first scattering: c_lm then also projects the sky's uncollided radiance
of the scaled solve (S_N: its ordinates; P-N and zonal: its fluence, into c_00), and each point
or directional light's peak term is phi'_d itself, so a·sigma_t·p(ω, ω_j)·phi'_d is its first
scattering plus the light the scaled problem moved into the forward peak.
"""
import jax
import jax.numpy as jnp
import numpy as np

from . import first_collision, grid

Y00 = 0.5 / np.sqrt(np.pi)
PEAK_LIGHTS = 4          # at most this many point/directional lights get the exact peak correction
NEGLIGIBLE = 1e-3        # stored order: the first L with |g_l| below this for every l > L


def truncation(phase, order):
    """(f, scaled phase) of delta-M at angular order ``order``: f = chi_{order+1}, scaled phase
    ('legendre', chi'_0..order), or 'isotropic' at order 0. A phase function without a forward
    peak (mean cosine chi_1 <= 0, e.g. blinn, or chi_{order+1} <= 0) is left as it is (f = 0)."""
    chi = grid.legendre_moments(phase, order + 1)
    f = float(chi[order + 1])
    if phase == "isotropic" or not (f > 0 and chi[1] > 0):
        return 0.0, phase
    if order == 0:
        return f, "isotropic"
    return f, ("legendre", tuple(float(c) for c in (chi[:order + 1] - f) / (1 - f)))


def scale_medium(medium, f):
    """The delta-M scaled GridMedium (module docstring); the medium itself when f = 0."""
    if f == 0:
        return medium
    k = 1 - medium.albedo * f
    return grid.GridMedium(medium.sigma_t * k, (1 - f) * medium.albedo / k, medium.emission / k,
                           medium.spacing, medium.origin)


def stored_order(phase, cap):
    """The order L_s of the stored moments: the first L whose higher moments g_l are all below
    NEGLIGIBLE (0 for isotropic scattering), at most ``cap`` (the solver's angular resolution)."""
    g = np.abs(grid.legendre_moments(phase, cap + 1))
    for order in range(cap + 1):
        if np.all(g[order + 1:] < NEGLIGIBLE):
            return order
    return cap


def _directions(d):
    """Light directions as numpy [1 or N, 3] (geometry only: constant under differentiation)."""
    return np.asarray(jax.lax.stop_gradient(jnp.reshape(d, (-1, 3))), np.float64)


def peak_lights(lights):
    """The lights whose forward-peak light the gather scatters with the exact phase function (the
    Nakajima-Tanaka correction): the point and directional lights when there are at most
    PEAK_LIGHTS of them; otherwise none, and their peak light is folded into the moments (the
    truncated series, which puts too much of it backwards)."""
    local, _ = grid.split_lights(lights)
    return local if len(local) <= PEAK_LIGHTS else []


def sh_polynomial(basis, l, normal):
    """Y_lm(n) [R, 2l + 1] at unit vectors n [R, 3] (jnp, differentiable) for the real spherical
    harmonics of ``basis``: Y_lm is a homogeneous polynomial of degree l on the sphere, its monomial
    coefficients fitted (least squares, exact) to ``basis`` at 64 Fibonacci directions."""
    dirs, _ = grid.fibonacci_sphere(64)
    powers = [(a, b, l - a - b) for a in range(l + 1) for b in range(l + 1 - a)]
    mono = lambda v, xp: xp.stack([v[:, 0] ** a * v[:, 1] ** b * v[:, 2] ** c for a, b, c in powers], -1)
    coef = np.linalg.lstsq(mono(dirs, np), basis(dirs)[:, l * l:(l + 1) ** 2], rcond=None)[0]
    return mono(normal, jnp) @ jnp.asarray(coef, jnp.float32)


def collided_moments(solution, real, lights, basis, order, fill, real_fine=None, first=False):
    """(c_lm [z, y, x, C, (order+1)²] of the module docstring, peak [z, y, x, C, J]: phi'_d - phi_d
    of the J ``peak_lights``) for ``solution`` (a solve of the scaled medium) and the ``real``
    (unscaled) GridMedium, None when the solve was not scaled (f = 0; then J = 0 unless ``first``);
    ``real_fine``: the real medium on the finer grid the solve took its first-collision source from
    (phi_d then from it, ``first_collision.lights``). ``first``: the first scattering too (S_1 from
    the grid): the sky's uncollided light in c_lm (S_N: its ordinates; the other solvers: its
    fluence, isotropic) and phi'_d itself as the peak of every point and directional light.
    ``basis(dirs [R, 3]) -> [R, (order+1)²]``; ``fill(values, valid)`` gives cells without
    scatterers their neighbours' values."""
    m = solution.medium
    n, nc = int(np.prod(m.shape)), m.channels
    nsh = (order + 1) ** 2
    scat = m.albedo * m.sigma_t
    valid = jax.lax.stop_gradient(scat > 1e-6 * jnp.maximum(jnp.max(scat), 1e-30))
    s_ms = jnp.maximum(solution.scatter - solution.direct - (0.0 if first else solution.sky), 0.0)
    c0 = Y00 * 4 * np.pi * jnp.where(valid, s_ms / jnp.where(valid, scat, 1.0), 0.0)
    c0 = c0.reshape(n, nc)
    higher = jnp.zeros((n, nc, nsh - 1), c0.dtype)
    if order > 0 and solution.radiance is not None:                    # S_N: project the ordinates
        psi = solution.radiance - (0.0 if first else solution.info.get("sky_radiance", 0.0))
        B = basis(np.asarray(solution.directions))[:, 1:nsh] * np.asarray(solution.weights)[:, None]
        higher = jnp.einsum("km,knc->ncm", jnp.asarray(B, jnp.float32), psi.reshape(psi.shape[0], n, nc))
    elif order > 0 and solution.flux_ms is not None:                   # P-N: c_1m = Y_1m(J_c)
        A = basis(np.eye(3))[:, 1:4]                                   # [axis a, m]
        J = jnp.moveaxis(solution.flux_ms.reshape(3, n, nc), 0, -1)
        higher = higher.at[..., :3].set(J @ jnp.asarray(A, jnp.float32))
        slab = solution.info.get("slab_moments")
        if slab is not None and order >= 2:                            # SP3: c_lm = f_l·Y_lm(n), l = 2, 3
            normal = jnp.moveaxis(slab[0].reshape(3, n), 0, -1)
            for l, f in ((2, slab[1]), (3, slab[2]))[:order - 1]:
                y = sh_polynomial(basis, l, normal)                    # [n, 2l + 1]
                higher = higher.at[..., l * l - 1:(l + 1) ** 2 - 1].set(f.reshape(n, nc)[..., None] * y[:, None, :])
    c = jnp.concatenate([c0[..., None], higher], -1)
    peaks = []
    if real is not None or first:       # scaled: the forward-peak light; first: all the uncollided light
        local, sky = grid.split_lights(lights)
        exact = len(peak_lights(lights)) > 0
        unscattered = [0.0] * len(local) if first else [
            phi for _, phi in first_collision.lights(real, local, real_fine).components]
        for (d, phi_s), phi_r in zip(solution.direct_components, unscattered):
            if exact:
                peaks.append((phi_s - phi_r).reshape(n, nc))
            else:
                B = jnp.asarray(basis(_directions(d))[:, :nsh], jnp.float32)        # [1 or N, nsh]
                c = c + (phi_s - phi_r)[..., None] * B[:, None, :]
        if sky is not None and not first:
            phi_sky = 4 * np.pi * jnp.where(valid, solution.sky / jnp.where(valid, scat, 1.0), 0.0)
            d_sky = phi_sky - grid.sky_fluence(real, sky)
            c = c.at[..., 0].add(Y00 * d_sky.reshape(n, nc))
    peak = jnp.stack(peaks, -1) if peaks else jnp.zeros((n, nc, 0), c.dtype)
    both = jnp.concatenate([c, peak], -1)
    k = both.shape[-1]
    valid = jnp.repeat(valid.reshape(n, nc), k, axis=-1).reshape(m.shape + (nc * k,))
    both = fill(jnp.where(valid, both.reshape(valid.shape), 0.0), valid).reshape(m.shape + (nc, k))
    return both[..., :nsh], both[..., nsh:]


def source_moments(solution, real, lights, phase, basis, order, fill, real_fine=None, first=False):
    """The gather's field [z, y, x, C·(order+1)² + C·J]: first g_l·c_lm (channel-major), then
    phi'_d - phi_d of the J ``peak_lights`` (light-major):
    S_ms(X, ω) = a·sigma_t·(Σ_k v[c·n_sh + k]·Y_k(ω) + Σ_j p(ω, ω_j)·v[C·n_sh + j·C + c]);
    ``first``: S_1 + S_ms (``collided_moments``)."""
    c, peak = collided_moments(solution, real, lights, basis, order, fill, real_fine, first)
    g = grid.legendre_moments(phase, order)
    gl = np.concatenate([np.full(2 * l + 1, g[l]) for l in range(order + 1)])
    c = c * jnp.asarray(gl, jnp.float32)
    shape = c.shape[:3]
    return jnp.concatenate([c.reshape(shape + (-1,)), jnp.moveaxis(peak, -1, -2).reshape(shape + (-1,))], -1)
