"""The lights' first-collision source of a solver grid, taken from a finer grid of the same medium.

The solvers' first-collision source is a·sigma_t·phi_d per cell, phi_d the voxel-averaged uncollided
fluence of the point and directional lights (``grid.direct_fluence``).  On a coarse grid of a
structured medium that source is biased: the block-averaged extinction spreads a thin sheet over the
whole cell, so its light is stopped by the cell's mean optical depth instead of by the sheet's, and
the cells behind it see the shadow of the mean (Jensen: the mean of e^-tau over the columns of a cell
is larger than e^-(mean tau)).  Here the uncollided fluence is computed on the finer grid (the
supersampled medium the coarse one is block-averaged from) and handed to the coarse grid as the
scattering-weighted cell average

    phi_cell = <a·sigma_t·phi_d>_fine / <a·sigma_t>_fine          (plain <phi_d> where <a·sigma_t> = 0)

so that a·sigma_t·phi_cell·V, the power each coarse cell scatters first, is the fine grid's.
Measured (32³ S4/S8 on the 32³-resampled smoke of ``benchmarks.grid_solvers``, sun only): the
first-collision power of the grid's own walk is 3080, that of a 2x finer grid 2934, a 4x finer one
2834 (isotropic 64x128x64 cells: 2783); the image's relative L2 error against dvr_multiple_mc
(16384 spp, noise removed) 0.055 -> 0.026 with the 2x grid (image mean +4.6% -> +1.9%), 0.0245 with the 4x
one.  Cost: the walk of the 2x grid's 262144 cells, 0.29 s against the 32³ grid's own 0.03 s (one light,
2 shared cores at load ~6), of a 2-5 s S8 solve.
"""
import numpy as np
import jax.numpy as jnp

from optical_models.errors import InputError
from . import grid


def lights(medium, local_lights, fine=None):
    """The solvers' uncollided light of ``local_lights`` on ``medium``: ``grid.direct_fluence`` on its own
    grid, or with ``fine`` (the same medium on f x f x f times the cells) ``direct_fluence(fine, ., f, medium)``."""
    if fine is None:
        return grid.direct_fluence(medium, local_lights)
    ratio = np.asarray(fine.shape, float) / np.asarray(medium.shape, float)
    if not (np.all(ratio == ratio[0]) and ratio[0] >= 1 and ratio[0] == int(ratio[0])):
        raise InputError("first collision: field 'fine': shape %s is not an integer multiple of the grid %s on "
                         "every axis" % (fine.shape, medium.shape))
    return direct_fluence(fine, local_lights, int(ratio[0]), medium)


def direct_fluence(fine, local_lights, factor, coarse):
    """``grid.DirectField`` of ``local_lights`` (point and directional) on ``coarse``, the grid ``fine``
    block-averaged by ``factor`` (only its geometry is read):
    per light the scattering-weighted cell average of ``fine``'s uncollided fluence (module docstring).
    A point light's component direction is the one from the light to the coarse cell's centre."""
    f = int(factor)
    field = grid.direct_fluence(fine, local_lights)
    if f == 1:
        return field
    n, nc = int(np.prod(coarse.shape)), fine.channels
    scat = fine.albedo * fine.sigma_t
    weight = grid.block_mean(scat, f)
    has = weight > 0
    comps, total = [], jnp.zeros(coarse.shape + (nc,), jnp.float32)
    for light, (d, phi) in zip(local_lights, field.components):
        phi = phi.reshape(fine.shape + (nc,))
        cell = jnp.where(has, grid.block_mean(scat * phi, f) / jnp.where(has, weight, 1.0), grid.block_mean(phi, f))
        if isinstance(light, grid.DirectionalLight):
            direction = d
        else:
            v = jnp.asarray(coarse.centers().reshape(-1, 3), jnp.float32) - jnp.asarray(light.position, jnp.float32)
            direction = v / jnp.maximum(jnp.linalg.norm(v, axis=1, keepdims=True), 1e-30)
        comps.append((direction, cell.reshape(n, nc)))
        total = total + cell
    return grid.DirectField(comps, total)
