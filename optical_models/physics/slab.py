"""Plane-parallel slab benchmark harness (any integrator).

A homogeneous slab top - thickness <= z <= top, laterally wide (a flattened cube with a
null, index-matched BSDF; nothing below, no sky) is lit from above by a
``directional`` light whose direction towards the light is
(sqrt(1 - mu0²), 0, mu0). Its irradiance (on a plane perpendicular to the beam)
is F = π/mu0, so the incident flux per unit slab area is mu0·F = π and the
measured radiance I equals van de Hulst's reflection/transmission function

    R(mu, mu0) = π·I_up/(mu0·F),   T(mu, mu0) = π·I_down/(mu0·F)    (mu0·F = π).

Radiance leaving the slab at cosine mu (direction (sqrt(1-mu²) cos dphi,
sqrt(1-mu²) sin dphi, ±mu), + above / - below; the conventions of
``optical_models.physics.reference.scatter_cosine``) is measured with an orthographic
camera looking at the slab centre; every pixel is an independent estimate of
the same laterally uniform value, so the result is the pixel mean and its
standard error std/sqrt(pixels).

Total diffuse reflectance / transmittance (flux ratios) are measured with
Mitsuba's ``irradiancemeter`` on a small null-BSDF rectangle just above (below)
the slab facing it: E/(mu0·F) = E/π. The unscattered beam is a delta and is
never seen by a sensor; ``direct_transmittance`` = exp(-tau0/mu0) adds it to
the total transmittance. Standard errors come from independent batches.

Float32 geometry. A ray crossing a surface is re-spawned (``spawn_ray``)
(1 + max|p|)·2⁻²⁴·1500 ≈ 9e-5·(1 + max|p|) along the normal: the first
sigma_t·9e-5·(1 + max|p|)/cos of optical depth below the face a sensor looks
through is skipped. At tau0 = 32 on a unit slab with the face at z = 1 that is
~0.01 of optical depth, the top layer whose single scattering makes ~5% of
R(0.1, 0.1). The harness therefore puts the measured face at z = 0 (``top``
= 0 or thickness), makes the slab thick in world units (default 1000, so the
"1 +" term is negligible against sigma_t = tau0/thickness) and keeps the
sensor's footprint small (``footprint`` · thickness, default 1e-3: |p| stays
small at grazing cosines), leaving a skip of ~3e-5 optical depth (≤ 0.02% of R).
The half-width (default 20 thicknesses) is far beyond the lateral diffusion
length (~thickness/π in a slab).
"""
import math

import numpy as np

from optical_models.errors import InputError

# Published values (mu0 = 0.1 unless noted).
# DISORT test problem 1 = van de Hulst (1980) Table 12, isotropic: upward radiance at the top.
DISORT1 = {
    (1 / 32, 0.2): {0.1: 0.117771, 0.5: 0.0264170, 1.0: 0.0134041},
    (32.0, 1.0): {0.1: 1.93321, 0.5: 1.02732, 1.0: 0.797199},
}
# MCML (Wang, Jacques & Zheng 1995), index matched: mua 10/cm, mus 90/cm, g 0.75, 0.02 cm, normal incidence.
MCML = {"tau0": 2.0, "albedo": 0.9, "g": 0.75, "mu0": 1.0,
        "diffuse_reflectance": 0.09739, "total_transmittance": 0.66096}

THICKNESS = 1000.0   # world units; see the module docstring (float32 spawn offsets)
WIDTH = 40.0         # in thicknesses
FOOTPRINT = 1e-3     # sensor half-size in thicknesses


def _check(tau0, albedo, mu0, mu=None, side="top", thickness=1.0, width=1.0, footprint=1.0):
    if not tau0 > 0:
        raise InputError("optical_models.physics.slab: field 'tau0': %r must be > 0" % (tau0,))
    if not 0 <= albedo <= 1:
        raise InputError("optical_models.physics.slab: field 'albedo': %r must lie in [0, 1]" % (albedo,))
    for name, v in (("mu0", mu0), ("mu", mu)):
        if v is not None and not 0 < v <= 1:
            raise InputError("optical_models.physics.slab: field %r: %r must lie in (0, 1]" % (name, v))
    if side not in ("top", "bottom"):
        raise InputError("optical_models.physics.slab: field 'side': %r must be 'top' or 'bottom'" % (side,))
    for name, v in (("thickness", thickness), ("width", width), ("footprint", footprint)):
        if not v > 0:
            raise InputError("optical_models.physics.slab: field %r: %r must be > 0" % (name, v))


def _top(side, thickness, top):
    """z of the top face: by default the face the sensor looks through lies at z = 0."""
    if top is not None:
        return float(top)
    return 0.0 if side == "top" else thickness


def slab_scene(integrator, tau0, albedo, phase, mu0, sensor, thickness=THICKNESS, width=WIDTH,
               medium=None, top=None):
    """Scene dict of the slab top - thickness <= z <= top (top defaults to thickness), lateral
    extent ``width``·thickness. ``integrator`` is a plugin dict or name; ``phase`` a phase
    plugin dict (default isotropic); ``medium`` overrides the homogeneous one."""
    import mitsuba as mi
    T = mi.ScalarTransform4f
    top = thickness if top is None else float(top)
    if isinstance(integrator, str):
        integrator = {"type": integrator}
    med = medium or {"type": "homogeneous", "sigma_t": tau0 / thickness, "albedo": albedo,
                     "phase": phase or {"type": "isotropic"}}
    s0 = math.sqrt(max(1 - mu0 * mu0, 0.0))
    half = width * thickness / 2
    d = {
        "type": "scene",
        "integrator": integrator,
        "slab": {"type": "cube", "bsdf": {"type": "null"}, "interior": med,
                 "to_world": T().translate([0, 0, top - thickness / 2]).scale([half, half, thickness / 2])},
        "sun": {"type": "directional", "direction": [-s0, 0.0, -mu0], "irradiance": math.pi / mu0},
    }
    if sensor is not None:
        d["sensor"] = sensor
    return d


def _render(scene_dict, spp, seed):
    import mitsuba as mi
    scene = mi.load_dict(scene_dict)
    img = np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float64)
    return img[..., :3].mean(axis=-1) if img.ndim == 3 else img


def slab_radiance(integrator, tau0, albedo, phase=None, mu0=1.0, mu=1.0, side="top", dphi=0.0,
                  spp=64, seed=0, size=32, thickness=THICKNESS, width=WIDTH, medium=None, top=None,
                  footprint=FOOTPRINT):
    """(mean, standard error) of the radiance leaving the slab at cosine ``mu`` (R or T function)."""
    import mitsuba as mi
    _check(tau0, albedo, mu0, mu, side, thickness, width, footprint)
    top = _top(side, thickness, top)
    s = math.sqrt(max(1 - mu * mu, 0.0))
    sign = 1.0 if side == "top" else -1.0
    out = np.array([s * math.cos(dphi), s * math.sin(dphi), sign * mu])
    centre = np.array([0.0, 0.0, top if side == "top" else top - thickness])
    a = footprint * thickness
    eye = centre + out * (thickness + 2 * a / mu)   # the whole image plane outside the slab
    up = [0, 0, 1] if s > 0.5 else [1, 0, 0]
    sensor = {"type": "orthographic",
              "to_world": mi.ScalarTransform4f().look_at(eye.tolist(), centre.tolist(), up)
              @ mi.ScalarTransform4f().scale([a, a, 1]),
              "near_clip": 1e-2 * thickness, "far_clip": 1e2 * thickness,
              "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"},
                       "pixel_format": "rgb"},
              "sampler": {"type": "independent", "sample_count": spp}}
    px = _render(slab_scene(integrator, tau0, albedo, phase, mu0, sensor, thickness, width, medium, top),
                 spp, seed).ravel()
    return float(px.mean()), float(px.std(ddof=1) / math.sqrt(px.size))


def slab_flux(integrator, tau0, albedo, phase=None, mu0=1.0, side="top", spp=4096, batches=16,
              seed=0, thickness=THICKNESS, width=WIDTH, medium=None, top=None, footprint=FOOTPRINT):
    """(mean, standard error) of the diffuse reflectance (side='top') or diffuse transmittance
    (side='bottom'): irradiance on a meter facing the slab over the incident flux mu0·F = π."""
    import mitsuba as mi
    _check(tau0, albedo, mu0, None, side, thickness, width, footprint)
    top = _top(side, thickness, top)
    T = mi.ScalarTransform4f
    gap = 0.1 * footprint * thickness
    if side == "top":
        place = T().translate([0, 0, top + gap]).rotate([1, 0, 0], 180)
    else:
        place = T().translate([0, 0, top - thickness - gap])
    sensor_shape = {"type": "rectangle", "to_world": place @ T().scale(footprint * thickness),
                    "bsdf": {"type": "null"},
                    "meter": {"type": "irradiancemeter",
                              "film": {"type": "hdrfilm", "width": 1, "height": 1,
                                       "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                              "sampler": {"type": "independent", "sample_count": spp}}}
    d = slab_scene(integrator, tau0, albedo, phase, mu0, None, thickness, width, medium, top)
    d["meter_shape"] = sensor_shape
    scene = mi.load_dict(d)
    vals = []
    for b in range(batches):
        img = np.array(mi.render(scene, spp=spp, seed=seed + b), dtype=np.float64)
        vals.append(img.reshape(-1, img.shape[-1])[0, :3].mean() / math.pi)
    vals = np.array(vals)
    return float(vals.mean()), float(vals.std(ddof=1) / math.sqrt(len(vals)))


def direct_transmittance(tau0, mu0):
    """The unscattered beam's share of the incident flux, exp(-tau0/mu0)."""
    return math.exp(-tau0 / mu0)
