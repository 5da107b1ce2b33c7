"""A shrunken default for tests and smoke runs: few, small frames, oracle poses.

64x48 images have too few features for the calibration-free bootstrap, so the tiny
run uses ``pose.source = "gt"``; ``configs/tiny_track.py`` is the tracked variant on
slightly larger frames.
"""

from configs import default


def get_config():
    config = default.get_config()
    config.data.frames = 4
    config.data.width = 64
    config.data.height = 48
    config.data.test_every = 4
    config.data.test_offset = 2
    config.pose.source = "gt"
    config.depth.num_depths = 16
    config.depth.fill_stride = 4
    config.insert.max_samples = 256
    config.optim.iters_per_keyframe = 3
    config.optim.lod_factors = (2, 1)
    config.optim.gaussian_capacity = 4096
    config.optim.max_intersections = 0  # the renderer default (16 x capacity)
    config.optim.keyframe_capacity = 4
    config.checkpoint.every = 1
    config.export.colmap_points = 500
    config.export.video_fps = 2
    return config
