"""The built-in default scenes: synthetic rig scenes generated once into a cache folder.

`ensure_synthetic_scene` is what lets ``python -m experiments.reconstruct`` run with no
data on a fresh machine: the first call renders the scene (about a minute for the
default), later calls reuse it. A scene is written into a temporary sibling folder and
renamed into place only when complete, so an interrupted generation never leaves a
half-written scene that later runs would trust.
"""

from __future__ import annotations

import os
import shutil
import tempfile

__all__ = ["ensure_synthetic_scene", "synthetic_scene_key"]


def synthetic_scene_key(scene: str, rig: str, frames: int, width: int, height: int,
                        seed: int) -> str:
    """Folder name that identifies a generated scene by everything that shapes it."""
    return f"{scene}_{rig}_{frames}f_{width}x{height}_s{seed}"


def ensure_synthetic_scene(
    cache_dir: str, scene: str, rig: str, frames: int, width: int, height: int, seed: int,
) -> tuple[str, bool]:
    """Path of the cached synthetic scene, generating it first if absent.

    Returns:
      ``(path, generated)``: the scene folder (jaxrig rig layout, with ``gt/``) and
      whether this call rendered it.
    """
    from jaxrig.io import synthetic  # deferred: rendering pulls in the ray caster

    if frames <= 0 or width <= 0 or height <= 0:
        raise ValueError(
            f"synthetic scene needs positive frames/width/height, got {frames}/{width}/{height}")
    cache_dir = os.path.abspath(os.path.expanduser(cache_dir))
    path = os.path.join(cache_dir, synthetic_scene_key(scene, rig, frames, width, height, seed))
    if os.path.isfile(os.path.join(path, "rig.json")):
        return path, False
    os.makedirs(cache_dir, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".partial-", dir=cache_dir)
    try:
        world = synthetic.build_scene(scene, seed)
        cameras = synthetic.make_rig(rig, seed, width, height)
        traj = synthetic.trajectory(world, frames, 4.0, seed)
        meta = {"scene": scene, "rig": rig, "seed": seed}
        synthetic.write_scene(tmp, world, cameras, traj, synthetic.CaptureOptions(seed=seed), meta)
        if os.path.isdir(path):  # an older incomplete folder without rig.json
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path, True
