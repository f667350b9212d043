"""The fixed scenes of ``optical-models bench``, one per physics of Max's ladder.

Each scene is a Mitsuba scene dict built by ``om.scene_for_volume`` (its camera
framing the volume's bounding sphere) from a volume shipped in ``optical_models/data``
(so ``optical-models bench`` runs on a clone with nothing beside it):

``ct_emission``     headsq CT 64x64x93 (3.2x3.2x1.5 mm voxels) with its preset
                    transfer function, albedo set to 0, no light but the constant
                    background 0.1: emission + absorption (§4),
                    I = I0·T(0,D) + ∫ C·tau·T(0,s) ds, *is* the full physics (eq15
                    with a = 0), so ``dvr_emission_absorption`` converges to it.
``neghip_single``   neghip 64³ with its preset transfer function, emission set to 0
                    (volpath ignores medium emission), lit by one directional light
                    (irradiance 3) on a black background: single scattering with
                    shadows (eq14), I = ∫ a·tau·p·L·T_light·T(0,s) ds.
``smoke_multiple``  the smoke density, the shipped 2x-downsampled copy 55x111x56
                    (voxel 0.95238; the catalogue's 111x222x112 at 0.47619), in Mitsuba's
                    ``heterogeneous`` medium, extinction scaled so the mean optical
                    depth of the occupied z-columns is ``SMOKE_TAU``, albedo 0.9,
                    isotropic phase, sun (directional, irradiance 3) + sky
                    (constant, 0.3·[0.8, 0.9, 1.1]): multiple scattering (eq15).

``scene_dict(name, size, data_dir)`` returns the dict (load with mi.load_dict);
``SCENES`` describes each one (its physics and what a reference must solve).
"""
import pathlib

import numpy as np

from optical_models import data

DATA = data.DIR
SMOKE_FILE = "smoke_density_55x111x56_float16.raw"
SMOKE_SIZES, SMOKE_SPACING = (55, 111, 56), 0.95238
SMOKE_TAU, SMOKE_ALBEDO = 10.0, 0.9
SKY = [0.24, 0.27, 0.33]
SUN = {"type": "directional", "direction": [-0.4, -1.0, -0.6], "irradiance": {"type": "rgb", "value": [3.0] * 3}}

SCENES = {
    "ct_emission": "emission + absorption: headsq CT, preset TF with albedo 0, background 0.1",
    "neghip_single": "single scattering with shadows: neghip, preset TF without emission, one "
                     "directional light, black background",
    "smoke_multiple": "multiple scattering: smoke, mean optical depth %g, albedo %g, isotropic, "
                      "sun + sky" % (SMOKE_TAU, SMOKE_ALBEDO),
}


def _unit_normalised(vector):
    v = np.asarray(vector, float)
    return (v / np.linalg.norm(v)).tolist()


def _tf_with(tf, **values):
    """A copy of transfer function ``tf`` with some of tau/albedo/emission replaced by constants."""
    import optical_models as om
    v = dict(tf.values(), **{k: np.full_like(tf.values()[k], c) for k, c in values.items()})
    return om.TransferFunction(tf.x, v["tau"], v["albedo"], v["emission"], tf.field_range, tf.name)


def ct_emission(size, data_dir=DATA):
    import optical_models as om
    vol = om.load_volume(pathlib.Path(data_dir) / "headsq_64x64x93_int16.nhdr")
    tf = _tf_with(om.TransferFunction.preset("headsq"), albedo=0.0)
    return om.scene_for_volume(vol, tf, width=size, height=size, light=False, background=0.1)


def neghip_single(size, data_dir=DATA):
    import optical_models as om
    vol = om.load_volume(pathlib.Path(data_dir) / "neghip_64x64x64_uint8.nhdr")
    tf = _tf_with(om.TransferFunction.preset("neghip"), emission=0.0)
    sun = dict(SUN, direction=_unit_normalised(SUN["direction"]))
    scene = om.scene_for_volume(vol, tf, width=size, height=size, light=sun)
    del scene["background"]
    return scene


def smoke_density(data_dir=DATA):
    """The smoke as an ``om.Volume`` of extinction: density scaled to mean z-column depth SMOKE_TAU."""
    import optical_models as om
    vol = om.load_volume(pathlib.Path(data_dir) / SMOKE_FILE, sizes=SMOKE_SIZES, dtype="float16",
                         spacing=SMOKE_SPACING)
    column = vol.data.sum(axis=0) * SMOKE_SPACING
    vol.data *= np.float32(SMOKE_TAU / column[column > 0].mean())
    return vol


def smoke_multiple(size, data_dir=DATA):
    import optical_models as om
    vol = smoke_density(data_dir)
    sun = dict(SUN, direction=_unit_normalised(SUN["direction"]))
    scene = om.scene_for_volume(vol, None, width=size, height=size, light=sun, background=SKY)
    scene["volume_box"]["interior"] = {"type": "heterogeneous", "sigma_t": vol.to_mitsuba(),
                                       "albedo": SMOKE_ALBEDO, "scale": 1.0, "phase": {"type": "isotropic"}}
    return scene


def smoke_checks(size, data_dir=DATA):
    """Scenes that test a multiple-scattering reference on the smoke (scene dicts by name):
    ``combined`` (= smoke_multiple), ``sun only`` and ``sky only`` (their images must add up to
    the combined one: light transport is linear in the emitters), ``furnace`` (albedo 1, sky 1,
    no sun: the exact image is 1 everywhere)."""
    out = {"combined": smoke_multiple(size, data_dir)}
    out["sun only"] = dict(out["combined"])
    del out["sun only"]["background"]
    out["sky only"] = {k: v for k, v in out["combined"].items() if k != "light"}
    furnace = {k: v for k, v in out["combined"].items() if k != "light"}
    furnace["background"] = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
    furnace["volume_box"] = dict(furnace["volume_box"], interior=dict(furnace["volume_box"]["interior"],
                                                                        albedo=1.0))
    out["furnace"] = furnace
    return out


BUILDERS = {"ct_emission": ct_emission, "neghip_single": neghip_single, "smoke_multiple": smoke_multiple}


def scene_dict(name, size=128, data_dir=DATA):
    """The scene dict of bench scene ``name`` (one of SCENES) at size x size pixels."""
    from optical_models.errors import InputError
    if name not in BUILDERS:
        raise InputError("bench: scene %r is not one of %s" % (name, ", ".join(BUILDERS)))
    if not (pathlib.Path(data_dir) / "README.md").is_file():
        raise InputError("bench: data directory %s not found" % data_dir)
    return BUILDERS[name](int(size), data_dir)
