"""The default scene with oracle (ground-truth) poses: isolates mapping quality.

Every training timestep is a keyframe here (53 against the tracked run's 30), so the
stochastic insertion reaches ~290 k Gaussians: the capacity starts at 2^19 so the run stays
in one bucket. From 262144 the run grew once and compiled the training step 12 times
(stream 482 s); from 2^19, 9 times (344 s); held-out PSNR 29.51 / 29.49 dB (2026-12-25,
one 2-core EPYC, compilation cache partly warm in both runs).
"""

from configs import default


def get_config():
    config = default.get_config()
    config.pose.source = "gt"
    config.optim.gaussian_capacity = 1 << 19
    return config
