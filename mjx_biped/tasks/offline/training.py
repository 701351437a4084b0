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

import csv
import functools
import math
import pathlib
import time
from typing import Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.engine import distributed, exchange, sa
from mjx_biped.engine.keys import INIT_TAG, PILOT_TAG, chain_keys
from mjx_biped.engine.mlp import MLP
from mjx_biped.runs import loop, resources, rundir
from mjx_biped.runs.checkpoint import CheckpointError, Checkpoints
from mjx_biped.runs.rundir import ConfigError
from mjx_biped.tasks.offline import objective
from mjx_biped.tasks.offline.config import RunConfig
from mjx_biped.viz import plots

MAX_PILOT_STEP = math.log(1000.0)  # the most one pilot may change log T0


METRIC_FIELDS = ("epoch", "chain", "temperature", "energy", "best_energy", "accepted", "worse",
                 "worse_accepted")
SUMMARY_FIELDS = ("chain", "best_energy", "error_equal", "error_cm", "stable_share", "max_excursion",
                  "converged_epoch", "worse_acceptance", "last_worse_acceptance", "feasible_share", "min_clearance",
                  "max_range_excess", "posture_rms")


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
    polishes: int = 0  # polish rounds run in this call


def make_engine(config: RunConfig) -> tuple[sa.Runner, Callable[..., objective.Report]]:
    """The compiled settings × chains runner of ``config`` and the task's report function.

    One-parameter proposals on a one-hidden-layer network take the rank-1 path.
    Built once per task and engine, so a second run in the same process (a
    resume, another seed, more chains of a compiled shape) compiles nothing again.
    """
    return _engine(config.task, config.engine)


@functools.cache
def _engine(task: objective.Task, engine: sa.Config) -> tuple[sa.Runner, Callable[..., objective.Report]]:
    problem = objective.make(task)
    fast = problem.incremental if engine.proposal_size == 1 else None
    return sa.make_runner(sa.make_kernel(engine, problem.energy, fast)), problem.report


def init_state(config: RunConfig, runner: sa.Runner, settings: sa.Settings) -> sa.ChainState:
    """The state at epoch 0: parameters uniform in LimitsW, chains on their ladder rungs if any."""
    keys = chain_keys(config.seed, 1, config.chains)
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
    return _exchange_round(config.ladder_rungs, config.exchange_every)


@functools.cache
def _exchange_round(rungs: int, every: int) -> Callable[..., tuple[sa.ChainState, jax.Array, jax.Array]]:
    return jax.jit(lambda st, se: exchange.exchange_round(st, se, rungs, every))


@functools.cache
def batch_report(report_fn: Callable[..., objective.Report]) -> Callable[..., objective.Report]:
    """``report_fn`` compiled over settings × chains: ``(params [S, C, P], weights [S]) -> Report [S, C]``."""
    return jax.jit(jax.vmap(jax.vmap(report_fn, (0, None)), (0, 0)))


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


def last_epoch_info(path: pathlib.Path, epoch: int) -> sa.EpochInfo:
    """Epoch ``epoch``'s telemetry of every chain, read back from ``metrics.csv`` (``[C]`` leaves), for a
    resumed run that runs no chunk: its summary then equals the one the uninterrupted run wrote."""
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["epoch"]) == epoch]
    col = lambda name, dtype: np.array([r[name] for r in rows], dtype)
    return sa.EpochInfo(temperature=col("temperature", np.float32), energy=col("energy", np.float32),
                        best_energy=col("best_energy", np.float32), accepted=col("accepted", np.int32),
                        worse=col("worse", np.int32), worse_accepted=col("worse_accepted", np.int32))


def chunk_runner(runner: sa.Runner, settings: sa.Settings) -> Callable[[sa.ChainState, int], tuple]:
    """``loop.run``'s ``run_chunk``: n epochs, the telemetry ``[n, S, C]`` copied to the host."""
    def run_chunk(state: sa.ChainState, n: int) -> tuple[sa.ChainState, sa.EpochInfo]:
        state, info = runner.run(state, settings, n_epochs=n)
        return state, jax.tree.map(np.asarray, info)  # host copy: no device op per statistic
    return run_chunk


def chunk_rule(config: RunConfig) -> Callable[[int], int]:
    """Chunks of ``chunk_epochs`` that also end at each swap and polish round, so chunking cannot move one."""
    rounds = tuple(n for n in (config.exchange_every, config.polish_every) if n)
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
            attempted, accepted = distributed.host((attempted, accepted))
            counts[:] += (int(np.sum(attempted)), int(np.sum(accepted)))
        return state
    return after_chunk


def polish_rounds(config: RunConfig, counts: np.ndarray | None = None):
    """A local polish (``sa.make_polish``) of every chain's best at each multiple of ``polish_every`` epochs,
    or None without; ``counts`` (``[1]``) accumulates the polish rounds run."""
    if not config.polish_every:
        return None
    polish = _polish(config.task, config.polish_steps, config.polish_lr, config.polish_lbfgs_steps)

    def after_chunk(state: sa.ChainState, epoch: int, settings: sa.Settings) -> sa.ChainState:
        if epoch % config.polish_every:
            return state
        if counts is not None:
            counts[0] += 1
        return polish(state, settings)
    return after_chunk


@functools.cache
def _polish(task: objective.Task, steps: int, learning_rate: float, lbfgs_steps: int):
    return sa.make_polish(objective.make(task).energy, steps, learning_rate, lbfgs_steps)


def between_chunks(config: RunConfig, settings: sa.Settings, swaps: np.ndarray | None = None,
                   polishes: np.ndarray | None = None):
    """``loop.run``'s ``after_chunk``: the replica-exchange round (``swap_rounds``), then the polish
    (``polish_rounds``), each at its own multiples; None if neither is on."""
    swap, polish = swap_rounds(config, settings, swaps), polish_rounds(config, polishes)
    if swap is None and polish is None:
        return None

    def after_chunk(state: sa.ChainState, epoch: int) -> sa.ChainState:
        state = state if swap is None else swap(state, epoch)
        return state if polish is None else polish(state, epoch, settings)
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
            sa.acceptance_rate(state.worse_accepted[0], state.worse[0]), sa.acceptance_rate(last.worse_accepted, last.worse),
            report.feasible_share, report.min_clearance, report.max_range_excess, report.posture_rms]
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
    rd.check(resume, overwrite)  # before any compile
    runner, report_fn = make_engine(config)
    abstract = abstract_state(config, runner)  # shapes only: nothing allocated yet
    resources.check(resources.nbytes(abstract), f"{config.chains:,} chains of "
                    f"{config.task.mlp.n_params:,} parameters", "use fewer --chains or a smaller --hidden")
    settings, state = start(config, runner)
    finished = False  # resuming a run that has written its summary at --epochs: nothing to run or write
    if resume:
        with rd.checkpoints(create=False) as ckpt:
            state = ckpt.restore(abstract)
        finished = _epoch_of(state) == config.epochs and rd.summarised()
        if not finished:
            rd.resume(config, _epoch_of(state), config.epochs, "epoch", "--epochs")
    else:
        rd.create(config, overwrite)
    first = _epoch_of(state)
    metrics, = rd.logs
    swaps, polishes = np.zeros(2, np.int64), np.zeros(1, np.int64)
    t_start = time.perf_counter()
    with rd.checkpoints() as ckpt, loop.progress_bar(config.epochs, first, "anneal", "epoch", _postfix,
                                                     progress) as bar:
        if not resume:
            ckpt.save(0, state)
        done = loop.run(state, first, config.epochs, chunk_runner(runner, settings), chunk_rule(config),
                        sink=lambda epoch, info: metrics.append(metric_rows(info, epoch)),
                        after_chunk=between_chunks(config, settings, swaps, polishes),
                        checkpoint=loop.Checkpointing(every=config.checkpoint_every, save=ckpt.save), progress=bar,
                        watchdog=loop.watchdog(config.watchdog_minutes, "python -m mjx_biped.anneal"))
    seconds = time.perf_counter() - t_start
    state, info = distributed.host(done.state), done.outputs  # several processes: the state whole on each
    report = jax.tree.map(lambda x: np.asarray(x)[0], batch_report(report_fn)(state.best_params, settings.task))
    last = jax.tree.map(lambda x: x[-1, 0], info) if info is not None else last_epoch_info(rd / "metrics.csv", first)
    t0 = float(np.asarray(settings.schedule.t0)[0])
    if not finished and distributed.is_main():
        plots.training_curves(rd / "metrics.csv", rd / "curves.png",
                              title=f"{config.chains} chains, {'greedy (T = 0)' if config.greedy else f'T0 = {t0:.4g}'}")
        _write_summary(rd / "summary.csv", state, report, last)  # last: it marks a finished run
    return Result(run_dir=rd.path, config=config, state=state, report=report, last_info=last, seconds=seconds,
                  epochs_run=config.epochs - first, t0=t0, swaps=tuple(map(int, swaps)),
                  polishes=int(polishes[0]))


class Controllers(NamedTuple):
    """The trained networks of a run: ``mlp.apply(params[s, c], x)`` evaluates one.

    Attributes:
      mlp: the network architecture.
      params: ``[S, C, P]`` best parameters of every chain.
      best_energy: ``[S, C]`` their energies.
      epoch: epochs the checkpoint had run.
      config: the run's configuration.
      report: ``[S, C]`` what each controller achieves (``objective.Report``: the stable and the
        feasible share of its output postures, floor clearance, joint-range excess, …).
    """

    mlp: MLP
    params: jax.Array
    best_energy: jax.Array
    epoch: int
    config: RunConfig
    report: objective.Report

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
    runner, report_fn = make_engine(config)
    with Checkpoints(run_dir / "checkpoints", create=False) as ckpt:
        state = ckpt.restore(abstract_state(config, runner), step)
    report = jax.tree.map(np.asarray, batch_report(report_fn)(state.best_params, config.settings().task))
    return Controllers(mlp=config.task.mlp, params=state.best_params, best_energy=state.best_energy,
                       epoch=_epoch_of(state), config=config, report=report)


__all__ = ["RunConfig", "ConfigError", "CheckpointError", "Result", "train", "start", "load_config",
           "Controllers", "load_controllers"]
