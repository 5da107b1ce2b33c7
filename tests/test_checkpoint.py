"""Checkpoints: round trip into a template, config-mismatch refusal naming the keys,
and atomicity (a failed or killed write never destroys the previous checkpoint)."""

import os
import signal
import subprocess
import sys
import textwrap

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrig.checkpoint import (
    Checkpointer,
    CheckpointWriteError,
    ConfigMismatchError,
    config_differences,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _State(eqx.Module):
    a: jnp.ndarray
    b: dict
    n: int = eqx.field(static=True)


def _state(x=0.0, size=5):
    return _State(jnp.arange(size, dtype=jnp.float32) + x,
                  {"u": jnp.full((2, 3), x, jnp.float32), "k": jnp.asarray(3, jnp.int32)}, 7)


def test_round_trip_into_template(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    ck.save(3, _state(1.5), {"config": {"a": 1}, "host": {"t": [1, 2]}},
            blobs={"track": {"obj": (1, "two", np.eye(2))}})
    ck.save(9, _state(2.5), {"config": {"a": 1}, "host": {"t": [1, 2, 3]}})
    assert ck.latest_step() == 9 and ck.all_steps() == [3, 9]
    tree, meta, blobs = ck.restore(_state(0.0), step=3)
    np.testing.assert_array_equal(tree.a, np.arange(5) + 1.5)
    np.testing.assert_array_equal(tree.b["u"], 1.5)
    assert tree.n == 7 and meta["host"]["t"] == [1, 2]
    assert blobs["track"]["obj"][1] == "two"
    tree, meta, _ = ck.restore(_state(0.0))
    np.testing.assert_array_equal(tree.a, np.arange(5) + 2.5)
    with pytest.raises(ValueError, match="template"):
        ck.restore(_state(0.0, size=6))


def test_config_differences_and_refusal(tmp_path):
    saved = {"data": {"frames": 4, "path": ""}, "optim": {"lod": [4, 2, 1]},
             "checkpoint": {"every": 1}}
    now = {"data": {"frames": 8, "path": ""}, "optim": {"lod": (4, 2, 1)},
           "checkpoint": {"every": 5}, "extra": 1}
    diffs = config_differences(saved, now, ignore=("checkpoint",))
    assert [d[0] for d in diffs] == ["data.frames", "extra"]
    ck = Checkpointer(tmp_path / "ck")
    ck.save(0, _state(), {"config": saved})
    ck.check_config(dict(saved, checkpoint={"every": 9}), ignore=("checkpoint",))
    with pytest.raises(ConfigMismatchError, match=r"data\.frames.*4.*8") as e:
        ck.check_config(now, ignore=("checkpoint",))
    assert "extra" in str(e.value)


def test_failed_write_keeps_previous(tmp_path, monkeypatch):
    ck = Checkpointer(tmp_path / "ck")
    ck.save(1, _state(1.0), {"config": {}})

    # a write that fails half-way (e.g. the disk is full) raises a clear error ...
    import orbax.checkpoint as ocp

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk)
    with pytest.raises(CheckpointWriteError, match="previous checkpoint.*1.*intact"):
        ck.save(2, _state(2.0), {"config": {}})
    monkeypatch.undo()
    # ... and the previous checkpoint is still the latest and restores
    ck2 = Checkpointer(tmp_path / "ck")
    assert ck2.latest_step() == 1
    tree, _, _ = ck2.restore(_state())
    np.testing.assert_array_equal(tree.a, np.arange(5) + 1.0)


_KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    import jax.numpy as jnp
    import orbax.checkpoint as ocp
    from jaxrig.checkpoint import Checkpointer
    ck = Checkpointer(sys.argv[1])
    big = {"x": jnp.ones((4_000_000,), jnp.float32)}
    # SIGKILL the process in the middle of orbax writing the array data of step 2
    async def dying(self, *a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    ocp.type_handlers.ArrayHandler.serialize = dying
    ocp.type_handlers.NumpyHandler.serialize = dying
    ck.save(2, big, {"config": {"step": 2}})
""")


def test_killed_write_keeps_previous(tmp_path):
    d = tmp_path / "ck"
    ck = Checkpointer(d)
    ck.save(1, {"x": jnp.full((4,), 7.0)}, {"config": {"step": 1}})
    ck.close()
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(d)], cwd=ROOT,
                          env=dict(os.environ, JAX_PLATFORMS="cpu"), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    ck = Checkpointer(d)
    assert ck.latest_step() == 1
    tree, meta, _ = ck.restore({"x": jnp.zeros((4,))})
    np.testing.assert_array_equal(tree["x"], 7.0)
    assert meta["config"] == {"step": 1}
    # the half-written step is gone, and a new save works
    assert not [p for p in os.listdir(d) if "tmp" in p]
    ck.save(2, {"x": jnp.full((4,), 8.0)}, {"config": {"step": 2}})
    assert ck.latest_step() == 2


def test_zero_size_leaves(tmp_path):
    ck = Checkpointer(tmp_path / "ck")
    tree = {"sh_rest": jnp.zeros((8, 0, 3)), "x": jnp.ones(3)}
    ck.save(0, tree, {})
    back, _, _ = ck.restore({"sh_rest": jnp.ones((8, 0, 3)), "x": jnp.zeros(3)})
    assert back["sh_rest"].shape == (8, 0, 3)
    np.testing.assert_array_equal(back["x"], 1.0)
