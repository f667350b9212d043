"""Camera views around a volume for fitting: an orbit (or a sphere) of training views, a held-out one, their renders.

``orbit_origin`` frames a bounding sphere at the scene's field of view (``DEFAULT_FOV``); the
generated scenes of ``optical_models.app.scene`` place their camera with it too. ``load_views``
builds a scene and its sensors from what can be sent to another process (dicts, an XML path,
sensor indices) as well as from Mitsuba objects; ``portable`` makes a scene or sensor dict
picklable (Mitsuba's transforms do not pickle; their matrices do, and come back bit for bit).
"""
import collections
import os

import numpy as np

from optical_models.errors import InputError

DEFAULT_FOV = 30.0


def orbit_origin(center, radius, view, fov=DEFAULT_FOV):
    """Camera position on ``view`` framing a sphere of ``radius`` around ``center``."""
    view = np.asarray(view, float) / np.linalg.norm(view)
    dist = 0.85 * radius / np.sin(np.radians(fov) / 2)   # box corners rarely hold data
    return np.asarray(center, float) + dist * view


def orbit_views(n, elevation_deg=25.0, azimuth0_deg=0.0):
    """``n`` view directions evenly spaced in azimuth around +y at one elevation."""
    az = np.radians(azimuth0_deg + 360.0 * np.arange(n) / n)
    el = np.radians(elevation_deg)
    return np.stack([np.cos(el) * np.sin(az), np.full(n, np.sin(el)), np.cos(el) * np.cos(az)], axis=1)


def sphere_views(n, hemisphere=False):
    """``n`` view directions on a Fibonacci lattice: near-uniform over the sphere (or its y >= 0 half).

    ``orbit_views`` puts every view on one circle, so the directions within its elevation of
    the poles are never seen (a missing cone in tomography, however large ``n``). Without
    lighting (emission-absorption) the views d and -d see the same line integrals: the
    ``hemisphere`` lattice spends all ``n`` views on distinct lines.
    """
    i = np.arange(n) + 0.5
    y = 1 - i / n if hemisphere else 1 - 2 * i / n
    az = np.pi * (3 - np.sqrt(5)) * i                     # the golden angle
    r = np.sqrt(np.maximum(1 - y ** 2, 0))
    return np.stack([r * np.sin(az), y, r * np.cos(az)], axis=1)


def held_out_view(n):
    """The held-out direction for an orbit of ``n``: between two training views, higher up."""
    return orbit_views(1, elevation_deg=50.0, azimuth0_deg=180.0 / max(n, 1))[0]


def orbit_sensors(vol, views, width, height, spp=16):
    """Perspective sensors framing ``vol``'s bounding box from each direction in ``views``."""
    import mitsuba as mi
    return [mi.load_dict(d) for d in orbit_sensor_dicts(vol, views, width, height, spp)]


def orbit_sensor_dicts(vol, views, width, height, spp=16):
    """The sensors of ``orbit_sensors`` as dicts for ``mi.load_dict`` (to build them in another process)."""
    import mitsuba as mi
    lo, hi = (np.asarray(b, float) for b in vol.bbox)
    center, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    sensors = []
    for v in np.atleast_2d(views):
        origin = orbit_origin(center, radius, v)
        up = [0, 0, 1] if abs(v[1]) > 0.99 * np.linalg.norm(v) else [0, 1, 0]
        sensors.append({
            "type": "perspective", "fov": DEFAULT_FOV,
            "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(), target=center.tolist(), up=up),
            "sampler": {"type": "independent", "sample_count": int(spp)},
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"}})
    return sensors


PortableTransform = collections.namedtuple("PortableTransform", "matrix inverse_transpose")


def portable(value):
    """A scene or sensor description with every ``ScalarTransform4f`` as a ``PortableTransform``."""
    import mitsuba as mi
    if isinstance(value, dict):
        return {k: portable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [portable(v) for v in value]
    if isinstance(value, mi.ScalarTransform4f):
        return PortableTransform(np.array(value.matrix), np.array(value.inverse_transpose))
    return value


def _restored(value):
    import mitsuba as mi
    if isinstance(value, dict):
        return {k: _restored(v) for k, v in value.items()}
    if isinstance(value, PortableTransform):
        return mi.ScalarTransform4f(mi.ScalarMatrix4f(value.matrix), mi.ScalarMatrix4f(value.inverse_transpose))
    return value


def load_views(scene, sensors=None):
    """(``mi.Scene``, [``mi.Sensor``]) of a scene and sensors given as objects or descriptions.

    scene:   an ``mi.Scene``, a scene dict (``portable`` or not) or a scene XML path.
    sensors: None (the scene's sensors) or a list whose entries are ``mi.Sensor``s,
             sensor dicts, or indices into the scene's sensors.
    """
    import mitsuba as mi
    from optical_models.io.scenes import load_scene
    if isinstance(scene, dict):
        scene = mi.load_dict(_restored(scene))
    elif isinstance(scene, (str, os.PathLike)):
        scene = load_scene(scene)
    own = list(scene.sensors())
    if sensors is None:
        return scene, own
    out = []
    for i, s in enumerate(sensors):
        if isinstance(s, dict):
            s = mi.load_dict(_restored(s))
        elif isinstance(s, (int, np.integer)) and not isinstance(s, bool):
            if not 0 <= s < len(own):
                raise InputError("sensors[%d]: index %d, but the scene has %d sensors" % (i, s, len(own)))
            s = own[s]
        out.append(s)
    return scene, out


def render_views(scene, sensors, integrator=None, spp=None, seed=0):
    """Render ``scene`` from each sensor: numpy [N, h, w, C] (targets of a known volume)."""
    import drjit as dr
    integrator = integrator or scene.integrator()
    with dr.suspend_grad():
        return np.stack([np.array(integrator.render(scene, s, seed=seed + i, spp=int(spp or 0)), np.float32)
                         for i, s in enumerate(sensors)])
