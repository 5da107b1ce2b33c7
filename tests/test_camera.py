"""Pinhole camera geometry against independent NumPy/SciPy formulas and round trips."""

import cv2
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from jaxrig import camera

BATCH = st.lists(st.integers(1, 2), min_size=0, max_size=3).map(tuple)
# Tangent scales: exact identity, near-identity (SE3.exp of tiny tangents), general.
SCALE = st.sampled_from([0.0, 1e-9, 1e-6, 1e-3, 0.3, 1.5])
SEED = st.integers(0, 2**31 - 1)
HYP = settings(max_examples=15, deadline=None)

# Jitted once per shape (eager dispatch would compile every primitive per shape).
_project_world = jax.jit(camera.project_world)
_unproject_to_world = jax.jit(camera.unproject_to_world)
_project = jax.jit(camera.project)
_unproject = jax.jit(camera.unproject)


def _se3_exp(tangent):
    """``jaxlie.SE3.exp`` over a batch ``[..., 6]`` (vmapped: jaxlie's batched exp relies on
    implicit rank promotion, which the strict test config forbids)."""
    t = jnp.asarray(tangent, jnp.float32)
    flat = _exp_flat(t.reshape(-1, 6))
    return jaxlie.SE3(flat.wxyz_xyz.reshape(*t.shape[:-1], 7))


_exp_flat = jax.jit(jax.vmap(jaxlie.SE3.exp))


def _numpy_pose(se3):
    """``(R [..., 3, 3], t [..., 3])`` float64 from an SE3 via SciPy (independent of jaxlie)."""
    q = np.asarray(se3.wxyz_xyz[..., :4], np.float64)
    t = np.asarray(se3.wxyz_xyz[..., 4:], np.float64)
    r = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix()
    return r.reshape(*q.shape[:-1], 3, 3), t


def _inverse_se3(r, t):
    """``world_from_cam`` as an SE3 built from NumPy ``R^T, -R^T t`` (SciPy quaternion)."""
    rt = np.swapaxes(r, -1, -2)
    ti = -np.einsum("...ij,...j->...i", rt, t)
    q = Rotation.from_matrix(rt.reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]]
    wxyz_xyz = np.concatenate([q.reshape(*t.shape[:-1], 4), ti], axis=-1)
    return jaxlie.SE3(jnp.asarray(wxyz_xyz, jnp.float32))


def _random_case(seed, batch, scale):
    rng = np.random.default_rng(seed)
    tangent = rng.normal(0, 1, (*batch, 6)) * scale
    cam_from_world = _se3_exp(tangent)
    f = rng.uniform(80, 500, (*batch, 2))
    c = rng.uniform(20, 200, (*batch, 2))
    intr = jnp.asarray(np.concatenate([f, c], axis=-1), jnp.float32)
    p_cam = np.concatenate(
        [rng.uniform(-3, 3, (*batch, 2)), rng.uniform(0.5, 20, (*batch, 1))], axis=-1
    )
    return cam_from_world, intr, p_cam


def _numpy_project(p_cam, intr):
    """``K p / z`` with the 3x3 matrix K, in float64."""
    intr = np.asarray(intr, np.float64)
    k = np.zeros((*intr.shape[:-1], 3, 3))
    k[..., 0, 0], k[..., 1, 1] = intr[..., 0], intr[..., 1]
    k[..., 0, 2], k[..., 1, 2], k[..., 2, 2] = intr[..., 2], intr[..., 3], 1.0
    h = np.einsum("...ij,...j->...i", k, p_cam)
    return h[..., :2] / h[..., 2:3]


@HYP
@given(seed=SEED, batch=BATCH, scale=SCALE)
def test_project_world_matches_numpy(seed, batch, scale):
    cam_from_world, intr, p_cam = _random_case(seed, batch, scale)
    r, t = _numpy_pose(cam_from_world)
    p_world = np.einsum("...ji,...j->...i", r, p_cam - t)  # R^T (p_cam - t)
    uv, z = _project_world(cam_from_world, jnp.asarray(p_world, jnp.float32), intr)
    assert uv.shape == (*batch, 2) and z.shape == batch
    np.testing.assert_allclose(np.asarray(z), p_cam[..., 2], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(uv), _numpy_project(p_cam, intr), rtol=1e-4, atol=2e-3)


@HYP
@given(seed=SEED, batch=BATCH, scale=SCALE)
def test_world_round_trip(seed, batch, scale):
    cam_from_world, intr, p_cam = _random_case(seed, batch, scale)
    r, t = _numpy_pose(cam_from_world)
    world_from_cam = _inverse_se3(r, t)
    p_world = jnp.asarray(np.einsum("...ji,...j->...i", r, p_cam - t), jnp.float32)
    uv, z = _project_world(cam_from_world, p_world, intr)
    back = _unproject_to_world(world_from_cam, uv, z, intr)
    np.testing.assert_allclose(np.asarray(back), np.asarray(p_world), rtol=1e-4, atol=2e-4)


@HYP
@given(seed=SEED, batch=BATCH)
def test_pixel_round_trip(seed, batch):
    rng = np.random.default_rng(seed)
    _, intr, _ = _random_case(seed, batch, 0.0)
    uv = jnp.asarray(rng.uniform(0, 400, (*batch, 2)), jnp.float32)
    depth = jnp.asarray(rng.uniform(0.1, 50, batch), jnp.float32)
    p = _unproject(uv, depth, intr)
    uv2, z2 = _project(p, intr)
    np.testing.assert_allclose(np.asarray(uv2), np.asarray(uv), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(z2), np.asarray(depth), rtol=1e-6)


@HYP
@given(seed=SEED, scale=SCALE, n=st.integers(1, 5))
def test_unbatched_pose_and_intrinsics_broadcast_over_points(seed, scale, n):
    """One pose and one ``[4]`` intrinsics against ``[N, 3]`` points (ranks differ)."""
    rng = np.random.default_rng(seed)
    cam_from_world = _se3_exp(rng.normal(0, 1, 6) * scale)
    intr = camera.centred_intrinsics(200.0, 64, 48)
    p_world = jnp.asarray(rng.uniform(-1, 1, (n, 3)) + [0, 0, 5], jnp.float32)
    uv, z = _project_world(cam_from_world, p_world, intr)
    r, t = _numpy_pose(cam_from_world)
    p_cam = np.asarray(p_world, np.float64) @ r.T + t
    np.testing.assert_allclose(np.asarray(uv), _numpy_project(p_cam, intr), rtol=1e-4, atol=2e-3)
    assert z.shape == (n,)


def test_pose_batch_broadcasts_against_point_batch():
    """``[K, 1]`` poses against ``[K, N, 3]`` points, and ``[K, 1, 4]`` intrinsics."""
    rng = np.random.default_rng(0)
    poses = _se3_exp(rng.normal(0, 0.2, (2, 1, 6)))
    pts = jnp.asarray(rng.uniform(-1, 1, (2, 4, 3)) + [0, 0, 4], jnp.float32)
    intr = jnp.asarray([[[100.0, 110, 30, 20]], [[200.0, 190, 40, 25]]], jnp.float32)
    uv, _ = camera.project_world(poses, pts, intr)
    assert uv.shape == (2, 4, 2)
    for k in range(2):
        pk = jaxlie.SE3(poses.wxyz_xyz[k, 0])
        for i in range(4):
            want, _ = camera.project_world(pk, pts[k, i], intr[k, 0])
            np.testing.assert_allclose(np.asarray(uv[k, i]), np.asarray(want), rtol=1e-6)


def test_near_identity_transform_is_first_order():
    """``exp(xi) p ~= p + omega x p + v`` for a tiny tangent ``xi = (v, omega)``."""
    xi = np.array([1e-5, -2e-5, 3e-5, 2e-5, 1e-5, -3e-5])
    p = np.array([[0.3, -1.2, 4.0], [2.0, 0.5, -1.0]])
    got = camera.transform_points(_se3_exp(xi), jnp.asarray(p, jnp.float32))
    want = p + np.cross(xi[3:], p) + xi[:3]
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-6)


def test_ray_directions():
    w, h = 5, 3
    intr = camera.centred_intrinsics(10.0, w, h)
    uv = camera.pixel_centres(w, h)
    d = camera.ray_directions(uv, intr)
    assert d.shape == (h, w, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(d), axis=-1), 1.0, rtol=1e-6)
    # The middle pixel of an odd-sized centred camera looks straight down +z.
    np.testing.assert_allclose(np.asarray(d[1, 2]), [0.0, 0.0, 1.0], atol=1e-7)
    # Independent formula: K^-1 [u, v, 1], normalised.
    k = np.array([[10.0, 0, w / 2], [0, 10.0, h / 2], [0, 0, 1]])
    uvh = np.concatenate([np.asarray(uv, np.float64), np.ones((h, w, 1))], axis=-1)
    want = uvh @ np.linalg.inv(k).T
    want /= np.linalg.norm(want, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(d), want, atol=1e-6)
    # x right, y down: the top-left pixel's ray points left and up.
    assert float(d[0, 0, 0]) < 0 and float(d[0, 0, 1]) < 0
    # normalize=False: z = 1, so origin + t d sits at z-depth t and projects back to uv.
    d1 = camera.ray_directions(uv, intr, normalize=False)
    np.testing.assert_allclose(np.asarray(d1[..., 2]), 1.0)
    uv2, z2 = camera.project(3.0 * d1, intr)
    np.testing.assert_allclose(np.asarray(uv2), np.asarray(uv), atol=1e-5)
    np.testing.assert_allclose(np.asarray(z2), 3.0, rtol=1e-6)


def test_pixel_centres_half_pixel_convention():
    c = camera.pixel_centres(4, 3)
    assert c.shape == (3, 4, 2) and c.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(c[0, 0]), [0.5, 0.5])
    np.testing.assert_array_equal(np.asarray(c[2, 3]), [3.5, 2.5])  # [v, u] -> (u + .5, v + .5)
    np.testing.assert_array_equal(np.asarray(c[1, :, 0]), [0.5, 1.5, 2.5, 3.5])
    np.testing.assert_array_equal(
        np.floor(np.asarray(c[..., ::-1])).astype(int), np.indices((3, 4)).transpose(1, 2, 0)
    )
    # A centred camera's principal point is the image centre (W/2, H/2).
    np.testing.assert_array_equal(np.asarray(camera.centred_intrinsics(7.0, 4, 3)), [7, 7, 2, 1.5])


def test_scale_intrinsics_matches_cv2_area_resize():
    """With centres at +0.5, half-res pixel j covers full-res [2j, 2j + 2): centre 2 (j + .5)."""
    w, h = 8, 6
    full = np.asarray(camera.pixel_centres(w, h)[..., 0])  # each pixel stores its own u centre
    half = cv2.resize(full, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    half_centres = np.asarray(camera.pixel_centres(w // 2, h // 2)[..., 0])
    np.testing.assert_allclose(half, 2.0 * half_centres)
    intr = camera.make_intrinsics(50.0, 60.0, 4.0, 3.0)
    p = jnp.asarray([[0.2, -0.1, 2.0], [1.0, 1.0, 5.0]], jnp.float32)
    uv_full, _ = camera.project(p, intr)
    uv_half, _ = camera.project(p, camera.scale_intrinsics(intr, 0.5))
    np.testing.assert_allclose(np.asarray(uv_half), 0.5 * np.asarray(uv_full), rtol=1e-6)


def test_project_finite_at_zero_depth_and_behind():
    intr = camera.centred_intrinsics(100.0, 64, 48)
    pts = jnp.asarray([[0.1, 0.2, 0.0], [0.1, 0.2, -2.0]], jnp.float32)
    uv, z = camera.project(pts, intr)
    assert bool(jnp.all(jnp.isfinite(uv)))
    np.testing.assert_array_equal(np.asarray(z), [0.0, -2.0])


def test_gradients_and_jit():
    rng = np.random.default_rng(1)
    intr = jnp.asarray([120.0, 110.0, 32.0, 24.0], jnp.float32)
    pts = jnp.asarray(rng.uniform(-1, 1, (3, 3)) + [0, 0, 4], jnp.float32)
    check_grads(
        lambda p: camera.project(p, intr)[0],
        (pts,),
        order=1,
        modes=["rev"],
        eps=1e-2,
        atol=5e-2,
        rtol=5e-2,
    )
    pose = _se3_exp(rng.normal(0, 0.1, 6))
    f = lambda pose, p: camera.project_world(pose, p, intr)[0]
    np.testing.assert_allclose(
        np.asarray(jax.jit(f)(pose, pts)), np.asarray(f(pose, pts)), rtol=1e-5
    )

    # Gradient w.r.t. a pose tangent (retraction), against central differences.
    @jax.jit
    def loss(delta):
        return jnp.sum(f(jaxlie.manifold.rplus(pose, delta), pts) ** 2)

    g = jax.grad(loss)(jnp.zeros(6))
    eps = 1e-3
    fd = np.array(
        [(loss(eps * e) - loss(-eps * e)) / (2 * eps) for e in np.eye(6, dtype=np.float32)]
    )
    np.testing.assert_allclose(np.asarray(g), fd, rtol=2e-2, atol=1.0)


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_make_intrinsics_shapes(batch):
    fx = np.full(batch, 10.0)
    intr = camera.make_intrinsics(fx, 11.0, 5.0, 6.0)
    assert intr.shape == (*batch, 4) and intr.dtype == jnp.float32
