"""Tests of the DFT frequency scheduler against a NumPy implementation of Eq. 9–11."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrig import scheduler as sch


def _np_downsample(img, n):
    h, w, c = img.shape[-3:]
    x = img[..., : h // n * n, : w // n * n, :]
    x = x.reshape(*img.shape[:-3], h // n, n, w // n, n, c)
    return x.mean(axis=(-4, -2))


def _np_x(img):
    """X(I) = mean over frequencies of the RGB 2-norm of numpy's fft2 (per channel)."""
    img = np.asarray(img, np.float64)
    f = np.stack([np.fft.fft2(img[..., c]) for c in range(img.shape[-1])], axis=-1)
    return np.sqrt((np.abs(f) ** 2).sum(-1)).sum() / (img.shape[0] * img.shape[1])


def _images(rng, k=2, h=32, w=48):
    gt = rng.uniform(0, 1, (k, h, w, 3)).astype(np.float32)
    # a "render": a smoothed version (less high-frequency mass)
    ker = np.ones(5) / 5
    sm = np.apply_along_axis(lambda v: np.convolve(v, ker, "same"), 1, gt)
    sm = np.apply_along_axis(lambda v: np.convolve(v, ker, "same"), 2, sm)
    return gt, sm.astype(np.float32)


def test_spectral_mass_matches_numpy():
    rng = np.random.default_rng(0)
    gt, _ = _images(rng)
    got = np.asarray(sch.spectral_mass(jnp.asarray(gt)))
    want = np.array([_np_x(g) for g in gt])
    np.testing.assert_allclose(got, want, rtol=2e-5)


def test_weights_and_lod_ratio_match_numpy():
    rng = np.random.default_rng(1)
    factors = (4, 2, 1)
    s = sch.frequency_scheduler(sch.SchedulerConfig(num_levels=3))
    state = s.init(4)
    gts, renders = [], []
    for slot in range(3):
        gt, _ = _images(rng)
        gts.append(gt)
        state = s.add(state, slot, sch.gt_spectral_pyramid(jnp.asarray(gt), factors))
    for slot, level in [(0, 0), (1, 1), (2, 2)]:
        n = factors[level]
        ren = _np_downsample(_images(rng)[1], n)  # any image at the level's resolution
        renders.append((slot, level, ren))
        state = s.update(state, slot, level, sch.spectral_mass(jnp.asarray(ren)))
    for slot, level, ren in renders:
        x_ren = sum(_np_x(r) for r in ren)
        x_full = sum(_np_x(g) for g in gts[slot])
        x_lvl = sum(_np_x(_np_downsample(g, factors[level])) for g in gts[slot])
        np.testing.assert_allclose(float(state.r[slot]), x_full / x_ren, rtol=1e-4)
        np.testing.assert_allclose(float(state.r_prime[slot]), x_lvl / x_ren, rtol=1e-4)
    probs = np.asarray(sch.sampling_probabilities(state))
    r = np.asarray(state.r)[:3]
    np.testing.assert_allclose(probs[:3], r / r.sum(), rtol=1e-5)
    assert probs[3] == 0.0  # invalid slot never drawn


def test_lod_moves_finer_only_below_tau():
    factors = (2, 1)
    rng = np.random.default_rng(2)
    gt, _ = _images(rng, k=1)
    s = sch.frequency_scheduler(sch.SchedulerConfig(num_levels=2, tau_f=2.0))
    state = s.add(s.init(2), 0, sch.gt_spectral_pyramid(jnp.asarray(gt), factors))
    flat = np.full_like(_np_downsample(gt, 2), 0.5)  # only DC: r' = X(I^n)/0.5√3 >> 2
    st1 = s.update(state, 0, 0, sch.spectral_mass(jnp.asarray(flat)))
    assert float(st1.r_prime[0]) >= 2.0 and int(st1.level[0]) == 0
    good = _np_downsample(gt, 2)  # the render equals the level's target: r' = 1
    st2 = s.update(state, 0, 0, sch.spectral_mass(jnp.asarray(good)))
    np.testing.assert_allclose(float(st2.r_prime[0]), 1.0, rtol=1e-5)
    assert int(st2.level[0]) == 1
    st3 = s.update(st2, 0, 1, sch.spectral_mass(jnp.asarray(gt)))
    assert int(st3.level[0]) == 1  # capped at the finest level


def test_sampling_follows_weights_and_uniform_ablation():
    s = sch.frequency_scheduler()
    state = s.init(4)
    state = sch.SchedulerState(
        gt_x=state.gt_x, r=jnp.array([1.0, 3.0, 6.0, 9.0]), r_prime=state.r_prime,
        level=state.level, steps=state.steps, valid=jnp.array([True, True, True, False]),
    )
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    draws = np.asarray(jax.vmap(lambda k: s.sample(state, k))(keys))
    freq = np.bincount(draws, minlength=4) / draws.size
    np.testing.assert_allclose(freq, [0.1, 0.3, 0.6, 0.0], atol=0.015)
    u = sch.frequency_scheduler(sch.SchedulerConfig(scheduling=False))
    draws = np.asarray(jax.vmap(lambda k: u.sample(state, k))(keys))
    freq = np.bincount(draws, minlength=4) / draws.size
    np.testing.assert_allclose(freq, [1 / 3, 1 / 3, 1 / 3, 0.0], atol=0.015)
    empty = s.init(3)
    np.testing.assert_array_equal(np.asarray(sch.sampling_probabilities(empty)), 0.0)
    # power p: drawn ∝ r ** p (NumPy weights), also where r ** p overflows float32
    for p in (2.0, 60.0):
        sp = sch.frequency_scheduler(sch.SchedulerConfig(power=p))
        want = np.array([1.0, 3.0, 6.0]) ** p
        want = np.append(want / want.sum(), 0.0)
        np.testing.assert_allclose(np.asarray(sch.sampling_probabilities(state, power=p)),
                                   want, atol=1e-6)
        draws = np.asarray(jax.vmap(lambda k, sp=sp: sp.sample(state, k))(keys))
        np.testing.assert_allclose(np.bincount(draws, minlength=4) / draws.size, want,
                                   atol=0.015)


def test_fixed_schedule_without_scheduling():
    cfg = sch.SchedulerConfig(num_levels=3, scheduling=False, steps_per_level=2)
    s = sch.frequency_scheduler(cfg)
    state = s.add(s.init(1), 0, jnp.ones(4))
    levels = []
    for _ in range(6):
        lvl = int(state.level[0])
        state = s.update(state, 0, lvl, jnp.array([0.1]))  # r' huge: ignored here
        levels.append(int(state.level[0]))
    assert levels == [0, 1, 1, 2, 2, 2]


def test_new_keyframe_gets_priority():
    s = sch.frequency_scheduler()
    state = s.add(s.init(3), 0, jnp.ones(4))
    state = s.update(state, 0, 0, jnp.array([1.0]))  # r = 1
    state = s.add(state, 1, jnp.ones(4))
    assert float(state.r[1]) == pytest.approx(4.0)  # max(max r, 2 tau_f)
