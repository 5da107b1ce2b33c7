"""Generate a synthetic rig scene with ground truth in jaxrig's layout.

python -m experiments.make_scene --scene street --rig front3 --frames 60 \
    --width 320 --height 240 --seed 0 --out /tmp/street
Prints one JSON line: the summary (images written, seconds).
"""

import json
import os
import time

import jax
import numpy as np
from absl import app, flags

from jaxrig.io import synthetic

_SCENE = flags.DEFINE_string("scene", "street", f"one of {', '.join(synthetic.SCENE_NAMES)}")
_RIG = flags.DEFINE_string("rig", "front3", f"one of {', '.join(synthetic.RIG_NAMES)}")
_FRAMES = flags.DEFINE_integer("frames", 60, "number of rig timesteps")
_WIDTH = flags.DEFINE_integer("width", 320, "image width (px)")
_HEIGHT = flags.DEFINE_integer("height", 240, "image height (px)")
_FPS = flags.DEFINE_float("fps", 4.0, "frame rate of the sequence")
_SEED = flags.DEFINE_integer("seed", 0, "seeds layout, textures, rig jitter, trajectory, noise")
_OUT = flags.DEFINE_string("out", None, "output folder", required=True)
_GAINS = flags.DEFINE_string(
    "exposure_gains", "", "per-camera gains 'g0,g1,...', 'random' (0.75-1.15), or '' (all 1)")
_OFFSET = flags.DEFINE_float("time_offset", 0.0, "capture-time offset (s) of one camera")
_OFFSET_CAM = flags.DEFINE_integer("time_offset_camera", -1, "camera with the offset (-1: last)")
_BLUR = flags.DEFINE_integer("motion_blur_samples", 1, "sub-frames averaged per image (1: off)")
_EXPOSURE = flags.DEFINE_float("exposure_time", 0.02, "seconds spanned by the motion blur")
_NOISE = flags.DEFINE_float("noise_sigma", 0.0, "Gaussian sensor noise std on [0, 1] values")
_SS = flags.DEFINE_integer("supersample", 3, "odd samples per pixel side (anti-aliasing)")
_WORKERS = flags.DEFINE_integer(
    "workers", 0, "rendering processes (0: 2 on CPU, 1 on an accelerator)")


def _gains(spec: str, k: int, seed: int):
    if not spec:
        return None
    if spec == "random":
        return tuple(np.random.default_rng([seed, 5]).uniform(0.75, 1.15, k).round(3).tolist())
    return tuple(float(g) for g in spec.split(","))


def main(argv):
    del argv
    # Persistent compilation cache (as tests/conftest.py); the env var reaches the workers.
    cache = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser(
        os.environ.get("JAXRIG_COMPILATION_CACHE", "~/.cache/jaxrig/jax")))
    jax.config.update("jax_compilation_cache_dir", cache)
    for name, val in (("frames", _FRAMES.value), ("width", _WIDTH.value),
                      ("height", _HEIGHT.value)):
        if val <= 0:
            raise app.UsageError(f"--{name} must be positive, got {val}")
    start = time.perf_counter()
    scene = synthetic.build_scene(_SCENE.value, _SEED.value)
    rig = synthetic.make_rig(_RIG.value, _SEED.value, _WIDTH.value, _HEIGHT.value)
    traj = synthetic.trajectory(scene, _FRAMES.value, _FPS.value, _SEED.value)
    offsets = None
    if _OFFSET.value:
        if not -len(rig) <= _OFFSET_CAM.value < len(rig):
            raise app.UsageError(f"--time_offset_camera {_OFFSET_CAM.value}: rig {rig.name} "
                                 f"has cameras 0..{len(rig) - 1}")
        offsets = [0.0] * len(rig)
        offsets[_OFFSET_CAM.value] = _OFFSET.value
    options = synthetic.CaptureOptions(
        exposure_gains=_gains(_GAINS.value, len(rig), _SEED.value),
        time_offsets=None if offsets is None else tuple(offsets),
        motion_blur_samples=_BLUR.value,
        exposure_time=_EXPOSURE.value if _BLUR.value > 1 else 0.0,
        noise_sigma=_NOISE.value,
        supersample=_SS.value,
        seed=_SEED.value,
    )
    meta = {"scene": _SCENE.value, "rig": _RIG.value, "seed": _SEED.value}
    workers = _WORKERS.value or (min(2, os.cpu_count() or 1) if jax.default_backend() == "cpu"
                                 else 1)
    summary = synthetic.write_scene(_OUT.value, scene, rig, traj, options, meta, workers)
    summary.update(total_seconds=round(time.perf_counter() - start, 2), workers=workers)
    print(json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
