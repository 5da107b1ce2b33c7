"""Metrics against independent oracles: evo (ATE/RPE/association), scikit-image (SSIM), numpy."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.core.trajectory import PoseTrajectory3D
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation
from skimage.metrics import structural_similarity

from jaxrig import metrics
from jaxrig.io.tum import TumTrajectory

# ------------------------------------------------------------------ trajectories


def _random_walk(rng, n, t0=0.0, dt=0.1):
    """A smooth-ish random trajectory: timestamps [n], positions [n,3], quats xyzw [n,4]."""
    t = t0 + dt * np.arange(n)
    pos = np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0)
    rotvec = np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0)
    q = Rotation.from_rotvec(rotvec).as_quat()  # xyzw
    return t, pos, q


def _perturb(rng, pos, q, sigma_t=0.05, sigma_r=0.02, sim=None):
    """Noisy copy, optionally expressed in another frame with scale (sim = (R, t, s))."""
    pos = pos + rng.normal(0, sigma_t, pos.shape)
    rot = Rotation.from_rotvec(rng.normal(0, sigma_r, pos.shape)) * Rotation.from_quat(q)
    if sim is not None:
        r, t, s = sim
        pos = s * pos @ r.T + t
        rot = Rotation.from_matrix(r) * rot
    return pos, rot.as_quat()


def _evo_traj(t, pos, q_xyzw):
    return PoseTrajectory3D(
        positions_xyz=pos, orientations_quat_wxyz=q_xyzw[:, [3, 0, 1, 2]], timestamps=t
    )


def _evo_numbers(ref, est, align, delta, max_diff=0.01):
    ref, est = evo_sync.associate_trajectories(ref, est, max_diff=max_diff)
    est = copy.deepcopy(est)
    if align != "none":
        est.align(ref, correct_scale=align == "sim3")
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out = {"n": ref.num_poses, "ate": ape.get_statistic(evo_metrics.StatisticsType.rmse)}
    for key, rel in [
        ("rpe_t", evo_metrics.PoseRelation.translation_part),
        ("rpe_r", evo_metrics.PoseRelation.rotation_angle_deg),
    ]:
        m = evo_metrics.RPE(rel, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
        m.process_data((ref, est))
        out[key] = m.get_statistic(evo_metrics.StatisticsType.rmse)
    return out


@pytest.mark.parametrize("align", ["none", "se3", "sim3"])
@pytest.mark.parametrize("delta", [1, 3])
@pytest.mark.parametrize("seed", [0, 1])
def test_ate_rpe_match_evo(align, delta, seed):
    rng = np.random.default_rng(seed)
    n = 40
    t, pos, q = _random_walk(rng, n)
    sim = (Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 2, 3), 1.7)
    epos, eq = _perturb(rng, pos, q, sim=sim)
    # Estimate timestamps jittered (within max_diff) and with missing rows.
    et = t + rng.uniform(-0.004, 0.004, n)
    keep = np.sort(rng.choice(n, size=n - 7, replace=False))
    et, epos, eq = et[keep], epos[keep], eq[keep]

    want = _evo_numbers(_evo_traj(t, pos, q), _evo_traj(et, epos, eq), align, delta)
    got = metrics.evaluate_trajectory(
        TumTrajectory(et, epos, eq), TumTrajectory(t, pos, q), align=align, delta=delta
    )
    assert got.n == want["n"] == n - 7
    np.testing.assert_allclose(got.ate_rmse, want["ate"], rtol=1e-6)
    np.testing.assert_allclose(got.rpe_trans_rmse, want["rpe_t"], rtol=1e-6)
    np.testing.assert_allclose(got.rpe_rot_rmse_deg, want["rpe_r"], rtol=1e-6)
    if align == "sim3":
        assert 1 / 1.7 * 0.9 < got.scale < 1 / 1.7 * 1.1
    else:
        assert got.scale == 1.0


def test_sim3_recovers_exact_similarity():
    rng = np.random.default_rng(3)
    t, pos, q = _random_walk(rng, 20)
    r = Rotation.random(random_state=3).as_matrix()
    epos, eq = _perturb(rng, pos, q, sigma_t=0.0, sigma_r=0.0, sim=(r, np.array([1.0, -2, 3]), 0.4))
    got = metrics.evaluate_trajectory(TumTrajectory(t, epos, eq), TumTrajectory(t, pos, q))
    assert got.ate_rmse < 1e-9 and got.rpe_trans_rmse < 1e-9 and got.rpe_rot_rmse_deg < 1e-5
    np.testing.assert_allclose(got.scale, 1 / 0.4, rtol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_association_matches_evo(seed):
    rng = np.random.default_rng(seed)
    n_ref, n_est = rng.integers(10, 30, 2)
    if seed == 0:
        n_est = n_ref  # equal lengths: evo starts from the second trajectory
    t_ref = np.sort(rng.uniform(0, 3, n_ref))
    t_est = np.sort(rng.uniform(0, 3, n_est))
    t_est[: n_est // 2] = t_ref[rng.choice(n_ref, n_est // 2, replace=False)] + 0.003
    t_est = np.unique(t_est)
    max_diff = 0.05
    zeros = lambda m: np.zeros((m, 3))
    quats = lambda m: np.tile([1.0, 0, 0, 0], (m, 1))
    ref = PoseTrajectory3D(zeros(len(t_ref)), quats(len(t_ref)), t_ref)
    est = PoseTrajectory3D(zeros(len(t_est)), quats(len(t_est)), t_est)
    ref_s, est_s = evo_sync.associate_trajectories(ref, est, max_diff=max_diff)
    ri, ei = metrics.associate(t_ref, t_est, max_diff=max_diff, min_matches=1)
    np.testing.assert_array_equal(t_ref[ri], ref_s.timestamps)
    np.testing.assert_array_equal(t_est[ei], est_s.timestamps)


def test_association_too_few_matches():
    t = np.arange(10) * 0.1
    with pytest.raises(metrics.AssociationError, match="only 2 matching"):
        metrics.associate(t, np.array([0.0, 0.1, 5.0, 6.0]))
    with pytest.raises(metrics.AssociationError):
        metrics.associate(t, t + 1.0)


def test_umeyama_degenerate_and_bad_mode():
    x = np.zeros((5, 3))
    with pytest.raises(ValueError, match="degenerate"):
        metrics.umeyama(x, x)
    with pytest.raises(ValueError, match="unknown alignment"):
        metrics.align_poses(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (3, 1, 1)), "sim4")


def test_rotation_angle_vs_scipy():
    rng = np.random.default_rng(0)
    rv = rng.normal(0, 1, (50, 3))
    rv[:10] *= 1e-7
    r = Rotation.from_rotvec(rv)
    got = metrics.rotation_angle_deg(r.as_matrix())
    np.testing.assert_allclose(got, np.degrees(r.magnitude()), rtol=1e-6, atol=1e-12)


# ------------------------------------------------------------------------ images


def _structured(h, w, rng):
    yy, xx = np.mgrid[0:h, 0:w]
    a = 0.5 + 0.5 * np.sin(xx / 2.0)[..., None] * np.cos(yy / 3.0)[..., None] * np.ones(3)
    a[h // 3 : h // 2, w // 4 : w // 2] = [1.0, 0.0, 0.2]  # a hard-edged box
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    b = np.roll(b, 1, axis=1)
    return a, b


@pytest.mark.parametrize("shape", [(11, 11, 3), (17, 23, 3), (32, 25, 1), (40, 31, 3)])
def test_ssim_matches_skimage(shape):
    rng = np.random.default_rng(sum(shape))
    cases = [
        (rng.uniform(0, 1, shape), rng.uniform(0, 1, shape)),
        _structured(shape[0], shape[1], rng),
    ]
    a, b = cases[1]
    cases[1] = (a[..., : shape[2]], b[..., : shape[2]])
    for a, b in cases:
        want = structural_similarity(
            a,
            b,
            channel_axis=-1,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            data_range=1.0,
        )
        got = metrics.ssim(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
        np.testing.assert_allclose(float(got), want, atol=1e-4)


def test_ssim_map_matches_skimage_full_and_data_range():
    rng = np.random.default_rng(5)
    a = rng.uniform(0, 255, (15, 19, 3))
    b = np.clip(a + rng.normal(0, 20, a.shape), 0, 255)
    want_mean, want_map = structural_similarity(
        a,
        b,
        channel_axis=-1,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=255.0,
        full=True,
    )
    got_map = metrics.ssim_map(jnp.asarray(a), jnp.asarray(b), data_range=255.0)
    np.testing.assert_allclose(np.asarray(got_map), want_map, atol=1e-4)
    got = metrics.ssim(jnp.asarray(a), jnp.asarray(b), data_range=255.0)
    np.testing.assert_allclose(float(got), want_mean, atol=1e-4)


def test_ssim_batched_jit_grad():
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.uniform(0, 1, (2, 3, 12, 13, 3)), jnp.float32)
    b = jnp.asarray(rng.uniform(0, 1, (2, 3, 12, 13, 3)), jnp.float32)
    batched = jax.jit(metrics.ssim)(a, b)
    assert batched.shape == (2, 3)
    np.testing.assert_allclose(float(batched[1, 2]), float(metrics.ssim(a[1, 2], b[1, 2])), 1e-6)
    assert float(metrics.ssim(a[0, 0], a[0, 0])) == pytest.approx(1.0, abs=1e-6)
    g = jax.grad(lambda x: jnp.sum(1.0 - metrics.ssim(x, b)))(a)
    assert g.shape == a.shape and bool(jnp.all(jnp.isfinite(g)))
    # Finite-difference check of the D-SSIM gradient on one pixel (float64 on host).
    a64, b64 = np.asarray(a[0, 0], np.float64), np.asarray(b[0, 0], np.float64)
    f = lambda x: float(metrics.ssim(jnp.asarray(x, jnp.float32), jnp.asarray(b64, jnp.float32)))
    e = np.zeros_like(a64)
    e[6, 6, 1] = 1e-2
    fd = (f(a64 + e) - f(a64 - e)) / 2e-2
    np.testing.assert_allclose(float(g[0, 0, 6, 6, 1]), -fd, rtol=2e-2, atol=1e-4)


def test_ssim_check_grads():
    rng = np.random.default_rng(4)
    a = jnp.asarray(rng.uniform(0, 1, (11, 12, 2)), jnp.float32)
    b = jnp.asarray(rng.uniform(0, 1, (11, 12, 2)), jnp.float32)
    check_grads(lambda x: metrics.ssim(x, b), (a,), order=1, modes=["rev"], eps=1e-2, atol=1e-2)


def test_uint8_inputs():
    rng = np.random.default_rng(6)
    a = rng.integers(0, 256, (13, 14, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (13, 14, 3), dtype=np.uint8)
    want = structural_similarity(
        a, b, channel_axis=-1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    got = metrics.ssim(jnp.asarray(a), jnp.asarray(b), data_range=255.0)
    np.testing.assert_allclose(float(got), want, atol=1e-4)
    want_psnr = 10 * np.log10(255.0**2 / np.mean((a.astype(float) - b) ** 2))
    got_psnr = metrics.psnr(jnp.asarray(a), jnp.asarray(b), data_range=255.0)
    np.testing.assert_allclose(float(got_psnr), want_psnr, rtol=1e-5)


def test_ssim_rejects_small_images():
    with pytest.raises(ValueError, match="smaller than"):
        metrics.ssim(jnp.zeros((10, 12, 3)), jnp.zeros((10, 12, 3)))


def test_psnr_vs_numpy():
    rng = np.random.default_rng(2)
    a = rng.uniform(0, 1, (4, 9, 7, 3))
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    want = 10 * np.log10(1.0 / np.mean((a - b) ** 2, axis=(1, 2, 3)))
    got = jax.jit(metrics.psnr)(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)
    want255 = 10 * np.log10(255.0**2 / np.mean((255 * a[0] - 255 * b[0]) ** 2))
    got255 = metrics.psnr(jnp.asarray(255 * a[0]), jnp.asarray(255 * b[0]), data_range=255.0)
    np.testing.assert_allclose(float(got255), want255, rtol=1e-5)


def test_pipeline_view_metrics_equal_skimage_and_numpy_per_view():
    """`jaxrig.pipeline._view_metrics` (jitted, vmapped over a timestep's K views) gives
    each view's scikit-image SSIM and NumPy PSNR."""
    from jaxrig.pipeline import _view_metrics

    rng = np.random.default_rng(7)
    gt = rng.uniform(0, 1, (3, 24, 32, 3)).astype(np.float32)
    rgb = np.clip(gt + rng.normal(0, 0.1, gt.shape), 0, 1).astype(np.float32)
    p, s = _view_metrics(jnp.asarray(rgb), jnp.asarray(gt))
    for k in range(3):
        mse = np.mean((rgb[k].astype(np.float64) - gt[k]) ** 2)
        np.testing.assert_allclose(p[k], 10 * np.log10(1 / mse), rtol=1e-5)
        want = structural_similarity(rgb[k], gt[k], channel_axis=-1, gaussian_weights=True,
                                     sigma=1.5, use_sample_covariance=False, data_range=1.0)
        np.testing.assert_allclose(s[k], want, atol=1e-4)
