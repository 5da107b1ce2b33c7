"""Feature extraction, matching, verification and the match distance."""

import cv2
import numpy as np
import pytest
import skimage.data

from jaxrig import features as ft

W, H, FOC = 320, 240, 260.0
K = np.array([[FOC, 0, W / 2], [0, FOC, H / 2], [0, 0, 1.0]])


def _two_view(seed=0, n=300, outliers=60):
    rng = np.random.default_rng(seed)
    X = np.stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(5, 15, n)], -1)
    R = cv2.Rodrigues(np.array([0.02, 0.15, -0.01]))[0]
    t = np.array([-1.0, 0.05, 0.2])
    xa = X @ K.T
    xb = (X @ R.T + t) @ K.T
    ua, ub = xa[:, :2] / xa[:, 2:], xb[:, :2] / xb[:, 2:]
    ua += rng.normal(size=ua.shape) * 0.3
    ub += rng.normal(size=ub.shape) * 0.3
    ub[:outliers] = rng.uniform([0, 0], [W, H], (outliers, 2))
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    da = desc / np.linalg.norm(desc, axis=1, keepdims=True)
    db = desc + 0.05 * rng.normal(size=desc.shape).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    fa = ft.Features(ua.astype(np.float32), da, "sift", (W, H))
    fb = ft.Features(ub.astype(np.float32), db, "sift", (W, H))
    return fa, fb, R, t, outliers


def test_two_view_geometry_from_projected_points():
    fa, fb, R, t, n_out = _two_view()
    cfg = ft.FeatureConfig(ransac_px=1.0)
    pm = ft.match_pair(fa, fb, cfg)
    assert pm.num_putative == len(fa)  # identical descriptors: every point matches itself
    assert np.all(pm.idx[:, 0] == pm.idx[:, 1])
    kept = set(pm.idx[:, 0].tolist())
    assert len(kept & set(range(n_out))) <= 3  # outliers rejected
    assert len(kept) >= 0.95 * (len(fa) - n_out)
    # Essential matrix with the true intrinsics gives back the relative pose.
    pe = ft.match_pair(fa, fb, cfg, intrinsics=np.array([FOC, FOC, W / 2, H / 2]))
    ia, ib = pe.idx[:, 0], pe.idx[:, 1]
    _, R_e, t_e, _ = cv2.recoverPose(pe.model, fa.uv[ia].astype(np.float64),
                                     fb.uv[ib].astype(np.float64), K)
    ang = np.degrees(np.arccos(np.clip((np.trace(R_e.T @ R) - 1) / 2, -1, 1)))
    assert ang < 0.2
    cosang = float(t_e.ravel() @ t / np.linalg.norm(t))
    assert cosang > np.cos(np.radians(2.0))
    # Fundamental matrix: epipolar residual of the true inliers is small.
    Fm = pm.model
    inl = np.arange(n_out, len(fa))
    xa = np.c_[fa.uv[inl], np.ones(len(inl))]
    xb = np.c_[fb.uv[inl], np.ones(len(inl))]
    lines = xa @ Fm.T
    d = np.abs(np.sum(lines * xb, 1)) / np.linalg.norm(lines[:, :2], axis=1)
    assert np.median(d) < 0.5


def _photo():
    return skimage.data.astronaut()


@pytest.mark.parametrize("upscale", ["opencv", "corrected", "precise"])
def test_keypoints_are_shifted_to_half_pixel_centres(upscale):
    """A keypoint OpenCV reports at integer (x, y) is the pixel centre (x + 0.5, y + 0.5);
    ``corrected`` also takes off OpenCV's quarter-pixel upscale shift."""
    img = _photo()
    cfg = ft.FeatureConfig(max_features=50, sift_upscale=upscale)
    f = ft.extract(img, cfg)
    kps = cv2.SIFT_create(nfeatures=50, contrastThreshold=cfg.contrast_threshold,
                          enable_precise_upscale=upscale == "precise").detect(
        cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
    raw = np.array(sorted(k.pt for k in kps))
    shift = 0.25 if upscale == "corrected" else 0.0
    ours = np.array(sorted(map(tuple, f.uv - 0.5 + shift)))
    np.testing.assert_allclose(ours[: len(raw)], raw[: len(ours)], atol=1e-4)


def _blobs(seed=0):
    """Gaussian blobs at known sub-pixel centres (jaxrig pixel coordinates)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    img = np.full((H, W), 0.5)
    centres = []
    for gy in range(20, H - 10, 30):
        for gx in range(20, W - 10, 30):
            c = np.array([gx, gy]) + rng.uniform(-3, 3, 2)
            s, sign = rng.uniform(1.5, 3.0), rng.choice([-1, 1])
            img += sign * 0.4 * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * s * s))
            centres.append(c)
    return np.clip(img * 255, 0, 255).astype(np.uint8), np.array(centres)


@pytest.mark.parametrize("upscale,bias", [("opencv", 0.25), ("corrected", 0.0),
                                          ("precise", 0.0)])
def test_sift_keypoint_bias_at_known_blob_centres(upscale, bias):
    """Keypoints against blobs drawn at known centres: OpenCV's default upscale puts every
    keypoint a quarter pixel off (a principal-point error to the BA, which holds the
    principal point at the image centre); ``corrected`` and ``precise`` are unbiased."""
    img, centres = _blobs()
    f = ft.extract(img, ft.FeatureConfig(sift_upscale=upscale))
    d = np.linalg.norm(f.uv[:, None] - centres[None], axis=-1)
    near = d.min(1) < 1.0
    assert near.sum() >= 0.8 * len(centres)
    r = f.uv[near] - centres[d.argmin(1)[near]]
    np.testing.assert_allclose(r.mean(0), [bias, bias], atol=0.01)
    assert np.median(np.linalg.norm(r - bias, axis=1)) < 0.05


def test_unknown_sift_upscale_is_refused():
    with pytest.raises(ValueError, match="sift_upscale"):
        ft.extract(_photo(), ft.FeatureConfig(sift_upscale="exact"))


@pytest.mark.parametrize("method", ["sift", "orb"])
def test_homography_pair_matches_and_distance(method):
    img = _photo()
    Hm = np.array([[0.9, 0.05, 10.0], [-0.04, 0.95, 20.0], [1e-4, -5e-5, 1.0]])
    warped = cv2.warpPerspective(img, Hm, (512, 512))
    cfg = ft.FeatureConfig(method=method, ransac_px=2.0)
    a, b = ft.extract(img, cfg), ft.extract(warped, cfg)
    pm = ft.match_pair(a, b, cfg)
    assert pm.num_verified >= 100
    # The homography in jaxrig coordinates: shift by 0.5 around OpenCV's.
    Sh = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    Hj = Sh @ Hm @ np.linalg.inv(Sh)
    pa = np.c_[a.uv[pm.idx[:, 0]], np.ones(pm.num_verified)] @ Hj.T
    err = np.linalg.norm(pa[:, :2] / pa[:, 2:] - b.uv[pm.idx[:, 1]], axis=1)
    assert np.median(err) < 1.0
    assert np.isfinite(pm.distance) and pm.distance < 1.5


def test_black_image_has_no_features_and_infinite_distance():
    cfg = ft.FeatureConfig()
    black = np.zeros((240, 320, 3), np.uint8)
    fb = ft.extract(black, cfg)
    assert len(fb) == 0
    fa = ft.extract(_photo(), cfg)
    pm = ft.match_pair(fa, fb, cfg)
    assert pm.num_verified == 0 and pm.distance == float("inf")


def test_distance_matrix_orders_overlap():
    img = _photo()
    views = [img[0:300, 0:300], img[0:300, 60:360], img[212:512, 212:512]]
    feats = [ft.extract(v) for v in views]
    dist, pairs = ft.match_distance_matrix(feats)
    assert dist.shape == (3, 3) and np.all(np.diag(dist) == 0)
    assert np.isfinite(dist[0, 1])
    assert dist[0, 1] < dist[0, 2]
    assert pairs[(0, 1)].num_verified > 100


def test_gemm_knn_matches_opencv_bruteforce():
    # The SIFT path finds both directions' two nearest neighbours from one matrix product;
    # OpenCV's brute-force matcher is the reference.
    from jaxrig.features import _knn2, _knn2_unit

    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 128)).astype(np.float32)
    b = np.concatenate([a[:150] + 0.05 * rng.normal(size=(150, 128)),
                        rng.normal(size=(200, 128))]).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    (i1, d1, e1), (j1, f1, g1) = _knn2_unit(a, b)
    i0, d0, e0 = _knn2(a, b, cv2.NORM_L2)
    j0, f0, g0 = _knn2(b, a, cv2.NORM_L2)
    np.testing.assert_array_equal(i1, i0)
    np.testing.assert_array_equal(j1, j0)
    for x, y in ((d1, d0), (e1, e0), (f1, f0), (g1, g0)):
        np.testing.assert_allclose(x, y, atol=2e-3)


def _rig_frames(strip: int, T: int = 6):
    """Two rigidly mounted cameras whose views share a ``strip``-pixel column band of one
    photo at every timestep (the rig moves: the photo shifts between timesteps)."""
    img = _photo()
    a, b = [], []
    for t in range(T):
        y0, x0 = 20 + 12 * t, 10 + 15 * t
        view = img[y0:y0 + 240, x0:x0 + 2 * 200 - strip]
        a.append(ft.extract(view[:, :200]))
        b.append(ft.extract(view[:, 200 - strip:]))
    return a, b


def test_rigid_pair_distance_pools_a_thin_strip_over_timesteps():
    cfg = ft.FeatureConfig()
    a, b = _rig_frames(strip=16)
    per_frame = [ft.match_pair(x, y, cfg) for x, y in zip(a, b, strict=True)]
    pooled, n = ft.rigid_pair_distance(a, b, cfg)
    # Each frame alone is too thin to count as an overlap; together they are.
    assert all(pm.num_verified < cfg.min_matches for pm in per_frame)
    assert np.isfinite(pooled) and n >= cfg.min_matches
    assert n >= 0.8 * sum(pm.num_verified for pm in per_frame)
    # The distance is the module formula over the pool.
    assert 0.0 < pooled < 2.0
    # Views that share nothing stay unconnected.
    img = _photo()
    far = [ft.extract(img[272:512, 300:500]) for _ in a]
    assert ft.rigid_pair_distance(a, far, cfg)[0] == float("inf")
    with pytest.raises(ValueError, match="same timesteps"):
        ft.rigid_pair_distance(a, b[:-1], cfg)


def test_refine_to_anchor_recovers_the_homography_correspondence():
    """A textured plane seen through a strong perspective homography (B = H A): cross-camera
    observations off by 0.4 px move onto ``H(anchor)`` (the exact correspondence); the
    anchor camera's own observations and a shift beyond ``max_shift_px`` are left alone."""
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 2.0)
    hmat = np.array([[0.8, 0.06, 30.0], [-0.04, 0.9, 12.0], [6e-4, -2e-4, 1.0]])  # index coords
    img_b = cv2.warpPerspective(tex, hmat, (320, 240), flags=cv2.INTER_LINEAR)

    def h_uv(uv):  # jaxrig coordinates (centres +0.5) through H
        p = np.c_[uv - 0.5, np.ones(len(uv))] @ hmat.T
        return p[:, :2] / p[:, 2:] + 0.5

    gx, gy = np.meshgrid(np.linspace(60, 200, 6), np.linspace(50, 170, 5))
    uv_a = np.c_[gx.ravel(), gy.ravel()] + rng.uniform(-0.5, 0.5, (30, 2))
    uv_b = h_uv(uv_a) + np.array([0.4, -0.3])  # a systematic cross-camera offset
    n = len(uv_a)
    far = 7  # this one is 3 px off: beyond max_shift_px, kept as it is
    uv_b[far] += 3.0
    # observations: anchors in camera 0 (frame 0), then camera 1 (frame 0), then one more
    # observation of point 0 in camera 0 at frame 1 (the anchor's camera: untouched)
    point = np.r_[np.arange(n), np.arange(n), 0]
    cam = np.r_[np.zeros(n, int), np.ones(n, int), 0]
    frame = np.r_[np.zeros(2 * n, int), 1]
    uv = np.r_[uv_a, uv_b, uv_a[:1] + 0.7].astype(np.float32)
    gray = {(0, 0): tex, (1, 0): img_b, (0, 1): tex}
    out, refined = ft.refine_to_anchor(gray, point, cam, frame, uv, cross_camera_only=True)
    assert not refined[:n].any() and not refined[-1] and np.array_equal(out[:n], uv[:n])
    assert np.array_equal(out[-1], uv[-1])
    ok = np.arange(n) != far
    assert refined[n:2 * n][ok].all() and not refined[n + far]
    err = np.linalg.norm(out[n:2 * n][ok] - h_uv(uv_a)[ok], axis=1)
    assert err.max() < 0.06, err  # from 0.5 px before
    assert np.array_equal(out[n + far], uv[n + far])
    # by default the anchor camera's other observations are refined too
    out2, refined2 = ft.refine_to_anchor(gray, point, cam, frame, uv)
    assert refined2[-1] and np.linalg.norm(out2[-1] - uv_a[0]) < 0.06
    assert np.array_equal(out2[n:2 * n], out[n:2 * n])
