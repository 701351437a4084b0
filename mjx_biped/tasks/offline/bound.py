"""A lower bound on every controller's energy: Eq. 3 minimised over free output postures.

Eq. 3 (``objective``) depends on a network only through its m output postures
``Y [m, n]``.  Whatever the weights, a controller's outputs are one particular
Y, so ``min_Y E(Y)`` bounds the energy of every controller from below, Adam's
and SA's alike.  ``minimise`` descends E over free outputs from many starts:
Adam with a decaying learning rate, then L-BFGS (optax) with a line search
(``sa.descend``, the engine's local polish),
in the dtype of the starts (float64 where ``jax.enable_x64`` is
on).  E is not convex (the COM is a trigonometric function of the joints), so
the lowest value found is the bound as well as it can be computed: an upper
estimate of ``min_Y E``, which ``tests/test_offline.py`` checks lies below
the energies trained controllers reach.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mjx_biped.engine import sa


class Descent(NamedTuple):
    """The result of ``minimise`` per start.

    Attributes:
      outputs: ``[R, m, n]`` the lowest-energy outputs found from each start.
      energy: ``[R]`` their energies E(Y) (Eq. 3).
      adam_energy: ``[R]`` the lowest energy after the Adam phase, before L-BFGS.
    """

    outputs: jax.Array
    energy: jax.Array
    adam_energy: jax.Array


def starts(x: jax.Array, key: jax.Array, scales: tuple[float, ...], per_scale: int) -> jax.Array:
    """``[len(scales) · per_scale, m, n]`` starts: the inputs ``x`` plus Gaussian noise of each scale (rad)."""
    noise = jax.random.normal(key, (len(scales) * per_scale, *x.shape), x.dtype)
    return x + noise * jnp.repeat(jnp.asarray(scales, x.dtype), per_scale)[:, None, None]


def minimise(of_outputs: Callable, weights, y0: jax.Array, adam_steps: int = 20000, adam_lr: float = 0.01,
             lbfgs_steps: int = 500) -> Descent:
    """Minimises ``E(Y) = of_outputs(Y, weights)`` over free outputs from each start ``y0 [R, m, n]``.

    Args:
      of_outputs: ``objective.Problem.of_outputs`` (Eq. 3 of the outputs, no network).
      weights: its ``objective.Weights`` (cast to the starts' dtype).
      y0: the starts (their dtype is the computation's).
      adam_steps: Adam steps (learning rate ``adam_lr`` cosine-decayed to 1 %; ``sa.descend``); 0: none.
      adam_lr: Adam's initial learning rate (rad).
      lbfgs_steps: L-BFGS steps after Adam (optax's zoom line search).
    """
    weights = jax.tree.map(lambda a: jnp.asarray(a, y0.dtype), weights)
    f = lambda y: of_outputs(y, weights)

    adam = optax.adam(optax.cosine_decay_schedule(adam_lr, max(adam_steps, 1), alpha=0.01))

    def one(y):
        y, e_adam = sa.descend(f, y, adam_steps, adam)
        y, e = sa.descend(f, y, lbfgs_steps, optax.lbfgs(), line_search=True)
        return y, e, e_adam

    outputs, energy, adam_energy = jax.jit(jax.vmap(one))(y0)
    return Descent(outputs=outputs, energy=energy, adam_energy=adam_energy)
