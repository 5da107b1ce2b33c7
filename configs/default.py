"""Default configuration: the built-in synthetic street scene seen by a 3-camera rig.

Every other config derives from this one (``configs/tiny.py``). Override any field
from the command line: ``--config.data.frames=30``.
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0

    config.data = ml_collections.ConfigDict()
    # Path to a scene in jaxrig's rig layout. Empty: use the built-in synthetic scene,
    # generated once into `data.cache_dir`.
    config.data.path = ""
    config.data.cache_dir = "~/.cache/jaxrig/scenes"
    config.data.scene = "street"
    config.data.rig = "front3"
    config.data.frames = 60
    config.data.width = 320
    config.data.height = 240
    config.data.scene_seed = 0
    config.data.stride = 1
    return config
