"""Pinhole camera geometry on `jaxlie.SE3`.

Conventions (used everywhere in jaxrig):

* Camera axes are OpenCV's: x right, y down, z forward. A point is in front of
  the camera when its camera-frame z is positive.
* Transforms are named ``a_from_b``: ``cam_from_world @ p_world = p_cam``.
  Trajectory files store the inverse, ``world_from_cam``.
* ``intrinsics`` is a float array ``[..., 4]`` holding ``(fx, fy, cx, cy)`` in
  pixels. Pixel ``(u, v)`` has its *centre* at ``(u + 0.5, v + 0.5)``: the
  top-left pixel covers ``[0, 1) x [0, 1)`` and the principal point of a
  centred camera is ``(W / 2, H / 2)``.
* Leading dimensions broadcast: ``points [..., 3]`` against ``intrinsics
  [..., 4]`` and an SE3 of batch shape ``[...]``.

All functions are pure and jit/vmap/grad friendly. None of them is jitted here;
callers jit at the loop.
"""

from __future__ import annotations

import jax.numpy as jnp
import jaxlie
from jax import Array

__all__ = [
    "centred_intrinsics",
    "make_intrinsics",
    "pixel_centres",
    "project",
    "project_world",
    "ray_directions",
    "scale_intrinsics",
    "transform_points",
    "unproject",
    "unproject_to_world",
]


def make_intrinsics(fx, fy, cx, cy) -> Array:
    """Stack ``(fx, fy, cx, cy)`` into an intrinsics array ``[..., 4]`` float32."""
    parts = jnp.broadcast_arrays(*(jnp.asarray(x, jnp.float32) for x in (fx, fy, cx, cy)))
    return jnp.stack(parts, axis=-1)


def centred_intrinsics(focal, width: int, height: int) -> Array:
    """Square-pixel intrinsics ``[..., 4]`` with the principal point at the image centre.

    Args:
      focal: focal length in pixels, any shape ``[...]``.
      width, height: image size in pixels.
    """
    focal = jnp.asarray(focal, jnp.float32)
    return make_intrinsics(focal, focal, width / 2.0, height / 2.0)


def scale_intrinsics(intrinsics: Array, factor) -> Array:
    """Intrinsics of the same camera on an image resized by ``factor``.

    With pixel centres at +0.5 a resize by ``factor`` maps continuous image
    coordinates ``x -> factor * x`` exactly, so every entry scales by ``factor``.
    """
    return jnp.asarray(intrinsics) * jnp.asarray(factor, jnp.float32)


def transform_points(a_from_b: jaxlie.SE3, points_b: Array) -> Array:
    """Apply ``a_from_b`` (batch ``[...]``) to frame-b points ``[..., 3]``; returns frame a.

    The pose batch and the points' leading dims broadcast explicitly (numpy
    rules, right-aligned), so an unbatched pose applies to ``[N, 3]`` points and
    a ``[K, 1]`` pose batch to ``[K, N, 3]``. (jaxlie's own ``a_from_b @ points``
    relies on implicit rank promotion and fails under
    ``jax_numpy_rank_promotion="raise"`` whenever the ranks differ.)
    """
    rot = a_from_b.rotation().as_matrix()
    trans = a_from_b.translation()
    batch = jnp.broadcast_shapes(rot.shape[:-2], points_b.shape[:-1])
    rot = jnp.broadcast_to(rot, (*batch, 3, 3))
    trans = jnp.broadcast_to(trans, (*batch, 3))
    points_b = jnp.broadcast_to(points_b, (*batch, 3))
    return jnp.einsum("...ij,...j->...i", rot, points_b) + trans


def project(points_cam: Array, intrinsics: Array, eps: float = 1e-9) -> tuple[Array, Array]:
    """Perspective projection of camera-frame points.

    Args:
      points_cam: ``[..., 3]`` points in the camera frame (OpenCV axes).
      intrinsics: ``[..., 4]`` ``(fx, fy, cx, cy)``.
      eps: depths with ``|z| < eps`` are clamped to ``eps`` (sign kept) so the
        result stays finite; callers decide visibility from the returned depth.

    Returns:
      ``(uv [..., 2], z [...])``: continuous pixel coordinates and camera-frame
      depth. Points behind the camera (``z <= 0``) still get a finite ``uv``.
    """
    x, y, z, fx, fy, cx, cy = jnp.broadcast_arrays(
        *(points_cam[..., i] for i in range(3)), *(intrinsics[..., i] for i in range(4))
    )
    z_safe = jnp.where(jnp.abs(z) < eps, jnp.where(z < 0, -eps, eps), z)
    uv = jnp.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], axis=-1)
    return uv, z


def project_world(
    cam_from_world: jaxlie.SE3, points_world: Array, intrinsics: Array
) -> tuple[Array, Array]:
    """Project world points ``[..., 3]`` through ``cam_from_world``; see `project`."""
    return project(transform_points(cam_from_world, points_world), intrinsics)


def unproject(uv: Array, depth: Array, intrinsics: Array) -> Array:
    """Camera-frame points ``[..., 3]`` at pixel coordinates ``uv [..., 2]`` and z-depth ``[...]``.

    ``depth`` is the camera-frame z (not the distance along the ray).
    """
    u, v, depth, fx, fy, cx, cy = jnp.broadcast_arrays(
        uv[..., 0], uv[..., 1], depth, *(intrinsics[..., i] for i in range(4))
    )
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    return jnp.stack([x, y, depth], axis=-1)


def unproject_to_world(
    world_from_cam: jaxlie.SE3, uv: Array, depth: Array, intrinsics: Array
) -> Array:
    """World points ``[..., 3]`` for pixels ``uv [..., 2]`` at z-depth ``[...]``."""
    return transform_points(world_from_cam, unproject(uv, depth, intrinsics))


def pixel_centres(width: int, height: int) -> Array:
    """Pixel-centre coordinates ``[H, W, 2]`` float32, ``(u + 0.5, v + 0.5)``."""
    u = jnp.arange(width, dtype=jnp.float32) + 0.5
    v = jnp.arange(height, dtype=jnp.float32) + 0.5
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu, vv], axis=-1)


def ray_directions(uv: Array, intrinsics: Array, normalize: bool = True) -> Array:
    """Camera-frame ray directions ``[..., 3]`` through pixel coordinates ``uv [..., 2]``.

    With ``normalize=False`` the rays have z = 1, so ``origin + t * d`` is at
    z-depth ``t``; with ``normalize=True`` they are unit vectors.
    """
    d = unproject(uv, jnp.ones(uv.shape[:-1], uv.dtype), intrinsics)
    if normalize:
        d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    return d
