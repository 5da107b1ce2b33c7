"""A shrunken default for tests and smoke runs: few, small frames."""

from configs import default


def get_config():
    config = default.get_config()
    config.data.frames = 4
    config.data.width = 64
    config.data.height = 48
    return config
