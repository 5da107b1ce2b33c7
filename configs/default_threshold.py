"""The default scene with the paper's insertion rule: a pixel is a candidate where
``P_a > insert.tau_a`` (0.2), instead of the default's stochastic draw.

With `jaxrig.sampling`'s Eq. 5 ``P`` the threshold passes only strong edges, so a view that
sees close up what earlier keyframes saw from afar (a rig driving forward) keeps their
larger Gaussians and stays blurred; lowering the threshold inserts more where the cap
allows (at 0.1 every camera fills its ``insert.max_samples`` = 2048 at every keyframe)
but still only the top-``P_a`` pixels, so it gains less per Gaussian than the draw.

Measured on street/front3, 60 timesteps, 320x240 (2-core AMD EPYC machines):

* The job (``experiments.reconstruct``), both caches empty, 2026-12-25, this -> the
  default (draw, gain 2): held-out PSNR 26.48 -> 28.25 dB, SSIM 0.765 -> 0.827, 93 k ->
  172 k Gaussians, ATE 0.042 / 0.041 %, 218 -> 283 s. With gain 1: 27.99 dB, 142 k
  Gaussians, 279 s. This rule at ``tau_a = 0.1`` (2026-12-24, another machine): 27.04 dB,
  167 k Gaussians.
* Oracle poses and depth (``experiments.bench_optimize --figures onthefly --scheduling on``,
  53 keyframes, 530 steps): threshold 0.2 / 0.15 / 0.1: 28.64 / 29.54 / 29.66 dB with
  175 k / 274 k / 287 k Gaussians; the draw with gain 2 (``--stochastic 1``): 30.87 dB,
  306 k Gaussians.
"""

from configs import default


def get_config():
    config = default.get_config()
    config.insert.stochastic = False
    config.insert.tau_a = 0.2
    config.optim.gaussian_capacity = 131072
    return config
