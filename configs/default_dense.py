"""The default scene with denser insertion: ``insert.tau_a = 0.1`` instead of the paper's 0.2.

With `jaxrig.sampling`'s Eq. 5 ``P`` the paper's threshold passes only strong edges, so a
view that sees close up what earlier keyframes saw from afar (a rig driving forward) keeps
their larger Gaussians and stays blurred; at 0.1 every camera fills its
``insert.max_samples`` (2048) candidates at every keyframe (0.05 inserts the same samples:
the cap binds). The Gaussian capacity is one bucket that holds the result.

Measured on street/front3, 60 timesteps, 320x240, one 2-core AMD EPYC machine
(2026-12-24), default -> this:

* ``scene_seed=0``: held-out PSNR 26.48 -> 27.04 dB, SSIM 0.765 -> 0.790, 93 k -> 167 k
  Gaussians, ATE 0.042 % both; the whole job with an empty compilation cache 236 s ->
  345 s (3.0 -> 5.0 s per keyframe, compiles included), so over issue 8's 5 minutes on
  this CPU.
* ``scene_seed=1``: 25.16 -> 25.82 dB, SSIM 0.720 -> 0.745.
* ``tau_a = 0.1`` with 1024 samples per camera: 26.51 dB, 92 k Gaussians — the gain is
  the extra Gaussians, not the threshold itself.
* Oracle poses and depth (``experiments.bench_optimize --figures onthefly --tau_a 0.1``,
  53 keyframes, 530 steps): 28.64 -> 29.66 dB.
"""

from configs import default


def get_config():
    config = default.get_config()
    config.insert.tau_a = 0.1
    config.optim.gaussian_capacity = 262144
    return config
