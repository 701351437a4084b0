"""Replica exchange (parallel tempering) between the chains of one setting.

The chains of a setting form ladders of R rungs: chain c is rung ``c mod R`` of
ladder ``c // R`` and runs at ``T(epoch) · scale[rung]``, the schedule's
temperature times a geometric factor from 1 (rung 0, the coldest) to
``top`` (rung R − 1).  Every N epochs neighbouring rungs of each ladder
propose to swap their states, alternately the pairs (0, 1), (2, 3), … and
(1, 2), (3, 4), …, each accepted with the standard probability

    min(1, exp((1/T_i − 1/T_j) · (E_i − E_j)))

which keeps the product of the rungs' Boltzmann distributions stationary
(detailed balance).  A swap exchanges the current parameters and energy;
each chain keeps its key, counts and best-so-far (updated if the state it
receives is better).

Swaps run between compiled chunks, on the whole ``[S, C]`` state: the chain
axis is sharded over devices inside ``sa.make_runner``, and a swap outside it
needs no collectives.  The training loop cuts its chunks at multiples of N,
so where the chunks fall changes nothing.  A swap round's random numbers come
from fold_in(fold_in(key of the ladder's rung-0 chain, EXCHANGE_TAG), epoch),
so a ladder's result does not depend on how many ladders run beside it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.engine import sa
from mjx_biped.engine.keys import EXCHANGE_TAG
from mjx_biped.engine.schedule import temperature


def ladder(n_chains: int, rungs: int, top: float) -> np.ndarray:
    """``[C]`` temperature factors: ``top ** (rung / (R − 1))`` for chain c at rung ``c mod R``."""
    if rungs < 1 or n_chains % rungs:
        raise ValueError(f"the chain count {n_chains} must be a multiple of the ladder's rungs {rungs}")
    rung = np.arange(n_chains) % rungs
    return (np.float32(top) ** (rung / max(rungs - 1, 1))).astype(np.float32)


def swap_probability(t_i: jax.Array, t_j: jax.Array, e_i: jax.Array, e_j: jax.Array) -> jax.Array:
    """``min(1, exp((1/T_i − 1/T_j)(E_i − E_j)))``; 0 where either T is 0 (greedy chains never swap)."""
    live = (t_i > 0) & (t_j > 0)
    beta_i, beta_j = (jnp.where(live, 1.0 / jnp.where(live, t, 1.0), 0.0) for t in (t_i, t_j))
    log_a = jnp.minimum((beta_i - beta_j) * (e_i - e_j), 0.0)
    return jnp.where(live & ~jnp.isnan(log_a), jnp.exp(log_a), 0.0)


def _swap_partner(on: jax.Array) -> jax.Array:
    """The rung each rung takes its state from: swaps ``on [..., R − 1]`` of disjoint pairs (r, r + 1) → ``[..., R]``."""
    rungs = on.shape[-1] + 1
    up = jnp.concatenate([on, jnp.zeros_like(on[..., :1])], -1)  # rung r takes r + 1
    down = jnp.concatenate([jnp.zeros_like(on[..., :1]), on], -1)  # rung r takes r − 1
    here = jnp.arange(rungs)
    return jnp.where(up, here + 1, jnp.where(down, here - 1, here))


def exchange_round(state: sa.ChainState, settings: sa.Settings, rungs: int, every: int
                   ) -> tuple[sa.ChainState, jax.Array, jax.Array]:
    """The swap round due at the state's epoch (a multiple of ``every``), on ``state [S, C]``.

    Args:
      state: chains after ``epoch`` epochs, ``t_scale`` set (``ladder``).
      settings: ``[S]``; rung temperatures are ``T(epoch) · t_scale``, the
        temperatures the next epoch runs at.
      rungs: R, static.
      every: N, static; the round ``epoch // N`` pairs (0, 1), (2, 3), … when
        even and (1, 2), (3, 4), … when odd.

    Returns:
      ``(state, attempted, accepted)``: the state after the swaps, and which
      pairs ``[S, C / R, R − 1]`` were proposed and which swapped.
    """
    n_settings, n_chains = state.epoch.shape
    lad = lambda x: x.reshape(n_settings, n_chains // rungs, rungs, *x.shape[2:])
    epoch = state.epoch[:, 0]
    t = jax.vmap(temperature)(epoch, settings.schedule)[:, None, None] * lad(state.t_scale)
    e = lad(state.energy)
    keys = jax.vmap(jax.vmap(lambda k, ep: jax.random.fold_in(jax.random.fold_in(k, EXCHANGE_TAG), ep),
                             in_axes=(0, None)))(lad(state.key)[:, :, 0], epoch)
    u = jax.vmap(jax.vmap(lambda k: jax.random.uniform(k, (rungs - 1,))))(keys)
    parity = ((epoch // every) % 2)[:, None, None]
    attempted = jnp.broadcast_to(jnp.arange(rungs - 1) % 2 == parity, u.shape)
    accepted = attempted & (u < swap_probability(t[..., :-1], t[..., 1:], e[..., :-1], e[..., 1:]))
    src = _swap_partner(accepted)
    take = lambda x: jnp.take_along_axis(lad(x), src.reshape(src.shape + (1,) * (x.ndim - 2)), axis=2).reshape(x.shape)
    params, energy = take(state.params), take(state.energy)
    better = energy < state.best_energy
    state = state._replace(
        params=params, energy=energy,
        best_params=jnp.where(better[..., None], params, state.best_params),
        best_energy=jnp.where(better, energy, state.best_energy),
        converged_epoch=jnp.where((state.converged_epoch < 0) & better
                                  & (energy <= settings.target_energy[:, None]), state.epoch, state.converged_epoch))
    return state, attempted, accepted
