"""Synthetic rig scenes with ground truth, ray-cast from analytic geometry.

Independent of the splatting code; the test bed for jaxrig. Typical use::

    scene = build_scene("street", seed=0)
    rig = make_rig("front3", seed=0, width=320, height=240)
    traj = trajectory(scene, num_frames=60, fps=4.0, seed=0)
    write_scene("out/street", scene, rig, traj, CaptureOptions())
    rgb, depth = render_view(scene, cam_from_world, intrinsics, 320, 240)  # any pose

Frames: world metres with z up (ground z = 0); cameras OpenCV (x right, y down, z
forward); rig body frame OpenCV-like (z = direction of travel). See the modules:
`scenes`, `rigs`, `trajectory`, `raycast`, `writer`, `textures`, `atlas`, `geometry`.
"""

from jaxrig.io.synthetic.geometry import Boxes, Cylinders, Scene, Sky
from jaxrig.io.synthetic.raycast import render_image, render_view, visible_primitives
from jaxrig.io.synthetic.rigs import RIG_NAMES, SyntheticRig, make_rig
from jaxrig.io.synthetic.scenes import SCENE_NAMES, SceneBuilder, build_scene
from jaxrig.io.synthetic.trajectory import RigTrajectory, trajectory, world_from_body
from jaxrig.io.synthetic.writer import CaptureOptions, camera_poses, capture_frame, write_scene

__all__ = [
    "RIG_NAMES",
    "SCENE_NAMES",
    "Boxes",
    "CaptureOptions",
    "Cylinders",
    "SyntheticRig",
    "RigTrajectory",
    "Scene",
    "SceneBuilder",
    "Sky",
    "build_scene",
    "camera_poses",
    "capture_frame",
    "make_rig",
    "render_image",
    "render_view",
    "trajectory",
    "visible_primitives",
    "world_from_body",
    "write_scene",
]
