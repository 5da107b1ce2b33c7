"""Online rig tracking (paper §3.1, "Subsequent Pose Estimation", Eq. 2–3).

After the bootstrap (`jaxrig.bootstrap`), every new rig timestep t gets the pose of every
camera from feature matches alone:

1. **Features** of each camera's frame (`jaxrig.features.extract`, host, one thread per
   camera). A missing frame (``None``) or one with too few keypoints (blocked, black)
   gives that camera weight 0 for this timestep, with a warning naming camera and frame.
2. **Prediction**: constant velocity on ``central_from_world``.
3. **Per-camera 2D–3D matching** (`guided_match`): each camera k matches its keypoints
   only against its own point subset ``subset[k]`` (capped at ``subset_size`` points,
   refreshed at every keyframe from the points visible in camera k, its own points
   first), searching a window of ``search_radius_px`` around each point's predicted
   projection. The correspondences are padded to a fixed ``[K, max_matches]`` so the
   solve has one compiled shape per rig (the fixed-size Jacobian of the paper).
4. **Rig BA (Eq. 3)**, `rig_pose_lm`: only ``central_from_world(t)`` is solved for; camera
   k is ``cam_from_central[k] @ central_from_world(t)`` with ``cam_from_central`` held
   fixed. Levenberg–Marquardt through optimistix on the 6-dof left tangent delta, in
   ``rounds`` IRLS rounds (Huber weights and a median + ``mad_k``·MAD rejection
   recomputed at the current estimate before each). Per-camera weights:

   * *balancing* — each camera's robust weight is capped at the median camera's:
     ``b_k = min(1, n_med / n_k)`` with ``n_k`` camera k's inliers and ``n_med`` the median
     of ``n_k`` over the cameras with at least ``min_camera_obs`` inliers (cameras below
     that get ``b_k = 0``). A camera with 10× more points than the others then pulls
     like the median camera, not like ten of them; cameras with few points keep their
     natural (smaller) weight. (The paper defers its rule to an appendix we do not
     have; this is ours.)
   * *consistency (desync)* — from the second round on, camera k's median inlier error
     ``e_k`` is compared with the median over cameras ``e_ref``; above
     ``lim = max(desync_ratio · e_ref, desync_min_px)`` the camera is down-weighted by
     ``(lim / e_k)²``; likewise when its inlier fraction is below 0.7× the median
     camera's, by ``(frac_k / frac_ref)²`` (both factors multiply). The camera is
     reported, and kept out of the keyframe (map) while its weight is below 0.5: a
     desynchronised or mis-calibrated camera has residuals no rigid pose can explain.

   Option ``random_camera_grad`` (the paper's speed-up): each LM iteration linearises a
   randomly chosen camera's residuals only, while the step is accepted on the cost over
   all cameras (`rig_pose_random_camera`).
5. **Fallback**: when the predicted start yields too few inliers, each camera's keypoints
   are matched globally (no window) against the points of recent keyframes, the batched
   JAX PnP RANSAC (`jaxrig.ransac`) runs for all cameras at once, the camera with the
   most inliers gives the start, and steps 3–4 run again. If that fails too the timestep
   is *lost*: the output is the prediction (never NaN) and tracking continues.
6. **Keyframes**: a timestep becomes a keyframe for the whole rig when the median
   displacement of its matched keypoints against their positions in the last keyframe
   exceeds ``max(keyframe_disp_frac · W, keyframe_disp_px)`` and at least
   ``keyframe_min_matches`` inliers remain (the form of the on-the-fly NVS peer's rule,
   NOTES.md; its 30 px floor is 9 % of a 320 px frame, and at that spacing the map
   points go stale before the next keyframe: street/front3 and helmet5 lost track, so
   the floor here is ``keyframe_disp_px``). Two guards refresh the map early: the tracked
   inliers fall below ``keyframe_min_tracked_frac`` of those at the last keyframe
   (*starving*), or one camera's median inlier error exceeds ``keyframe_max_error_px``
   (*error*: the map no longer explains that camera's view, e.g. while the rig
   calibration is still converging). `TrackOutput.info["keyframe_reason"]` says which
   rule fired; `may_be_keyframe` is a cheap look-ahead (no image) for the next timestep.
7. **Triangulation** at keyframes (`jaxrig.triangulate`): new points for each camera from
   its previous keyframes (across time) and from overlapping cameras of the same
   timestep (rig stereo, the baseline known from ``cam_from_central``); matches are
   restricted by the epipolar (Sampson) distance of the known poses, points must pass
   parallax, positive-depth and reprojection checks.
8. Optional **windowed refinement** (``window_ba``): after each keyframe, a rig BA
   (`jaxrig.ba.schur_lm`) over the last ``window_keyframes`` keyframes' central poses
   and the points they observe, and (``refine_rig``, on by default) ``cam_from_central``,
   blended into the state at ``rig_refine_rate`` per keyframe; the oldest two keyframes
   of the window are held fixed (gauge and scale). The rig refinement matters: the
   bootstrap's lever arms can be off by a rig's size (street/helmet5 s2: up to 0.2 m on
   a 0.15 m rig, 0.6 deg), and a wrong rig held fixed makes the cameras' rig-implied
   poses disagree more as the rig turns, which the tracker absorbs as scale drift
   (helmet5 s2: 35 % over 120 timesteps, ATE 1.37 %; refined: 0.04 %).

Ablation ``single_ba=True``: each camera is tracked on its own (same matching and solver
with K = 1 per camera, vmapped), with no rig constraint: the paper's "Single BA" row. The
outputs' ``cam_from_world[k]`` are then the cameras' own estimates and
``central_from_world`` is the central camera's.

State lives on the host (`TrackState`, a dataclass of NumPy arrays: picklable); the
numeric kernels are pure JAX functions (`rig_pose_lm`, `single_pose_lm`), jitted here at
the driver level with static shapes.

Conventions: OpenCV axes, ``a_from_b`` transforms as ``[4, 4]`` float64 matrices on the
host (jaxlie ``SE3`` inside the kernels), pixel centres at +0.5, world = the bootstrap's
(central camera at t = 0, scaled so the mean step is 0.1).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import time
import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import optimistix as optx
from jax import Array
from scipy.spatial import cKDTree

from jaxrig import ba, ransac
from jaxrig import features as ft
from jaxrig import triangulate as tri

__all__ = [
    "KeyframeView",
    "PointMap",
    "RigPoseResult",
    "TrackConfig",
    "TrackOutput",
    "TrackState",
    "TrackingError",
    "TrackingWarning",
    "finish_tracking",
    "guided_match",
    "init_tracking",
    "may_be_keyframe",
    "rig_pose_lm",
    "rig_pose_random_camera",
    "single_pose_lm",
    "track_timestep",
]


class TrackingError(ValueError):
    """Tracking cannot use an input (message names camera and frame)."""


class TrackingWarning(UserWarning):
    """A recoverable problem with one camera or timestep (message names them)."""


@dataclasses.dataclass(frozen=True)
class TrackConfig:
    """Settings of the tracker (static; hashable).

    Attributes:
      features: extraction settings (the map's descriptors come from the same extractor).
      min_features: a camera frame with fewer keypoints is treated as blocked (weight 0).
      subset_size: points per camera subset.
      max_matches: correspondences per camera in the solve (the fixed Jacobian size).
      subset_max_age: subset candidates must have been seen within this many timesteps.
      search_radius_px: guided-matching window around each predicted projection.
      wide_radius_px: second, wider window when the first gives too few matches.
      ratio: Lowe ratio test inside the window.
      max_desc_dist: L2 distance of unit SIFT descriptors above which no match is made.
      huber_px, rounds, max_steps, mad_k, min_reject_px: robust LM of the rig pose.
      balance: inter-camera balancing (see module docstring).
      min_camera_obs: a camera needs this many inliers to count in the rig solve.
      desync_ratio, desync_min_px: per-camera consistency down-weighting (0 disables).
      random_camera_grad: the paper's per-iteration random-camera linearisation.
      min_inliers: fewer inliers in total → the prediction failed (fallback / lost).
      max_error_px: a median inlier error above this also means failure (up to twice it is
        tolerated with ``well_matched_inliers`` or more inliers: see `_ok`).
      pnp_hypotheses, pnp_threshold_px: fallback batched PnP RANSAC.
      reloc_keyframes: recent keyframes whose points the fallback matches against.
      keyframe_disp_frac, keyframe_disp_px, keyframe_min_matches,
      keyframe_min_tracked_frac, keyframe_max_error_px: the keyframe rule (module
      docstring; ``keyframe_max_error_px = 0`` disables the error guard).
      keep_keyframes: keyframe views (features + associations) kept in the state.
      tri_keyframes: previous keyframes of the same camera triangulated against.
      tri_max_reproj_px, tri_min_parallax_deg, tri_max_sampson_px: triangulation checks.
      stereo: rig-stereo triangulation between overlapping cameras of one timestep.
      stereo_min_overlap: a camera pair is triangulated (rig stereo) only when one of them
        sees at least this many of the other's map points at the keyframe.
      tri_max_keypoints: unassociated keypoints per view (strongest first) searched for new
        points (the epipolar matching is quadratic in this count).
      window_ba: windowed refinement after each keyframe.
      window_keyframes: keyframes in the window.
      window_max_points: capacity of the window BA (the most observed points are kept;
        observations capacity is 4x).
      window_iters: LM iterations per rejection round of the window BA (2 rounds).
      refine_rig: let the window BA refine ``cam_from_central`` (damped, slow).
      rig_refine_rate: fraction of the window BA's rig correction applied per keyframe.
      refine_focal: let the window BA refine the focal lengths (blended at
        ``focal_refine_rate`` per keyframe, in log focal).
      single_ba: ablation, each camera tracked independently (no rig constraint).
      feature_threads: threads extracting the K cameras' features.
      seed: PRNG seed (RANSAC, random-camera choice).
    """

    features: ft.FeatureConfig = ft.FeatureConfig()
    min_features: int = 30
    subset_size: int = 768
    max_matches: int = 512
    subset_max_age: int = 40
    search_radius_px: float = 16.0
    wide_radius_px: float = 48.0
    ratio: float = 0.85
    max_desc_dist: float = 0.7
    huber_px: float = 1.5
    rounds: int = 3
    max_steps: int = 8
    mad_k: float = 4.0
    min_reject_px: float = 2.0
    balance: bool = True
    min_camera_obs: int = 8
    desync_ratio: float = 2.5
    desync_min_px: float = 1.0
    random_camera_grad: bool = False
    min_inliers: int = 20
    well_matched_inliers: int = 200
    max_error_px: float = 2.0
    pnp_hypotheses: int = 256
    pnp_threshold_px: float = 4.0
    reloc_keyframes: int = 4
    keyframe_disp_frac: float = 0.03
    keyframe_disp_px: float = 20.0
    keyframe_min_matches: int = 30
    keyframe_min_tracked_frac: float = 0.6
    keyframe_max_error_px: float = 1.0
    keep_keyframes: int = 8
    tri_keyframes: int = 2
    tri_max_reproj_px: float = 2.0
    tri_min_parallax_deg: float = 1.0
    tri_max_sampson_px: float = 1.5
    stereo: bool = True
    stereo_min_overlap: int = 10
    tri_max_keypoints: int = 1024
    window_ba: bool = True
    window_keyframes: int = 6
    window_max_points: int = 1024
    window_iters: int = 5
    refine_rig: bool = True
    rig_refine_rate: float = 0.1
    refine_focal: bool = False
    focal_refine_rate: float = 0.1
    single_ba: bool = False
    feature_threads: int = 2
    seed: int = 0


# ----------------------------------------------------------------------------- host SE3


def _inv(M: np.ndarray) -> np.ndarray:
    """Inverse of rigid ``[..., 4, 4]`` transforms."""
    R = M[..., :3, :3]
    t = M[..., :3, 3]
    out = np.zeros_like(M)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def _rigid(M: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` with each finite rotation block projected onto SO(3) (nearest, by
    SVD) and the last row exact; non-finite transforms are returned unchanged. A solve in
    float32 that diverges can return a non-unit quaternion, i.e. a scaled rotation, and a
    velocity built from it grows the predicted pose geometrically until it overflows."""
    M = np.array(M, np.float64, copy=True)
    flat = M.reshape(-1, 4, 4)
    fin = np.isfinite(flat).all((1, 2))
    if fin.any():
        U, _, Vt = np.linalg.svd(flat[fin, :3, :3])
        d = np.sign(np.linalg.det(U @ Vt))
        U[:, :, 2] *= d[:, None]
        flat[fin, :3, :3] = U @ Vt
        flat[fin, 3] = [0.0, 0.0, 0.0, 1.0]
    return flat.reshape(M.shape)


def _to_wxyz_xyz(M: np.ndarray) -> np.ndarray:
    """``[..., 4, 4]`` → ``[..., 7]`` float32 jaxlie ``wxyz_xyz``."""
    from jaxrig.io.tum import matrix_to_quat_xyzw

    q = matrix_to_quat_xyzw(M[..., :3, :3])
    return np.concatenate([q[..., 3:4], q[..., :3], M[..., :3, 3]], -1).astype(np.float32)


def _from_wxyz_xyz(v: np.ndarray) -> np.ndarray:
    """``[..., 7]`` jaxlie ``wxyz_xyz`` → ``[..., 4, 4]`` float64."""
    from jaxrig.io.tum import quat_xyzw_to_matrix

    v = np.asarray(v, np.float64)
    out = np.zeros(v.shape[:-1] + (4, 4))
    out[..., :3, :3] = quat_xyzw_to_matrix(np.concatenate([v[..., 1:4], v[..., 0:1]], -1))
    out[..., :3, 3] = v[..., 4:]
    out[..., 3, 3] = 1.0
    return out


# ----------------------------------------------------------------------------- JAX kernels


class RigPoseResult(eqx.Module):
    """Result of the rig pose solve.

    Attributes:
      central_from_world: SE3 ``[]`` (``[K]`` in the single-camera vmapped form).
      inlier: ``[K, N]`` bool, observations kept in the last round.
      error_px: ``[K, N]`` reprojection error norms at the solution.
      num_inliers: ``[K]`` int32.
      median_error_px: ``[K]`` median inlier error per camera (nan without inliers).
      balance_weight: ``[K]`` balancing factor ``b_k`` of the last round.
      desync_weight: ``[K]`` consistency factor of the last round (1 = consistent).
    """

    central_from_world: jaxlie.SE3
    inlier: Array
    error_px: Array
    num_inliers: Array
    median_error_px: Array
    balance_weight: Array
    desync_weight: Array


def _rig_errors(central_from_world, cam_from_central, focal, principal, points, uv):
    """``(residual [K, N, 2], depth [K, N])`` of camera k seeing ``points[k]``."""
    cfw = jax.vmap(lambda a: a @ central_from_world)(cam_from_central)
    pc = jax.vmap(ba.se3_apply_one)(cfw, points)
    z = pc[..., 2]
    zs = jnp.where(jnp.abs(z) < 1e-6, 1e-6, z)
    proj = focal[:, None, None] * pc[..., :2] / zs[..., None] + principal[:, None, :]
    return proj - uv, z


def _nanmedian_rows(x: Array, keep: Array) -> Array:
    return jnp.nanmedian(jnp.where(keep, x, jnp.nan), axis=-1)


def _weights(e, valid, thr, camera_weight, use_desync, *, huber, balance, min_camera_obs,
             desync_ratio, desync_min_px):
    """Per-observation sqrt-weights ``[K, N]`` and the per-camera factors of one round."""
    inl = valid & (e <= thr)
    n_k = jnp.sum(inl, axis=1)
    has = (n_k >= min_camera_obs) & (camera_weight > 0)
    n_med = jnp.nanmedian(jnp.where(has, n_k.astype(e.dtype), jnp.nan))
    b = jnp.where(has, jnp.where(balance, jnp.minimum(1.0, n_med / jnp.maximum(n_k, 1)), 1.0),
                  0.0)
    b = jnp.where(jnp.isfinite(b), b, 0.0)
    e_k = _nanmedian_rows(e, inl)
    e_ref = jnp.nanmedian(jnp.where(has, e_k, jnp.nan))
    lim = jnp.maximum(desync_ratio * e_ref, desync_min_px)
    d = jnp.where(has & (e_k > lim), (lim / jnp.maximum(e_k, 1e-9)) ** 2, 1.0)
    # A camera whose correspondences are mostly rejected while the others' are not is
    # inconsistent too (its errors are beyond the shared threshold): same factor, on the
    # inlier fraction.
    n_valid = jnp.sum(valid, axis=1)
    cand = (n_valid >= min_camera_obs) & (camera_weight > 0)
    frac = n_k / jnp.maximum(n_valid, 1)
    f_ref = jnp.nanmedian(jnp.where(cand, frac, jnp.nan))
    low = cand & (frac < 0.7 * f_ref)
    d = d * jnp.where(low, (frac / jnp.maximum(f_ref, 1e-9)) ** 2, 1.0)
    d = jnp.where(use_desync & (desync_ratio > 0) & jnp.isfinite(d), d, 1.0)
    w = camera_weight * b * d
    sw = jnp.sqrt(w)[:, None] * jnp.sqrt(jnp.where(inl, ba.huber_weights(e, huber), 0.0))
    return sw, inl, n_k, e_k, b, d


def _threshold(e, valid, mad_k, min_reject_px):
    ev = jnp.where(valid, e, jnp.nan)
    med = jnp.nanmedian(ev)
    mad = jnp.nanmedian(jnp.abs(ev - med))
    thr = jnp.maximum(med + mad_k * mad, min_reject_px)
    return jnp.where(jnp.isfinite(thr), thr, min_reject_px)


def _lm_solver():
    return optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)


def rig_pose_lm(
    central_from_world: jaxlie.SE3,
    cam_from_central: jaxlie.SE3,
    focal: Array,
    principal: Array,
    points: Array,
    uv: Array,
    mask: Array,
    camera_weight: Array,
    *,
    huber: float = 1.5,
    rounds: int = 3,
    max_steps: int = 20,
    mad_k: float = 4.0,
    min_reject_px: float = 2.0,
    balance: bool = True,
    min_camera_obs: int = 8,
    desync_ratio: float = 2.5,
    desync_min_px: float = 1.0,
) -> RigPoseResult:
    """Rig BA of Eq. 3: the central pose only, every camera through its fixed rig transform.

    Minimises ``Σ_k Σ_j w_k ρ(‖π_k(cam_from_central[k] · T · X_kj) − x_kj‖)`` over ``T =
    central_from_world`` with optimistix's Levenberg–Marquardt on the left tangent delta
    (``T ← exp(δ) T``), in ``rounds`` IRLS rounds (see the module docstring for ρ, the
    rejection, the balancing ``b_k`` and the consistency factor).

    Args:
      central_from_world: SE3 ``[]`` initial guess (world → central camera).
      cam_from_central: SE3 batch ``[K]`` (fixed).
      focal: ``[K]`` pixels; principal: ``[K, 2]`` pixels.
      points: ``[K, N, 3]`` world points matched in camera k (padding anywhere finite).
      uv: ``[K, N, 2]`` their observed pixels; mask: ``[K, N]`` bool, real correspondences.
      camera_weight: ``[K]`` prior weight per camera in [0, 1] (0: missing / blocked).

    Returns:
      `RigPoseResult`.
    """
    K = points.shape[0]
    # Padding may hold anything (NaN included): replace it before it reaches a residual.
    points = jnp.where(mask[..., None], points, 0.0)
    uv = jnp.where(mask[..., None], uv, 0.0)
    solver = _lm_solver()
    kw = dict(huber=huber, balance=balance, min_camera_obs=min_camera_obs,
              desync_ratio=desync_ratio, desync_min_px=desync_min_px)

    def fn(y, args):
        T0, sw = args
        Tn = jaxlie.SE3.exp(y) @ T0
        r_, _ = _rig_errors(Tn, cam_from_central, focal, principal, points, uv)
        return jnp.where(sw[..., None] > 0, r_ * sw[..., None], 0.0)

    def one_round(carry, r):
        T, _, _ = carry
        res, z = _rig_errors(T, cam_from_central, focal, principal, points, uv)
        e = jnp.sqrt(jnp.sum(res**2, -1) + 1e-20)
        valid = mask & (z > 1e-6) & jnp.isfinite(e)
        thr = _threshold(e, valid, mad_k, min_reject_px)
        sw, _, _, _, b, d = _weights(e, valid, thr, camera_weight, r > 0, **kw)
        sol = optx.least_squares(fn, solver, jnp.zeros((6,), points.dtype), args=(T, sw),
                                 max_steps=max_steps, throw=False)
        y = jnp.where(jnp.all(jnp.isfinite(sol.value)), sol.value, 0.0)
        return (jaxlie.SE3.exp(y) @ T, b, d), None

    # One compiled round body (lax.scan), not `rounds` unrolled copies: compile time.
    init = (central_from_world, jnp.zeros((K,), points.dtype), jnp.ones((K,), points.dtype))
    (T, b, d), _ = jax.lax.scan(one_round, init, jnp.arange(rounds))
    res, z = _rig_errors(T, cam_from_central, focal, principal, points, uv)
    e = jnp.sqrt(jnp.sum(res**2, -1) + 1e-20)
    valid = mask & (z > 1e-6) & jnp.isfinite(e)
    thr = _threshold(e, valid, mad_k, min_reject_px)
    inl = valid & (e <= thr)
    n_k = jnp.sum(inl, axis=1).astype(jnp.int32)
    return RigPoseResult(T, inl, e, n_k, _nanmedian_rows(e, inl), b, d)


def rig_pose_random_camera(
    key: Array,
    central_from_world: jaxlie.SE3,
    cam_from_central: jaxlie.SE3,
    focal: Array,
    principal: Array,
    points: Array,
    uv: Array,
    mask: Array,
    camera_weight: Array,
    *,
    huber: float = 1.5,
    rounds: int = 3,
    max_steps: int = 20,
    mad_k: float = 4.0,
    min_reject_px: float = 2.0,
    balance: bool = True,
    min_camera_obs: int = 8,
    desync_ratio: float = 2.5,
    desync_min_px: float = 1.0,
) -> RigPoseResult:
    """`rig_pose_lm` with the paper's speed-up: each LM iteration linearises the residuals
    of one randomly chosen camera (among those with weight), while the damped step is
    accepted or rejected on the weighted cost over all cameras. Same arguments plus a PRNG
    ``key``; a hand-written LM loop (optimistix has no hook for a per-step residual
    subset)."""
    T = central_from_world
    K = points.shape[0]
    points = jnp.where(mask[..., None], points, 0.0)
    uv = jnp.where(mask[..., None], uv, 0.0)
    kw = dict(huber=huber, balance=balance, min_camera_obs=min_camera_obs,
              desync_ratio=desync_ratio, desync_min_px=desync_min_px)
    b = jnp.zeros((K,), points.dtype)
    d = jnp.ones((K,), points.dtype)
    for r in range(rounds):
        res, z = _rig_errors(T, cam_from_central, focal, principal, points, uv)
        e = jnp.sqrt(jnp.sum(res**2, -1) + 1e-20)
        valid = mask & (z > 1e-6) & jnp.isfinite(e)
        thr = _threshold(e, valid, mad_k, min_reject_px)
        sw, inl, _, _, b, d = _weights(e, valid, thr, camera_weight, r > 0, **kw)
        cam_w = jnp.sum(sw, axis=1)
        logits = jnp.where(cam_w > 0, 0.0, -jnp.inf)

        def resid(y, T0, sw=sw):
            Tn = jaxlie.SE3.exp(y) @ T0
            r_, _ = _rig_errors(Tn, cam_from_central, focal, principal, points, uv)
            return jnp.where(sw[..., None] > 0, r_ * sw[..., None], 0.0)  # [K, N, 2]

        def body(i, s, resid=resid, logits=logits):
            T0, lam, cost, k = s
            k, sub = jax.random.split(k)
            c = jax.random.categorical(sub, logits)
            y0 = jnp.zeros((6,), points.dtype)
            J = jax.jacfwd(lambda y: resid(y, T0)[c])(y0).reshape(-1, 6)
            rc = resid(y0, T0)[c].reshape(-1)
            H = J.T @ J
            H = H + lam * jnp.diag(jnp.diagonal(H)) + 1e-9 * jnp.eye(6, dtype=H.dtype)
            dy = jnp.linalg.solve(H, -J.T @ rc)
            dy = jnp.where(jnp.all(jnp.isfinite(dy)), dy, 0.0)
            cost_new = jnp.sum(resid(dy, T0) ** 2)
            better = cost_new < cost
            Tn = jaxlie.SE3.exp(dy) @ T0
            T1 = jax.tree.map(lambda a, b_: jnp.where(better, a, b_), Tn, T0)
            lam = jnp.where(better, lam * 0.3, lam * 10.0)
            return T1, lam, jnp.where(better, cost_new, cost), k

        key, sub = jax.random.split(key)
        cost0 = jnp.sum(resid(jnp.zeros((6,), points.dtype), T) ** 2)
        T, _, _, _ = jax.lax.fori_loop(0, max_steps, body,
                                       (T, jnp.asarray(1e-3, points.dtype), cost0, sub))
    res, z = _rig_errors(T, cam_from_central, focal, principal, points, uv)
    e = jnp.sqrt(jnp.sum(res**2, -1) + 1e-20)
    valid = mask & (z > 1e-6) & jnp.isfinite(e)
    thr = _threshold(e, valid, mad_k, min_reject_px)
    inl = valid & (e <= thr)
    n_k = jnp.sum(inl, axis=1).astype(jnp.int32)
    return RigPoseResult(T, inl, e, n_k, _nanmedian_rows(e, inl), b, d)


def single_pose_lm(
    cam_from_world: jaxlie.SE3,
    focal: Array,
    principal: Array,
    points: Array,
    uv: Array,
    mask: Array,
    camera_weight: Array,
    **kwargs,
) -> RigPoseResult:
    """Ablation ("Single BA"): every camera's pose solved on its own, no rig constraint.

    Args:
      cam_from_world: SE3 batch ``[K]`` initial guesses; other arguments as `rig_pose_lm`.

    Returns:
      `RigPoseResult` whose ``central_from_world`` is the SE3 batch ``[K]`` of
      ``cam_from_world`` and whose per-camera fields are ``[K, N]`` / ``[K]``.
    """
    ident = jaxlie.SE3.identity()
    one = jaxlie.SE3(ident.wxyz_xyz[None, :])

    def solve(T, f, p, X, u, m, w):
        out = rig_pose_lm(T, one, f[None], p[None], X[None], u[None], m[None], w[None],
                          **kwargs)
        return jax.tree.map(lambda a: a, out)

    out = jax.vmap(solve)(cam_from_world, focal, principal, points, uv, mask, camera_weight)
    sq = lambda a: a[:, 0]  # noqa: E731
    return RigPoseResult(out.central_from_world, sq(out.inlier), sq(out.error_px),
                         sq(out.num_inliers), sq(out.median_error_px),
                         sq(out.balance_weight), sq(out.desync_weight))


_STATIC_KEYS = ("rounds", "max_steps")


def _solver_kwargs(config: TrackConfig) -> dict:
    """Solver settings: ``rounds``/``max_steps`` static, the rest traced scalars (changing
    a threshold does not recompile)."""
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return {"huber": f32(config.huber_px), "rounds": config.rounds,
            "max_steps": config.max_steps, "mad_k": f32(config.mad_k),
            "min_reject_px": f32(config.min_reject_px),
            "balance": jnp.asarray(config.balance), "min_camera_obs": config.min_camera_obs,
            "desync_ratio": f32(config.desync_ratio), "desync_min_px": f32(config.desync_min_px)}


@functools.partial(jax.jit, static_argnames=_STATIC_KEYS)
def _rig_pose_jit(T, cfc, focal, principal, points, uv, mask, w, **kw):
    return rig_pose_lm(T, cfc, focal, principal, points, uv, mask, w, **kw)


@functools.partial(jax.jit, static_argnames=_STATIC_KEYS)
def _rig_pose_random_jit(key, T, cfc, focal, principal, points, uv, mask, w, **kw):
    return rig_pose_random_camera(key, T, cfc, focal, principal, points, uv, mask, w, **kw)


@functools.partial(jax.jit, static_argnames=_STATIC_KEYS)
def _single_pose_jit(T, focal, principal, points, uv, mask, w, **kw):
    return single_pose_lm(T, focal, principal, points, uv, mask, w, **kw)


@functools.partial(jax.jit, static_argnames=("num_hypotheses", "threshold_px"))
def _pnp_jit(key, points, uv, valid, principal, focal, num_hypotheses, threshold_px):
    """Relocalisation PnP of the K cameras ``[K, N, ...]`` at their known focals ``[K]``.

    The focal is known after the bootstrap, so each hypothesis is a 4-point sample solved
    by P3P at that focal (`ransac.p4p_focal_grid` with a one-value grid): planar-safe and
    4 points, where the unknown-focal 6-point DLT degenerates on road and facade points
    and needs all 6 from the about one third of correct global matches (street/front3
    160×120, a bad prediction after a blackout: 35–46 matches per camera, 1 DLT inlier in
    each; P3P: 16 / 22 / 12). The RANSAC's local optimisation still refines the focal of
    the winner; only the pose is used, as the start of the rig solve.
    """
    return ransac.pnp_ransac_batched(key, points, uv, valid, principal,
                                     focal_grid=focal[:, None], num_hypotheses=num_hypotheses,
                                     threshold_px=threshold_px, min_inliers=12)


# ----------------------------------------------------------------------------- host state


@dataclasses.dataclass
class PointMap:
    """The 3D points of the map (host, capacity grows by concatenation).

    Attributes:
      xyz: ``[P, 3]`` float64 world points.
      desc: ``[P, D]`` descriptor of each point's latest keyframe observation.
      seen_by: ``[P]`` int64 bitmask of the cameras that observed the point.
      last_seen: ``[P]`` int64 last timestep the point was an inlier.
      num_obs: ``[P]`` int32 number of keyframe observations.
      alive: ``[P]`` bool.
    """

    xyz: np.ndarray
    desc: np.ndarray
    seen_by: np.ndarray
    last_seen: np.ndarray
    num_obs: np.ndarray
    alive: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def add(self, xyz, desc, cam_mask, t) -> np.ndarray:
        """Append ``n`` points; returns their ids ``[n]``."""
        n = len(xyz)
        ids = np.arange(len(self), len(self) + n)
        self.xyz = np.concatenate([self.xyz, np.asarray(xyz, np.float64).reshape(n, 3)])
        self.desc = np.concatenate([self.desc, np.asarray(desc, self.desc.dtype)])
        self.seen_by = np.concatenate([self.seen_by, np.asarray(cam_mask, np.int64)])
        self.last_seen = np.concatenate([self.last_seen, np.full(n, t, np.int64)])
        self.num_obs = np.concatenate([self.num_obs, np.full(n, 2, np.int32)])
        self.alive = np.concatenate([self.alive, np.ones(n, bool)])
        return ids


@dataclasses.dataclass
class KeyframeView:
    """One keyframe timestep: per camera its features and their point associations.

    Attributes:
      t: timestep.
      cam_from_world: ``[K, 4, 4]`` camera poses at the keyframe.
      uv: per camera ``[N_k, 2]`` keypoints (``[0, 2]`` for a missing camera).
      desc: per camera ``[N_k, D]`` descriptors.
      pid: per camera ``[N_k]`` int64 point id of each keypoint (-1: none).
    """

    t: int
    cam_from_world: np.ndarray
    uv: list
    desc: list
    pid: list


@dataclasses.dataclass
class TrackState:
    """Everything needed to continue tracking (host NumPy; picklable).

    Attributes:
      names: camera names.
      central: central camera index.
      focal: ``[K]`` pixels; principal: ``[K, 2]``; image_sizes: ``(W, H)`` per camera.
      cam_from_central: ``[K, 4, 4]`` (fixed unless ``refine_rig``).
      points: the `PointMap`.
      subset: ``[K, subset_size]`` int64 point ids of each camera's subset (-1 padding).
      keyframes: recent `KeyframeView` s (at most ``keep_keyframes``), oldest first.
      keyframe_timesteps: every keyframe timestep so far (the bootstrap's included).
      timesteps: every timestep tracked (bootstrap ones included), in order.
      central_from_world: per timestep ``[4, 4]`` (list, aligned with ``timesteps``).
      cam_from_world: per timestep ``[K, 4, 4]`` (rig: derived; single_ba: own).
      lost: per timestep bool.
      last_kf_inliers: inliers per camera at the last keyframe ``[K]``.
      last_inliers: inliers per camera at the last tracked timestep ``[K]`` (None before).
      last_error_px: median inlier error per camera at the last tracked timestep ``[K]``.
      camera_status: per camera, the last reported condition ("ok", "missing", ...).
      consistency: ``[K]`` running consistency weight (0..1): an exponential average of
        the solve's consistency factor (down at rate 0.5, up at 0.25), used as the camera's
        prior weight in the next solve (a persistently desynchronised camera stays
        down-weighted; a consistent one recovers within a few timesteps).
      velocity: ``[4, 4]`` central motion per timestep (``C_t C_{t-1}⁻¹``) of the last
        two consecutively tracked timesteps; identity after a relocalisation (the motion
        into it is unknown), unchanged over lost timesteps. ``None``: from the history.
      cam_velocity: ``[K, 4, 4]`` the same per camera (single_ba).
      pending_window: a dispatched window BA not yet applied (see `finish_tracking`).
      step: number of `track_timestep` calls (PRNG stream).
    """

    names: tuple
    central: int
    focal: np.ndarray
    principal: np.ndarray
    image_sizes: tuple
    cam_from_central: np.ndarray
    points: PointMap
    subset: np.ndarray
    keyframes: list
    keyframe_timesteps: list
    timesteps: list
    central_from_world: list
    cam_from_world: list
    lost: list
    last_kf_inliers: np.ndarray
    camera_status: list
    consistency: np.ndarray | None = None
    velocity: np.ndarray | None = None
    cam_velocity: np.ndarray | None = None
    pending_window: dict | None = None
    step: int = 0
    last_inliers: np.ndarray | None = None
    last_error_px: np.ndarray | None = None

    @property
    def num_cameras(self) -> int:
        return len(self.names)

    def points_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Alive map points ``[P, 3]`` (world) and ``[K, P]`` bool: which cameras saw each."""
        a = self.points.alive
        bits = self.points.seen_by[a]
        seen = np.stack([(bits >> k) & 1 for k in range(self.num_cameras)]).astype(bool)
        return self.points.xyz[a].copy(), seen

    def camera_points(self, k: int) -> np.ndarray:
        """World points ``[n, 3]`` of camera k's current subset."""
        ids = self.subset[k]
        return self.points.xyz[ids[ids >= 0]].copy()

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(timesteps [T], central_from_world [T, 4, 4], cam_from_world [T, K, 4, 4])``."""
        return (np.asarray(self.timesteps), np.stack(self.central_from_world),
                np.stack(self.cam_from_world))


@dataclasses.dataclass
class TrackOutput:
    """Per-timestep output.

    Attributes:
      central_from_world: ``[4, 4]``.
      cam_from_world: ``[K, 4, 4]`` (= ``cam_from_central[k] @ central_from_world``, exactly,
        unless ``single_ba``).
      is_keyframe: the timestep became a keyframe.
      lost: the pose is the constant-velocity prediction (tracking failed); never NaN.
      camera_weight: ``[K]`` weight each camera had in the solve (0 missing / blocked,
        < 1 down-weighted as inconsistent, e.g. desynchronised).
      ms: wall milliseconds per stage (features, matching, ransac, ba, keyframe,
        triangulation, window_ba, total), ``cpu_<stage>`` the CPU milliseconds of the whole
        process (all threads) while that stage ran, and ``cpu`` those of the whole call:
        less sensitive than wall time to other load on the machine.
      info: per-camera ``num_keypoints``, ``num_matches``, ``num_inliers``,
        ``median_error_px``, ``balance_weight``; ``warnings`` (list of str); ``fallback``.
      cam_from_central: ``[K, 4, 4]`` the rig used at this timestep (``refine_rig`` changes
        it slowly over time).
    """

    central_from_world: np.ndarray
    cam_from_world: np.ndarray
    is_keyframe: bool
    lost: bool
    camera_weight: np.ndarray
    ms: dict
    info: dict
    cam_from_central: np.ndarray | None = None


# ----------------------------------------------------------------------------- matching


def _desc_dist2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared descriptor distances ``[Na, Nb]`` (SIFT: L2 of unit vectors; ORB: Hamming/256
    mapped to the same scale)."""
    if a.dtype == np.uint8:
        x = np.bitwise_xor(a[:, None, :], b[None, :, :])
        ham = np.unpackbits(x, axis=2).sum(2) / (8.0 * a.shape[1])
        return (2.0 * ham).astype(np.float32) ** 2
    return np.maximum(2.0 - 2.0 * (a @ b.T), 0.0)


def _best_two(dd: np.ndarray):
    if dd.shape[1] == 0:
        n = dd.shape[0]
        return np.zeros(n, np.int64), np.full(n, np.inf), np.full(n, np.inf)
    j = np.argmin(dd, axis=1)
    rows = np.arange(dd.shape[0])
    b1 = dd[rows, j]
    if dd.shape[1] > 1:
        part = np.partition(dd, 1, axis=1)
        b2 = part[:, 1]
    else:
        b2 = np.full(dd.shape[0], np.inf)
    return j, b1, b2


def _unique_by_cost(i, j, cost):
    """Keep, for each ``j``, the pair with the lowest cost (pairs ``i``, ``j`` ``[n]``)."""
    order = np.argsort(cost, kind="stable")
    _, first = np.unique(j[order], return_index=True)
    keep = order[first]
    keep.sort()
    return i[keep], j[keep]


def guided_match(
    uv_pred: np.ndarray,
    valid: np.ndarray,
    desc_pts: np.ndarray,
    uv_kp: np.ndarray,
    desc_kp: np.ndarray,
    radius_px: float,
    ratio: float = 0.85,
    max_desc_dist: float = 0.7,
    max_candidates: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """2D–3D matches: each point's best keypoint inside a window around its prediction.

    Args:
      uv_pred: ``[N, 2]`` predicted pixels of the subset's points; valid: ``[N]`` bool.
      desc_pts: ``[N, D]`` the points' descriptors.
      uv_kp: ``[M, 2]`` keypoints; desc_kp: ``[M, D]``.
      radius_px: window radius (``inf``: global matching).
      ratio: best / second-best descriptor distance inside the window.
      max_desc_dist: absolute descriptor distance limit.
      max_candidates: keypoints considered per window (the nearest ones).

    Returns:
      ``(point_index [n], keypoint_index [n])``, each keypoint used at most once.
    """
    if len(uv_kp) == 0 or not valid.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    iv = np.nonzero(valid)[0]
    if np.isfinite(radius_px):
        # Window candidates from a k-d tree (the nearest ``max_candidates`` keypoints within
        # the radius), descriptor distances only for those pairs.
        kk = min(max_candidates, len(uv_kp))
        tree = cKDTree(np.asarray(uv_kp, np.float64))
        dpx, nb = tree.query(np.asarray(uv_pred[iv], np.float64), k=kk,
                             distance_upper_bound=radius_px)
        dpx = np.reshape(dpx, (len(iv), kk))
        nb = np.reshape(nb, (len(iv), kk))
        inside = np.isfinite(dpx)
        nbc = np.where(inside, nb, 0)
        dd = _pair_dist2(desc_pts[iv], desc_kp, nbc)
        dd = np.where(inside, dd, np.inf)
        col, b1, b2 = _best_two(dd)
        j = nbc[np.arange(len(iv)), col]
    else:
        dd = _desc_dist2(desc_pts[iv], desc_kp)
        j, b1, b2 = _best_two(dd)
    ok = np.isfinite(b1) & (b1 <= max_desc_dist**2) & (b1 < ratio**2 * b2)
    pi, kj = _unique_by_cost(iv[ok], j[ok], b1[ok])
    return pi, kj


def _pair_dist2(desc_pts: np.ndarray, desc_kp: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """Squared descriptor distances ``[N, k]`` between point i and keypoints ``nb[i]``."""
    if desc_pts.dtype == np.uint8:
        x = np.bitwise_xor(desc_pts[:, None, :], desc_kp[nb])
        ham = np.unpackbits(x, axis=2).sum(2) / (8.0 * desc_pts.shape[1])
        return (2.0 * ham) ** 2
    return np.maximum(2.0 - 2.0 * np.einsum("nd,nkd->nk", desc_pts, desc_kp[nb]), 0.0)


def _best_two_fast(dd: np.ndarray):
    """`_best_two` without a partition: argmin, then the minimum with that entry masked."""
    n = dd.shape[0]
    if dd.shape[1] == 0:
        return np.zeros(n, np.int64), np.full(n, np.inf), np.full(n, np.inf)
    rows = np.arange(n)
    j = np.argmin(dd, axis=1)
    b1 = dd[rows, j]
    if dd.shape[1] == 1:
        return j, b1, np.full(n, np.inf)
    saved = b1.copy()
    dd[rows, j] = np.inf
    b2 = dd.min(axis=1)
    dd[rows, j] = saved
    return j, b1, b2


def _epipolar_match(fa, fb, cam_a, cam_b, f_a, f_b, p_a, p_b, config: TrackConfig):
    """Mutual descriptor matches between keypoint sets constrained by the known epipolar
    geometry. ``fa``/``fb``: ``(uv [Na, 2], desc [Na, D])``. Returns ``(ia [n], ib [n])``.

    Candidates of a keypoint are the other view's keypoints within ``tri_max_sampson_px``
    (Sampson distance) of its epipolar line; the best must pass the ratio test against the
    second best candidate, both ways, and be mutual. Float32 throughout (unit SIFT
    descriptors and pixel coordinates need no more)."""
    (ua, da), (ub, db) = fa, fb
    if len(ua) < 2 or len(ub) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    F = tri._fundamental(cam_a, cam_b, f_a, f_b, p_a, p_b)
    s = np.linalg.norm(F)
    if not np.isfinite(s) or s < 1e-15:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # Conditioning: pixel coordinates centred and scaled to ~1 before the float32 products.
    c = np.array([[1 / 100.0, 0, 0], [0, 1 / 100.0, 0], [0, 0, 1.0]])
    Fn = np.linalg.inv(c).T @ F @ np.linalg.inv(c)  # x_b'^T Fn x_a' with x' = c x
    Fn = (Fn / np.linalg.norm(Fn)).astype(np.float32)
    xa = np.c_[ua.astype(np.float32) / 100.0, np.ones(len(ua), np.float32)]
    xb = np.c_[ub.astype(np.float32) / 100.0, np.ones(len(ub), np.float32)]
    Fxa = xa @ Fn.T  # [Na, 3]
    Ftxb = xb @ Fn  # [Nb, 3]
    alg = Fxa @ xb.T  # [Na, Nb]: x_b^T F x_a
    den = (Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2)[:, None] + (Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2)[None]
    thr = np.float32(config.tri_max_sampson_px / 100.0)
    band = alg * alg <= thr * thr * den
    if not band.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dd = _desc_dist2(da, db).astype(np.float32, copy=False)
    dd[~band] = np.inf
    j, b1, b2 = _best_two_fast(dd)
    i2, b1t, b2t = _best_two_fast(dd.T)
    ia = np.arange(len(ua))
    r2 = config.ratio**2
    ok = np.isfinite(b1) & (b1 <= config.max_desc_dist**2) & (b1 < r2 * b2)
    mutual = i2[j] == ia
    ok &= mutual & (b1t[j] < r2 * b2t[j])
    return ia[ok], j[ok]


# ----------------------------------------------------------------------------- helpers


def _bucket(n: int, lo: int = 64) -> int:
    return max(lo, 1 << int(np.ceil(np.log2(max(n, 1)))))


_EXECUTOR: concurrent.futures.ThreadPoolExecutor | None = None


def _extract_many(images, config: TrackConfig) -> list:
    global _EXECUTOR
    todo = [(k, img) for k, img in enumerate(images) if img is not None]
    out: list = [None] * len(images)
    if config.feature_threads > 1 and len(todo) > 1:
        if _EXECUTOR is None:
            _EXECUTOR = concurrent.futures.ThreadPoolExecutor(config.feature_threads)
        res = list(_EXECUTOR.map(lambda a: ft.extract(a[1], config.features), todo))
    else:
        res = [ft.extract(img, config.features) for _, img in todo]
    for (k, _), f in zip(todo, res, strict=True):
        out[k] = f
    return out


def _sanitize(img, k, t, names, size):
    """Validate one frame; returns the image or raises `TrackingError` naming it."""
    if img is None:
        return None
    a = np.asarray(img)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise TrackingError(f"camera {names[k]}, frame {t}: image of shape {a.shape} is not "
                            "[H, W] or [H, W, 3]")
    if (a.shape[1], a.shape[0]) != tuple(size):
        raise TrackingError(f"camera {names[k]}, frame {t}: image is {a.shape[1]}x{a.shape[0]}"
                            f" but the camera was bootstrapped at {size[0]}x{size[1]}")
    if a.dtype != np.uint8:
        a = np.nan_to_num(a.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    return a


def _predict(state: TrackState) -> np.ndarray:
    """Constant-velocity prediction of ``central_from_world`` (``[4, 4]``)."""
    v = state.velocity
    if v is None:
        c = state.central_from_world
        v = c[-1] @ _inv(c[-2]) if len(c) >= 2 else np.eye(4)
    return v @ state.central_from_world[-1]


def _predict_cams(state: TrackState) -> np.ndarray:
    """Per-camera constant-velocity prediction ``[K, 4, 4]`` (single_ba)."""
    v = state.cam_velocity
    c = state.cam_from_world
    if v is None:
        v = np.einsum("kij,kjl->kil", c[-1], _inv(c[-2])) if len(c) >= 2 else \
            np.tile(np.eye(4), (len(c[-1]), 1, 1))
    return np.einsum("kij,kjl->kil", v, c[-1])


def _project(cam_from_world, X, f, p):
    pc = X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = f * pc[:, :2] / z[:, None] + p[None]
    return uv, z


def _in_view(uv, z, size, margin=0.0):
    w, h = size
    return (z > 1e-3) & np.isfinite(uv).all(1) & (uv[:, 0] >= -margin) & \
        (uv[:, 0] < w + margin) & (uv[:, 1] >= -margin) & (uv[:, 1] < h + margin)


def _refresh_subsets(state: TrackState, cam_from_world: np.ndarray, t: int,
                     config: TrackConfig) -> None:
    """Each camera's subset: alive, recent points in its view; its own points first."""
    pm = state.points
    K = state.num_cameras
    cap = config.subset_size
    sub = np.full((K, cap), -1, np.int64)
    cand = np.nonzero(pm.alive & (pm.last_seen >= t - config.subset_max_age))[0]
    for k in range(K):
        if len(cand) == 0:
            break
        uv, z = _project(cam_from_world[k], pm.xyz[cand], state.focal[k], state.principal[k])
        vis = cand[_in_view(uv, z, state.image_sizes[k])]
        own = ((pm.seen_by[vis] >> k) & 1).astype(np.int64)
        # Priority: own points, then recency, then observation count.
        score = own * 10**9 + pm.last_seen[vis] * 1000 + np.minimum(pm.num_obs[vis], 999)
        order = np.argsort(-score, kind="stable")[:cap]
        sub[k, : len(order)] = vis[order]
    state.subset = sub


class _StageClock:
    """Wall and CPU milliseconds per stage: ``ms[stage]`` (wall) and ``ms["cpu_" + stage]``
    (CPU of the whole process, all threads, while the stage ran)."""

    def __init__(self, ms: dict):
        self.ms = ms

    def start(self):
        return time.perf_counter(), time.process_time()

    def stop(self, stage: str, t0) -> None:
        w, c = t0
        self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - w) * 1e3
        key = "cpu_" + stage
        self.ms[key] = self.ms.get(key, 0.0) + (time.process_time() - c) * 1e3


_STAGES = ("features", "matching", "ransac", "ba", "keyframe", "triangulation", "window_ba")


def _warn(msgs: list, msg: str) -> None:
    msgs.append(msg)
    warnings.warn(msg, TrackingWarning, stacklevel=3)


# ----------------------------------------------------------------------------- init


def init_tracking(boot, images: Sequence[Sequence[np.ndarray]],
                  config: TrackConfig = TrackConfig(),
                  names: Sequence[str] | None = None) -> TrackState:
    """Tracking state from a bootstrap and the frames it saw.

    The bootstrap's points carry no descriptors, so each bootstrap frame's features are
    re-extracted (same extractor as tracking) and every bootstrap point is associated with
    the keypoint nearest to its reprojection (within 1.5 px, mutual) in each camera that
    observed it; points never associated are dropped. Every bootstrap timestep is a
    keyframe. New points are then triangulated between the last bootstrap keyframe and
    earlier ones (across time, per camera) and across overlapping cameras (rig stereo).

    Args:
      boot: `jaxrig.bootstrap.BootstrapResult` (status OK) or its `BootstrapState`.
      images: ``images[k][t]`` for the bootstrap timesteps ``t = 0 .. n_init - 1``.
      config: `TrackConfig`.
      names: camera names for messages (default ``cam0..``).

    Returns:
      `TrackState` positioned after timestep ``n_init - 1``.
    """
    st = getattr(boot, "state", boot)
    if st is None:
        raise TrackingError("bootstrap has no state (status not OK): cannot start tracking")
    names = tuple(names) if names is not None else tuple(f"cam{k}" for k in range(len(images)))
    K = int(np.asarray(st.rig.focal).shape[0])
    if len(images) != K:
        raise TrackingError(f"init_tracking: {len(images)} image streams for a rig of {K} "
                            "cameras")
    cfc = _from_wxyz_xyz(np.asarray(st.rig.cam_from_central.wxyz_xyz))
    cw = _from_wxyz_xyz(np.asarray(st.central_from_world.wxyz_xyz))
    T0 = cw.shape[0]
    focal = np.asarray(st.rig.focal, np.float64)
    principal = np.asarray(st.rig.principal, np.float64)
    for k in range(K):
        if len(images[k]) < T0:
            raise TrackingError(f"camera {names[k]}: {len(images[k])} bootstrap frames given, "
                                f"the bootstrap used {T0}")
    sizes = tuple((int(np.asarray(images[k][0]).shape[1]), int(np.asarray(images[k][0]).shape[0]))
                  for k in range(K))
    dropped = [k for k in range(K) if not np.isfinite(focal[k])]
    feats = [[None] * T0 for _ in range(K)]
    for t in range(T0):
        imgs = [None if k in dropped else _sanitize(images[k][t], k, t, names, sizes[k])
                for k in range(K)]
        fs = _extract_many(imgs, config)
        for k in range(K):
            feats[k][t] = fs[k]
    X = np.asarray(st.points, np.float64)
    P = X.shape[0]
    pc_mask = np.asarray(st.point_cams, bool)
    D = 128 if config.features.method == "sift" else 32
    ddt = np.float32 if config.features.method == "sift" else np.uint8
    desc = np.zeros((P, D), ddt)
    has_desc = np.zeros(P, bool)
    seen = np.zeros(P, np.int64)
    last = np.full(P, -1, np.int64)
    nobs = np.zeros(P, np.int32)
    cam_from_world = np.einsum("kij,tjl->tkil", cfc, cw)  # [T, K, 4, 4]
    views = []
    for t in range(T0):
        uvs, dss, pids = [], [], []
        for k in range(K):
            f = feats[k][t]
            if f is None:
                uvs.append(np.zeros((0, 2), np.float32))
                dss.append(np.zeros((0, D), ddt))
                pids.append(np.zeros(0, np.int64))
                continue
            pid = np.full(len(f), -1, np.int64)
            ids = np.nonzero(pc_mask[k])[0]
            if len(ids) and len(f):
                uv, z = _project(cam_from_world[t, k], X[ids], focal[k], principal[k])
                inv = _in_view(uv, z, sizes[k], 2.0)
                ids, uv = ids[inv], uv[inv]
                if len(ids):
                    d2 = np.sum((uv[:, None, :] - f.uv[None, :, :].astype(np.float64)) ** 2, -1)
                    j = np.argmin(d2, 1)
                    i_back = np.argmin(d2, 0)
                    ok = (d2[np.arange(len(ids)), j] < 1.5**2) & (i_back[j] == np.arange(len(ids)))
                    pid[j[ok]] = ids[ok]
                    desc[ids[ok]] = f.desc[j[ok]]
                    has_desc[ids[ok]] = True
                    seen[ids[ok]] |= 1 << k
                    last[ids[ok]] = t
                    nobs[ids[ok]] += 1
            uvs.append(f.uv)
            dss.append(f.desc)
            pids.append(pid)
        views.append(KeyframeView(t, cam_from_world[t], uvs, dss, pids))
    points = PointMap(X, desc, seen, last, nobs, has_desc & (nobs > 0))
    state = TrackState(
        names=names, central=int(st.rig.central), focal=focal, principal=principal,
        image_sizes=sizes, cam_from_central=cfc, points=points,
        subset=np.full((K, config.subset_size), -1, np.int64),
        keyframes=views[-config.keep_keyframes:], keyframe_timesteps=list(range(T0)),
        timesteps=list(range(T0)), central_from_world=[cw[t] for t in range(T0)],
        cam_from_world=[cam_from_world[t] for t in range(T0)], lost=[False] * T0,
        last_kf_inliers=np.zeros(K, np.int64),
        camera_status=["missing" if k in dropped else "ok" for k in range(K)],
        consistency=np.ones(K),
    )
    # Densify: triangulate the last bootstrap keyframe against earlier ones, and stereo.
    _triangulate_keyframe(state, views[-1], [v for v in views[:-1]][::-1][:3], config)
    n_k = np.array([int(np.sum(p >= 0)) for p in views[-1].pid])
    state.last_kf_inliers = n_k
    _refresh_subsets(state, cam_from_world[-1], T0 - 1, config)
    return state


# ----------------------------------------------------------------------------- triangulation


def _triangulate_keyframe(state: TrackState, view: KeyframeView, previous: list,
                          config: TrackConfig) -> int:
    """New points from ``view`` against ``previous`` keyframes (same camera) and between
    overlapping cameras of ``view`` (rig stereo). Updates ``state.points`` and the views'
    ``pid`` in place; returns the number of new points."""
    K = state.num_cameras
    pm = state.points
    added = 0

    cap = config.tri_max_keypoints

    def overlap(ka, kb, v):
        """Camera ka's map points at this keyframe that camera kb sees (rig stereo only
        triangulates pairs that share a view)."""
        ids = v.pid[ka][v.pid[ka] >= 0]
        if len(ids) == 0:
            return 0
        uv, z = _project(v.cam_from_world[kb], pm.xyz[ids], state.focal[kb],
                         state.principal[kb])
        return int(_in_view(uv, z, state.image_sizes[kb]).sum())

    def add_pairs(ka, va, kb, vb):
        nonlocal added
        # Unassociated keypoints, strongest first (features are ordered by response),
        # capped: the epipolar search is quadratic in the counts.
        ua = np.nonzero(va.pid[ka] < 0)[0][:cap]
        ub = np.nonzero(vb.pid[kb] < 0)[0][:cap]
        if len(ua) < 2 or len(ub) < 2:
            return
        ia, ib = _epipolar_match((va.uv[ka][ua], va.desc[ka][ua]),
                                 (vb.uv[kb][ub], vb.desc[kb][ub]),
                                 va.cam_from_world[ka], vb.cam_from_world[kb],
                                 state.focal[ka], state.focal[kb], state.principal[ka],
                                 state.principal[kb], config)
        if len(ia) == 0:
            return
        ia, ib = ua[ia], ub[ib]
        Xn, ok = tri.triangulate_checked(
            va.cam_from_world[ka], vb.cam_from_world[kb], va.uv[ka][ia], vb.uv[kb][ib],
            state.focal[ka], state.focal[kb], state.principal[ka], state.principal[kb],
            config.tri_max_reproj_px, config.tri_min_parallax_deg)
        if not ok.any():
            return
        ia, ib, Xn = ia[ok], ib[ok], Xn[ok]
        mask = np.full(len(ia), (1 << ka) | (1 << kb), np.int64)
        ids = pm.add(Xn, va.desc[ka][ia], mask, view.t)
        va.pid[ka][ia] = ids
        vb.pid[kb][ib] = ids
        added += len(ids)

    for k in range(K):
        for prev in previous[: config.tri_keyframes]:
            add_pairs(k, view, k, prev)
    if config.stereo and K > 1:
        for ka in range(K):
            for kb in range(ka + 1, K):
                if max(overlap(ka, kb, view), overlap(kb, ka, view)) >= config.stereo_min_overlap:
                    add_pairs(ka, view, kb, view)
    return added


# ----------------------------------------------------------------------------- tracking


def _match_cameras(state, feats, cam_pred, radius, config, subset=None):
    """Guided matching of every camera against its subset. Returns per camera
    ``(point_ids [n], keypoint_idx [n])``."""
    pm = state.points
    out = []
    sub = state.subset if subset is None else subset
    for k in range(state.num_cameras):
        f = feats[k]
        ids = sub[k]
        ids = ids[ids >= 0]
        if f is None or len(f) == 0 or len(ids) == 0:
            out.append((np.zeros(0, np.int64), np.zeros(0, np.int64)))
            continue
        uv, z = _project(cam_pred[k], pm.xyz[ids], state.focal[k], state.principal[k])
        valid = _in_view(uv, z, state.image_sizes[k], radius if np.isfinite(radius) else 0.0)
        if not np.isfinite(radius):
            valid = np.ones(len(ids), bool)
        pi, kj = guided_match(uv, valid, pm.desc[ids], f.uv, f.desc, radius, config.ratio,
                              config.max_desc_dist)
        out.append((ids[pi], kj))
    return out


def _pack(state, feats, matches, capacity):
    """``[K, N]`` padded arrays for the solver, ``N = capacity`` (one compiled shape per
    rig). Matches beyond the capacity are dropped (the subset is priority-ordered: own,
    recent points first), and so are they from ``matches`` (in place)."""
    K = state.num_cameras
    N = capacity
    pts = np.zeros((K, N, 3), np.float32)
    uv = np.zeros((K, N, 2), np.float32)
    mask = np.zeros((K, N), bool)
    for k, (pid, kj) in enumerate(matches):
        pid, kj = pid[:N], kj[:N]
        matches[k] = (pid, kj)
        n = len(pid)
        if n:
            pts[k, :n] = state.points.xyz[pid]
            uv[k, :n] = feats[k].uv[kj]
            mask[k, :n] = True
    return pts, uv, mask


def _solve(state, start, pts, uv, mask, weight, config, key):
    """Run the rig (or single) solve from ``start`` (central [4,4] or per-camera [K,4,4])."""
    kw = _solver_kwargs(config)
    focal = jnp.asarray(state.focal, jnp.float32)
    principal = jnp.asarray(state.principal, jnp.float32)
    w = jnp.asarray(weight, jnp.float32)
    if config.single_ba:
        T0 = jaxlie.SE3(jnp.asarray(_to_wxyz_xyz(start)))
        res = _single_pose_jit(T0, focal, principal, jnp.asarray(pts), jnp.asarray(uv),
                               jnp.asarray(mask), w, **kw)
        poses = _from_wxyz_xyz(np.asarray(res.central_from_world.wxyz_xyz))
    else:
        T0 = jaxlie.SE3(jnp.asarray(_to_wxyz_xyz(start)))
        cfc = jaxlie.SE3(jnp.asarray(_to_wxyz_xyz(state.cam_from_central)))
        args = (T0, cfc, focal, principal, jnp.asarray(pts), jnp.asarray(uv),
                jnp.asarray(mask), w)
        if config.random_camera_grad:
            res = _rig_pose_random_jit(key, *args, **kw)
        else:
            res = _rig_pose_jit(*args, **kw)
        poses = _from_wxyz_xyz(np.asarray(res.central_from_world.wxyz_xyz))
    out = {
        "pose": _rigid(poses),
        "inlier": np.asarray(res.inlier),
        "num_inliers": np.asarray(res.num_inliers),
        "median_error_px": np.asarray(res.median_error_px),
        "balance_weight": np.asarray(res.balance_weight),
        "desync_weight": np.asarray(res.desync_weight),
    }
    return out


def _cams_of(state, pose, config):
    if config.single_ba:
        return pose
    return np.einsum("kij,jl->kil", state.cam_from_central, pose)


def _ok(sol, config, state):
    """The solve is trusted: enough inliers, finite pose, and a small median error (a wrong
    start can leave a few consistent-looking matches at several pixels). A median error up
    to twice ``max_error_px`` is still trusted with ``well_matched_inliers`` or more: that
    many matches inside the guided windows are not a wrong start but a map gone stale (the
    error guard then makes the timestep a keyframe); declaring it lost would replace a
    good pose with the prediction (measured: street/helmet5 s0 t = 54, 544 inliers)."""
    n = sol["num_inliers"]
    e = np.where(n > 0, sol["median_error_px"], np.nan)
    many = config.well_matched_inliers

    def small(err, count):
        return (err <= config.max_error_px) | ((err <= 2 * config.max_error_px) & (count >= many))

    if config.single_ba:
        good = small(np.nan_to_num(e, nan=np.inf), n)
        return (n >= config.min_inliers) & good  # [K]
    e_all = np.nanmedian(e) if np.isfinite(e).any() else np.inf
    return bool(np.sum(n) >= config.min_inliers and np.all(np.isfinite(sol["pose"]))
                and small(e_all, np.sum(n)))


def _pick(cands, config, state):
    """Best of ``[(name, matches, sol)]``: trusted first, then the lowest median error."""
    def key_of(sol, k=None):
        n = sol["num_inliers"]
        e = np.where(n > 0, sol["median_error_px"], np.nan)
        ok = _ok(sol, config, state)
        if k is None:
            err = np.nanmedian(e) if np.isfinite(e).any() else np.inf
            return (bool(np.all(ok)), -err, int(np.sum(n)))
        return (bool(ok[k]), -np.nan_to_num(e[k], nan=np.inf), int(n[k]))

    if not config.single_ba:
        return max(cands, key=lambda c: key_of(c[2]))
    K = state.num_cameras
    best = [max(range(len(cands)), key=lambda i, k=k: key_of(cands[i][2], k)) for k in range(K)]
    names = sorted({cands[i][0] for i in best})
    matches = [cands[best[k]][1][k] for k in range(K)]
    sol = {key: np.stack([cands[best[k]][2][key][k] for k in range(K)])
           for key in ("pose", "num_inliers", "median_error_px", "balance_weight",
                       "desync_weight")}
    sol["inlier"] = [cands[best[k]][2]["inlier"][k] for k in range(K)]
    return "+".join(names), matches, sol


def _relocalise(state, feats, weight, config, key):
    """Global matching against the recent keyframes' points + batched PnP RANSAC.

    Returns a central start pose ``[4, 4]`` (single_ba: ``[K, 4, 4]`` with NaN rows for
    cameras that failed) or ``None``.
    """
    pm = state.points
    K = state.num_cameras
    ids = set()
    for v in state.keyframes[-config.reloc_keyframes:]:
        for p in v.pid:
            ids.update(p[p >= 0].tolist())
    ids = np.array(sorted(ids), np.int64)
    ids = ids[pm.alive[ids]] if len(ids) else ids
    if len(ids) < 6:
        return None
    cap = 2048
    if len(ids) > cap:
        ids = ids[np.argsort(-pm.last_seen[ids], kind="stable")[:cap]]
    matches = []
    for k in range(K):
        f = feats[k]
        if f is None or len(f) == 0 or weight[k] <= 0:
            matches.append((np.zeros(0, np.int64), np.zeros(0, np.int64)))
            continue
        pi, kj = guided_match(np.zeros((len(ids), 2)), np.ones(len(ids), bool), pm.desc[ids],
                              f.uv, f.desc, np.inf, 0.8, config.max_desc_dist)
        matches.append((ids[pi], kj))
    if max(len(m[0]) for m in matches) < 12:
        return None
    pts, uv, mask = _pack(state, feats, matches, config.max_matches)
    sizes = {tuple(s) for s in state.image_sizes}
    principal = jnp.asarray(state.principal[0], jnp.float32)
    if len(sizes) > 1:
        return None
    res = _pnp_jit(key, jnp.asarray(pts), jnp.asarray(uv), jnp.asarray(mask), principal,
                   jnp.asarray(state.focal, jnp.float32),
                   num_hypotheses=config.pnp_hypotheses, threshold_px=config.pnp_threshold_px)
    ninl = np.asarray(res.num_inliers)
    okb = np.asarray(res.ok)
    poses = _from_wxyz_xyz(np.asarray(res.cam_from_world.wxyz_xyz))
    if config.single_ba:
        out = np.full((K, 4, 4), np.nan)
        for k in range(K):
            if okb[k]:
                out[k] = poses[k]
        return out if okb.any() else None
    if not okb.any():
        return None
    k = int(np.argmax(np.where(okb, ninl, -1)))
    return _inv(state.cam_from_central[k]) @ poses[k]


def _displacement(state: TrackState, feats, inl_pid, inl_kp) -> np.ndarray:
    """Pixel displacement ``[n]`` of this timestep's inlier keypoints against the same
    points' keypoints in the last keyframe (all cameras pooled)."""
    last = state.keyframes[-1]
    ds = []
    for k in range(state.num_cameras):
        if len(inl_pid[k]) == 0 or len(last.pid[k]) == 0:
            continue
        kp_pid = last.pid[k]
        sel = np.nonzero(kp_pid >= 0)[0]
        if len(sel) == 0:
            continue
        order = np.argsort(kp_pid[sel])
        sp = kp_pid[sel][order]
        pos = np.clip(np.searchsorted(sp, inl_pid[k]), 0, len(sp) - 1)
        hit = sp[pos] == inl_pid[k]
        if np.any(hit):
            uv_kf = last.uv[k][sel[order][pos[hit]]]
            ds.append(np.linalg.norm(feats[k].uv[inl_kp[k][hit]] - uv_kf, axis=1))
    return np.concatenate(ds) if ds else np.zeros(0)


def _keyframe_threshold(state: TrackState, config: TrackConfig) -> float:
    w_img = max(s[0] for s in state.image_sizes)
    return max(config.keyframe_disp_frac * w_img, config.keyframe_disp_px)


def _keyframe_rule(state, feats, inl_pid, inl_kp, n_inl, config, median_error_px=None):
    """``(is_keyframe, median displacement px, reason)``: see the module docstring."""
    if not state.keyframes:
        return False, np.nan, "no_keyframe"
    d = _displacement(state, feats, inl_pid, inl_kp)
    disp = float(np.median(d)) if len(d) else np.nan
    thr = _keyframe_threshold(state, config)
    enough = n_inl.sum() >= config.keyframe_min_matches
    starving = n_inl.sum() < config.keyframe_min_tracked_frac * max(
        state.last_kf_inliers.sum(), 1)
    if enough and np.isfinite(disp) and disp > thr:
        return True, disp, "displacement"
    if starving:
        return True, disp, "starving"
    if enough and median_error_px is not None and config.keyframe_max_error_px > 0:
        e = np.where(n_inl >= config.min_camera_obs, np.asarray(median_error_px, float), np.nan)
        if np.isfinite(e).any() and np.nanmax(e) > config.keyframe_max_error_px:
            return True, disp, "error"
    return False, disp, "none"


def may_be_keyframe(state: TrackState, config: TrackConfig = TrackConfig(),
                    margin: float = 0.6) -> bool:
    """Cheap look-ahead: may the *next* timestep become a keyframe? (No image needed.)

    Projects the last keyframe's tracked points with the constant-velocity prediction of
    the next timestep and compares their median displacement against their keyframe
    keypoints with ``margin`` times the keyframe threshold (`track_timestep`'s rule). Also
    ``True`` when tracking is fragile (the last timestep was lost, or its inliers were
    near the level at which a keyframe is forced). Costs a projection of a few hundred
    points on the host (well under a millisecond).

    ``False`` means: not a keyframe unless the rig moves differently from the prediction
    by more than ``(1 - margin)`` of the threshold in one timestep, or loses most of its
    matches at once. Use it to skip or defer work reserved for keyframes; the timestep's
    `TrackOutput.is_keyframe` is the decision.

    Args:
      state: the `TrackState` after the last `track_timestep` (or `init_tracking`).
      config: the tracker's `TrackConfig`.
      margin: fraction of the displacement threshold that already answers ``True``.

    Returns:
      bool.
    """
    if not state.keyframes or not state.lost or state.lost[-1]:
        return True
    last_n = getattr(state, "last_inliers", None)
    if last_n is not None:
        lim = (config.keyframe_min_tracked_frac + 0.2) * max(int(np.sum(state.last_kf_inliers)), 1)
        if np.sum(last_n) < lim:
            return True
        e = getattr(state, "last_error_px", None)
        if e is not None and config.keyframe_max_error_px > 0:
            e = np.where(np.asarray(last_n) >= config.min_camera_obs, e, np.nan)
            if np.isfinite(e).any() and np.nanmax(e) > margin * config.keyframe_max_error_px:
                return True
    kf = state.keyframes[-1]
    pred = _predict_cams(state) if config.single_ba else _cams_of(state, _predict(state), config)
    ds = []
    for k in range(state.num_cameras):
        sel = np.nonzero(kf.pid[k] >= 0)[0]
        if len(sel) == 0:
            continue
        ids = kf.pid[k][sel]
        keep = state.points.alive[ids]
        ids, sel = ids[keep], sel[keep]
        uv, z = _project(pred[k], state.points.xyz[ids], state.focal[k], state.principal[k])
        vis = _in_view(uv, z, state.image_sizes[k])
        ds.append(np.linalg.norm(uv[vis] - kf.uv[k][sel[vis]], axis=1))
    d = np.concatenate(ds) if ds else np.zeros(0)
    if len(d) < 10:
        return True
    return bool(np.median(d) > margin * _keyframe_threshold(state, config))


def track_timestep(
    state: TrackState,
    images_t: Sequence[np.ndarray | None],
    t: int,
    config: TrackConfig = TrackConfig(),
) -> tuple[TrackState, TrackOutput]:
    """Track one rig timestep.

    Args:
      state: the `TrackState` (from `init_tracking` or a previous call). Updated in place
        and returned (host state; copy it first to keep the old one).
      images_t: ``images_t[k]``: camera k's frame at timestep t (RGB/gray uint8 or float in
        [0, 1]) or ``None`` when missing.
      t: the timestep index (increasing).
      config: `TrackConfig` (the same for the whole run).

    Returns:
      ``(state, TrackOutput)``.

    Raises:
      TrackingError: wrong number of images, an image of the wrong size or layout
        (names camera and frame).
    """
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    K = state.num_cameras
    names = state.names
    if len(images_t) != K:
        raise TrackingError(f"timestep {t}: {len(images_t)} images for a rig of {K} cameras")
    if state.timesteps and t <= state.timesteps[-1]:
        raise TrackingError(f"timestep {t} is not after the last tracked timestep "
                            f"{state.timesteps[-1]}")
    msgs: list = []
    ms: dict = {s_: 0.0 for s_ in _STAGES}
    ms.update({"cpu_" + s_: 0.0 for s_ in _STAGES})
    clock = _StageClock(ms)
    wb = {}
    key = jax.random.fold_in(jax.random.PRNGKey(config.seed), state.step)
    state.step += 1
    # 1. Features.
    tf = clock.start()
    imgs = [_sanitize(images_t[k], k, t, names, state.image_sizes[k]) for k in range(K)]
    feats = _extract_many(imgs, config)
    clock.stop("features", tf)
    weight = np.ones(K)
    status = []
    for k in range(K):
        if not np.isfinite(state.focal[k]):
            weight[k] = 0.0
            status.append("dropped")
        elif imgs[k] is None:
            weight[k] = 0.0
            status.append("missing")
        elif len(feats[k]) < config.min_features:
            weight[k] = 0.0
            status.append("blocked")
            feats[k] = None if len(feats[k]) == 0 else feats[k]
        else:
            status.append("ok")
    for k in range(K):
        if status[k] == "missing":
            msgs.append(f"camera {names[k]}, frame {t}: frame missing, tracking with the "
                        "other cameras")
            if state.camera_status[k] != "missing":
                _warn([], msgs[-1])
        elif status[k] == "blocked":
            n = 0 if feats[k] is None else len(feats[k])
            msgs.append(f"camera {names[k]}, frame {t}: only {n} keypoints (blocked or black "
                        f"frame?), weight 0")
            if state.camera_status[k] != "blocked":
                _warn([], msgs[-1])
    if state.consistency is None:
        state.consistency = np.ones(K)
    cons = np.clip(state.consistency, 0.05, 1.0) if config.desync_ratio > 0 else np.ones(K)
    if state.pending_window:
        # The previous keyframe's window BA ran during this timestep's feature extraction
        # (async dispatch); collect it before predicting.
        tw = clock.start()
        wb = _window_ba_apply(state, state.pending_window, config)
        state.pending_window = None
        clock.stop("window_ba", tw)
    # 2. Prediction.
    pred_c = _predict(state)
    pred = _predict_cams(state) if config.single_ba else pred_c
    cam_pred = _cams_of(state, pred, config)
    # 3. Matching + 4. solve.
    def attempt(start_cams, start, radius):
        tm = clock.start()
        matches = _match_cameras(state, [f if weight[k] > 0 else None
                                         for k, f in enumerate(feats)], start_cams, radius,
                                 config)
        pts, uv, mask = _pack(state, feats, matches, config.max_matches)
        clock.stop("matching", tm)
        tb = clock.start()
        sol = _solve(state, start, pts, uv, mask, weight * cons, config, key)
        clock.stop("ba", tb)
        return matches, sol

    matches, sol = attempt(cam_pred, pred, config.search_radius_px)
    fallback = "none"
    ok = _ok(sol, config, state)
    if not np.all(ok):
        # Fallbacks: a wider window around the prediction, and a RANSAC start from the
        # recent keyframes' points; the trusted candidate with the lowest error wins (per
        # camera for single_ba).
        cands = [("none", matches, sol), ("wide_window",) + attempt(cam_pred, pred,
                                                                     config.wide_radius_px)]
        tr = clock.start()
        start = _relocalise(state, feats, weight, config, key)
        clock.stop("ransac", tr)
        if start is not None:
            if config.single_ba:
                start = np.where(np.isfinite(start), start, pred)
            cands.append(("relocalised",) + attempt(_cams_of(state, start, config), start,
                                                    config.search_radius_px))
        fallback, matches, sol = _pick(cands, config, state)
        ok = _ok(sol, config, state)
    # Outputs.
    if config.single_ba:
        okk = np.asarray(ok) & (weight > 0)
        pose_k = np.where(okk[:, None, None], sol["pose"], pred)
        pose_k = np.where(np.isfinite(pose_k), pose_k, pred)
        pose_k = np.where(np.isfinite(pose_k), pose_k, state.cam_from_world[-1])
        lost = not okk.any()
        cams = pose_k
        central = pose_k[state.central]
        sol_inl = sol["inlier"]
    else:
        lost = not ok
        central = pred_c if lost or not np.all(np.isfinite(sol["pose"])) else sol["pose"]
        if not np.isfinite(central).all():
            central = state.central_from_world[-1]
        cams = _cams_of(state, central, config)
        sol_inl = sol["inlier"]
    if lost:
        msgs.append(f"timestep {t}: tracking lost in all cameras (inliers "
                    f"{sol['num_inliers'].tolist()}); pose is the constant-velocity prediction")
        _warn([], msgs[-1])
    desync = sol["desync_weight"]
    for k in range(K):
        if weight[k] > 0 and cons[k] * desync[k] < 0.5 and not lost:
            s = "inconsistent"
            msgs.append(f"camera {names[k]}, frame {t}: residuals {sol['median_error_px'][k]:.2f}"
                        " px, inconsistent with the rig (desynchronised?); down-weighted to "
                        f"{cons[k] * desync[k]:.2f}")
            if state.camera_status[k] != s:
                _warn([], msgs[-1])
            status[k] = s
    if not lost:
        seen = weight > 0
        # Falls fast (half-way per timestep), recovers slowly (a quarter of the way).
        rate = np.where(desync < state.consistency, 0.5, 0.25)
        state.consistency = np.where(seen, state.consistency + rate * (desync - state.consistency),
                                     state.consistency)
    map_weight = weight * (cons * desync if not lost else 1.0)
    if config.single_ba:
        # A camera whose own solve failed keeps its prediction: it must not feed the map.
        map_weight = map_weight * okk
    # Reported weight: also 0 for a camera left with too few inliers to count.
    camera_weight = map_weight * (sol["balance_weight"] > 0 if not lost else 1.0)
    state.camera_status = status
    # Book-keeping: velocity (module docstring of TrackState.velocity).
    if not lost:
        if "relocalised" in fallback:
            state.velocity = np.eye(4)
            state.cam_velocity = np.tile(np.eye(4), (K, 1, 1))
        elif not state.lost[-1] and state.timesteps[-1] == t - 1:
            state.velocity = _rigid(central @ _inv(state.central_from_world[-1]))
            state.cam_velocity = _rigid(np.einsum("kij,kjl->kil", cams,
                                                  _inv(state.cam_from_world[-1])))
            if not np.isfinite(state.velocity).all():
                state.velocity = np.eye(4)
            state.cam_velocity = np.where(np.isfinite(state.cam_velocity), state.cam_velocity,
                                          np.eye(4))
    state.timesteps.append(t)
    state.central_from_world.append(central)
    state.cam_from_world.append(cams)
    state.lost.append(bool(lost))
    pm = state.points
    inl_pid = []
    inl_kp = []
    for k, (pid, kj) in enumerate(matches):
        keep = np.asarray(sol_inl[k])[: len(pid)] if len(pid) else np.zeros(0, bool)
        if config.single_ba and not okk[k]:
            keep = np.zeros(len(pid), bool)
        inl_pid.append(pid[keep])
        inl_kp.append(kj[keep])
        if not lost and len(pid):
            pm.last_seen[pid[keep]] = t
    # 6. Keyframe?
    tk_ = clock.start()
    n_inl = np.array([len(p) for p in inl_pid])
    state.last_inliers = n_inl
    state.last_error_px = np.asarray(sol["median_error_px"], np.float64)
    is_kf, disp, kf_reason = (False, np.nan, "lost") if lost else _keyframe_rule(
        state, feats, inl_pid, inl_kp, n_inl, config, sol["median_error_px"])
    clock.stop("keyframe", tk_)
    if is_kf:
        ttri = clock.start()
        uvs, dss, pids = [], [], []
        D = pm.desc.shape[1]
        for k in range(K):
            f = feats[k]
            # Cameras down-weighted as inconsistent (e.g. desynchronised) do not feed the
            # map: their pose at this timestep is not the rig's.
            if f is None or map_weight[k] < 0.5:
                uvs.append(np.zeros((0, 2), np.float32))
                dss.append(np.zeros((0, D), pm.desc.dtype))
                pids.append(np.zeros(0, np.int64))
                continue
            pid = np.full(len(f), -1, np.int64)
            pid[inl_kp[k]] = inl_pid[k]
            pm.desc[inl_pid[k]] = f.desc[inl_kp[k]]
            pm.seen_by[inl_pid[k]] |= 1 << k
            pm.num_obs[inl_pid[k]] += 1
            uvs.append(f.uv)
            dss.append(f.desc)
            pids.append(pid)
        view = KeyframeView(t, cams, uvs, dss, pids)
        prev = state.keyframes[::-1]
        n_new = _triangulate_keyframe(state, view, prev, config)
        state.keyframes = (state.keyframes + [view])[-config.keep_keyframes:]
        state.keyframe_timesteps.append(t)
        state.last_kf_inliers = n_inl
        _prune(state, t, config)
        _refresh_subsets(state, cams if not config.single_ba else cams, t, config)
        clock.stop("triangulation", ttri)
        if config.window_ba:
            tw = clock.start()
            state.pending_window = _window_ba(state, config)
            clock.stop("window_ba", tw)
    else:
        n_new = 0
    ms["total"] = (time.perf_counter() - t_start) * 1e3
    ms["cpu"] = (time.process_time() - cpu_start) * 1e3  # all threads of the process
    info = {
        "num_keypoints": [0 if f is None else len(f) for f in feats],
        "num_matches": [len(m[0]) for m in matches],
        "num_inliers": n_inl.tolist(),
        "median_error_px": [float(x) for x in sol["median_error_px"]],
        "balance_weight": [float(x) for x in sol["balance_weight"]],
        "fallback": fallback,
        "camera_tracked": (okk if config.single_ba else np.full(K, not lost)).tolist(),
        "keyframe_displacement_px": disp,
        "keyframe_reason": kf_reason,
        "new_points": int(n_new),
        "num_points": int(pm.alive.sum()),
        "camera_status": list(status),
        "window_ba": wb,
        "warnings": msgs,
    }
    out = TrackOutput(central.copy(), np.asarray(cams).copy(), is_kf, bool(lost),
                      camera_weight.astype(np.float64), ms, info,
                      state.cam_from_central.copy())
    return state, out


def _prune(state: TrackState, t: int, config: TrackConfig) -> None:
    """Retire points unseen for long; compact the arrays when half are dead."""
    pm = state.points
    old = pm.last_seen < t - 3 * config.subset_max_age
    kept = [p[p >= 0] for v in state.keyframes for p in v.pid]
    if kept:
        old[np.concatenate(kept)] = False
    pm.alive &= ~old
    if pm.alive.sum() * 2 >= len(pm) or len(pm) < 4096:
        return
    remap = np.full(len(pm), -1, np.int64)
    a = np.nonzero(pm.alive)[0]
    remap[a] = np.arange(len(a))
    state.points = PointMap(pm.xyz[a], pm.desc[a], pm.seen_by[a], pm.last_seen[a],
                            pm.num_obs[a], pm.alive[a])
    for v in state.keyframes:
        v.pid = [np.where(p >= 0, remap[np.maximum(p, 0)], -1) for p in v.pid]
    state.subset = np.where(state.subset >= 0, remap[np.maximum(state.subset, 0)], -1)


def _window_lm_config(config: TrackConfig) -> ba.LMConfig:
    return ba.LMConfig(max_iters=config.window_iters, rounds=2, huber=1.0, rtol=1e-5)


@functools.partial(jax.jit, static_argnames=("config",))
def _window_lm(cams, points, pt_idx, obs, mask, free, config):
    return ba.schur_lm(ba.rig_residuals, cams, points, pt_idx, obs, mask, free, config,
                       ba.rig_jacobians)


def _window_ba(state: TrackState, config: TrackConfig) -> dict:
    """Dispatch the windowed refinement of the last ``window_keyframes`` keyframes (rig BA,
    Schur LM); `_window_ba_apply` collects it (at the start of the next timestep).

    Unknowns: the keyframes' central poses except the two oldest (held fixed: they fix
    the gauge and the scale) and every point observed at least twice in the window
    (``single_ba``: every camera's own pose per keyframe instead, no rig constraint);
    focal lengths fixed; ``cam_from_central`` fixed, or (``refine_rig``) estimated by the
    BA and blended into the state at rate ``rig_refine_rate``. Points seen once keep
    their position. Updates the map, the keyframe views' poses and the latest poses of
    the state's trajectory in place.

    Returns:
      the pending solve, or ``{}`` when skipped.
    """
    views = state.keyframes[-config.window_keyframes:]
    W = len(views)
    K = state.num_cameras
    if W < 3 or len({tuple(s) for s in state.image_sizes}) > 1:
        return {}
    o_p, o_k, o_j, o_uv = [], [], [], []
    for j, v in enumerate(views):
        for k in range(K):
            sel = np.nonzero(v.pid[k] >= 0)[0]
            o_p.append(v.pid[k][sel])
            o_k.append(np.full(len(sel), k))
            o_j.append(np.full(len(sel), j))
            o_uv.append(v.uv[k][sel])
    op = np.concatenate(o_p)
    ok_ = np.concatenate(o_k)
    oj = np.concatenate(o_j)
    ouv = np.concatenate(o_uv).reshape(-1, 2)
    alive = state.points.alive[op]
    op, ok_, oj, ouv = op[alive], ok_[alive], oj[alive], ouv[alive]
    uniq, inv, cnt = np.unique(op, return_inverse=True, return_counts=True)
    multi = cnt[inv] >= 2
    op, ok_, oj, ouv, inv = op[multi], ok_[multi], oj[multi], ouv[multi], inv[multi]
    if len(op) < 20:
        return {}
    # Fixed capacity (one compiled shape): keep the most observed points.
    uniq, inv, cnt = np.unique(op, return_inverse=True, return_counts=True)
    Pb, Ob = config.window_max_points, 4 * config.window_max_points
    if len(uniq) > Pb:
        top = np.zeros(len(uniq), bool)
        top[np.argsort(-cnt, kind="stable")[:Pb]] = True
        sel = top[inv]
        op, ok_, oj, ouv = op[sel], ok_[sel], oj[sel], ouv[sel]
    if len(op) > Ob:
        op, ok_, oj, ouv = op[:Ob], ok_[:Ob], oj[:Ob], ouv[:Ob]
    pts_ids, loc = np.unique(op, return_inverse=True)
    P = len(pts_ids)
    n = len(op)

    def pad(a, size, dtype):
        out = np.zeros((size,) + a.shape[1:], dtype)
        out[: len(a)] = a
        return out

    X = pad(state.points.xyz[pts_ids], Pb, np.float32)
    single = config.single_ba
    if single:
        # No rig constraint: every (keyframe, camera) pose is its own "central" pose with
        # an identity rig transform (frame index j * K + k).
        cams_c = np.stack([v.cam_from_world[k] for v in views for k in range(K)])
        cfc0 = np.tile(np.eye(4), (K, 1, 1))
        oj = oj * K + ok_
    else:
        cams_c = np.stack([_inv(state.cam_from_central[state.central]) @ v.cam_from_world[
            state.central] for v in views])
        cfc0 = state.cam_from_central
    nf = len(cams_c)
    rig_cams = ba.RigCams(jnp.log(jnp.asarray(state.focal, jnp.float32)),
                          jaxlie.SE3(jnp.asarray(_to_wxyz_xyz(cfc0))),
                          jaxlie.SE3(jnp.asarray(_to_wxyz_xyz(cams_c))))
    cam_idx = jnp.asarray(pad(ok_, Ob, np.int32))
    frame_idx = jnp.asarray(pad(oj, Ob, np.int32))
    obs = {"cam": cam_idx, "frame": frame_idx, "uv": jnp.asarray(pad(ouv, Ob, np.float32)),
           "principal": jnp.asarray(state.principal[0], jnp.float32),
           "cols": ba.rig_cols(cam_idx, frame_idx, K)}
    mask = np.arange(Ob) < n
    free = np.ones(7 * K + 6 * nf, bool)
    free[: 7 * K] = False
    if config.refine_focal:
        free[:K] = np.isfinite(state.focal)
    # The rig is refined only from windows with at least three free keyframes: with fewer,
    # rig translations and the free central poses are nearly interchangeable and the
    # estimate wanders (measured: street/helmet5 s2 lost track with a 4-keyframe window).
    rig_free = config.refine_rig and not single and W >= 5
    if rig_free:
        free[K: 7 * K] = True
        free[K + 6 * state.central: K + 6 * state.central + 6] = False
    free[7 * K: 7 * K + 12 * (nf // W)] = False  # the two oldest keyframes
    out = _window_lm(rig_cams, jnp.asarray(X), jnp.asarray(pad(loc, Ob, np.int32)), obs,
                     jnp.asarray(mask), jnp.asarray(free), _window_lm_config(config))
    # JAX dispatches asynchronously: the solve runs while the host goes on (the next
    # timestep's feature extraction); `_window_ba_apply` collects it.
    return {"out": out, "views": views, "pts_ids": pts_ids, "loc": loc, "P": P, "n": n,
            "single": single, "W": W, "t": state.timesteps[-1], "rig_free": rig_free}


def _window_ba_apply(state: TrackState, pending: dict, config: TrackConfig) -> dict:
    """Collect a dispatched window BA and write it into the state (see `_window_ba`)."""
    if not pending or "out" not in pending:
        return pending or {}
    cams_o, X_o, info = pending["out"]
    views, pts_ids, loc = pending["views"], pending["pts_ids"], pending["loc"]
    P, n, single, W = pending["P"], pending["n"], pending["single"], pending["W"]
    K = state.num_cameras
    if state.timesteps[-1] != pending["t"]:
        raise TrackingError("internal: window BA applied after another timestep")
    Xn = np.asarray(X_o, np.float64)[:P]
    cen = _from_wxyz_xyz(np.asarray(cams_o.central_from_world.wxyz_xyz))
    if not (np.isfinite(Xn).all() and np.isfinite(cen).all()):
        return {"skipped": "non-finite"}
    if config.refine_focal:
        f_est = np.exp(np.asarray(cams_o.log_focal, np.float64))
        ok_f = np.isfinite(f_est) & np.isfinite(state.focal)
        lf_old = np.log(np.where(ok_f, state.focal, 1.0))
        lf_new = np.log(np.where(ok_f, f_est, 1.0))
        state.focal = np.where(ok_f, np.exp(lf_old + config.focal_refine_rate * (lf_new - lf_old)),
                               state.focal)
    if pending.get("rig_free") and float(info.rmse_px) < config.max_error_px:
        cfc_est = _from_wxyz_xyz(np.asarray(cams_o.cam_from_central.wxyz_xyz))
        state.cam_from_central = _blend(state.cam_from_central, cfc_est, config.rig_refine_rate)
    # Points whose observations were all rejected keep their old position.
    inl = np.asarray(info.inlier)[:n]
    good = np.zeros(P, bool)
    np.logical_or.at(good, loc[inl], True)
    state.points.xyz[pts_ids[good]] = Xn[good]
    diag = {"points": int(P), "observations": int(n), "rmse_px": float(info.rmse_px)}
    if single:
        poses = cen.reshape(W, K, 4, 4)
        for j, v in enumerate(views):
            v.cam_from_world = poses[j]
        corr = np.einsum("kij,kjl->kil", poses[-1], _inv(state.cam_from_world[-1]))
        state.cam_from_world[-1] = poses[-1]
        if len(state.cam_from_world) > 1:
            state.cam_from_world[-2] = np.einsum("kij,kjl->kil", corr, state.cam_from_world[-2])
            state.central_from_world[-2] = state.cam_from_world[-2][state.central]
        state.central_from_world[-1] = poses[-1][state.central]
        return diag
    old_last = state.central_from_world[-1].copy()
    for j, v in enumerate(views):
        v.cam_from_world = np.einsum("kij,jl->kil", state.cam_from_central, cen[j])
    # The latest timestep is the newest keyframe: move it, and its predecessor by the same
    # correction so the constant-velocity prediction does not extrapolate the jump.
    corr = cen[-1] @ _inv(old_last)
    state.central_from_world[-1] = cen[-1]
    if len(state.central_from_world) > 1:
        state.central_from_world[-2] = corr @ state.central_from_world[-2]
    state.cam_from_world[-1] = np.einsum("kij,jl->kil", state.cam_from_central, cen[-1])
    if len(state.cam_from_world) > 1:
        state.cam_from_world[-2] = np.einsum("kij,jl->kil", state.cam_from_central,
                                             state.central_from_world[-2])
    return diag


def _blend(old: np.ndarray, new: np.ndarray, rate: float) -> np.ndarray:
    """``exp(rate · log(new · old⁻¹)) · old`` per transform ``[K, 4, 4]`` (slow update)."""
    out = old.copy()
    for k in range(old.shape[0]):
        d = jaxlie.SE3(jnp.asarray(_to_wxyz_xyz(new[k] @ _inv(old[k]))))
        step = jaxlie.SE3.exp(rate * d.log())
        out[k] = _from_wxyz_xyz(np.asarray(step.wxyz_xyz)) @ old[k]
    return out


def finish_tracking(state: TrackState, config: TrackConfig = TrackConfig()) -> TrackState:
    """Apply a window BA still in flight (call before reading the map or checkpointing)."""
    if state.pending_window:
        _window_ba_apply(state, state.pending_window, config)
        state.pending_window = None
    return state


# ----------------------------------------------------------------------------- driver


def track_sequence(
    frames,
    boot_config=None,
    config: TrackConfig = TrackConfig(),
    names: Sequence[str] | None = None,
    callback=None,
    max_boot_frames: int | None = None,
):
    """Bootstrap on the first ``boot_config.n_init`` timesteps, then track the rest.

    When the bootstrap asks for more frames (`jaxrig.bootstrap.Status.NEED_MORE_FRAMES`:
    no parallax yet, or a focal length the frames do not determine), ``n_init // 2`` more
    timesteps are read and it is tried again, up to ``max_boot_frames`` (default
    ``3 · n_init``).

    Args:
      frames: iterable of per-timestep image lists ``[K]`` (``None`` for a missing frame
        after the bootstrap).
      boot_config: `jaxrig.bootstrap.BootstrapConfig` (default: its defaults).
      config: `TrackConfig`.
      names: camera names.
      callback: optional ``callback(t, output)`` after every tracked timestep.
      max_boot_frames: most timesteps the bootstrap may wait for.

    Returns:
      ``(state, boot_result, outputs)`` with ``outputs`` the `TrackOutput` of every tracked
      timestep (the bootstrap timesteps have none; their poses are in ``state``).

    Raises:
      TrackingError: the bootstrap did not succeed on the first frames.
    """
    from jaxrig import bootstrap as bs

    boot_config = boot_config or bs.BootstrapConfig()
    n_init = boot_config.n_init
    max_boot = max_boot_frames or 3 * n_init
    more = getattr(bs.Status, "NEED_MORE_FRAMES", None)
    it = iter(frames)
    first: list = []

    def read(n):
        for _ in range(n):
            try:
                first.append(list(next(it)))
            except StopIteration:
                return False
        return True

    read(n_init)
    if not first:
        raise TrackingError("no frames")
    K = len(first[0])
    while True:
        images = [[fr[k] for fr in first] for k in range(K)]
        boot = bs.bootstrap(images, dataclasses.replace(boot_config, n_init=len(first)), names)
        if boot.status == bs.Status.OK or boot.status != more or len(first) >= max_boot:
            break
        if not read(min(max(1, n_init // 2), max_boot - len(first))):
            if len(first) == len(images[0]):
                break
    if boot.status != bs.Status.OK:
        raise TrackingError(f"bootstrap failed on timesteps 0..{len(first) - 1}: "
                            f"{boot.status.value}: {boot.message}")
    state = init_tracking(boot, images, config, names)
    outputs = []
    t = len(first)
    for imgs in it:
        state, out = track_timestep(state, list(imgs), t, config)
        outputs.append(out)
        if callback is not None:
            callback(t, out)
        t += 1
    return finish_tracking(state, config), boot, outputs
