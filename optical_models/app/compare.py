"""Image error metrics and the `optical-models compare` report.

    RMSE     = sqrt(mean((x - ref)^2))                       over all pixels and channels
    relMSE   = mean((x - ref)^2 / (ref^2 + 1e-2))            (the usual rendering relative MSE)
    PSNR     = 10 log10(peak^2 / MSE), peak = max(ref)       in dB

``ladder`` renders each rung of Max's ladder on one scene and attributes the
final image to emission, unshadowed single scattering, shadowing and
multiple scattering (differences of consecutive rungs).
"""
import numpy as np

LADDER = (
    ("background (absorption)", "dvr_absorption", {}),
    ("+ emission", "dvr_emission_absorption", {}),
    ("+ single scattering, unshadowed", "dvr_single_scatter", {"shadows": False}),
    ("+ shadows", "dvr_single_scatter", {"shadows": True}),
    ("+ multiple scattering", "dvr_multiple_mc", {"max_depth": -1}),
)


def rmse(x, ref):
    return float(np.sqrt(np.mean((np.asarray(x, np.float64) - ref) ** 2)))


def rel_mse(x, ref):
    ref = np.asarray(ref, np.float64)
    return float(np.mean((np.asarray(x, np.float64) - ref) ** 2 / (ref ** 2 + 1e-2)))


def psnr(x, ref):
    mse = np.mean((np.asarray(x, np.float64) - ref) ** 2)
    peak = float(np.max(ref)) or 1.0
    return float("inf") if mse == 0 else float(10 * np.log10(peak ** 2 / mse))


def metrics(x, ref):
    return {"rmse": rmse(x, ref), "rel_mse": rel_mse(x, ref), "psnr_db": psnr(x, ref)}


def report_png(path, panels, error_image, title):
    """Side-by-side panels [(label, linear image)] plus a heat map of |difference|."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optical_models.io.imageio import linear_to_srgb, save_figure
    n = len(panels) + 1
    fig, axes = plt.subplots(1, n, figsize=(3.4 * n, 3.6), squeeze=False)
    for ax, (label, image) in zip(axes[0], panels):
        ax.imshow(linear_to_srgb(image))
        ax.set_title(label, fontsize=9)
        ax.axis("off")
    ax = axes[0][-1]
    im = ax.imshow(np.mean(np.abs(error_image), axis=-1), cmap="inferno")
    ax.set_title("|difference| (mean over RGB)", fontsize=9)
    ax.axis("off")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def ladder(scene, spp=64, progress=False):
    """Render every rung on ``scene``; returns [(label, image, seconds)] and the attribution shares.

    Shares are the mean of each rung-to-rung difference divided by the mean
    of the last rung (so they sum to 1 with the background share).
    """
    from optical_models.app.render import make_integrator, render
    rungs = []
    for label, name, params in LADDER:
        image, seconds = render(scene, integrator=make_integrator(name, params), spp=spp,
                                progress=progress)
        rungs.append((label, image, seconds))
    total = float(np.mean(rungs[-1][1])) or 1.0
    shares = {rungs[0][0]: float(np.mean(rungs[0][1])) / total}
    for (_, prev, _), (label, image, _) in zip(rungs, rungs[1:]):
        shares[label] = float(np.mean(image - prev)) / total
    return rungs, shares
