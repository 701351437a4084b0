"""Kinematics of a batch of postures: the COM (paper Eq. 1) in the support-sole frame.

One implementation, used by the offline task (Algorithms 1-2) and the online task
(Algorithm 3's COM of the commanded posture).  The forward kinematics is
specialised to the biped's tree, but every number comes from the MjModel itself
(``body_pos``, ``body_quat``, ``jnt_axis``, ``body_ipos``, ``body_mass``,
``site_pos``), so the MJCF stays the single source of truth.  Rotations are
carried as 3x3 nested tuples with one array (or Python constant) per entry: the
constant zeros and ones of axis-aligned hinges fold away in Python, and XLA sees
only the elementwise arithmetic that remains (DESIGN.md §4: ~10x faster than
``mjx.kinematics`` + ``mjx.com_pos``).

Frames: the support-sole frame has its origin at the centre of the supporting
foot's sole (left by default, as in the paper), x forward, y left, z up along
the foot.  With that foot flat on the floor, the COM's (x, y) there is its
projection along gravity onto the support plane (DESIGN.md §2.2).
"""

from __future__ import annotations

from typing import Callable, Iterator, Union

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_biped.robot import model as biped_model

Entry = Union[float, jax.Array]
Mat = tuple[tuple[Entry, Entry, Entry], ...]
Vec = tuple[Entry, Entry, Entry]


def _is(x: Entry, c: float) -> bool:
    return isinstance(x, float) and x == c


def _mul(a: Entry, b: Entry) -> Entry:
    if _is(a, 0.0) or _is(b, 0.0):
        return 0.0
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    if _is(a, -1.0):
        return -b
    if _is(b, -1.0):
        return -a
    return a * b


def _sum(*terms: Entry) -> Entry:
    terms = [t for t in terms if not _is(t, 0.0)]
    if not terms:
        return 0.0
    if all(isinstance(t, float) for t in terms):
        return float(sum(terms))
    total = terms[0]
    for t in terms[1:]:
        total = total + t
    return total


def _const(a: np.ndarray) -> tuple:
    """A NumPy vector or matrix as nested tuples of Python floats."""
    return tuple(_const(r) for r in a) if a.ndim > 1 else tuple(float(x) for x in a)


def _matmul(a: Mat, b: Mat) -> Mat:
    return tuple(tuple(_sum(*(_mul(a[i][k], b[k][j]) for k in range(3))) for j in range(3))
                 for i in range(3))


def _apply(r: Mat, v: Vec) -> Vec:
    return tuple(_sum(*(_mul(r[i][k], v[k]) for k in range(3))) for i in range(3))


def _apply_t(r: Mat, v: Vec) -> Vec:
    return tuple(_sum(*(_mul(r[k][i], v[k]) for k in range(3))) for i in range(3))


def _add(a: Vec, b: Vec) -> Vec:
    return tuple(_sum(x, y) for x, y in zip(a, b))


def _quat_mat(q: np.ndarray) -> Mat:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, q)
    return _const(np.round(r.reshape(3, 3), 15) + 0.0)


_TWO_PI = 2.0 * np.pi
# Taylor coefficients of sin(h)/h and cos(h) in h², highest first (h in [-π/2, π/2]).
_SIN = tuple((-1.0) ** n / np.prod(np.arange(1, 2 * n + 2)) for n in range(6))[::-1]
_COS = tuple((-1.0) ** n / np.prod(np.arange(1, 2 * n + 1)) for n in range(7))[::-1]


def sincos(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin q, cos q)`` by polynomials: |error| < 2e-7 in float64, < 1e-5 in float32 for |q| ≤ 40.

    ``jnp.sin``/``jnp.cos`` are most of the FK's time on XLA's CPU backend
    (DESIGN.md §4).  Here q is reduced to r in [−π, π], the half angle h = r/2 is
    evaluated by Taylor polynomials (degree 11 and 12), and the double-angle
    formulas give sin r = 2·sin h·cos h, cos r = cos² h − sin² h.
    """
    r = q - _TWO_PI * jnp.round(q / _TWO_PI)
    h = 0.5 * r
    h2 = h * h
    s = jnp.polyval(jnp.asarray(_SIN, q.dtype), h2) * h
    c = jnp.polyval(jnp.asarray(_COS, q.dtype), h2)
    return 2.0 * s * c, c * c - s * s


def _hinge(axis: np.ndarray, s: jax.Array, c: jax.Array) -> Mat:
    """Rotation by angle q about a fixed unit ``axis``: (I + K²) + sin q·K − cos q·K²."""
    x, y, z = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    k2 = k @ k
    i_k2 = np.eye(3) + k2
    return tuple(tuple(_sum(float(i_k2[i, j]), _mul(float(k[i, j]), s), _mul(float(-k2[i, j]), c))
                       for j in range(3)) for i in range(3))


def _checked(m: mujoco.MjModel, support: str) -> tuple[biped_model.Biped, dict[int, int]]:
    """The biped's indices and the 20-vector slot of each hinge, after checking what the specialised FK assumes."""
    if support not in biped_model.FEET:
        raise ValueError(f"support must be one of {biped_model.FEET}, got {support!r}")
    b = biped_model.index(m)
    for j in range(m.njnt):
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and np.any(m.jnt_pos[j] != 0):
            raise ValueError(f"joint {j}: the specialised FK needs hinge anchors at the body origin")
    return b, {int(j): int(s) for s, j in enumerate(b.dof_joint) if j >= 0}


def _frames(m: mujoco.MjModel, slot_of_joint: dict[int, int], postures: jax.Array) -> Iterator[tuple[int, Mat, Vec]]:
    """``(body, rotation, position)`` of every body after the world, in body order, in the root body's frame."""
    rot: dict[int, Mat] = {0: _const(np.eye(3))}
    pos: dict[int, Vec] = {0: (0.0, 0.0, 0.0)}
    for body in range(1, m.nbody):
        parent = int(m.body_parentid[body])
        r = _matmul(rot[parent], _quat_mat(m.body_quat[body]))
        p = _add(pos[parent], _apply(rot[parent], _const(m.body_pos[body])))
        for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                q = postures[..., slot_of_joint[j]]
                r = _matmul(r, _hinge(m.jnt_axis[j], *sincos(q)))
        rot[body], pos[body] = r, p
        yield body, r, p


def _sole(m: mujoco.MjModel, b: biped_model.Biped, support: str, rot: dict[int, Mat], pos: dict[int, Vec]
          ) -> tuple[Mat, Vec]:
    """Rotation and position of the support sole's site."""
    foot = int(b.foot_body[biped_model.FEET.index(support)])
    sole = int(b.sole_site[biped_model.FEET.index(support)])
    return (_matmul(rot[foot], _quat_mat(m.site_quat[sole])),
            _add(pos[foot], _apply(rot[foot], _const(m.site_pos[sole]))))


def _stack(values, postures: jax.Array) -> jax.Array:
    shape = postures.shape[:-1]
    return jnp.stack([jnp.broadcast_to(jnp.asarray(x, postures.dtype), shape) for x in values], -1)


def make_com(m: mujoco.MjModel, support: str = "left") -> Callable[[jax.Array], jax.Array]:
    """Builds ``com(postures) -> [..., 3]``: the whole-body COM in the support-sole frame.

    Args:
      m: the biped's MjModel (every geometric number is read from it).
      support: ``"left"`` (the paper's choice) or ``"right"``: the foot whose sole
        centre is the frame's origin.

    Returns:
      A pure, jitted, vmappable function of postures ``[..., 20]`` (the 20-vector
      of ``model.DOF_NAMES``; the welded waist/neck slots are ignored) returning
      the COM ``[..., 3]`` (x, y in the support plane; z the height above the sole).
    """
    return make_geometry(m, support, geoms=False)


def make_geometry(m: mujoco.MjModel, support: str = "left", geoms: bool = True) -> Callable[[jax.Array], jax.Array]:
    """Builds ``geometry(postures)``: the COM ``[..., 3]`` and, with ``geoms``, the lowest point of every geom.

    One pass of the specialised FK gives both.  With ``geoms`` it returns
    ``(com [..., 3], lowest [..., G])``: for each of the G geoms of the robot
    (``robot_geoms``; boxes and spheres), the height of its lowest point above
    the support sole's plane (m; negative: below the floor when that sole is
    flat on it).  Without, the COM alone, as ``make_com``.  Jitted so that its
    trace is kept: the programs that call it (the online init and loop, each
    SA energy in them) trace the FK once, not once each (~0.2 s a trace); XLA
    inlines it, the same bits.
    """
    b, slot_of_joint = _checked(m, support)
    mass = m.body_mass / m.body_subtreemass[b.root_body]
    ids = robot_geoms(m) if geoms else np.zeros(0, int)

    def geometry(postures: jax.Array):
        rot: dict[int, Mat] = {}
        pos: dict[int, Vec] = {}
        weighted: Vec = (0.0, 0.0, 0.0)
        for body, r, p in _frames(m, slot_of_joint, postures):
            rot[body], pos[body] = r, p
            if mass[body] > 0:
                xipos = _add(p, _apply(r, _const(m.body_ipos[body])))
                weighted = _add(weighted, tuple(_mul(float(mass[body]), x) for x in xipos))
        r_sole, p_sole = _sole(m, b, support, rot, pos)
        local = _apply_t(r_sole, tuple(_sum(w, _mul(-1.0, p)) for w, p in zip(weighted, p_sole)))
        com = _stack(local, postures)
        if not geoms:
            return com
        up = tuple(r_sole[i][2] for i in range(3))  # the sole's z axis in the root frame
        return com, _stack([_lowest(m, g, rot, pos, p_sole, up) for g in ids], postures)

    return jax.jit(geometry)


def robot_geoms(m: mujoco.MjModel) -> np.ndarray:
    """Ids of the robot's geoms (those on a body other than the world): boxes and spheres.

    In the MJCF only the foot pads have contacts enabled; every geom counts
    here, as the volume a real robot could not push into the floor.
    """
    ids = np.flatnonzero(m.geom_bodyid > 0)
    shapes = (int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_SPHERE))
    for g in ids:
        if int(m.geom_type[g]) not in shapes:
            raise ValueError(f"geom {g}: the lowest-point FK handles boxes and spheres only")
    return ids


def _lowest(m: mujoco.MjModel, g: int, rot: dict[int, Mat], pos: dict[int, Vec], p_sole: Vec, up: Vec) -> Entry:
    """Height of geom ``g``'s lowest point along the sole's axis ``up``: centre height − Σ_i |up·axis_i|·half_i
    for a box, − radius for a sphere."""
    body = int(m.geom_bodyid[g])
    r = _matmul(rot[body], _quat_mat(m.geom_quat[g]))
    centre = _add(pos[body], _apply(rot[body], _const(m.geom_pos[g])))
    height = _sum(*(_mul(u, _sum(c, _mul(-1.0, s))) for u, c, s in zip(up, centre, p_sole)))
    if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        return _sum(height, -float(m.geom_size[g][0]))
    reach = _apply_t(r, up)  # up in the geom's frame: the extent along up is Σ |reach_i|·half_i
    return _sum(height, *(_mul(-float(m.geom_size[g][i]), _abs(reach[i])) for i in range(3)))


def _abs(x: Entry) -> Entry:
    return abs(x) if isinstance(x, float) else jnp.abs(x)


def joint_ranges(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` ``[20]`` of each DOF of the 20-vector from the MJCF's joint ranges (rad);
    −inf, +inf for the welded waist/neck slots."""
    b = biped_model.index(m)
    low, high = np.full(len(b.dof_joint), -np.inf), np.full(len(b.dof_joint), np.inf)
    for s, j in enumerate(b.dof_joint):
        if j >= 0:
            low[s], high[s] = m.jnt_range[j]
    return low.astype(np.float32), high.astype(np.float32)


def range_excess(postures: jax.Array, low: np.ndarray, high: np.ndarray) -> jax.Array:
    """``[..., 20]``: how far each DOF lies outside its range ``[low, high]`` (rad; 0 inside)."""
    return jnp.maximum(postures - high, 0.0) + jnp.maximum(low - postures, 0.0)


def support_polygon(half_size: float = biped_model.SUPPORT_HALF_SIZE) -> np.ndarray:
    """Corners [4, 2] of the single-support polygon in the sole frame (s1..s4 order)."""
    h = half_size
    return np.array([[h, h], [h, -h], [-h, -h], [-h, h]])


def excursion(com_xy: jax.Array, half_size: float = biped_model.SUPPORT_HALF_SIZE) -> jax.Array:
    """How far the COM lies outside the support square: ``max(|x|, |y|) − 0.085`` (m).

    Negative inside (a margin), positive outside.  ``com_xy`` is ``[..., 2]``.
    """
    return jnp.max(jnp.abs(com_xy[..., :2]), axis=-1) - half_size


def is_stable(com_xy: jax.Array, half_size: float = biped_model.SUPPORT_HALF_SIZE) -> jax.Array:
    """The paper's stability test: ``|x| <= 0.085 and |y| <= 0.085`` in the sole frame."""
    return excursion(com_xy, half_size) <= 0.0
