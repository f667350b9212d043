"""What a fit leaves in its output folder: fitted grids (.vol and OpenVDB .vdb), the fitted transfer
function, fit.json and loss.json, the loss curve (loss.png) and fitted-vs-target renders."""
import json

import numpy as np

from optical_models.fitting.fit import load_targets


def write_outputs(out, result, scene, vol, tf, target_paths):
    """Fitted grids (.vol, .vdb), TF JSON, fit.json, loss.png and fitted-vs-target renders in ``out``."""
    from optical_models.io import imageio
    from optical_models.io.files import atomic_write_text
    from optical_models.io.volumes import Volume, save_volume
    from optical_models.physics.transfer import TransferFunction
    lo, hi = (vol.bbox if vol is not None else (np.asarray(scene.bbox().min), np.asarray(scene.bbox().max)))
    scalars, written = {}, []
    for key, value in result.values.items():
        if value.ndim == 4:
            name = "fitted_%s" % key.split(".")[-2 if key.endswith(".data") else -1]
            spacing = (np.asarray(hi) - np.asarray(lo)) / np.asarray(value.shape[2::-1])
            fitted = Volume(value, spacing=tuple(spacing), origin=tuple(lo))
            for ext in (".vol", ".vdb") if value.shape[3] == 1 else (".vol",):   # a .vdb holds one channel
                save_volume(out / (name + ext), fitted)
                written.append(name + ext)
        else:
            scalars[key] = value.tolist()
    tf_keys = {k.rsplit(".", 1)[1]: v for k, v in result.values.items() if ".transfer_function." in k}
    if tf is not None and tf_keys:
        vals = dict(tf.values(), **tf_keys)
        TransferFunction(tf.x, vals["tau"], vals["albedo"], vals["emission"], tf.field_range,
                         name=tf.name + "_fitted").to_json(out / "transfer_function.json")
        written.append("transfer_function.json")
    summary = {"optimiser": result.optimiser, "stochastic": result.stochastic, "interrupted": result.interrupted,
               "initial_loss": result.initial_loss, "final_loss": result.final_loss,
               "train_psnr_db": result.train_psnr, "held_out": result.held_out, "timings": result.timings,
               "levels": result.levels, "values": scalars, "files": written}
    atomic_write_text(out / "fit.json", json.dumps(summary, indent=1))
    atomic_write_text(out / "loss.json", json.dumps(result.history, indent=0))
    loss_plot(out / "loss.png", result.history)
    targets, _ = load_targets(target_paths)
    for i, (fitted, target) in enumerate(zip(result.images, targets)):
        imageio.write_image(out / ("fit_vs_target_%02d.png" % i),
                            np.concatenate([fitted, np.asarray(target)[..., :fitted.shape[-1]]], axis=1))
    if result.held_out_image is not None:
        imageio.write_image(out / "held_out_fitted.png", result.held_out_image)


def loss_plot(path, history):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    loss = [max(h["loss"], 1e-30) for h in history]
    ax.semilogy(range(len(loss)), loss, lw=1)
    for i in range(1, len(history)):
        if history[i]["level"] != history[i - 1]["level"]:
            ax.axvline(i, color="grey", ls=":", lw=0.8)
    ax.set_xlabel("loss evaluation")
    ax.set_ylabel("loss")
    ax.set_title("fit loss (dotted: coarse-to-fine levels)")
    fig.tight_layout()
    from optical_models.io.imageio import save_figure
    save_figure(fig, path)
