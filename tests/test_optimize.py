"""Tests of the joint optimisation step on tiny synthetic Gaussian scenes (48x32)."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from skimage.metrics import structural_similarity

from jaxrig import metrics
from jaxrig import optimize as opt
from jaxrig.gaussians import Gaussians
from jaxrig.render import render, render_rig, visible_bucket

W, H, K, CENTRAL = 48, 32, 3, 1
C0, C1 = 0.28209479177387814, 0.4886025119029199


def _se3(rot_y_deg=0.0, t=(0.0, 0.0, 0.0), rot_x_deg=0.0):
    r = jaxlie.SO3.from_y_radians(np.deg2rad(rot_y_deg)) @ jaxlie.SO3.from_x_radians(
        np.deg2rad(rot_x_deg))
    return jaxlie.SE3.from_rotation_and_translation(r, jnp.asarray(t, jnp.float32))


def _rig():
    """3 cameras: central looking +z, the others yawed by ±12° and shifted by ±0.2 m."""
    rel = [_se3(12.0, (0.2, 0.0, 0.0)), _se3(), _se3(-12.0, (-0.2, 0.0, 0.0))]
    return jnp.stack([r.wxyz_xyz for r in rel])


def _gaussians(n=300, seed=0, sh_degree=0, capacity=None):
    rng = np.random.default_rng(seed)
    cap = capacity or n
    means = np.zeros((cap, 3), np.float32)
    means[:n] = np.stack(
        [rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(4, 8, n)], -1)
    g = Gaussians.empty(cap, sh_degree)
    sh = np.zeros(g.sh.shape, np.float32)
    sh[:n, 0] = rng.uniform(-1.5, 1.5, (n, 3))
    if sh_degree > 0:
        sh[:n, 1:] = rng.normal(0, 1.0, (n, sh.shape[1] - 1, 3))
    alive = np.arange(cap) < n
    return Gaussians(
        means=jnp.asarray(means),
        log_scales=jnp.full((cap, 3), np.log(0.15), jnp.float32),
        quats=g.quats,
        opacity_logits=jnp.full((cap,), 1.0, jnp.float32),
        sh=jnp.asarray(sh),
        alive=jnp.asarray(alive),
    )


def _intrinsics():
    return jnp.tile(jnp.array([[40.0, 40.0, W / 2, H / 2]], jnp.float32), (K, 1))


def _central_poses(num):
    return [_se3(3.0 * t, (0.3 * t, 0.0, -0.2 * t)).wxyz_xyz for t in range(num)]


def _gt_images(g, central7, rel7):
    cams = jnp.stack([(jaxlie.SE3(r) @ jaxlie.SE3(central7)).wxyz_xyz for r in rel7])
    res = render_rig(g, jaxlie.SE3(cams), _intrinsics(), W, H)
    return np.asarray(jnp.clip(res.rgb, 0, 1))


def _state(g_true, g_init, num_kf=2, capacity=4, config=opt.OptimConfig(lod_factors=(2, 1))):
    rel = _rig()
    st = opt.init_state(g_init, capacity, (K, H, W), rel, _intrinsics(), CENTRAL, config)
    for t, c in enumerate(_central_poses(num_kf)):
        st = opt.add_keyframe(st, t, _gt_images(g_true, c, rel), c)
    return st


def test_dssim_equals_skimage():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1).astype(np.float32)
    _, smap = structural_similarity(a, b, channel_axis=-1, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, data_range=1.0, full=True)
    np.testing.assert_allclose(float(opt.dssim(a, b)), 1.0 - smap.mean(), atol=1e-5)
    l1 = np.abs(a - b).mean()
    np.testing.assert_allclose(float(opt.photometric_loss(a, b)),
                               0.8 * l1 + 0.2 * (1.0 - smap.mean()), atol=1e-5)


def test_dssim_gradient_matches_autodiff_of_reference_ssim():
    """The hand-written blur VJP against plain autodiff of `jaxrig.metrics.ssim_map`."""
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.uniform(0, 1, (2, 17, 23, 3)), jnp.float32)
    b = jnp.asarray(rng.uniform(0, 1, (2, 17, 23, 3)), jnp.float32)
    wts = jnp.asarray([0.3, 1.7], jnp.float32)

    def ref(x):
        return jnp.sum(wts * (1.0 - jnp.mean(metrics.ssim_map(x, b), axis=(-3, -2, -1))))

    got = jax.jit(jax.grad(lambda x: jnp.sum(wts * opt.dssim(x, b))))(a)
    want = jax.jit(jax.grad(ref))(a)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-7)


# Module-level jitted gradients, so that tests with the same shapes share one compile
# (a fwd+bwd render compile is most of this file's run time; a closure per test would
# compile again for every test).
@functools.partial(jax.jit, static_argnums=(4, 5))
def _loss_grad(params, alive, keyframes, slot, level, config):
    return jax.grad(lambda p: opt._loss(p, alive, keyframes, slot, level, config)[0])(params)


def _grads(st, slot=0, level=1):
    return _loss_grad(st.params, st.alive, st.keyframes, jnp.asarray(slot), level, st.config)


@jax.jit
def _render_pose_grad(gaussians, cams, intrinsics, gt):
    """d mean photometric loss / d render's left pose delta ``[K, 6]`` (the FD-tested one)."""
    def via_render(d):
        res = render_rig(gaussians, jaxlie.SE3(cams), intrinsics, W, H, pose_delta=d)
        return jnp.mean(opt.photometric_loss(res.rgb, gt))

    return jax.grad(via_render)(jnp.zeros((cams.shape[0], 6)))


def test_camera_gradients_reach_cam_from_central_only():
    g = _gaussians()
    g_init = dataclasses.replace(g, means=g.means + 0.02)
    st = _state(g, g_init)
    gr = _grads(st, slot=0)
    # parameters: one central delta per keyframe slot, one relative delta per camera;
    # there is no per-timestep pose of a non-central camera to receive a gradient.
    cam_keys = {k: v.shape for k, v in st.params.items() if k not in opt.GAUSSIAN_KEYS}
    assert cam_keys == {"central_delta": (4, 6), "rel_delta": (K, 6), "exposure": (4, K, 3, 4)}
    rel = np.asarray(gr["rel_delta"])
    assert np.all(np.abs(rel[[0, 2]]).max(axis=1) > 0)  # non-central cameras
    assert np.all(rel[CENTRAL] == 0)  # the central camera has no relative transform
    cen = np.asarray(gr["central_delta"])
    assert np.abs(cen[0]).max() > 0 and np.all(cen[1:] == 0)  # only the batch's keyframe
    # Oracle: a left delta on cam_from_central_k is a left delta on that camera's
    # cam_from_world, so its gradient equals render's own pose_delta gradient.
    cams = opt.camera_poses(st.params, st.keyframes, 0)
    gt = st.keyframes.images[0].astype(jnp.float32) / 255.0
    ref = np.asarray(_render_pose_grad(st.gaussians(), cams, _intrinsics(), gt))
    np.testing.assert_allclose(rel[[0, 2]], ref[[0, 2]], rtol=2e-3, atol=1e-6)


# slow: 56 s of a cold CI run (its own sh_degree=1 compiles); the default config and job
# use sh_degree 0, and the default run is at the 20-minute CI limit
@pytest.mark.slow
def test_sh_detached_from_camera_update():
    g = _gaussians(sh_degree=1)
    g_init = dataclasses.replace(g, means=g.means + 0.02, sh=g.sh * 0.8)
    st = _state(g, g_init)
    gr = _grads(st, slot=0)
    cams = opt.camera_poses(st.params, st.keyframes, 0)
    gt = st.keyframes.images[0].astype(jnp.float32) / 255.0
    gi = st.gaussians()

    # Oracle 1 (camera path): each camera renders degree-0 Gaussians whose colour was
    # evaluated in NumPy at that camera's (constant) centre: camera gradients that do
    # not flow through SH at all.
    def baked_np(pose7):
        campos = np.asarray(jaxlie.SE3(pose7).inverse().translation(), np.float64)
        d = np.asarray(gi.means, np.float64) - campos[None]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        sh = np.asarray(gi.sh, np.float64)
        rgb = C0 * sh[:, 0] - C1 * d[:, 1:2] * sh[:, 1] + C1 * d[:, 2:3] * sh[:, 2] \
            - C1 * d[:, 0:1] * sh[:, 3]
        rgb = np.maximum(rgb + 0.5, 0.0)
        return jnp.asarray(((rgb - 0.5) / C0)[:, None, :], jnp.float32)

    baked = [baked_np(cams[k]) for k in range(K)]

    def camera_path(rel_delta):
        p = dict(st.params, rel_delta=rel_delta)
        poses = opt.camera_poses(p, st.keyframes, 0)
        loss = 0.0
        for k in range(K):
            gk = Gaussians(gi.means, gi.log_scales, gi.quats, gi.opacity_logits, baked[k],
                           gi.alive)
            res = render(gk, jaxlie.SE3(poses[k]), _intrinsics()[k], W, H)
            loss = loss + opt.photometric_loss(res.rgb, gt[k]) / K
        return loss

    ref_cam = np.asarray(jax.jit(jax.grad(camera_path))(st.params["rel_delta"]))
    np.testing.assert_allclose(np.asarray(gr["rel_delta"]), ref_cam, rtol=2e-3, atol=1e-6)

    # The plain (non-detached) camera gradient differs: the test above is sensitive.
    def plain(rel_delta):
        p = dict(st.params, rel_delta=rel_delta)
        poses = opt.camera_poses(p, st.keyframes, 0)
        res = render_rig(gi, jaxlie.SE3(poses), _intrinsics(), W, H)
        return jnp.mean(opt.photometric_loss(res.rgb, gt))

    ref_plain = np.asarray(jax.jit(jax.grad(plain))(st.params["rel_delta"]))
    agree = np.abs(np.asarray(gr["rel_delta"]) - ref_cam).max()
    assert np.abs(ref_plain - ref_cam).max() > 10 * agree

    # Oracle 2 (Gaussian path): SH gradients are those of the plain loss with cameras
    # held fixed; the camera path adds nothing to them.
    def sh_plain(sh_dc, sh_rest):
        gg = dataclasses.replace(gi, sh=jnp.concatenate([sh_dc, sh_rest], 1))
        res = render_rig(gg, jaxlie.SE3(cams), _intrinsics(), W, H)
        return jnp.mean(opt.photometric_loss(res.rgb, gt))

    dc, rest = jax.jit(jax.grad(sh_plain, argnums=(0, 1)))(st.params["sh_dc"], st.params["sh_rest"])
    np.testing.assert_allclose(np.asarray(gr["sh_dc"]), np.asarray(dc), rtol=2e-3, atol=1e-7)
    np.testing.assert_allclose(np.asarray(gr["sh_rest"]), np.asarray(rest), rtol=2e-3,
                               atol=1e-7)
    # and the camera path's own SH gradient is exactly zero
    # (the camera path's own SH gradient is zero by construction: its colours are
    # constants, so there is no SH input to differentiate.)


# One jitted step and one config shared by the step tests (each new static config or
# shape costs a full compile of the step, which dominates this file's run time).
STEP_CONFIG = opt.OptimConfig(lod_factors=(2, 1), lr_means=1e-3, lr_sh_dc=2e-2, prune_every=2,
                              exposure=True)
STEP = jax.jit(opt.optimize_step)
CAP = 256  # Gaussian capacity of the step tests


def test_second_step_same_bucket_does_not_recompile():
    g = _gaussians(n=250, capacity=CAP)
    st = _state(g, dataclasses.replace(g, means=g.means + 0.02), config=STEP_CONFIG)
    st, _ = STEP(st, opt.Batch(jnp.asarray(0, jnp.int32), 1))
    size = STEP._cache_size()
    st, _ = STEP(st, opt.Batch(jnp.asarray(1, jnp.int32), 1))  # other keyframe, same level
    st, _ = STEP(st, opt.Batch(jnp.asarray(0, jnp.int32), 1))
    assert STEP._cache_size() == size
    st, _ = STEP(st, opt.Batch(jnp.asarray(1, jnp.int32), 0))  # new level: one new compile
    st, _ = STEP(st, opt.Batch(jnp.asarray(0, jnp.int32), 0))
    assert STEP._cache_size() == size + 1


def test_step_compiled_for_one_rig_serves_another_central_camera():
    """The pipeline compiles the step before the bootstrap picks the central camera and
    the rig (a placeholder state of the same shapes): the step depends on neither."""
    g = _gaussians(n=250, capacity=CAP)
    st = _state(g, dataclasses.replace(g, means=g.means + 0.02), config=STEP_CONFIG)
    batch = opt.Batch(jnp.asarray(0, jnp.int32), 1)
    STEP(st, batch)
    size = STEP._cache_size()
    other_central = (CENTRAL + 1) % K
    rel = np.tile(np.float32([[1, 0, 0, 0, 0, 0, 0]]), (K, 1))
    rel[CENTRAL] = np.asarray(_se3(5.0, (0.1, 0.0, 0.0)).wxyz_xyz)
    other = opt.init_state(g, st.keyframes.capacity, (K, H, W), jnp.asarray(rel),
                           _intrinsics() * 1.1, other_central, STEP_CONFIG)
    other = opt.add_keyframe(other, 0, np.asarray(st.keyframes.images[0]),
                             st.keyframes.central_from_world[0])
    _, m = STEP(other, batch)
    assert STEP._cache_size() == size and np.isfinite(float(m["loss"]))


def test_jit_step_equals_the_plain_jit_and_keeps_the_callers_keyframes():
    """`JitStep` runs the same step as ``jax.jit(optimize_step)`` (bit-identical state
    and metrics over two steps) while its compiled outputs hold no keyframe buffer: the
    returned state's keyframes are the caller's own arrays, not copies."""
    g = _gaussians(n=250, capacity=CAP)
    st0 = _state(g, dataclasses.replace(g, means=g.means + 0.02), config=STEP_CONFIG)
    step = opt.JitStep()
    a, b = st0, st0
    for slot in (0, 1):
        batch = opt.Batch(jnp.asarray(slot, jnp.int32), 1)
        a, ma = STEP(a, batch)
        b, mb = step(b, batch)
        assert b.keyframes is st0.keyframes
        for x, y in zip(jax.tree.leaves((a, ma)), jax.tree.leaves((b, mb)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    out_shapes = jax.tree.leaves(step.lower(st0, batch).out_info)
    assert all(s.dtype != jnp.uint8 for s in out_shapes)  # no images among the outputs
    assert step._cache_size() == 1


def test_lr_scale_multiplies_every_update_and_refine_decays_it():
    """``Batch.lr_scale`` multiplies the rates after Adam, so a step's parameter change
    is exactly that multiple of the unscaled step's (same gradients, same Adam state);
    it is traced (a schedule does not recompile). `refine_schedule` goes from 1 to
    ``final`` over the refinement; `refine` with it is the plain loop of scaled steps,
    step ``i`` at ``schedule(start + i)``."""
    g = _gaussians(n=250, capacity=CAP)
    st0 = _state(g, dataclasses.replace(g, means=g.means + 0.02), config=STEP_CONFIG)
    slot = jnp.asarray(0, jnp.int32)
    plain, _ = STEP(st0, opt.Batch(slot, 1))  # maybe compiled by an earlier test
    size = STEP._cache_size()
    full, _ = STEP(st0, opt.Batch(slot, 1, lr_scale=jnp.float32(1.0)))
    for k in st0.params:
        np.testing.assert_array_equal(np.asarray(plain.params[k]), np.asarray(full.params[k]))
    for s in (0.25, 0.0):
        part, _ = STEP(st0, opt.Batch(slot, 1, lr_scale=jnp.float32(s)))
        for k in st0.params:
            d_full = np.asarray(full.params[k]) - np.asarray(st0.params[k])
            d_part = np.asarray(part.params[k]) - np.asarray(st0.params[k])
            np.testing.assert_allclose(d_part, s * d_full, rtol=1e-5, atol=1e-6, err_msg=k)
        for a, b in zip(jax.tree.leaves(part.opt_state), jax.tree.leaves(full.opt_state),
                        strict=True):  # the moments do not depend on the rate
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert STEP._cache_size() == size + 1  # all scaled batches share one compile

    sched = opt.refine_schedule(100, 0.01)
    np.testing.assert_allclose([float(sched(0)), float(sched(50)), float(sched(100))],
                               [1.0, 0.1, 0.01], rtol=1e-5)
    with pytest.raises(ValueError, match="final"):
        opt.refine_schedule(10, 0.0)
    key = jax.random.PRNGKey(4)
    sched = opt.refine_schedule(6, 0.1)
    for num, start in ((6, 0), (2, 4)):  # a whole refinement; the tail of one
        out, _ = opt.refine(STEP, st0, num, key, level=1, lr_schedule=sched, start=start)
        ref = st0
        for i, s in enumerate(np.asarray(jax.random.choice(key, jnp.asarray([0, 1]), (num,)))):
            ref, _ = STEP(ref, opt.Batch(jnp.asarray(s, jnp.int32), 1,
                                         lr_scale=jnp.float32(sched(start + i))))
        for k in st0.params:
            np.testing.assert_allclose(np.asarray(out.params[k]), np.asarray(ref.params[k]),
                                       rtol=1e-6, atol=1e-7, err_msg=k)


def test_pose_lr_decay_scales_each_keyframes_pose_update_by_its_own_steps():
    """`OptimConfig.pose_lr_tau`: slot ``s``'s central-pose update is the constant-rate
    update times ``1 / (1 + n_s / tau)``, ``n_s`` = `OptimState.keyframe_steps` (the
    steps that slot has had); ``rel_lr_tau``: the ``cam_from_central`` update times
    ``1 / (1 + step / tau)``. Every other parameter and the Adam moments are as with
    constant rates; the counter counts steps per slot and `add_keyframe` resets it."""
    g = _gaussians(n=250, capacity=CAP)
    st = _state(g, dataclasses.replace(g, means=g.means + 0.02), config=STEP_CONFIG)
    for s_ in (1, 0, 0):  # slot 1 keeps Adam momentum, so slot 0's step moves both
        st, _ = STEP(st, opt.Batch(jnp.asarray(s_, jnp.int32), 1))
    np.testing.assert_array_equal(np.asarray(st.keyframe_steps), [2, 1, 0, 0])
    slot = jnp.asarray(0, jnp.int32)
    full, _ = STEP(st, opt.Batch(slot, 1))
    decayed = dataclasses.replace(
        st, config=dataclasses.replace(STEP_CONFIG, pose_lr_tau=2.0, rel_lr_tau=6.0))
    part, _ = STEP(decayed, opt.Batch(slot, 1))
    pose_scale = 1.0 / (1.0 + np.array([2.0, 1.0, 0.0, 0.0]) / 2.0)
    for k in st.params:
        d_full = np.asarray(full.params[k]) - np.asarray(st.params[k])
        d_part = np.asarray(part.params[k]) - np.asarray(st.params[k])
        want = d_full
        if k == "central_delta":
            want = pose_scale[:, None] * d_full
        elif k == "rel_delta":
            want = d_full / (1.0 + 3.0 / 6.0)
        np.testing.assert_allclose(d_part, want, rtol=1e-5, atol=1e-9, err_msg=k)
    assert np.abs(np.asarray(full.params["central_delta"][1] - st.params["central_delta"][1])
                  ).max() > 0  # the momentum of a slot not drawn is scaled too
    for a, b in zip(jax.tree.leaves(part.opt_state), jax.tree.leaves(full.opt_state),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(part.keyframe_steps), [3, 1, 0, 0])
    again = opt.add_keyframe(part, 0, np.asarray(part.keyframes.images[0]),
                             part.keyframes.central_from_world[0])
    np.testing.assert_array_equal(np.asarray(again.keyframe_steps), [0, 1, 0, 0])


def test_loss_decreases_on_tiny_scene():
    g = _gaussians(n=250, capacity=CAP)
    rng = np.random.default_rng(3)
    g_init = dataclasses.replace(
        g,
        means=g.means + jnp.asarray(rng.normal(0, 0.05, g.means.shape), jnp.float32),
        sh=g.sh + jnp.asarray(rng.normal(0, 0.3, g.sh.shape), jnp.float32),
        opacity_logits=g.opacity_logits - 1.0,
    )
    st = _state(g, g_init, config=STEP_CONFIG)
    losses = []
    for i in range(40):
        st, m = STEP(st, opt.Batch(jnp.asarray(i % 2, jnp.int32), 1))
        losses.append(float(m["loss"]))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-4:]) < 0.6 * np.mean(losses[:2]), losses


def test_pruning_at_cadence_and_exposure_gradient():
    g = _gaussians(n=200, capacity=CAP)
    faint = g.opacity_logits.at[:20].set(-9.0)  # opacity ~1e-4 < 5e-3
    g_init = dataclasses.replace(g, opacity_logits=faint)
    st = _state(g, g_init, config=STEP_CONFIG)
    st1, m1 = STEP(st, opt.Batch(jnp.asarray(0, jnp.int32), 1))
    assert int(m1["pruned"]) == 0 and int(m1["num_alive"]) == 200  # not at the cadence
    st2, m2 = STEP(st1, opt.Batch(jnp.asarray(0, jnp.int32), 1))
    assert int(m2["pruned"]) == 20 and not np.any(np.asarray(st2.alive[:20]))
    ex0 = np.asarray(st.params["exposure"])
    ex2 = np.asarray(st2.params["exposure"])
    assert np.abs(ex2[0] - ex0[0]).max() > 0  # trained keyframe's exposure moved
    assert np.all(ex2[1] == ex0[1])  # the other keyframe's did not


@pytest.mark.slow
def test_capacity_step_is_exact_and_grows_on_overflow():
    g = _gaussians(n=250, capacity=CAP)
    st = _state(g, g, config=STEP_CONFIG)
    caps = {1: 64}  # deliberately too small: the step must grow it and redo
    need = int(jax.jit(opt.keyframe_intersections, static_argnums=2)(st, jnp.asarray(0), 1))
    assert need > 64
    st2, m = opt.capacity_step(STEP, st, 0, 1, caps)
    assert int(m["overflow"]) == 0 and int(m["num_intersections"]) == need
    assert caps[1] == opt.intersection_bucket(need, 2.0) >= need
    ref, m_ref = STEP(st, opt.Batch(jnp.asarray(0, jnp.int32), 1))  # default capacity: exact
    assert int(m_ref["overflow"]) == 0
    np.testing.assert_allclose(float(m["loss"]), float(m_ref["loss"]), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(st2.params["means"]), np.asarray(ref.params["means"]),
                               rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_set_gaussians_grows_and_resets_moments():
    g = _gaussians(n=100, capacity=128)
    st = _state(g, g)
    step = jax.jit(opt.optimize_step)
    st, _ = step(st, opt.Batch(jnp.asarray(0, jnp.int32), 1))
    big = _gaussians(n=150, capacity=256, seed=0)
    big = dataclasses.replace(big, means=big.means.at[:100].set(st.params["means"][:100]))
    st2 = opt.set_gaussians(st, big)
    mu = st2.opt_state[0].mu["means"]
    assert mu.shape == (256, 3)
    np.testing.assert_array_equal(np.asarray(mu[:100]),
                                  np.asarray(st.opt_state[0].mu["means"][:100]))
    assert np.all(np.asarray(mu[100:]) == 0)
    st3, m = step(st2, opt.Batch(jnp.asarray(0, jnp.int32), 1))
    assert np.isfinite(float(m["loss"])) and int(m["num_alive"]) == 150


@pytest.mark.parametrize("level", [0])
def test_lod_level_renders_downsampled(level):
    g = _gaussians()
    st = _state(g, g)
    fn = jax.jit(lambda p, a, kf: opt.render_keyframe(p, a, kf, 0, level, st.config)[0])
    rgb = fn(st.params, st.alive, st.keyframes)
    assert rgb.shape == (K, H // 2, W // 2, 3)
    # the coarse render of the true model is close to the box-downsampled ground truth
    gt = opt._gt_at_level(st.keyframes, 0, 2)
    assert float(jnp.mean(jnp.abs(jnp.clip(rgb, 0, 1) - gt))) < 0.1


@pytest.mark.slow
def test_capacity_step_visible_compaction_is_exact_and_grows():
    """`capacity_step(visible=...)`: a too-small ``max_visible`` bucket is grown and the
    step redone; the result equals the uncompacted step."""
    g = _gaussians(n=250, capacity=CAP)
    st = _state(g, g, config=STEP_CONFIG)
    need = int(jax.jit(opt.keyframe_visible, static_argnums=2)(st, jnp.asarray(0), 1))
    vis = {1: 64}  # deliberately too small
    assert need > 64
    caps = {}
    st2, m = opt.capacity_step(STEP, st, 0, 1, caps, visible=vis)
    assert int(m["visible_overflow"]) == 0 and int(m["num_visible"]) == need
    assert int(m["overflow"]) == 0 and int(m["truncated_pixels"]) == 0
    assert vis[1] == visible_bucket(need, 1.25)  # (render clamps it to the capacity N)
    ref, m_ref = opt.capacity_step(STEP, st, 0, 1, caps)
    np.testing.assert_allclose(float(m["loss"]), float(m_ref["loss"]), rtol=1e-6)
    for k in ("means", "log_scales", "opacity_logits", "sh_dc", "central_delta", "rel_delta"):
        np.testing.assert_allclose(np.asarray(st2.params[k]), np.asarray(ref.params[k]),
                                   rtol=1e-5, atol=1e-7, err_msg=k)


def _fake_step(need_pairs: int, need_visible: int, calls: list):
    """A stand-in for the jitted step with fixed per-camera needs: it reports what a
    render at the batch's buckets would (overflow counts, the full visible count, the
    pair count of the kept Gaussians only), and records every batch it ran."""

    def step(state, batch):
        calls.append((batch.max_intersections, batch.max_visible))
        mv = batch.max_visible
        v_over = max(need_visible - mv, 0) if mv is not None else 0
        pairs = need_pairs if v_over == 0 else need_pairs * mv // need_visible
        return state, {"num_intersections": pairs, "num_visible": need_visible,
                       "overflow": max(pairs - batch.max_intersections, 0),
                       "visible_overflow": v_over}

    return step


@pytest.mark.parametrize("short", ["pairs", "visible"])
def test_capacity_step_grows_both_buckets_together_when_both_are_near_full(short):
    """With ``grow_together``, the growth of one bucket also grows the other when the
    step used more than that fraction of it (one new bucket pair, not two in a row);
    without it only the short bucket grows. The returned step is the one at the final
    buckets, with no overflow."""
    need_p, need_v = 3000, 900
    for together, grown_other in ((None, False), (0.7, True), (0.95, False)):
        caps = {2: 2048 if short == "pairs" else 4096}  # 3000 / 4096 = 0.73 used
        vis = {2: 512 if short == "visible" else 1024}  # 900 / 1024 = 0.88 used
        calls = []
        _, m = opt.capacity_step(_fake_step(need_p, need_v, calls), None, 0, 2, caps, 1.25,
                                 visible=vis, grow_together=together)
        assert m["overflow"] == 0 and m["visible_overflow"] == 0
        assert calls[-1] == (caps[2], vis[2])
        if short == "pairs":
            assert caps[2] == opt.intersection_bucket(need_p, 1.25) == 4096
            assert vis[2] == (2048 if grown_other else 1024), together
        else:
            assert vis[2] == visible_bucket(need_v, 1.25) == 2048
            # the pair count of the truncated step (1706 of 4096) is not near full
            assert caps[2] == 4096, together
    # the visible bucket short and the pairs beyond the fraction: both grow at once
    caps, vis, calls = {2: 2048}, {2: 512}, []
    _, m = opt.capacity_step(_fake_step(1900, need_v, calls), None, 0, 2, caps, 1.25,
                             visible=vis, grow_together=0.5)
    assert (caps[2], vis[2]) == (4096, 2048) and calls == [(2048, 512), (4096, 2048)]


def test_central_delta_gradient_is_the_adjoint_sum_of_render_pose_gradients():
    """``cam_k = rel_k · exp(δ) · C = exp(Ad(rel_k) δ) · rel_k · C``, so the central delta's
    gradient is ``Σ_k Ad(rel_k)ᵀ ∂L/∂ε_k`` with ``ε_k`` render's own (FD-tested) left
    pose delta of camera k: the optimize-level pose path against the rasterizer's."""
    g = _gaussians()
    st = _state(g, dataclasses.replace(g, means=g.means + 0.02))
    gr = np.asarray(_grads(st, slot=1)["central_delta"][1])
    cams = opt.camera_poses(st.params, st.keyframes, 1)
    gt = opt._gt_at_level(st.keyframes, 1, 1)
    per_cam = np.asarray(_render_pose_grad(st.gaussians(), cams, _intrinsics(), gt))
    ref = sum(np.asarray(jaxlie.SE3(r).adjoint()).T @ per_cam[k]
              for k, r in enumerate(st.keyframes.cam_from_central))
    np.testing.assert_allclose(gr, ref, rtol=2e-3, atol=1e-6)
