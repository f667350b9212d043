"""The deterministic rungs on Mitsuba's participating-media scenes, under Mitsuba's acceptance rule.

References (``benchmarks/mitsuba_rung_refs.py``, committed under tests/data/mitsuba_rungs/): Mitsuba's
own path tracer with max_depth=2 at 48x48, as the scene is and with every medium albedo 0, mean and
per-sample variance. ``dvr_single_scatter`` (shadows, lit surfaces) must pass the first and
``dvr_absorption`` (lit surfaces) the second on the 10 scenes without a dielectric boundary, by
``suite.accept`` (z = |mean - ref|·sqrt(spp / max(ref_var, 1e-4)) per channel, Šidák alpha for 0.01
per image, at least 99.75% of the channels accepted). Under the null hypothesis with our per-sample
variance at most the reference's, a channel fails with probability ~1e-6 and the image fails only
when 17 of its 6912 channels do: the false-failure rate is far below 1e-6 per image (seeds are
fixed, so a given tree passes or fails every time). Every rung must also render, or refuse in one
line naming what it does not support, each of the 12 scenes.

Each render runs in its own process (a long-lived process rendering many scenes can hang in the JIT).
"""
import json
import pathlib
import subprocess
import sys

import pytest

from optical_models.app import suite

if not suite.available():
    pytest.skip("Mitsuba's participating-media scenes are not at %s (see ../shared/mitsuba-data/README.md)"
                % suite.suite_dir(), allow_module_level=True)

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks.mitsuba_rung_refs import paths, scenes  # noqa: E402

SPP = 16
RUNGS = ("dvr_absorption", "dvr_emission", "dvr_emission_absorption", "dvr_single_scatter")


@pytest.mark.parametrize("rung,albedo_zero", [("dvr_single_scatter", False), ("dvr_absorption", True)])
@pytest.mark.parametrize("name", scenes())
def test_rung_passes_its_volpath_reference(name, rung, albedo_zero):
    mean_path, var_path = paths(name, albedo_zero)
    ref, ref_var = suite.reference_from(mean_path, var_path)
    mean, _ = suite.render_moments(name, rung, {"max_depth": 2}, spp=SPP, res=48, seed=3)
    passed, fraction, details = suite.accept(mean, ref, ref_var, SPP)
    assert passed, "%s on %s: %.4f of the channels accepted (%s)" % (rung, name, fraction, json.dumps(details))


CRASH = r"""
import json, sys
import numpy as np
import optical_models as om
from optical_models.errors import InputError
om.use()
import mitsuba as mi
out = {}
for rung in sys.argv[2].split(","):
    try:
        scene = mi.load_file(sys.argv[1], integrator=rung, spp=1, res=8)
        img = np.array(mi.render(scene, spp=1))
        out[rung] = "ok" if np.isfinite(img).all() else "non-finite"
    except Exception as e:
        cause = e
        while cause.__cause__ is not None and not isinstance(cause, InputError):
            cause = cause.__cause__
        out[rung] = ("refused: " if isinstance(cause, InputError) else "crash: ") + str(cause)
print("RESULT" + json.dumps(out))
"""


@pytest.mark.parametrize("name", suite.scene_names())
def test_no_rung_crashes(name):
    """Every rung renders each of the 12 scenes (finite), or refuses in one line. dvr_single_scatter and
    dvr_absorption on the scenes of test_rung_passes_its_volpath_reference are rendered there already."""
    rungs = RUNGS if name not in scenes() else ("dvr_emission", "dvr_emission_absorption")
    proc = subprocess.run([sys.executable, "-c", CRASH, str(suite.scene_path(name)), ",".join(rungs)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert "RESULT" in proc.stdout, proc.stderr[-2000:]
    result = json.loads(proc.stdout.split("RESULT")[1])
    for rung, status in result.items():
        assert status == "ok" or (status.startswith("refused: ") and "\n" not in status), (rung, status)
