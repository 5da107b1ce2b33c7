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

__all__ = ["AMBIENT", "DIFFUSE", "render_image", "render_view", "visible_primitives"]

AMBIENT = 0.55
DIFFUSE = 0.45
_EPS_T = 1e-4  # minimal ray parameter (m): hits closer than this are ignored


def _safe_inv(x: Array) -> Array:
    return 1.0 / jnp.where(jnp.abs(x) < 1e-12, jnp.where(x < 0, -1e-12, 1e-12), x)


def _rotate_to_box(cos_yaw, sin_yaw, x, y):
    """World xy to box-local xy (``box_from_world`` rotation about z)."""
    return cos_yaw * x + sin_yaw * y, -sin_yaw * x + cos_yaw * y


def _box_slabs(rel, half, cos_yaw, sin_yaw, dirs):
    """Per-axis entry/exit ray parameters against one box per ray (or broadcast).

    Args:
      rel: ``[..., 3]`` ray origin minus box centre, world frame.
      half: ``[..., 3]`` half size; cos_yaw, sin_yaw: ``[...]``.
      dirs: ``[..., 3]`` unit ray directions, world frame.

    Returns: ``(near [..., 3], far [..., 3], o_local [..., 3], d_local [..., 3])``.
    """
    ox, oy = _rotate_to_box(cos_yaw, sin_yaw, rel[..., 0], rel[..., 1])
    dx, dy = _rotate_to_box(cos_yaw, sin_yaw, dirs[..., 0], dirs[..., 1])
    o_l = jnp.stack([ox, oy, rel[..., 2]], -1)
    d_l = jnp.stack([dx, dy, dirs[..., 2]], -1)
    inv = _safe_inv(d_l)
    mid = -o_l * inv
    spread = half * jnp.abs(inv)
    return mid - spread, mid + spread, o_l, d_l


def _cast_boxes(boxes, count, origin, dirs):
    """Nearest hit among the first ``count`` boxes, per ray.

    Works on separate coordinate arrays (``dirs``: a tuple of three ``[N]`` arrays,
    world frame) so XLA fuses each box test into one loop over the rays; stacking
    ``[N, 3]`` intermediates here was 20x slower.

    Returns ``(t [N], index [N] int32)``, ``t = inf`` where no box is hit.
    """
    dx, dy, dz = dirs
    inv_dz = _safe_inv(dz)

    def body(i, carry):
        t_best, i_best = carry
        rel = origin - boxes["centre"][i]
        h = boxes["half_size"][i]
        cy, sy = boxes["cos_yaw"][i], boxes["sin_yaw"][i]
        lx, ly = _rotate_to_box(cy, sy, rel[0], rel[1])
        ldx, ldy = _rotate_to_box(cy, sy, dx, dy)
        idx, idy = _safe_inv(ldx), _safe_inv(ldy)
        mx, my, mz = -lx * idx, -ly * idy, -rel[2] * inv_dz
        sx, sy_, sz = h[0] * jnp.abs(idx), h[1] * jnp.abs(idy), h[2] * jnp.abs(inv_dz)
        t_near = jnp.maximum(jnp.maximum(mx - sx, my - sy_), mz - sz)
        t_far = jnp.minimum(jnp.minimum(mx + sx, my + sy_), mz + sz)
        t = jnp.where((t_near <= t_far) & (t_near > _EPS_T), t_near, jnp.inf)
        better = t < t_best
        return jnp.where(better, t, t_best), jnp.where(better, i, i_best)

    n = dx.shape[0]
    init = (jnp.full((n,), jnp.inf, jnp.float32), jnp.zeros((n,), jnp.int32))
    return jax.lax.fori_loop(0, count, body, init)


def _cylinder_t(rel, radius, height, dirs, inv_dz):
    """Ray parameters of the side (outer root) and of the two caps of a vertical cylinder.

    Args: rel ``[..., 3]`` origin minus base centre; radius, height ``[...]``;
      dirs ``[..., 3]``; inv_dz ``[...]``.
    Returns: ``(t_side, t_top, t_bottom)``, each ``[...]``, inf where not hit.
    """
    ox, oy, oz = rel[..., 0], rel[..., 1], rel[..., 2]
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    a = jnp.maximum(dx * dx + dy * dy, 1e-12)
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - radius * radius
    disc = b * b - a * c
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    z_side = oz + t_side * dz
    side_ok = (disc > 0) & (t_side > _EPS_T) & (z_side >= 0) & (z_side <= height)
    t_side = jnp.where(side_ok, t_side, jnp.inf)

    def cap(z_cap):
        t = (z_cap - oz) * inv_dz
        px, py = ox + t * dx, oy + t * dy
        ok = (t > _EPS_T) & (px * px + py * py <= radius * radius)
        return jnp.where(ok, t, jnp.inf)

    return t_side, cap(height), cap(jnp.zeros_like(height))


def _cast_cylinders(cyl, count, origin, dirs, inv_dz):
    """Nearest cylinder hit per ray: ``(t [N], index [N] int32)``."""
    n = dirs.shape[0]

    def body(i, carry):
        t_best, i_best = carry
        rel = (origin - cyl["base"][i])[None, :]
        ts = _cylinder_t(rel, cyl["radius"][i], cyl["height"][i], dirs, inv_dz)
        t = jnp.minimum(jnp.minimum(ts[0], ts[1]), ts[2])
        better = t < t_best
        return jnp.where(better, t, t_best), jnp.where(better, i, i_best)

    init = (jnp.full((n,), jnp.inf, jnp.float32), jnp.zeros((n,), jnp.int32))
    return jax.lax.fori_loop(0, count, body, init)


def _unpack(texel: Array) -> Array:
    chans = [(texel >> s) & jnp.uint32(255) for s in (0, 8, 16)]
    return jnp.stack(chans, -1).astype(jnp.float32) / 255.0


def _bilinear(tex, mat, level, s, t):
    """Bilinear lookup ``[N, 3]`` of material ``mat [N]`` at integer ``level [N]``.

    ``s, t [N]`` are texture coordinates (``[0, 1)`` spans the image; t = 0 is row 0).
    """
    off = tex["level_offset"][mat, level]
    size = tex["level_size"][mat, level]
    w, h = size[..., 0], size[..., 1]
    wrap = tex["wrap"][mat]
    x = s * w.astype(jnp.float32) - 0.5
    y = t * h.astype(jnp.float32) - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    # Clamped materials: left of / above the first texel centre use that texel alone.
    fx = jnp.where(~wrap & (x0 < 0), 0.0, fx)
    fy = jnp.where(~wrap & (y0 < 0), 0.0, fy)
    xi = jnp.where(wrap, jnp.mod(x0, w), jnp.clip(x0, 0, w - 1))
    yi = jnp.where(wrap, jnp.mod(y0, h), jnp.clip(y0, 0, h - 1))
    quad = tex["texels"][off + yi * w + xi]  # [N, 4]
    c = [_unpack(quad[:, k]) for k in range(4)]
    fx, fy = fx[:, None], fy[:, None]
    top = c[0] * (1 - fx) + c[1] * fx
    bottom = c[2] * (1 - fx) + c[3] * fx
    return top * (1 - fy) + bottom * fy


def _trilinear(tex, mat, s, t, lod):
    """Mip-mapped lookup ``[N, 3]``; ``lod [N]`` in levels (0 = full resolution)."""
    top_level = (tex["num_levels"][mat] - 1).astype(jnp.float32)
    lod = jnp.clip(lod, 0.0, top_level)
    l0 = jnp.floor(lod)
    frac = (lod - l0)[:, None]
    l0 = l0.astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, top_level.astype(jnp.int32))
    return _bilinear(tex, mat, l0, s, t) * (1 - frac) + _bilinear(tex, mat, l1, s, t) * frac


def _box_surface(boxes, idx, origin, dirs, t):
    """Face coordinates of box hits. Returns ``(u, v, group, is_side, normal_world)``."""
    take = lambda a: a[idx]
    rel = origin[None, :] - take(boxes["centre"])
    half = take(boxes["half_size"])
    cy, sy = take(boxes["cos_yaw"]), take(boxes["sin_yaw"])
    near, _, o_l, d_l = _box_slabs(rel, half, cy, sy, dirs)
    axis = jnp.argmax(near, axis=-1)
    p = o_l + t[:, None] * d_l
    sign = -jnp.sign(jnp.take_along_axis(d_l, axis[:, None], -1)[:, 0])
    sign = jnp.where(sign == 0, 1.0, sign)
    hx, hy, hz = half[:, 0], half[:, 1], half[:, 2]
    px, py, pz = p[:, 0], p[:, 1], p[:, 2]
    u = jnp.where(axis == 0, jnp.where(sign > 0, hy + py, hy - py),
                  jnp.where(axis == 1, jnp.where(sign > 0, hx - px, hx + px), hx + px))
    v = jnp.where(axis == 2, hy + py, hz + pz)
    n_local = jax.nn.one_hot(axis, 3, dtype=jnp.float32) * sign[:, None]
    nx = cy * n_local[:, 0] - sy * n_local[:, 1]
    ny = sy * n_local[:, 0] + cy * n_local[:, 1]
    normal = jnp.stack([nx, ny, n_local[:, 2]], -1)
    return u, v, axis.astype(jnp.int32), axis != 2, normal


def _cylinder_surface(cyl, idx, origin, dirs, t, inv_dz):
    """Coordinates of cylinder hits: ``(u, v, part (0 side, 1 cap), is_side, normal)``."""
    base, radius, height = cyl["base"][idx], cyl["radius"][idx], cyl["height"][idx]
    rel = origin[None, :] - base
    t_side, _, _ = _cylinder_t(rel, radius, height, dirs, inv_dz)
    is_side = t_side <= t * (1 + 1e-6)
    p = rel + t[:, None] * dirs
    ang = jnp.arctan2(p[:, 1], p[:, 0]) + jnp.pi
    u = jnp.where(is_side, radius * ang, p[:, 0] + radius)
    v = jnp.where(is_side, p[:, 2], p[:, 1] + radius)
    r_safe = jnp.maximum(radius, 1e-6)
    side_n = jnp.stack([p[:, 0] / r_safe, p[:, 1] / r_safe, jnp.zeros_like(u)], -1)
    cap_n = jnp.stack([jnp.zeros_like(u), jnp.zeros_like(u), jnp.sign(p[:, 2] - 0.5 * height)], -1)
    normal = jnp.where(is_side[:, None], side_n, cap_n)
    return u, v, jnp.where(is_side, 0, 1).astype(jnp.int32), is_side, normal


def _sky(sky, dirs):
    """Sky colour ``[N, 3]`` for unit directions ``[N, 3]`` (world frame)."""
    elev = jnp.clip(dirs[:, 2], 0.0, 1.0)[:, None]
    grad = sky["horizon"][None, :] + (sky["zenith"] - sky["horizon"])[None, :] * elev**0.6
    glow = jnp.maximum(dirs @ sky["sun_direction"], 0.0)[:, None]
    return jnp.clip(grad + 0.25 * glow**32, 0.0, 1.0)


def render_image(
    tex: dict,
    boxes: dict,
    box_count: Array,
    cylinders: dict,
    cylinder_count: Array,
    ground: dict,
    sky: dict,
    world_from_cam: jaxlie.SE3,
    intrinsics: Array,
    *,
    width: int,
    height: int,
    supersample: int = 3,
) -> tuple[Array, Array]:
    """Ray-cast one pinhole image. Pure JAX; jit with static ``width/height/supersample``.

    Args:
      tex: `Scene.device_textures`.
      boxes: dict of ``centre [B, 3]``, ``half_size [B, 3]``, ``cos_yaw [B]``, ``sin_yaw
        [B]``, ``material [B, 3]``, ``tex_scale [B, 3, 2]``, ``tex_offset [B, 3, 2]``.
      box_count: int32 scalar; only the first ``box_count`` boxes are cast against.
      cylinders: dict of ``base [C, 3]``, ``radius [C]``, ``height [C]``, ``material [C,
        2]``, ``tex_scale [C, 2, 2]``, ``tex_offset [C, 2, 2]``; first ``cylinder_count``.
      ground: dict of ``material []``, ``tex_scale [2]``, ``tex_offset [2]``.
      sky: dict of ``horizon [3]``, ``zenith [3]``, ``sun_direction [3]``.
      world_from_cam: camera pose, OpenCV camera axes, world z up.
      intrinsics: ``[4]`` ``(fx, fy, cx, cy)`` pixels.

    Returns:
      ``rgb [height, width, 3]`` float32 in [0, 1] (box-filtered over the pixel) and
      ``depth [height, width]`` float32 camera-frame z of the pixel-centre ray, inf on sky.
    """
    if supersample < 1 or supersample % 2 == 0:
        raise ValueError(f"supersample must be odd and >= 1, got {supersample}")
    ss = supersample
    offs = (jnp.arange(ss, dtype=jnp.float32) + 0.5) / ss
    u = (jnp.arange(width, dtype=jnp.float32)[:, None] + offs[None, :]).reshape(-1)
    v = (jnp.arange(height, dtype=jnp.float32)[:, None] + offs[None, :]).reshape(-1)
    uu, vv = jnp.meshgrid(u, v, indexing="xy")  # [H*ss, W*ss]
    fx, fy, cx, cy = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3]
    d_cam = jnp.stack([(uu - cx) / fx, (vv - cy) / fy, jnp.ones_like(uu)], -1).reshape(-1, 3)
    rot = world_from_cam.rotation().as_matrix()
    dirs = d_cam @ rot.T
    dirs = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    origin = world_from_cam.translation()
    inv_dz = _safe_inv(dirs[:, 2])

    t_box, i_box = _cast_boxes(boxes, box_count, origin, (dirs[:, 0], dirs[:, 1], dirs[:, 2]))
    t_cyl, i_cyl = _cast_cylinders(cylinders, cylinder_count, origin, dirs, inv_dz)
    t_gnd = jnp.where(dirs[:, 2] < -1e-9, -origin[2] * inv_dz, jnp.inf)
    t_gnd = jnp.where(t_gnd > _EPS_T, t_gnd, jnp.inf)
    t = jnp.minimum(jnp.minimum(t_box, t_cyl), t_gnd)
    kind = jnp.where(t_box <= t, 0, jnp.where(t_cyl <= t, 1, 2))  # 0 box, 1 cyl, 2 ground
    hit = jnp.isfinite(t)
    t_safe = jnp.where(hit, t, 1.0)

    bu, bv, bgroup, bside, bn = _box_surface(boxes, i_box, origin, dirs, t_safe)
    cu, cv, cpart, cside, cn = _cylinder_surface(cylinders, i_cyl, origin, dirs, t_safe, inv_dz)
    p_world = origin[None, :] + t_safe[:, None] * dirs
    is_box, is_cyl = kind == 0, kind == 1
    u_m = jnp.where(is_box, bu, jnp.where(is_cyl, cu, p_world[:, 0]))
    v_m = jnp.where(is_box, bv, jnp.where(is_cyl, cv, p_world[:, 1]))
    side = jnp.where(is_box, bside, jnp.where(is_cyl, cside, False))
    normal = jnp.where(is_box[:, None], bn, jnp.where(is_cyl[:, None], cn,
                                                      jnp.array([0.0, 0.0, 1.0])[None, :]))
    mat = jnp.where(is_box, boxes["material"][i_box, bgroup],
                    jnp.where(is_cyl, cylinders["material"][i_cyl, cpart], ground["material"]))
    scale = jnp.where(is_box[:, None], boxes["tex_scale"][i_box, bgroup],
                      jnp.where(is_cyl[:, None], cylinders["tex_scale"][i_cyl, cpart],
                                ground["tex_scale"][None, :]))
    offset = jnp.where(is_box[:, None], boxes["tex_offset"][i_box, bgroup],
                       jnp.where(is_cyl[:, None], cylinders["tex_offset"][i_cyl, cpart],
                                 ground["tex_offset"][None, :]))
    s_tex = u_m * scale[:, 0] + offset[:, 0]
    t_tex = v_m * scale[:, 1] + offset[:, 1]
    t_tex = jnp.where(side, 1.0 - t_tex, t_tex)

    base = tex["level_size"][mat, 0].astype(jnp.float32)
    texel_m = jnp.maximum(1.0 / jnp.maximum(jnp.abs(scale[:, 0]) * base[:, 0], 1e-9),
                          1.0 / jnp.maximum(jnp.abs(scale[:, 1]) * base[:, 1], 1e-9))
    cos_inc = jnp.maximum(jnp.abs(jnp.sum(normal * dirs, -1)), 0.02)
    footprint = t_safe / (ss * jnp.minimum(fx, fy)) / cos_inc
    lod = jnp.log2(jnp.maximum(footprint / texel_m, 1e-6))
    albedo = _trilinear(tex, mat, s_tex, t_tex, lod)
    light = AMBIENT + DIFFUSE * jnp.maximum(normal @ sky["sun_direction"], 0.0)
    colour = jnp.where(hit[:, None], albedo * light[:, None], _sky(sky, dirs))

    rgb = colour.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    z_cam = t * (dirs @ rot[:, 2])
    z_cam = jnp.where(hit, z_cam, jnp.inf).reshape(height, ss, width, ss)
    depth = z_cam[:, ss // 2, :, ss // 2]
    return rgb.astype(jnp.float32), depth.astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("width", "height", "supersample"))
def _render_image_jit(tex, boxes, nb, cyl, nc, ground, sky, world_from_cam_matrix, intr,
                      *, width, height, supersample):
    world_from_cam = jaxlie.SE3.from_matrix(world_from_cam_matrix)
    return render_image(tex, boxes, nb, cyl, nc, ground, sky, world_from_cam, intr,
                        width=width, height=height, supersample=supersample)


def visible_primitives(
    corners_world: np.ndarray, cam_from_world: np.ndarray, intrinsics, width: int, height: int
) -> np.ndarray:
    """Conservative frustum culling: ``[P]`` bool, False only if surely out of view.

    Args:
      corners_world: ``[P, 8, 3]`` bounding-box corners of each primitive (world).
      cam_from_world: ``[4, 4]`` matrix, OpenCV camera axes.
      intrinsics: ``(fx, fy, cx, cy)``.

    A primitive is culled when all its corners lie outside one of the five planes
    (the four image borders, widened by 2 px, and the camera plane z = 0).
    """
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    p = corners_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    m = 2.0
    planes = [
        z,
        fx * x + (cx + m) * z,
        (width + m - cx) * z - fx * x,
        fy * y + (cy + m) * z,
        (height + m - cy) * z - fy * y,
    ]
    outside = np.zeros(p.shape[0], bool)
    for val in planes:
        outside |= np.all(val < 0, axis=1)
    return ~outside


def _as_matrix(pose) -> np.ndarray:
    if isinstance(pose, jaxlie.SE3):
        return np.asarray(pose.as_matrix(), np.float64)
    m = np.asarray(pose, np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"pose must be a jaxlie.SE3 or a [4, 4] matrix, got shape {m.shape}")
    return m


def _select(arrays: dict, keep: np.ndarray) -> dict:
    """Visible primitives first; the array sizes stay fixed (one compile per scene)."""
    order = np.concatenate([np.nonzero(keep)[0], np.nonzero(~keep)[0]])
    return {k: jnp.asarray(v[order]) for k, v in arrays.items()}


@functools.lru_cache(maxsize=8)
def _primitive_tables(scene: Scene):
    b, c = scene.boxes, scene.cylinders
    boxes = {
        "centre": b.centre.astype(np.float32),
        "half_size": b.half_size.astype(np.float32),
        "cos_yaw": np.cos(b.yaw).astype(np.float32),
        "sin_yaw": np.sin(b.yaw).astype(np.float32),
        "material": b.material.astype(np.int32),
        "tex_scale": b.tex_scale.astype(np.float32),
        "tex_offset": b.tex_offset.astype(np.float32),
    }
    cyl = {
        "base": c.base.astype(np.float32),
        "radius": c.radius.astype(np.float32),
        "height": c.height.astype(np.float32),
        "material": c.material.astype(np.int32),
        "tex_scale": c.tex_scale.astype(np.float32),
        "tex_offset": c.tex_offset.astype(np.float32),
    }
    ground = {
        "material": jnp.asarray(scene.ground_material, jnp.int32),
        "tex_scale": jnp.asarray(scene.ground_tex_scale, jnp.float32),
        "tex_offset": jnp.asarray(scene.ground_tex_offset, jnp.float32),
    }
    sky = {k: jnp.asarray(getattr(scene.sky, k), jnp.float32)
           for k in ("horizon", "zenith", "sun_direction")}
    return boxes, cyl, ground, sky, b.corners(), c.corners()


def render_view(
    scene: Scene,
    cam_from_world,
    intrinsics,
    width: int,
    height: int,
    supersample: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Render any camera pose of ``scene`` (on or off the trajectory).

    Args:
      scene: from `build_scene`.
      cam_from_world: ``jaxlie.SE3`` or ``[4, 4]`` matrix; OpenCV camera axes (x right,
        y down, z forward), world frame z up.
      intrinsics: ``(fx, fy, cx, cy)`` in pixels, pixel centres at +0.5.
      width, height: image size in pixels (> 0).
      supersample: odd number of samples per pixel side (3 = 3x3 samples).

    Returns:
      ``rgb [height, width, 3]`` float32 in [0, 1] (no exposure gain or noise) and
      ``depth [height, width]`` float32 z-depth in metres, ``inf`` where only sky is hit.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    cam_from_world = _as_matrix(cam_from_world)
    intr = np.asarray(intrinsics, np.float64).reshape(4)
    boxes, cyl, ground, sky, box_corners, cyl_corners = _primitive_tables(scene)
    keep_b = visible_primitives(box_corners, cam_from_world, intr, width, height)
    keep_c = visible_primitives(cyl_corners, cam_from_world, intr, width, height)
    world_from_cam = jnp.asarray(np.linalg.inv(cam_from_world), jnp.float32)
    rgb, depth = _render_image_jit(
        scene.device_textures,
        _select(boxes, keep_b),
        jnp.asarray(int(keep_b.sum()), jnp.int32),
        _select(cyl, keep_c),
        jnp.asarray(int(keep_c.sum()), jnp.int32),
        ground,
        sky,
        world_from_cam,
        jnp.asarray(intr, jnp.float32),
        width=int(width),
        height=int(height),
        supersample=int(supersample),
    )
    return np.asarray(rgb), np.asarray(depth)
