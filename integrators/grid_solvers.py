"""Multiple scattering from a grid solve, rendered through the ray-march core.

    g(X, ω) = E(X) + S_1(X, ω) + S_ms(X, ω)

E = C·tau and the single-scattering source S_1 = a·tau·p·L·T_light (eq14) are
the ladder's own terms (``terms.SingleScatter``: exact shadow feelers or the
light cache, at full resolution); S_ms, the in-scattered radiance of two or
more bounces (eq15), comes from a solver on a voxel grid and is looked up
trilinearly (in expectation: ``grid_gather``). With ``direct = "grid"`` S_1 comes
from the grid too (SHDOM's way: ``delta_m.source_moments`` with ``first``), so the
march has no emitter sample and no shadow feeler. The solvers:

  ``dvr_zonal``               eq16, isotropic (``optical_models.solvers.zonal``)
  ``dvr_discrete_ordinates``  S_N sweeps, ``order`` N (``solvers.ordinates``)
  ``dvr_pn``                  spherical harmonics P_N, ``order`` N (``solvers.harmonics``)

The solve runs on the delta-M scaled medium (``optical_models.solvers.delta_m``:
forward peak f = chi_{L+1} of the phase function removed, sigma_t' = (1 - a f)·sigma_t,
a' = (1 - f)·a/(1 - a f), the truncated phase function; L = N/2 for S_N, 1 for P1
(delta-Eddington), 3 for SP3, 0 for zonal, the similarity relation f = g). The grid stores
the moments of the multiply scattered *radiance*, not of the source: the spherical-harmonic
moments c_lm of the scaled solve's collided radiance (S_N: projected from its ordinates, up to
l = N/2; P1: fluence and net flux, l <= 1; SP3: also its l = 2, 3 moments along the local slab
normal; zonal: l = 0), times the *unscaled* phase moments g_l, plus, per point or directional
light, the fluence phi'_d - phi_d that the scaled problem counts as unscattered although it went
through the forward peak. The march evaluates

    S_ms(X, ω) = a(X)·tau(X)·[Σ_lm g_l c_lm(X) Y_lm(ω) + Σ_j p(ω, ω_j)·(phi'_d - phi_d)_j(X)]

with the medium's own phase function p and the full-resolution a·tau (Nakajima & Tanaka's
correction in the renderer's terms: the first scattering is S_1, exact and unscaled; the
peak light's scattering uses the exact p). Storing radiance keeps the field smooth:
interpolating S_ms itself would smear scattered light from coarse cells into the empty space
around thin structures. Cells with no scatterers take the moments from their neighbours.
Measured (MCML slab, HG g = 0.75, ``python -m benchmarks.grid_slab --cases mcml``, width 64):
S8 diffuse R -23.5% -> -2.2%, total T -5.1% -> -0.9%; P1 R +63% -> -14%; SP3 R +101% -> +7%;
zonal R +163% -> +14% (width 8: +6%).

The medium is resampled on ``resolution`` voxels along its longest axis
(default: its own grid, at most 16), or on ``resolution = "nx ny nz"`` voxels
(e.g. a wide thin slab), by 2x supersampling and block averaging. The lights' first-collision
source is taken from the 2x supersampled grid (``solvers.first_collision``: each solver cell
scatters first what its eight sub-cells scatter; measured on the 32³ smoke of
``benchmarks.grid_solvers``, S8: image error 0.055 -> 0.026 against dvr_multiple_mc).
Lights: directional, point and constant (sky) emitters. The solution is
cached per scene state (media and emitter parameter values) and re-solved
only when they change; ``export`` writes the stored moments as a Mitsuba .vol.

Gradients (mi.render, reverse and forward mode) flow through E, S_1, the
attenuation, the local a·tau of S_ms and the solve itself: L_ms is the JAX
function (block average, solve, L_ms extraction) of the medium's supersampled
(sigma_t, albedo, emission), joined to Dr.Jit with ``dr.wrap(source='drjit',
target='jax')`` and differentiated through the solvers' implicit adjoints. The
march reads a grad-enabled copy of L_ms; after the replay its gradient is sent
through the wrapped solve to the medium's parameters (``render_backward``), or
the solve's tangent is set on it before the march (``render_forward``).
"""
import contextlib
import os
import warnings

import drjit as dr
import mitsuba as mi
import numpy as np

from optical_models.errors import InputError
from . import media as _media
from . import terms as _terms
from .grid_gather import GridScatter, camera_view
from .grid_scene import (EMITTER_SAMPLES, MAX_CELLS, POINT_SAMPLED, bounded, fine_samples, parse_resolution,
                         phase_spec, refuse_opaque_inside, scene_lights)
from .ladder import SINGLE_SCATTER_ROWS, SingleScatter, plugin_doc
from .params import read_bool, read_choice, read_number, register_integrator

THICK_SHARE = 0.25     # _warn_thick: the share of first scattering in thick cells it warns above


def _state(scene):
    """Identity of the scene and of the current parameter values of its media and emitters
    (``media.ParameterState``: JIT indices, no kernel or read-back while they are unchanged)."""
    return id(scene), _media.parameter_state(_media.scene_media(scene) + list(scene.emitters()))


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


def sh_basis(dirs, order):
    """Dr.Jit's real spherical harmonics Y_k (``dr.sh_eval``) at unit directions [R, 3], numpy [R, (order+1)²]."""
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    with dr.suspend_grad():
        y = dr.sh_eval(mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]), order)
    return np.stack([np.broadcast_to(np.array(v, np.float64).reshape(-1), (len(d),)) for v in y], 1)


def grey_lights(lights):
    """The solver lights with their first channel only, or None when a light is not grey."""
    import dataclasses
    out = []
    for light in lights:
        field = next(f.name for f in dataclasses.fields(light) if f.name in ("irradiance", "intensity", "radiance"))
        v = np.ravel(np.asarray(getattr(light, field), np.float64))
        if np.ptp(v) != 0:
            return None
        out.append(dataclasses.replace(light, **{field: v[:1]}))
    return out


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
        self.stochastic = read_choice(props, n, "gather", "stochastic", ("stochastic", "trilinear")) == "stochastic"
        self.view_baked = read_bool(props, self.name, "view_baked", True)
        self.direct = read_choice(props, n, "direct", "exact", ("exact", "grid"))
        self.solution, self._state, self.radiance, self._grey = None, None, None, False
        self._view, self._gather, self._views = None, None, (None, None, None)

    orders, default_order, methods = (), None, ()

    def angular(self):
        """(delta-M truncation order of the solve, the most moments the gather can take from it):
        zonal (0, 0), overridden by the solvers that resolve angles (``solvers.delta_m``)."""
        return 0, 0

    def _medium(self, scene):
        media = _media.scene_media(scene)
        if len(media) != 1:
            raise InputError("integrator %s: the grid solvers need exactly one medium in the scene (got %d)"
                             % (self.name, len(media)))
        return media[0]

    def _radiance(self, sigma_t, albedo, emission, primal=None):
        """The gather's moments (jnp, ``delta_m.source_moments``) of the fine samples: block average,
        delta-M scaling, solve. Differentiable (the solvers' implicit adjoints); concrete inputs keep
        the Solution and may reuse ``primal``. A concrete grey medium under grey lights is solved on
        one channel (a third of the sweeps' and walks' work) and the result repeated per channel."""
        import jax.numpy as jnp
        from optical_models.solvers import delta_m, grid
        if primal is not None and grid.concrete(sigma_t):
            return jnp.asarray(primal)
        spacing, origin, _ = self._geometry
        lights, nc = self._lights, sigma_t.shape[-1]
        grey = nc > 1 and grid.concrete(sigma_t) and grey_lights(lights) is not None and all(
            bool(jnp.all(v == v[..., :1])) for v in (sigma_t, albedo, emission))
        if grid.concrete(sigma_t):
            self._grey = grey
        if grey:
            sigma_t, albedo, emission, lights = sigma_t[..., :1], albedo[..., :1], emission[..., :1], grey_lights(lights)
        fine = grid.GridMedium(sigma_t, albedo, emission, spacing, origin)
        gm = fine.block_average(2)
        f, phase = self._truncation
        # the lights' first-collision source from the supersampled grid (``solvers.first_collision``)
        solution = self.solve(delta_m.scale_medium(gm, f), lights, phase, delta_m.scale_medium(fine, f))
        if grid.concrete(solution.scatter):
            self.solution = solution
            if not solution.converged:
                warnings.warn("integrator %s: the grid solve did not converge (%s)" % (self.name, solution.summary()))
            self._warn_thick(solution)
        out = delta_m.source_moments(solution, gm if f else None, lights, self._phase,
                                     lambda d: sh_basis(d, self._sh_order), self._sh_order, fill_from_neighbours,
                                     fine if f else None, self.direct == "grid")
        if not grey:
            return out
        nsh = (self._sh_order + 1) ** 2        # channel-major moments, light-major peaks (source_moments)
        return jnp.concatenate([jnp.tile(out[..., :nsh], nc), jnp.repeat(out[..., nsh:], nc, axis=-1)], -1)

    def _warn_thick(self, solution):
        """One line when more than THICK_SHARE of the first scattering falls in cells of optical depth
        > grid.THICK_CELL (``grid.first_scattering_depth``): their mean radiance misstates S_ms."""
        from optical_models.solvers import grid
        _, share, tau_max = grid.first_scattering_depth(solution.medium, solution.direct + solution.sky)
        if share > THICK_SHARE:
            warnings.warn("integrator %s: %.0f%% of the first scattering falls in cells of optical depth > %g "
                          "(up to %.3g): the cells' mean radiance misstates S_ms there (S8 on a homogeneous cube, "
                          "cells of depth 2 / 4: x0.84 / x0.45 of Monte Carlo's, benchmarks/grid_thick_cells.py); "
                          "a finer resolution lowers it" % (self.name, 100 * share, grid.THICK_CELL, tau_max))

    def _solved(self, scene):
        """Whether the cached solve is of this scene's current parameter values; if so, the state
        taken now replaces the cached one (the same values, perhaps under new JIT indices: the next
        check then compares indices only)."""
        state = _state(scene)
        if self._state is None or self._state != state:
            return False
        self._state = state
        return True

    def solve_scene(self, scene):
        """The multiply scattered radiance L_ms of the scene's (single) medium as a [z, y, x, C]
        tensor and the medium's bbox; solved once per scene state."""
        if self._solved(scene):
            return self.radiance, self._geometry[2]
        import jax.numpy as jnp
        medium = self._medium(scene)
        refuse_opaque_inside(scene, medium, self.name)
        with dr.suspend_grad():
            samples, self._geometry = fine_samples(scene, medium, self.resolution)
        center = np.array(self._geometry[2].center(), np.float64).reshape(-1)
        self._lights = scene_lights(scene, self.name, center, self.emitter_samples)
        local = sorted({e.class_name() for e in scene.emitters()} & set(POINT_SAMPLED))
        if self.direct == "grid" and local:
            warnings.warn("integrator %s: direct = 'grid' takes the first scattering of the %s from sampled "
                          "point lights, which miss the emitter's cosine and falloff across the medium; "
                          "direct = 'exact' samples them exactly" % (self.name, " and ".join(local)))
        self._phase = phase_spec(medium)
        from optical_models.solvers import delta_m
        self._sh_order = delta_m.stored_order(self._phase, self.angular()[1])
        self._truncation = delta_m.truncation(self._phase, self.angular()[0])
        self._peaks = delta_m.peak_lights(self._lights) if self._truncation[0] or self.direct == "grid" else []
        self._channels = int(samples[0].shape[-1])
        self._full = np.asarray(self._radiance(*(jnp.asarray(np.array(v)) for v in samples)), np.float32)
        nc, nsh = self._channels, (self._sh_order + 1) ** 2
        # a grey solve's texture keeps one channel (the gather's lookups / 3); a differentiated
        # render switches to the full one (``_attach``), whose channels get their own gradients
        self._texture_channels = 1 if self._grey else nc
        texture = np.concatenate([self._full[..., :nsh], self._full[..., nsh * nc::nc]], -1) if self._grey \
            else self._full
        # the state after the solve, which may have evaluated a literal parameter in place (HG's g)
        self.radiance, self._state = mi.TensorXf(texture), _state(scene)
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
        primal = self._full
        return dr.wrap(source="drjit", target="jax")(lambda *v: self._radiance(*v, primal=primal))(*samples)

    def _attach(self, scene):
        """Prepare a differentiated render: the march reads a grad-enabled copy of L_ms, whose
        gradient ``attached_radiance`` carries on to the medium. Returns that graph or None."""
        graph = self.attached_radiance(scene)
        if graph is not None and self._texture_channels != self._channels:
            self.radiance, self._texture_channels = mi.TensorXf(self._full), self._channels
            self._cache = (None, None)
        if graph is not None and not dr.grad_enabled(self.radiance):
            dr.enable_grad(self.radiance)
            self._cache = (None, None)          # rebuild the march around the grad-enabled radiance
        self.marcher(scene)                     # (before any tangents are propagated)
        return graph

    @contextlib.contextmanager
    def _looking(self, scene, sensor):
        """While a render of ``sensor`` runs: its view for the baked source (``GridScatter.look_from``)
        where its camera rays share an origin or a direction and no surface turns them. The view is
        kept while the sensor's transform holds the same JIT variables (reading it back would wait
        for every kernel in flight); the kept transform keeps them alive, so they are not reused."""
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        if self.view_baked:
            to_world = sensor.world_transform()
            key = (id(sensor), tuple(dr.detail.collect_indices(to_world)))
            if not key[1] or self._views[0] != key:
                self._views = (key, camera_view(sensor), to_world)
        self._view = self._views[1] if self.view_baked else None
        try:
            yield
        finally:
            self._view = None

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        with self._looking(scene, sensor):
            return super().render(scene, sensor, seed, spp, develop, evaluate)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        with self._looking(scene, sensor):
            graph = self._attach(scene)
            super().render_backward(scene, params, grad_in, sensor, seed, spp)
        if graph is not None:   # dI/dL_ms from the march, then through the solve to the parameters
            dr.set_grad(graph, dr.grad(self.radiance))
            dr.clear_grad(self.radiance)
            dr.enqueue(dr.ADMode.Backward, graph)
            # the edges stay: they include the medium's own parameters -> lookups, which the cached
            # march reads again in the next render_backward (ClearEdges left it a zero gradient)
            dr.traverse(dr.ADMode.Backward, dr.ADFlag.ClearInput | dr.ADFlag.ClearInterior)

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
        with self._looking(scene, sensor):
            image = super().render_forward(scene, params, sensor, seed, spp)
        self._cache = (None, None)   # the forward pass consumed the texture's AD edges
        return image

    def _export(self, path):
        from optical_models.io.volumes import Volume, save_volume
        m = self.solution.medium
        save_volume(os.fspath(path), Volume(self._full, m.spacing, m.origin))

    def source(self, scene):
        radiance, bbox = self.solve_scene(scene)
        medium = self._medium(scene)
        first = _terms.emission if self.direct == "grid" else super().source(scene)    # E + S_1, or E
        return _terms.add(first, GridScatter(radiance, bbox, medium, self._texture_channels,
                                                             self._sh_order, self._peaks, self.stochastic,
                                                             bounded(scene, medium)))

    def marcher(self, scene):
        if self._cache[0] is scene and not self._solved(scene):
            self._cache = (None, None)   # parameters changed: re-solve
        m = super().marcher(scene)
        # this march's gather (``source``); the baked source holds along camera rays only while no
        # surface turns them (the ray's bounce)
        self._gather = m.source.terms[-1]
        self._gather.look_from(self._view if m.lit is None or m.draws_only else None)
        return m

    def to_string(self):
        return "%s, resolution=%s, order=%s, direct=%s]" % (super().to_string()[:-1], self.resolution or "auto",
                                                            self.order, self.direct)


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
     * - gather
       - |string|
       - Lookup of the grid in the march: ``stochastic`` (one texel drawn with its trilinear weight:
         the trilinear value in expectation, an eighth of the fetches) or ``trilinear``
         (deterministic) (Default: ``stochastic``)
     * - view_baked
       - |bool|
       - With the stochastic gather and a perspective (no aperture) or orthographic sensor, evaluate
         the source toward the sensor once per texel and view, so each march sample fetches C values
         instead of the moments (``grid_gather``; its error is the angle a texel subtends at the
         sensor); false: the moments per sample (Default: true)
     * - direct
       - |string|
       - The first scattering S_1: ``exact`` (the ``dvr_single_scatter`` term: an emitter sample and a
         shadow feeler per march step, at full resolution) or ``grid`` (SHDOM's way: from the solve's
         uncollided light, the point and directional lights' fluence from the 2x grid with the exact
         phase function, the sky's radiance from S_N's ordinates (other solvers: its fluence,
         isotropic); no feelers: the render costs ~0.12x ``dvr_single_scatter``,
         ``benchmarks.grid_gather``) (Default: ``exact``)
     * - export
       - |string|
       - Write the multiply scattered radiance L_ms (with ``direct = "grid"``, the uncollided light
         too) as a Mitsuba .vol to this path (Default: none)
     * - tol
       - |float|
       - Relative tolerance of the solve, in (0, 0.5] (Default: %s)
     * - max_iter
       - |int|
       - Most iterations of the solve; non-convergence warns (Default: %d)
"""

GRID_PROSE = """\
g(X, ω) = E + S_1 + S_ms (module docstring): E and S_1 are the ``dvr_single_scatter`` terms at full
resolution, S_ms = a·tau·L_ms the solver's multiple scattering on the grid, looked up trilinearly
(in expectation: ``gather``).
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
grid's S_ms, nor S_1 with ``direct = "grid"``. That S_1 is the lights' fluence averaged over a solver
cell: as exact as the feelers where it is smooth over a cell (the isotropic cube of
test_grid_integrators at 8³: relative L2 against dvr_multiple_mc 0.120-0.121 against 0.122-0.124;
an HG cube at 16³, S8: 0.013 against 0.011; the MCML and DISORT 1 thin slabs within 0.3% of the
feelers' values), biased for area and spot lights (their solver lights' approximation, which the exact S_1 does not
share: zonal / S4 at 8³, relative L2 against dvr_multiple_mc, area 0.115 / 0.117 against 0.078 / 0.080,
spot 0.384 / 0.382 against 0.153 / 0.152; a warning says so; envmaps and directional lights match the
feelers), where the medium is structured below the grid (the smoke of
``benchmarks.grid_solvers``, S8 at 32³: 0.050 against 0.027) and where a light crosses cells of large
slant optical depth (DISORT 1 thick, mu0 = 0.1, nz 64, S8: R(mu = 0.1) -43%, R(mu = 1) -7.2%, against
-4.0% and -2.6%: the lit layer's fluence falls e^-5 across a cell; use ``exact`` there). Multiple scattering between surfaces and the medium is absent. Optically thick cells: S_ms is
read from the cells' mean radiance, which in a cell of optical depth > 1 is not what lies near its
lit faces, where the camera looks (``python -m benchmarks.grid_thick_cells``, S8 at 32³ on a
homogeneous isotropic cube, albedo 0.9, against dvr_multiple_mc's S_ms: x1.01 / x0.99 / x0.84 / x0.45 /
x0.06 at cell depth 0.5 / 1 / 2 / 4 / 12; sigma_t 64 at 16³ / 32³ / 64³, cells of depth 8 / 4 / 2:
x0.19 / x0.45 / x0.82); a one-line warning names the share of the first scattering in cells deeper
than 1 when it exceeds 25%. The grid's error (resolution, angular order) is in the module
docstring and the README.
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
(the parameter is refused). A forward-peaked phase function enters through delta-M at order 0
(the similarity relation: f = g, so the scaled scattering is isotropic) and the gather's exact
forward-peak term; a phase function with g <= 0 (blinn) is treated as isotropic (a warning
says so).
""")
    name = "dvr_zonal"
    default_tol, default_max_iter, methods = 1e-5, 500, ("auto", "fixed_point", "gmres")

    def solve(self, gm, lights, phase, fine):
        from optical_models.solvers.zonal import solve_zonal
        if phase != "isotropic":     # delta-M at order 0 leaves a backward-peaked phase function (blinn) as it is
            warnings.warn("dvr_zonal: the zonal method (eq16) assumes isotropic scattering; the "
                          "multiple scattering of phase %r is treated as isotropic" % (phase,))
        return solve_zonal(gm, lights, fine=fine, **self.settings)


class DiscreteOrdinates(GridSolverIntegrator):
    __doc__ = grid_doc("Discrete ordinates S_N (``dvr_discrete_ordinates``)", """\
     * - order
       - |int|
       - N of the quadrature: 2, 4, 6, 8, 12 or 16 (Default: 4)
     * - directions
       - |string|
       - The S_N set: ``lqn`` (level-symmetric, N(N+2) directions) or ``product`` (double-Gauss polar cosines
         about z, N/2 per hemisphere, times 4(N//4 + 1) azimuths: S8 96 directions; exact on each
         z-hemisphere: DISORT 1 thick R(mu=1) S8 +0.87% at nz 32, LQn -2.15%; MCML diffuse R -0.12%,
         LQn -1.64%; only about z, the grid's z axis, so for a slab whose normal is z) (Default: ``lqn``)
     * - method
       - |string|
       - ``auto`` (source iteration while its measured contraction rho < 0.6, else GMRES; 0.9 with
         ``accelerate`` = ``none``), ``source_iteration`` or ``gmres`` (Default: ``auto``)
     * - accelerate
       - |string|
       - GMRES's preconditioner: ``dsa`` (diffusion synthetic acceleration, a P1 correction of the
         scalar flux after each sweep: the 32³ smoke's S8 solve in 12 sweeps and matvecs instead of
         23; its ``tol`` is then GMRES's relative 2-norm residual) or ``none`` (Default: ``dsa``)
     * - stop
       - |string|
       - Source iteration's convergence test: ``elementwise`` (the change below ``tol`` relative
         to the radiance in every cell and direction) or ``max`` (below ``tol`` times the largest
         radiance: near-empty cells, where it converges slowest, no longer set the sweep count)
         (Default: ``elementwise``)
""", 1e-4, 200, """\
The transport equation (eq15) swept along the directions of the S_N set (LQn: N(N+2)), in-scattering
by the delta-M truncated phase function (order N/2); the collided radiance's spherical-harmonic
moments up to l = N/2 reach the gather. Ray effects at low order in thin media (a warning says so).
""")
    name = "dvr_discrete_ordinates"
    orders, default_order, default_tol, default_max_iter = (2, 4, 6, 8, 12, 16), 4, 1e-4, 200
    methods = ("auto", "source_iteration", "gmres")

    def __init__(self, props):
        super().__init__(props)
        self.settings["stop"] = read_choice(props, self.name, "stop", "elementwise", ("elementwise", "max"))
        self.settings["quadrature"] = read_choice(props, self.name, "directions", "lqn", ("lqn", "product"))
        accelerate = read_choice(props, self.name, "accelerate", "dsa", ("dsa", "none"))
        self.settings["accelerate"] = None if accelerate == "none" else accelerate

    def angular(self):
        # LQn integrates Y_lm·Y_l'm' up to l = N/2 exactly for N <= 8, to 4e-3 at N = 12, 16; the product
        # set up to l + l' = N - 1 (solvers/quadrature.py)
        return self.order // 2, self.order // 2

    def solve(self, gm, lights, phase, fine):
        from optical_models.solvers.ordinates import solve_ordinates
        return solve_ordinates(gm, lights, order=self.order, phase=phase, fine=fine, **self.settings)


class SphericalHarmonics(GridSolverIntegrator):
    __doc__ = grid_doc("Spherical harmonics P_N (``dvr_pn``)", """\
     * - order
       - |int|
       - 1 (P1, diffusion) or 3 (SP3) (Default: 1)
""", 1e-5, 2000, """\
The collided fluence of eq15 in the P1 (diffusion) or SP3 approximation, solved by
preconditioned conjugate gradients; the phase function enters through its Legendre moments,
delta-M scaled (P1: delta-Eddington, f = g²; SP3: f = g⁴); fluence and net flux (l <= 1)
reach the gather, for SP3 also its l = 2, 3 moments along the local slab normal (l <= 3).
Diffusion is poor in thin or strongly absorbing media and near boundaries.
""")
    name = "dvr_pn"
    orders, default_order, default_tol, default_max_iter = (1, 3), 1, 1e-5, 2000

    def angular(self):
        return self.order, self.order               # P1: delta-Eddington, l <= 1; SP3: f = g^4, l <= 3

    def solve(self, gm, lights, phase, fine):
        from optical_models.solvers.harmonics import solve_pn
        return solve_pn(gm, lights, order=self.order, phase=phase, fine=fine, **self.settings)


def register():
    for cls in (Zonal, DiscreteOrdinates, SphericalHarmonics):
        register_integrator(cls.name, cls)
