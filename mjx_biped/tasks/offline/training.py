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
import math
import pathlib
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_biped.engine import exchange, sa
from mjx_biped.tasks.offline import objective
from mjx_biped.viz import plots
from mjx_biped.runs import rundir
from mjx_biped.runs.checkpoint import Checkpoints, CheckpointError
from mjx_biped.engine.mlp import MLP
from mjx_biped.runs.rundir import ConfigError
from mjx_biped.tasks.offline.config import RunConfig

# fold_in tag of the parameter-init key: uint32, and no epoch (int32) reaches it.
INIT_TAG = 2 ** 32 - 1
# fold_in tags of the auto-T0 pilots' keys count down from here (below sa.PROBE_TAG and exchange.EXCHANGE_TAG).
PILOT_TAG = 2 ** 32 - 16
MAX_PILOT_STEP = math.log(1000.0)  # the most one pilot may change log T0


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
        _, info = runner.run(state._replace(key=keys, t_scale=None), config.settings(t0=t), n_epochs=1)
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


def prepare_run_dir(run_dir: pathlib.Path, config: RunConfig, overwrite: bool) -> None:
    """Creates a fresh run directory (``rundir.prepare``'s overwrite rule) with its config and metrics header."""
    rundir.prepare(run_dir, overwrite)
    (run_dir / "config.json").write_text(config.to_json())
    with open(run_dir / "metrics.csv", "w", newline="") as f:
        csv.writer(f).writerow(METRIC_FIELDS)


def load_config(run_dir: pathlib.Path) -> RunConfig:
    """The ``RunConfig`` a run directory was made with."""
    return rundir.load_config(run_dir, RunConfig)


def _metrics_up_to(path: pathlib.Path, epoch: int) -> list[list[str]]:
    """The rows of ``metrics.csv`` up to ``epoch`` (later ones were written after the checkpoint)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        if not rows or tuple(rows[0]) != METRIC_FIELDS:
            raise ValueError("its header is not " + ",".join(METRIC_FIELDS))
        return [rows[0]] + [r for r in rows[1:] if int(r[0]) <= epoch]
    except (OSError, ValueError, IndexError) as err:
        raise ConfigError(f"{path} is missing or damaged ({err}): cannot resume") from None


def _append_metrics(path: pathlib.Path, info: sa.EpochInfo, first_epoch: int) -> None:
    info = jax.tree.map(np.asarray, info)  # leaves [E, 1, C]
    n_epochs, _, n_chains = info.energy.shape
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        for e in range(n_epochs):
            for c in range(n_chains):
                w.writerow([first_epoch + e + 1, c, f"{info.temperature[e, 0, c]:.6g}",
                            f"{info.energy[e, 0, c]:.7g}", f"{info.best_energy[e, 0, c]:.7g}",
                            int(info.accepted[e, 0, c]), int(info.worse[e, 0, c]),
                            int(info.worse_accepted[e, 0, c])])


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
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(SUMMARY_FIELDS)
        for row in zip(*(np.asarray(c) for c in cols)):
            w.writerow([f"{x:.7g}" if isinstance(x, np.floating) else int(x) for x in row])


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
    from tqdm.auto import tqdm

    config.validate()
    run_dir = pathlib.Path(run_dir)
    runner, report_fn = make_engine(config)
    settings, state = start(config, runner)
    swap = make_exchange(config)
    if resume:
        with Checkpoints(run_dir / "checkpoints", create=False) as ckpt:
            state = ckpt.restore(abstract_state(config, runner))
        if _epoch_of(state) > config.epochs:
            raise ConfigError(f"the run is already at epoch {_epoch_of(state)}, past --epochs {config.epochs}")
        metrics = _metrics_up_to(run_dir / "metrics.csv", _epoch_of(state))
        # Every check has passed: only now is the run directory written.
        (run_dir / "config.json").write_text(config.to_json())
        with open(run_dir / "metrics.csv", "w", newline="") as f:
            csv.writer(f).writerows(metrics)
    else:
        prepare_run_dir(run_dir, config, overwrite)

    first = _epoch_of(state)
    info = None
    swaps = np.zeros(2, np.int64)
    t_start = time.perf_counter()
    with Checkpoints(run_dir / "checkpoints") as ckpt, tqdm(
            total=config.epochs, initial=first, disable=not progress, unit="epoch",
            desc="anneal", dynamic_ncols=True) as bar:
        if not resume:
            ckpt.save(0, state)
        epoch = first
        while epoch < config.epochs:
            n = min(config.chunk_epochs - epoch % config.chunk_epochs, config.epochs - epoch)
            if swap is not None:  # chunks end at each swap round, so chunking cannot move one
                n = min(n, config.exchange_every - epoch % config.exchange_every)
            state, info = runner.run(state, settings, n_epochs=n)
            info = jax.tree.map(np.asarray, info)  # host copy: no device op per statistic
            _append_metrics(run_dir / "metrics.csv", info, epoch)
            epoch += n
            if swap is not None and epoch % config.exchange_every == 0:
                state, attempted, accepted = swap(state, settings)
                swaps += (int(np.sum(attempted)), int(np.sum(accepted)))
            if epoch // config.checkpoint_every > (epoch - n) // config.checkpoint_every or epoch == config.epochs:
                ckpt.save(epoch, state)
            bar.update(n)
            bar.set_postfix(T=f"{info.temperature[-1, 0, 0]:.3g}", best=f"{info.best_energy[-1].min():.4f}",
                            acc_worse=f"{float(np.nanmean(sa.acceptance_rate(info.worse_accepted[-1], info.worse[-1]))):.2f}")
    seconds = time.perf_counter() - t_start
    report = jax.tree.map(lambda x: np.asarray(x)[0],
                          jax.jit(jax.vmap(jax.vmap(report_fn, (0, None)), (0, 0)))(state.best_params, settings.task))
    last = (sa.EpochInfo(*(x[-1, 0] for x in info)) if info is not None
            else sa.EpochInfo(*(np.zeros(config.chains) for _ in sa.EpochInfo._fields)))
    _write_summary(run_dir / "summary.csv", state, report, last)
    t0 = float(np.asarray(settings.schedule.t0)[0])
    plots.training_curves(run_dir / "metrics.csv", run_dir / "curves.png",
                          title=f"{config.chains} chains, {'greedy (T = 0)' if config.greedy else f'T0 = {t0:.4g}'}")
    return Result(run_dir, config, state, report, last, seconds, config.epochs - first, t0, tuple(map(int, swaps)))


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
