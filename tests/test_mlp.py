"""The MLP over a flat parameter vector."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.engine.mlp import MLP


def test_paper_network_has_840_parameters():
    assert MLP((20, 20, 20)).n_params == 840
    assert MLP((20, 32, 16, 20)).n_params == 21 * 32 + 33 * 16 + 17 * 20


def test_apply_matches_numpy_and_output_is_linear():
    mlp = MLP((3, 4, 2))
    theta = jax.random.normal(jax.random.key(0), (mlp.n_params,))
    x = jax.random.normal(jax.random.key(1), (5, 3))
    t = np.asarray(theta)
    w1, b1 = t[:12].reshape(3, 4), t[12:16]
    w2, b2 = t[16:24].reshape(4, 2), t[24:26]
    ref = np.tanh(np.asarray(x) @ w1 + b1) @ w2 + b2
    np.testing.assert_allclose(np.asarray(mlp.apply(theta, x)), ref, rtol=1e-5, atol=1e-6)
    # A linear output layer reaches π/2, which a tanh output never could.
    big = theta.at[16:24].set(2.0)
    assert np.max(np.abs(np.asarray(mlp.apply(big, x)))) > np.pi / 2


def test_init_uniform_in_limits_w():
    mlp = MLP()
    theta = np.asarray(mlp.init(jax.random.key(0), jnp.array([-2.0, 2.0])))
    assert theta.shape == (840,) and theta.min() >= -2 and theta.max() <= 2
    assert abs(theta.mean()) < 0.2 and np.std(theta) == pytest.approx(4 / np.sqrt(12), rel=0.1)


def test_bad_sizes_rejected():
    with pytest.raises(ValueError):
        MLP((20,))
    with pytest.raises(ValueError):
        MLP((20, 0, 20))


def test_rank1_perturb_equals_a_full_forward_pass_for_every_parameter():
    mlp = MLP((20, 20, 20))
    theta = mlp.init(jax.random.key(0), jnp.array([-2.0, 2.0]))
    x = jax.random.uniform(jax.random.key(1), (50, 20), minval=-1.6, maxval=1.6)
    acts = mlp.activations(theta, x)
    np.testing.assert_allclose(np.asarray(acts.out), np.asarray(mlp.apply(theta, x)), rtol=1e-5, atol=1e-5)
    idx = jnp.arange(mlp.n_params)
    steps = jax.random.uniform(jax.random.key(2), (mlp.n_params,), minval=-0.5, maxval=0.5)
    fast = jax.jit(jax.vmap(lambda i, s: mlp.perturb(acts, theta, x, i, s).out))(idx, steps)
    full = jax.jit(jax.vmap(lambda i, s: mlp.apply(theta.at[i].add(s), x)))(idx, steps)
    np.testing.assert_allclose(np.asarray(fast), np.asarray(full), rtol=1e-5, atol=2e-5)
    z = jax.vmap(lambda i, s: mlp.perturb(acts, theta, x, i, s).z)(idx, steps)
    z_full = jax.vmap(lambda i, s: mlp.activations(theta.at[i].add(s), x).z)(idx, steps)
    np.testing.assert_allclose(np.asarray(z), np.asarray(z_full), rtol=1e-5, atol=1e-5)


def test_rank1_needs_one_hidden_layer():
    with pytest.raises(ValueError, match="one hidden layer"):
        MLP((20, 8, 8, 20)).activations(jnp.zeros(MLP((20, 8, 8, 20)).n_params), jnp.zeros((1, 20)))
