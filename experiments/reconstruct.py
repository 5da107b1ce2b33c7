"""jaxrig's main job.

    python -m experiments.reconstruct --config=configs/default.py --workdir=DIR


With no ``--config.data.path`` it uses the built-in synthetic street/front3 scene
(generated into ``data.cache_dir`` on first use). At this stage of the project the job
streams the scene through the rig reader and prints a summary (cameras, frames, sizes,
ground-truth path length); the on-the-fly reconstruction plugs in here. Every config
field can be overridden: ``--config.data.frames=30``.
"""

import json
import os
import sys
import time

from absl import app, flags
from ml_collections import config_flags

from experiments import common

_CONFIG = config_flags.DEFINE_config_file("config", "configs/default.py", "experiment config")
_WORKDIR = flags.DEFINE_string("workdir", "", "output folder (default: a temp folder)")


def main(argv):
    del argv
    common.setup_jax()
    config = _CONFIG.value
    workdir = common.prepare_workdir(_WORKDIR.value, config)
    start = time.perf_counter()
    try:
        path, generated = common.resolve_scene(config.data)
        summary = common.summarize_scene(path, stride=config.data.stride)
    except (ValueError, OSError) as e:  # SceneError is a ValueError: one clear line
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    summary.update(generated=generated, workdir=workdir,
                   seconds=round(time.perf_counter() - start, 3))
    with open(os.path.join(workdir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    common.print_summary_table(summary)
    print(json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
