"""The dense Jacobian of a transfer function's tau and emission in the primal march (one pass).

A TF is piecewise linear in the field value f: at a sample point the medium reads
tau = s·sum_j w_j(f) tau_j and C = sum_j w_j(f) C_j (s the medium's ``scale``, w_j the hat weights of
``TransferFunction.eval``: 1 - t and t on the segment holding f, constant beyond the ends), so a
step's local values q_k (tau and C at its sample points) touch two control points each. Front to
back, I = sum_k Tr_k c_k + Tr_end I0 with Tr_k = prod_{i<k} T_i, and everything after step k is
multiplied by T_k, so

    dI/dq_k = Tr_k dc_k/dq_k + l_k (I - I_<=k),        l_k = d ln T_k / dq_k,

I_<=k the radiance gathered through step k (the replay's surrogate Tr c + L_after ln T,
``integrators.march``). Summed over the steps, per ray and RGB channel (a channel depends only on
its own channel's values),

    dI/dtau_j = A_j + I B_j,    A_j = sum_k s w_jk (Tr_k dc_k/dtau_k - l_k I_<=k),   B_j = sum_k s w_jk l_k,
    dI/dC_j   = sum_k w_jk Tr_k dc_k/dC_k                                   (C does not enter T),

accumulated beside (Tr, L) in the one march (its ``probe`` hook) and combined with the final I at
the end: every column of the Jacobian for the price of about one render, I included. The local
partials dc/dq, l are Dr.Jit's own derivatives of ``march.step_rule`` and of g = C·tau, taken inside
the loop at the step's values, so they are the replay's, clamps included:

  ``riemann``  l = -h / (1 - tau h) (0 where 1 - tau h < 1e-3, the replay's opaque steps), c = g h, or C
               at an opaque step (tau h > 1), whose derivative in tau is then 0;
  ``exact``    l = -h, c = C (1 - e^{-tau h}) for g = C tau;
  ``linear``   l = -h/2 at each end, c = h (A g0 + B g1) with A, B the linear short characteristic's
               weights: two sample points per step, four control points.

The images and the Jacobian are then developed as the renders (the box filter's mean over a pixel's
samples), and the fit's positivity map x = f(z) is JAX's chain rule on top. It applies
(``TFJacobian.applies``) where the bridge's one wavefront does (the deterministic rungs, null
shapes, box filters), in RGB, to the ``transfer_function.tau`` / ``.emission`` of the scene's one
``dvr`` medium in field form with at most ``transfer.SELECT_CHAIN`` points. The probe reads the medium
through its own lookup (``TFJacobian.properties``: ``DVRMedium.field_value``, then the TF and scale as
``DVRMedium.eval_optical`` applies them), so its images are the plain render's bit for bit. Anything else (other
keys, several media, scattering or jittered models, workers) keeps the Jacobian of one J v per
unknown (``SceneRenderer.jacobian``), and matrix-free CG above ``fit.LM_DENSE_MAX`` unknowns.
"""
import drjit as dr
import mitsuba as mi

from integrators import march as _march
from integrators import terms as _terms
from optical_models.physics.transfer import SELECT_CHAIN

TAU, EMISSION = ".transfer_function.tau", ".transfer_function.emission"


class TFJacobian:
    """A ``march`` probe: per ray, dI/dtau_j and dI/dC_j of one dvr medium's transfer function.

    keys: the renderer's keys (``...transfer_function.tau`` and/or ``.emission``, in its order);
    medium: that dvr medium; marcher: the ``march.Marcher`` it rides on.
    """

    def __init__(self, keys, medium, marcher):
        self.keys, self.medium, self.marcher = list(keys), medium, marcher
        self.tau, self.emission = any(k.endswith(TAU) for k in keys), any(k.endswith(EMISSION) for k in keys)
        self.x = [float(v) for v in medium.transfer_function.x.astype("float32")]
        self.emissive = marcher.source is _terms.emission
        self.scale = None

    @staticmethod
    def applies(renderer, marcher, keys=None):
        """The dvr medium whose TF holds every key (default the renderer's), or None where the
        one-pass Jacobian does not apply."""
        keys = list(renderer.keys if keys is None else keys)
        prefixes = {k.rsplit(".", 2)[0] for k in keys}
        if not (mi.is_rgb and keys and all(k.endswith((TAU, EMISSION)) for k in keys)
                and len(set(keys)) == len(keys) and len(prefixes) == 1):
            return None
        if len(marcher.media) != 1 or marcher.source not in (None, _terms.emission) or marcher.lit is not None:
            return None
        medium = marcher.media[0]
        tf = getattr(medium, "transfer_function", None)
        if tf is None or len(tf.x) > SELECT_CHAIN or "field.data" not in mi.traverse(medium):
            return None
        prefix = prefixes.pop()
        holder = [s for s in renderer.scene.shapes() if s.id() + ".interior_medium" == prefix]
        inside = holder[0].interior_medium() if len(holder) == 1 else None
        return medium if inside is not None and inside.ptr == medium.ptr else None

    # -- the medium's lookup, and the hat weights there ------------------------------------------
    def properties(self, p, active):
        """``DVRMedium.eval_optical`` in field form, (sigma_t, albedo, emission), and the sample the
        probe keeps: (i0, t, inside, sigma_t, emission), f(p) in the TF segment [x_i0, x_i0+1] with
        weight t on its right end (``TransferFunction.eval``'s search, in float32 as there)."""
        f, inside = self.medium.field_value(p, active)
        tau, albedo, emission = self.medium.transfer_function.eval(f, inside)
        zero = dr.zeros(mi.Spectrum)
        tau, albedo, emission = (dr.select(inside, v, zero) for v in (self.scale * tau, albedo, emission))
        xs, k = self.x, len(self.x)
        i0, x0, x1 = mi.UInt32(0), mi.Float(xs[0]), mi.Float(xs[min(1, k - 1)])
        for j in range(1, k - 1):
            m = xs[j] < f
            i0, x0, x1 = dr.select(m, j, i0), dr.select(m, xs[j], x0), dr.select(m, xs[j + 1], x1)
        t = dr.zeros(mi.Float, dr.width(f)) if k == 1 else dr.clip((f - x0) / (x1 - x0), 0.0, 1.0)
        return tau, albedo, emission, (i0, t, inside, tau, emission)

    def _hat(self, j, sample):
        i0, t, inside = sample[:3]
        w = dr.select(i0 == j, 1 - t, 0) + dr.select(i0 + 1 == j, t, 0)
        return dr.select(inside, w, 0)

    # -- the probe -------------------------------------------------------------------------------
    def initial(self, n):
        """(A_tau, B_tau, A_C) per control point, and the step start (linear); reads the medium's
        scale as it is now."""
        self.scale = mi.Float(dr.detach(mi.traverse(self.medium)["scale"]))
        k = len(self.x)
        zeros = lambda: tuple(dr.opaque(mi.Spectrum, 0, n) for _ in range(k))
        start = ()
        if self.marcher.quadrature == "linear":
            start = (dr.opaque(mi.UInt32, 0, n), dr.opaque(mi.Float, 0, n), dr.opaque(mi.Bool, False, n),
                     dr.opaque(mi.Spectrum, 0, n), dr.opaque(mi.Spectrum, 0, n))
        return (zeros() if self.tau else (), zeros() if self.tau else (), zeros() if self.emission else (), start)

    def start(self, acc, sample, active):
        """The linear rule's segment start: its lookup becomes the first step's start."""
        return acc[:3] + (sample,)

    def _partials(self, h, tau0, em0, tau1, em1):
        """Dr.Jit's (dc/dtau0, dc/dC0, dc/dtau1, dc/dC1) and (dl/dtau0, dl/dtau1) of one step from
        (tau, C) at its start (``linear``) and at its sample point."""
        m = self.marcher
        out = []
        for which in (0, 1):          # 0: the contribution c, 1: ln T
            with dr.resume_grad():
                leaves = [mi.Spectrum(dr.detach(v)) for v in (tau0, em0, tau1, em1)]
                for v in leaves:
                    dr.enable_grad(v)
                s0, e0, s1, e1 = leaves
                zero = dr.zeros(mi.Spectrum, dr.width(s1))
                T, log_T, A, B = _march.step_rule(m.quadrature, h, s0 if m.attenuate else zero,
                                                  s1 if m.attenuate else zero, m.attenuate)
                g0, g1 = (e0 * s0, e1 * s1) if self.emissive else (zero, zero)
                y = h * (A * g0 + B * g1) if which == 0 else log_T
                dr.backward_from(y, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
                out.append([dr.detach(dr.grad(v)) for v in leaves])
        (dc_s0, dc_e0, dc_s1, dc_e1), (dl_s0, _, dl_s1, _) = out
        return dc_s0, dc_e0, dc_s1, dc_e1, dl_s0, dl_s1

    def step(self, acc, h, here, Tr, L, active):
        """Add one step's terms (here: the lookup at its sample point, Tr: in front of the step,
        L: gathered through it)."""
        A_t, B_t, A_c, start = acc
        linear = self.marcher.quadrature == "linear"
        zero = dr.zeros(mi.Spectrum, dr.width(Tr))
        tau0, em0 = (start[3], start[4]) if linear else (zero, zero)
        dc_s0, dc_e0, dc_s1, dc_e1, dl_s0, dl_s1 = self._partials(h, tau0, em0, here[3], here[4])
        ends = [(here, dc_s1, dc_e1, dl_s1)] + ([(start, dc_s0, dc_e0, dl_s0)] if linear else [])
        A_t, B_t, A_c = list(A_t), list(B_t), list(A_c)
        for sample, dc_s, dc_e, dl_s in ends:
            x_t = dr.select(active, self.scale * (Tr * dc_s - dl_s * L), 0)
            y_t = dr.select(active, self.scale * dl_s, 0)
            x_c = dr.select(active, Tr * dc_e, 0)
            for j in range(len(self.x)):
                w = self._hat(j, sample)
                if self.tau:
                    A_t[j], B_t[j] = A_t[j] + w * x_t, B_t[j] + w * y_t
                if self.emission:
                    A_c[j] = A_c[j] + w * x_c
        return tuple(A_t), tuple(B_t), tuple(A_c), here if linear else start

    def columns(self, acc, L):
        """Per key (the renderer's order), per control point: dI/dtheta_j per ray (Spectrum, one
        channel each), from the march's final state ``acc`` and radiance L."""
        A_t, B_t, A_c, _ = acc
        out = []
        for key in self.keys:
            if key.endswith(TAU):
                out.append([a + L * b for a, b in zip(A_t, B_t)])
            else:
                out.append(list(A_c))
        return out
