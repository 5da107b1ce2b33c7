"""`jaxrig.jit_memory`: the mapping count against /proc read independently, and the
valve's clear: executables dropped, mappings returned, results unchanged."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrig import jit_memory

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc is Linux's")


def _kernels(x):  # a few dozen distinct XLA:CPU kernels
    for i in range(12):
        x = jnp.sin(x * (i + 1)) + jnp.cumsum(x, axis=0) * 0.01
        if i % 4 == 0:
            x = x[jnp.argsort(x[:, 0])]
    return jnp.sum(x**2, axis=1)


@linux
def test_map_count_and_limit_read_proc():
    with open("/proc/self/maps") as f:
        lines = len(f.read().splitlines())
    n = jit_memory.map_count()
    assert n is not None and abs(n - lines) <= 8  # the reads themselves may map a page
    with open("/proc/sys/vm/max_map_count") as f:
        assert jit_memory.map_limit() == int(f.read())


def test_relieve_does_nothing_under_the_budget_or_when_off():
    called = []

    def stop():
        called.append(1)

    assert jit_memory.relieve(0.5, count=10, limit=100, before_clear=stop) is None
    assert jit_memory.relieve(0.0, count=99, limit=100, before_clear=stop) is None
    assert called == []


@linux
def test_relieve_clears_executables_and_keeps_results():
    f = jax.jit(_kernels)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(64 + 3, 4)), jnp.float32)
    before = jit_memory.map_count()
    y0 = np.asarray(f(x))
    grown = jit_memory.map_count()
    assert f._cache_size() == 1
    assert grown > before  # XLA:CPU mapped the new executable's kernels
    called = []
    info = jit_memory.relieve(0.5, count=grown, limit=grown,  # over budget by construction
                              before_clear=lambda: called.append(1))
    assert called == [1] and info["maps_before"] == grown and info["limit"] == grown
    assert f._cache_size() == 0
    assert info["maps_after"] < grown  # the executable's mappings were returned
    np.testing.assert_array_equal(np.asarray(f(x)), y0)  # compiled again: same result
