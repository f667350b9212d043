"""Build a Mitsuba scene around a volume, so that no XML is needed to start.

The volume sits in a null-BSDF cube spanning its physical bounding box
(voxel spacing kept). The camera looks at the box centre from the front-right
and above, close enough that the box's inscribed content fills the view; one
directional light comes from above the camera, and a constant background
supplies I0 (Max's "background intensity" seen through the volume).
"""
import os

import numpy as np

from optical_models.errors import InputError
from optical_models.fitting.views import DEFAULT_FOV, orbit_origin

DEFAULT_VIEW = np.array([0.9, 0.55, 1.6])
DEFAULT_LIGHT_DIRECTION = np.array([-0.4, -1.0, -0.6])   # propagation direction


def scene_for_volume(vol, transfer_function=None, model="dvr_emission_absorption",
                     width=256, height=256, spp=None, light=None, background=None,
                     view=None, integrator_params=None):
    """Scene dict for ``mi.load_dict`` rendering ``vol`` with integrator ``model``.

    vol:               an ``optical_models.Volume``.
    transfer_function: a ``TransferFunction`` (the medium is then a scalar
                       field classified after interpolation); None renders
                       the data as extinction ``sigma_t`` directly.
    light:             None (a directional light, irradiance 3), False (no light),
                       or a Mitsuba emitter dict.
    background:        constant background radiance (float or RGB), default 0.1.
    """
    import mitsuba as mi
    name = os.path.basename(vol.path or "") or "<array>"
    if transfer_function is not None and vol.channels != 1:
        raise InputError("%s: field 'data': %d channels; a transfer function classifies a one-channel volume"
                         % (name, vol.channels))
    if transfer_function is None and vol.channels not in (1, 3):
        raise InputError("%s: field 'data': %d channels; sigma_t takes 1 (grey) or 3 (RGB)" % (name, vol.channels))
    for field, value in (("width", width), ("height", height), ("spp", 16 if spp is None else spp)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise InputError("scene_for_volume: field '%s': %r is not a positive integer" % (field, value))
    T = mi.ScalarTransform4f
    lo, hi = (np.asarray(b, float) for b in vol.bbox)
    center, half = (lo + hi) / 2, (hi - lo) / 2
    medium = {"type": "dvr", "id": "volume"}
    if transfer_function is not None:
        medium.update(field=vol.to_mitsuba(), transfer_function=transfer_function.dumps())
    else:
        medium.update(sigma_t=vol.to_mitsuba(), albedo=0.8)
    origin = orbit_origin(center, np.linalg.norm(half), DEFAULT_VIEW if view is None else view)
    integrator = {"type": model}
    integrator.update(integrator_params or {})
    scene = {
        "type": "scene",
        "integrator": integrator,
        "sensor": {
            "type": "perspective", "fov": DEFAULT_FOV,
            "to_world": T().look_at(origin=origin.tolist(), target=center.tolist(), up=[0, 1, 0]),
            "sampler": {"type": "independent", "sample_count": spp or 16},
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
        },
        "volume_box": {
            "type": "cube", "bsdf": {"type": "null"}, "interior": medium,
            "to_world": T().translate(center.tolist()).scale(half.tolist()),
        },
        "background": {"type": "constant",
                       "radiance": {"type": "rgb", "value": _rgb(0.1 if background is None else background)}},
    }
    if light is None:
        d = DEFAULT_LIGHT_DIRECTION / np.linalg.norm(DEFAULT_LIGHT_DIRECTION)
        scene["light"] = {"type": "directional", "direction": d.tolist(),
                          "irradiance": {"type": "rgb", "value": [3.0, 3.0, 3.0]}}
    elif light is not False:
        scene["light"] = light
    return scene


def _rgb(value):
    v = np.broadcast_to(np.asarray(value, float), (3,))
    return [float(x) for x in v]
