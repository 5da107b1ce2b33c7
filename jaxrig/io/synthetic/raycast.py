"""Ray casting of the analytic scene in JAX: geometry, textures, shading, depth.

Entirely independent of the splatting code. One call renders one pinhole camera:
``supersample x supersample`` rays per pixel on a regular grid at offsets
``(i + 0.5) / supersample`` inside the pixel (pixel ``(u, v)`` covers
``[u, u + 1) x [v, v + 1)``, its centre at ``+0.5`` as in `jaxrig.camera`), colours
averaged with equal weights (a box filter). ``supersample`` must be odd, so the
middle ray of each pixel passes through the pixel centre; the GT depth is that
ray's camera-frame z (not the ray length), ``inf`` where it hits only sky.

Textures are mip-mapped and sampled trilinearly at the level matching each ray's
footprint on the surface (the footprint of one sub-sample, stretched by
``1 / |cos(incidence)|``), so textures do not alias under minification.

Shading is Lambertian (view independent): ``albedo * (ambient + diffuse * max(0,
n . sun))``, no shadows. The sky is a function of the ray direction only.

Public entry points: `render_view` (host wrapper: culling + one jitted call) and
`render_image` (the pure JAX function, not jitted, for callers that jit themselves).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from jax import Array

from jaxrig.io.synthetic.geometry import Scene

__all__ = [
    "AMBIENT",
    "DIFFUSE",
    "TILE",
    "render_image",
    "render_view",
    "tile_grid",
    "visible_primitives",
]

AMBIENT = 0.55
DIFFUSE = 0.45
_EPS_T = 1e-4  # minimal ray parameter (m): hits closer than this are ignored
_MIN_COS = 0.02  # incidence cosine floor for the texture footprint

# Columns of the per-face table (one row per box face group, cylinder part, ground).
_F_MAT, _F_SU, _F_SV, _F_OU, _F_OV, _F_TEXEL, _F_TOP, _F_WRAP = range(8)

# The kernels below work on separate ``[N]`` arrays per coordinate ("structure of
# arrays"): stacking ``[N, 3]`` intermediates made XLA's CPU loops ~20x slower.


def _safe_inv(x: Array) -> Array:
    return 1.0 / jnp.where(jnp.abs(x) < 1e-12, jnp.where(x < 0, -1e-12, 1e-12), x)


def _rotate_to_box(cos_yaw, sin_yaw, x, y):
    """World xy to box-local xy (``box_from_world`` rotation about z)."""
    return cos_yaw * x + sin_yaw * y, -sin_yaw * x + cos_yaw * y


def _box_slabs(g, origin, dirs):
    """Slab test of rays against boxes.

    Args:
      g: box parameters, each ``[]`` or ``[N]``: ``(cx, cy, cz, hx, hy, hz, cos, sin)``.
      origin: ``[3]`` ray origin (world).
      dirs: ``(dx, dy, dz)`` each ``[N]``, unit directions (world).

    Returns: ``(near (3 x [N]), far (3 x [N]), o_local (3), d_local (3))`` in the box frame.
    """
    cx, cy, cz, hx, hy, hz, cos_yaw, sin_yaw = g
    dx, dy, dz = dirs
    lox, loy = _rotate_to_box(cos_yaw, sin_yaw, origin[0] - cx, origin[1] - cy)
    loz = origin[2] - cz
    ldx, ldy = _rotate_to_box(cos_yaw, sin_yaw, dx, dy)
    o_l, d_l = (lox, loy, loz), (ldx, ldy, dz)
    near, far = [], []
    for o, d, h in zip(o_l, d_l, (hx, hy, hz), strict=True):
        inv = _safe_inv(d)
        mid, spread = -o * inv, h * jnp.abs(inv)
        near.append(mid - spread)
        far.append(mid + spread)
    return near, far, o_l, d_l


def _cast_boxes(box_geom, order, count, origin, dirs):
    """Nearest hit among boxes ``order[:count]`` (rows of ``box_geom [B, 8]``), per ray.

    Returns ``(t [N], index [N] int32)`` (index into ``box_geom``), ``t = inf`` on a miss.
    """

    def body(i, carry):
        t_best, i_best = carry
        j = order[i]
        g = box_geom[j]
        near, far, _, _ = _box_slabs(tuple(g[k] for k in range(8)), origin, dirs)
        t_near = jnp.maximum(jnp.maximum(near[0], near[1]), near[2])
        t_far = jnp.minimum(jnp.minimum(far[0], far[1]), far[2])
        t = jnp.where((t_near <= t_far) & (t_near > _EPS_T), t_near, jnp.inf)
        better = t < t_best
        return jnp.where(better, t, t_best), jnp.where(better, j, i_best)

    n = dirs[0].shape[0]
    init = (jnp.full((n,), jnp.inf, jnp.float32), jnp.zeros((n,), jnp.int32))
    return jax.lax.fori_loop(0, count, body, init)


def _cylinder_t(g, origin, dirs, inv_a, inv_dz):
    """Ray parameters ``(t_side, t_top, t_bottom)`` ``[N]`` of vertical cylinders.

    ``g = (bx, by, bz, radius, height)`` (scalars or ``[N]``); ``inv_a = 1 / (dx^2 +
    dy^2)`` and ``inv_dz = 1 / dz`` per ray. inf where not hit (outer root only: the
    camera is never inside a cylinder).
    """
    bx, by, bz, radius, height = g
    dx, dy, dz = dirs
    ox, oy, oz = origin[0] - bx, origin[1] - by, origin[2] - bz
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - c / inv_a
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) * inv_a
    z_side = oz + t_side * dz
    side_ok = (disc > 0) & (t_side > _EPS_T) & (z_side >= 0) & (z_side <= height)
    t_side = jnp.where(side_ok, t_side, jnp.inf)

    def cap(z_cap):
        t = (z_cap - oz) * inv_dz
        px, py = ox + t * dx, oy + t * dy
        ok = (t > _EPS_T) & (px * px + py * py <= radius * radius)
        return jnp.where(ok, t, jnp.inf)

    return t_side, cap(height), cap(0.0)


def _cast_cylinders(cyl_geom, order, count, origin, dirs, inv_a, inv_dz):
    """Nearest hit among cylinders ``order[:count]`` of ``cyl_geom [C, 5]``: ``(t, index)``."""

    def body(i, carry):
        t_best, i_best = carry
        j = order[i]
        g = cyl_geom[j]
        ts = _cylinder_t(tuple(g[k] for k in range(5)), origin, dirs, inv_a, inv_dz)
        t = jnp.minimum(jnp.minimum(ts[0], ts[1]), ts[2])
        better = t < t_best
        return jnp.where(better, t, t_best), jnp.where(better, j, i_best)

    n = dirs[0].shape[0]
    init = (jnp.full((n,), jnp.inf, jnp.float32), jnp.zeros((n,), jnp.int32))
    return jax.lax.fori_loop(0, count, body, init)


def _box_surface(box_geom, idx, origin, dirs, t):
    """Hit coordinates on the winning boxes ``idx [N]``.

    Returns ``(u, v, axis, normal (3 x [N]))``: face coordinates in metres (see
    `geometry`), the local axis of the face normal (0, 1, 2) and the world normal.
    """
    g = box_geom[idx]  # [N, 8]
    cols = tuple(g[:, k] for k in range(8))
    near, _, o_l, d_l = _box_slabs(cols, origin, dirs)
    is_x = (near[0] >= near[1]) & (near[0] >= near[2])
    is_y = ~is_x & (near[1] >= near[2])
    is_z = ~is_x & ~is_y
    d_axis = jnp.where(is_x, d_l[0], jnp.where(is_y, d_l[1], d_l[2]))
    sign = jnp.where(d_axis > 0, -1.0, 1.0)
    px, py, pz = (o + t * d for o, d in zip(o_l, d_l, strict=True))
    hx, hy, hz, cos_yaw, sin_yaw = cols[3], cols[4], cols[5], cols[6], cols[7]
    pos = sign > 0
    u = jnp.where(is_x, jnp.where(pos, hy + py, hy - py),
                  jnp.where(is_y, jnp.where(pos, hx - px, hx + px), hx + px))
    v = jnp.where(is_z, hy + py, hz + pz)
    nlx, nly = jnp.where(is_x, sign, 0.0), jnp.where(is_y, sign, 0.0)
    normal = (cos_yaw * nlx - sin_yaw * nly, sin_yaw * nlx + cos_yaw * nly,
              jnp.where(is_z, sign, 0.0))
    axis = jnp.where(is_x, 0, jnp.where(is_y, 1, 2))
    return u, v, axis, normal


def _fast_atan2(y: Array, x: Array) -> Array:
    """``atan2(y, x)`` to ~1e-5 rad (odd minimax polynomial after octant reduction).

    A few times cheaper than ``jnp.arctan2`` on XLA:CPU; it only parametrises the
    texture around a cylinder, and it is a fixed function of the 3D point, so the
    tiny error is identical in every view.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax
    a = jnp.where(swap, ax, ay) / jnp.maximum(jnp.maximum(ax, ay), 1e-30)
    a2 = a * a
    r = a * (0.99997726 + a2 * (-0.33262347 + a2 * (0.19354346 + a2 * (-0.11643287
             + a2 * (0.05265332 - a2 * 0.01172120)))))
    r = jnp.where(swap, 0.5 * jnp.pi - r, r)
    r = jnp.where(x < 0, jnp.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _cylinder_surface(cyl_geom, idx, origin, dirs, t, inv_a, inv_dz):
    """Hit coordinates on the winning cylinders: ``(u, v, is_cap, normal (3 x [N]))``."""
    g = cyl_geom[idx]
    bx, by, bz, radius, height = (g[:, k] for k in range(5))
    t_side, _, _ = _cylinder_t((bx, by, bz, radius, height), origin, dirs, inv_a, inv_dz)
    is_side = t_side <= t * (1 + 1e-6)
    px, py, pz = (origin[k] - b + t * d for k, b, d in zip(range(3), (bx, by, bz), dirs,
                                                          strict=True))
    u = jnp.where(is_side, radius * (_fast_atan2(py, px) + jnp.pi), px + radius)
    v = jnp.where(is_side, pz, py + radius)
    inv_r = 1.0 / jnp.maximum(radius, 1e-6)
    normal = (jnp.where(is_side, px * inv_r, 0.0), jnp.where(is_side, py * inv_r, 0.0),
              jnp.where(is_side, 0.0, jnp.where(pz > 0.5 * height, 1.0, -1.0)))
    return u, v, ~is_side, normal


def _unpack(texel: Array) -> tuple[Array, Array, Array]:
    """``[N]`` packed uint32 texels to ``(r, g, b)``, each ``[N]`` float32 in [0, 1]."""
    return tuple(((texel >> s) & jnp.uint32(255)).astype(jnp.float32) * (1.0 / 255.0)
                 for s in (0, 8, 16))


def _bilinear(tex, mat, level, s, t, wrap):
    """Bilinear lookup ``(r, g, b)`` ``[N]`` of material ``mat [N]`` at ``level [N]``.

    ``s, t [N]``: texture coordinates, already reduced to ``[0, 1)`` where ``wrap``.
    """
    row = tex["levels"][mat, level]  # [N, 3]: offset, width, height
    off, w, h = row[:, 0], row[:, 1], row[:, 2]
    x = s * w.astype(jnp.float32) - 0.5
    y = t * h.astype(jnp.float32) - 0.5
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0f, y - y0f
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
    # Wrapping: texel -1 is the last one. Clamping: before the first texel centre,
    # use that texel alone; the quads already repeat the edge texel past the end.
    fx = jnp.where(~wrap & (x0 < 0), 0.0, fx)
    fy = jnp.where(~wrap & (y0 < 0), 0.0, fy)
    xi = jnp.where(x0 < 0, jnp.where(wrap, w - 1, 0), jnp.minimum(x0, w - 1))
    yi = jnp.where(y0 < 0, jnp.where(wrap, h - 1, 0), jnp.minimum(y0, h - 1))
    quad = tex["texels"][off + yi * w + xi]  # [N, 4]
    c00, c10, c01, c11 = (_unpack(quad[:, k]) for k in range(4))
    w00, w10, w01, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
    return tuple(w00 * c00[k] + w10 * c10[k] + w01 * c01[k] + w11 * c11[k] for k in range(3))


def _trilinear(tex, mat, s, t, lod, top_level, wrap):
    """Mip-mapped lookup ``(r, g, b)`` ``[N]``; ``lod [N]`` in levels (0 = full size)."""
    lod = jnp.clip(lod, 0.0, top_level)
    l0f = jnp.floor(lod)
    frac = lod - l0f
    l0 = l0f.astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, top_level.astype(jnp.int32))
    c0 = _bilinear(tex, mat, l0, s, t, wrap)
    c1 = _bilinear(tex, mat, l1, s, t, wrap)
    return tuple(a + (b - a) * frac for a, b in zip(c0, c1, strict=True))


def _sky(sky, dirs):
    """Sky colour ``(r, g, b)`` ``[N]`` for unit directions (3 x ``[N]``, world frame)."""
    dx, dy, dz = dirs
    elev = jnp.sqrt(jnp.clip(dz, 0.0, 1.0))  # a gentle gradient, steepest at the horizon
    sun = sky["sun_direction"]
    glow = jnp.maximum(dx * sun[0] + dy * sun[1] + dz * sun[2], 0.0)
    glow = 0.25 * (glow * glow) ** 16
    return tuple(jnp.clip(sky["horizon"][k] + (sky["zenith"][k] - sky["horizon"][k]) * elev
                          + glow, 0.0, 1.0) for k in range(3))


TILE = (16, 64)
"""Pixel rows x columns of one tile. Rays are cast tile by tile (all sub-samples of a
tile at once), so each per-primitive pass stays in cache, and each tile only tests the
primitives whose bounding box can reach its sub-frustum."""


def tile_grid(width: int, height: int, tile=TILE) -> tuple[int, int]:
    """``(tiles down, tiles across)`` covering a ``width x height`` image."""
    return -(-height // tile[0]), -(-width // tile[1])


def render_image(
    tex: dict,
    box_geom: Array,
    box_order: Array,
    box_count: Array,
    cyl_geom: Array,
    cyl_order: Array,
    cyl_count: Array,
    faces: Array,
    sky: dict,
    world_from_cam: jaxlie.SE3,
    intrinsics: Array,
    *,
    width: int,
    height: int,
    supersample: int = 3,
) -> tuple[Array, Array]:
    """Ray-cast one pinhole image. Pure JAX; jit with static ``width/height/supersample``.

    The image is cut into `TILE`-sized tiles, row-major, ``n = prod(tile_grid(width,
    height))`` of them; tile k casts its rays against boxes ``box_order[k, :box_count[k]]``
    and cylinders ``cyl_order[k, :cyl_count[k]]`` only (see `render_view` for the
    conservative culling that fills these; ``arange`` and full counts cast everything).

    Args:
      tex: ``{"texels": [T, 4] uint32, "levels": [M, L, 3] int32}`` (see `atlas`).
      box_geom: ``[B, 8]`` float32 rows ``(cx, cy, cz, hx, hy, hz, cos(yaw), sin(yaw))``.
      box_order: ``[n, B]`` int32; box_count: ``[n]`` int32.
      cyl_geom: ``[C, 5]`` float32 rows ``(base x, y, z, radius, height)``.
      cyl_order: ``[n, C]`` int32; cyl_count: ``[n]`` int32.
      faces: ``[3 B + 2 C + 1, 8]`` float32 rows ``(material, su, sv, ou, ov, texel
        metres, top mip level, wrap)``: box i's faces normal to local axis a at row
        ``3 i + a``, cylinder j's side / cap at ``3 B + 2 j + (0 | 1)``, ground last.
      sky: ``{"horizon": [3], "zenith": [3], "sun_direction": [3]}``.
      world_from_cam: camera pose, OpenCV camera axes, world z up.
      intrinsics: ``[4]`` ``(fx, fy, cx, cy)`` pixels.

    Returns:
      ``rgb [height, width, 3]`` float32 in [0, 1] (box-filtered over the pixel) and
      ``depth [height, width]`` float32 camera-frame z of the pixel-centre ray, inf on sky.
    """
    if supersample < 1 or supersample % 2 == 0:
        raise ValueError(f"supersample must be odd and >= 1, got {supersample}")
    th, tw = TILE
    n_down, n_across = tile_grid(width, height)

    def tile(args):
        k, b_order, b_count, c_order, c_count = args
        row0, col0 = (k // n_across) * th, (k % n_across) * tw
        return _render_tile(tex, box_geom, b_order, b_count, cyl_geom, c_order, c_count, faces,
                            sky, world_from_cam, intrinsics, row0, col0, supersample)

    ids = jnp.arange(n_down * n_across, dtype=jnp.int32)
    rgb, depth = jax.lax.map(tile, (ids, box_order, box_count, cyl_order, cyl_count))
    rgb = rgb.reshape(n_down, n_across, th, tw, 3).transpose(0, 2, 1, 3, 4)
    depth = depth.reshape(n_down, n_across, th, tw).transpose(0, 2, 1, 3)
    rgb = rgb.reshape(n_down * th, n_across * tw, 3)[:height, :width]
    depth = depth.reshape(n_down * th, n_across * tw)[:height, :width]
    return rgb, depth


def _render_tile(tex, box_geom, box_order, box_count, cyl_geom, cyl_order, cyl_count, faces,
                 sky, world_from_cam, intrinsics, row0, col0, ss):
    """`render_image` for one `TILE` at pixel ``(row0, col0)``: ``[th, tw, 3]``, ``[th, tw]``."""
    height, width = TILE
    n_box, n_cyl = box_geom.shape[0], cyl_geom.shape[0]
    offs = (jnp.arange(ss, dtype=jnp.float32) + 0.5) / ss
    u = (jnp.arange(width, dtype=jnp.float32)[:, None] + offs[None, :]).reshape(-1)
    v = (jnp.arange(height, dtype=jnp.float32)[:, None] + offs[None, :]).reshape(-1)
    uu, vv = jnp.meshgrid(u + col0.astype(jnp.float32), v + row0.astype(jnp.float32),
                          indexing="xy")  # [th * ss, tw * ss]
    fx, fy, cx, cy = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
    xc, yc = ((uu - cx) / fx).reshape(-1), ((vv - cy) / fy).reshape(-1)
    rot = world_from_cam.rotation().as_matrix()
    raw = [rot[k, 0] * xc + rot[k, 1] * yc + rot[k, 2] for k in range(3)]
    inv_len = jax.lax.rsqrt(raw[0] * raw[0] + raw[1] * raw[1] + raw[2] * raw[2])
    dirs = tuple(r * inv_len for r in raw)
    origin = world_from_cam.translation()
    inv_dz = _safe_inv(dirs[2])
    inv_a = 1.0 / jnp.maximum(dirs[0] * dirs[0] + dirs[1] * dirs[1], 1e-12)

    t_box, i_box = _cast_boxes(box_geom, box_order, box_count, origin, dirs)
    t_cyl, i_cyl = _cast_cylinders(cyl_geom, cyl_order, cyl_count, origin, dirs, inv_a, inv_dz)
    t_gnd = jnp.where(dirs[2] < -1e-9, -origin[2] * inv_dz, jnp.inf)
    t_gnd = jnp.where(t_gnd > _EPS_T, t_gnd, jnp.inf)
    t = jnp.minimum(jnp.minimum(t_box, t_cyl), t_gnd)
    hit = jnp.isfinite(t)
    is_box = hit & (t_box <= t)
    is_cyl = hit & ~is_box & (t_cyl <= t)
    t_safe = jnp.where(hit, t, 1.0)

    bu, bv, b_axis, bn = _box_surface(box_geom, i_box, origin, dirs, t_safe)
    cu, cv, c_cap, cn = _cylinder_surface(cyl_geom, i_cyl, origin, dirs, t_safe, inv_a, inv_dz)
    gx, gy = (origin[k] + t_safe * dirs[k] for k in range(2))
    pick = lambda b, c, g: jnp.where(is_box, b, jnp.where(is_cyl, c, g))
    u_m, v_m = pick(bu, cu, gx), pick(bv, cv, gy)
    normal = tuple(pick(bn[k], cn[k], float(k == 2)) for k in range(3))
    side = pick(b_axis != 2, ~c_cap, False)
    face = pick(3 * i_box + b_axis, 3 * n_box + 2 * i_cyl + c_cap.astype(jnp.int32),
                3 * n_box + 2 * n_cyl)
    row = faces[face]  # [N, 8]
    mat = row[:, _F_MAT].astype(jnp.int32)
    wrap = row[:, _F_WRAP] > 0.5
    s_tex = u_m * row[:, _F_SU] + row[:, _F_OU]
    t_tex = v_m * row[:, _F_SV] + row[:, _F_OV]
    t_tex = jnp.where(side, 1.0 - t_tex, t_tex)
    s_tex = jnp.where(wrap, s_tex - jnp.floor(s_tex), s_tex)
    t_tex = jnp.where(wrap, t_tex - jnp.floor(t_tex), t_tex)

    cos_inc = jnp.abs(normal[0] * dirs[0] + normal[1] * dirs[1] + normal[2] * dirs[2])
    footprint = t_safe / (ss * jnp.minimum(fx, fy) * jnp.maximum(cos_inc, _MIN_COS))
    lod = jnp.log2(jnp.maximum(footprint / row[:, _F_TEXEL], 1e-6))
    albedo = _trilinear(tex, mat, s_tex, t_tex, lod, row[:, _F_TOP], wrap)
    sun = sky["sun_direction"]
    lambert = jnp.maximum(normal[0] * sun[0] + normal[1] * sun[1] + normal[2] * sun[2], 0.0)
    light = AMBIENT + DIFFUSE * lambert
    sky_rgb = _sky(sky, dirs)
    colour = [jnp.where(hit, a * light, c) for a, c in zip(albedo, sky_rgb, strict=True)]
    rgb = jnp.stack([c.reshape(height, ss, width, ss).mean(axis=(1, 3)) for c in colour], -1)
    z_cam = jnp.where(hit, t * inv_len, jnp.inf).reshape(height, ss, width, ss)
    depth = z_cam[:, ss // 2, :, ss // 2]
    return rgb.astype(jnp.float32), depth.astype(jnp.float32)




@functools.partial(jax.jit, static_argnames=("width", "height", "supersample"))
def _render_image_jit(tex, box_geom, box_order, box_count, cyl_geom, cyl_order, cyl_count, faces,
                      sky, world_from_cam_matrix, intr, *, width, height, supersample):
    world_from_cam = jaxlie.SE3.from_matrix(world_from_cam_matrix)
    return render_image(tex, box_geom, box_order, box_count, cyl_geom, cyl_order, cyl_count,
                        faces, sky, world_from_cam, intr, width=width, height=height,
                        supersample=supersample)


def _outside_planes(corners_world, cam_from_world, intrinsics, x0, x1, y0, y1):
    """Conservative frustum test for image rectangles ``[x0, x1] x [y0, y1]``.

    Args:
      corners_world: ``[P, 8, 3]`` bounding-box corners (world).
      x0, x1: ``[A]`` column bounds (pixels); y0, y1: ``[D]`` row bounds.

    Returns ``[D, A, P]`` bool, True where a primitive surely misses that sub-frustum:
    all its corners lie outside one of its planes (camera plane z = 0 or a side).
    """
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    p = corners_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    x, y, z = p[None, ..., 0], p[None, ..., 1], p[None, ..., 2]  # [1, P, 8]
    col = lambda a: np.asarray(a, np.float64)[:, None, None]
    left = np.all(fx * x + (cx - col(x0)) * z < 0, -1)  # [A, P]
    right = np.all((col(x1) - cx) * z - fx * x < 0, -1)
    top = np.all(fy * y + (cy - col(y0)) * z < 0, -1)  # [D, P]
    bottom = np.all((col(y1) - cy) * z - fy * y < 0, -1)
    behind = np.all(z < 0, -1)  # [1, P]
    return (top | bottom)[:, None, :] | (left | right | behind)[None, :, :]


def visible_primitives(
    corners_world: np.ndarray, cam_from_world: np.ndarray, intrinsics, width: int, height: int,
    tile=None,
) -> np.ndarray:
    """Conservative frustum culling: False only where a primitive is surely out of view.

    Args:
      corners_world: ``[P, 8, 3]`` bounding-box corners of each primitive (world).
      cam_from_world: ``[4, 4]`` matrix, OpenCV camera axes.
      intrinsics: ``(fx, fy, cx, cy)``.
      tile: None for the whole image (returns ``[P]``), or ``(rows, cols)`` (returns
        ``[n_tiles, P]`` for the row-major tiles of `render_image`).

    Each frustum is widened by 1 px on every side.
    """
    th, tw = (height, width) if tile is None else tile
    n_down, n_across = -(-height // th), -(-width // tw)
    x0 = np.arange(n_across) * tw - 1.0
    y0 = np.arange(n_down) * th - 1.0
    out = _outside_planes(corners_world, cam_from_world, intrinsics, x0, x0 + tw + 2.0, y0,
                          y0 + th + 2.0)
    vis = ~out.reshape(n_down * n_across, -1)
    return vis[0] if tile is None else vis


def _as_matrix(pose) -> np.ndarray:
    if isinstance(pose, jaxlie.SE3):
        return np.asarray(pose.as_matrix(), np.float64)
    m = np.asarray(pose, np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose must be a jaxlie.SE3 or a [4, 4] matrix, got shape {m.shape}")
    return m


def _face_rows(atlas, material, scale, offset) -> np.ndarray:
    """``[..., 8]`` face-table rows (see `render_image`) for materials ``[...]``."""
    base = atlas.level_size[material, 0].astype(np.float64)  # [..., 2] (w, h)
    texel = np.maximum(1.0 / np.maximum(np.abs(scale[..., 0]) * base[..., 0], 1e-9),
                       1.0 / np.maximum(np.abs(scale[..., 1]) * base[..., 1], 1e-9))
    top = atlas.num_levels[material] - 1
    return np.stack([material, scale[..., 0], scale[..., 1], offset[..., 0], offset[..., 1],
                     texel, top, atlas.wrap[material]], -1).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _scene_tables(scene: Scene):
    """Host-side tables of ``scene``: geometry rows, face rows, corners, device textures."""
    b, c, a = scene.boxes, scene.cylinders, scene.atlas
    box_geom = np.concatenate([b.centre, b.half_size, np.cos(b.yaw)[:, None],
                               np.sin(b.yaw)[:, None]], 1).astype(np.float32)
    cyl_geom = np.concatenate([c.base, c.radius[:, None], c.height[:, None]], 1).astype(np.float32)
    box_faces = _face_rows(a, b.material, b.tex_scale, b.tex_offset)  # [B, 3, 8]
    cyl_faces = _face_rows(a, c.material, c.tex_scale, c.tex_offset)  # [C, 2, 8]
    ground = _face_rows(a, np.asarray(scene.ground_material), scene.ground_tex_scale,
                        scene.ground_tex_offset)  # [8]
    levels = np.concatenate([a.level_offset[..., None], a.level_size], -1).astype(np.int32)
    tex = {"texels": jnp.asarray(a.texels), "levels": jnp.asarray(levels)}
    sky = {k: jnp.asarray(getattr(scene.sky, k), jnp.float32)
           for k in ("horizon", "zenith", "sun_direction")}
    faces = np.concatenate([box_faces.reshape(-1, 8), cyl_faces.reshape(-1, 8), ground[None]])
    return dict(box_geom=jnp.asarray(box_geom), cyl_geom=jnp.asarray(cyl_geom),
                faces=jnp.asarray(faces), tex=tex, sky=sky, box_corners=b.corners(),
                cyl_corners=c.corners())


def render_view(
    scene: Scene,
    cam_from_world,
    intrinsics,
    width: int,
    height: int,
    supersample: int = 3,
    cull: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Render any camera pose of ``scene`` (on or off the trajectory).

    Args:
      scene: from `build_scene`.
      cam_from_world: ``jaxlie.SE3`` or ``[4, 4]`` matrix; OpenCV camera axes (x right,
        y down, z forward), world frame z up.
      intrinsics: ``(fx, fy, cx, cy)`` in pixels, pixel centres at +0.5.
      width, height: image size in pixels (> 0).
      supersample: odd number of samples per pixel side (3 = 3x3 samples).
      cull: skip, per tile, the primitives whose bounding box surely misses the tile's
        frustum (conservative: the image is the same; False casts against everything).

    Returns:
      ``rgb [height, width, 3]`` float32 in [0, 1] (no exposure gain or noise) and
      ``depth [height, width]`` float32 z-depth in metres, ``inf`` where only sky is hit.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    cam_from_world = _as_matrix(cam_from_world)
    intr = np.asarray(intrinsics, np.float64).reshape(4)
    tables = _scene_tables(scene)
    n_tiles = int(np.prod(tile_grid(width, height)))
    orders = []
    for corners in (tables["box_corners"], tables["cyl_corners"]):
        if cull:
            vis = visible_primitives(corners, cam_from_world, intr, width, height, TILE)
        else:
            vis = np.ones((n_tiles, corners.shape[0]), bool)
        order = np.argsort(~vis, axis=1, kind="stable").astype(np.int32)
        orders += [jnp.asarray(order), jnp.asarray(vis.sum(1).astype(np.int32))]
    rgb, depth = _render_image_jit(
        tables["tex"],
        tables["box_geom"],
        *orders[:2],
        tables["cyl_geom"],
        *orders[2:],
        tables["faces"],
        tables["sky"],
        jnp.asarray(np.linalg.inv(cam_from_world), jnp.float32),
        jnp.asarray(intr, jnp.float32),
        width=int(width),
        height=int(height),
        supersample=int(supersample),
    )
    return np.asarray(rgb), np.asarray(depth)
