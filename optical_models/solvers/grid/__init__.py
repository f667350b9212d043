"""The voxel grid shared by the multiple-scattering solvers (eq15/eq16): medium, lights, traversal, fluence.

Quantities (per channel c, per unit length, consistent with the renderer's
I(D) = I0·T(0,D) + ∫ g(s)·T(s,D) ds):

* ``emission``  E_C(X) = C(X)·tau(X)                       (particle model, §3)
* ``direct``    S_1(X) = a·tau·(1/4π)·phi_d(X)              single scattering of the point and
  directional lights (isotropic average; phi_d = shadowed uncollided fluence, voxel-averaged)
* ``sky``       a·tau·(1/4π)·phi_sky(X)                      single scattering of a uniform Sky
  (each solver's own first-collision sky fluence; 0 without a sky)
* ``scatter``   S(X) = a·tau·(1/4π)·∫ L(X, ω') dω'          all in-scattered light (lights, sky,
  emission, any number of bounces); for anisotropic phase functions see Solution.source(omega)
* ``g`` = E_C + S, the unknown of eq16.

The medium is piecewise constant on the voxels (as the zonal method assumes).
Voxel (ix, iy, iz) is array element [iz, iy, ix] and covers
origin + ([ix, iy, iz] + [0, 1]) * spacing.  Directions are unit vectors in
world (x, y, z) giving the direction light *propagates*.

Modules: ``medium`` (GridMedium and the lights), ``traversal`` (DDA, exact optical depth,
voxel transmittance), ``fluence`` (uncollided light: lights, sky, escape probabilities) and
``solution`` (Solution, phase functions, convergence). Their public names are re-exported here,
so the solvers write ``grid.GridMedium``, ``grid.direct_fluence`` ...
"""
from .fluence import (DirectField, direct_fluence, escape_probability, fibonacci_sphere, first_collision_slopes,
                      line_escape, sky_fluence)
from .medium import DirectionalLight, GridMedium, PointLight, Sky, block_mean, per_channel, split_lights
from .solution import THICK_CELL, Solution, concrete, finish, first_scattering_depth, legendre_moments, phase_eval
from .traversal import mean_chord, optical_depth, phi1, transmittance_from

__all__ = ["DirectField", "direct_fluence", "escape_probability", "fibonacci_sphere", "first_collision_slopes", "line_escape",
           "sky_fluence", "DirectionalLight", "GridMedium", "PointLight", "Sky", "block_mean",
           "per_channel", "split_lights", "THICK_CELL", "Solution", "concrete", "finish", "first_scattering_depth",
           "legendre_moments", "phase_eval",
           "mean_chord", "optical_depth", "phi1", "transmittance_from"]
