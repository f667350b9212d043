"""A Dr.Jit render as a differentiable JAX function (the JAX <-> Dr.Jit bridge).

The map is R(x) = [I_k(x)]_k: scene parameters x (extinction tau, albedo a,
emission C grids, transfer-function control values, HG g) to the images I_k
rendered from sensors k = 1..N, each pixel being Max's ray integral

    I(D) = I0 T(0, D) + int_0^D g(s) T(s, D) ds,    T(a, b) = exp(-int_a^b tau).

Dr.Jit 1.5 cannot wrap a JAX function calling Dr.Jit (``dr.wrap`` with
``source='jax'`` is unsupported), so the render runs in ``jax.pure_callback``
on the host. Its derivatives are Dr.Jit's own adjoints:

- J v  (forward mode) is ``integrator.render_forward`` with ``dr.set_grad(x, v)``;
- J^T w (reverse mode) is ``integrator.render_backward(grad_in=w)`` then ``dr.grad(x)``
  (path replay for the project's RBIntegrator-based models and ``prbvolpath``).

Both are exposed to JAX as one linear map through ``jax.custom_jvp`` and
``jax.custom_derivatives.linear_call`` (the JVP rule emits J v, and JAX
transposes it into J^T w when it needs reverse mode), so ``jax.grad``,
``jax.linearize`` and lineax's matrix-free operators (LBFGS, Adam and
Levenberg-Marquardt with normal-equations CG) all work on the same function.
For a few unknowns ``jax_function(dense=True)`` renders the whole Jacobian at each
linearisation instead (``linearise``): for a transfer function's tau and emission under the
deterministic rungs in the same march as the images (``optical_models.fitting.tf_jacobian``),
otherwise one forward-mode render per unknown.

One wavefront (``optical_models.fitting.wavefront``): for the deterministic ray
marchers the rays of all N views are marched in one launch (traced once, not N
times) and the primal radiance of each ray at x is kept, so that every J v and
J^T w at the same x (CG's iterations, a dense Jacobian's columns) marches only its
derivative pass; the images are the per-view renders' own.

Seeds: a stochastic render uses a fresh seed on each primal evaluation when
``fresh_seeds`` is set (decorrelated Monte Carlo steps); the seed travels as a
residual so that the derivative of an evaluation replays exactly its paths.
"""
import functools
import threading

import numpy as np


def take_over():
    """A new Dr.Jit scope for the calling thread, before it uses arrays another thread made.

    Dr.Jit gives each new variable its thread's scope id, and a kernel refuses a variable whose
    inputs have a higher one (``jitc_assemble(): variable r.. (scope ..) depends on r.. (scope ..)``).
    XLA runs the render callbacks on its own threads, so the scope of whichever thread has been idle
    falls behind: a callback builds on what the main thread last left in the scene, and the main
    thread, after a fit, on what the callbacks left (the grid solvers' lights and radiance: the first
    exact grid-solver fit of ``benchmarks.fit_ms`` failed in the render after its optimisation).
    ``new_scope`` takes the next value of one counter shared by all threads, above every existing
    variable's; every ``SceneRenderer`` operation (callbacks and the main thread's own) starts so."""
    import drjit as dr
    import mitsuba as mi
    dr.detail.new_scope(dr.backend_v(mi.Float))


def _handoff(method):
    """``method`` of a SceneRenderer, run in a new Dr.Jit scope (``take_over``)."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        take_over()
        return method(self, *args, **kwargs)
    return run


class ImageMap:
    """R(x) as numpy callables (``render``, ``jvp``, ``vjp``, ``jacobian``) and as one JAX function.

    A subclass provides those four and ``keys``, ``image_shape`` [N, h, w, C], ``fresh_seeds``,
    ``_next_seed``: ``SceneRenderer`` renders in this process, ``parallel.ViewPool`` splits the
    views across Ray actors.
    """

    def seed(self):
        s = self._next_seed
        if self.fresh_seeds:
            self._next_seed += self.image_shape[0]
        return s

    # -- the JAX function -----------------------------------------------------------------
    def jax_function(self, dense=False):
        """``f(x) -> images`` for JAX, x a dict key -> jnp array; differentiable both ways.

        dense: the JVP rule renders the whole Jacobian (``jacobian``, one forward-mode
        render per unknown) and applies it as a matrix, so JAX can batch and transpose
        it freely (a dense Levenberg-Marquardt solve for few unknowns).
        """
        import jax
        import jax.numpy as jnp
        from jax.custom_derivatives import linear_call
        image = jax.ShapeDtypeStruct(self.image_shape, jnp.float32)
        seed_struct = jax.ShapeDtypeStruct((), jnp.int32)

        def host_render(x):
            with _HOST:
                seed = self.seed()
                return self.render(_host(x), seed), np.int32(seed)

        def primal(x):
            return jax.pure_callback(host_render, (image, seed_struct), x, vmap_method="sequential")

        def jvp_fn(residual, v):
            x, seed = residual
            return jax.pure_callback(lambda x, s, v: _serial(self.jvp, _host(x), int(s), _host(v)),
                                     image, x, seed, v, vmap_method="sequential")

        def vjp_fn(residual, w):
            x, seed = residual
            struct = {k: jax.ShapeDtypeStruct(np.shape(x[k]), jnp.float32) for k in x}
            return jax.pure_callback(lambda x, s, w: _serial(self.vjp, _host(x), int(s), np.asarray(w)),
                                     struct, x, seed, w, vmap_method="sequential")

        if dense:
            def host_linearise(x):
                with _HOST:
                    return self.linearise(_host(x), self.seed())

            @jax.custom_jvp
            def render_dense(x):
                return primal(x)[0]

            @render_dense.defjvp
            def render_dense_jvp(primals, tangents):
                (x,), (v,) = primals, tangents
                jac = jax.ShapeDtypeStruct((sum(int(np.size(x[k])) for k in self.keys),) + self.image_shape,
                                           jnp.float32)
                img, J = jax.pure_callback(host_linearise, (image, jac), x, vmap_method="sequential")
                v = dense_tangents(x, v)
                flat = jnp.concatenate([v[k].ravel().astype(jnp.float32) for k in self.keys])
                return img, jnp.tensordot(flat, J, axes=1)

            return render_dense

        @jax.custom_jvp
        def render(x):
            return primal(x)[0]

        @render.defjvp
        def render_jvp(primals, tangents):
            (x,), (v,) = primals, tangents
            img, seed = primal(x)
            return img, linear_call(jvp_fn, vjp_fn, (x, seed), dense_tangents(x, v))

        return render


    def linearise(self, values, seed):
        """(R(x), the dense Jacobian ``jacobian``) at one point and seed."""
        return self.render(values, seed), self.jacobian(values, seed)


class SceneRenderer(ImageMap):
    """Renders ``sensors`` of ``scene`` for given values of the parameters ``keys``.

    scene:       an ``mi.Scene``.
    keys:        traversal keys of ``mi.traverse(scene)`` to vary.
    sensors:     list of ``mi.Sensor`` (default: the scene's sensors).
    integrator:  the integrator to render with (default: the scene's); it must
                 provide ``render_forward`` / ``render_backward`` (Mitsuba's AD
                 integrators, every differentiable model of this project).
    spp:         samples per pixel (default: each sensor's sampler).
    fresh_seeds: draw a new seed for every primal evaluation (Monte Carlo fits).
    wavefront:   march all views in one launch where ``Wavefront.supports`` it (the class
                 attribute ``WAVEFRONT`` is the default; False: one render call per view).
    """
    WAVEFRONT = True
    ONE_PASS = True         # False: the dense Jacobian always by J v per unknown (benchmarks/fit_gn.py)

    def __init__(self, scene, keys, sensors=None, integrator=None, spp=None, fresh_seeds=False, seed=0,
                 wavefront=None):
        import mitsuba as mi
        self.scene = scene
        self.integrator = integrator or scene.integrator()
        self.sensors = list(sensors) if sensors is not None else list(scene.sensors())
        self.spp = int(spp or 0)
        self.keys = list(keys)
        self.params = mi.traverse(scene)
        self.params.keep(self.keys)
        self.fresh_seeds = fresh_seeds
        self._next_seed = int(seed)
        self._current = None
        shapes = [tuple(int(n) for n in s.film().crop_size())[::-1] for s in self.sensors]
        channels = self._channels()
        self.image_shape = (len(self.sensors),) + shapes[0] + (channels,)
        self.renders = 0
        from optical_models.fitting.wavefront import Wavefront
        use = self.WAVEFRONT if wavefront is None else wavefront
        self.wavefront = Wavefront(self) if use and Wavefront.supports(self) else None

    def _channels(self):
        import mitsuba as mi
        with dr_suspend():
            img = self.integrator.render(self.scene, self.sensors[0], seed=0, spp=1)
        return int(img.shape[2]) if len(mi.TensorXf(img).shape) == 3 else 1

    # -- parameter values <-> numpy ---------------------------------------------------------
    @_handoff
    def values(self):
        """Current parameter values as a dict of numpy float32 arrays."""
        return {k: to_numpy(self.params[k]) for k in self.keys}

    @_handoff
    def set(self, values):
        """Write ``values`` (dict key -> array) into the scene; grids may change resolution."""
        import drjit as dr
        stamp = tuple((k, np.asarray(values[k]).shape, np.asarray(values[k]).tobytes()) for k in self.keys)
        if stamp == self._current:
            return
        for k in self.keys:
            self.params[k] = from_numpy(self.params[k], np.asarray(values[k], np.float32))
        self.params.update()
        dr.eval()
        self._current = stamp

    # -- the map and its derivatives (numpy in, numpy out) -----------------------------------
    @_handoff
    def render(self, values, seed):
        """R(x): images [N, h, w, C] float32."""
        import drjit as dr
        if self.wavefront:
            return self.wavefront.render(values, seed)
        self.set(values)
        self.renders += len(self.sensors)
        images = []
        with dr.suspend_grad():
            for i, sensor in enumerate(self.sensors):
                images.append(self.integrator.render(self.scene, sensor, seed=int(seed) + i, spp=self.spp))
                dr.eval(images[-1])     # launched, not waited for: the next view traces meanwhile
        return self._stack(images)

    def _stack(self, images):
        """The views' Dr.Jit images as one numpy array [N, h, w, C] (read back once, at the end:
        reading each view back before tracing the next left the cores idle while Python traced)."""
        out = np.empty(self.image_shape, np.float32)
        for i, img in enumerate(images):
            out[i] = np.asarray(img).reshape(out.shape[1:])
        return out

    @_handoff
    def jvp(self, values, seed, tangents):
        """J v: derivative images [N, h, w, C] along ``tangents`` (dict key -> array)."""
        if self.wavefront:
            return self.wavefront.jvp(values, seed, tangents)
        import drjit as dr
        images = []
        try:
            for i, sensor in enumerate(self.sensors):
                self._attach(values, tangents)
                images.append(self.integrator.render_forward(self.scene, self.params, sensor,
                                                             seed=int(seed) + i, spp=self.spp))
                dr.eval(images[-1])
            out = self._stack(images)
        finally:
            self._release(values)
        self.renders += 2 * len(self.sensors)
        return out

    @_handoff
    def vjp(self, values, seed, cotangent):
        """J^T w: parameter gradients (dict key -> array) for image cotangents [N, h, w, C]."""
        import drjit as dr
        import mitsuba as mi
        if self.wavefront:
            return self.wavefront.vjp(values, seed, cotangent)
        sums = dict.fromkeys(self.keys)     # the views' gradients summed in Dr.Jit, read back once
        try:
            for i, sensor in enumerate(self.sensors):
                leaves = self._attach(values)
                w = mi.TensorXf(np.ascontiguousarray(cotangent[i], np.float32))
                self.integrator.render_backward(self.scene, self.params, w, sensor,
                                                seed=int(seed) + i, spp=self.spp)
                for k in self.keys:
                    g = dr.detach(dr.grad(leaves[k]))
                    sums[k] = g if sums[k] is None else sums[k] + g
                dr.eval(list(sums.values()))
            grads = {k: to_numpy(sums[k]).reshape(np.shape(values[k])) for k in self.keys}
        finally:
            self._release(values)
        self.renders += 2 * len(self.sensors)
        return grads

    def one_pass(self, keys=None):
        """Whether ``linearise`` and ``columns`` march once for ``keys`` (default ``self.keys``):
        ``Wavefront.probe`` applies (a transfer function's tau and/or emission, ``fitting.tf_jacobian``)."""
        return bool(self.ONE_PASS and self.wavefront and self.wavefront.probe(keys) is not None)

    @_handoff
    def linearise(self, values, seed):
        """(R(x), dense J): one march for both where ``one_pass``, else ``render`` then ``jacobian``."""
        if self.one_pass():
            return self.wavefront.linearise(values, seed)
        return super().linearise(values, seed)

    @_handoff
    def columns(self, values, seed, keys):
        """(R(x), D [len(keys), K, N, h, w, C]) from one march where ``one_pass(keys)``
        (``Wavefront.columns``: channel c of D[i, j] is the image's derivative w.r.t. entry (j, c) of key i)."""
        if not self.one_pass(keys):
            raise ValueError("columns: no one-pass Jacobian for %s" % ", ".join(keys))
        return self.wavefront.columns(values, seed, keys)

    def jacobian(self, values, seed):
        """Dense J [n, N, h, w, C]: one forward-mode render per unknown (keys in order, C order).

        With the one wavefront (deterministic rungs, whose image channel c depends only on
        channel c of each parameter), a parameter whose last axis is the C colour channels
        costs one render per entry, not per entry and channel: the tangent is 1 in all C
        channels at once, and channel c of its J v is the column of (entry, c).
        """
        basis = {k: np.zeros(np.shape(values[k]), np.float32) for k in self.keys}
        channels = self.image_shape[-1]
        columns = []
        for k in self.keys:
            shape = np.shape(values[k])
            if self.wavefront and channels > 1 and len(shape) > 1 and shape[-1] == channels:
                for i in range(basis[k].size // channels):
                    basis[k].reshape(-1, channels)[i] = 1.0
                    jv = self.jvp(values, seed, basis)
                    basis[k].reshape(-1, channels)[i] = 0.0
                    for c in range(channels):
                        col = np.zeros_like(jv)
                        col[..., c] = jv[..., c]
                        columns.append(col)
                continue
            for i in range(basis[k].size):
                basis[k].flat[i] = 1.0
                columns.append(self.jvp(values, seed, basis))
                basis[k].flat[i] = 0.0
        return np.stack(columns)

    def _attach(self, values, tangents=None):
        """Fresh leaf variables with gradients enabled (and set to ``tangents``), written into the scene.

        A fresh leaf per render keeps every derived quantity the scene builds in
        ``parameters_changed`` (e.g. a transfer-function table) on the AD graph.
        """
        import drjit as dr
        leaves = {}
        for k in self.keys:
            leaf = from_numpy(self.params[k], np.asarray(values[k], np.float32))
            dr.enable_grad(leaf)
            if tangents is not None:
                dr.set_grad(leaf, from_numpy(leaf, np.asarray(tangents[k], np.float32)))
            self.params[k] = leaf
            leaves[k] = leaf
        self.params.update()
        return leaves

    def _release(self, values):
        self._current = None
        self.set(values)


def dense_tangents(x, v):
    """A custom_jvp's tangents with JAX's symbolic zeros (untouched inputs) made explicit zeros."""
    import jax.numpy as jnp
    return {k: jnp.zeros_like(x[k]) if type(v[k]).__name__ == "SymbolicZero" else v[k] for k in x}


# XLA's CPU runtime may run independent host callbacks (e.g. a trust region's J v beside the next
# primal) on two threads at once; they share the scene's parameters, so they run one at a time
_HOST = threading.RLock()


def _serial(fn, *args):
    with _HOST:
        return fn(*args)


def _host(tree):
    return {k: np.asarray(v, np.float32) for k, v in tree.items()}


class dr_suspend:
    """``dr.suspend_grad()`` imported lazily (this module imports before a variant is set)."""

    def __enter__(self):
        import drjit as dr
        self._ctx = dr.suspend_grad()
        return self._ctx.__enter__()

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def to_numpy(value):
    """A Dr.Jit parameter as numpy float32: tensors keep their shape, arrays are flattened."""
    import drjit as dr
    if dr.is_tensor_v(value):
        return np.array(value, np.float32)
    return np.array(dr.ravel(value), np.float32).ravel()


def from_numpy(like, array):
    """``array`` as a Dr.Jit value of the type of ``like`` (tensors may change shape)."""
    import drjit as dr
    array = np.ascontiguousarray(array, np.float32)
    tp = type(like)
    if dr.is_tensor_v(like):
        return tp(array)
    if dr.depth_v(like) > 1:   # e.g. Color3f: x, y, z lanes stored one after the other
        return dr.unravel(tp, dr.float_array_t(dr.leaf_t(like))(array.ravel()))
    return tp(array.ravel())
