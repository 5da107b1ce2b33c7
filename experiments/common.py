"""Shared plumbing for the experiment entry points: JAX setup, workdirs, scene resolution,
the config → `PipelineConfig` boundary, the reconstruction job (progress, JSONL log,
checkpoint/resume, Ctrl-C) and its exports.

Kept out of the library on purpose: this is where configs turn into typed arguments
and where files are written.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import sys
import tempfile
import time

import numpy as np

# equinox's default ``error_if`` runs a host callback, and XLA executables holding a host
# callback are never written to JAX's persistent compilation cache: every process would
# recompile the rasterizer (~20-50 s per step shape on this machine). With "nan" the
# checks return NaN instead of raising, and the executables are cached. The job checks
# poses and intrinsics on the host before they reach a jitted step. Set before equinox is
# imported; an explicit EQX_ON_ERROR in the environment wins.
os.environ.setdefault("EQX_ON_ERROR", "nan")

CONFIG_IGNORE = ("checkpoint", "export", "eval", "data.cache_dir", "runtime")
"""Config keys that do not change the result: a workdir resumes across them."""


def setup_jax() -> None:
    """CPU-friendly JAX defaults: the persistent compilation cache under ~/.cache/jaxrig."""
    import jax

    cache = os.environ.get("JAXRIG_COMPILATION_CACHE", os.path.expanduser("~/.cache/jaxrig/jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def colmap_options(threads: int, seed: int) -> dict:
    """pycolmap options for extraction, matching and incremental mapping, all with
    ``threads`` (-1: all cores) and seeded (`pycolmap.set_random_seed` is called here).

    Threaded, COLMAP's RANSAC and mapping order vary between runs (street/front3 quick in
    `experiments.paper_tables`: ATE 0.056-2.44 m over five runs of the same images); with
    one thread and the seed the model is the same on every run.

    Returns ``{"extraction": ..., "matching": ..., "mapping": ...}``, to pass as
    ``extraction_options``, ``matching_options`` and ``options``.
    """
    import pycolmap

    pycolmap.set_random_seed(seed)
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads, mapping.random_seed = threads, seed
    return {"extraction": pycolmap.FeatureExtractionOptions(num_threads=threads),
            "matching": pycolmap.FeatureMatchingOptions(num_threads=threads),
            "mapping": mapping}


def config_dict(config) -> dict:
    """The resolved config as a JSON-able dict."""
    return json.loads(config.to_json_best_effort(sort_keys=True))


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
    """A short human-readable table of a scene on stdout."""
    print(f"scene      {summary['scene']}")
    print(f"timesteps  {summary['timesteps']}")
    for k, name in enumerate(summary["cameras"]):
        w, h = summary["image_sizes"][k]
        focal = summary.get("gt_focal_px", [None] * (k + 1))[k]
        extra = f"  gt focal {focal:.1f} px" if focal is not None else ""
        print(f"  {name:8s} {w}x{h}{extra}")
    if "gt_path_length_m" in summary:
        print(f"gt path    {summary['gt_path_length_m']:.1f} m")


# ------------------------------------------------------------------ config boundary


def pipeline_config(config):
    """``config`` (ml_collections) → `jaxrig.pipeline.PipelineConfig`."""
    from jaxrig import optimize as opt
    from jaxrig import pipeline as pl
    from jaxrig import pose_gn, sampling
    from jaxrig import scheduler as sch
    from jaxrig.bootstrap import BootstrapConfig

    c = config
    ab = c.ablation
    track = None
    if c.pose.source == "track":
        try:
            from jaxrig import tracking

            fields = {f.name for f in dataclasses.fields(tracking.TrackConfig)}
            track = tracking.TrackConfig(**({"single_ba": bool(ab.single_ba)}
                                            if "single_ba" in fields else {}))
        except ImportError:
            track = None
    lrs = {f"lr_{k}": float(v) for k, v in c.optim.get("lr", {}).items()}
    optim = opt.OptimConfig(lod_factors=tuple(c.optim.lod_factors),
                            prune_every=int(c.optim.prune_every),
                            optimize_poses=bool(c.optim.optimize_poses),
                            exposure=bool(c.optim.exposure),
                            pose_lr_tau=float(c.optim.get("pose_lr_tau", 0.0)),
                            rel_lr_tau=float(c.optim.get("rel_lr_tau", 0.0)),
                            max_intersections=int(c.optim.get("max_intersections", 0)) or None,
                            **lrs)
    return pl.PipelineConfig(
        pose_source=c.pose.source, mode=c.mode, test_every=int(c.data.test_every),
        test_offset=int(c.data.test_offset), keyframe_every=int(c.pose.keyframe_every),
        iters_per_keyframe=int(c.optim.iters_per_keyframe),
        keyframe_capacity=int(c.optim.keyframe_capacity),
        gaussian_capacity=int(c.optim.gaussian_capacity), seed=int(c.seed),
        bootstrap=BootstrapConfig(
            n_init=int(c.pose.n_init), seed=int(c.seed),
            min_new_point_views=int(c.pose.get("min_new_point_views", 3))),
        last_try_focal_factor=float(c.pose.get("last_try_focal_factor", 3.0)) or None,
        track=track,
        depth=pl.DepthSettings(
            prev_keyframes=int(c.depth.prev_keyframes), num_depths=int(c.depth.num_depths),
            num_fine=int(c.depth.num_fine), min_depth=float(c.depth.min_depth),
            max_depth=float(c.depth.max_depth), fill_stride=int(c.depth.fill_stride),
            fill_measured=bool(c.depth.get("fill_measured", True)),
            source=str(c.depth.get("source", "sweep"))),
        insert=sampling.InsertConfig(max_samples=int(c.insert.max_samples),
                                     tau_a=float(c.insert.tau_a), tau_d=float(c.insert.tau_d),
                                     stochastic=bool(c.insert.get("stochastic", False)),
                                     gain=float(c.insert.get("gain", 2.0)),
                                     merge=not ab.no_merging),
        optim=optim,
        scheduler=sch.SchedulerConfig(num_levels=len(c.optim.lod_factors),
                                      tau_f=float(c.scheduler.tau_f),
                                      power=float(c.scheduler.get("power", 1.0)),
                                      scheduling=not ab.no_scheduling),
        refine_iters=int(c.optim.refine_iters), sh_degree=int(c.optim.sh_degree),
        refine_lr_final=float(c.optim.get("refine_lr_final", 0.01)),
        prune_max_radius_frac=float(c.optim.get("prune_max_radius_frac", 0.0)),
        align_cameras=not bool(ab.no_camera_align),
        max_visible=int(c.optim.get("max_visible", 0)),
        iters_per_frame=int(c.optim.get("iters_per_frame", 0)),
        pose_gn=(pose_gn.GNConfig(iters=int(c.optim.pose_gn_iters), rel=False)
                 if int(c.optim.get("pose_gn_iters", 0)) > 0 else None),
        pose_gn_extra=int(c.optim.get("pose_gn_extra", 2)),
        prewarm=bool(c.optim.get("prewarm", True)),
        jit_map_fraction=float((c.get("runtime") or {}).get("jit_map_fraction", 0.5)),
    )


# ------------------------------------------------------------------------ progress


class Progress:
    """A one-line progress bar on stderr (rewritten in place on a terminal)."""

    def __init__(self, total: int, stream=None):
        self.total = max(int(total), 1)
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.start = time.perf_counter()

    def update(self, done: int, **fields) -> None:
        frac = min(done / self.total, 1.0)
        bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
        info = "  ".join(f"{k} {v}" for k, v in fields.items())
        line = f"[{bar}] {done}/{self.total}  {time.perf_counter() - self.start:6.1f}s  {info}"
        self.stream.write(("\r" + line + "\033[K") if self.tty else line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ------------------------------------------------------------------------- the job


class JobError(Exception):
    """A clear one-line failure of the reconstruction job (exit code 2)."""


def _scene_and_gt(config):
    from jaxrig.io import open_scene, read_ground_truth

    path, generated = resolve_scene(config.data)
    kw = {"stride": int(config.data.stride)}
    if int(config.data.max_frames) > 0:
        kw["max_frames"] = int(config.data.max_frames)
    scene = open_scene(path, **kw)
    gt = None
    if os.path.isdir(os.path.join(path, "gt")):
        gt = read_ground_truth(path, cameras=scene.names)
    return path, generated, scene, gt


def checkpoint_save(ckpt, pipe, config, step: int | None = None) -> None:
    """Save the pipeline's state + host bookkeeping + tracking state.

    The step number is the last consumed timestep (``step`` overrides it, e.g. after the
    offline refinement); a step that is already saved is not written again.
    """
    step = int(pipe.state.timestep) if step is None else int(step)
    if step in ckpt.all_steps():
        return
    blobs = {"track": pipe.track} if pipe.track is not None else None
    meta = {"config": config_dict(config), "host": pipe.host_state()}
    ckpt.save(step, pipe.state, meta, blobs)


def checkpoint_restore(ckpt, pipe) -> bool:
    """Restore the latest checkpoint into ``pipe``; False when there is none."""
    meta = ckpt.restore_meta()
    if meta is None:
        return False
    template = pipe.template_state(meta["host"])
    state, meta, blobs = ckpt.restore(template)
    pipe.state = state
    pipe.track = blobs.get("track")
    if pipe.config.pose_source == "track":
        pipe.track_config = pipe.config.track
    return True


def run_job(config, workdir: str, log=print) -> dict:
    """The main job: stream, reconstruct, checkpoint, export; returns metrics.

    Rerunning on a workdir with a checkpoint resumes from it (after checking the
    config). KeyboardInterrupt: checkpoint + exports of what exists, then re-raised.
    """
    from jaxrig import jit_memory
    from jaxrig import pipeline as pl
    from jaxrig.checkpoint import Checkpointer, CheckpointWriteError

    t_scene = time.perf_counter()
    path, generated, scene, gt = _scene_and_gt(config)
    scene_s = time.perf_counter() - t_scene
    pcfg = pipeline_config(config)
    if pcfg.pose_source == "gt" and gt is None:
        raise JobError(f"pose.source=gt needs ground truth, but {path}/gt does not exist")
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"),
                        max_to_keep=int(config.checkpoint.max_to_keep))
    ckpt.check_config(config_dict(config), ignore=CONFIG_IGNORE)
    with open(os.path.join(workdir, "config.json"), "w") as f:
        f.write(config.to_json_best_effort(indent=2, sort_keys=True))
    pipe = pl.Pipeline(pcfg, scene.names, scene.image_sizes, gt)
    resumed = checkpoint_restore(ckpt, pipe)
    last_t = int(pipe.state.timestep) if resumed else -1
    log_path = os.path.join(workdir, "log.jsonl")
    if not resumed and os.path.exists(log_path):
        os.remove(log_path)
    if resumed:
        log(f"resuming from the checkpoint at timestep {last_t} "
            f"({pipe.num_keyframes} keyframes) in {ckpt.directory}")
    bar = Progress(len(scene))
    every = int(config.checkpoint.every)
    kf_at_ckpt = pipe.num_keyframes
    t_start = time.perf_counter()
    done = 0
    interrupted = False
    try:
        for frame in scene:
            done += 1
            if frame.index <= last_t:
                pipe.skip(frame)
                continue
            outs = pipe.step(frame)
            with open(log_path, "a") as f:
                for o in outs:
                    if o.phase == "keyframe":
                        f.write(json.dumps(o.metrics) + "\n")
            ms = pipe.keyframe_ms[-1] if pipe.keyframe_ms else 0.0
            last = pipe.log[-1].get("psnr_last_step") if pipe.log else None
            bar.update(done, phase=outs[-1].phase if outs else "-", kf=pipe.num_keyframes,
                       gaussians=pipe.num_gaussians, ms_per_kf=f"{ms:.0f}", psnr=last)
            if (every > 0 and pipe.bootstrapped
                    and pipe.num_keyframes - kf_at_ckpt >= every):
                try:
                    checkpoint_save(ckpt, pipe, config)
                except CheckpointWriteError as e:  # e.g. disk full: keep going, warn
                    log(f"warning: {' '.join(str(e).split())}")
                kf_at_ckpt = pipe.num_keyframes
                write_metrics(workdir, pipe, gt, time.perf_counter() - t_start, partial=True)
        with open(log_path, "a") as f:  # a bootstrap still waiting: one last try
            f.writelines(json.dumps(o.metrics) + "\n" for o in pipe.end_of_stream()
                         if o.phase == "keyframe")
        bar.close()
        pipe.finish_bootstrap_or_raise()
        if pcfg.refine_iters > 0 and pipe.state is not None and (
                int(pipe.state.timestep) + 1) not in ckpt.all_steps():
            pipe.refine(pcfg.refine_iters)
    except KeyboardInterrupt:
        bar.close()
        interrupted = True
    except pl.PipelineError as e:
        bar.close()
        raise JobError(str(e)) from e
    if pipe.state is None:
        if interrupted:
            raise KeyboardInterrupt(f"interrupted during the bootstrap after {pipe._seen} "
                                    "timestep(s): nothing to save")
        raise JobError("nothing was reconstructed")
    pipe.close()  # no more compiles ahead
    refined = pcfg.refine_iters > 0 and not interrupted
    t_end = time.perf_counter()
    checkpoint_save(ckpt, pipe, config, int(pipe.state.timestep) + (1 if refined else 0))
    ckpt.close()
    t_ck = time.perf_counter()
    eval_cfg = config.get("eval") or {}
    metrics = write_metrics(workdir, pipe, gt, t_end - t_start, partial=interrupted,
                            pose_align_steps=int(eval_cfg.get("test_pose_align_steps", 0)))
    t_ev = time.perf_counter()
    metrics["export_seconds"] = {}
    metrics["exports"] = export_all(workdir, pipe, config, gt, metrics["export_seconds"])
    metrics["phase_seconds"] = {"scene": round(scene_s, 2), "stream": round(t_end - t_start, 2),
                                "checkpoint": round(t_ck - t_end, 2),
                                "evaluation": round(t_ev - t_ck, 2),
                                "exports": round(time.perf_counter() - t_ev, 2)}
    pre = pipe.steps.prewarm
    if pre is not None:
        metrics["prewarmed"] = {"compiles": len(pre.compiled), "seconds": round(pre.seconds, 1)}
    metrics["jit_maps"] = {"peak": pipe.jit_maps_peak, "limit": jit_memory.map_limit(),
                           "cache_clears": pipe.jit_cache_clears}
    metrics.update(scene=path, generated=generated, resumed=resumed, interrupted=interrupted,
                   compiles=pipe.steps.compiles(), cameras=list(scene.names),
                   image_sizes=[list(s) for s in scene.image_sizes],
                   gaussian_capacity=pipe.state.gaussian_capacity,
                   keyframe_capacity=pipe.state.keyframe_capacity)
    if metrics.get("path_length") is not None:
        metrics["gt_path_length_m"] = metrics["path_length"]
    with open(os.path.join(workdir, "log.jsonl"), "w") as f:  # consistent with the state
        f.writelines(json.dumps(r) + "\n" for r in pipe.log)
    with open(os.path.join(workdir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    if interrupted:
        raise KeyboardInterrupt("interrupted: checkpoint and exports written")
    return metrics


def trajectory_metrics(pipe, gt) -> dict:
    """Central-camera ATE (Sim3) against the ground truth, and the path length."""
    from jaxrig.io.tum import TumTrajectory
    from jaxrig.metrics import evaluate_trajectory

    poses = pipe.central_poses()
    name = pipe.names[pipe.rig.central]
    ts = sorted(poses)
    out = {"central_camera": name, "posed_timesteps": len(ts)}
    if gt is None or name not in gt.trajectories or len(ts) < 3:
        return out
    import jax.numpy as jnp
    import jaxlie

    wfc = np.stack([np.linalg.inv(np.asarray(jaxlie.SE3(jnp.asarray(poses[t])).as_matrix(),
                                             np.float64)) for t in ts])
    ref = gt.trajectories[name]
    stamps = np.asarray([pipe.timestamps[t][pipe.rig.central] for t in ts])
    est = TumTrajectory.from_matrices(stamps, wfc)
    m = evaluate_trajectory(est, ref, "sim3")
    sel = np.isin(np.round(ref.timestamps, 6), np.round(stamps, 6))
    p = ref.positions[sel]
    path = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0
    out.update(ate_rmse=m.ate_rmse, path_length=path,
               ate_percent=100.0 * m.ate_rmse / path if path > 0 else None,
               rpe_trans_rmse=m.rpe_trans_rmse, rpe_rot_rmse_deg=m.rpe_rot_rmse_deg,
               sim3_scale=m.scale, ate_timesteps=m.n)
    return out


def write_metrics(workdir: str, pipe, gt, seconds: float, partial: bool = False,
                  pose_align_steps: int = 0) -> dict:
    """Evaluate held-out views + trajectory and write ``metrics.json``.

    ``pose_align_steps > 0`` adds ``test_psnr_pose_aligned`` / ``test_ssim_pose_aligned``:
    the held-out views after each timestep's central pose is aligned to its own images
    with the Gaussians frozen (`jaxrig.heldout`; the pose-free NVS protocol), and the
    mean size of that alignment. ``test_psnr`` stays the score at the tracked poses.
    """
    rows = pipe.evaluate_test(pose_align_steps) if pipe.test_timesteps else []
    n_kf = max(len(pipe.keyframe_ms), 1)

    def mean(key):
        vals = [r[key] for r in rows if key in r]
        return float(np.mean(vals)) if vals else None

    metrics = {
        "test_psnr": mean("psnr"),
        "test_ssim": mean("ssim"),
        "test_views": len(rows),
        "test_psnr_pose_aligned": mean("psnr_pose_aligned"),
        "test_ssim_pose_aligned": mean("ssim_pose_aligned"),
        "test_pose_align_deg": mean("pose_align_deg"),
        "test_pose_align_steps": int(pose_align_steps),
        **trajectory_metrics(pipe, gt),
        "num_gaussians": pipe.num_gaussians,
        "peak_gaussians": int(pipe.state.peak_gaussians),
        "keyframes": pipe.num_keyframes,
        "train_steps": int(pipe.state.optim.step),  # one step = the K cameras of a keyframe
        "timesteps": len(pipe.timestamps),
        "ms_per_keyframe": float(np.mean(pipe.keyframe_ms)) if pipe.keyframe_ms else None,
        "ms_per_keyframe_warm": (float(np.median(pipe.keyframe_ms[len(pipe.keyframe_ms) // 2:]))
                                 if pipe.keyframe_ms else None),
        "stage_ms": {k: v / n_kf for k, v in pipe.stage_ms.items()},
        "bootstrap_ms": pipe.bootstrap_ms,
        # iters_per_frame steps on non-keyframe timesteps: total, and per keyframe
        "frame_optimization_ms": pipe.frame_opt_ms,
        "frame_optimization_per_keyframe_ms": pipe.frame_opt_ms / n_kf,
        "seconds": seconds,
        "partial": partial,
        "per_view": rows,
    }
    if "ate_rmse" not in metrics:
        metrics.update(ate_rmse=None, path_length=None)
    with open(os.path.join(workdir, "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=2)
    return metrics


def print_final_table(metrics: dict) -> None:
    """The final summary (stdout); the JSON line of reconstruct follows it."""
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    print("-" * 52)
    print(f"keyframes          {metrics['keyframes']}   timesteps {metrics['timesteps']}")
    print(f"gaussians          {metrics['num_gaussians']} (peak {metrics['peak_gaussians']})")
    print(f"test PSNR / SSIM   {f(metrics['test_psnr'], '.2f')} dB / "
          f"{f(metrics['test_ssim'], '.4f')}  ({metrics['test_views']} views)")
    if metrics.get("test_psnr_pose_aligned") is not None:
        print(f"  pose-aligned     {f(metrics['test_psnr_pose_aligned'], '.2f')} dB / "
              f"{f(metrics['test_ssim_pose_aligned'], '.4f')}  (test poses aligned to their "
              f"images, {metrics['test_pose_align_steps']} steps, mean "
              f"{f(metrics['test_pose_align_deg'], '.3f')} deg)")
    print(f"central ATE        {f(metrics.get('ate_rmse'), '.4f')} m = "
          f"{f(metrics.get('ate_percent'), '.3f')} % of {f(metrics.get('path_length'), '.1f')} m")
    print(f"ms per keyframe    {f(metrics['ms_per_keyframe'], '.0f')} (warm median "
          f"{f(metrics['ms_per_keyframe_warm'], '.0f')})")
    if metrics.get("frame_optimization_ms"):
        print(f"+ non-keyframe optimisation {metrics['frame_optimization_ms'] / 1e3:.1f} s "
              f"({metrics['frame_optimization_per_keyframe_ms']:.0f} ms per keyframe); "
              f"{metrics.get('train_steps')} training steps")
    k_cams = len(metrics.get("cameras") or []) or None

    def stage_row(name, v):
        per_cam = f"{v / k_cams:13.1f}" if k_cams else f"{'n/a':>13s}"
        print(f"  {name:18s} {v:11.1f} {per_cam}")

    print(f"  {'stage (Table 3)':18s} {'ms/keyframe':>11s} {'ms/camera-kf':>13s}")
    for k, v in metrics["stage_ms"].items():
        stage_row(k, v)
    stage_row("total", sum(metrics["stage_ms"].values()))
    print(f"wall               {metrics['seconds']:.1f} s")
    print("-" * 52)


# ------------------------------------------------------------------------- exports


def export_all(workdir: str, pipe, config, gt=None, seconds: dict | None = None) -> dict:
    """point_cloud.ply, colmap/, trajectory/<cam>.txt, rig.json, renders/, flythrough.mp4.

    Returns what each export wrote (counts); ``seconds``, if given, receives each
    export's wall time."""
    import jax.numpy as jnp
    import jaxlie

    from jaxrig import pipeline as pl
    from jaxrig.io.ply import write_ply
    from jaxrig.io.tum import TumTrajectory, write_tum

    out = {}
    seconds = {} if seconds is None else seconds
    clock = [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        seconds[name] = round(now - clock[0], 2)
        clock[0] = now

    ex = config.export
    g = pipe.state.gaussians()
    if ex.ply:
        out["point_cloud.ply"] = write_ply(os.path.join(workdir, "point_cloud.ply"), g)
        lap("point_cloud.ply")
    cam_poses = pipe.camera_poses()  # {t: [K, 7]}
    ts = sorted(cam_poses)
    mats = {t: np.stack([np.asarray(jaxlie.SE3(jnp.asarray(p)).as_matrix(), np.float64)
                         for p in cam_poses[t]]) for t in ts}
    tdir = os.path.join(workdir, "trajectory")
    os.makedirs(tdir, exist_ok=True)
    for k, name in enumerate(pipe.names):
        stamps = [pipe.timestamps[t][k] for t in ts]
        wfc = np.stack([np.linalg.inv(mats[t][k]) for t in ts])
        write_tum(os.path.join(tdir, f"{name}.txt"), TumTrajectory.from_matrices(stamps, wfc))
    out["trajectory"] = len(ts)
    rel = np.asarray(pl_rel(pipe))
    rig = {
        "cameras": list(pipe.names), "central_index": pipe.rig.central,
        "central_camera": pipe.names[pipe.rig.central], "tree": pl.tree_json(pipe.rig.tree),
        "pose_source": pipe.config.pose_source,
        "trajectory_timesteps": [int(t) for t in ts],
        "test_timesteps": [int(t) for t in pipe.test_timesteps],
        "intrinsics": {n: dict(zip(("fx", "fy", "cx", "cy"),
                                   map(float, np.asarray(pipe.state.optim.keyframes.intrinsics)[k]),
                                   strict=True)) | {"width": pipe.width, "height": pipe.height}
                       for k, n in enumerate(pipe.names)},
        "focal_px": [float(x) for x in np.asarray(pipe.state.optim.keyframes.intrinsics)[:, 0]],
        "cam_from_central": {n: np.asarray(jaxlie.SE3(jnp.asarray(rel[k])).as_matrix()
                                           ).tolist() for k, n in enumerate(pipe.names)},
    }
    with open(os.path.join(workdir, "rig.json"), "w") as f:
        json.dump(rig, f, indent=2)
    lap("trajectory+rig.json")
    if ex.colmap:
        from jaxrig.io.colmap import export_colmap

        kf_ts = [int(t) for t in np.asarray(pipe.state.kf_timestep)[: pipe.num_keyframes]]
        alive = np.asarray(g.alive)
        op = np.where(alive, np.asarray(g.opacities()), -1.0)
        idx = np.argsort(-op)[: min(int(ex.colmap_points), int(alive.sum()))]
        c0 = 0.28209479177387814
        colors = np.clip(np.asarray(g.sh)[idx, 0] * c0 + 0.5, 0, 1)
        cpos = pipe.central_poses()
        out["colmap"] = export_colmap(
            os.path.join(workdir, "colmap"), pipe.names,
            np.asarray(pipe.state.optim.keyframes.intrinsics), (pipe.width, pipe.height),
            pipe.rig.central, np.stack([np.asarray(jaxlie.SE3(jnp.asarray(r)).as_matrix())
                                        for r in rel]),
            kf_ts, np.stack([np.asarray(jaxlie.SE3(jnp.asarray(cpos[t])).as_matrix())
                             for t in kf_ts]),
            np.asarray(g.means)[idx], colors)
        lap("colmap")
    if ex.renders:
        out["renders"] = export_renders(os.path.join(workdir, "renders"), pipe)
        lap("renders")
    if ex.video:
        out["flythrough.mp4"] = export_video(os.path.join(workdir, "flythrough.mp4"), pipe,
                                             int(ex.video_fps))
        lap("flythrough.mp4")
    return out


def pl_rel(pipe):
    from jaxrig.pipeline import _current_rel

    return _current_rel(pipe.state.optim)


def export_renders(out_dir: str, pipe) -> int:
    """Held-out views: ``renders/{t:06d}_{cam}.png`` (render | ground truth side by side)."""
    import imageio.v2 as imageio
    import jax.numpy as jnp

    os.makedirs(out_dir, exist_ok=True)
    rel = pl_rel(pipe)
    from jaxrig.pipeline import _compose

    g = pipe.state.gaussians()
    ts = [t for t in pipe.test_timesteps if t in pipe.test_images]
    done = pipe.test_renders()  # the final evaluation's renders of this same state

    def render(t):
        if t in done:
            return done[t]
        poses = _compose(rel, jnp.asarray(pipe.trajectory[t], jnp.float32))
        rgb = pipe.steps.views(g, poses, pipe.state.optim.keyframes.intrinsics)
        return (np.asarray(rgb) * 255).round().astype(np.uint8)

    n = 0
    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # as `export_video`
        renders = list(pool.map(render, ts))
    for t, rgb in zip(ts, renders, strict=True):
        for k, name in enumerate(pipe.names):
            img = np.concatenate([rgb[k], pipe.test_images[t][k]], axis=1)
            imageio.imwrite(os.path.join(out_dir, f"{t:06d}_{name}.png"), img)
            n += 1
    return n


def export_video(path: str, pipe, fps: int = 10) -> int:
    """A fly-through along the trajectory: the K cameras side by side, every posed timestep."""
    import imageio.v2 as imageio

    poses = pipe.camera_poses()
    intr = pipe.state.optim.keyframes.intrinsics
    import jax.numpy as jnp

    g = pipe.state.gaussians()

    def frame(t):
        rgb = np.asarray(pipe.steps.views(g, jnp.asarray(poses[t]), intr))
        img = (np.concatenate(list(rgb), axis=1) * 255).round().astype(np.uint8)
        h, w = img.shape[:2]
        return img[: h - h % 2, : w - w % 2]

    frames = 0
    writer = imageio.get_writer(path, fps=fps, codec="libx264", quality=7,
                                macro_block_size=2)
    try:  # two renders in flight (`ViewRenderer` is thread-safe), frames written in order
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            for img in pool.map(frame, sorted(poses)):
                writer.append_data(img)
                frames += 1
    finally:
        writer.close()
    return frames
