"""The native CPU kernels (jaxrig/native) against the pure-JAX versions in jaxrig.tiles.

The loops are themselves checked against a naive renderer and finite differences in
test_render.py (which, on the CPU, now runs the kernel wherever it is built); here the
two implementations of `tiles.composite` are compared directly, forward and backward,
on layouts chosen to reach every branch: padded tiles, many units per tile, empty and
saturated tiles, clamped alphas, several pooled views, vmap. The binning kernel must
give `bin_gaussians`' unit arrays exactly (capacity overflow, ties and bad depths
included).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrig import native, tiles
from jaxrig.render import _raster_config

pytestmark = pytest.mark.skipif(
    not native.available(), reason=f"native kernels not built: {native.unavailable_reason()}"
)


def _gaussians(rng, n, w, h, opaque=False):
    """Packed params ``[n, 10]`` and radii ``[n, 2]`` of random ellipses."""
    mean = np.stack([rng.uniform(-4, w + 4, n), rng.uniform(-4, h + 4, n)], 1)
    s = rng.uniform(0.4, 5.0, (n, 2))
    th = rng.uniform(0, np.pi, n)
    c, si = np.cos(th), np.sin(th)
    a = c * c * s[:, 0] ** 2 + si * si * s[:, 1] ** 2
    b = c * si * (s[:, 0] ** 2 - s[:, 1] ** 2)
    d = si * si * s[:, 0] ** 2 + c * c * s[:, 1] ** 2
    det = a * d - b * b
    conic = np.stack([d / det, -b / det, a / det], 1)
    op = rng.uniform(0.9, 1.0, n) if opaque else rng.uniform(0.02, 1.0, n)
    col = rng.uniform(0, 1, (n, 3))
    z = rng.uniform(1, 50, n)
    rad = np.ceil(3.33 * np.sqrt(np.maximum(a, d)))
    params = np.concatenate([mean, conic, op[:, None], col, z[:, None]], 1)
    return params.astype(np.float32), np.stack([rad, rad], 1).astype(np.int32)


def _problem(seed, n, w, h, views, tile, chunk, opaque=False, crop=None):
    rng = np.random.default_rng(seed)
    cfg = dataclasses.replace(
        _raster_config(n, w, h, tile, chunk, 16, None, num_views=views), native=False)
    ps, rs = zip(*[_gaussians(rng, n, w, h, opaque) for _ in range(views)], strict=True)
    params, radii = jnp.asarray(np.stack(ps)), jnp.asarray(np.stack(rs))
    if crop is not None:  # Gaussians only in the left part: the other tiles stay empty
        params = params.at[..., 0].set(jnp.minimum(params[..., 0], crop))
    visible = jnp.ones((views, n), bool)

    def one(p, r, v):
        return tiles.bin_gaussians(cfg, p[:, :2], r, p[:, 9], v, conics=p[:, 2:5],
                                   opacities=p[:, 5])

    binning = tiles.pool_views(cfg, jax.vmap(one)(params, radii, visible))
    g_rgbd = jnp.asarray(rng.normal(size=(views, h, w, 4)), jnp.float32)
    g_t = jnp.asarray(rng.normal(size=(views, h, w)), jnp.float32)
    return cfg, binning, params, g_rgbd, g_t


def _value_and_grad(cfg, binning, params, g_rgbd, g_t):
    def loss(p):
        rgbd, t = tiles.composite(cfg, binning, p)
        return jnp.sum(rgbd * g_rgbd) + jnp.sum(t * g_t), (rgbd, t)

    (_, (rgbd, t)), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    return np.asarray(rgbd), np.asarray(t), np.asarray(grad)


CASES = {
    # name: (seed, n, width, height, views, tile, chunk, opaque, crop)
    "two_views_tile8": (0, 600, 40, 24, 2, 8, 32, False, None),
    "padded_tile5_odd_size": (1, 300, 23, 17, 1, 5, 8, False, None),
    "tile16_many_units": (2, 800, 48, 32, 3, 16, 4, False, None),
    "saturated_opaque": (3, 500, 32, 16, 1, 8, 16, True, None),
    "empty_tiles": (4, 200, 64, 16, 2, 8, 32, False, 12.0),
}


@pytest.mark.parametrize("name", list(CASES))
def test_native_equals_the_jax_loops_forward_and_backward(name):
    seed, n, w, h, v, tile, chunk, opaque, crop = CASES[name]
    cfg, binning, params, g_rgbd, g_t = _problem(seed, n, w, h, v, tile, chunk, opaque, crop)
    assert tiles.use_native(dataclasses.replace(cfg, native=None))
    ref = _value_and_grad(cfg, binning, params, g_rgbd, g_t)
    out = _value_and_grad(dataclasses.replace(cfg, native=True), binning, params, g_rgbd, g_t)
    np.testing.assert_allclose(out[0], ref[0], rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(out[1], ref[1], rtol=1e-5, atol=1e-6)
    scale = np.abs(ref[2]).max(axis=(0, 1))  # per parameter column
    np.testing.assert_array_less(np.abs(out[2] - ref[2]).max(axis=(0, 1)), 1e-4 * scale + 1e-7)
    assert np.linalg.norm(out[2] - ref[2]) <= 1e-5 * np.linalg.norm(ref[2])
    if crop is not None:  # tiles no Gaussian reaches (radius <= 17 px): colour 0, T 1
        assert np.all(out[1][..., 32:] == 1.0) and np.all(out[0][..., 32:, :] == 0.0)
    if opaque:
        assert np.mean(out[1] <= 2e-4) > 0.5  # most pixels end at the stop rule


def test_native_gradients_do_not_depend_on_the_thread_count(monkeypatch):
    cfg, binning, params, g_rgbd, g_t = _problem(5, 800, 48, 32, 2, 8, 8)
    cfg = dataclasses.replace(cfg, native=True)
    outs = []
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("JAXRIG_NATIVE_THREADS", threads)  # read at every call
        outs.append(_value_and_grad(cfg, binning, params, g_rgbd, g_t))
    for out in outs[1:]:
        for a, b in zip(outs[0], out, strict=True):
            np.testing.assert_array_equal(a, b)


def test_native_under_vmap_equals_one_call_per_item():
    cfg, binning, params, g_rgbd, g_t = _problem(6, 300, 24, 16, 1, 8, 16)
    cfg = dataclasses.replace(cfg, native=True)
    batch = jnp.stack([params, params.at[..., 5].multiply(0.5)])

    def f(p):
        return tiles.composite(cfg, binning, p)[0]

    vm = jax.jit(jax.vmap(f))(batch)
    for i in range(2):
        np.testing.assert_array_equal(np.asarray(vm[i]), np.asarray(jax.jit(f)(batch[i])))


def test_native_rejects_units_of_a_tile_that_are_not_contiguous():
    cfg, binning, params, _, _ = _problem(7, 300, 24, 16, 1, 8, 4)
    cfg = dataclasses.replace(cfg, native=True)
    n_units = int(binning.num_units)
    t = np.asarray(binning.unit_tile).copy()
    first = int(np.argmax(np.asarray(binning.unit_count) > 0))
    t[n_units] = t[first]  # a stray unit of an earlier tile after the others
    bad = dataclasses.replace(binning, unit_tile=jnp.asarray(t))
    with pytest.raises(Exception, match="not contiguous"):
        jax.block_until_ready(jax.jit(lambda p: tiles.composite(cfg, bad, p))(params))


def test_the_pure_jax_loops_stay_available_and_are_chosen_off_the_kernel(monkeypatch):
    cfg, binning, params, _, _ = _problem(8, 100, 16, 16, 1, 8, 16)
    hlo_auto = jax.jit(lambda p: tiles.composite(
        dataclasses.replace(cfg, native=None), binning, p)).lower(params).as_text()
    hlo_loops = jax.jit(lambda p: tiles.composite(cfg, binning, p)).lower(params).as_text()
    assert native.FORWARD in hlo_auto and native.FORWARD not in hlo_loops
    assert not tiles.use_native(dataclasses.replace(cfg, native=None, tile=64))  # too wide
    monkeypatch.setattr(native, "available", lambda: False)
    assert not tiles.use_native(dataclasses.replace(cfg, native=None))
    with pytest.raises(RuntimeError, match="unavailable"):
        tiles.use_native(dataclasses.replace(cfg, native=True))
    assert not tiles.use_native(dataclasses.replace(cfg, native=None), jnp.float64)


def test_library_name_follows_the_sources_and_without_a_compiler_there_is_none(
        monkeypatch, tmp_path):
    path = native.library_path()
    assert path is not None and path.exists() and path.suffix == ".so"
    copies = []
    for src in native._SOURCES:
        (tmp_path / src.name).write_bytes(src.read_bytes())
        copies.append(tmp_path / src.name)
    monkeypatch.setattr(native, "_SOURCES", copies)
    assert native.library_path() == path  # same bytes, same build
    copies[-1].write_bytes(copies[-1].read_bytes() + b"\n// edited\n")
    assert native.library_path() != path  # an edited source is rebuilt
    monkeypatch.undo()
    monkeypatch.setenv("CXX", "no-such-compiler-jaxrig")
    assert native.library_path() is None
    monkeypatch.delenv("CXX")
    monkeypatch.setenv("JAXRIG_NATIVE_CACHE", os.fspath(path.parent / "elsewhere"))
    assert native.library_path().parent == path.parent / "elsewhere"


def _bin_inputs(seed, n, w, h, tied=False, bad=False):
    rng = np.random.default_rng(seed)
    params, radii = _gaussians(rng, n, w, h)
    visible = rng.uniform(size=n) > 0.15
    depths = params[:, 9].copy()
    if tied:  # many equal depths: ties go by index
        depths = np.round(depths / 10.0).astype(np.float32) * 10.0
    if bad:  # visible entries of non-positive or non-finite depth go last
        depths[:5] = [0.0, -1.0, np.inf, np.nan, 1e-30]
        visible[:5] = True
    return (jnp.asarray(params[:, :2]), jnp.asarray(radii), jnp.asarray(depths),
            jnp.asarray(visible), jnp.asarray(params[:, 2:5]), jnp.asarray(params[:, 5]))


BIN_CASES = {
    # name: (seed, n, width, height, tile, chunk, max_intersections, conics, tied, bad)
    "tile8_reach": (0, 700, 40, 24, 8, 32, None, True, False, False),
    "odd_size_no_reach": (1, 300, 23, 17, 5, 8, None, False, False, False),
    "overflow": (2, 900, 48, 32, 8, 16, 1500, True, False, False),
    "tied_and_bad_depths": (3, 500, 32, 16, 4, 4, None, True, True, True),
}


@pytest.mark.parametrize("name", list(BIN_CASES))
def test_native_binning_equals_bin_gaussians(name):
    seed, n, w, h, tile, chunk, m_cap, with_conics, tied, bad = BIN_CASES[name]
    means, radii, depths, visible, conics, opac = _bin_inputs(seed, n, w, h, tied, bad)
    cfg = dataclasses.replace(_raster_config(n, w, h, tile, chunk, 16, m_cap), native=False)
    kw = dict(conics=conics, opacities=opac) if with_conics else {}

    def run(c):
        return jax.jit(lambda *a: tiles.bin_gaussians(c, *a, **kw))(means, radii, depths, visible)

    ref = run(cfg)
    out = run(dataclasses.replace(cfg, native=True))
    for field in dataclasses.fields(tiles.Binning):
        a, b = getattr(ref, field.name), getattr(out, field.name)
        assert a.shape == b.shape and a.dtype == b.dtype, field.name
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=field.name)
    if m_cap is not None:
        assert int(out.overflow) > 0 and int(out.truncated_pixels) > 0
