"""The offline task of the paper's Section 4.1 (Algorithms 1 and 2).

Inputs: 50 postures in which the right hip roll opens from 0 to π/2, every other
joint at 0.  A 20 → 20 MLP must output postures that stay close to its inputs
(``error_equal``) while keeping the COM inside the left foot's support square
(``error_cm``).  The energy annealed is Eq. 3,
``error = α·error_equal + β·error_cm`` (α = 0.75, β = 0.25).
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
    """

    hidden: tuple[int, ...] = (20,)
    n_postures: int = 50
    joint: str = "right_hip_roll"
    final_angle: float = float(np.pi / 2)
    support: str = "left"

    @property
    def mlp(self) -> MLP:
        n = len(model.DOF_NAMES)
        return MLP((n, *self.hidden, n))

    def postures(self) -> np.ndarray:
        """The inputs ``[m, 20]``: ``joint`` from 0 to ``final_angle``, all else 0."""
        x = np.zeros((self.n_postures, len(model.DOF_NAMES)), np.float32)
        x[:, model.DOF_NAMES.index(self.joint)] = np.linspace(0.0, self.final_angle, self.n_postures)
        return x


class Weights(NamedTuple):
    """The traced parameters of the energy (Eq. 3) and of the init.

    Attributes:
      alpha: α, weight of error_equal (paper: 0.75).
      beta: β, weight of error_cm (paper: 0.25).
      limits_w: ``[2]`` LimitsW, the initial weight range (paper: [−2, 2]).
    """

    alpha: jax.Array
    beta: jax.Array
    limits_w: jax.Array


def make_weights(alpha=0.75, beta=0.25, limits_w=(-2.0, 2.0)) -> Weights:
    return Weights(alpha=jnp.float32(alpha), beta=jnp.float32(beta), limits_w=jnp.asarray(limits_w, jnp.float32))


def error_equal(y: jax.Array, out: jax.Array) -> jax.Array:
    """Algorithm 1 as the paper writes it: ``sqrt(Σ_i Σ_j (y_ij − out_ij)²) / (m·n)``.

    Note the square root of the whole sum divided by m·n (not an RMS): that is
    the paper's form, kept so the energies are comparable with its figures.
    """
    m, n = y.shape[-2:]
    return jnp.sqrt(jnp.sum((y - out) ** 2, axis=(-2, -1))) / (m * n)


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


class Problem(NamedTuple):
    """The task's functions, all pure and jittable.

    Attributes:
      energy: ``energy(theta [P], w: Weights) -> scalar``, Eq. 3.
      report: ``report(theta, w) -> Report``.
      incremental: the rank-1 fast path for one-parameter proposals
        (``sa.Incremental``), or None where the network has more than one
        hidden layer.
    """

    energy: Callable[[jax.Array, Weights], jax.Array]
    report: Callable[[jax.Array, Weights], Report]
    incremental: sa.Incremental | None


def make(task: Task, m: mujoco.MjModel | None = None) -> Problem:
    """Builds the task's ``Problem`` (energy, report, incremental path)."""
    mlp = task.mlp
    com = kinematics.make_com(model.load() if m is None else m, task.support)
    x = jnp.asarray(task.postures())

    def terms(out, w: Weights):
        c = com(out)[..., :2]
        e_eq, e_cm = error_equal(x, out), error_cm(c)
        return w.alpha * e_eq + w.beta * e_cm, e_eq, e_cm, c

    def energy(theta, w: Weights):
        return terms(mlp.apply(theta, x), w)[0]

    def report(theta, w: Weights) -> Report:
        e, e_eq, e_cm, c = terms(mlp.apply(theta, x), w)
        exc = kinematics.excursion(c)
        return Report(energy=e, error_equal=e_eq, error_cm=e_cm, stable_share=jnp.mean(exc <= 0.0),
                      max_excursion=jnp.max(exc))

    def prepare(theta, w: Weights):
        acts = mlp.activations(theta, x)
        return terms(acts.out, w)[0], acts

    def propose(acts, theta, idx, step, w: Weights):
        acts = mlp.perturb(acts, theta, x, idx, step)
        return terms(acts.out, w)[0], acts

    incremental = sa.Incremental(prepare=prepare, propose=propose) if len(mlp.sizes) == 3 else None
    return Problem(energy=energy, report=report, incremental=incremental)
