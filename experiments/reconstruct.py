"""jaxrig's main job: on-the-fly reconstruction of a rig stream.

    python -m experiments.reconstruct --config=configs/default.py --workdir=DIR

With no ``--config.data.path`` it reconstructs the built-in synthetic street/front3
scene (generated into ``data.cache_dir`` on first use). Every config field can be
overridden: ``--config.pose.source=gt --config.data.frames=30``.

Writes into DIR: ``config.json``, ``log.jsonl`` (one line per keyframe), ``metrics.json``
(updated at each checkpoint), ``checkpoints/`` (orbax), and the exports
``point_cloud.ply``, ``colmap/``, ``trajectory/<cam>.txt``, ``rig.json``, ``renders/``,
``flythrough.mp4``. Rerunning on the same DIR resumes from the latest checkpoint (a
DIR made with a different config refuses, naming the keys). Ctrl-C writes a
checkpoint and the exports of what exists, then exits with 130. Bad input is one
line on stderr and exit code 2. The last stdout line is the metrics as JSON.
"""

import json
import os
import signal
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from experiments import common

_CONFIG = config_flags.DEFINE_config_file("config", "configs/default.py", "experiment config")
_WORKDIR = flags.DEFINE_string("workdir", "", "output folder (default: a temp folder)")


def main(argv):
    del argv
    logging.set_verbosity(logging.WARNING)  # orbax logs every checkpoint step at INFO

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    # SIGTERM (kill, timeouts) and SIGINT (also when started in the background by a
    # non-interactive shell, which ignores it) both mean: checkpoint, export, exit 130
    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)
    common.setup_jax()
    config = _CONFIG.value
    workdir = _WORKDIR.value or common.prepare_workdir("", config)
    workdir = os.path.abspath(os.path.expanduser(workdir))
    os.makedirs(workdir, exist_ok=True)
    from jaxrig.checkpoint import CheckpointWriteError, ConfigMismatchError

    try:
        metrics = common.run_job(config, workdir, log=lambda s: print(s, file=sys.stderr))
    except KeyboardInterrupt as e:
        print(f"interrupted ({e})" if str(e) else "interrupted", file=sys.stderr)
        sys.exit(130)
    except (ValueError, OSError, common.JobError, ConfigMismatchError,
            CheckpointWriteError) as e:  # SceneError is a ValueError: one clear line
        msg = " ".join(str(e).split())
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(2)
    common.print_final_table(metrics)
    metrics.pop("per_view", None)
    metrics["workdir"] = workdir
    print(json.dumps(metrics))


if __name__ == "__main__":
    app.run(main)
