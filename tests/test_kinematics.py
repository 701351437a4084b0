"""The specialised FK's COM against MuJoCo's own subtree COM, and the stability test."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_biped.robot import kinematics, model


def mujoco_com_in_sole(m, posture, foot=0):
    b = model.index(m)
    d = mujoco.MjData(m)
    d.qpos[:] = model.qpos_of(m, posture)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    s = b.sole_site[foot]
    return d.site_xmat[s].reshape(3, 3).T @ (d.subtree_com[b.root_body] - d.site_xpos[s])


@pytest.mark.parametrize("support", ["left", "right"])
def test_com_matches_mujoco_on_random_postures(mj_model, support):
    postures = np.random.default_rng(0).uniform(-np.pi, np.pi, (200, 20))
    com = jax.jit(kinematics.make_com(mj_model, support))
    ours = np.asarray(com(jnp.asarray(postures, jnp.float32)))
    ref = np.array([mujoco_com_in_sole(mj_model, p, model.FEET.index(support)) for p in postures])
    np.testing.assert_allclose(ours, ref, atol=1e-5, rtol=0)


def test_com_vmaps_and_ignores_welded_slots(mj_model):
    com = kinematics.make_com(mj_model)
    x = jax.random.uniform(jax.random.key(0), (3, 4, 20), minval=-1, maxval=1)
    batched = jax.vmap(jax.vmap(com))(x)
    np.testing.assert_array_equal(np.asarray(com(x)), np.asarray(batched))
    welded = np.array([model.DOF_NAMES.index(n) for n in model.RIGID_DOF_NAMES])
    np.testing.assert_array_equal(np.asarray(com(x.at[..., welded].set(1.3))), np.asarray(com(x)))


def test_zero_posture_com_lies_between_the_feet(mj_model):
    """At posture 0 the COM is over the midline, 0.10 m right of the left sole: unstable."""
    c = np.asarray(kinematics.make_com(mj_model)(jnp.zeros(20)))
    np.testing.assert_allclose(c[:2], [0.0, -0.10], atol=1e-6)
    assert not bool(kinematics.is_stable(c[:2]))


def test_sincos_accuracy():
    q = jnp.linspace(-40.0, 40.0, 100001, dtype=jnp.float32)
    s, c = kinematics.sincos(q)
    assert np.max(np.abs(np.asarray(s) - np.sin(np.asarray(q, np.float64)))) < 1e-5
    assert np.max(np.abs(np.asarray(c) - np.cos(np.asarray(q, np.float64)))) < 1e-5


def test_support_polygon_and_stability():
    poly = kinematics.support_polygon()
    assert poly.shape == (4, 2) and np.all(np.abs(poly) == 0.085)
    pts = jnp.array([[0.0, 0.0], [0.085, -0.085], [0.0851, 0.0], [0.0, -0.09], [0.05, 0.05]])
    np.testing.assert_array_equal(np.asarray(kinematics.is_stable(pts)), [True, True, False, False, True])
    np.testing.assert_allclose(np.asarray(kinematics.excursion(pts)), [-0.085, 0.0, 1e-4, 0.005, -0.035], atol=1e-7)
