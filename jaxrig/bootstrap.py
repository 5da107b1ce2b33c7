"""Calibration-free rig bootstrap (paper §3.1, "Initialization").

Given the first ``N_init`` synchronized frames of K cameras with unknown focal lengths and
unknown placement on the rig, `bootstrap` produces the central camera m, the camera tree,
every camera's focal, every camera's ``cam_from_central``, the N_init central poses and a
3D point set with per-camera subsets, as a `BootstrapState` pytree.

Pipeline (host driver; the numeric steps are pure JAX functions from `jaxrig.ba` and
`jaxrig.ransac`, jitted here at the driver level with shapes padded to power-of-two
buckets so a second run with similar sizes does not recompile; the PnP and mini BA
buckets have a floor of 2048 so the tries of a growing window share them, and
``frame_capacity`` (off by default: it costs more than it saves) also pads the frame axis
so that every try reuses one executable per step):

1. Features for every (camera, frame) (`jaxrig.features`). A camera frame with fewer
   than ``min_features`` keypoints (black, textureless) → `BootstrapError` naming it.
2. Pairwise match distances of the first frames → central camera and tree
   (`jaxrig.rig`). Cameras that overlap nothing at t = 0 get two more chances before the
   tree gives up on them: their same-time matches pooled over the N_init frames under one
   fundamental matrix (the rig is rigid: a thin overlap strip adds up over frames), and
   cross-time distances (their frame t against the other cameras' frames t').
3. Central camera: exhaustive matching of its N_init frames (fundamental-matrix USAC),
   tracks by connected components (tracks visiting a frame twice are dropped), the
   ``max_tracks`` longest kept.
4. Initialisation: the frame pair with the largest parallax (median homography transfer
   error of its verified matches, among pairs with enough matches; below
   ``max(min_parallax_px, min_parallax_ratio · epipolar error)`` the status is
   `Status.NEED_MORE_FRAMES`), two-view pose from
   ``E = Kᵀ F K`` for each focal candidate (``focal_candidates`` · image width), then
   resection of the other frames (``cv2.solvePnPRansac`` at that focal) and linear
   triangulation. The BA (`jaxrig.ba.central_ba`: focal, poses, points; Schur; Huber +
   median/MAD) runs for all candidates at once (vmapped); the candidate with the lowest
   truncated reprojection cost wins. Gauge: frame 0 is the world frame; scale so the mean
   step between consecutive central camera centres is ``0.1`` (`jaxrig.ba.normalize_scale`).
5. Every other camera k, layer by layer in tree order: its frames are matched against its
   parent's frames (all timesteps, so a side camera can reuse what the front camera saw
   earlier) and those of every other registered camera at neighbouring timesteps;
   correspondences with already registered 3D points are kept, and the batched
   JAX PnP RANSAC with unknown focal (`jaxrig.ransac`, the planar-safe P3P + focal-grid
   solver) runs for all cameras of the layer at once. Each camera's problem pools its
   N_init timesteps: a point observed at timestep t is moved into the central camera's
   frame at t (``central_from_world[t] X``, the central poses being known), so the PnP
   unknown is ``cam_from_central`` itself — the rigid rig constraint — and the thin
   overlap strips of a ring rig's side cameras (12-40 correspondences per frame) add up.
   (``pnp_per_timestep`` adds the paper's per-timestep estimates as candidates; the
   candidate with the lowest truncated reprojection cost over all timesteps wins.) The
   estimate is refined with the optimistix mini BA (`jaxrig.ba.mini_ba`) over all
   timesteps with the rig constraint. Registering against the shared points aligns the
   scale. The camera's own tracks then extend the shared points and triangulate new ones
   (for its children and the joint BA); a new point needs ``min_new_point_views`` = 3
   views. A 2-view track cannot be checked: a wrong match along its epipolar line
   (repeated texture along the motion) triangulates to a point at the wrong depth with
   zero residual. On helmet5 seed 0 (12 frames) such points of the rear camera cam1 (two
   views 9 frames apart, 100-490 px from where the ground-truth depth puts them) fit a
   focal 3.2 % too long; the joint BA started at the ground truth rejects them and ends
   at 0.6 %. With 3 views that camera's focal error is 1.05 % and its standard deviation
   0.86 % instead of a falsely confident 0.18 %, so the bootstrap waits for more frames.
6. A final joint rig BA (`jaxrig.ba.rig_ba`) over all focals, ``cam_from_central``,
   central poses and points (``joint_ba=True``), then the scale gauge again.

Central camera on a rig without a middle. The rule is the paper's: m minimises the
summed (shortest-path) match distance of the first frames (`jaxrig.rig.central_camera`).
On a line of cameras (front3) that is the geometric middle. A ring (helmet5: five cameras
72 degrees apart, each overlapping only its two neighbours) has no middle: every camera is
the middle of the chain formed with its neighbours, the sums differ by a few percent from
texture alone, and the tree has depth floor(K/2) = 2 whichever is chosen. We keep the rule
there as well (it picks the camera whose two overlaps match best: the best-connected root)
rather than a fixed "forward" camera, which the bootstrap cannot know. Everything is
expressed relative to m (``cam_from_central``), so the choice moves the gauge, not the
reconstruction; the evaluation (`rig_errors`) compares against the ground truth relative
to the chosen camera.

Waiting for more frames. Two tests make `bootstrap_from_features` return
`Status.NEED_MORE_FRAMES` instead of a poor answer: no parallax in the central camera
(step 4), and, after the joint BA, a focal length the frames leave undetermined — its
Gauss-Newton standard deviation (`jaxrig.ba.rig_focal_std`, points eliminated) above
``max_focal_std`` = 0.3 %. Measured on the synthetic street: with a flat focal valley
(front3 seed 1, std 0.42 %; little rotation over 8 frames) the joint BA moves 3-6 % away
from the ground truth even when started *at* the ground truth, pulled by ~0.1 px systematic
offsets of cross-camera keypoint matches at the image borders (50-72 degrees of viewpoint
change between the cameras), while with std <= 0.26 % it stays within 0.3 %. The rotation
span alone does not separate the cases (front3 seed 2 is fine with 2.5 degrees, seed 1 is
not with 3.6). The same holds on a ring: helmet5 seed 0 (8 frames, focal std 0.12-0.28 %)
started at the ground truth (focal, rig, poses; points triangulated) the joint BA moves
the focals +0.7 to +1.7 % and lowers its cost (287.3 -> 281.6): the observations'
minimum is off, not the solver. Its cameras' own tracks alone leave the focal at
0.9-2.6 % std; the cross-camera points fix it, and with them alone the focals sit at
+0.5-2.1 % (all biased the same way on seeds 0 and 2). It is not OpenCV's quarter-pixel keypoint
shift (`jaxrig.features`: corrected keypoints drift the same way) nor a large-blob effect
(keeping only keypoints up to the median size, 2.7 px, the focals still move +0.4-1.5 %).
`bootstrap_growing` is the waiting loop: n_init frames, then n_init / 2 more
per attempt while frames last; with ``last_try_focal_factor`` (the pipeline's 3, which
`experiments.bootstrap` uses too) the attempt with the last frames takes the focal gate that
many times looser and reports the cameras that needed it.

Conventions: OpenCV axes, ``a_from_b``, pixel centres at +0.5 (`jaxrig.camera`),
principal point at the image centre, no distortion, square pixels.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import time
import warnings
from collections.abc import Sequence

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from jax import Array
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from jaxrig import ba, ransac
from jaxrig import features as ft
from jaxrig import rig as rig_mod

__all__ = [
    "BootstrapConfig",
    "BootstrapError",
    "BootstrapResult",
    "BootstrapState",
    "Status",
    "bootstrap",
    "bootstrap_from_features",
    "bootstrap_growing",
    "extract_all",
    "rig_errors",
    "world_from_central_matrices",
]


class BootstrapError(ValueError):
    """The bootstrap cannot proceed; the message names the camera(s) and frame(s)."""


class Status(enum.Enum):
    """Outcome of a bootstrap attempt."""

    OK = "ok"
    NEED_MORE_FRAMES = "need_more_frames"  # no parallax yet (static or pure rotation)


@dataclasses.dataclass(frozen=True)
class BootstrapConfig:
    """Settings of the bootstrap (static; hashable).

    Attributes:
      n_init: number of timesteps used.
      features: extraction / matching settings.
      min_features: fewer keypoints than this in a camera frame is an error.
      max_tracks: central-camera tracks kept (longest first).
      min_init_matches: verified matches needed for an initialisation pair.
      min_parallax_px, min_parallax_ratio: the best pair's median homography transfer
        error must exceed ``max(min_parallax_px, min_parallax_ratio * median epipolar
        error)``, else `Status.NEED_MORE_FRAMES`.
      focal_candidates: initial focal guesses, as fractions of the image width.
      focal_fallback_steps: when no focal candidate registers every central frame (the
        resection's 3 px threshold fails once the guess is far from the true focal:
        street/helmet5 s2, f = 0.40 w, failed at 0.6 w and registered at 0.30-0.45 w),
        the initialisation is retried on this many log-spaced focal guesses spanning
        ``pnp_focal_range`` (0: off). Every guess that registers all frames enters the
        vmapped central BA, whose lowest truncated cost wins, as for the candidates.
      ba: LM settings of the central BA.
      rig_ba: LM settings of the joint rig BA (the focal valley of a nearly straight
        trajectory is long and flat: it gets more iterations; three rejection rounds with
        a 0.5 px floor, see ``refine_observations``).
      pnp_hypotheses, pnp_threshold_px, min_pnp_inliers: batched PnP RANSAC settings.
      pnp_focal_range, pnp_focal_steps: the PnP's focal grid (`jaxrig.ransac.p4p_focal_grid`),
        log-spaced, as fractions of the image width (0.15-3.0: fields of view from about
        150 to 19 degrees).
      pnp_per_timestep: besides the pooled problem per camera (all timesteps in the
        central frame), also solve one PnP per (camera, timestep) as extra candidates.
      cross_time_window: camera k's frame t is matched to its parent's frames
        ``|t - t'| <= window``.
      match_all_registered: also match against every registered camera (not only the
        parent) at neighbouring timesteps.
      joint_ba: run the final joint rig BA.
      drop_unconnected: drop cameras that overlap nothing (with a warning) instead of raising.
      close_loops: before the joint BA, match camera pairs that overlap (by the registered
        rig's viewing directions and fields of view) but are not parent and child in the
        tree, and link their points (closes a ring rig's loop).
      std_reject_px: the standard deviation behind ``max_focal_std`` is taken over the
        observations within ``max(median + mad_k MAD, std_reject_px)`` of the joint BA's
        solution, not over its inliers: the 0.5 px floor of ``rig_ba`` drops the residual
        tail that the Gauss-Newton noise estimate needs, and the gate then accepts focal
        lengths the frames do not determine (helmet5 s2 at 12 frames, 3.1 % off).
      max_focal_std: the joint BA's standard deviation of a focal length (relative,
        `jaxrig.ba.rig_focal_std`) above this → `Status.NEED_MORE_FRAMES` (``None``: off).
        See the module docstring, "Waiting for more frames".
      target_step: scale gauge, mean step between consecutive central camera centres.
      seed: PRNG seed of the RANSAC.
      frame_capacity: frame axis of the jitted steps (central BA, PnP, mini BA, rig BA,
        focal std). A window of T <= ``frame_capacity`` timesteps is padded to it (padding
        poses have no observations and are held fixed), and the point / observation
        buckets are sized for the full capacity (``n * capacity / T``, power of two), so
        the tries of a growing window (`bootstrap_growing`, the pipeline: n_init, +n_init/2,
        ... up to 3 n_init) reuse one compiled executable per step and rig; a longer window
        takes capacity x 2^k. 0 (default): off, each window its own frame axis. Off by
        default because the padded solves cost more than the compiles they save: measured
        on street/front3 s0 (tries 8 and 12 frames, capacity 24, load ~4), compiles of the
        five steps 10 -> 7 (35.7 s of compilation) but the warm bootstrap 16.7 -> 58.8 s
        (the Schur step's dense ``[P, 7K + 6T, 3]`` coupling block and ``[n, n]`` system
        grow with the padded T, and the observation buckets with ``n * capacity / T``).
      min_new_point_views: views a registered camera's own track needs to become a new
        point (see step 5 of the module docstring; 2 lets unverifiable 2-view matches in).
        Measured (`experiments.bootstrap SCENE --n_init 8`, 24-frame 320x240 scenes, max
        focal error per scene, 2 -> 3): helmet5 s0/s1/s2 3.22/0.83/0.83 -> 0.89/0.93/0.70 %,
        front3 s0/s1/s2 0.18/2.71/0.26 -> 0.15/1.97/0.30 %, drone2 s0/s1/s2
        0.18/0.20/0.06 -> 0.17/0.21/0.06 %. The default job (`experiments.reconstruct`,
        front3 60 timesteps) moves within its usual keyframe-to-keyframe spread: scene
        seed 0 28.25 -> 27.81 dB, seed 1 26.60 -> 27.25 dB. Keeping the short tracks as
        map points triangulated after the calibration (never in the BA) did worse there
        (27.28 / 26.72 dB), so they are dropped.
      refine_observations: before the joint BA, move every observation of a point but its
        anchor (its first observation) onto the anchor's image content
        (`jaxrig.features.refine_to_anchor`: homography ECC of the anchor's patch;
        `bootstrap` passes the images; `bootstrap_from_features` needs ``images``).
        Against GT depth it takes helmet5 s0's cross-camera offset from a median 0.23 px /
        radial mean +0.087 px to 0.068 / +0.018 px. Measured (`experiments.bootstrap
        SCENE --n_init 8 --max_frames 16`, 320x240, max focal error per scene, off -> on):
        front3 s0/s1/s2 0.49/0.92/0.77 -> 0.17/0.21/0.81 %, helmet5 s0/s2 2.38/0.96 ->
        1.54/0.67 %, drone2 s0/s1/s2 0.18/0.22/0.05 -> 0.10/0.20/0.14 %. Refining only
        the cross-camera observations did less (helmet5 s0 1.70 %, front3 s2 1.02 %): a
        side camera's own tracks over 8 frames see its facades from as different angles.
        On by default, together with the joint BA's 0.5 px rejection floor and
        ``std_reject_px``. The tracker matches raw SIFT keypoints, so after the joint BA the
        points are re-fitted to the raw observations, cameras fixed
        (`jaxrig.ba.rig_refit_points`): without that, three tracking tests failed (points
        fitted to refined positions sit 0.148 -> 0.284 px median from the raw keypoints,
        which tips the summed-inlier keyframe rule). What the refinement removes: on
        front3 s1 (8 frames) the joint BA started at the ground truth drifts to +0.7 % on
        one side camera, and dropping the observations whose ground-truth reprojection
        error exceeds 0.5 px (12 %) takes every focal within 0.03 %; those observations
        have a BA residual of median 0.49 px against 0.07 px for the rest, below the old
        2 px rejection floor. Measured (`experiments.bootstrap SCENE --n_init 8`, 24-frame
        320x240 scenes, max focal error, frames used; before -> after: refinement off,
        floor 2 px -> on, floor 0.5 px, ``std_reject_px`` 2, last-try gate x3):
        front3 s0/s1/s2 0.15/1.97/0.30 % (8/8/12) -> 0.55/0.61/0.13 % (8/12/12), helmet5
        0.89/0.93/0.70 % (16/24/16) -> 0.28/0.46/0.34 % (16/24/20), drone2 0.17/0.21/0.06 %
        -> 0.04/0.05/0.09 % (8); reprojection RMSE 0.29-0.35 -> 0.14-0.23 px; the warm
        front3 s0 bootstrap 3.4 -> 8.6 s. Refinement with the 2 px floor left front3 s1 at
        1.12 %; the 0.5 px floor with the standard deviation over its own inliers accepted
        helmet5 s2 at 12 frames with the rear camera 3.1 % off (std 0.21 %).
    """

    n_init: int = 8
    features: ft.FeatureConfig = ft.FeatureConfig()
    min_features: int = 50
    max_tracks: int = 2000
    min_init_matches: int = 40
    min_parallax_px: float = 0.3
    min_parallax_ratio: float = 2.5
    focal_candidates: tuple[float, ...] = (0.6, 0.9, 1.4)
    focal_fallback_steps: int = 14
    rig_ba: ba.LMConfig = ba.LMConfig(max_iters=100, rounds=3, rtol=1e-9, min_reject_px=0.5)
    ba: ba.LMConfig = ba.LMConfig(max_iters=40, rounds=2, rtol=1e-6)
    pnp_hypotheses: int = 512
    pnp_threshold_px: float = 3.0
    min_pnp_inliers: int = 20
    pnp_focal_range: tuple[float, float] = (0.15, 3.0)
    pnp_focal_steps: int = 40
    pnp_per_timestep: bool = False
    cross_time_window: int = 8
    match_all_registered: bool = False
    joint_ba: bool = True
    drop_unconnected: bool = False
    close_loops: bool = False
    max_focal_std: float | None = 0.003
    std_reject_px: float = 2.0
    target_step: float = 0.1
    seed: int = 0
    frame_capacity: int = 0
    refine_observations: bool = True
    min_new_point_views: int = 3


class BootstrapState(eqx.Module):
    """What later stages consume.

    Attributes:
      rig: `jaxrig.rig.Rig` (focal ``[K]``, ``cam_from_central`` SE3 ``[K]``, central, tree).
      central_from_world: SE3 batch ``[T]``, central camera pose per timestep.
      points: ``[P, 3]`` float32 world points (world = central camera at t = 0, scaled).
      point_cams: ``[K, P]`` bool, points observed (as inliers) by each camera.
      reproj_rmse_px: ``[]`` RMS reprojection error of the final BA over its inliers.
    """

    rig: rig_mod.Rig
    central_from_world: jaxlie.SE3
    points: Array
    point_cams: Array
    reproj_rmse_px: Array


@dataclasses.dataclass
class BootstrapResult:
    """Host-side result: status, state (``None`` unless OK), tree and diagnostics."""

    status: Status
    state: BootstrapState | None
    tree: rig_mod.CameraTree | None
    message: str = ""
    diagnostics: dict = dataclasses.field(default_factory=dict)


# ----------------------------------------------------------------------------- helpers


def _bucket(n: int, lo: int = 64) -> int:
    return max(lo, 1 << int(np.ceil(np.log2(max(n, 1)))))


def _pad(values, size: int, dtype) -> np.ndarray:
    """``values [n, ...]`` zero-padded along axis 0 to ``[size, ...]`` (a capacity bucket)."""
    values = np.asarray(values, dtype)
    out = np.zeros((size,) + values.shape[1:], dtype)
    out[: len(values)] = values
    return out


def _frame_capacity(T: int, config: BootstrapConfig) -> int:
    """Frame-axis capacity for a window of ``T`` timesteps (`BootstrapConfig.frame_capacity`;
    0: ``T`` itself)."""
    if config.frame_capacity <= 0:
        return T
    cap = config.frame_capacity
    while cap < T:
        cap *= 2
    return cap


def _cap_bucket(n: int, T: int, cap: int, lo: int = 64) -> int:
    """Power-of-two bucket for ``n`` items of a ``T``-frame window, sized for ``cap`` frames
    (``n * cap / T``: the counts grow about linearly with the window, so the tries of a
    growing window land in the same bucket)."""
    return _bucket(max(n, int(np.ceil(n * cap / max(T, 1)))), lo)


def _valid_mask(n: int, size: int) -> np.ndarray:
    """``[size]`` bool, True for the first ``n`` (real) entries of a padded bucket."""
    return np.arange(size) < n


def _k_matrix(f: float, w: int, h: int) -> np.ndarray:
    return np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])


def _names(k: int, names: Sequence[str] | None) -> list[str]:
    return list(names) if names is not None else [f"cam{i}" for i in range(k)]


def extract_all(
    images: Sequence[Sequence[np.ndarray]],
    config: BootstrapConfig = BootstrapConfig(),
    names: Sequence[str] | None = None,
) -> list[list[ft.Features]]:
    """Features of ``images[k][t]`` (camera k, timestep t); errors name camera and frames.

    Raises:
      BootstrapError: a camera frame has fewer than ``config.min_features`` keypoints.
    """
    nm = _names(len(images), names)
    feats = [[ft.extract(img, config.features) for img in cam] for cam in images]
    _check_features(feats, nm, config)
    return feats


def _check_features(feats, nm, config):
    bad = {}
    for k, cam in enumerate(feats):
        for t, f in enumerate(cam):
            if len(f) < config.min_features:
                bad.setdefault(k, []).append(t)
    if bad:
        parts = [f"{nm[k]} frames {ts} ({[len(feats[k][t]) for t in ts]} keypoints)"
                 for k, ts in bad.items()]
        raise BootstrapError(
            "too few keypoints (textureless or black images?) in " + "; ".join(parts)
            + f": need at least {config.min_features}. Try other frames, a lower "
            "features.contrast_threshold, or min_features."
        )


def _tracks(feats_t: list[ft.Features], pairs: dict, max_tracks: int):
    """Tracks of one camera over T frames from pairwise verified matches.

    Returns:
      list of tracks, each an int array ``[L, 2]`` of (frame, keypoint), frames sorted.
    """
    sizes = [len(f) for f in feats_t]
    off = np.concatenate([[0], np.cumsum(sizes)])
    rows, cols = [], []
    for (a, b), pm in pairs.items():
        if pm.num_verified:
            rows.append(off[a] + pm.idx[:, 0])
            cols.append(off[b] + pm.idx[:, 1])
    n = int(off[-1])
    if not rows:
        return []
    r, c = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones_like(r), (r, c)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    frame_of = np.searchsorted(off, np.arange(n), side="right") - 1
    order = np.argsort(lab, kind="stable")
    lab_s = lab[order]
    starts = np.concatenate([[0], np.nonzero(np.diff(lab_s))[0] + 1, [n]])
    tracks = []
    for s, e in zip(starts[:-1], starts[1:], strict=True):
        if e - s < 2:
            continue
        nodes = order[s:e]
        fr = frame_of[nodes]
        if len(np.unique(fr)) != len(fr):
            continue  # a track visiting a frame twice is ambiguous: drop it
        o = np.argsort(fr)
        tracks.append(np.stack([fr[o], nodes[o] - off[fr[o]]], -1))
    tracks.sort(key=lambda tr: -len(tr))
    return tracks[:max_tracks]


def _parallax(pm: ft.PairMatch, fa: ft.Features, fb: ft.Features) -> tuple[float, float]:
    """Median homography transfer error and median epipolar distance (pixels) of a pair.

    Without parallax (static camera, pure rotation, or a planar scene) a homography
    explains the matches as well as the fundamental matrix does.
    """
    pa = fa.uv[pm.idx[:, 0]].astype(np.float64)
    pb = fb.uv[pm.idx[:, 1]].astype(np.float64)
    Hm, _ = cv2.findHomography(pa, pb, cv2.RANSAC, 2.0)
    if Hm is None:
        return float("inf"), 0.0
    q = np.c_[pa, np.ones(len(pa))] @ Hm.T
    h_err = float(np.median(np.linalg.norm(q[:, :2] / q[:, 2:] - pb, axis=1)))
    lines = np.c_[pa, np.ones(len(pa))] @ pm.model.T
    d = np.abs(np.sum(lines * np.c_[pb, np.ones(len(pb))], 1))
    f_err = float(np.median(d / np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-12)))
    return h_err, f_err


def _triangulate(P1, P2, x1, x2):
    X = cv2.triangulatePoints(P1, P2, x1.T.astype(np.float64), x2.T.astype(np.float64))
    return (X[:3] / X[3:]).T


def _reproj(Kmat, Rt, X, uv):
    pc = X @ Rt[:, :3].T + Rt[:, 3]
    q = pc @ Kmat.T
    return np.linalg.norm(q[:, :2] / q[:, 2:3] - uv, axis=1), pc[:, 2]


def _init_central(f, pair, Fmat, tracks, feats_t, w, h):
    """Two-view + resection + triangulation at focal ``f``.

    Returns ``(Rt [T,3,4] cam_from_world or None, X [n_tracks,3], has_point [n_tracks])``.
    """
    T = len(feats_t)
    Km = _k_matrix(f, w, h)
    a, b = pair
    E = Km.T @ Fmat @ Km
    ntr = len(tracks)
    uv_of = np.full((ntr, T, 2), np.nan)
    for j, tr in enumerate(tracks):
        for t, i in tr:
            uv_of[j, t] = feats_t[t].uv[i]
    both = ~np.isnan(uv_of[:, a, 0]) & ~np.isnan(uv_of[:, b, 0])
    if both.sum() < 8:
        return None, None, None
    pa, pb = uv_of[both, a], uv_of[both, b]
    _, R, tvec, _ = cv2.recoverPose(E, pa, pb, Km)
    Rt = np.full((T, 3, 4), np.nan)
    Rt[a] = np.eye(3, 4)
    Rt[b] = np.c_[R, tvec.ravel()]
    X = np.full((ntr, 3), np.nan)
    has = np.zeros(ntr, bool)

    def tri_new():
        """Triangulate every untriangulated track seen by >= 2 registered frames (batched)."""
        reg = np.array([t for t in range(T) if np.isfinite(Rt[t, 0, 0])])
        seen = ~np.isnan(uv_of[:, reg, 0])
        cand = np.nonzero(~has & (seen.sum(1) >= 2))[0]
        if cand.size == 0:
            return
        s = seen[cand]
        first = reg[np.argmax(s, axis=1)]
        last = reg[len(reg) - 1 - np.argmax(s[:, ::-1], axis=1)]
        for t1, t2 in {(int(a), int(b)) for a, b in zip(first, last, strict=True)}:
            sel = cand[(first == t1) & (last == t2)]
            Xj = _triangulate(Km @ Rt[t1], Km @ Rt[t2], uv_of[sel, t1], uv_of[sel, t2])
            e1, z1 = _reproj(Km, Rt[t1], Xj, uv_of[sel, t1])
            e2, z2 = _reproj(Km, Rt[t2], Xj, uv_of[sel, t2])
            ok = (z1 > 0) & (z2 > 0) & (e1 < 4.0) & (e2 < 4.0) & np.all(np.isfinite(Xj), 1)
            X[sel[ok]] = Xj[ok]
            has[sel[ok]] = True

    tri_new()
    while True:
        todo = [t for t in range(T) if not np.isfinite(Rt[t, 0, 0])]
        if not todo:
            break
        counts = [int(np.sum(has & ~np.isnan(uv_of[:, t, 0]))) for t in todo]
        t = todo[int(np.argmax(counts))]
        sel = has & ~np.isnan(uv_of[:, t, 0])
        if sel.sum() < 12:
            break
        ok, rvec, tv, inl = cv2.solvePnPRansac(X[sel], uv_of[sel, t], Km, None,
                                               reprojectionError=3.0, iterationsCount=500)
        if not ok or inl is None or len(inl) < 12:
            break
        Rt[t] = np.c_[cv2.Rodrigues(rvec)[0], tv.ravel()]
        tri_new()
    if not np.all(np.isfinite(Rt[:, 0, 0])):
        return None, None, None
    # Re-express in frame 0 (world = central camera at t = 0).
    T0 = np.eye(4)
    T0[:3] = Rt[0]
    T0inv = np.linalg.inv(T0)
    Rt = np.einsum("tij,jk->tik", Rt, T0inv)
    X = X @ T0[:3, :3].T + T0[:3, 3]
    return Rt, X, has


def _camera_points(fk, pid_k, cfw_k, f, w, h, points_np, config, next_pid):
    """Tracks of a registered camera over its frames: extend known points, triangulate new.

    Args:
      fk: features of camera k per timestep; pid_k: per timestep ``[N_t]`` point ids (-1
        none), updated in place; cfw_k: ``[T, 3, 4]`` cam_k_from_world; f: focal.
      points_np: ``[P, 3]`` current points; next_pid: id of the first new point.

    Returns:
      ``(new_points [P_new, 3], obs (pid [O], t [O], uv [O, 2]))``. A new point needs
      ``config.min_new_point_views`` views.
    """
    T = len(fk)
    pairs = {(a, b): ft.match_pair(fk[a], fk[b], config.features)
             for a in range(T) for b in range(a + 1, T)}
    tracks = _tracks(fk, pairs, config.max_tracks)
    Km = _k_matrix(f, w, h)
    centres = np.stack([-R[:, :3].T @ R[:, 3] for R in cfw_k])
    new_pts, o_p, o_t, o_uv = [], [], [], []
    for tr in tracks:
        uvs = np.stack([fk[t].uv[i] for t, i in tr]).astype(np.float64)
        known = [pid_k[t][i] for t, i in tr if pid_k[t][i] >= 0]
        if known:
            pid = max(set(known), key=known.count)
            X = points_np[pid] if pid < len(points_np) else new_pts[pid - next_pid]
        else:
            if len(tr) < config.min_new_point_views:
                continue
            (t1, _), (t2, _) = tr[0], tr[-1]
            X = _triangulate(Km @ cfw_k[t1], Km @ cfw_k[t2], uvs[:1], uvs[-1:])[0]
            r1, r2 = X - centres[t1], X - centres[t2]
            cosang = r1 @ r2 / max(np.linalg.norm(r1) * np.linalg.norm(r2), 1e-12)
            if not np.isfinite(cosang) or cosang > np.cos(np.radians(1.0)):
                continue  # too little parallax for a reliable depth
            pid = None
        ok = []
        for (t, _i), u in zip(tr, uvs, strict=True):
            e, z = _reproj(Km, cfw_k[t], X[None], u[None])
            ok.append(z[0] > 0 and e[0] < 2.0)
        if pid is None:
            if not all(ok):
                continue
            pid = next_pid + len(new_pts)
            new_pts.append(X)
        for ((t, i), u), good in zip(zip(tr, uvs, strict=True), ok, strict=True):
            if good and pid_k[t][i] < 0:
                pid_k[t][i] = pid
                o_p.append(pid)
                o_t.append(t)
                o_uv.append(u)
    new = np.asarray(new_pts, np.float64).reshape(-1, 3)
    return new, (np.asarray(o_p, np.int64), np.asarray(o_t, np.int64),
                 np.asarray(o_uv, np.float32).reshape(-1, 2))


def _loop_pairs(tree, focal, cam_from_central, image_sizes, margin_deg=5.0):
    """Registered camera pairs that are not parent and child but whose fields of view
    overlap (angle between optical axes below the mean field of view minus a margin)."""
    K = len(focal)
    reg = [k for k in range(K) if tree.layer[k] >= 0]
    axis = {}
    for k in reg:
        R = np.asarray(jaxlie.SE3(jnp.asarray(cam_from_central[k])).rotation().as_matrix())
        axis[k] = R[2]  # camera k's optical axis in the central frame (row 3 of cam_from_central)
    out = []
    for a in reg:
        for b in reg:
            if b <= a or tree.parent[a] == b or tree.parent[b] == a:
                continue
            fov = [2 * np.degrees(np.arctan(image_sizes[c][0] / (2 * focal[c]))) for c in (a, b)]
            ang = np.degrees(np.arccos(np.clip(axis[a] @ axis[b], -1, 1)))
            if ang < 0.5 * (fov[0] + fov[1]) - margin_deg:
                out.append((a, b))
    return out


def _close_loops(feats, pid_of, rig_obs, tree, focal, cam_from_central, image_sizes, config,
                 diag):
    """Associate the keypoints of overlapping non-tree camera pairs with each other's points.

    For each pair from `_loop_pairs`, all frame pairs within ``cross_time_window`` are
    matched (verified); a keypoint without a point takes the other camera's point by
    majority vote (a new observation), and two different points matched to each other are
    merged (union-find). The joint BA's robust rejection handles the few wrong ones.

    Returns ``(rig_obs with point ids remapped and new observations, number of new links)``.
    """
    T = len(feats[0])
    pairs = _loop_pairs(tree, focal, cam_from_central, image_sizes)
    diag["loop_pairs"] = [list(p) for p in pairs]
    if not pairs:
        return rig_obs, 0
    parent: dict[int, int] = {}

    def find(x):
        root = x
        while parent.get(root, root) != root:
            root = parent[root]
        while parent.get(x, x) != root:
            parent[x], x = root, parent[x]
        return root

    new_obs = []
    n_merge = 0
    for a, b in pairs:
        votes = {a: {}, b: {}}  # cam -> (t, keypoint) -> {pid: count}
        for t in range(T):
            for t2 in range(T):
                if abs(t - t2) > config.cross_time_window:
                    continue
                pm = ft.match_pair(feats[a][t], feats[b][t2], config.features)
                if pm.num_verified == 0:
                    continue
                pa = pid_of[a][t][pm.idx[:, 0]]
                pb = pid_of[b][t2][pm.idx[:, 1]]
                for ia, ib, qa, qb in zip(pm.idx[:, 0], pm.idx[:, 1], pa, pb, strict=True):
                    if qb >= 0:
                        d = votes[a].setdefault((t, int(ia)), {})
                        d[int(qb)] = d.get(int(qb), 0) + 1
                    if qa >= 0:
                        d = votes[b].setdefault((t2, int(ib)), {})
                        d[int(qa)] = d.get(int(qa), 0) + 1
        for cam in (a, b):
            for (t, i), d in votes[cam].items():
                q = max(d, key=d.get)
                own = pid_of[cam][t][i]
                if own < 0:
                    pid_of[cam][t][i] = q
                    new_obs.append((q, cam, t, feats[cam][t].uv[i]))
                elif find(own) != find(q):
                    parent[find(own)] = find(q)
                    n_merge += 1
    if new_obs:
        rig_obs = rig_obs + [(np.asarray([o[0] for o in new_obs], np.int64),
                              np.asarray([o[1] for o in new_obs], np.int64),
                              np.asarray([o[2] for o in new_obs], np.int64),
                              np.asarray([o[3] for o in new_obs], np.float32).reshape(-1, 2))]
    # Remap merged point ids; keep one observation per (point, camera, timestep).
    op = np.concatenate([o[0] for o in rig_obs]).astype(np.int64)
    oc = np.concatenate([o[1] for o in rig_obs]).astype(np.int64)
    ot = np.concatenate([o[2] for o in rig_obs]).astype(np.int64)
    ou = np.concatenate([o[3] for o in rig_obs]).astype(np.float32)
    if parent:
        op = np.asarray([find(int(p)) for p in op], np.int64)
    key = (op * (len(feats) + 1) + oc) * (T + 1) + ot
    _, first = np.unique(key, return_index=True)
    first = np.sort(first)
    diag["loop_new_observations"] = len(new_obs)
    diag["loop_merged_points"] = n_merge
    return [(op[first], oc[first], ot[first], ou[first])], len(new_obs) + n_merge


def _cam_from_world_mats(cam_from_central: jaxlie.SE3, central_from_world: jaxlie.SE3):
    """``[T, 3, 4]`` float64 cam_from_world of one camera from its rig transform."""
    A = np.asarray(cam_from_central.as_matrix(), np.float64)
    out = []
    for row in np.asarray(central_from_world.wxyz_xyz):
        out.append((A @ np.asarray(jaxlie.SE3(jnp.asarray(row)).as_matrix(), np.float64))[:3])
    return np.stack(out)


def _se3_from_rt(Rt: np.ndarray) -> jaxlie.SE3:
    Rt = np.asarray(Rt, np.float32)
    flat = Rt.reshape(-1, 3, 4)
    so3 = jax.vmap(jaxlie.SO3.from_matrix)(jnp.asarray(flat[:, :, :3]))
    wxyz_xyz = jnp.concatenate([so3.wxyz, jnp.asarray(flat[:, :, 3])], -1)
    return jaxlie.SE3(wxyz_xyz.reshape(Rt.shape[:-2] + (7,)))


# ----------------------------------------------------------------------------- jitted steps


@functools.partial(jax.jit, static_argnames=("config",))
def _central_ba_candidates(cams, points, pt_idx, frame_idx, uv, mask, principal, num_frames,
                           config):
    """`ba.central_ba` vmapped over focal candidates; plus a truncated cost per candidate."""

    def one(c, p):
        c2, p2, info = ba.central_ba(c, p, pt_idx, frame_idx, uv, mask, principal,
                                     config=config, num_frames=num_frames)
        r, z = ba.central_residuals(c2, jnp.zeros((pt_idx.shape[0], 7)), p2[pt_idx],
                                    {"frame": frame_idx, "uv": uv, "principal": principal})
        e2 = jnp.sum(r**2, -1)
        tcost = jnp.sum(jnp.where(mask, jnp.where(z > 0, jnp.minimum(e2, 4.0), 4.0), 0.0))
        return c2, p2, info, tcost

    return jax.vmap(one)(cams, points)


@functools.partial(jax.jit, static_argnames=("num_hypotheses", "threshold_px", "min_inliers"))
def _pnp(key, points, uv, valid, principal, focal_grid, num_hypotheses, threshold_px,
         min_inliers):
    return ransac.pnp_ransac_batched(key, points, uv, valid, principal,
                                     num_hypotheses=num_hypotheses, threshold_px=threshold_px,
                                     min_inliers=min_inliers, focal_grid=focal_grid)


_mini_ba = jax.jit(ba.mini_ba)
_focal_std = jax.jit(ba.rig_focal_std, static_argnames=("central", "huber"))
_refit_points = jax.jit(ba.rig_refit_points, static_argnames=("central", "config"))
_rig_inliers = jax.jit(ba.rig_inliers, static_argnames=("central", "config"))


@functools.partial(jax.jit, static_argnames=("central", "config"))
def _rig_ba(cams, points, pt_idx, cam_idx, frame_idx, uv, mask, principal, num_frames,
           central, config):
    return ba.rig_ba(cams, points, pt_idx, cam_idx, frame_idx, uv, mask, principal,
                     central=central, config=config, num_frames=num_frames)


# ----------------------------------------------------------------------------- pipeline


def bootstrap(
    images: Sequence[Sequence[np.ndarray]],
    config: BootstrapConfig = BootstrapConfig(),
    names: Sequence[str] | None = None,
) -> BootstrapResult:
    """Bootstrap from images ``images[k][t]`` (camera k, timestep t; RGB or gray uint8).

    All cameras must provide the same number of timesteps; only the first
    ``config.n_init`` are used. Image size may differ between cameras.
    """
    t0 = time.perf_counter()
    nm = _names(len(images), names)
    imgs = [list(cam)[: config.n_init] for cam in images]
    feats = extract_all(imgs, config, nm)
    sizes = [(int(cam[0].shape[1]), int(cam[0].shape[0])) for cam in imgs]
    res = bootstrap_from_features(feats, sizes, config, nm,
                                  images=imgs if config.refine_observations else None)
    res.diagnostics["seconds_features"] = time.perf_counter() - t0 - res.diagnostics.get(
        "seconds_solve", 0.0)
    return res


def _cross_time_dist(feats, unreached, reached, config):
    """Match distance between cameras u and r where frame 0 alone shows no overlap: the
    smaller of their same-time matches pooled over the frames (`features.rigid_pair_distance`:
    a thin overlap strip) and the best single frame pair (t, t')."""
    k = len(feats)
    d = np.full((k, k), np.inf)
    T = len(feats[0])
    for u in unreached:
        for r in reached:
            best = ft.rigid_pair_distance(feats[u], feats[r], config.features)[0] if T > 1 \
                else np.inf
            for t in range(T):
                for t2 in range(T):
                    best = min(best, ft.match_pair(feats[u][t], feats[r][t2],
                                                   config.features).distance)
            d[u, r] = d[r, u] = best
    return d


def _camera_tree(feats, nm, config):
    k = len(feats)
    dist, _ = ft.match_distance_matrix([cam[0] for cam in feats], config.features)
    if k == 1:
        return rig_mod.build_tree(dist, names=nm), dist, set()
    overlap = np.isfinite(dist) & ~np.eye(k, dtype=bool)
    lonely = [i for i in range(k) if not overlap[i].any()]
    cross = set(lonely)
    if lonely:
        # A camera that overlaps nobody at t = 0 may overlap somebody across time.
        others = [i for i in range(k) if i not in lonely] or list(range(k))
        extra = _cross_time_dist(feats, lonely, others, config)
        dist = np.where(np.isfinite(dist), dist, extra)
    try:
        tree = rig_mod.build_tree(dist, names=nm, drop_unconnected=config.drop_unconnected)
    except rig_mod.RigError:
        # Unreached cameras (not lonely at t = 0, but outside the central component) also
        # get cross-time distances before giving up.
        central = rig_mod.central_camera(dist)
        reach = _reachable(dist, central)
        unreached = [i for i in range(k) if i not in reach]
        cross |= set(unreached)
        extra = _cross_time_dist(feats, unreached, reach, config)
        dist = np.where(np.isfinite(dist), dist, extra)
        tree = rig_mod.build_tree(dist, names=nm, drop_unconnected=config.drop_unconnected)
    return tree, dist, cross


def _reachable(dist, c):
    k = dist.shape[0]
    seen, todo = {c}, [c]
    while todo:
        i = todo.pop()
        for j in range(k):
            if j not in seen and np.isfinite(dist[i, j]):
                seen.add(j)
                todo.append(j)
    return sorted(seen)


def bootstrap_from_features(
    feats: Sequence[Sequence[ft.Features]],
    image_sizes: Sequence[tuple[int, int]],
    config: BootstrapConfig = BootstrapConfig(),
    names: Sequence[str] | None = None,
    images: Sequence[Sequence[np.ndarray]] | None = None,
) -> BootstrapResult:
    """Bootstrap from precomputed features ``feats[k][t]``.

    Args:
      feats: per camera k, per timestep t, `jaxrig.features.Features`.
      image_sizes: ``(width, height)`` per camera.
      config: `BootstrapConfig`.
      names: camera names for messages (default ``cam0..``).
      images: the images ``images[k][t]`` the features came from, for
        ``config.refine_observations`` (None: observations are not refined).

    Returns:
      `BootstrapResult`; ``status`` is `Status.NEED_MORE_FRAMES` when the central camera
      shows no parallax over the frames given.

    Raises:
      BootstrapError: too few keypoints / matches (names the camera and frames).
      jaxrig.rig.RigError: a camera overlaps no other (unless ``drop_unconnected``).
    """
    t_start = time.perf_counter()
    K = len(feats)
    nm = _names(K, names)
    feats = [list(cam)[: config.n_init] for cam in feats]
    T = min(len(cam) for cam in feats)
    if T < 2:
        return BootstrapResult(Status.NEED_MORE_FRAMES, None, None,
                               f"need at least 2 timesteps, got {T}")
    feats = [cam[:T] for cam in feats]
    _check_features(feats, nm, config)
    diag: dict = {}
    timing: dict = {}
    diag["timing"] = timing

    # 2. Central camera and tree.
    tree, dist, cross_time_cams = _camera_tree(feats, nm, config)
    m = tree.central
    diag["match_distance"] = dist.tolist()
    w, h = image_sizes[m]
    principal = jnp.array([w / 2.0, h / 2.0], jnp.float32)

    timing["tree"] = time.perf_counter() - t_start
    # 3. Central tracks.
    fm = feats[m]
    pairs = {(a, b): ft.match_pair(fm[a], fm[b], config.features)
             for a in range(T) for b in range(a + 1, T)}
    tracks = _tracks(fm, pairs, config.max_tracks)
    if len(tracks) < config.min_init_matches:
        counts = {f"{a}-{b}": p.num_verified for (a, b), p in pairs.items()}
        raise BootstrapError(
            f"central camera {nm[m]}: only {len(tracks)} tracks over frames 0..{T - 1} "
            f"(verified matches per frame pair: {counts}); need {config.min_init_matches}. "
            "Try more frames, slower motion, or lower features.min_matches."
        )

    # 4. Initialisation pair: largest parallax among pairs with enough matches.
    nmax = max(p.num_verified for p in pairs.values())
    need = max(config.min_init_matches, int(0.25 * nmax))
    elig = [(ab, p) for ab, p in pairs.items() if p.num_verified >= need and p.model is not None]
    par = {ab: _parallax(p, fm[ab[0]], fm[ab[1]]) for ab, p in elig}
    pair = max(par, key=lambda ab: par[ab][0])
    h_err, f_err = par[pair]
    diag["init_pair"] = list(pair)
    diag["init_parallax_px"] = h_err
    diag["init_epipolar_px"] = f_err
    if h_err < max(config.min_parallax_px, config.min_parallax_ratio * f_err):
        return BootstrapResult(
            Status.NEED_MORE_FRAMES, None, tree,
            f"central camera {nm[m]}: no parallax over frames 0..{T - 1} (best pair {pair}: "
            f"median homography transfer error {h_err:.2f} px vs epipolar error "
            f"{f_err:.2f} px); static, purely rotating or planar: wait for more frames", diag)

    def init_at(fracs):
        out = []
        for frac in fracs:
            f0 = frac * w
            Rt, X, has = _init_central(f0, pair, pairs[pair].model, tracks, fm, w, h)
            if Rt is not None and has.sum() >= config.min_init_matches:
                out.append((f0, Rt, X, has))
        return out

    inits = init_at(config.focal_candidates)
    tried = tuple(config.focal_candidates)
    if not inits and config.focal_fallback_steps > 0:
        # A field of view outside the candidates' reach: a finer grid over the PnP range.
        lo, hi = config.pnp_focal_range
        tried = tuple(float(x) for x in np.geomspace(lo, hi, config.focal_fallback_steps))
        inits = init_at(tried)
        diag["focal_fallback"] = True
    if not inits:
        raise BootstrapError(
            f"central camera {nm[m]}: could not register all frames 0..{T - 1} from the "
            f"initial pair {pair} at any focal guess {tuple(round(x, 3) for x in tried)} x "
            "width; try more frames or more features."
        )
    # Observations of all tracks (points without an initial triangulation are left out).
    has_any = np.any(np.stack([x[3] for x in inits]), axis=0)
    tr_ids = np.nonzero(has_any)[0]
    P = len(tr_ids)
    obs_p, obs_t, obs_uv = [], [], []
    for new_j, j in enumerate(tr_ids):
        for t, i in tracks[j]:
            obs_p.append(new_j)
            obs_t.append(t)
            obs_uv.append(fm[t].uv[i])
    n_obs = len(obs_p)
    # Capacity buckets shared by every window up to Tc frames (one compile per rig): the
    # frame axis padded to Tc (padding poses fixed), points to max_tracks (P <= it), the
    # observations sized for Tc frames.
    Tc = _frame_capacity(T, config)
    Pb = _bucket(max(P, config.max_tracks) if config.frame_capacity > 0 else P)
    Ob = _cap_bucket(n_obs, T, Tc)
    pt_idx = _pad(obs_p, Ob, np.int32)
    fr_idx = _pad(obs_t, Ob, np.int32)
    uv = _pad(np.reshape(obs_uv, (n_obs, 2)), Ob, np.float32)
    base_mask = _valid_mask(n_obs, Ob)
    cams_l, pts_l, masks = [], [], []
    for f0, Rt, X, has in inits:
        pts = np.zeros((Pb, 3), np.float32)
        Xs = X[tr_ids]
        ok = has[tr_ids]
        pts[:P][ok] = Xs[ok]
        cams_l.append(ba.CentralCams(jnp.log(jnp.float32(f0)), _se3_from_rt(Rt)))
        pts_l.append(pts)
        masks.append(ok)
    # Points not triangulated for one candidate: start them at the mean depth of the others.
    for c, (pts, ok) in enumerate(zip(pts_l, masks, strict=True)):
        if not ok.all():
            fill = np.median(pts[:P][ok], axis=0) if ok.any() else np.array([0, 0, 1.0])
            pts[:P][~ok] = fill
            pts_l[c] = pts
    n_cand = len(inits)
    if config.frame_capacity > 0:
        # Candidate axis padded to the number of guesses tried (copies of the first: same
        # cost, never strictly better, so the argmin is a real one).
        cams_l += [cams_l[0]] * (len(tried) - n_cand)
        pts_l += [pts_l[0]] * (len(tried) - n_cand)
    cams_l = [ba.CentralCams(c.log_focal, ba.pad_frames(c.cam_from_world, Tc)) for c in cams_l]
    cams_b = jax.tree.map(lambda *xs: jnp.stack(xs), *cams_l)
    pts_b = jnp.asarray(np.stack(pts_l))
    timing["central_init"] = time.perf_counter() - t_start
    tb = time.perf_counter()
    args = (jnp.asarray(pt_idx), jnp.asarray(fr_idx), jnp.asarray(uv), jnp.asarray(base_mask),
            principal)
    # Full BA for every focal candidate at once (vmapped); the lowest truncated cost wins.
    cams_s, pts_s, info_s, tcost = _central_ba_candidates(cams_b, pts_b, *args, jnp.int32(T),
                                                          config=config.ba)
    tcost = np.asarray(tcost)[:n_cand]
    best = int(np.argmin(tcost))
    cams_c = jax.tree.map(lambda a: a[best], cams_s)
    points = pts_s[best]
    info_c = jax.tree.map(lambda a: a[best], info_s)
    timing["central_ba"] = time.perf_counter() - tb
    diag["central_ba_shapes"] = {"points": Pb, "observations": Ob, "candidates": len(inits),
                                 "frames": Tc}
    diag["focal_candidates_px"] = [float(x[0]) for x in inits]
    diag["focal_candidates_result_px"] = np.exp(np.asarray(cams_s.log_focal))[:n_cand].tolist()
    diag["focal_candidates_cost"] = tcost.tolist()
    inl_central = np.asarray(info_c.inlier)
    diag["central_rmse_px"] = float(info_c.rmse_px)
    diag["central_focal_px"] = float(jnp.exp(cams_c.log_focal))
    central_from_world, points, _ = ba.normalize_scale(
        jaxlie.SE3(cams_c.cam_from_world.wxyz_xyz[:T]), points, config.target_step)
    cfw_pad = ba.pad_frames(central_from_world, Tc)
    # The mini BA only gathers central poses by frame: a padded axis costs it nothing and
    # lets the tries of a growing window (T <= 32) share its executable.
    cfw_mini = ba.pad_frames(central_from_world, max(Tc, _bucket(T, lo=32)))
    jit_shapes = diag["jit_shapes"] = {}

    # Point id of every (camera, frame, keypoint): central from its tracks.
    pid_of = [[np.full(len(feats[k][t]), -1, np.int64) for t in range(T)] for k in range(K)]
    for o in range(n_obs):
        if inl_central[o]:
            j = tracks[tr_ids[obs_p[o]]]
            t = obs_t[o]
            i = j[j[:, 0] == t][0, 1]
            pid_of[m][t][i] = obs_p[o]

    focal = np.full(K, float(w))  # placeholder for dropped cameras (no observations)
    focal[m] = float(jnp.exp(cams_c.log_focal))
    cam_from_central = [jaxlie.SE3.identity().wxyz_xyz for _ in range(K)]
    # Observations for the joint BA: (point, camera, frame, uv).
    rig_obs = [(np.asarray(obs_p)[inl_central[:n_obs]], np.full(int(inl_central[:n_obs].sum()), m),
                np.asarray(obs_t)[inl_central[:n_obs]], np.asarray(obs_uv)[inl_central[:n_obs]])]
    points_np = np.asarray(points, np.float64)[:P]
    per_cam = {}
    key = jax.random.PRNGKey(config.seed)
    max_layer = max(tree.layer)
    for layer in range(1, max_layer + 1):
        cams_layer = [k for k in tree.order if tree.layer[k] == layer]
        if not cams_layer:
            continue
        # 5a. 2D-3D correspondences against the parent's registered keypoints.
        tc = time.perf_counter()
        corr = {}
        for k in cams_layer:
            p = tree.parent[k]
            # The parent across time, and every other registered camera at nearby timesteps.
            others = [j for j in range(K) if 0 <= tree.layer[j] < layer and j != p
                      and config.match_all_registered]
            for t in range(T):
                votes: dict[int, dict[int, int]] = {}
                # Cameras that only overlap across time match their parent at every timestep.
                win = T if k in cross_time_cams else config.cross_time_window
                srcs = [(p, t2) for t2 in range(T) if abs(t - t2) <= win]
                srcs += [(j, t2) for j in others for t2 in range(max(0, t - 1), min(T, t + 2))]
                for p, t2 in srcs:
                    pm = ft.match_pair(feats[k][t], feats[p][t2], config.features)
                    if pm.num_verified == 0:
                        continue
                    pids = pid_of[p][t2][pm.idx[:, 1]]
                    for ik, pid in zip(pm.idx[:, 0], pids, strict=True):
                        if pid >= 0:
                            d = votes.setdefault(int(ik), {})
                            d[int(pid)] = d.get(int(pid), 0) + 1
                ks, ps, used = [], [], set()
                for ik, d in votes.items():
                    pid = max(d, key=d.get)
                    if pid not in used:
                        used.add(pid)
                        ks.append(ik)
                        ps.append(pid)
                corr[(k, t)] = (np.asarray(ks, np.int64), np.asarray(ps, np.int64))
        # 5b. Batched PnP. One pooled problem per camera: every timestep's 2D-3D pairs
        # with the points moved into the central camera's frame at that timestep
        # (``central_from_world[t] X``), so the unknown is ``cam_from_central`` itself (the
        # rig constraint) and a side camera's thin overlap strips add up over the N_init
        # frames. Optionally (``pnp_per_timestep``) also one problem per (camera, timestep)
        # in world coordinates, as the paper does. Among a camera's estimates the one with
        # the lowest truncated reprojection cost over all its timesteps (rig-constrained)
        # initialises the mini BA.
        cfw_mats = np.stack([np.asarray(jaxlie.SE3(r).as_matrix(), np.float64)
                             for r in np.asarray(central_from_world.wxyz_xyz)])
        pooled = {}
        for k in cams_layer:
            Xs, Us, Ts = [], [], []
            for t in range(T):
                ks, ps = corr[(k, t)]
                Xs.append(points_np[ps] @ cfw_mats[t, :3, :3].T + cfw_mats[t, :3, 3])
                Us.append(feats[k][t].uv[ks] if len(ks) else np.zeros((0, 2), np.float32))
                Ts.append(np.full(len(ks), t))
            pooled[k] = (np.concatenate(Xs).reshape(-1, 3), np.concatenate(Us).reshape(-1, 2),
                         np.concatenate(Ts))
        probs = [(k, None) for k in cams_layer]
        if config.pnp_per_timestep:
            probs += [(k, t) for k in cams_layer for t in range(T)]
        # 2D-3D correspondences do not grow with the window once the parent's points
        # saturate (max_tracks): a plain bucket with a coarse floor shared by the tries.
        N = _bucket(max(len(pooled[k][0]) for k in cams_layer), lo=2048)
        # Problem axis padded to its size at Tc frames (copies of problem 0, ignored).
        B = len(cams_layer) * (1 + Tc if config.pnp_per_timestep else 1)
        jit_shapes[f"pnp_layer{layer}"] = [B, N]
        Xb = np.zeros((B, N, 3), np.float32)
        Ub = np.zeros((B, N, 2), np.float32)
        Vb = np.zeros((B, N), bool)
        for b, (k, t) in enumerate(probs):
            if t is None:
                X_, U_ = pooled[k][0], pooled[k][1]
            else:
                ks, ps = corr[(k, t)]
                X_ = points_np[ps]
                U_ = feats[k][t].uv[ks] if len(ks) else np.zeros((0, 2))
            n = len(X_)
            Xb[b, :n] = X_
            Ub[b, :n] = U_
            Vb[b, :n] = True
        Xb[len(probs):], Ub[len(probs):], Vb[len(probs):] = Xb[0], Ub[0], Vb[0]
        principal_k = jnp.asarray(
            np.array([image_sizes[cams_layer[0]][0] / 2, image_sizes[cams_layer[0]][1] / 2],
                     np.float32))
        sizes_layer = {image_sizes[k] for k in cams_layer}
        if len(sizes_layer) > 1:
            raise BootstrapError(f"cameras {[nm[k] for k in cams_layer]} of one tree layer "
                                 "have different image sizes; not supported yet")
        wk = image_sizes[cams_layer[0]][0]
        grid = jnp.asarray(wk * np.geomspace(config.pnp_focal_range[0],
                                             config.pnp_focal_range[1],
                                             config.pnp_focal_steps), jnp.float32)
        key, sub = jax.random.split(key)
        tb = time.perf_counter()
        pnp = _pnp(sub, jnp.asarray(Xb), jnp.asarray(Ub), jnp.asarray(Vb), principal_k, grid,
                   num_hypotheses=config.pnp_hypotheses, threshold_px=config.pnp_threshold_px,
                   min_inliers=config.min_pnp_inliers)
        ninl = np.asarray(pnp.num_inliers)
        timing[f"pnp_layer{layer}"] = time.perf_counter() - tb
        timing[f"corr_layer{layer}"] = tb - tc
        okb = np.asarray(pnp.ok)
        pose_b = np.asarray(pnp.cam_from_world.wxyz_xyz)
        focal_b = np.asarray(pnp.focal)
        for k in cams_layer:
            bs_k = [b for b, q in enumerate(probs) if q[0] == k]
            good = [b for b in bs_k if okb[b]]
            if not good:
                raise BootstrapError(
                    f"camera {nm[k]}: could not be registered against "
                    f"{nm[tree.parent[k]]}'s 3D points over timesteps 0..{T - 1} (2D-3D "
                    f"correspondences per frame: {[len(corr[(k, t)][0]) for t in range(T)]}, "
                    f"PnP inliers {int(ninl[bs_k[0]])} of the pooled problem, need "
                    f"{config.min_pnp_inliers}); try more frames or a lower min_pnp_inliers."
                )
            Xp, Up, _ = pooled[k]
            cands = []
            for b in good:
                Tb = jaxlie.SE3(jnp.asarray(pose_b[b]))
                if probs[b][1] is not None:
                    Tb = Tb @ jaxlie.SE3(central_from_world.wxyz_xyz[probs[b][1]]).inverse()
                A = np.asarray(Tb.as_matrix(), np.float64)
                pc = Xp @ A[:3, :3].T + A[:3, 3]
                z = pc[:, 2]
                e2 = np.sum((focal_b[b] * pc[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None]
                             + (np.asarray(principal_k) - Up)) ** 2, 1)
                th2 = config.pnp_threshold_px ** 2
                cands.append((float(np.sum(np.where(z > 0, np.minimum(e2, th2), th2))), b, Tb))
            _, bstar, c_from_c = min(cands, key=lambda c: c[0])
            tstar = probs[bstar][1]
            # 5c. Mini BA over all timesteps.
            pts_o, fr_o, uv_o = [], [], []
            kp_o = []
            for t in range(T):
                ks, ps = corr[(k, t)]
                pts_o.append(ps)
                fr_o.append(np.full(len(ks), t))
                uv_o.append(feats[k][t].uv[ks] if len(ks) else np.zeros((0, 2), np.float32))
                kp_o.append(ks)
            ps_all = np.concatenate(pts_o)
            fr_all = np.concatenate(fr_o)
            uv_all = np.concatenate(uv_o)
            kp_all = np.concatenate(kp_o)
            n = len(ps_all)
            Nb = _bucket(n, lo=2048)
            jit_shapes[f"mini_ba_{nm[k]}"] = Nb
            Xo = _pad(points_np[ps_all], Nb, np.float32)
            Fo = _pad(fr_all, Nb, np.int32)
            Uo = _pad(np.reshape(uv_all, (n, 2)), Nb, np.float32)
            Mo = _valid_mask(n, Nb)
            pk = jnp.asarray(np.array([image_sizes[k][0] / 2, image_sizes[k][1] / 2],
                                      np.float32))
            tb = time.perf_counter()
            T_est, lf, rm, inl = _mini_ba(c_from_c, jnp.log(jnp.float32(focal_b[bstar])),
                                          cfw_mini, jnp.asarray(Xo), jnp.asarray(Fo),
                                          jnp.asarray(Uo), jnp.asarray(Mo), pk)
            inl = np.asarray(inl)[:n]
            timing[f"mini_ba_{nm[k]}"] = time.perf_counter() - tb
            focal[k] = float(jnp.exp(lf))
            cam_from_central[k] = T_est.wxyz_xyz
            per_cam[nm[k]] = {
                "t_star": "pooled" if tstar is None else int(tstar),
                "pnp_inliers": [int(ninl[b]) for b in bs_k],
                "pnp_focal": [float(focal_b[b]) for b in bs_k],
                "pnp_correspondences": [len(corr[(k, t)][0]) for t in range(T)],
                "mini_ba_rmse_px": float(rm),
                "mini_ba_inliers": int(inl.sum()),
            }
            for o in np.nonzero(inl)[0]:
                pid_of[k][fr_all[o]][kp_all[o]] = ps_all[o]
            rig_obs.append((ps_all[inl], np.full(int(inl.sum()), k), fr_all[inl], uv_all[inl]))
            # New points from camera k's own tracks (its children register against them).
            tb = time.perf_counter()
            cfw_k = _cam_from_world_mats(T_est, central_from_world)
            new, (op_k, ot_k, ou_k) = _camera_points(
                feats[k], pid_of[k], cfw_k, focal[k], image_sizes[k][0], image_sizes[k][1],
                points_np, config, len(points_np))
            points_np = np.concatenate([points_np, new])
            rig_obs.append((op_k, np.full(len(op_k), k), ot_k, ou_k))
            per_cam[nm[k]]["new_points"] = int(len(new))
            per_cam[nm[k]]["extended_observations"] = int(len(op_k))
            timing[f"points_{nm[k]}"] = time.perf_counter() - tb
    diag["cameras"] = per_cam
    # 5d. Close the loops the tree leaves open (a ring rig: the two cameras at the ends of
    # the two branches overlap each other but neither is the other's parent).
    if config.close_loops and K > 2:
        tb = time.perf_counter()
        rig_obs, n_loop = _close_loops(feats, pid_of, rig_obs, tree, focal, cam_from_central,
                                       image_sizes, config, diag)
        timing["close_loops"] = time.perf_counter() - tb
    P = len(points_np)
    Pb = _cap_bucket(P, T, Tc)
    points = jnp.asarray(np.concatenate([points_np, np.zeros((Pb - P, 3))]), jnp.float32)

    rig_cams = ba.RigCams(jnp.log(jnp.asarray(focal, jnp.float32)),
                          jaxlie.SE3(jnp.stack(cam_from_central)), cfw_pad)
    op = np.concatenate([o[0] for o in rig_obs]).astype(np.int32)
    oc = np.concatenate([o[1] for o in rig_obs]).astype(np.int32)
    ot = np.concatenate([o[2] for o in rig_obs]).astype(np.int32)
    ou = np.concatenate([o[3] for o in rig_obs]).astype(np.float32)
    ou_raw = None
    if config.refine_observations and images is not None:
        tb = time.perf_counter()
        ou_raw = ou
        gray = {(k, t): ft._to_gray(images[k][t]).astype(np.float32)
                for k in range(K) for t in range(T)}
        ou, refined = ft.refine_to_anchor(gray, op, oc, ot, ou)
        diag["refined_observations"] = int(refined.sum())
        timing["refine_observations"] = time.perf_counter() - tb
    n = len(op)
    Nb = _cap_bucket(n, T, Tc)
    jit_shapes["rig_ba"] = {"points": Pb, "observations": Nb, "frames": Tc}

    def pad(a, fill=0):
        out = np.full((Nb,) + a.shape[1:], fill, a.dtype)
        out[:n] = a
        return out

    mask = pad(np.ones(n, bool), False)
    principal_all = principal
    if len({tuple(s) for s in image_sizes}) > 1:
        warnings.warn("cameras differ in image size: the joint BA uses the central camera's "
                      "principal point for all; skipping it", stacklevel=2)
        do_joint = False
    else:
        do_joint = config.joint_ba and K > 1
    tb = time.perf_counter()
    if do_joint:
        rig_cams, points, info = _rig_ba(rig_cams, points, jnp.asarray(pad(op)),
                                         jnp.asarray(pad(oc)), jnp.asarray(pad(ot)),
                                         jnp.asarray(pad(ou)), jnp.asarray(mask), principal_all,
                                         jnp.int32(T), central=m, config=config.rig_ba)
        inl_all = np.asarray(info.inlier)[:n]
        timing["rig_ba"] = time.perf_counter() - tb
        tb = time.perf_counter()
        std_mask = info.inlier
        if config.std_reject_px > config.rig_ba.min_reject_px:
            # the BA's rejection rule at its solution, with the looser floor
            std_mask = _rig_inliers(
                rig_cams, points, jnp.asarray(pad(op)), jnp.asarray(pad(oc)),
                jnp.asarray(pad(ot)), jnp.asarray(pad(ou)), jnp.asarray(mask), principal_all,
                central=m, config=dataclasses.replace(config.rig_ba,
                                                      min_reject_px=config.std_reject_px),
                num_frames=jnp.int32(T))
        fstd = np.asarray(_focal_std(rig_cams, points, jnp.asarray(pad(op)), jnp.asarray(pad(oc)),
                                     jnp.asarray(pad(ot)), jnp.asarray(pad(ou)), std_mask,
                                     principal_all, central=m, num_frames=jnp.int32(T)))
        timing["focal_std"] = time.perf_counter() - tb
        diag["focal_std_rel"] = [float(x) for x in fstd]
        if ou_raw is not None:
            # The cameras come from the refined observations; the points go back to the raw
            # keypoints, the positions later stages (the tracker's matching) measure.
            tb = time.perf_counter()
            points = _refit_points(rig_cams, points, jnp.asarray(pad(op)), jnp.asarray(pad(oc)),
                                   jnp.asarray(pad(ot)), jnp.asarray(pad(ou_raw)), info.inlier,
                                   principal_all, central=m, config=config.rig_ba,
                                   num_frames=jnp.int32(T))
            timing["refit_points"] = time.perf_counter() - tb
            ou = ou_raw  # the reported reprojection errors are against the raw keypoints
    else:
        inl_all = np.ones(n, bool)
        fstd = None
    # Scale gauge again (the joint BA may drift in scale within its damping).
    rig_cams = ba.RigCams(rig_cams.log_focal, rig_cams.cam_from_central,
                          jaxlie.SE3(rig_cams.central_from_world.wxyz_xyz[:T]))
    cfw, points, s = ba.normalize_scale(rig_cams.central_from_world, points, config.target_step)
    cfc = rig_cams.cam_from_central.wxyz_xyz
    cfc = jnp.concatenate([cfc[:, :4], cfc[:, 4:] * s], -1)
    focal_out = jnp.exp(rig_cams.log_focal)
    if tree.dropped:
        focal_out = focal_out.at[jnp.asarray(tree.dropped)].set(jnp.nan)
        diag["dropped"] = [nm[k] for k in tree.dropped]
    # Final reprojection errors per camera.
    r, z = ba.rig_residuals(
        ba.RigCams(rig_cams.log_focal, jaxlie.SE3(cfc), cfw),
        jnp.zeros((Nb, 13)), points[jnp.asarray(pad(op))],
        {"cam": jnp.asarray(pad(oc)), "frame": jnp.asarray(pad(ot)), "uv": jnp.asarray(pad(ou)),
         "principal": principal_all})
    e = np.linalg.norm(np.asarray(r), axis=1)[:n]
    keep = inl_all & (np.asarray(z)[:n] > 0)
    rmse = float(np.sqrt(np.mean(e[keep] ** 2))) if keep.any() else float("nan")
    diag["reproj_rmse_px_per_camera"] = {
        nm[k]: float(np.sqrt(np.mean(e[keep & (oc == k)] ** 2))) if (keep & (oc == k)).any()
        else float("nan") for k in range(K)}
    Pn = int(P)
    point_cams = np.zeros((K, Pb), bool)
    point_cams[oc[keep], op[keep]] = True
    sizes = np.asarray([[s_[0] / 2, s_[1] / 2] for s_ in image_sizes], np.float32)
    rig_state = rig_mod.Rig(jaxlie.SE3(cfc), focal_out, jnp.asarray(sizes), m, tree.parent)
    state = BootstrapState(rig_state, cfw, points[:Pn], jnp.asarray(point_cams[:, :Pn]),
                           jnp.float32(rmse))
    diag["num_points"] = int(point_cams[:, :Pn].any(0).sum())
    diag["num_observations"] = int(keep.sum())
    diag["seconds_solve"] = time.perf_counter() - t_start
    weak = [] if fstd is None else undetermined_focals(fstd, tree.dropped,
                                                       config.max_focal_std)
    if weak:
        return BootstrapResult(
            Status.NEED_MORE_FRAMES, None, tree,
            f"focal length of {', '.join(nm[k] for k in weak)} not determined by frames "
            f"0..{T - 1} (standard deviation {', '.join(f'{100 * fstd[k]:.2f} %' for k in weak)}"
            f" > {100 * config.max_focal_std:.2f} %): too little rotation / overlap; wait for "
            "more frames", diag)
    return BootstrapResult(Status.OK, state, tree, "", diag)


def undetermined_focals(focal_std, dropped, max_focal_std: float | None) -> list[int]:
    """Indices of the cameras (not in ``dropped``) whose relative focal standard deviation
    ``focal_std [K]`` is above ``max_focal_std`` (None: no gate, none)."""
    if max_focal_std is None:
        return []
    return [k for k, sd in enumerate(focal_std) if k not in dropped and sd > max_focal_std]


def undetermined_cameras(res: BootstrapResult, names: Sequence[str],
                         max_focal_std: float | None) -> list[int]:
    """`undetermined_focals` of a result: its ``focal_std_rel`` against ``max_focal_std``,
    the cameras it dropped (``diagnostics["dropped"]``, by name in ``names``) left out."""
    dropped = {list(names).index(d) for d in res.diagnostics.get("dropped", ())}
    return undetermined_focals(res.diagnostics.get("focal_std_rel", ()), dropped,
                               max_focal_std)


def bootstrap_growing(
    images: Sequence[Sequence[np.ndarray]],
    config: BootstrapConfig = BootstrapConfig(),
    names: Sequence[str] | None = None,
    step: int | None = None,
    last_try_focal_factor: float | None = None,
) -> BootstrapResult:
    """`bootstrap` that waits for more frames: ``config.n_init`` frames first, then
    ``step`` (default ``n_init // 2``) more each time the result is `Status.NEED_MORE_FRAMES`
    (no parallax, or a focal length the frames do not determine), until ``images`` runs out.

    ``last_try_focal_factor``: on the attempt that uses the last frames, the focal gate
    ``max_focal_std`` is this many times looser, as the pipeline's last try
    (`jaxrig.pipeline.PipelineConfig.last_try_focal_factor`); a result that passes only
    the looser gate says so in ``diagnostics["loose_focal_gate"]`` (the cameras and their
    standard deviations). None: the same gate throughout.

    The result's state covers the frames of the successful attempt (``diagnostics
    ["num_frames"]``); with the frames exhausted the last NEED_MORE_FRAMES result is returned.
    """
    total = min(len(cam) for cam in images)
    step = max(1, step or config.n_init // 2)
    n = config.n_init
    tried = []
    while True:
        cfg = dataclasses.replace(config, n_init=min(n, total))
        last = (n >= total and last_try_focal_factor is not None
                and config.max_focal_std is not None)
        if last:
            cfg = dataclasses.replace(cfg, max_focal_std=config.max_focal_std
                                      * last_try_focal_factor)
        res = bootstrap(images, cfg, names)
        if last and res.status == Status.OK:
            nm = _names(len(images), names)
            std = res.diagnostics.get("focal_std_rel", ())
            loose = undetermined_cameras(res, nm, config.max_focal_std)
            if loose:
                res.diagnostics["loose_focal_gate"] = {nm[k]: float(std[k]) for k in loose}
        tried.append(min(n, total))
        res.diagnostics["num_frames"] = min(n, total)
        res.diagnostics["frames_tried"] = list(tried)
        if res.status == Status.OK or n >= total:
            return res
        n += step


# ----------------------------------------------------------------------------- evaluation


def world_from_central_matrices(state: BootstrapState) -> np.ndarray:
    """``[T, 4, 4]`` float64 ``world_from_cam`` of the central camera (host)."""
    cfw = np.asarray(state.central_from_world.wxyz_xyz, np.float64)
    out = []
    for row in cfw:
        M = np.asarray(jaxlie.SE3(jnp.asarray(row, jnp.float32)).as_matrix(), np.float64)
        out.append(np.linalg.inv(M))
    return np.stack(out)


def _umeyama(a: np.ndarray, b: np.ndarray):
    """Similarity ``b ≈ s R a + t`` (least squares) for points ``[N, 3]``."""
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / max(np.sum(A**2), 1e-300)
    return s, R, mb - s * R @ ma


def rig_errors(state: BootstrapState, gt_world_from_cam: np.ndarray, gt_focal) -> dict:
    """Errors of a bootstrap against ground truth, as issue 4 defines them.

    Args:
      state: the `BootstrapState`.
      gt_world_from_cam: ``[K, T, 4, 4]`` true ``world_from_cam`` per camera and timestep.
      gt_focal: ``[K]`` true focal lengths (pixels).

    Returns:
      dict with ``focal_rel_err [K]``, ``rot_err_deg [K]`` (of ``cam_from_central``),
      ``centre_err_rel [K]`` (max over timesteps of camera k's centre error after Sim(3)
      alignment of the central trajectory, divided by the central path length) and
      ``central_ate_rel`` (RMS central-centre error / path length).
    """
    gt = np.asarray(gt_world_from_cam, np.float64)
    m = state.rig.central
    K = gt.shape[0]
    wfc = world_from_central_matrices(state)
    T = wfc.shape[0]
    f = np.asarray(state.rig.focal, np.float64)
    f_err = np.abs(f - np.asarray(gt_focal)) / np.asarray(gt_focal)
    s, R, tr = _umeyama(wfc[:, :3, 3], gt[m, :T, :3, 3])
    path = float(np.sum(np.linalg.norm(np.diff(gt[m, :T, :3, 3], axis=0), axis=1)))
    rot_err, c_err = [], []
    for k in range(K):
        ck = np.asarray(jaxlie.SE3(state.rig.cam_from_central.wxyz_xyz[k]).as_matrix(),
                        np.float64)
        gt_rel = np.linalg.inv(gt[k, 0]) @ gt[m, 0]
        Rd = ck[:3, :3].T @ gt_rel[:3, :3]
        # Angle from the skew part and the trace together: accurate for small angles too.
        s_ = np.linalg.norm([Rd[2, 1] - Rd[1, 2], Rd[0, 2] - Rd[2, 0], Rd[1, 0] - Rd[0, 1]])
        rot_err.append(np.degrees(np.arctan2(0.5 * s_, 0.5 * (np.trace(Rd) - 1))))
        errs = []
        for t in range(T):
            c_est = (wfc[t] @ np.linalg.inv(ck))[:3, 3]
            errs.append(np.linalg.norm(s * R @ c_est + tr - gt[k, t, :3, 3]))
        c_err.append(max(errs) / path)
    ce = wfc[:, :3, 3] @ (s * R).T + tr
    ate = float(np.sqrt(np.mean(np.sum((ce - gt[m, :T, :3, 3]) ** 2, 1)))) / path
    return {"focal_rel_err": f_err, "rot_err_deg": np.asarray(rot_err),
            "centre_err_rel": np.asarray(c_err), "central_ate_rel": ate}
