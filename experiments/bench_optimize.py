"""Benchmark of the joint optimisation and the frequency scheduler (issue 7).

Prints one JSON line per figure. Figures:

* ``step_time``: 10 iterations of one 3-camera keyframe at full resolution, warm, min of
  repeats, wall and this process's CPU time (``uptime`` load included; on a shared
  machine the CPU time is the better estimate of the unloaded wall time), at the
  pipeline's buckets (pair headroom 1.25, visible Gaussians compacted:
  ``max_visible``); ``ms_per_step_all_slots`` is the same step over all N slots.
* ``scheduler_update_time``: one `scheduler.update` (jitted) per keyframe.
* ``on_the_fly``: known (GT) poses, keyframes streamed in order, insertion then
  ``iters`` steps per keyframe (one step = all K cameras of one keyframe), scheduler
  on and off at the same number of steps; PSNR on held-out timesteps (every 8th, offset 4),
  also per test timestep (``psnr_test_per_timestep``, mean over the K cameras).
* ``ceiling``: the same keyframes all inserted, then optimised offline at full
  resolution with uniform sampling for ``ceiling_factor`` × the on-the-fly budget.
* ``pose_refinement``: central poses and relative transforms perturbed by 1° and 5 cm
  at start, on-the-fly with pose optimisation; mean pose error before and after.
  Its pose rates are not the product's (``configs/default.py``: 1e-4 for rotations and
  translations, constant): the product's tracked poses start ~0.05° off, and rotation
  rates of 1e-3 there cost the default job 2.5 dB (28.25 -> 25.74 dB; with this
  figure's whole setting below, decay included, 25.82). Here rotations 1e-3,
  translations 1e-4 (scene units), cam_from_central translation 3e-4, and the
  per-keyframe decay `jaxrig.optimize.OptimConfig.pose_lr_tau`
  = 10 / ``rel_lr_tau`` = 100. Sweep (2026-12-25, 24 timesteps unless noted;
  Sim3-aligned centre error of all cameras, start 5.63 cm): translation 4e-4 -> 5.68
  cm, 1e-4 -> 3.62, 5e-5 -> 4.25; cam_from_central 3e-4 -> 3.45, 1e-3 -> 3.96. At 60
  timesteps (start 5.95 cm): 4.47 cm constant, 3.91 with the decay, 5.12 with the
  decay at translation 4e-4; with the Gaussians inserted from the GT cameras
  (``--insert_gt_poses 1``) 3.67. So neither more step size nor a correct map halves
  it: over ~10 Adam steps per keyframe the photometric translation signal is weak and
  noisy at these baselines.
  ``--gn_iters N`` adds `jaxrig.pose_gn`: after each keyframe's steps, N
  Levenberg-Marquardt iterations on the photometric residual (Gaussians fixed) refine
  the new keyframe's central pose and ``--gn_extra`` earlier ones; ``--gn_rel 1`` also
  ``cam_from_central``. 24 timesteps (start: all cameras 5.63 cm, central 4.40 cm,
  cam_from_central 5.00 cm; Sim3-aligned centres), Adam alone -> ``--gn_iters 3``:
  all cameras 3.82 -> 3.24 cm, central 2.87 -> 1.47 cm, cam_from_central 3.54 -> 4.00
  cm; with ``--gn_extra 2`` 3.01 / 1.48 / 3.62 cm; with ``--gn_rel 1`` (no extra)
  cam_from_central grew to 6.82 cm, and a joint cam_from_central step over 4
  keyframes at a time (tried, removed) to 13.2 cm: each camera's newest Gaussians agree
  with its current cam_from_central, so the photometric residual cannot correct it.
  At 60 timesteps (start 5.95 / 4.71 / 5.00 cm) ``--gn_iters 3 --gn_extra 2`` gave
  3.83 / 2.86 / 3.16 cm against Adam's 3.91 / 2.99 / 3.12: consecutive keyframes agree
  better (RPE 3.60 -> 2.80 cm) but the trajectory drifts as a whole (central centres
  6.1 cm off before alignment), as each keyframe is aligned to a map built from the
  earlier ones. One ``refine_pose`` (3 iterations, full resolution) takes 1.6 s warm on
  2 cores (the ``pose_gn_time`` figure).

Learning rates: the Gaussians train with the product's rates (``configs/default.py``'s
``optim.lr``, what ``experiments.reconstruct`` uses; ``--lrs peer`` for
`jaxrig.optimize.OptimConfig`'s defaults, the figures of reports before 2026-12-24).

Initial Gaussians: ``jaxrig.sampling.insert_timestep`` (the insertion issue's LoG
insertion + merging) fed with the generator's GT depth (sky pixels, depth inf, get a
dome at ``sky_depth`` metres) behind `_insert` — swap in `jaxrig.depth` later.

Usage: ``python -m experiments.bench_optimize --scene_dir DIR [--frames 24] ...``
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import subprocess
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
from PIL import Image

from experiments.common import pipeline_config, setup_jax
from jaxrig import metrics as jm
from jaxrig import optimize as opt
from jaxrig import pose_gn, sampling
from jaxrig import scheduler as sch
from jaxrig.gaussians import Gaussians
from jaxrig.render import count_intersections, render_rig

FILL_STRIDE = 5


def _emit(**kw):
    kw["uptime"] = os.getloadavg()[0]
    print(json.dumps(kw), flush=True)


def _load(scene_dir: str, frames: int):
    rig = json.load(open(os.path.join(scene_dir, "gt", "rig.json")))
    intr_all = json.load(open(os.path.join(scene_dir, "gt", "intrinsics.json")))
    intr_all = intr_all.get("cameras", intr_all)
    names = sorted(rig["cameras"], key=lambda s: int(s[3:]))
    central = int(rig["central_index"])
    images, depths, poses = [], [], []
    for n in names:
        imgs = [np.asarray(Image.open(os.path.join(scene_dir, n, f"{t:06d}.png")).convert("RGB"))
                for t in range(frames)]
        deps = [np.load(os.path.join(scene_dir, "gt", "depth", n, f"{t:06d}.npy"))
                for t in range(frames)]
        tum = np.loadtxt(os.path.join(scene_dir, "gt", f"{n}.txt"))[:frames]
        wfc = [jaxlie.SE3(jnp.asarray(np.r_[r[7], r[4:7], r[1:4]], jnp.float32))
               for r in tum]  # TUM: t x y z qx qy qz qw -> wxyz_xyz
        images.append(np.stack(imgs))
        depths.append(np.stack(deps))
        poses.append(np.stack([np.asarray(p.inverse().wxyz_xyz) for p in wfc]))
    intr = np.array([[intr_all[n][k] for k in ("fx", "fy", "cx", "cy")] for n in names],
                    np.float32)
    images = np.stack(images, 1)  # [T, K, H, W, 3] uint8
    depths = np.stack(depths, 1).astype(np.float32)  # [T, K, H, W]
    cam_from_world = np.stack(poses, 1)  # [T, K, 7]
    c_from_w = cam_from_world[:, central]
    rel = []
    for k in range(len(names)):  # cam_from_central from timestep 0 (rigid rig)
        r = jaxlie.SE3(jnp.asarray(cam_from_world[0, k])) @ jaxlie.SE3(
            jnp.asarray(c_from_w[0])).inverse()
        rel.append(np.asarray(r.wxyz_xyz))
    rel = np.stack(rel)
    rel[central] = [1, 0, 0, 0, 0, 0, 0]
    return images, depths, c_from_w, rel, intr, central, cam_from_world


def _mat(p7):
    return np.asarray(jaxlie.SE3(jnp.asarray(p7)).as_matrix())


def _insert_fn(max_samples, tau_a, stochastic=False, gain=2.0):
    cfg = sampling.InsertConfig(max_samples=max_samples, tau_a=tau_a, stochastic=stochastic,
                                gain=gain)
    return jax.jit(lambda g, *a, key=None: sampling.insert_timestep(g, *a, config=cfg, key=key))


_count = jax.jit(opt.keyframe_intersections, static_argnums=2)
_count_view = jax.jit(count_intersections, static_argnums=(3, 4))


def _insert(insert_fn, state, slot, images_u8, depth, max_samples, sky_depth, render_fn,
            seed=0):
    """Insert keyframe ``slot``'s Gaussians (swap point for the real depth module). The
    stochastic draw's key is keyframe ``slot``'s under ``seed`` (seed 0 keeps the keys
    ``PRNGKey(slot)`` of the figures measured before ``--seed`` reached it)."""
    kf = state.keyframes
    cams = opt.camera_poses(state.params, kf, slot)
    mats = jnp.stack([jnp.asarray(_mat(c)) for c in cams])
    cap = opt.intersection_bucket(_count(state, jnp.asarray(slot), 2), 2.0)
    renders, alpha = render_fn(state.params, state.alive, kf, jnp.asarray(slot), cap)
    img = jnp.asarray(images_u8, jnp.float32) / 255.0
    d = np.where(np.isfinite(depth), depth, sky_depth).astype(np.float32)
    conf = np.ones_like(d)
    g, cnt = sampling.insert_with_growth(
        insert_fn, state.gaussians(), img, mats, kf.intrinsics, jnp.clip(renders, 0, 1),
        jnp.asarray(d), jnp.asarray(conf), num_cameras=img.shape[0], max_samples=max_samples,
        key=jax.random.PRNGKey(int(slot)) if seed == 0
        else jax.random.fold_in(jax.random.PRNGKey(seed), int(slot)))
    g, nfill = _fill(g, images_u8, depth, np.asarray(cams), kf.intrinsics, alpha,
                     FILL_STRIDE, sky_depth)
    return opt.set_gaussians(state, g), int(jnp.sum(cnt.inserted)) + nfill


def _fill(g, images_u8, depth, cams7, intr, alpha, stride, sky_depth):
    """Host-side fill: one Gaussian per ``stride``-th pixel the current render leaves
    uncovered (``alpha < 0.5``), unprojected with GT depth (sky: ``sky_depth``), DC
    colour from the image, isotropic scale ``z·stride / (2 f)``, opacity 0.5."""
    k, h, w = depth.shape
    means, cols, scales = [], [], []
    for i in range(k):
        ys, xs = np.mgrid[stride // 2 : h : stride, stride // 2 : w : stride]
        sel = np.asarray(alpha[i])[ys, xs] < 0.5
        ys, xs = ys[sel], xs[sel]
        z = depth[i, ys, xs]
        z = np.where(np.isfinite(z), z, sky_depth)
        fx, fy, cx, cy = np.asarray(intr[i], np.float64)
        pc = np.stack([(xs + 0.5 - cx) / fx * z, (ys + 0.5 - cy) / fy * z, z], -1)
        wfc = np.asarray(jaxlie.SE3(jnp.asarray(cams7[i])).inverse().as_matrix(), np.float64)
        means.append(pc @ wfc[:3, :3].T + wfc[:3, 3][None, :])
        cols.append(images_u8[i, ys, xs].astype(np.float32) / 255.0)
        scales.append(z / fx * stride * 0.5)
    means, cols, scales = (np.concatenate(a) for a in (means, cols, scales))
    alive = np.asarray(g.alive)
    free = np.flatnonzero(~alive)
    if free.size < means.shape[0]:
        cap = int(2 ** np.ceil(np.log2(alive.sum() + means.shape[0])))
        g = sampling.grow(g, cap)
        alive = np.asarray(g.alive)
        free = np.flatnonzero(~alive)
    idx = free[: means.shape[0]]
    sh = np.asarray(g.sh).copy()
    sh[idx, 0] = (cols - 0.5) / 0.28209479177387814
    g = Gaussians(
        means=g.means.at[idx].set(jnp.asarray(means, jnp.float32)),
        log_scales=g.log_scales.at[idx].set(
            jnp.asarray(np.log(np.repeat(scales[:, None], 3, 1)), jnp.float32)),
        quats=g.quats.at[idx].set(jnp.array([1.0, 0, 0, 0])),
        opacity_logits=g.opacity_logits.at[idx].set(0.0),
        sh=jnp.asarray(sh),
        alive=g.alive.at[idx].set(True),
    )
    return g, int(idx.size)


def _wfc(p7):
    """``[..., 7]`` cam_from_world (wxyz_xyz) -> ``[..., 4, 4]`` world_from_cam, float64."""
    m = np.asarray(jax.vmap(lambda q: jaxlie.SE3(q).inverse().as_matrix())(
        jnp.asarray(p7).reshape(-1, 7)), np.float64)
    return m.reshape(np.shape(p7)[:-1] + (4, 4))


def _mean_angle_deg(rot_ref, rot_est):
    """Mean angle (deg) of ``rot_refᵀ rot_est`` over ``[..., 3, 3]`` rotations."""
    rel = np.swapaxes(rot_ref, -1, -2) @ rot_est
    return float(np.mean(jm.rotation_angle_deg(rel)))


def _align(e, g, with_scale, lever=1.0):
    """``g ≈ [s R | t] e`` for ``[T, 4, 4]`` world_from_cam sets: Umeyama
    (`jaxrig.metrics.umeyama`) on each camera's centre plus the three points ``lever``
    metres along its axes. Centres alone (evo's ATE alignment) leave the roll about a
    near-straight street trajectory undetermined (7° rotation errors here); orientations
    alone weigh a 0.15° mean rotation by the 35 m lever of the trajectory. Returns
    ``(R, t, s)``."""
    def pts(m):
        c = m[:, None, :3, 3]
        return np.concatenate([c, c + lever * np.swapaxes(m[:, :3, :3], -1, -2)], 1)

    return jm.umeyama(pts(e).reshape(-1, 3), pts(g).reshape(-1, 3), with_scale=with_scale)


def pose_errors(est, gt, central, rel_est, rel_gt):
    """Pose errors of ``est [T, K, 7]`` against ``gt [T, K, 7]`` (cam_from_world).

    ``none``: absolute; ``se3`` / ``sim3``: after aligning the estimate's world to GT
    on the central cameras (`_align`) and applying it to every camera — the
    reconstruction's gauge (a common rigid / similarity offset the photometric loss
    cannot see) removed. Each: mean rotation angle (deg) and camera-centre distance
    (cm) over all T x K cameras, and the same over the central camera's trajectory
    alone (``central_*``: what ``cam_from_central`` errors do not enter). ``rpe``:
    consecutive central keyframes' relative motion error (gauge-free): mean, and RMSE
    (``*_rmse``, the convention of `jaxrig.metrics` and evo). ``rel``: non-central
    cameras' cam_from_central (``rel_est`` / ``rel_gt [K, 7]``) rotation angle and centre
    distance."""
    e, g = _wfc(est), _wfc(gt)
    out = {}
    for mode in ("none", "se3", "sim3"):
        r, t, s = np.eye(3), np.zeros(3), 1.0
        if mode != "none":
            r, t, s = _align(e[:, central], g[:, central], mode == "sim3")
        c = s * e[..., :3, 3] @ r.T + t
        rot = r @ e[..., :3, :3]
        dist = np.linalg.norm(c - g[..., :3, 3], axis=-1)  # [T, K]
        out[mode] = {
            "rot_deg": _mean_angle_deg(g[..., :3, :3], rot),
            "centre_cm": float(100 * np.mean(dist)),
            "central_rot_deg": _mean_angle_deg(g[:, central, :3, :3], rot[:, central]),
            "central_centre_cm": float(100 * np.mean(dist[:, central])),
            "scale": float(s)}
    ec, gc = e[:, central], g[:, central]
    de = np.linalg.inv(ec[:-1]) @ ec[1:]
    dg = np.linalg.inv(gc[:-1]) @ gc[1:]
    err = np.linalg.inv(dg) @ de
    # one keyframe has no relative motion: NaN, as the means of no pairs above
    trans_rmse, rot_rmse = jm.rpe(gc, ec) if len(ec) > 1 else (float("nan"),) * 2
    out["rpe"] = {"rot_deg": float(np.mean(jm.rotation_angle_deg(err[:, :3, :3]))),
                  "trans_cm": float(100 * np.mean(np.linalg.norm(err[:, :3, 3], axis=-1))),
                  "rot_deg_rmse": rot_rmse, "trans_cm_rmse": 100 * trans_rmse}
    nc = [k for k in range(e.shape[1]) if k != central]
    re, rg = _wfc(np.asarray(rel_est)[nc]), _wfc(np.asarray(rel_gt)[nc])
    out["rel"] = {
        "rot_deg": _mean_angle_deg(rg[:, :3, :3], re[:, :3, :3]),
        "centre_cm": float(100 * np.mean(np.linalg.norm(re[:, :3, 3] - rg[:, :3, 3], axis=-1)))}
    return out


def _psnr_test(state, test_poses, test_images, intr, render_test, save_dir="", tag=""):
    """Held-out PSNR: ``(mean over all views, [mean over the K cameras per test
    timestep])``. ``save_dir``: also write each view as a PNG of ground truth | render |
    absolute error ×4 (``{tag}_test{i}_cam{k}.png``)."""
    vals = []
    g = state.gaussians()
    w, h = test_images[0].shape[2], test_images[0].shape[1]
    need = max(int(_count_view(g, jaxlie.SE3(jnp.asarray(p)), jnp.asarray(k), w, h))
               for poses in test_poses for p, k in zip(poses, intr, strict=True))
    cap = opt.intersection_bucket(need, 2.0)
    for poses, imgs in zip(test_poses, test_images, strict=True):
        rgb = render_test(g, jnp.asarray(poses), jnp.asarray(intr), cap)
        gt = imgs.astype(np.float32) / 255.0
        mse = np.mean((np.clip(np.asarray(rgb), 0, 1) - gt) ** 2, axis=(1, 2, 3))
        vals.append(-10 * np.log10(mse))
        if save_dir:
            os.makedirs(save_dir, exist_ok=True)
            r = np.clip(np.asarray(rgb), 0, 1)
            for cam in range(r.shape[0]):
                err = np.clip(4.0 * np.abs(r[cam] - gt[cam]), 0, 1)
                row = np.concatenate([gt[cam], r[cam], err], axis=1)
                Image.fromarray((255 * row).astype(np.uint8)).save(
                    os.path.join(save_dir, f"{tag}_test{len(vals) - 1}_cam{cam}.png"))
    return float(np.mean(vals)), [round(float(np.mean(v)), 3) for v in vals]


_GAUSSIAN_LRS = ("lr_means", "lr_log_scales", "lr_quats", "lr_opacity", "lr_sh_dc",
                 "lr_sh_rest")


def product_config():
    """The product's `PipelineConfig` (``configs/default.py`` through
    `experiments.common.pipeline_config`, what `experiments.reconstruct` runs)."""
    from configs import default

    return pipeline_config(default.get_config())


def gaussian_lrs(which: str) -> dict:
    """The Gaussians' learning rates the figures use: ``default`` = the product's
    (``configs/default.py`` through `experiments.common.pipeline_config`, what
    `experiments.reconstruct` trains with), ``peer`` = `jaxrig.optimize.OptimConfig`'s
    defaults (the on-the-fly peer's, tuned for 30 steps per keyframe). Pose learning
    rates are set per figure."""
    if which == "peer":
        return {}
    optim = product_config().optim
    return {k: getattr(optim, k) for k in _GAUSSIAN_LRS}


def run(args):
    global FILL_STRIDE
    FILL_STRIDE = args.fill_stride
    setup_jax()
    images, depths, c_from_w, rel, intr, central, cam_from_world = _load(
        args.scene_dir, args.frames)
    t_all = np.arange(args.frames)
    test_t = t_all[t_all % 8 == 4]
    train_t = t_all[t_all % 8 != 4]
    _, k, h, w, _ = images.shape
    steps = np.linalg.norm(np.diff(np.asarray(
        [jaxlie.SE3(jnp.asarray(p)).inverse().translation() for p in c_from_w]), axis=0), axis=1)
    scene_scale = float(steps.mean() / 0.1)
    base = opt.OptimConfig(scene_scale=scene_scale, lod_factors=(4, 2, 1),
                           optimize_poses=False, prune_every=50,
                           prune_max_radius=args.prune_max_radius * w,
                           background=(0.0, 0.0, 0.0), **gaussian_lrs(args.lrs))
    cap_kf = int(2 ** np.ceil(np.log2(len(train_t))))
    insert_fn = _insert_fn(args.max_samples, args.tau_a, bool(args.stochastic),
                           args.gain)
    step = opt.JitStep()

    @functools.partial(jax.jit, static_argnums=4)
    def render_fn(params, alive, kf, slot, cap):
        c = dict(params)
        rgb, res = opt.render_keyframe(c, alive, kf, slot, 2, base, cap)
        return rgb, res.alpha

    @functools.partial(jax.jit, static_argnums=3)
    def render_test(g, poses, intr_, cap):
        return render_rig(g, jaxlie.SE3(poses), intr_, w, h, max_intersections=cap).rgb

    test_poses = [cam_from_world[t] for t in test_t]
    test_images = [images[t] for t in test_t]

    def fresh(config, perturb=None):
        g = Gaussians.empty(args.capacity, 0)
        rel_ = rel if perturb is None else perturb["rel"]
        return opt.init_state(g, cap_kf, (k, h, w), jnp.asarray(rel_), jnp.asarray(intr),
                              central, config)

    gn_config = None
    if args.gn_iters > 0:
        gn_config = pose_gn.GNConfig(iters=args.gn_iters, rel=bool(args.gn_rel),
                                     rel_prior=args.gn_rel_prior)
    gn_log = []

    def stream(config, scheduling, seed, perturb=None):
        s = sch.frequency_scheduler(sch.SchedulerConfig(
            num_levels=3, scheduling=scheduling, steps_per_level=args.steps_per_level,
            power=args.power))
        upd = jax.jit(s.update)
        sample = jax.jit(s.sample)
        st = fresh(config, perturb)
        ss = s.init(cap_kf)
        caps = {}
        gn_state = pose_gn.init_gn_state(k)
        rng_gn = np.random.default_rng(seed)
        key = jax.random.PRNGKey(seed)
        t0 = time.time()
        nsteps = 0
        for slot, t in enumerate(train_t):
            pose = c_from_w[t] if perturb is None else perturb["central"][slot]
            st = opt.add_keyframe(st, slot, images[t], pose)
            if perturb is not None and args.insert_gt_poses:  # diagnostic: map from GT
                p = dict(st.params)
                p["central_delta"] = p["central_delta"].at[slot].set(0.0)
                p["rel_delta"] = jnp.zeros_like(p["rel_delta"])
                kf_gt = dataclasses.replace(
                    st.keyframes, cam_from_central=jnp.asarray(rel, jnp.float32),
                    central_from_world=st.keyframes.central_from_world.at[slot].set(
                        jnp.asarray(c_from_w[t], jnp.float32)))
                tmp, n_new = _insert(insert_fn, dataclasses.replace(st, params=p, keyframes=kf_gt),
                                 slot, images[t], depths[t], args.max_samples, args.sky_depth,
                                 render_fn, args.seed)
                st = opt.set_gaussians(st, tmp.gaussians())
            else:
                st, n_new = _insert(insert_fn, st, slot, images[t], depths[t],
                                    args.max_samples, args.sky_depth, render_fn, args.seed)
            ss = s.add(ss, slot, sch.gt_spectral_pyramid(
                jnp.asarray(images[t], jnp.float32) / 255.0, (4, 2, 1)))
            for _ in range(args.iters):
                key, sk = jax.random.split(key)
                kf = int(sample(ss, sk))
                lvl = int(ss.level[kf])
                st, m = opt.capacity_step(step, st, kf, lvl, caps)
                ss = upd(ss, kf, lvl, m["render_x"])
                nsteps += 1
            if perturb is not None and gn_config is not None:
                for s_ in pose_gn.refinement_slots(slot, args.gn_extra, rng_gn):
                    st, gn_state, gi = pose_gn.refine_pose(
                        st, gn_state, s_, args.gn_level, gn_config, caps)
                    gn_log.append(gi)
            print(f"keyframe {slot} t={t} steps={nsteps} {time.time() - t0:.0f}s new={n_new} "
                  f"psnr={float(m['psnr']):.2f} level={lvl}", file=sys.stderr, flush=True)
        return st, ss, nsteps, time.time() - t0

    # ---- timings
    if "timing" in args.figures:
        st = fresh(base)
        st = opt.add_keyframe(st, 0, images[0], c_from_w[0])
        st, _ = _insert(insert_fn, st, 0, images[0], depths[0], args.max_samples,
                        args.sky_depth, render_fn, args.seed)
        # The pipeline's buckets (`jaxrig.pipeline.ExactTrain`): pair headroom 1.25 and
        # each camera's visible Gaussians compacted into a `visible_bucket` (the per-slot
        # work follows what the keyframe sees, not the capacity). The step over all N
        # slots (no compaction), the figure of earlier reports, is timed beside it.
        caps, vis = {}, {}
        t0 = time.time()
        st1, m = opt.capacity_step(step, st, 0, 2, caps, 1.25, visible=vis)
        jax.block_until_ready(m["loss"])
        compile_s = time.time() - t0

        def time_steps(batch):
            reps, cpu = [], []
            for _ in range(3):
                t0, c0 = time.time(), time.process_time()
                s2 = st1
                for _ in range(10):
                    s2, m = step(s2, batch)
                jax.block_until_ready(m["loss"])
                reps.append(time.time() - t0)
                cpu.append(time.process_time() - c0)
            return reps, cpu, m

        b_all = opt.Batch(jnp.asarray(0, jnp.int32), 2, caps[2])
        jax.block_until_ready(step(st1, b_all)[1]["loss"])
        reps_all, _, _ = time_steps(b_all)
        b = opt.Batch(jnp.asarray(0, jnp.int32), 2, caps[2], vis[2])
        reps, cpu, m = time_steps(b)
        cams = opt.camera_poses(st.params, st.keyframes, 0)

        @eqx.filter_jit
        def fb(g):
            return eqx.filter_value_and_grad(
                lambda gg: jnp.mean(render_rig(gg, jaxlie.SE3(cams), st.keyframes.intrinsics,
                                               w, h, tile_size=base.tile_size,
                                               max_intersections=caps[2]).rgb))(g)

        jax.block_until_ready(fb(st.gaussians()))
        t0 = time.time()
        for _ in range(10):
            out = fb(st.gaussians())
        jax.block_until_ready(out)
        render_only = time.time() - t0
        _emit(figure="step_time", what="10 steps, 1 keyframe x 3 cams, 320x240 full res",
              render_fwd_bwd_only_10x_s=render_only,
              num_gaussians=int(jnp.sum(st.alive)), capacity=st.alive.shape[0],
              max_intersections=caps[2], num_intersections=int(m["num_intersections"]),
              max_visible=vis[2], num_visible=int(m["num_visible"]),
              ms_per_step=1e3 * min(reps) / 10, cpu_ms_per_step=1e3 * min(cpu) / 10,
              ms_per_step_all_slots=1e3 * min(reps_all) / 10,
              load_1min=os.getloadavg()[0],
              seconds_min=min(reps), seconds_all=reps, first_call_s=compile_s)
        # one `pose_gn.refine_pose` of the keyframe (3 LM iterations, full resolution,
        # the step's buckets), warm: the cost of --gn_iters 3 per refined keyframe
        gcfg = pose_gn.GNConfig(iters=3)
        gn0 = pose_gn.init_gn_state(k)
        pose_gn.refine_pose(st1, gn0, 0, 2, gcfg, caps, vis)
        reps = []
        for _ in range(3):
            t0 = time.time()
            pose_gn.refine_pose(st1, gn0, 0, 2, gcfg, caps, vis)
            reps.append(time.time() - t0)
        _emit(figure="pose_gn_time", what="refine_pose, 3 LM iterations (4 evaluations of "
              "3 base + 18 perturbed views), 1 keyframe x 3 cams, 320x240",
              ms_min=1e3 * min(reps), seconds_all=reps, load_1min=os.getloadavg()[0])
        s = sch.frequency_scheduler()
        ss = s.add(s.init(cap_kf), 0, jnp.ones(4))
        upd = jax.jit(s.update)
        x = m["render_x"]
        jax.block_until_ready(upd(ss, 0, 2, x).r)
        reps = []
        for _ in range(5):
            t0 = time.time()
            for _ in range(100):
                ss = upd(ss, 0, 2, x)
            jax.block_until_ready(ss.r)
            reps.append((time.time() - t0) / 100)
        gt = jnp.asarray(images[0], jnp.float32) / 255.0
        xr = jax.jit(sch.spectral_mass)
        jax.block_until_ready(xr(gt))
        t0 = time.time()
        for _ in range(20):
            jax.block_until_ready(xr(gt))
        _emit(figure="scheduler_update_time", update_ms_min=1e3 * min(reps),
              spectral_mass_3cams_full_res_ms=1e3 * (time.time() - t0) / 20,
              note="update uses render_x computed inside the jitted step (its FFT is in "
                   "the step time); spectral_mass ms = the FFT of 3 full-res images alone")

    results = {}
    if "onthefly" in args.figures:
        for sched in {"both": (True, False), "on": (True,), "off": (False,)}[args.scheduling]:
            st, ss, n, secs = stream(base, sched, args.seed)
            p, per_t = _psnr_test(st, test_poses, test_images, intr, render_test,
                                  args.save_renders, f"onthefly_{'on' if sched else 'off'}")
            results[sched] = (st, n)
            _emit(figure="on_the_fly", scheduling=sched, frames=args.frames,
                  keyframes=len(train_t), test_views=len(test_t) * k, steps=n,
                  iters_per_keyframe=args.iters, psnr_test=p,
                  psnr_test_per_timestep=dict(zip(map(int, test_t), per_t, strict=True)),
                  num_gaussians=int(jnp.sum(st.alive)), capacity=int(st.alive.shape[0]),
                  levels=np.bincount(np.asarray(ss.level)[: len(train_t)], minlength=3).tolist(),
                  seconds=secs, step_compiles=step._cache_size())
    if "ceiling" in args.figures:
        st = fresh(base)
        for slot, t in enumerate(train_t):
            st = opt.add_keyframe(st, slot, images[t], c_from_w[t])
            st, _ = _insert(insert_fn, st, slot, images[t], depths[t], args.max_samples,
                            args.sky_depth, render_fn, args.seed)
        n = args.ceiling_factor * args.iters * len(train_t)
        t0 = time.time()
        chunk = args.iters * len(train_t)
        caps = {}
        lr_schedule = opt.refine_schedule(n, args.refine_lr_final)
        for c in range(args.ceiling_factor):
            st, _ = opt.refine(step, st, chunk, jax.random.PRNGKey(100 + c), capacities=caps,
                               lr_schedule=lr_schedule, start=c * chunk)
            p, per_t = _psnr_test(st, test_poses, test_images, intr, render_test,
                                  args.save_renders if c + 1 == args.ceiling_factor else "",
                                  f"ceiling{c + 1}")
            _emit(figure="ceiling", factor_done=c + 1, factor_target=args.ceiling_factor,
                  steps=(c + 1) * chunk, psnr_test=p,
                  psnr_test_per_timestep=dict(zip(map(int, test_t), per_t, strict=True)),
                  num_gaussians=int(jnp.sum(st.alive)),
                  lr_scale=float(lr_schedule((c + 1) * chunk)),
                  refine_lr_final=args.refine_lr_final,
                  seconds=time.time() - t0, total_steps_target=n)
    if "pose" in args.figures:
        rng = np.random.default_rng(args.seed)

        def perturb_pose(p7):
            ax = rng.normal(size=3)
            ax /= np.linalg.norm(ax)
            dt = rng.normal(size=3)
            dt /= np.linalg.norm(dt)
            d = jaxlie.SE3.exp(jnp.asarray(np.r_[0.05 * dt, np.deg2rad(1.0) * ax], jnp.float32))
            return np.asarray((d @ jaxlie.SE3(jnp.asarray(p7))).wxyz_xyz)

        pert = {"central": [perturb_pose(c_from_w[t]) for t in train_t],
                "rel": np.stack([rel[i] if i == central else perturb_pose(rel[i])
                                 for i in range(k)])}
        cfg = opt.OptimConfig(**{**base.__dict__, "optimize_poses": True,
                                 "lr_pose_rot": args.lr_pose_rot,
                                 "lr_rel_rot": args.lr_rel_rot or args.lr_pose_rot,
                                 "lr_pose_trans": args.lr_pose_trans,
                                 "lr_rel_trans": args.lr_rel_trans or args.lr_pose_trans,
                                 "pose_lr_tau": args.pose_lr_tau,
                                 "rel_lr_tau": args.rel_lr_tau})

        def _est_poses(st):
            est = np.stack([np.asarray(opt.camera_poses(st.params, st.keyframes, slot))
                            for slot in range(len(train_t))])
            rel_est = np.asarray(opt.camera_poses(
                {**st.params, "central_delta": jnp.zeros_like(st.params["central_delta"])},
                dataclasses.replace(st.keyframes, central_from_world=jnp.tile(
                    jnp.array([1.0, 0, 0, 0, 0, 0, 0]), (st.keyframes.capacity, 1))), 0))
            return est, rel_est

        def errors(st):
            est, rel_est = _est_poses(st)
            return pose_errors(est, cam_from_world[train_t], central, rel_est, rel)

        st0 = fresh(cfg, pert)
        for slot, t in enumerate(train_t):
            st0 = opt.add_keyframe(st0, slot, images[t], pert["central"][slot])
        before = errors(st0)
        c0 = time.process_time()
        st, ss, n, secs = stream(cfg, True, args.seed, perturb=pert)
        cpu_s = time.process_time() - c0
        after = errors(st)
        if args.save_poses:
            np.savez(args.save_poses, gt=cam_from_world[train_t], central=central, rel_gt=rel,
                     **{f"{w}_{n_}": a for w, s_ in (("before", st0), ("after", st))
                        for n_, a in zip(("est", "rel"), _est_poses(s_), strict=True)})
        p, _ = _psnr_test(st, test_poses, test_images, intr, render_test)
        _emit(figure="pose_refinement", steps=n,
              rot_err_deg_before=before["none"]["rot_deg"],
              trans_err_cm_before=before["none"]["centre_cm"],
              rot_err_deg_after=after["none"]["rot_deg"],
              trans_err_cm_after=after["none"]["centre_cm"],
              before=before, after=after,
              metric="mean over keyframes x cameras of the rotation angle and camera-centre "
                     "distance to GT; 'none' absolute, 'se3'/'sim3' after aligning the "
                     "central cameras (Umeyama on centres + 1 m axis points; applied to "
                     "every camera); 'rpe' "
                     "consecutive central keyframes; 'rel' cam_from_central of non-central "
                     "cameras (gauge-free)",
              psnr_test_gt_poses=p, seconds=secs, cpu_seconds=cpu_s,
              steps_per_keyframe=np.percentile(np.asarray(ss.steps)[: len(train_t)],
                                               [0, 50, 100]).tolist(),
              lr_pose_rot=args.lr_pose_rot, lr_pose_trans_scene_units=args.lr_pose_trans,
              lr_rel_rot=cfg.lr_rel_rot, lr_rel_trans_scene_units=cfg.lr_rel_trans,
              pose_lr_tau=cfg.pose_lr_tau, rel_lr_tau=cfg.rel_lr_tau,
              insert_gt_poses=args.insert_gt_poses,
              gn=None if gn_config is None else {
                  **dataclasses.asdict(gn_config), "extra": args.gn_extra,
                  "level": args.gn_level, "calls": len(gn_log),
                  "accepted": int(sum(g["accepted"] for g in gn_log)),
                  "cost_ratio_median": float(np.median(
                      [g["cost_after"] / max(g["cost_before"], 1e-12) for g in gn_log]))},
              scene_scale=scene_scale)
    _emit(figure="meta", uptime_str=subprocess.run(["uptime"], capture_output=True,
                                                   text=True).stdout.strip(),
          step_compiles_total=step._cache_size(), frames=args.frames, width=w, height=h,
          scene_scale=scene_scale, max_samples=args.max_samples, tau_a=args.tau_a,
          stochastic=bool(args.stochastic), gain=args.gain, lrs=args.lrs,
          gaussian_lrs={k: getattr(base, k) for k in _GAUSSIAN_LRS},
          prune_max_radius_frac=args.prune_max_radius, refine_lr_final=args.refine_lr_final)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene_dir", required=True)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--max_samples", type=int, default=None,
                    help="insertion: candidates per camera and keyframe (default: the "
                         "product's)")
    ap.add_argument("--tau_a", type=float, default=None,
                    help="insertion threshold on P_a (Eq. 4; default: the product's)")
    ap.add_argument("--stochastic", type=int, default=None,
                    help="insertion: 1 = the peer's draw U < min(gain P_a, 1), 0 = P_a > tau_a "
                         "(default: the product's)")
    ap.add_argument("--gain", type=float, default=None,
                    help="density of the --stochastic draw (default: the product's)")
    ap.add_argument("--capacity", type=int, default=65536)
    ap.add_argument("--fill_stride", type=int, default=5)
    ap.add_argument("--sky_depth", type=float, default=300.0)
    ap.add_argument("--steps_per_level", type=int, default=3)
    ap.add_argument("--power", type=float, default=sch.SchedulerConfig.power,
                    help="on_the_fly figure: keyframes drawn proportional to r ** power")
    ap.add_argument("--ceiling_factor", type=int, default=20)
    ap.add_argument("--prune_max_radius", type=float, default=None,
                    help="prune a Gaussian whose screen radius exceeds this fraction of the "
                         "image width (0: only low-opacity pruning; default: the product's)")
    ap.add_argument("--refine_lr_final", type=float, default=None,
                    help="ceiling: rates decay exponentially to this fraction over the "
                         "whole offline run (1: constant; default: the product's)")
    # Pose-figure rates (see the module docstring for the sweep behind them).
    ap.add_argument("--lr_pose_rot", type=float, default=1e-3)
    ap.add_argument("--lr_pose_trans", type=float, default=1e-4)
    ap.add_argument("--lr_rel_rot", type=float, default=0.0,
                    help="pose figure: cam_from_central rotation lr (0: --lr_pose_rot)")
    ap.add_argument("--lr_rel_trans", type=float, default=3e-4,
                    help="pose figure: cam_from_central translation lr (0: --lr_pose_trans)")
    ap.add_argument("--pose_lr_tau", type=float, default=10.0,
                    help="pose figure: each keyframe's central-pose rate times "
                         "1 / (1 + its steps / tau) (0: constant)")
    ap.add_argument("--rel_lr_tau", type=float, default=100.0,
                    help="pose figure: the cam_from_central rate times "
                         "1 / (1 + steps / tau) (0: constant)")
    ap.add_argument("--insert_gt_poses", type=int, default=0,
                    help="pose figure diagnostic: insert each keyframe's Gaussians from its "
                         "GT cameras (the optimisation still starts from the perturbed poses)")
    ap.add_argument("--save_poses", default="",
                    help="pose figure: .npz of GT / estimated poses before and after")
    ap.add_argument("--lrs", default="default", choices=("default", "peer"),
                    help="Gaussian learning rates: configs/default.py's (the product's) or "
                         "OptimConfig's defaults (the peer's)")
    ap.add_argument("--save_renders", default="",
                    help="on_the_fly / ceiling (last factor): write every held-out view as "
                         "a PNG (ground truth | render | error x4) into this folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scheduling", default="both", choices=("both", "on", "off"),
                    help="on_the_fly figure: which scheduler settings to run")
    ap.add_argument("--gn_iters", type=int, default=0,
                    help="pose figure: Gauss-Newton iterations (jaxrig.pose_gn) on each new "
                         "keyframe after its steps (0: off, Adam only)")
    ap.add_argument("--gn_extra", type=int, default=0,
                    help="pose figure: also refine this many earlier keyframes each time")
    ap.add_argument("--gn_level", type=int, default=2)
    ap.add_argument("--gn_rel", type=int, default=0,
                    help="pose figure: Gauss-Newton also on cam_from_central (GNConfig.rel)")
    ap.add_argument("--gn_rel_prior", type=float, default=1.0)
    ap.add_argument("--figures", default="timing,onthefly,ceiling,pose")
    args = ap.parse_args()
    product = product_config()
    if args.prune_max_radius is None:
        args.prune_max_radius = product.prune_max_radius_frac
    if args.refine_lr_final is None:
        args.refine_lr_final = product.refine_lr_final
    if args.max_samples is None:
        args.max_samples = product.insert.max_samples
    if args.tau_a is None:
        args.tau_a = product.insert.tau_a
    if args.stochastic is None:
        args.stochastic = int(product.insert.stochastic)
    if args.gain is None:
        args.gain = product.insert.gain
    gt = os.path.join(args.scene_dir, "gt", "rig.json")
    if not os.path.isfile(gt):  # one clear line, not a traceback
        ap.exit(2, f"error: {gt} not found: --scene_dir must be a scene written by "
                   f"`python -m experiments.make_scene --frames >= {args.frames} --out DIR`\n")
    run(args)


if __name__ == "__main__":
    main()
