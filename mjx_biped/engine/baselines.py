"""Baseline optimisers on the engine's objective, counted in energy evaluations.

Each baseline is an ``Optimiser``: per chain, ``init(key, params0, hyper)`` and
``step(state, hyper) -> (state, best_energy)``, with ``evaluations`` energy
evaluations per step, so that every method is compared at the same number of
evaluations of the same ``energy(params, task)`` (the offline task's Eq. 3,
``offline.make(task).energy``):

- ``annealing``: our SA engine itself (one step = one epoch of K proposals; the
  greedy baseline, T = 0, is the same engine with another ``sa.Settings``);
- ``adam``: gradient descent with Adam (optax) on the same energy, which is
  differentiable (the kinematics' polynomial sin/cos included); one step = one
  ``value_and_grad``, counted as one evaluation;
- ``evosax_algorithm``: evosax's ``SimulatedAnnealing`` and ``CMA_ES`` (the
  optional extra ``[evosax]``; ``evosax_missing`` says why it cannot be used);
  one step = one generation of ``population_size`` evaluations.

``make_runner`` batches any of them over chains with the engine's one batch
runner (``runner.make_batch``: the chain axis sharded over the local devices), and
``run_budget`` runs a budget of evaluations and returns the best energy
against the evaluations spent.  Hyperparameters are traced arguments
(``hyper``), so one compiled program serves every value.
"""

from __future__ import annotations

import importlib.metadata
import math
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjx_biped.engine import sa
from mjx_biped.engine.runner import make_batch

# The evosax release this module is written against (its API changed a lot across versions).
EVOSAX_VERSION = "0.3.2"


class Optimiser(NamedTuple):
    """One chain of a baseline.

    Attributes:
      name: what tables call it.
      evaluations: energy evaluations per ``step``.
      init: ``init(key, params0 [P], hyper) -> state``.
      step: ``step(state, hyper) -> (state, best energy so far)``.
    """

    name: str
    evaluations: int
    init: Callable[[jax.Array, jax.Array, Any], Any]
    step: Callable[[Any, Any], tuple[Any, jax.Array]]


class Trace(NamedTuple):
    """Best energy so far against energy evaluations per chain.

    Attributes:
      evaluations: ``[N]`` evaluations spent per chain after each step.
      best_energy: ``[N, C]``.
      seconds: wall time of each ``run`` call, compiles included.
    """

    evaluations: np.ndarray
    best_energy: np.ndarray
    seconds: list[float]


def annealing(kernel: sa.Kernel, config: sa.Config, name: str = "SA engine") -> Optimiser:
    """Our SA engine as an ``Optimiser``; ``hyper`` is one setting's ``sa.Settings`` (no settings axis)."""
    def step(state, settings):
        state, info = kernel.step(state, settings)
        return state, info.best_energy

    return Optimiser(name=name, evaluations=config.k, init=kernel.init, step=step)


class AdamHyper(NamedTuple):
    """Adam's traced hyperparameters and the energy's parameters."""

    learning_rate: jax.Array
    task: Any


class AdamState(NamedTuple):
    params: jax.Array
    moments: optax.OptState
    best_energy: jax.Array


def adam(energy: sa.Energy, name: str = "Adam") -> Optimiser:
    """Adam on ``energy``: ``theta ← theta − lr · adam(∇E)``; best = the lowest energy evaluated.

    ``hyper`` is an ``AdamHyper``.  Gradients go through the whole energy (MLP,
    kinematics with polynomial sin/cos, error terms); ``run_budget``'s caller can
    check they are finite with ``gradient_is_finite``.
    """
    moments = optax.scale_by_adam()

    def init(key, params0, hyper: AdamHyper):
        del key  # deterministic given params0
        return AdamState(params=params0, moments=moments.init(params0), best_energy=jnp.asarray(jnp.inf, params0.dtype))

    def step(state: AdamState, hyper: AdamHyper):
        e, g = jax.value_and_grad(energy)(state.params, hyper.task)
        direction, m = moments.update(g, state.moments)
        best = jnp.minimum(state.best_energy, jnp.where(jnp.isnan(e), jnp.inf, e))
        return AdamState(params=state.params - hyper.learning_rate * direction, moments=m, best_energy=best), best

    return Optimiser(name=name, evaluations=1, init=init, step=step)


def gradient_is_finite(energy: sa.Energy, params: jax.Array, task: Any) -> bool:
    """Whether ``∇ energy`` is finite at every row of ``params [C, P]``."""
    g = jax.jit(jax.vmap(jax.grad(energy), (0, None)))(params, task)
    return bool(jnp.all(jnp.isfinite(g)))


def evosax_missing() -> str | None:
    """None if evosax can be used here, else a one-line reason (not installed, other version, jax clash)."""
    try:
        version = importlib.metadata.version("evosax")
    except importlib.metadata.PackageNotFoundError:
        return "evosax is not installed (pip install -e '.[evosax]')"
    if version != EVOSAX_VERSION:
        return f"evosax {version} is installed; mjx_biped.baselines is written against evosax {EVOSAX_VERSION}"
    from packaging.requirements import Requirement

    have = importlib.metadata.version("jax")
    for dist in ("evosax", "flax"):
        try:
            requires = importlib.metadata.requires(dist) or []
        except importlib.metadata.PackageNotFoundError:
            return f"{dist} is not installed (pip install -e '.[evosax]')"
        for text in requires:
            req = Requirement(text)
            if req.name == "jax" and req.marker is None and not req.specifier.contains(have, prereleases=True):
                return f"{dist} requires jax{req.specifier}, but jax {have} is installed"
    try:
        import evosax.algorithms  # noqa: F401
    except Exception as err:  # an import that fails for any reason means: skip, and say why
        return f"evosax does not import: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
    return None


class EvosaxHyper(NamedTuple):
    """evosax's own params (a flax struct) and the energy's parameters."""

    params: Any
    task: Any


class EvosaxState(NamedTuple):
    inner: Any  # the evosax algorithm's state
    key: jax.Array


def evosax_algorithm(name: str, energy: sa.Energy, n_params: int, population_size: int,
                     **options) -> tuple[Optimiser, Any]:
    """evosax's ``name`` (e.g. ``"SimulatedAnnealing"``, ``"CMA_ES"``) as an ``Optimiser``.

    Args:
      name: a class of ``evosax.algorithms``.
      energy: minimised (evosax minimises fitness).
      n_params: P.
      population_size: evaluations per generation.
      options: passed to the class (e.g. ``std_schedule``).

    Returns:
      ``(optimiser, default_params)``: build ``EvosaxHyper(default_params.replace(...), task)``.
      The initial mean is ``params0``; generation keys are fold_in(chain key, generation).
    """
    reason = evosax_missing()
    if reason:
        raise ImportError(reason)
    import evosax.algorithms

    es = getattr(evosax.algorithms, name)(population_size=population_size, solution=jnp.zeros(n_params), **options)

    def init(key, params0, hyper: EvosaxHyper):
        inner = es.init(jax.random.fold_in(key, 0), params0, hyper.params)
        # Strongly typed leaves: a weakly typed init would recompile on the second call.
        inner = jax.tree.map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), inner)
        return EvosaxState(inner=inner, key=key)

    def step(state: EvosaxState, hyper: EvosaxHyper):
        key = jax.random.fold_in(state.key, state.inner.generation_counter + 1)
        key_ask, key_tell = jax.random.split(key)
        population, inner = es.ask(key_ask, state.inner, hyper.params)
        fitness = jax.vmap(energy, (0, None))(population, hyper.task)
        inner, _ = es.tell(key_tell, population, fitness, inner, hyper.params)
        return EvosaxState(inner=inner, key=state.key), inner.best_fitness

    return Optimiser(name=f"evosax {name}", evaluations=population_size, init=init, step=step), es.default_params


class Runner(NamedTuple):
    """An optimiser batched over chains: ``init(keys [C], params0 [C, P], hyper)``,
    ``run(state, hyper, n_steps) -> (state, best_energy [n_steps, C])`` (``n_steps`` static)."""

    init: Callable[..., Any]
    run: Callable[..., tuple[Any, jax.Array]]


def make_runner(opt: Optimiser, max_devices: int | None = None) -> Runner:
    """Batches ``opt`` over chains, the chain axis sharded over the local devices (``make_batch``).

    ``max_devices`` caps the devices used (evosax's CMA_ES, whose generation
    holds an eigendecomposition, hung here on 2 virtual CPU devices; on 1 it runs).
    """
    batched = jax.vmap(opt.step, in_axes=(0, None))

    def run_block(state, hyper, n_steps):
        return jax.lax.scan(lambda s, _: batched(s, hyper), state, None, length=n_steps)

    # check_vma off: a baseline may return a leaf that no chain changes (evosax's constant std), which
    # is the same on every device; nothing here communicates across devices.
    batch = make_batch(run_block, max_devices=max_devices, check_vma=False)

    def run(state, hyper, n_steps: int):
        return batch.run(state, hyper, n_steps)

    return Runner(init=jax.jit(jax.vmap(opt.init, in_axes=(0, 0, None))), run=run)


def run_budget(opt: Optimiser, hyper: Any, keys: jax.Array, params0: jax.Array, budget: int,
               steps_per_call: int | None = None, runner: Runner | None = None) -> Trace:
    """Runs ``opt`` from ``params0 [C, P]`` until each chain has spent ``budget`` evaluations (rounded up to a step).

    Args:
      opt: the optimiser.
      hyper: its hyperparameters (and the energy's parameters).
      keys: ``[C]`` chain keys.
      params0: ``[C, P]`` initial parameters (the same for every method compared).
      budget: energy evaluations per chain.
      steps_per_call: steps per compiled call (default: all of them in one).
      runner: a ``make_runner(opt)`` to reuse its compilations.
    """
    runner = make_runner(opt) if runner is None else runner
    n_steps = math.ceil(budget / opt.evaluations)
    per_call = n_steps if steps_per_call is None else steps_per_call
    state = runner.init(keys, params0, hyper)
    best, seconds, done = [], [], 0
    while done < n_steps:
        n = min(per_call, n_steps - done)
        t = time.perf_counter()
        state, b = jax.block_until_ready(runner.run(state, hyper, n))
        seconds.append(time.perf_counter() - t)
        best.append(np.asarray(b))
        done += n
    return Trace(evaluations=opt.evaluations * np.arange(1, n_steps + 1), best_energy=np.concatenate(best),
                 seconds=seconds)


def best_at(trace: Trace, evaluations: int) -> np.ndarray:
    """``[C]`` best energy after ``evaluations`` evaluations (the last step within them; NaN before the first)."""
    i = np.searchsorted(trace.evaluations, evaluations, side="right") - 1
    return trace.best_energy[i] if i >= 0 else np.full(trace.best_energy.shape[1], np.nan)
