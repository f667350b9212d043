"""What the benchmark scripts share: where results and charts go, and how they are written.

Every results JSON is the script's result merged over ``run_metadata()`` (machine, CPUs, date,
load, variant, commit) and written with ``atomic_write_text``; every chart through
``imageio.save_figure`` (atomic too), on axes from ``subplots``. ``out_dir`` defaults to this folder (results/, charts/).
"""
import json
import os
import pathlib

HERE = pathlib.Path(__file__).resolve().parent


def write_results(name, result, out_dir=HERE, indent=1):
    """``out_dir/results/<name>.json``: ``result`` over the run metadata (load average at the end added).

    The metadata is taken when the file is written, so its own load average at that moment is not
    kept as the start's: a script records the load it started at by putting ``loadavg_start``
    (``os.getloadavg()`` taken at its start) into ``result``."""
    from optical_models.io.files import atomic_write_text, run_metadata
    path = pathlib.Path(out_dir) / "results" / ("%s.json" % name)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = run_metadata(loadavg_end=list(os.getloadavg()))
    del meta["loadavg_start"]
    out = dict(meta, **result)
    atomic_write_text(path, json.dumps(out, indent=indent))
    return path


def subplots(*args, **kwargs):
    """``plt.subplots`` on matplotlib's file-only Agg backend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.subplots(*args, **kwargs)


def panel_row(entries, width, height):
    """One row of panels, one per item of the dict ``entries``: (fig, [(ax, name, entry)])."""
    import numpy as np
    fig, axes = subplots(1, len(entries), figsize=(width * len(entries), height))
    return fig, list(zip(np.atleast_1d(axes), entries, entries.values()))


def save_chart(fig, name, out_dir=HERE, dpi=110):
    """``out_dir/charts/<name>.png`` (the figure is closed)."""
    from optical_models.io.imageio import save_figure
    path = pathlib.Path(out_dir) / "charts" / ("%s.png" % name)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=dpi)
    return path
