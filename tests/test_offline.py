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


@pytest.fixture(scope="module")
def feasible_problem():
    return objective.make(objective.Task(energy="feasible"))


def test_feasible_energy_is_eq3_plus_its_penalties(task_fns, feasible_problem, mj_model):
    task, paper, _ = task_fns
    w = objective.make_weights(0.75, 0.25, (-2.0, 2.0), (0.1, 10.0, 1.0, 3.0))
    theta = task.mlp.init(jax.random.key(3), w.limits_w)
    x = jnp.asarray(task.postures())
    out = np.asarray(task.mlp.apply(theta, x), np.float64)
    lowest = np.asarray(kinematics.make_geometry(mj_model)(jnp.asarray(out, jnp.float32))[1])
    com = np.asarray(kinematics.make_com(mj_model)(jnp.asarray(out, jnp.float32)))
    outside = np.mean(np.maximum(np.max(np.abs(com[:, :2]), -1) - model.SUPPORT_HALF_SIZE, 0))
    low, high = kinematics.joint_ranges(mj_model)
    depth = np.mean(np.maximum(-lowest.min(-1), 0))
    excess = np.mean(np.sum(np.maximum(out - high, 0) + np.maximum(low - out, 0), -1))
    rms = np.sqrt(np.mean((out - task.postures()) ** 2))
    want = float(paper(theta, w)) + 0.1 * rms + 10.0 * depth + 1.0 * excess + 3.0 * outside
    assert depth > 0 and excess > 0 and outside > 0  # a random network's postures go through the floor and out of range
    assert float(jax.jit(feasible_problem.energy)(theta, w)) == pytest.approx(want, rel=1e-5)


def test_feasible_energy_keeps_the_rank1_path(task_fns, feasible_problem):
    task = task_fns[0]
    w = objective.make_weights(penalty=(0.1, 10.0, 1.0, 10.0))
    theta = task.mlp.init(jax.random.key(4), w.limits_w)
    inc = feasible_problem.incremental
    e0, cache = jax.jit(inc.prepare)(theta, w)
    idx, step = jnp.array([17]), jnp.array([0.3])
    e1, _ = jax.jit(inc.propose)(cache, theta, idx, step, w)
    assert float(e0) == pytest.approx(float(feasible_problem.energy(theta, w)), rel=1e-6)
    assert float(e1) == pytest.approx(float(feasible_problem.energy(theta.at[idx].add(step), w)), rel=1e-5)


def test_report_says_which_postures_are_feasible(task_fns):
    """A network that copies its input stands upright, within ranges, but its COM is outside.

    Its lowest point is the raised foot's inner edge, a few mm under the floor while the hip roll opens
    (0.085·sin q − 1 m·(1 − cos q) peaks near 4 mm): inside the 5 mm tolerance.
    """
    task, _, report = task_fns
    theta = jnp.asarray(np.concatenate([np.eye(20).ravel() * 1e-3, np.zeros(20), np.eye(20).ravel() * 1e3,
                                        np.zeros(20)]), jnp.float32)
    r = report(theta, objective.make_weights())
    assert -objective.FEASIBLE_DEPTH < float(r.min_clearance) < -0.003 and float(r.max_range_excess) == 0.0
    assert float(r.feasible_share) == float(r.stable_share) == 0.0
    assert float(r.posture_rms) < 1e-2
    random = report(task.mlp.init(jax.random.key(3), jnp.array([-2.0, 2.0])), objective.make_weights())
    assert float(random.min_clearance) < -0.005 and float(random.feasible_share) == 0.0
