"""The temperature schedule of Algorithm 2, as a pure function of the epoch.

Temperature is computed, never carried: T(epoch) depends on nothing but the
epoch and the schedule, so resuming, re-chunking or vmapping over settings
cannot make it drift.  Within a reheat cycle of DeltaEpoch epochs, T starts at
T0 (the first cycle) or at the reheat temperature (later cycles) and is
multiplied by DeltaT every TempVar epochs.  T0 = 0 is the greedy baseline.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# DeltaEpoch meaning "never reheat".
NEVER = np.iinfo(np.int32).max


class Schedule(NamedTuple):
    """Schedule hyperparameters: scalars, or arrays with a leading settings axis.

    Attributes:
      t0: initial temperature T (paper: 1000).
      delta_t: cooling factor DeltaT in (0, 1] (paper: 0.85).
      temp_var: TempVar, epochs between coolings (paper: 5).
      delta_epoch: DeltaEpoch, epochs between reheats (paper: 100); ``NEVER``
        for none.
      t_reheat: the temperature a reheat restores (paper: T0).
    """

    t0: jax.Array
    delta_t: jax.Array
    temp_var: jax.Array
    delta_epoch: jax.Array
    t_reheat: jax.Array


def make_schedule(t0=1000.0, delta_t=0.85, temp_var=5, delta_epoch=100, t_reheat=None) -> Schedule:
    """A ``Schedule`` of explicitly typed arrays (float32 temperatures, int32 epochs).

    Scalars or arrays with a settings axis.  ``delta_epoch`` of ``None`` or 0
    means never reheat; ``t_reheat`` of ``None`` means reheat to ``t0``.
    """
    delta_epoch = np.asarray(0 if delta_epoch is None else delta_epoch, np.int64)
    return Schedule(
        t0=jnp.asarray(t0, jnp.float32),
        delta_t=jnp.asarray(delta_t, jnp.float32),
        temp_var=jnp.asarray(temp_var, jnp.int32),
        delta_epoch=jnp.asarray(np.where(delta_epoch == 0, NEVER, delta_epoch), jnp.int32),
        t_reheat=jnp.asarray(t0 if t_reheat is None else t_reheat, jnp.float32),
    )


def temperature(epoch: jax.Array, s: Schedule) -> jax.Array:
    """T at ``epoch``: ``T_start · DeltaT ** ((epoch mod DeltaEpoch) // TempVar)``.

    Args:
      epoch: int32 epoch index, from 0.
      s: the schedule.

    Returns:
      float32 temperature; ``T_start`` is T0 in the first cycle and the reheat
      temperature after each reheat (at epochs DeltaEpoch, 2·DeltaEpoch, …).
    """
    epoch = jnp.asarray(epoch, jnp.int32)
    start = jnp.where(epoch < s.delta_epoch, s.t0, s.t_reheat)
    coolings = (epoch % s.delta_epoch) // s.temp_var
    return start * s.delta_t ** coolings.astype(jnp.float32)
