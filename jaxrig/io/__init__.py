"""Readers and writers: rig scenes on disk, trajectories, synthetic scenes."""

from jaxrig.io.colmap import export_colmap as export_colmap
from jaxrig.io.ply import read_ply as read_ply
from jaxrig.io.ply import write_ply as write_ply
from jaxrig.io.scene import RigScene as RigScene
from jaxrig.io.scene import open_scene as open_scene
from jaxrig.io.scene import read_ground_truth as read_ground_truth
