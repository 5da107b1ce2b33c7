"""Tests of `jaxrig.render` against the slow per-pixel reference and finite differences."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from jax import enable_x64
from jax.test_util import check_grads
from reference_render import reference_render

from jaxrig import tiles
from jaxrig.gaussians import Gaussians
from jaxrig.render import _render_cfg, count_intersections, render, render_rig

W, H = 40, 30
N = 32
# Small chunks and batches, so that tiles own several work units even in tiny scenes.
SIZES = dict(tile_size=16, chunk=8, batch=4)
INTR = np.array([34.0, 36.0, 19.3, 15.6], np.float32)
BG = np.array([0.2, 0.5, 0.7], np.float32)


def make_scene(seed, n=N, n_alive=None, deg=1, dtype=jnp.float32, zlo=0.5, zhi=6.0):
    ks = jax.random.split(jax.random.PRNGKey(seed), 6)
    lo = jnp.array([-2.0, -1.5, zlo])
    hi = jnp.array([2.0, 1.5, zhi])
    means = jax.random.uniform(ks[0], (n, 3), minval=lo, maxval=hi)
    n_alive = n if n_alive is None else n_alive
    g = Gaussians(
        means=means,
        log_scales=jax.random.uniform(ks[1], (n, 3), minval=-2.5, maxval=-0.8),
        quats=jax.random.normal(ks[2], (n, 4)),
        opacity_logits=jax.random.normal(ks[3], (n,)) * 1.5,
        sh=jax.random.normal(ks[4], (n, (deg + 1) ** 2, 3)) * 0.4,
        alive=jnp.arange(n) < n_alive,
    )
    return jax.tree.map(lambda x: x.astype(dtype) if x.dtype != bool else x, g)


def set_rows(g, rows, **fields):
    """Overwrite some fields of Gaussians ``rows`` (list of ints)."""
    rows = jnp.asarray(rows)
    for name, val in fields.items():
        arr = getattr(g, name)
        g = eqx.tree_at(lambda t, n=name: getattr(t, n), g, arr.at[rows].set(val))
    return g


POSE = jaxlie.SE3.from_rotation_and_translation(
    jaxlie.SO3.from_rpy_radians(0.05, -0.03, 0.02), jnp.array([0.05, -0.02, 0.1])
)


@functools.partial(jax.jit, static_argnames=("width", "height", "antialiased"))
def _render_jit(g, pose, intr, bg, width=W, height=H, antialiased=False):
    return render(g, pose, intr, width, height, bg, antialiased=antialiased, **SIZES)


def _scene_cases():
    base = make_scene(0)
    cases = {"random": base}
    # Behind the camera, straddling the near plane, just in front of it.
    cases["near_plane"] = set_rows(
        base,
        [0, 1, 2, 3, 4],
        means=jnp.array(
            [[0.0, 0.0, -1.0], [0.1, 0.0, 0.005], [0.0, 0.1, 0.02], [0.3, 0.2, 0.15], [0, 0, 0.0]]
        ),
        log_scales=jnp.full((5, 3), -1.0),
    )
    # Partly off-screen and far off-screen (exercises the 1.3x FOV clamp).
    cases["off_screen"] = set_rows(
        base,
        [0, 1, 2, 3],
        means=jnp.array([[1.2, 0.0, 2.0], [-1.4, 1.0, 2.0], [8.0, 0.0, 1.0], [0.0, -3.0, 1.5]]),
        log_scales=jnp.full((4, 3), -0.7),
    )
    # Huge (covers the image) and tiny (sub-pixel) Gaussians.
    cases["huge_tiny"] = set_rows(
        base,
        [0, 1, 2, 3],
        means=jnp.array([[0.0, 0.0, 4.0], [0.2, 0.1, 3.0], [-0.3, 0.2, 2.0], [0.1, -0.1, 1.0]]),
        log_scales=jnp.array([[1.5, 1.2, 0.5], [-7.0, -7.0, -7.0], [-6.0, -5.5, -6.0], [-9] * 3]),
        opacity_logits=jnp.array([0.5, 4.0, 3.0, 2.0]),
    )
    # A stack of opaque Gaussians that saturates transmittance (stop rule, 0.99 clamp).
    stack = make_scene(1)
    k = 24
    stack = set_rows(
        stack,
        list(range(k)),
        means=jnp.stack(
            [jnp.linspace(-0.2, 0.3, k), jnp.linspace(0.1, -0.1, k), jnp.linspace(1.0, 3.0, k)], -1
        ),
        log_scales=jnp.full((k, 3), -0.6),
        opacity_logits=jnp.linspace(2.0, 6.0, k),
    )
    cases["saturating_stack"] = stack
    cases["empty"] = eqx.tree_at(lambda t: t.alive, base, jnp.zeros((N,), bool))
    cases["half_dead"] = make_scene(2, n_alive=N // 2)
    return cases


CASES = _scene_cases()


def _assert_matches_reference(out, ref, atol=1e-5):
    np.testing.assert_allclose(np.asarray(out.rgb), np.asarray(ref["rgb"]), atol=atol, rtol=0)
    np.testing.assert_allclose(np.asarray(out.alpha), np.asarray(ref["alpha"]), atol=atol, rtol=0)
    # Depth is in scene units (up to ~6): compare relative to the depth scale.
    np.testing.assert_allclose(
        np.asarray(out.depth), np.asarray(ref["depth"]), atol=1e-5, rtol=1e-5
    )
    np.testing.assert_array_equal(np.asarray(out.visible), ref["visible"])


@pytest.mark.parametrize("name", list(CASES))
def test_forward_matches_reference(name):
    g = CASES[name]
    out = _render_jit(g, POSE, INTR, BG)
    ref = reference_render(g, POSE, INTR, W, H, BG)
    _assert_matches_reference(out, ref)
    assert int(out.truncated_pixels) == 0 and int(out.overflow) == 0
    assert np.all(np.isfinite(np.asarray(out.rgb)))
    if name == "empty":
        np.testing.assert_allclose(np.asarray(out.rgb), np.broadcast_to(BG, (H, W, 3)), atol=0)
        assert not np.any(np.asarray(out.visible))
    if name == "saturating_stack":
        assert float(jnp.max(out.alpha)) > 1 - 2e-4


def test_forward_antialiased_and_odd_size():
    g = CASES["huge_tiny"]
    w, h = 37, 23  # not multiples of the tile, nor of each other
    intr = jnp.array([30.0, 30.0, 18.0, 11.0])
    out = _render_jit(g, POSE, intr, BG, width=w, height=h, antialiased=True)
    ref = reference_render(g, POSE, intr, w, h, BG, antialiased=True)
    assert out.rgb.shape == (h, w, 3)
    _assert_matches_reference(out, ref)


def test_default_sizes_match_reference():
    """The default work decomposition (8-pixel tiles, 32-slot units, 32-unit batches)."""
    g = CASES["saturating_stack"]
    out = jax.jit(lambda g: render(g, POSE, INTR, W, H, BG))(g)
    assert int(out.overflow) == 0 and int(out.truncated_pixels) == 0
    _assert_matches_reference(out, reference_render(g, POSE, INTR, W, H, BG))


def test_crowded_tile_many_units_and_two_key_sort():
    """One tile crowded with 60 Gaussians (8 units of 8) and the two-key sort path."""
    n = 64
    g = make_scene(3, n=n)
    g = set_rows(
        g,
        list(range(60)),
        means=jnp.stack(
            [jnp.full(60, -0.45), jnp.full(60, -0.35), jnp.linspace(1.0, 5.0, 60)], -1
        ),
        log_scales=jnp.full((60, 3), -2.5),
        opacity_logits=jnp.linspace(-2.0, 1.0, 60),
    )
    ref = reference_render(g, POSE, INTR, W, H, BG)
    outs = []
    for force in (False, True):
        cfg = tiles.RasterConfig(W, H, 16, 8, 4, 2048, n, force_two_key_sort=force)
        assert cfg.packed_key != force
        fn = jax.jit(
            lambda g, c=cfg: _render_cfg(g, POSE, jnp.asarray(INTR), jnp.asarray(BG), c, False)
        )
        out = fn(g)
        _assert_matches_reference(out, ref)
        outs.append(out)
    np.testing.assert_array_equal(np.asarray(outs[0].rgb), np.asarray(outs[1].rgb))


def test_packed_key_boundary():
    # 2^18 Gaussians need 18 rank bits; 13 tile bits remain (with a sentinel key).
    def cfg(w, h, n):
        return tiles.RasterConfig(w, h, 16, 64, 16, 1024, n)

    assert cfg(1920, 1080, 2**18).packed_key  # 8160 tiles
    assert not cfg(1920, 1080, 2**18 + 1).packed_key  # 19 rank bits
    assert cfg(16 * 8190, 16, 2**18).packed_key  # 8190 tiles + sentinel = 8191
    assert not cfg(16 * 8191, 16, 2**18).packed_key


def test_dead_slots_with_garbage_are_inert():
    g = make_scene(4, n_alive=20)
    dead = jnp.arange(N) >= 20
    bad = jnp.where(jnp.arange(N) % 2 == 0, jnp.nan, jnp.inf)[:, None]

    def poison(x):
        m = dead.reshape((N,) + (1,) * (x.ndim - 1))
        return jnp.where(m, bad.reshape((N,) + (1,) * (x.ndim - 1)), x)

    gp = eqx.tree_at(
        lambda t: (t.means, t.log_scales, t.quats, t.opacity_logits, t.sh),
        g,
        (poison(g.means), poison(g.log_scales), poison(g.quats), poison(g.opacity_logits),
         poison(g.sh)),
    )

    def loss(gs, delta, intr):
        r = render(gs, POSE, intr, W, H, BG, pose_delta=delta, **SIZES)
        return jnp.sum(r.rgb) + 0.1 * jnp.sum(r.depth) + jnp.sum(r.alpha)

    fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), allow_int=True))
    d0 = jnp.zeros(6)
    v_clean, g_clean = fn(g, d0, jnp.asarray(INTR))
    v_bad, g_bad = fn(gp, d0, jnp.asarray(INTR))
    np.testing.assert_allclose(float(v_bad), float(v_clean), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g_bad), jax.tree.leaves(g_clean), strict=True):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            continue
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    gs_bad = g_bad[0]
    for leaf in (gs_bad.means, gs_bad.log_scales, gs_bad.quats, gs_bad.opacity_logits, gs_bad.sh):
        assert np.all(np.asarray(leaf)[20:] == 0)
    out = _render_jit(gp, POSE, INTR, BG)
    assert int(out.num_invalid) == 0  # dead slots are not "invalid live" Gaussians


def test_nan_in_live_gaussian_is_dropped_and_counted():
    g = make_scene(5)
    g_nan = set_rows(g, [3], means=jnp.array([jnp.nan, 0.0, 1.0]))
    g_nan = set_rows(g_nan, [7], sh=jnp.full(g.sh.shape[1:], jnp.inf))
    g_ref = eqx.tree_at(lambda t: t.alive, g, g.alive.at[jnp.array([3, 7])].set(False))
    out = _render_jit(g_nan, POSE, INTR, BG)
    expect = _render_jit(g_ref, POSE, INTR, BG)
    assert int(out.num_invalid) == 2
    np.testing.assert_array_equal(np.asarray(out.rgb), np.asarray(expect.rgb))
    assert not bool(out.visible[3]) and not bool(out.visible[7])

    def loss(gs):
        return jnp.sum(render(gs, POSE, INTR, W, H, BG, **SIZES).rgb)

    grads = eqx.filter_jit(eqx.filter_grad(loss))(g_nan)
    for leaf in jax.tree.leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.asarray(grads.means)[[3, 7]] == 0)


def test_no_recompile_same_capacity():
    fn = jax.jit(lambda g, pose, intr: render(g, pose, intr, W, H, BG, **SIZES).rgb)
    fn(make_scene(6), POSE, jnp.asarray(INTR))
    fn(make_scene(7, n_alive=5), jaxlie.SE3.identity(), jnp.asarray(INTR) * 1.1)
    assert fn._cache_size() == 1


def test_capacity_overflow_is_reported():
    g = CASES["huge_tiny"]
    exact = _render_jit(g, POSE, INTR, BG)
    need = int(exact.num_intersections)
    fn = jax.jit(lambda g: render(g, POSE, INTR, W, H, BG, max_intersections=need - 3, **SIZES))
    out = fn(g)
    assert int(out.overflow) == 3
    assert int(out.truncated_pixels) > 0
    fn2 = jax.jit(lambda g: render(g, POSE, INTR, W, H, BG, max_intersections=need, **SIZES))
    out2 = fn2(g)
    assert int(out2.overflow) == 0 and int(out2.truncated_pixels) == 0
    np.testing.assert_allclose(np.asarray(out2.rgb), np.asarray(exact.rgb), atol=1e-6)


def test_count_intersections_equals_what_render_needs():
    """The cheap count (projection only) equals the pairs and visible Gaussians the full
    render binned, per tile size."""
    g = CASES["huge_tiny"]
    exact = _render_jit(g, POSE, INTR, BG)
    pairs, seen = jax.jit(lambda g: count_intersections(
        g, POSE, INTR, W, H, tile_size=SIZES["tile_size"], with_visible=True))(g)
    assert int(pairs) == int(exact.num_intersections)
    assert int(seen) == int(exact.num_visible) == int(np.sum(exact.visible))


def test_bad_input():
    g = make_scene(8)
    with pytest.raises(ValueError, match="image size"):
        render(g, POSE, INTR, 0, H, BG)
    with pytest.raises(ValueError, match="focal"):
        render(g, POSE, np.array([0.0, 30.0, 20.0, 15.0]), W, H, BG)
    with pytest.raises(ValueError, match="focal"):
        render(g, POSE, np.array([30.0, -1.0, 20.0, 15.0]), W, H, BG)
    bad_pose = jaxlie.SE3(POSE.wxyz_xyz.at[4].set(jnp.nan))
    with pytest.raises(ValueError, match="not finite"):
        render(g, bad_pose, INTR, W, H, BG)
    fn = jax.jit(lambda pose, intr: render(g, pose, intr, W, H, BG, **SIZES).rgb)
    with pytest.raises(Exception, match="focal"):
        jax.block_until_ready(fn(POSE, jnp.array([-3.0, 30.0, 20.0, 15.0])))
    with pytest.raises(Exception, match="non-finite pose"):
        jax.block_until_ready(fn(bad_pose, jnp.asarray(INTR)))


def test_render_rig_matches_single_renders():
    g = make_scene(9)
    poses = jaxlie.SE3(jnp.stack([POSE.wxyz_xyz, jaxlie.SE3.identity().wxyz_xyz]))
    intr = jnp.stack([jnp.asarray(INTR), jnp.asarray(INTR) * 0.9])
    out = jax.jit(lambda g: render_rig(g, poses, intr, W, H, BG, **SIZES))(g)
    assert out.rgb.shape == (2, H, W, 3)
    for k in range(2):
        single = _render_jit(g, jaxlie.SE3(poses.wxyz_xyz[k]), intr[k], BG)
        np.testing.assert_allclose(np.asarray(out.rgb[k]), np.asarray(single.rgb), atol=1e-6)


# ------------------------------------------------------------------------- gradients


@functools.cache
def _grad_scene():
    """A float64 scene whose footprints stay well inside the image (smooth loss)."""
    g = make_scene(10, n=12, deg=2, dtype=jnp.float64, zlo=2.0, zhi=4.0)
    g = eqx.tree_at(lambda t: t.means, g, g.means * jnp.array([0.5, 0.5, 1.0])[None, :])
    return g


_WEIGHTS = np.random.default_rng(0).uniform(0.5, 1.5, (H, W, 5))
_GROUPS = ("means", "log_scales", "quats", "opacity_logits", "sh", "pose_delta", "intrinsics")


def _loss64(params):
    """Weighted sum of every output; ``params`` maps the groups in `_GROUPS` to arrays."""
    g = _grad_scene()
    g = eqx.tree_at(
        lambda t: (t.means, t.log_scales, t.quats, t.opacity_logits, t.sh),
        g,
        tuple(params[k] for k in _GROUPS[:5]),
    )
    r = render(
        g, POSE, params["intrinsics"], W, H, jnp.asarray(BG, jnp.float64),
        pose_delta=params["pose_delta"], **SIZES,
    )
    w = jnp.asarray(_WEIGHTS)
    return (
        jnp.sum(w[..., :3] * r.rgb)
        + jnp.sum(w[..., 3] * r.alpha)
        + 0.1 * jnp.sum(w[..., 4] * r.depth * r.alpha)
    )


def _params64():
    g = _grad_scene()
    p = {k: getattr(g, k) for k in _GROUPS[:5]}
    p["pose_delta"] = jnp.zeros(6, jnp.float64)
    p["intrinsics"] = jnp.asarray(INTR, jnp.float64)
    return p


@functools.cache
def _loss64_and_grad():
    with enable_x64():
        params = _params64()
        loss = jax.jit(_loss64)
        grad = jax.jit(jax.grad(_loss64))(params)
        return loss, params, jax.tree.map(np.asarray, grad)


@pytest.mark.parametrize("group", _GROUPS)
def test_gradients_match_finite_differences(group):
    """Per group: directional derivatives of the custom VJP vs central differences (f64)."""
    loss, params, grad = _loss64_and_grad()
    rng = np.random.default_rng(hash(group) % 2**32)
    with enable_x64():
        for _ in range(3):
            d = rng.normal(size=np.shape(params[group]))
            eps = 1e-6
            plus = dict(params, **{group: params[group] + eps * d})
            minus = dict(params, **{group: params[group] - eps * d})
            fd = (float(loss(plus)) - float(loss(minus))) / (2 * eps)
            an = float(np.sum(grad[group] * d))
            assert abs(fd - an) <= 2e-4 * max(1.0, abs(fd)), (group, fd, an)


@pytest.mark.slow
def test_check_grads_all_parameters():
    """`jax.test_util.check_grads` (reverse mode) over all parameter groups at once."""
    with enable_x64():
        params = _params64()
        check_grads(
            jax.jit(_loss64), (params,), order=1, modes=["rev"], eps=1e-6, atol=2e-4, rtol=2e-4
        )


def test_gradients_match_reference_autodiff():
    """The custom VJP against plain autodiff of the reference (float32)."""
    g = CASES["saturating_stack"]

    def loss_fast(gs, intr):
        r = render(gs, POSE, intr, W, H, BG, **SIZES)
        w = jnp.asarray(_WEIGHTS, jnp.float32)
        return jnp.sum(w[..., :3] * r.rgb) + jnp.sum(w[..., 3] * r.alpha)

    def loss_ref(gs, intr):
        r = reference_render(gs, POSE, intr, W, H, BG)
        w = jnp.asarray(_WEIGHTS, jnp.float32)
        return jnp.sum(w[..., :3] * r["rgb"]) + jnp.sum(w[..., 3] * r["alpha"])

    ga = eqx.filter_jit(eqx.filter_grad(loss_fast))(g, jnp.asarray(INTR))
    gb = eqx.filter_grad(loss_ref)(g, jnp.asarray(INTR))
    for name in ("means", "log_scales", "quats", "opacity_logits", "sh"):
        a, b = np.asarray(getattr(ga, name)), np.asarray(getattr(gb, name))
        np.testing.assert_allclose(a, b, atol=2e-4 * max(1.0, np.abs(b).max()), rtol=0)


# ------------------------------------------------------- visible compaction (max_visible)


def _rig_poses():
    d = jnp.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.2, -0.1, 0.1, 0.05, 0.4, -0.1]])
    return jaxlie.SE3(jax.vmap(lambda x: (jaxlie.SE3.exp(x) @ POSE).wxyz_xyz)(d))


_RIG_INTR = jnp.stack([jnp.asarray(INTR), jnp.asarray(INTR) * 0.9])


@functools.partial(jax.jit, static_argnames="max_visible")
def _rig_jit(g, max_visible=None):
    return render_rig(g, _rig_poses(), _RIG_INTR, W, H, BG, max_visible=max_visible, **SIZES)


def _pad_dead(g, pad=8):
    """``g`` with ``pad`` dead slots of NaN/inf garbage appended (so M = N_before < N)."""
    def one(x):
        fill = False if x.dtype == bool else jnp.nan
        return jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])

    g = jax.tree.map(one, g)
    return eqx.tree_at(lambda t: t.quats, g, g.quats.at[-1].set(jnp.inf))


def test_max_visible_matches_reference_and_full_rig():
    """Compacted rig renders (M = 32 of N = 40 slots, 8 dead with garbage): the same
    result as the uncompacted path, every field, on every scene case (one compile per
    path: same N), and the reference image on one case."""
    for name, g in CASES.items():
        g = _pad_dead(g)
        out = _rig_jit(g, max_visible=N)
        full = _rig_jit(g)
        if name == "saturating_stack":
            for k in range(2):
                ref = reference_render(g, jaxlie.SE3(_rig_poses().wxyz_xyz[k]), _RIG_INTR[k],
                                       W, H, BG)
                _assert_matches_reference(jax.tree.map(lambda x, k=k: x[k], out), ref)
        for f in ("rgb", "depth", "alpha", "means2d"):
            np.testing.assert_allclose(np.asarray(getattr(out, f)), np.asarray(getattr(full, f)),
                                       atol=1e-6, rtol=1e-6, err_msg=f"{name} {f}")
        for f in ("visible", "radius", "num_intersections", "overflow", "truncated_pixels",
                  "num_invalid", "num_visible", "visible_overflow"):
            np.testing.assert_array_equal(np.asarray(getattr(out, f)),
                                          np.asarray(getattr(full, f)), err_msg=f"{name} {f}")
        np.testing.assert_array_equal(np.asarray(out.num_visible), np.sum(out.visible, -1))
        assert not np.any(np.asarray(out.visible_overflow)), name
    assert _rig_jit._cache_size() == 2  # one per max_visible, not per scene


def test_max_visible_overflow_is_reported_and_bucket_fixes_it():
    g = _pad_dead(CASES["random"])  # the shapes of the test above: its compiles are reused
    full = _rig_jit(g)
    need = np.asarray(full.num_visible)
    m = int(need.min()) - 3
    out = _rig_jit(g, max_visible=m)
    np.testing.assert_array_equal(np.asarray(out.visible_overflow), need - m)
    np.testing.assert_array_equal(np.asarray(out.truncated_pixels), [W * H, W * H])
    np.testing.assert_array_equal(np.asarray(out.num_visible), need)  # what an exact render needs
    from jaxrig.render import visible_bucket

    mb = visible_bucket(out.num_visible, minimum=1)
    assert mb >= need.max() and mb & (mb - 1) == 0
    ok = _rig_jit(g, max_visible=mb)
    assert not np.any(np.asarray(ok.visible_overflow)) and not np.any(ok.truncated_pixels)
    np.testing.assert_allclose(np.asarray(ok.rgb), np.asarray(full.rgb), atol=1e-6)


def test_max_visible_gradients_equal_full_path_with_garbage_slots():
    """Rig gradients (Gaussians, pose deltas, intrinsics, per-camera SH) through the
    compacted path equal the uncompacted ones; dead NaN/inf slots get exactly zero."""
    g = make_scene(11, n=N, n_alive=20)
    dead = (jnp.arange(N) >= 20)
    g = eqx.tree_at(lambda t: t.means, g, jnp.where(dead[:, None], jnp.nan, g.means))
    g = eqx.tree_at(lambda t: t.quats, g, jnp.where(dead[:, None], jnp.inf, g.quats))
    sh = jnp.stack([g.sh, g.sh[:, ::-1] * 0.7])  # [K, N, S, 3], per camera
    w = jnp.asarray(_WEIGHTS, jnp.float32)[None]

    def loss(x, mv):
        gs, delta, intr, shk = x
        r = render_rig(gs, _rig_poses(), intr, W, H, BG, pose_delta=delta, sh=shk,
                       max_visible=mv, **SIZES)
        return (jnp.sum(w[..., :3] * r.rgb) + jnp.sum(w[..., 3] * r.alpha)
                + 0.1 * jnp.sum(w[..., 4] * r.depth))

    x = (g, jnp.zeros((2, 6)), _RIG_INTR, sh)
    fn = eqx.filter_jit(eqx.filter_grad(loss))
    ga, gb = fn(x, None), fn(x, 24)  # M = 24 >= 20 alive, < N = 32
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb), strict=True):
        if not jnp.issubdtype(a.dtype, jnp.floating):
            continue
        assert np.all(np.isfinite(np.asarray(b)))
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5,
                                   atol=1e-5 * max(1.0, float(jnp.max(jnp.abs(a)))))
    for leaf in (gb[0].means, gb[0].log_scales, gb[0].quats, gb[0].opacity_logits, gb[3]):
        assert np.all(np.asarray(leaf)[..., 20:, :] == 0) if leaf.ndim == 4 else np.all(
            np.asarray(leaf)[20:] == 0)


@functools.cache
def _compact64_and_grad():
    """`_loss64` through `render(..., max_visible=14)` with 8 dead slots appended (M < N)."""
    _, params, _ = _loss64_and_grad()
    with enable_x64():
        base = _grad_scene()

        def loss(p):
            g = eqx.tree_at(
                lambda t: (t.means, t.log_scales, t.quats, t.opacity_logits, t.sh),
                base, tuple(p[k] for k in _GROUPS[:5]))
            g = jax.tree.map(lambda a: jnp.concatenate([a, jnp.zeros((8,) + a.shape[1:],
                                                                      a.dtype)]), g)
            r = render(g, POSE, p["intrinsics"], W, H, jnp.asarray(BG, jnp.float64),
                       pose_delta=p["pose_delta"], max_visible=14, **SIZES)
            wt = jnp.asarray(_WEIGHTS)
            return (jnp.sum(wt[..., :3] * r.rgb) + jnp.sum(wt[..., 3] * r.alpha)
                    + 0.1 * jnp.sum(wt[..., 4] * r.depth * r.alpha))

        grad = jax.jit(jax.grad(loss))(params)
        return jax.jit(loss), params, jax.tree.map(np.asarray, grad)


@pytest.mark.parametrize("group", ["means", "quats", "opacity_logits", "pose_delta",
                                   "intrinsics"])
def test_max_visible_gradients_match_finite_differences(group):
    """`render(..., max_visible=)` (single camera, f64): the same gradient as the full
    path, and central differences."""
    lj, params, grad = _compact64_and_grad()
    _, _, grad_full = _loss64_and_grad()
    np.testing.assert_allclose(grad[group], grad_full[group], rtol=1e-9, atol=1e-9)
    rng = np.random.default_rng(7)
    with enable_x64():
        d = rng.normal(size=np.shape(params[group]))
        eps = 1e-6
        fd = (float(lj(dict(params, **{group: params[group] + eps * d})))
              - float(lj(dict(params, **{group: params[group] - eps * d})))) / (2 * eps)
    an = float(np.sum(grad[group] * d))
    assert abs(fd - an) <= 2e-4 * max(1.0, abs(fd)), (group, fd, an)


@pytest.mark.parametrize("n", [1, 7, 4096, 1 << 17])
def test_depth_order_equals_a_stable_argsort(n):
    """`tiles.depth_order` (radix passes of single int32 sorts) puts the visible entries in
    exactly the order of NumPy's stable argsort of their depths, ties by index, and every
    other entry after them by index — for depth spans that need one, two and three passes,
    exact ties, no visible entry and visible entries of non-positive or non-finite depth."""
    rng = np.random.default_rng(n)
    order = jax.jit(tiles.depth_order)
    cases = {
        "street": rng.uniform(0.5, 300.0, n),
        "narrow": rng.uniform(2.0, 2.001, n),
        "wide": np.exp(rng.uniform(np.log(1e-3), np.log(1e30), n)),
        "ties": rng.choice([1.0, 2.5, 7.25], n),
    }
    for name, d in cases.items():
        d = d.astype(np.float32)
        for vis in (rng.random(n) > 0.3, np.ones(n, bool), np.zeros(n, bool)):
            if n > 4 and name == "street":
                d[:3] = (-1.0, np.inf, np.nan)  # visible but not in front: with the rest
                vis = vis.copy()
                vis[:3] = True
            ok = vis & np.isfinite(d) & (d > 0)
            want = np.concatenate([np.flatnonzero(ok)[np.argsort(d[ok], kind="stable")],
                                   np.flatnonzero(~ok)])
            got = np.asarray(order(jnp.asarray(d), jnp.asarray(vis)))
            np.testing.assert_array_equal(got, want, err_msg=f"{name}, n={n}")
