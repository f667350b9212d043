"""All of a ``SceneRenderer``'s views marched in one launch, the primal radiance kept for J v and J^T w.

The bridge's per-view path calls ``integrator.render`` / ``render_forward`` / ``render_backward``
once per sensor: N traces of the march for a primal render, and each derivative pass (Mitsuba's
radiative backpropagation) marches the primal again before its forward or backward pass. For
the project's ray marchers this module does the same work as one launch of all N views' rays,
and keeps the per-ray radiance L of the last primal at (x, seed) as the ``state_in`` of the
derivative passes there, so CG's iterations and a dense Jacobian's columns march once, not twice.
The images are the per-view renders' own (same rays, same sums up to float rounding): tests/test_fit_gn.py.
``linearise`` marches once with the march's probe (``fitting.tf_jacobian``) for the images and the
whole dense Jacobian of a transfer function's tau and emission.

Measured (benchmarks/fit_gn.py, neghip TF, 8 views at 32², 4 spp): a primal render of all views
0.53 s per view -> 0.13-0.2 s in one launch, J v 1.3 -> 0.15-0.2 s, J^T w 2.3 -> 0.22-0.3 s.
Only where one sampler for every lane changes nothing (``supports``): rungs whose march draws no
random numbers, null-BSDF shapes (the rung's lit-surface term is zero there and is not traced),
box-filtered films.
"""
import numpy as np

from optical_models.fitting.bridge import to_numpy

# rungs whose march draws no random numbers (no light sampling), so one sampler for all the
# views' lanes changes nothing; a jittered march or a scattering rung keeps the per-view path
DETERMINISTIC_RUNGS = ("dvr_absorption", "dvr_emission", "dvr_emission_absorption")


class Wavefront:
    """The rays of all of a ``SceneRenderer``'s views in one launch, and the primal radiance kept.

    Mirrors Mitsuba's ``ADIntegrator.render`` and ``RBIntegrator.render_forward`` /
    ``render_backward`` (and ``DVRIntegrator.render_forward``'s tangent propagation before
    the march) for N sensors at once: ``prepare`` and ``sample_rays`` per view (so each view
    draws exactly its own render's rays), one ``sample`` over the concatenated rays, and the
    box filter's develop (the mean of each pixel's spp samples, whose positions are the
    pixel's integer corner) done in numpy; its adjoint spreads w / spp to the samples. The
    per-ray radiance L of the last primal at (x, seed) is the ``state_in`` of the derivative
    passes at that point, which then march once, not twice.
    """

    def __init__(self, renderer):
        self.r = renderer
        self._rays = (None, None)       # ((seed, spp), (ray, weight)) of the last rays
        self._primal = (None, None)     # ((stamp, seed, spp), L) of the last primal
        self._marcher = None
        self._probes = {}               # keys -> TFJacobian or None, once asked

    @staticmethod
    def supports(renderer):
        """Deterministic rungs with the stock derivative passes, null-BSDF shapes only (no surface
        sampling), box-filtered RGB/mono films without alpha."""
        import mitsuba as mi
        from integrators.ladder import DVRIntegrator
        integ = type(renderer.integrator)
        if getattr(integ, "name", None) not in DETERMINISTIC_RUNGS or renderer.integrator.jitter:
            return False
        if not all(mi.has_flag(s.bsdf().flags(), mi.BSDFFlags.Null) for s in renderer.scene.shapes()):
            return False
        # Mitsuba's base classes by name: mitsuba.ad and mitsuba.python.ad load their module twice
        if not (issubclass(integ, DVRIntegrator) and integ.render_forward is DVRIntegrator.render_forward
                and integ.render_backward.__qualname__ == "RBIntegrator.render_backward"
                and integ.render.__qualname__ == "ADIntegrator.render" and integ.sample is DVRIntegrator.sample):
            return False
        if not renderer.spp and len({s.sampler().sample_count() for s in renderer.sensors}) > 1:
            return False        # views of different spp: lanes per view differ
        for s in renderer.sensors:
            f = s.film()
            if (not f.rfilter().is_box_filter() or f.sample_border() or mi.has_flag(f.flags(), mi.FilmFlags.Alpha)
                    or mi.has_flag(f.flags(), mi.FilmFlags.Special)):
                return False
        return renderer.image_shape[-1] == (1 if mi.is_monochromatic else 3)

    # -- rays and the march ----------------------------------------------------------------
    def rays(self, seed):
        """(ray, weight, sampler) of all views; view k's rays are drawn by its sampler seeded seed + k."""
        import drjit as dr
        import mitsuba as mi
        r = self.r
        if self._rays[0] != (seed, self.spp()):
            parts = []
            with dr.suspend_grad():
                for i, sensor in enumerate(r.sensors):
                    sampler, _ = r.integrator.prepare(sensor, int(seed) + i, r.spp, r.integrator.aov_names())
                    ray, weight, _ = r.integrator.sample_rays(r.scene, sensor, sampler)
                    n = dr.width(ray.o)     # (the time and weight may be literals of width 1)
                    parts.append([v + dr.zeros(type(v), n) for v in (mi.Point3f(ray.o), mi.Vector3f(ray.d),
                                  mi.Float(ray.maxt), mi.Float(ray.time), ray.wavelengths, mi.Spectrum(weight))])
                cols = [_concat([p[j] for p in parts]) for j in range(6)]
                ray = dr.zeros(mi.Ray3f, dr.width(cols[0]))
                ray.o, ray.d, ray.maxt, ray.time, ray.wavelengths = cols[:5]
                dr.eval(ray, cols[5])
            self._rays = ((seed, self.spp()), (ray, cols[5]))
        ray, weight = self._rays[1]
        # the march's own random numbers (jittered or Monte Carlo terms): one sampler for all lanes
        sampler = r.sensors[0].sampler().clone()
        spp = self.spp()
        sampler.set_sample_count(spp)
        sampler.set_samples_per_wavefront(spp)
        sampler.seed((int(seed) * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF, dr.width(ray.o))
        return ray, weight, sampler

    def spp(self):
        return int(self.r.spp or self.r.sensors[0].sampler().sample_count())

    def marcher(self):
        """``DVRIntegrator.sample``'s marcher, with no surface light: every shape is a null boundary,
        where the rung's ``surfaces=lit`` term is zero, and skipping it halves the trace."""
        from integrators import march
        integ = self.r.integrator
        if self._marcher is None:
            integ.check_steps(self.r.scene)
            self._marcher = march.Marcher(self.r.scene, source=integ.source(self.r.scene), attenuate=integ.attenuate,
                                          lit=None, **integ.marcher_args())
        return self._marcher

    def _sample(self, mode, sampler, ray, delta_L=None, state_in=None, probe=None):
        m = self.marcher()
        return m.march(mode, sampler, ray.o, ray.d, ray.maxt, m.sensor_index, True, delta_L=delta_L, state_in=state_in,
                       probe=probe)

    def probe(self, keys=None):
        """The one-pass TF Jacobian (``fitting.tf_jacobian``) for ``keys`` (default the renderer's;
        a subset gives only their columns), or None where it does not apply."""
        from optical_models.fitting.tf_jacobian import TFJacobian
        keys = tuple(self.r.keys if keys is None else keys)
        if keys not in self._probes:
            medium = TFJacobian.applies(self.r, self.marcher(), keys)
            self._probes[keys] = TFJacobian(keys, medium, self.marcher()) if medium is not None else None
        return self._probes[keys]

    def _develop(self, value):
        """Images [N, h, w, C] from per-sample values: the box filter's mean over each pixel's samples."""
        n, h, w, c = self.r.image_shape
        a = np.asarray(value, np.float32).reshape(-1, n * h * w * self.spp())[:c].T   # [C, lanes] -> [lanes, C]
        a = a.reshape(n, h, w, self.spp(), c)
        return a.mean(axis=3, dtype=np.float64).astype(np.float32)

    def _stamp(self, values, seed):
        return tuple((k, np.asarray(values[k]).tobytes()) for k in self.r.keys), int(seed), self.spp()

    def primal_state(self, values, seed):
        """Per-ray radiance L at (values, seed) (marched unless the last primal was there)."""
        import drjit as dr
        key = self._stamp(values, seed)
        if self._primal[0] != key:
            self.r.set(values)
            ray, weight, sampler = self.rays(seed)
            with dr.suspend_grad():
                L = self._sample(dr.ADMode.Primal, sampler, ray)[0]
                dr.eval(L)
            self._primal = (key, L)
            self.r.renders += len(self.r.sensors)
        return self._primal[1]

    # -- the map and its derivatives -------------------------------------------------------
    def render(self, values, seed):
        import mitsuba as mi
        L = self.primal_state(values, seed)
        return self._develop(mi.Spectrum(L) * self.rays(seed)[1])

    def columns(self, values, seed, keys=None):
        """(images [N, h, w, C], D [n_keys, K, N, h, w, C] float64) in one march with the ``probe`` of
        ``keys`` (default the renderer's): channel c of D[i, j] is the column of entry (j, c) of key i
        (a channel depends only on its own channel's values); the march is kept as the primal at (values, seed)."""
        import drjit as dr
        import mitsuba as mi
        probe = self.probe(keys)
        self.r.set(values)
        ray, weight, sampler = self.rays(seed)
        with dr.suspend_grad():
            L, _, acc = self._sample(dr.ADMode.Primal, sampler, ray, probe=probe)
            columns = [[mi.Spectrum(col) * weight for col in per] for per in probe.columns(acc, mi.Spectrum(L))]
            dr.eval(L, columns)
        self._primal = (self._stamp(values, seed), L)
        self.r.renders += len(self.r.sensors)
        # develop every column at once: [m, C, lanes] -> the mean over each pixel's samples
        n, h, w, c = self.r.image_shape
        cols = np.stack([np.asarray(col, np.float32)[:c] for per in columns for col in per])
        cols = cols.reshape(len(cols), c, n, h, w, self.spp()).mean(axis=-1, dtype=np.float64)
        cols = np.moveaxis(cols, 1, -1).reshape((len(columns), -1) + self.r.image_shape)
        return self._develop(mi.Spectrum(L) * weight), cols

    def linearise(self, values, seed):
        """(images [N, h, w, C], J [n, N, h, w, C]) in one march (``columns``): the primal radiance and
        every column (keys in order, entries in C order), kept as the primal at (values, seed)."""
        images, cols = self.columns(values, seed)
        c = self.r.image_shape[-1]
        cols = cols.reshape((-1,) + self.r.image_shape)
        J = np.zeros((len(cols), c) + self.r.image_shape, np.float32)
        for ch in range(c):      # the column of (entry, channel ch) has only channel ch
            J[:, ch, ..., ch] = cols[..., ch]
        return images, J.reshape((-1,) + self.r.image_shape)

    def jvp(self, values, seed, tangents):
        import drjit as dr
        import mitsuba as mi
        L = self.primal_state(values, seed)
        ray, weight, sampler = self.rays(seed)
        integ = self.r.integrator
        try:
            leaves = self.r._attach(values, tangents)
            after = integ.forward_tangents(self.r.scene)
            dr.enqueue(dr.ADMode.Forward, list(leaves.values()))
            dr.traverse(dr.ADMode.Forward, dr.ADFlag.ClearEdges)
            if after is not None:
                after()
            with dr.suspend_grad():
                dL = self._sample(dr.ADMode.Forward, sampler, ray, state_in=L)[0]
                out = self._develop(mi.Spectrum(dL) * weight)
        finally:
            self.r._current = None      # the next render() writes plain values back
        self.r.renders += len(self.r.sensors)
        return out

    def vjp(self, values, seed, cotangent):
        import drjit as dr
        L = self.primal_state(values, seed)
        ray, weight, sampler = self.rays(seed)
        spp = self.spp()
        w = np.repeat(np.asarray(cotangent, np.float32).reshape(-1, cotangent.shape[-1]), spp, axis=0) / spp
        try:
            leaves = self.r._attach(values)
            with dr.suspend_grad():
                delta_L = _spectrum(w) * weight
                self._sample(dr.ADMode.Backward, sampler, ray, delta_L=delta_L, state_in=L)
                dr.eval()
            grads = {k: to_numpy(dr.grad(leaves[k])).reshape(np.shape(values[k])) for k in self.r.keys}
        finally:
            self.r._current = None
        self.r.renders += len(self.r.sensors)
        return grads


def _concat(arrays):
    """Dr.Jit arrays (flat or nested, e.g. Point3f) joined along the lanes."""
    import drjit as dr
    if dr.depth_v(arrays[0]) > 1:
        return type(arrays[0])(*[dr.concat([a[j] for a in arrays]) for j in range(len(arrays[0]))])
    return dr.concat(list(arrays))


def _spectrum(a):
    """A numpy [lanes, C] array as mi.Spectrum."""
    import mitsuba as mi
    a = np.ascontiguousarray(a, np.float32)
    return mi.Spectrum(*[mi.Float(a[:, j]) for j in range(a.shape[1])]) if a.shape[1] > 1 else mi.Spectrum(mi.Float(a[:, 0]))

