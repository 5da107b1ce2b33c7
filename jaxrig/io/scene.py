"""Streaming reader for multi-camera rig scenes on disk, and the optional ground truth.

Layout (the same for real captures and synthetic scenes)::

    SCENE/
      rig.json            optional (see below)
      cam0/000000.png ... one folder of images per camera (png/jpg/bmp/tif), or
      cam0.mp4            one video per camera (.mp4 .avi .mkv .mov)
      gt/                 optional, evaluation only: see `read_ground_truth`

``rig.json`` (all keys optional)::

    {"fps": 30.0,
     "cameras": ["cam0", "cam1"]            # or a list of objects:
     "cameras": [{"name": "cam0", "path": "cam0.mp4", "fps": 30.0,
                  "timestamps": "cam0_times.txt"}, ...]}

Without ``rig.json`` (or without its ``cameras`` key) the cameras are the
``cam*`` folders and ``cam*`` videos of SCENE, in natural order (cam2 < cam10).
Timestamps (seconds) come from a camera entry's ``timestamps``, else rig.json's
top-level ``timestamps`` (a list shared by all cameras, or a mapping camera ->
file or list); a file holds one time per frame (first column of each
non-comment line). Otherwise camera k's frame i is at ``i / fps`` with fps from
the camera entry, then rig.json, then the video header, then 30.

`RigScene` yields one synchronized rig timestep (`RigFrame`) at a time, decoding
only that timestep's K images. Cameras may differ in resolution; all frames of
one camera must have the same size. Errors are `SceneError` subclasses (a
`ValueError`) whose message names the file, camera and frame.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from jaxrig.io.tum import TumTrajectory, read_tum

__all__ = [
    "CameraInfo",
    "EmptyVideoError",
    "FrameReadError",
    "MissingCameraError",
    "ResolutionMismatchError",
    "RigFrame",
    "RigScene",
    "SceneError",
    "SceneGroundTruth",
    "SceneNotFoundError",
    "open_scene",
    "read_ground_truth",
]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_EXTS = (".mp4", ".avi", ".mkv", ".mov")
DEFAULT_FPS = 30.0


class SceneError(ValueError):
    """Base class: a scene on disk is missing, malformed or unreadable."""


class SceneNotFoundError(SceneError):
    """The scene folder (or its ground truth) does not exist."""


class MissingCameraError(SceneError):
    """A camera named in rig.json (or asked for) has no folder or video."""


class FrameReadError(SceneError):
    """An image or video frame could not be decoded (unreadable or truncated)."""


class ResolutionMismatchError(SceneError):
    """Frames within one camera have different sizes."""


class EmptyVideoError(SceneError):
    """A camera's video has zero frames."""


def natural_key(s: str) -> list:
    """Sort key that orders embedded integers numerically: ``cam2 < cam10``."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", s)]


@dataclass(frozen=True)
class CameraInfo:
    """One camera's stream, known before any frame is decoded.

    Attributes:
      name: camera name (``cam0``...).
      path: its image folder or video file.
      kind: ``"images"`` or ``"video"``.
      width, height: frame size in pixels (from the first frame's header).
      num_frames: frames available on disk (before cropping to the common length).
      timestamps: ``[num_frames]`` float64 seconds.
      files: image paths in frame order (empty for videos).
    """

    name: str
    path: str
    kind: str
    width: int
    height: int
    num_frames: int
    timestamps: np.ndarray = field(repr=False)
    files: tuple[str, ...] = field(default=(), repr=False)


@dataclass(frozen=True)
class RigFrame:
    """One synchronized rig timestep.

    Attributes:
      index: source frame index (position in each camera's stream, before the
        stride), also the index of the matching ground-truth files.
      timestamps: ``[K]`` float64 seconds, one per camera.
      images: K uint8 RGB images ``[H_k, W_k, 3]``.
      names: the K camera names, in rig order.
    """

    index: int
    timestamps: np.ndarray
    images: list[np.ndarray]
    names: tuple[str, ...]


# --------------------------------------------------------------------- discovery


def _read_json(path: str) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise SceneError(f"{path}: cannot read JSON ({e})") from e
    if not isinstance(data, dict):
        raise SceneError(f"{path}: expected a JSON object at top level")
    return data


def _read_timestamps(path: str, camera: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise SceneError(f"camera {camera}: timestamps file not found: {path}")
    vals = []
    with open(path) as f:
        for lineno, line in enumerate(f, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            try:
                vals.append(float(s.replace(",", " ").split()[0]))
            except ValueError as e:
                raise SceneError(f"{path}:{lineno}: camera {camera}: bad timestamp {s!r}") from e
    return np.asarray(vals, np.float64)


def _camera_source(root: str, name: str, path: str | None) -> str | None:
    """The folder or video of camera ``name``; None if absent."""
    if path is not None:
        p = path if os.path.isabs(path) else os.path.join(root, path)
        return p if os.path.exists(p) else None
    folder = os.path.join(root, name)
    if os.path.isdir(folder):
        return folder
    for ext in VIDEO_EXTS:
        for e in (ext, ext.upper()):
            if os.path.isfile(folder + e):
                return folder + e
    return None


def _discover(root: str) -> list[tuple[str, str]]:
    """``(name, source)`` of every ``cam*`` folder / video in ``root`` (source relative to
    ``root``), in natural order."""
    found: dict[str, str] = {}
    for entry in sorted(os.listdir(root), key=natural_key):
        full = os.path.join(root, entry)
        stem, ext = os.path.splitext(entry)
        if os.path.isdir(full) and entry.startswith("cam"):
            name = entry
        elif os.path.isfile(full) and stem.startswith("cam") and ext.lower() in VIDEO_EXTS:
            name = stem
        else:
            continue
        if name in found:
            other = os.path.join(root, found[name])
            raise SceneError(f"{root}: camera {name} has both {other} and {full}")
        found[name] = entry
    return sorted(found.items(), key=lambda kv: natural_key(kv[0]))


def _image_size(path: str, camera: str, frame: int) -> tuple[int, int]:
    """``(width, height)`` from the file header only."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception as e:  # PIL raises many types for bad files
        raise FrameReadError(
            f"camera {camera}, frame {frame}: unreadable image {path} ({e})"
        ) from e


def _video_header(path: str, camera: str) -> tuple[int, int, int, float | None]:
    """``(width, height, num_frames, fps)`` of a video from its header."""
    cap = cv2.VideoCapture(path)
    try:
        if cap.isOpened():
            w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
            if n > 0 and w > 0 and h > 0:
                return w, h, n, fps
            if n == 0 and w > 0:
                raise EmptyVideoError(f"camera {camera}: video has zero frames: {path}")
    finally:
        cap.release()
    # Fall back to imageio-ffmpeg (counts by decoding: only for odd containers).
    import imageio_ffmpeg

    try:
        gen = imageio_ffmpeg.read_frames(path)
        meta = next(gen)
        gen.close()
        n, _ = imageio_ffmpeg.count_frames_and_secs(path)
    except (OSError, RuntimeError, StopIteration) as e:
        raise EmptyVideoError(
            f"camera {camera}: cannot open video or it has zero frames: {path} "
            f"({str(e).splitlines()[0] if str(e) else type(e).__name__})"
        ) from e
    if n <= 0:
        raise EmptyVideoError(f"camera {camera}: video has zero frames: {path}")
    w, h = meta["size"]
    return int(w), int(h), int(n), float(meta.get("fps") or 0) or None


def _camera_info(
    root: str, name: str, source: str, fps: float | None, ts_spec: str | list | None
) -> CameraInfo:
    """Header-only facts of one camera; ``ts_spec`` is a timestamps file or a list of times."""
    if os.path.isdir(source):
        files = tuple(
            os.path.join(source, f)
            for f in sorted(os.listdir(source), key=natural_key)
            if os.path.splitext(f)[1].lower() in IMAGE_EXTS
        )
        if not files:
            raise SceneError(f"camera {name}: no images ({', '.join(IMAGE_EXTS)}) in {source}")
        w, h = _image_size(files[0], name, 0)
        kind, n, header_fps = "images", len(files), None
    else:
        files = ()
        w, h, n, header_fps = _video_header(source, name)
        kind = "video"
    if ts_spec is not None:
        if isinstance(ts_spec, str):
            where = ts_spec if os.path.isabs(ts_spec) else os.path.join(root, ts_spec)
            ts = _read_timestamps(where, name)
        else:
            where = os.path.join(root, "rig.json")
            try:
                ts = np.asarray(ts_spec, np.float64).reshape(-1)
            except (TypeError, ValueError) as e:
                raise SceneError(f"{where}: camera {name}: timestamps must be numbers") from e
        if ts.shape[0] < n:
            raise SceneError(f"camera {name}: {where} has {ts.shape[0]} timestamps for {n} frames")
        ts = ts[:n]
    else:
        rate = fps or header_fps or DEFAULT_FPS
        ts = np.arange(n, dtype=np.float64) / rate
    return CameraInfo(name, source, kind, w, h, n, ts, files)


# ----------------------------------------------------------------------- decoding


def _decode_image(path: str) -> np.ndarray | None:
    """uint8 RGB ``[H, W, 3]``, or None when unreadable or truncated."""
    try:
        data = np.fromfile(path, np.uint8)
    except OSError:
        return None
    if path.lower().endswith((".jpg", ".jpeg")) and bytes(data[-2:]) != b"\xff\xd9":
        return None  # libjpeg pads a truncated JPEG with grey instead of failing
    img = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if img is None:
        return None
    return np.ascontiguousarray(img[..., ::-1])


class _VideoReader:
    """Sequential frame access to one video: cv2, or imageio-ffmpeg when cv2 cannot open it."""

    def __init__(self, path: str):
        self.path = path
        self.pos = 0
        self._cap = cv2.VideoCapture(path)
        self._gen = None
        if not self._cap.isOpened():
            import imageio_ffmpeg

            self._cap.release()
            self._cap = None
            self._gen = imageio_ffmpeg.read_frames(path)
            self._size = next(self._gen)["size"]

    def read(self, index: int) -> np.ndarray | None:
        """Frame ``index`` (>= every earlier request) as uint8 RGB, or None past the end."""
        while self.pos < index:
            ok = self._cap.grab() if self._cap is not None else next(self._gen, None) is not None
            if not ok:
                return None
            self.pos += 1
        self.pos += 1
        if self._cap is not None:
            ok, img = self._cap.read()
            return np.ascontiguousarray(img[..., ::-1]) if ok else None
        raw = next(self._gen, None)
        if raw is None:
            return None
        w, h = self._size
        return np.frombuffer(raw, np.uint8).reshape(h, w, 3).copy()

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        if self._gen is not None:
            self._gen.close()


# ------------------------------------------------------------------------ reader


class RigScene:
    """A rig scene on disk, read lazily one timestep at a time.

    Iterating yields `RigFrame` s in order; each iteration reopens the streams,
    so a scene can be read several times. ``len()`` is the number of timesteps
    the stride selects (with ``skip_bad_frames`` the iterator may yield fewer).

    Args:
      root: the scene folder.
      cameras: camera names to read, in this order (default: rig.json's list,
        else every ``cam*`` folder / video).
      stride: read every ``stride``-th frame.
      target_fps: alternatively, choose ``stride = round(fps / target_fps)``
        from the first camera's frame rate (at least 1).
      start: first source frame. max_frames: at most this many timesteps.
      skip_bad_frames: when an image cannot be decoded, warn (naming the file)
        and skip that timestep for all cameras instead of raising. A frame
        whose size differs from its camera's first frame always raises.

    Raises (all `SceneError`): `SceneNotFoundError`, `MissingCameraError`,
    `EmptyVideoError` when opening; `FrameReadError`, `ResolutionMismatchError`
    while iterating. Different frame counts across cameras only warn: the
    common (shortest) length is used.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        cameras: Sequence[str] | None = None,
        stride: int = 1,
        target_fps: float | None = None,
        start: int = 0,
        max_frames: int | None = None,
        skip_bad_frames: bool = False,
    ):
        root = os.fspath(root)
        if not os.path.isdir(root):
            raise SceneNotFoundError(f"scene folder not found: {root}")
        self.root = root
        self.skip_bad_frames = skip_bad_frames
        rig_path = os.path.join(root, "rig.json")
        rig = _read_json(rig_path) if os.path.isfile(rig_path) else {}
        rig_fps = rig.get("fps")
        entries = self._entries(rig, rig_path, cameras)
        infos = []
        for e in entries:
            src = _camera_source(root, e["name"], e.get("path"))
            if src is None:
                where = f" (listed in {rig_path})" if "cameras" in rig else ""
                tried = e.get("path") or f"{e['name']}/ or {e['name']}{{{','.join(VIDEO_EXTS)}}}"
                raise MissingCameraError(
                    f"camera {e['name']}{where} not found in {root}: no {tried}"
                )
            fps = e.get("fps", rig_fps)
            shared = rig.get("timestamps")
            if isinstance(shared, dict):
                shared = shared.get(e["name"])
            ts_spec = e.get("timestamps", shared)
            infos.append(_camera_info(root, e["name"], src, fps, ts_spec))
        self.cameras: tuple[CameraInfo, ...] = tuple(infos)
        self.num_source_frames = self._common_length(infos)
        if target_fps is not None:
            ts = infos[0].timestamps
            fps = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0
            stride = max(1, round(fps / target_fps)) if fps > 0 else 1
        if stride < 1 or start < 0:
            raise ValueError(f"stride must be >= 1 and start >= 0, got {stride}, {start}")
        self.stride = int(stride)
        idx = np.arange(start, self.num_source_frames, self.stride)
        self.frame_indices: np.ndarray = idx[:max_frames] if max_frames is not None else idx

    @staticmethod
    def _entries(rig: dict, rig_path: str, cameras: Sequence[str] | None) -> list[dict]:
        listed = rig.get("cameras")
        entries: list[dict] | None = None
        if listed is not None:
            if not isinstance(listed, list):
                raise SceneError(f"{rig_path}: 'cameras' must be a list")
            entries = []
            for i, c in enumerate(listed):
                if isinstance(c, str):
                    entries.append({"name": c})
                elif isinstance(c, dict) and isinstance(c.get("name"), str):
                    entries.append(dict(c))
                else:
                    raise SceneError(f"{rig_path}: cameras[{i}] needs a name: {c!r}")
        if entries is None:
            entries = [{"name": n, "path": p} for n, p in _discover(os.path.dirname(rig_path))]
            if not entries and cameras is None:
                raise SceneError(f"{os.path.dirname(rig_path)}: no cam* folders or videos found")
        if cameras is not None:
            by_name = {e["name"]: e for e in entries}
            entries = [by_name.get(n, {"name": n}) for n in cameras]
        return entries

    @staticmethod
    def _common_length(infos: Sequence[CameraInfo]) -> int:
        n = min(c.num_frames for c in infos)
        longer = [c for c in infos if c.num_frames > n]
        if longer:
            drops = ", ".join(
                f"{c.name} ({c.num_frames} frames, {c.num_frames - n} dropped)" for c in longer
            )
            shortest = ", ".join(c.name for c in infos if c.num_frames == n)
            warnings.warn(
                f"cameras have different frame counts; using the common length {n} "
                f"(shortest: {shortest}); dropping frames from {drops}",
                stacklevel=3,
            )
        return n

    # ---------------------------------------------------------------- properties

    @property
    def names(self) -> tuple[str, ...]:
        """Camera names, in rig order."""
        return tuple(c.name for c in self.cameras)

    @property
    def image_sizes(self) -> tuple[tuple[int, int], ...]:
        """``(width, height)`` per camera."""
        return tuple((c.width, c.height) for c in self.cameras)

    def timestamps(self) -> np.ndarray:
        """``[T, K]`` float64 timestamps of the selected timesteps."""
        return np.stack([c.timestamps[self.frame_indices] for c in self.cameras], axis=-1)

    def __len__(self) -> int:
        return int(self.frame_indices.shape[0])

    def __repr__(self) -> str:
        cams = ", ".join(f"{c.name} {c.width}x{c.height} {c.kind}" for c in self.cameras)
        return f"RigScene({self.root!r}, {len(self)} timesteps, [{cams}])"

    # ----------------------------------------------------------------- iteration

    def __iter__(self) -> Iterator[RigFrame]:
        videos = {i: _VideoReader(c.path) for i, c in enumerate(self.cameras) if c.kind == "video"}
        try:
            for index in self.frame_indices.tolist():
                images, bad = [], None
                for k, cam in enumerate(self.cameras):
                    img, src = self._read(cam, k, index, videos)
                    if img is None:
                        bad = bad or f"camera {cam.name}, frame {index}: cannot decode {src}"
                        continue
                    self._check_size(cam, index, img, src)
                    images.append(img)
                if bad is not None:
                    if not self.skip_bad_frames:
                        raise FrameReadError(bad + " (unreadable or truncated)")
                    warnings.warn(f"skipping timestep {index}: {bad}", stacklevel=2)
                    continue
                ts = np.asarray([c.timestamps[index] for c in self.cameras], np.float64)
                yield RigFrame(index, ts, images, self.names)
        finally:
            for v in videos.values():
                v.close()

    @staticmethod
    def _read(cam: CameraInfo, k: int, index: int, videos: dict) -> tuple[np.ndarray | None, str]:
        if cam.kind == "images":
            return _decode_image(cam.files[index]), cam.files[index]
        return videos[k].read(index), f"{cam.path} (video frame {index})"

    @staticmethod
    def _check_size(cam: CameraInfo, index: int, img: np.ndarray, src: str) -> None:
        h, w = img.shape[:2]
        if (w, h) != (cam.width, cam.height):
            first = cam.files[0] if cam.files else cam.path
            raise ResolutionMismatchError(
                f"camera {cam.name}: frame {index} ({src}) is {w}x{h} but frame 0 ({first}) is "
                f"{cam.width}x{cam.height}; all frames of one camera must have the same size"
            )


def open_scene(root: str | os.PathLike, **kwargs) -> RigScene:
    """Open a rig scene folder; keyword arguments as `RigScene`."""
    return RigScene(root, **kwargs)


# -------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class SceneGroundTruth:
    """Evaluation-only ground truth of a scene (``SCENE/gt``); reconstruction never reads it.

    Attributes:
      root: the ``gt`` folder.
      intrinsics: per camera ``[4]`` float64 ``(fx, fy, cx, cy)`` in pixels
        (pixel centres at +0.5, see `jaxrig.camera`).
      image_sizes: per camera ``(width, height)``.
      trajectories: per camera `TumTrajectory` of ``world_from_cam`` poses
        (OpenCV axes), for the cameras that have ``gt/<name>.txt``.
    """

    root: str
    intrinsics: dict[str, np.ndarray]
    image_sizes: dict[str, tuple[int, int]]
    trajectories: dict[str, TumTrajectory]

    def depth_path(self, camera: str, index: int) -> str:
        return os.path.join(self.root, "depth", camera, f"{index:06d}.npy")

    def depth(self, camera: str, index: int) -> np.ndarray:
        """``[H, W]`` float32 camera-frame z-depth in metres of ``camera`` at frame ``index``."""
        path = self.depth_path(camera, index)
        if not os.path.isfile(path):
            raise SceneNotFoundError(f"camera {camera}, frame {index}: depth not found: {path}")
        try:
            d = np.load(path)
        except (OSError, ValueError) as e:
            raise FrameReadError(f"camera {camera}, frame {index}: unreadable depth {path}") from e
        size = self.image_sizes.get(camera)
        if d.ndim != 2 or (size is not None and d.shape != (size[1], size[0])):
            raise ResolutionMismatchError(
                f"camera {camera}, frame {index}: depth {path} has shape {d.shape}, "
                f"expected {(size[1], size[0]) if size else '[H, W]'}"
            )
        return d.astype(np.float32, copy=False)


def read_ground_truth(
    root: str | os.PathLike, cameras: Sequence[str] | None = None
) -> SceneGroundTruth:
    """Read ``SCENE/gt``: ``intrinsics.json`` and one TUM file per camera.

    ``intrinsics.json`` maps camera name to ``{fx, fy, cx, cy, width, height}``
    (optionally under a ``"cameras"`` key). Depth maps are loaded on demand
    with `SceneGroundTruth.depth`.

    Args:
      root: the scene folder (or its ``gt`` folder).
      cameras: cameras that must be present (default: those in intrinsics.json).
    """
    root = os.fspath(root)
    gt = root if os.path.basename(os.path.normpath(root)) == "gt" else os.path.join(root, "gt")
    if not os.path.isdir(gt):
        raise SceneNotFoundError(f"ground-truth folder not found: {gt}")
    ipath = os.path.join(gt, "intrinsics.json")
    if not os.path.isfile(ipath):
        raise SceneNotFoundError(f"ground-truth intrinsics not found: {ipath}")
    data = _read_json(ipath)
    data = data.get("cameras", data)
    if isinstance(data, list):
        data = {c.get("name"): c for c in data if isinstance(c, dict)}
    names = list(cameras) if cameras is not None else sorted(data, key=natural_key)
    intr, sizes, trajs = {}, {}, {}
    for name in names:
        c = data.get(name)
        if c is None:
            raise MissingCameraError(f"camera {name}: not in {ipath}")
        try:
            intr[name] = np.asarray([float(c[k]) for k in ("fx", "fy", "cx", "cy")], np.float64)
            sizes[name] = (int(c["width"]), int(c["height"]))
        except (KeyError, TypeError, ValueError) as e:
            raise SceneError(f"{ipath}: camera {name}: needs fx, fy, cx, cy, width, height") from e
        tpath = os.path.join(gt, f"{name}.txt")
        if os.path.isfile(tpath):
            trajs[name] = read_tum(tpath)
        elif cameras is not None:
            raise MissingCameraError(f"camera {name}: ground-truth trajectory not found: {tpath}")
    if not math.isfinite(sum(float(np.sum(v)) for v in intr.values())):
        raise SceneError(f"{ipath}: non-finite intrinsics")
    return SceneGroundTruth(gt, intr, sizes, trajs)
