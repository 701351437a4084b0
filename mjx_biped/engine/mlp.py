"""The multilayer perceptron over one flat parameter vector.

As in the paper (Section 3), every weight and bias is one dimension of the
annealing problem, so the network is a function of a flat vector ``theta``:
tanh hidden layers and a linear output layer (outputs are joint angles up to
π/2, beyond tanh's range).  Layout of ``theta``: for each layer, the weights
``[n_in, n_out]`` row-major, then the biases ``[n_out]``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Activations(NamedTuple):
    """A one-hidden-layer forward pass kept for rank-1 updates (leading axis m)."""

    z: jax.Array  # [m, H] hidden pre-activations
    out: jax.Array  # [m, n_out]


@dataclasses.dataclass(frozen=True)
class MLP:
    """A tanh MLP with a linear output layer.

    Attributes:
      sizes: layer widths from input to output, e.g. ``(20, 20, 20)`` for the
        paper's 20-input / 20-output network with one hidden layer of 20.
    """

    sizes: tuple[int, ...] = (20, 20, 20)

    def __post_init__(self):
        if len(self.sizes) < 2 or any(int(s) < 1 for s in self.sizes):
            raise ValueError(f"MLP sizes must be >= 2 positive widths, got {self.sizes}")

    @property
    def n_params(self) -> int:
        """Number of weights and biases: the dimension of the annealing problem."""
        return sum((a + 1) * b for a, b in zip(self.sizes[:-1], self.sizes[1:]))

    def unflatten(self, theta: jax.Array) -> list[tuple[jax.Array, jax.Array]]:
        """``[P]`` → per-layer ``(W [n_in, n_out], b [n_out])``."""
        layers, at = [], 0
        for a, b in zip(self.sizes[:-1], self.sizes[1:]):
            w = theta[at:at + a * b].reshape(a, b)
            layers.append((w, theta[at + a * b:at + a * b + b]))
            at += (a + 1) * b
        return layers

    def apply(self, theta: jax.Array, x: jax.Array) -> jax.Array:
        """Forward pass: ``x [..., n_in]`` → ``[..., n_out]``."""
        layers = self.unflatten(theta)
        for w, b in layers[:-1]:
            x = jnp.tanh(x @ w + b)
        w, b = layers[-1]
        return x @ w + b

    def init(self, key: jax.Array, limits_w: jax.Array) -> jax.Array:
        """Every parameter uniform in LimitsW (paper: [−2, 2]); ``limits_w`` is ``[2]``."""
        return jax.random.uniform(key, (self.n_params,), minval=limits_w[0], maxval=limits_w[1])

    def flops(self) -> int:
        """Multiply-adds ×2 of one forward pass of one example."""
        return 2 * sum(a * b for a, b in zip(self.sizes[:-1], self.sizes[1:]))

    def activations(self, theta: jax.Array, x: jax.Array) -> Activations:
        """Forward pass of a one-hidden-layer MLP, keeping what ``perturb`` needs."""
        self._require_one_hidden_layer()
        (w1, b1), (w2, b2) = self.unflatten(theta)
        z = x @ w1 + b1
        return Activations(z=z, out=jnp.tanh(z) @ w2 + b2)

    def perturb(self, acts: Activations, theta: jax.Array, x: jax.Array, idx: jax.Array,
                step: jax.Array) -> Activations:
        """The activations after ``theta[idx] += step`` (one parameter), in O(m·n).

        A first-layer weight or bias moves one hidden unit j: its column of z
        changes, and the output gets the rank-1 update Δtanh(z_j) ⊗ W2[j, :].  A
        second-layer weight or bias W2[j, k] moves output column k by
        step·tanh(z_j).  Exact up to rounding.  Only z and the output are kept
        (the cache is carried and selected every proposal), and columns are
        picked with one-hot vectors rather than gathers and scatters, which
        batch poorly under ``vmap`` on CPU.
        """
        self._require_one_hidden_layer()
        n_in, hid, n_out = self.sizes
        (_, _), (w2, _) = self.unflatten(theta)
        p1 = (n_in + 1) * hid
        idx = jnp.asarray(idx).reshape(())
        step = jnp.asarray(step).reshape(())
        first = idx < p1
        ones = jnp.ones(x.shape[:-1] + (1,), x.dtype)
        # First layer, [W1; b1] is [n_in + 1, hid]: row i (n_in = the bias), unit j.
        e_i = jax.nn.one_hot(idx // hid, n_in + 1, dtype=x.dtype)
        e_j = jax.nn.one_hot(idx % hid, hid, dtype=x.dtype)
        dz = jnp.where(first, step, 0.0) * (jnp.concatenate([x, ones], -1) @ e_i)  # [m]
        z_j = acts.z @ e_j
        dh = jnp.tanh(z_j + dz) - jnp.tanh(z_j)  # [m]
        # Second layer, [W2; b2] is [hid + 1, n_out]: row j (hid = the bias), output k.
        r = idx - p1
        j2 = r // n_out
        h_j = jnp.where(j2 == hid, 1.0, jnp.tanh(acts.z @ jax.nn.one_hot(j2, hid, dtype=x.dtype)))
        e_k = jax.nn.one_hot(r % n_out, n_out, dtype=x.dtype)
        # Both cases are a rank-1 update of the output: a ⊗ b.
        a = jnp.where(first, dh, step * h_j)
        b = jnp.where(first, e_j @ w2, e_k)
        return Activations(z=acts.z + dz[:, None] * e_j, out=acts.out + a[:, None] * b)

    def _require_one_hidden_layer(self) -> None:
        if len(self.sizes) != 3:
            raise ValueError(f"rank-1 updates need exactly one hidden layer, sizes are {self.sizes}")
