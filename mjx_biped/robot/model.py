"""The humanoid model: MJCF file, and the names and indices used everywhere.

One source of truth for the 20-DOF posture vector of the paper (Section 2), the
16 moving joints (the 4 waist/neck DOF are welded in the physics), the 8 foot
pressure sensors and the 13 bodies.  Names are resolved to ids once, against the
MjModel itself, into a frozen dataclass of NumPy arrays (as MuJoCo Playground's
``*_constants.py``); no code elsewhere uses a bare index.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

MODEL_PATH = pathlib.Path(__file__).resolve().parents[2] / "assets" / "biped.xml"

LEGS = ("ankle_pitch", "ankle_roll", "knee", "hip_pitch", "hip_roll")
ARMS = ("shoulder_pitch", "shoulder_roll", "elbow")

# The 20-vector of the paper: network inputs and outputs.  Order: left leg,
# right leg (ankle -> hip), waist, left arm, right arm, neck.
DOF_NAMES: tuple[str, ...] = (
    *(f"left_{j}" for j in LEGS),
    *(f"right_{j}" for j in LEGS),
    "waist_pitch",
    "waist_roll",
    *(f"left_{j}" for j in ARMS),
    *(f"right_{j}" for j in ARMS),
    "neck_pitch",
    "neck_roll",
)
# The paper's rigid "model-completing" DOF: slot kept, welded in the physics.
RIGID_DOF_NAMES: tuple[str, ...] = ("waist_pitch", "waist_roll", "neck_pitch", "neck_roll")
JOINT_NAMES: tuple[str, ...] = tuple(n for n in DOF_NAMES if n not in RIGID_DOF_NAMES)

BODY_NAMES: tuple[str, ...] = (
    "hip", "torso", "head",
    "left_humerus", "left_radius", "right_humerus", "right_radius",
    "left_femur", "left_tibia", "left_foot",
    "right_femur", "right_tibia", "right_foot",
)
ROOT_BODY = "hip"
FEET = ("left", "right")
# Pressure sensors, same order on both feet, seen from above:
# s1 front-left, s2 front-right, s3 rear-right, s4 rear-left.
CORNERS = ("s1", "s2", "s3", "s4")
FOOT_SENSOR_NAMES: tuple[str, ...] = tuple(f"{f}_{c}" for f in FEET for c in CORNERS)
COM_SENSOR = "com"
# Frame sensors of the observer (axes: the columns of the frame's rotation matrix).
AXES = ("x", "y", "z")
ROOT_AXIS_SENSORS = tuple(f"root_{a}" for a in AXES)
ROOT_POS_SENSOR = "root_pos"
SOLE_POS_SENSORS = tuple(f"{f}_sole_pos" for f in FEET)
SOLE_AXIS_SENSORS = tuple(f"left_sole_{a}" for a in AXES)  # the support (left) sole's frame
CORNER_POS_SENSORS = tuple(f"{n}_pos" for n in FOOT_SENSOR_NAMES)

# Stability criterion of the paper: |x|, |y| <= 0.085 m in the support-sole frame
# (half the side of the 17 cm square foot).
SUPPORT_HALF_SIZE = 0.085

# The paper's added mass: a sphere of radius 0.1 m fixed at the right hand (on the right forearm).
LOADED_BODY = "right_radius"
LOAD_SITE = "right_hand"
SPHERE_RADIUS = 0.1


@dataclasses.dataclass(frozen=True)
class Biped:
    """Name → id maps of the model, resolved once from the MjModel.

    Attributes:
      dof_joint: [20] joint id of each DOF of the 20-vector, -1 for rigid DOF.
      moving_dof: [16] positions in the 20-vector of the moving joints.
      joint_ids: [16] MuJoCo joint ids of ``JOINT_NAMES``.
      qpos_adr: [16] qpos addresses of ``JOINT_NAMES``.
      dof_adr: [16] qvel addresses of ``JOINT_NAMES``.
      actuator_ids: [16] actuator driving each of ``JOINT_NAMES``.
      body_ids: [13] ids of ``BODY_NAMES``.
      root_body: id of the free-floating root (the hip).
      foot_body: [2] body ids of the left and right foot.
      sole_site: [2] site ids at the centre of each sole.
      foot_sensor_adr: [8] sensordata addresses of ``FOOT_SENSOR_NAMES``.
      com_sensor_adr: sensordata address of the root subtree-COM sensor (3 values).
      root_axes_adr: [3, 3] sensordata of the root frame's axes (row i: column i of its rotation matrix).
      root_pos_adr: [3] sensordata of the root frame's origin.
      sole_pos_adr: [2, 3] sensordata of the left and right sole centres.
      sole_axes_adr: [3, 3] sensordata of the left sole frame's axes.
      corner_pos_adr: [8, 3] sensordata of the positions of the sites of ``FOOT_SENSOR_NAMES``.
      total_mass: kg.
    """

    dof_joint: np.ndarray
    moving_dof: np.ndarray
    joint_ids: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    actuator_ids: np.ndarray
    body_ids: np.ndarray
    root_body: int
    foot_body: np.ndarray
    sole_site: np.ndarray
    foot_sensor_adr: np.ndarray
    com_sensor_adr: int
    root_axes_adr: np.ndarray
    root_pos_adr: np.ndarray
    sole_pos_adr: np.ndarray
    sole_axes_adr: np.ndarray
    corner_pos_adr: np.ndarray
    total_mass: float


def _ids(m: mujoco.MjModel, obj: mujoco.mjtObj, names) -> np.ndarray:
    ids = np.array([mujoco.mj_name2id(m, obj, n) for n in names], dtype=np.int32)
    missing = [n for n, i in zip(names, ids) if i < 0]
    if missing:
        raise ValueError(f"model has no {obj.name} named {missing}")
    return ids


def _sensor_adr(m: mujoco.MjModel, names, dim: int = 3) -> np.ndarray:
    """``[len(names), dim]`` sensordata addresses of the named sensors of ``dim`` values each."""
    ids = _ids(m, mujoco.mjtObj.mjOBJ_SENSOR, names)
    if np.any(m.sensor_dim[ids] != dim):
        raise ValueError(f"sensors {names} must have {dim} values each")
    return (m.sensor_adr[ids][:, None] + np.arange(dim)).astype(np.int32)


def index(m: mujoco.MjModel) -> Biped:
    """Resolves every name of this module against ``m``."""
    joint_ids = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, JOINT_NAMES)
    actuator_ids = _ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, JOINT_NAMES)
    if not np.array_equal(m.actuator_trnid[actuator_ids, 0], joint_ids):
        raise ValueError("each actuator must drive the joint of the same name")
    sensor_ids = _ids(m, mujoco.mjtObj.mjOBJ_SENSOR, FOOT_SENSOR_NAMES)
    com_sensor = _ids(m, mujoco.mjtObj.mjOBJ_SENSOR, (COM_SENSOR,))[0]
    joint_of = dict(zip(JOINT_NAMES, joint_ids))
    return Biped(
        dof_joint=np.array([joint_of.get(n, -1) for n in DOF_NAMES], dtype=np.int32),
        moving_dof=np.array([DOF_NAMES.index(n) for n in JOINT_NAMES], dtype=np.int32),
        joint_ids=joint_ids,
        qpos_adr=m.jnt_qposadr[joint_ids].astype(np.int32),
        dof_adr=m.jnt_dofadr[joint_ids].astype(np.int32),
        actuator_ids=actuator_ids,
        body_ids=_ids(m, mujoco.mjtObj.mjOBJ_BODY, BODY_NAMES),
        root_body=int(_ids(m, mujoco.mjtObj.mjOBJ_BODY, (ROOT_BODY,))[0]),
        foot_body=_ids(m, mujoco.mjtObj.mjOBJ_BODY, tuple(f"{f}_foot" for f in FEET)),
        sole_site=_ids(m, mujoco.mjtObj.mjOBJ_SITE, tuple(f"{f}_sole" for f in FEET)),
        foot_sensor_adr=m.sensor_adr[sensor_ids].astype(np.int32),
        com_sensor_adr=int(m.sensor_adr[com_sensor]),
        root_axes_adr=_sensor_adr(m, ROOT_AXIS_SENSORS),
        root_pos_adr=_sensor_adr(m, (ROOT_POS_SENSOR,))[0],
        sole_pos_adr=_sensor_adr(m, SOLE_POS_SENSORS),
        sole_axes_adr=_sensor_adr(m, SOLE_AXIS_SENSORS),
        corner_pos_adr=_sensor_adr(m, CORNER_POS_SENSORS),
        total_mass=float(m.body_subtreemass[0]),
    )


@functools.cache
def load() -> mujoco.MjModel:
    """The biped's MjModel, compiled from ``assets/biped.xml`` (cached; do not mutate)."""
    return mujoco.MjModel.from_xml_path(str(MODEL_PATH))


def qpos_of(m: mujoco.MjModel, posture: np.ndarray) -> np.ndarray:
    """qpos with the root at its model pose and the moving joints of a 20-vector."""
    b = index(m)
    qpos = m.qpos0.copy()
    qpos[b.qpos_adr] = np.asarray(posture)[b.moving_dof]
    return qpos
