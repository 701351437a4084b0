"""Native MuJoCo (C) stepping of a batch of robots, one control cycle per call, with no hidden state.

A robot's physics is the pair MuJoCo itself uses to restart a simulation:
the full-physics state vector (``mj_getState`` with ``mjSTATE_FULLPHYSICS``:
time, qpos, qvel; this model has no activations, mocap bodies or plugins) and
the solver's warm start (``qacc_warmstart``).  ``Stepper.step`` advances every
robot of a batch by one ``mj_step`` through ``mujoco.batch.Batch`` (a persistent
thread pool; each call writes the robots' state, warm start and controls into
its rows, so the rows carry nothing from one call to the next), each robot with
the ``MjModel`` of its perturbation (``perturbation.native``: rotated gravity,
the sphere's inertia; the nominal model's structure, so the pool's ``MjData``
fit every robot), and returns the new pair and the sensordata.  The warm start
after a step is the step's ``qacc``, recovered from the Euler update
``qvel' = qvel + h·qacc`` (eulerdamp off: ``assets/biped.xml``; to ~1e-14 of
MuJoCo's own), the same bits as ``mujoco.rollout`` gave before and as the FFI
custom call (``native_step.cc``) gives.
Everything a step needs is in its arguments, so the caller may keep the pair in
a checkpoint and resume bit for bit.
"""

from __future__ import annotations

import queue

import mujoco
import numpy as np
from mujoco import batch

from mjx_biped.robot import perturbation

FULLPHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _sizes(m: mujoco.MjModel) -> tuple[int, ...]:
    """The sizes an ``MjData`` is allocated for (``rollout`` does not check that a data fits its model)."""
    return tuple(getattr(m, n) for n in ("nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nsite", "nsensor",
                                         "nsensordata", "nconmax", "njmax", "neq", "nmocap", "nuserdata"))


def _component(m: mujoco.MjModel, component: mujoco.mjtState) -> slice:
    """Where one state component lies in an ``mjSTATE_INTEGRATION`` vector (``mj_getState`` order)."""
    start = mujoco.mj_stateSize(m, int(mujoco.mjtState.mjSTATE_INTEGRATION) & (int(component) - 1))
    return slice(start, start + mujoco.mj_stateSize(m, component))


class Stepper:
    """One control cycle of a batch of robots in native MuJoCo.

    Args:
      m: the nominal model (Euler, eulerdamp off; no activations).
      threads: threads of each ``Batch`` (the caller's included).

    Calls may come from several threads at once (one per XLA device): each
    takes its own ``Batch`` of its batch size from a queue, made on first need.
    """

    def __init__(self, m: mujoco.MjModel, threads: int = 1):
        if m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER or not (
                m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP) or m.na:
            raise ValueError("native stepping needs Euler with eulerdamp off and no activations")
        self.m = m
        self.threads = threads
        self.nstate = mujoco.mj_stateSize(m, FULLPHYSICS)
        self.qvel = slice(1 + m.nq, 1 + m.nq + m.nv)  # qvel in the state vector (time, qpos, qvel)
        # the warm start and the controls in a Batch's rows (mjSTATE_INTEGRATION, which begins with FULLPHYSICS)
        self.warm, self.ctrl = (_component(m, c) for c in (mujoco.mjtState.mjSTATE_WARMSTART,
                                                             mujoco.mjtState.mjSTATE_CTRL))
        self._models: dict[tuple[float, float], mujoco.MjModel] = {}
        self._lists: dict[tuple[bytes, bytes], list[mujoco.MjModel]] = {}
        self._pools: dict[int, queue.SimpleQueue] = {}  # by batch size

    def model(self, tilt: float, added_mass: float) -> mujoco.MjModel:
        """The model of one perturbation (``tilt`` in rad, ``added_mass`` in kg), built once."""
        key = (float(tilt), float(added_mass))
        if key not in self._models:
            m = perturbation.native(self.m, float(np.rad2deg(key[0])), key[1])
            if _sizes(m) != _sizes(self.m):  # the pool steps every robot with MjData made for self.m
                raise ValueError("a perturbed model must keep the nominal model's structure")
            self._models[key] = m
        return self._models[key]

    def models(self, tilt: np.ndarray, added_mass: np.ndarray) -> list[mujoco.MjModel]:
        """Each robot's model, the list built once per batch of perturbations (the same list object after)."""
        key = (np.ascontiguousarray(tilt).tobytes(), np.ascontiguousarray(added_mass).tobytes())
        if key not in self._lists:
            self._lists[key] = [self.model(t, a) for t, a in zip(tilt.ravel().tolist(), added_mass.ravel().tolist())]
        return self._lists[key]

    def initial(self, tilt: np.ndarray, added_mass: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(state [R, nstate], warmstart [R, nv], sensordata [R, nsensordata])`` at rest at ``qpos0``."""
        out = []
        for m in self.models(tilt, added_mass):
            d = mujoco.MjData(m)
            mujoco.mj_forward(m, d)
            state = np.empty(self.nstate)
            mujoco.mj_getState(m, d, state, FULLPHYSICS)
            out.append((state, np.zeros(m.nv), d.sensordata.copy()))
        return tuple(np.stack(x) for x in zip(*out))

    def step(self, tilt: np.ndarray, added_mass: np.ndarray, state: np.ndarray, warmstart: np.ndarray,
             ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One ``mj_step`` of every robot: ``(state, warmstart, sensordata, ok)`` after it.

        ``ok [R]`` is False where the step went non-finite or MuJoCo reset the
        robot (its instability check restarts a bad state at ``qpos0``, and at
        time 0): the caller keeps those robots' old state.

        Args:
          tilt, added_mass: ``[R]`` each robot's perturbation.
          state: ``[R, nstate]`` float64 full-physics states.
          warmstart: ``[R, nv]`` float64 warm starts.
          ctrl: ``[R, nu]`` the actuators' controls.
        """
        models, n = self.models(tilt, added_mass), len(state)
        pools = self._pools.setdefault(n, queue.SimpleQueue())  # atomic: calls may come from two threads
        try:
            pool = pools.get_nowait()  # [the batch, its sensordata output, the models it was last given]
        except queue.Empty:
            b = batch.Batch(self.m, n, nthread=self.threads)
            pool = [b, b.bind("sensordata"), None]  # an output bound before the first step, which fills it
        try:
            b, sensordata = pool[:2]
            if pool[2] is not models:
                b.set_models(models)
                pool[2] = models
            rows = b.state
            rows[:, :self.nstate], rows[:, self.warm], rows[:, self.ctrl] = state, warmstart, ctrl
            try:
                b.step()
            except batch.SimulationError:  # MuJoCo raised: those robots keep their rows, which the check below sees
                pass
            new, sensordata = rows[:, :self.nstate].copy(), sensordata.copy()
        finally:
            pools.put(pool)
        h = self.m.opt.timestep
        # A reset restarts the clock (state[:, 0] is the time), except from time 0: there the input tells.
        ok = np.isfinite(state).all(-1) & np.isfinite(new).all(-1) & (new[:, 0] == state[:, 0] + h)
        return new, (new[:, self.qvel] - state[:, self.qvel]) / h, sensordata, ok
