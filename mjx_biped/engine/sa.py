"""The simulated-annealing engine (Algorithm 2 of the paper), independent of the biped.

It anneals any ``energy(params, task) -> scalar`` over a flat parameter vector.
One epoch runs K proposals; a proposal perturbs ``proposal_size`` uniformly
chosen parameters (1 in the paper; K for the block option) by a step drawn
uniformly from LimitsV, and is accepted by the Metropolis rule at the epoch's
temperature T (``schedule.temperature``).  The engine keeps the best-so-far
parameters and energy of each chain and counts, per epoch, the accepted
proposals, the worse ones, and the worse ones accepted.

Batching is written once, here: state leaves are ``[S, C, ...]`` (settings ×
chains), settings leaves ``[S, ...]``; one compiled program runs them all, in
chunks of epochs (``lax.scan``).  Keys (``engine.keys``): chain key =
fold_in(fold_in(root, s), c), epoch key = fold_in(chain key, epoch), so a chain's result depends neither on
the number of chains nor on the chunk size.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mjx_biped.engine import devices, runner
from mjx_biped.engine.keys import PROBE_TAG
from mjx_biped.engine.keys import chain_keys as chain_keys  # sa.chain_keys, as before engine.keys
from mjx_biped.engine.schedule import Schedule, temperature

Energy = Callable[[jax.Array, Any], jax.Array]


@dataclasses.dataclass(frozen=True)
class Config:
    """Static engine configuration: everything that fixes shapes.

    Attributes:
      n_params: dimension P of the parameter vector.
      k: K, proposals per epoch (paper: 100).
      proposal_size: parameters perturbed by one proposal: 1 (the paper) or
        more (the block proposal; distinct parameters).
      speculative: B, proposals evaluated at once from the same state; the
        first accepted one is taken and the rest of the round discarded
        (speculative moves): an epoch is K / B rounds of B.  B = 1 is the
        sequential chain of the paper; B must divide K.
      adapt_acceptance: a target acceptance share a* of proposals; > 0 adapts
        each chain's proposal scale after every epoch (``adapt_scale``); 0 = off.
    """

    n_params: int
    k: int = 100
    proposal_size: int = 1
    speculative: int = 1
    adapt_acceptance: float = 0.0

    def __post_init__(self):
        if self.n_params < 1 or self.k < 1:
            raise ValueError("n_params and K must be positive")
        if not 1 <= self.proposal_size <= self.n_params:
            raise ValueError(f"proposal_size must be in [1, {self.n_params}], got {self.proposal_size}")
        if self.speculative < 1 or self.k % self.speculative:
            raise ValueError(f"speculative B must be a positive divisor of K = {self.k}, got {self.speculative}")
        if not 0.0 <= self.adapt_acceptance < 1.0:
            raise ValueError(f"adapt_acceptance must be in [0, 1), got {self.adapt_acceptance}")


class Settings(NamedTuple):
    """What a sweep varies: traced arrays, leading axis S when batched.

    Attributes:
      schedule: the temperature schedule (T, DeltaT, TempVar, DeltaEpoch).
      limits_v: ``[2]`` LimitsV, the range of one proposal step (paper: [−0.5, 0.5]).
      target_energy: a chain has converged once its best energy is at most this.
      task: the energy's own parameters, opaque to the engine.
    """

    schedule: Schedule
    limits_v: jax.Array
    target_energy: jax.Array
    task: Any


class ChainState(NamedTuple):
    """State of one chain (leaves ``[S, C, ...]`` when batched).

    Attributes:
      params: ``[P]`` current parameters.
      energy: energy of ``params``.
      best_params: ``[P]`` best parameters seen.
      best_energy: their energy.
      temperature: T of the last epoch run (T(0) before any); a record only:
        each epoch computes its T from the schedule, never from this field.
      epoch: epochs run so far (int32).
      key: the chain's PRNG key (epoch keys are folded from it).
      converged_epoch: first epoch after which ``best_energy <= target_energy``
        held (epochs run, from 1); -1 while not converged; 0 if at init.
      accepted, worse, worse_accepted: cumulative counts of accepted proposals,
        proposals that raised the energy, and those of them accepted.
      t_scale: the factor on the schedule's T for this chain (its rung on a
        replica-exchange ladder, ``mjx_biped.engine.exchange``); 1 (from ``init``)
        runs the chain at the schedule's T.
      v_scale: the factor on LimitsV for this chain's proposal steps; 1 from
        ``init``, adapted by ``adapt_scale`` where ``Config.adapt_acceptance`` > 0.
    """

    params: jax.Array
    energy: jax.Array
    best_params: jax.Array
    best_energy: jax.Array
    temperature: jax.Array
    epoch: jax.Array
    key: jax.Array
    converged_epoch: jax.Array
    accepted: jax.Array
    worse: jax.Array
    worse_accepted: jax.Array
    t_scale: jax.Array
    v_scale: jax.Array


class EpochInfo(NamedTuple):
    """Per-epoch telemetry of one chain, stacked by ``lax.scan``."""

    temperature: jax.Array
    energy: jax.Array
    best_energy: jax.Array
    accepted: jax.Array
    worse: jax.Array
    worse_accepted: jax.Array


class Incremental(NamedTuple):
    """An optional fast path for evaluating proposals (e.g. a rank-1 MLP update).

    ``prepare(params, task) -> (energy, cache)`` runs once at the start of each
    epoch; ``propose(cache, params, idx, step, task) -> (energy, cache)`` gives
    the energy and cache of ``params.at[idx].add(step)``.  The cache lives only
    within an epoch, so checkpoints hold no cache and resuming stays bit-exact.
    """

    prepare: Callable[[jax.Array, Any], tuple[jax.Array, Any]]
    propose: Callable[[Any, jax.Array, jax.Array, jax.Array, Any], tuple[jax.Array, Any]]


def add_at(x: jax.Array, idx: jax.Array, step: jax.Array) -> jax.Array:
    """``x.at[idx].add(step)`` for a vector ``x``; one index (the paper's proposal) as a dynamic update slice.

    The same addition, but no scatter: XLA:CPU can compile a while loop
    without scatters into one function (``devices.LOOP_OPTION``); a scatter
    keeps it op by op.  Batched (``vmap``), a scatter unless loops are compiled
    whole and the batch has at most ``LANES`` lanes (``_add_one``).
    """
    if idx.size != 1:
        return x.at[idx].add(step)
    return _add_one(x, jnp.reshape(idx, (1,)), jnp.reshape(step, (1,)).astype(x.dtype))


LANES = 16  # where loops are compiled whole, batches of at most this many lanes add lane by lane (``_add_one``)


@jax.custom_batching.custom_vmap
def _add_one(x: jax.Array, at: jax.Array, step: jax.Array) -> jax.Array:
    """``x.at[at].add(step)``, ``at`` and ``step`` ``[1]``."""
    return jax.lax.dynamic_update_slice(x, jax.lax.dynamic_slice(x, at, (1,)) + step, at)


@_add_one.def_vmap
def _add_one_batched(size: int, batched: list[bool], x: jax.Array, at: jax.Array, step: jax.Array):
    """``_add_one`` over ``size`` lanes: where XLA compiles loops whole (``devices.compiles_loops_whole``), a dynamic
    update slice per lane (batched, one would be a scatter, which keeps the loop op by op: a group of robots'
    SA epoch); else, or over more than ``LANES`` lanes, one scatter (op by op, one dispatch rather than one per
    lane).  The same additions either way.

    A batch of one is the unbatched call, so that an enclosing ``vmap`` (a
    group of robots around an epoch's vmap of one proposal) batches it again
    here.
    """
    x, at, step = (a if b else jnp.broadcast_to(a, (size, *a.shape)) for a, b in zip((x, at, step), batched))
    if size > LANES or not devices.compiles_loops_whole():
        return x.at[jnp.arange(size), at[:, 0]].add(step[:, 0]), True
    if size == 1:
        return _add_one(x[0], at[0], step[0])[None], True
    for lane in range(size):
        start = (jnp.int32(lane), at[lane, 0].astype(jnp.int32))
        x = jax.lax.dynamic_update_slice(x, jax.lax.dynamic_slice(x, start, (1, 1)) + step[lane, 0], start)
    return x, True


def full_evaluation(energy: Energy) -> Incremental:
    """The plain path: every proposal re-evaluates ``energy`` from scratch."""
    return Incremental(
        prepare=lambda params, task: (energy(params, task), ()),
        propose=lambda cache, params, idx, step, task: (energy(add_at(params, idx, step), task), ()),
    )


class Kernel(NamedTuple):
    """The single-chain kernel: ``init(key, params0, settings)``, ``step(state, settings)``.

    ``probe(state, settings, key, n) -> [n]`` gives E_new − E of ``n`` proposals
    drawn as an epoch draws them, from ``state.params``, none applied (used to
    pick T0 by ``temperature_for_acceptance``).
    """

    init: Callable[[jax.Array, jax.Array, Settings], ChainState]
    step: Callable[[ChainState, Settings], tuple[ChainState, EpochInfo]]
    probe: Callable[[ChainState, Settings, jax.Array, int], jax.Array] | None = None


def metropolis(u: jax.Array, delta: jax.Array, t: jax.Array) -> jax.Array:
    """The Metropolis rule: accept if ``delta <= 0`` or ``u < exp(−delta / T)``.

    Args:
      u: a uniform draw in [0, 1).
      delta: E_new − E_old.
      t: temperature T; T = 0 accepts no worse move (greedy).

    Returns:
      bool; a NaN ``delta`` is rejected.  The paper's Algorithm 2 prints
      ``rand < 1/e^{(f(x) − f(x'))/T}``, which with E_new > E_old exceeds 1 and
      accepts every worse move: a sign typo; this is the standard rule.
    """
    safe_t = jnp.where(t > 0, t, 1.0)
    p = jnp.where(t > 0, jnp.exp(-jnp.maximum(delta, 0.0) / safe_t), 0.0)
    return ~jnp.isnan(delta) & ((delta <= 0) | (u < p))


def init_chain(energy: Energy, key: jax.Array, params0: jax.Array, settings: Settings) -> ChainState:
    """A chain at epoch 0 from ``params0`` (``Kernel.init`` with the energy bound)."""
    e0 = energy(params0, settings.task)
    zero = jnp.int32(0)
    return ChainState(
        params=params0, energy=e0, best_params=params0, best_energy=e0,
        temperature=temperature(zero, settings.schedule), epoch=zero, key=key,
        converged_epoch=jnp.where(e0 <= settings.target_energy, zero, jnp.int32(-1)),
        accepted=zero, worse=zero, worse_accepted=zero, t_scale=jnp.ones((), e0.dtype),
        v_scale=jnp.ones((), e0.dtype),
    )


def draws(config: Config, key: jax.Array, limits_v: jax.Array, k: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``k`` proposals' random numbers, drawn at once: indices, steps ``[k, n]`` from LimitsV, uniforms ``[k]``."""
    key_pick, key_step, key_accept = jax.random.split(key, 3)
    n = config.proposal_size
    if n == 1:
        idx = jax.random.randint(key_pick, (k, 1), 0, config.n_params)
    else:
        pick = lambda kk: jax.random.choice(kk, config.n_params, (n,), replace=False)
        idx = jax.vmap(pick)(jax.random.split(key_pick, k))
    step = jax.random.uniform(key_step, (k, n), minval=limits_v[0], maxval=limits_v[1])
    return idx, step, jax.random.uniform(key_accept, (k,))


ADAPT_GAIN = 2.0  # log-scale change per unit of acceptance error, per epoch
V_SCALE_RANGE = (1e-4, 10.0)  # the adapted factor on LimitsV stays within these


def adapt_scale(v_scale: jax.Array, rate: jax.Array, target: float) -> jax.Array:
    """The next epoch's factor s on LimitsV: ``s · exp(ADAPT_GAIN · (rate − a*))``, clipped to ``V_SCALE_RANGE``.

    Adaptive SA's step control (Corana et al. 1987, multiplicative): an epoch
    that accepts more than a* proposals widens the steps, one that accepts
    fewer narrows them, so the scale settles where the acceptance is a*.
    """
    return jnp.clip(v_scale * jnp.exp(ADAPT_GAIN * (rate - target)), *V_SCALE_RANGE).astype(v_scale.dtype)


def proposal_round(incremental: Incremental, t: jax.Array, task: Any, carry: tuple, draw: tuple) -> tuple:
    """One round of B proposals ``draw = (r, idx [B, n], step [B, n], u [B])`` from the same state (``lax.scan``
    body; ``r`` the round's index).

    All B are evaluated from ``carry``'s parameters (vmapped, the fast path
    where given); the first one accepted by ``metropolis`` is taken and those
    after it are discarded, uncounted: while rejections dominate, exactly the
    sequential chain; B = 1 is the sequential chain.  The best-so-far is kept
    as its energy and the round that reached it (-1: none of this epoch's), not
    as a copy of the parameters (``best_after`` replays the moves).  Returns the
    carry ``(params, E, cache, best_E, best_round)`` and the round's move (its
    indices and steps, 0 where none was taken), accepted, worse, worse accepted
    and proposals counted.
    """
    params, e, cache, best_e, best_round = carry
    r, idx, delta_params, u = draw
    e_new, cache_new = jax.vmap(lambda i, d: incremental.propose(cache, params, i, d, task))(idx, delta_params)
    delta = e_new - e  # [B]
    accept = metropolis(u, delta, t)
    first = jnp.argmax(accept)  # the first accepted; 0 where none is
    taken = accept[first]
    counted = jnp.arange(accept.shape[0]) <= jnp.where(taken, first, accept.shape[0] - 1)
    move = (idx[first], jnp.where(taken, delta_params[first], 0.0))
    params = add_at(params, *move)
    e = jnp.where(taken, e_new[first], e)
    cache = jax.tree.map(lambda new, old: jnp.where(taken, new[first], old), cache_new, cache)
    better = e < best_e
    best_e = jnp.where(better, e, best_e)
    best_round = jnp.where(better, r, best_round)
    worse = delta > 0
    return (params, e, cache, best_e, best_round), (move, taken, jnp.sum(worse & counted), taken & worse[first],
                                                    jnp.sum(counted))


def best_after(params: jax.Array, moves: tuple[jax.Array, jax.Array], best_round: jax.Array) -> jax.Array:
    """The parameters after round ``best_round`` of an epoch that started at ``params``, ``moves`` its rounds'
    ``(idx [R, n], step [R, n])``: the same additions in the same order (the rounds after it add 0, which
    changes no parameter but a −0.0's sign), so the best parameters are those the epoch passed through.

    Replaying once per epoch is what lets ``proposal_round`` keep no copy of the best: a copy of the P
    parameters per proposal was half of an online SA epoch.
    """
    def replay(p, move):
        r, idx, step = move
        return add_at(p, idx, jnp.where(r <= best_round, step, 0.0)), None

    return jax.lax.scan(replay, params, (jnp.arange(moves[0].shape[0]), *moves))[0]


def run_epoch(config: Config, incremental: Incremental, state: ChainState, settings: Settings
              ) -> tuple[ChainState, EpochInfo]:
    """One epoch of one chain: K proposals at the epoch's T in rounds of B (``proposal_round``) (``Kernel.step``)."""
    t = temperature(state.epoch, settings.schedule) * state.t_scale
    b = config.speculative
    rounds = config.k // b
    epoch_draws = draws(config, jax.random.fold_in(state.key, state.epoch), settings.limits_v * state.v_scale, config.k)
    epoch_draws = jax.tree.map(lambda x: x.reshape(rounds, b, *x.shape[1:]), epoch_draws)  # [K / B, B, ...]
    e0, cache0 = incremental.prepare(state.params, settings.task)
    carry = (state.params, e0, cache0, state.best_energy, jnp.full_like(state.epoch, -1))  # like the state (shard_map)
    round_fn = functools.partial(proposal_round, incremental, t, settings.task)
    (params, e, _, best_e, best_round), (moves, acc, worse, worse_acc, counted) = jax.lax.scan(
        round_fn, carry, (jnp.arange(rounds, dtype=jnp.int32), *epoch_draws))
    best_params = jnp.where(best_round >= 0, best_after(state.params, moves, best_round), state.best_params)
    n_acc, n_worse, n_worse_acc, n_counted = (jnp.sum(x, dtype=jnp.int32) for x in (acc, worse, worse_acc, counted))
    v_scale = state.v_scale
    if config.adapt_acceptance > 0:
        v_scale = adapt_scale(v_scale, n_acc / n_counted, config.adapt_acceptance)
    epoch = state.epoch + 1
    newly = (state.converged_epoch < 0) & (best_e <= settings.target_energy)
    new_state = ChainState(
        params=params, energy=e, best_params=best_params, best_energy=best_e,
        temperature=t, epoch=epoch, key=state.key,
        converged_epoch=jnp.where(newly, epoch, state.converged_epoch),
        accepted=state.accepted + n_acc, worse=state.worse + n_worse,
        worse_accepted=state.worse_accepted + n_worse_acc, t_scale=state.t_scale, v_scale=v_scale,
    )
    return new_state, EpochInfo(temperature=t, energy=e, best_energy=best_e, accepted=n_acc, worse=n_worse,
                                worse_accepted=n_worse_acc)


def probe_deltas(config: Config, incremental: Incremental, state: ChainState, settings: Settings, key: jax.Array,
                 n: int) -> jax.Array:
    """E_new − E of ``n`` proposals drawn from ``key`` as an epoch draws them, none applied (``Kernel.probe``)."""
    idx, steps, _ = draws(config, key, settings.limits_v, n)
    e0, cache = incremental.prepare(state.params, settings.task)
    e_new = jax.vmap(lambda i, d: incremental.propose(cache, state.params, i, d, settings.task)[0])(idx, steps)
    return e_new - e0


def make_kernel(config: Config, energy: Energy, incremental: Incremental | None = None) -> Kernel:
    """The SA kernel for one chain (Algorithm 2); batch it with ``make_runner``.

    Args:
      config: static sizes (P, K, proposal size).
      energy: ``energy(params [P], task) -> scalar``, the objective to minimise.
      incremental: a faster way to evaluate one proposal; it must agree with
        ``energy`` (to rounding).  Default: ``full_evaluation(energy)``.
    """
    incremental = full_evaluation(energy) if incremental is None else incremental
    return Kernel(init=functools.partial(init_chain, energy), step=functools.partial(run_epoch, config, incremental),
                  probe=functools.partial(probe_deltas, config, incremental))


def temperature_for_acceptance(deltas, target) -> np.ndarray:
    """T0 per setting such that a share ``target`` of the sampled worse proposals is accepted.

    Solves ``mean over ΔE⁺ of exp(−ΔE⁺ / T) = target`` by bisection on log T,
    over the positive ``deltas`` of each setting (pooled over its chains):
    exact on the sample, unlike ``T = −mean(ΔE⁺) / ln(target)``, which by
    Jensen's inequality accepts more than ``target``.

    Args:
      deltas: ``[S, ...]`` sampled E_new − E (host or device array).
      target: the share in (0, 1), a scalar or ``[S]``.

    Returns:
      ``[S]`` float32 temperatures; 0 for a setting with no worse proposal.
    """
    deltas = np.asarray(deltas, np.float64).reshape(np.shape(deltas)[0], -1)
    target = np.broadcast_to(np.asarray(target, np.float64), deltas.shape[:1])
    if not np.all((target > 0) & (target < 1)):
        raise ValueError(f"the target acceptance must be in (0, 1), got {target}")
    out = np.zeros(len(deltas))
    for s, (d, goal) in enumerate(zip(deltas, target)):
        d = d[np.isfinite(d) & (d > 0)]
        if not d.size:
            continue
        # mean exp(−d/T) rises from 0 to 1 with T; these bounds bracket any goal in (0, 1).
        lo, hi = np.log(d.min()) - np.log(-np.log(goal)) - 1.0, np.log(d.max()) - np.log(-np.log(goal)) + 1.0
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.mean(np.exp(-d / np.exp(mid))) < goal else (lo, mid)
        out[s] = np.exp(0.5 * (lo + hi))
    return out.astype(np.float32)


def acceptance_rate(num, den) -> np.ndarray:
    """``num / den`` elementwise on host counts (e.g. worse_accepted / worse), NaN where ``den`` is 0."""
    num, den = np.asarray(num, float), np.asarray(den, float)
    return np.where(den > 0, num / np.maximum(den, 1), np.nan)


class Runner(NamedTuple):
    """Settings × chains batched, compiled functions.

    ``init(keys [S, C], params0 [S, C, P], settings [S]) -> state [S, C]``;
    ``run(state, settings, n_epochs) -> (state, EpochInfo [n_epochs, S, C])``,
    ``n_epochs`` static (one compilation per chunk length and device count);
    ``probe(state, settings, n) -> [S, C, n]``: E_new − E of ``n`` proposals per
    chain from its current parameters, none applied (``Kernel.probe``), drawn
    from fold_in(chain key, PROBE_TAG).
    """

    init: Callable[..., ChainState]
    run: Callable[..., tuple[ChainState, EpochInfo]]
    probe: Callable[..., jax.Array] | None = None


def _batched(fn):
    """``fn(x [S, C], y [S, C], settings [S])``: chains share their setting."""
    return jax.vmap(jax.vmap(fn, in_axes=(0, 0, None)), in_axes=(0, 0, 0))


def make_runner(kernel: Kernel, chain_block: int = 32) -> Runner:
    """Batches a kernel over settings × chains and compiles it.

    The chain axis is sharded over the local devices and a device runs its
    chains in blocks of ``chain_block`` (``runner.make_batch``); neither the
    device count nor the blocking changes a chain's result.
    """
    batched_step = jax.vmap(jax.vmap(kernel.step, in_axes=(0, None)), in_axes=(0, 0))

    def run_block(state, settings, n_epochs):
        return jax.lax.scan(lambda s, _: batched_step(s, settings), state, None, length=n_epochs)

    batch = runner.make_batch(run_block, axis=1, block=chain_block)

    def run(state: ChainState, settings: Settings, n_epochs: int):
        return batch.run(state, settings, n_epochs)

    @functools.partial(jax.jit, static_argnums=2)
    def probe(state: ChainState, settings: Settings, n: int) -> jax.Array:
        one = lambda st, se: kernel.probe(st, se, jax.random.fold_in(st.key, PROBE_TAG), n)
        return jax.vmap(jax.vmap(one, in_axes=(0, None)), in_axes=(0, 0))(state, settings)

    return Runner(init=jax.jit(_batched(kernel.init)), run=run, probe=None if kernel.probe is None else probe)


def descend(f: Callable[[jax.Array], jax.Array], params: jax.Array, steps: int,
            opt: optax.GradientTransformationExtraArgs, line_search: bool = False) -> tuple[jax.Array, jax.Array]:
    """``steps`` steps of the optax optimiser ``opt`` on ``f`` from ``params``: the lowest point seen and its
    value (``steps`` + 1 points with the last; a NaN is never the lowest).

    ``line_search``: ``opt`` is L-BFGS with its line search (``optax.lbfgs``), whose state holds the value
    and gradient at the next point, so no step evaluates ``f`` twice there.
    """
    value_and_grad = (optax.value_and_grad_from_state(f) if line_search
                      else lambda p, state: jax.value_and_grad(f)(p))

    def step(carry, _):
        p, state, best_p, best_e = carry
        e, g = value_and_grad(p, state=state)
        better = e < best_e  # a NaN energy is never better
        updates, state = opt.update(g, state, p, value=e, grad=g, value_fn=f)
        return (optax.apply_updates(p, updates), state, jnp.where(better, p, best_p),
                jnp.where(better, e, best_e)), None

    (p, _, best_p, best_e), _ = jax.lax.scan(step, (params, opt.init(params), params, jnp.inf), None, length=steps)
    e = f(p)
    return jnp.where(e < best_e, p, best_p), jnp.minimum(best_e, jnp.where(jnp.isnan(e), jnp.inf, e))


def make_polish(energy: Energy, steps: int, learning_rate: float, lbfgs_steps: int = 0
                ) -> Callable[[ChainState, Settings], ChainState]:
    """Local polishing of every chain's best (the idea of ``scipy.optimize.dual_annealing``): SA finds the
    basin, a local method (optax) descends it.

    Returns ``polish(state [S, C], settings [S]) -> state``, compiled: from each chain's ``best_params``,
    ``steps`` Adam steps at ``learning_rate`` (``steps`` + 1 gradient evaluations with the last point's),
    then, from the lowest point they saw, ``lbfgs_steps`` L-BFGS steps with optax's zoom line search (a
    step evaluates the energy and its gradient until the line search's conditions hold; 0: none).  Where
    the lowest energy seen is below ``best_energy``, the chain moves there (current and best parameters)
    and a chain newly at or below the target energy converges at its current epoch.
    """
    adam = optax.adam(learning_rate)

    def descend_chain(params, task):
        f = lambda p: energy(p, task)
        params, e = descend(f, params, steps, adam)
        if not lbfgs_steps:
            return params, e
        polished, e_lbfgs = descend(f, params, lbfgs_steps, optax.lbfgs(), line_search=True)
        return jnp.where(e_lbfgs < e, polished, params), jnp.minimum(e, e_lbfgs)

    def polish_chain(state: ChainState, settings: Settings) -> ChainState:
        params, e = descend_chain(state.best_params, settings.task)
        better = e < state.best_energy
        pick = lambda new, old: jnp.where(better, new, old)
        newly = (state.converged_epoch < 0) & (pick(e, state.best_energy) <= settings.target_energy)
        return state._replace(params=pick(params, state.params), energy=pick(e, state.energy),
                              best_params=pick(params, state.best_params), best_energy=pick(e, state.best_energy),
                              converged_epoch=jnp.where(newly, state.epoch, state.converged_epoch))

    return jax.jit(jax.vmap(jax.vmap(polish_chain, in_axes=(0, None)), in_axes=(0, 0)))
