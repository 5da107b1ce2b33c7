"""The on-the-fly pipeline end to end (`experiments.reconstruct` on `configs/tiny.py`),
its outputs checked with independent readers (plyfile, pycolmap, imageio), resume and
config-mismatch refusal, and the bad inputs (missing scene, empty stream, a stream that
ends during the bootstrap). The resume-equality and Ctrl-C runs are ``slow``."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cmd(*args):
    return [sys.executable, "-m", "experiments.reconstruct", "--config=configs/tiny.py", *args]


def _run(*args, timeout=900):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(_cmd(*args), cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def _one_line_error(proc):
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return lines[-1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("scenes")


@pytest.fixture(scope="module")
def tiny_run(cache, tmp_path_factory):
    wd = tmp_path_factory.mktemp("wd")
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={wd}")
    assert proc.returncode == 0, proc.stderr[-4000:]
    return wd, proc


def test_tiny_end_to_end_outputs(tiny_run):
    wd, proc = tiny_run
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    m = json.loads((wd / "metrics.json").read_text())
    for key in ("test_psnr", "test_ssim", "ate_rmse", "path_length", "num_gaussians",
                "peak_gaussians", "keyframes", "ms_per_keyframe", "stage_ms"):
        assert key in m and key in out, key
    # tiny: 4 timesteps, t = 2 held out -> keyframes at t = 0, 1, 3
    assert m["keyframes"] == 3 and m["test_views"] == 3
    assert out["generated"] is True  # the built-in scene, rendered into the cache
    assert out["image_sizes"] == [[64, 48]] * 3 and len(out["cameras"]) == 3
    assert set(m["stage_ms"]) == {"features_tracking", "depth", "insertion", "optimization",
                                  "scheduling"}
    assert m["num_gaussians"] > 0 and m["peak_gaussians"] >= m["num_gaussians"]
    assert np.isfinite(m["test_psnr"]) and 0 < m["test_ssim"] <= 1
    assert m["test_pose_align_steps"] == 0 and m["test_psnr_pose_aligned"] is None
    # oracle poses (refined photometrically): the central trajectory stays on the truth
    assert m["path_length"] > 0 and m["ate_percent"] < 0.5
    # no recompilation per keyframe: one compile of the training step per LOD level and
    # bucket (tiny sizes its pair buckets from a first count; one may grow on overflow)
    log = [json.loads(x) for x in (wd / "log.jsonl").read_text().splitlines()]
    buckets = {(lvl, r["pair_capacity"][lvl], r["visible_capacity"][lvl])
               for r in log for lvl in r["pair_capacity"]}
    assert 1 <= m["compiles"]["train"] <= len(buckets) <= 2 * 2, buckets
    assert m["compiles"]["depth"] == 1
    assert (wd / "config.json").is_file()
    # the valve did not fire (a few thousand mappings, far under half of the limit)
    assert m["jit_maps"]["cache_clears"] == []
    assert m["jit_maps"]["peak"] > 0 or not sys.platform.startswith("linux")
    assert [r["timestep"] for r in log] == [0, 1, 3]
    assert all("ms_optimization" in r and "gaussians" in r for r in log)
    assert "test PSNR" in proc.stdout  # the final table


def test_tiny_exports_load_in_independent_readers(tiny_run):
    plyfile = pytest.importorskip("plyfile")
    pycolmap = pytest.importorskip("pycolmap")

    wd, _ = tiny_run
    m = json.loads((wd / "metrics.json").read_text())
    ply = plyfile.PlyData.read(str(wd / "point_cloud.ply"))
    assert ply["vertex"].count == m["num_gaussians"]
    rec = pycolmap.Reconstruction(str(wd / "colmap"))
    assert rec.num_cameras() == 3 and rec.num_images() == 3 * m["keyframes"]
    assert rec.num_points3D() > 0
    for k in range(3):
        rows = (wd / "trajectory" / f"cam{k}.txt").read_text().split("\n")
        rows = [r for r in rows if r and not r.startswith("#")]
        assert len(rows) == 4  # every timestep, held-out ones included
    rig = json.loads((wd / "rig.json").read_text())
    assert rig["central_camera"] == "cam1" and len(rig["focal_px"]) == 3
    assert np.allclose(rig["cam_from_central"]["cam1"], np.eye(4), atol=1e-5)
    assert len(list((wd / "renders").glob("*.png"))) == 3
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(wd / "flythrough.mp4"))
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == 4 and frames[0].shape[1] >= 3 * 64 - 2


def test_training_buckets_are_checkpointed(tiny_run, cache):
    """The per-level training buckets travel in the checkpoint's host state, and a
    restoring pipeline grows its own to them (never shrinks them)."""
    import configs.tiny as tiny
    from experiments.common import _scene_and_gt, pipeline_config
    from jaxrig import pipeline as pl
    from jaxrig.checkpoint import Checkpointer

    wd, _ = tiny_run
    host = Checkpointer(str(wd / "checkpoints")).restore_meta()["host"]
    saved = host["buckets"]
    log = [json.loads(x) for x in (wd / "log.jsonl").read_text().splitlines()]
    assert saved["pairs"] == log[-1]["pair_capacity"] and saved["pairs"]
    assert saved["visible"] == log[-1]["visible_capacity"]

    config = tiny.get_config()
    config.data.cache_dir = str(cache)
    _, _, scene, gt = _scene_and_gt(config)
    pipe = pl.Pipeline(pipeline_config(config), scene.names, scene.image_sizes, gt)
    try:
        train = pipe.steps.train
        assert train.capacities == {}  # tiny sizes every level from a first count
        lvl = int(next(iter(saved["pairs"])))
        bigger = 2 * saved["pairs"][str(lvl)]
        train.capacities[lvl] = bigger
        for k in train.visible:  # below anything saved: the load must grow them
            train.visible[k] = 1
        pipe.load_host_state(host)
        want = {int(k): v for k, v in saved["pairs"].items()} | {lvl: bigger}
        assert train.capacities == want
        assert pipe.steps.render_kf.capacities is train.capacities  # shared, in place
        assert train.visible == {int(k): v for k, v in saved["visible"].items()}
    finally:
        pipe.close()


def test_render_from_exports_matches_the_job_renders(tiny_run, tmp_path):
    """`experiments.render` re-renders the held-out views from the PLY, TUM and rig.json
    alone (no checkpoint) and gets the job's own renders back: 8-bit rounding, except
    where the TUM text round trip of the poses (~1e-6) meets a discontinuity of the
    rasterizer (≤ 0.5 % of the pixels, a few levels). Diagnosed on this tiny run: the
    same poses give a bit-identical render from the PLY (`tests/test_ply.py` checks that
    on its own; no Gaussian's visibility or radius changes), the TUM poses a 16-pixel
    patch of one view 2–3 levels off (likely a 3σ footprint crossing a tile edge, at most
    ``e^-4.5 ≈ 1.1 %`` of a Gaussian's opacity)."""
    wd, _ = tiny_run
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "experiments.render", f"--workdir={wd}",
                           f"--out={tmp_path / 'rr'}"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["views"] == 3 and out["frac_pixels_over_1_vs_job_renders"] <= 0.005
    assert out["max_abs_diff_vs_job_renders"] <= 8


def test_rerun_resumes_and_other_config_refuses(tiny_run, cache):
    wd, first = tiny_run
    before = json.loads((wd / "metrics.json").read_text())
    again = _run(f"--config.data.cache_dir={cache}", f"--workdir={wd}")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming" in again.stderr
    assert json.loads(again.stdout.strip().splitlines()[-1])["generated"] is False  # cached
    after = json.loads((wd / "metrics.json").read_text())
    assert after["num_gaussians"] == before["num_gaussians"]
    assert after["test_psnr"] == pytest.approx(before["test_psnr"], abs=1e-6)
    other = _run(f"--config.data.cache_dir={cache}", f"--workdir={wd}",
                 "--config.optim.iters_per_keyframe=4")
    line = _one_line_error(other)
    assert "optim.iters_per_keyframe" in line and "different config" in line


def test_missing_scene_is_one_clear_line(tmp_path):
    missing = tmp_path / "nope"
    line = _one_line_error(_run(f"--config.data.path={missing}", f"--workdir={tmp_path / 'w'}"))
    assert str(missing) in line


def test_empty_stream_is_one_clear_line(tmp_path):
    scene = tmp_path / "empty"
    (scene / "cam0").mkdir(parents=True)
    (scene / "cam1").mkdir()
    line = _one_line_error(_run(f"--config.data.path={scene}", f"--workdir={tmp_path / 'w'}"))
    assert "error:" in line


def test_stream_ending_during_bootstrap_says_what_it_needs(cache, tmp_path):
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={tmp_path / 'w'}",
                "--config.pose.source=track")
    line = _one_line_error(proc)
    assert "bootstrap" in line and "after 4 timestep" in line and "at least 8" in line


def test_bad_refine_rate_is_refused_when_the_config_is_built():
    """Before any stream, not after it when the refinement would start."""
    from jaxrig import pipeline as pl

    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match=r"refine_lr_final.*\(0, 1\]"):
            pl.PipelineConfig(refine_lr_final=bad)
    assert pl.PipelineConfig(refine_lr_final=1.0).refine_lr_final == 1.0


def test_pipeline_empty_stream_raises():
    from jaxrig import pipeline as pl

    p = pl.Pipeline(pl.PipelineConfig(pose_source="track"), ["a", "b"], [(64, 48)] * 2)
    with pytest.raises(pl.PipelineError, match="empty"):
        pl.run_stream(p, [])


def test_unaligned_cameras_start_the_mapping_at_the_central_pose():
    """``align_cameras=False`` (the "w/o camera align" ablation): the mapping state starts
    every camera at identity ``cam_from_central``, whatever rig the bootstrap found;
    with the default the state holds that rig."""
    from jaxrig import pipeline as pl

    rel = np.float32([[1, 0, 0, 0, 0, 0, 0], [0.96592583, 0, 0.25881905, 0, 0.3, 0, 0.02]])
    intr = np.float32([[20, 20, 8, 6]] * 2)
    for align in (True, False):
        cfg = pl.PipelineConfig(pose_source="track", prewarm=False, test_every=0,
                                align_cameras=align, gaussian_capacity=256,
                                keyframe_capacity=2)
        p = pl.Pipeline(cfg, ["a", "b"], [(16, 12)] * 2)
        p._init_state(pl.Rig(("a", "b"), 0, intr, rel))
        got = np.asarray(p.state.optim.keyframes.cam_from_central)
        want = rel if align else np.tile(rel[:1], (2, 1))
        np.testing.assert_allclose(got, want, atol=1e-7)


def test_growing_the_keyframe_buffer_grows_every_per_keyframe_array():
    """`Pipeline._grow_keyframes` doubles every array with a keyframe-slot axis (the
    buffer, the pose deltas, exposures, their Adam moments, the per-slot step counter
    of the pose-rate decay, the scheduler) and keeps what the old slots hold."""
    from jaxrig import pipeline as pl

    rel = np.float32([[1, 0, 0, 0, 0, 0, 0], [0.96592583, 0, 0.25881905, 0, 0.3, 0, 0.02]])
    intr = np.float32([[20, 20, 8, 6]] * 2)
    cfg = pl.PipelineConfig(pose_source="track", prewarm=False, test_every=0,
                            gaussian_capacity=256, keyframe_capacity=2)
    p = pl.Pipeline(cfg, ["a", "b"], [(16, 12)] * 2)
    p._init_state(pl.Rig(("a", "b"), 0, intr, rel))
    o = p.state.optim
    o = dataclasses.replace(o, keyframe_steps=o.keyframe_steps.at[1].set(7))
    grown = p._grow_keyframes(dataclasses.replace(p.state, optim=o))
    g = grown.optim
    assert g.keyframes.capacity == 4
    per_slot = {"images": g.keyframes.images, "valid": g.keyframes.valid,
                "central_from_world": g.keyframes.central_from_world,
                "keyframe_steps": g.keyframe_steps, "central_delta": g.params["central_delta"],
                "exposure": g.params["exposure"], "kf_timestep": grown.kf_timestep,
                "mu.central_delta": g.opt_state[0].mu["central_delta"],
                "nu.exposure": g.opt_state[0].nu["exposure"],
                "sched.steps": grown.sched.steps, "sched.r": grown.sched.r}
    for name, a in per_slot.items():
        assert a.shape[0] == 4, name
    np.testing.assert_array_equal(np.asarray(g.keyframe_steps), [0, 7, 0, 0])


def test_last_bootstrap_try_loosens_the_focal_gate_only_so_far(monkeypatch):
    """Tries at n_init, +n_init/2, ... use ``max_focal_std``; the tries at the largest
    window and at the end of the stream use ``last_try_focal_factor`` times it; a result
    beyond that is not used, and the end-of-stream error says why (the bootstrap's own
    message, naming the camera)."""
    from jaxrig import bootstrap as bs
    from jaxrig import pipeline as pl
    from jaxrig.io.scene import RigFrame

    gates = []

    def fake(images, config, names):
        gates.append((len(images[0]), config.max_focal_std))
        return bs.BootstrapResult(bs.Status.NEED_MORE_FRAMES, None, None,
                                  "focal length of b not determined (std 9.00 %)")

    monkeypatch.setattr(bs, "bootstrap", fake)
    cfg = pl.PipelineConfig(pose_source="track", prewarm=False, test_every=0,
                            bootstrap=bs.BootstrapConfig(n_init=4, max_focal_std=0.003))
    p = pl.Pipeline(cfg, ["a", "b"], [(16, 12)] * 2)
    img = np.zeros((12, 16, 3), np.uint8)
    frames = [RigFrame(t, np.full(2, t / 10.0), [img, img], ("a", "b")) for t in range(13)]
    with pytest.raises(pl.StreamEndedDuringBootstrap,
                       match="after 13 timestep.*could not calibrate.*b not determined"):
        pl.run_stream(p, frames)
    # 12 = 3 n_init: the last window try; it slides to 10 frames, the 13th makes 11 and
    # the end of the stream tries those
    assert gates == [(4, 0.003), (6, 0.003), (8, 0.003), (10, 0.003),
                     (12, pytest.approx(0.009)), (11, pytest.approx(0.009))]


def test_fill_uncovered_unprojects_at_block_depth():
    """An uncovered, unmeasured pixel gets a Gaussian on its ray at the depth of its
    block's measured pixels (an analytic case)."""
    import jax.numpy as jnp

    from jaxrig import pipeline as pl
    from jaxrig.gaussians import Gaussians

    h, w = 16, 16
    depth = jnp.full((1, h, w), 5.0)
    valid = jnp.zeros((1, h, w), bool).at[0, :, :4].set(True)  # measured: left columns
    alpha = jnp.zeros((1, h, w))
    img = jnp.full((1, h, w, 3), 0.25)
    intr = jnp.array([[10.0, 10.0, 8.0, 8.0]])
    cfw = jnp.eye(4)[None].at[0, 2, 3].set(1.0)  # camera 1 m behind the world origin
    s = pl.DepthSettings(fill_stride=4, fill_measured=False)
    g, n = pl.fill_uncovered(Gaussians.empty(64), img, cfw, intr, alpha, depth, valid,
                             jnp.float32(100.0), s)
    alive = np.asarray(g.alive)
    means = np.asarray(g.means)[alive]
    # stride-4 grid pixels (2, 6, 10, 14)^2, minus the measured column x = 2 -> 12 samples
    assert int(n) == 12 and alive.sum() == 12
    # all in the 8x8 blocks with measured pixels -> z = 5 in the camera, 4 in the world
    np.testing.assert_allclose(means[:, 2], 4.0, atol=1e-5)
    x_pix = means[:, 0] / 5.0 * 10.0 + 8.0 - 0.5
    assert set(np.round(x_pix).astype(int)) <= {6, 10, 14}
    np.testing.assert_allclose(np.asarray(g.sh)[alive][:, 0], (0.25 - 0.5) / 0.28209479177387814,
                               rtol=1e-5)


def test_fill_uncovered_fills_measured_pixels_at_their_own_depth():
    """With ``fill_measured`` (the default) an uncovered pixel the sweep measured gets a
    Gaussian at its measured depth (not its block's), unmeasured ones at the block depth,
    and covered pixels none (an analytic case)."""
    import jax.numpy as jnp

    from jaxrig import pipeline as pl
    from jaxrig.gaussians import Gaussians

    h, w = 16, 16
    # measured: the left columns, at 5 m except the grid pixel (x, y) = (2, 6) at 3 m
    depth = jnp.full((1, h, w), 5.0).at[0, 6, 2].set(3.0)
    valid = jnp.zeros((1, h, w), bool).at[0, :, :4].set(True)
    alpha = jnp.zeros((1, h, w)).at[0, 14, :].set(0.9)  # grid row y = 14 is covered
    img = jnp.full((1, h, w, 3), 0.25)
    intr = jnp.array([[10.0, 10.0, 8.0, 8.0]])
    cfw = jnp.eye(4)[None]
    g, n = pl.fill_uncovered(Gaussians.empty(64), img, cfw, intr, alpha, depth, valid,
                             jnp.float32(100.0), pl.DepthSettings(fill_stride=4))
    alive = np.asarray(g.alive)
    means = np.asarray(g.means)[alive]
    # grid (2, 6, 10, 14)^2 minus the covered row y = 14 -> 12, the measured column included
    assert int(n) == 12 and alive.sum() == 12
    u = means[:, 0] / means[:, 2] * 10.0 + 8.0 - 0.5
    v = means[:, 1] / means[:, 2] * 10.0 + 8.0 - 0.5
    pix = {(int(round(a)), int(round(b))): z for a, b, z in zip(u, v, means[:, 2], strict=True)}
    assert set(pix) == {(x, y) for x in (2, 6, 10, 14) for y in (2, 6, 10)}
    np.testing.assert_allclose(pix[(2, 6)], 3.0, rtol=1e-5)  # its own depth
    np.testing.assert_allclose(pix[(2, 2)], 5.0, rtol=1e-5)
    # the unmeasured pixels: their 8x8 block's harmonic mean (blocks x < 8: 5 m, with
    # the 3 m pixel in block (0, 0); blocks x >= 8 have no measured pixel: the 32x32
    # block's mean)
    blk = 1.0 / np.mean(1.0 / np.asarray(depth)[0, :8, :4])
    np.testing.assert_allclose(pix[(6, 2)], blk, rtol=1e-5)
    np.testing.assert_allclose(pix[(6, 10)], 5.0, rtol=1e-5)


@pytest.mark.slow
def test_interrupt_and_resume_equals_uninterrupted(cache, tmp_path):
    from jaxrig.io.ply import read_ply

    ref = tmp_path / "ref"
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={ref}",
                "--config.data.frames=6", "--config.checkpoint.every=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    wd = tmp_path / "cut"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    p = subprocess.Popen(_cmd(f"--config.data.cache_dir={cache}", f"--workdir={wd}",
                              "--config.data.frames=6", "--config.checkpoint.every=1"),
                         cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    log = wd / "log.jsonl"
    deadline = time.time() + 900
    while time.time() < deadline and p.poll() is None:
        if log.is_file() and len(log.read_text().splitlines()) >= 2:
            break
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)  # Ctrl-C after 2 keyframes
    _, err = p.communicate(timeout=900)
    assert p.returncode == 130, err[-3000:]
    assert (wd / "point_cloud.ply").is_file() and (wd / "metrics.json").is_file()
    assert json.loads((wd / "metrics.json").read_text())["partial"] is True
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={wd}",
                "--config.data.frames=6", "--config.checkpoint.every=1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resuming" in proc.stderr
    # Two *uninterrupted* runs of this pipeline on XLA:CPU already differ at ~1e-5 after a
    # few keyframes (measured: checkpoint leaves of two fresh runs at the same timestep,
    # max 2e-4 on pose deltas, 2e-5 on means), and further optimisation amplifies that
    # (the odd Gaussian takes another free slot; rotations of near-isotropic Gaussians are
    # ill-conditioned). So "equal" is: same Gaussian count, 99 % of them equal slot by
    # slot within 1e-2 in position / scale / opacity / colour, the held-out renders within
    # 0.05 dB, every camera pose within 1e-4.
    a, b = read_ply(ref / "point_cloud.ply"), read_ply(wd / "point_cloud.ply")
    assert a.capacity == b.capacity
    for f in ("means", "log_scales", "opacity_logits", "sh"):
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        d = np.abs(x - y).reshape(len(x), -1).max(axis=1)
        assert np.mean(d <= 1e-2) >= 0.99, (f, np.percentile(d, [50, 99, 100]))
    ma = json.loads((ref / "metrics.json").read_text())
    mb = json.loads((wd / "metrics.json").read_text())
    assert mb["partial"] is False and ma["keyframes"] == mb["keyframes"]
    pa = [r["psnr"] for r in ma["per_view"]]
    pb = [r["psnr"] for r in mb["per_view"]]
    np.testing.assert_allclose(pa, pb, atol=0.05)
    # Every keyframe trains with the buckets the uninterrupted run had. (On tiny this held
    # even before the buckets were checkpointed — re-counting at the resume gave the same
    # buckets — so `test_training_buckets_are_checkpointed` is the check of the load.)
    def buckets(d):
        rows = [json.loads(x) for x in (d / "log.jsonl").read_text().splitlines()]
        return [(r["timestep"], r["pair_capacity"], r["visible_capacity"]) for r in rows]

    assert buckets(ref) == buckets(wd)
    for k in range(3):
        ta = np.loadtxt(ref / "trajectory" / f"cam{k}.txt")
        tb = np.loadtxt(wd / "trajectory" / f"cam{k}.txt")
        assert ta.shape == tb.shape
        np.testing.assert_allclose(ta, tb, atol=1e-4)


def test_tree_json_of_a_camera_tree_is_json():
    """rig.json / checkpoint host state carry the bootstrap's tree (a frozen dataclass
    of tuples): it must serialise, with every field kept."""
    import json

    from jaxrig.pipeline import tree_json
    from jaxrig.rig import CameraTree

    tree = CameraTree(central=1, parent=(1, -1, 1), layer=(1, 0, 1), order=(1, 0, 2),
                      layer_roots=(1,), dropped=())
    d = json.loads(json.dumps(tree_json(tree)))
    assert d == {"central": 1, "parent": [1, -1, 1], "layer": [1, 0, 1], "order": [1, 0, 2],
                 "layer_roots": [1], "dropped": []}
    assert tree_json(None) is None and tree_json(d) is d


@pytest.mark.slow
def test_tiny_track_end_to_end_writes_every_export(cache, tmp_path):
    """The real method (bootstrap + tracking, `configs/tiny_track.py`) through the exports:
    the README's default run is this mode, and rig.json then carries the camera tree."""
    wd = tmp_path / "wd"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "experiments.reconstruct",
                           "--config=configs/tiny_track.py", f"--config.data.cache_dir={cache}",
                           f"--workdir={wd}"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-4000:]
    rig = json.loads((wd / "rig.json").read_text())
    assert rig["pose_source"] == "track" and rig["tree"]["central"] == rig["central_index"]
    assert len(rig["tree"]["parent"]) == 3
    m = json.loads((wd / "metrics.json").read_text())
    assert m["keyframes"] >= 1 and np.isfinite(m["test_psnr"])
    for name in ("point_cloud.ply", "flythrough.mp4", "colmap/cameras.txt"):
        assert (wd / name).is_file(), name


def test_prewarm_compiles_ahead_and_the_call_reuses_it():
    """A shape compiled by `Prewarm` in the background is not compiled again by the call
    (jit's cache holds it) and gives the same result as a fresh jit; a queued job that
    the caller waits for is dropped (the caller compiles it) instead of waited on."""
    import threading

    import jax
    import jax.numpy as jnp

    from jaxrig import pipeline as pl

    f = jax.jit(lambda x: jnp.sort(jnp.sin(x) @ x.T, axis=-1).sum())
    x = jnp.arange(12.0).reshape(3, 4)
    pre = pl.Prewarm()
    gate = threading.Event()
    pre.submit("a", lambda: f.lower(x).compile())
    pre.submit("block", gate.wait)  # holds the worker: "b" stays queued
    pre.submit("b", lambda: 1 / 0)
    pre.wait("b")  # queued -> dropped, returns at once
    gate.set()
    deadline = time.time() + 120
    while pre.pending() and time.time() < deadline:
        time.sleep(0.05)
    assert "a" in pre.compiled and "b" not in pre.compiled
    compiles = []

    def on_event(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    try:
        y = f(x)
    finally:
        jax.monitoring.unregister_event_duration_listener(on_event)
    assert compiles == []  # the call reused the worker's executable
    np.testing.assert_allclose(y, jax.jit(lambda x: jnp.sort(jnp.sin(x) @ x.T, -1).sum())(x))
    pre.submit("c", lambda: 1 / 0)  # a failing prewarm only means the call compiles
    pre.close()
    assert pre.pending() == 0 and "c" not in pre.compiled
    pre.reset()  # after a cache clear: every key can be submitted (and run) again
    pre.submit("a", lambda: f.lower(x).compile())
    deadline = time.time() + 120
    while pre.pending() and time.time() < deadline:
        time.sleep(0.05)
    assert pre.compiled.count("a") == 2
    pre.close()


def test_train_compiles_ahead_the_bucket_pair_a_growth_will_use():
    """`ExactTrain` queues the (pair, visible) buckets `capacity_step` will grow to: both
    grown when both are near full (the joint pair it then uses), one when one is,
    nothing otherwise; a pair growth also tells the keyframe render its next bucket."""
    from jaxrig import pipeline as pl

    class Queue:
        def __init__(self):
            self.keys = []

        def submit(self, key, fn):
            self.keys.append(key)

    for pairs, visible, want in ((3000, 900, (8192, 2048)), (3000, 500, (8192, 1024)),
                                 (2000, 900, (4096, 2048)), (2000, 500, None)):
        q, grown = Queue(), []
        train = pl.ExactTrain(lambda *a: None, {2: 4096}, visible={2: 1024}, prewarm=q)
        train.on_pair_growth = lambda optim, level, cap, out=grown: out.append((level, cap))
        train._predict(None, 2, {"num_intersections": pairs, "num_visible": visible})
        assert q.keys == ([] if want is None else [("train", 2) + want])
        assert grown == ([(2, 8192)] if pairs > 0.7 * 4096 else [])


@pytest.mark.slow
def test_jit_cache_clears_leave_the_result_unchanged(tiny_run, cache, tmp_path):
    """``runtime.jit_map_fraction`` tiny: JAX's executables are dropped before every
    timestep (`jaxrig.jit_memory`) and load or compile again; the exports are identical
    to the run that never clears, and each clear is warned about and recorded."""
    wd0, _ = tiny_run
    wd = tmp_path / "wd"
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={wd}",
                "--config.runtime.jit_map_fraction=1e-9")
    assert proc.returncode == 0, proc.stderr[-4000:]
    m = json.loads((wd / "metrics.json").read_text())
    clears = m["jit_maps"]["cache_clears"]
    assert [c["timestep"] for c in clears] == [0, 1, 2, 3]
    assert all(c["maps_after"] <= c["maps_before"] for c in clears)
    assert proc.stderr.count("dropped JAX's compiled executables") == 4
    assert (wd / "point_cloud.ply").read_bytes() == (wd0 / "point_cloud.ply").read_bytes()
    for cam in sorted(os.listdir(wd0 / "trajectory")):
        assert (wd / "trajectory" / cam).read_text() == (wd0 / "trajectory" / cam).read_text()
    assert m["test_psnr"] == json.loads((wd0 / "metrics.json").read_text())["test_psnr"]


@pytest.mark.slow
def test_held_out_pose_alignment_reaches_metrics_and_the_table(cache, tmp_path):
    """``eval.test_pose_align_steps``: held-out views also scored after aligning each test
    pose to its images (`jaxrig.heldout`; its own test checks the alignment itself)."""
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={tmp_path / 'w'}",
                "--config.eval.test_pose_align_steps=5", "--config.export.video=False",
                "--config.export.colmap=False")
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((tmp_path / "w" / "metrics.json").read_text())
    # from oracle poses the alignment is small and cannot cost much
    assert m["test_pose_align_steps"] == 5 and m["test_pose_align_deg"] < 1.0
    assert m["test_psnr_pose_aligned"] > m["test_psnr"] - 0.5
    assert all("psnr_pose_aligned" in r for r in m["per_view"])
    assert "pose-aligned" in proc.stdout


def test_iters_per_frame_optimises_on_non_keyframe_training_timesteps(cache, tmp_path):
    """Oracle poses, a keyframe every 2nd training timestep: t = 0, 3 are keyframes, t = 1
    a training non-keyframe (optimised iters_per_frame steps), t = 2 held out (never);
    then ``refine_iters`` offline refinement steps after the stream."""
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={tmp_path / 'w'}",
                "--config.pose.keyframe_every=2", "--config.optim.iters_per_frame=2",
                "--config.optim.refine_iters=3",
                "--config.export.video=False", "--config.export.colmap=False")
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((tmp_path / "w" / "metrics.json").read_text())
    assert m["keyframes"] == 2
    # iters_per_keyframe 3 (tiny) x 2 keyframes + 2 x 1 frame + 3 refinement steps
    assert m["train_steps"] == 2 * 3 + 1 * 2 + 3
    assert m["frame_optimization_ms"] > 0


def test_oracle_depth_is_the_scenes_ground_truth(tiny_run, cache):
    """``depth.source="gt"``: each camera's depth map read back as np.load gives it,
    sky (inf) unmeasured; refused with tracked poses (metric depth, bootstrap scale)."""
    from jaxrig import pipeline as pl
    from jaxrig.io import read_ground_truth

    (scene,) = [d for d in cache.iterdir() if d.is_dir()]
    names = sorted(d.name for d in (scene / "gt" / "depth").iterdir())
    gt = read_ground_truth(str(scene), cameras=names)
    cfg = pl.PipelineConfig(pose_source="gt", prewarm=False,
                            depth=pl.DepthSettings(source="gt"))
    p = pl.Pipeline(cfg, names, [(64, 48)] * len(names), ground_truth=gt)
    d = p._gt_depth(1)
    for k, n in enumerate(names):
        ref = np.load(scene / "gt" / "depth" / n / "000001.npy")
        ok = np.isfinite(ref) & (ref > 0)
        np.testing.assert_array_equal(np.asarray(d.valid[k]), ok)
        np.testing.assert_array_equal(np.asarray(d.depth[k])[ok], ref[ok])
        np.testing.assert_array_equal(np.asarray(d.confidence[k]), ok.astype(np.float32))
    with pytest.raises(ValueError, match=r"depth.source='gt'.*pose.source='gt'"):
        pl.PipelineConfig(pose_source="track", depth=pl.DepthSettings(source="gt"))
    with pytest.raises(ValueError, match="'sweep' or 'gt'"):
        pl.PipelineConfig(depth=pl.DepthSettings(source="mvs"))


def test_gauss_newton_pose_refinement_runs_in_the_pipeline(cache, tmp_path):
    """`config.optim.pose_gn_iters` refines every keyframe's central pose after its steps
    (oracle poses here, so it only has to run and be logged)."""
    proc = _run(f"--config.data.cache_dir={cache}", f"--workdir={tmp_path / 'w'}",
                "--config.optim.pose_gn_iters=1", "--config.optim.pose_gn_extra=1",
                "--config.export.video=False", "--config.export.colmap=False")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(ln) for ln in (tmp_path / "w" / "log.jsonl").read_text().splitlines()]
    kf = [r for r in rows if "keyframe" in r and "pose_gn_ms" in r]
    assert kf and all(r["pose_gn_ms"] > 0 for r in kf)
