"""Peak memory of the ladder's path-replay adjoint against the number of march steps.

``adjoint_peak_rss(steps)`` runs one backward render in a fresh process (peak RSS is per
process): dvr_emission_absorption, linear rule, step 4/steps, 8x8 px, 64 spp, through a
random 4³ dvr medium in the unit cube seen by a perspective camera at (1, 2, 5) under a
constant environment of 0.5, gradient w.r.t. sigma_t. The path-replay adjoint keeps no
per-step state, so the peak must not grow with ``steps`` (tests/test_ladder_gradients.py).
Used by ``python -m benchmarks.ladder`` and by that test.
"""
import json
import subprocess
import sys

PROBE = r"""
import json, resource, sys
import numpy as np
import optical_models as om
om.use()
import drjit as dr
import mitsuba as mi

def grid(a):
    return {"type": "gridvolume", "data": mi.TensorXf(a.astype(np.float32)),
            "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale([2, 2, 2])}

steps, rng = int(sys.argv[1]), np.random.default_rng(1)
medium = {"type": "dvr", "sigma_t": grid(rng.uniform(0.2, 1.5, (4, 4, 4, 1))),
          "albedo": grid(rng.uniform(0.2, 0.9, (4, 4, 4, 1))), "emission": grid(rng.uniform(0.1, 1, (4, 4, 4, 3)))}
scene = mi.load_dict({
    "type": "scene",
    "integrator": {"type": "dvr_emission_absorption", "quadrature": "linear", "rr_threshold": 0.0,
                   "step_size": 4.0 / steps},
    "sensor": {"type": "perspective", "fov": 40,
               "to_world": mi.ScalarTransform4f().look_at(origin=[1, 2, 5], target=[0, 0, 0], up=[0, 1, 0]),
               "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
               "sampler": {"type": "independent", "sample_count": 1}},
    "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": medium},
    "env": {"type": "constant", "radiance": 0.5}})
key = "box.interior_medium.sigma_t.data"
params = mi.traverse(scene)
dr.enable_grad(params[key])
params.update()
scene.integrator().render_backward(scene, params, mi.TensorXf(np.ones((8, 8, 3), np.float32)), seed=1, spp=64)
dr.eval(dr.grad(params[key]))
print(json.dumps({"steps": steps, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def adjoint_peak_rss(steps):
    """Peak RSS (MiB) of a fresh process doing one backward render with about ``steps`` steps per ray."""
    out = subprocess.run([sys.executable, "-c", PROBE, str(steps)], capture_output=True, text=True, timeout=600)
    if out.returncode:
        raise RuntimeError("adjoint memory probe failed: " + out.stderr.strip()[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])["peak_rss_mib"]
