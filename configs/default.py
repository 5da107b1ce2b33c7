"""Default configuration: the built-in synthetic street scene seen by a 3-camera rig.

Every other config derives from this one (``configs/street.py``, ``aerial.py``,
``tiny.py`` and their variants). Override any field from the command line:
``--config.data.frames=30 --config.pose.source=gt``. `experiments.common` turns this
ConfigDict into the typed `jaxrig.pipeline.PipelineConfig` (the library never reads it).
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    # "full": the rig method. "mono" (central camera only) and "sequential" (cameras
    # as one temporal sequence) are reserved for the evaluation issue's baselines.
    config.mode = "full"

    config.data = ml_collections.ConfigDict()
    # Path to a scene in jaxrig's rig layout. Empty: use the built-in synthetic scene,
    # generated once into `data.cache_dir`.
    config.data.path = ""
    config.data.cache_dir = "~/.cache/jaxrig/scenes"
    config.data.scene = "street"
    config.data.rig = "front3"
    config.data.frames = 60
    config.data.width = 320
    config.data.height = 240
    config.data.scene_seed = 0
    config.data.stride = 1
    config.data.max_frames = 0  # 0: the whole stream
    # Test-hold: timesteps with t % test_every == test_offset are held out for all
    # cameras (tracked for their pose, never used to update the Gaussians). 0: none.
    config.data.test_every = 8
    config.data.test_offset = 4

    config.pose = ml_collections.ConfigDict()
    # "track": calibration-free bootstrap + rig tracking (the method).
    # "gt": oracle poses and intrinsics from the scene's ground truth.
    config.pose.source = "track"
    config.pose.keyframe_every = 1  # "gt" mode: every n-th training timestep is a keyframe
    config.pose.n_init = 8  # bootstrap timesteps
    # views a camera's own track needs to become a bootstrap point (BootstrapConfig)
    config.pose.min_new_point_views = 3
    # At the bootstrap's largest window (3 n_init) and at the end of the stream its focal
    # gate loosens to this multiple; a result beyond it is not used (0: no gate there).
    config.pose.last_try_focal_factor = 3.0

    # Ablation switches (the paper's Table 5 rows).
    config.ablation = ml_collections.ConfigDict()
    config.ablation.single_ba = False  # tracking: every camera on its own, no rig BA
    config.ablation.no_camera_align = False  # mapping starts at identity cam_from_central
    config.ablation.no_scheduling = False  # uniform keyframe sampling, fixed LOD
    config.ablation.no_merging = False  # no inter-camera merging at insertion

    config.depth = ml_collections.ConfigDict()
    # "sweep": plane-sweep stereo (the method). "gt": the scene's ground-truth depth, with
    # pose.source="gt" only (oracle diagnostic: mapping quality without depth error).
    config.depth.source = "sweep"
    config.depth.prev_keyframes = 2
    config.depth.num_depths = 48
    config.depth.num_fine = 9
    config.depth.min_depth = 1.0  # "gt" mode sweep range (metres); "track": from points
    config.depth.max_depth = 200.0
    config.depth.fill_stride = 6  # strided fill of the pixels the render leaves uncovered (0: off)
    # The fill covers measured pixels too (at their sweep depth), not only the unmeasured
    # ones: LoG insertion skips weak texture (`jaxrig.pipeline.DepthSettings.fill_measured`).
    config.depth.fill_measured = True

    config.insert = ml_collections.ConfigDict()
    config.insert.max_samples = 2048  # per camera and keyframe (the top-P_a candidates)
    # Candidates: the on-the-fly peer's stochastic draw, a pixel with probability
    # min(gain * P_a, 1) (P_a: Eq. 4 against the render; the draw's key depends on the
    # seed and the keyframe slot only). The paper's deterministic P_a > tau_a (0.2) passes
    # only strong edges with our Eq. 5 P: views that see close up what earlier keyframes
    # saw from afar keep the earlier, larger Gaussians and stay blurred, while the draw
    # also samples moderate texture, with Gaussians sized by its P (Eq. 6). Default job
    # (street/front3, 60 timesteps, same 2-core EPYC, both caches empty): threshold 0.2 ->
    # draw with gain 1 / 2: 26.48 -> 27.99 / 28.25 dB, SSIM 0.765 -> 0.826 / 0.827, 93 k ->
    # 142 k / 172 k Gaussians, 218 -> 279 / 283 s. `configs/default_threshold.py` is the
    # paper's rule (its docstring has the oracle figures). tau_a is used only without the
    # draw.
    config.insert.stochastic = True
    config.insert.gain = 2.0
    config.insert.tau_a = 0.2
    config.insert.tau_d = 0.1

    config.optim = ml_collections.ConfigDict()
    config.optim.iters_per_keyframe = 10  # one iteration = all K cameras of a keyframe
    # Iterations on each training timestep that is not a keyframe (over the keyframes so
    # far, scheduled as after a keyframe): the mapping budget follows the stream, not
    # only the tracker's keyframe rule. Default run (30 keyframes of 52 training
    # timesteps, 410 instead of 300 steps): held-out PSNR 24.31 -> 25.32 dB.
    config.optim.iters_per_frame = 5
    # Compile LOD levels / the next capacity bucket ahead in a background thread.
    config.optim.prewarm = True
    config.optim.lod_factors = (4, 2, 1)
    config.optim.prune_every = 50
    # Every prune_every steps a Gaussian dies when its opacity is below 0.005 or its screen
    # radius in a trained camera exceeds this fraction of the image width (0: no radius
    # rule). There is no densification to refill what the radius rule removes: at 0.5 the
    # default job (street/front3, 60 timesteps) lost 0.1 dB (26.48 -> 26.37) and the offline
    # refinement of its first 24 timesteps up to 1 dB (34.90 -> 33.90 after 1050 steps at
    # constant rates).
    config.optim.prune_max_radius_frac = 0.0
    config.optim.optimize_poses = True
    config.optim.exposure = False
    # Adam learning rates per parameter group (`jaxrig.optimize.OptimConfig.lr_*`).
    # Positions and pose translations are in scene units (scaled by the scene size), the
    # rest per unit of the raw parameter. OptimConfig's defaults are the peer's (NOTES.md,
    # tuned for 30 steps per keyframe); with 10 here, means / scales / rotations / DC
    # colour move faster. Held-out PSNR of the default run, peer's -> these: 25.29 ->
    # 25.61 dB (scene_seed=1: 24.50 -> 24.66); x2-3: 25.53, x3-6: 25.02, DC colour x3
    # alone: 25.39.
    config.optim.lr = ml_collections.ConfigDict(dict(
        means=1e-4, log_scales=0.015, quats=3e-3, opacity=0.1, sh_dc=0.01, sh_rest=2.5e-4,
        pose_trans=1e-4, pose_rot=1e-4, rel_trans=1e-4, rel_rot=1e-4, exposure=5e-4))
    # Pose-rate decay (`jaxrig.optimize.OptimConfig.pose_lr_tau` / ``rel_lr_tau``): each
    # keyframe's central-pose rates times 1 / (1 + its steps / tau), the cam_from_central
    # rates times 1 / (1 + step / tau); 0: constant rates.
    config.optim.pose_lr_tau = 0.0
    config.optim.rel_lr_tau = 0.0
    # Gauss-Newton photometric refinement of central poses (`jaxrig.pose_gn`): after each
    # keyframe's steps, this many Levenberg-Marquardt iterations on the new keyframe's
    # central pose and on `pose_gn_extra` earlier ones, Gaussians fixed. 0: off.
    config.optim.pose_gn_iters = 0
    config.optim.pose_gn_extra = 2
    config.optim.sh_degree = 0
    # One capacity bucket for the whole default run (172 k Gaussians): every growth
    # recompiles the training step (one compile per LOD level, ~50 s each at load 9 on 2
    # cores). With the threshold insertion's 93 k Gaussians, 262144 instead of 131072 made
    # the default job 54 s longer (cold, 2026-12-24), but not through the training step:
    # with 90 k live Gaussians its time at the two capacities was within run-to-run noise
    # (191 / 219 and 221 / 214 ms; the all-slot cull pass 4.6 / 9.7 ms of it).
    config.optim.gaussian_capacity = 262144
    # Starting (tile, Gaussian) pair capacity per camera at full resolution (LOD level
    # with factor n starts at this / n); a step that needs more is redone exactly with
    # the next power-of-two bucket (one ~25 s compile each). 0: size every level from a
    # first count. The binning sort and raster work lists scale with it (~50 ms per 2^17
    # pairs for a 3-camera step), so a growth costs as much as hundreds of steps with a
    # generous bucket. Measured on the default run (60 timesteps, cold start): this start
    # held at levels 0 and 1 all run and at full resolution until keyframe 27, where it
    # grew once (to 2^20).
    config.optim.max_intersections = 1 << 18
    # Starting bucket of visible Gaussians per camera compacted for each training step at
    # full resolution (factor n: / n): sorting, binning and the projection's backward then
    # follow what a keyframe sees, not the Gaussian capacity. Grows exactly on overflow
    # (default run: held at levels 0 and 1, grew once at full resolution, keyframe 22).
    # 0: off.
    config.optim.max_visible = 1 << 16
    config.optim.keyframe_capacity = 64
    config.optim.refine_iters = 0  # offline refinement after the stream
    # Its learning rates decay exponentially to this fraction of the ones above at its
    # last step (1.0: constant).
    config.optim.refine_lr_final = 0.01

    config.scheduler = ml_collections.ConfigDict()
    config.scheduler.tau_f = 2.0
    config.scheduler.power = 1.0

    config.checkpoint = ml_collections.ConfigDict()
    config.checkpoint.every = 10  # keyframes (0: only at the end and on Ctrl-C)
    config.checkpoint.max_to_keep = 2

    # Held-out evaluation. test_pose_align_steps > 0 also scores every held-out view after
    # its timestep's central pose is aligned to its own images (Adam, Gaussians frozen;
    # `jaxrig.heldout`): the pose-free NVS protocol, which separates the map's quality
    # from the tracker's pose noise. metrics.json keeps test_psnr at the tracked poses and
    # adds test_psnr_pose_aligned. Evaluation only: a workdir resumes across it. Measured on
    # this default run (30 steps): 25.61 -> 25.86 dB, mean alignment 0.078 deg, at ~20 s
    # per held-out timestep on 2 cores (each step costs about one training step).
    config.eval = ml_collections.ConfigDict()
    config.eval.test_pose_align_steps = 0

    # How the job runs, not what it computes (a workdir resumes across these).
    config.runtime = ml_collections.ConfigDict()
    # Drop JAX's compiled executables when this process's memory mappings pass this
    # fraction of vm.max_map_count (`jaxrig.jit_memory`): XLA:CPU maps each compiled
    # kernel, and a run past the limit dies in a compile. 0: never.
    config.runtime.jit_map_fraction = 0.5

    config.export = ml_collections.ConfigDict()
    config.export.ply = True
    config.export.colmap = True
    config.export.colmap_points = 20000
    config.export.renders = True
    config.export.video = True
    config.export.video_fps = 10
    return config
