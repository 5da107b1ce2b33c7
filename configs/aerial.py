"""Aerial scenes: the synthetic aerial scene under a 2-camera drone rig, 60 iterations
per keyframe (the paper's aerial budget), deeper sweep range."""

from configs import default


def get_config():
    config = default.get_config()
    config.data.scene = "aerial"
    config.data.rig = "drone2"
    config.optim.iters_per_keyframe = 60
    config.depth.min_depth = 5.0
    config.depth.max_depth = 1000.0
    return config
