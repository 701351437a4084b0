"""What the online controller reads of the biped (Algorithm 3's inputs), from its MJCF sensors.

Everything comes from ``sensordata`` (touch, subtree COM, frame positions and
axes: ``assets/biped.xml``) and the joint positions, which MJX's
``mjx.Data`` and native MuJoCo give alike, so one ``Observer`` serves both
physics backends (``physics.py``).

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
    """Reads an ``Observation`` from sensordata and qpos; names resolved once from the MjModel.

    Attributes:
      biped: the model's name → id maps.
      weight: the nominal robot's weight (N), the unit of the sensor inputs and loads.
    """

    biped: model.Biped
    weight: float

    @classmethod
    def of(cls, m: mujoco.MjModel) -> Observer:
        b = model.index(m)
        return cls(biped=b, weight=b.total_mass * float(-m.opt.gravity[2]))

    def __call__(self, gravity: jax.Array, sensordata: jax.Array, qpos: jax.Array) -> Observation:
        """The observation of one robot's ``sensordata`` and ``qpos``; ``gravity [3]`` (tilted floors tilt it).

        Positions and frames are those of the step that computed the sensors (MJX
        and MuJoCo compute them before integrating), the joints those of ``qpos``.
        """
        b = self.biped
        s = sensordata
        axes = s[b.root_axes_adr]  # [3, 3]: row i = column i of the root's rotation matrix
        torso = jnp.stack([jnp.arctan2(axes[1, 2], axes[2, 2]),
                           jnp.arctan2(-axes[0, 2], jnp.sqrt(axes[1, 2] ** 2 + axes[2, 2] ** 2))])
        p0, r0 = s[b.sole_pos_adr[0]], s[b.sole_axes_adr].T  # the left sole's frame
        v = s[b.com_sensor_adr:b.com_sensor_adr + 3] - p0
        normal = r0[:, 2]
        ground = v - gravity * jnp.dot(v, normal) / jnp.dot(gravity, normal)  # along gravity onto the sole's plane
        sensors = s[b.foot_sensor_adr]
        cop = jnp.sum(sensors[:, None] * s[b.corner_pos_adr], 0) / jnp.maximum(jnp.sum(sensors), 1e-9)
        local = lambda p: (r0.T @ (p - p0))[:2]
        return Observation(sensors=sensors, joints=qpos[b.qpos_adr], torso=torso, com=(r0.T @ ground)[:2],
                           cop=local(cop), right_sole=local(s[b.sole_pos_adr[1]]), root_height=s[b.root_pos_adr[2]])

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
