"""The offline task of the paper's Section 4.1 (Algorithms 1 and 2).

Inputs: 50 postures in which the right hip roll opens from 0 to π/2, every other
joint at 0.  A 20 → 20 MLP must output postures that stay close to its inputs
(``error_equal``) while keeping the COM inside the left foot's support square
(``error_cm``).  The energy annealed is Eq. 3,
``error = α·error_equal + β·error_cm`` (α = 0.75, β = 0.25).

Beyond the paper, the ``feasible`` energy adds to Eq. 3 a posture error per
joint (RMS, rad) and penalties for floor penetration, joint-range excess and
COM excursion beyond the support square (``Penalties``), and every report says which output postures a robot could
take (``FEASIBLE_DEPTH``).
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


@dataclasses.dataclass(frozen=True)
class Task:
    """Static description of the offline task.

    Attributes:
      hidden: hidden-layer widths (paper: one of 20).
      n_postures: m, examples in the leg-raise (paper: 50).
      joint: the DOF that opens (paper: right hip roll).
      final_angle: where it ends (paper: π/2).
      support: the supporting foot.
      energy: ``"paper"`` (Eq. 3) or ``"feasible"`` (Eq. 3 plus ``Penalties``).
    """

    hidden: tuple[int, ...] = (20,)
    n_postures: int = 50
    joint: str = "right_hip_roll"
    final_angle: float = float(np.pi / 2)
    support: str = "left"
    energy: str = "paper"

    @property
    def mlp(self) -> MLP:
        n = len(model.DOF_NAMES)
        return MLP((n, *self.hidden, n))

    def postures(self) -> np.ndarray:
        """The inputs ``[m, 20]``: ``joint`` from 0 to ``final_angle``, all else 0."""
        x = np.zeros((self.n_postures, len(model.DOF_NAMES)), np.float32)
        x[:, model.DOF_NAMES.index(self.joint)] = np.linspace(0.0, self.final_angle, self.n_postures)
        return x


ENERGIES = ("paper", "feasible")
FEASIBLE_DEPTH = 0.005  # m: a feasible posture puts no geom more than this below the support sole's plane


class Penalties(NamedTuple):
    """The traced weights the ``feasible`` energy adds to Eq. 3.

    Attributes:
      posture: per rad of RMS posture error over the m·n outputs.
      floor: per m of the deepest geom point below the support sole's plane (mean over postures).
      joint_range: per rad of joint-range excess, summed over the joints (mean over postures).
      support: per m of COM excursion beyond the support square (mean over postures; 0 inside).
    """

    posture: jax.Array
    floor: jax.Array
    joint_range: jax.Array
    support: jax.Array


class Weights(NamedTuple):
    """The traced parameters of the energy (Eq. 3) and of the init.

    Attributes:
      alpha: α, weight of error_equal (paper: 0.75).
      beta: β, weight of error_cm (paper: 0.25).
      limits_w: ``[2]`` LimitsW, the initial weight range (paper: [−2, 2]).
      penalty: the ``feasible`` energy's ``Penalties``; None (no leaves) for the paper's.
    """

    alpha: jax.Array
    beta: jax.Array
    limits_w: jax.Array
    penalty: Penalties | None = None


def make_weights(alpha=0.75, beta=0.25, limits_w=(-2.0, 2.0), penalty: tuple[float, ...] | None = None
                 ) -> Weights:
    """``Weights`` as float32 arrays; ``penalty`` = (posture, floor, joint_range, support) weights for the
    feasible energy."""
    return Weights(alpha=jnp.float32(alpha), beta=jnp.float32(beta), limits_w=jnp.asarray(limits_w, jnp.float32),
                   penalty=None if penalty is None else Penalties(*(jnp.float32(x) for x in penalty)))


def error_equal(y: jax.Array, out: jax.Array) -> jax.Array:
    """Algorithm 1 as the paper writes it: ``sqrt(Σ_i Σ_j (y_ij − out_ij)²) / (m·n)``.

    Note the square root of the whole sum divided by m·n (not an RMS): that is
    the paper's form, kept so the energies are comparable with its figures.
    """
    m, n = y.shape[-2:]
    return jnp.sqrt(jnp.sum((y - out) ** 2, axis=(-2, -1))) / (m * n)


def posture_rms(y: jax.Array, out: jax.Array) -> jax.Array:
    """RMS posture error per joint over the m postures and n DOF (rad): ``error_equal · sqrt(m·n)``."""
    return jnp.sqrt(jnp.mean((y - out) ** 2, axis=(-2, -1)))


def error_cm(com_xy: jax.Array) -> jax.Array:
    """Mean ground-plane distance ``sqrt(x² + y²)`` of the COM from the sole centre."""
    return jnp.mean(jnp.sqrt(jnp.sum(com_xy[..., :2] ** 2, axis=-1)), axis=-1)


def cost_model(ep: int, n: int, m: int, p: int) -> int:
    """The paper's Eq. 2 cost model ``T_e(ep, n, m, p) = ep·(4·m·n·p + 2·m)`` (operations).

    Our reading of the symbols: ``ep`` full evaluations of the error, ``n``
    network inputs (= outputs), ``m`` examples, ``p`` hidden neurons; then
    ``4·m·n·p`` is the multiply-adds of one forward pass of n → p → n over m
    examples, twice, and ``2·m`` the error.  The rank-1 path does less work
    per proposal than this model counts.
    """
    return ep * (4 * m * n * p + 2 * m)


class Report(NamedTuple):
    """What a parameter vector achieves on the task (leading axes as given)."""

    energy: jax.Array
    error_equal: jax.Array
    error_cm: jax.Array
    stable_share: jax.Array  # share of the m output postures with the COM inside
    max_excursion: jax.Array  # max over postures of max(|x|,|y|) − 0.085 (m)
    feasible_share: jax.Array  # share with the COM inside, no geom > FEASIBLE_DEPTH under the floor, within ranges
    min_clearance: jax.Array  # lowest geom point over all postures above the support sole's plane (m)
    max_range_excess: jax.Array  # largest excess of one joint beyond its MJCF range over all postures (rad)
    posture_rms: jax.Array  # RMS posture error per joint (rad)


class Problem(NamedTuple):
    """The task's functions, all pure and jittable.

    Attributes:
      energy: ``energy(theta [P], w: Weights) -> scalar``, Eq. 3.
      report: ``report(theta, w) -> Report``.
      incremental: the rank-1 fast path for one-parameter proposals
        (``sa.Incremental``), or None where the network has more than one
        hidden layer.
      of_outputs: ``of_outputs(out [m, n], w) -> scalar``, the same energy of
        output postures given directly (no network): its minimum over free
        outputs bounds every controller's energy from below.
    """

    energy: Callable[[jax.Array, Weights], jax.Array]
    report: Callable[[jax.Array, Weights], Report]
    incremental: sa.Incremental | None
    of_outputs: Callable[[jax.Array, Weights], jax.Array]


def make(task: Task, m: mujoco.MjModel | None = None) -> Problem:
    """Builds the task's ``Problem`` (energy, report, incremental path).

    The paper's energy runs the COM alone; the feasible one (and every report)
    the COM and the geoms' lowest points from the same pass of the specialised FK.
    """
    if task.energy not in ENERGIES:
        raise ValueError(f"energy must be one of {ENERGIES}, got {task.energy!r}")
    mlp = task.mlp
    m = model.load() if m is None else m
    com = kinematics.make_com(m, task.support)
    geometry = kinematics.make_geometry(m, task.support)
    low, high = kinematics.joint_ranges(m)
    x = jnp.asarray(task.postures())

    def paper(out, w: Weights):
        """Eq. 3."""
        return w.alpha * error_equal(x, out) + w.beta * error_cm(com(out)[..., :2])

    def feasible(out, w: Weights):
        """Eq. 3 + posture RMS + floor depth + joint-range excess + COM excursion, weighted by ``w.penalty``."""
        c, lowest = geometry(out)
        e_eq, e_cm = error_equal(x, out), error_cm(c[..., :2])
        p = w.penalty
        depth = jnp.mean(jnp.maximum(-jnp.min(lowest, axis=-1), 0.0), axis=-1)
        excess = jnp.mean(jnp.sum(kinematics.range_excess(out, low, high), axis=-1), axis=-1)
        outside = jnp.mean(jnp.maximum(kinematics.excursion(c), 0.0), axis=-1)
        return (w.alpha * e_eq + w.beta * e_cm + p.posture * posture_rms(x, out) + p.floor * depth
                + p.joint_range * excess + p.support * outside)

    e_of = paper if task.energy == "paper" else feasible

    def energy(theta, w: Weights):
        return e_of(mlp.apply(theta, x), w)

    def report(theta, w: Weights) -> Report:
        out = mlp.apply(theta, x)
        c, lowest = geometry(out)
        e_eq, e_cm = error_equal(x, out), error_cm(c[..., :2])
        exc = kinematics.excursion(c)
        excess = jnp.max(kinematics.range_excess(out, low, high), axis=-1)
        ok = (exc <= 0.0) & (jnp.min(lowest, axis=-1) >= -FEASIBLE_DEPTH) & (excess <= 0.0)
        return Report(energy=e_of(out, w), error_equal=e_eq, error_cm=e_cm, stable_share=jnp.mean(exc <= 0.0),
                      max_excursion=jnp.max(exc), feasible_share=jnp.mean(ok), min_clearance=jnp.min(lowest),
                      max_range_excess=jnp.max(excess), posture_rms=posture_rms(x, out))

    def prepare(theta, w: Weights):
        acts = mlp.activations(theta, x)
        return e_of(acts.out, w), acts

    def propose(acts, theta, idx, step, w: Weights):
        acts = mlp.perturb(acts, theta, x, idx, step)
        return e_of(acts.out, w), acts

    incremental = sa.Incremental(prepare=prepare, propose=propose) if len(mlp.sizes) == 3 else None
    return Problem(energy=energy, report=report, incremental=incremental, of_outputs=e_of)
