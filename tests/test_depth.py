"""Tests for jaxrig.depth: plane-sweep depth on exact plane homographies, ZNCC, bad input."""

import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data
import skimage.transform
from scipy.spatial.transform import Rotation

from jaxrig import depth as D

H, W = 48, 64
FOCAL = 60.0
K = np.asarray([FOCAL, FOCAL, W / 2, H / 2], np.float32)
PLANE_Z = 4.0


@functools.cache
def _ref_image() -> np.ndarray:
    img = skimage.data.astronaut()[30:330, 120:520].astype(np.float32) / 255.0
    return skimage.transform.resize(img, (H, W), anti_aliasing=True).astype(np.float32)


def _kmat(k):
    return np.asarray([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]], np.float64)


def _src_from_ref(rotvec_deg, t):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix()
    m[:3, 3] = t
    return m


def _plane_view(ref, src_from_ref, depth=PLANE_Z):
    """Source image of the plane z = depth (ref frame) textured by ``ref``, by its homography.

    ``X_src = (R + t nᵀ / d) X_ref`` on the plane ``nᵀ X = d`` (n = z axis), so pixels map
    by ``H = K (R + t nᵀ / d) K⁻¹``; OpenCV's integer-centred pixels are ours minus 0.5.
    """
    r, t = src_from_ref[:3, :3], src_from_ref[:3, 3]
    hom = _kmat(K) @ (r + np.outer(t, [0.0, 0.0, 1.0]) / depth) @ np.linalg.inv(_kmat(K))
    shift = np.eye(3)
    shift[:2, 2] = -0.5
    hom_cv = shift @ hom @ np.linalg.inv(shift)
    return cv2.warpPerspective(ref, hom_cv, (W, H), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32)


_sweep = jax.jit(D.plane_sweep_depth, static_argnames=(
    "num_depths", "num_fine", "radius", "coarse_radius", "coarse_factor", "coarse_sources",
    "refine_passes", "prior_mode"))


def _two_source_case():
    ref = _ref_image()
    poses = [_src_from_ref([0.0, 3.0, 0.0], [-1.6, 0.05, 0.1]),
             _src_from_ref([2.0, 0.0, 0.0], [0.1, -1.4, -0.1])]
    srcs = np.stack([_plane_view(ref, p) for p in poses])
    rel = np.stack(poses).astype(np.float32)
    return ref, srcs, rel


def test_fronto_parallel_textured_plane_gives_its_exact_depth():
    ref, srcs, rel = _two_source_case()
    res = _sweep(ref, K, srcs, np.stack([K, K]), rel, min_depth=1.0, max_depth=50.0)
    depth = np.asarray(res.depth)
    valid = np.asarray(res.valid)
    assert np.isfinite(depth).all() and np.isfinite(np.asarray(res.confidence)).all()
    interior = np.zeros((H, W), bool)
    interior[4:-4, 4:-4] = True
    assert valid[interior].mean() > 0.4  # the rest falls outside the sources
    err = np.abs(depth[valid] - PLANE_Z) / PLANE_Z
    assert np.median(err) < 0.005
    inner = np.abs(depth[valid & interior] - PLANE_Z) / PLANE_Z
    assert np.percentile(inner, 80) < 0.02  # a weakly textured clump (the helmet) is worse
    # border pixels are matched with the part of their patch inside the image; here the
    # sources' texture ends at the reference border (black beyond, mixed in by bilinear
    # taps), so they are a little worse
    ring = valid & ~interior
    assert ring.sum() > 0.2 * (~interior).sum()
    assert np.median(np.abs(depth[ring] - PLANE_Z) / PLANE_Z) < 0.03
    assert (np.asarray(res.confidence)[valid] > 0).all()
    assert (depth[~valid] == 0).all() and (np.asarray(res.confidence)[~valid] == 0).all()


def test_prior_guides_the_sweep_outside_the_coarse_range():
    ref, srcs, rel = _two_source_case()
    prior = np.full((H, W), PLANE_Z * 1.03, np.float32)  # a 3 % off prior, e.g. a render
    res = _sweep(ref, K, srcs, np.stack([K, K]), rel, min_depth=10.0, max_depth=50.0,
                 prior_depth=prior, prior_valid=np.ones((H, W), bool), prior_mode="centre",
                 prior_span=0.1)
    valid = np.asarray(res.valid)
    assert valid[4:-4, 4:-4].mean() > 0.5
    err = np.abs(np.asarray(res.depth)[valid] - PLANE_Z) / PLANE_Z
    assert np.median(err) < 0.005


def test_ignored_source_changes_nothing():
    ref, srcs, rel = _two_source_case()
    junk = np.random.default_rng(0).random((1, H, W, 3)).astype(np.float32)
    srcs3 = np.concatenate([srcs, junk])
    rel3 = np.concatenate([rel, np.eye(4, dtype=np.float32)[None]])
    a = _sweep(ref, K, srcs, np.stack([K, K]), rel)
    b = _sweep(ref, K, srcs3, np.stack([K, K, K]), rel3, src_valid=np.asarray([True, True, False]))
    np.testing.assert_array_equal(np.asarray(a.valid), np.asarray(b.valid))
    np.testing.assert_allclose(np.asarray(a.depth), np.asarray(b.depth), rtol=1e-5)


@pytest.mark.parametrize("value", [0.0, 1.0])
def test_flat_image_has_no_confident_depth(value):
    flat = np.full((H, W, 3), value, np.float32)
    _, _, rel = _two_source_case()
    res = _sweep(flat, K, np.stack([flat, flat]), np.stack([K, K]), rel)
    assert not np.asarray(res.valid).any()
    assert (np.asarray(res.depth) == 0).all() and np.isfinite(np.asarray(res.score)).all()


def test_no_overlap_and_tiny_baseline_are_flagged_not_guessed():
    ref, _, _ = _two_source_case()
    # a source looking the other way sees none of the plane
    away = _src_from_ref([0.0, 180.0, 0.0], [0.0, 0.0, 0.0]).astype(np.float32)
    res = _sweep(ref, K, ref[None], K[None], away[None])
    assert not np.asarray(res.valid).any()
    # 1 mm baseline: the images match at every depth, parallax far below the threshold
    tiny = _src_from_ref([0.0, 0.0, 0.0], [-0.001, 0.0, 0.0])
    res = _sweep(ref, K, _plane_view(ref, tiny)[None], K[None], tiny[None].astype(np.float32))
    assert not np.asarray(res.valid).any()
    assert np.asarray(res.parallax).max() < 1.0


def test_nan_in_images_never_gives_nan_depth():
    ref, srcs, rel = _two_source_case()
    ref = ref.copy()
    srcs = srcs.copy()
    ref[10:14, 10:20] = np.nan
    srcs[0, 30:40, 30:40] = np.inf
    res = _sweep(ref, K, srcs, np.stack([K, K]), rel)
    for x in (res.depth, res.confidence, res.score, res.parallax):
        assert np.isfinite(np.asarray(x)).all()
    assert not np.asarray(res.valid)[10:14, 10:20].any()
    assert np.asarray(res.valid).sum() > 100


def test_zncc_volume_matches_brute_force():
    rng = np.random.default_rng(1)
    ref = rng.random((20, 24)).astype(np.float32)
    warped = (0.5 * ref[None] + 0.5 * rng.random((3, 20, 24))).astype(np.float32)
    inside = np.ones((3, 20, 24), bool)
    inside[1, 5, 5] = False
    r = 2
    zn, ok, _ = D.zncc_volume(jnp.asarray(ref), jnp.asarray(warped), jnp.asarray(inside), r)
    zn, ok = np.asarray(zn), np.asarray(ok)
    # interior pixels, and border pixels whose patch the image clips (compared over the
    # taps inside the image)
    for d, y, x in [(0, 5, 5), (2, 10, 12), (1, 7, 7), (1, 5, 6), (0, 2, 2), (2, 17, 21),
                    (0, 1, 0), (2, 0, 23), (1, 19, 12), (0, 0, 0), (1, 1, 10)]:
        ys = slice(max(y - r, 0), y + r + 1)
        xs = slice(max(x - r, 0), x + r + 1)
        a = ref[ys, xs].ravel().astype(np.float64)
        b = warped[d, ys, xs].ravel().astype(np.float64)
        want = np.corrcoef(a, b)[0, 1]
        patch_inside = inside[d, ys, xs].all()
        assert bool(ok[d, y, x]) == bool(patch_inside)
        if patch_inside:
            np.testing.assert_allclose(zn[d, y, x], want, atol=1e-4)


def test_relative_poses_and_sparse_range():
    rng = np.random.default_rng(2)
    a = _src_from_ref(rng.normal(size=3) * 10, rng.normal(size=3))
    b = np.stack([_src_from_ref(rng.normal(size=3) * 10, rng.normal(size=3)) for _ in range(2)])
    rel = np.asarray(D.relative_poses(jnp.asarray(a), jnp.asarray(b)))
    p_world = np.asarray([0.3, -0.2, 5.0, 1.0])
    np.testing.assert_allclose(rel[1] @ (a @ p_world), b[1] @ p_world, atol=1e-5)
    lo, hi = D.depth_range_from_sparse(np.asarray([2.0, 3.0, 4.0, np.nan, -1.0, 5.0, 6.0, 8.0]))
    assert lo < 2.0 and hi > 8.0
    with pytest.raises(ValueError, match="need >= 5"):
        D.depth_range_from_sparse(np.asarray([1.0, np.inf]))


def test_prior_window_keeps_the_right_match_and_excludes_far_ones():
    ref, srcs, rel = _two_source_case()
    kw = dict(min_depth=1.0, max_depth=50.0, prior_valid=np.ones((H, W), bool))
    near = _sweep(ref, K, srcs, np.stack([K, K]), rel,
                  prior_depth=np.full((H, W), PLANE_Z * 0.9, np.float32), **kw)
    valid = np.asarray(near.valid)
    assert valid[4:-4, 4:-4].mean() > 0.4
    err = np.abs(np.asarray(near.depth)[valid] - PLANE_Z) / PLANE_Z
    assert np.median(err) < 0.005
    # a prior twice too far: the true plane is outside the window, nothing near it is kept
    wrong = _sweep(ref, K, srcs, np.stack([K, K]), rel,
                   prior_depth=np.full((H, W), PLANE_Z * 2.0, np.float32), **kw)
    d = np.asarray(wrong.depth)[np.asarray(wrong.valid)]
    assert (np.abs(d - PLANE_Z) / PLANE_Z < 0.05).sum() <= 0.02 * H * W


def test_sparse_keypoints_as_prior():
    rng = np.random.default_rng(3)
    uv = rng.uniform([0, 0], [W, H], size=(80, 2)).astype(np.float32)
    z = np.full(80, PLANE_Z, np.float32)
    z[0] = np.nan
    z[1] = -1.0
    prior, pv = D.splat_sparse_depth(jnp.asarray(uv), jnp.asarray(z), jnp.ones(80, bool), W, H, 3)
    prior, pv = np.asarray(prior), np.asarray(pv)
    assert pv.mean() > 0.5 and np.isfinite(prior).all()
    np.testing.assert_allclose(prior[pv], PLANE_Z)
    # nearest depth wins where two points share a pixel
    p2, _ = D.splat_sparse_depth(jnp.asarray([[5.5, 5.5], [5.7, 5.2]]), jnp.asarray([3.0, 2.0]),
                                 jnp.ones(2, bool), W, H, 0)
    assert float(np.asarray(p2)[5, 5]) == 2.0
    ref, srcs, rel = _two_source_case()
    res = _sweep(ref, K, srcs, np.stack([K, K]), rel, prior_depth=prior, prior_valid=pv)
    valid = np.asarray(res.valid) & pv  # where the keypoints guide the sweep
    err = np.abs(np.asarray(res.depth)[valid] - PLANE_Z) / PLANE_Z
    assert valid.mean() > 0.25 and np.median(err) < 0.015
    assert (err > 0.3).mean() < 0.02  # the window excludes gross mismatches
