"""The online environment (Algorithms 3-5 in physics): ``init`` / ``step`` over a robot's state, as in Playground.

One control cycle of one robot (``Env.step``: ``sense``, ``learn``, ``act``):

1. observe (``observe.Observer``) and judge the state the last physics step
   left (``task.support``: the fall rule);
2. Algorithm 3: learn the current target once (``task.learn``); store the pair
   (Algorithm 4, ``task.push``);
3. Algorithm 5 moves the support ankles' offsets (``task.ankle_rule``, single
   support only); every set-point ramps toward its goal by at most Δc
   (``task.ramp``); the target advances to the next posture (never past the
   last) once learned and reached: the paper's staircase, each step ramped;
4. one physics step (``physics.py``: MJX or native MuJoCo, position actuators
   at the set-points), and the verdict (``task.verdict``).

A robot that is no longer running is frozen: its state never changes again, and
nothing of it reaches the other robots of the batch.  A batch's cycle
(``Env.batch_step``; ``Env.batch_cycle`` also gives Algorithm 3's results, or
replays given ones) is ``Env.step`` of each robot, 1 and 3-4 ``vmap``-ped and
2 run for the robots whose target is pending only (``learn_pending``); ``make``
batches the robots with the engine's one batch runner (``runner.make_batch``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco

from mjx_biped.engine import runner, sa
from mjx_biped.engine.keys import NET_INIT_TAG
from mjx_biped.robot import kinematics, model
from mjx_biped.tasks.online import physics, task
from mjx_biped.tasks.online.observe import N_INPUTS, Observation, Observer
from mjx_biped.tasks.online.task import Buffer, Controller, Settings, Verdict


class Robot(NamedTuple):
    """State of one robot: physics, networks, set-points, verdict."""

    data: Any  # the backend's physics state: physics.MjxData or physics.NativeData
    chain: sa.ChainState  # the eight networks' parameters, as one SA chain
    command: jax.Array  # [16] joint set-points (actuator targets)
    balance: jax.Array  # [2] Algorithm 5 offsets of the support foot's ankles (pitch, roll)
    accepted: jax.Array  # [8] last accepted network outputs
    target: jax.Array  # index of the current target posture
    learned: jax.Array  # the current target has been learned (its outputs accepted)
    error: jax.Array  # error of the accepted outputs when they were learned (Algorithm 3)
    cycle: jax.Array  # control cycles run
    status: jax.Array  # a task.Verdict
    finished: jax.Array  # cycle at which it stopped running (-1 while running)
    outside: jax.Array  # consecutive cycles with the COM outside the support
    unsupported: jax.Array  # consecutive cycles with the left foot unloaded
    settled: jax.Array  # consecutive cycles at the final posture
    waiting: jax.Array  # consecutive cycles the current target has stayed unlearned
    longest_wait: jax.Array  # the most cycles any of its targets took to learn (or has waited so far)
    worst_excursion: jax.Array  # max over single-support cycles of max(|x|,|y|) − 0.085 (m)
    buffer: Buffer


class Record(NamedTuple):
    """One trajectory sample of one robot (every ``record_every`` cycles).

    ``joints``, ``root`` and ``restart`` are the physics state after the sample's cycle; ``com``, ``cop`` and
    ``loads`` come from the sensors, which MuJoCo and MJX evaluate before a step integrates: one physics step
    (4 ms) older.
    """

    cycle: jax.Array
    com: jax.Array  # [2] ground COM in the left sole frame
    cop: jax.Array  # [2] centre of pressure of the 8 sensors, left sole frame
    loads: jax.Array  # [2] left and right foot loads, shares of the body weight
    output: jax.Array  # [8] accepted network outputs
    target: jax.Array  # [8] the networks' targets
    joints: jax.Array  # [16] joint positions
    root: jax.Array  # [7] free-joint position and quaternion (with ``joints``, the whole qpos)
    command: jax.Array  # [16] set-points (the controls of the physics step that ended at this sample)
    restart: jax.Array  # the physics state after this cycle, exactly (``physics.Physics.restart``)
    error: jax.Array
    status: jax.Array
    target_index: jax.Array


class Sensed(NamedTuple):
    """What a cycle reads before Algorithm 3 runs (``Env.sense``)."""

    obs: Observation
    single: jax.Array  # on the left foot alone
    fall: task.Support  # the fall rule's counts after this cycle
    worst: jax.Array  # the robot's worst_excursion after this cycle
    task: task.Task  # the energy's data for the current target
    pending: jax.Array  # running, its current target not learned: Algorithm 3 anneals


class Learned(NamedTuple):
    """What Algorithm 3 gives a cycle (``Env.learn``)."""

    chain: sa.ChainState
    learned_now: jax.Array  # the current target was learned in this cycle
    output: jax.Array  # [8] the networks' outputs on the cycle's inputs (used only where learned_now)


class Given(NamedTuple):
    """Algorithm 3's results of one cycle as a recording keeps them, to be given back (``Env.batch_cycle``)."""

    learned_now: jax.Array
    output: jax.Array
    energy: jax.Array  # the chain's energy after the cycle

    @classmethod
    def of(cls, learned: Learned) -> Given:
        return cls(learned_now=learned.learned_now, output=learned.output, energy=learned.chain.energy)


def learn_pending(learn: Callable[..., Learned], group: int, chains: sa.ChainState, pending: jax.Array,
                  tasks: task.Task, settings: Settings) -> Learned:
    """``vmap(learn)(chains, pending, tasks, settings)`` over a batch ``[R]``, run for the pending robots only.

    The pending robots are gathered into as many full groups of ``group``
    lanes as they fill, each run as a vmapped ``learn`` that waits only for
    its own slowest lane, and the rest one by one, unbatched (a vmap of one
    would select over the whole carry after every epoch); a robot that is not
    pending costs nothing (the plain vmap runs every lane until the batch's
    slowest is done).  A robot's arithmetic is the plain vmap's: its ``chain``
    and ``learned_now`` are the same to the bit (tested for groups of 1 and
    4; ``Controller.sa_group``), and ``output`` is zero where it is not
    pending (where ``learned_now`` is false).
    """
    r = pending.shape[0]
    g = min(group, r)
    n = jnp.sum(pending, dtype=jnp.int32)
    order = jnp.nonzero(pending, size=r, fill_value=r)[0]  # the pending robots' indices first (every slice below)
    start = Learned(chain=chains, learned_now=jnp.zeros(r, bool), output=jnp.zeros((r, len(task.NET_JOINTS)),
                                                                                   jnp.float32))
    lone = lambda *a: jax.tree.map(lambda x: x[None], learn(*jax.tree.map(lambda x: x[0], a)))

    def lanes_of(size: int, lanes_learn: Callable[..., Learned]) -> Callable[[jax.Array, Learned], Learned]:
        def run(at, out: Learned) -> Learned:
            lanes = jax.lax.dynamic_slice(order, (at,), (size,))
            take = lambda tree: jax.tree.map(lambda x: x.at[lanes].get(mode="clip"), tree)
            # A group's robots are not yet written in ``out``: its chains gathered from there, updated in place.
            new = lanes_learn(take(out.chain), lanes < r, take(tasks), take(settings))
            return jax.tree.map(lambda a, b: a.at[lanes].set(b, mode="drop"), out, new)
        return run

    full, out = 0, start
    if g > 1:
        full, grouped = n // g, lanes_of(g, jax.vmap(learn))
        out = jax.lax.fori_loop(0, full, lambda i, o: grouped(i * g, o), out)
    return jax.lax.fori_loop(full * g, n, lanes_of(1, lone), out)


@dataclasses.dataclass(frozen=True, eq=False)
class Env:
    """One robot's environment: the model, resolved once, and the networks' SA kernel.

    Attributes:
      controller: the static configuration.
      physics: the backend (``controller.physics``), perturbed per robot.
      observer: reads an ``Observation``.
      com: kinematic COM, left foot support (``kinematics.make_com``).
      lean: ``[2, 2]`` ``task.lean_directions``.
      energy: ``task.energy`` of these networks and this ``com``: ``energy(params, task)``.
      kernel: the SA kernel over ``energy``.
      root_z0: the root's starting height (m).
      nu: the number of actuators.
    """

    controller: Controller
    physics: physics.Physics
    observer: Observer
    com: task.Com
    lean: jax.Array
    energy: sa.Energy
    kernel: sa.Kernel
    root_z0: float
    nu: int

    @classmethod
    def of(cls, controller: Controller, m: mujoco.MjModel) -> Env:
        com = kinematics.make_com(m, "left")
        energy = functools.partial(task.energy, controller.mlp, com)
        return cls(controller=controller, physics=physics.make(controller.physics, m),
                   observer=Observer.of(m), com=com, lean=jnp.asarray(task.lean_directions(m)), energy=energy,
                   kernel=sa.make_kernel(sa.Config(n_params=controller.n_params, k=controller.k), energy,
                                         task.incremental(controller.mlp, com)),
                   root_z0=float(m.qpos0[2]), nu=m.nu)

    def observe(self, data, settings: Settings) -> Observation:
        """The ``Observation`` of the physics state ``data`` of a robot with these ``settings``."""
        return self.observer(self.physics.gravity(settings.perturbation), *self.physics.sensed(data))

    def ctrl(self, command: jax.Array) -> jax.Array:
        """The actuators' controls ``[nu]``: the set-points ``command [16]`` on their actuators."""
        return jnp.zeros(self.nu, jnp.float32).at[self.observer.biped.actuator_ids].set(command)

    def outputs(self, params: jax.Array, x: jax.Array) -> jax.Array:
        return task.outputs(self.controller.mlp, params, x)

    def task_for(self, robot: Robot, obs: Observation, single: jax.Array, settings: Settings) -> task.Task:
        """The energy's data for the robot's current target."""
        target = settings.motion[robot.target]
        return task.task_for(self.observer.inputs(obs, target), target, robot.balance, obs, single,
                             self.observer.biped.moving_dof, self.com, settings.sa.task)

    def init(self, key: jax.Array, settings: Settings, data=None) -> Robot:
        """A robot at rest at the model's initial pose, its networks drawn from LimitsW; ``data``: its physics
        state there (``physics.init``'s, or ``Physics.initial``'s row; default: ``physics.init``)."""
        d = self.physics.init(settings.perturbation) if data is None else data
        c = self.controller
        command = jnp.zeros(len(model.JOINT_NAMES), jnp.float32)
        zero = jnp.int32(0)
        robot = Robot(
            data=d, chain=None, command=command, balance=jnp.zeros(2, jnp.float32),
            accepted=command[task.NET_JOINT], target=zero,
            learned=jnp.bool_(False), error=jnp.float32(jnp.inf), cycle=zero, status=jnp.int32(Verdict.RUNNING),
            finished=jnp.int32(-1), outside=zero, unsupported=zero, settled=zero, waiting=zero, longest_wait=zero,
            worst_excursion=jnp.float32(-model.SUPPORT_HALF_SIZE),
            buffer=Buffer(x=jnp.zeros((c.buffer_size, N_INPUTS), jnp.float32),
                          y=jnp.zeros((c.buffer_size, len(task.NET_JOINTS)), jnp.float32), count=zero))
        obs = self.observe(d, settings)
        t = self.task_for(robot, obs, self.observer.single_support(obs, c.min_support_load), settings)
        keys = jax.random.split(jax.random.fold_in(key, NET_INIT_TAG), len(task.NET_JOINTS))
        params0 = jax.vmap(lambda k: c.mlp.init(k, settings.sa.task.limits_w))(keys).reshape(-1)
        return robot._replace(chain=self.kernel.init(key, params0, settings.sa._replace(task=t)))

    def sense(self, robot: Robot, settings: Settings) -> Sensed:
        """The module docstring's 1: what the cycle reads before Algorithm 3 runs."""
        c = self.controller
        obs = self.observe(robot.data, settings)
        single = self.observer.single_support(obs, c.min_support_load)
        fall = task.support(obs, ~single, robot.outside, robot.unsupported, c, self.observer.weight, self.root_z0)
        worst = jnp.where(single, jnp.maximum(robot.worst_excursion, kinematics.excursion(obs.com)),
                          robot.worst_excursion)
        # A robot with a verdict anneals no more (its result would be thrown away by the freeze in ``act``).
        pending = ~robot.learned & (robot.status == Verdict.RUNNING)
        return Sensed(obs=obs, single=single, fall=fall, worst=worst, task=self.task_for(robot, obs, single, settings),
                      pending=pending)

    def learn(self, chain: sa.ChainState, pending: jax.Array, t: task.Task, settings: Settings) -> Learned:
        """The module docstring's 2, Algorithm 3: ``task.learn`` where ``pending``; ``output`` is the networks'
        outputs after it (the accepted ones where ``learned_now``)."""
        chain, learned_now = task.learn(self.kernel.step, self.energy, chain, ~pending, t, settings)
        return Learned(chain=chain, learned_now=learned_now, output=self.outputs(chain.params, t.x))

    def act(self, robot: Robot, sensed: Sensed, learned: Learned, settings: Settings) -> Robot:
        """The module docstring's 2 (Algorithm 4) to 4, after Algorithm 3 gave ``learned``."""
        c, obs, t, learned_now = self.controller, sensed.obs, sensed.task, learned.learned_now
        running = robot.status == Verdict.RUNNING
        right_loaded = ~sensed.single
        accepted = jnp.where(learned_now, learned.output, robot.accepted)
        is_learned = robot.learned | learned_now
        dc = settings.delta_c
        buffer = task.push(robot.buffer, t.x, learned.output, running & learned_now)
        # Algorithm 5 moves the support ankles' offsets; every set-point ramps by at most Δc.
        balance = robot.balance + jnp.where(right_loaded, 0.0, task.ankle_rule(
            obs.sensors[:4], self.lean, settings.ankle_gain * dc, settings.ankle_deadband,
            c.min_support_load * self.observer.weight))
        goal = task.goal(settings.motion[robot.target][self.observer.biped.moving_dof], accepted, balance)
        command = task.ramp(robot.command, goal, dc)
        reached = is_learned & task.reached(goal, command)
        advance = reached & (robot.target < settings.motion.shape[0] - 1)
        # Physics.
        d, finite = self.physics.step(robot.data, self.ctrl(command), settings.perturbation, running)
        settled = jnp.where(reached & ~advance, robot.settled + 1, 0)  # at the last target
        waited = jnp.where(sensed.pending, robot.waiting + 1, 0)  # this cycle included
        waiting = jnp.where(learned_now, 0, waited)
        status = task.verdict(finite, sensed.fall.fell, settled, c.settle, waiting, settings.stall_cycles)
        cycle = robot.cycle + 1
        chain = learned.chain
        new = Robot(
            data=d,
            chain=chain, command=command, balance=balance, accepted=accepted,
            target=robot.target + advance.astype(jnp.int32), learned=is_learned & ~advance,
            error=jnp.where(learned_now, chain.energy, robot.error), cycle=cycle, status=status,
            finished=jnp.where(status != Verdict.RUNNING, cycle, -1), outside=sensed.fall.outside,
            unsupported=sensed.fall.unsupported, settled=settled, waiting=waiting,
            longest_wait=jnp.maximum(robot.longest_wait, waited), worst_excursion=sensed.worst, buffer=None)
        # Freeze a robot that no longer runs.  The buffer (written above only while running) and the chain
        # (Algorithm 3 changes it only where pending, so while running) are left out of the select, which
        # would copy them every cycle.
        frozen = jax.tree.map(lambda a, b_: jnp.where(running, a, b_), new._replace(chain=None),
                              robot._replace(chain=None, buffer=None))
        return frozen._replace(chain=chain, buffer=buffer)

    def step(self, robot: Robot, settings: Settings) -> Robot:
        """One control cycle of one robot (the module docstring's 1-4)."""
        sensed = self.sense(robot, settings)
        return self.act(robot, sensed, self.learn(robot.chain, sensed.pending, sensed.task, settings), settings)

    def batch_step(self, robots: Robot, settings: Settings) -> Robot:
        """One control cycle of a batch ``[R]``: ``step`` of each robot, Algorithm 3 over the pending ones only
        (``learn_pending``)."""
        return self.batch_cycle(robots, settings)[0]

    def batch_cycle(self, robots: Robot, settings: Settings, given: Given | None = None) -> tuple[Robot, Learned]:
        """``batch_step`` and Algorithm 3's results ``Learned [R]``; with ``given`` (``Given [R]``, e.g. what a
        recorded cycle gave: ``benchmarks/mjx_parts.py``) those results are taken, not annealed (the chains keep
        their parameters)."""
        sensed = jax.vmap(self.sense)(robots, settings)
        learned = (learn_pending(self.learn, self.controller.sa_group, robots.chain, sensed.pending, sensed.task,
                                 settings) if given is None else
                   Learned(chain=robots.chain._replace(energy=given.energy), learned_now=given.learned_now,
                           output=given.output))
        return jax.vmap(self.act)(robots, sensed, learned, settings), learned

    def record(self, robot: Robot, settings: Settings) -> Record:
        """The trajectory sample of ``robot``."""
        obs = self.observe(robot.data, settings)
        return Record(cycle=robot.cycle, com=obs.com, cop=obs.cop, loads=obs.loads / self.observer.weight,
                      output=robot.accepted, target=settings.motion[robot.target][task.NET_SLOT],
                      joints=obs.joints, root=self.physics.sensed(robot.data)[1][:7], command=robot.command,
                      restart=self.physics.restart(robot.data),
                      error=robot.error, status=robot.status, target_index=robot.target)


class Online(NamedTuple):
    """The compiled pieces: ``init(keys [R], settings [R]) -> Robot [R]`` (settings this process can read:
    natively, the initial states are made on the host); ``shapes(keys, settings)``: the shapes ``init`` gives,
    with nothing allocated or compiled (the trace that ``init``'s call reuses);
    ``run(robots, settings, n_cycles) -> (robots, Record [n/record_every, R])``; ``prepare(robots, settings,
    n_cycles)`` compiles ``run``'s program for these shapes ahead (``runner.Batch.prepare``)."""

    init: Callable[..., Robot]
    shapes: Callable[..., Robot]
    run: Callable[..., tuple[Robot, Record]]
    prepare: Callable[..., None]
    step: Callable[[Robot, Settings], Robot]  # one cycle of one robot
    energy: Callable[[jax.Array, task.Task], jax.Array]
    outputs: Callable[[jax.Array, jax.Array], jax.Array]  # (params [P], x [..., 44]) -> [..., 8]


def mjx_max_devices(robots: int, block: int) -> int | None:
    """The devices an MJX batch of ``robots`` in blocks of ``block`` may be sharded over (None: all).

    MJX on several CPU devices hangs once a device runs more than one block
    (256 robots on 2): the batched Cholesky of its Newton solver (LAPACK) waits
    for batch tasks on XLA's CPU pool, which the devices fill (README,
    "Online"); such batches run on one device.
    """
    crowded = jax.default_backend() == "cpu" and robots > block * len(jax.local_devices()) > block
    return 1 if crowded else None


@functools.cache
def make(controller: Controller, m: mujoco.MjModel | None = None) -> Online:
    """Builds (once per controller) the online loop over robots; the motion comes with the ``Settings``.

    The robots (and their settings) are sharded over the local devices; with
    MJX a device runs them in blocks of ``controller.robot_block`` (on a CPU, a
    batch of more than one block per device on one device), natively a device's
    share is one custom call per cycle (``physics.py``; one host call per chunk of
    robots where the custom call could not be built).
    """
    env = Env.of(controller, model.load() if m is None else m)
    batched_step, batched_record = env.batch_step, jax.vmap(env.record)

    def run_block(robots, settings, n_cycles):
        """``n_cycles`` of a block in windows of ``record_every``, each recorded; the windows after every robot
        has its verdict are not run (MJX would step the frozen robots): their records are the last."""
        n = n_cycles // controller.record_every

        def inner(r, _):
            return batched_step(r, settings), None

        def window(carry):
            k, r, records = carry
            r = jax.lax.scan(inner, r, None, length=controller.record_every)[0]
            return k + 1, r, jax.tree.map(lambda a, x: a.at[k].set(x), records, batched_record(r, settings))

        running = lambda carry: (carry[0] < n) & jnp.any(carry[1].status == Verdict.RUNNING)
        empty = jax.tree.map(lambda x: jnp.zeros((n, *x.shape), x.dtype),
                             jax.eval_shape(batched_record, robots, settings))
        k, robots, records = jax.lax.while_loop(running, window, (jnp.int32(0), robots, empty))
        last = batched_record(robots, settings)
        skipped = jnp.arange(n) >= k
        return robots, jax.tree.map(lambda a, x: jnp.where(skipped.reshape(-1, *[1] * x.ndim), x, a), records, last)

    mjx = env.physics.name == "mjx"
    block = controller.robot_block if mjx else None
    batch = runner.make_batch(run_block, axis=0, inputs_axis=0, block=block, check_vma=False)
    one = runner.make_batch(run_block, axis=0, inputs_axis=0, block=block, max_devices=1, check_vma=False)
    crowded = lambda n: mjx and mjx_max_devices(n, block) == 1

    def run(robots: Robot, settings: Settings, n_cycles: int):
        if n_cycles % controller.record_every:
            raise ValueError(f"n_cycles must be a multiple of record_every={controller.record_every}")
        return (one if crowded(robots.cycle.shape[0]) else batch).run(robots, settings, n_cycles)

    def prepare(robots: Robot, settings: Settings, n_cycles: int) -> None:
        (one if crowded(robots.cycle.shape[0]) else batch).prepare(robots, settings, n_cycles)

    # The physics' initial states come in from outside the program where they are made on the host
    # (``Physics.initial``): a program without callbacks is one the persistent compilation cache keeps.
    init_program, initial = jax.jit(jax.vmap(env.init)), env.physics.initial

    def init(keys: jax.Array, settings: Settings) -> Robot:
        return init_program(keys, settings, None if initial is None else initial(settings.perturbation))

    def shapes(keys: jax.Array, settings: Settings) -> Robot:
        data = None if initial is None else jax.eval_shape(jax.vmap(env.physics.init), settings.perturbation)
        return jax.eval_shape(init_program, keys, settings, data)

    return Online(init=init, shapes=shapes, run=run, prepare=prepare, step=env.step, energy=env.energy,
                  outputs=env.outputs)
