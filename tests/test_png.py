"""PNG files without matplotlib (issue 12): the 8-bit sRGB encoding against the IEC 61966-2-1
formula written out here, the header budget, and no matplotlib import (so no font-cache
warning at a fresh HOME) when the demo writes its PNGs and its labelled contact sheet."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from optical_models.errors import InputError
from optical_models.io import imageio


def srgb_encode(linear):
    """IEC 61966-2-1: the sRGB value in [0, 1] of a linear value in [0, 1]."""
    c = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def test_png_bytes_are_the_nearest_srgb_byte(tmp_path):
    ramp = np.linspace(-0.1, 1.1, 40 * 30 * 3).reshape(40, 30, 3).astype(np.float32)
    path = tmp_path / "ramp.png"
    imageio.write_image(path, ramp)
    with Image.open(path) as f:
        assert f.mode == "RGB" and f.size == (30, 40)
        rgb8 = np.asarray(f)
    assert np.abs(rgb8 - 255 * srgb_encode(ramp)).max() <= 0.5 + 1e-4   # float32 input, float64 formula
    # published anchors: linear 0.5 is sRGB 0.7354 (187.5 -> 188), 18% grey 0.4614 (117.6 -> 118)
    imageio.write_image(path, np.array([[[0.0, 0.18, 0.5], [1.0, 2.0, -1.0]]]))
    with Image.open(path) as f:
        assert np.asarray(f).tolist() == [[[0, 118, 188], [255, 255, 0]]]


def test_png_reads_back_within_half_a_step(tmp_path):
    image = np.random.default_rng(3).random((16, 24, 3)).astype(np.float32)
    imageio.write_image(tmp_path / "r.png", image)
    back = imageio.read_image(tmp_path / "r.png")
    assert back.shape == (16, 24, 3) and back.dtype == np.float32
    assert np.abs(255 * srgb_encode(back) - 255 * srgb_encode(image)).max() <= 0.5 + 1e-3


def test_png_over_the_pixel_budget_is_refused_before_decoding(tmp_path):
    imageio.write_image(tmp_path / "big.png", np.zeros((8, 8, 3)))
    with pytest.raises(InputError, match=r"big\.png: PNG header: 8x8 pixels, over the budget of 63"):
        imageio.read_image(tmp_path / "big.png", max_pixels=63)


def test_write_srgb8_refuses_floats(tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        imageio.write_srgb8(tmp_path / "f.png", np.zeros((4, 4, 3)))
    assert not (tmp_path / "f.png").exists()


def test_demo_pngs_do_not_import_matplotlib(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    code = ("import sys, numpy as np\n"
            "from pathlib import Path\n"
            "import optical_models as om; om.use()\n"
            "from optical_models.app import demo, cli\n"
            "from optical_models.io import imageio\n"
            "out = Path(sys.argv[1])\n"
            "image = np.random.default_rng(1).random((12, 10, 3))\n"
            "imageio.write_image(out / 'one.png', image)\n"
            "imageio.read_image(out / 'one.png')\n"
            "demo._contact_sheet(out / 'sheet.png', [('dvr_absorption (0.1 s)', image)] * 5)\n"
            "print('matplotlib' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                          env={"HOME": str(home), "PATH": "/usr/bin:/bin"}, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False" and proc.stderr == ""
    with Image.open(tmp_path / "sheet.png") as f:
        sheet = np.asarray(f)
    # 4 columns of tiles enlarged by ceil(256 / 10) = 26, 2 rows; the title and labels are black text
    assert sheet.shape == (28 + 2 * (20 + 12 * 26 + 8), 8 + 4 * (10 * 26 + 8), 3)
    assert (sheet[:28].min(axis=-1) < 64).any() and (sheet[28:48, :268].min(axis=-1) < 64).any()
