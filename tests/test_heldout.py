"""Held-out pose alignment (`jaxrig.heldout`) and the exact evaluation renders it shares its
capacity rule with (`jaxrig.pipeline.ViewRenderer`)."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from jaxrig.gaussians import Gaussians
from jaxrig.heldout import HeldOutPoseRefiner
from jaxrig.render import render

W, H = 48, 32


def _scene(n=400, capacity=2048, seed=0):
    """Textured blobs 4-8 m in front of the central camera (a smooth, well-posed target),
    in a capacity with dead slots (the refiner then renders only the visible ones)."""
    rng = np.random.default_rng(seed)
    means = np.zeros((capacity, 3), np.float32)
    means[:n] = np.stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(4, 8, n)],
                         -1)
    g = Gaussians.empty(capacity, 0)
    sh = np.zeros(g.sh.shape, np.float32)
    sh[:n, 0] = rng.uniform(-1.5, 1.5, (n, 3))
    return Gaussians(means=jnp.asarray(means),
                     log_scales=jnp.full((capacity, 3), np.log(0.25), jnp.float32),
                     quats=g.quats, opacity_logits=jnp.full((capacity,), 1.0, jnp.float32),
                     sh=jnp.asarray(sh), alive=jnp.asarray(np.arange(capacity) < n))


def _se3(yaw_deg=0.0, t=(0.0, 0.0, 0.0)):
    return jaxlie.SE3.from_rotation_and_translation(
        jaxlie.SO3.from_y_radians(np.radians(yaw_deg)), jnp.asarray(t, jnp.float32))


def test_alignment_recovers_a_perturbed_rig_pose():
    g = _scene()
    rel = jnp.stack([_se3(15.0, (0.1, 0, 0)).wxyz_xyz, _se3().wxyz_xyz,
                     _se3(-15.0, (-0.1, 0, 0)).wxyz_xyz])
    intr = jnp.tile(jnp.array([[40.0, 40.0, W / 2, H / 2]], jnp.float32), (3, 1))
    true = _se3(2.0, (0.05, -0.02, 0.1))
    # Targets rendered independently, one camera at a time with `render`.
    one = jax.jit(lambda pose, k: jnp.clip(render(g, jaxlie.SE3(pose), k, W, H).rgb, 0, 1))
    targets = jnp.stack([one((jaxlie.SE3(r) @ true).wxyz_xyz, intr[k])
                         for k, r in enumerate(rel)])
    noise = jaxlie.SE3.exp(jnp.array([0.03, -0.02, 0.02, 0.004, -0.006, 0.003], jnp.float32))
    start = (noise @ true).wxyz_xyz

    def err(pose):
        d = (jaxlie.SE3(pose) @ true.inverse()).log()
        return float(np.degrees(np.linalg.norm(d[3:]))), float(np.linalg.norm(d[:3]))

    rot0, trans0 = err(start)
    refiner = HeldOutPoseRefiner(W, H, steps=80, lr=3e-3)
    aligned, l1_before, l1_after = refiner(g, start, rel, intr, targets)
    assert refiner.buckets.visible < g.capacity  # the compacted render (visible Gaussians only)
    rot1, trans1 = err(aligned)
    assert float(l1_after) < 0.5 * float(l1_before)
    assert rot1 < 0.25 * rot0 and trans1 < 0.25 * trans0, (rot0, rot1, trans0, trans1)


def test_view_renderer_compacts_to_the_visible_gaussians_and_matches_render():
    """`ViewRenderer` with ``compact`` sorts and bins only what each view sees, and its
    images equal independent single-camera `render` calls, also when a render must grow
    its buckets and redo."""
    from jaxrig.pipeline import ViewRenderer

    g = _scene()
    poses = jnp.stack([_se3(15.0, (0.1, 0, 0)).wxyz_xyz, _se3().wxyz_xyz,
                       _se3(170.0).wxyz_xyz])  # the last one looks away: sees nothing
    intr = jnp.tile(jnp.array([[40.0, 40.0, W / 2, H / 2]], jnp.float32), (3, 1))
    vr = ViewRenderer(W, H, minimum=1024, compact=True)
    one = jax.jit(lambda g, pose, k: jnp.clip(render(g, jaxlie.SE3(pose), k, W, H).rgb, 0, 1))
    rgb = np.asarray(vr(g, poses, intr))
    assert 0 < vr.buckets.visible < g.capacity
    for k in range(3):
        np.testing.assert_allclose(rgb[k], np.asarray(one(g, poses[k], intr[k])), atol=2e-5)
    assert rgb[2].max() == 0.0
    # More Gaussians than the buckets hold: the render reports the drop, grows and redoes.
    before = (vr.buckets.capacity, vr.buckets.visible)
    g2 = _scene(n=1800, seed=1)
    rgb2 = np.asarray(vr(g2, poses, intr))
    assert vr.buckets.visible > before[1]
    for k in range(2):
        np.testing.assert_allclose(rgb2[k], np.asarray(one(g2, poses[k], intr[k])), atol=2e-5)


def test_view_renderer_renders_antialiased_models_as_trained():
    """A model trained with ``OptimConfig.antialiased`` is evaluated and exported with the
    same Mip-Splatting compensation: `ViewRenderer(antialiased=True)` equals single-camera
    ``render(..., antialiased=True)`` (and differs from the plain render)."""
    from jaxrig.pipeline import ViewRenderer

    g = _scene()
    poses = jnp.stack([_se3(15.0, (0.1, 0, 0)).wxyz_xyz, _se3().wxyz_xyz])
    intr = jnp.tile(jnp.array([[40.0, 40.0, W / 2, H / 2]], jnp.float32), (2, 1))
    rgb = np.asarray(ViewRenderer(W, H, minimum=1024, antialiased=True)(g, poses, intr))
    one = jax.jit(lambda g, pose, k: jnp.clip(
        render(g, jaxlie.SE3(pose), k, W, H, antialiased=True).rgb, 0, 1))
    plain = jax.jit(lambda g, pose, k: jnp.clip(render(g, jaxlie.SE3(pose), k, W, H).rgb, 0, 1))
    for k in range(2):
        np.testing.assert_allclose(rgb[k], np.asarray(one(g, poses[k], intr[k])), atol=2e-5)
    assert np.abs(rgb[1] - np.asarray(plain(g, poses[1], intr[1]))).max() > 1e-3
