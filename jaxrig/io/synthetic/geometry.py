"""The synthetic scene as data: analytic primitives, materials and sky.

World frame of every synthetic scene: metres, right-handed, **z up**, ground plane
``z = 0``. (Cameras use OpenCV axes; see `jaxrig.camera`.)

Texture mapping. Every surface point gets metric coordinates ``(u, v)`` on its face
and texture coordinates ``s = u * su + ou``, ``t = v * sv + ov`` (``[0, 1)`` covers the
image once; materials with ``wrap`` repeat). On vertical faces ``u`` runs to the
right as seen from outside and ``v`` upwards from the face's bottom edge; the image
row is ``1 - t`` so row 0 is the top. Box faces, in the box's own frame (``p`` the hit
point relative to the centre, ``h`` the half size):

* faces normal to local x: ``u = h_y + p_y`` on +x, ``h_y - p_y`` on -x; ``v = h_z + p_z``
* faces normal to local y: ``u = h_x - p_x`` on +y, ``h_x + p_x`` on -y; ``v = h_z + p_z``
* faces normal to local z: ``u = h_x + p_x``, ``v = h_y + p_y`` (image row ``t``)

Cylinders are vertical: side ``u = r * (atan2(p_y, p_x) + pi)``, ``v = z - z0``; top cap
``u = p_x + r``, ``v = p_y + r``. The ground uses ``u = x``, ``v = y``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from jaxrig.io.synthetic.atlas import TextureAtlas

__all__ = ["Boxes", "Cylinders", "Scene", "Sky"]


@dataclass(frozen=True)
class Boxes:
    """``B`` boxes, each rotated by ``yaw`` about the world z axis.

    Attributes:
      centre: ``[B, 3]`` float32, world frame.
      half_size: ``[B, 3]`` float32, half extents along the box's local axes.
      yaw: ``[B]`` float32 radians; ``world_from_box`` rotates local x towards world y.
      material: ``[B, 3]`` int32, material of the faces normal to local x, y, z.
      tex_scale: ``[B, 3, 2]`` float32, ``(su, sv)`` per face group.
      tex_offset: ``[B, 3, 2]`` float32, ``(ou, ov)`` per face group.
    """

    centre: np.ndarray
    half_size: np.ndarray
    yaw: np.ndarray
    material: np.ndarray
    tex_scale: np.ndarray
    tex_offset: np.ndarray

    def __len__(self) -> int:
        return int(self.centre.shape[0])

    def corners(self) -> np.ndarray:
        """``[B, 8, 3]`` world-frame corners."""
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T
        local = signs[None] * self.half_size[:, None, :]
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1]
        y = s * local[..., 0] + c * local[..., 1]
        return np.stack([x, y, local[..., 2]], -1) + self.centre[:, None, :]


@dataclass(frozen=True)
class Cylinders:
    """``C`` vertical cylinders (poles, trunks, canopies) with a top cap.

    Attributes:
      base: ``[C, 3]`` float32, centre of the bottom disc, world frame.
      radius: ``[C]`` float32.
      height: ``[C]`` float32.
      material: ``[C, 2]`` int32, (side, top cap).
      tex_scale: ``[C, 2, 2]`` float32, ``(su, sv)`` for side and cap.
      tex_offset: ``[C, 2, 2]`` float32.
    """

    base: np.ndarray
    radius: np.ndarray
    height: np.ndarray
    material: np.ndarray
    tex_scale: np.ndarray
    tex_offset: np.ndarray

    def __len__(self) -> int:
        return int(self.base.shape[0])

    def corners(self) -> np.ndarray:
        """``[C, 8, 3]`` corners of each cylinder's axis-aligned bounding box."""
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [0, 1], indexing="ij")).reshape(3, 8).T
        r, h = self.radius[:, None], self.height[:, None]
        off = np.stack([signs[None, :, 0] * r, signs[None, :, 1] * r, signs[None, :, 2] * h], -1)
        return self.base[:, None, :] + off


@dataclass(frozen=True)
class Sky:
    """Sky at infinity: a smooth gradient in the ray's elevation plus a soft sun glow.

    Attributes:
      horizon, zenith: ``[3]`` RGB at elevation 0 and 90 degrees.
      sun_direction: ``[3]`` unit vector towards the sun, world frame; also the light
        direction for Lambertian shading.
    """

    horizon: np.ndarray
    zenith: np.ndarray
    sun_direction: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """A whole synthetic scene: geometry, materials, lighting. Built by `build_scene`.

    Attributes:
      name: scene kind, e.g. ``"street"``.
      seed: the seed it was built from.
      boxes, cylinders: the primitives.
      ground_material: material of the ground plane ``z = 0``.
      ground_tex_scale, ground_tex_offset: ``[2]`` float32 ``(su, sv)``, ``(ou, ov)``.
      atlas: all textures.
      sky: sky and sun.
      layout: scene facts the trajectories use (``length``, ``width``, ``altitude``...).
    """

    name: str
    seed: int
    boxes: Boxes
    cylinders: Cylinders
    ground_material: int
    ground_tex_scale: np.ndarray
    ground_tex_offset: np.ndarray
    atlas: TextureAtlas
    sky: Sky
    layout: dict = field(default_factory=dict)
