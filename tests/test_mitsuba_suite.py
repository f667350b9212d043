"""Mitsuba's participating-media render tests, run with Mitsuba's acceptance rule (optical_models.app.suite).

The scenes are read from the mitsuba-data folder (``$OPTICAL_MODELS_MITSUBA_DATA`` or ../shared/mitsuba-data);
without it the module is skipped. Every render runs in its own subprocess (the JIT hang of Mitsuba #1533).
"""
import numpy as np
import pytest

from optical_models.app import suite

if not suite.available():
    pytest.skip("Mitsuba's scene suite not found at %s (set OPTICAL_MODELS_MITSUBA_DATA to the mitsuba-data root)"
                % suite.suite_dir(), allow_module_level=True)

RES = 48


# ---- The acceptance rule on synthetic images of known outcome ----

def _draws(spp, bias=0.0, seed=0):
    """A reference (ref, per-sample variance) and an spp-sample mean drawn from its distribution (+ bias·ref)."""
    rng = np.random.default_rng(seed)
    ref = rng.uniform(0.05, 1.0, (RES, RES, 3))
    var = (0.3 * ref) ** 2
    mean = ref * (1.0 + bias) + rng.normal(0.0, np.sqrt(var / spp))
    return mean, ref, var


def test_accept_passes_draws_from_the_reference():
    # Each of the 6912 channels fails with probability alpha = 1.45e-6 (Sidak); the image fails when 18 do:
    # false-failure rate ~1e-60. The fraction of channels with z > 1.96 is 5% (binomial sd 0.26%: 5 sd band).
    for spp in (4, 64, 1024):
        mean, ref, var = _draws(spp, seed=spp)
        passed, fraction, details = suite.accept(mean, ref, var, spp)
        assert passed and fraction >= 0.9975, (spp, fraction)
        assert details["channels"] == RES * RES * 3
        z = np.abs(mean - ref) * np.sqrt(spp / var)
        assert abs(np.mean(z > 1.96) - 0.05) < 5 * 0.0026


def test_accept_refuses_a_biased_image():
    # 5% bias against a 30% per-sample deviation at 1024 spp: z = 5.3 on average, most channels fail (p < alpha);
    # at 16 spp the same bias is within the noise (z = 0.67) and passes: the rule tests the mean against the noise.
    passed, fraction, _ = suite.accept(*_draws(1024, bias=0.05), 1024)
    assert not passed and fraction < 0.9
    passed, _, _ = suite.accept(*_draws(16, bias=0.05), 16)
    assert passed


def test_accept_floors_the_reference_variance():
    # A zero-variance reference is compared at var = 1e-4: an offset of 0.5e-2 at spp = 1 is z = 0.5 (passes),
    # 0.1 at spp = 16 is z = 40 (fails).
    ref = np.full((8, 8, 3), 0.5)
    zero = np.zeros_like(ref)
    assert suite.accept(ref + 0.005, ref, zero, 1)[0]
    assert not suite.accept(ref + 0.1, ref, zero, 16)[0]


def test_accept_refuses_mismatched_shapes():
    with pytest.raises(suite.InputError, match="shape"):
        suite.accept(np.zeros((4, 4, 3)), np.zeros((5, 4, 3)), np.zeros((5, 4, 3)), 4)


# ---- The harness against Mitsuba's own volpath and its references ----

def test_suite_lists_the_twelve_scenes_with_references():
    names = suite.scene_names()
    assert len(names) == 12 and "homo_area_light" in names
    for name in names:
        ref, var = suite.reference(name)
        assert ref.shape == var.shape == (RES, RES, 3) and np.all(np.isfinite(ref)) and ref.mean() > 0


def test_volpath_passes_and_a_truncated_volpath_fails():
    # volpath is the integrator the scene was written for: its false-failure rate is the rule's (1% per scene
    # when the reference were exact). max_depth=2 drops the multiple scattering (image mean 30% low): it must fail.
    mean, _ = suite.render_moments("homo_null_envmap", "volpath", spp=32, res=RES, seed=3)
    ref, var = suite.reference("homo_null_envmap")
    assert suite.accept(mean, ref, var, 32)[0]
    mean, _ = suite.render_moments("homo_null_envmap", "volpath", params={"max_depth": 2}, spp=32, res=RES, seed=3)
    assert not suite.accept(mean, ref, var, 32)[0]


def test_render_reference_reads_back(tmp_path):
    mean, var = suite.render_reference("homo_null_envmap", tmp_path / "m.exr", tmp_path / "v.exr", spp=4, res=16)
    ref, ref_var = suite.reference_from(tmp_path / "m.exr", tmp_path / "v.exr")
    np.testing.assert_allclose(ref, mean, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(ref_var, var, rtol=1e-5, atol=1e-7)
    assert np.all(var >= 0) and var.mean() > 0


# ---- dvr_multiple_mc on the 12 scenes ----
# The rule is a z-test of the mean against the reference's per-sample variance, so heavy-tailed scenes
# (rare bright paths: light reflected by a thin dielectric after a medium scattering) fail it at low spp
# even for the integrator the reference was rendered with. Measured with Mitsuba's volpath (seeds 1-4):
# homo_area_light passes 0/4 at 64 spp, 1/3 at 32; homo_obj_inside_medium 1/4 at 64. Those two are
# tested at 256 spp (volpath: 11/12 pass at 256, README), the others at 32.
SUITE_SPP = {"homo_area_light": 256, "homo_obj_inside_medium": 256}
DEFAULT_SPP = 32


@pytest.mark.parametrize("name", suite.scene_names())
def test_multiple_mc_passes_mitsuba_scene(name):
    # Rule's nominal false-failure rate: 1% per scene with an exact reference (Sidak at 0.01); this
    # integrator passed every scene at these spp for seeds 0-2 (measured).
    spp = SUITE_SPP.get(name, DEFAULT_SPP)
    mean, m2 = suite.render_moments(name, "dvr_multiple_mc", spp=spp, res=RES, seed=0)
    ref, var = suite.reference(name)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(m2))
    passed, fraction, details = suite.accept(mean, ref, var, spp)
    assert passed, (name, spp, fraction, details)
