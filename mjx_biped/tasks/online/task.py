"""The online task's rules (Algorithms 3, 4, 5) as pure functions, and the verdicts.

- Algorithm 3: eight joint networks (right hip pitch, right hip roll, left hip
  pitch, left hip roll, left knee, right knee, left arm, right arm), each a
  44 → H → 1 tanh MLP on the shared inputs (``observe``).  Each network's
  error is ``α·|target − output| + β·cm`` (cm: distance of the COM of the
  *commanded* posture — the target with the network joints replaced by their
  outputs — from the left sole's centre, by ``kinematics`` for the nominal
  robot with the support foot flat; in single support anchored to the
  measurement: the measured ground COM plus the change the kinematics predicts
  from the present joint positions to the commanded posture.  Without the
  anchor the kinematic cm of the raised leg grows past what Δe allows — robots
  stood balanced but stopped learning at targets 15–24 of 50).  The energy
  annealed is the largest of the eight errors.  A target is learned once, when
  it becomes current: while the error is above Δe, the networks are annealed
  by ``sa.make_kernel``'s step (all eight networks are one parameter vector; a
  proposal changes one weight), at most ``max_epochs`` SA epochs per cycle
  (``learn``).  Every joint moves toward its set-point by at most Δc per cycle
  (``ramp``).
- Algorithm 4: the pair (input, accepted output) of every learned target, whose
  error is ≤ Δe, is kept in a ring buffer of fixed size per robot (``Buffer``).
- Algorithm 5 (``ankle_rule``): in single support, the ankle joints of the
  support (left) foot are nudged by ``ankle_gain``·Δc so as to move the foot's
  centre of pressure toward its centre (the four sensors equal).  In double
  support every ankle follows the reference: there the rule feeds back
  positively (an ankle torque tilts its own foot, which shifts the load further
  the same way) and the two feet fight; robots fell within 250 cycles with the
  ankles driven to 0.2–0.5 rad.  A full-Δc nudge pumps the lightly damped sway
  of the body on its ankle (period ≈ 0.9 s) until it tips; 0.1·Δc does not.

Verdicts (``Verdict``): a robot *falls* if its root drops more than
``height_drop`` below the start, or for more than ``grace`` consecutive cycles
the left foot carries less than ``min_support_load`` of the body weight or the
COM lies outside the support polygon (the left sole's square, or the box around
both soles while the right foot is loaded).  It *completes* once the last
target is learned and every set-point has reached its accepted output, and it
then stands for ``settle`` cycles.  A robot whose physics goes non-finite is
*diverged*.  With ``Settings.stall_cycles`` > 0, a robot whose current target
stays unlearned that many cycles (its set-points held while Algorithm 3
anneals) has *stalled*: the paper anneals until the error is under Δe, however
long that takes, so 0 (never) is the paper's rule.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_biped.engine import sa
from mjx_biped.engine.mlp import MLP
from mjx_biped.robot import kinematics, model
from mjx_biped.robot.perturbation import Perturbation
from mjx_biped.tasks.offline import objective
from mjx_biped.tasks.online.observe import N_INPUTS, Observation
from mjx_biped.tasks.online.verdict import Verdict

NET_JOINTS = ("right_hip_pitch", "right_hip_roll", "left_hip_pitch", "left_hip_roll",
              "left_knee", "right_knee", "left_shoulder_roll", "right_shoulder_roll")
SUPPORT_ANKLES = ("left_ankle_pitch", "left_ankle_roll")  # Algorithm 5 drives these
NET_SLOT = np.array([model.DOF_NAMES.index(n) for n in NET_JOINTS])  # in the 20-vector
NET_JOINT = np.array([model.JOINT_NAMES.index(n) for n in NET_JOINTS])  # among the 16 joints
IS_NET_SLOT = np.isin(np.arange(len(model.DOF_NAMES)), NET_SLOT)  # [20]
NET_OF_SLOT = np.zeros(len(model.DOF_NAMES), int)  # [20]: the network driving each slot (0 where none)
NET_OF_SLOT[NET_SLOT] = np.arange(len(NET_JOINTS))
ANKLE_SLOT = np.array([model.DOF_NAMES.index(n) for n in SUPPORT_ANKLES])
ANKLE_JOINT = np.array([model.JOINT_NAMES.index(n) for n in SUPPORT_ANKLES])


@dataclasses.dataclass(frozen=True)
class Controller:
    """Static configuration of the online loop (shapes, loop bounds, verdict thresholds).

    Attributes:
      physics: the physics backend, ``mjx`` or ``native`` (``physics.py``).
      hidden: hidden widths of each joint network (44 → hidden → 1).
      k: K, proposals per SA epoch.
      record_every: cycles between two trajectory samples.
      robot_block: a device runs its robots in blocks of this many (MJX; on a CPU,
        ``env.make`` runs more than one block per device on one device: two hang).
      sa_group: Algorithm 3 runs the robots that anneal in a cycle in full
        vmapped groups of this many lanes, the rest one by one
        (``env.learn_pending``).  1 is as fast where few anneal at once (a
        single run); 8 in a sweep's 192 lanes (the envelope: 11 min 2 s
        against 11 min 47 s with 1).  The bits are those of 1: op by op
        (tested for 4), and with the online CLIs' ``devices.LOOP_OPTION``,
        where a group of at most ``sa.LANES`` is compiled whole as a robot
        alone is (the default job and the envelope: the same files).
      buffer_size: Algorithm 4 pairs kept per robot (a ring).
      height_drop: a root this far (m) below its start has fallen.
      min_support_load: share of the body weight below which the left foot has lost contact.
      grace: cycles the support may be lost or the COM outside before a fall.
      settle: cycles a robot stands at the final posture before it has completed.
    """

    physics: str = "mjx"
    hidden: tuple[int, ...] = (20,)
    k: int = 100
    record_every: int = 25
    robot_block: int = 64
    sa_group: int = 1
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
      stall_cycles: cycles a target may stay unlearned before the robot has
        stalled (a verdict); 0: never.
      perturbation: floor tilt and added mass.
      motion: ``[N, 20]`` the target postures (``motion.py``); N is a static shape.
    """

    sa: sa.Settings
    delta_c: jax.Array
    max_epochs: jax.Array
    ankle_gain: jax.Array
    ankle_deadband: jax.Array
    stall_cycles: jax.Array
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


Com = Callable[[jax.Array], jax.Array]  # kinematics.make_com: posture [20] -> COM [3], left sole frame


def outputs(mlp: MLP, params: jax.Array, x: jax.Array) -> jax.Array:
    """The eight networks' outputs ``[..., 8]`` for inputs ``x [..., 44]``; ``params [P]`` holds all eight."""
    return _apply_nets(mlp, params.reshape(len(NET_JOINTS), mlp.n_params), x)


def _apply_nets(mlp: MLP, nets: jax.Array, x: jax.Array) -> jax.Array:
    """Networks ``nets [k, n]`` on inputs ``x [..., 44]``: ``[..., k]``.

    With one hidden layer the sums run input by input as elementwise adds, so a
    network's output rounds the same whatever k is (a dot's reduction order
    depends on its shape).
    """
    if len(mlp.sizes) != 3:
        return jax.vmap(mlp.apply, in_axes=(0, None), out_axes=-1)(nets, x)[..., 0, :]
    return _output(mlp, nets, jnp.tanh(_hidden(mlp, nets, x)))


def _hidden(mlp: MLP, nets: jax.Array, x: jax.Array) -> jax.Array:
    """The hidden pre-activations ``z [..., k, H]`` of one-hidden-layer networks ``nets [k, n]``."""
    n_in, hid, _ = mlp.sizes
    w1 = nets[:, :n_in * hid].reshape(nets.shape[0], n_in, hid)
    z = nets[:, n_in * hid:(n_in + 1) * hid]  # b1 [k, H]
    for i in range(n_in):
        z = z + x[..., i, None, None] * w1[:, i]  # [..., k, H]
    return z


def _output(mlp: MLP, nets: jax.Array, h: jax.Array) -> jax.Array:
    """The outputs ``[..., k]`` of the hidden activations ``h = tanh(z) [..., k, H]``."""
    at = (mlp.sizes[0] + 1) * mlp.sizes[1]
    out = nets[:, at + mlp.sizes[1]]  # b2 [k]
    for j in range(mlp.sizes[1]):
        out = out + h[..., j] * nets[:, at + j]
    return out


def energy(mlp: MLP, com: Com, params: jax.Array, task: Task) -> jax.Array:
    """Algorithm 3's error, the largest over the networks: ``α·max|target − output| + β·cm``."""
    return error_of(com, outputs(mlp, params, task.x), task)


def error_of(com: Com, out: jax.Array, task: Task) -> jax.Array:
    """``energy`` from the eight networks' outputs ``out [8]``."""
    posture = jnp.where(IS_NET_SLOT, out[NET_OF_SLOT], task.target)  # target.at[NET_SLOT].set(out), no scatter
    cm = jnp.sqrt(jnp.sum((com(posture)[:2] + task.com_offset) ** 2))
    w = task.weights
    return w.alpha * jnp.max(jnp.abs(task.target[NET_SLOT] - out)) + w.beta * cm


def incremental(mlp: MLP, com: Com) -> sa.Incremental | None:
    """``energy`` for one-weight proposals (``sa.Incremental``) as a rank-1 update of one network, in O(1).

    The cache is the eight networks' hidden pre-activations ``z [8, H]``,
    second-layer weights ``W2 [8, H]`` and outputs ``[8]`` at the epoch's start
    (``prepare``, computed as ``outputs`` computes them) and after each accepted
    proposal.  A proposal moves one weight of network ``idx // n``: a
    first-layer weight W1[i, j] or bias b1[j] moves ``z_j`` by ``x_i·step`` (or
    ``step``) and the output by ``W2[j]·(tanh(z_j') − tanh(z_j))``; a
    second-layer weight W2[j] or the bias b2 moves the output by
    ``step·tanh(z_j)`` (or ``step``).  This is ``MLP.perturb``'s update, by indexing
    rather than its one-hot dots (which suit the offline chains, vmapped op by
    op): on one network in an epoch compiled whole, calling ``MLP.perturb``
    gave the same parameters but took ~1.4x as long per epoch.  Exact
    up to rounding: within an epoch the carried energy drifts from ``energy``
    of the parameters by a few ulp per accepted move, and each epoch starts
    again from ``prepare``.  A proposal reads the cache alone, never the
    parameters, so that the epoch's loop updates them in place.  None (every
    proposal evaluates ``energy``) for deeper networks.
    """
    if len(mlp.sizes) != 3:
        return None
    n_in, hid, _ = mlp.sizes
    n, n_w1, n_l1 = mlp.n_params, n_in * hid, (n_in + 1) * hid
    nets = len(NET_JOINTS)
    Cache = tuple[jax.Array, jax.Array, jax.Array]

    def prepare(params: jax.Array, task: Task) -> tuple[jax.Array, Cache]:
        w = params.reshape(nets, n)
        z = _hidden(mlp, w, task.x)
        out = _output(mlp, w, jnp.tanh(z))
        return error_of(com, out, task), (z, w[:, n_l1:n_l1 + hid], out)

    def propose(cache: Cache, params: jax.Array, idx: jax.Array, step: jax.Array, task: Task):
        z, w2, out = cache
        i, step = jnp.reshape(idx, ()), jnp.reshape(step, ())
        net, at = i // n, i % n
        first = at < n_l1  # W1 or b1: a hidden unit moves
        j = jnp.where(first, at % hid, jnp.minimum(at - n_l1, hid - 1))  # b2: any unit (its W2 is not moved)
        x_i = jnp.where(at < n_w1, task.x[jnp.minimum(at // hid, n_in - 1)], 1.0)
        z_j, w2_j = z[net, j], w2[net, j]
        h_j = jnp.tanh(z_j)
        dz = jnp.where(first, x_i * step, 0.0)
        d_out = jnp.where(first, w2_j * (jnp.tanh(z_j + dz) - h_j), step * jnp.where(at == n - 1, 1.0, h_j))
        unit = (jnp.arange(nets) == net)[:, None] & (jnp.arange(hid) == j)
        z = jnp.where(unit, z + dz, z)
        w2 = jnp.where(unit & ~first & (at < n - 1), w2 + step, w2)
        out = jnp.where(jnp.arange(nets) == net, out + d_out, out)
        return error_of(com, out, task), (z, w2, out)

    return sa.Incremental(prepare=prepare, propose=propose)


def task_for(x: jax.Array, target: jax.Array, balance: jax.Array, obs: Observation, single: jax.Array,
             moving: np.ndarray, com: Com, weights: objective.Weights) -> Task:
    """The energy's data: inputs ``x``, the target ``[20]`` with the ankles' ``balance``, the cm anchor.

    ``single``: on the left foot alone (then cm is anchored to the measured COM);
    ``moving``: ``[16]`` slots of the moving joints in the 20-vector.
    """
    present = jnp.zeros(len(model.DOF_NAMES), jnp.float32).at[moving].set(obs.joints)
    offset = jnp.where(single, obs.com - com(present)[:2], 0.0)
    # The commanded posture's support ankles carry Algorithm 5's offsets.
    commanded = target.at[ANKLE_SLOT].add(balance)
    return Task(x=x, target=commanded, com_offset=offset, weights=weights)


def learn(step: Callable, energy_fn: sa.Energy, chain: sa.ChainState, learned: jax.Array, task: Task,
          settings: Settings) -> tuple[sa.ChainState, jax.Array]:
    """Algorithm 3's inner loop for a target not yet learned: anneal until the error is ≤ Δe or the cap.

    Args:
      step: the SA kernel's step (``sa.Kernel.step``) over ``energy_fn``.
      energy_fn: ``energy(params, task)``.
      chain: the networks as one SA chain.
      learned: whether the current target is learned already (then nothing runs).

    Returns:
      ``(chain, learned_now)``: at most ``max_epochs`` epochs later; ``learned_now``
      if the target was learned in this cycle (its outputs, the best parameters, accepted).
    """
    delta_e = settings.sa.target_energy
    pending = ~learned
    s_cycle = settings.sa._replace(task=task)
    e = energy_fn(chain.params, task)
    start = chain._replace(energy=e, best_params=chain.params, best_energy=e)

    def cond(c):
        ch, n = c
        return pending & (ch.best_energy > delta_e) & (n < settings.max_epochs)

    new, _ = jax.lax.while_loop(cond, lambda c: (step(c[0], s_cycle)[0], c[1] + 1), (start, jnp.int32(0)))
    # With max_epochs = 0 (driving fixed networks) the outputs are taken as they are.
    learned_now = pending & ((new.best_energy <= delta_e) | (settings.max_epochs == 0))
    params = jnp.where(learned_now, new.best_params, new.params)
    # A chain not pending is left as it was: its parameters without a select (the loop did not move them), which
    # would keep the old ones alive past the update and copy a batch of chains updated in place.
    kept = jax.tree.map(lambda a, b: jnp.where(pending, a, b), new._replace(params=None, energy=jnp.where(
        learned_now, new.best_energy, new.energy)), chain._replace(params=None))
    return kept._replace(params=params), learned_now


def push(buffer: Buffer, x: jax.Array, y: jax.Array, on: jax.Array) -> Buffer:
    """Algorithm 4: writes the pair ``(x, y)`` at the ring's position if ``on``.

    As a ``dynamic_update_slice`` of the row: batched, ``.at[slot].set`` (a
    scatter) cost 3 µs per robot-step more at 192 robots (20.0 against 16.7,
    the loop without SA), for the same values.
    """
    slot = buffer.count % buffer.x.shape[0]

    def write(rows: jax.Array, row: jax.Array) -> jax.Array:
        old = jax.lax.dynamic_slice_in_dim(rows, slot, 1)[0]
        return jax.lax.dynamic_update_slice_in_dim(rows, jnp.where(on, row, old)[None], slot, 0)

    return Buffer(x=write(buffer.x, x), y=write(buffer.y, y), count=buffer.count + on)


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


def goal(posture: jax.Array, accepted: jax.Array, balance: jax.Array) -> jax.Array:
    """``[16]`` set-points sought: the target ``posture [16]``, the networks' accepted outputs, the ankles' offsets."""
    return posture.at[NET_JOINT].set(accepted).at[ANKLE_JOINT].add(balance)


def ramp(command: jax.Array, goal: jax.Array, delta_c: jax.Array) -> jax.Array:
    """Every set-point moves toward its goal by at most Δc."""
    return command + jnp.clip(goal - command, -delta_c, delta_c)


def reached(goal: jax.Array, command: jax.Array) -> jax.Array:
    """The set-points are at the goal (the support ankles, which keep balancing, aside)."""
    return jnp.max(jnp.abs(goal - command).at[ANKLE_JOINT].set(0.0)) <= 1e-6


class Support(NamedTuple):
    """The fall rule's counts after one cycle (Verdicts)."""

    fell: jax.Array
    outside: jax.Array  # consecutive cycles with the COM outside the support
    unsupported: jax.Array  # consecutive cycles with the left foot unloaded


def support(obs: Observation, right_loaded: jax.Array, outside: jax.Array, unsupported: jax.Array,
            controller: Controller, weight: float, root_z0: float) -> Support:
    """The fall rule on the state the last physics step left.

    Args:
      obs: the observation.
      right_loaded: the right foot is loaded (the support is the box around both soles).
      outside, unsupported: the counts so far.
      weight: the robot's weight (N).
      root_z0: the root's starting height (m).
    """
    h = model.SUPPORT_HALF_SIZE
    lo = jnp.where(right_loaded, jnp.minimum(-h, obs.right_sole - h), -h)
    hi = jnp.where(right_loaded, jnp.maximum(h, obs.right_sole + h), h)
    n_outside = jnp.where(jnp.any((obs.com < lo) | (obs.com > hi)), outside + 1, 0)
    n_unsupported = jnp.where(obs.loads[0] < controller.min_support_load * weight, unsupported + 1, 0)
    fell = ((obs.root_height < root_z0 - controller.height_drop) | (n_outside > controller.grace)
            | (n_unsupported > controller.grace))
    return Support(fell=fell, outside=n_outside, unsupported=n_unsupported)


def verdict(finite: jax.Array, fell: jax.Array, settled: jax.Array, settle: int, waiting: jax.Array,
            stall_cycles: jax.Array) -> jax.Array:
    """The status after a cycle: diverged (non-finite physics), fell, completed (settled), stalled (the
    current target unlearned for ``stall_cycles`` > 0 cycles), else running."""
    stalled = (stall_cycles > 0) & (waiting >= stall_cycles)
    return jnp.select([~finite, fell, settled >= settle, stalled],
                      [Verdict.DIVERGED, Verdict.FELL, Verdict.COMPLETED, Verdict.STALLED],
                      Verdict.RUNNING).astype(jnp.int32)
