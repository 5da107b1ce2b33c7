"""Street scenes (the default): 10 iterations per keyframe, 3-camera front rig."""

from configs import default


def get_config():
    return default.get_config()
