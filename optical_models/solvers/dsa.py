"""Diffusion synthetic acceleration (DSA) of S_N source iteration (``solvers/ordinates.py``).

After a transport sweep psi^(n+1/2) = Sweep(q0 + a·tau·P psi^n) the error e = psi* - psi^(n+1/2)
obeys the transport equation with the source a·tau·P (psi^(n+1/2) - psi^n).  Its slowly converging
part (the spectral radius of source iteration -> 1 in thick, scattering media) is smooth and nearly
isotropic, so DSA solves that equation in the diffusion (P1) approximation for the scalar flux

    -∇·(D ∇F) + sigma_a F = a·tau·(phi^(n+1/2) - phi^n),   D = 1/(3 (tau - g1·a·tau)),
    phi = Σ_k w_k psi_k,   Marshak vacuum boundaries F/2 + D ∂F/∂n = 0,

and adds the isotropic correction psi^(n+1) = psi^(n+1/2) + F/4π (Alcouffe 1977; Adams & Larsen,
Prog. Nucl. Energy 40, 2002).  At the fixed point phi^(n+1/2) = phi^n, so F = 0: the accelerated
iteration has the transport fixed point and only converges faster.  The diffusion operator is P1's
(``harmonics._operator_p1``: cell-centred finite volumes, harmonic-mean face coefficients, D's
extinction floored at ``harmonics.default_floor``) solved by its Jacobi-preconditioned CG
(``harmonics._pcg``, relative residual ``CG_TOL``) under ``jax.lax.custom_linear_solve``, so the
correction is linear in its source (a Krylov method may linearise it).

Where it fails: the diffusion operator is not derived from the sweep's closure ("inconsistent"
DSA), which in optically thick cells (tau·Δ >> 1) of scattering media loses effectiveness and can
even amplify some error modes; in vacuum regions the floored D makes F a poor (but harmless, being
multiplied by a·tau ~ 0) estimate.  The solver's probe measures the accelerated contraction and
``method`` 'auto' hands over to GMRES where it is slow.
"""
import jax
import jax.numpy as jnp
import numpy as np

from . import grid, harmonics

CG_TOL = 1e-3               # relative 2-norm residual of the diffusion solve
CG_MAX = 300                # its most CG steps


def operator(medium, g1):
    """(sigma_a, D) [z, y, x, C] of the correction's diffusion equation for the medium (scaled by delta-M
    where the solve is) and the phase function's mean cosine g1 (module docstring)."""
    sig, scat = medium.sigma_t, medium.albedo * medium.sigma_t
    floor = harmonics.default_floor(medium)
    return sig - scat, 1.0 / (3 * jnp.maximum(sig - float(g1) * scat, floor))


def correction(acc, spacing, w, scat, delta):
    """F/4π per cell [N, C] for the change delta = psi^(n+1/2) - psi^n [K, N, C] of one sweep; acc =
    (sigma_a, D) from ``operator``, w [K] the quadrature weights, scat = a·tau [N, C]."""
    sig_a, D = acc
    shape = sig_a.shape[:3]
    apply, diag = harmonics._operator_p1(sig_a, D, spacing, shape)
    rhs = (scat * jnp.einsum("k,knc->nc", w, delta)).reshape((1,) + sig_a.shape)
    F = jax.lax.custom_linear_solve(apply, rhs, lambda mv, b: harmonics._pcg(mv, b, diag, CG_TOL, CG_MAX)[0],
                                    symmetric=True)
    return F.reshape(scat.shape) / (4 * np.pi)


def mean_cosine(phase):
    """g1 of the (possibly delta-M truncated) phase function."""
    return float(grid.legendre_moments(phase, 1)[1])
