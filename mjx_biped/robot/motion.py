"""Motions: sequences of target postures (20-vectors) for the online phase (Section 4.2).

A motion is data, ``[N, 20]`` in the order of ``model.DOF_NAMES``: the robot
starts in position 0 (every joint at 0) and is asked for ``postures[0]``, then
each next posture once the previous one is learned.  The paper's two motions
begin at the *first stable position* (the COM over the left foot) and raise
the right leg to 90°: in the frontal plane (hip roll) or in the sagittal plane
(hip pitch).  A user's own motion is an ``.npy`` file of shape ``[N, 20]``.

The first stable position is found, as the paper does, by small joint moves,
in physics (native MuJoCo, with the robot's own perturbation) rather than by
the annealer: both legs lean left in parallel (ankle rolls and hip rolls by ±φ,
feet and pelvis level) and φ grows until the COM is over the left sole's
centre.
"""

from __future__ import annotations

import functools
import pathlib

import mujoco
import numpy as np

from mjx_biped.robot import model, perturbation

N_POSITIONS = 50
DELTA_C = 7e-5  # Δc of the paper, rad per 4 ms step: also the first stable position's lean step
FINAL_ANGLE = float(np.pi / 2)
# The parallel left lean: sign of φ for each DOF, from the joint axes (feet and
# pelvis stay level: hip roll = −ankle roll on each leg, both legs lean +y).
LEAN = {"left_ankle_roll": 1.0, "left_hip_roll": -1.0, "right_ankle_roll": -1.0, "right_hip_roll": 1.0}
MOTIONS = {"frontal": "right_hip_roll", "sagittal": "right_hip_pitch"}


def lean(phi: float) -> np.ndarray:
    """The 20-vector of the parallel left lean by φ rad."""
    x = np.zeros(len(model.DOF_NAMES), np.float32)
    for name, sign in LEAN.items():
        x[model.DOF_NAMES.index(name)] = sign * phi
    return x


@functools.cache
def first_stable_position(tilt_deg: float = 0.0, added_mass: float = 0.0, step: float = DELTA_C,
                          max_lean: float = 0.5) -> np.ndarray:
    """The lean that brings the COM over the left sole's centre, found by small joint moves in physics.

    Native MuJoCo steps the robot (with the given perturbation) from position 0
    while the lean φ grows by ``step`` rad per 4 ms step (the paper's Δc), and
    stops once the COM's ground projection along gravity reaches the left
    sole's centre line (y = 0 there): φ ≈ 0.125 rad on flat ground, more on a
    floor tilted downhill to the right or with the load on the right hand.  The
    search is dynamic: a much larger ``step`` lets the lean outrun the COM
    (5e-3 stops at 0.40 rad on flat ground; 1e-2 finds no lean), so online runs
    keep the paper's Δc here whatever their ``--delta-c``.
    """
    base = model.load()
    m = perturbation.native(base, tilt_deg, added_mass) if tilt_deg or added_mass else base
    b = model.index(m)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    left_sole = int(b.sole_site[0])
    down = m.opt.gravity / np.linalg.norm(m.opt.gravity)
    phi = 0.0
    while phi < max_lean:
        phi += step
        d.ctrl[b.actuator_ids] = lean(phi)[b.moving_dof]
        mujoco.mj_step(m, d)
        rot = d.site_xmat[left_sole].reshape(3, 3)
        v = d.subtree_com[b.root_body] - d.site_xpos[left_sole]
        ground = v - down * np.dot(v, rot[:, 2]) / np.dot(down, rot[:, 2])
        if (rot.T @ ground)[1] >= 0.0:
            return lean(phi)
    raise ValueError(f"no lean up to {max_lean} rad brings the COM over the left foot")


def leg_raise(joint: str, n: int = N_POSITIONS, final: float = FINAL_ANGLE, tilt_deg: float = 0.0,
              added_mass: float = 0.0, step: float = DELTA_C) -> np.ndarray:
    """The first stable position (lean steps of Δc = ``step``), then ``n`` postures with ``joint`` going to ``final``.

    ``joint`` moves linearly from its value in the first stable position.
    """
    start = first_stable_position(tilt_deg, added_mass, step)
    slot = model.DOF_NAMES.index(joint)
    out = np.repeat(start[None], n + 1, axis=0)
    out[1:, slot] = np.linspace(start[slot], final, n + 1)[1:]
    return out


def load(name_or_path: str, tilt_deg: float = 0.0, added_mass: float = 0.0, step: float = DELTA_C) -> np.ndarray:
    """A motion by name (``frontal``, ``sagittal``), for the robot's perturbation, or an ``.npy`` file ``[N, 20]``.

    A named motion starts at the first stable position found with lean steps of Δc = ``step``.
    """
    if name_or_path in MOTIONS:
        return leg_raise(MOTIONS[name_or_path], tilt_deg=tilt_deg, added_mass=added_mass, step=step)
    path = pathlib.Path(name_or_path)
    if path.suffix != ".npy" or not path.is_file():
        raise ValueError(f"--motion must be one of {sorted(MOTIONS)} or an existing .npy file, got {name_or_path!r}")
    x = np.load(path)
    if x.ndim != 2 or x.shape[1] != len(model.DOF_NAMES) or len(x) < 1 or not np.isfinite(x).all():
        raise ValueError(f"{path}: a motion is a finite array [N, {len(model.DOF_NAMES)}], got shape {x.shape}")
    return x.astype(np.float32)
