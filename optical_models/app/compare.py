"""The `optical-models compare` report (metrics from ``optical_models.io.metrics``).

``ladder`` renders each rung of Max's ladder on one scene and attributes the
final image to emission, unshadowed single scattering, shadowing and
multiple scattering (differences of consecutive rungs).
"""
import numpy as np

from optical_models.io.metrics import metrics, psnr, rel_mse, rmse  # noqa: F401 (compare's API)

LADDER = (
    ("background (absorption)", "dvr_absorption", {}),
    ("+ emission", "dvr_emission_absorption", {}),
    ("+ single scattering, unshadowed", "dvr_single_scatter", {"shadows": False}),
    ("+ shadows", "dvr_single_scatter", {"shadows": True}),
    ("+ multiple scattering", "dvr_multiple_mc", {"max_depth": -1}),
)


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


def ladder(scene, spp=64, progress=False, **budgets):
    """Render every rung on ``scene``; returns [(label, image, seconds)] and the attribution shares.

    Shares are the mean of each rung-to-rung difference divided by the mean
    of the last rung (so they sum to 1 with the background share). ``budgets``
    (max_hours, max_pixels) go to each ``render``.
    """
    from optical_models.app.render import make_integrator, render
    rungs = []
    for label, name, params in LADDER:
        image, seconds = render(scene, integrator=make_integrator(name, params), spp=spp,
                                progress=progress, **budgets)
        rungs.append((label, image, seconds))
    total = float(np.mean(rungs[-1][1])) or 1.0
    shares = {rungs[0][0]: float(np.mean(rungs[0][1])) / total}
    for (_, prev, _), (label, image, _) in zip(rungs, rungs[1:]):
        shares[label] = float(np.mean(image - prev)) / total
    return rungs, shares
