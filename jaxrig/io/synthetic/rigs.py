"""Camera rig presets: mounting poses and per-camera intrinsics.

Frames. The rig *body* frame moves along the trajectory; its axes follow OpenCV's
camera convention for a level, forward-looking camera: x right, y down, z forward
(the direction of travel). ``body_from_cam[k]`` places camera k (OpenCV axes) in it.
The *central* camera is the reference for the relative transforms a reconstruction
estimates: ``central_from_cam[k] = inv(body_from_cam[central]) @ body_from_cam[k]``.

Presets (yaw > 0 turns right, pitch > 0 looks down; small seeded mounting jitter):

* ``front3``: 3 cameras at yaw -50, 0, +50 deg (left, middle, right), horizontal FOV
  about 80 deg; central = cam1 (the middle one).
* ``helmet5``: 5 cameras at yaw 0, 72, 144, 216, 288 deg, FOV about 100 deg;
  central = cam0 (yaw 0, looking forward).
* ``drone2``: cam0 looks straight down (nadir), cam1 pitched 55 deg down looking
  forward, FOV about 75 deg, overlapping; central = cam0.

Camera centres are 5-20 cm apart; focal lengths differ per camera by up to about
+-8 % around the preset's nominal value (square pixels, principal point at the image
centre, no distortion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RIG_NAMES", "SyntheticRig", "make_rig"]

RIG_NAMES = ("front3", "helmet5", "drone2")

# name: (yaw deg per camera, pitch deg per camera, horizontal fov deg, radius m, central)
_PRESETS = {
    "front3": ((-50.0, 0.0, 50.0), (0.0, 0.0, 0.0), 80.0, 0.10, 1),
    "helmet5": ((0.0, 72.0, 144.0, 216.0, 288.0), (0.0,) * 5, 100.0, 0.09, 0),
    "drone2": ((0.0, 0.0), (90.0, 55.0), 75.0, 0.0, 0),
}


@dataclass(frozen=True)
class SyntheticRig:
    """A camera rig.

    Attributes:
      name: preset name.
      camera_names: ``K`` names, ``cam0 .. cam{K-1}`` (the folder names on disk).
      central: index of the central camera.
      body_from_cam: ``[K, 4, 4]`` float64, camera k (OpenCV axes) in the body frame.
      intrinsics: ``[K, 4]`` float64 ``(fx, fy, cx, cy)`` in pixels.
      width, height: image size in pixels, the same for every camera.
    """

    name: str
    camera_names: tuple[str, ...]
    central: int
    body_from_cam: np.ndarray
    intrinsics: np.ndarray
    width: int
    height: int

    def __len__(self) -> int:
        return len(self.camera_names)

    def central_from_cam(self) -> np.ndarray:
        """``[K, 4, 4]``: each camera in the central camera's frame (identity at central)."""
        return np.linalg.inv(self.body_from_cam[self.central])[None] @ self.body_from_cam


def _rot_y(a: float) -> np.ndarray:
    """Rotation about y (down): positive turns z (forward) towards x (right)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_x(a: float) -> np.ndarray:
    """Rotation about x (right): positive turns z (forward) towards +y (down)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_rig(name: str, seed: int = 0, width: int = 320, height: int = 240) -> SyntheticRig:
    """The rig preset ``name`` (one of `RIG_NAMES`) for images of ``width x height``.

    The seed varies the focal lengths (their order and a +-1 % jitter) and a small
    mounting jitter (about 1 deg, 1-2 cm).
    """
    if name not in _PRESETS:
        raise ValueError(f"unknown rig {name!r}; valid rigs: {', '.join(RIG_NAMES)}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    yaws, pitches, hfov, radius, central = _PRESETS[name]
    k = len(yaws)
    rng = np.random.default_rng([seed, 7, k])
    nominal = width / 2.0 / np.tan(np.deg2rad(hfov) / 2)
    factors = 1.0 + rng.permutation(np.linspace(-0.08, 0.08, k)) + rng.uniform(-0.01, 0.01, k)
    body_from_cam = np.tile(np.eye(4), (k, 1, 1))
    for i, (yaw, pitch) in enumerate(zip(yaws, pitches, strict=True)):
        jit = np.deg2rad(rng.normal(0, 0.7, 3))
        rot = _rot_y(np.deg2rad(yaw) + jit[0]) @ _rot_x(np.deg2rad(pitch) + jit[1]) @ _rot_z(jit[2])
        a = np.deg2rad(yaw)
        centre = radius * np.array([np.sin(a), 0.0, np.cos(a)])
        if name == "drone2":
            centre = np.array([0.0, 0.0, 0.12 * i])
        centre = centre + rng.normal(0, [0.008, 0.015, 0.008])
        body_from_cam[i, :3, :3] = rot
        body_from_cam[i, :3, 3] = centre
    focal = nominal * factors
    intrinsics = np.stack([focal, focal, np.full(k, width / 2.0), np.full(k, height / 2.0)], -1)
    return SyntheticRig(
        name=name,
        camera_names=tuple(f"cam{i}" for i in range(k)),
        central=central,
        body_from_cam=body_from_cam,
        intrinsics=intrinsics,
        width=int(width),
        height=int(height),
    )
