"""Online rig tracking on a scene folder (bootstrap, then one rig timestep at a time).

    python -m experiments.track SCENE --out DIR [--single_ba] [--max_frames 120]

Writes ``DIR/cam{k}.txt`` (TUM, ``world_from_cam``, every timestep, the online estimate)
and prints one JSON line ``{"timesteps", "keyframes", "lost", "ms_per_timestep",
"ms_breakdown", ...}``; ``ms_per_timestep`` is the mean over the tracked timesteps after
the first ``--warmup`` (compilation). With ``SCENE/gt`` it adds ``"eval"``: central and
per-camera ATE (Sim(3), % of the GT path length) and RPE.
"""

import os

# Small host matrices (descriptor distances, triangulation): a multi-threaded BLAS spins
# against XLA's threads on a busy CPU (measured 15x slower for a 300x128x300 product).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json  # noqa: E402
import sys

import numpy as np
from absl import app, flags

_OUT = flags.DEFINE_string("out", "", "output folder for the TUM files (default: none)")
_MAX = flags.DEFINE_integer("max_frames", 0, "timesteps read (0: all)")
_N_INIT = flags.DEFINE_integer("n_init", 8, "bootstrap timesteps")
_SINGLE = flags.DEFINE_bool("single_ba", False, "ablation: track each camera independently")
_WINDOW = flags.DEFINE_bool("window_ba", True, "windowed refinement after each keyframe")
_RANDOM = flags.DEFINE_bool("random_camera_grad", False, "paper's random-camera LM speed-up")
_WARMUP = flags.DEFINE_integer("warmup", 5, "tracked timesteps excluded from the timing")
_SEED = flags.DEFINE_integer("seed", 0, "RANSAC seed")
_CONFIG = flags.DEFINE_string("config", "", "further TrackConfig fields as JSON, e.g. "
                              "'{\"keyframe_disp_px\": 20}'")


def run(scene, out_dir="", max_frames=0, n_init=8, warmup=5, seed=0, **overrides):
    """Track SCENE; returns the JSON-able summary (and writes TUM files into ``out_dir``)."""
    from jaxrig import bootstrap as bs
    from jaxrig import tracking as tk
    from jaxrig.io import open_scene
    from jaxrig.io.tum import TumTrajectory, write_tum

    sc = open_scene(scene, max_frames=max_frames or None)
    names = list(sc.names)
    stamps = []

    def frames():
        for fr in sc:
            stamps.append(fr.timestamps[0])
            yield fr.images

    cfg = tk.TrackConfig(seed=seed, **overrides)
    state, _, outs = tk.track_sequence(frames(), bs.BootstrapConfig(n_init=n_init, seed=seed),
                                       cfg, names)
    ts, _, cams = state.trajectory()
    wfc = tk._inv(cams)  # [T, K, 4, 4] world_from_cam
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        for k, n in enumerate(names):
            write_tum(os.path.join(out_dir, f"{n}.txt"),
                      TumTrajectory.from_matrices(np.asarray(stamps)[ts], wfc[:, k]),
                      header=f"jaxrig tracking ({'single' if cfg.single_ba else 'rig'} BA)")
    timed = outs[warmup:] or outs
    keys = ("features", "matching", "ransac", "ba", "keyframe", "triangulation", "window_ba")
    summary = {
        "timesteps": len(ts), "keyframes": len(state.keyframe_timesteps),
        "lost": int(sum(o.lost for o in outs)),
        "ms_per_timestep": round(float(np.mean([o.ms["total"] for o in timed])), 2),
        "ms_median": round(float(np.median([o.ms["total"] for o in timed])), 2),
        "cpu_ms_per_timestep": round(float(np.mean([o.ms["cpu"] for o in timed])), 2),
        "ms_breakdown": {k: round(float(np.mean([o.ms.get(k, 0.0) for o in timed])), 2)
                         for k in keys},
        # CPU time of the process while each stage ran (all threads; an asynchronously
        # dispatched window BA is counted in the stages it overlaps).
        "cpu_ms_breakdown": {k: round(float(np.mean([o.ms.get("cpu_" + k, 0.0) for o in timed])),
                                      2) for k in keys},
        "keyframe_reasons": {r: sum(o.info.get("keyframe_reason") == r for o in outs)
                             for r in sorted({o.info.get("keyframe_reason") for o in outs})},
        "load": [round(x, 2) for x in os.getloadavg()],
        "single_ba": cfg.single_ba,
    }
    if os.path.isdir(os.path.join(scene, "gt")):
        summary["eval"] = evaluate(scene, names, np.asarray(stamps)[ts], wfc, state.central)
    return summary


def evaluate(scene, names, stamps, wfc, central):
    """ATE (Sim(3)) in % of the GT path, central and per camera; RPE of the central camera."""
    from jaxrig import metrics
    from jaxrig.io import read_ground_truth
    from jaxrig.io.tum import TumTrajectory

    gt = read_ground_truth(scene, cameras=names)
    res = {"ate_pct": [], "rpe_trans_pct": []}
    for k, n in enumerate(names):
        ref = gt.trajectories[n]
        path = float(np.sum(np.linalg.norm(np.diff(ref.positions, axis=0), axis=1)))
        m = metrics.evaluate_trajectory(TumTrajectory.from_matrices(stamps, wfc[:, k]), ref)
        res["ate_pct"].append(round(100 * m.ate_rmse / path, 4))
        res["rpe_trans_pct"].append(round(100 * m.rpe_trans_rmse / path, 5))
    res["central_ate_pct"] = res["ate_pct"][central]
    res["max_camera_ate_pct"] = max(res["ate_pct"])
    return res


def main(argv):
    if len(argv) != 2:
        print("usage: python -m experiments.track SCENE --out DIR", file=sys.stderr)
        return 2
    from experiments.common import setup_jax

    setup_jax()
    from jaxrig.bootstrap import BootstrapError
    from jaxrig.tracking import TrackingError

    try:
        summary = run(os.path.abspath(argv[1]), _OUT.value, _MAX.value, _N_INIT.value,
                      _WARMUP.value, _SEED.value, single_ba=_SINGLE.value,
                      window_ba=_WINDOW.value, random_camera_grad=_RANDOM.value,
                      **(json.loads(_CONFIG.value) if _CONFIG.value else {}))
    except (BootstrapError, TrackingError) as e:
        # E.g. a camera the bootstrap cannot register in the first n_init frames: say so
        # (try a larger --n_init) instead of a traceback.
        print(json.dumps({"error": type(e).__name__, "message": str(e)}))
        return 1
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    app.run(main)
