"""What the online controller reads of the biped in MJX (Algorithm 3's inputs).

The 8 foot sensors, the 16 joint positions, the torso roll and pitch, the COM
relative to the left sole in the ground plane (projected along gravity onto the
sole's plane) and the centre of pressure; and from them the 44 inputs shared by
the eight joint networks: the 16 moving joints' targets, the 16 joint
positions, torso roll and pitch, the 8 sensors as shares of the body weight,
the COM's x and y.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_biped.robot import model

N_INPUTS = 44  # 16 targets + 16 joints + torso roll, pitch + 8 sensors + COM x, y


class Observation(NamedTuple):
    sensors: jax.Array  # [8] N
    joints: jax.Array  # [16]
    torso: jax.Array  # [2] roll, pitch
    com: jax.Array  # [2] ground COM, left sole frame
    cop: jax.Array  # [2]
    right_sole: jax.Array  # [2] right sole centre, left sole frame
    root_height: jax.Array

    @property
    def loads(self) -> jax.Array:
        """``[2]`` left and right foot loads (N)."""
        return jnp.sum(self.sensors.reshape(2, 4), -1)


@dataclasses.dataclass(frozen=True, eq=False)
class Observer:
    """Reads an ``Observation`` from ``mjx.Data``; names resolved once from the MjModel.

    Attributes:
      biped: the model's name → id maps.
      sensor_site: ``[8]`` site ids of ``model.FOOT_SENSOR_NAMES``.
      weight: the nominal robot's weight (N), the unit of the sensor inputs and loads.
    """

    biped: model.Biped
    sensor_site: np.ndarray
    weight: float

    @classmethod
    def of(cls, m: mujoco.MjModel) -> Observer:
        b = model.index(m)
        sensor_site = m.sensor_objid[[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)
                                      for n in model.FOOT_SENSOR_NAMES]]
        return cls(biped=b, sensor_site=sensor_site, weight=b.total_mass * float(-m.opt.gravity[2]))

    def __call__(self, mx: mjx.Model, d: mjx.Data) -> Observation:
        """The observation of ``d``; ``mx`` gives gravity (tilted floors tilt it)."""
        b = self.biped
        left_sole, right_sole = (int(s) for s in b.sole_site)
        rot = d.xmat[b.root_body]
        torso = jnp.stack([jnp.arctan2(rot[2, 1], rot[2, 2]),
                           jnp.arctan2(-rot[2, 0], jnp.sqrt(rot[2, 1] ** 2 + rot[2, 2] ** 2))])
        p0, r0 = d.site_xpos[left_sole], d.site_xmat[left_sole]
        g = mx.opt.gravity
        v = d.subtree_com[b.root_body] - p0
        normal = r0[:, 2]
        ground = v - g * jnp.dot(v, normal) / jnp.dot(g, normal)  # along gravity onto the sole's plane
        sensors = d.sensordata[b.foot_sensor_adr]
        cop = jnp.sum(sensors[:, None] * d.site_xpos[self.sensor_site], 0) / jnp.maximum(jnp.sum(sensors), 1e-9)
        local = lambda p: (r0.T @ (p - p0))[:2]
        return Observation(sensors=sensors, joints=d.qpos[b.qpos_adr], torso=torso, com=(r0.T @ ground)[:2],
                           cop=local(cop), right_sole=local(d.site_xpos[right_sole]),
                           root_height=d.xpos[b.root_body, 2])

    def inputs(self, obs: Observation, target: jax.Array) -> jax.Array:
        """The ``[44]`` network inputs for the target posture ``target [20]``."""
        return jnp.concatenate([target[self.biped.moving_dof], obs.joints, obs.torso, obs.sensors / self.weight,
                                obs.com])

    def single_support(self, obs: Observation, min_load: float) -> jax.Array:
        """On the left foot alone: the right carries at most ``min_load`` of the weight, the left more.

        Both feet unloaded (as before the first contact forces) is not single support.
        """
        least = min_load * self.weight
        return (jnp.sum(obs.sensors[4:]) <= least) & (jnp.sum(obs.sensors[:4]) > least)
