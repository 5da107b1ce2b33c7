"""End to end: the README's main job on the tiny config (kept in the default run)."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args, cwd=ROOT):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", "experiments.reconstruct", *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600)


def test_reconstruct_tiny_builtin_scene(tmp_path):
    cache, workdir = tmp_path / "cache", tmp_path / "wd"
    proc = _run("--config=configs/tiny.py", f"--config.data.cache_dir={cache}",
                f"--workdir={workdir}")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["generated"] is True
    assert summary["timesteps"] == 4 and len(summary["cameras"]) == 3
    assert summary["image_sizes"] == [[64, 48]] * 3
    assert summary["gt_path_length_m"] > 0
    # The resolved config is saved next to the results.
    saved = json.loads((workdir / "config.json").read_text())
    assert saved["data"]["frames"] == 4
    # A second run reuses the cached scene instead of rendering it again.
    again = _run("--config=configs/tiny.py", f"--config.data.cache_dir={cache}",
                 f"--workdir={workdir}")
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout.strip().splitlines()[-1])["generated"] is False


def test_reconstruct_missing_scene_is_one_clear_line(tmp_path):
    missing = tmp_path / "nope"
    proc = _run("--config=configs/tiny.py", f"--config.data.path={missing}",
                f"--workdir={tmp_path / 'wd'}")
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and str(missing) in lines[0] and "Traceback" not in proc.stderr
