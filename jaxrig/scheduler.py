"""Frequency-based keyframe scheduler (paper Sec. 3.3, Eq. 9–11), optax style.

``scheduler = frequency_scheduler(SchedulerConfig(...))`` gives an `(init, add, update,
sample)` tuple of pure functions with `SchedulerState` beside it:

* ``state = scheduler.init(capacity, num_levels)``
* ``state = scheduler.add(state, slot, gt_x)`` when a keyframe enters the buffer
  (``gt_x = gt_spectral_pyramid(images, factors)``, its ground-truth spectra);
* ``state = scheduler.update(state, slot, level, render_x)`` after every optimisation
  step of that keyframe (``render_x = spectral_mass(renders)``, the step returns it);
* ``slot = scheduler.sample(state, key)`` before every optimisation step.

Spectral mass (Eq. 10–11). For an image ``I [h, w, 3]`` in [0, 1],
``X(I) = (1 / (h w)) Σ_{i,j} ‖DFT(I)(i, j)‖₂`` where ``DFT = jnp.fft.fft2`` per colour
channel (unnormalised, NumPy's convention) and ``‖·‖₂`` is the Euclidean norm of the
three complex channel values at frequency ``(i, j)``. The ``1 / (h w)`` is ours: the
paper sums without it, but our ratios compare images of different resolutions (a
full-resolution ground truth with a render at a coarse LOD level), and with the mean
the DC term (the image mean) weighs the same at every resolution. A keyframe's K
cameras are pooled by summing their X (so ``r`` is per keyframe, as the paper samples
keyframes).

Which images enter the two ratios (the paper's notation leaves this open):

* ``r = X(I) / X(Ĩ)`` (Eq. 9, the *sampling weight*): ``I`` is the keyframe's
  ground truth at **full resolution** and ``Ĩ`` the render of the latest step at the
  keyframe's **current LOD level** (the image the loss just saw; no extra render).
  A keyframe that is still at a coarse level, or whose render is still blurry, lacks
  spectral mass and gets a large ``r``; a converged full-resolution keyframe tends to
  ``r ≈ 1``. So ``r`` measures "how much detail of this view the model is still
  missing", which is what should attract iterations.
* ``r′ = X(Iⁿ) / X(Ĩ)`` (the *LOD test*, the ratio right after Eq. 11, which the paper
  gives Eq. 9's label again): ``Iⁿ`` is the ground truth downsampled by the current
  level's factor ``n`` (the training target of that step), ``Ĩ`` the same render as
  above. Both are at the same resolution, so ``r′`` tells
  whether the render has caught up with the current level; when ``r′ < τ_f`` (2.0)
  the keyframe moves one level finer (its next step trains at the next factor). Using
  the full-resolution ``I`` here instead would make the test depend on the level
  itself and never pass at coarse levels.

Both are computed right after the step (the render comes from the step's forward
pass, before the Adam update). A newly added keyframe has no render yet: its ``r``
starts at ``initial_r`` (default: the largest ``r`` in the buffer, at least
``2 τ_f``), so new keyframes are drawn soon.

``SchedulerConfig.power`` draws keyframes ``∝ r ** power`` (1, the default, is Eq. 9).
On the default run (street/front3, 60 timesteps, 415 steps) a converged keyframe has
``r ≈ 1.3`` and the least trained ones 1.7–2.3, so ``∝ r`` is nearly uniform; sharper
weights did not help: held-out PSNR 25.41 / 25.29 / 25.29 / 24.43 / 23.99 dB for
power 0 (uniform draws, the LOD test kept) / 0.5 / 1 / 4 / 8. Drawing the newest
keyframe with probability 0.2 on top (the on-the-fly peer's rule) gave 25.19 against
25.66 dB: steps moved to the newest keyframes cost the older views more than they gain.
Weights further divided by ``(1 + steps) ** b`` (so every keyframe ends with about the
same number of steps, the newest ones taking most of their own 10) gave, on the oracle
on-the-fly figure (`experiments.bench_optimize`, 60 timesteps, 530 steps), 28.02 / 27.88
dB for b = 1 / 2 against 28.47 dB: the first test views lost 2.6 dB (t4: 31.7 -> 29.1)
and the last ones gained nothing (t52: 25.7 -> 25.5 / 26.0), so the end of the stream is
not short of steps.

``scheduling=False`` is the ablation: uniform sampling over valid keyframes and a fixed
LOD schedule (one level finer after every ``steps_per_level`` steps of that keyframe).
Measured on the default scene with oracle poses (``configs/default_gt.py``, 53
keyframes, 530 steps), held-out PSNR with / without scheduling: 26.25 / 26.45 dB
(``seed=0``) and 26.39 / 26.82 dB (``seed=1``); SSIM 0.765 / 0.761 and 0.771 / 0.770.
On the tracked default run (``configs/default.py``, 30 keyframes, 415 steps): 25.66 /
25.68 dB, SSIM 0.744 / 0.736. So here the scheduler does not beat its ablation in PSNR
(it is ahead in SSIM by 0.001–0.008). Why: the LOD test passes at a
keyframe's first step at every level (``r′`` is 1.2–1.6 < τ_f from the start, because
a new keyframe's render comes from a model that already covers most of its view; the
final state of the tracked default run has its newest keyframes at full resolution
after 2–3 steps), so a keyframe gets one step per coarse level against the fixed
schedule's ``steps_per_level``, and the draws ``∝ r`` are nearly uniform with a mild
lean towards new keyframes, which the figures above say does not pay either. Holding
the LOD test back to at least 3 steps per level (the fixed schedule's count, draws
still ``∝ r``) gave 25.62 dB on the tracked run: the extra coarse steps are not what
the ablation gains either. The on / off differences (0.02–0.43 dB) are of the size of
the spread between seeds of one arm (0.15 dB on, 0.36 dB off). Band-limited X (one
tracked run each, not kept): without the DC term 25.64 dB (r barely moves); only
frequencies above 0.25 cycles / pixel 25.67 dB, SSIM 0.742 (r 1.7–3.9, and the LOD
test then holds the newest keyframes at level 1), so a more selective test does not
pay here either.

Nothing is jitted here; ``update`` and ``sample`` are cheap enough to jit on their own.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "FrequencyScheduler",
    "SchedulerConfig",
    "SchedulerState",
    "downsample",
    "frequency_scheduler",
    "sampling_probabilities",
    "gt_spectral_pyramid",
    "spectral_mass",
]


def downsample(images: Array, factor: int) -> Array:
    """Box (area-average) downsampling ``[..., H, W, C] -> [..., H // n, W // n, C]``.

    The bottom/right remainder rows/columns are cropped, so with pixel centres at
    +0.5 the intrinsics of the result are exactly ``scale_intrinsics(K, 1 / n)``.
    """
    n = int(factor)
    if n == 1:
        return images
    h, w, c = images.shape[-3:]
    hn, wn = h // n, w // n
    x = images[..., : hn * n, : wn * n, :]
    x = x.reshape(*images.shape[:-3], hn, n, wn, n, c)
    return jnp.mean(x, axis=(-4, -2))


def spectral_mass(images: Array) -> Array:
    """``X`` of Eq. 10 per image: ``[..., h, w, 3] -> [...]`` (see the module docstring).

    ``X(I) = mean_{i,j} ‖fft2(I)(i, j)‖₂`` with the norm over the colour channels.
    """
    x = jnp.asarray(images, jnp.float32)
    h, w = x.shape[-3], x.shape[-2]
    # Real input: F(i, j) = conj F(−i, −j), so the sum over all columns is the sum over
    # the rfft2 half with the columns 0 < j < w/2 counted twice (half the FFT work).
    f = jnp.fft.rfft2(jnp.moveaxis(x, -1, -3))  # [..., 3, h, w // 2 + 1] complex
    p = jnp.real(f) ** 2 + jnp.imag(f) ** 2
    mag = jnp.sqrt(p[..., 0, :, :] + p[..., 1, :, :] + p[..., 2, :, :])  # [..., h, w//2+1]
    wt = np.full((w // 2 + 1,), 2.0, np.float32)
    wt[0] = 1.0
    if w % 2 == 0:
        wt[-1] = 1.0
    col = jnp.sum(mag, axis=-2)  # [..., w // 2 + 1]
    return (col @ jnp.asarray(wt)) / (h * w)


def gt_spectral_pyramid(images: Array, factors: tuple[int, ...]) -> Array:
    """Ground-truth ``X`` of one keyframe at every LOD level, summed over cameras.

    Args:
      images: ``[K, H, W, 3]`` float in [0, 1], full resolution.
      factors: downsampling factor per level, coarsest first (e.g. ``(4, 2, 1)``).

    Returns:
      ``[L + 1]``: ``X(Iⁿ)`` for each level, then ``X(I)`` at full resolution last.
    """
    xs = [jnp.sum(spectral_mass(downsample(images, n))) for n in factors]
    xs.append(jnp.sum(spectral_mass(images)))
    return jnp.stack(xs)


@dataclasses.dataclass(frozen=True)
class SchedulerConfig:
    """Static scheduler settings."""

    num_levels: int = 3
    """Number of LOD levels (level 0 coarsest, ``num_levels - 1`` full resolution)."""
    tau_f: float = 2.0
    """LOD test: one level finer when ``r′ < tau_f``."""
    scheduling: bool = True
    """False: uniform sampling and the fixed LOD schedule (the ablation)."""
    steps_per_level: int = 3
    """Fixed schedule only: steps of a keyframe at a level before it moves finer."""
    initial_r: float | None = None
    """``r`` of a new keyframe; None = max(largest r in the buffer, 2 tau_f)."""
    power: float = 1.0
    """Keyframes are drawn ``∝ r ** power`` (1: the paper's Eq. 9 weights). See
    `sampling_probabilities`."""


class SchedulerState(eqx.Module):
    """Per-keyframe-slot scheduler state (capacity C, padded with ``valid``).

    Fields: ``gt_x [C, L + 1]`` ground-truth spectra per level (+ full res last),
    ``r [C]`` sampling weights (Eq. 9), ``r_prime [C]`` last LOD-test ratio ``r′``,
    ``level [C] int32`` current LOD level, ``steps [C] int32`` optimisation steps taken
    by the keyframe (all levels), ``valid [C] bool`` slot in use.
    """

    gt_x: Array
    r: Array
    r_prime: Array
    level: Array
    steps: Array
    valid: Array


class FrequencyScheduler(NamedTuple):
    """The scheduler's pure functions (see the module docstring)."""

    init: object
    add: object
    update: object
    sample: object
    config: SchedulerConfig


def frequency_scheduler(config: SchedulerConfig = SchedulerConfig()) -> FrequencyScheduler:
    """Build the `(init, add, update, sample)` functions for ``config``."""
    num_levels = int(config.num_levels)

    def init(capacity: int) -> SchedulerState:
        """Empty state for ``capacity`` keyframe slots."""
        return SchedulerState(
            gt_x=jnp.ones((capacity, num_levels + 1), jnp.float32),
            r=jnp.zeros((capacity,), jnp.float32),
            r_prime=jnp.zeros((capacity,), jnp.float32),
            level=jnp.zeros((capacity,), jnp.int32),
            steps=jnp.zeros((capacity,), jnp.int32),
            valid=jnp.zeros((capacity,), bool),
        )

    def add(state: SchedulerState, slot, gt_x: Array) -> SchedulerState:
        """Register keyframe ``slot`` with its ground-truth spectra ``gt_x [L + 1]``.

        It starts at level 0 (coarsest) with ``r = initial_r``.
        """
        if config.initial_r is None:
            rmax = jnp.max(jnp.where(state.valid, state.r, 0.0))
            r0 = jnp.maximum(rmax, 2.0 * config.tau_f)
        else:
            r0 = jnp.asarray(config.initial_r, jnp.float32)
        return SchedulerState(
            gt_x=state.gt_x.at[slot].set(jnp.asarray(gt_x, jnp.float32)),
            r=state.r.at[slot].set(r0),
            r_prime=state.r_prime.at[slot].set(jnp.inf),
            level=state.level.at[slot].set(0),
            steps=state.steps.at[slot].set(0),
            valid=state.valid.at[slot].set(True),
        )

    def update(state: SchedulerState, slot, level, render_x: Array) -> SchedulerState:
        """After a step of keyframe ``slot`` at LOD ``level`` whose renders had ``render_x``.

        Args:
          render_x: ``[K]`` (or ``[]``) spectral mass of the step's renders
            (`spectral_mass` of ``[K, h, w, 3]``), summed over cameras here.
        """
        xr = jnp.maximum(jnp.sum(jnp.asarray(render_x, jnp.float32)), 1e-12)
        level = jnp.asarray(level, jnp.int32)
        r = state.gt_x[slot, num_levels] / xr
        r_prime = state.gt_x[slot, level] / xr
        steps = state.steps[slot] + 1
        if config.scheduling:
            finer = r_prime < config.tau_f
        else:
            finer = steps >= (level + 1) * config.steps_per_level
        new_level = jnp.minimum(level + finer.astype(jnp.int32), num_levels - 1)
        return SchedulerState(
            gt_x=state.gt_x,
            r=state.r.at[slot].set(r),
            r_prime=state.r_prime.at[slot].set(r_prime),
            level=state.level.at[slot].set(new_level),
            steps=state.steps.at[slot].set(steps),
            valid=state.valid,
        )

    def sample(state: SchedulerState, key: Array) -> Array:
        """Draw one keyframe slot ``[] int32``: ∝ ``r ** power`` (scheduling) or uniform,
        valid slots only."""
        logits = _log_weights(state, config.scheduling, config.power)
        return jax.random.categorical(key, logits).astype(jnp.int32)

    return FrequencyScheduler(init, add, update, sample, config)


def _log_weights(state: SchedulerState, scheduling: bool, power: float) -> Array:
    """``[C]`` log sampling weights: ``power · log r`` (scheduling) or 0, ``-inf`` for
    invalid slots (and slots with ``r <= 0``). In log space so a large ``power`` cannot
    overflow."""
    if scheduling:
        ok = state.valid & (state.r > 0)
        lw = float(power) * jnp.log(jnp.where(ok, state.r, 1.0))
    else:
        ok = state.valid
        lw = jnp.zeros(state.r.shape, jnp.float32)
    return jnp.where(ok, lw, -jnp.inf)


def sampling_probabilities(state: SchedulerState, scheduling: bool = True,
                           power: float = 1.0) -> Array:
    """``[C]`` probabilities `sample` draws from (for tests and diagnostics); all zero
    when no slot can be drawn."""
    lw = _log_weights(state, scheduling, power)
    p = jax.nn.softmax(jnp.where(jnp.isfinite(lw), lw, -1e30))
    return jnp.where(jnp.isfinite(lw), p, 0.0)
