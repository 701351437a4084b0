"""Replica exchange: the swap rule's detailed balance, its stationary distribution, and runs that use it."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_training import SMALL, states_equal

from mjx_biped.engine import exchange, sa
from mjx_biped.engine.schedule import make_schedule
from mjx_biped.tasks.offline import training

LEVELS = np.array([0.0, 0.3, 0.5, 1.2], np.float32)  # a four-state toy system: E(x) = LEVELS[x]


def test_ladder_is_geometric_per_rung():
    np.testing.assert_allclose(exchange.ladder(6, 3, 4.0), [1, 2, 4, 1, 2, 4], rtol=1e-6)
    np.testing.assert_array_equal(exchange.ladder(4, 1, 10.0), np.ones(4))
    with pytest.raises(ValueError):
        exchange.ladder(5, 2, 10.0)


def test_swap_rule_satisfies_detailed_balance():
    """pi(x) a(x -> y) = pi(y) a(y -> x) for the swap of two replicas, pi = exp(-E_i/T_i - E_j/T_j)."""
    rng = np.random.default_rng(0)
    t_i, t_j = rng.uniform(0.05, 2.0, (2, 1000)).astype(np.float32)
    e_i, e_j = rng.uniform(-1.0, 1.0, (2, 1000)).astype(np.float32)
    log_pi = lambda a, b: -a / t_i - b / t_j  # replica i holds energy a, replica j holds b
    forward = np.asarray(exchange.swap_probability(t_i, t_j, e_i, e_j), np.float64)
    backward = np.asarray(exchange.swap_probability(t_i, t_j, e_j, e_i), np.float64)
    lhs = log_pi(e_i, e_j) + np.log(forward)
    rhs = log_pi(e_j, e_i) + np.log(backward)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-4, atol=1e-4)
    assert np.all((forward <= 1) & (forward > 0)) and np.any(forward < 1) and np.any(forward == 1)
    # The colder replica always takes a lower energy from the hotter one.
    assert float(exchange.swap_probability(0.5, 1.0, 1.0, 0.0)) == 1.0
    assert float(exchange.swap_probability(0.0, 1.0, 1.0, 0.0)) == 0.0  # greedy chains never swap


def toy_state(n_ladders: int, rungs: int, scale: np.ndarray, every: int, seed: int = 0):
    """``n_ladders`` ladders of the toy system, each rung drawn from its exact Boltzmann distribution."""
    n = n_ladders * rungs
    energy = lambda p, task: jnp.asarray(LEVELS)[p[0].astype(jnp.int32)]
    runner = sa.make_runner(sa.make_kernel(sa.Config(1, k=1), energy))
    settings = sa.Settings(schedule=make_schedule(1.0, 1.0, 1, 0), limits_v=jnp.asarray([0.0, 1.0]),
                           target_energy=jnp.float32(-1.0), task=jnp.float32(0))
    settings = jax.tree.map(lambda x: x[None], settings)
    t = np.tile(scale, n_ladders)
    p = np.exp(-LEVELS[None] / t[:, None])
    p /= p.sum(1, keepdims=True)
    u = np.random.default_rng(seed).random(n)
    x = (u[:, None] > np.cumsum(p, 1)).sum(1).astype(np.float32)
    state = runner.init(sa.chain_keys(seed, 1, n), jnp.asarray(x)[None, :, None], settings)
    return state._replace(t_scale=jnp.asarray(t)[None], epoch=jnp.full((1, n), every, jnp.int32)), settings, p


def chi_square(x: np.ndarray, p: np.ndarray) -> tuple[float, int]:
    """Pearson's statistic of the joint states ``x [n, 3]`` against the product of the rungs' ``p [3, 4]``, and its dof."""
    exact = np.array([p[0, a] * p[1, b] * p[2, c] for a, b, c in itertools.product(range(4), repeat=3)])
    counts = np.bincount(x[:, 0] * 16 + x[:, 1] * 4 + x[:, 2], minlength=64)
    expected = exact * len(x)
    keep = expected > 5
    return float(np.sum((counts[keep] - expected[keep]) ** 2 / expected[keep])), int(keep.sum() - 1)


def test_swap_rounds_keep_the_exact_stationary_distribution():
    """Rungs drawn from their Boltzmann distributions stay so after swap rounds of both parities.

    The exact joint distribution of a 3-rung ladder of the 4-state toy system is
    the product of the rungs' Boltzmann distributions; after rounds at epochs
    N (round 1: the pair (1, 2)) and 2N (round 2: the pair (0, 1)) the empirical joint distribution of
    20,000 ladders must still match it, and the swaps must have happened at the
    rate the rule predicts.
    """
    rungs, every, n_ladders = 3, 5, 20_000
    scale = np.array([0.2, 0.6, 2.0], np.float32)
    state, settings, p = toy_state(n_ladders, rungs, scale, every)
    x0 = np.asarray(state.params)[0, :, 0].reshape(n_ladders, rungs)
    rounds = jax.jit(lambda st: exchange.exchange_round(st, settings, rungs, every))
    state, attempted, accepted = rounds(state)
    assert np.array_equal(np.asarray(attempted)[0, 0], [False, True])
    x1 = np.asarray(state.params)[0, :, 0].reshape(n_ladders, rungs)
    # The rule's own prediction for the pair (1, 2) of each ladder, from its states before the round.
    predicted = np.asarray(exchange.swap_probability(scale[1], scale[2], LEVELS[x0[:, 1].astype(int)],
                                                     LEVELS[x0[:, 2].astype(int)]))
    rate = np.asarray(accepted)[0, :, 1].mean()
    assert abs(rate - predicted.mean()) < 5 * np.sqrt(predicted.mean() * (1 - predicted.mean()) / n_ladders)
    swapped = np.asarray(accepted)[0, :, 1]
    assert not np.asarray(accepted)[0, :, 0].any()
    np.testing.assert_array_equal(x1[swapped][:, [0, 2, 1]], x0[swapped])
    np.testing.assert_array_equal(x1[~swapped], x0[~swapped])
    state, attempted, _ = rounds(state._replace(epoch=state.epoch * 2))
    assert np.array_equal(np.asarray(attempted)[0, 0], [True, False])
    x2 = np.asarray(state.params)[0, :, 0].reshape(n_ladders, rungs).astype(int)
    chi2, dof = chi_square(x2, p)
    assert chi2 < dof + 5 * np.sqrt(2 * dof), (chi2, dof)
    # Energy follows the state, and the best-so-far never lost a lower energy.
    np.testing.assert_array_equal(np.asarray(state.energy)[0], LEVELS[x2.reshape(-1)])
    assert np.all(np.asarray(state.best_energy) <= np.asarray(state.energy))


def test_a_wrong_rule_would_be_caught():
    """The chi-square check above has power: always swapping breaks the stationary distribution."""
    rungs, n_ladders = 3, 20_000
    scale = np.array([0.2, 0.6, 2.0], np.float32)
    state, _, p = toy_state(n_ladders, rungs, scale, 5)
    x = np.asarray(state.params)[0, :, 0].reshape(n_ladders, rungs).astype(int)
    chi2, dof = chi_square(x, p)
    assert chi2 < dof + 5 * np.sqrt(2 * dof)  # exact samples pass ...
    chi2, dof = chi_square(x[:, [1, 0, 2]], p)
    assert chi2 > 10 * dof  # ... and always swapping rungs 0 and 1 fails


EXCHANGE = dict(SMALL, ladder_rungs=2, ladder_top=1.2, exchange_every=2, t0_acceptance=0.8)


@pytest.fixture(scope="module")
def exchange_run(tmp_path_factory):
    """20 epochs, chunks of 5, ladders of 2 rungs swapping every 2 epochs, automatic T0."""
    return training.train(training.RunConfig(epochs=20, **EXCHANGE), tmp_path_factory.mktemp("ex"), progress=False)


def test_exchange_run_swaps_and_runs_its_rungs_at_their_temperatures(exchange_run):
    r = exchange_run
    # Rounds at epochs 2, 4, ..., 20; a 2-rung ladder's one pair is proposed in the even rounds (4, 8, ..., 20).
    assert r.swaps[0] == 5 * 2 and 0 < r.swaps[1] <= r.swaps[0], r.swaps
    rows = np.loadtxt(r.run_dir / "metrics.csv", delimiter=",", skiprows=1)
    first = rows[rows[:, 0] == 1]
    np.testing.assert_allclose(first[:, 2], r.t0 * exchange.ladder(4, 2, 1.2), rtol=1e-5)
    assert r.t0 > 0 and r.t0 != training.RunConfig().t0


def test_exchange_run_does_not_depend_on_chunks_or_resume(exchange_run, tmp_path):
    cfg = training.RunConfig(epochs=20, **{**EXCHANGE, "chunk_epochs": 20, "checkpoint_every": 20})
    states_equal(training.train(cfg, tmp_path / "whole", progress=False).state, exchange_run.state)
    half = training.RunConfig(epochs=10, **EXCHANGE)
    training.train(half, tmp_path / "resumed", progress=False)
    resumed = training.train(training.RunConfig(epochs=20, **EXCHANGE), tmp_path / "resumed", resume=True,
                             progress=False)
    states_equal(resumed.state, exchange_run.state)
    assert resumed.t0 == exchange_run.t0
