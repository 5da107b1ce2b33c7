"""The `Gaussians` state type: a capacity-padded set of 3D Gaussians.

Each slot ``i`` holds a world-frame mean, log-scales, an (unnormalised) rotation
quaternion, an opacity logit and real spherical-harmonic colour coefficients of a
static degree ``d`` in 0..3. ``alive[i]`` says whether the slot is used; dead slots
may hold anything (NaN, inf) and must contribute nothing anywhere.

Conventions follow the 3DGS papers (Kerbl et al. 2023) and gsplat:

* ``Σ = R S Sᵀ Rᵀ`` with ``S = diag(exp(log_scales))`` and ``R`` the rotation of the
  normalised quaternion ``(w, x, y, z)``.
* opacity ``o = sigmoid(opacity_logit)``.
* colour ``c = max(0, Σ_lm sh_lm · Y_lm(dir) + 0.5)`` with ``dir`` the unit vector
  from the camera centre to the mean (world frame) and ``Y_lm`` the real SH basis
  with the sign conventions of the reference 3DGS implementation.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

__all__ = [
    "Gaussians",
    "covariances",
    "eval_sh",
    "num_sh_coeffs",
    "quat_to_rotmat",
    "sh_basis",
    "sh_degree_of",
]

# Real spherical-harmonic constants (degree 0..3) of the reference 3DGS code.
_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def num_sh_coeffs(degree: int) -> int:
    """Number of SH coefficients per colour channel, ``(degree + 1) ** 2``."""
    return (degree + 1) ** 2


def sh_degree_of(num_coeffs: int) -> int:
    """Inverse of `num_sh_coeffs`; raises ``ValueError`` for a non-square count or d > 3."""
    d = math.isqrt(num_coeffs) - 1
    if (d + 1) ** 2 != num_coeffs or not 0 <= d <= 3:
        raise ValueError(f"sh must have (d+1)^2 coefficients with d in 0..3, got {num_coeffs}")
    return d


class Gaussians(eqx.Module):
    """A capacity-padded set of N 3D Gaussians (all arrays share the leading dim N).

    The SH degree is static: it is read from ``sh.shape[1]``.
    """

    means: Array
    """``[N, 3]`` float, centres in the world frame."""
    log_scales: Array
    """``[N, 3]`` float, natural log of the standard deviations along the local axes."""
    quats: Array
    """``[N, 4]`` float, rotation quaternions ``(w, x, y, z)``; need not be normalised."""
    opacity_logits: Array
    """``[N]`` float, opacity before the sigmoid."""
    sh: Array
    """``[N, (d+1)^2, 3]`` float, real SH colour coefficients (DC first)."""
    alive: Array
    """``[N]`` bool, slot in use. Dead slots contribute nothing and get zero gradient."""

    @property
    def capacity(self) -> int:
        """N, the number of slots (static)."""
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """The static SH degree d (0..3)."""
        return sh_degree_of(int(self.sh.shape[1]))

    @staticmethod
    def empty(capacity: int, sh_degree: int = 0, dtype=jnp.float32) -> Gaussians:
        """All-dead Gaussians of a given capacity (zeros, identity rotations)."""
        k = num_sh_coeffs(sh_degree)
        return Gaussians(
            means=jnp.zeros((capacity, 3), dtype),
            log_scales=jnp.zeros((capacity, 3), dtype),
            quats=jnp.zeros((capacity, 4), dtype).at[:, 0].set(1),
            opacity_logits=jnp.zeros((capacity,), dtype),
            sh=jnp.zeros((capacity, k, 3), dtype),
            alive=jnp.zeros((capacity,), bool),
        )

    def scales(self) -> Array:
        """``[N, 3]`` standard deviations ``exp(log_scales)``."""
        return jnp.exp(self.log_scales)

    def opacities(self) -> Array:
        """``[N]`` opacities ``sigmoid(opacity_logits)`` in (0, 1)."""
        return jax.nn.sigmoid(self.opacity_logits)

    def finite_mask(self) -> Array:
        """``[N]`` bool: every field of the slot is finite and the quaternion is non-zero."""
        n = self.capacity
        ok = jnp.all(jnp.isfinite(self.means), axis=-1)
        ok &= jnp.all(jnp.isfinite(self.log_scales), axis=-1)
        ok &= jnp.all(jnp.isfinite(self.quats), axis=-1)
        ok &= jnp.isfinite(self.opacity_logits)
        ok &= jnp.all(jnp.isfinite(self.sh.reshape(n, -1)), axis=-1)
        q2 = jnp.sum(jnp.where(jnp.isfinite(self.quats), self.quats, 0.0) ** 2, axis=-1)
        return ok & (q2 > 1e-20)


def quat_to_rotmat(quats: Array) -> Array:
    """``[..., 4]`` quaternions ``(w, x, y, z)`` (normalised here) → ``[..., 3, 3]`` rotations.

    The caller guarantees non-zero quaternions (see `Gaussians.finite_mask`).
    """
    q = quats / jnp.linalg.norm(quats, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r0 = jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1)
    r1 = jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1)
    r2 = jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return jnp.stack([r0, r1, r2], axis=-2)


def covariances(log_scales: Array, quats: Array) -> Array:
    """World-frame covariances ``[..., 3, 3]`` ``R diag(exp(2 log_scales)) Rᵀ``."""
    rot = quat_to_rotmat(quats)
    m = rot * jnp.exp(log_scales)[..., None, :]  # R S
    return m @ jnp.swapaxes(m, -1, -2)


def sh_basis(degree: int, dirs: Array) -> Array:
    """Real SH basis ``[..., (degree+1)^2]`` at unit directions ``dirs [..., 3]``."""
    ones = jnp.ones(dirs.shape[:-1], dirs.dtype)
    out = [_C0 * ones]
    if degree >= 1:
        x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [
            _C2[0] * xy,
            _C2[1] * yz,
            _C2[2] * (2 * zz - xx - yy),
            _C2[3] * xz,
            _C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            _C3[0] * y * (3 * xx - yy),
            _C3[1] * xy * z,
            _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy),
            _C3[6] * x * (xx - 3 * yy),
        ]
    return jnp.stack(out, axis=-1)


def eval_sh(sh: Array, dirs: Array) -> Array:
    """Evaluate real SH colour ``[..., 3]`` (without the +0.5 offset or clamp).

    Args:
      sh: ``[..., (d+1)^2, 3]`` coefficients, d in 0..3 read from the shape.
      dirs: ``[..., 3]`` unit view directions (camera centre → Gaussian, world frame).
    """
    basis = sh_basis(sh_degree_of(sh.shape[-2]), dirs).astype(sh.dtype)
    # An unrolled sum over the coefficients: elementwise fusions forward and backward
    # (a reduce over the coefficient axis is several times slower on XLA:CPU).
    out = basis[..., 0, None] * sh[..., 0, :]
    for k in range(1, sh.shape[-2]):
        out = out + basis[..., k, None] * sh[..., k, :]
    return out
