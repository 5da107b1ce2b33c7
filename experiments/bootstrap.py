"""Calibration-free rig bootstrap on a scene folder.

    python -m experiments.bootstrap SCENE --n_init 8 --json

Waits for more frames (`jaxrig.bootstrap.bootstrap_growing`, up to ``--max_frames``) when
the first ``n_init`` do not determine the rig.

Prints one JSON line ``{"central", "tree", "focal", "cam_from_central" ([qw,qx,qy,qz,tx,ty,tz]
per camera), "reproj_rmse_px", "num_points", "seconds", "seconds_warm", "status", "tum"}``
(plus ``"eval"`` against ``SCENE/gt`` when it exists) and writes the N_init central poses
(``world_from_cam``) as a TUM file. ``seconds`` is the first run (with compilation),
``seconds_warm`` a second run in the same process (``cpu_seconds`` / ``cpu_seconds_warm``
their process CPU time, ``loadavg`` the 1/5/15-minute load average at the end: the machine
may be shared). ``compiles`` / ``compile_seconds``: XLA backend compilations during the
first run and their summed duration (jax.monitoring; a persistent-cache hit is not one),
``compiles_warm`` those of the second (0 when every try reuses its executables).
"""

import json
import os
import sys
import tempfile
import time

import numpy as np
from absl import app, flags

_N_INIT = flags.DEFINE_integer("n_init", 8, "timesteps used by the bootstrap")
_STRIDE = flags.DEFINE_integer("stride", 1, "read every stride-th frame")
_JSON = flags.DEFINE_bool("json", False, "print only the JSON line")
_FEATURES = flags.DEFINE_enum("features", "sift", ["sift", "orb"], "feature extractor")
_MAX_FEATURES = flags.DEFINE_integer("max_features", 2000, "keypoints per image")
_CONTRAST = flags.DEFINE_float("contrast_threshold", 0.02, "SIFT contrast threshold")
_UPSCALE = flags.DEFINE_enum("sift_upscale", "opencv", ["opencv", "corrected", "precise"],
                             "SIFT's first-octave upscale (jaxrig.features)")
_TUM = flags.DEFINE_string("tum", "", "output TUM file (default: TMPDIR/<scene>_central.txt)")
_WARM = flags.DEFINE_bool("warm", True, "run twice and report the second run as seconds_warm")
_DROP = flags.DEFINE_bool("drop_unconnected", False, "drop cameras that overlap nothing")
_SEED = flags.DEFINE_integer("seed", 0, "RANSAC seed")
_MAX_FRAMES = flags.DEFINE_integer(
    "max_frames", 0, "wait for up to this many frames when the first n_init do not determine "
    "the rig (no parallax, or a focal length's standard deviation above max_focal_std): "
    "n_init, then n_init/2 more per attempt (0: 3 x n_init, the window the pipeline waits "
    "for; street/helmet5 seed 1 needs 24 frames at n_init 8)")
_CLOSE_LOOPS = flags.DEFINE_bool("close_loops", False,
                                  "link overlapping non-tree camera pairs before the joint BA")
_REFINE = flags.DEFINE_bool("refine_observations", True, "re-locate observations on "
                            "their point's anchor patch (homography ECC) before the joint BA")
_LAST_TRY = flags.DEFINE_float(
    "last_try_focal_factor", 3.0, "on the attempt with the last frames the focal gate is this "
    "many times looser, as the pipeline's last try (config.pose.last_try_focal_factor); "
    "<= 0: the same gate throughout")
_MIN_VIEWS = flags.DEFINE_integer("min_new_point_views", 3,
                                  "views a camera's own new track needs to become a point")
_MAX_FOCAL_STD = flags.DEFINE_float("max_focal_std", 0.003,
                                    "relative focal standard deviation that makes it wait "
                                    "(<= 0: never)")


def read_frames(scene: str, n: int, stride: int):
    """``(images[k][t], names, timestamps[t] of camera 0)``; swap for any other reader."""
    from jaxrig.io import open_scene

    sc = open_scene(scene, stride=stride, max_frames=n)
    frames = list(sc)
    images = [[f.images[k] for f in frames] for k in range(len(sc.names))]
    return images, list(sc.names), np.asarray([f.timestamps[0] for f in frames])


def evaluate(res, scene, names, stamps):
    """Errors against SCENE/gt (evaluation only; the bootstrap never reads it)."""
    from jaxrig import bootstrap as bs
    from jaxrig.io import read_ground_truth

    gt = read_ground_truth(scene, cameras=names)
    T = int(res.state.central_from_world.wxyz_xyz.shape[0])
    wfc = []
    for n in names:
        tr = gt.trajectories[n]
        idx = [int(np.argmin(np.abs(tr.timestamps - s))) for s in stamps[:T]]
        wfc.append(tr.matrices()[idx])
    err = bs.rig_errors(res.state, np.stack(wfc), [gt.intrinsics[n][0] for n in names])
    return {k: np.round(np.asarray(v), 5).tolist() for k, v in err.items()}


def main(argv):
    if len(argv) != 2:
        print("usage: python -m experiments.bootstrap SCENE [--n_init 8] [--json]", file=sys.stderr)
        return 2
    from experiments.common import setup_jax

    setup_jax()
    import jax

    compiles = []  # durations of XLA backend compilations

    def on_event(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    from jaxrig import bootstrap as bs
    from jaxrig import features as ft
    from jaxrig.io.tum import TumTrajectory, write_tum

    scene = os.path.abspath(argv[1])
    max_frames = _MAX_FRAMES.value or 3 * _N_INIT.value
    images, names, stamps = read_frames(scene, max(max_frames, _N_INIT.value), _STRIDE.value)
    cfg = bs.BootstrapConfig(n_init=_N_INIT.value, features=ft.FeatureConfig(
                                 _FEATURES.value, max_features=_MAX_FEATURES.value,
                                 contrast_threshold=_CONTRAST.value,
                                 sift_upscale=_UPSCALE.value),
                             drop_unconnected=_DROP.value, seed=_SEED.value,
                             close_loops=_CLOSE_LOOPS.value,
                             refine_observations=_REFINE.value,
                             min_new_point_views=_MIN_VIEWS.value,
                             max_focal_std=_MAX_FOCAL_STD.value if _MAX_FOCAL_STD.value > 0
                             else None)
    t0, c0 = time.perf_counter(), time.process_time()
    last_try = _LAST_TRY.value if _LAST_TRY.value > 0 else None
    res = bs.bootstrap_growing(images, cfg, names, last_try_focal_factor=last_try)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    n_compiles, compile_s = len(compiles), sum(compiles)
    warm = cpu_warm = None
    if _WARM.value and res.status == bs.Status.OK:
        t0, c0 = time.perf_counter(), time.process_time()
        res = bs.bootstrap_growing(images, cfg, names, last_try_focal_factor=last_try)
        warm, cpu_warm = time.perf_counter() - t0, time.process_time() - c0
    out = {"status": res.status.value, "seconds": round(seconds, 3),
           "cpu_seconds": round(cpu, 3), "compiles": n_compiles,
           "compile_seconds": round(compile_s, 3),
           "compiles_warm": len(compiles) - n_compiles if warm is not None else None,
           "seconds_warm": None if warm is None else round(warm, 3),
           # the box is shared: wall time moves with other load; CPU time and load say how much
           "cpu_seconds_warm": None if cpu_warm is None else round(cpu_warm, 3),
           "loadavg": [round(x, 2) for x in os.getloadavg()],
           "frames_tried": res.diagnostics.get("frames_tried"),
           "jit_shapes": res.diagnostics.get("jit_shapes"),
           "focal_std_rel": [round(x, 5) for x in res.diagnostics.get("focal_std_rel", [])],
           # cameras accepted only by the last try's looser gate (None: none)
           "loose_focal_gate": res.diagnostics.get("loose_focal_gate")}
    if res.status != bs.Status.OK:
        out["message"] = res.message
        print(json.dumps(out))
        return 0
    st = res.state
    tum = _TUM.value or os.path.join(tempfile.gettempdir(),
                                     os.path.basename(scene.rstrip("/")) + "_central.txt")
    world_from_central = bs.world_from_central_matrices(st)
    write_tum(tum, TumTrajectory.from_matrices(stamps[: len(world_from_central)],
                                               world_from_central),
              header=f"jaxrig bootstrap: central camera {names[res.tree.central]}")
    out.update({
        "central": res.tree.central,
        "tree": list(res.tree.parent),
        "focal": [round(float(f), 3) for f in np.asarray(st.rig.focal)],
        "cam_from_central": np.round(np.asarray(st.rig.cam_from_central.wxyz_xyz), 6).tolist(),
        "reproj_rmse_px": round(float(st.reproj_rmse_px), 4),
        "num_points": res.diagnostics["num_points"],
        "tum": tum,
    })
    if os.path.isdir(os.path.join(scene, "gt")):
        out["eval"] = evaluate(res, scene, names, stamps)
    if not _JSON.value:
        print(json.dumps(res.diagnostics.get("cameras", {}), indent=1))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    app.run(main)
