"""Online rig tracking: the rig pose solve on constructed cases with known answers, the
matching, and short rendered sequences with each bad input of issue 5."""


import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jaxrig import tracking as tk

W, H = 160, 120


# ----------------------------------------------------------------------------- helpers


def _rot(axis, deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _se3(R, t):
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


def _rig(K=3):
    """cam_from_central ``[K, 4, 4]``: cameras yawed by 0, +-60 deg, 10 cm apart."""
    yaws = [0.0, -60.0, 60.0, 120.0, -120.0][:K]
    out = []
    for k, y in enumerate(yaws):
        central_from_cam = _se3(_rot("y", y), [0.1 * np.sin(np.radians(y)), 0.0,
                                               0.05 * (k > 0)])
        out.append(np.linalg.inv(central_from_cam))
    return np.stack(out)


def _observations(cfc, central_from_world, counts, focal=150.0, noise=0.3, outliers=0.0,
                  seed=0, N=None):
    """Points in front of each camera and their noisy projections, padded to ``[K, N]``."""
    rng = np.random.default_rng(seed)
    K = len(cfc)
    N = N or max(counts)
    pts = np.zeros((K, N, 3))
    uv = np.zeros((K, N, 2))
    mask = np.zeros((K, N), bool)
    for k in range(K):
        n = counts[k]
        cam_from_world = cfc[k] @ central_from_world
        pc = np.c_[rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(4, 20, n)]
        world_from_cam = np.linalg.inv(cam_from_world)
        pts[k, :n] = pc @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        u = focal * pc[:, :2] / pc[:, 2:] + [W / 2, H / 2] + rng.normal(0, noise, (n, 2))
        bad = rng.uniform(size=n) < outliers
        u[bad] = rng.uniform([0, 0], [W, H], (int(bad.sum()), 2))
        uv[k, :n] = u
        mask[k, :n] = True
    return pts, uv, mask


def _pose_error(A, B):
    """(rotation deg, translation) between two ``[4, 4]`` poses."""
    D = A @ np.linalg.inv(B)
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return ang, float(np.linalg.norm(D[:3, 3]))


_solve = jax.jit(tk.rig_pose_lm, static_argnames=("rounds", "max_steps"))


def _run_rig(start, cfc, pts, uv, mask, weight=None, **kw):
    K = len(cfc)
    args = dict(huber=1.5, rounds=3, max_steps=20, mad_k=4.0, min_reject_px=2.0,
                balance=True, min_camera_obs=8, desync_ratio=2.5, desync_min_px=1.0)
    args.update(kw)
    for key in ("huber", "mad_k", "min_reject_px", "desync_ratio", "desync_min_px"):
        args[key] = jnp.float32(args[key])
    args["balance"] = jnp.asarray(args["balance"])
    res = _solve(jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(start))),
                 jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(cfc))), jnp.full((K,), 150.0),
                 jnp.tile(jnp.array([[W / 2, H / 2]]), (K, 1)), jnp.asarray(pts, jnp.float32),
                 jnp.asarray(uv, jnp.float32), jnp.asarray(mask),
                 jnp.ones((K,)) if weight is None else jnp.asarray(weight, jnp.float32), **args)
    return tk._from_wxyz_xyz(np.asarray(res.central_from_world.wxyz_xyz)), res


GT = _se3(_rot("y", 10.0) @ _rot("x", 3.0), [0.4, -0.1, 1.5])


# ----------------------------------------------------------------------------- rig solve


def test_rig_pose_recovers_known_pose_with_noise_and_outliers():
    cfc = _rig(3)
    pts, uv, mask = _observations(cfc, GT, [100, 80, 60], noise=0.3, outliers=0.2, N=128)
    start = _se3(_rot("z", 2.0) @ _rot("y", -3.0), [0.2, 0.1, -0.3]) @ GT
    est, res = _run_rig(start, cfc, pts, uv, mask)
    ang, tr = _pose_error(est, GT)
    assert ang < 0.05 and tr < 0.01, (ang, tr)
    # Outliers (uniform over the image) are rejected: the inlier count is near 80 %.
    frac = np.asarray(res.num_inliers) / np.array([100, 80, 60])
    assert np.all((frac > 0.7) & (frac < 0.9)), frac
    assert np.all(np.asarray(res.desync_weight) == 1.0)


def test_rig_pose_without_noise_is_exact_and_padding_is_ignored():
    cfc = _rig(3)
    pts, uv, mask = _observations(cfc, GT, [40, 30, 20], noise=0.0, N=128)
    pts[~mask] = 1e6  # garbage in the padding must not matter
    uv[~mask] = np.nan
    est, _ = _run_rig(_se3(_rot("x", 1.0), [0.05, 0, 0]) @ GT, cfc, pts, uv, mask)
    ang, tr = _pose_error(est, GT)
    assert ang < 1e-3 and tr < 1e-4, (ang, tr)


def test_balancing_keeps_a_dense_camera_from_biasing_the_pose():
    # Camera 0 sees 10x more points, but its observations come from a rig transform that is
    # off by 1 deg (a mis-calibrated camera): unbalanced, it drags the central pose.
    cfc = _rig(3)
    wrong = cfc.copy()
    wrong[0] = _se3(_rot("y", 1.0), [0, 0, 0]) @ cfc[0]
    counts = [1000, 100, 100]
    p0, u0, m0 = _observations(wrong, GT, counts, noise=0.3, seed=1, N=1024)
    errs = {}
    for bal in (False, True):
        est, res = _run_rig(GT, cfc, p0, u0, m0, balance=bal, desync_ratio=0.0)
        errs[bal] = _pose_error(est, GT)[0]
        if bal:
            b = np.asarray(res.balance_weight)
            np.testing.assert_allclose(b, [0.1, 1.0, 1.0], rtol=0.2)
    assert errs[True] < 0.5 * errs[False], errs
    # Reference: the unbiased cameras alone.
    m12 = m0.copy()
    m12[0] = False
    ref, _ = _run_rig(GT, cfc, p0, u0, m12)
    assert errs[True] < max(2.0 * _pose_error(ref, GT)[0], 0.03), errs


def test_inconsistent_camera_is_detected_and_down_weighted(yaw=2.0, step=0.4):
    # Camera 2's observations were taken one frame later (desynchronised). (A much smaller
    # motion, e.g. 1 deg / 0.2, is absorbed by the pose at 0.8 px median error and is not
    # detected in a single timestep.)
    cfc = _rig(3)
    later = _se3(_rot("y", yaw), [0.0, 0.0, step]) @ GT
    p, u, m = _observations(cfc, GT, [100, 100, 100], seed=2, N=128)
    # The same world points, seen by camera 2 from the later pose.
    w2c = cfc[2] @ later
    pc = p[2] @ w2c[:3, :3].T + w2c[:3, 3]
    u[2] = 150.0 * pc[:, :2] / pc[:, 2:] + [W / 2, H / 2]
    est, res = _run_rig(GT, cfc, p, u, m)
    d = np.asarray(res.desync_weight)
    assert d[2] < 0.3 and np.all(d[:2] == 1.0), d
    ang, tr = _pose_error(est, GT)
    assert ang < 0.1 and tr < 0.02, (ang, tr)


def test_missing_camera_weight_zero():
    cfc = _rig(3)
    p, u, m = _observations(cfc, GT, [60, 60, 60], seed=4, N=64)
    u[1] += 25.0  # garbage observations in a camera whose weight is 0
    est, res = _run_rig(GT, cfc, p, u, m, weight=[1.0, 0.0, 1.0])
    assert _pose_error(est, GT)[0] < 0.1
    assert np.asarray(res.balance_weight)[1] == 0.0
    # Weight 0 is the same as not having the camera's correspondences at all.
    m2 = m.copy()
    m2[1] = False
    ref, _ = _run_rig(GT, cfc, p, u, m2)
    np.testing.assert_allclose(est, ref, atol=1e-5)


def test_single_ba_solves_each_camera_independently():
    cfc = _rig(3)
    p, u, m = _observations(cfc, GT, [80, 80, 80], seed=5, N=128)
    starts = np.stack([_se3(_rot("y", 1.5), [0.1, 0, 0]) @ cfc[k] @ GT for k in range(3)])
    kw = tk._solver_kwargs(tk.TrackConfig())
    res = tk._single_pose_jit(jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(starts))),
                              jnp.full((3,), 150.0), jnp.tile(jnp.array([[W / 2, H / 2]]), (3, 1)),
                              jnp.asarray(p, jnp.float32), jnp.asarray(u, jnp.float32),
                              jnp.asarray(m), jnp.ones((3,)), **kw)
    est = tk._from_wxyz_xyz(np.asarray(res.central_from_world.wxyz_xyz))
    for k in range(3):
        assert _pose_error(est[k], cfc[k] @ GT)[0] < 0.1


def test_rig_solve_does_not_recompile_within_a_bucket():
    cfc = _rig(3)
    cfg = tk.TrackConfig()
    kw = tk._solver_kwargs(cfg)
    f = tk._rig_pose_jit
    for seed in (6, 7):
        p, u, m = _observations(cfc, GT, [50 + seed, 40, 30], seed=seed, N=64)
        f(jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(GT))),
          jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(cfc))), jnp.full((3,), 150.0),
          jnp.tile(jnp.array([[W / 2, H / 2]]), (3, 1)), jnp.asarray(p, jnp.float32),
          jnp.asarray(u, jnp.float32), jnp.asarray(m), jnp.ones((3,)), **kw)
        if seed == 6:
            n0 = f._cache_size()
    assert f._cache_size() == n0
    # A different threshold is a traced value: still no recompilation.
    kw2 = tk._solver_kwargs(tk.TrackConfig(huber_px=2.5, desync_ratio=4.0))
    f(jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(GT))), jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(cfc))),
      jnp.full((3,), 150.0), jnp.tile(jnp.array([[W / 2, H / 2]]), (3, 1)),
      jnp.asarray(p, jnp.float32), jnp.asarray(u, jnp.float32), jnp.asarray(m), jnp.ones((3,)),
      **kw2)
    assert f._cache_size() == n0


def test_guided_match_picks_the_right_keypoint_inside_the_window():
    rng = np.random.default_rng(0)
    n = 50
    desc = rng.normal(size=(n, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    uv_pred = rng.uniform([10, 10], [W - 10, H - 10], (n, 2))
    # True keypoints 2 px from the prediction with slightly perturbed descriptors; decoys
    # with the *same* descriptor but 40 px away (outside the window).
    kp_true = uv_pred + [2.0, -1.0]
    d_true = desc + 0.05 * rng.normal(size=desc.shape).astype(np.float32)
    d_true /= np.linalg.norm(d_true, axis=1, keepdims=True)
    kp_decoy = uv_pred + [40.0, 0.0]
    uv_kp = np.concatenate([kp_decoy, kp_true]).astype(np.float32)
    d_kp = np.concatenate([desc, d_true])
    pi, kj = tk.guided_match(uv_pred, np.ones(n, bool), desc, uv_kp, d_kp, radius_px=10.0)
    assert len(pi) >= 0.95 * n
    np.testing.assert_array_equal(kj, pi + n)
    # Global matching (no window) prefers the exact-descriptor decoys.
    pi, kj = tk.guided_match(uv_pred, np.ones(n, bool), desc, uv_kp, d_kp, np.inf, ratio=1.0)
    np.testing.assert_array_equal(kj, pi)


def test_rigid_projects_scaled_rotations_and_keeps_non_finite():
    # A diverged float32 solve can hand back a scaled rotation; velocities built from it
    # must not grow the prediction geometrically (single_ba front3 s1 overflowed to inf).
    M = _se3(_rot("y", 20.0) @ _rot("x", 5.0), [1.0, 2.0, 3.0])
    bad = M.copy()
    bad[:3, :3] *= 1.3
    out = tk._rigid(np.stack([bad, np.full((4, 4), np.nan)]))
    np.testing.assert_allclose(out[0], M, atol=1e-12)
    assert np.isnan(out[1]).all()


def test_epipolar_match_finds_true_pairs_and_rejects_off_line_decoys():
    # Two views of random points (known poses): keypoint i of view a and i of view b see
    # the same point with a slightly perturbed descriptor. Decoys in view b carry the
    # *exact* descriptor of a view-a keypoint but lie 20 px off its epipolar line: a
    # descriptor-only matcher takes them, the epipolar constraint must not.
    rng = np.random.default_rng(3)
    n, f, p = 120, 150.0, np.array([W / 2, H / 2])
    cam_a = np.eye(4)
    cam_b = _se3(_rot("y", -4.0), [-0.5, 0.0, 0.1])
    X = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(5, 15, n)]

    def proj(M):
        pc = X @ M[:3, :3].T + M[:3, 3]
        return f * pc[:, :2] / pc[:, 2:] + p

    ua, ub = proj(cam_a), proj(cam_b)
    da = rng.normal(size=(n, 128)).astype(np.float32)
    da /= np.linalg.norm(da, axis=1, keepdims=True)
    db = da + 0.02 * rng.normal(size=da.shape).astype(np.float32)  # distance ~0.2
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    # Decoy: along the normal of the epipolar line of keypoint i, 20 px away.
    F = tk.tri._fundamental(cam_a, cam_b, f, f, p, p)
    line = np.c_[ua, np.ones(n)] @ F.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    ub_all = np.concatenate([ub, ub + 20.0 * normal]).astype(np.float32)
    db_all = np.concatenate([db, da])
    cfg = tk.TrackConfig()
    ia, ib = tk._epipolar_match((ua.astype(np.float32), da), (ub_all, db_all), cam_a, cam_b,
                                f, f, p, p, cfg)
    assert len(ia) >= 0.8 * n, len(ia)
    np.testing.assert_array_equal(ib, ia)  # only true pairs, no decoy (index >= n)
    # Sanity of the construction: without the epipolar band the decoys win.
    dd = tk._desc_dist2(da, db_all)
    assert np.mean(np.argmin(dd, 1) >= n) > 0.9


# ----------------------------------------------------------------------------- sequences

N_FRAMES = 20


@pytest.fixture(scope="module")
def sequence():
    """A rendered street/front3 sequence (160x120, 20 timesteps), its GT and a bootstrap."""
    import dataclasses
    import os

    from jaxrig import bootstrap as bs
    from jaxrig.io import open_scene, read_ground_truth
    from jaxrig.io.builtin import ensure_synthetic_scene

    cache = os.environ.get("JAXRIG_TEST_SCENES", os.path.expanduser("~/.cache/jaxrig/scenes"))
    path, _ = ensure_synthetic_scene(cache, "street", "front3", N_FRAMES, W, H, 0)
    sc = open_scene(path)
    frames = [list(f.images) for f in sc]
    names = list(sc.names)
    gt = read_ground_truth(path, cameras=names)
    gt_wfc = np.stack([gt.trajectories[n].matrices() for n in names], 1)  # [T, K, 4, 4]
    images = [[fr[k] for fr in frames[:8]] for k in range(len(names))]
    # The tests track from timestep 8 on: no waiting for a better-determined focal length
    # (the bootstrap's own tests cover that gate).
    fields = {f.name for f in dataclasses.fields(bs.BootstrapConfig)}
    cfg = bs.BootstrapConfig(**({"max_focal_std": None} if "max_focal_std" in fields else {}))
    boot = bs.bootstrap(images, cfg, names)
    assert boot.status == bs.Status.OK, boot.message
    return {"frames": frames, "names": names, "gt": gt_wfc, "boot": boot, "images": images}


def _track(seq, edit=None, config=tk.TrackConfig(), t_end=N_FRAMES, hook=None):
    """Track timesteps 8..t_end-1; ``edit(t, images) -> images`` alters the input."""
    state = tk.init_tracking(seq["boot"], seq["images"], config, seq["names"])
    outs = {}
    for t in range(8, t_end):
        imgs = [None if im is None else im.copy() for im in seq["frames"][t]]
        if edit is not None:
            imgs = edit(t, imgs)
        if hook is not None:
            hook(t, state)
        state, outs[t] = tk.track_timestep(state, imgs, t, config)
    return state, outs


def _ate_pct(seq, state, k=None, skip_lost=False):
    """Central (or camera k) ATE after Sim(3) alignment, % of the GT path."""
    from jaxrig import metrics

    ts, cen, cams = state.trajectory()
    if skip_lost:
        keep = ~np.asarray(state.lost)
        ts, cams = ts[keep], cams[keep]
    k = state.central if k is None else k
    est = np.linalg.inv(cams[:, k])
    ref = seq["gt"][ts, k]
    aligned, _ = metrics.align_poses(est, ref, "sim3")
    path = np.sum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1))
    return 100 * metrics.ate_rmse(ref[:, :3, 3], aligned[:, :3, 3]) / path


def _finite(outs):
    return all(np.isfinite(o.cam_from_world).all() and np.isfinite(o.central_from_world).all()
               for o in outs.values())


def test_clean_sequence_rig_constraint_exact(sequence):
    hint = {}
    state, outs = _track(sequence, hook=lambda t, st: hint.__setitem__(
        t, tk.may_be_keyframe(st, tk.TrackConfig())))
    assert not any(o.lost for o in outs.values())
    assert _finite(outs)
    for o in outs.values():
        np.testing.assert_array_equal(
            o.cam_from_world, np.einsum("kij,jl->kil", o.cam_from_central,
                                        o.central_from_world))
        np.testing.assert_array_equal(o.camera_weight, np.ones(3))
        assert set(o.ms) >= {"features", "matching", "ransac", "ba", "triangulation"}
    assert any(o.is_keyframe for o in outs.values())
    for k in range(3):
        assert _ate_pct(sequence, state, k) < 1.0
    xyz, seen = state.points_world()
    assert xyz.shape[0] == seen.shape[1] and seen.shape[0] == 3 and np.isfinite(xyz).all()
    assert set(range(8)) <= set(state.keyframe_timesteps)
    # The cheap look-ahead never says "no" before a keyframe, and does say it sometimes.
    log = [(t, hint[t], o.is_keyframe, o.info["keyframe_reason"],
            round(o.info["keyframe_displacement_px"], 1)) for t, o in outs.items()]
    assert all(hint[t] for t, o in outs.items() if o.is_keyframe), log
    assert not all(hint.values())
    # Keyframes are spaced by the displacement rule, not declared at every timestep.
    assert sum(o.is_keyframe for o in outs.values()) <= 0.6 * len(outs)


def test_missing_frame_and_blocked_camera(sequence):
    black = np.zeros_like(sequence["frames"][0][2])

    def edit(t, imgs):
        if t == 10:
            imgs[0] = None
        if 12 <= t <= 14:
            imgs[2] = black
        return imgs

    with pytest.warns(tk.TrackingWarning) as rec:
        state, outs = _track(sequence, edit)
    msgs = [str(w.message) for w in rec]
    assert any("cam0, frame 10" in m and "missing" in m for m in msgs), msgs
    assert any("cam2, frame 12" in m and "blocked" in m for m in msgs), msgs
    assert outs[10].camera_weight[0] == 0 and outs[13].camera_weight[2] == 0
    assert outs[11].camera_weight[0] == 1 and outs[16].camera_weight[2] == 1
    assert outs[17].info["num_inliers"][2] > 0
    assert not any(o.lost for o in outs.values()) and _finite(outs)
    assert _ate_pct(sequence, state) < 1.0


def test_exposure_jump_in_one_camera(sequence):
    def edit(t, imgs):
        if t >= 11:
            imgs[1] = np.clip(imgs[1].astype(np.float32) * 1.7, 0, 255).astype(np.uint8)
        return imgs

    state, outs = _track(sequence, edit)
    assert not any(o.lost for o in outs.values()) and _finite(outs)
    before = np.mean([outs[t].info["num_inliers"][1] for t in (8, 9, 10)])
    after = np.mean([outs[t].info["num_inliers"][1] for t in range(12, N_FRAMES)])
    assert after > 0.4 * before, (before, after)
    assert _ate_pct(sequence, state) < 1.0


def test_desynchronised_camera_is_detected_and_down_weighted(sequence):
    frames = sequence["frames"]

    def edit(t, imgs):
        if t >= 11:
            imgs[2] = frames[t - 1][2].copy()  # camera 2 one frame late
        return imgs

    with pytest.warns(tk.TrackingWarning, match="cam2.*desynchronised"):
        state, outs = _track(sequence, edit)
    w = np.array([outs[t].camera_weight[2] for t in range(11, N_FRAMES)])
    assert np.mean(w < 0.5) > 0.7, w
    assert np.all([outs[t].camera_weight[:2] == 1 for t in range(11, N_FRAMES)])
    assert not any(o.lost for o in outs.values()) and _finite(outs)
    assert _ate_pct(sequence, state, 1) < 1.0


def test_lost_in_all_cameras_then_relocalised(sequence):
    black = np.zeros_like(sequence["frames"][0][0])

    def edit(t, imgs):
        return [black] * 3 if t in (12, 13) else imgs

    def hook(t, state):
        if t == 16:  # a bad prediction: the last pose rotated by 12 deg
            tk.finish_tracking(state)  # (a pending window BA would overwrite it)
            state.central_from_world[-1] = _se3(_rot("y", 12.0), [0, 0, 0]) @ \
                state.central_from_world[-1]

    with pytest.warns(tk.TrackingWarning, match="timestep 12: tracking lost"):
        state, outs = _track(sequence, edit, hook=hook)
    assert outs[12].lost and outs[13].lost and not outs[14].lost
    assert _finite(outs)
    assert outs[16].info["fallback"] in ("relocalised", "wide_window")
    assert not any(outs[t].lost for t in range(14, N_FRAMES))
    # The lost timesteps' poses are predictions by contract: the others must be right.
    assert _ate_pct(sequence, state, skip_lost=True) < 1.0


def test_random_camera_linearisation_recovers_known_pose():
    # The paper's speed-up: one random camera's Jacobian per LM iteration, cost over all.
    cfc = _rig(3)
    pts, uv, mask = _observations(cfc, GT, [100, 80, 60], noise=0.3, outliers=0.1, N=128)
    start = _se3(_rot("z", 1.0) @ _rot("y", -2.0), [0.1, 0.05, -0.2]) @ GT
    kw = tk._solver_kwargs(tk.TrackConfig(max_steps=30))
    res = tk._rig_pose_random_jit(
        jax.random.PRNGKey(0), jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(start))),
        jaxlie.SE3(jnp.asarray(tk._to_wxyz_xyz(cfc))), jnp.full((3,), 150.0),
        jnp.tile(jnp.array([[W / 2, H / 2]]), (3, 1)), jnp.asarray(pts, jnp.float32),
        jnp.asarray(uv, jnp.float32), jnp.asarray(mask), jnp.ones((3,)), **kw)
    est = tk._from_wxyz_xyz(np.asarray(res.central_from_world.wxyz_xyz))
    ang, tr = _pose_error(est, GT)
    assert ang < 0.1 and tr < 0.02, (ang, tr)


@pytest.mark.slow
@pytest.mark.parametrize("variant", [{"single_ba": True}, {"refine_rig": False},
                                     {"random_camera_grad": True}])
def test_variants_track_the_clean_sequence(sequence, variant):
    state, outs = _track(sequence, config=tk.TrackConfig(**variant))
    assert not any(o.lost for o in outs.values()) and _finite(outs)
    assert _ate_pct(sequence, state) < 1.5
    if variant.get("single_ba"):
        # No rig constraint: the cameras' poses are not tied by cam_from_central.
        o = outs[N_FRAMES - 1]
        rig = np.einsum("kij,jl->kil", state.cam_from_central, o.central_from_world)
        assert not np.allclose(o.cam_from_world, rig, atol=1e-6)


def test_state_pickles_and_resumes_identically(sequence):
    import pickle

    cfg = tk.TrackConfig()
    state, _ = _track(sequence, t_end=N_FRAMES - 1, config=cfg)
    copy = pickle.loads(pickle.dumps(state))
    imgs = sequence["frames"][N_FRAMES - 1]
    _, a = tk.track_timestep(state, list(imgs), N_FRAMES - 1, cfg)
    _, b = tk.track_timestep(copy, list(imgs), N_FRAMES - 1, cfg)
    np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)
    assert a.is_keyframe == b.is_keyframe and a.info["num_inliers"] == b.info["num_inliers"]
