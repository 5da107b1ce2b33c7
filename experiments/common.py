"""Shared plumbing for the experiment entry points: JAX setup, workdirs, scene resolution.

Kept out of the library on purpose: this is where configs turn into typed arguments.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np


def setup_jax() -> None:
    """CPU-friendly JAX defaults: the persistent compilation cache under ~/.cache/jaxrig."""
    import jax

    cache = os.environ.get("JAXRIG_COMPILATION_CACHE", os.path.expanduser("~/.cache/jaxrig/jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def prepare_workdir(workdir: str, config) -> str:
    """Create the workdir (a temp folder when empty) and save the resolved config in it."""
    workdir = workdir or tempfile.mkdtemp(prefix="jaxrig-")
    workdir = os.path.abspath(os.path.expanduser(workdir))
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "config.json"), "w") as f:
        f.write(config.to_json_best_effort(indent=2, sort_keys=True))
    return workdir


def resolve_scene(data) -> tuple[str, bool]:
    """Scene folder for a ``config.data`` block: the given path, or the built-in scene."""
    if data.path:
        path = os.path.abspath(os.path.expanduser(data.path))
        return path, False
    from jaxrig.io.builtin import ensure_synthetic_scene

    return ensure_synthetic_scene(data.cache_dir, data.scene, data.rig, data.frames,
                                  data.width, data.height, data.scene_seed)


def summarize_scene(path: str, stride: int = 1) -> dict:
    """Stream a scene once (one timestep in memory at a time) and describe it."""
    from jaxrig.io import open_scene, read_ground_truth

    scene = open_scene(path, stride=stride)
    means = np.zeros(len(scene.names))
    count = 0
    for frame in scene:
        means += [img.mean() / 255.0 for img in frame.images]
        count += 1
    summary = {
        "scene": path,
        "cameras": list(scene.names),
        "image_sizes": [list(s) for s in scene.image_sizes],
        "timesteps": count,
        "mean_intensity": [round(float(m), 4) for m in means / max(count, 1)],
    }
    if os.path.isdir(os.path.join(path, "gt")):
        gt = read_ground_truth(path, cameras=scene.names)
        traj = gt.trajectories[scene.names[0]]
        steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
        summary["gt_path_length_m"] = round(float(steps.sum()), 3)
        summary["gt_focal_px"] = [round(float(gt.intrinsics[n][0]), 3) for n in scene.names]
    return summary


def print_summary_table(summary: dict) -> None:
    """A short human-readable table on stdout (the JSON line follows it)."""
    print(f"scene      {summary['scene']}")
    print(f"timesteps  {summary['timesteps']}")
    for k, name in enumerate(summary["cameras"]):
        w, h = summary["image_sizes"][k]
        focal = summary.get("gt_focal_px", [None] * (k + 1))[k]
        extra = f"  gt focal {focal:.1f} px" if focal is not None else ""
        print(f"  {name:8s} {w}x{h}{extra}")
    if "gt_path_length_m" in summary:
        print(f"gt path    {summary['gt_path_length_m']:.1f} m")
