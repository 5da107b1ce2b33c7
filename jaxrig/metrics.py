"""Image metrics (JAX) and trajectory metrics (NumPy float64, host side).

Image metrics (`psnr`, `ssim`, `ssim_map`) are pure JAX: differentiable, jit-able
and batched over any leading dimensions of ``[..., H, W, C]`` images.

Trajectory metrics follow evo's definitions (Grupp, github.com/MichaelGrupp/evo),
so numbers are comparable with ``evo_ape`` / ``evo_rpe``:

* `associate`: evo's ``sync.associate_trajectories`` (nearest timestamp within
  ``max_diff``, starting from the shorter trajectory).
* `umeyama`: Umeyama (PAMI 1991) least-squares ``y ~= s R x + t``.
* `ate_rmse`: evo APE, translation part, RMSE, after alignment.
* `rpe`: evo RPE with a delta in frames over consecutive pairs
  (``all_pairs=False``): ``E_i = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``, translation
  norm and rotation angle (degrees) of ``E_i``, RMSE of each.

All poses are ``world_from_cam`` ``[N, 4, 4]`` float64 matrices (as in TUM files).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxrig.io.tum import TumTrajectory

__all__ = [
    "AssociationError",
    "TrajectoryMetrics",
    "align_poses",
    "associate",
    "ate_rmse",
    "evaluate_trajectory",
    "gaussian_kernel_1d",
    "psnr",
    "rotation_angle_deg",
    "rpe",
    "ssim",
    "ssim_map",
    "umeyama",
]

AlignMode = Literal["none", "se3", "sim3"]


# --------------------------------------------------------------------------- images


def psnr(img_a: Array, img_b: Array, data_range: float = 1.0) -> Array:
    """Peak signal-to-noise ratio in dB, ``10 log10(R^2 / MSE)``.

    Args:
      img_a, img_b: ``[..., H, W, C]`` float images of the same shape.
      data_range: ``R``, the value range of the images (1 for [0, 1] floats,
        255 for 8-bit values).

    Returns:
      ``[...]`` PSNR per image (``inf`` for identical images).
    """
    diff = _as_float(img_a) - _as_float(img_b)
    mse = jnp.mean(diff * diff, axis=(-3, -2, -1))
    return 10.0 * jnp.log10(jnp.asarray(data_range, mse.dtype) ** 2 / mse)


def _as_float(img) -> Array:
    """The image as a JAX float array (integer images become float32, values unchanged)."""
    img = jnp.asarray(img)
    return img if jnp.issubdtype(img.dtype, jnp.floating) else img.astype(jnp.float32)


def gaussian_kernel_1d(sigma: float = 1.5, truncate: float = 3.5) -> np.ndarray:
    """Normalised 1-D Gaussian taps ``[2 r + 1]`` float64, ``r = int(truncate * sigma + 0.5)``.

    The radius rule is scipy.ndimage's, which scikit-image's SSIM uses (11 taps
    for sigma 1.5, truncate 3.5).
    """
    r = int(truncate * sigma + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def _blur_axis(x: Array, taps: np.ndarray, axis: int) -> Array:
    """Correlate ``x`` with ``taps`` along ``axis``, borders half-sample symmetric.

    numpy's ``symmetric`` padding (``d c b a | a b c d | d c b a``) is
    scipy.ndimage's ``reflect`` mode, the one scikit-image's SSIM uses.
    """
    r = (taps.shape[0] - 1) // 2
    axis = axis % x.ndim
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r, r)
    xp = jnp.pad(x, pad, mode="symmetric")
    n = x.shape[axis]
    out = jnp.zeros_like(x)
    for i, w in enumerate(taps):
        sl = [slice(None)] * x.ndim
        sl[axis] = slice(i, i + n)
        out = out + jnp.asarray(w, x.dtype) * xp[tuple(sl)]
    return out


def _gaussian_blur_hw(x: Array, taps: np.ndarray) -> Array:
    """Separable Gaussian blur over the H and W axes of ``[..., H, W, C]``."""
    return _blur_axis(_blur_axis(x, taps, -3), taps, -2)


def ssim_map(
    img_a: Array,
    img_b: Array,
    data_range: float = 1.0,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
) -> Array:
    """Per-pixel SSIM ``[..., H, W, C]``, Gaussian-weighted (Wang et al. 2004).

    Matches scikit-image ``structural_similarity(..., channel_axis=-1,
    gaussian_weights=True, sigma=sigma, use_sample_covariance=False,
    data_range=data_range, full=True)``: Gaussian window with truncate 3.5
    (11 taps for sigma 1.5), population covariances, borders reflected
    (half-sample symmetric). Each channel is treated independently.
    For a D-SSIM loss use ``(1 - ssim_map(...)) / 2`` or ``1 - ssim(...)``.

    Args:
      img_a, img_b: ``[..., H, W, C]`` images of the same shape (integer
        images are converted to float32; pass ``data_range=255`` for 8-bit).
    """
    x = _as_float(img_a)
    y = _as_float(img_b)
    if x.shape != y.shape:
        raise ValueError(f"ssim: image shapes differ: {x.shape} vs {y.shape}")
    if x.ndim < 3:
        raise ValueError(f"ssim: expected [..., H, W, C] images, got shape {x.shape}")
    taps = gaussian_kernel_1d(sigma)
    blur = lambda z: _gaussian_blur_hw(z, taps)
    ux, uy = blur(x), blur(y)
    vx = blur(x * x) - ux * ux
    vy = blur(y * y) - uy * uy
    vxy = blur(x * y) - ux * uy
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    num = (2.0 * ux * uy + c1) * (2.0 * vxy + c2)
    den = (ux * ux + uy * uy + c1) * (vx + vy + c2)
    return num / den


def ssim(
    img_a: Array,
    img_b: Array,
    data_range: float = 1.0,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
) -> Array:
    """Mean SSIM ``[...]`` of ``[..., H, W, C]`` images, as scikit-image computes it.

    The SSIM map (see `ssim_map`) is averaged after cropping
    ``pad = (win_size - 1) // 2`` pixels (5 for sigma 1.5) from every image
    border, exactly as scikit-image does; H and W must be at least ``win_size``.
    """
    smap = ssim_map(img_a, img_b, data_range, sigma, k1, k2)
    win = gaussian_kernel_1d(sigma).shape[0]
    h, w = smap.shape[-3], smap.shape[-2]
    if h < win or w < win:
        raise ValueError(f"ssim: image {h}x{w} smaller than the {win}x{win} window")
    pad = (win - 1) // 2
    return jnp.mean(smap[..., pad : h - pad, pad : w - pad, :], axis=(-3, -2, -1))


# ---------------------------------------------------------------------- association


class AssociationError(ValueError):
    """Two trajectories share too few timestamps to be compared."""


def _matching_time_indices(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float, offset_2: float
) -> tuple[np.ndarray, np.ndarray]:
    """For each stamp of ``stamps_1`` the nearest of ``stamps_2 + offset_2`` within ``max_diff``.

    Same rule as evo's ``sync.matching_time_indices``: on ties the earlier
    stamp of ``stamps_2`` wins; if ``stamps_2`` is unsorted, plain argmin.
    """
    s2 = np.asarray(stamps_2, np.float64) + offset_2
    s1 = np.asarray(stamps_1, np.float64)
    i1: list[int] = []
    i2: list[int] = []
    if not np.all(np.diff(s2) >= 0):
        for a, t in enumerate(s1):
            d = np.abs(s2 - t)
            b = int(np.argmin(d))
            if d[b] <= max_diff:
                i1.append(a)
                i2.append(b)
        return np.asarray(i1, np.int64), np.asarray(i2, np.int64)
    for a, t in enumerate(s1):
        if t < s2[0] - max_diff or t > s2[-1] + max_diff:
            continue
        b = min(int(np.searchsorted(s2, t, side="right")), len(s2) - 1)
        d_up = s2[b] - t
        d_lo = t - s2[b - 1] if b > 0 else math.inf
        if d_up <= max_diff and d_up < d_lo:
            best = b
        elif d_lo <= max_diff and d_lo <= d_up:
            best = b - 1
        else:
            continue
        i1.append(a)
        i2.append(best)
    return np.asarray(i1, np.int64), np.asarray(i2, np.int64)


def associate(
    ref_stamps: np.ndarray,
    est_stamps: np.ndarray,
    max_diff: float = 0.01,
    offset: float = 0.0,
    min_matches: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Match timestamps of a reference and an estimate as evo does.

    Equivalent to ``evo.core.sync.associate_trajectories(ref, est,
    max_diff=max_diff, offset_2=offset)`` (nearest-time method): the shorter of
    the two (the estimate when equally long) is searched in the other.

    Args:
      ref_stamps: ``[N]`` seconds. est_stamps: ``[M]`` seconds.
      max_diff: the largest accepted ``|t_ref - (t_est + offset)|``, seconds.
      offset: added to the estimate's stamps for matching only.
      min_matches: fewer matches raise `AssociationError`.

    Returns:
      ``(ref_idx [P], est_idx [P])`` int64 indices of the matched pairs.
    """
    ref_stamps = np.asarray(ref_stamps, np.float64)
    est_stamps = np.asarray(est_stamps, np.float64)
    est_longer = est_stamps.shape[0] > ref_stamps.shape[0]
    if est_longer:
        ref_idx, est_idx = _matching_time_indices(ref_stamps, est_stamps, max_diff, offset)
    else:
        est_idx, ref_idx = _matching_time_indices(est_stamps, ref_stamps, max_diff, -offset)
    if ref_idx.shape[0] < min_matches:
        raise AssociationError(
            f"only {ref_idx.shape[0]} matching timestamps (need {min_matches}) between "
            f"{ref_stamps.shape[0]} reference and {est_stamps.shape[0]} estimated poses "
            f"with max. time difference {max_diff} s and offset {offset} s"
        )
    return ref_idx, est_idx


# ------------------------------------------------------------------------ alignment


def umeyama(
    x: np.ndarray, y: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``y_i ~= s R x_i + t`` (Umeyama 1991, eqs. 34-43).

    Args:
      x, y: ``[N, 3]`` corresponding points (e.g. estimated and reference
        camera centres), N >= 3 and not collinear.
      with_scale: estimate ``s``; otherwise ``s = 1``.

    Returns:
      ``(R [3, 3], t [3], s)`` float64.

    Raises:
      ValueError: shapes differ, or the cross-covariance has rank < 2.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 2:
        raise ValueError(f"umeyama: point sets must be [N, m] of equal shape: {x.shape}, {y.shape}")
    n, m = x.shape
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    var_x = np.sum(xc * xc) / n
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise ValueError("umeyama: degenerate point configuration (covariance rank < m - 1)")
    s_mat = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s_mat[m - 1, m - 1] = -1.0
    r = u @ s_mat @ vt
    c = float(np.trace(np.diag(d) @ s_mat) / var_x) if with_scale else 1.0
    t = my - c * (r @ mx)
    return r, t, c


def align_poses(
    est_mats: np.ndarray, ref_mats: np.ndarray, mode: AlignMode = "se3"
) -> tuple[np.ndarray, float]:
    """Align estimated poses to reference poses by their positions (evo ``align``).

    ``sim3`` scales the estimate's translations by ``s`` then applies the rigid
    ``[R | t]`` on the left (``ref_world_from_est_world``); ``se3`` the same with
    ``s = 1``; ``none`` returns the input.

    Args:
      est_mats: ``[N, 4, 4]`` estimated ``world_from_cam``.
      ref_mats: ``[N, 4, 4]`` reference ``world_from_cam``.

    Returns:
      ``(aligned [N, 4, 4] float64, scale)``.
    """
    est = np.asarray(est_mats, np.float64)
    if mode == "none":
        return est.copy(), 1.0
    if mode not in ("se3", "sim3"):
        raise ValueError(f"unknown alignment {mode!r}; expected 'none', 'se3' or 'sim3'")
    r, t, s = umeyama(est[:, :3, 3], np.asarray(ref_mats)[:, :3, 3], with_scale=mode == "sim3")
    out = est.copy()
    out[:, :3, 3] *= s
    g = np.eye(4)
    g[:3, :3] = r
    g[:3, 3] = t
    return g[None] @ out, s


# -------------------------------------------------------------------------- errors


def _inverse_se3(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid ``[..., 4, 4]`` matrices."""
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
    """Angle in degrees ``[...]`` of rotation matrices ``[..., 3, 3]`` (norm of the SO(3) log).

    ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)``, accurate at small angles too.
    """
    rot = np.asarray(rot, np.float64)
    w = np.stack(
        [
            rot[..., 2, 1] - rot[..., 1, 2],
            rot[..., 0, 2] - rot[..., 2, 0],
            rot[..., 1, 0] - rot[..., 0, 1],
        ],
        axis=-1,
    )
    sin = 0.5 * np.linalg.norm(w, axis=-1)
    cos = 0.5 * (np.trace(rot, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def ate_rmse(ref_positions: np.ndarray, est_positions: np.ndarray) -> float:
    """RMSE of ``|p_est - p_ref|`` over ``[N, 3]`` positions (evo APE translation part)."""
    e = np.asarray(est_positions, np.float64) - np.asarray(ref_positions, np.float64)
    return float(math.sqrt(np.mean(np.sum(e * e, axis=-1))))


def rpe(ref_mats: np.ndarray, est_mats: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """Relative pose error over frame pairs ``(i, i + delta)``, i = 0, delta, 2 delta, ...

    evo's RPE with ``delta_unit=frames, all_pairs=False``:
    ``E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d})`` with Q the reference and P
    the estimate (``world_from_cam``).

    Returns:
      ``(translation RMSE, rotation RMSE in degrees)`` of ``E_i``.
    """
    ref = np.asarray(ref_mats, np.float64)
    est = np.asarray(est_mats, np.float64)
    if delta < 1 or int(delta) != delta:
        raise ValueError(f"rpe: delta must be a positive integer number of frames, got {delta}")
    ids = np.arange(0, ref.shape[0], int(delta))
    if ids.shape[0] < 2:
        raise ValueError(f"rpe: delta {delta} leaves no pair among {ref.shape[0]} poses")
    i, j = ids[:-1], ids[1:]
    q_rel = _inverse_se3(ref[i]) @ ref[j]
    p_rel = _inverse_se3(est[i]) @ est[j]
    err = _inverse_se3(q_rel) @ p_rel
    trans = np.linalg.norm(err[:, :3, 3], axis=-1)
    rot = rotation_angle_deg(err[:, :3, :3])
    return float(math.sqrt(np.mean(trans**2))), float(math.sqrt(np.mean(rot**2)))


@dataclass(frozen=True)
class TrajectoryMetrics:
    """Result of `evaluate_trajectory`.

    Attributes:
      n: number of associated poses.
      ate_rmse: ATE RMSE after alignment, in the reference's length unit.
      rpe_trans_rmse: RPE translation RMSE (same unit), estimate aligned.
      rpe_rot_rmse_deg: RPE rotation RMSE in degrees.
      scale: the Sim(3) scale applied to the estimate (1 for ``se3``/``none``).
    """

    n: int
    ate_rmse: float
    rpe_trans_rmse: float
    rpe_rot_rmse_deg: float
    scale: float

    def as_dict(self) -> dict:
        return {
            "n": self.n,
            "ate_rmse": self.ate_rmse,
            "rpe_trans_rmse": self.rpe_trans_rmse,
            "rpe_rot_rmse_deg": self.rpe_rot_rmse_deg,
            "scale": self.scale,
        }


def evaluate_trajectory(
    est: TumTrajectory,
    ref: TumTrajectory,
    align: AlignMode = "sim3",
    delta: int = 1,
    max_diff: float = 0.01,
    offset: float = 0.0,
) -> TrajectoryMetrics:
    """Associate by timestamp, align the estimate to the reference, compute ATE and RPE.

    Same numbers as evo: ``associate_trajectories(ref, est, max_diff, offset)``,
    ``est.align(ref, correct_scale=align == 'sim3')`` (skipped for ``none``),
    APE translation RMSE, RPE translation and rotation-angle-in-degrees RMSE
    (both on the aligned estimate).

    Raises:
      AssociationError: fewer than 3 shared timestamps.
      ValueError: degenerate alignment, or ``delta`` leaves no pair.
    """
    ri, ei = associate(ref.timestamps, est.timestamps, max_diff=max_diff, offset=offset)
    ref_m = ref.matrices()[ri]
    est_m = est.matrices()[ei]
    aligned, scale = align_poses(est_m, ref_m, align)
    ate = ate_rmse(ref_m[:, :3, 3], aligned[:, :3, 3])
    rt, rr = rpe(ref_m, aligned, delta)
    return TrajectoryMetrics(int(ri.shape[0]), ate, rt, rr, float(scale))
