"""Orbax checkpoints of the whole engine state.

States are NamedTuples of arrays with a typed PRNG key among them; on disk the
key is stored as ``jax.random.key_data`` and rewrapped on restore.  Restores
take an explicit target of NumPy arrays (shapes and dtypes from
``jax.eval_shape``), so a checkpoint written on one device count restores on
another, and a shape mismatch is an error rather than a silent reshape.
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit the expected state."""


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_disk(state: Any) -> Any:
    """Typed PRNG keys → their raw ``key_data`` (uint32)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, state)


def _abstract_disk(x):
    if isinstance(x, jax.ShapeDtypeStruct) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return jax.eval_shape(jax.random.key_data, x)
    return x


class Checkpoints:
    """A directory of orbax checkpoints, one per saved epoch.

    Args:
      directory: where the checkpoints live.
      max_to_keep: how many recent checkpoints to keep.
      create: create ``directory`` if missing; with False (for reading) a
        missing directory is a ``CheckpointError`` and nothing is created.
    """

    def __init__(self, directory: str | pathlib.Path, max_to_keep: int = 3, create: bool = True):
        self.directory = pathlib.Path(directory).absolute()
        if not create and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoint directory {self.directory}")
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create))

    def save(self, step: int, state: Any) -> None:
        """Saves ``state`` as checkpoint ``step`` and waits until it is on disk."""
        self._manager.save(step, args=ocp.args.StandardSave(to_disk(state)), force=True)
        self._manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def restore(self, abstract_state: Any, step: int | None = None) -> Any:
        """Restores checkpoint ``step`` (default: the latest) into the structure of ``abstract_state``.

        Args:
          abstract_state: the state's ``jax.eval_shape``; typed keys in it are
            rewrapped after loading.
          step: which checkpoint.

        Raises:
          CheckpointError: no checkpoint, an unreadable one, or one whose shapes
            differ from ``abstract_state``.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        disk = jax.tree.map(_abstract_disk, abstract_state)
        target = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), disk)
        try:
            loaded = self._manager.restore(step, args=ocp.args.StandardRestore(target))
        except Exception as err:  # orbax raises many types for damaged files
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise CheckpointError(f"checkpoint {step} in {self.directory} is unreadable: {first[:300]}") from None
        for want, got in zip(jax.tree.leaves(disk), jax.tree.leaves(loaded)):
            if tuple(want.shape) != tuple(np.shape(got)) or np.dtype(want.dtype) != np.asarray(got).dtype:
                raise CheckpointError(
                    f"checkpoint {step} in {self.directory} holds an array of shape {np.shape(got)}, "
                    f"expected {tuple(want.shape)}: it was made with a different configuration")
        return jax.tree.map(
            lambda a, x: jax.random.wrap_key_data(x) if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key)
            else jax.numpy.asarray(x), abstract_state, loaded)

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
