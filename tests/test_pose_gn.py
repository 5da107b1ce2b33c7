"""Tests of the Gauss–Newton photometric pose refinement (tiny synthetic scenes, 48x32)."""

import dataclasses

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from jaxrig import optimize as opt
from jaxrig import pose_gn
from tests.test_optimize import CENTRAL, K, _gaussians, _state

CONFIG = opt.OptimConfig(lod_factors=(2, 1))


def _perturbed(st, slot, central_delta, rel_delta=None):
    p = dict(st.params)
    p["central_delta"] = p["central_delta"].at[slot].set(jnp.asarray(central_delta, jnp.float32))
    if rel_delta is not None:
        p["rel_delta"] = jnp.asarray(rel_delta, jnp.float32)
    return dataclasses.replace(st, params=p)


def _huber_cost(params, st, slot, level, k_huber):
    """The robust cost written with `render_keyframe` and autodiff (independent of the
    module's forward differences); the scale is held fixed as the module holds it."""
    n = int(st.config.lod_factors[level])
    rgb, _ = opt.render_keyframe(params, st.alive, st.keyframes, slot, level, st.config)
    r = rgb - opt._gt_at_level(st.keyframes, slot, n)
    thr = jax.lax.stop_gradient(k_huber * (1.4826 * jnp.median(jnp.abs(r)) + 1e-6))
    a = jnp.abs(r)
    return jnp.sum(jnp.where(a <= thr, 0.5 * r * r, thr * (a - 0.5 * thr)))


def test_normal_equations_gradient_matches_autodiff_of_the_robust_cost():
    g = _gaussians(400, seed=3)
    st = _state(g, g, config=CONFIG)
    rel = np.zeros((K, 6), np.float32)
    rel[0] = [0.01, -0.02, 0.0, 0.003, 0.0, -0.002]
    st = _perturbed(st, 1, [0.02, 0.01, -0.03, 0.004, -0.003, 0.002], rel)
    cfg = pose_gn.GNConfig(rel=True)
    (cost, hmat, grad), m = pose_gn.normal_equations(st, opt.Batch(jnp.int32(1), 1), cfg)
    assert int(m["overflow"]) == 0 and int(m["visible_overflow"]) == 0
    auto = jax.grad(_huber_cost)(st.params, st, 1, 1, cfg.huber)
    want_c = np.asarray(auto["central_delta"][1])
    want_r = np.array(auto["rel_delta"])
    want_r[CENTRAL] = 0.0
    np.testing.assert_allclose(float(cost), float(_huber_cost(st.params, st, 1, 1, cfg.huber)),
                               rtol=1e-4)
    got = np.asarray(grad)
    scale = np.abs(np.r_[want_c, want_r.ravel()]).max()
    np.testing.assert_allclose(got[:6], want_c, atol=0.05 * scale)
    np.testing.assert_allclose(got[6:].reshape(K, 6), want_r, atol=0.05 * scale)
    h = np.asarray(hmat)
    np.testing.assert_allclose(h, h.T, atol=1e-3 * np.abs(h).max())
    assert np.all(np.linalg.eigvalsh(h[:6, :6]) > 0)  # the central pose is observed
    assert np.all(h[6 + 6 * CENTRAL: 12 + 6 * CENTRAL] == 0)  # the central camera has no rho


def _pose_error(st, slot, truth7):
    est = jaxlie.SE3(opt.camera_poses(st.params, st.keyframes, slot)[CENTRAL])
    d = (est @ jaxlie.SE3(truth7).inverse()).log()
    return float(np.linalg.norm(d[:3])), float(np.rad2deg(np.linalg.norm(d[3:])))


def test_refine_pose_recovers_a_perturbed_central_pose_and_rig_offset():
    g = _gaussians(400, seed=3)
    st = _state(g, g, config=CONFIG)
    truth = [np.asarray(opt.camera_poses(st.params, st.keyframes, s)) for s in (0, 1)]
    rel = np.zeros((K, 6), np.float32)
    rel[2] = [0.03, 0.0, -0.02, 0.0, 0.006, 0.0]
    st = _perturbed(st, 1, [0.05, -0.03, 0.04, 0.008, -0.006, 0.01], rel)
    t0, r0 = _pose_error(st, 1, truth[1][CENTRAL])
    gn = pose_gn.init_gn_state(K)
    out, gn, info = pose_gn.refine_pose(st, gn, 1, 1, pose_gn.GNConfig(iters=6, rel=True))
    t1, r1 = _pose_error(out, 1, truth[1][CENTRAL])
    assert info["cost_after"] < 0.1 * info["cost_before"]
    assert t1 < 0.1 * t0 and r1 < 0.1 * r0, (t0, t1, r0, r1)
    rho = np.asarray(out.params["rel_delta"])
    assert np.abs(rho[2]).max() < 0.1 * np.abs(rel[2]).max()
    assert np.all(rho[CENTRAL] == 0)
    # only the refined keyframe and rho moved; the Gaussians did not
    np.testing.assert_array_equal(out.params["central_delta"][0], st.params["central_delta"][0])
    np.testing.assert_array_equal(out.params["means"], st.params["means"])
    # the prior now holds the information of camera 2's rho, none for the central camera
    info_rel = np.asarray(gn.rel_information)
    assert np.all(np.linalg.eigvalsh(info_rel[2]) > 0) and np.all(info_rel[CENTRAL] == 0)


def test_refine_pose_without_rel_keeps_every_rig_offset():
    g = _gaussians(400, seed=3)
    st = _state(g, g, config=CONFIG)
    rel = np.zeros((K, 6), np.float32)
    rel[0] = [0.01, 0.0, 0.0, 0.0, 0.002, 0.0]
    st = _perturbed(st, 0, [0.02, 0.0, 0.0, 0.0, 0.004, 0.0], rel)
    out, _, _ = pose_gn.refine_pose(st, pose_gn.init_gn_state(K), 0, 1,
                                    pose_gn.GNConfig(iters=2))
    np.testing.assert_array_equal(out.params["rel_delta"], st.params["rel_delta"])
