"""Tests of jaxrig.ba on synthetic problems with known answers."""

import functools

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jaxrig import ba

W, H, F = 320, 240, 300.0
PP = jnp.array([W / 2, H / 2], jnp.float32)


def _rot(axis_angle):
    return jaxlie.SO3.exp(jnp.asarray(axis_angle, jnp.float32))


def make_problem(T=5, P=60, seed=0, noise=0.0):
    """Camera moving sideways/forward with small yaw; points in a box 4–12 m ahead."""
    rng = np.random.default_rng(seed)
    pts = np.stack(
        [rng.uniform(-4, 4, P), rng.uniform(-3, 3, P), rng.uniform(4, 12, P)], -1
    ).astype(np.float32)
    poses = []
    for t in range(T):
        R = _rot([0.0, 0.06 * t, 0.01 * t])
        centre = jnp.array([0.4 * t, 0.05 * t, 0.3 * t], jnp.float32)
        world_from_cam = jaxlie.SE3.from_rotation_and_translation(R, centre)
        poses.append(world_from_cam.inverse().wxyz_xyz)  # unbatched: fine
    cam_from_world = jaxlie.SE3(jnp.stack(poses))
    fi, pi = np.meshgrid(np.arange(T), np.arange(P), indexing="ij")
    fi, pi = fi.ravel().astype(np.int32), pi.ravel().astype(np.int32)
    pose_o = jaxlie.SE3(cam_from_world.wxyz_xyz[fi])
    pc = ba.se3_apply(pose_o, jnp.asarray(pts)[pi])
    uv = F * pc[:, :2] / pc[:, 2:3] + PP[None, :]
    uv = uv + noise * jnp.asarray(rng.normal(size=uv.shape), jnp.float32)
    return cam_from_world, jnp.asarray(pts), jnp.asarray(pi), jnp.asarray(fi), uv


def perturb(cam_from_world, pts, seed=1, rot=0.01, trans=0.05, pt_noise=0.1):
    rng = np.random.default_rng(seed)
    T = cam_from_world.wxyz_xyz.shape[0]
    d = np.concatenate([rng.normal(size=(T, 3)) * trans, rng.normal(size=(T, 3)) * rot], -1)
    d[0] = 0.0
    poses = ba.se3_compose(ba.se3_exp(jnp.asarray(d, jnp.float32)), cam_from_world)
    return poses, pts + jnp.asarray(rng.normal(size=pts.shape) * pt_noise, jnp.float32)


def test_residual_jacobian_matches_finite_differences():
    cfw, pts, pi, fi, uv = make_problem(T=3, P=8)
    cams = ba.CentralCams(jnp.log(jnp.float32(F * 1.02)), cfw)
    obs = {"frame": fi, "uv": uv, "principal": PP, "cols": ba.central_cols(fi)}
    n = 1 + 6 * 3
    # Global tangent -> per-observation slices; compared with a retraction of the state.
    f = lambda d: ba.central_residuals(cams, d[obs["cols"]], pts[pi], obs)[0].ravel()
    d0 = jnp.zeros(n).at[0].set(0.01).at[7:13].set(jnp.array([0.1, 0, 0, 0, 0.02, 0]))
    r_retract = ba.central_residuals(cams.retract(d0), jnp.zeros((pi.shape[0], 7)), pts[pi],
                                     obs)[0].ravel()
    np.testing.assert_allclose(f(d0), r_retract, atol=1e-3)
    J = np.asarray(jax.jacfwd(f)(jnp.zeros(n)))
    eps = 1e-3
    Jfd = np.stack(
        [(np.asarray(f(jnp.zeros(n).at[i].set(eps))) - np.asarray(f(jnp.zeros(n).at[i].set(-eps))))
         / (2 * eps) for i in range(n)], -1)
    np.testing.assert_allclose(J, Jfd, rtol=2e-2, atol=0.3)


def _autodiff_jac(residual_fn, cams, pts_obs, obs):
    n_obs, k = obs["cols"].shape
    zl = jnp.zeros((n_obs, k))
    Jc = jax.jacfwd(lambda d: residual_fn(cams, jnp.broadcast_to(d[None], (n_obs, k)), pts_obs,
                                          obs)[0])(jnp.zeros(k))
    Jp = jax.jacfwd(lambda d: residual_fn(cams, zl, pts_obs + d[None], obs)[0])(jnp.zeros(3))
    return Jc, Jp


def test_analytic_jacobians_match_autodiff():
    cfw, pts, pi, fi, uv = make_problem(T=3, P=8)
    cams = ba.CentralCams(jnp.log(jnp.float32(F * 1.02)), cfw)
    obs = {"frame": fi, "uv": uv, "principal": PP, "cols": ba.central_cols(fi)}
    r, z, Jc, Jp = ba.central_jacobians(cams, pts[pi], obs)
    Jc_ad, Jp_ad = _autodiff_jac(ba.central_residuals, cams, pts[pi], obs)
    np.testing.assert_allclose(Jc, Jc_ad, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(Jp, Jp_ad, rtol=1e-4, atol=1e-3)
    # Rig: two cameras.
    c1 = jaxlie.SE3.from_rotation_and_translation(_rot([0.05, 0.35, -0.02]),
                                                  jnp.array([-0.5, 0.1, 0.05]))
    cfc = jaxlie.SE3(jnp.stack([jaxlie.SE3.identity().wxyz_xyz, c1.wxyz_xyz]))
    rc = ba.RigCams(jnp.log(jnp.array([F, 250.0])), cfc, cfw)
    ci = jnp.asarray(np.arange(pi.shape[0]) % 2, jnp.int32)
    robs = {"cam": ci, "frame": fi, "uv": uv, "principal": PP, "cols": ba.rig_cols(ci, fi, 2)}
    r, z, Jc, Jp = ba.rig_jacobians(rc, pts[pi], robs)
    Jc_ad, Jp_ad = _autodiff_jac(ba.rig_residuals, rc, pts[pi], robs)
    np.testing.assert_allclose(r, ba.rig_residuals(rc, jnp.zeros((pi.shape[0], 13)), pts[pi],
                                                   robs)[0], atol=1e-3)
    np.testing.assert_allclose(Jc, Jc_ad, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(Jp, Jp_ad, rtol=1e-4, atol=1e-3)


def test_schur_step_equals_dense_step():
    cfw, pts, pi, fi, uv = make_problem(T=3, P=10)
    cfw_p, pts_p = perturb(cfw, pts)
    cams = ba.CentralCams(jnp.log(jnp.float32(F * 1.05)), cfw_p)
    obs = {"frame": fi, "uv": uv, "principal": PP, "cols": ba.central_cols(fi)}
    free = jnp.ones((19,), bool).at[1:7].set(False)
    mask = jnp.ones(pi.shape, bool)
    args = (ba.central_residuals, cams, pts_p, pi, obs, mask, free, jnp.float32(1e-2), 1e3)
    with jax.default_matmul_precision("highest"):
        dc_s, dp_s, c_s = jax.jit(ba.schur_lm_step, static_argnums=(0,))(*args)
        dc_d, dp_d, c_d = jax.jit(ba.dense_lm_step, static_argnums=(0,))(*args)
    np.testing.assert_allclose(c_s, c_d, rtol=1e-5)
    np.testing.assert_allclose(dc_s, dc_d, rtol=2e-3, atol=2e-5)
    np.testing.assert_allclose(dp_s, dp_d, rtol=2e-3, atol=2e-4)
    assert np.all(np.asarray(dc_s[1:7]) == 0.0)  # gauge: first pose fixed


def _sim3_centre_error(est_cfw, gt_cfw):
    """Max camera-centre error after the best similarity (Umeyama) alignment."""
    a = np.asarray(ba.se3_inverse(est_cfw).translation(), np.float64)
    b = np.asarray(ba.se3_inverse(gt_cfw).translation(), np.float64)
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.sum(A**2)
    return np.max(np.linalg.norm(s * A @ R.T - B, axis=1))


def central_start(T, P, noise, focal_scale, rot, trans, pt_noise, max_iters):
    """A central-BA problem from a perturbed start: ``(gt cam_from_world, gt points,
    start cams, start points, (pt_idx, frame_idx, uv, mask, principal), jitted BA)``."""
    cfw, pts, pi, fi, uv = make_problem(T=T, P=P, noise=noise)
    cfw_p, pts_p = perturb(cfw, pts, rot=rot, trans=trans, pt_noise=pt_noise)
    cams0 = ba.CentralCams(jnp.log(jnp.float32(F * focal_scale)), cfw_p)
    cfg = ba.LMConfig(max_iters=max_iters, rounds=2)
    solve = jax.jit(functools.partial(ba.central_ba, config=cfg))
    return cfw, pts, cams0, pts_p, (pi, fi, uv, jnp.ones(pi.shape, bool), PP), solve


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_central_ba_recovers_focal_poses_points(noise):
    cfw, _, cams0, pts_p, obs, solve = central_start(5, 60, noise, 1.08, 0.02, 0.1, 0.2, 60)
    cams, pts_e, info = solve(cams0, pts_p, *obs)
    f_est = float(jnp.exp(cams.log_focal))
    # Noise-free: exact. With 0.3 px noise the focal is only observable through 14 degrees
    # of yaw over 5 frames; the GT itself is not the noisy optimum (checked: LM started at
    # the GT converges to the same 301.65), so allow 1 %.
    assert abs(f_est - F) / F < (1e-4 if noise == 0 else 1e-2)
    assert float(info.rmse_px) < (1e-3 if noise == 0 else 0.5)
    rot_err = ba.so3_angle_deg(cams.cam_from_world.rotation(), cfw.rotation())
    assert float(jnp.max(rot_err)) < (1e-3 if noise == 0 else 0.1)
    assert _sim3_centre_error(cams.cam_from_world, cfw) < (1e-3 if noise == 0 else 0.02)


def test_central_ba_rejects_outliers():
    cfw, pts, pi, fi, uv = make_problem(T=4, P=50, noise=0.2)
    rng = np.random.default_rng(3)
    bad = rng.choice(uv.shape[0], 15, replace=False)
    uv_bad = uv.at[bad].add(jnp.asarray(rng.uniform(20, 60, (15, 2)), jnp.float32))
    cams0 = ba.CentralCams(jnp.log(jnp.float32(F * 1.03)), perturb(cfw, pts, rot=0.005)[0])
    mask = jnp.ones(pi.shape, bool)
    cams, _, info = jax.jit(ba.central_ba)(cams0, pts, pi, fi, uv_bad, mask, PP)
    inl = np.asarray(info.inlier)
    assert not inl[bad].any()
    assert inl.sum() >= uv.shape[0] - 15 - 5
    assert abs(float(jnp.exp(cams.log_focal)) - F) / F < 2e-2


def _rig_problem(T=4, P=80, seed=0):
    cfw, pts, _, _, _ = make_problem(T=T, P=P, seed=seed)
    # Camera 1: 0.5 m to the right, yawed 20 degrees, focal 250.
    c1 = jaxlie.SE3.from_rotation_and_translation(_rot([0.0, 0.35, 0.0]), jnp.array(
        [-0.5, 0.0, 0.05], jnp.float32))
    return cfw, pts, c1, 250.0


def test_mini_ba_recovers_relative_pose_and_focal():
    cfw, pts, c1, f1 = _rig_problem()
    T, P = 4, pts.shape[0]
    fi, pi = np.meshgrid(np.arange(T), np.arange(P), indexing="ij")
    fi, pi = jnp.asarray(fi.ravel(), jnp.int32), jnp.asarray(pi.ravel(), jnp.int32)
    pc = ba.se3_apply_one(c1, ba.se3_apply(jaxlie.SE3(cfw.wxyz_xyz[fi]), pts[pi]))
    uv = f1 * pc[:, :2] / pc[:, 2:3] + PP[None, :]
    mask = pc[:, 2] > 0
    c1_init = jaxlie.SE3.exp(jnp.array([0.05, -0.03, 0.02, 0.02, -0.03, 0.01])) @ c1
    T_est, lf, rmse, inl = jax.jit(ba.mini_ba)(c1_init, jnp.log(jnp.float32(230.0)), cfw,
                                               pts[pi], fi, uv, mask, PP)
    assert abs(float(jnp.exp(lf)) - f1) / f1 < 1e-3
    err = np.asarray((T_est.inverse() @ c1).log())
    assert np.linalg.norm(err[3:]) < 1e-3 and np.linalg.norm(err[:3]) < 1e-3
    assert float(rmse) < 1e-2


def _two_camera_observations(T=4, P=60):
    """`_rig_problem` seen by both cameras at every timestep: exact pixels of every
    (camera, frame, point), masked to those in front and inside the image."""
    cfw, pts, c1, f1 = _rig_problem(T=T, P=P)
    cam_from_central = jaxlie.SE3(jnp.stack([jaxlie.SE3.identity().wxyz_xyz, c1.wxyz_xyz]))
    ci, fi, pi = np.meshgrid(np.arange(2), np.arange(T), np.arange(P), indexing="ij")
    ci, fi, pi = (jnp.asarray(a.ravel(), jnp.int32) for a in (ci, fi, pi))
    pose = ba.se3_compose(jaxlie.SE3(cam_from_central.wxyz_xyz[ci]), jaxlie.SE3(cfw.wxyz_xyz[fi]))
    pc = ba.se3_apply(pose, pts[pi])
    focal = jnp.array([F, f1], jnp.float32)
    uv = focal[ci][:, None] * pc[:, :2] / pc[:, 2:3] + PP[None, :]
    mask = (pc[:, 2] > 0) & jnp.all((uv > 0) & (uv < jnp.array([[W, H]])), -1)
    return cfw, pts, c1, f1, cam_from_central, (ci, fi, pi), focal, uv, mask


def test_rig_ba_recovers_two_camera_rig():
    cfw, pts, c1, f1, cam_from_central, (ci, fi, pi), focal, uv, mask = (
        _two_camera_observations())
    cfw_p, pts_p = perturb(cfw, pts, rot=0.01, trans=0.05, pt_noise=0.1)
    c1_p = jaxlie.SE3.exp(jnp.array([0.03, 0.0, -0.02, 0.01, 0.02, 0.0])) @ c1
    cams0 = ba.RigCams(jnp.log(jnp.array([F * 1.03, f1 * 0.97])),
                       jaxlie.SE3(cam_from_central.wxyz_xyz.at[1].set(c1_p.wxyz_xyz)), cfw_p)
    cfg = ba.LMConfig(max_iters=60, rounds=1)
    solve = jax.jit(functools.partial(ba.rig_ba, central=0, config=cfg))
    cams, _, info = solve(cams0, pts_p, pi, ci, fi, uv, mask, PP)
    np.testing.assert_allclose(np.exp(np.asarray(cams.log_focal)), [F, f1], rtol=3e-3)
    rot_err = ba.so3_angle_deg(cams.cam_from_central.rotation(), cam_from_central.rotation())
    assert float(rot_err[1]) < 0.05
    assert float(info.rmse_px) < 0.05


def test_rig_refit_points_moves_only_points_onto_their_observations():
    """Cameras at the truth, points perturbed by 0.1 m: the re-fit recovers every point from
    its exact observations (triangulation from the true cameras is the answer)."""
    cfw, pts, c1, f1, cam_from_central, (ci, fi, pi), focal, uv, mask = (
        _two_camera_observations())
    P = pts.shape[0]
    _, pts_p = perturb(cfw, pts, pt_noise=0.1)
    cams = ba.RigCams(jnp.log(focal), cam_from_central, cfw)
    refit = jax.jit(functools.partial(ba.rig_refit_points, central=0,
                                      config=ba.LMConfig(max_iters=30, rounds=1)))
    out = np.asarray(refit(cams, pts_p, pi, ci, fi, uv, mask, PP))
    n_obs = np.bincount(np.asarray(pi)[np.asarray(mask)], minlength=P)
    seen, unseen = n_obs >= 2, n_obs == 0
    assert seen.sum() > P // 2
    assert float(jnp.abs(pts_p - pts).max()) > 0.05
    np.testing.assert_allclose(out[seen], np.asarray(pts)[seen], atol=2e-3)
    assert unseen.any()
    np.testing.assert_array_equal(out[unseen], np.asarray(pts_p)[unseen])  # nothing to fit


def test_rig_inliers_is_the_median_mad_rule_in_numpy():
    """`rig_inliers` against the rule written out in NumPy (reprojection error within
    max(median + k MAD, floor)), with 40 observations moved 1-6 px and a floor between."""
    cfw, pts, c1, f1, cam_from_central, (ci, fi, pi), focal, uv, mask = (
        _two_camera_observations())
    rng = np.random.default_rng(3)
    idx = rng.choice(np.nonzero(np.asarray(mask))[0], 40, replace=False)
    uv_np = np.asarray(uv).copy()
    uv_np[idx] += rng.uniform(1.0, 6.0, (40, 1)) * rng.normal(size=(40, 2)) / np.sqrt(2)
    cams = ba.RigCams(jnp.log(focal), cam_from_central, cfw)
    cfg = ba.LMConfig(min_reject_px=2.0)
    got = np.asarray(jax.jit(functools.partial(ba.rig_inliers, central=0, config=cfg))(
        cams, pts, pi, ci, fi, jnp.asarray(uv_np), mask, PP))
    pose = ba.se3_compose(jaxlie.SE3(cam_from_central.wxyz_xyz[ci]), jaxlie.SE3(cfw.wxyz_xyz[fi]))
    pc = np.asarray(ba.se3_apply(pose, pts[pi]), np.float64)
    proj = np.asarray(focal)[np.asarray(ci)][:, None] * pc[:, :2] / pc[:, 2:3] + np.asarray(PP)
    e = np.linalg.norm(proj - uv_np, axis=1)
    ok = np.asarray(mask)
    med = np.median(e[ok])
    thr = max(med + cfg.mad_k * np.median(np.abs(e[ok] - med)), cfg.min_reject_px)
    want = ok & (e <= thr)
    assert 0 < (ok & ~want).sum() < 40  # the floor keeps some moved ones, drops others
    np.testing.assert_array_equal(got, want)


def test_normalize_scale_sets_mean_step():
    cfw, pts, *_ = make_problem(T=4, P=5)
    out, pts2, s = ba.normalize_scale(cfw, pts, 0.1)
    c = np.asarray(ba.se3_inverse(out).translation())
    assert np.mean(np.linalg.norm(np.diff(c, axis=0), axis=1)) == pytest.approx(0.1, rel=1e-5)
    # Projections are unchanged by a similarity of poses and points.
    for t in range(4):
        p0 = ba.se3_apply_one(jaxlie.SE3(cfw.wxyz_xyz[t]), pts)
        p1 = ba.se3_apply_one(jaxlie.SE3(out.wxyz_xyz[t]), pts2)
        np.testing.assert_allclose(p0[:, :2] / p0[:, 2:], p1[:, :2] / p1[:, 2:], atol=1e-5)


def test_camera_std_equals_dense_covariance():
    # The Schur-complement marginal covariance equals the camera block of the inverse of
    # the full (cameras + points) Gauss-Newton matrix, with the gauge columns removed.
    cfw, pts, pi, fi, uv = make_problem(T=4, P=30, noise=0.5)
    cams = ba.CentralCams(jnp.log(jnp.float32(F)), cfw)
    mask = jnp.ones(uv.shape[0], bool)
    T = 4
    free = jnp.ones((1 + 6 * T,), bool).at[1:7].set(False)
    i_s = int(jnp.argmax(jnp.abs(cfw.wxyz_xyz[T - 1, 4:])))
    free = free.at[1 + 6 * (T - 1) + i_s].set(False)
    obs = {"frame": fi, "uv": uv, "principal": PP, "cols": ba.central_cols(fi)}
    std = jax.jit(ba.camera_std, static_argnums=(0, 7, 8))(
        ba.central_residuals, cams, pts, pi, obs, mask, free, 1e6, ba.central_jacobians)
    n, P = free.shape[0], pts.shape[0]

    def res_all(x):
        return ba.central_residuals(cams, x[:n][obs["cols"]],
                                    (pts + x[n:].reshape(P, 3))[pi], obs)[0]

    x0 = jnp.zeros((n + 3 * P,), jnp.float32)
    J = np.asarray(jax.jacfwd(res_all)(x0), np.float64).reshape(-1, n + 3 * P)
    r = np.asarray(res_all(x0), np.float64).ravel()
    keep = np.concatenate([np.asarray(free), np.ones(3 * P, bool)])
    Jf = J[:, keep]
    cov = np.linalg.inv(Jf.T @ Jf)
    sigma2 = r @ r / (len(r) - Jf.shape[1])
    ref = np.zeros(n)
    ref[np.asarray(free)] = np.sqrt(np.diag(cov)[: int(np.sum(free))] * sigma2)
    np.testing.assert_allclose(np.asarray(std), ref, rtol=0.05, atol=1e-7)


@pytest.mark.slow  # 18-22 s cold; the bootstrap tests run the padded mini BA end to end
def test_padded_frames_are_held_fixed_and_change_nothing():
    # Capacity padding of the frame axis (poses with no observations, num_frames < T): the
    # padding's normal block is empty, so it must be frozen (identity block), not solved;
    # the real poses, focal and points must come out as from the unpadded problem.
    cfw, pts, cams0, pts_p, obs, solve = central_start(4, 40, 0.3, 1.04, 0.01, 0.05, 0.1, 30)
    cfw_p = cams0.cam_from_world
    ref, pts_r, info_r = solve(cams0, pts_p, *obs)
    pad0 = ba.CentralCams(cams0.log_focal, ba.pad_frames(cfw_p, 7))
    out, pts_o, info_o = solve(pad0, pts_p, *obs, num_frames=jnp.int32(4))
    q = np.asarray(out.cam_from_world.wxyz_xyz)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(np.asarray(pts_o)))
    np.testing.assert_array_equal(q[4:], np.asarray(ba.pad_frames(cfw_p, 7).wxyz_xyz)[4:])
    np.testing.assert_allclose(q[:4], np.asarray(ref.cam_from_world.wxyz_xyz), atol=2e-4)
    np.testing.assert_allclose(float(out.log_focal), float(ref.log_focal), atol=1e-4)
    np.testing.assert_allclose(pts_o, pts_r, atol=2e-3)
    assert int(info_o.num_inliers) == int(info_r.num_inliers)
    # Rig BA and its focal std with padded central poses: same answers.
    _, _, c1, f1 = _rig_problem(T=4, P=40)
    cfc = jaxlie.SE3(jnp.stack([jaxlie.SE3.identity().wxyz_xyz, c1.wxyz_xyz]))
    ci, fr, pj = np.meshgrid(np.arange(2), np.arange(4), np.arange(40), indexing="ij")
    ci, fr, pj = (jnp.asarray(a.ravel(), jnp.int32) for a in (ci, fr, pj))
    pose = ba.se3_compose(jaxlie.SE3(cfc.wxyz_xyz[ci]), jaxlie.SE3(cfw.wxyz_xyz[fr]))
    pc = ba.se3_apply(pose, pts[pj])
    focal = jnp.array([F, f1], jnp.float32)
    uvr = focal[ci][:, None] * pc[:, :2] / pc[:, 2:3] + PP[None, :]
    uvr = uvr + 0.3 * jnp.asarray(np.random.default_rng(5).normal(size=uvr.shape), jnp.float32)
    rmask = (pc[:, 2] > 0) & jnp.all((uvr > 0) & (uvr < jnp.array([[W, H]])), -1)
    rc0 = ba.RigCams(jnp.log(focal * jnp.array([1.02, 0.98])), cfc, cfw_p)
    rsolve = jax.jit(functools.partial(ba.rig_ba, central=0,
                                       config=ba.LMConfig(max_iters=30, rounds=2)))
    fstd = jax.jit(functools.partial(ba.rig_focal_std, central=0))
    rr, rp, ri = rsolve(rc0, pts_p, pj, ci, fr, uvr, rmask, PP)
    rc_pad = ba.RigCams(rc0.log_focal, cfc, ba.pad_frames(cfw_p, 6))
    ro, op, oi = rsolve(rc_pad, pts_p, pj, ci, fr, uvr, rmask, PP, num_frames=jnp.int32(4))
    qo = np.asarray(ro.central_from_world.wxyz_xyz)
    assert np.all(np.isfinite(qo))
    np.testing.assert_array_equal(qo[4:], np.asarray(rc_pad.central_from_world.wxyz_xyz)[4:])
    np.testing.assert_allclose(qo[:4], np.asarray(rr.central_from_world.wxyz_xyz), atol=2e-4)
    np.testing.assert_allclose(ro.log_focal, rr.log_focal, atol=1e-4)
    np.testing.assert_allclose(ro.cam_from_central.wxyz_xyz, rr.cam_from_central.wxyz_xyz,
                               atol=2e-4)
    s_ref = np.asarray(fstd(rr, rp, pj, ci, fr, uvr, ri.inlier, PP))
    s_pad = np.asarray(fstd(ro, op, pj, ci, fr, uvr, oi.inlier, PP, num_frames=jnp.int32(4)))
    assert np.all(np.isfinite(s_pad)) and np.all(s_pad > 0)
    np.testing.assert_allclose(s_pad, s_ref, rtol=1e-2)
