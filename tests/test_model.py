"""Physical facts of the biped model, against MuJoCo's own numbers."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_biped.robot import kinematics, model

# DESIGN.md §2.1: block masses at 1 g/cm³ (kg).
MASSES = {
    "left_foot": 0.578, "right_foot": 0.578, "left_tibia": 4.0, "right_tibia": 4.0,
    "left_femur": 5.0, "right_femur": 5.0, "hip": 6.0, "torso": 18.0,
    "left_humerus": 3.0, "right_humerus": 3.0, "left_radius": 2.0, "right_radius": 2.0,
    "head": 4.18879,
}


def test_body_masses_and_total(mj_model):
    b = model.index(mj_model)
    assert set(MASSES) == set(model.BODY_NAMES)
    for name, bid in zip(model.BODY_NAMES, b.body_ids):
        assert mj_model.body_mass[bid] == pytest.approx(MASSES[name], abs=1e-4), name
    assert b.total_mass == pytest.approx(57.345, abs=1e-3)


def test_dof_joint_sensor_counts(mj_model):
    b = model.index(mj_model)
    assert len(model.DOF_NAMES) == 20 and len(set(model.DOF_NAMES)) == 20
    assert len(model.JOINT_NAMES) == 16 and mj_model.nu == 16
    assert mj_model.nq == 7 + 16 and mj_model.nv == 6 + 16  # free root + 16 hinges
    assert np.sum(b.dof_joint < 0) == 4  # waist and neck are welded
    assert mj_model.nsensor == 9 + 17 and len(b.foot_sensor_adr) == 8  # + the observer's 17 frame sensors
    touch = [i for i in range(mj_model.nsensor) if mj_model.sensor(i).type == mujoco.mjtSensor.mjSENS_TOUCH]
    np.testing.assert_array_equal(mj_model.sensor_adr[touch], b.foot_sensor_adr)
    assert mj_model.sensor(model.COM_SENSOR).type == mujoco.mjtSensor.mjSENS_SUBTREECOM


def test_foot_sensor_corners_are_in_the_documented_order(mj_model):
    """s1 front-left, s2 front-right, s3 rear-right, s4 rear-left, on both feet (sole frame)."""
    want = np.sign(kinematics.support_polygon())  # [4, 2] in the same order
    for name in model.FOOT_SENSOR_NAMES:
        sensor = mj_model.sensor(name)
        site = sensor.objid[0]
        assert mj_model.site_bodyid[site] == mj_model.body(name.split("_")[0] + "_foot").id
        corner = model.CORNERS.index(name.split("_")[1])
        np.testing.assert_array_equal(np.sign(mj_model.site_pos[site][:2]), want[corner])


def test_standing_height_and_contacts_only_feet(mj_model):
    d = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, d)
    top = d.geom_xpos[mj_model.geom("head").id][2] + mj_model.geom("head").size[0]
    assert top == pytest.approx(1.52, abs=1e-6)
    assert d.ncon == 8
    feet = set(model.index(mj_model).foot_body)
    for c in d.contact[:d.ncon]:
        bodies = {mj_model.geom_bodyid[c.geom1], mj_model.geom_bodyid[c.geom2]}
        assert 0 in bodies and len(bodies & feet) == 1


def test_foot_sensors_carry_the_weight(mj_model):
    """Standing still, the 8 corner sensors share the whole weight equally."""
    d = mujoco.MjData(mj_model)
    for _ in range(250):
        mujoco.mj_step(mj_model, d)
    f = d.sensordata[model.index(mj_model).foot_sensor_adr]
    assert np.sum(f) == pytest.approx(57.345 * 9.81, rel=2e-3)
    np.testing.assert_allclose(f, np.mean(f), rtol=1e-3)


@pytest.mark.timeout(300)
def test_stands_still_in_mjx_for_two_seconds(mj_model):
    """Zero position targets, 2 s of MJX physics: the root stays within 2 cm."""
    mx = mjx.put_model(mj_model, impl="jax")

    @jax.jit
    def rollout(d):  # forward inside jit too: MJX op by op compiles each op (~50 s)
        return jax.lax.scan(lambda d, _: (mjx.step(mx, d), d.qpos[:3]), mjx.forward(mx, d), None,
                            length=int(round(2.0 / mj_model.opt.timestep)))

    d, root = rollout(mjx.make_data(mx))
    root = np.asarray(root)
    assert np.all(np.isfinite(root))
    assert np.max(np.abs(root[:, 2] - 0.97)) < 0.02
    assert np.max(np.abs(root[:, :2])) < 0.02
    np.testing.assert_allclose(np.asarray(d.qpos[7:]), 0.0, atol=1e-3)


def test_frame_sensors_copy_the_frames_the_observer_reads(mj_model):
    """Frame sensors are the root's and the soles' frames and the corners' positions, exactly (both engines)."""
    b = model.index(mj_model)
    d = mujoco.MjData(mj_model)
    d.qpos[:] = model.qpos_of(mj_model, np.linspace(-0.3, 0.3, len(model.DOF_NAMES)))
    d.qpos[3:7] = [0.99, 0.05, -0.08, 0.02]
    mujoco.mj_forward(mj_model, d)
    s = d.sensordata
    np.testing.assert_array_equal(s[b.root_axes_adr], d.xmat[b.root_body].reshape(3, 3).T)
    np.testing.assert_array_equal(s[b.root_pos_adr], d.xpos[b.root_body])
    np.testing.assert_array_equal(s[b.sole_pos_adr], d.site_xpos[b.sole_site])
    np.testing.assert_array_equal(s[b.sole_axes_adr], d.site_xmat[b.sole_site[0]].reshape(3, 3).T)
    corners = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, n) for n in model.FOOT_SENSOR_NAMES]
    np.testing.assert_array_equal(s[b.corner_pos_adr], d.site_xpos[corners])
