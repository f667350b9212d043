"""Image files: linear EXR (OpenEXR) and sRGB PNG, written atomically.

``write_image`` renders to a temporary file beside the target and renames it,
so a failure leaves no truncated output. ``read_image`` returns linear float32
[height, width, 3] (PNG is decoded from sRGB).
"""
import pathlib

import numpy as np

from optical_models.errors import InputError
from optical_models.io.files import atomic_write

FORMATS = (".exr", ".png")


def check_output_path(path):
    path = pathlib.Path(path)
    if path.suffix.lower() not in FORMATS:
        raise InputError("%s: output format %r is not supported (use .exr or .png)" % (path, path.suffix))
    if not path.parent.exists():
        raise InputError("%s: output directory %s does not exist" % (path, path.parent))
    return path


def linear_to_srgb(x):
    x = np.clip(np.nan_to_num(np.asarray(x, np.float64), nan=0.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(x):
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def _rgb(image):
    a = np.asarray(image, np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    return np.ascontiguousarray(a[..., :3])


def _write(path, image):
    if path.suffix.lower() == ".exr":
        import OpenEXR
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        OpenEXR.File(header, {"RGB": _rgb(image)}).write(str(path))
    else:
        import matplotlib.image
        rgb8 = np.round(linear_to_srgb(_rgb(image)) * 255).astype(np.uint8)
        matplotlib.image.imsave(str(path), rgb8, format="png")


def write_image(path, image):
    """Write a linear image to ``path`` (.exr linear, .png sRGB 8-bit), atomically."""
    path = check_output_path(path)
    return atomic_write(path, lambda tmp: _write(tmp, image))


def save_figure(fig, path, dpi=100):
    """Write a matplotlib figure as PNG atomically (temporary file, then rename) and close it."""
    import matplotlib.pyplot as plt
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))
    finally:
        plt.close(fig)


def read_image(path):
    """Linear float32 [h, w, 3] from an EXR or PNG file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError("%s: image file not found" % path)
    try:
        if path.suffix.lower() == ".exr":
            import OpenEXR
            with OpenEXR.File(str(path)) as f:
                channels = f.channels()
                if "RGB" in channels:
                    image = channels["RGB"].pixels
                else:
                    image = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
            image = np.asarray(image, np.float32)
        elif path.suffix.lower() == ".png":
            import matplotlib.image
            image = matplotlib.image.imread(str(path))[..., :3]   # floats in [0, 1]
            image = srgb_to_linear(image).astype(np.float32)
        else:
            raise InputError("%s: image format %r is not supported (use .exr or .png)" % (path, path.suffix))
    except InputError:
        raise
    except Exception as e:
        raise InputError("%s: cannot read image: %s" % (path, e)) from None
    return _rgb(image)
