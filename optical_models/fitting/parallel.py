"""Data-parallel fitting: the views of a fit split across Ray actors (``fit --workers W``).

The render map R(x) = [I_k(x)]_k is separable by view, so for contiguous blocks b of views

    R(x)   = [R_b(x)]_b                 (images, concatenated)
    J v    = [J_b v]_b                  (forward mode, concatenated)
    J^T w  = sum_b J_b^T w_b            (reverse mode, summed)
    L(x)   = sum_b L_b(x),  grad L = sum_b grad L_b,
    L_b    = 1/(N P) sum_{k in b} sum_pixels rho(I_k - T_k)

(the data term of ``optimise.Run``; N views of P values each). Each actor (``ViewActor``)
builds its own scene, its block of sensors and integrator from a dict or XML path (scenes do
not pickle), keeps its block's targets, and renders view k with seed s + k exactly as
``bridge.SceneRenderer`` does in one process: every quantity equals the serial one up to the
order of the float32 sums.

What travels per evaluation:

- Adam and L-BFGS (``ViewPool.loss_function``): the parameters go out and each block's loss
  comes back, summed; when the optimiser asks for the gradient (Adam every step, L-BFGS at
  accepted points, as in one process) a second call returns each block's gradient, summed,
  from an adjoint render that reuses the block's primal image. Parameter-sized traffic,
  whatever the number and size of the images; the same renders as one process.
- Levenberg-Marquardt works on the residuals I_k - T_k themselves, so ``ViewPool`` is also an
  ``ImageMap``: images and J v come back per block, J^T w is summed, and the dense Jacobian
  (``--lm-solver qr``) is concatenated along the view axis. Image-sized traffic: optimistix
  forms its normal equations from these products on the driver.

The actors run on the one Ray runtime of ``optical_models.cluster`` (a private local Ray, or
the cluster at ``address``), each with its share of the CPUs as Dr.Jit threads. They hold no
optimiser state (the values travel with every call). An ``InputError`` raised in an actor (e.g.
its scene does not load) is raised here as itself; an actor whose process dies fails the fit in
one line naming the cause (actors are not restarted).
"""
import re

import numpy as np

from optical_models.errors import InputError
from optical_models.fitting.bridge import ImageMap, _host, dense_tangents


def blocks(n_views, workers):
    """Contiguous (first, count) blocks of ``n_views`` over ``workers``, sizes differing by at most one."""
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise InputError("workers: %r is not a positive integer" % (workers,))
    if workers > n_views:
        raise InputError("workers: %d workers for %d views (at most one worker per view)" % (workers, n_views))
    sizes = [n_views // workers + (i < n_views % workers) for i in range(workers)]
    return [(sum(sizes[:i]), s) for i, s in enumerate(sizes)]


def data_loss(images, targets, loss, scale):
    """(scale * sum rho(I - T), d/dI of it): the data term of one block and its image cotangent."""
    diff = images.astype(np.float64) - targets
    if loss == "l2":
        return scale * float(np.sum(diff ** 2)), (2.0 * scale * diff).astype(np.float32)
    return scale * float(np.sum(np.abs(diff))), (scale * np.sign(diff)).astype(np.float32)


class ViewActor:
    """One block of views of a fit, with its own scene, sensors, integrator and targets."""

    def __init__(self, variant, scene, sensors, model, keys, positions, spp, first, targets):
        from optical_models import cluster
        from optical_models.fitting.bridge import SceneRenderer
        from optical_models.fitting.fit import differentiable_integrator
        from optical_models.fitting.views import load_views
        cluster.worker_setup(variant)
        self.first, self.targets, self.refused = int(first), np.asarray(targets, np.float32), None
        try:
            scene, sensors = load_views(scene, sensors)
            self.own = dict(zip(keys, _own_keys(scene, keys, positions)))
            self.renderer = SceneRenderer(scene, list(self.own.values()), sensors,
                                          differentiable_integrator(scene, model), spp)
        except InputError as e:   # kept for ``ready`` (Ray reports a failed __init__ only as a dead actor)
            self.refused = e

    def ready(self):
        """Raises the InputError that stopped this actor's set-up, if one did."""
        if self.refused is not None:
            raise self.refused

    def _at(self, spp, seed):
        self.renderer.spp = int(spp)
        return int(seed) + self.first

    def _mine(self, values):
        """The driver's keys -> this scene's keys (they differ in the ids of unnamed objects)."""
        return {self.own[k]: v for k, v in values.items()}

    def _theirs(self, grads):
        return {k: grads[own] for k, own in self.own.items()}

    def render(self, values, seed, spp):
        return self.renderer.render(self._mine(values), self._at(spp, seed))

    def jvp(self, values, seed, spp, tangents):
        return self.renderer.jvp(self._mine(values), self._at(spp, seed), self._mine(tangents))

    def vjp(self, values, seed, spp, cotangent):
        return self._theirs(self.renderer.vjp(self._mine(values), self._at(spp, seed), cotangent))

    def jacobian(self, values, seed, spp):
        return self.renderer.jacobian(self._mine(values), self._at(spp, seed))

    def loss(self, values, seed, spp, loss, scale):
        """This block's data term (its image cotangent is kept for ``gradient`` at the same point)."""
        at = self._at(spp, seed)
        value, cotangent = data_loss(self.renderer.render(self._mine(values), at), self.targets, loss, scale)
        self._last = (_stamp(values, seed, spp, loss, scale), cotangent)
        return value

    def gradient(self, values, seed, spp, loss, scale):
        """The gradient of this block's data term (the adjoint render; the primal one is reused)."""
        at = self._at(spp, seed)
        stamp, cotangent = getattr(self, "_last", (None, None))
        if stamp != _stamp(values, seed, spp, loss, scale):
            cotangent = data_loss(self.renderer.render(self._mine(values), at), self.targets, loss, scale)[1]
        return self._theirs(self.renderer.vjp(self._mine(values), at, cotangent))

    def renders(self):
        return self.renderer.renders


def _own_keys(scene, keys, positions):
    """The traversal keys of this process's copy of the scene at the driver's ``positions``.

    Unnamed objects are keyed by an id that differs between processes (``object_94425...``);
    the traversal order does not, and the keys must agree once the ids are set aside.
    """
    import mitsuba as mi
    order = list(mi.traverse(scene).keys())
    own = [order[i] if 0 <= i < len(order) else None for i in positions]
    for k, mine in zip(keys, own):
        if mine is None or re.sub(r"object_\d+", "object", mine) != re.sub(r"object_\d+", "object", k):
            raise InputError("parameter %r: the worker's scene has %r in its place (the scene differs between "
                             "processes)" % (k, mine))
    return own


def _stamp(values, *args):
    return args + tuple((k, np.shape(v), np.asarray(v, np.float32).tobytes()) for k, v in sorted(values.items()))


def _gather(refs):
    """``ray.get(refs)``; an actor's InputError raised as itself, other failures in one line."""
    import ray
    try:
        return ray.get(refs)
    except ray.exceptions.RayError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, InputError):
            raise cause from None
        text = " ".join(str(cause or e).split())
        raise RuntimeError("fit worker failed: %s: %s" % (type(cause or e).__name__, text[:400])) from None


class ViewPool(ImageMap):
    """The views of a fit split across Ray actors: an ``ImageMap`` plus the summed data term.

    scene, sensors: a scene dict or XML path, and one sensor dict or scene-sensor index per view.
    model:   integrator name (None: each actor's scene's integrator).
    keys, positions: the traversal keys fitted and their places in the traversal order (the
             actors find their own keys there: unnamed objects' ids differ between processes).
    target:  the target images [N, h, w, C]; each actor keeps its block.
    workers: actor count (contiguous blocks of views, ``blocks``); address: a Ray cluster or None.
    """

    def __init__(self, scene, sensors, model, keys, positions, target, spp, workers, address=None):
        import mitsuba as mi
        import ray
        from optical_models import cluster
        from optical_models.fitting.views import portable
        self.keys, self.image_shape = list(keys), tuple(np.shape(target))
        self.spp, self.fresh_seeds, self._next_seed = int(spp or 0), False, 0
        self.blocks = blocks(len(sensors), workers)
        cluster.start(address)
        actor = ray.remote(ViewActor).options(**cluster.worker_options(workers))
        scene, sensors = ray.put(portable(scene)), portable(list(sensors))
        self.actors = [actor.remote(mi.variant(), scene, sensors[first:first + count], model, self.keys,
                                    list(positions), self.spp, first, target[first:first + count])
                       for first, count in self.blocks]
        try:
            _gather([a.ready.remote() for a in self.actors])   # built, or the reason why not
        except BaseException:
            self.close()
            raise

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        import ray
        for a in self.actors:
            ray.kill(a)
        self.actors = []

    def _each(self, method, values, *args, blockwise=None):
        """``method`` on every actor (the values sent once); ``blockwise``: one extra argument per block."""
        import ray
        values = ray.put(values)
        return _gather([getattr(a, method).remote(values, *args, *([blockwise[i]] if blockwise else []))
                        for i, a in enumerate(self.actors)])

    @property
    def renders(self):
        return sum(_gather([a.renders.remote() for a in self.actors]))

    # -- the ImageMap (images travel: Levenberg-Marquardt and the final renders) --------------
    def render(self, values, seed):
        return np.concatenate(self._each("render", values, seed, self.spp))

    def jvp(self, values, seed, tangents):
        return np.concatenate(self._each("jvp", values, seed, self.spp, tangents))

    def vjp(self, values, seed, cotangent):
        parts = self._each("vjp", values, seed, self.spp,
                           blockwise=[cotangent[first:first + count] for first, count in self.blocks])
        return {k: sum(p[k] for p in parts) for k in self.keys}

    def jacobian(self, values, seed):
        return np.concatenate(self._each("jacobian", values, seed, self.spp), axis=1)

    # -- the data term (parameters out; loss, then gradient, back) ---------------------------
    def data_loss(self, values, seed, loss):
        """L at ``values``: the blocks' data terms summed."""
        return sum(self._each("loss", values, seed, self.spp, loss, 1.0 / float(np.prod(self.image_shape))))

    def data_gradient(self, values, seed, loss):
        """grad L at ``values``: the blocks' gradients summed (each reuses its primal render)."""
        parts = self._each("gradient", values, seed, self.spp, loss, 1.0 / float(np.prod(self.image_shape)))
        return {k: sum(p[k] for p in parts) for k in self.keys}

    def loss_function(self, loss):
        """``L(x)`` for JAX: the data term ``loss`` ('l2' | 'l1') over every view, differentiable both ways.

        Like ``jax_function``, the primal is evaluated at once and the derivative only when JAX
        asks for it (an L-BFGS step whose line search rejects the point never does): the JVP rule
        emits v -> <grad L, v> through ``linear_call``, transposed by JAX to ct -> ct grad L.
        """
        import jax
        import jax.numpy as jnp
        from jax.custom_derivatives import linear_call
        scalar = jax.ShapeDtypeStruct((), jnp.float32)
        seed_struct = jax.ShapeDtypeStruct((), jnp.int32)

        def host_loss(x):
            seed = self.seed()
            return np.float32(self.data_loss(_host(x), seed, loss)), np.int32(seed)

        def gradient(x, seed):
            struct = {k: jax.ShapeDtypeStruct(np.shape(x[k]), jnp.float32) for k in x}
            return jax.pure_callback(lambda x, s: self.data_gradient(_host(x), int(s), loss), struct, x, seed,
                                     vmap_method="sequential")

        def primal(x):
            return jax.pure_callback(host_loss, (scalar, seed_struct), x, vmap_method="sequential")

        @jax.custom_jvp
        def data(x):
            return primal(x)[0]

        @data.defjvp
        def data_jvp(primals, tangents):
            (x,), (v,) = primals, tangents
            value, seed = primal(x)
            v = dense_tangents(x, v)

            def along(residual, v):
                g = gradient(*residual)
                return sum(jnp.vdot(g[k], v[k]) for k in g)

            def transposed(residual, ct):
                g = gradient(*residual)
                return {k: ct * g[k] for k in g}

            return value, linear_call(along, transposed, (x, seed), v)

        return data
