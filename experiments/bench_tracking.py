"""Tracking peer comparison: jaxrig online tracking vs pycolmap incremental mapping.

    python -m experiments.bench_tracking SCENE [--max_frames 120] [--window 3] [--colmap_threads 1]

Both see the same images (all cameras, all timesteps). jaxrig: bootstrap + online
tracking (`experiments.track.run`). COLMAP (pycolmap): SIFT extraction (one camera model
per camera folder), matching of the pairs a video pipeline would use (every camera pair of
a timestep, and every camera pair across ``--window`` timesteps), incremental mapping,
largest model kept. Both are aligned to ``SCENE/gt`` with Sim(3) per camera; prints one
JSON line each: ``{"method", "ate_pct" [K], "central_ate_pct", "rpe_trans_pct" [K],
"registered", "images", "wall_s", "cpu_s", ...}`` (``cpu_s``: process CPU time, all
threads; jaxrig's includes its bootstrap and JAX compilation, as its ``wall_s`` does).
"""

import os

# Small host matrices (descriptor distances, triangulation): a multi-threaded BLAS spins
# against XLA's threads on a busy CPU (measured 15x slower for a 300x128x300 product).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json  # noqa: E402
import sys
import tempfile
import time

import numpy as np
from absl import app, flags

from experiments import track  # also defines --max_frames, --single_ba, --seed, ...

_WINDOW = flags.DEFINE_integer("window", 3, "COLMAP: timesteps matched across")
_SKIP_JAXRIG = flags.DEFINE_bool("skip_jaxrig", False, "only run COLMAP")
_SKIP_COLMAP = flags.DEFINE_bool("skip_colmap", False, "only run jaxrig")
_COLMAP_THREADS = flags.DEFINE_integer(
    "colmap_threads", -1, "COLMAP threads for extraction, matching and mapping (-1: all "
    "cores, the wall-time comparison; 1: reproducible, its ATE is the same on every run)")


def _cam_from_world(image) -> np.ndarray:
    cfw = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    M = np.eye(4)
    M[:3] = np.asarray(cfw.matrix())
    return M


def run_colmap(scene: str, names, T: int, window: int, threads: int = -1,
               seed: int = 0) -> dict:
    """pycolmap on the same images (`experiments.common.colmap_options`: ``threads`` for
    all three stages, seeded; with ``threads=1`` the result is reproducible)."""
    import pycolmap

    from experiments.common import colmap_options

    work = tempfile.mkdtemp(prefix="jaxrig-colmap-")
    db = os.path.join(work, "db.db")
    files = {n: sorted(os.listdir(os.path.join(scene, n)))[:T] for n in names}
    image_names = [f"{n}/{files[n][t]}" for t in range(T) for n in names]
    pairs = []
    for t in range(T):
        for t2 in range(t, min(T, t + window + 1)):
            for a in names:
                for b in names:
                    if (t2, b) > (t, a):
                        pairs.append(f"{a}/{files[a][t]} {b}/{files[b][t2]}")
    with open(os.path.join(work, "pairs.txt"), "w") as f:
        f.write("\n".join(pairs) + "\n")
    t0 = time.perf_counter()
    c0 = time.process_time()
    opts = colmap_options(threads, seed)
    pycolmap.extract_features(db, scene, image_names=image_names,
                              camera_mode=pycolmap.CameraMode.PER_FOLDER,
                              extraction_options=opts["extraction"])
    t1 = time.perf_counter()
    pycolmap.match_image_pairs(db, pairing_options=pycolmap.ImportedPairingOptions(
        match_list_path=os.path.join(work, "pairs.txt")), matching_options=opts["matching"])
    t2 = time.perf_counter()
    models = pycolmap.incremental_mapping(db, scene, os.path.join(work, "sparse"),
                                          options=opts["mapping"])
    t3 = time.perf_counter()
    out = {"method": "pycolmap", "threads": threads, "images": len(image_names),
           "pairs": len(pairs),
           "wall_s": round(t3 - t0, 2), "cpu_s": round(time.process_time() - c0, 2),
           "load": [round(x, 2) for x in os.getloadavg()], "extract_s": round(t1 - t0, 2),
           "match_s": round(t2 - t1, 2), "map_s": round(t3 - t2, 2), "models": len(models)}
    if not models:
        out["registered"] = 0
        return out
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    out["registered"] = int(rec.num_reg_images())
    poses = {im.name: np.linalg.inv(_cam_from_world(im)) for im in rec.images.values()
             if getattr(im, "has_pose", True)}
    # Timesteps registered for every camera (the evaluation needs one pose per camera).
    ts = [t for t in range(T) if all(f"{n}/{files[n][t]}" in poses for n in names)]
    out["timesteps_all_cameras"] = len(ts)
    if len(ts) >= 3:
        wfc = np.stack([[poses[f"{n}/{files[n][t]}"] for n in names] for t in ts])
        from jaxrig.io import open_scene

        stamps = open_scene(scene).timestamps()[np.asarray(ts), 0]
        central = int(json.load(open(os.path.join(scene, "gt", "rig.json")))["central_index"])
        out.update(track.evaluate(scene, names, stamps, wfc, central))
    return out


def main(argv):
    if len(argv) != 2:
        print("usage: python -m experiments.bench_tracking SCENE", file=sys.stderr)
        return 2
    from experiments.common import setup_jax
    from jaxrig.io import open_scene

    setup_jax()
    scene = os.path.abspath(argv[1])
    sc = open_scene(scene, max_frames=flags.FLAGS.max_frames or None)
    names, T = list(sc.names), len(sc)
    if not _SKIP_JAXRIG.value:
        t0 = time.perf_counter()
        c0 = time.process_time()
        over = json.loads(flags.FLAGS.config) if flags.FLAGS.config else {}
        res = track.run(scene, max_frames=T, n_init=flags.FLAGS.n_init, seed=flags.FLAGS.seed,
                        single_ba=flags.FLAGS.single_ba, **over)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        ev = res.pop("eval", {})
        print(json.dumps({"method": "jaxrig", "images": T * len(names), "registered":
                          (res["timesteps"] - res["lost"]) * len(names),
                          "wall_s": round(wall, 2), "cpu_s": round(cpu, 2), **ev, **res}),
              flush=True)
    if not _SKIP_COLMAP.value:
        print(json.dumps(run_colmap(scene, names, T, _WINDOW.value, _COLMAP_THREADS.value,
                                    flags.FLAGS.seed)), flush=True)
    return 0


if __name__ == "__main__":
    app.run(main)
