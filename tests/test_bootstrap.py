"""End-to-end bootstrap on synthetic feature tracks (exact answers known), and bad inputs."""

import dataclasses

import numpy as np
import pytest

from jaxrig import bootstrap as bs
from jaxrig import features as ft
from jaxrig import rig

W, H = 320, 240


def _yaw(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def make_rig_tracks(yaws=(-50.0, 0.0, 50.0), focals=(210.0, 240.0, 260.0), T=8, seed=0,
                    noise=0.3, speed=1.0, yaw_rate=2.0, n_points=4000, drift=0.05):
    """A street: facades at x = ±8 m, ground 1.5 m below, the rig driving along +z and turning.

    Returns feats[k][t], gt dict with world_from_cam per (k, t), focals, cam_from_central.
    """
    rng = np.random.default_rng(seed)
    n3 = n_points // 3
    z = rng.uniform(-10, 70, n_points)
    left = np.stack([np.full(n3, -8.0), rng.uniform(-6, 1.5, n3), z[:n3]], -1)
    right = np.stack([np.full(n3, 8.0), rng.uniform(-6, 1.5, n3), z[n3:2 * n3]], -1)
    m = n_points - 2 * n3
    ground = np.stack([rng.uniform(-8, 8, m), np.full(m, 1.5), z[2 * n3:]], -1)
    X = np.concatenate([left, right, ground])
    X += rng.normal(size=X.shape) * 0.3  # relief
    desc = rng.normal(size=(len(X), 128)).astype(np.float32)
    K = len(yaws)
    # Rig: camera k rotated by yaw_k and offset sideways from the rig centre.
    central_from_cam = []
    for k, yw in enumerate(yaws):
        M = np.eye(4)
        M[:3, :3] = _yaw(yw)
        M[:3, 3] = [0.3 * np.sign(yw), 0.0, 0.1 * (k == 1)]
        central_from_cam.append(M)
    # Reference frame: camera with yaw 0 (index of the middle).
    mid = int(np.argmin(np.abs(yaws)))
    ref_from_cam = [np.linalg.inv(central_from_cam[mid]) @ M for M in central_from_cam]
    feats = [[None] * T for _ in range(K)]
    world_from = np.zeros((K, T, 4, 4))
    for t in range(T):
        rig_pose = np.eye(4)
        rig_pose[:3, :3] = _yaw(yaw_rate * t)
        rig_pose[:3, 3] = [drift * t**1.5, 0.0, speed * t]
        for k in range(K):
            wfc = rig_pose @ central_from_cam[k]
            world_from[k, t] = wfc
            cfw = np.linalg.inv(wfc)
            pc = X @ cfw[:3, :3].T + cfw[:3, 3]
            f = focals[k]
            zc = np.maximum(pc[:, 2], 1e-6)
            uv = f * pc[:, :2] / zc[:, None] + np.array([W / 2, H / 2])
            vis = (pc[:, 2] > 0.5) & np.all((uv > 1) & (uv < [W - 1, H - 1]), axis=1)
            vis &= pc[:, 2] < 60
            idx = np.nonzero(vis)[0]
            rng.shuffle(idx)
            idx = idx[:800]
            u = uv[idx] + rng.normal(size=(len(idx), 2)) * noise
            d = desc[idx] + 0.05 * rng.normal(size=(len(idx), 128)).astype(np.float32)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            feats[k][t] = ft.Features(u.astype(np.float32), d.astype(np.float32), "sift", (W, H))
    gt = {"world_from_cam": world_from, "focals": np.asarray(focals),
          "ref_from_cam": ref_from_cam, "mid": mid}
    return feats, gt


def evaluate(res, gt):
    e = bs.rig_errors(res.state, gt["world_from_cam"], gt["focals"])
    return e["focal_rel_err"], e["rot_err_deg"], e["centre_err_rel"]


@pytest.mark.slow
def test_three_camera_rig_from_synthetic_tracks():
    feats, gt = make_rig_tracks()
    cfg = bs.BootstrapConfig()
    res = bs.bootstrap_from_features(feats, [(W, H)] * 3, cfg, names=["left", "front", "right"])
    assert res.status == bs.Status.OK, res.message
    assert res.tree.central == 1 and res.tree.parent == (1, -1, 1)
    f_err, r_err, c_err = evaluate(res, gt)
    assert np.all(f_err < 0.01), (f_err, res.diagnostics)
    assert np.all(r_err < 0.5), r_err
    assert np.all(c_err < 0.01), c_err
    assert float(res.state.reproj_rmse_px) < 1.0
    assert res.state.points.shape[0] == res.state.point_cams.shape[1]


def test_monocular_k1():
    # One camera: the focal is observable only through the rotation of the trajectory. With
    # 2 deg/frame of yaw (the rig test) it converges to 2.5 % off (the noisy optimum: a
    # longer LM gives the same); 5 deg/frame makes it well determined.
    feats, gt = make_rig_tracks(yaws=(0.0,), focals=(240.0,), n_points=3000, yaw_rate=5.0)
    res = bs.bootstrap_from_features(feats, [(W, H)], bs.BootstrapConfig())
    assert res.status == bs.Status.OK
    assert res.tree.parent == (-1,)
    f_err, r_err, c_err = evaluate(res, gt)
    assert f_err[0] < 0.01 and c_err[0] < 0.01
    assert float(res.state.reproj_rmse_px) < 1.0


def test_pure_rotation_waits_for_more_frames():
    feats, _ = make_rig_tracks(yaws=(0.0,), focals=(240.0,), speed=0.0, drift=0.0,
                               yaw_rate=3.0, n_points=3000)
    res = bs.bootstrap_from_features(feats, [(W, H)], bs.BootstrapConfig())
    assert res.status == bs.Status.NEED_MORE_FRAMES
    assert res.state is None and "parallax" in res.message


def test_black_and_textureless_frames_name_camera_and_frames():
    import skimage.data

    photo = skimage.data.astronaut()[:240, :320]
    black = np.zeros((240, 320, 3), np.uint8)
    gray = np.full((240, 320, 3), 128, np.uint8)
    images = [[photo, photo, photo], [photo, black, gray]]
    with pytest.raises(bs.BootstrapError, match=r"rear frames \[1, 2\]"):
        bs.bootstrap(images, bs.BootstrapConfig(n_init=3), names=["front", "rear"])


def test_unrelated_frames_are_too_few_matches():
    rng = np.random.default_rng(0)
    feats = [[ft.Features(rng.uniform([0, 0], [W, H], (300, 2)).astype(np.float32),
                          _unit(rng.normal(size=(300, 128))), "sift", (W, H))
              for _ in range(4)]]
    with pytest.raises(bs.BootstrapError, match="cam0.*tracks"):
        bs.bootstrap_from_features(feats, [(W, H)], bs.BootstrapConfig(n_init=4))


def _unit(x):
    x = x.astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_camera_overlapping_nobody_raises_or_is_dropped():
    feats, gt = make_rig_tracks(yaws=(0.0, 50.0), focals=(240.0, 260.0), n_points=3000)
    rng = np.random.default_rng(1)
    sky = [ft.Features(rng.uniform([0, 0], [W, H], (300, 2)).astype(np.float32),
                       _unit(rng.normal(size=(300, 128))), "sift", (W, H)) for _ in range(8)]
    feats = feats + [sky]
    names = ["front", "right", "sky"]
    with pytest.raises(rig.RigError, match="sky"):
        bs.bootstrap_from_features(feats, [(W, H)] * 3, bs.BootstrapConfig(), names)
    cfg = bs.BootstrapConfig(drop_unconnected=True)
    with pytest.warns(UserWarning, match="sky"):
        res = bs.bootstrap_from_features(feats, [(W, H)] * 3, cfg, names)
    assert res.status == bs.Status.OK
    assert res.tree.dropped == (2,) and res.diagnostics["dropped"] == ["sky"]
    focal = np.asarray(res.state.rig.focal)
    assert np.isnan(focal[2])
    np.testing.assert_allclose(focal[:2], [240.0, 260.0], rtol=0.01)


@pytest.mark.slow
def test_rear_camera_registers_through_cross_time_matches():
    # Front and rear cameras share no point at t = 0; the rear camera sees later what the
    # front camera saw earlier, so the tree must come from cross-time matches. Over 8
    # frames the rear camera has 35 correspondences from frame 5 on and both focals are
    # undetermined (std 0.9 %): the bootstrap waits; over 16 it registers.
    feats, gt = make_rig_tracks(yaws=(0.0, 180.0), focals=(240.0, 220.0), n_points=4000,
                                speed=3.0, T=16)
    dist0, _ = ft.match_distance_matrix([feats[0][0], feats[1][0]])
    assert dist0[0, 1] == np.inf
    names = ["front", "rear"]
    early = bs.bootstrap_from_features(feats, [(W, H)] * 2, bs.BootstrapConfig(), names=names)
    assert early.status == bs.Status.NEED_MORE_FRAMES and early.tree.parent == (-1, 0)
    assert "rear" in early.message
    res = bs.bootstrap_from_features(feats, [(W, H)] * 2, bs.BootstrapConfig(n_init=16),
                                     names=names)
    assert res.status == bs.Status.OK, res.message
    assert res.tree.parent in ((-1, 0), (1, -1))
    f_err, r_err, c_err = evaluate(res, gt)
    assert np.all(f_err < 0.01) and np.all(r_err < 0.5) and np.all(c_err < 0.01)


def test_second_run_does_not_recompile():
    # The driver pads every jitted solve to power-of-two buckets: a second bootstrap of the
    # same sizes (the experiment's warm run, a pipeline re-bootstrap) compiles nothing.
    feats, _ = make_rig_tracks(yaws=(0.0, 50.0), focals=(240.0, 260.0), n_points=3000)
    cfg = bs.BootstrapConfig()
    res = bs.bootstrap_from_features(feats, [(W, H)] * 2, cfg)
    assert res.status == bs.Status.OK
    fns = [bs._central_ba_candidates, bs._pnp, bs._mini_ba, bs._rig_ba]
    sizes = [f._cache_size() for f in fns]
    assert all(s >= 1 for s in sizes)
    bs.bootstrap_from_features(feats, [(W, H)] * 2, cfg)
    assert [f._cache_size() for f in fns] == sizes


def test_undetermined_focal_waits_for_more_frames():
    # The joint BA's focal standard deviation gates the result: an impossible bound makes
    # the bootstrap ask for more frames and name the cameras; the default bound passes.
    feats, _ = make_rig_tracks(yaws=(0.0, 50.0), focals=(240.0, 260.0), n_points=3000)
    ok = bs.bootstrap_from_features(feats, [(W, H)] * 2, bs.BootstrapConfig(), ["a", "b"])
    assert ok.status == bs.Status.OK
    std = np.asarray(ok.diagnostics["focal_std_rel"])
    assert std.shape == (2,) and np.all(np.isfinite(std)) and np.all(std > 0)
    res = bs.bootstrap_from_features(feats, [(W, H)] * 2, bs.BootstrapConfig(max_focal_std=1e-7),
                                     ["a", "b"])
    assert res.status == bs.Status.NEED_MORE_FRAMES and res.state is None
    assert "a, b" in res.message and "more frames" in res.message


def test_focal_outside_the_candidates_registers_through_the_fallback_grid():
    # A wide field of view (f = 0.4 w, as street/helmet5) with one far-off guess (1.4 w):
    # the resection at that focal cannot register every frame; the log grid over
    # pnp_focal_range can, and the BA then recovers the focal.
    feats, gt = make_rig_tracks(yaws=(0.0,), focals=(128.0,), n_points=3000, yaw_rate=8.0,
                                T=12)
    off = bs.BootstrapConfig(n_init=12, focal_candidates=(1.4,), focal_fallback_steps=0)
    with pytest.raises(bs.BootstrapError, match="could not register all frames"):
        bs.bootstrap_from_features(feats, [(W, H)], off)
    res = bs.bootstrap_from_features(feats, [(W, H)], dataclasses.replace(off,
                                     focal_fallback_steps=14))
    assert res.status == bs.Status.OK, res.message
    assert res.diagnostics.get("focal_fallback")
    f_err, _, c_err = evaluate(res, gt)
    assert f_err[0] < 0.01 and c_err[0] < 0.01


# Opt-in path (BootstrapConfig.frame_capacity, off by default): 26 s cold on 2 cores, so it
# runs with the slow tests and keeps the default run inside CI's budget.
@pytest.mark.slow
def test_growing_window_compiles_once():
    # The tries of a growing window (n_init, then more frames) share the frame-axis
    # capacity and the capacity-sized buckets: the second try compiles nothing, and its
    # answer is still right.
    feats, gt = make_rig_tracks(yaws=(0.0, 50.0), focals=(240.0, 260.0), n_points=3000, T=12)
    cfg = bs.BootstrapConfig(n_init=8, frame_capacity=12)
    res8 = bs.bootstrap_from_features(feats, [(W, H)] * 2, cfg)
    assert res8.status == bs.Status.OK, res8.message
    fns = [bs._central_ba_candidates, bs._pnp, bs._mini_ba, bs._rig_ba, bs._focal_std]
    sizes = [f._cache_size() for f in fns]
    res12 = bs.bootstrap_from_features(feats, [(W, H)] * 2, dataclasses.replace(cfg, n_init=12))
    assert res12.status == bs.Status.OK, res12.message
    assert res12.state.central_from_world.wxyz_xyz.shape[0] == 12
    assert [f._cache_size() for f in fns] == sizes, (res8.diagnostics["jit_shapes"],
                                                     res12.diagnostics["jit_shapes"])
    f_err, r_err, c_err = evaluate(res12, gt)
    assert np.all(f_err < 0.01) and np.all(r_err < 0.5) and np.all(c_err < 0.01)


@pytest.mark.slow
def test_refine_observations_reaches_the_joint_ba(monkeypatch):
    """``refine_observations`` hands the joint BA's observations and the images to
    `features.refine_to_anchor` and solves with what it returns: a fake that moves every
    non-central observation 1 px right changes the joint BA's focal lengths against the
    same run without refinement, and `refine_to_anchor`'s count reaches the diagnostics."""
    feats, gt = make_rig_tracks(noise=0.0)
    images = [[np.zeros((H, W), np.uint8)] * 8 for _ in range(3)]
    off = bs.bootstrap_from_features(feats, [(W, H)] * 3,
                                     bs.BootstrapConfig(refine_observations=False), images=images)
    seen = {}

    def fake(gray, point, cam, frame, uv, **kw):
        seen.update(n=len(point), cams=set(np.unique(cam).tolist()), images=set(gray))
        moved = np.asarray(cam) != gt["mid"]
        return np.asarray(uv, np.float32) + np.where(moved, 1.0, 0.0)[:, None] * [1, 0], moved

    monkeypatch.setattr(ft, "refine_to_anchor", fake)
    cfg = bs.BootstrapConfig(refine_observations=True)
    res = bs.bootstrap_from_features(feats, [(W, H)] * 3, cfg, images=images)
    assert res.status == off.status == bs.Status.OK, (res.message, off.message)
    assert seen["cams"] == {0, 1, 2} and seen["images"] == {(k, t) for k in range(3)
                                                            for t in range(8)}
    assert 0 < res.diagnostics["refined_observations"] < seen["n"]
    assert "refined_observations" not in off.diagnostics
    f_on, f_off = np.asarray(res.state.rig.focal), np.asarray(off.state.rig.focal)
    assert np.abs(f_on / f_off - 1)[[k for k in range(3) if k != gt["mid"]]].max() > 1e-3


def _lateral_camera_tracks(seed=0):
    """A camera looking along +z and sliding 1 m per frame along +x over three frames,
    past points 10-20 m away: 300 true points seen in all three frames, and 60 false
    matches seen only in frames 0 and 2, each the same keypoint descriptor at the image of
    a point X in frame 0 and of 1.3 X (same ray of frame 0, another depth) in frame 2.

    A false match built so lies on its epipolar line (repeated texture along the motion
    direction makes such matches); two views cannot tell it from a real point. Returns
    ``(feats [3], cam_from_world [3, 3, 4], focal, true points [300, 3], the false
    matches' two-view points 1.3 X [60, 3])``.
    """
    rng = np.random.default_rng(seed)
    f = 200.0
    true = np.stack([rng.uniform(-5, 7, 300), rng.uniform(-5, 5, 300),
                     rng.uniform(10, 20, 300)], -1)
    false0 = np.stack([rng.uniform(-4, 6, 60), rng.uniform(-4, 4, 60),
                       rng.uniform(10, 14, 60)], -1)
    cfw = np.stack([np.c_[np.eye(3), [-float(t), 0.0, 0.0]] for t in range(3)])

    def project(X, t):
        pc = X @ cfw[t][:, :3].T + cfw[t][:, 3]
        return f * pc[:, :2] / pc[:, 2:] + np.array([W / 2, H / 2])

    d_true = rng.normal(size=(300, 128))
    d_false = rng.normal(size=(60, 128))
    feats = []
    for t in range(3):
        uv, d = [project(true, t)], [d_true]
        if t != 1:
            uv.append(project(false0 if t == 0 else 1.3 * false0, t))
            d.append(d_false)
        uv, d = np.concatenate(uv), np.concatenate(d)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        feats.append(ft.Features(uv.astype(np.float32), d.astype(np.float32), "sift", (W, H)))
    return feats, cfw, f, true, 1.3 * false0


@pytest.mark.parametrize("min_views", [2, 3])
def test_own_tracks_need_min_new_point_views_to_become_points(min_views):
    feats, cfw, f, true, false_far = _lateral_camera_tracks()
    for t, fe in enumerate(feats):  # the false matches really are in the image
        assert np.all((fe.uv > 0) & (fe.uv < [W, H])), t
    cfg = bs.BootstrapConfig(min_new_point_views=min_views)
    pid = [np.full(len(fe), -1, np.int64) for fe in feats]
    new, (o_p, o_t, _) = bs._camera_points(feats, pid, cfw, f, W, H, np.zeros((0, 3)), cfg, 0)
    from_false = np.array([pid[0][300 + i] >= 0 for i in range(60)])
    from_true = np.array([pid[0][i] >= 0 for i in range(300)])
    # Every true point is triangulated from its three views, where it is.
    assert from_true.all()
    np.testing.assert_allclose(new[pid[0][:300]], true, atol=1e-3)
    if min_views == 2:
        # The false matches pass every 2-view check (epipolar, parallax, reprojection) and
        # become points at the wrong depth, 1.3 X.
        assert from_false.mean() > 0.9
        got = new[[pid[0][300 + i] for i in range(60) if from_false[i]]]
        np.testing.assert_allclose(got, false_far[from_false], atol=1e-3)
    else:
        assert not from_false.any()
        assert len(new) == 300 and len(o_p) == 900 and set(np.bincount(o_t)) == {300}


def test_growing_bootstrap_loosens_the_focal_gate_only_on_its_last_try(monkeypatch):
    """`bootstrap_growing` with ``last_try_focal_factor``: every try but the one with the
    last frames uses ``max_focal_std``; the last uses it x factor, and a result that passes
    only that looser gate names its cameras in ``diagnostics["loose_focal_gate"]``."""
    std = [0.001, 0.004]  # camera b: above 0.3 %, within 3 x 0.3 %
    calls = []

    def fake(images, config, names=None):
        calls.append((config.n_init, config.max_focal_std))
        ok = max(std) <= config.max_focal_std
        return bs.BootstrapResult(bs.Status.OK if ok else bs.Status.NEED_MORE_FRAMES, None,
                                  None, "" if ok else "wait", {"focal_std_rel": list(std)})

    monkeypatch.setattr(bs, "bootstrap", fake)
    images = [[None] * 24, [None] * 24]
    cfg = bs.BootstrapConfig(n_init=8, max_focal_std=0.003)
    res = bs.bootstrap_growing(images, cfg, ["a", "b"], last_try_focal_factor=3.0)
    assert res.status == bs.Status.OK
    assert [n for n, _ in calls] == [8, 12, 16, 20, 24]
    np.testing.assert_allclose([g for _, g in calls], [0.003] * 4 + [0.009])
    assert res.diagnostics["loose_focal_gate"] == {"b": 0.004}
    calls.clear()
    res = bs.bootstrap_growing(images, cfg, ["a", "b"])
    assert res.status == bs.Status.NEED_MORE_FRAMES and "loose_focal_gate" not in res.diagnostics
    assert [g for _, g in calls] == [0.003] * 5
