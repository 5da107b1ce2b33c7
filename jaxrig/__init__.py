"""jaxrig: on-the-fly, calibration-free 3D Gaussian Splatting from multi-camera rigs, in JAX.

The public API is curated here; submodules are importable directly too.
"""

from jaxrig import ba as ba
from jaxrig import bootstrap as bootstrap
from jaxrig import camera as camera
from jaxrig import checkpoint as checkpoint
from jaxrig import depth as depth
from jaxrig import features as features
from jaxrig import heldout as heldout
from jaxrig import metrics as metrics
from jaxrig import optimize as optimize
from jaxrig import pipeline as pipeline
from jaxrig import ransac as ransac
from jaxrig import rig as rig
from jaxrig import sampling as sampling
from jaxrig import scheduler as scheduler
from jaxrig import tracking as tracking
from jaxrig.gaussians import Gaussians as Gaussians
from jaxrig.render import render as render
from jaxrig.render import render_rig as render_rig

__version__ = "0.1.0"
