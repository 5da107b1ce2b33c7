"""Memory mappings held by compiled XLA:CPU executables, and a valve that frees them.

XLA:CPU links each compiled kernel into memory on its own: about three anonymous
mappings (code, read-only data, data) per kernel, so a training step of the rasterizer
holds 2-3 thousand mappings for as long as its executable lives. JAX keeps every
executable it compiled (or loaded from the persistent compilation cache) in its caches,
and a long run compiles many: the bootstrap's solvers, every LOD level, every capacity
bucket it grows through. Linux caps the mappings of one process at
``/proc/sys/vm/max_map_count`` (65530 by default); past it ``mmap`` fails with ENOMEM,
LLVM reports ``LLVM compilation error: Cannot allocate memory`` and the process then
dies with SIGSEGV inside the compile. Measured: the default run (60 timesteps, tracked)
ends at about 24k mappings; a 53-keyframe oracle-pose run died that way at keyframe 50
(a background compile of its 262144-Gaussian bucket); with ``vm.max_map_count`` set to
1500, five compiles of a small function reproduce the same error and segfault.

`relieve` drops JAX's caches (`jax.clear_caches`) once the mappings exceed a fraction of
the limit: the executables still needed are loaded again from the persistent
compilation cache (or recompiled) at their next call, to the same binaries, so results
do not change. Linux only: elsewhere the counts are None and nothing is done.
"""

from __future__ import annotations

import gc
from collections.abc import Callable
from typing import Any

__all__ = ["map_count", "map_limit", "relieve"]

_MAPS = "/proc/self/maps"
_LIMIT = "/proc/sys/vm/max_map_count"


def map_count() -> int | None:
    """Memory mappings of this process (lines of ``/proc/self/maps``); None if unknown."""
    try:
        with open(_MAPS, "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def map_limit() -> int | None:
    """The kernel's per-process mapping limit (``vm.max_map_count``); None if unknown."""
    try:
        with open(_LIMIT) as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def relieve(fraction: float, *, before_clear: Callable[[], Any] | None = None,
            count: int | None = None, limit: int | None = None) -> dict | None:
    """Clear JAX's compilation caches if the mappings exceed ``fraction`` of the limit.

    Call it only where no jitted call is in flight in another thread: ``before_clear``
    (called only when the caches are about to be cleared) is where a caller stops its
    background compiles. ``count`` / ``limit`` default to `map_count` / `map_limit`
    (tests pass their own). Returns None when nothing was done, else ``{"maps_before",
    "maps_after", "limit"}``. ``fraction <= 0`` disables it.
    """
    if fraction <= 0:
        return None
    count = map_count() if count is None else int(count)
    limit = map_limit() if limit is None else int(limit)
    if count is None or limit is None or count <= fraction * limit:
        return None
    import jax

    if before_clear is not None:
        before_clear()
    jax.clear_caches()
    gc.collect()
    after = map_count()
    return {"maps_before": count, "maps_after": after, "limit": limit}
