"""``RunConfig``: everything that defines an offline run, each field declared once (``runs.fields``).

Its SA fields (T, DeltaT, TempVar, DeltaEpoch, LimitsW, LimitsV, K, α, β,
hidden widths, seed) are the declarations the online ``OnlineConfig`` reuses
(``fields.like``), and ``sa_settings`` builds both tasks' ``sa.Settings``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from mjx_biped.engine import sa
from mjx_biped.engine.schedule import make_schedule
from mjx_biped.runs import fields
from mjx_biped.runs.fields import ConfigError, check, param
from mjx_biped.runs.rundir import JsonConfig
from mjx_biped.tasks.offline import objective

NEVER_NEGATIVE = "temperatures are never negative"


@dataclasses.dataclass(frozen=True)
class RunConfig(JsonConfig):
    """Everything that defines an offline run.  Paper values are the defaults.

    Attributes: see each field's ``help``.  ``t0_acceptance`` > 0 chooses T0
    so that this share of worse proposals is accepted at the start
    (``training.auto_t0``); ``ladder_rungs`` R > 1 puts the chains on
    replica-exchange ladders (``mjx_biped.engine.exchange``): chain c runs at
    T · ladder_top^(r/(R−1)), r = c mod R.
    """

    chains: int = param(64, help="independent annealing chains", low=1, identity=False)
    epochs: int = param(1000, help="epochs in total; on --resume, how far to continue", low=1, resumable=True,
                        identity=False)
    seed: int = param(0, help="root PRNG seed", low=0, high=2 ** 32, high_open=True, traced=True, identity=False)
    t0: float = param(1000.0, symbol="T", flag="--T0", group="sa", help="initial temperature", low=0.0,
                      note=NEVER_NEGATIVE, traced=True)
    delta_t: float = param(0.85, symbol="DeltaT", group="sa",
                           help="cooling factor in (0, 1], applied every TempVar epochs", low=0.0, low_open=True,
                           high=1.0, traced=True)
    temp_var: int = param(5, symbol="TempVar", group="sa", help="epochs between coolings", low=1, traced=True)
    delta_epoch: int = param(100, symbol="DeltaEpoch", group="sa", help="epochs between reheats; 0 = never reheat",
                             low=0, note="0 = never reheat", traced=True)
    t_reheat: float | None = param(None, flag="--reheat-T", group="sa",
                                   help="temperature a reheat restores (default: T0)", low=0.0, note=NEVER_NEGATIVE,
                                   traced=True)
    limits_w: tuple[float, float] = param((-2.0, 2.0), symbol="LimitsW", group="sa", help="initial weight range",
                                          traced=True)
    limits_v: tuple[float, float] = param((-0.5, 0.5), symbol="LimitsV", group="sa", help="range of one proposal step",
                                          traced=True)
    k: int = param(100, symbol="K", flag="-K", group="sa", help="proposals per epoch", low=1)
    alpha: float = param(0.75, symbol="α", group="sa", help="weight of error_equal in Eq. 3", low=0.0, traced=True)
    beta: float = param(0.25, symbol="β", group="sa", help="weight of error_cm in Eq. 3", low=0.0, traced=True)
    greedy: bool = param(False, group="sa", help="accept only improvements (T = 0): the paper's 'without SA' baseline",
                         traced=True)
    block: bool = param(False, group="sa", help="block proposal: perturb K distinct parameters at once (default: one)")
    hidden: tuple[int, ...] = param((20,), group="sa", help="hidden-layer widths, e.g. '20' or '32,32'", low=1)
    target_energy: float = param(0.03, group="sa", help="convergence threshold: a chain has converged at the first "
                                 "epoch its best energy is <= this", traced=True, identity=False)
    chunk_epochs: int = param(25, help="epochs per compiled chunk: progress-bar granularity", low=1, resumable=True,
                              identity=False)
    checkpoint_every: int = param(100, help="epochs between orbax checkpoints, saved at the end of the chunk that "
                                  "reaches each multiple and at the end", low=1, resumable=True, identity=False)
    watchdog_minutes: float = param(30.0, low=0.0, resumable=True, identity=False,
                                    help="stop with one line and exit code 3 if one chunk (its compile included) runs "
                                         "longer than this: a hang; 0 = never")
    energy: str = param("paper", group="beyond", choices=objective.ENERGIES,
                        help="what is annealed: 'paper' = Eq. 3; 'feasible' = Eq. 3 + --posture-weight x RMS posture "
                             "error (rad) + --floor-weight x floor depth (m) + --range-weight x joint-range excess "
                             "(rad) + --support-weight x COM excursion beyond the support square (m). A shape: "
                             "settings of different energies compile apart")
    posture_weight: float = param(0.02, group="beyond", low=0.0, traced=True,
                                  help="feasible energy: weight per rad of RMS posture error per joint")
    floor_weight: float = param(10.0, group="beyond", low=0.0, traced=True,
                                help="feasible energy: weight per m of the deepest geom point below the support sole "
                                     "(mean over postures)")
    range_weight: float = param(1.0, group="beyond", low=0.0, traced=True,
                                help="feasible energy: weight per rad of joint-range excess (MJCF ranges, summed over "
                                     "joints, mean over postures)")
    support_weight: float = param(10.0, group="beyond", low=0.0, traced=True,
                                  help="feasible energy: weight per m of COM excursion beyond the support square "
                                       "(mean over postures)")
    polish_every: int = param(0, group="beyond", metavar="N", low=0, note="0 = off",
                              help="every N epochs, polish each chain's best by --polish-steps Adam steps and move the "
                                   "chain there where it is lower (dual annealing's local search; 0: never)")
    polish_steps: int = param(100, group="beyond", metavar="S", low=1,
                              help="Adam steps of one polish (S + 1 gradient evaluations per chain, counted)")
    polish_lr: float = param(0.01, group="beyond", metavar="LR", low=0.0, low_open=True,
                             help="Adam's learning rate in a polish")
    polish_lbfgs_steps: int = param(0, group="beyond", metavar="L", low=0, note="0 = Adam alone",
                                    help="L-BFGS steps after the Adam steps of each polish, from the lowest point "
                                         "they saw (optax's zoom line search: a few energy and gradient evaluations "
                                         "a step; 0: none)")
    speculative: int = param(1, group="beyond", metavar="B", low=1, note="1 = the sequential chain",
                             help="speculative proposals: evaluate B proposals from the same state at once and take "
                                  "the first accepted (the rest discarded); an epoch is K / B rounds, B must divide K")
    adapt_acceptance: float = param(0.0, group="beyond", metavar="SHARE", low=0.0, high=1.0, high_open=True,
                                    note="0 = off",
                                    help="adaptive proposal scale: after each epoch, each chain's LimitsV is scaled by "
                                         "exp(2 (acceptance - SHARE)) so its acceptance settles at SHARE (0: off)")
    t0_acceptance: float = param(
        0.0, flag="--auto-T0", group="beyond", metavar="SHARE", low=0.0, high=1.0, high_open=True, note="0 = off",
        help="choose T0 so that this share (e.g. 0.8) of worse proposals is accepted at the start, measured on "
             "proposals sampled from each chain's initial parameters (overrides --T0; 0 = off)", traced=True)
    t0_samples: int = param(100, flag="--auto-T0-samples", group="beyond", metavar="N", low=1, traced=True,
                            help="proposals sampled per chain for --auto-T0")
    t0_pilots: int = param(4, flag="--auto-T0-pilots", group="beyond", metavar="N", low=0, high=100, traced=True,
                           help="pilot epochs that refine the sampled T0 by T <- T*ln(acceptance)/ln(SHARE), each from "
                                "the initial parameters with random numbers of its own (0: the sample alone)")
    ladder_rungs: int = param(1, group="beyond", metavar="R", low=1,
                              help="replica exchange: chains form ladders of R temperatures, chain c at rung c mod R "
                                   "(1: no ladder)")
    ladder_top: float = param(10.0, group="beyond", metavar="RATIO", low=1.0, traced=True,
                              note="hottest over coldest rung temperature",
                              help="hottest rung's temperature over the coldest's, geometric spacing")
    exchange_every: int = param(0, group="beyond", metavar="N", low=0, note="0 = no swaps",
                                help="epochs between replica-exchange swap rounds of neighbouring rungs (0: no swaps)")

    def validate(self) -> None:
        """Raises ``ConfigError`` with a one-line message naming the bad option (the declarations, then these rules)."""
        check(self)
        if self.t0_acceptance > 0 and self.greedy:
            raise ConfigError("--auto-T0 and --greedy exclude each other (greedy is T = 0)")
        if self.chains % self.ladder_rungs:
            raise ConfigError(f"--ladder-rungs {self.ladder_rungs} must divide --chains {self.chains}")
        if self.exchange_every and self.ladder_rungs < 2:
            raise ConfigError("--exchange-every needs a ladder: --ladder-rungs of 2 or more")
        if self.k % self.speculative:
            raise ConfigError(f"--speculative {self.speculative} must divide -K {self.k}")

    @property
    def task(self) -> objective.Task:
        return objective.Task(hidden=tuple(self.hidden), energy=self.energy)

    @property
    def engine(self) -> sa.Config:
        n = self.task.mlp.n_params
        return sa.Config(n_params=n, k=self.k, proposal_size=min(self.k, n) if self.block else 1,
                         speculative=self.speculative, adapt_acceptance=self.adapt_acceptance)

    def settings(self, t0: float | None = None) -> sa.Settings:
        """The traced hyperparameters, with a settings axis of 1.

        ``t0`` replaces ``self.t0`` (and the reheat temperature where that is
        None): ``training.start`` passes the automatic T0 this way.
        """
        t0 = 0.0 if self.greedy else (self.t0 if t0 is None else t0)
        t_reheat = 0.0 if self.greedy else (t0 if self.t_reheat is None else self.t_reheat)
        settings = sa_settings(self, t0, t_reheat, self.target_energy)
        if self.energy == "feasible":
            settings = settings._replace(task=objective.make_weights(
                self.alpha, self.beta, self.limits_w, (self.posture_weight, self.floor_weight, self.range_weight, self.support_weight)))
        return jax.tree.map(lambda x: x[None], settings)


# The CLI's default (``python -m mjx_biped.anneal``; ``--paper`` runs the RunConfig defaults, the paper's
# settings): the configuration measured to converge (README "Offline training"; 64 chains, 2-core machine,
# 2000 epochs): T0 1e-4 and LimitsV ±0.2, 60/64 chains with all 50 postures stable; + a polish of 100
# Adam steps every 100 epochs, 63/64 and 56/64 converged; + LimitsW ±0.5, 64/64 converged (median epoch 11,
# median best energy 0.0016).  At equal wall time (benchmarks/walltime.py) more of the time in the polish wins:
# 500 steps every 20 epochs, median best energy 0.0012 at 30 s against 0.0018 with 100 steps every 100 (load
# ~9), and 300 epochs reach what 1000 do (median 0.00118 either way).  The paper's settings: 0/64 converged.
CONVERGING: dict = {"t0": 1e-4, "limits_w": (-0.5, 0.5), "limits_v": (-0.2, 0.2), "polish_every": 20,
                    "polish_steps": 500, "epochs": 300}


def paper_differences(config: RunConfig) -> list[str]:
    """``"--flag value (paper: x)"`` for each field that changes a chain's trajectory and differs from the
    paper's setting (the ``RunConfig`` default), plus ``--epochs``; "(default: x)" for fields beyond the paper."""
    default = RunConfig()
    names = [n for n in fields.identity_fields(RunConfig) | {"epochs"} if getattr(config, n) != getattr(default, n)]
    order = [f.name for f in dataclasses.fields(RunConfig)]
    said = lambda n: "default" if fields.declaration(RunConfig, n).group == "beyond" else "paper"
    return [f"{fields.flag(RunConfig, n)} {fields.show(getattr(config, n))} ({said(n)}: "
            f"{fields.show(getattr(default, n))})" for n in sorted(names, key=order.index)]


def sa_settings(config, t0: float, t_reheat: float | None, target_energy: float) -> sa.Settings:
    """``sa.Settings`` (no settings axis) of T0, the reheat temperature, the target energy and ``config``'s
    DeltaT, TempVar, DeltaEpoch, LimitsV and Eq. 3 weights (α, β, LimitsW): one assembly for both tasks."""
    return sa.Settings(
        schedule=make_schedule(t0, config.delta_t, config.temp_var, config.delta_epoch, t_reheat),
        limits_v=jnp.asarray(config.limits_v, jnp.float32),
        target_energy=jnp.float32(target_energy),
        task=objective.make_weights(config.alpha, config.beta, config.limits_w),
    )
