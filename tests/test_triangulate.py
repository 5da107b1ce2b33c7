"""Two-view triangulation and its checks against analytic cases and OpenCV."""

import cv2
import numpy as np

from jaxrig import triangulate as tri

F, PP = 200.0, np.array([80.0, 60.0])


def _pose(yaw_deg=0.0, t=(0.0, 0.0, 0.0)):
    a = np.radians(yaw_deg)
    M = np.eye(4)
    M[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    M[:3, 3] = t
    return M


def _proj(M, X, f=F, p=PP):
    pc = X @ M[:3, :3].T + M[:3, 3]
    return f * pc[:, :2] / pc[:, 2:] + p


def _scene(n=200, seed=0):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 12, n)]
    return X, _pose(0.0), _pose(-4.0, (-0.8, 0.05, 0.1))


def test_exact_points_are_recovered():
    X, A, B = _scene()
    Xt = tri.triangulate_two_view(A, B, _proj(A, X), _proj(B, X), F, F, PP, PP)
    np.testing.assert_allclose(Xt, X, atol=1e-8)


def test_noisy_points_agree_with_opencv():
    X, A, B = _scene(seed=1)
    rng = np.random.default_rng(2)
    ua = _proj(A, X) + rng.normal(0, 0.5, (len(X), 2))
    ub = _proj(B, X) + rng.normal(0, 0.5, (len(X), 2))
    Xt = tri.triangulate_two_view(A, B, ua, ub, F, F, PP, PP)
    Km = np.array([[F, 0, PP[0]], [0, F, PP[1]], [0, 0, 1]])
    H = cv2.triangulatePoints(Km @ A[:3], Km @ B[:3], ua.T, ub.T)
    Xcv = (H[:3] / H[3]).T
    # Same linear method, different algebraic weighting (normalised rows vs pixel rows):
    # nearly the same points, and as close to the truth as OpenCV's.
    rel = np.linalg.norm(Xt - Xcv, axis=1) / np.linalg.norm(X, axis=1)
    assert np.median(rel) < 1e-3 and rel.max() < 1e-2
    err = lambda Y: np.sqrt(np.mean(np.sum((Y - X) ** 2, 1)))  # noqa: E731
    assert err(Xt) < 1.05 * err(Xcv)


def test_parallax_analytic():
    # Two centres 2 b apart, a point at distance d on the perpendicular bisector.
    b, d = 0.5, 10.0
    A, B = _pose(0.0, (b, 0, 0)), _pose(0.0, (-b, 0, 0))  # centres at x = -b, +b
    X = np.array([[0.0, 0.0, d]])
    np.testing.assert_allclose(tri.parallax_deg(A, B, X), np.degrees(2 * np.arctan(b / d)),
                               rtol=1e-9)


def test_sampson_rectified_stereo():
    # Pure x-baseline: epipolar lines are image rows; a v-offset delta in one image has
    # Sampson distance delta / sqrt(2) (the error is split over both images).
    A, B = _pose(0.0), _pose(0.0, (-0.3, 0, 0))
    X = np.array([[0.5, 0.2, 5.0], [-1.0, -0.4, 8.0]])
    ua, ub = _proj(A, X), _proj(B, X)
    np.testing.assert_allclose(tri.sampson_distance(A, B, ua, ub, F, F, PP, PP), 0, atol=1e-9)
    ub2 = ub + [0.0, 1.5]
    np.testing.assert_allclose(tri.sampson_distance(A, B, ua, ub2, F, F, PP, PP),
                               1.5 / np.sqrt(2), rtol=1e-6)


def test_checks_reject_bad_points():
    X, A, B = _scene(n=4, seed=3)
    ua, ub = _proj(A, X), _proj(B, X)
    ub[1] += [0.0, 10.0]  # a mismatch off the epipolar line: large reprojection error
    _, ok = tri.triangulate_checked(A, B, ua, ub, F, F, PP, PP, max_reproj_px=2.0,
                                    min_parallax_deg=0.5)
    assert ok.tolist() == [True, False, True, True]
    # Same centre: no parallax at all -> rejected.
    C = _pose(3.0)
    _, ok = tri.triangulate_checked(A, C, ua, _proj(C, X), F, F, PP, PP)
    assert not ok.any()
    # Behind both cameras.
    Xb = X * [1, 1, -1]
    _, ok = tri.triangulate_checked(A, B, _proj(A, Xb), _proj(B, Xb), F, F, PP, PP,
                                    min_parallax_deg=0.0)
    assert not ok.any()
