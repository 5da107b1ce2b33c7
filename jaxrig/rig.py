"""Central camera choice, the camera tree, and the `Rig` state.

Given the pairwise match distances ``dist [K, K]`` of the rig's first frames (see
`jaxrig.features.match_pair`; ``inf`` = no usable overlap):

* the central camera is ``m = argmin_k sum_j D(k, j)`` with ``D`` the shortest-path
  distance through the overlap graph (``D = d`` for overlapping pairs; a non-overlapping
  pair counts the cheapest chain of overlapping pairs between them; cameras in different
  components count `NO_OVERLAP_PENALTY` · K). On a fully overlapping rig this is the plain
  sum of pairwise distances; on a chain of cameras it picks the middle of the chain;
* the camera tree is built layer by layer from ``m``: layer 0 = ``{m}``; layer L+1 = the
  not-yet-placed cameras that overlap some camera of layer L, each attached to the layer-L
  camera it is closest to. Each layer's *root* is that layer's own central camera
  (minimum summed distance inside the layer). Cameras are registered in layer order,
  each against its parent.
* cameras that overlap nothing reachable from ``m`` raise `RigError` naming them, or are
  dropped (``parent = DROPPED``) with a warning when ``drop_unconnected=True``. Callers
  should first merge cross-time distances (camera u at time t against camera j at t') into
  ``dist`` before giving up; `jaxrig.bootstrap` does.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence

import equinox as eqx
import jaxlie
import numpy as np
from jax import Array

__all__ = [
    "DROPPED",
    "NO_OVERLAP_PENALTY",
    "CameraTree",
    "Rig",
    "RigError",
    "build_tree",
    "central_camera",
]

NO_OVERLAP_PENALTY = 4.0
"""Per camera: what an unreachable pair counts as (times K) in the central-camera sum."""

DROPPED = -2
"""Parent value of a camera dropped because it overlaps no other camera."""


class RigError(ValueError):
    """The rig's cameras cannot be connected (message names the cameras)."""


def _names(k: int, names: Sequence[str] | None) -> list[str]:
    return list(names) if names is not None else [f"cam{i}" for i in range(k)]


def _penalised(dist: np.ndarray) -> np.ndarray:
    """Shortest-path distances (Floyd–Warshall); unreachable pairs get the penalty."""
    d = np.array(dist, np.float64)
    d[np.isnan(d)] = np.inf
    np.fill_diagonal(d, 0.0)
    for k in range(d.shape[0]):
        d = np.minimum(d, d[:, k : k + 1] + d[k : k + 1, :])
    d[~np.isfinite(d)] = NO_OVERLAP_PENALTY * d.shape[0]
    return d


def central_camera(dist: np.ndarray, candidates: Sequence[int] | None = None) -> int:
    """Index of the camera minimising the summed (shortest-path) match distance to the others.

    Args:
      dist: ``[K, K]`` symmetric match distances, ``inf`` for no overlap.
      candidates: restrict the sum and the choice to these cameras (default: all).

    Returns:
      the central camera index (ties: the lowest index).
    """
    d = _penalised(dist)
    idx = np.arange(d.shape[0]) if candidates is None else np.asarray(list(candidates))
    sums = d[np.ix_(idx, idx)].sum(axis=1)
    return int(idx[int(np.argmin(sums))])


@dataclasses.dataclass(frozen=True)
class CameraTree:
    """The camera tree (host-side, static).

    Attributes:
      central: the central camera m.
      parent: ``[K]`` parent of each camera; ``-1`` for m, `DROPPED` for dropped cameras.
      layer: ``[K]`` depth in the tree (0 for m), ``-1`` for dropped cameras.
      order: registration order (m first, then layer by layer).
      layer_roots: the central camera of each layer.
      dropped: cameras dropped because they overlap nothing reachable.
    """

    central: int
    parent: tuple[int, ...]
    layer: tuple[int, ...]
    order: tuple[int, ...]
    layer_roots: tuple[int, ...]
    dropped: tuple[int, ...] = ()

    @property
    def num_cameras(self) -> int:
        return len(self.parent)


def build_tree(
    dist: np.ndarray,
    central: int | None = None,
    names: Sequence[str] | None = None,
    drop_unconnected: bool = False,
) -> CameraTree:
    """Build the camera tree from pairwise match distances (see module docstring).

    Args:
      dist: ``[K, K]`` symmetric match distances, ``inf`` = no overlap.
      central: the root (default: `central_camera` over all cameras that overlap anything).
      names: camera names for messages.
      drop_unconnected: drop unreachable cameras with a warning instead of raising.

    Raises:
      RigError: a camera overlaps no camera reachable from the central one.
    """
    d = np.array(dist, np.float64)
    k = d.shape[0]
    nm = _names(k, names)
    overlap = np.isfinite(d) & ~np.eye(k, dtype=bool)
    if central is None:
        connected = [i for i in range(k) if overlap[i].any()] or list(range(k))
        central = central_camera(d, connected)
    parent = [DROPPED] * k
    layer = [-1] * k
    parent[central], layer[central] = -1, 0
    order, roots = [central], [central]
    frontier = [central]
    depth = 0
    while frontier:
        depth += 1
        new = [j for j in range(k) if layer[j] < 0 and overlap[j, frontier].any()]
        for j in new:
            cands = [f for f in frontier if overlap[j, f]]
            parent[j] = min(cands, key=lambda f: (d[j, f], f))
            layer[j] = depth
        if new:
            roots.append(central_camera(d, new))
            order.extend(sorted(new, key=lambda j: (d[j, parent[j]], j)))
        frontier = new
    missing = [j for j in range(k) if layer[j] < 0]
    if missing:
        msg = (
            f"camera(s) {', '.join(nm[j] for j in missing)} overlap no camera connected to the "
            f"central camera {nm[central]} (fewer verified matches than the minimum with every "
            "other camera, at the first frame and across the first N_init frames); try more "
            "frames, a lower min_matches, or drop them (drop_unconnected=True)"
        )
        if not drop_unconnected:
            raise RigError(msg)
        warnings.warn("dropping " + msg, stacklevel=2)
    return CameraTree(central, tuple(parent), tuple(layer), tuple(order), tuple(roots),
                      tuple(missing))


class Rig(eqx.Module):
    """The rig's inner geometry (a pytree; static parts are fields marked static).

    Attributes:
      cam_from_central: SE3 batch ``[K]``; ``cam_from_central[central]`` is identity.
      focal: ``[K]`` focal length per camera, pixels.
      principal: ``[K, 2]`` principal point per camera, pixels (centres at +0.5).
      central: static, the central camera index.
      parent: static, ``[K]`` tuple, the camera tree (see `CameraTree`).
    """

    cam_from_central: jaxlie.SE3
    focal: Array
    principal: Array
    central: int = eqx.field(static=True)
    parent: tuple[int, ...] = eqx.field(static=True)
