"""Perturbations of the paper's Section 4.2 as MJX model-field overrides.

Two perturbations, both traced values so one compiled program runs clean,
tilted and loaded robots side by side (``vmap`` over the robots with
``in_axes``, as MuJoCo Playground's domain randomisation does):

- a floor tilted by ``tilt`` rad about X, done exactly by rotating gravity: in
  the floor's frame gravity is ``g·(0, −sin tilt, −cos tilt)``, so the floor's
  +y side is the higher one and "downhill" is −y (the robot's right);
- a solid sphere (paper: radius 0.1 m, 4.189 kg) fixed at the end of the right
  forearm: the forearm body's mass, centre of mass and principal inertia are
  replaced by those of forearm + sphere, and the subtree masses of its
  ancestors grow by the same amount.

MJX keeps the nominal ``body_invweight0`` / ``dof_invweight0`` (they scale the
constraints' softness; recomputing them is a solve with the mass matrix at
``qpos0``, not a field override): an approximation, since the loaded robot's
differ (its feet's, the ones that touch the floor, by 0.4 %).  Native MuJoCo
(``native``) recomputes them, so its loaded model is the one the MJCF with the
sphere compiles to.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_biped.robot.model import LOAD_SITE, LOADED_BODY, MODEL_PATH, SPHERE_RADIUS

if TYPE_CHECKING:  # MJX is imported where it runs (~0.7 s): native runs never load it
    from mujoco import mjx

# Paper: a 0.1 m sphere of the body's density (1000 kg/m^3): 4.189 kg.
PAPER_ADDED_MASS = float(4.0 / 3.0 * np.pi * SPHERE_RADIUS ** 3 * 1000.0)
PAPER_TILT = float(np.deg2rad(1.0))


class Perturbation(NamedTuple):
    """Per-robot perturbation (traced; leading robot axis when batched).

    Attributes:
      tilt: floor tilt about X (rad); 0 = flat.
      added_mass: mass of the sphere on the right forearm (kg); 0 = none.
    """

    tilt: jax.Array
    added_mass: jax.Array


def make(tilt_deg=0.0, added_mass=0.0) -> Perturbation:
    return Perturbation(tilt=jnp.deg2rad(jnp.asarray(tilt_deg, jnp.float32)),
                        added_mass=jnp.asarray(added_mass, jnp.float32))


def native(m: mujoco.MjModel, tilt_deg: float = 0.0, added_mass: float = 0.0) -> mujoco.MjModel:
    """The same perturbation for native MuJoCo: a copy of ``m`` with rotated gravity and the sphere's inertia.

    The sphere is composed with the forearm by MuJoCo's compiler (an MJCF copy
    with the sphere as a collision-free geom); its body's mass, COM and inertia
    and the solver's inertia scale (``stat.meaninertia``) are copied into ``m``,
    and ``mj_setConst`` recomputes what derives from them (subtree masses,
    ``*_invweight0``, ``dof_M0``, ``actuator_acc0``).  So the copy has ``m``'s
    structure (one ``MjData`` of ``m`` steps it: ``native.Stepper``) and the
    loaded robot's physics exactly as the compiler gives it.
    """
    out = copy.copy(m)
    if added_mass:
        spec = mujoco.MjSpec.from_file(str(MODEL_PATH))
        spec.body(LOADED_BODY).add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[SPHERE_RADIUS, 0, 0],
                                        pos=m.site(LOAD_SITE).pos, mass=added_mass, contype=0, conaffinity=0)
        loaded, body = spec.compile(), m.body(LOADED_BODY).id
        for field in ("body_mass", "body_ipos", "body_iquat", "body_inertia"):
            getattr(out, field)[body] = getattr(loaded, field)[body]
        out.stat.meaninertia = loaded.stat.meaninertia
        mujoco.mj_setConst(out, mujoco.MjData(out))
    tilt, g = np.deg2rad(tilt_deg), float(-m.opt.gravity[2])
    out.opt.gravity[:] = g * np.array([0.0, -np.sin(tilt), -np.cos(tilt)])
    return out


def gravity(tilt: jax.Array, g: float = 9.81) -> jax.Array:
    """Gravity ``[3]`` in the frame of a floor tilted by ``tilt`` about X."""
    return g * jnp.stack([jnp.zeros_like(tilt), -jnp.sin(tilt), -jnp.cos(tilt)])


@dataclasses.dataclass(frozen=True)
class Overrides:
    """Builds ``apply(mx, p) -> mx`` and the ``in_axes`` to vmap it with.

    The geometry of the load (where the sphere sits in the forearm's inertial
    frame) is read once from the MjModel; only masses are traced.
    """

    body: int
    ancestors: tuple[int, ...]  # bodies whose subtree contains ``body`` (it, ..., the world)
    offset: float  # distance of the sphere's centre from the body's COM (m)
    direction: tuple[float, float, float]  # unit vector from COM to sphere, body frame
    axis: int  # the principal axis of the body's inertial frame along ``direction``
    g: float

    @classmethod
    def of(cls, m: mujoco.MjModel) -> Overrides:
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, LOADED_BODY)
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, LOAD_SITE)
        if body < 0 or site < 0 or m.site_bodyid[site] != body:
            raise ValueError(f"the model needs a body {LOADED_BODY!r} with a site {LOAD_SITE!r}")
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, m.body_iquat[body])
        local = r.reshape(3, 3).T @ (m.site_pos[site] - m.body_ipos[body])
        axis = int(np.argmax(np.abs(local)))
        if np.abs(np.delete(local, axis)).max() > 1e-9:
            raise ValueError(f"site {LOAD_SITE!r} must lie on a principal axis of {LOADED_BODY!r}")
        ancestors, b = [body], body
        while b > 0:
            b = int(m.body_parentid[b])
            ancestors.append(b)
        offset = float(np.linalg.norm(local))
        direction = tuple(float(x) for x in r.reshape(3, 3)[:, axis] * np.sign(local[axis]))
        return cls(body, tuple(ancestors), offset, direction, axis, float(-m.opt.gravity[2]))

    def mass_fields(self, mx: mjx.Model, added_mass: jax.Array):
        """``body_mass, body_ipos, body_inertia, body_subtreemass`` with the sphere added."""
        b, s = self.body, added_mass
        m0 = mx.body_mass[b]
        total = m0 + s
        shift = s * self.offset / total  # the body's COM moves toward the sphere
        # Parallel axes about the new COM: the body's COM at -shift, the sphere at offset - shift.
        d2 = m0 * shift ** 2 + s * (self.offset - shift) ** 2
        perpendicular = jnp.asarray(np.arange(3) != self.axis, mx.body_inertia.dtype)
        inertia = mx.body_inertia[b] + 0.4 * s * SPHERE_RADIUS ** 2 + d2 * perpendicular
        ipos = mx.body_ipos[b] + shift * jnp.asarray(self.direction, mx.body_ipos.dtype)
        ancestors = np.asarray(self.ancestors)
        return (mx.body_mass.at[b].add(s), mx.body_ipos.at[b].set(ipos), mx.body_inertia.at[b].set(inertia),
                mx.body_subtreemass.at[ancestors].add(s))

    def apply(self, mx: mjx.Model, p: Perturbation) -> mjx.Model:
        """The model with ``p``'s gravity and load (pure; vmap it with ``in_axes(mx)``)."""
        mass, ipos, inertia, subtree = self.mass_fields(mx, p.added_mass)
        return mx.tree_replace({
            "opt.gravity": gravity(p.tilt, self.g).astype(mx.opt.gravity.dtype),
            "body_mass": mass, "body_ipos": ipos, "body_inertia": inertia, "body_subtreemass": subtree,
        })

    @staticmethod
    def in_axes(mx: mjx.Model) -> mjx.Model:
        """``in_axes`` of a batch of ``apply``'s outputs: 0 on the overridden fields."""
        axes = jax.tree.map(lambda _: None, mx)
        return axes.tree_replace({"opt.gravity": 0, "body_mass": 0, "body_ipos": 0, "body_inertia": 0,
                                  "body_subtreemass": 0})
