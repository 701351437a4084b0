"""Feasibility of postures: the FK's lowest geom points against MuJoCo's ``mj_forward``, the joint ranges."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_biped.robot import kinematics, model
from mjx_biped.tasks.offline import training


def mujoco_lowest_in_sole(m, posture, foot=0):
    """Lowest point of every robot geom above the sole's plane, from MuJoCo's geom poses (box corners, spheres)."""
    b = model.index(m)
    d = mujoco.MjData(m)
    d.qpos[:] = model.qpos_of(m, posture)
    mujoco.mj_forward(m, d)
    s = b.sole_site[foot]
    up, origin = d.site_xmat[s].reshape(3, 3)[:, 2], d.site_xpos[s]
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    out = []
    for g in kinematics.robot_geoms(m):
        centre = d.geom_xpos[g]
        if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_SPHERE):
            out.append(up @ (centre - origin) - m.geom_size[g][0])
        else:
            points = centre + (corners * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T
            out.append(np.min((points - origin) @ up))
    return np.array(out)


@pytest.mark.parametrize("support", ["left", "right"])
def test_lowest_points_match_mj_forward(mj_model, support):
    postures = np.random.default_rng(1).uniform(-np.pi, np.pi, (100, 20))
    geometry = jax.jit(kinematics.make_geometry(mj_model, support))
    com, lowest = (np.asarray(x) for x in geometry(jnp.asarray(postures, jnp.float32)))
    ref = np.array([mujoco_lowest_in_sole(mj_model, p, model.FEET.index(support)) for p in postures])
    np.testing.assert_allclose(lowest, ref, atol=1e-5, rtol=0)
    np.testing.assert_array_equal(com, np.asarray(jax.jit(kinematics.make_com(mj_model, support))(
        jnp.asarray(postures, jnp.float32))))
    assert (lowest < -0.005).any() and (lowest > 0.005).any()  # the sample has both


def test_standing_posture_touches_the_floor_and_nothing_goes_under(mj_model):
    lowest = np.asarray(kinematics.make_geometry(mj_model)(jnp.zeros(20))[1])
    assert lowest.min() == pytest.approx(0.0, abs=1e-6)  # the support foot's box and pads rest on the sole plane
    assert len(lowest) == len(kinematics.robot_geoms(mj_model)) == 21


def test_range_excess_against_the_mjcf_ranges(mj_model):
    low, high = kinematics.joint_ranges(mj_model)
    knee = model.DOF_NAMES.index("left_knee")
    j = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, "left_knee")
    assert (low[knee], high[knee]) == pytest.approx(tuple(mj_model.jnt_range[j]))
    welded = [model.DOF_NAMES.index(n) for n in model.RIGID_DOF_NAMES]
    x = np.zeros(20, np.float32)
    x[knee], x[welded] = -0.5, 7.0
    excess = np.asarray(kinematics.range_excess(jnp.asarray(x), low, high))
    assert excess[knee] == pytest.approx(0.5) and np.count_nonzero(excess) == 1


FEASIBLE = training.RunConfig(energy="feasible", chains=2, epochs=6, k=4, hidden=(3,), t0=0.05, temp_var=2,
                              chunk_epochs=6, checkpoint_every=6)


@pytest.mark.parametrize("name,values", [("posture_weight", (0.1, 3.0)), ("floor_weight", (10.0, 0.0)),
                                         ("range_weight", (1.0, 5.0)), ("support_weight", (10.0, 0.0))])
def test_penalty_weights_are_traced(name, values):
    """Feasible-energy configs that differ in one penalty weight run stacked through one runner, each row as
    its own single run, and the weight changes the run."""
    runner, _ = training.make_engine(FEASIBLE)
    starts = [training.start(dataclasses.replace(FEASIBLE, **{name: v}), runner) for v in values]
    singles = [np.asarray(runner.run(state, settings, n_epochs=6)[0].best_energy) for settings, state in starts]
    settings, state = (jax.tree.map(lambda *x: jnp.concatenate(x, 0), *parts) for parts in zip(*starts))
    both = np.asarray(runner.run(state, settings, n_epochs=6)[0].best_energy)
    np.testing.assert_array_equal(both, np.concatenate(singles, 0))
    assert not np.array_equal(*singles)
