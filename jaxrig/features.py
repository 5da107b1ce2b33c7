"""Host-side feature extraction and matching (OpenCV), and the pairwise match distance.

One small interface so a learned extractor can be added later:

* `extract(image, config) -> Features` — keypoints in jaxrig pixel coordinates (pixel
  centres at +0.5: OpenCV's keypoint coordinates have centres at integers, so ``+0.5`` is
  added here, at the boundary) and descriptors (SIFT: float32 ``[N, 128]`` normalised to unit
  L2 norm; ORB: uint8 ``[N, 32]``).
* `match(a, b, config) -> [M, 2]` — mutual nearest neighbours that also pass Lowe's ratio
  test (in both directions).
* `verify(...)` — geometric verification with USAC (MAGSAC++): the fundamental matrix
  when the focal length is unknown, the essential matrix when intrinsics are given.
* `match_pair(a, b, config) -> PairMatch` — all three, plus the *match distance*.
* `rigid_pair_distance(frames_a, frames_b, config)` — the match distance of two rigidly
  mounted, synchronized cameras from their same-time matches pooled over timesteps and
  verified with one fundamental matrix (for overlaps too thin to pass in one frame).

Match distance (the paper's "pixel-wise feature distance" between two images)::

    d(a, b) = mean_desc_dist(verified matches) + (1 - n_verified / min(n_a, n_b))

where ``mean_desc_dist`` is the mean descriptor distance of the verified matches (SIFT:
L2 distance between unit descriptors, in [0, 2]; ORB: Hamming distance / 256, in [0, 1])
and the second term is the fraction of the smaller keypoint set that found no verified
partner (0 = complete overlap). ``d = inf`` when fewer than ``min_matches`` matches
survive verification (no usable overlap). Small = similar, overlapping views.

SIFT localisation (``sift_upscale``): OpenCV's SIFT doubles the image before its first
octave and, by default, reports the keypoints of the doubled image at half their index, so
every keypoint lands a quarter pixel right of and below its blob (measured on blobs at
known centres); to the BA that is a principal point 0.25 px off in every camera.
``"opencv"`` (the default) keeps those keypoints as they are; ``"corrected"`` takes the
shift off (the same keypoints, unbiased); ``"precise"`` uses OpenCV's exact upscale
(unbiased, ~10 % fewer keypoints). The default stays ``"opencv"`` on measurement: on 9
synthetic rigs (320x240, bootstrap n_init 8) the correction moved the focal errors only
within their seed-to-seed spread (front3 max 0.49/0.92/0.77 % -> 0.79/0.69/0.37 %,
helmet5 seed 2 0.96 -> 2.3 %), so this bias is not what limits the focal length, and it
flipped a marginal relocalisation (160x120, after two black timesteps and a 12-degree bad
prediction, `tests/test_tracking.py`) from found to lost.

All of this is NumPy/OpenCV on the host; nothing here is traced by JAX.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

__all__ = [
    "FeatureConfig",
    "FeatureError",
    "Features",
    "PairMatch",
    "extract",
    "match",
    "match_distance_matrix",
    "match_pair",
    "refine_to_anchor",
    "rigid_pair_distance",
    "verify",
]


class FeatureError(ValueError):
    """Feature extraction or matching failed on an input (message names camera/frame)."""


# OpenCV's default SIFT upscale resamples pixel centres correctly but reports the keypoints
# of the doubled image at half their index: every keypoint, at every octave, lands a
# quarter pixel right of and below the blob (measured on blobs at known centres: +0.2518,
# +0.2501 px; `tests/test_features.py`).
_SIFT_UPSCALE_SHIFT = 0.25


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Settings of extraction, matching and verification.

    Attributes:
      method: ``"sift"`` (default) or ``"orb"``.
      max_features: keypoints kept per image (strongest first).
      ratio: Lowe ratio test threshold (best / second best distance).
      mutual: keep only mutual nearest neighbours.
      ransac_px: USAC inlier threshold (pixels, Sampson/epipolar distance).
      confidence: USAC confidence.
      max_iters: USAC iterations.
      min_matches: fewer verified matches than this → no overlap (distance inf).
      contrast_threshold: SIFT contrast threshold (lower finds more on weak texture).
      sift_upscale: ``"opencv"``, ``"corrected"`` or ``"precise"`` (module docstring).
    """

    method: str = "sift"
    max_features: int = 2000
    ratio: float = 0.8
    mutual: bool = True
    ransac_px: float = 1.0
    confidence: float = 0.999
    max_iters: int = 2000
    min_matches: int = 30
    contrast_threshold: float = 0.02
    sift_upscale: str = "opencv"


@dataclasses.dataclass(frozen=True)
class Features:
    """Keypoints and descriptors of one image (host arrays).

    Attributes:
      uv: ``[N, 2]`` float32 keypoint positions, jaxrig pixel coordinates (centres +0.5).
      desc: ``[N, D]`` descriptors (float32 unit-norm for SIFT, uint8 for ORB).
      method: extractor name.
      image_size: ``(width, height)``.
    """

    uv: np.ndarray
    desc: np.ndarray
    method: str
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.uv.shape[0])


@dataclasses.dataclass(frozen=True)
class PairMatch:
    """Verified matches between two images.

    Attributes:
      idx: ``[M, 2]`` int32 indices into (a, b) keypoints, verified inliers only.
      num_putative: matches before geometric verification.
      model: ``[3, 3]`` fundamental (or essential) matrix in jaxrig pixel coordinates,
        or ``None`` when verification failed.
      distance: the match distance (see module docstring); ``inf`` below ``min_matches``.
      desc_dist: mean descriptor distance of the verified matches (``nan`` if none).
    """

    idx: np.ndarray
    num_putative: int
    model: np.ndarray | None
    distance: float
    desc_dist: float

    @property
    def num_verified(self) -> int:
        return int(self.idx.shape[0])


def _to_gray(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = np.clip(img * (255.0 if img.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if img.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    return img


def extract(image: np.ndarray, config: FeatureConfig = FeatureConfig()) -> Features:
    """Detect keypoints and compute descriptors on one image.

    Args:
      image: ``[H, W]`` or ``[H, W, 3]`` (RGB) uint8, or float in [0, 1].
      config: `FeatureConfig`.

    Returns:
      `Features` (possibly empty: callers decide whether that is an error).
    """
    gray = _to_gray(image)
    h, w = gray.shape[:2]
    if config.method == "sift":
        if config.sift_upscale not in ("opencv", "corrected", "precise"):
            raise ValueError(f"unknown sift_upscale {config.sift_upscale!r} "
                             "(use 'opencv', 'corrected' or 'precise')")
        det = cv2.SIFT_create(nfeatures=config.max_features,
                              contrastThreshold=config.contrast_threshold,
                              enable_precise_upscale=config.sift_upscale == "precise")
    elif config.method == "orb":
        det = cv2.ORB_create(nfeatures=config.max_features, fastThreshold=10, edgeThreshold=15,
                             patchSize=15)
    else:
        raise ValueError(f"unknown feature method {config.method!r} (use 'sift' or 'orb')")
    kps, desc = det.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        d = 128 if config.method == "sift" else 32
        dt = np.float32 if config.method == "sift" else np.uint8
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, d), dt), config.method, (w, h))
    order = np.argsort([-k.response for k in kps], kind="stable")[: config.max_features]
    uv = np.array([kps[i].pt for i in order], np.float32) + 0.5
    if config.method == "sift" and config.sift_upscale == "corrected":
        uv -= _SIFT_UPSCALE_SHIFT
    desc = desc[order]
    if config.method == "sift":
        desc = desc.astype(np.float32)
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    return Features(uv, desc, config.method, (w, h))


def _norm(method: str) -> int:
    return cv2.NORM_L2 if method == "sift" else cv2.NORM_HAMMING


def _knn2(d1: np.ndarray, d2: np.ndarray, norm: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best index, best distance, second-best distance for every row of d1."""
    bf = cv2.BFMatcher(norm)
    knn = bf.knnMatch(d1, d2, k=2)
    n = len(knn)
    best = np.full(n, -1, np.int64)
    d_best = np.full(n, np.inf, np.float32)
    d_second = np.full(n, np.inf, np.float32)
    for i, m in enumerate(knn):
        if len(m) >= 1:
            best[i], d_best[i] = m[0].trainIdx, m[0].distance
        if len(m) >= 2:
            d_second[i] = m[1].distance
    return best, d_best, d_second


def _knn2_unit(d1: np.ndarray, d2: np.ndarray):
    """`_knn2` both ways for unit-norm float descriptors from one matrix product.

    ``|a - b|² = 2 - 2 a·b``: the best and second best of each row and each column of the
    similarity matrix give both directions' nearest neighbours (what ``cv2.BFMatcher``
    with ``NORM_L2`` returns, up to float rounding), at one GEMM instead of two brute-force
    searches. The product is OpenCV's (``cv2.gemm``): NumPy's multithreaded BLAS took 8-16 ms
    instead of 0.3-0.5 ms for 450 x 450 descriptors at load 6 (thread contention on the
    shared 2 cores), cv2's brute-force search 10 ms.
    """
    s = cv2.gemm(np.ascontiguousarray(d1, np.float32), np.ascontiguousarray(d2, np.float32),
                 1.0, None, 0.0, flags=cv2.GEMM_2_T)

    def top2(m):
        i = np.argmax(m, axis=1)
        r = np.arange(m.shape[0])
        b1 = m[r, i].copy()
        m[r, i] = -np.inf
        b2 = np.max(m, axis=1)
        m[r, i] = b1
        to_d = lambda x: np.sqrt(np.maximum(2.0 - 2.0 * x, 0.0)).astype(np.float32)
        return i.astype(np.int64), to_d(b1), to_d(b2)

    fwd = top2(s)
    st = np.ascontiguousarray(s.T)
    return fwd, top2(st)


def match(a: Features, b: Features, config: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """Putative matches: mutual nearest neighbours passing the ratio test both ways.

    Returns:
      ``[M, 2]`` int32 indices into ``(a, b)``.
    """
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int32)
    norm = _norm(a.method)
    if a.method == "sift":
        (ab, dab, dab2), (ba_u, dba_u, dba2_u) = _knn2_unit(a.desc, b.desc)
    else:
        ab, dab, dab2 = _knn2(a.desc, b.desc, norm)
    keep = dab < config.ratio * dab2
    if config.mutual:
        if a.method == "sift":
            ba_, dba, dba2 = ba_u, dba_u, dba2_u
        else:
            ba_, dba, dba2 = _knn2(b.desc, a.desc, norm)
        ok_b = dba < config.ratio * dba2
        ia = np.nonzero(keep)[0]
        back = ba_[ab[ia]]
        mutual = (back == ia) & ok_b[ab[ia]]
        ia = ia[mutual]
    else:
        ia = np.nonzero(keep)[0]
    return np.stack([ia, ab[ia]], -1).astype(np.int32)


def verify(
    uv_a: np.ndarray,
    uv_b: np.ndarray,
    config: FeatureConfig = FeatureConfig(),
    intrinsics: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Geometric verification of putative correspondences with USAC MAGSAC++.

    Args:
      uv_a, uv_b: ``[M, 2]`` matched pixels (jaxrig coordinates).
      intrinsics: ``(fx, fy, cx, cy)`` shared by both images, or ``None`` (unknown focal:
        fundamental matrix). The essential-matrix path needs ``fx == fy``.

    Returns:
      ``(inlier [M] bool, model [3, 3] or None)``.
    """
    m = uv_a.shape[0]
    if m < 8:
        return np.zeros(m, bool), None
    p1 = np.ascontiguousarray(uv_a, np.float64)
    p2 = np.ascontiguousarray(uv_b, np.float64)
    try:
        if intrinsics is None:
            F, mask = cv2.findFundamentalMat(p1, p2, cv2.USAC_MAGSAC, config.ransac_px,
                                             config.confidence, config.max_iters)
        else:
            fx, _, cx, cy = (float(v) for v in intrinsics)
            F, mask = cv2.findEssentialMat(p1, p2, fx, (cx, cy), cv2.USAC_MAGSAC,
                                           config.confidence, config.ransac_px)
    except cv2.error:
        # USAC asserts on some degenerate inputs (e.g. all points on a line): no model.
        return np.zeros(m, bool), None
    if F is None or mask is None or F.shape[0] < 3:
        return np.zeros(m, bool), None
    return mask.ravel().astype(bool), F[:3].astype(np.float64)


def _desc_dist(a: Features, b: Features, idx: np.ndarray) -> np.ndarray:
    if a.method == "sift":
        return np.linalg.norm(a.desc[idx[:, 0]] - b.desc[idx[:, 1]], axis=1)
    x = np.bitwise_xor(a.desc[idx[:, 0]], b.desc[idx[:, 1]])
    return np.unpackbits(x, axis=1).sum(1) / (8.0 * a.desc.shape[1])


def match_pair(
    a: Features,
    b: Features,
    config: FeatureConfig = FeatureConfig(),
    intrinsics: np.ndarray | None = None,
) -> PairMatch:
    """Match, verify and score one image pair; see the module docstring for ``distance``."""
    if a.method != b.method:
        raise ValueError(f"cannot match {a.method} features against {b.method} features")
    put = match(a, b, config)
    inl, model = verify(a.uv[put[:, 0]], b.uv[put[:, 1]], config, intrinsics)
    idx = put[inl]
    if idx.shape[0] == 0:
        return PairMatch(idx, int(put.shape[0]), model, float("inf"), float("nan"))
    dd = float(np.mean(_desc_dist(a, b, idx)))
    if idx.shape[0] < config.min_matches:
        dist = float("inf")
    else:
        dist = dd + (1.0 - idx.shape[0] / max(min(len(a), len(b)), 1))
    return PairMatch(idx, int(put.shape[0]), model, dist, dd)


def rigid_pair_distance(
    frames_a: list[Features],
    frames_b: list[Features],
    config: FeatureConfig = FeatureConfig(),
    min_inlier_ratio: float = 0.5,
) -> tuple[float, int]:
    """Match distance of two rigidly mounted, synchronized cameras over T timesteps.

    The putative matches of every same-time pair ``(frames_a[t], frames_b[t])`` are pooled
    and verified together with one fundamental matrix: the two cameras' relative pose and
    intrinsics are the same at every timestep, so true matches of all timesteps share one
    epipolar geometry. A thin overlap strip (a ring rig's neighbours: ~15-30 matches per
    frame) then reaches ``min_matches`` on the evidence of several frames. The distance is
    the module's formula over the pool: mean descriptor distance of the verified matches +
    ``1 - n_verified / sum_t min(n_a[t], n_b[t])``; ``inf`` below ``min_matches`` or when
    fewer than ``min_inlier_ratio`` of the pooled putative matches verify. The ratio test
    matters because a large pool of wrong matches (repeated facade textures) leaves a few
    dozen that fit *some* fundamental matrix: on the synthetic helmet5 street (8 frames) the
    true neighbour pairs verified 159-485 matches at ratios 0.79-0.91, the non-overlapping
    pairs 18-37 at 0.25-0.38.

    Args:
      frames_a, frames_b: ``[T]`` features of the two cameras at the same timesteps.
      min_inlier_ratio: fraction of the pooled putative matches that must verify.

    Returns:
      ``(distance, n_verified)``.
    """
    if len(frames_a) != len(frames_b):
        raise ValueError(f"rigid_pair_distance needs the same timesteps for both cameras "
                         f"({len(frames_a)} vs {len(frames_b)})")
    uv_a, uv_b, dd, denom = [], [], [], 0
    for a, b in zip(frames_a, frames_b, strict=True):
        if a.method != b.method:
            raise ValueError(f"cannot match {a.method} features against {b.method} features")
        put = match(a, b, config)
        uv_a.append(a.uv[put[:, 0]])
        uv_b.append(b.uv[put[:, 1]])
        dd.append(_desc_dist(a, b, put))
        denom += min(len(a), len(b))
    if not uv_a:
        return float("inf"), 0
    inl, _ = verify(np.concatenate(uv_a), np.concatenate(uv_b), config)
    n = int(inl.sum())
    if n < config.min_matches or n < min_inlier_ratio * inl.shape[0]:
        return float("inf"), n
    return float(np.mean(np.concatenate(dd)[inl])) + (1.0 - n / max(denom, 1)), n


def match_distance_matrix(
    feats: list[Features], config: FeatureConfig = FeatureConfig()
) -> tuple[np.ndarray, dict[tuple[int, int], PairMatch]]:
    """Symmetric pairwise match distances ``[K, K]`` (0 on the diagonal) and the matches.

    Returns:
      ``(dist [K, K] float64, {(i, j): PairMatch for i < j})``.
    """
    k = len(feats)
    dist = np.zeros((k, k))
    pairs = {}
    for i in range(k):
        for j in range(i + 1, k):
            pm = match_pair(feats[i], feats[j], config)
            pairs[(i, j)] = pm
            dist[i, j] = dist[j, i] = pm.distance
    return dist, pairs


def refine_to_anchor(
    gray: dict,
    point: np.ndarray,
    cam: np.ndarray,
    frame: np.ndarray,
    uv: np.ndarray,
    radius: int = 8,
    max_shift_px: float = 1.5,
    min_corr: float = 0.8,
    cross_camera_only: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Move each observation of a point onto its anchor's image content.

    A point's *anchor* is its first observation. Every other observation (with
    ``cross_camera_only``: only those in another camera than the anchor's) is re-located
    by aligning the anchor's ``(2 radius + 1)²`` patch into that image with a homography
    (`cv2.findTransformECC`, ``MOTION_HOMOGRAPHY``), started from the affine that maps
    the anchor image's 8 nearest co-observed points onto this one's and the observation
    itself; the refined position is where the warp puts the anchor's keypoint. Why: under
    a large change of viewpoint (cameras 50-72 degrees apart, or a side camera passing a
    facade) SIFT's blob centres are not the same surface point in both views
    (perspective magnifies one side of a slanted blob); on street/helmet5 seed 0
    (320x240, 4 timesteps, 519 cross-camera matches, against GT depth) the offset from
    the anchor's true correspondence has median 0.23 px and a radial mean of +0.087 px
    (outwards, growing with the radius: the joint BA reads it as a longer focal); an
    affine ECC leaves +0.15 px, the homography +0.018 px (median error 0.068 px).

    Args:
      gray: ``{(cam, frame): [H, W] float32}`` grayscale images.
      point, cam, frame: ``[n]`` int observation arrays (point id, camera, frame).
      uv: ``[n, 2]`` keypoint positions (jaxrig pixel coordinates, centres at +0.5).
      radius: patch half-size in pixels.
      max_shift_px: a refinement moving farther than this is rejected (kept as is).
      min_corr: minimum ECC correlation of an accepted refinement.

    Returns:
      ``(uv_refined [n, 2] float32, refined [n] bool)``.
    """
    point = np.asarray(point)
    n = len(point)
    out = np.asarray(uv, np.float64).copy()
    refined = np.zeros(n, bool)
    anchor: dict[int, int] = {}
    for i, p in enumerate(point.tolist()):
        anchor.setdefault(p, i)
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    for i in range(n):
        by_image.setdefault((int(cam[i]), int(frame[i])), {}).setdefault(int(point[i]), i)
    common_cache: dict = {}
    r = int(radius)
    grid = np.arange(2 * r + 1, dtype=np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-5)
    for i in range(n):
        a = anchor[int(point[i])]
        if i == a or (cross_camera_only and int(cam[i]) == int(cam[a])):
            continue
        ka, kb = (int(cam[a]), int(frame[a])), (int(cam[i]), int(frame[i]))
        ga, gb = gray.get(ka), gray.get(kb)
        if ga is None or gb is None:
            continue
        h, w = ga.shape
        ua, ub = np.asarray(uv[a], np.float64), np.asarray(uv[i], np.float64)
        if not (r + 1 <= ua[0] <= w - r - 1 and r + 1 <= ua[1] <= h - r - 1):
            continue
        key = (ka, kb)
        if key not in common_cache:
            da, db = by_image[ka], by_image[kb]
            both = [p for p in da if p in db]
            common_cache[key] = (np.asarray([uv[da[p]] for p in both], np.float64).reshape(-1, 2),
                                 np.asarray([uv[db[p]] for p in both], np.float64).reshape(-1, 2))
        ca, cb = common_cache[key]
        lin = np.eye(2)
        if len(ca) >= 5:  # local affine from the nearest co-observed points (itself excluded)
            order = np.argsort(np.linalg.norm(ca - ua, axis=1))[1:9]
            A = np.c_[ca[order] - ua, np.ones(len(order))]
            sol = np.linalg.lstsq(A, cb[order] - ub, rcond=None)[0]
            det = float(np.linalg.det(sol[:2]))
            if np.all(np.isfinite(sol)) and 0.2 < abs(det) < 5.0:
                lin = sol[:2].T
        # template pixel (j, i) samples A at ua - 0.5 - r + (j, i) (OpenCV index coordinates)
        mx, my = np.meshgrid(grid + np.float32(ua[0] - 0.5 - r), grid + np.float32(ua[1] - 0.5 - r))
        tmpl = cv2.remap(ga, mx, my, cv2.INTER_LINEAR)
        warp = np.eye(3, dtype=np.float32)
        warp[:2, :2] = lin
        warp[:2, 2] = (ub - 0.5) - lin @ np.array([r, r], np.float64)
        try:
            corr, warp = cv2.findTransformECC(tmpl, gb, warp, cv2.MOTION_HOMOGRAPHY, crit, None, 1)
        except cv2.error:  # did not converge / degenerate patch
            continue
        q = warp.astype(np.float64) @ np.array([r, r, 1.0])
        if not np.isfinite(q).all() or abs(q[2]) < 1e-9:
            continue
        new = q[:2] / q[2] + 0.5
        if corr >= min_corr and np.linalg.norm(new - ub) <= max_shift_px:
            out[i] = new
            refined[i] = True
    return out.astype(np.float32), refined
