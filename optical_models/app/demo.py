"""``make demo``: the embedded default volume rendered with every model.

Writes ``<model>.png`` per registered model and ``contact_sheet.png`` (all of
them side by side, labelled with the model name and render time) into the
output folder, and prints one line per model: what it computed (the model's
line of ``optical-models models``, the grid solve's iterations and residual,
dvr_auto's choice) and how long the render took.

Settings chosen for this volume (the buckyball is a hollow shell, mostly vacuum):
P1 diffusion (``dvr_pn``) is solved on a 4³ grid, the one resolution at which the
extinction floor of its diffusion coefficients covers under 25% of the voxels (at
5-16 voxels 34-62% of the cells are empty and P1 is unreliable there, the solver
warns; at 16 its conjugate gradients also stall at a residual ~4e-4). On 4³ blocks
the largest optical depth across the grid of the bucky preset is 1.9, under the 2
below which P1 warns that the medium is too thin, so the demo's transfer function
is the preset with its extinction x1.25 (depth 2.4; the same for every model).
"""
import numpy as np

from optical_models.io import imageio
from optical_models.app import render
from optical_models.errors import InputError


TAU_SCALE = 1.25                             # see the module docstring
SETTINGS = {"dvr_pn": {"resolution": 4}}


def _computed(model, integrator):
    """What the render computed: the model's line of ``optical-models models``, then the grid
    solve's outcome or dvr_auto's choice."""
    line = render.MODELS.get(model, model)
    solution = getattr(integrator, "solution", None)
    if solution is not None:
        line += " [%s]" % solution.summary()
    choice = getattr(integrator, "last_choice", None)
    if choice is not None:
        line += " [%s]" % choice
    return line


def _contact_sheet(path, images, cols=4, tile=256, pad=8):
    """All the renders in rows of ``cols``, each enlarged (nearest pixel, by a whole factor) to at
    least ``tile`` pixels wide under its label, below a title; drawn with Pillow's built-in font
    (no font scan, so no font-cache warning at a fresh HOME)."""
    from PIL import Image, ImageDraw, ImageFont
    label_font, title_font = ImageFont.load_default(size=13), ImageFont.load_default(size=16)
    h, w = images[0][1].shape[:2]
    scale = max(1, -(-tile // w))
    cell_w, cell_h, label_h, title_h = w * scale, h * scale, 20, 28
    cols = min(cols, len(images))
    rows = -(-len(images) // cols)
    sheet = Image.new("RGB", (pad + cols * (cell_w + pad), title_h + rows * (label_h + cell_h + pad)), "white")
    draw = ImageDraw.Draw(sheet)
    draw.text((pad, 6), "optical-models: the embedded default volume through Max's ladder", fill="black",
              font=title_font)
    for i, (label, image) in enumerate(images):
        x, y = pad + (i % cols) * (cell_w + pad), title_h + (i // cols) * (label_h + cell_h + pad)
        rgb8 = np.round(imageio.linear_to_srgb(image) * 255).astype(np.uint8)
        sheet.paste(Image.fromarray(rgb8, "RGB").resize((cell_w, cell_h), Image.NEAREST), (x, y + label_h))
        draw.text((x, y + 3), label, fill="black", font=label_font)
    imageio.write_srgb8(path, np.asarray(sheet))


def run_demo(out, spp=16, size=256):
    import mitsuba as mi
    from optical_models.app.scene import scene_for_volume
    from optical_models.physics.transfer import TransferFunction
    from optical_models.io.volumes import default_volume
    out.mkdir(parents=True, exist_ok=True)
    vol = default_volume()
    preset = TransferFunction.for_volume(vol)
    v = preset.values()
    tf = TransferFunction(preset.x, TAU_SCALE * v["tau"], v["albedo"], v["emission"], preset.field_range,
                          preset.name)
    models = render.available_models()
    if not models:
        raise InputError("demo: no dvr_* model is registered for variant %s" % mi.variant())
    images = []
    for model in models:
        scene = mi.load_dict(scene_for_volume(vol, transfer_function=tf, model=model, width=size, height=size,
                                              spp=spp, integrator_params=SETTINGS.get(model)))
        image, seconds = render.render(scene)
        imageio.write_image(out / (model + ".png"), image)
        images.append(("%s (%.1f s)" % (model, seconds), image))
        print("%-24s %7.2f s  %s  -> %s" % (model, seconds, _computed(model, scene.integrator()), out / (model + ".png")))
    _contact_sheet(out / "contact_sheet.png", images)
    print("contact sheet -> %s" % (out / "contact_sheet.png"))
