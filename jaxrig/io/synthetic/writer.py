"""Capture a synthetic rig sequence and write it in jaxrig's scene layout.

```
OUT/
  rig.json                 cameras, fps, width/height, nominal timestamps per frame
  cam0/000000.png ...      8-bit RGB, one folder per camera
  gt/                      evaluation only; never read by reconstruction
    intrinsics.json        per camera: fx, fy, cx, cy, width, height
    cam0.txt ...           TUM (t tx ty tz qx qy qz qw), world_from_cam, OpenCV axes
    body.txt               TUM of the rig body frame at the nominal frame times
    rig.json               central camera, central_from_cam / cam_from_central per
                           camera (row-major 4x4), exposure gains, time offsets, options
    depth/cam0/000000.npy  float32 z-depth (m) of the pixel-centre ray, inf on sky
```

Timestamps in the TUM files are the *nominal* frame times ``i / fps`` (what a reader
reports); each pose is the camera's true pose when its image was taken, i.e. at
``i / fps + time_offset_s`` (mid-exposure with motion blur). Depth belongs to that
same pose. Exposure gain and noise apply to the PNGs only, never to depth.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from jaxrig.io.synthetic.geometry import Scene
from jaxrig.io.synthetic.raycast import render_view
from jaxrig.io.synthetic.rigs import SyntheticRig
from jaxrig.io.synthetic.trajectory import RigTrajectory, world_from_body
from jaxrig.io.tum import TumTrajectory, write_tum

__all__ = ["CaptureOptions", "camera_poses", "capture_frame", "write_scene"]


@dataclass(frozen=True)
class CaptureOptions:
    """How the virtual cameras expose an image.

    Attributes:
      exposure_gains: per-camera multiplicative gain on the rendered radiance
        (None: all 1).
      time_offsets: per-camera capture-time offset in seconds (None: all 0); camera k
        is rendered at ``t + time_offsets[k]`` on the trajectory.
      motion_blur_samples: sub-frame renders averaged per image (1: no blur).
      exposure_time: seconds spanned by the sub-frames, centred on the capture time.
      noise_sigma: std of additive Gaussian noise on [0, 1] intensities (0: none).
      supersample: odd samples per pixel side for anti-aliasing (3 = 3x3).
      seed: seeds the sensor noise.
    """

    exposure_gains: tuple[float, ...] | None = None
    time_offsets: tuple[float, ...] | None = None
    motion_blur_samples: int = 1
    exposure_time: float = 0.0
    noise_sigma: float = 0.0
    supersample: int = 3
    seed: int = 0

    def gain(self, k: int) -> float:
        return 1.0 if self.exposure_gains is None else float(self.exposure_gains[k])

    def offset(self, k: int) -> float:
        return 0.0 if self.time_offsets is None else float(self.time_offsets[k])


def _check(options: CaptureOptions, rig: SyntheticRig) -> None:
    k = len(rig)
    for name in ("exposure_gains", "time_offsets"):
        val = getattr(options, name)
        if val is not None and len(val) != k:
            raise ValueError(f"{name} has {len(val)} entries but rig {rig.name!r} has {k} cameras")
    if options.exposure_gains is not None and min(options.exposure_gains) <= 0:
        raise ValueError(f"exposure gains must be positive, got {options.exposure_gains}")
    if options.motion_blur_samples < 1:
        raise ValueError(f"motion_blur_samples must be >= 1, got {options.motion_blur_samples}")
    if options.noise_sigma < 0 or options.exposure_time < 0:
        raise ValueError("noise_sigma and exposure_time must be >= 0")


def camera_poses(traj: RigTrajectory, rig: SyntheticRig, times) -> np.ndarray:
    """``world_from_cam [T, K, 4, 4]`` at ``times [T]`` (seconds) for every camera."""
    body = world_from_body(traj, times)
    return body[:, None] @ rig.body_from_cam[None]


def capture_frame(
    scene: Scene,
    rig: SyntheticRig,
    traj: RigTrajectory,
    frame: int,
    camera: int,
    options: CaptureOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One camera image of one frame.

    Returns ``(image [H, W, 3] uint8, depth [H, W] float32, world_from_cam [4, 4])``,
    pose and depth at the capture time ``frame / fps + offset`` (mid-exposure).
    """
    t = frame / traj.fps + options.offset(camera)
    n = options.motion_blur_samples
    sub = t + ((np.arange(n) + 0.5) / n - 0.5) * options.exposure_time
    if n % 2:
        sub[n // 2] = t  # exact, so the depth below is the capture-time pose
    intr = rig.intrinsics[camera]
    acc = np.zeros((rig.height, rig.width, 3), np.float64)
    depth = None
    for j, ts in enumerate(sub):
        pose = camera_poses(traj, rig, [ts])[0, camera]
        rgb, d = render_view(scene, np.linalg.inv(pose), intr, rig.width, rig.height,
                             options.supersample)
        acc += rgb
        if n % 2 == 1 and j == n // 2:  # the middle sub-frame is at t exactly
            depth = d
    world_from_cam = camera_poses(traj, rig, [t])[0, camera]
    if depth is None:  # even number of sub-frames: depth of the mid-exposure pose
        _, depth = render_view(scene, np.linalg.inv(world_from_cam), intr, rig.width,
                               rig.height, 1)
    img = acc / len(sub) * options.gain(camera)
    if options.noise_sigma > 0:
        rng = np.random.default_rng([options.seed, 3, frame, camera])
        img = img + rng.normal(0.0, options.noise_sigma, img.shape)
    img8 = np.clip(np.rint(np.clip(img, 0, 1) * 255), 0, 255).astype(np.uint8)
    return img8, depth.astype(np.float32), world_from_cam


_WORKER: dict = {}


def _worker_init(scene, rig, traj, options, out_dir) -> None:
    _WORKER.update(scene=scene, rig=rig, traj=traj, options=options, out_dir=out_dir)


def _worker_task(task: tuple[int, int]) -> None:
    """Render and write image + depth of ``(frame, camera)``."""
    i, c = task
    w = _WORKER
    img, depth, _ = capture_frame(w["scene"], w["rig"], w["traj"], i, c, w["options"])
    name = w["rig"].camera_names[c]
    path = os.path.join(w["out_dir"], name, f"{i:06d}.png")
    if not cv2.imwrite(path, img[..., ::-1]):
        raise OSError(f"camera {name}, frame {i}: could not write {path}")
    np.save(os.path.join(w["out_dir"], "gt", "depth", name, f"{i:06d}.npy"), depth)


def _json(path: str, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)


def write_scene(
    out_dir: str,
    scene: Scene,
    rig: SyntheticRig,
    traj: RigTrajectory,
    options: CaptureOptions = CaptureOptions(),
    meta: dict | None = None,
    workers: int = 1,
) -> dict:
    """Render every frame of every camera and write the layout above.

    ``workers > 1`` renders in that many spawned processes (each gets a copy of the
    scene and compiles the renderer once); the output is identical.

    Returns a summary dict (frames, cameras, seconds, output folder).
    """
    _check(options, rig)
    start = time.perf_counter()
    k, n = len(rig), traj.num_frames
    for name in rig.camera_names:
        os.makedirs(os.path.join(out_dir, name), exist_ok=True)
        os.makedirs(os.path.join(out_dir, "gt", "depth", name), exist_ok=True)
    tasks = [(i, c) for i in range(n) for c in range(k)]
    if workers > 1 and len(tasks) > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, _worker_init, (scene, rig, traj, options, out_dir)) as pool:
            for _ in pool.imap_unordered(_worker_task, tasks, chunksize=2):
                pass
    else:
        _worker_init(scene, rig, traj, options, out_dir)
        for task in tasks:
            _worker_task(task)
    times = traj.frame_times()
    poses = camera_poses(traj, rig, times + 0.0)
    for c in range(k):  # the capture time of camera c is t + offset_c
        poses[:, c] = camera_poses(traj, rig, times + options.offset(c))[:, c]
    for c, name in enumerate(rig.camera_names):
        write_tum(os.path.join(out_dir, "gt", f"{name}.txt"),
                  TumTrajectory.from_matrices(times, poses[:, c]),
                  header=f"{name}: world_from_cam, OpenCV axes, world z up; t = nominal frame time")
    write_tum(os.path.join(out_dir, "gt", "body.txt"),
              TumTrajectory.from_matrices(times, world_from_body(traj, times)),
              header="rig body frame (x right, y down, z forward), world_from_body")
    _json(os.path.join(out_dir, "rig.json"), {
        "cameras": list(rig.camera_names),
        "fps": traj.fps,
        "num_frames": n,
        "width": rig.width,
        "height": rig.height,
        "image_format": "png",
        "timestamps": [float(t) for t in times],
    })
    _json(os.path.join(out_dir, "gt", "intrinsics.json"), {
        name: {"fx": float(fx), "fy": float(fy), "cx": float(cx), "cy": float(cy),
               "width": rig.width, "height": rig.height}
        for name, (fx, fy, cx, cy) in zip(rig.camera_names, rig.intrinsics, strict=True)
    })
    central_from_cam = rig.central_from_cam()
    _json(os.path.join(out_dir, "gt", "rig.json"), {
        "rig": rig.name,
        "scene": scene.name,
        "scene_seed": scene.seed,
        "central_camera": rig.camera_names[rig.central],
        "central_index": rig.central,
        "world_frame": "metres, right-handed, z up, ground plane z = 0",
        "camera_axes": "OpenCV: x right, y down, z forward",
        "timestamps": "TUM t = nominal frame time i / fps; pose = true pose at t + time_offset_s",
        "depth": "float32 camera-frame z (m) of the pixel-centre ray; inf where only sky",
        "cameras": {
            name: {
                "central_from_cam": central_from_cam[c].tolist(),
                "cam_from_central": np.linalg.inv(central_from_cam[c]).tolist(),
                "body_from_cam": rig.body_from_cam[c].tolist(),
                "exposure_gain": options.gain(c),
                "time_offset_s": options.offset(c),
            }
            for c, name in enumerate(rig.camera_names)
        },
        "options": asdict(options),
        "meta": meta or {},
    })
    seconds = time.perf_counter() - start
    return {"out": out_dir, "frames": n, "cameras": k, "images": n * k,
            "seconds": round(seconds, 2)}
