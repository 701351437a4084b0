"""The Section 4.1 task: inputs, Algorithm 1's error terms, Eq. 2 and Eq. 3."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_biped.robot import kinematics, model
from mjx_biped.tasks.offline import objective


def test_postures_open_the_right_hip_roll_to_half_pi():
    x = objective.Task().postures()
    j = model.DOF_NAMES.index("right_hip_roll")
    assert x.shape == (50, 20)
    np.testing.assert_allclose(x[:, j], np.linspace(0, np.pi / 2, 50), rtol=1e-6)
    assert np.all(np.delete(x, j, axis=1) == 0)


def test_error_equal_is_the_papers_form():
    y = np.random.default_rng(0).normal(size=(50, 20))
    out = y + np.random.default_rng(1).normal(size=(50, 20))
    want = np.sqrt(np.sum((y - out) ** 2)) / (50 * 20)
    assert float(objective.error_equal(jnp.asarray(y), jnp.asarray(out))) == pytest.approx(want, rel=1e-6)


def test_error_cm_is_the_mean_ground_distance():
    c = jnp.array([[0.03, 0.04, 0.9], [0.0, -0.1, 0.8]])
    assert float(objective.error_cm(c)) == pytest.approx((0.05 + 0.1) / 2)


def test_cost_model_eq2():
    assert objective.cost_model(ep=3, n=20, m=50, p=20) == 3 * (4 * 50 * 20 * 20 + 2 * 50)


def test_energy_is_eq3_and_report_agrees(task_fns, mj_model):
    task, energy, report = task_fns
    w = objective.make_weights(alpha=0.6, beta=0.4)
    theta = task.mlp.init(jax.random.key(0), w.limits_w)
    out = task.mlp.apply(theta, jnp.asarray(task.postures()))
    com = kinematics.make_com(mj_model)(out)
    e_eq = objective.error_equal(jnp.asarray(task.postures()), out)
    e_cm = objective.error_cm(com)
    r = jax.jit(report)(theta, w)
    assert float(jax.jit(energy)(theta, w)) == pytest.approx(float(0.6 * e_eq + 0.4 * e_cm), rel=1e-5)
    assert float(r.energy) == pytest.approx(float(energy(theta, w)), rel=1e-6)
    exc = np.asarray(kinematics.excursion(com))
    assert float(r.stable_share) == pytest.approx(np.mean(exc <= 0))
    assert float(r.max_excursion) == pytest.approx(exc.max(), abs=1e-6)


def test_identity_network_is_exact_but_unstable(task_fns):
    """A network that copies its input has error_equal 0 but its COM leaves the left foot."""
    task, energy, report = task_fns
    layers = [np.eye(20), np.zeros(20), np.eye(20), np.zeros(20)]
    # tanh(x) ≈ x for small x: scale in by 1e-3 and out by 1e3.
    layers[0] = layers[0] * 1e-3
    layers[2] = layers[2] * 1e3
    theta = jnp.asarray(np.concatenate([a.ravel() for a in layers]), jnp.float32)
    r = report(theta, objective.make_weights())
    assert float(r.error_equal) < 2e-4
    assert float(r.stable_share) == 0.0
    assert float(r.error_cm) > 0.1
