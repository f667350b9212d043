"""Multiple scattering from a grid solve, rendered through the ray-march core.

    g(X, ω) = E(X) + S_1(X, ω) + S_ms(X)

E = C·tau and the single-scattering source S_1 = a·tau·p·L·T_light (eq14) are
the ladder's own terms (``terms.SingleScatter``: exact shadow feelers or the
light cache, at full resolution); S_ms, the in-scattered radiance of two or
more bounces (eq15), comes from a solver on a voxel grid and is looked up
trilinearly:

  ``dvr_zonal``               eq16, isotropic (``optical_models.solvers.zonal``)
  ``dvr_discrete_ordinates``  S_N sweeps, ``order`` N (``solvers.ordinates``)
  ``dvr_pn``                  spherical harmonics P_N, ``order`` N (``solvers.harmonics``)

S_ms = S - S_1,grid, where S is the solver's in-scattered source and S_1,grid
its own (voxel-averaged) single scattering of the lights and the sky, so the
sharp single-scattering detail never depends on the grid resolution. The grid
stores the multiply scattered *radiance* L_ms = S_ms / (a·tau) (angular mean),
which is smooth, and the march multiplies it by the full-resolution a·tau at
each sample: S_ms(X) = a(X)·tau(X)·L_ms(X). (Interpolating S_ms itself would
smear scattered light from coarse cells into the empty space around thin
structures.) Cells with no scatterers take L_ms from their neighbours. For an
anisotropic phase function (mean cosine g1) and a solver that resolves angles
(discrete ordinates: the collided net flux J_ms) the grid also stores the first
moment L_ms1 = 3·g1·J_ms/4π and S_ms(X, ω) = a·tau·(L_ms0 + ω·L_ms1) (the P1
form of the collided radiance, exact in g1); zonal and P-N store the angular
mean only. (MCML slab, g = 0.75, S4: diffuse R +40% -> -29%, total T -26% -> -5%.)

The medium is resampled on ``resolution`` voxels along its longest axis
(default: its own grid, at most 16), or on ``resolution = "nx ny nz"`` voxels
(e.g. a wide thin slab), by 2x supersampling and block averaging.
Lights: directional, point and constant (sky) emitters. The solution is
cached per scene state (media and emitter parameter values) and re-solved
only when they change; ``export`` writes L_ms as a Mitsuba .vol.

Gradients (mi.render, reverse and forward mode) flow through E, S_1, the
attenuation, the local a·tau of S_ms and the solve itself: L_ms is the JAX
function (block average, solve, L_ms extraction) of the medium's supersampled
(sigma_t, albedo, emission), joined to Dr.Jit with ``dr.wrap(source='drjit',
target='jax')`` and differentiated through the solvers' implicit adjoints. The
march reads a grad-enabled copy of L_ms; after the replay its gradient is sent
through the wrapped solve to the medium's parameters (``render_backward``), or
the solve's tangent is set on it before the march (``render_forward``).
"""
import os
import warnings

import drjit as dr
import mitsuba as mi
import numpy as np

from optical_models.errors import InputError
from . import media as _media
from . import terms as _terms
from .grid_scene import EMITTER_SAMPLES, MAX_CELLS, fine_samples, parse_resolution, phase_spec, refuse_opaque_inside, scene_lights
from .ladder import SINGLE_SCATTER_ROWS, SingleScatter, plugin_doc, read_choice, read_number
from .params import register_integrator



def _state(scene):
    """Identity of the current parameter values of the scene's media and emitters."""
    return _media.parameter_state(_media.scene_media(scene) + list(scene.emitters()))


def fill_from_neighbours(values, valid):
    """Give invalid cells of a [z, y, x, C] grid the mean of their valid face neighbours, one
    ring per pass, until every cell is reached (jnp; differentiable in the values)."""
    import jax
    import jax.numpy as jnp
    edges = []
    for axis in range(3):
        for shift in (1, -1):
            keep = np.ones(values.shape[:3] + (1,), bool)
            keep[(slice(None),) * axis + (0 if shift == 1 else -1,)] = False      # no wrap-around
            edges.append((axis, shift, jnp.asarray(keep)))

    def one(_, state):
        values, valid = state
        total, count = jnp.zeros_like(values), jnp.zeros_like(values)
        for axis, shift, keep in edges:
            ok = jnp.roll(valid, shift, axis) & keep
            total = total + jnp.where(ok, jnp.roll(values, shift, axis), 0.0)
            count = count + ok
        fill = ~valid & (count > 0)
        return jnp.where(fill, total / jnp.maximum(count, 1), values), valid | fill
    values, valid = jax.lax.fori_loop(0, sum(values.shape[:3]), one, (values, valid))
    return jnp.where(valid, values, 0.0)


def multiple_scatter(solution, g1=0.0):
    """The multiply scattered radiance as [z, y, x, C] (isotropic) or [z, y, x, 4C] (jnp):
    L_ms0 = (S - the solver's own single scattering of lights and sky) / (a·tau) >= 0 and, when the
    solver resolves angles (``flux_ms``) and the phase function's mean cosine g1 != 0, the first
    moment L_ms1 = 3·g1·J_ms/4π per channel (x, y, z), so that S_ms(ω) = a·tau·(L_ms0 + ω·L_ms1)
    (the P1 form of the collided radiance through the exact g1). Cells without scatterers are
    filled from their neighbours."""
    import jax
    import jax.numpy as jnp
    m = solution.medium
    s_ms = jnp.maximum(solution.scatter - solution.direct - solution.sky, 0.0)
    scat = m.albedo * m.sigma_t
    valid = jax.lax.stop_gradient(scat > 1e-6 * jnp.maximum(jnp.max(scat), 1e-30))
    field = jnp.where(valid, s_ms / jnp.where(valid, scat, 1.0), 0.0)
    if solution.flux_ms is not None and g1 != 0:
        moment = 3 * g1 / (4 * np.pi) * jnp.moveaxis(solution.flux_ms, 0, -1)          # [z, y, x, C, 3]
        field = jnp.concatenate([field, moment.reshape(moment.shape[:3] + (-1,))], -1)
        valid = jnp.concatenate([valid, jnp.repeat(valid, 3, axis=-1)], -1)
    return fill_from_neighbours(field, valid)


class GridScatter:
    """Source term S_ms(X, ω) = a(X)·tau(X)·(L_ms0(X) + ω·L_ms1(X)) >= 0: trilinear lookup of the
    multiply scattered radiance grid over ``bbox`` (a [z, y, x, C] tensor, or [z, y, x, 4C] with the
    first moment, see ``multiple_scatter``), times the full-resolution a·tau; ω = wi, the direction
    the light propagates towards the sensor."""

    def __init__(self, radiance, bbox, channels):
        with dr.resume_grad():   # the march may be built under suspend_grad (a primal pass)
            self.texture = mi.Texture3f(radiance, use_accel=False)
        self.channels, self.moment = channels, radiance.shape[-1] == 4 * channels
        to_world = mi.ScalarAffineTransform4f().translate(bbox.min).scale(bbox.extents())
        self.to_local = mi.AffineTransform4f(to_world.inverse())
        self.bbox = mi.BoundingBox3f(mi.Point3f(bbox.min), mi.Point3f(bbox.max))

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission, medium, active):
        p = mi.Point3f(dr.detach(p))
        inside = mi.Bool(active) & self.bbox.contains(p)
        v = self.texture.eval(self.to_local @ p, inside)
        nc = self.channels

        def radiance(c):
            if not self.moment:
                return v[c]
            return v[c] + wi.x * v[nc + 3 * c] + wi.y * v[nc + 3 * c + 1] + wi.z * v[nc + 3 * c + 2]
        s = mi.Spectrum(*[radiance(min(i, nc - 1)) for i in range(dr.size_v(mi.Spectrum))])
        return dr.select(inside, albedo * sigma_t * dr.maximum(s, 0), 0)


class GridSolverIntegrator(SingleScatter):
    """E + S_1 (ladder terms) + S_ms from ``solve`` (see the module docstring)."""

    def __init__(self, props):
        super().__init__(props)
        n = self.name
        max_cells = int(read_number(props, n, "max_cells", MAX_CELLS, int, lo=1))
        self.resolution = parse_resolution(props.get("resolution", 0), n, max_cells)
        self.order = None
        if self.orders:
            self.order = int(read_number(props, n, "order", self.default_order, int))
            if self.order not in self.orders:
                raise InputError("integrator %s: field 'order': %d is not one of %s"
                                 % (n, self.order, ", ".join(map(str, self.orders))))
        self.settings = dict(tol=read_number(props, n, "tol", self.default_tol, lo=0, hi=0.5, open_lo=True),
                             max_iter=int(read_number(props, n, "max_iter", self.default_max_iter, int, lo=1,
                                                      hi=10 ** 6)))
        if self.methods:
            self.settings["method"] = read_choice(props, n, "method", self.methods[0], self.methods)
        self.emitter_samples = int(read_number(props, n, "emitter_samples", EMITTER_SAMPLES, int, lo=1, hi=4096))
        self.export = props.get("export", "")
        self.solution, self._state, self.radiance = None, None, None

    orders, default_order, methods = (), None, ()

    def _medium(self, scene):
        media = _media.scene_media(scene)
        if len(media) != 1:
            raise InputError("integrator %s: the grid solvers need exactly one medium in the scene (got %d)"
                             % (self.name, len(media)))
        return media[0]

    def _radiance(self, sigma_t, albedo, emission, primal=None):
        """L_ms (jnp) of the fine samples: block average, solve, multiple_scatter. Differentiable
        (the solvers' implicit adjoints); concrete inputs keep the Solution and may reuse ``primal``."""
        import jax.numpy as jnp
        from optical_models.solvers import grid
        if primal is not None and grid.concrete(sigma_t):
            return jnp.asarray(primal)
        spacing, origin, _ = self._geometry
        gm = grid.GridMedium(sigma_t, albedo, emission, spacing, origin).block_average(2)
        solution = self.solve(gm, self._lights, self._phase)
        if grid.concrete(solution.scatter):
            self.solution = solution
            if not solution.converged:
                warnings.warn("integrator %s: the grid solve did not converge (%s)" % (self.name, solution.summary()))
        return multiple_scatter(solution, self._g1)

    def solve_scene(self, scene):
        """The multiply scattered radiance L_ms of the scene's (single) medium as a [z, y, x, C]
        tensor and the medium's bbox; solved once per scene state."""
        state = (id(scene), _state(scene))
        if self._state == state:
            return self.radiance, self._geometry[2]
        import jax.numpy as jnp
        medium = self._medium(scene)
        refuse_opaque_inside(scene, medium, self.name)
        with dr.suspend_grad():
            samples, self._geometry = fine_samples(scene, medium, self.resolution)
        center = np.array(self._geometry[2].center(), np.float64).reshape(-1)
        self._lights = scene_lights(scene, self.name, center, self.emitter_samples)
        self._phase = phase_spec(medium)
        from optical_models.solvers.grid import legendre_moments
        self._g1 = float(legendre_moments(self._phase, 1)[1])
        self._channels = int(samples[0].shape[-1])
        radiance = np.asarray(self._radiance(*(jnp.asarray(np.array(v)) for v in samples)), np.float32)
        self.radiance, self._state = mi.TensorXf(radiance), state
        self._cache = (None, None)              # a march built on an older L_ms is stale
        if self.export:
            self._export(self.export)
        return self.radiance, self._geometry[2]

    def attached_radiance(self, scene):
        """L_ms as a function of the medium's parameters (``dr.wrap`` of the JAX solve), or None
        when no parameter of the medium is differentiated."""
        self.solve_scene(scene)
        samples, _ = fine_samples(scene, self._medium(scene), self.resolution)
        if not any(dr.grad_enabled(v) for v in samples):
            return None
        primal = np.array(self.radiance)
        return dr.wrap(source="drjit", target="jax")(lambda *v: self._radiance(*v, primal=primal))(*samples)

    def _attach(self, scene):
        """Prepare a differentiated render: the march reads a grad-enabled copy of L_ms, whose
        gradient ``attached_radiance`` carries on to the medium. Returns that graph or None."""
        graph = self.attached_radiance(scene)
        if graph is not None and not dr.grad_enabled(self.radiance):
            dr.enable_grad(self.radiance)
            self._cache = (None, None)          # rebuild the march around the grad-enabled radiance
        self.marcher(scene)                     # (before any tangents are propagated)
        return graph

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        graph = self._attach(scene)
        super().render_backward(scene, params, grad_in, sensor, seed, spp)
        if graph is not None:   # dI/dL_ms from the march, then through the solve to the parameters
            dr.set_grad(graph, dr.grad(self.radiance))
            dr.clear_grad(self.radiance)
            dr.enqueue(dr.ADMode.Backward, graph)
            dr.traverse(dr.ADMode.Backward)

    def forward_tangents(self, scene):
        graph = self._attach(scene)
        if graph is None:
            return None

        def to_march():   # dL_ms = (dL_ms/dθ)·dθ from the solve, pushed into the march's texture
            dr.set_grad(self.radiance, dr.grad(graph))
            dr.enqueue(dr.ADMode.Forward, self.radiance)
            dr.traverse(dr.ADMode.Forward, dr.ADFlag.ClearEdges)
        return to_march

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        image = super().render_forward(scene, params, sensor, seed, spp)
        self._cache = (None, None)   # the forward pass consumed the texture's AD edges
        return image

    def _export(self, path):
        from optical_models.io.volumes import Volume, save_volume
        m = self.solution.medium
        save_volume(os.fspath(path), Volume(np.array(self.radiance), m.spacing, m.origin))

    def source(self, scene):
        radiance, bbox = self.solve_scene(scene)
        return _terms.add(super().source(scene), GridScatter(radiance, bbox, self._channels))

    def marcher(self, scene):
        if self._cache[0] is scene and self._state != (id(scene), _state(scene)):
            self._cache = (None, None)   # parameters changed: re-solve
        return super().marcher(scene)

    def to_string(self):
        return "%s, resolution=%s, order=%s]" % (super().to_string()[:-1], self.resolution or "auto",
                                                 self.order)


GRID_ROWS = """\
     * - resolution
       - |int| or |string|
       - Solver voxels along the medium's longest axis, or ``"nx ny nz"``; 0: the medium's own grid,
         at most 16 (Default: 0)
     * - max_cells
       - |int|
       - Budget of solver voxels; a finer ``resolution`` is refused before anything is allocated
         (Default: 262144 = 64³)
     * - emitter_samples
       - |int|
       - Solver lights per area light or envmap (sampled from the medium's centre), 1..4096
         (Default: 64)
     * - export
       - |string|
       - Write the multiply scattered radiance L_ms as a Mitsuba .vol to this path (Default: none)
     * - tol
       - |float|
       - Relative tolerance of the solve, in (0, 0.5] (Default: %s)
     * - max_iter
       - |int|
       - Most iterations of the solve; non-convergence warns (Default: %d)
"""

GRID_PROSE = """\
g(X, ω) = E + S_1 + S_ms (module docstring): E and S_1 are the ``dvr_single_scatter`` terms at full
resolution, S_ms = a·tau·L_ms the solver's multiple scattering on the grid, looked up trilinearly.
Opaque surfaces are lit as by the rungs (one emitter sample, volpath's one bounce).

Lights: directional, point and constant emitters enter the solve as they are; area, spot and envmap
emitters as ``emitter_samples`` sampled solver lights (``grid_scene.sampled_lights``: exact at the
medium's centre, the emitter's cosine and the spot's falloff across the medium are missed).
Measured (``python -m benchmarks.grid_emitters``: dvr cube, optical depth 4, albedo 0.9, zonal 8³,
relative L2 against dvr_multiple_mc at 1024 spp, whose own noise is 0.027-0.035): directional
0.041, area 0.078, spot 0.164 (image mean +17%: the falloff), envmap 0.044; single scattering
alone 0.57, 0.57, 0.60, 0.12.

**Where it fails.** Other emitters are refused in one line naming the emitter. One medium per scene, with null boundaries and no surface inside its bounding box (refused in one
line naming the shape). Opaque surfaces outside the medium shadow S_1 (exact feelers) but not the
grid's S_ms. Multiple scattering between surfaces and the medium is absent. The grid's error
(resolution, angular order) is in the module docstring and the README.
"""


def grid_doc(title, extra_rows, tol, max_iter, equation):
    return plugin_doc(title, extra_rows + GRID_ROWS % (tol, max_iter) + SINGLE_SCATTER_ROWS,
                      equation + GRID_PROSE)


class Zonal(GridSolverIntegrator):
    __doc__ = grid_doc("Zonal method, isotropic multiple scattering (``dvr_zonal``)", """\
     * - method
       - |string|
       - ``auto`` (fixed point while the spectral radius of a·F < 0.9, else GMRES), ``fixed_point``
         or ``gmres`` (Default: ``auto``)
""", 1e-5, 500, """\
Max eq16: g(X_i) = E(X_i) + a(X_i)·Σ_j F_ij·g(X_j)·V_j/V_i, form factors F_ij by exchange areas
(balanced to exact conservation). The zonal method is isotropic: it has no angular ``order``
(the parameter is refused), and an anisotropic phase function's multiple scattering is treated
as isotropic (a warning says so).
""")
    name = "dvr_zonal"
    default_tol, default_max_iter, methods = 1e-5, 500, ("auto", "fixed_point", "gmres")

    def solve(self, gm, lights, phase):
        from optical_models.solvers.zonal import solve_zonal
        if phase != "isotropic":
            warnings.warn("dvr_zonal: the zonal method (eq16) assumes isotropic scattering; the "
                          "multiple scattering of phase %r is treated as isotropic" % (phase,))
        return solve_zonal(gm, lights, **self.settings)


class DiscreteOrdinates(GridSolverIntegrator):
    __doc__ = grid_doc("Discrete ordinates S_N (``dvr_discrete_ordinates``)", """\
     * - order
       - |int|
       - N of the level-symmetric quadrature: 2, 4, 6 or 8 (Default: 4)
     * - method
       - |string|
       - ``auto``, ``source_iteration`` or ``gmres`` (Default: ``auto``)
""", 1e-4, 200, """\
The transport equation (eq15) swept along the N(N+2) directions of the S_N set, in-scattering
by the medium's phase function; the first angular moment of the collided radiance is kept for
anisotropic phase functions. Ray effects at low order in thin media (a warning says so).
""")
    name = "dvr_discrete_ordinates"
    orders, default_order, default_tol, default_max_iter = (2, 4, 6, 8), 4, 1e-4, 200
    methods = ("auto", "source_iteration", "gmres")

    def solve(self, gm, lights, phase):
        from optical_models.solvers.ordinates import solve_ordinates
        return solve_ordinates(gm, lights, order=self.order, phase=phase, **self.settings)


class SphericalHarmonics(GridSolverIntegrator):
    __doc__ = grid_doc("Spherical harmonics P_N (``dvr_pn``)", """\
     * - order
       - |int|
       - 1 (P1, diffusion) or 3 (SP3) (Default: 1)
""", 1e-5, 2000, """\
The collided fluence of eq15 in the P1 (diffusion) or SP3 approximation, solved by
preconditioned conjugate gradients; the phase function enters through its Legendre moments.
Diffusion is poor in thin or strongly absorbing media and near boundaries.
""")
    name = "dvr_pn"
    orders, default_order, default_tol, default_max_iter = (1, 3), 1, 1e-5, 2000

    def solve(self, gm, lights, phase):
        from optical_models.solvers.harmonics import solve_pn
        return solve_pn(gm, lights, order=self.order, phase=phase, **self.settings)


def register():
    for cls in (Zonal, DiscreteOrdinates, SphericalHarmonics):
        register_integrator(cls.name, cls)
