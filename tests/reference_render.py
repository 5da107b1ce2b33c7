"""Slow, obviously-correct 3DGS renderer used only as a test oracle.

No tiles, no binning, no custom VJP: every pixel loops over every Gaussian in depth
order (a `lax.scan` vectorised over pixels), following gsplat's rules literally.
Written independently of `jaxrig.render` (its own quaternion, covariance and SH
code paths), and differentiable by plain autodiff for small scenes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396]
SH_C3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435]


def _rot(q):
    w, x, y, z = q / jnp.sqrt(jnp.sum(q * q))
    return jnp.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _sh(coeffs, d):
    x, y, z = d[0], d[1], d[2]
    basis = [SH_C0]
    k = coeffs.shape[0]
    if k > 1:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if k > 4:
        basis += [
            SH_C2[0] * x * y,
            SH_C2[1] * y * z,
            SH_C2[2] * (2 * z * z - x * x - y * y),
            SH_C2[3] * x * z,
            SH_C2[4] * (x * x - y * y),
        ]
    if k > 9:
        basis += [
            SH_C3[0] * y * (3 * x * x - y * y),
            SH_C3[1] * x * y * z,
            SH_C3[2] * y * (4 * z * z - x * x - y * y),
            SH_C3[3] * z * (2 * z * z - 3 * x * x - 3 * y * y),
            SH_C3[4] * x * (4 * z * z - x * x - y * y),
            SH_C3[5] * z * (x * x - y * y),
            SH_C3[6] * x * (x * x - 3 * y * y),
        ]
    basis = [jnp.asarray(b, coeffs.dtype) * jnp.ones((), coeffs.dtype) for b in basis]
    return jnp.stack(basis) @ coeffs


def project_one(mean, log_scale, quat, logit, sh, rot_cw, t_cw, intr, width, height, antialiased):
    """Project one Gaussian; returns (u, v, a, b, c, opacity, rgb[3], z, keep, rx, ry)."""
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    p = rot_cw @ mean + t_cw
    z = p[2]
    keep = (z > 0.01) & (z < 1e10)
    zs = jnp.where(keep, z, 1.0)
    r = _rot(quat)
    s = jnp.diag(jnp.exp(2 * log_scale))
    sigma = r @ s @ r.T
    tanx, tany = 0.5 * width / fx, 0.5 * height / fy
    xz = jnp.clip(p[0] / zs, -(cx / fx + 0.3 * tanx), (width - cx) / fx + 0.3 * tanx)
    yz = jnp.clip(p[1] / zs, -(cy / fy + 0.3 * tany), (height - cy) / fy + 0.3 * tany)
    jac = jnp.array([[fx / zs, 0.0, -fx * xz / zs], [0.0, fy / zs, -fy * yz / zs]])
    cov = jac @ rot_cw @ sigma @ rot_cw.T @ jac.T
    det0 = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
    cov = cov + 0.3 * jnp.eye(2, dtype=cov.dtype)
    det = cov[0, 0] * cov[1, 1] - cov[0, 1] * cov[1, 0]
    keep &= det > 0
    dets = jnp.where(keep, det, 1.0)
    inv = jnp.array([[cov[1, 1], -cov[0, 1]], [-cov[1, 0], cov[0, 0]]]) / dets
    o = 1.0 / (1.0 + jnp.exp(-logit))
    if antialiased:
        o = o * jnp.sqrt(jnp.maximum(jnp.where(keep, det0 / dets, 0.0), 0.0))
    keep &= o >= 1.0 / 255.0
    u = fx * p[0] / zs + cx
    v = fy * p[1] / zs + cy
    ext = jnp.minimum(3.33, jnp.sqrt(2 * jnp.log(jnp.maximum(255.0 * o, 1.0))))
    rx = jnp.ceil(ext * jnp.sqrt(jnp.maximum(cov[0, 0], 0)))
    ry = jnp.ceil(ext * jnp.sqrt(jnp.maximum(cov[1, 1], 0)))
    keep &= (u + rx > 0) & (u - rx < width) & (v + ry > 0) & (v - ry < height)
    campos = -rot_cw.T @ t_cw
    d = mean - campos
    d = d / jnp.sqrt(jnp.sum(d * d))
    rgb = jnp.maximum(_sh(sh, d) + 0.5, 0.0)
    return u, v, inv[0, 0], inv[0, 1], inv[1, 1], o, rgb, z, keep, rx, ry


def reference_render(gaussians, cam_from_world, intrinsics, width, height, background,
                     antialiased=False):
    """Returns dict(rgb [H,W,3], depth [H,W] (expected z), alpha [H,W], visible [N])."""
    g = gaussians
    alive = np.asarray(g.alive)
    idx = np.nonzero(alive)[0]
    dt = g.means.dtype
    if idx.size == 0:
        bgi = jnp.broadcast_to(jnp.asarray(background, dt), (height, width, 3))
        zero = jnp.zeros((height, width), dt)
        return dict(rgb=bgi, depth=zero, alpha=zero, visible=np.zeros(alive.shape, bool))
    rot = cam_from_world.rotation().as_matrix()
    t = cam_from_world.translation()
    proj = jax.vmap(
        lambda *a: project_one(*a, rot, t, intrinsics, width, height, antialiased)
    )(g.means[idx], g.log_scales[idx], g.quats[idx], g.opacity_logits[idx], g.sh[idx])
    u, v, a, b, c, o, rgb, z, keep, _, _ = proj
    order = jnp.argsort(jnp.where(keep, z, jnp.inf), stable=True)
    py, px = jnp.meshgrid(jnp.arange(height, dtype=dt) + 0.5, jnp.arange(width, dtype=dt) + 0.5,
                          indexing="ij")

    def step(carry, i):
        tr, done, col, dep = carry
        dx = u[i] - px
        dy = v[i] - py
        sig = 0.5 * (a[i] * dx * dx + c[i] * dy * dy) + b[i] * dx * dy
        al = jnp.minimum(0.99, o[i] * jnp.exp(-sig))
        use = keep[i] & (sig >= 0) & (al >= 1.0 / 255.0) & ~done
        nt = tr * (1 - al)
        stop = use & (nt <= 1e-4)
        use = use & ~stop
        w = jnp.where(use, al * tr, 0.0)
        col = col + w[..., None] * rgb[i][None, None, :]
        dep = dep + w * z[i]
        tr = jnp.where(use, nt, tr)
        return (tr, done | stop, col, dep), None

    init = (jnp.ones((height, width), dt), jnp.zeros((height, width), bool),
            jnp.zeros((height, width, 3), dt), jnp.zeros((height, width), dt))
    (tr, _, col, dep), _ = jax.lax.scan(step, init, order)
    alpha = 1 - tr
    depth = jnp.where(alpha > 0, dep / jnp.where(alpha > 0, alpha, 1.0), 0.0)
    visible = np.zeros(alive.shape, bool)
    visible[idx] = np.asarray(keep)
    rgb = col + tr[..., None] * jnp.asarray(background, dt)[None, None, :]
    return dict(rgb=rgb, depth=depth, alpha=alpha, visible=visible)
