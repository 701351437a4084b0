"""The online loop's physics backends: MJX (traced JAX) or native MuJoCo (C, called from the compiled loop).

Both give one robot's physics as ``init(p) -> data``, ``step(data, ctrl, p) ->
(data, finite)`` and ``sensed(data) -> (sensordata, qpos)`` (``observe.Observer``
reads both the same way), for a ``Perturbation`` ``p``; the environment
``vmap``s them over the robots.

- ``mjx``: ``data`` is an ``MjxData``: what ``mjx.step`` reads of a robot
  (time, qpos, qvel, warm start) and the sensordata of its last step, stepped
  as an ``mjx.Data`` rebuilt around it on the perturbed model
  (``perturbation.Overrides``); the accelerator path.  Everything else in
  ``mjx.Data`` is recomputed by each step, so carrying it would only cost a
  select and a copy of each of its ~70 arrays per cycle.
- ``native``: ``data`` is a ``NativeData``: MuJoCo's float64 full-physics state
  and warm start, kept bit for bit as ``uint32`` pairs (JAX runs in float32),
  with the float32 sensordata and qpos of the last step.  ``step`` hands the
  whole batch ``[R, ...]`` to MuJoCo at once, in one of two ways that give the
  same bits:

  - an XLA FFI custom call (``robot/native_step.cc``, built at first use by
    ``robot/native_ffi.py``): the batch stepped in C on MuJoCo's batch thread
    pool, no Python, no GIL, no copies of the operands;
  - where that cannot be built, a ``jax.pure_callback`` into ``native.Stepper``
    (``mujoco.batch``), whose batching rule (``custom_vmap``) calls back in
    chunks of at most ``chunk_robots`` (278 robots: larger operands deadlock
    two devices, ``ASYNC_COPY_BYTES``).

  A robot whose step fails keeps its old values, decided on the host.  The loop
  stays one ``lax.scan`` over cycles, and nothing lives on the host between
  calls but the compiled models, so checkpoints and ``--resume`` are exact.

``resolve("auto")`` picks native where JAX runs on the CPU (MuJoCo's C engine
steps this robot ~3.7x faster than MJX there) and MJX on an accelerator.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_biped.engine import devices
from mjx_biped.robot import model, native, native_ffi
from mjx_biped.robot.perturbation import Overrides, Perturbation, gravity

BACKENDS = ("auto", "native", "mjx")


def resolve(name: str) -> str:
    """The backend ``name`` stands for: ``auto`` is native where JAX's default backend is the CPU, else mjx."""
    if name == "auto":
        return "native" if jax.default_backend() == "cpu" else "mjx"
    return name


class Physics(NamedTuple):
    """One robot's physics (vmap each function over the robots).

    Attributes:
      name: ``mjx`` or ``native``.
      init: ``init(p) -> data`` at rest at the model's initial pose, sensors computed.
      step: ``step(data, ctrl [nu], p, active=True) -> (data, finite)``: one physics step;
        a step that goes non-finite (natively: or that MuJoCo resets) leaves ``data`` as it was.  A robot
        not ``active`` (frozen by the loop, which keeps its old state) may be left unstepped: the custom
        call skips it, the other ways step it all the same.
      sensed: ``sensed(data) -> (sensordata [nsensordata], qpos [nq])``.
      gravity: ``gravity(p) -> [3]`` gravity in the floor's frame.
      restart: ``restart(data) -> [n]``: what restarts the physics exactly (time, qpos, qvel, warm start) as
        one flat vector, for the records (``decode`` reads it back).
      initial: ``initial(p [R]) -> data [R]``: ``vmap(init)`` of a concrete batch, made on the host (MuJoCo, the
        same bits as ``init``'s callback), so that ``env.make``'s init program holds no callback and the
        persistent compilation cache keeps it (~2.5 s of compile a run); None for MJX, whose ``init`` traces
        into the program.
    """

    name: str
    init: Callable[[Perturbation], Any]
    step: Callable[..., tuple[Any, jax.Array]]
    sensed: Callable[[Any], tuple[jax.Array, jax.Array]]
    gravity: Callable[[Perturbation], jax.Array]
    restart: Callable[[Any], jax.Array]
    initial: Callable[[Perturbation], Any] | None = None


def decode(name: str, restart: np.ndarray, m: mujoco.MjModel | None = None) -> dict[str, np.ndarray]:
    """``time [...]``, ``qpos [..., nq]``, ``qvel [..., nv]``, ``warmstart [..., nv]`` (float64) of the
    ``restart`` vectors ``[..., n]`` of backend ``name``: natively MuJoCo's float64 state bit for bit
    (``mj_setState`` with ``mjSTATE_FULLPHYSICS`` and ``qacc_warmstart`` restart it exactly), from MJX its
    float32 values."""
    m = model.load() if m is None else m
    x = np.ascontiguousarray(restart)
    x = x.view(np.float64) if name == "native" else x.astype(np.float64)
    nq, nv = m.nq, m.nv
    return {"time": x[..., 0], "qpos": x[..., 1:1 + nq], "qvel": x[..., 1 + nq:1 + nq + nv],
            "warmstart": x[..., 1 + nq + nv:1 + nq + 2 * nv]}


def _keep_finite(new, old, finite: jax.Array):
    return jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)


class MjxData(NamedTuple):
    """One robot's MJX physics: what ``mjx.step`` reads of it (the model has no activations, mocap bodies or
    applied forces) and the sensordata of its last step (positions before its integration).  Float32, as MJX."""

    time: jax.Array
    qpos: jax.Array  # [nq] after the last step
    qvel: jax.Array  # [nv]
    warmstart: jax.Array  # [nv] qacc_warmstart
    sensordata: jax.Array  # [nsensordata]


def make_mjx(m: mujoco.MjModel) -> Physics:
    """MJX (``impl="jax"``) on the model with each robot's overrides."""
    from mujoco import mjx  # here, not at the top: a native run never loads MJX (~0.7 s of imports)

    if m.na or m.nmocap:
        raise ValueError("the MJX backend carries no activations or mocap bodies: the model must have none")
    # On this process's device: MJX's default, jax.devices()[0], is process 0's in a cluster (engine.distributed).
    mx, overrides = mjx.put_model(m, device=jax.local_devices()[0], impl="jax"), Overrides.of(m)
    blank = mjx.make_data(mx)

    def carried(d: mjx.Data) -> MjxData:
        return MjxData(time=d.time, qpos=d.qpos, qvel=d.qvel, warmstart=d.qacc_warmstart, sensordata=d.sensordata)

    def init(p: Perturbation) -> MjxData:
        return carried(mjx.forward(overrides.apply(mx, p), blank))  # the overrides change no field of make_data

    def step(d: MjxData, ctrl: jax.Array, p: Perturbation, active=True) -> tuple[MjxData, jax.Array]:
        full = blank.replace(time=d.time, qpos=d.qpos, qvel=d.qvel, qacc_warmstart=d.warmstart, ctrl=ctrl)
        new = carried(mjx.step(overrides.apply(mx, p), full))
        finite = jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel))
        return _keep_finite(new, d, finite), finite

    return Physics(name="mjx", init=init, step=step, sensed=lambda d: (d.sensordata, d.qpos),
                   gravity=lambda p: overrides.apply(mx, p).opt.gravity,
                   restart=lambda d: jnp.concatenate([d.time[None], d.qpos, d.qvel, d.warmstart]))


class NativeData(NamedTuple):
    """One robot's native physics: what ``mj_setState`` and the warm start restore, and the last sensors.

    Attributes:
      state: ``[2·nstate]`` uint32, the float64 ``mjSTATE_FULLPHYSICS`` vector bit for bit.
      warmstart: ``[2·nv]`` uint32, the float64 ``qacc_warmstart``.
      sensordata: ``[nsensordata]`` of the last step (positions before its integration, as MJX's).
      qpos: ``[nq]`` after the last step.
    """

    state: jax.Array
    warmstart: jax.Array
    sensordata: jax.Array
    qpos: jax.Array


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, np.float64).view(np.uint32)


def _f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, np.uint32).view(np.float64)


def native_threads() -> int:
    """Threads of each native pool: the cores this process may run on (``devices.cpu_cores``: its affinity, as
    ``use_cpu_cores`` counts them) shared among the local devices (each steps its shard)."""
    return max(1, devices.cpu_cores() // len(jax.local_devices()))


# jax.pure_callback hands the callback its operands as arrays put on CPU device 0, and PjRt's CPU client copies
# a host buffer of this size or more asynchronously, on the XLA CPU thread pool (one thread per core).  With
# one device per core each device's step waits inside its callback for that copy while the callbacks hold
# every pool thread: the 2-device native loop deadlocked once a device's state operand reached it (a bare
# pure_callback in a 2-device shard_map: 97.7 KiB per device runs, 101.6 KiB hangs; 1,024 robots did).
ASYNC_COPY_BYTES = 100 * 1024


def chunk_robots(nstate: int) -> int:
    """Robots per host call: the largest batch whose float64 state operand stays under ``ASYNC_COPY_BYTES``."""
    return max(1, (ASYNC_COPY_BYTES - 1) // (8 * nstate))


def _host_data(m: mujoco.MjModel, state: np.ndarray, warm: np.ndarray, sensordata: np.ndarray) -> NativeData:
    """``NativeData [R, ...]`` of the host's float64 ``state``, ``warm`` start and ``sensordata`` (each ``[R, ...]``)."""
    return NativeData(state=_bits(state), warmstart=_bits(warm), sensordata=sensordata.astype(np.float32),
                      qpos=state[:, 1:1 + m.nq].astype(np.float32))  # qpos in the state vector (time, qpos, qvel)


def _host_step(stepper: native.Stepper, m: mujoco.MjModel):
    """``host(active, tilt, added_mass, state, warm, ctrl, sensordata, qpos) -> (NativeData, ok)`` for
    ``pure_callback``: ``stepper.step`` of the whole batch (``active`` aside), the robots it could not step left
    as they were."""

    def host(active, tilt, added_mass, state, warm, ctrl, sensordata, qpos):
        flat = lambda x: np.asarray(x).reshape(-1, x.shape[-1])
        *new, ok = stepper.step(tilt, added_mass, _f64(flat(state)), _f64(flat(warm)), flat(ctrl).astype(np.float64))
        old = NativeData(state=state, warmstart=warm, sensordata=sensordata, qpos=qpos)
        keep = lambda a, b: np.where(ok[:, None], a, flat(b)).reshape(b.shape)
        return jax.tree.map(keep, _host_data(m, *new), old), ok.reshape(tilt.shape)

    return host


def _callback_step(stepper: native.Stepper, m: mujoco.MjModel, shape: NativeData):
    """The batched step through ``jax.pure_callback``: one host call per chunk of at most ``chunk_robots``."""
    host, chunk = _host_step(stepper, m), chunk_robots(stepper.nstate)

    def call(lead: tuple[int, ...], *args):
        out = (jax.tree.map(lambda s: jax.ShapeDtypeStruct((*lead, *s.shape), s.dtype), shape),
               jax.ShapeDtypeStruct(lead, jnp.bool_))
        return jax.pure_callback(host, out, *args, vmap_method="broadcast_all")

    @jax.custom_batching.custom_vmap
    def step(*args):
        return call((), *args)

    @step.def_vmap
    def step_batched(size, is_batched, *args):
        """One host call per chunk of at most ``chunk`` robots (``chunk_robots``)."""
        args = [x if b else jnp.broadcast_to(x, (size, *x.shape)) for x, b in zip(args, is_batched)]
        parts = [call((min(chunk, size - i),), *(x[i:i + chunk] for x in args)) for i in range(0, size, chunk)]
        out = jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
        return out, jax.tree.map(lambda _: True, out)

    return step


def _ffi_step(stepper: native.Stepper, lib, shape: NativeData):
    """The batched step as the custom call ``native_ffi.TARGET``: the whole batch in C, no Python, no copies."""
    context = np.int64(native_ffi.context(lib, stepper))
    flat, tree = jax.tree.flatten(shape)
    call = jax.ffi.ffi_call(native_ffi.TARGET, (*flat, jax.ShapeDtypeStruct((), jnp.bool_)),
                            vmap_method="broadcast_all")

    def step(active, *args):
        *out, ok = call(active, *args, context=context)
        return jax.tree.unflatten(tree, out), ok

    return step


def make_native(m: mujoco.MjModel, threads: int | None = None, ffi: bool = True) -> Physics:
    """Native MuJoCo through ``native.Stepper``'s step: the custom call where it builds (``ffi``), else
    ``jax.pure_callback``; the two give the same bits."""
    stepper = native.Stepper(m, native_threads() if threads is None else threads)
    shape = NativeData(state=jax.ShapeDtypeStruct((2 * stepper.nstate,), jnp.uint32),
                       warmstart=jax.ShapeDtypeStruct((2 * m.nv,), jnp.uint32),
                       sensordata=jax.ShapeDtypeStruct((m.nsensordata,), jnp.float32),
                       qpos=jax.ShapeDtypeStruct((m.nq,), jnp.float32))
    lib = native_ffi.library() if ffi else None
    native_step = _ffi_step(stepper, lib, shape) if lib else _callback_step(stepper, m, shape)

    def host_init(tilt, added_mass):
        out = _host_data(m, *stepper.initial(tilt, added_mass))
        return jax.tree.map(lambda x: x.reshape(*tilt.shape, *x.shape[1:]), out)

    def init(p: Perturbation) -> NativeData:
        return jax.pure_callback(host_init, shape, p.tilt, p.added_mass, vmap_method="broadcast_all")

    def step(d: NativeData, ctrl: jax.Array, p: Perturbation, active=True) -> tuple[NativeData, jax.Array]:
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        return native_step(jnp.asarray(active, jnp.bool_), f32(p.tilt), f32(p.added_mass), d.state, d.warmstart,
                           f32(ctrl), d.sensordata, d.qpos)

    g = float(-m.opt.gravity[2])
    return Physics(name="native", init=init, step=step, sensed=lambda d: (d.sensordata, d.qpos),
                   gravity=lambda p: gravity(p.tilt, g),
                   restart=lambda d: jnp.concatenate([d.state, d.warmstart]),  # (time, qpos, qvel), warm start
                   initial=lambda p: host_init(np.asarray(p.tilt, np.float32), np.asarray(p.added_mass, np.float32)))


def make(name: str, m: mujoco.MjModel | None = None) -> Physics:
    """The backend ``name`` (``mjx`` or ``native``; ``auto`` resolved) for model ``m`` (default: the biped)."""
    m = model.load() if m is None else m
    return {"mjx": make_mjx, "native": make_native}[resolve(name)](m)
