"""A Mitsuba scene suite run with Mitsuba's own acceptance rule (``src/render/tests/test_renders.py``).

The suite is the 12 participating-media scenes of the mitsuba-data repository,
read where they lie (env ``OPTICAL_MODELS_MITSUBA_DATA``, the mitsuba-data root,
else ``<repo>/../shared/mitsuba-data``). Each scene wraps the tested integrator in
a ``moment`` integrator, whose AOVs are the per-pixel first and second moments in
XYZ; the RGB references (and their per-sample variance) are converted to XYZ.

**Acceptance rule**, per pixel channel, with the reference's per-sample variance:

    z = |mean - ref| * sqrt(spp / max(ref_var, 1e-4)),   p = 2 (1 - Phi(z)) = erfc(z / sqrt 2),
    alpha = 1 - 0.99 ** (1 / number_of_channels)          (Sidak, significance 0.01),
    accepted when at least 99.75% of the channels have p > alpha.

The rule holds at any spp, since the reference's variance is divided by the
tested render's spp. It is a test of the mean against the reference's noise:
a render whose own variance exceeds the reference's fails it more often.

Every render runs in a fresh subprocess (``python -m optical_models.app.suite
render ...``): a long-lived process rendering many different scenes can hang in
the JIT (Mitsuba #1533).

    python -m optical_models.app.suite run [--integrator dvr_multiple_mc] [--spp 256] [NAMES...]
"""
import argparse
import json
import os
import pathlib
import re
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET

import numpy as np

from optical_models.errors import InputError

ROOT = pathlib.Path(__file__).resolve().parents[2]
SUITE = pathlib.Path("tests/scenes/participating_media")
SIGNIFICANCE, MIN_PASSED, VAR_FLOOR = 0.01, 0.9975, 1e-4
_SCENE = re.compile(r"^test_(.+)_(volpath|volpathmis)\.xml$")


def data_root():
    """The mitsuba-data root: ``$OPTICAL_MODELS_MITSUBA_DATA`` else ``<repo>/../shared/mitsuba-data``."""
    return pathlib.Path(os.environ.get("OPTICAL_MODELS_MITSUBA_DATA") or ROOT.parent / "shared" / "mitsuba-data")


def suite_dir():
    return data_root() / SUITE


def available():
    """True when the suite's folder holds its scenes."""
    return suite_dir().is_dir() and bool(scene_names())


def _scenes():
    folder = suite_dir()
    if not folder.is_dir():
        return {}
    return {m.group(1): (folder / p.name, m.group(2))
            for p in sorted(folder.glob("test_*.xml")) if (m := _SCENE.match(p.name))}


def scene_names():
    """The scene stems, e.g. ``"homo_area_light"`` (sorted)."""
    return sorted(_scenes())


def scene_path(name):
    """The scene's XML; a path is returned as it is."""
    if str(name).endswith(".xml"):
        return pathlib.Path(name)
    scenes = _scenes()
    if name not in scenes:
        raise InputError("%s: no scene %r (scenes: %s)" % (suite_dir(), name, ", ".join(scenes) or "none"))
    return scenes[name][0]


def reference_integrator(name):
    """The integrator the scene was written for (``volpath`` or ``volpathmis``)."""
    return _scenes()[name][1]


def reference_from(path_mean, path_var):
    """``(ref_xyz, ref_var_xyz)`` [H, W, 3] float32 from an image and its per-sample variance (RGB or XYZ EXRs)."""
    import mitsuba as mi

    def xyz(path):
        if not pathlib.Path(path).is_file():
            raise InputError("%s: reference image not found" % path)
        return np.array(mi.Bitmap(str(path)).convert(mi.Bitmap.PixelFormat.XYZ, mi.Struct.Type.Float32, False))
    return xyz(path_mean), xyz(path_var)


def reference(name):
    """The suite's reference of scene ``name`` in XYZ: ``(ref_xyz, ref_var_xyz)``."""
    refs = suite_dir() / "refs"
    return reference_from(refs / ("test_%s_ref_rgb.exr" % name), refs / ("test_%s_ref_rgb_var.exr" % name))


def accept(mean, ref, ref_var, spp):
    """Mitsuba's rule: ``(passed, fraction of channels with p > alpha, details)``."""
    from scipy.special import erfc
    mean, ref, ref_var = (np.asarray(a, dtype=np.float64) for a in (mean, ref, ref_var))
    if mean.shape != ref.shape or ref.shape != ref_var.shape:
        raise InputError("accept: image shape %s differs from the reference's %s / %s"
                         % (mean.shape, ref.shape, ref_var.shape))
    z = np.abs(mean - ref) * np.sqrt(spp / np.maximum(ref_var, VAR_FLOOR))
    p = erfc(z / np.sqrt(2.0))
    alpha = 1.0 - (1.0 - SIGNIFICANCE) ** (1.0 / p.size)
    fraction = float(np.count_nonzero(p > alpha)) / p.size
    details = {"alpha": alpha, "channels": int(p.size), "failed_channels": int(np.count_nonzero(p <= alpha)),
               "max_z": float(z.max()), "mean": float(mean.mean()), "ref_mean": float(ref.mean())}
    return fraction >= MIN_PASSED, fraction, details


def _xml_integrator_params(path):
    """The parameters the scene's XML gives its nested ``$integrator`` (e.g. ``max_depth``)."""
    casts = {"integer": int, "float": float, "boolean": lambda v: v.lower() == "true", "string": str}
    path = pathlib.Path(path)
    root = ET.parse(path).getroot()
    for outer in root.iter("integrator"):
        if outer.get("type") == "moment":
            inner = outer.find("integrator")
            if inner is not None:
                return {c.get("name"): casts[c.tag](c.get("value")) for c in inner if c.tag in casts}
    for include in root.iter("include"):          # the suite's scenes declare their integrator in an include
        found = _xml_integrator_params(path.parent / include.get("filename"))
        if found:
            return found
    return {}


def _zero_albedo(scene):
    import drjit as dr
    import mitsuba as mi
    params = mi.traverse(scene)
    keys = [k for k in params.keys() if "albedo" in k.split(".") and not isinstance(params[k], (int, float, bool))]
    for k in keys:
        params[k] = dr.zeros(type(params[k]), dr.shape(params[k]))
    params.update()
    return keys


def _render_here(path, integrator, params, spp, res, seed, albedo_zero):
    """In this process: ``(mean_xyz, m2_xyz)`` [res, res, 3] of the scene under ``moment(integrator)``."""
    import drjit as dr
    import mitsuba as mi
    import optical_models as om
    om.use()
    scene = mi.load_file(str(path), integrator=integrator, spp=spp, res=res)
    nested = dict(_xml_integrator_params(path), **(params or {}))
    moment = mi.load_dict({"type": "moment", "nested": dict({"type": integrator}, **nested)})
    if albedo_zero and not _zero_albedo(scene):
        raise InputError("%s: albedo_zero: no medium albedo among the scene's parameters" % path)
    mi.render(scene, integrator=moment, spp=spp, seed=seed)
    dr.sync_thread()
    layers = dict(scene.sensors()[0].film().bitmap(raw=False).split())   # <root>, <name> and m2_<name>
    m2 = [k for k in layers if k.startswith("m2_")]
    mean = [k for k in layers if k != "<root>" and not k.startswith("m2_")]
    if len(m2) != 1 or len(mean) != 1:
        raise InputError("%s: film layers %s are not a moment integrator's" % (path, ", ".join(layers)))
    return np.array(layers[mean[0]], dtype=np.float32), np.array(layers[m2[0]], dtype=np.float32)


def _subprocess(args, timeout):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run([sys.executable, "-m", "optical_models.app.suite", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines() or ["exit %d" % proc.returncode]
        raise InputError("suite render %s: %s" % (" ".join(args), lines[-1]))


def render_moments(name_or_path, integrator="dvr_multiple_mc", params=None, spp=16, res=48, seed=0,
                   albedo_zero=False, timeout=1800):
    """``(mean_xyz, m2_xyz)`` of a suite scene, rendered in a fresh subprocess."""
    path = scene_path(name_or_path)
    with tempfile.TemporaryDirectory(prefix="om_suite_") as tmp:
        out = pathlib.Path(tmp) / "moments.npz"
        _subprocess(["render", str(path), "--integrator", integrator, "--params", json.dumps(params or {}),
                     "--spp", str(spp), "--res", str(res), "--seed", str(seed), "--out", str(out)]
                    + (["--albedo-zero"] if albedo_zero else []), timeout)
        with np.load(out) as f:
            return f["mean"], f["m2"]


def render_reference(name_or_path, path_mean, path_var, integrator="volpath", params=None, spp=1024, res=48,
                     seed=0, albedo_zero=False, timeout=3600):
    """Render a reference (mean and per-sample variance, XYZ EXRs) that ``reference_from`` reads back."""
    import mitsuba as mi
    mean, m2 = render_moments(name_or_path, integrator, params, spp, res, seed, albedo_zero, timeout)
    var = np.maximum(m2 - mean * mean, 0.0).astype(np.float32)
    from optical_models.io.files import atomic_write
    for path, img in ((path_mean, mean), (path_var, var)):
        bmp = mi.Bitmap(np.ascontiguousarray(img), mi.Bitmap.PixelFormat.XYZ)
        atomic_write(path, lambda tmp, b=bmp: b.write(str(tmp), mi.Bitmap.FileFormat.OpenEXR))
    return mean, var


def run_scene(name, integrator="dvr_multiple_mc", params=None, spp=256, res=48, seed=0):
    """Render ``name`` and apply the rule against the suite's reference: a result dict."""
    t0 = time.perf_counter()
    mean, _ = render_moments(name, integrator, params, spp, res, seed)
    seconds = time.perf_counter() - t0
    ref, ref_var = reference(name)
    passed, fraction, details = accept(mean, ref, ref_var, spp)
    return dict(details, scene=name, passed=passed, fraction=fraction, time_s=seconds)


def _main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m optical_models.app.suite", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="render the scenes and apply Mitsuba's acceptance rule")
    run.add_argument("names", nargs="*", help="scene stems (default: all)")
    render = sub.add_parser("render", help="(internal) render one scene's moments to an .npz")
    render.add_argument("scene")
    render.add_argument("--out", required=True)
    render.add_argument("--albedo-zero", action="store_true")
    for p in (run, render):
        p.add_argument("--integrator", default="dvr_multiple_mc")
        p.add_argument("--params", default="{}", help="JSON dict of the tested integrator's parameters")
        p.add_argument("--spp", type=int, default=256)
        p.add_argument("--res", type=int, default=48)
        p.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        params = json.loads(args.params)
    except json.JSONDecodeError as e:
        raise InputError("--params: not a JSON dict (%s): %r" % (e, args.params))
    if args.command == "render":
        mean, m2 = _render_here(scene_path(args.scene), args.integrator, params, args.spp, args.res, args.seed,
                                args.albedo_zero)
        from optical_models.io.files import atomic_write
        atomic_write(args.out, lambda tmp: np.savez(open(tmp, "wb"), mean=mean, m2=m2))
        return 0
    names = args.names or scene_names()
    print("%-40s %-6s %8s %10s %10s %8s" % ("scene", "passed", "fraction", "mean", "ref mean", "time s"))
    count = 0
    for name in names:
        r = run_scene(name, args.integrator, params, args.spp, args.res, args.seed)
        count += r["passed"]
        print("%-40s %-6s %8.4f %10.5f %10.5f %8.1f" % (name, r["passed"], r["fraction"], r["mean"],
                                                       r["ref_mean"], r["time_s"]), flush=True)
    print("%s at %d spp: %d/%d passed" % (args.integrator, args.spp, count, len(names)))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(_main())
    except InputError as e:
        print("error: %s" % e, file=sys.stderr)
        sys.exit(2)
