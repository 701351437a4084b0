"""The free-output lower bound on Eq. 3 (``tasks/offline/bound.py``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.engine import baselines
from mjx_biped.robot import kinematics
from mjx_biped.tasks.offline import bound, objective

W = objective.make_weights(limits_w=(-0.5, 0.5))


@pytest.mark.parametrize("energy", objective.ENERGIES)
def test_energy_of_a_network_is_the_energy_of_its_outputs(energy):
    task = objective.Task(energy=energy)
    problem = objective.make(task)
    w = W if energy == "paper" else objective.make_weights(penalty=(0.02, 10.0, 1.0, 10.0))
    theta = task.mlp.init(jax.random.key(3), w.limits_w)
    out = task.mlp.apply(theta, jnp.asarray(task.postures()))
    assert float(problem.of_outputs(out, w)) == float(problem.energy(theta, w))


@pytest.mark.timeout(300)
def test_free_output_minimum_lies_below_trained_controllers(task_fns, mj_model):
    """Adam-trained networks (4 chains, 1500 steps) never beat the minimum over free outputs found from the
    inputs plus noise, and that minimum sets every posture's COM near the sole centre."""
    task, energy, _ = task_fns
    problem = objective.make(task)
    runner = baselines.make_runner(baselines.adam(energy))
    keys = jax.random.split(jax.random.key(0), 4)
    params0 = jax.vmap(lambda k: task.mlp.init(k, W.limits_w))(keys)
    hyper = baselines.AdamHyper(learning_rate=jnp.float32(0.01), task=W)
    state = runner.init(keys, params0, hyper)
    state, best = runner.run(state, hyper, 1500)
    trained = np.asarray(best[-1])
    assert np.all(trained < 0.01)  # they did train

    x = jnp.asarray(task.postures())
    found = bound.minimise(problem.of_outputs, W, bound.starts(x, jax.random.key(1), (0.01, 0.1), 2),
                           adam_steps=1500, lbfgs_steps=50)
    low = float(np.min(found.energy))
    assert low <= trained.min()
    assert np.all(np.asarray(found.energy) <= np.asarray(found.adam_energy))  # L-BFGS never loses the best
    y = found.outputs[int(np.argmin(found.energy))]
    assert float(problem.of_outputs(y, W)) == pytest.approx(low, rel=1e-5)
    com = np.asarray(kinematics.make_com(mj_model)(y))
    assert np.max(np.hypot(com[:, 0], com[:, 1])) < 0.01  # m; the inputs' COM is 0.10 to 0.18 m away
