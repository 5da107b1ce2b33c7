"""The default scene with oracle (ground-truth) poses: isolates mapping quality."""

from configs import default


def get_config():
    config = default.get_config()
    config.pose.source = "gt"
    return config
