"""Checkpoints of a reconstruction: orbax `CheckpointManager` around a pytree + JSON.

A checkpoint is one orbax step folder ``DIR/<step>/`` with two items:

* ``state``: the pytree's array leaves, saved as a flat ``{"00000": leaf, ...}`` dict
  (`orbax.checkpoint.args.StandardSave`), plus optional opaque host objects pickled
  into ``uint8`` arrays (``blobs``). Restoring needs a *template* pytree with the same
  structure and shapes (`restore` checks both), so static fields (configs, sizes)
  come from the caller's code, never from disk.
* ``meta``: JSON (`orbax.checkpoint.args.JsonSave`): the caller's host bookkeeping
  and the resolved config the run was started with.

**Atomic.** orbax writes a step into a temporary folder and renames it when complete,
and old steps are deleted only after a newer one is committed (``max_to_keep >= 2``), so
a process killed mid-write, or a write that fails (full disk), leaves the previous
checkpoint intact; the half-written folder is ignored (and cleaned up) on the next
open. `Checkpointer.save` turns a failed write into a `CheckpointWriteError` after
cleaning up.

**Config check.** `config_differences` lists the dotted keys whose values differ
between two (nested) config dicts; `Checkpointer.check_config` raises
`ConfigMismatchError` naming them, so a workdir made with another config refuses to
resume.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from collections.abc import Iterable, Mapping
from typing import Any

import jax
import numpy as np

__all__ = [
    "CheckpointWriteError",
    "Checkpointer",
    "ConfigMismatchError",
    "config_differences",
]


class ConfigMismatchError(ValueError):
    """The workdir's checkpoint was made with a different config."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (the previous one is intact)."""


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _normal(v):
    """JSON round-trip normal form (tuples → lists, numpy scalars → Python)."""
    return json.loads(json.dumps(v, default=lambda x: x.tolist() if hasattr(x, "tolist")
                                 else str(x)))


def config_differences(saved: Mapping, current: Mapping,
                       ignore: Iterable[str] = ()) -> list[tuple[str, Any, Any]]:
    """``[(dotted_key, saved_value, current_value)]`` for keys that differ (missing keys
    appear with the value ``"<missing>"``), skipping keys equal to or under an
    ``ignore`` prefix (``"checkpoint"`` skips ``checkpoint.every``)."""
    a, b = _flatten(_normal(dict(saved))), _flatten(_normal(dict(current)))
    ign = tuple(ignore)

    def skipped(key):
        return any(key == p or key.startswith(p + ".") for p in ign)

    diffs = []
    for key in sorted(set(a) | set(b)):
        if skipped(key):
            continue
        va, vb = a.get(key, "<missing>"), b.get(key, "<missing>")
        if va != vb:
            diffs.append((key, va, vb))
    return diffs


class Checkpointer:
    """A thin wrapper of `orbax.checkpoint.CheckpointManager` for one reconstruction.

    Args:
      directory: the checkpoint folder (created).
      max_to_keep: committed steps kept (>= 2 so a new write never replaces the only
        good checkpoint before it is committed).
    """

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 2):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = os.path.abspath(os.fspath(directory))
        os.makedirs(self.directory, exist_ok=True)
        self._clean_partial()
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max(int(max_to_keep), 2), create=True,
                enable_async_checkpointing=False),
        )

    def _clean_partial(self) -> None:
        """Remove half-written step folders a killed process left behind."""
        for name in os.listdir(self.directory):
            if ".orbax-checkpoint-tmp" in name:
                shutil.rmtree(os.path.join(self.directory, name), ignore_errors=True)

    # ------------------------------------------------------------------ queries

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    # ------------------------------------------------------------------ save

    def save(self, step: int, tree: Any, meta: dict, blobs: Mapping[str, Any] | None = None,
             ) -> None:
        """Save ``tree`` (a pytree of arrays), ``meta`` (JSON) and pickled ``blobs``.

        Blocks until the step is committed. Raises `CheckpointWriteError` when the
        write fails (the previous checkpoint is untouched).
        """
        ocp = self._ocp
        leaves = jax.tree_util.tree_leaves(tree)
        # orbax refuses zero-size arrays: they are stored as a 1-element placeholder (their
        # shape comes from the template on restore)
        item = {"leaves": {f"{i:05d}": np.asarray(x) if np.size(x) else
                           np.zeros((1,), np.asarray(x).dtype) for i, x in enumerate(leaves)}}
        if blobs:
            item["blobs"] = {k: np.frombuffer(pickle.dumps(v, protocol=4), np.uint8).copy()
                             for k, v in blobs.items()}
        try:
            self.manager.save(int(step), args=ocp.args.Composite(
                state=ocp.args.StandardSave(item), meta=ocp.args.JsonSave(_normal(meta))),
                force=True)
            self.manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001 - disk full, permissions, ...
            self._clean_partial()
            raise CheckpointWriteError(
                f"checkpoint step {step} could not be written to {self.directory}: {e}; "
                f"the previous checkpoint (step {self.latest_step()}) is intact") from e

    # ------------------------------------------------------------------ restore

    def restore_meta(self, step: int | None = None) -> dict | None:
        """The JSON item of ``step`` (default: latest), or None without checkpoints."""
        ocp = self._ocp
        step = self.latest_step() if step is None else step
        if step is None:
            return None
        out = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(out["meta"])

    def restore(self, template: Any, step: int | None = None) -> tuple[Any, dict, dict]:
        """Restore ``(tree, meta, blobs)`` of ``step`` (default: latest) into ``template``.

        Raises ``ValueError`` when the saved leaves do not match the template's count,
        shapes or dtypes (the message names the first mismatch).
        """
        ocp = self._ocp
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
        saved = out["state"]["leaves"]
        leaves, treedef = jax.tree_util.tree_flatten(template)
        keys = sorted(saved)
        if len(keys) != len(leaves):
            raise ValueError(f"checkpoint {step}: {len(keys)} arrays, template has {len(leaves)}")
        new = []
        for key, ref in zip(keys, leaves, strict=True):
            arr = np.asarray(saved[key])
            ref_shape, ref_dtype = np.shape(ref), np.asarray(ref).dtype
            if np.size(ref) == 0 and arr.shape == (1,):
                arr = np.zeros(ref_shape, arr.dtype)
            if arr.shape != ref_shape or arr.dtype != ref_dtype:
                raise ValueError(f"checkpoint {step}: leaf {key} is {arr.dtype}{list(arr.shape)}, "
                                 f"template {ref_dtype}{list(ref_shape)}")
            new.append(jax.numpy.asarray(arr))
        blobs = {k: pickle.loads(np.asarray(v).tobytes())
                 for k, v in out["state"].get("blobs", {}).items()}
        return jax.tree_util.tree_unflatten(treedef, new), dict(out["meta"]), blobs

    # ------------------------------------------------------------------ config

    def check_config(self, current: Mapping, ignore: Iterable[str] = (),
                     step: int | None = None) -> None:
        """Raise `ConfigMismatchError` when the checkpoint's ``meta["config"]`` differs."""
        meta = self.restore_meta(step)
        if meta is None or "config" not in meta:
            return
        diffs = config_differences(meta["config"], current, ignore)
        if diffs:
            shown = ", ".join(f"{k} (checkpoint {a!r}, now {b!r})" for k, a, b in diffs[:8])
            more = f" and {len(diffs) - 8} more" if len(diffs) > 8 else ""
            raise ConfigMismatchError(
                f"{self.directory} was made with a different config; differing keys: "
                f"{shown}{more}. Use another --workdir or the original config.")

    def close(self) -> None:
        self.manager.close()
