"""Off-trajectory and wide-FOV ground-truth views of a synthetic scene (paper Fig. 4-5).

A *novel view* is a virtual camera rigidly attached to the rig's central camera and
displaced from it: rotated about the central camera's y axis (down; positive yaw turns
the view to the right), translated along its x axis (right), and/or given a shorter
focal length (a wider field of view, same image size and principal point)::

    central_from_view = [R_y(yaw) | (lateral, 0, 0)]
    world_from_view = world_from_central @ central_from_view
    K_view = (f_c * focal_scale, f_c * focal_scale, cx, cy)

No camera of the rig ever takes these images: they measure how well a reconstruction
renders the scene away from where it was captured, which is where a rig (wider
coverage) should beat a single camera. They are rendered by the same ray caster as
the rig's images (`raycast.render_view`), without exposure gain or noise.

Layout, next to the scene's own ground truth (evaluation only)::

    SCENE/gt/novel/
      views.json               central camera, image size, the frames rendered, per view
                               its yaw_deg / lateral_m / focal_scale, intrinsics
                               [fx, fy, cx, cy] and central_from_view (row-major 4x4)
      <view>/000004.png        8-bit RGB, one folder per view, only the listed frames
      <view>.txt               TUM world_from_view (OpenCV axes) at the nominal frame times
      depth/<view>/000004.npy  float32 z-depth (m) of the pixel-centre ray, inf on sky

Views are rendered at the central camera's capture-time pose (``i / fps +
time_offset`` of the central camera) of frame i.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from jaxrig.io.synthetic.geometry import Scene
from jaxrig.io.synthetic.raycast import render_view
from jaxrig.io.synthetic.rigs import SyntheticRig
from jaxrig.io.synthetic.trajectory import RigTrajectory
from jaxrig.io.synthetic.writer import CaptureOptions, camera_poses
from jaxrig.io.tum import TumTrajectory, read_tum, write_tum

__all__ = [
    "DEFAULT_VIEWS",
    "NovelView",
    "NovelViewSet",
    "central_from_view",
    "ensure_novel_views",
    "novel_intrinsics",
    "read_novel_views",
    "write_novel_views",
]


@dataclass(frozen=True)
class NovelView:
    """A camera displaced from the central camera.

    Attributes:
      name: folder name (letters, digits, ``+-_.``).
      yaw_deg: rotation about the central camera's y axis (down); > 0 turns right.
      lateral_m: translation along the central camera's x axis (right), metres.
      focal_scale: focal length relative to the central camera's (< 1: wider FOV).
    """

    name: str
    yaw_deg: float = 0.0
    lateral_m: float = 0.0
    focal_scale: float = 1.0


DEFAULT_VIEWS: tuple[NovelView, ...] = (
    NovelView("yaw-30", yaw_deg=-30.0),
    NovelView("yaw-15", yaw_deg=-15.0),
    NovelView("yaw+15", yaw_deg=15.0),
    NovelView("yaw+30", yaw_deg=30.0),
    NovelView("lat-1.0", lateral_m=-1.0),
    NovelView("lat-0.5", lateral_m=-0.5),
    NovelView("lat+0.5", lateral_m=0.5),
    NovelView("lat+1.0", lateral_m=1.0),
    NovelView("wide", focal_scale=0.6),
)
"""The paper-style set: yaw +-15/+-30 deg, lateral +-0.5/+-1 m, and a wider FOV (focal x
0.6: about 80 -> 108 deg horizontal for front3, 100 -> 126 deg for helmet5)."""

_OK_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789+-_.")


def _check_view(v: NovelView) -> None:
    if not v.name or set(v.name) - _OK_CHARS or v.name in (".", "..", "depth"):
        raise ValueError(f"novel view name {v.name!r}: use letters, digits and +-_. only")
    if not v.focal_scale > 0:
        raise ValueError(f"novel view {v.name}: focal_scale must be > 0, got {v.focal_scale}")
    if not abs(v.yaw_deg) < 90:
        raise ValueError(f"novel view {v.name}: |yaw_deg| must be < 90, got {v.yaw_deg}")


def central_from_view(view: NovelView) -> np.ndarray:
    """``[4, 4]`` float64: the view's camera (OpenCV axes) in the central camera's frame."""
    a = np.deg2rad(view.yaw_deg)
    c, s = np.cos(a), np.sin(a)
    out = np.eye(4)
    out[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]  # z (forward) towards +x
    out[0, 3] = view.lateral_m
    return out


def novel_intrinsics(central_intrinsics, view: NovelView) -> np.ndarray:
    """``[4]`` ``(fx, fy, cx, cy)``: the central camera's focal times ``focal_scale``."""
    fx, fy, cx, cy = np.asarray(central_intrinsics, np.float64).reshape(4)
    return np.array([fx * view.focal_scale, fy * view.focal_scale, cx, cy])


@dataclass(frozen=True)
class NovelViewSet:
    """What `read_novel_views` returns.

    Attributes:
      root: the ``gt/novel`` folder.
      central: central camera name.
      width, height: image size.
      frames: ``[F]`` int frame indices rendered.
      views: the `NovelView` specs, in order.
      intrinsics: per view name ``[4]`` float64.
      central_from_view: per view name ``[4, 4]`` float64.
      world_from_view: per view name ``[F, 4, 4]`` float64 (GT world, metres).
    """

    root: str
    central: str
    width: int
    height: int
    frames: tuple[int, ...]
    views: tuple[NovelView, ...]
    intrinsics: dict
    central_from_view: dict
    world_from_view: dict

    def image(self, view: str, frame: int) -> np.ndarray:
        """``[H, W, 3]`` uint8 RGB of ``view`` at ``frame``."""
        path = os.path.join(self.root, view, f"{frame:06d}.png")
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"novel view {view}, frame {frame}: cannot read {path}")
        return img[..., ::-1].copy()

    def depth(self, view: str, frame: int) -> np.ndarray:
        """``[H, W]`` float32 z-depth (m) of ``view`` at ``frame`` (inf on sky)."""
        path = os.path.join(self.root, "depth", view, f"{frame:06d}.npy")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"novel view {view}, frame {frame}: depth not found: {path}")
        return np.load(path)


def write_novel_views(
    scene_dir: str,
    scene: Scene,
    rig: SyntheticRig,
    traj: RigTrajectory,
    frames: Sequence[int],
    views: Sequence[NovelView] = DEFAULT_VIEWS,
    options: CaptureOptions = CaptureOptions(),
    supersample: int | None = None,
) -> dict:
    """Render the novel views at ``frames`` and write them under ``scene_dir/gt/novel``.

    Args:
      scene_dir: a scene written by `write_scene` (or any folder: ``gt/novel`` is made).
      scene, rig, traj, options: those the scene was written with (the central camera's
        time offset places the views in time).
      frames: frame indices ``0 <= i < traj.num_frames``.
      views: the `NovelView` specs (names unique).
      supersample: samples per pixel side (default: ``options.supersample``).

    Returns:
      Summary dict: folder, views, frames, images written.
    """
    frames = _check_frames(frames, traj.num_frames)
    c = rig.central
    times = np.asarray(frames, np.float64) / traj.fps
    world_from_central = camera_poses(traj, rig, times + options.offset(c))[:, c]
    ss = options.supersample if supersample is None else int(supersample)
    return _render_and_write(scene_dir, scene, rig.camera_names[c], world_from_central,
                             times, rig.intrinsics[c], rig.width, rig.height, frames, views, ss)


def ensure_novel_views(
    scene_dir: str,
    frames: Sequence[int],
    views: Sequence[NovelView] = DEFAULT_VIEWS,
    supersample: int | None = None,
) -> tuple[NovelViewSet, bool]:
    """The novel views of a written synthetic scene, rendering them first if absent.

    Everything comes from the scene folder: the analytic scene is rebuilt from
    ``gt/rig.json`` (``scene``, ``scene_seed``), the central camera's poses are its GT
    TUM file (capture-time poses), its intrinsics ``gt/intrinsics.json``. Existing
    views are reused when they hold the same view specs and every requested frame.

    Returns:
      ``(views, generated)``.
    """
    from jaxrig.io.scene import read_ground_truth
    from jaxrig.io.synthetic.scenes import build_scene

    try:
        have = read_novel_views(scene_dir)
        same = [(v.name, v.yaw_deg, v.lateral_m, v.focal_scale) for v in have.views] == [
            (v.name, float(v.yaw_deg), float(v.lateral_m), float(v.focal_scale)) for v in views]
        if same and set(int(f) for f in frames) <= set(have.frames):
            return have, False
    except (FileNotFoundError, ValueError):
        pass
    rig_path = os.path.join(scene_dir, "gt", "rig.json")
    if not os.path.isfile(rig_path):
        raise FileNotFoundError(f"not a synthetic scene (no {rig_path}): cannot render novel views")
    with open(rig_path) as fh:
        gt_rig = json.load(fh)
    central = gt_rig["central_camera"]
    gt = read_ground_truth(scene_dir, cameras=[central])
    traj = gt.trajectories[central]
    frames = _check_frames(frames, len(traj))
    opts = gt_rig.get("options", {})
    ss = int(opts.get("supersample", 3)) if supersample is None else int(supersample)
    width, height = gt.image_sizes[central]
    scene = build_scene(gt_rig["scene"], int(gt_rig["scene_seed"]))
    _render_and_write(scene_dir, scene, central, traj.matrices()[frames],
                      traj.timestamps[frames], gt.intrinsics[central], width, height,
                      frames, views, ss)
    return read_novel_views(scene_dir), True


def _check_frames(frames: Sequence[int], num_frames: int) -> list[int]:
    frames = sorted({int(f) for f in frames})
    if not frames:
        raise ValueError("novel views: no frames given")
    bad = [f for f in frames if not 0 <= f < num_frames]
    if bad:
        raise ValueError(f"novel views: frames {bad} outside 0..{num_frames - 1}")
    return frames


def _render_and_write(scene_dir, scene, central_name, world_from_central, times,
                      central_intrinsics, width, height, frames, views, ss) -> dict:
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        raise ValueError(f"novel views: duplicate view names in {names}")
    for v in views:
        _check_view(v)
    root = os.path.join(scene_dir, "gt", "novel")
    meta_views = {}
    for v in views:
        os.makedirs(os.path.join(root, v.name), exist_ok=True)
        os.makedirs(os.path.join(root, "depth", v.name), exist_ok=True)
        c_from_v = central_from_view(v)
        intr = novel_intrinsics(central_intrinsics, v)
        poses = world_from_central @ c_from_v[None]
        for f, pose in zip(frames, poses, strict=True):
            rgb, depth = render_view(scene, np.linalg.inv(pose), intr, width, height, ss)
            img8 = np.clip(np.rint(np.clip(rgb, 0, 1) * 255), 0, 255).astype(np.uint8)
            path = os.path.join(root, v.name, f"{f:06d}.png")
            if not cv2.imwrite(path, img8[..., ::-1]):
                raise OSError(f"novel view {v.name}, frame {f}: could not write {path}")
            np.save(os.path.join(root, "depth", v.name, f"{f:06d}.npy"),
                    depth.astype(np.float32))
        write_tum(os.path.join(root, f"{v.name}.txt"),
                  TumTrajectory.from_matrices(np.asarray(times, np.float64), poses),
                  header=f"novel view {v.name}: world_from_cam, OpenCV axes; t = nominal time")
        meta_views[v.name] = {"yaw_deg": float(v.yaw_deg), "lateral_m": float(v.lateral_m),
                              "focal_scale": float(v.focal_scale), "intrinsics": intr.tolist(),
                              "central_from_view": c_from_v.tolist()}
    with open(os.path.join(root, "views.json"), "w") as fh:
        json.dump({"central_camera": central_name, "width": int(width), "height": int(height),
                   "frames": frames, "supersample": ss,
                   "convention": "central_from_view = [R_y(yaw) | (lateral, 0, 0)], OpenCV "
                                 "axes of the central camera; intrinsics fx fy cx cy (px)",
                   "views": meta_views}, fh, indent=1)
    return {"out": root, "views": names, "frames": frames, "images": len(frames) * len(views)}


def read_novel_views(scene_dir: str) -> NovelViewSet:
    """Read ``scene_dir/gt/novel`` (see the module docstring).

    Raises:
      FileNotFoundError: no ``views.json``, or a view's TUM file is missing.
      ValueError: a malformed ``views.json``.
    """
    root = os.path.join(scene_dir, "gt", "novel")
    path = os.path.join(root, "views.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no novel views: {path} not found (write them with "
                                "jaxrig.io.synthetic.novel_views.write_novel_views)")
    with open(path) as fh:
        meta = json.load(fh)
    try:
        views, intr, c_from_v, w_from_v = [], {}, {}, {}
        for name, m in meta["views"].items():
            views.append(NovelView(name, float(m["yaw_deg"]), float(m["lateral_m"]),
                                   float(m["focal_scale"])))
            intr[name] = np.asarray(m["intrinsics"], np.float64).reshape(4)
            c_from_v[name] = np.asarray(m["central_from_view"], np.float64).reshape(4, 4)
            tum_path = os.path.join(root, f"{name}.txt")
            if not os.path.isfile(tum_path):
                raise FileNotFoundError(f"novel view {name}: trajectory not found: {tum_path}")
            w_from_v[name] = read_tum(tum_path).matrices()
        out = NovelViewSet(root, str(meta["central_camera"]), int(meta["width"]),
                           int(meta["height"]), tuple(int(f) for f in meta["frames"]),
                           tuple(views), intr, c_from_v, w_from_v)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: malformed novel-view description ({e})") from e
    for name, poses in out.world_from_view.items():
        if poses.shape[0] != len(out.frames):
            raise ValueError(f"novel view {name}: {poses.shape[0]} poses for "
                             f"{len(out.frames)} frames in {path}")
    return out
