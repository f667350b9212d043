"""dvr_multiple_mc against volpath and the deterministic rungs, stability, spectral extinction,
gradients (fixed seeds).

Statistics: every comparison renders K independent batches per integrator; the
per-pixel sample variance over batches gives the variance of image and tile
means (pixels are independent), and z = (ours - reference)/sqrt(var_o + var_r).
Bonferroni over all z- and t-tests of this file (<= 400) at an overall
false-failure rate of 1e-3 gives |z| < Z_CRIT = 4.7; a paired t-test over n
seeds uses the t-quantile t_crit(n - 1) at the same per-test rate.
"""
import numpy as np
import pytest
import drjit as dr
import mitsuba as mi

from integrators.majorant import block_max, block_ranges
from helpers import Z_CRIT, ad_fd, box_scene, dvr, hetero_medium, mc_batches, mc_scene, t_crit, z_tests


ADJOINT_SEEDS = 192


def _adjoint_scene():
    rng = np.random.default_rng(5)
    sigma = rng.uniform(0.5, 2.5, (4, 4, 4, 1)).astype(np.float32)
    sigma[0, 0, 0, 0] = 6.0                      # sets the single majorant cell; v = 0 there
    v = rng.uniform(0, 1, sigma.shape).astype(np.float32)
    v[0, 0, 0, 0] = 0
    light = {"type": "directional", "direction": [0.3, -1, -0.2], "irradiance": 2.0}
    scene = box_scene({"type": "dvr_multiple_mc"}, dvr(sigma, albedo=0.8), res=8, env=0.5, light=light,
                      view=1.2)
    return scene, sigma, v


def _adjoint_integrators():
    from integrators.mc_adjoint import decorrelated
    params = dict(max_depth=-1, majorant_resolution=1)
    return decorrelated(**params), mi.load_dict(dict(type="dvr_multiple_mc", **params))


def _loss_gradients(integ, scene, key, v):
    params = mi.traverse(scene)
    out = []
    for s in range(ADJOINT_SEEDS):
        s = dr.opaque(mi.UInt32, s)              # one kernel for every seed
        with dr.suspend_grad():
            image = np.array(integ.render(scene, seed=s, spp=1))
        dr.enable_grad(params[key])
        params.update()
        integ.render_backward(scene, params, mi.TensorXf(2 * image / image.size), seed=s, spp=1)
        out.append(float(np.sum(np.array(dr.grad(params[key])) * v)))
        dr.disable_grad(params[key])
        params.update()
    return np.array(out)


def test_decorrelated_adjoint_is_unbiased_for_the_l2_loss():
    """integrators.mc_adjoint: the decorrelated adjoint gives an unbiased gradient of an L2 loss.
    
    Loss L = mean(E[I]^2) (target 0) of a random 4³ scattering medium (albedo 0.8, sun + sky), 8x8
    at 1 spp. Its gradient along v is 2 mean(E[I] · E[dI/dv]). Reference: central differences of
    mean(I^2) rendered at 4096 spp with common random numbers (the render's own estimate, no
    adjoint; its bias Var/4096 is negligible). Estimator per seed: 2 mean(I_s · J_s'^T v) with the
    primal I_s of seed s and the adjoint of seed s' (``render_backward``). With s' independent of s
    (``DecorrelatedMC``) its mean matches the reference (z-test at helpers.Z_CRIT: false-failure rate
    1e-3 / N_TESTS). Replaying the primal's own paths (plain dvr_multiple_mc, s' = s) averages to
    d mean(E[I^2])/dv = the reference + d mean(Var I)/dv, which must miss the reference by more than
    Z_CRIT standard errors (this is what makes the first check able to fail).

    (First in this file: it took 13 s in a fresh process, 31 s after test_fit's JAX fits and 247 s at
    the end of a cold suite's worker, cause not isolated; xdist schedules the largest files first.)"""
    scene, sigma, v = _adjoint_scene()
    decorrelated, plain = _adjoint_integrators()
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("sigma_t.data"))
    h, loss = 0.05, []
    for sign in (1, -1):
        params[key] = mi.TensorXf(sigma + sign * h * v)
        params.update()
        image = np.array(plain.render(scene, seed=99, spp=4096), np.float64)
        loss.append(np.mean(image ** 2))
    params[key] = mi.TensorXf(sigma)
    params.update()
    reference = (loss[0] - loss[1]) / (2 * h)
    g = _loss_gradients(decorrelated, scene, key, v)
    se = g.std(ddof=1) / np.sqrt(ADJOINT_SEEDS)
    assert abs(reference) > 2 * Z_CRIT * se, (reference, se)
    assert abs(g.mean() - reference) < Z_CRIT * se, (g.mean(), reference, se)


@pytest.fixture(scope="module")
def smoke_grid(data_dir):
    """The smoke density downsampled 4x to [28, 55, 27, 1] (the shipped 2x copy, halved again)."""
    raw = np.fromfile(data_dir / "smoke_density_55x111x56_float16.raw", "<f2").astype(np.float32)
    v = raw.reshape(56, 111, 55)[:, :110, :54].reshape(28, 2, 55, 2, 27, 2).mean((1, 3, 5))
    # scale: mean optical depth ~3 along the 2-unit box through occupied columns
    v *= 3.0 / (v.mean() * 2.0)
    return v[..., None]


@pytest.fixture(scope="module")
def smoke(smoke_grid):
    return mc_scene(hetero_medium(smoke_grid, albedo=0.9, g=0.5))


@pytest.fixture(scope="module")
def ct(data_dir):
    raw = np.fromfile(data_dir / "bucky_32x32x32_uint8.raw", np.uint8).reshape(32, 32, 32).astype(np.float32)
    dens = np.clip((raw - 60.0) / 140.0, 0, 1) * 12.0           # density mapping: ramp 60..200 -> 0..12
    rgb = np.stack([dens, 0.6 * dens, 0.3 * dens], -1)            # RGB extinction differing per channel
    return mc_scene(hetero_medium(rgb, albedo=0.8, g=0.0))


@pytest.mark.parametrize("max_depth", [1, 2, 8, -1])
def test_smoke_vs_volpath(smoke, max_depth):
    # volpath at 128 spp per batch: at 32 its rare bright paths (max_depth -1) were missing from a
    # whole tile, and the batch variance could not show it (seed 200: z = -6.5 against ours at 1024 spp)
    ours = mc_batches(smoke, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": max_depth}), 32, 4, 100)
    ref = mc_batches(smoke, mi.load_dict({"type": "volpath", "max_depth": max_depth}), 128, 4, 200)
    z = z_tests(ours, ref)
    assert np.all(np.isfinite(ours))
    assert np.abs(z).max() < Z_CRIT, z


@pytest.mark.parametrize("max_depth", [1, 2, 8, -1])
def test_ct_rgb_vs_volpath(ct, max_depth):
    ours = mc_batches(ct, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": max_depth}), 32, 4, 300)
    ref = mc_batches(ct, mi.load_dict({"type": "volpath", "max_depth": max_depth}), 32, 4, 400)
    assert np.abs(z_tests(ours, ref)).max() < Z_CRIT


def test_camera_inside_and_two_media():
    """Camera inside a homogeneous sphere; a second (grid) medium in a cube inside it."""
    rng = np.random.default_rng(1)
    cam = {"type": "perspective", "fov": 60, "medium": {"type": "ref", "id": "fog"},
           "to_world": mi.ScalarTransform4f().look_at([0, -2.5, 0.2], [0, 0, 0], [0, 0, 1]),
           "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
           "sampler": {"type": "independent"}}
    fog = {"type": "homogeneous", "id": "fog", "sigma_t": 0.3, "albedo": 0.7}
    d = {"type": "scene", "fog": fog, "sensor": cam,
         "sky": {"type": "constant", "radiance": 0.5},
         "sun": {"type": "directional", "direction": [0.2, 0.5, -1.0], "irradiance": 2.0},
         "ball": {"type": "sphere", "radius": 4.0, "bsdf": {"type": "null"},
                  "interior": {"type": "ref", "id": "fog"}},
         "box": {"type": "cube", "bsdf": {"type": "null"}, "exterior": {"type": "ref", "id": "fog"},
                 "to_world": mi.ScalarTransform4f().scale(0.6),
                 "interior": {"type": "heterogeneous", "albedo": 0.9, "sigma_t": {
                     "type": "gridvolume", "data": mi.TensorXf(rng.uniform(0, 6, (6, 6, 6, 1)).astype(np.float32)),
                     "to_world": mi.ScalarTransform4f().translate([-0.6, -0.6, -0.6]).scale(1.2)}}}}
    scene = mi.load_dict(d)
    ours = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1}), 32, 4, 500)
    ref = mc_batches(scene, mi.load_dict({"type": "volpath", "max_depth": -1}), 32, 4, 600)
    assert np.abs(z_tests(ours, ref)).max() < Z_CRIT


@pytest.mark.parametrize("nee_samples", [1, 3])
def test_homogeneous_rgb_vs_volpathmis(nee_samples):
    """Homogeneous RGB extinction (2, 0.5, 6), albedo (0.9, 0.5, 0.99): free flights sampled exactly
    (one channel chosen by the throughput's share, the MIS pdf over the channels); 3 stratified
    emitter samples at the first vertex with MIS weights for 3. Against volpathmis (volpath's
    chromatic tracking is heavy-tailed here, Mitsuba #1846: at 8 x 256 spp its green and blue
    image means were 8% and 9% low, beside ours and volpathmis within 0.5%)."""
    med = {"type": "homogeneous", "sigma_t": {"type": "rgb", "value": [0.2, 0.05, 0.6]}, "scale": 10.0,
           "albedo": {"type": "rgb", "value": [0.9, 0.5, 0.99]}, "phase": {"type": "hg", "g": 0.3}}
    scene = mc_scene(med)
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1, "nee_samples": nee_samples})
    ours = mc_batches(scene, integ, 32, 4, 500)
    ref = mc_batches(scene, mi.load_dict({"type": "volpathmis", "max_depth": -1}), 128, 4, 600)
    assert np.abs(z_tests(ours, ref)).max() < Z_CRIT


def test_coloured_light_weighs_the_channel_choices():
    """Under a sky of colour (1, 0.3, 0.02) (the only emitter: every emitter sample's L_e/p is that
    colour times 4pi) the first guess of the flights' channel weights is the light's colour squared,
    floored at COLOUR_FLOOR (0.02 -> 0.05). The integrator replaces it by the pilot's colour, which
    is that of the radiance leaving the medium (its albedo (0.3, 0.95, 0.95) turns the light's
    green share 0.3 into 0.73): within 5% per channel of the mean colour, over the
    pixels whose centre ray meets the medium's box, of a volpathmis render of 64 spp (both fixed
    seeds). The RGB-extinction grid rendered with those weights matches volpathmis (z-tests of the
    image and tile means at Z_CRIT, the suite's per-test false-failure rate), and a rebuild after a
    parameter change keeps them (no second pilot)."""
    from integrators.mc_pilot import COLOUR_FLOOR, channel_weights
    from integrators.mc_tracking import Media
    rng = np.random.default_rng(11)
    sigma = rng.uniform(0.2, 3.0, (4, 4, 4, 3)).astype(np.float32)
    sky = {"type": "rgb", "value": [1.0, 0.3, 0.02]}
    scene = mc_scene(hetero_medium(sigma, {"type": "rgb", "value": [0.3, 0.95, 0.95]}, 0.3), sky=sky, sun=0.0)
    assert np.allclose(Media(scene, None, 0.05).weights, [1.0, 0.09, COLOUR_FLOOR ** 2], rtol=1e-5)
    integrator = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1})
    ours = mc_batches(scene, integrator, 32, 4, 700)
    ref = mc_batches(scene, mi.load_dict({"type": "volpathmis", "max_depth": -1}), 64, 4, 800)
    assert np.abs(z_tests(ours, ref)).max() < Z_CRIT

    M = integrator.prepare_media(scene)[0]
    y, x = np.mgrid[0:16, 0:16]
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.0, mi.Point2f(((x + 0.5) / 16).ravel(), ((y + 0.5) / 16).ravel()),
                                           mi.Point2f(0.5))
    meets = np.array(mi.BoundingBox3f(mi.Point3f(M.box.min), mi.Point3f(M.box.max)).ray_intersect(ray)[0])
    colour = np.mean(ref, 0).reshape(-1, 3)[meets].mean(0)
    assert np.allclose(np.sqrt(M.weights), np.maximum(colour / colour.max(), COLOUR_FLOOR), rtol=0.05)
    assert not np.allclose(M.weights, channel_weights(sky["value"]), rtol=0.5)
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("sigma_t.data"))
    params[key] = mi.TensorXf(sigma * 1.1)
    params.update()
    assert integrator.prepare_media(scene)[0].weights is M.weights


def test_stability_dense_conservative():
    """albedo 1, tau = 200 across: finishes (Russian roulette), no NaN, bounded by the sky."""
    scene = mc_scene({"type": "homogeneous", "sigma_t": 100.0, "albedo": 1.0}, size=8, sky=1.0, sun=0.0)
    assert mi.load_dict({"type": "dvr_multiple_mc"}).max_depth == 0xffffffff
    img = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_multiple_mc", "rr_depth": 5}),
                             spp=4, seed=1))
    assert np.all(np.isfinite(img))
    # furnace: albedo 1 in a uniform sky returns the sky (mean over pixels, loose: 4 spp)
    assert abs(img.mean() - 1.0) < 0.1


def test_zero_majorant_is_transparent():
    scene = mc_scene(hetero_medium(np.zeros((4, 4, 4, 1))), size=8, sky=0.7, sun=1.0)
    img = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_multiple_mc"}), spp=4, seed=0))
    assert np.allclose(img[..., :3], 0.7, rtol=1e-5)


def test_spectral_extinction_no_fireflies():
    """Mitsuba #1846's case: sigma_t = (2, 6, 9), albedo 0.995. The RGB render equals the three
    grey renders per channel; no firefly: its brightest pixel stays below twice the grey
    renders' brightest, and its per-pixel spread below volpath's on the same RGB scene
    (benchmarks/results/claims.json at 9a40c42, this scene at 16 spp x 4 batches: spread
    0.37x/0.94x/0.69x volpath's, brightest pixel 0.87 vs volpath's 21)."""
    const = lambda rgb: np.broadcast_to(np.float32(rgb), (2, 2, 2, len(rgb))).copy()
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1})
    rgb_scene = mc_scene(hetero_medium(const([2.0, 6.0, 9.0]), 0.995, 0.0), sun=0.0)
    rgb = mc_batches(rgb_scene, integ, 16, 4, 1)
    vp = mc_batches(rgb_scene, mi.load_dict({"type": "volpath", "max_depth": -1}), 16, 4, 1)
    for c, s in enumerate([2.0, 6.0, 9.0]):
        grey = mc_batches(mc_scene(hetero_medium(const([s]), 0.995, 0.0), sun=0.0), integ, 16, 4, 50)
        z = z_tests(rgb[..., c:c + 1], grey[..., :1])
        assert np.abs(z).max() < Z_CRIT
        assert rgb[..., c].max() < 2.0 * grey[..., 0].max()
        assert rgb[..., c].std(0).mean() <= vp[..., c].std(0).mean()


def test_block_max_is_conservative():
    rng = np.random.default_rng(0)
    data = rng.random((7, 9, 11)).astype(np.float32)
    res = (3, 4, 2)
    hi, lo = block_max(data, res), block_max(data, res, np.min)
    # trilinear lookups at random points (Mitsuba's gridvolume convention: centres at (i+0.5)/n)
    u = rng.random((20000, 3))
    n = np.array([11, 9, 7])
    x = u * n - 0.5
    i0 = np.floor(x).astype(int)
    f = x - i0
    val = 0
    for corner in range(8):
        o = np.array([(corner >> k) & 1 for k in range(3)])
        idx = np.clip(i0 + o, 0, n - 1)
        w = np.prod(np.where(o, f, 1 - f), axis=1)
        val = val + w * data[idx[:, 2], idx[:, 1], idx[:, 0]]
    cell = np.minimum((u * np.array(res)).astype(int), np.array(res) - 1)
    c = cell[:, 2], cell[:, 1], cell[:, 0]
    assert np.all(val <= hi[c] + 1e-6) and np.all(val >= lo[c] - 1e-6)
    assert block_ranges(8, 8)[0][0] == 0 and block_ranges(8, 8)[1][-1] == 7
    # per channel (the shadow rays' controls): channel k of an RGB grid against its own minima
    rgb = np.stack([data, 0.5 * data[::-1], data ** 2], -1)
    lo3 = block_max(rgb, res, np.min, channels=True)
    assert lo3.shape == (2, 4, 3, 3)
    for k in range(3):
        assert np.array_equal(lo3[..., k], block_max(rgb[..., k], res, np.min))
    assert np.array_equal(block_max(rgb, res, np.min), lo3.min(-1))
    hi3 = block_max(rgb, res, channels=True)   # the channel majorants (the shadow rays' rates)
    for k in range(3):
        assert np.array_equal(hi3[..., k], block_max(rgb[..., k], res))
    assert np.array_equal(block_max(rgb, res), hi3.max(-1))


def test_constant_rgb_volume_bounds_are_exact():
    """A heterogeneous medium whose sigma_t is a constant RGB volume: each channel's minorant and
    majorant are its value (spread 0: the shadow rays' residual tracking is exact), the flights'
    majorant the largest channel plus ``CHROMATIC_SLACK`` times the spread between channels."""
    from integrators.majorant import CHROMATIC_SLACK
    from integrators.mc_tracking import Media
    med = {"type": "heterogeneous", "albedo": 0.0,
           "sigma_t": {"type": "constvolume", "value": {"type": "rgb", "value": [2.5, 2.0, 1.5]}}}
    scene = mi.load_dict({"type": "scene", "cube": {"type": "cube", "bsdf": {"type": "null"}, "interior": med}})
    tab = Media(scene, 16, 0.0).tables
    assert np.allclose(np.array(tab.low)[3:], [2.5, 2.0, 1.5]) and np.array(tab.spread)[1] == 0
    assert np.allclose(np.array(tab.data)[1:], 2.5 + CHROMATIC_SLACK * 1.0)


@pytest.mark.parametrize("channels", [1, 3])
def test_chromatic_flight_majorant_bounds_the_null_weights(channels):
    """In every cell of an RGB grid the flights' majorant lies ``CHROMATIC_SLACK`` times the local
    spread between channels above the largest channel, so that a null collision weighs no channel
    by more than (mu - tau_min)/(mu - tau_max) <= 1 + 1/CHROMATIC_SLACK; a grey grid's majorant is
    its block maximum (and the shadow rays' spread, of both, excludes the slack)."""
    from integrators.majorant import CHROMATIC_SLACK, block_max
    from integrators.mc_tracking import Media
    from integrators.media import optical_properties
    sigma = np.random.default_rng(3).uniform(0.1, 4.0, (8, 8, 8, channels)).astype(np.float32)
    M = Media(mc_scene(hetero_medium(sigma, 0.9)), 4, 0.0)
    mu = np.array(M.tables.data)[1:].reshape(4, 4, 4)
    u = np.random.default_rng(4).random((20000, 3))
    with dr.suspend_grad():
        st, _, _ = optical_properties(M.lanes.media[0], mi.Point3f(*(u * 2 - 1).T.astype(np.float32)), mi.Bool(True))
    st = np.array(st).reshape(dr.size_v(mi.Spectrum), -1)
    cell = np.minimum((u * 4).astype(int), 3)
    m = mu[cell[:, 2], cell[:, 1], cell[:, 0]]
    if channels == 1:
        assert np.allclose(mu, block_max(sigma, (4, 4, 4)))
    else:
        assert np.all((m - st.max(axis=0)) / np.ptp(st, axis=0) >= CHROMATIC_SLACK * (1 - 1e-4))
        assert np.all(np.array(M.tables.spread)[1:] <= block_max(sigma, (4, 4, 4)).ravel() + 1e-6)


def test_automatic_majorant_resolution_follows_the_walk_work():
    """Without ``majorant_resolution`` each grid medium gets the resolution of least ``walk_cost``:
    one cell where the bounds are as tight without cells (RGB noise at the voxel scale: every cell
    holds values near the maximum and near 0, so more cells only add steps), many
    where the extinction is sparse; the choice is kept for the next build of the same voxels."""
    from integrators.majorant import medium_grid, walk_cost
    from integrators.mc_tracking import Media
    from integrators.media import medium_bbox
    peaks = np.random.default_rng(5).uniform(0, 4, (16, 16, 16, 3)).astype(np.float32)
    assert Media(mc_scene(hetero_medium(peaks, 0.5)), None, 0.05).tables.res.x[1] == 1
    sparse = np.zeros((16, 16, 16, 1), np.float32)
    sparse[:2, :2, :2] = 400.0                                # one dense corner
    scene = mc_scene(hetero_medium(sparse, 0.5))
    M = Media(scene, None, 0.05)
    medium = M.lanes.media[0]
    costs = {}
    for c in (1, 2, 4, 8, 16):
        bbox, res, grid, low, high = medium_grid(scene, medium, c, medium_bbox(scene, medium), 2.0)
        costs[res] = walk_cost(bbox.extents(), res, grid, low, high, 2.0)
    chosen = tuple(int(v[1]) for v in (M.tables.res.x, M.tables.res.y, M.tables.res.z))
    assert chosen != (1, 1, 1) and costs[chosen] == min(costs.values()) < costs[(1, 1, 1)] / 4
    noisy = mc_scene(hetero_medium(peaks, 0.5))
    earlier = Media(noisy, None, 0.05)
    earlier.choices[0][(16, 16, 16)] = (4, 4, 4)
    kept = Media(noisy, None, 0.05, earlier)
    assert kept.tables.res.x[1] == 4 and kept.choices == [{(16, 16, 16): (4, 4, 4)}]
    assert Media(mc_scene(hetero_medium(peaks, 0.5)), 8, 0.05).tables.res.x[1] == 8


def test_params_and_registration():
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 3, "majorant_resolution": 8})
    assert "max_depth = 3" in str(integ)
    with pytest.raises(Exception, match="majorant_resolution"):
        mi.load_dict({"type": "dvr_multiple_mc", "majorant_resolution": 0})


def _grad_scene(sigma, albedo):
    med = {"type": "heterogeneous", "scale": 1.0, "phase": {"type": "isotropic"},
           "sigma_t": {"type": "gridvolume", "data": mi.TensorXf(sigma),
                       "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2)},
           "albedo": {"type": "gridvolume", "data": mi.TensorXf(albedo),
                      "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2)}}
    return mc_scene(med, size=8, sky=0.5, sun=2.0)


@pytest.mark.parametrize("key", ["sigma_t.data", "albedo.data"])
def test_gradient_matches_finite_differences(key):
    """d(mean image)/d(grid) along a fixed direction v: path-replay backward vs central
    differences with common random numbers; both from 8 seeds, z-test at Z_CRIT."""
    rng = np.random.default_rng(3)
    sigma = rng.uniform(0.5, 2.0, (4, 4, 4, 1)).astype(np.float32)
    sigma[0, 0, 0, 0] = 6.0                                       # sets the (single-cell) majorant
    albedo = rng.uniform(0.3, 0.9, (4, 4, 4, 1)).astype(np.float32)
    # a one-signed direction: its derivative is far from 0 (a random-signed v gave a mean derivative
    # within the noise of 0, so "AD is not zero" could only be tested by chance)
    v = rng.uniform(0, 1, (4, 4, 4, 1)).astype(np.float32)
    v[0, 0, 0, 0] = 0
    scene = _grad_scene(sigma, albedo)
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1, "majorant_resolution": 1})
    params = mi.traverse(scene)
    pkey = next(k for k in params.keys() if k.endswith(key))
    base = np.array(params[pkey])
    h = 0.02
    ad, fd = [], []
    for s in range(8):
        params[pkey] = mi.TensorXf(base)
        dr.enable_grad(params[pkey])
        params.update()
        img = mi.render(scene, params, integrator=integ, spp=64, seed=1000 + s)
        loss = dr.mean(img, axis=None)
        dr.backward(loss)
        ad.append(float(np.sum(np.array(dr.grad(params[pkey])) * v)))
        vals = []
        for sign in (1, -1):
            params[pkey] = mi.TensorXf(base + sign * h * v)
            params.update()
            vals.append(float(np.mean(np.array(mi.render(scene, integrator=integ, spp=64, seed=1000 + s)))))
        fd.append((vals[0] - vals[1]) / (2 * h))
    ad, fd = np.array(ad), np.array(fd)
    z = (ad.mean() - fd.mean()) / np.sqrt(ad.var(ddof=1) / 8 + fd.var(ddof=1) / 8)
    assert abs(ad.mean()) > 1e-4
    assert abs(z) < Z_CRIT, (ad, fd)


def test_dvr_medium_emission_matches_particle_model():
    """dvr medium with emission C, albedo 0, max_depth 1: I = C·(1 - T) (eq. of paper §4.2),
    T from volpath's absorption-only render of the same medium under a unit sky."""
    rng = np.random.default_rng(0)
    gv = lambda a: {"type": "gridvolume", "data": mi.TensorXf(a.astype(np.float32)),
                    "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2)}
    C = np.array([0.8, 0.4, 0.2])
    med = {"type": "dvr", "sigma_t": gv(rng.uniform(0.5, 3, (6, 6, 6, 1))), "albedo": 0.0,
           "emission": gv(np.broadcast_to(C, (6, 6, 6, 3)).copy())}
    cam = {"type": "orthographic", "to_world": mi.ScalarTransform4f().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0])
           @ mi.ScalarTransform4f().scale([0.9, 0.9, 1]),
           "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
           "sampler": {"type": "independent"}}
    ours = mc_batches(mc_scene(med, sky=0.0, sun=0.0, camera=cam),
                    mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 1}), 64, 4, 7)
    T = mc_batches(mc_scene(med, sky=1.0, sun=0.0, camera=cam), mi.load_dict({"type": "volpath", "max_depth": 1}),
                 64, 4, 8)
    assert np.abs(z_tests(ours, C * (1 - T), tile=4)).max() < Z_CRIT


# ---------------------------------------------------------------- the dvr medium holding grids
# Regressions: (1) dvr_multiple_mc looked up the dvr medium at o + d·t, a Vector3f in Mitsuba's
# Python bindings, which the medium's world->local AffineTransform4f moved without its
# translation: every non-uniform dvr grid was sampled at the wrong place (constant and uniform
# grids hid it). (2) Its adjoint back-propagated the emission and the collision weight of each
# tentative collision in two dr.backward calls sharing sigma_t's graph; the first cleared it, so
# the free-flight part of every extinction gradient was lost (zero at max_depth 1).

def _gv(a):
    return {"type": "gridvolume", "data": mi.TensorXf(np.asarray(a, np.float32)),
            "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2)}


def _sigma_grid(kind):
    """[8, 8, 8, 1] extinction: a ramp along y (roughly the view direction) or random."""
    if kind == "ramp":
        return np.broadcast_to((0.1 + 2.4 * np.arange(8) / 7)[None, :, None, None], (8, 8, 8, 1)).copy()
    return np.random.default_rng(11).uniform(0, 2.5, (8, 8, 8, 1))


EMISSION = np.random.default_rng(12).uniform(0, 1, (8, 8, 8, 3))


def _dvr_grid(sigma, albedo, emission):
    return {"type": "dvr", "sigma_t": _gv(sigma), "albedo": albedo,
            "emission": _gv(EMISSION) if emission else 0.0, "phase": {"type": "hg", "g": 0.3}}


def _linear(rung, step):
    """A deterministic rung with the linear rule (exact for piecewise-linear tau) and no roulette."""
    return mi.load_dict({"type": rung, "quadrature": "linear", "step_size": step, "rr_threshold": 0.0})


@pytest.mark.parametrize("albedo", [0.0, 0.8])
@pytest.mark.parametrize("emission", [False, True])
@pytest.mark.parametrize("kind", ["ramp", "random"])
def test_dvr_grid_max_depth_1_vs_emission_absorption(kind, emission, albedo):
    """max_depth 1: I = I0·T + ∫ C·tau·T ds (scattering ends the path, so T attenuates with tau
    whatever the albedo) = dvr_emission_absorption. Its linear rule at step 0.03 differs from
    step 0.015 by < 3e-5 of the image mean (measured), well below the MC standard error
    (~1e-3 of the mean); its remaining noise is the pixel footprint, batched like the MC."""
    scene = mc_scene(_dvr_grid(_sigma_grid(kind), albedo, emission))
    ours = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 1}), 32, 4, 700)
    ref = mc_batches(scene, _linear("dvr_emission_absorption", 0.03), 16, 4, 710)
    z = z_tests(ours, ref)
    assert np.abs(z).max() < Z_CRIT, z


@pytest.mark.parametrize("albedo,emission", [(0.8, False), (0.0, True)])
@pytest.mark.parametrize("kind", ["ramp", "random"])
def test_dvr_grid_max_depth_2_vs_single_scatter(kind, albedo, emission):
    """max_depth 2: single scattering with shadows (+ emission) = dvr_single_scatter (exact
    shadow feelers, linear rule, step 0.05: within 3e-4 of the mean of step 0.025, measured).
    Emission with albedo > 0 is left out: at max_depth 2 the MC (like volpath) also counts the
    medium's emission scattered once, which dvr_single_scatter's source term does not hold."""
    scene = mc_scene(_dvr_grid(_sigma_grid(kind), albedo, emission))
    ours = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 2}), 32, 4, 720)
    ref = mc_batches(scene, _linear("dvr_single_scatter", 0.05), 16, 4, 730)
    z = z_tests(ours, ref)
    assert np.abs(z).max() < Z_CRIT, z


@pytest.mark.parametrize("kind", ["ramp", "random", "smoke"])
def test_dvr_grid_vs_heterogeneous(kind, request):
    """The same grid as a dvr medium and as Mitsuba's heterogeneous medium (emission 0, albedo
    0.8, HG 0.3), multiple scattering: the two MC renders agree."""
    sigma = request.getfixturevalue("smoke_grid") if kind == "smoke" else _sigma_grid(kind)
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1})
    ours = mc_batches(mc_scene(_dvr_grid(sigma, 0.8, False)), integ, 32, 4, 740)
    ref = mc_batches(mc_scene(hetero_medium(sigma, albedo=0.8, g=0.3)), integ, 32, 4, 750)
    assert np.abs(ref.mean(0) - 0.4).max() > 0.05                    # the volume shows, not just the sky
    z = z_tests(ours, ref)
    assert np.abs(z).max() < Z_CRIT, z


# ---------------------------------------------------------------- gradients w.r.t. dvr parameters
# Loss = mean of an 8x8 image. integrator.render_backward(seed=s) replays the primal's random
# numbers, so AD and central differences rendered with the same seed s estimate the derivative
# of the same sample of the estimator (common random numbers).

def _pinned_sigma():
    """Random extinction with one voxel above the rest and one at 0: with majorant_resolution 1
    they set the single majorant and minorant, which perturbations elsewhere (v = 0 there) leave
    unchanged."""
    sigma = _sigma_grid("random")
    sigma[0, 0, 0, 0] = 4.0
    sigma[-1, -1, -1, 0] = 0.0
    v = np.random.default_rng(4).uniform(-1, 1, sigma.shape).astype(np.float32)
    v[0, 0, 0, 0] = v[-1, -1, -1, 0] = 0
    return sigma, v


@pytest.mark.parametrize("medium", ["dvr", "heterogeneous"])
def test_extinction_gradient_free_flight_per_seed(medium):
    """albedo 0, emission 0, max_depth 1: the flight is residual ratio tracking without roulette,
    every tentative collision weighs 1 - (tau - c)/lambda (the control c and the rate lambda fixed
    by the pinned bounds), so each seed's estimator is a polynomial in tau and its AD equals the
    FD (h = 0.03) up to O(h²) and float32 rounding: |AD - FD| <= 1e-3·|FD| (measured <= 4.5e-5).
    Before the adjoint fix the AD was exactly 0."""
    sigma, v = _pinned_sigma()
    med = _dvr_grid(sigma, 0.0, False) if medium == "dvr" else hetero_medium(sigma, albedo=0.0, g=0.3)
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 1, "majorant_resolution": 1})
    ad, fd = ad_fd(mc_scene(med, size=8), integ, "sigma_t.data", v, 0.03, range(3))
    assert np.all(np.abs(fd) > 1e-3)
    assert np.all(np.abs(ad - fd) <= 1e-3 * np.abs(fd)), (ad, fd)


@pytest.mark.parametrize("max_depth", [1, -1])
def test_emission_grid_gradient(max_depth):
    """The image is linear in the emission grid C and no sampling decision depends on C, so per
    seed AD = FD exactly but for float32 rounding: |AD - FD| <= 1e-3·|FD| (measured <= 2e-5).
    At max_depth 1 the mean AD over 16 seeds also matches the deterministic rung's gradient
    (dvr_emission_absorption, linear rule; its own AD = FD is in test_ladder_gradients) along
    C += 1 on the voxels x >= 5 (where the old lookup never reached): one-sample t-test at
    t_crit(16)."""
    sigma = _sigma_grid("random")
    scene = mc_scene(_dvr_grid(sigma, 0.8, True), size=8)
    v = np.random.default_rng(5).uniform(-1, 1, EMISSION.shape).astype(np.float32)
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": max_depth})
    ad, fd = ad_fd(scene, integ, "emission.data", v, 0.25, range(3))
    assert np.all(np.abs(fd) > 1e-3)
    assert np.all(np.abs(ad - fd) <= 1e-3 * np.abs(fd)), (ad, fd)
    if max_depth == 1:
        half = np.zeros_like(v)
        half[:, :, 5:] = 1
        ad, _ = ad_fd(scene, integ, "emission.data", half, 0.25, range(100, 116), spp=8, fd_too=False)
        ref, _ = ad_fd(scene, _linear("dvr_emission_absorption", 0.03), "emission.data", half, 0.25, [0],
                        spp=64, fd_too=False)
        assert ref[0] > 0.02
        t = (ad.mean() - ref[0]) / (ad.std(ddof=1) / np.sqrt(len(ad)))
        assert abs(t) < t_crit(len(ad)), (ad, ref)


@pytest.fixture(scope="module")
def tf_scene(data_dir):
    """Field (bucky, downsampled to 8³, values 0.7..151) + a 4-point transfer function; the
    field's maximum lies in the last segment, so the majorant (majorant_resolution 1) depends
    only on tau at x = 140 and 255."""
    import optical_models as om
    vol = om.load_volume(str(data_dir / "bucky_32x32x32_uint8.raw"))
    field = vol.data.reshape(8, 4, 8, 4, 8, 4).mean(axis=(1, 3, 5))
    tf = om.TransferFunction(x=[0, 60, 140, 255], tau=[0.0, 0.6, 1.5, 2.5], albedo=0.7,
                             emission=[[0, 0, 0], [0.2, 0.4, 1.0], [1.0, 0.6, 0.2], [1, 1, 1]],
                             field_range=(0, 255))
    med = {"type": "dvr", "field": _gv(field[..., None]), "transfer_function": tf.dumps(),
           "phase": {"type": "hg", "g": 0.3}}
    return mc_scene(med, size=8)


def test_transfer_function_emission_gradient(tf_scene):
    """d/d(TF emission control values): linear, sampling-independent: per seed AD = FD
    (|AD - FD| <= 1e-3·|FD|, measured <= 1e-5)."""
    v = np.random.default_rng(6).uniform(-1, 1, (4, 3)).astype(np.float32)
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1, "majorant_resolution": 1})
    ad, fd = ad_fd(tf_scene, integ, "transfer_function.emission", v, 0.1, range(3))
    assert np.all(np.abs(fd) > 1e-3)
    assert np.all(np.abs(ad - fd) <= 1e-3 * np.abs(fd)), (ad, fd)


def test_transfer_function_tau_gradient(tf_scene):
    """d/d(TF tau at x = 60) (the majorant stays fixed): delta tracking's decisions depend on
    tau, so FD with common random numbers is noisy: paired t-test of AD - FD over 16 seeds
    (h = 0.2; measured t = 0.3; before the adjoint fix t = 17)."""
    v = np.zeros((4, 3), np.float32)
    v[1] = [0.9, 0.6, 0.75]
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1, "majorant_resolution": 1})
    ad, fd = ad_fd(tf_scene, integ, "transfer_function.tau", v, 0.2, range(16))
    d = ad - fd
    t = d.mean() / (d.std(ddof=1) / np.sqrt(len(d)))
    assert abs(ad.mean()) > 0.02
    assert abs(t) < t_crit(len(d)), (ad, fd)


# ---------------------------------------------------------------- scenes with surfaces


def _glass_scene(size=16):
    """A diffuse floor, an envmap-like constant sky, and a homogeneous medium inside a thin-dielectric
    sphere that holds a small area-light sphere (an emitter seen through the medium)."""
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 40, "to_world": T().look_at([0, -4.5, 1.2], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "sky": {"type": "constant", "radiance": 0.3},
        "floor": {"type": "rectangle", "to_world": T().translate([0, 0, -1.05]).scale(3),
                  "bsdf": {"type": "diffuse", "reflectance": 0.5}},
        "ball": {"type": "sphere", "radius": 1.0, "bsdf": {"type": "thindielectric", "int_ior": 1.33},
                 "interior": {"type": "homogeneous", "sigma_t": 1.5, "albedo": 0.9}},
        "bulb": {"type": "sphere", "radius": 0.2, "to_world": T().translate([0.3, 0.0, 0.2]),
                 "bsdf": {"type": "diffuse", "reflectance": 0.0},
                 "emitter": {"type": "area", "radiance": 6.0}}})


def _without_shortcuts(monkeypatch, crossing=True, view=True):
    """dvr_multiple_mc with the thin-dielectric crossing in place (``crossing``) and the sensor's
    straight view into a medium (``view``) turned off: boundaries report as volpath's loop sees them."""
    import integrators.multiple_mc as mmc
    nb = mmc.null_boundaries
    if crossing:
        monkeypatch.setattr(mmc, "null_boundaries", lambda scene: [(p, p) for p, _ in nb(scene)])
    if view:
        monkeypatch.setattr(mmc, "emitters_in_media", lambda scene: False)


def test_thin_dielectric_crossing_in_place_is_exact(monkeypatch):
    """A ray that takes a thin dielectric's null lobe goes on in the same loop iteration, with the
    draws the next iteration would make in the same order: the image equals the one without the
    shortcut up to float rounding (the crossing spawns along d instead of to_world(bs.wo))."""
    scene = _glass_scene()
    integ = lambda: mi.load_dict({"type": "dvr_multiple_mc"})
    with monkeypatch.context() as m:
        _without_shortcuts(m, crossing=False)
        fast = np.array(mi.render(scene, integrator=integ(), spp=4, seed=5))
    with monkeypatch.context() as m:
        _without_shortcuts(m)
        slow = np.array(mi.render(scene, integrator=integ(), spp=4, seed=5))
    assert fast.mean() > 0.05
    assert np.abs(fast - slow).max() < 1e-4 * max(1.0, np.abs(slow).max())


def test_emission_seen_through_medium_vs_volpath():
    """An area light inside a medium behind a thin dielectric: the sensor's straight view scores
    T·L_e of what it meets (``transmittance(emitted=True)``) instead of its free flight's Bernoulli,
    so the spread drops (0.55x volpath's per-pixel spread at max_depth 1, emission only, on this
    scene); same image as volpath (z-tests at Z_CRIT) at max_depth 1 and unbounded."""
    scene = _glass_scene(12)
    for md in (1, -1):
        ours = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": md}), 32, 4, 700 + md)
        ref = mc_batches(scene, mi.load_dict({"type": "volpath", "max_depth": md}), 32, 4, 710 + md)
        assert ours.mean() > 0.05
        assert np.abs(z_tests(ours, ref, tile=4)).max() < Z_CRIT
        if md == 1:
            assert ours.std(0).mean() < 0.75 * ref.std(0).mean()


def test_extinction_gradient_seen_through_medium():
    """d(mean image)/d(sigma_t) where the sensor sees the light through the medium (the view's
    transmittance is replayed attached): AD against central differences, z-test at Z_CRIT."""
    from test_multiple_mc_surfaces import _scalar_ad_fd
    scene = _glass_scene(8)
    integ = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 4})
    ad, fd = _scalar_ad_fd(scene, integ, "sigma_t.value.value", 0.15, range(12), 64)
    z = (ad.mean() - fd.mean()) / np.sqrt(ad.var(ddof=1) / len(ad) + fd.var(ddof=1) / len(fd))
    assert ad.mean() < 0 and abs(ad.mean()) > 4 * ad.std(ddof=1) / np.sqrt(len(ad)), ad
    assert abs(z) < Z_CRIT, (ad, fd)
