"""The online task (Algorithms 3, 4, 5): eight joint networks balance the biped in MJX physics.

One control cycle of one robot (``step``; the whole batch is ``vmap``-ped):

1. read the 8 foot sensors, the 16 joint positions, the torso roll and pitch and
   the COM relative to the left sole in the ground plane (projected along
   gravity), and build the 44 inputs shared by the eight networks (right hip
   pitch, right hip roll, left hip pitch, left hip roll, left knee, right knee,
   left arm, right arm), each a 44 → H → 1 tanh MLP;
2. Algorithm 3: each network's error is ``α·|target − output| + β·cm`` (cm:
   distance of the COM of the *commanded* posture — the target with the
   network joints replaced by their outputs — from the left sole's centre, by
   ``kinematics`` for the nominal robot with the support foot flat; in single
   support anchored to the measurement: the measured ground COM plus the
   change the kinematics predicts from the present joint positions to the
   commanded posture.  Without the anchor the kinematic cm of the raised leg
   grows past what Δe allows — robots stood balanced but stopped learning at
   targets 15–24 of 50).  The energy annealed is the largest of the eight errors.  A target is learned
   once, when it becomes current: while the error is above Δe, the networks
   are annealed by ``sa.make_kernel``'s step (all eight networks are one
   parameter vector; a proposal changes one weight), at most ``max_epochs``
   SA epochs per cycle, and the physics waits (the set-points hold).  Once the
   error is ≤ Δe the outputs are *accepted*; the target advances to the next
   posture (never past the last) once the set-points have reached them: the
   paper's staircase, each step ramped;
3. every joint moves toward its set-point by at most Δc per cycle: the eight
   network joints toward the accepted outputs, the others toward the target;
4. Algorithm 5: in single support, the ankle joints of the support (left)
   foot are nudged by ``ankle_gain``·Δc so as to move the foot's centre of
   pressure toward its centre (the four sensors equal): an offset added to
   their reference, reached by the same Δc ramp.  In double support every
   ankle follows the reference: there the rule feeds back positively (an ankle
   torque tilts its own foot, which shifts the load further the same way) and
   the two feet fight; robots fell within 250 cycles with the ankles driven to
   0.2–0.5 rad.  A full-Δc nudge pumps the lightly damped sway of the body on
   its ankle (period ≈ 0.9 s) until it tips; 0.1·Δc does not;
5. one physics step (``mjx.step``, position actuators at the set-points).

Algorithm 4: the pair (input, accepted output) of every learned target, whose
error is ≤ Δe, is kept in a ring buffer of fixed size per robot (``Buffer``).

Verdicts: a robot *falls* if its root drops more than ``height_drop`` below the
start, or for more than ``grace`` consecutive cycles the left foot carries less
than ``min_support_load`` of the body weight or the COM lies outside the
support polygon (the left sole's square, or the box around both soles while
the right foot is loaded).  It *completes* once the last target is learned and
every set-point has reached its accepted output, and it then stands for
``settle`` cycles.  A robot whose physics goes non-finite is *diverged*.  A
robot that is no longer running is frozen: its state never changes again, and
nothing of it reaches the other robots of the batch.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_biped.robot import kinematics, model
from mjx_biped.tasks.offline import objective
from mjx_biped.engine import sa
from mjx_biped.engine.mlp import MLP
from mjx_biped.robot.perturbation import Overrides, Perturbation

NET_JOINTS = ("right_hip_pitch", "right_hip_roll", "left_hip_pitch", "left_hip_roll",
              "left_knee", "right_knee", "left_shoulder_roll", "right_shoulder_roll")
SUPPORT_ANKLES = ("left_ankle_pitch", "left_ankle_roll")  # Algorithm 5 drives these
N_INPUTS = 44  # 16 targets + 16 joints + torso roll, pitch + 8 sensors + COM x, y

RUNNING, COMPLETED, FELL, DIVERGED = 0, 1, 2, 3
STATUS_NAMES = ("running", "completed", "fell", "diverged")


@dataclasses.dataclass(frozen=True)
class Controller:
    """Static configuration of the online loop (shapes, loop bounds, verdict thresholds).

    Attributes:
      hidden: hidden widths of each joint network (44 → hidden → 1).
      k: K, proposals per SA epoch.
      record_every: cycles between two trajectory samples.
      robot_block: a device runs its robots in blocks of this many (MJX with
        two host devices deadlocks at batches of 256, DESIGN.md §4).
      buffer_size: Algorithm 4 pairs kept per robot (a ring).
      height_drop: a root this far (m) below its start has fallen.
      min_support_load: share of the body weight below which the left foot has lost contact.
      grace: cycles the support may be lost or the COM outside before a fall.
      settle: cycles a robot stands at the final posture before it has completed.
    """

    hidden: tuple[int, ...] = (20,)
    k: int = 100
    record_every: int = 25
    robot_block: int = 64
    buffer_size: int = 1024
    height_drop: float = 0.15
    min_support_load: float = 0.05
    grace: int = 62
    settle: int = 125

    @property
    def mlp(self) -> MLP:
        return MLP((N_INPUTS, *self.hidden, 1))

    @property
    def n_params(self) -> int:
        return len(NET_JOINTS) * self.mlp.n_params


class Settings(NamedTuple):
    """What may differ per robot (traced; leading robot axis when batched).

    Attributes:
      sa: the SA settings; ``target_energy`` is Δe, ``task`` the ``objective.Weights`` (α, β, LimitsW).
      delta_c: Δc, the most a set-point moves per cycle (rad; paper: 0.00007).
      max_epochs: cap on SA epochs (the paper's "epochs") per control cycle;
        0 drives the motion with fixed networks: their outputs are always
        accepted, learned or not.
      ankle_gain: Algorithm 5's nudge per cycle, as a share of Δc.
      ankle_deadband: Algorithm 5 leaves an ankle alone while the foot's centre
        of pressure is within this share of the half-foot from its centre.
      perturbation: floor tilt and added mass.
      motion: ``[N, 20]`` the target postures (``motion.py``); N is a static shape.
    """

    sa: sa.Settings
    delta_c: jax.Array
    max_epochs: jax.Array
    ankle_gain: jax.Array
    ankle_deadband: jax.Array
    perturbation: Perturbation
    motion: jax.Array


class Task(NamedTuple):
    """The energy's data for one cycle: what ``sa`` passes to ``energy`` as ``task``."""

    x: jax.Array  # [44] network inputs
    target: jax.Array  # [20] target posture, support ankles with Algorithm 5's offsets
    com_offset: jax.Array  # [2] single support: measured ground COM − kinematic COM of the present joints; else 0
    weights: objective.Weights


class Buffer(NamedTuple):
    """Algorithm 4's store: the last ``size`` (input, output) pairs with error ≤ Δe."""

    x: jax.Array  # [B, 44]
    y: jax.Array  # [B, 8]
    count: jax.Array  # pairs pushed so far (the ring's write position is count % B)


class Robot(NamedTuple):
    """State of one robot: physics, networks, set-points, verdict."""

    data: mjx.Data
    chain: sa.ChainState  # the eight networks' parameters, as one SA chain
    command: jax.Array  # [16] joint set-points (actuator targets)
    balance: jax.Array  # [2] Algorithm 5 offsets of the support foot's ankles (pitch, roll)
    accepted: jax.Array  # [8] last accepted network outputs
    target: jax.Array  # index of the current target posture
    learned: jax.Array  # the current target has been learned (its outputs accepted)
    error: jax.Array  # error of the accepted outputs when they were learned (Algorithm 3)
    cycle: jax.Array  # control cycles run
    status: jax.Array  # RUNNING, COMPLETED, FELL or DIVERGED
    finished: jax.Array  # cycle at which it stopped running (-1 while running)
    outside: jax.Array  # consecutive cycles with the COM outside the support
    unsupported: jax.Array  # consecutive cycles with the left foot unloaded
    settled: jax.Array  # consecutive cycles at the final posture
    worst_excursion: jax.Array  # max over single-support cycles of max(|x|,|y|) − 0.085 (m)
    buffer: Buffer


class Record(NamedTuple):
    """One trajectory sample of one robot (every ``record_every`` cycles)."""

    cycle: jax.Array
    com: jax.Array  # [2] ground COM in the left sole frame
    cop: jax.Array  # [2] centre of pressure of the 8 sensors, left sole frame
    loads: jax.Array  # [2] left and right foot loads, shares of the body weight
    output: jax.Array  # [8] accepted network outputs
    target: jax.Array  # [8] the networks' targets
    joints: jax.Array  # [16] joint positions
    root: jax.Array  # [7] free-joint position and quaternion (with ``joints``, the whole qpos)
    command: jax.Array  # [16] set-points
    error: jax.Array
    status: jax.Array
    target_index: jax.Array


class Observation(NamedTuple):
    sensors: jax.Array  # [8] N
    joints: jax.Array  # [16]
    torso: jax.Array  # [2] roll, pitch
    com: jax.Array  # [2] ground COM, left sole frame
    cop: jax.Array  # [2]
    right_sole: jax.Array  # [2] right sole centre, left sole frame
    root_height: jax.Array


def lean_directions(m: mujoco.MjModel) -> np.ndarray:
    """``[2, 2]``: which way (x, y) a positive rotation of each support ankle moves the COM over the foot.

    Read off the kinematics (the sign of the COM's derivative in that foot's
    sole frame at position 0), so Algorithm 5 follows the model's joint axes.
    """
    out = []
    for name in SUPPORT_ANKLES:
        com = kinematics.make_com(m, name.split("_")[0])
        x = np.zeros(len(model.DOF_NAMES), np.float32)
        x[model.DOF_NAMES.index(name)] = 1e-2
        d = np.asarray(com(jnp.asarray(x)) - com(jnp.zeros_like(jnp.asarray(x))))[:2]
        out.append(np.where(np.abs(d) > 1e-3 * np.abs(d).max(), np.sign(d), 0.0))
    return np.array(out, np.float32)


def ankle_rule(sensors: jax.Array, lean: jax.Array, step: jax.Array, deadband: jax.Array,
               min_load: float) -> jax.Array:
    """Algorithm 5: the nudge ``[2]`` of the support ankles (``SUPPORT_ANKLES`` order).

    Front (s1 + s2) against rear (s3 + s4) moves the pitch joint, left (s1 + s4)
    against right (s2 + s3) the roll joint, each by ``step`` in the direction
    that moves the COM toward the lighter side.

    Args:
      sensors: ``[4]`` loads of the support foot, s1 front-left, s2
        front-right, s3 rear-right, s4 rear-left.
      lean: ``[2, 2]`` from ``lean_directions``.
      step: Δc, the nudge.
      deadband: imbalances (as shares of the foot's load) up to this leave the joint alone.
      min_load: a foot carrying less (N) is in the air: its ankles hold.
    """
    s1, s2, s3, s4 = sensors
    total = s1 + s2 + s3 + s4
    imbalance = jnp.stack([s1 + s2 - s3 - s4, s1 + s4 - s2 - s3]) / jnp.maximum(total, 1e-9)
    toward_heavy = lean @ imbalance  # [2]: > 0 if a positive rotation moves the COM to the heavy side
    move = (jnp.abs(toward_heavy) > deadband) & (total > min_load)
    return jnp.where(move, -step * jnp.sign(toward_heavy), 0.0)


class Online(NamedTuple):
    """The compiled pieces: ``init(keys [R], settings [R]) -> Robot [R]``;
    ``run(robots, settings, n_cycles) -> (robots, Record [n/record_every, R])``."""

    init: Callable[..., Robot]
    run: Callable[..., tuple[Robot, Record]]
    step: Callable[[Robot, Settings], Robot]  # one cycle of one robot
    energy: Callable[[jax.Array, Task], jax.Array]
    outputs: Callable[[jax.Array, jax.Array], jax.Array]  # (params [P], x [..., 44]) -> [..., 8]


@functools.cache
def make(controller: Controller, m: mujoco.MjModel | None = None) -> Online:
    """Builds (once per controller) the online loop; the motion comes with the ``Settings``."""
    m = model.load() if m is None else m
    b = model.index(m)
    mx = mjx.put_model(m, impl="jax")
    overrides = Overrides.of(m)
    mlp = controller.mlp
    moving = b.moving_dof  # [16] slots of the moving joints in the 20-vector
    net_slot = np.array([model.DOF_NAMES.index(n) for n in NET_JOINTS])
    net_joint = np.array([model.JOINT_NAMES.index(n) for n in NET_JOINTS])
    ankle_joint = np.array([model.JOINT_NAMES.index(n) for n in SUPPORT_ANKLES])
    ankle_slot = np.array([model.DOF_NAMES.index(n) for n in SUPPORT_ANKLES])
    sensor_site = m.sensor_objid[[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)
                                  for n in model.FOOT_SENSOR_NAMES]]
    left_sole, right_sole = (int(s) for s in b.sole_site)
    lean = jnp.asarray(lean_directions(m))
    com_kin = kinematics.make_com(m, "left")
    weight = b.total_mass * float(-m.opt.gravity[2])
    root_z0 = float(m.qpos0[2])
    h = model.SUPPORT_HALF_SIZE

    def outputs(params, x):
        nets = params.reshape(len(NET_JOINTS), mlp.n_params)
        return jax.vmap(mlp.apply, in_axes=(0, None), out_axes=-1)(nets, x)[..., 0, :]

    def energy(params, task: Task):
        out = outputs(params, task.x)
        posture = task.target.at[net_slot].set(out)
        cm = jnp.sqrt(jnp.sum((com_kin(posture)[:2] + task.com_offset) ** 2))
        w = task.weights
        return w.alpha * jnp.max(jnp.abs(task.target[net_slot] - out)) + w.beta * cm

    kernel = sa.make_kernel(sa.Config(n_params=controller.n_params, k=controller.k), energy)

    def observe(mxr: mjx.Model, d: mjx.Data) -> Observation:
        rot = d.xmat[b.root_body]
        torso = jnp.stack([jnp.arctan2(rot[2, 1], rot[2, 2]),
                           jnp.arctan2(-rot[2, 0], jnp.sqrt(rot[2, 1] ** 2 + rot[2, 2] ** 2))])
        p0, r0 = d.site_xpos[left_sole], d.site_xmat[left_sole]
        g = mxr.opt.gravity
        v = d.subtree_com[b.root_body] - p0
        normal = r0[:, 2]
        ground = v - g * jnp.dot(v, normal) / jnp.dot(g, normal)  # along gravity onto the sole's plane
        sensors = d.sensordata[b.foot_sensor_adr]
        cop = jnp.sum(sensors[:, None] * d.site_xpos[sensor_site], 0) / jnp.maximum(jnp.sum(sensors), 1e-9)
        local = lambda p: (r0.T @ (p - p0))[:2]
        return Observation(sensors, d.qpos[b.qpos_adr], torso, (r0.T @ ground)[:2], local(cop),
                           local(d.site_xpos[right_sole]), d.xpos[b.root_body, 2])

    def inputs(obs: Observation, target):
        return jnp.concatenate([target[moving], obs.joints, obs.torso, obs.sensors / weight, obs.com])

    def task_of(robot: Robot, obs: Observation, settings: Settings) -> Task:
        target = settings.motion[robot.target]
        present = jnp.zeros(len(model.DOF_NAMES), jnp.float32).at[moving].set(obs.joints)
        offset = jnp.where(single_support(obs), obs.com - com_kin(present)[:2], 0.0)
        # The commanded posture's support ankles carry Algorithm 5's offsets.
        commanded = target.at[ankle_slot].add(robot.balance)
        return Task(inputs(obs, target), commanded, offset, settings.sa.task)

    def single_support(obs: Observation):
        """On the left foot alone (both feet unloaded, as before the first contact forces, is not)."""
        least = controller.min_support_load * weight
        return (jnp.sum(obs.sensors[4:]) <= least) & (jnp.sum(obs.sensors[:4]) > least)

    def init(key, settings: Settings) -> Robot:
        mxr = overrides.apply(mx, settings.perturbation)
        d = mjx.forward(mxr, mjx.make_data(mxr))
        command = jnp.zeros(len(model.JOINT_NAMES), jnp.float32)
        zero = jnp.int32(0)
        robot = Robot(
            data=d, chain=None, command=command, balance=jnp.zeros(2, jnp.float32),
            accepted=command[net_joint], target=zero,
            learned=jnp.bool_(False), error=jnp.float32(jnp.inf), cycle=zero, status=jnp.int32(RUNNING),
            finished=jnp.int32(-1), outside=zero, unsupported=zero, settled=zero,
            worst_excursion=jnp.float32(-h),
            buffer=Buffer(jnp.zeros((controller.buffer_size, N_INPUTS), jnp.float32),
                          jnp.zeros((controller.buffer_size, len(NET_JOINTS)), jnp.float32), zero))
        task = task_of(robot, observe(mxr, d), settings)
        params0 = mlp_init(key, settings.sa.task.limits_w)
        chain = kernel.init(key, params0, settings.sa._replace(task=task))
        return robot._replace(chain=chain)

    def mlp_init(key, limits_w):
        keys = jax.random.split(jax.random.fold_in(key, 2 ** 32 - 1), len(NET_JOINTS))
        return jax.vmap(lambda k: mlp.init(k, limits_w))(keys).reshape(-1)

    def learn(robot: Robot, task: Task, settings: Settings):
        """Algorithm 3's inner loop for a target not yet learned: anneal until the error is ≤ Δe or the cap."""
        delta_e = settings.sa.target_energy
        pending = ~robot.learned
        s_cycle = settings.sa._replace(task=task)
        e = energy(robot.chain.params, task)
        chain = robot.chain._replace(energy=e, best_params=robot.chain.params, best_energy=e)

        def cond(c):
            chain, n = c
            return pending & (chain.best_energy > delta_e) & (n < settings.max_epochs)

        chain, _ = jax.lax.while_loop(cond, lambda c: (kernel.step(c[0], s_cycle)[0], c[1] + 1),
                                      (chain, jnp.int32(0)))
        # With max_epochs = 0 (driving fixed networks) the outputs are taken as they are.
        learned = pending & ((chain.best_energy <= delta_e) | (settings.max_epochs == 0))
        chain = chain._replace(params=jnp.where(learned, chain.best_params, chain.params),
                               energy=jnp.where(learned, chain.best_energy, chain.energy))
        return jax.tree.map(lambda new, old: jnp.where(pending, new, old), chain, robot.chain), learned

    def step(robot: Robot, settings: Settings) -> Robot:
        mxr = overrides.apply(mx, settings.perturbation)
        obs = observe(mxr, robot.data)
        # Verdicts on the state the last step left.
        loads = jnp.sum(obs.sensors.reshape(2, 4), -1)
        right_loaded = ~single_support(obs)
        lo = jnp.where(right_loaded, jnp.minimum(-h, obs.right_sole - h), -h)
        hi = jnp.where(right_loaded, jnp.maximum(h, obs.right_sole + h), h)
        outside = jnp.any((obs.com < lo) | (obs.com > hi))
        n_outside = jnp.where(outside, robot.outside + 1, 0)
        n_unsupported = jnp.where(loads[0] < controller.min_support_load * weight, robot.unsupported + 1, 0)
        fell = ((obs.root_height < root_z0 - controller.height_drop) | (n_outside > controller.grace)
                | (n_unsupported > controller.grace))
        worst = jnp.where(right_loaded, robot.worst_excursion,
                          jnp.maximum(robot.worst_excursion, kinematics.excursion(obs.com)))

        # Algorithm 3: learn the current target once; then the physics moves to it.
        task = task_of(robot, obs, settings)
        chain, learned_now = learn(robot, task, settings)
        out = outputs(chain.params, task.x)
        accepted = jnp.where(learned_now, out, robot.accepted)
        learned = robot.learned | learned_now
        dc = settings.delta_c
        # Algorithm 4: the pair of every target learned.
        running = robot.status == RUNNING
        push = running & learned_now
        buf = robot.buffer
        slot = buf.count % controller.buffer_size
        buf = Buffer(buf.x.at[slot].set(jnp.where(push, task.x, buf.x[slot])),
                     buf.y.at[slot].set(jnp.where(push, out, buf.y[slot])), buf.count + push)
        # Algorithm 5 moves the support ankles' offsets; every set-point ramps by at most Δc.
        balance = robot.balance + jnp.where(right_loaded, 0.0, ankle_rule(
            obs.sensors[:4], lean, settings.ankle_gain * dc, settings.ankle_deadband,
            controller.min_support_load * weight))
        goal = settings.motion[robot.target][moving].at[net_joint].set(accepted).at[ankle_joint].add(balance)
        command = robot.command + jnp.clip(goal - robot.command, -dc, dc)
        # The target advances once learned and reached (the support ankles keep balancing).
        reached = learned & (jnp.max(jnp.abs(goal - command).at[ankle_joint].set(0.0)) <= 1e-6)
        advance = reached & (robot.target < settings.motion.shape[0] - 1)
        target = robot.target + advance.astype(jnp.int32)
        # Physics.
        d = mjx.step(mxr, robot.data.replace(ctrl=robot.data.ctrl.at[b.actuator_ids].set(command)))
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        settled = jnp.where(reached & ~advance, robot.settled + 1, 0)  # at the last target
        status = jnp.select([~finite, fell, settled >= controller.settle],
                            [DIVERGED, FELL, COMPLETED], RUNNING).astype(jnp.int32)
        cycle = robot.cycle + 1
        new = Robot(
            data=jax.tree.map(lambda a, b_: jnp.where(finite, a, b_), d, robot.data),
            chain=chain, command=command, balance=balance, accepted=accepted, target=target,
            learned=learned & ~advance, error=jnp.where(learned_now, chain.energy, robot.error), cycle=cycle,
            status=status, finished=jnp.where(status != RUNNING, cycle, -1), outside=n_outside,
            unsupported=n_unsupported, settled=settled, worst_excursion=worst, buffer=None)
        # Freeze a robot that no longer runs; the buffer is left out of the select (it is
        # written in place above, only while running), which would copy it every cycle.
        frozen = jax.tree.map(lambda a, b_: jnp.where(running, a, b_), new, robot._replace(buffer=None))
        return frozen._replace(buffer=buf)

    def record(robot: Robot, settings: Settings) -> Record:
        mxr = overrides.apply(mx, settings.perturbation)
        obs = observe(mxr, robot.data)
        loads = jnp.sum(obs.sensors.reshape(2, 4), -1) / weight
        return Record(robot.cycle, obs.com, obs.cop, loads, robot.accepted, settings.motion[robot.target][net_slot],
                      obs.joints, robot.data.qpos[:7], robot.command, robot.error, robot.status, robot.target)

    batched_step = jax.vmap(step)
    batched_record = jax.vmap(record)

    def run_block(robots, settings, n_cycles):
        def inner(r, _):
            return batched_step(r, settings), None

        def outer(r, _):
            r = jax.lax.scan(inner, r, None, length=controller.record_every)[0]
            return r, batched_record(r, settings)

        return jax.lax.scan(outer, robots, None, length=n_cycles // controller.record_every)

    def run_local(robots, settings, n_cycles):
        """A device's robots, in blocks of ``robot_block`` one after another."""
        n = robots.cycle.shape[0]
        blocks = n // controller.robot_block if n > controller.robot_block and n % controller.robot_block == 0 else 1
        if blocks == 1:
            return run_block(robots, settings, n_cycles)
        split = lambda x: x.reshape(blocks, n // blocks, *x.shape[1:])
        out, rec = jax.lax.map(lambda a: run_block(*a, n_cycles), jax.tree.map(split, (robots, settings)))
        merge = lambda x: x.reshape(n, *x.shape[2:])
        return jax.tree.map(merge, out), jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1).reshape(x.shape[1], n, *x.shape[3:]), rec)

    @functools.cache
    def compiled(n_cycles: int, n_devices: int):
        mesh = jax.sharding.Mesh(np.array(jax.local_devices()[:n_devices]), ("robots",))
        spec = jax.sharding.PartitionSpec
        fn = jax.jit(jax.shard_map(functools.partial(run_local, n_cycles=n_cycles), mesh=mesh,
                                   in_specs=(spec("robots"), spec("robots")),
                                   out_specs=(spec("robots"), spec(None, "robots")), check_vma=False))
        return fn, jax.sharding.NamedSharding(mesh, spec("robots"))

    def run(robots: Robot, settings: Settings, n_cycles: int):
        if n_cycles % controller.record_every:
            raise ValueError(f"n_cycles must be a multiple of record_every={controller.record_every}")
        fn, sharding = compiled(int(n_cycles), sa.device_count_for(robots.cycle.shape[0]))
        return fn(jax.device_put(robots, sharding), jax.device_put(settings, sharding))

    return Online(init=jax.jit(jax.vmap(init)), run=run, step=step, energy=energy, outputs=outputs)
