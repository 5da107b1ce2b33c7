"""Trajectory evaluation in the style of ``evo_ape`` / ``evo_rpe``.

    python -m experiments.eval_traj EST.txt GT.txt --align sim3 --delta 1

Reads two TUM files (``world_from_cam``), associates them by timestamp (as evo,
tolerance ``--t_max_diff``), aligns the estimate (``--align none|se3|sim3``) and
prints one JSON line::

    {"n": ..., "ate_rmse": ..., "rpe_trans_rmse": ..., "rpe_rot_rmse_deg": ..., "scale": ...}

Bad input (missing file, malformed line, fewer than 3 shared timestamps)
prints one line to stderr and exits with status 1.
"""

import json
import sys

from absl import app, flags

from jaxrig import metrics
from jaxrig.io.tum import read_tum

_ALIGN = flags.DEFINE_enum("align", "sim3", ["none", "se3", "sim3"], "Umeyama alignment.")
_DELTA = flags.DEFINE_integer("delta", 1, "RPE frame delta (consecutive pairs).", lower_bound=1)
_T_MAX_DIFF = flags.DEFINE_float("t_max_diff", 0.01, "Max. timestamp difference (s).")
_T_OFFSET = flags.DEFINE_float("t_offset", 0.0, "Constant offset added to EST timestamps (s).")


def main(argv):
    if len(argv) != 3:
        print("usage: python -m experiments.eval_traj EST.txt GT.txt [--flags]", file=sys.stderr)
        return 2
    try:
        est, ref = read_tum(argv[1]), read_tum(argv[2])
        res = metrics.evaluate_trajectory(
            est,
            ref,
            align=_ALIGN.value,
            delta=_DELTA.value,
            max_diff=_T_MAX_DIFF.value,
            offset=_T_OFFSET.value,
        )
    except (OSError, ValueError) as e:
        msg = " ".join(str(e).split()) or type(e).__name__
        print(f"eval_traj: error: {msg}", file=sys.stderr)
        return 1
    print(json.dumps(res.as_dict()))
    return 0


if __name__ == "__main__":
    app.run(main)
