"""Public differentiable 3D Gaussian Splatting renderer: `render` and `render_rig`.

Semantics are gsplat's (``rasterization`` with ``packed=False``, ``eps2d=0.3``,
``near_plane=0.01``, ``far_plane=1e10``, ``radius_clip=0``), applied exactly:

* camera coordinates ``t = R μ + t_w`` (``cam_from_world``, OpenCV axes); a Gaussian
  is culled when ``z <= 0.01`` (or ``z >= 1e10``);
* EWA projection ``Σ₂ = J R Σ Rᵀ Jᵀ + 0.3 I`` with the Jacobian evaluated at the
  mean clamped to 1.3× the field of view (the mean itself is not clamped);
  ``antialiased=True`` multiplies the opacity by Mip-Splatting's compensation
  ``sqrt(det(Σ₂ − 0.3 I) / det(Σ₂))``;
* screen radius per axis ``ceil(e √Σ₂_ii)``, ``e = min(3.33, √(2 ln(255 o)))``;
  culled when ``o < 1/255``, ``det Σ₂ <= 0`` or the box misses the image;
* per pixel (centre at +0.5), front to back in depth order,
  ``σ = ½(a dx² + c dy²) + b dx dy``, ``α = min(0.99, o e^{−σ})``, skipped when
  ``σ < 0`` or ``α < 1/255``; compositing stops before the Gaussian that would
  bring the transmittance to ``<= 1e-4``;
* ``rgb = Σ c_i α_i T_i + T_final · background``; colours from SH of degree d
  (`jaxrig.gaussians.eval_sh`) plus 0.5, clamped at 0.

Nothing is truncated: every Gaussian that should reach a pixel does, unless the
intersection capacity ``max_intersections`` overflows, which is reported in
`RenderResult.overflow` / `RenderResult.truncated_pixels` (never silent).

Differentiation: every `Gaussians` field, ``intrinsics`` (focal and principal
point) and the pose. For the pose, pass ``pose_delta [6]`` (a jaxlie SE(3) tangent,
translation first): the camera used is ``SE3.exp(pose_delta) @ cam_from_world``,
so ``grad`` with respect to ``pose_delta`` at zero is the left-tangent gradient that
both Adam (apply ``jaxlie.manifold.rplus``-style updates) and LM (Jacobians of the
residuals w.r.t. the delta) need.

Not jitted here: callers ``jax.jit`` with ``width``, ``height`` and the keyword
sizes static (e.g. ``functools.partial`` or ``static_argnames``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from jax import Array

from jaxrig import tiles
from jaxrig.gaussians import Gaussians, sh_basis, sh_degree_of

__all__ = [
    "RenderResult", "count_intersections", "project_gaussians", "render", "render_rig",
    "visible_bucket",
]

NEAR_PLANE = 0.01
FAR_PLANE = 1e10
EPS2D = 0.3


class RenderResult(eqx.Module):
    """What `render` returns (add a leading ``[K]`` for `render_rig`)."""

    rgb: Array
    """``[H, W, 3]`` float colour, background blended in."""
    depth: Array
    """``[H, W]`` float expected camera z, ``Σ w_i z_i / alpha`` (0 where ``alpha = 0``)."""
    alpha: Array
    """``[H, W]`` float accumulated opacity ``1 − T_final``."""
    visible: Array
    """``[N]`` bool, the Gaussian passed every cull (alive and finite, in front of the
    near plane, ``det Σ₂ > 0``, ``o >= 1/255``, its box overlaps the image)."""
    radius: Array
    """``[N]`` int32 screen radius in pixels, ``max(rx, ry)`` (0 when not visible)."""
    means2d: Array
    """``[N, 2]`` float projected centres in pixels (0 when not visible)."""
    num_intersections: Array
    """``[]`` int32 (tile, Gaussian) bounding-box pairs: the ``max_intersections``
    capacity an exact render needs (pairs whose tile the ellipse cannot reach are
    dropped after that, before sorting)."""
    overflow: Array
    """``[]`` int32 pairs dropped because ``max_intersections`` was too small."""
    truncated_pixels: Array
    """``[]`` int32 pixels of tiles that lost Gaussians to the overflow (0 = exact)."""
    num_invalid: Array
    """``[]`` int32 live Gaussians dropped because a field was NaN/inf (or a zero quat)."""
    num_visible: Array
    """``[]`` int32 Gaussians that passed every cull (``sum(visible)``): the
    ``max_visible`` capacity an exact render needs."""
    visible_overflow: Array
    """``[]`` int32 visible Gaussians dropped because ``max_visible`` was too small (then
    ``truncated_pixels`` counts the whole view)."""


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_inputs(cam_from_world: jaxlie.SE3, intrinsics: Array, width, height):
    if not (isinstance(width, int | np.integer) and isinstance(height, int | np.integer)):
        raise TypeError(f"render: width and height must be Python ints, got {width!r}, {height!r}")
    if width <= 0 or height <= 0:
        raise ValueError(f"render: image size must be positive, got {width}x{height}")
    intrinsics = jnp.asarray(intrinsics)
    if intrinsics.shape != (4,):
        raise ValueError(
            f"render: intrinsics must be [4] (fx, fy, cx, cy), got {intrinsics.shape}"
        )
    pose = cam_from_world.wxyz_xyz
    if pose.shape != (7,):
        raise ValueError(f"render: cam_from_world must be one SE3, got batch {pose.shape[:-1]}")
    if _is_concrete(intrinsics):
        k = np.asarray(intrinsics)
        if not np.all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
            raise ValueError(f"render: focal lengths must be finite and positive, got {k}")
    else:
        bad = ~jnp.all(jnp.isfinite(intrinsics)) | (intrinsics[0] <= 0) | (intrinsics[1] <= 0)
        intrinsics = eqx.error_if(intrinsics, bad, "render: non-positive or non-finite focal")
    if _is_concrete(pose):
        if not np.all(np.isfinite(np.asarray(pose))):
            raise ValueError(f"render: cam_from_world is not finite: {np.asarray(pose)}")
    else:
        pose = eqx.error_if(pose, ~jnp.all(jnp.isfinite(pose)), "render: non-finite pose")
        cam_from_world = jaxlie.SE3(pose)
    return cam_from_world, intrinsics


@jax.custom_vjp
def _materialized(x):
    """Identity whose cotangent XLA must compute once, as an array, before using it.

    XLA:CPU otherwise fuses the whole projection backward (cotangents of the conic,
    mean and covariance columns) into each consumer of these cotangents and recomputes
    it per output element: once per quaternion component, once per scale, ... (about
    50 ms of a 3-camera 320x240 step's backward at 32k slots per camera).
    `lax.optimization_barrier` is dropped there and an identity loop is simplified
    away; a scatter through indices XLA cannot see is opaque to fusion, so the
    cotangents are materialised (one ``[L, ...]`` stack, a few MiB). ``x``: a pytree
    of equal-shape arrays.
    """
    return x


def _materialized_fwd(x):
    return x, None


def _materialized_bwd(_, ct):
    leaves, treedef = jax.tree.flatten(ct)
    stack = jnp.stack(leaves)
    rows = jnp.argsort(jnp.zeros(stack.shape[0], stack.dtype)).astype(jnp.int32)  # = iota
    stack = jnp.zeros_like(stack).at[rows].set(stack, unique_indices=True)
    return (jax.tree.unflatten(treedef, list(stack)),)


_materialized.defvjp(_materialized_fwd, _materialized_bwd)


def _cols(x: Array) -> list[Array]:
    """The last axis as a list of arrays (a split: its transpose is one concatenate,
    where per-column indexing would give one full-size pad per column)."""
    return [c[..., 0] for c in jnp.split(x, x.shape[-1], axis=-1)]


class _GaussianTerms(eqx.Module):
    """Camera-independent per-Gaussian quantities, sanitised (computed once per rig)."""

    valid: Array  # [N] alive and finite
    mean: list  # 3 × [N] world-frame mean
    rs: list  # 3 × 3 × [N] entries of R_q S (rotation times scales)
    opac: Array  # [N] sigmoid(opacity logit)
    sh: Array  # [N, S, 3] (0 where not valid)


def _gaussian_terms(g: Gaussians, valid: Array | None = None) -> _GaussianTerms:
    """Terms of ``g`` (fields with any leading dims, e.g. ``[N]`` or ``[K, M]``);
    ``valid`` defaults to alive and finite."""
    f = g.means.dtype
    if valid is None:
        valid = g.alive & g.finite_mask()
    v1 = valid[..., None]
    means = jnp.where(v1, g.means, 0.0)
    log_scales = jnp.where(v1, g.log_scales, 0.0)
    quats = jnp.where(v1, g.quats, jnp.array([1.0, 0.0, 0.0, 0.0], f))
    logits = jnp.where(valid, g.opacity_logits, 0.0)
    qw, qx, qy, qz = _cols(quats)
    inv = jax.lax.rsqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw * inv, qx * inv, qy * inv, qz * inv
    rq = [  # as `jaxrig.gaussians.quat_to_rotmat`, entry by entry
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    scale = _cols(jnp.exp(log_scales))
    rs = [[rq[i][j] * scale[j] for j in range(3)] for i in range(3)]
    # The projection's cotangents of R_q S and the mean are computed once (see
    # `_materialized`), not again inside the quaternion, scale and mean backward.
    rs, mean = _materialized((rs, _cols(means)))
    return _GaussianTerms(
        valid=valid,
        mean=mean,
        rs=rs,
        opac=jax.nn.sigmoid(logits),
        sh=jnp.where(valid[..., None, None], g.sh, 0.0),
    )


def _eval_sh_cols(sh: Array, dirs: list[Array] | None) -> list[Array]:
    """Colours ``3 × [N]`` (before +0.5 and the clamp) from ``sh [N, S, 3]`` at unit
    directions ``dirs`` (3 × [N]; None for degree 0), coefficient by coefficient."""
    k = sh.shape[-2]
    coef = [_cols(c[..., 0, :]) for c in jnp.split(sh, k, axis=-2)]  # k × 3 × [N]
    if k == 1:
        basis = [jnp.full(coef[0][0].shape, sh_basis(0, jnp.zeros((3,), sh.dtype))[0])]
    else:
        basis = _cols(sh_basis(sh_degree_of(k), jnp.stack(dirs, -1)).astype(sh.dtype))
    out = []
    for ch in range(3):
        acc = basis[0] * coef[0][ch]
        for i in range(1, k):
            acc = acc + basis[i] * coef[i][ch]
        out.append(acc)
    return out


def _project_terms(
    t: _GaussianTerms,
    sh: Array,
    cam_from_world: jaxlie.SE3,
    intrinsics: Array,
    width: int,
    height: int,
    antialiased: bool,
):
    """`project_gaussians` from precomputed `_GaussianTerms` (``sh [N, S, 3]``)."""
    f = t.opac.dtype
    rot = cam_from_world.rotation().as_matrix().astype(f)
    trans = cam_from_world.translation().astype(f)
    return _project_core(t, sh, rot, trans, jnp.asarray(intrinsics), width, height,
                         antialiased)


def _project_core(t: _GaussianTerms, sh: Array, rot: Array, trans: Array, intrinsics: Array,
                  width: int, height: int, antialiased: bool, cull=None):
    """`_project_terms` for a camera ``rot [3, 3, *b]``, ``trans [3, *b]``, ``intrinsics
    [4, *b]`` whose trailing dims ``b`` broadcast against the terms' columns (``()`` for
    one camera and ``[N]`` columns; ``(K, 1)`` for K cameras and ``[K, M]`` columns).

    ``cull``: optional ``(radii [*, 2] int32, visible [*] bool)`` computed before (by
    `_cull`, stop-gradient values): used as they are instead of recomputed, so the set
    of rendered Gaussians is exactly that of the full pass.
    """
    f = t.opac.dtype
    valid = t.valid
    mx, my, mz = t.mean
    x, y, z = (rot[i, 0] * mx + rot[i, 1] * my + rot[i, 2] * mz + trans[i] for i in range(3))
    in_front = valid & (z > NEAR_PLANE) & (z < FAR_PLANE)
    zs = jnp.where(in_front, z, 1.0)
    xs = jnp.where(in_front, x, 0.0)
    ys = jnp.where(in_front, y, 0.0)
    fx, fy, cx, cy = (intrinsics[i].astype(f) for i in range(4))
    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    tx = zs * jnp.clip(xs / zs, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = zs * jnp.clip(ys / zs, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    # Σ₂ = M Mᵀ with M = J R_cw R_q S, written out per entry ([N] arrays) so that XLA
    # fuses it (batched 3x3 matmuls and their transposes are slow on CPU).
    rs = [
        [sum(rot[i, k] * t.rs[k][j] for k in range(3)) for j in range(3)] for i in range(3)
    ]  # rs[i][j] = (R_cw R_q S)_ij
    j00, j02 = fx / zs, -fx * tx / (zs * zs)
    j11, j12 = fy / zs, -fy * ty / (zs * zs)
    m0 = [j00 * rs[0][j] + j02 * rs[2][j] for j in range(3)]
    m1 = [j11 * rs[1][j] + j12 * rs[2][j] for j in range(3)]
    cov00 = m0[0] * m0[0] + m0[1] * m0[1] + m0[2] * m0[2]
    cov11 = m1[0] * m1[0] + m1[1] * m1[1] + m1[2] * m1[2]
    b = m0[0] * m1[0] + m0[1] * m1[1] + m0[2] * m1[2]
    a = cov00 + EPS2D
    c = cov11 + EPS2D
    det = a * c - b * b
    ok_det = det > 0
    det_s = jnp.where(ok_det, det, 1.0)
    opac = t.opac
    if antialiased:
        det0 = cov00 * cov11 - b * b
        ratio_ok = ok_det & (det0 > 0)
        ratio = jnp.where(ratio_ok, det0 / det_s, 1.0)
        opac = opac * jnp.where(ratio_ok, jnp.sqrt(ratio), 0.0)
    u = fx * xs / zs + cx
    v = fy * ys / zs + cy

    o_sg = jax.lax.stop_gradient(opac)
    o_ok = o_sg >= tiles.ALPHA_MIN
    extend = jnp.minimum(3.33, jnp.sqrt(2.0 * jnp.log(jnp.where(o_ok, o_sg * 255.0, 1.0))))
    a_sg, c_sg = jax.lax.stop_gradient(a), jax.lax.stop_gradient(c)
    rx = jnp.ceil(extend * jnp.sqrt(jnp.where(ok_det, a_sg, 0.0)))
    ry = jnp.ceil(extend * jnp.sqrt(jnp.where(ok_det, c_sg, 0.0)))
    u_sg, v_sg = jax.lax.stop_gradient(u), jax.lax.stop_gradient(v)
    if cull is None:
        on_screen = (u_sg + rx > 0) & (u_sg - rx < width) & (v_sg + ry > 0) & (v_sg - ry < height)
        visible = in_front & ok_det & o_ok & ((rx > 0) | (ry > 0)) & on_screen
        visible &= jnp.isfinite(u_sg) & jnp.isfinite(v_sg) & jnp.isfinite(rx) & jnp.isfinite(ry)
        radii = jnp.where(visible[..., None], jnp.stack([rx, ry], -1), 0.0).astype(jnp.int32)
    else:
        radii, visible = cull
    if sh is None:  # visibility only (`_cull`)
        return None, radii, visible, valid

    if sh.shape[-2] > 1:
        campos = [-sum(rot[k, i] * trans[k] for k in range(3)) for i in range(3)]  # -Rᵀ t
        d = [mx - campos[0], my - campos[1], mz - campos[2]]
        n2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        inv = 1.0 / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))
        rgb = _eval_sh_cols(sh, [di * inv for di in d])
    else:
        rgb = _eval_sh_cols(sh, None)
    rgb = [jnp.maximum(ch + 0.5, 0.0) for ch in rgb]

    cols = [u, v, c / det_s, -b / det_s, a / det_s, opac] + rgb + [zs]
    params = jnp.where(visible[..., None], jnp.stack(cols, -1), 0.0)
    return params, radii, visible, valid


def project_gaussians(
    gaussians: Gaussians,
    cam_from_world: jaxlie.SE3,
    intrinsics: Array,
    width: int,
    height: int,
    antialiased: bool = False,
):
    """Project Gaussians to the image: the per-Gaussian half of `render`.

    Returns ``(params [N, 10], radii [N, 2] int32, visible [N] bool, valid [N] bool)``
    with ``params`` packed as `jaxrig.tiles` expects (zero rows where not visible)
    and ``valid`` = alive and finite. Every intermediate is finite whatever dead
    slots hold, so their cotangents are exactly zero. Written column by column
    (``[N]`` arrays): XLA:CPU fuses that forward and backward, where ``[N, 3, 3]``
    intermediates and per-column indexing cost a full-size array per access.
    """
    t = _gaussian_terms(gaussians)
    return _project_terms(t, t.sh, cam_from_world, intrinsics, width, height, antialiased)


def count_intersections(
    gaussians: Gaussians,
    cam_from_world: jaxlie.SE3,
    intrinsics: Array,
    width: int,
    height: int,
    *,
    antialiased: bool = False,
    tile_size: int = 8,
    per_tile: bool = False,
    with_visible: bool = False,
):
    """(tile, Gaussian) pairs an exact `render` of this view needs (cheap: no sort).

    Use it to pick the static ``max_intersections`` capacity (e.g. a power-of-two
    bucket). Returns ``[]`` int32, or ``[tiles_y, tiles_x]`` counts with ``per_tile``;
    with ``with_visible`` the pair ``(that, visible [] int32)``, the Gaussians that pass
    every cull (the ``max_visible`` an exact `render_rig` needs), from the same projection.
    """
    cam_from_world, intrinsics = _check_inputs(cam_from_world, intrinsics, width, height)
    params, radii, visible, _ = project_gaussians(
        gaussians, cam_from_world, intrinsics, width, height, antialiased
    )
    tx, ty = -(-width // tile_size), -(-height // tile_size)
    x0, x1, y0, y1 = tiles.tile_rects(tile_size, tx, ty, params[:, :2], radii, visible)
    if per_tile:
        pairs = tiles.tile_counts(tx, ty, x0, x1, y0, y1)
    else:
        pairs = jnp.sum((x1 - x0) * (y1 - y0)).astype(jnp.int32)
    return (pairs, jnp.sum(visible).astype(jnp.int32)) if with_visible else pairs


def _raster_config(
    n: int, width: int, height: int, tile_size: int, chunk: int, batch: int,
    max_intersections: int | None, num_views: int = 1,
) -> tiles.RasterConfig:
    """Static rasterizer settings for ``n`` Gaussian slots; ``max_intersections`` (tile
    pairs per view) defaults to ``16 n`` (at least 2^16), never more than every slot in
    every tile."""
    if max_intersections is None:
        nt = (-(-width // tile_size)) * (-(-height // tile_size))
        max_intersections = min(max(16 * n, 2**16), max(n * nt, 1))
    return tiles.RasterConfig(
        width=width,
        height=height,
        tile=tile_size,
        chunk=chunk,
        batch=batch,
        max_intersections=int(max_intersections),
        num_gaussians=n,
        num_views=num_views,
    )


def render(
    gaussians: Gaussians,
    cam_from_world: jaxlie.SE3,
    intrinsics: Array,
    width: int,
    height: int,
    background: Array | None = None,
    *,
    antialiased: bool = False,
    pose_delta: Array | None = None,
    tile_size: int = 8,
    chunk: int = 32,
    batch: int = 64,
    max_intersections: int | None = None,
    max_visible: int | None = None,
) -> RenderResult:
    """Render one camera exactly (gsplat semantics, see the module docstring).

    Args:
      gaussians: N capacity-padded Gaussians (world frame).
      cam_from_world: a single `jaxlie.SE3` (OpenCV camera axes).
      intrinsics: ``[4]`` float ``(fx, fy, cx, cy)`` in pixels (pixel centres at +0.5).
      width, height: image size, static Python ints (> 0).
      background: ``[3]`` float colour behind everything (default black).
      antialiased: Mip-Splatting opacity compensation.
      pose_delta: optional ``[6]`` SE(3) tangent; the camera is
        ``SE3.exp(pose_delta) @ cam_from_world``. Differentiate w.r.t. it at zero.
      tile_size, chunk, batch: static work decomposition (results do not depend on
        them beyond float rounding): square tiles of ``tile_size`` pixels; each tile's
        front-to-back list cut into units of ``chunk`` slots; ``batch`` units
        composited together (by the pure-JAX loops; the native CPU compositor walks
        tiles whole). 64 (against 32), measured with the pure-JAX loops: the same
        forward time and a faster backward on 2 cores (the bench's 3-camera training
        step at 320x240 with 64k pairs a camera: 192 -> 183 ms; 160x120 103 -> 95 ms;
        80x60 unchanged).
      max_intersections: static capacity of the (tile, Gaussian) list; default
        ``max(16 N, 65536)`` capped at ``N × tiles`` (the exact worst case). Overflow
        is reported; size it with `count_intersections` (e.g. a power-of-two bucket).
      max_visible: optional static capacity of visible Gaussians (see `render_rig`):
        only they are sorted, binned and differentiated; overflow is reported in
        ``visible_overflow``. ``None``: all N slots.

    Returns:
      A `RenderResult`. Bad input (non-positive size or focal, non-finite pose)
      raises ``ValueError`` when concrete, or an `eqx.error_if` error under jit.
    """
    cam_from_world, intrinsics = _check_inputs(cam_from_world, intrinsics, width, height)
    f = gaussians.means.dtype
    if pose_delta is not None:
        cam_from_world = jaxlie.SE3.exp(jnp.asarray(pose_delta)) @ cam_from_world
    bg = jnp.zeros((3,), f) if background is None else jnp.asarray(background, f)
    if max_visible is not None and int(max_visible) < gaussians.capacity:
        res = _render_rig_compact(
            gaussians, cam_from_world.wxyz_xyz[None], jnp.zeros((1, 6), f), intrinsics[None],
            bg[None], None, width, height, antialiased, tile_size, chunk, batch,
            max_intersections, int(max_visible))
        return jax.tree.map(lambda x: x[0], res)
    cfg = _raster_config(gaussians.capacity, width, height, tile_size, chunk, batch,
                         max_intersections)
    return _render_cfg(gaussians, cam_from_world, intrinsics, bg, cfg, antialiased)


def _render_cfg(gaussians, cam_from_world, intrinsics, bg, cfg, antialiased) -> RenderResult:
    params, radii, visible, valid = project_gaussians(
        gaussians, cam_from_world, intrinsics, cfg.width, cfg.height, antialiased
    )
    p_sg = jax.lax.stop_gradient(params)
    binning = tiles.bin_gaussians(
        cfg, p_sg[:, :2], radii, p_sg[:, 9], visible, conics=p_sg[:, 2:5], opacities=p_sg[:, 5]
    )
    rgbd, trans = tiles.composite(cfg, binning, params)
    return _result(gaussians, bg, rgbd, trans, params[..., :2], radii, visible, valid,
                   binning)


def _check_rig_inputs(cam_from_world: jaxlie.SE3, intrinsics: Array, width, height):
    """`_check_inputs` for ``[K]`` cameras; returns ``(poses [K, 7], intrinsics [K, 4])``."""
    pose = jnp.asarray(cam_from_world.wxyz_xyz)
    intrinsics = jnp.asarray(intrinsics)
    if pose.ndim != 2 or pose.shape[-1] != 7:
        raise ValueError(f"render_rig: cam_from_world must be an SE3 batch [K], got {pose.shape}")
    k = pose.shape[0]
    if intrinsics.shape != (k, 4):
        raise ValueError(f"render_rig: intrinsics must be [{k}, 4], got {intrinsics.shape}")
    if _is_concrete(pose) and _is_concrete(intrinsics):
        for i in range(k):
            try:
                _check_inputs(jaxlie.SE3(pose[i]), intrinsics[i], width, height)
            except ValueError as e:
                raise ValueError(f"{e} (camera {i})") from None
        return pose, intrinsics
    _check_inputs(jaxlie.SE3(jnp.zeros(7).at[0].set(1.0)), jnp.ones(4), width, height)  # sizes
    bad = ~jnp.all(jnp.isfinite(intrinsics)) | jnp.any(intrinsics[:, :2] <= 0)
    intrinsics = eqx.error_if(intrinsics, bad, "render_rig: non-positive or non-finite focal")
    pose = eqx.error_if(pose, ~jnp.all(jnp.isfinite(pose)), "render_rig: non-finite pose")
    return pose, intrinsics


def render_rig(
    gaussians: Gaussians,
    cam_from_world: jaxlie.SE3,
    intrinsics: Array,
    width: int,
    height: int,
    background: Array | None = None,
    *,
    antialiased: bool = False,
    pose_delta: Array | None = None,
    sh: Array | None = None,
    tile_size: int = 8,
    chunk: int = 32,
    batch: int = 64,
    max_intersections: int | None = None,
    max_visible: int | None = None,
) -> RenderResult:
    """`render` of the K cameras of one rig timestep, composited as one pool of work.

    All K cameras share the Gaussians and one image size (``width``, ``height``).
    Projection and binning are vmapped over the cameras; the K views' work units are
    then pooled (`jaxrig.tiles.pool_views`) and composited by one loop, so the cost
    follows the total intersection count of the rig (no per-camera padding, and no
    ``vmap`` of the compositing loops, whose batched trip counts would make every
    camera run the longest camera's loop with full-buffer selects).

    Args:
      gaussians: shared by all cameras.
      cam_from_world: `jaxlie.SE3` of batch shape ``[K]``.
      intrinsics: ``[K, 4]``.
      background: ``[3]`` (shared) or ``[K, 3]``.
      pose_delta: optional ``[K, 6]`` per-camera tangent deltas (as in `render`).
      sh: optional ``[K, N, S, 3]`` per-camera SH coefficients used instead of
        ``gaussians.sh`` (e.g. colours baked for each camera; ``S`` may differ from
        the Gaussians' own coefficient count).
      tile_size, chunk, batch, max_intersections: as in `render`;
        ``max_intersections`` is per camera.
      max_visible: optional static capacity M of visible Gaussians per camera. Given,
        a cheap forward-only cull pass over all N slots finds each camera's visible
        Gaussians (the ``visible`` of the result), their first M (by index) are
        gathered and only they are projected with gradients, depth-sorted, binned and
        composited: the per-slot cost (sorts, expansion, the projection's forward and
        backward) follows M instead of N, and the backward pass scatters to the N
        slots once per field (not per camera). Same image and gradients as without
        it unless a camera sees more than M Gaussians: then the excess is dropped,
        counted in ``visible_overflow`` and the whole view is reported in
        ``truncated_pixels``; size it from ``num_visible`` (a power-of-two bucket,
        see `visible_bucket`). ``None`` or ``>= N``: no compaction (all N slots, as
        before; when most slots are visible the cull pass and gathers only add cost).

    Returns:
      A `RenderResult` whose every field has a leading ``[K]``. Equal to K separate
      `render` calls up to float rounding.
    """
    pose, intrinsics = _check_rig_inputs(cam_from_world, intrinsics, width, height)
    k = pose.shape[0]
    f = gaussians.means.dtype
    bg = jnp.zeros((3,), f) if background is None else jnp.asarray(background, f)
    bg = jnp.broadcast_to(bg, (k, 3))
    delta = jnp.zeros((k, 6), f) if pose_delta is None else jnp.asarray(pose_delta)
    if max_visible is not None and int(max_visible) < gaussians.capacity:
        return _render_rig_compact(gaussians, pose, delta, intrinsics, bg, sh, width, height,
                                   antialiased, tile_size, chunk, batch, max_intersections,
                                   int(max_visible))
    cfg = _raster_config(gaussians.capacity, width, height, tile_size, chunk, batch,
                         max_intersections, num_views=k)

    # Projection per camera in a Python loop (K is small and static): under a vmap, the
    # backward pass would sum the K cameras' cotangents of every shared Gaussian
    # quantity with reductions over the camera axis, which XLA:CPU runs far slower
    # than the K-term adds an unrolled loop gives.
    # The camera-independent terms are computed once for all cameras.
    terms = _gaussian_terms(gaussians)
    views = []
    for i in range(k):
        cam = jaxlie.SE3.exp(delta[i]) @ jaxlie.SE3(pose[i])
        sh_i = terms.sh if sh is None else jnp.where(terms.valid[:, None, None], sh[i], 0.0)
        views.append(_project_terms(terms, sh_i, cam, intrinsics[i], width, height, antialiased))
    params, radii, visible, valid = (jnp.stack(x) for x in zip(*views, strict=True))
    p_sg = jax.lax.stop_gradient(params)

    def bin_one(p, r, v):
        return tiles.bin_gaussians(
            cfg, p[:, :2], r, p[:, 9], v, conics=p[:, 2:5], opacities=p[:, 5]
        )

    binning = jax.vmap(bin_one)(p_sg, radii, visible)
    rgbd, trans = tiles.composite(cfg, tiles.pool_views(cfg, binning), params)
    return _result(gaussians, bg, rgbd, trans, params[..., :2], radii, visible, valid,
                   binning)


def _rig_cameras(pose: Array, delta: Array, intrinsics: Array, f):
    """``rot [3, 3, K, 1]``, ``trans [3, K, 1]``, ``intrinsics [4, K, 1]`` of the K cameras
    ``SE3.exp(delta) @ pose`` (trailing dims broadcast against ``[K, M]`` columns)."""

    def one(p, d):
        cam = jaxlie.SE3.exp(d) @ jaxlie.SE3(p)
        return cam.rotation().as_matrix().astype(f), cam.translation().astype(f)

    rot, trans = jax.vmap(one)(pose, delta)
    return (jnp.moveaxis(rot, 0, -1)[..., None], jnp.moveaxis(trans, 0, -1)[..., None],
            jnp.moveaxis(intrinsics.astype(f), 0, -1)[..., None])


def _compact(mask: Array, m: int) -> tuple[Array, Array]:
    """``(idx [m] int32, count [])``: the first ``m`` True positions of ``mask [N]`` in
    increasing order (``N`` past the count) and the number of True entries."""
    n = mask.shape[0]
    csum = jnp.cumsum(mask.astype(jnp.int32))
    idx = jnp.searchsorted(csum, jnp.arange(1, m + 1, dtype=jnp.int32), side="left")
    return jnp.minimum(idx, n).astype(jnp.int32), csum[-1]


def visible_bucket(num_visible, headroom: float = 1.25, minimum: int = 1024) -> int:
    """Power-of-two ``max_visible`` ``>= headroom × num_visible`` (host int or array, e.g.
    the ``num_visible`` of a `RenderResult`; the maximum over cameras is used)."""
    need = max(int(np.ceil(float(np.max(np.asarray(num_visible))) * headroom)), minimum)
    return 1 << (need - 1).bit_length()


def _render_rig_compact(gaussians, pose, delta, intrinsics, bg, sh, width, height, antialiased,
                        tile_size, chunk, batch, max_intersections, m) -> RenderResult:
    """`render_rig` with each camera's visible Gaussians compacted into ``m`` slots."""
    n = gaussians.capacity
    k = pose.shape[0]
    m = max(1, min(m, n))
    f = gaussians.means.dtype
    sg = jax.lax.stop_gradient
    rot, trans, intr = _rig_cameras(pose, delta, intrinsics, f)

    # Cull pass: forward only, all N slots, all K cameras at once ([K, N] columns).
    g_sg = jax.tree.map(sg, gaussians)
    valid = g_sg.alive & g_sg.finite_mask()
    t_sg = _gaussian_terms(jax.tree.map(lambda x: x[None], g_sg), valid=valid[None])  # [1, N]
    _, radii_n, vis_n, _ = _project_core(t_sg, None, sg(rot), sg(trans), sg(intr), width,
                                         height, antialiased)
    vis_n = jnp.broadcast_to(vis_n, (k, n))
    radii_n = jnp.broadcast_to(radii_n, (k, n, 2))
    idx, count = jax.vmap(_compact, in_axes=(0, None))(vis_n, m)  # [K, M], [K]
    used = idx < n
    gi = jnp.minimum(idx, n - 1)
    radii_c = jnp.where(used[..., None], jnp.take_along_axis(radii_n, gi[..., None], 1), 0)

    # Differentiable pass over the K·M gathered slots only (one gather per field, so
    # the backward pass scatters each field to the N slots once).
    if sh is None:
        sh_c = gaussians.sh[gi]
    else:
        sh_c = jnp.take_along_axis(jnp.asarray(sh), gi[:, :, None, None], axis=1)
    sub = Gaussians(
        means=gaussians.means[gi],
        log_scales=gaussians.log_scales[gi],
        quats=gaussians.quats[gi],
        opacity_logits=gaussians.opacity_logits[gi],
        sh=sh_c,
        alive=used,
    )
    terms = _gaussian_terms(sub, valid=used)  # visible implies alive and finite
    params, radii_c, vis_c, _ = _project_core(terms, terms.sh, rot, trans, intr, width, height,
                                              antialiased, cull=(radii_c, used))

    if max_intersections is None:  # render's default for the N-slot capacity
        max_intersections = _raster_config(n, width, height, tile_size, chunk, batch,
                                           None).max_intersections
    cfg = _raster_config(m, width, height, tile_size, chunk, batch, max_intersections,
                         num_views=k)
    p_sg = sg(params)

    def bin_one(p, r, v):
        return tiles.bin_gaussians(
            cfg, p[:, :2], r, p[:, 9], v, conics=p[:, 2:5], opacities=p[:, 5]
        )

    binning = jax.vmap(bin_one)(p_sg, radii_c, vis_c)
    rgbd, tr = tiles.composite(cfg, tiles.pool_views(cfg, binning), params)

    flat = jnp.where(used, jnp.arange(k, dtype=jnp.int32)[:, None] * n + idx, k * n)
    means2d = jnp.zeros((k * n, 2), f).at[flat.reshape(-1)].set(
        params[..., :2].reshape(-1, 2), mode="drop").reshape(k, n, 2)
    v_over = jnp.maximum(count - m, 0).astype(jnp.int32)
    res = _result(gaussians, bg, rgbd, tr, means2d, radii_n, vis_n,
                  jnp.broadcast_to(valid, (k, n)), binning, count.astype(jnp.int32),
                  v_over)
    return res


def _result(gaussians, bg, rgbd, trans, means2d, radii, visible, valid, binning,
            num_visible=None, visible_overflow=None):
    """`RenderResult` from composited ``rgbd [..., H, W, 4]`` and ``trans [..., H, W]``."""
    alpha = 1.0 - trans
    a_ok = alpha > 0
    depth = jnp.where(a_ok, rgbd[..., 3] / jnp.where(a_ok, alpha, 1.0), 0.0)
    rgb = rgbd[..., :3] + trans[..., None] * bg[..., None, None, :]
    if num_visible is None:
        num_visible = jnp.sum(visible, axis=-1).astype(jnp.int32)
        visible_overflow = jnp.zeros_like(num_visible)
    hw = trans.shape[-2] * trans.shape[-1]
    truncated = jnp.where(visible_overflow > 0, hw, binning.truncated_pixels)
    return RenderResult(
        rgb=rgb,
        depth=depth,
        alpha=alpha,
        visible=visible,
        radius=jnp.max(radii, axis=-1),
        means2d=means2d,
        num_intersections=binning.num_intersections,
        overflow=binning.overflow,
        truncated_pixels=truncated.astype(jnp.int32),
        num_invalid=jnp.sum(jnp.broadcast_to(gaussians.alive, valid.shape) & ~valid,
                            axis=-1).astype(jnp.int32),
        num_visible=num_visible,
        visible_overflow=visible_overflow,
    )
