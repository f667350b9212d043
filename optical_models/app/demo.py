"""``make demo``: the embedded default volume rendered with every model.

Writes ``<model>.png`` per registered model and ``contact_sheet.png`` (all of
them side by side, labelled with the model name and render time) into the
output folder.
"""
import numpy as np

from optical_models.io import imageio
from optical_models.app import render
from optical_models.io.imageio import save_figure
from optical_models.errors import InputError


def _contact_sheet(path, images):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cols = min(4, len(images))
    rows = (len(images) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.5 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (label, image) in zip(axes.flat, images):
        ax.imshow(imageio.linear_to_srgb(image))
        ax.set_title(label, fontsize=9)
    fig.suptitle("optical-models: the embedded default volume through Max's ladder")
    fig.tight_layout()
    save_figure(fig, path)


def run_demo(out, spp=16, size=256):
    import mitsuba as mi
    from optical_models.app.scene import scene_for_volume
    from optical_models.physics.transfer import TransferFunction
    from optical_models.io.volumes import default_volume
    out.mkdir(parents=True, exist_ok=True)
    vol = default_volume()
    tf = TransferFunction.for_volume(vol)
    models = render.available_models()
    if not models:
        raise InputError("demo: no dvr_* model is registered for variant %s" % mi.variant())
    images = []
    for model in models:
        scene = mi.load_dict(scene_for_volume(vol, transfer_function=tf, model=model,
                                              width=size, height=size, spp=spp))
        image, seconds = render.render(scene)
        image = np.nan_to_num(image)
        imageio.write_image(out / (model + ".png"), image)
        images.append(("%s (%.1f s)" % (model, seconds), image))
        print("%-24s %6.2f s  -> %s" % (model, seconds, out / (model + ".png")))
    _contact_sheet(out / "contact_sheet.png", images)
    print("contact sheet -> %s" % (out / "contact_sheet.png"))
