"""Image files: linear EXR (OpenEXR) and sRGB PNG (Pillow), written atomically and verified.

``write_image`` writes through ``files.atomic_write``: a temporary file beside
the target, re-read before it is renamed (an EXR must give back the same
pixels, a PNG its signature and width x height), so a failure (a full disk
included) leaves no file. An image with NaN or Inf values is refused (one
line: how many, and the first pixel), never written silently. ``read_image``
returns linear float32 [height, width, 3] (PNG is decoded from sRGB) from a
regular file of at most ``MAX_IMAGE_PIXELS`` (the header is checked before the
pixels are read), and refuses NaN or Inf pixels the same way. ``write_srgb8``
writes an image that is already 8-bit sRGB (the demo's labelled contact sheet).
PNG goes through Pillow, never matplotlib: matplotlib's first use at a fresh
HOME builds its font cache and logs a warning about it (issue 12).
"""
import struct

import numpy as np

from optical_models.errors import InputError
from optical_models.io import files
from optical_models.io.files import atomic_write, regular_file

FORMATS = (".exr", ".png")
MAX_IMAGE_PIXELS = 8192 * 8192
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_output_path(path):
    """An .exr or .png path that can be written (refused before rendering otherwise)."""
    return files.check_output_path(path, FORMATS, "output")


def check_finite(path, image, what="not written"):
    """Refuse an image with NaN or Inf values (naming how many and the first pixel)."""
    a = np.asarray(image)
    bad = ~np.isfinite(a)
    if bad.any():
        y, x = (int(i) for i in np.argwhere(bad)[0][:2])
        raise InputError("%s: the image has %d non-finite values (NaN or Inf) of %d, the first at pixel "
                         "(x %d, y %d); %s" % (path, int(bad.sum()), a.size, x, y, what))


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
        _save_png(path, np.round(linear_to_srgb(_rgb(image)) * 255).astype(np.uint8))


def _save_png(path, rgb8):
    from PIL import Image
    Image.fromarray(np.ascontiguousarray(rgb8, np.uint8), "RGB").save(str(path), format="PNG")


def _verify(tmp, rgb):
    """The written file reads back: an EXR the same pixels, a PNG its signature and size."""
    h, w = rgb.shape[:2]
    if tmp.suffix.lower() == ".exr":
        back = read_image(tmp)
        if back.shape != rgb.shape or not np.array_equal(back, rgb):
            raise ValueError("EXR reads back %s, not the %s image written" % (back.shape, rgb.shape))
        return
    _verify_png(tmp, w, h)


def _verify_png(tmp, w, h):
    with open(tmp, "rb") as f:
        head = f.read(24)
    if head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError("no PNG header")
    width, height = struct.unpack(">II", head[16:24])
    if (width, height) != (w, h):
        raise ValueError("PNG header says %dx%d, not %dx%d" % (width, height, w, h))
    back = read_image(tmp)
    if back.shape != (h, w, 3):
        raise ValueError("PNG decodes to %s" % (back.shape,))


def write_image(path, image):
    """Write a finite linear image to ``path`` (.exr linear, .png sRGB 8-bit), atomically, verified."""
    path = check_output_path(path)
    rgb = _rgb(image)
    check_finite(path, rgb, "not written (a scene value that is NaN or overflows float32?)")
    return atomic_write(path, lambda tmp: _write(tmp, rgb), lambda tmp: _verify(tmp, rgb))


def write_srgb8(path, rgb8):
    """Write an 8-bit sRGB [height, width, 3] array as PNG, atomically, verified (no conversion)."""
    rgb8 = np.asarray(rgb8)
    if rgb8.dtype != np.uint8 or rgb8.ndim != 3 or rgb8.shape[-1] != 3:
        raise ValueError("write_srgb8 takes uint8 [h, w, 3], not %s %s" % (rgb8.dtype, rgb8.shape))
    h, w = rgb8.shape[:2]
    return atomic_write(files.check_output_path(path, (".png",), "output"),
                        lambda tmp: _save_png(tmp, rgb8), lambda tmp: _verify_png(tmp, w, h))


def save_figure(fig, path, dpi=100):
    """Write a matplotlib figure as PNG atomically (temporary file, then rename) and close it."""
    import matplotlib.pyplot as plt
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"), _verify_png_header)
    finally:
        plt.close(fig)


def _verify_png_header(tmp):
    with open(tmp, "rb") as f:
        if f.read(8) != _PNG_SIGNATURE:
            raise ValueError("no PNG header")


def read_image(path, max_pixels=MAX_IMAGE_PIXELS):
    """Linear float32 [h, w, 3] from an EXR or PNG file (finite, at most ``max_pixels``)."""
    path = regular_file(path, "image file")
    try:
        if path.suffix.lower() == ".exr":
            import OpenEXR
            with OpenEXR.File(str(path), header_only=True) as f:
                lo, hi = (np.asarray(v, np.int64) for v in f.header()["dataWindow"])
            w, h = (int(n) for n in hi - lo + 1)
            if w * h > max_pixels:
                raise InputError("%s: header 'dataWindow': %dx%d pixels, over the budget of %d" % (path, w, h, max_pixels))
            with OpenEXR.File(str(path)) as f:
                channels = f.channels()
                if "RGB" in channels:
                    image = channels["RGB"].pixels
                else:
                    image = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
            image = np.asarray(image, np.float32)
        elif path.suffix.lower() == ".png":
            image = srgb_to_linear(_read_png(path, max_pixels)).astype(np.float32)
        else:
            raise InputError("%s: image format %r is not supported (use .exr or .png)" % (path, path.suffix))
    except InputError:
        raise
    except Exception as e:
        raise InputError("%s: cannot read image: %s" % (path, e)) from None
    image = _rgb(image)
    check_finite(path, image, "not used")
    return image


def _read_png(path, max_pixels):
    """sRGB values in [0, 1] from a PNG (16-bit grey as 16-bit; alpha dropped, palettes expanded)."""
    from PIL import Image
    with Image.open(str(path)) as f:
        w, h = f.size
        if w * h > max_pixels:
            raise InputError("%s: PNG header: %dx%d pixels, over the budget of %d" % (path, w, h, max_pixels))
        if f.mode.startswith("I;16"):
            return np.asarray(f, np.float64) / 65535.0
        return np.asarray(f.convert("RGB"), np.float64) / 255.0
