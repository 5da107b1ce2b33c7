"""Strict test configuration (in the style of optimistix/equinox).

* Rank promotion raises, so a silent broadcast between e.g. ``[N]`` and ``[N, 1]``
  is a test failure, not a wrong answer.
* JAX's persistent compilation cache is on, so repeated runs (and CI reruns on
  the same machine) skip recompiling the same shapes.
* equinox's runtime checks raise (see the import below).
"""

import os

# equinox reads EQX_ON_ERROR once, at import. experiments.common defaults it to "nan"
# (the job's executables then stay in the compilation cache), so without this a worker
# that collects a test importing experiments first would run every in-process check in
# "nan" mode (traced bad input returns NaN instead of raising: test_render's
# test_bad_input failed after test_configs). Imported here, first, equinox keeps the
# library default ("raise") or the environment's, whatever the collection order;
# subprocess runs of the experiments still set their own.
import equinox  # noqa: F401
import jax

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "standard")
_cache = os.environ.get("JAXRIG_COMPILATION_CACHE", os.path.expanduser("~/.cache/jaxrig/jax"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
