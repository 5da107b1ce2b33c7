"""Tiny variant with the real method (bootstrap + tracking) on 160x120 frames."""

from configs import tiny


def get_config():
    config = tiny.get_config()
    config.data.frames = 12
    config.data.width = 160
    config.data.height = 120
    config.data.test_every = 6
    config.data.test_offset = 3
    config.pose.source = "track"
    config.optim.keyframe_capacity = 8
    return config
