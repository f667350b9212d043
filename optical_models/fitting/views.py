"""Camera views around a volume for fitting: an orbit of training views, a held-out one, their renders.

``orbit_origin`` frames a bounding sphere at the scene's field of view (``DEFAULT_FOV``); the
generated scenes of ``optical_models.app.scene`` place their camera with it too.
"""
import numpy as np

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


def held_out_view(n):
    """The held-out direction for an orbit of ``n``: between two training views, higher up."""
    return orbit_views(1, elevation_deg=50.0, azimuth0_deg=180.0 / max(n, 1))[0]


def orbit_sensors(vol, views, width, height, spp=16):
    """Perspective sensors framing ``vol``'s bounding box from each direction in ``views``."""
    import mitsuba as mi
    lo, hi = (np.asarray(b, float) for b in vol.bbox)
    center, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    sensors = []
    for v in np.atleast_2d(views):
        origin = orbit_origin(center, radius, v)
        up = [0, 0, 1] if abs(v[1]) > 0.99 * np.linalg.norm(v) else [0, 1, 0]
        sensors.append(mi.load_dict({
            "type": "perspective", "fov": DEFAULT_FOV,
            "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(), target=center.tolist(), up=up),
            "sampler": {"type": "independent", "sample_count": int(spp)},
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height),
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"}}))
    return sensors


def render_views(scene, sensors, integrator=None, spp=None, seed=0):
    """Render ``scene`` from each sensor: numpy [N, h, w, C] (targets of a known volume)."""
    import drjit as dr
    integrator = integrator or scene.integrator()
    with dr.suspend_grad():
        return np.stack([np.array(integrator.render(scene, s, seed=seed + i, spp=int(spp or 0)), np.float32)
                         for i, s in enumerate(sensors)])
