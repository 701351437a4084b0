"""Offline SA training runs (Algorithm 2 on the Section 4.1 task) in a run directory.

A run directory holds ``config.json`` (the ``RunConfig``), ``checkpoints/``
(orbax, the whole engine state at chunk boundaries), ``metrics.csv`` (one row
per epoch and chain) and, at the end, ``summary.csv`` (one row per chain) and
``curves.png`` (energy, temperature and acceptance by epoch).
Epochs run in compiled chunks; between chunks the progress bar is updated and
checkpoints are written.  Neither the chunk size nor a stop-and-resume changes
the result: a resumed run ends bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from typing import Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.engine import exchange, sa
from mjx_biped.tasks.offline import objective
from mjx_biped.viz import plots
from mjx_biped.runs import loop, rundir
from mjx_biped.runs.checkpoint import Checkpoints, CheckpointError
from mjx_biped.engine.mlp import MLP
from mjx_biped.runs.rundir import ConfigError, JsonConfig
from mjx_biped.engine.schedule import make_schedule


@dataclasses.dataclass(frozen=True)
class RunConfig(JsonConfig):
    """Everything that defines an offline run.  Paper values are the defaults.

    Attributes:
      chains: independent annealing chains.
      epochs: epochs to run in total.
      seed: root PRNG seed.
      t0: T, the initial temperature (paper: 1000).
      delta_t: DeltaT, the cooling factor (paper: 0.85).
      temp_var: TempVar, epochs between coolings (paper: 5).
      delta_epoch: DeltaEpoch, epochs between reheats (paper: 100; 0 = never).
      t_reheat: temperature restored by a reheat (None: T0).
      limits_w: LimitsW, initial weight range (paper: [−2, 2]).
      limits_v: LimitsV, proposal step range (paper: [−0.5, 0.5]).
      k: K, proposals per epoch (paper: 100).
      alpha, beta: α, β of Eq. 3 (paper: 0.75, 0.25).
      greedy: accept only improvements (T = 0): the paper's "without SA".
      block: perturb K parameters per proposal instead of one.
      hidden: hidden-layer widths (paper: one layer of 20).
      target_energy: a chain has converged once its best energy is at most this.
      chunk_epochs: epochs per compiled chunk (progress and checkpoint granularity).
      checkpoint_every: epochs between checkpoints (saved at the end of the chunk
        that reaches each multiple, and at the end of the run).
      t0_acceptance: if > 0, T0 is not ``t0`` but chosen so that this share of
        worse proposals is accepted at the start (``sa.temperature_for_acceptance``
        on ``t0_samples`` proposals per chain from the initial parameters, pooled
        over the chains); a reheat without ``t_reheat`` restores it.
      t0_samples: proposals sampled per chain to choose T0.
      t0_pilots: pilot epochs that refine the sampled T0 (``auto_t0``).
      ladder_rungs: R; > 1 puts the chains on replica-exchange ladders of R
        rungs (``mjx_biped.engine.exchange``): chain c runs at T · ladder_top^(r/(R−1)),
        r = c mod R.
      ladder_top: the hottest rung's temperature over the coldest's.
      exchange_every: N, epochs between swap rounds on the ladders (0: none).
    """

    chains: int = 64
    epochs: int = 1000
    seed: int = 0
    t0: float = 1000.0
    delta_t: float = 0.85
    temp_var: int = 5
    delta_epoch: int = 100
    t_reheat: float | None = None
    limits_w: tuple[float, float] = (-2.0, 2.0)
    limits_v: tuple[float, float] = (-0.5, 0.5)
    k: int = 100
    alpha: float = 0.75
    beta: float = 0.25
    greedy: bool = False
    block: bool = False
    hidden: tuple[int, ...] = (20,)
    target_energy: float = 0.03
    chunk_epochs: int = 25
    checkpoint_every: int = 100
    t0_acceptance: float = 0.0
    t0_samples: int = 100
    t0_pilots: int = 4
    ladder_rungs: int = 1
    ladder_top: float = 10.0
    exchange_every: int = 0

    def validate(self) -> None:
        """Raises ``ConfigError`` with a one-line message naming the bad option."""
        for name in ("chains", "epochs", "k", "temp_var", "chunk_epochs", "checkpoint_every", "t0_samples",
                     "ladder_rungs"):
            if not 1 <= getattr(self, name) <= INT32_MAX:
                raise ConfigError(f"{flag(name)} must be a positive integer (at most {INT32_MAX}), "
                                  f"got {getattr(self, name)}")
        if not 0 <= self.delta_epoch <= INT32_MAX:
            raise ConfigError(f"--delta-epoch must be in [0, {INT32_MAX}] (0 = never reheat), got {self.delta_epoch}")
        if not 0 <= self.t0_pilots <= 100:
            raise ConfigError(f"--auto-T0-pilots must be in [0, 100], got {self.t0_pilots}")
        if not 0 <= self.exchange_every <= INT32_MAX:
            raise ConfigError(f"--exchange-every must be in [0, {INT32_MAX}] (0 = no swaps), got {self.exchange_every}")
        if not 0 <= self.seed < 2 ** 32:
            raise ConfigError(f"--seed must be in [0, 2**32), got {self.seed}")
        floats = {"t0": self.t0, "delta_t": self.delta_t, "alpha": self.alpha, "beta": self.beta,
                  "target_energy": self.target_energy, "limits_w": self.limits_w, "limits_v": self.limits_v,
                  "t_reheat": 0.0 if self.t_reheat is None else self.t_reheat,
                  "t0_acceptance": self.t0_acceptance, "ladder_top": self.ladder_top}
        for name, value in floats.items():
            if not all(math.isfinite(v) for v in np.atleast_1d(value)):
                raise ConfigError(f"{flag(name)} must be finite, got {value}")
        if not 0.0 < self.delta_t <= 1.0:
            raise ConfigError(f"--delta-t (DeltaT) must be in (0, 1], got {self.delta_t}")
        if self.t0 < 0 or (self.t_reheat is not None and self.t_reheat < 0):
            raise ConfigError(f"temperatures must be >= 0, got T0={self.t0}, reheat={self.t_reheat}")
        if self.alpha < 0 or self.beta < 0:
            raise ConfigError(f"--alpha and --beta must be >= 0, got {self.alpha}, {self.beta}")
        for name in ("limits_w", "limits_v"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ConfigError(f"{flag(name)} needs low < high, got [{lo}, {hi}]")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError(f"--hidden needs at least one positive width, got {list(self.hidden)}")
        if not 0.0 <= self.t0_acceptance < 1.0:
            raise ConfigError(f"--auto-T0 (a share of worse proposals to accept) must be in (0, 1), "
                              f"or 0 for off; got {self.t0_acceptance}")
        if self.t0_acceptance > 0 and self.greedy:
            raise ConfigError("--auto-T0 and --greedy exclude each other (greedy is T = 0)")
        if self.chains % self.ladder_rungs:
            raise ConfigError(f"--ladder-rungs {self.ladder_rungs} must divide --chains {self.chains}")
        if self.ladder_top < 1.0:
            raise ConfigError(f"--ladder-top (hottest over coldest rung temperature) must be >= 1, got {self.ladder_top}")
        if self.exchange_every and self.ladder_rungs < 2:
            raise ConfigError("--exchange-every needs a ladder: --ladder-rungs of 2 or more")

    @property
    def task(self) -> objective.Task:
        return objective.Task(hidden=tuple(self.hidden))

    @property
    def engine(self) -> sa.Config:
        n = self.task.mlp.n_params
        return sa.Config(n_params=n, k=self.k, proposal_size=min(self.k, n) if self.block else 1)

    def settings(self, t0: float | None = None) -> sa.Settings:
        """The traced hyperparameters, with a settings axis of 1.

        ``t0`` replaces ``self.t0`` (and the reheat temperature where that is
        None): ``resolve_settings`` passes the automatic T0 this way.
        """
        t0 = 0.0 if self.greedy else (self.t0 if t0 is None else t0)
        t_reheat = 0.0 if self.greedy else (t0 if self.t_reheat is None else self.t_reheat)
        s = sa.Settings(
            schedule=make_schedule(t0, self.delta_t, self.temp_var, self.delta_epoch, t_reheat),
            limits_v=jnp.asarray(self.limits_v, jnp.float32),
            target_energy=jnp.float32(self.target_energy),
            task=objective.make_weights(self.alpha, self.beta, self.limits_w),
        )
        return jax.tree.map(lambda x: x[None], s)



INT32_MAX = int(np.iinfo(np.int32).max)
# The CLI flag of each RunConfig field, where it is not --field-name.
FLAGS = {"t0": "--T0", "t_reheat": "--reheat-T", "k": "-K", "t0_acceptance": "--auto-T0",
         "t0_samples": "--auto-T0-samples", "t0_pilots": "--auto-T0-pilots"}
# fold_in tag of the parameter-init key: uint32, and no epoch (int32) reaches it.
INIT_TAG = 2 ** 32 - 1
# fold_in tags of the auto-T0 pilots' keys count down from here (below sa.PROBE_TAG and exchange.EXCHANGE_TAG).
PILOT_TAG = 2 ** 32 - 16
MAX_PILOT_STEP = math.log(1000.0)  # the most one pilot may change log T0


def flag(name: str) -> str:
    """The CLI flag of a ``RunConfig`` field."""
    return FLAGS.get(name, "--" + name.replace("_", "-"))


METRIC_FIELDS = ("epoch", "chain", "temperature", "energy", "best_energy", "accepted", "worse",
                 "worse_accepted")
SUMMARY_FIELDS = ("chain", "best_energy", "error_equal", "error_cm", "stable_share", "max_excursion",
                  "converged_epoch", "worse_acceptance", "last_worse_acceptance")


class Result(NamedTuple):
    """A finished (or stopped) run: its state, per-chain report and where it lives."""

    run_dir: pathlib.Path
    config: RunConfig
    state: sa.ChainState  # leaves [1, C, ...]
    report: objective.Report  # leaves [C]
    last_info: sa.EpochInfo  # the last epoch's telemetry, leaves [C]
    seconds: float  # wall time of the epochs run by this call, compiles included
    epochs_run: int  # epochs run by this call
    t0: float = math.nan  # the T0 run (chosen by --auto-T0 where set)
    swaps: tuple[int, int] = (0, 0)  # replica-exchange swaps (proposed, accepted) in this call


def make_engine(config: RunConfig) -> tuple[sa.Runner, Callable[..., objective.Report]]:
    """The compiled settings × chains runner of ``config`` and the task's report function.

    One-parameter proposals on a one-hidden-layer network take the rank-1 path.
    """
    problem = objective.make(config.task)
    engine = config.engine
    fast = problem.incremental if engine.proposal_size == 1 else None
    return sa.make_runner(sa.make_kernel(engine, problem.energy, fast)), problem.report


def init_state(config: RunConfig, runner: sa.Runner, settings: sa.Settings) -> sa.ChainState:
    """The state at epoch 0: parameters uniform in LimitsW, chains on their ladder rungs if any."""
    keys = sa.chain_keys(config.seed, 1, config.chains)
    mlp = config.task.mlp
    params0 = jax.vmap(jax.vmap(lambda k, w: mlp.init(jax.random.fold_in(k, INIT_TAG), w.limits_w),
                                in_axes=(0, None)))(keys, settings.task)
    state = runner.init(keys, params0, settings)
    if config.ladder_rungs > 1:
        state = state._replace(t_scale=jnp.asarray(exchange.ladder(config.chains, config.ladder_rungs,
                                                                   config.ladder_top))[None])
    return state


def auto_t0(config: RunConfig, runner: sa.Runner, state: sa.ChainState, settings: sa.Settings) -> float:
    """The T0 at which a share χ0 = ``config.t0_acceptance`` of worse proposals is accepted at the start.

    First ``sa.temperature_for_acceptance`` solves ``mean exp(−ΔE⁺/T) = χ0`` on
    ``config.t0_samples`` proposals per chain from ``state`` (``runner.probe``),
    pooled over the chains.  A walk accepts fewer worse moves than that
    static sample predicts (it moves to where worse moves are steeper), so
    ``config.t0_pilots`` pilot epochs then refine T: each runs one epoch from
    ``state`` at T with random numbers of its own (the chain keys folded with
    a pilot tag, so the run's own draws are untouched), measures the pooled
    worse-move acceptance χ, and moves T: ``T ← T · ln χ / ln χ0`` (exact where
    χ = exp(−c/T)) after the first, a secant step on logit χ against log T
    after later ones (clipped to a factor 1000).  Every chain runs the pilot at T itself (no ladder factor).
    """
    deltas = runner.probe(state, settings, config.t0_samples)
    goal = config.t0_acceptance
    t = float(sa.temperature_for_acceptance(deltas, goal)[0])
    logit = lambda p: math.log(p / (1 - p))
    seen = []  # (log T, logit χ) of each pilot
    for i in range(config.t0_pilots):
        if t <= 0:
            break
        keys = jax.vmap(jax.vmap(lambda k: jax.random.fold_in(k, PILOT_TAG - i)))(state.key)
        _, info = runner.run(state._replace(key=keys, t_scale=jnp.ones_like(state.t_scale)), config.settings(t0=t), n_epochs=1)
        worse = max(int(np.sum(info.worse)), 1)
        chi = min(max(float(np.sum(info.worse_accepted)) / worse, 0.5 / worse), 1 - 0.5 / worse)
        seen.append((math.log(t), logit(chi)))
        slope = (seen[-1][1] - seen[-2][1]) / (seen[-1][0] - seen[-2][0]) if len(seen) > 1 and seen[-1][0] != seen[-2][0] else 0.0
        # A secant step on logit χ against log T once two pilots slope upwards, else T·ln χ/ln χ0.
        step = (logit(goal) - seen[-1][1]) / slope if slope > 0 else math.log(math.log(chi) / math.log(goal))
        t *= math.exp(min(max(step, -MAX_PILOT_STEP), MAX_PILOT_STEP))
    return t


def start(config: RunConfig, runner: sa.Runner) -> tuple[sa.Settings, sa.ChainState]:
    """The run's settings (T0 resolved where ``t0_acceptance`` is set) and its state at epoch 0.

    A pure function of ``config``: a resumed run calls it again and gets the
    same T0 to the bit.
    """
    settings = config.settings()
    state = init_state(config, runner, settings)
    if config.t0_acceptance > 0:
        settings = config.settings(t0=auto_t0(config, runner, state, settings))
    return settings, state


def make_exchange(config: RunConfig) -> Callable[..., tuple[sa.ChainState, jax.Array, jax.Array]] | None:
    """The compiled swap round of ``config``'s ladders, or None without exchange."""
    if not config.exchange_every:
        return None
    return jax.jit(lambda st, se: exchange.exchange_round(st, se, config.ladder_rungs, config.exchange_every))


def abstract_state(config: RunConfig, runner: sa.Runner | None = None) -> sa.ChainState:
    """Shapes and dtypes of the engine state of ``config`` (the checkpoint restore target)."""
    runner = make_engine(config)[0] if runner is None else runner
    return jax.eval_shape(lambda: init_state(config, runner, config.settings()))


def run_directory(run_dir: str | pathlib.Path) -> rundir.RunDir:
    """An offline run directory: ``config.json``, ``checkpoints/`` and the ``metrics.csv`` log."""
    path = pathlib.Path(run_dir)
    return rundir.RunDir(path, logs=(rundir.CsvLog(path / "metrics.csv", METRIC_FIELDS),))


def load_config(run_dir: pathlib.Path) -> RunConfig:
    """The ``RunConfig`` a run directory was made with."""
    return rundir.load_config(run_dir, RunConfig)


def metric_rows(info: sa.EpochInfo, first_epoch: int) -> Iterator[list]:
    """The ``metrics.csv`` rows of a chunk that started after ``first_epoch``: one per epoch and chain."""
    n_epochs, _, n_chains = info.energy.shape  # leaves [E, 1, C]
    for e in range(n_epochs):
        for c in range(n_chains):
            yield [first_epoch + e + 1, c, f"{info.temperature[e, 0, c]:.6g}",
                   f"{info.energy[e, 0, c]:.7g}", f"{info.best_energy[e, 0, c]:.7g}",
                   int(info.accepted[e, 0, c]), int(info.worse[e, 0, c]), int(info.worse_accepted[e, 0, c])]


def chunk_runner(runner: sa.Runner, settings: sa.Settings) -> Callable[[sa.ChainState, int], tuple]:
    """``loop.run``'s ``run_chunk``: n epochs, the telemetry ``[n, S, C]`` copied to the host."""
    def run_chunk(state: sa.ChainState, n: int) -> tuple[sa.ChainState, sa.EpochInfo]:
        state, info = runner.run(state, settings, n_epochs=n)
        return state, jax.tree.map(np.asarray, info)  # host copy: no device op per statistic
    return run_chunk


def chunk_rule(config: RunConfig) -> Callable[[int], int]:
    """Chunks of ``chunk_epochs`` that also end at each swap round, so chunking cannot move one."""
    rounds = (config.exchange_every,) if config.exchange_every else ()
    return loop.aligned_chunks(config.chunk_epochs, config.epochs, *rounds)


def swap_rounds(config: RunConfig, settings: sa.Settings, counts: np.ndarray | None = None):
    """``loop.run``'s ``after_chunk``: a replica-exchange round at each multiple of N = ``exchange_every``
    epochs, or None without exchange.  ``counts`` (``[2]``) accumulates the (proposed, accepted) swaps."""
    swap = make_exchange(config)
    if swap is None:
        return None

    def after_chunk(state: sa.ChainState, epoch: int) -> sa.ChainState:
        if epoch % config.exchange_every:
            return state
        state, attempted, accepted = swap(state, settings)
        if counts is not None:
            counts[:] += (int(np.sum(attempted)), int(np.sum(accepted)))
        return state
    return after_chunk


def _postfix(state: sa.ChainState, info: sa.EpochInfo) -> dict:
    """The progress bar's T, best energy and worse-move acceptance of the chunk's last epoch."""
    return dict(T=f"{info.temperature[-1, 0, 0]:.3g}", best=f"{info.best_energy[-1].min():.4f}",
                acc_worse=f"{float(np.nanmean(sa.acceptance_rate(info.worse_accepted[-1], info.worse[-1]))):.2f}")


def host_state(state: sa.ChainState) -> sa.ChainState:
    """A NumPy copy of a state for reporting (the key left out)."""
    return jax.tree.map(np.asarray, state._replace(key=None))


def _epoch_of(state: sa.ChainState) -> int:
    return int(np.asarray(state.epoch)[0, 0])


def _write_summary(path: pathlib.Path, state: sa.ChainState, report: objective.Report,
                   last: sa.EpochInfo) -> None:
    state = host_state(state)
    cols = [np.arange(state.epoch.shape[1]), report.energy, report.error_equal, report.error_cm,
            report.stable_share, report.max_excursion, state.converged_epoch[0],
            sa.acceptance_rate(state.worse_accepted[0], state.worse[0]), sa.acceptance_rate(last.worse_accepted, last.worse)]
    rundir.write_csv(path, SUMMARY_FIELDS, ([f"{x:.7g}" if isinstance(x, np.floating) else int(x) for x in row]
                                            for row in zip(*(np.asarray(c) for c in cols))))


def train(config: RunConfig, run_dir: str | pathlib.Path, resume: bool = False,
          overwrite: bool = False, progress: bool = True) -> Result:
    """Runs (or resumes) offline SA training into ``run_dir``.

    Args:
      config: the run; on resume it must equal the stored config except for
        ``epochs``, ``chunk_epochs`` and ``checkpoint_every``, which do not change
        the result (the CLI checks what the user asked for).
      run_dir: the run directory.
      resume: continue from the latest checkpoint in ``run_dir``.
      overwrite: replace a non-empty ``run_dir`` (fresh runs only).
      progress: show a tqdm progress bar.

    Raises:
      ConfigError, CheckpointError: with a one-line message; nothing in an
        existing run directory is changed before the checks pass.
    """
    config.validate()
    rd = run_directory(run_dir)
    runner, report_fn = make_engine(config)
    settings, state = start(config, runner)
    if resume:
        with rd.checkpoints(create=False) as ckpt:
            state = ckpt.restore(abstract_state(config, runner))
        rd.resume(config, _epoch_of(state), config.epochs, "epoch", "--epochs")
    else:
        rd.create(config, overwrite)
    first = _epoch_of(state)
    metrics, = rd.logs
    swaps = np.zeros(2, np.int64)
    t_start = time.perf_counter()
    with rd.checkpoints() as ckpt, loop.progress_bar(config.epochs, first, "anneal", "epoch", _postfix,
                                                     progress) as bar:
        if not resume:
            ckpt.save(0, state)
        done = loop.run(state, first, config.epochs, chunk_runner(runner, settings), chunk_rule(config),
                        sink=lambda epoch, info: metrics.append(metric_rows(info, epoch)),
                        after_chunk=swap_rounds(config, settings, swaps),
                        checkpoint=loop.Checkpointing(every=config.checkpoint_every, save=ckpt.save), progress=bar)
    seconds = time.perf_counter() - t_start
    state, info = done.state, done.outputs
    report = jax.tree.map(lambda x: np.asarray(x)[0],
                          jax.jit(jax.vmap(jax.vmap(report_fn, (0, None)), (0, 0)))(state.best_params, settings.task))
    last = (jax.tree.map(lambda x: x[-1, 0], info) if info is not None
            else sa.EpochInfo(**{f: np.zeros(config.chains) for f in sa.EpochInfo._fields}))
    _write_summary(rd / "summary.csv", state, report, last)
    t0 = float(np.asarray(settings.schedule.t0)[0])
    plots.training_curves(rd / "metrics.csv", rd / "curves.png",
                          title=f"{config.chains} chains, {'greedy (T = 0)' if config.greedy else f'T0 = {t0:.4g}'}")
    return Result(rd.path, config, state, report, last, seconds, config.epochs - first, t0, tuple(map(int, swaps)))


class Controllers(NamedTuple):
    """The trained networks of a run: ``mlp.apply(params[s, c], x)`` evaluates one.

    Attributes:
      mlp: the network architecture.
      params: ``[S, C, P]`` best parameters of every chain.
      best_energy: ``[S, C]`` their energies.
      epoch: epochs the checkpoint had run.
      config: the run's configuration.
    """

    mlp: MLP
    params: jax.Array
    best_energy: jax.Array
    epoch: int
    config: RunConfig

    def __call__(self, x: jax.Array) -> jax.Array:
        """All controllers on ``x [..., 20]`` → ``[S, C, ..., 20]``."""
        return jax.vmap(jax.vmap(self.mlp.apply, (0, None)), (0, None))(self.params, x)


def load_controllers(run_dir: str | pathlib.Path, step: int | None = None) -> Controllers:
    """Loads the best network of every chain from a run directory.

    Args:
      run_dir: a directory written by ``train`` / ``python -m mjx_biped.anneal``.
      step: which checkpoint (epoch); default the latest.

    Example:
      >>> ctrl = load_controllers("runs/example")       # doctest: +SKIP
      >>> postures = ctrl(objective.Task().postures())    # [1, C, 50, 20]
    """
    run_dir = pathlib.Path(run_dir)
    config = load_config(run_dir)
    with Checkpoints(run_dir / "checkpoints", create=False) as ckpt:
        state = ckpt.restore(abstract_state(config), step)
    return Controllers(config.task.mlp, state.best_params, state.best_energy, _epoch_of(state), config)


__all__ = ["RunConfig", "ConfigError", "CheckpointError", "Result", "train", "start", "load_config",
           "Controllers", "load_controllers"]
