"""Held-out view evaluation with the test pose aligned to its own image (Gaussians frozen).

A held-out timestep is never used to update the Gaussians; its central pose comes from
tracking (or GT). The tracker's pose and the photometrically refined map agree only to
the tracker's noise (default run: 0.04-0.3 degrees per held-out view), and that alone
costs held-out PSNR that says nothing about the map. Pose-free novel-view-synthesis
methods (the on-the-fly peer in NOTES.md among them) therefore report held-out metrics
after optimising each test pose against its own image with the scene frozen. This module
does that for a rig: only the central pose of the timestep moves (6 dof, shared by its K
cameras through the fixed ``cam_from_central``), so the K images constrain one rigid
motion and the scene cannot be fitted to the test image.

`refine_central_pose` is the pure, jit-able step; `HeldOutPoseRefiner` sizes its exact
(tile, Gaussian) and visible-Gaussian capacities per call with `jaxrig.pipeline.ViewBuckets`,
the rule `jaxrig.pipeline.ViewRenderer` uses.

Frames: OpenCV camera axes; ``cam_from_world_k = cam_from_central_k · central_from_world``;
poses ``[7]`` are jaxlie ``wxyz_xyz``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jaxlie
import optax
from jax import Array

from jaxrig.gaussians import Gaussians
from jaxrig.render import render_rig

__all__ = ["HeldOutPoseRefiner", "refine_central_pose"]


def refine_central_pose(
    gaussians: Gaussians,
    central_from_world: Array,
    cam_from_central: Array,
    intrinsics: Array,
    targets: Array,
    *,
    width: int,
    height: int,
    steps: int,
    lr: float = 2e-3,
    background: Array | None = None,
    max_intersections: int | None = None,
    max_visible: int | None = None,
    antialiased: bool = False,
) -> tuple[Array, Array, Array]:
    """Align one timestep's central pose to its K images, the Gaussians held fixed.

    Adam (``lr`` decaying exponentially to ``lr / 10`` over ``steps``) on a tangent
    delta ``d [6]`` of ``central_from_world`` (``exp(d) · central_from_world``, jaxlie's
    ``(translation, rotation)`` order), minimising the mean L1 between the K renders and
    ``targets``.

    Args:
      gaussians: the scene (no gradient reaches it).
      central_from_world: ``[7]`` initial central pose.
      cam_from_central: ``[K, 7]`` rig transforms (fixed).
      intrinsics: ``[K, 4]`` ``(fx, fy, cx, cy)``.
      targets: ``[K, H, W, 3]`` float images in [0, 1].
      width, height, steps: static ints.
      max_intersections: static (tile, Gaussian) capacity per camera.
      max_visible: static visible-Gaussian capacity per camera (`jaxrig.render.render_rig`;
        None: all slots).
      antialiased: as the model was trained (`OptimConfig.antialiased`).

    Returns:
      ``(central_from_world [7], l1_before [], l1_after [])``.
    """
    from jaxrig.pipeline import _compose  # cam_from_central_k · central (pipeline imports us)

    start = jaxlie.SE3(central_from_world)
    bg = None if background is None else jnp.asarray(background, jnp.float32)

    def l1(delta):
        poses = _compose(cam_from_central, (jaxlie.SE3.exp(delta) @ start).wxyz_xyz)
        res = render_rig(gaussians, jaxlie.SE3(poses), intrinsics, width, height, bg,
                         max_intersections=max_intersections, max_visible=max_visible,
                         antialiased=antialiased)
        return jnp.mean(jnp.abs(jnp.clip(res.rgb, 0.0, 1.0) - targets))

    tx = optax.adam(optax.exponential_decay(lr, max(int(steps), 1), 0.1))
    delta0 = jnp.zeros((6,), jnp.float32)
    grad = jax.value_and_grad(l1)

    def body(carry, _):
        delta, opt_state = carry
        loss, g = grad(delta)
        upd, opt_state = tx.update(g, opt_state, delta)
        return (optax.apply_updates(delta, upd), opt_state), loss

    (delta, _), losses = jax.lax.scan(body, (delta0, tx.init(delta0)), None, length=steps)
    before = losses[0] if steps > 0 else l1(delta0)
    return (jaxlie.SE3.exp(delta) @ start).wxyz_xyz, before, l1(delta)


class HeldOutPoseRefiner:
    """`refine_central_pose` with tight exact capacities (host callable, jitted inside).

    ``__call__(gaussians, central [7], cam_from_central [K, 7], intrinsics [K, 4],
    targets [K, H, W, 3]) -> (central [7], l1_before, l1_after)``. The pair capacity is
    the smallest power-of-two bucket ``>= headroom ×`` the pairs the views need at the
    initial pose, and the visible-Gaussian capacity likewise from the Gaussians the views
    see (both never shrinking; the headroom covers the small motion of the pose), so a
    step costs what the views see, not the Gaussian capacity.
    """

    def __init__(self, width: int, height: int, steps: int, lr: float = 2e-3,
                 background: Array | None = None, minimum: int = 4096, headroom: float = 1.5,
                 antialiased: bool = False):
        from jaxrig.pipeline import ViewBuckets, _compose

        self.width, self.height, self.steps = int(width), int(height), int(steps)
        # Counted at the initial pose; the margin covers the pose's small motion.
        self.buckets = ViewBuckets(width, height, minimum, headroom, margin=headroom)
        self._compose = jax.jit(_compose)
        self._refine = jax.jit(functools.partial(
            refine_central_pose, width=self.width, height=self.height, steps=self.steps,
            lr=float(lr), background=background, antialiased=bool(antialiased)),
            static_argnames=("max_intersections", "max_visible"))

    def __call__(self, gaussians: Gaussians, central_from_world: Array, cam_from_central: Array,
                 intrinsics: Array, targets: Array) -> tuple[Array, Array, Array]:
        central = jnp.asarray(central_from_world, jnp.float32)
        rel = jnp.asarray(cam_from_central, jnp.float32)
        cap, vis = self.buckets(gaussians, self._compose(rel, central), intrinsics)
        return self._refine(gaussians, central, rel, intrinsics,
                            jnp.asarray(targets, jnp.float32), max_intersections=cap,
                            max_visible=vis)
