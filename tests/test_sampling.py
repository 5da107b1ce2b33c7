"""Tests for jaxrig.sampling: LoG probability vs SciPy, Eq. 6, merging, bad input, capacity."""

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage as ndi
import skimage.data
import skimage.transform

from jaxrig import sampling as S
from jaxrig.gaussians import Gaussians, eval_sh

H, W = 48, 64
FOCAL = 60.0


@functools.cache
def _photo(h=H, w=W + 16) -> np.ndarray:
    img = skimage.data.astronaut()[40:360, 100:420].astype(np.float32) / 255.0
    return skimage.transform.resize(img, (h, w), anti_aliasing=True).astype(np.float32)


def _intr(k=2):
    return np.tile(np.asarray([[FOCAL, FOCAL, W / 2, H / 2]], np.float32), (k, 1))


def _scipy_log_prob(img, sigma, norm):
    lap = np.stack([ndi.gaussian_laplace(img[..., c].astype(np.float64), sigma) for c in range(3)])
    mag = np.abs(lap).sum(0) if norm == "l1" else np.sqrt((lap**2).sum(0))
    return np.minimum(mag, 1.0)


_insert = jax.jit(S.insert_timestep, static_argnames=("config",))


@pytest.mark.parametrize("sigma", [1.0, 1.6])
@pytest.mark.parametrize("norm", ["l1", "l2"])
def test_log_probability_matches_scipy(sigma, norm):
    img = _photo()[:, :W] * 8.0  # amplify so the clamp at 1 is exercised too
    got = np.asarray(S.log_probability(jnp.asarray(img), sigma, norm))
    want = _scipy_log_prob(img, sigma, norm)
    assert (want >= 1.0).any() and (want < 0.5).any()
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_insertion_probability_eq4():
    img = _photo()[:, :W]
    ren = ndi.gaussian_filter(img, (2.0, 2.0, 0))  # a blurry "render"
    p_a, p_i = S.insertion_probability(jnp.asarray(img), jnp.asarray(ren), 1.0, "l1")
    want = np.maximum(_scipy_log_prob(img, 1.0, "l1") - _scipy_log_prob(ren, 1.0, "l1"), 0)
    np.testing.assert_allclose(np.asarray(p_a), want, atol=2e-5)
    np.testing.assert_allclose(np.asarray(p_i), _scipy_log_prob(img, 1.0, "l1"), atol=2e-5)


def test_blur_matches_scipy():
    img = _photo()[:, :W]
    want = ndi.gaussian_filter(img.astype(np.float64), (1.0, 1.0, 0), mode="reflect", truncate=4)
    np.testing.assert_allclose(np.asarray(S.blur(jnp.asarray(img), 1.0)), want, atol=2e-6)


def _one_cam(img, depth=5.0, conf=1.0, capacity=4096, config=S.InsertConfig()):
    k = 1
    depths = np.full((k, H, W), depth, np.float32)
    confs = np.full((k, H, W), conf, np.float32)
    pose = np.eye(4, dtype=np.float32)[None]
    return _insert(
        Gaussians.empty(capacity), jnp.asarray(img[None]), pose, _intr(1),
        jnp.zeros((k, H, W, 3)), depths, confs, config=config,
    )


def test_sample_attributes_eq6_position_colour():
    img = _photo()[:, :W]
    g, c = _one_cam(img, depth=4.0, conf=0.5)
    alive = np.asarray(g.alive)
    n = int(alive.sum())
    assert n == int(c.inserted[0]) == int(c.candidates[0]) > 50
    means = np.asarray(g.means)[alive]
    # every mean is on the plane z = 4 and projects to a pixel centre
    np.testing.assert_allclose(means[:, 2], 4.0, rtol=1e-5)
    u = FOCAL * means[:, 0] / means[:, 2] + W / 2
    v = FOCAL * means[:, 1] / means[:, 2] + H / 2
    np.testing.assert_allclose(u - np.floor(u), 0.5, atol=1e-3)
    np.testing.assert_allclose(v - np.floor(v), 0.5, atol=1e-3)
    px, py = np.floor(u).astype(int), np.floor(v).astype(int)
    p = _scipy_log_prob(img, 1.0, "l1")[py, px]
    assert (p > 0.2).all()
    dist = np.linalg.norm(means, axis=-1)
    scale_want = dist / (2 * np.sqrt(p) * FOCAL)
    np.testing.assert_allclose(np.exp(np.asarray(g.log_scales)[alive]),
                               np.broadcast_to(scale_want[:, None], (n, 3)), rtol=1e-4)
    # colour: eval_sh + 0.5 equals the blurred image at the pixel
    blurred = ndi.gaussian_filter(img.astype(np.float64), (1.0, 1.0, 0), truncate=4)[py, px]
    dirs = means / dist[:, None]
    rgb = np.asarray(eval_sh(g.sh[alive], jnp.asarray(dirs))) + 0.5
    np.testing.assert_allclose(rgb, blurred, atol=1e-5)
    # opacity from confidence 0.5: min + (max - min) / 2
    cfg = S.InsertConfig()
    np.testing.assert_allclose(np.asarray(g.opacities())[alive],
                               0.5 * (cfg.min_opacity + cfg.max_opacity), rtol=1e-5)


@pytest.mark.parametrize("value", [0.0, 1.0])
def test_flat_image_inserts_nothing(value):
    img = np.full((H, W, 3), value, np.float32)
    g, c = _one_cam(img)
    assert int(c.candidates[0]) == 0 and int(c.inserted[0]) == 0
    assert not bool(np.asarray(g.alive).any())


def test_no_confident_depth_inserts_nothing_and_says_so():
    g, c = _one_cam(_photo()[:, :W], conf=0.0)
    assert bool(c.no_confident_depth[0])
    assert int(c.inserted[0]) == 0 and int(c.candidates[0]) > 0
    assert int(c.no_depth[0]) == int(c.candidates[0])
    assert not bool(np.asarray(g.alive).any())


def test_nan_inf_depth_never_becomes_a_gaussian():
    img = _photo()[:, :W]
    depth = np.full((1, H, W), 5.0, np.float32)
    depth[0, :, : W // 3] = np.nan
    depth[0, :, W // 3 : 2 * W // 3] = np.inf
    depth[0, :4] = -1.0
    conf = np.ones((1, H, W), np.float32)
    g, c = _insert(
        Gaussians.empty(4096), jnp.asarray(img[None]), np.eye(4, dtype=np.float32)[None],
        _intr(1), jnp.zeros((1, H, W, 3)), depth, conf, config=S.InsertConfig(),
    )
    alive = np.asarray(g.alive)
    assert alive.sum() > 0
    assert bool(np.asarray(g.finite_mask())[alive].all())
    np.testing.assert_allclose(np.asarray(g.means)[alive][:, 2], 5.0, rtol=1e-5)
    # everything inserted came from the finite, positive third
    p = _scipy_log_prob(img, 1.0, "l1")
    assert alive.sum() == int(((p > 0.2)[4:, 2 * W // 3 :]).sum())


def test_nan_image_pixels_never_give_non_finite_gaussians():
    img = _photo()[:, :W].copy()
    img[10:20, 10:30] = np.nan
    img[30:34, 40:50, 1] = np.inf
    g, c = _one_cam(img)
    alive = np.asarray(g.alive)
    assert alive.sum() > 0
    assert bool(np.asarray(g.finite_mask())[alive].all())


def _two_cams_on_plane(depth1_factor=1.0, shift=4, merge=True, tau_d=0.1):
    """Camera 1 is camera 0 moved by ``shift`` pixels' worth along x in front of a plane."""
    d = 5.0
    big = _photo()
    img0 = big[:, 8 : 8 + W]
    img1 = big[:, 8 + shift : 8 + shift + W]  # cam1 sees the plane shifted left by `shift`
    poses = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    poses[1, 0, 3] = -shift * d / FOCAL  # cam_from_world translation: centre at +x
    depths = np.stack([np.full((H, W), d), np.full((H, W), d * depth1_factor)]).astype(np.float32)
    conf = np.ones((2, H, W), np.float32)
    cfg = S.InsertConfig(merge=merge, tau_d=tau_d)
    return _insert(
        Gaussians.empty(8192), jnp.asarray(np.stack([img0, img1])), poses, _intr(2),
        jnp.zeros((2, H, W, 3)), depths, conf, config=cfg,
    )


def test_two_cameras_same_plane_one_layer_with_merging_two_without():
    g_m, c_m = _two_cams_on_plane(merge=True)
    g_n, c_n = _two_cams_on_plane(merge=False)
    single = int(c_m.inserted[0])
    assert single > 100
    n_merge = int(np.asarray(g_m.alive).sum())
    n_plain = int(np.asarray(g_n.alive).sum())
    assert 1.9 * single <= n_plain <= 2.1 * single
    assert n_merge <= 1.2 * single  # one layer plus the strip cam0 does not see
    assert int(c_m.merged[1]) >= 0.85 * single
    assert int(c_m.rejected_tau_d[1]) == 0
    assert bool(np.asarray(g_m.finite_mask())[np.asarray(g_m.alive)].all())
    # merged survivors still lie on the plane (depth re-alignment of equal depths is a no-op)
    np.testing.assert_allclose(np.asarray(g_m.means)[np.asarray(g_m.alive)][:, 2], 5.0,
                               rtol=1e-4)


def test_two_surfaces_at_different_depths_are_not_merged():
    g, c = _two_cams_on_plane(depth1_factor=2.0, merge=True)
    assert int(c.merged[1]) == 0
    assert int(c.rejected_tau_d[1]) > 0.5 * int(c.inserted[0])
    assert int(np.asarray(g.alive).sum()) == int(c.inserted[0]) + int(c.inserted[1])
    # with a generous gate the same input does merge
    _, c_loose = _two_cams_on_plane(depth1_factor=1.05, merge=True, tau_d=0.1)
    assert int(c_loose.merged[1]) > 0.5 * int(c_loose.inserted[0])


def test_smaller_image_space_scale_survives():
    # camera 1 twice as close to the plane: its samples are twice as small in the world
    big = _photo()
    img = big[:, 8 : 8 + W]
    poses = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    depths = np.stack([np.full((H, W), 5.0), np.full((H, W), 5.0)]).astype(np.float32)
    intr = _intr(2)
    cfg = S.InsertConfig()
    ren = np.zeros((2, H, W, 3), np.float32)
    # same camera twice: every sample pairs with itself; equal scales keep the existing one
    g, c = _insert(Gaussians.empty(4096), jnp.asarray(np.stack([img, img])), poses, intr,
                   jnp.asarray(ren), depths, np.ones((2, H, W), np.float32), config=cfg)
    assert int(c.merged[1]) == int(c.inserted[0]) and int(c.replaced[1]) == 0
    assert int(c.inserted[1]) == 0
    # cam 1 with a larger focal (zoomed in 2x) and the same pose sees smaller image-space
    # scales at the shared pixels; its samples replace the existing ones where paired
    intr2 = intr.copy()
    intr2[1, :2] *= 2.0
    img1 = skimage.transform.resize(img[12:36, 16:48], (H, W)).astype(np.float32)
    g2, c2 = _insert(Gaussians.empty(8192), jnp.asarray(np.stack([img, img1])), poses, intr2,
                     jnp.asarray(ren), depths, np.ones((2, H, W), np.float32), config=cfg)
    # cam-0 Gaussians appear with s' = 1/sqrt(P0) >= 1 px in cam 1; its own are <= 1.12 px
    assert int(c2.merged[1]) > 30
    assert int(c2.replaced[1]) >= 0.9 * int(c2.merged[1])
    assert bool(np.asarray(g2.finite_mask())[np.asarray(g2.alive)].all())


def test_capacity_grows_by_power_of_two_and_caps_without_crashing():
    img = _photo()[:, :W]
    cfg = S.InsertConfig(max_samples=1024)
    args = (jnp.asarray(img[None]), np.eye(4, dtype=np.float32)[None], _intr(1),
            jnp.zeros((1, H, W, 3)), np.full((1, H, W), 5.0, np.float32),
            np.ones((1, H, W), np.float32))
    fn = functools.partial(_insert, config=cfg)
    g, c = S.insert_with_growth(fn, Gaussians.empty(256), *args, num_cameras=1,
                                max_samples=1024)
    assert g.capacity == 1024 and int(c.grows) == 1 and int(c.dropped_capacity[0]) == 0
    assert int(np.asarray(g.alive).sum()) == int(c.inserted[0]) > 256
    # a second call with room left does not grow
    g_small, c_small = S.insert_with_growth(fn, Gaussians.empty(4096), *args, num_cameras=1,
                                            max_samples=1024)
    assert g_small.capacity == 4096 and int(c_small.grows) == 0
    # at the configured maximum: inserts what fits, warns, counts the rest
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        g3, c3 = S.insert_with_growth(fn, Gaussians.empty(256), *args, num_cameras=1,
                                      max_samples=1024, max_capacity=256)
    assert g3.capacity == 256 and int(np.asarray(g3.alive).sum()) == 256
    assert int(c3.dropped_capacity[0]) == int(c.inserted[0]) - 256
    assert any(issubclass(w.category, RuntimeWarning) for w in rec)


def test_same_bucket_does_not_recompile():
    f = jax.jit(S.insert_timestep, static_argnames=("config",))
    img = _photo()[:, :W]
    args = (jnp.asarray(img[None]), np.eye(4, dtype=np.float32)[None], _intr(1),
            jnp.zeros((1, H, W, 3)), np.full((1, H, W), 5.0, np.float32),
            np.ones((1, H, W), np.float32))
    g, _ = f(Gaussians.empty(4096), *args, config=S.InsertConfig())
    size = f._cache_size()  # the cache is shared with other jits of the same function
    g, _ = f(g, *args, config=S.InsertConfig())
    g, _ = f(g, *args, config=S.InsertConfig())
    assert f._cache_size() == size


def test_stochastic_variant_draws_about_the_expected_number():
    img = _photo()[:, :W]
    args = (jnp.asarray(img[None]), np.eye(4, dtype=np.float32)[None], _intr(1),
            jnp.zeros((1, H, W, 3)), np.full((1, H, W), 5.0, np.float32),
            np.ones((1, H, W), np.float32))
    p = _scipy_log_prob(img, 1.0, "l1")
    for gain in (2.0, 0.5):  # the peer's density and a sparser one
        cfg = S.InsertConfig(stochastic=True, gain=gain)
        _, c = _insert(Gaussians.empty(4096), *args, config=cfg, key=jax.random.key(0))
        expected = np.minimum(gain * p, 1.0)[p > 0].sum()
        sd = np.sqrt(expected)
        assert abs(int(c.candidates[0]) - expected) < 5 * sd + 5
    with pytest.raises(ValueError, match="PRNG key"):
        S.insert_timestep(Gaussians.empty(16), *args, config=S.InsertConfig(stochastic=True))
