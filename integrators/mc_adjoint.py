"""Unbiased loss gradients for Monte Carlo fits: the adjoint replays paths independent of the primal.

A fit of an L2 loss L(theta) = |E[I(theta)] - T|^2 needs

    dL/dtheta = 2 (E[I] - T) · E[dI/dtheta],

and a path-replay adjoint (``render_backward``) estimates dI/dtheta with the paths of the seed
it is given. Replaying the very paths whose image I formed the residual I - T gives
2 E[(I - T) dI] = dL/dtheta + 2 Cov(I, dI): the gradient of E|I - T|^2, which also minimises
the render's variance (in a scattering medium it favours optically thin or thick volumes whose
images are less noisy). Nimier-David et al. 2022 (sec. 3) decorrelate the two estimates; here
the adjoint's seed is the primal's plus ``ADJOINT_SEED_OFFSET``, so the two are independent and
the product is unbiased for dL/dtheta (``tests/test_multiple_mc.py``, test_decorrelated_adjoint_is_unbiased_for_the_l2_loss).

**Where it fails:** the gradient is noisier than the correlated one (the covariance term no
longer cancels part of the noise); a loss that is not linear in each image's residual (L1) is
still biased at low spp.
"""
import mitsuba as mi

from .multiple_mc import MultipleMCIntegrator

ADJOINT_SEED_OFFSET = 1 << 30   # far above any seed a fit draws (one per view and step)


class DecorrelatedMC(MultipleMCIntegrator):
    """``dvr_multiple_mc`` whose ``render_backward`` replays paths of another seed than the primal's."""

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        return super().render_backward(scene, params, grad_in, sensor, seed + ADJOINT_SEED_OFFSET, spp)


def decorrelated(**params):
    """A ``DecorrelatedMC`` with the ``dvr_multiple_mc`` parameters ``params`` (e.g. max_depth=-1);
    pass it to ``fit(model=...)``."""
    props = mi.Properties()
    for k, v in params.items():
        props[k] = v
    return DecorrelatedMC(props)
