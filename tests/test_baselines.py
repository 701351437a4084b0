"""Baselines on the offline energy: the same engine, Adam, evosax; evaluations counted alike."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.engine import baselines, sa
from mjx_biped.tasks.offline import training

CFG = training.RunConfig(chains=4, k=20)


@pytest.fixture(scope="module")
def start():
    """The offline problem and the engine's initial parameters and keys, shared by every method."""
    from mjx_biped.tasks.offline import objective

    problem = objective.make(CFG.task)
    runner, _ = training.make_engine(CFG)
    settings = CFG.settings()
    state = training.init_state(CFG, runner, settings)
    return problem, settings, state


def test_engine_as_an_optimiser_is_the_engine(start):
    """The baseline harness runs our kernel to the same state as ``sa.make_runner`` (the CLI's engine)."""
    problem, settings, state = start
    kernel = sa.make_kernel(CFG.engine, problem.energy, problem.incremental)
    opt = baselines.annealing(kernel, CFG.engine)
    one = jax.tree.map(lambda x: x[0], settings)
    trace = baselines.run_budget(opt, one, state.key[0], state.params[0], budget=5 * CFG.k, steps_per_call=2)
    _, info = sa.make_runner(kernel).run(state, settings, n_epochs=5)
    np.testing.assert_array_equal(trace.best_energy, np.asarray(info.best_energy)[:, 0])
    np.testing.assert_array_equal(trace.evaluations, CFG.k * np.arange(1, 6))
    assert len(trace.seconds) == 3


def test_adam_gradients_are_finite_and_it_descends(start):
    problem, settings, state = start
    w = jax.tree.map(lambda x: x[0], settings.task)
    assert baselines.gradient_is_finite(problem.energy, state.params[0], w)
    opt = baselines.adam(problem.energy)
    hyper = baselines.AdamHyper(learning_rate=jnp.float32(1e-2), task=w)
    trace = baselines.run_budget(opt, hyper, state.key[0], state.params[0], budget=60)
    assert trace.best_energy.shape == (60, 4) and np.all(np.diff(trace.best_energy, axis=0) <= 0)
    np.testing.assert_allclose(trace.best_energy[0], np.asarray(state.energy[0]), rtol=1e-6)
    assert np.all(trace.best_energy[-1] < 0.9 * trace.best_energy[0])
    np.testing.assert_array_equal(baselines.best_at(trace, 30), trace.best_energy[29])
    assert np.all(np.isnan(baselines.best_at(trace, 0)))


def test_evosax_missing_says_why_or_nothing():
    reason = baselines.evosax_missing()
    assert reason is None or ("evosax" in reason and "\n" not in reason)


@pytest.mark.parametrize("name,population", [("SimulatedAnnealing", 8), ("CMA_ES", 8)])
def test_evosax_algorithms_run_on_the_energy(name, population):
    """On the offline task with a hidden layer of 4 (184 parameters: CMA-ES eigendecomposes a P x P matrix)."""
    reason = baselines.evosax_missing()
    if reason:
        pytest.skip(reason)
    from mjx_biped.tasks.offline import objective

    cfg = training.RunConfig(chains=4, k=20, hidden=(4,))
    problem = objective.make(cfg.task)
    runner, _ = training.make_engine(cfg)
    settings = cfg.settings()
    state = training.init_state(cfg, runner, settings)
    w = jax.tree.map(lambda x: x[0], settings.task)
    opt, defaults = baselines.evosax_algorithm(name, problem.energy, cfg.task.mlp.n_params, population)
    hyper = baselines.EvosaxHyper(params=defaults, task=w)
    runner = baselines.make_runner(opt, max_devices=1 if name == "CMA_ES" else None)
    trace = baselines.run_budget(opt, hyper, state.key[0], state.params[0], budget=5 * population, steps_per_call=5,
                                 runner=runner)
    assert trace.best_energy.shape == (5, 4) and np.all(np.isfinite(trace.best_energy))
    assert np.all(np.diff(trace.best_energy, axis=0) <= 0)
    np.testing.assert_array_equal(trace.evaluations, population * np.arange(1, 6))
    again = baselines.run_budget(opt, hyper, state.key[0], state.params[0], budget=5 * population, steps_per_call=2,
                                 runner=runner)
    np.testing.assert_array_equal(again.best_energy, trace.best_energy)  # deterministic by key, chunking aside
