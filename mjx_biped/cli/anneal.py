"""Offline SA training of the paper's Section 4.1 task (Algorithms 1-2) from the shell.

    python -m mjx_biped.anneal --chains 64            # the converging default (config.CONVERGING)
    python -m mjx_biped.anneal --chains 64 --paper    # the paper's settings exactly
    python -m mjx_biped.anneal --run-dir runs/a --epochs 600 --resume

A thin CLI over ``mjx_biped.tasks.offline.training``: it parses, checks, runs, and prints a
summary table.  Bad input prints one line to stderr and exits with code 2,
changing nothing on disk.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from mjx_biped.cli.args import Parser, add_arguments, add_cluster_arguments, agreed_config, join_cluster
from mjx_biped.engine import compilation, devices, distributed, sa
from mjx_biped.runs import fields, rundir
from mjx_biped.runs.checkpoint import CheckpointError
from mjx_biped.tasks.offline import objective, training
from mjx_biped.tasks.offline.config import CONVERGING, paper_differences

PROG = "python -m mjx_biped.anneal"
TITLES = {"run": "run", "sa": "annealing (paper symbols; the defaults shown are the paper's, which --paper runs)",
          "beyond": "beyond the paper"}


def parser() -> argparse.ArgumentParser:
    p = Parser(
        prog=PROG,
        description="Offline simulated-annealing training (Algorithm 2) of the 20-input/20-output MLP "
                    "on the paper's 50-posture frontal right-leg raise (Section 4.1). Energy (Eq. 3): "
                    "alpha*error_equal + beta*error_cm. Chains run vmapped in one compiled program; "
                    "checkpoints (orbax) and per-epoch metrics go to the run directory.",
        epilog="Ranges take '=' when they start with a minus: --limits-v=-0.1,0.1. "
               "Bad input prints one line and exits with code 2.")
    g = add_arguments(p, training.RunConfig, TITLES)["run"]
    g.add_argument("--run-dir", type=pathlib.Path, default=None, help="run directory (default runs/anneal-<UTC time>)")
    g.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its latest checkpoint")
    g.add_argument("--overwrite", action="store_true", help="replace a non-empty --run-dir")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--paper", action="store_true",
                   help="the paper's settings exactly (the defaults shown here); without it a fresh run starts from "
                        f"the project's converging default, {_preset_text()}; flags given override either")
    add_cluster_arguments(p)
    return p


def _preset_text() -> str:
    return ", ".join(f"{fields.flag(training.RunConfig, k)} {fields.show(v)}" for k, v in CONVERGING.items())


def _config(ns: argparse.Namespace) -> tuple[training.RunConfig, pathlib.Path]:
    """The run's config: the flags given over ``CONVERGING`` (fresh runs without ``--paper``) over the paper's."""
    if not ns.paper and not ns.resume:
        for name, value in CONVERGING.items():
            if getattr(ns, name) is None:
                setattr(ns, name, value)
    return rundir.config_from_args(ns, training.RunConfig, training.load_config, "anneal")


def summary_table(result: training.Result) -> str:
    """Best / median / worst chain by best energy, with the run's key figures."""
    r, cfg = result.report, result.config
    s = training.host_state(result.state)
    order = np.argsort(r.energy)
    picks = {"best": order[0], "median": order[len(order) // 2], "worst": order[-1]}
    conv = s.converged_epoch[0]
    rate = sa.acceptance_rate(s.worse_accepted[0], s.worse[0])
    last_rate = sa.acceptance_rate(result.last_info.worse_accepted, result.last_info.worse)
    mean = lambda x: f"{np.mean(x[np.isfinite(x)]):.1%}" if np.isfinite(x).any() else "n/a"
    lines = [f"{'chain':>12} {'energy':>9} {'err_equal':>9} {'err_cm':>8} {'stable':>7} "
             f"{'max exc(m)':>10} {'feasible':>8} {'floor(m)':>8} {'range(rad)':>10} {'rms(rad)':>8} {'conv@':>6} "
             f"{'acc_worse':>9}"]
    for name, c in picks.items():
        lines.append(f"{name + ' #' + str(c):>12} {r.energy[c]:9.5f} {r.error_equal[c]:9.5f} "
                     f"{r.error_cm[c]:8.5f} {r.stable_share[c]:7.0%} {r.max_excursion[c]:+10.4f} "
                     f"{r.feasible_share[c]:8.0%} {r.min_clearance[c]:+8.3f} {r.max_range_excess[c]:10.3f} "
                     f"{r.posture_rms[c]:8.3f} {(str(conv[c]) if conv[c] >= 0 else '-'):>6} {rate[c]:9.2f}")
    n_conv = int(np.sum(conv >= 0))
    conv_txt = (f"median epoch {int(np.median(conv[conv >= 0]))}" if n_conv else "none")
    task = cfg.task
    n_props = result.epochs_run * cfg.k * cfg.chains
    evaluations = result.epochs_run * cfg.k
    lines += [
        "",
        f"chains {cfg.chains}, epochs {int(s.epoch[0, 0])}, T0 {0 if cfg.greedy else result.t0:.4g}"
        f"{' (greedy)' if cfg.greedy else ''}"
        f"{f' (auto: {cfg.t0_acceptance:.0%} of sampled worse proposals accepted)' if cfg.t0_acceptance else ''}, DeltaT {cfg.delta_t}, TempVar {cfg.temp_var}, "
        f"DeltaEpoch {cfg.delta_epoch or 'never'}, K {cfg.k}, LimitsV {list(cfg.limits_v)}",
        f"all {task.n_postures} postures stable: {int(np.sum(r.stable_share >= 1.0))}/{cfg.chains} chains; "
        f"median stable share {np.median(r.stable_share):.0%}",
        f"all {task.n_postures} postures feasible (COM inside, no geom > {objective.FEASIBLE_DEPTH * 1000:g} mm under "
        f"the floor, within the MJCF joint ranges): {int(np.sum(r.feasible_share >= 1.0))}/{cfg.chains} chains; "
        f"median feasible share {np.median(r.feasible_share):.0%}",
        f"converged (best energy <= {cfg.target_energy:g}): {n_conv}/{cfg.chains} chains, {conv_txt}",
        f"worse moves accepted: {mean(rate)} over the run, {mean(last_rate)} in the last epoch",
        *([f"replica exchange: ladders of {cfg.ladder_rungs} rungs (T x 1 .. x {cfg.ladder_top:g}), swap rounds every "
           f"{cfg.exchange_every} epochs: {result.swaps[1]:,} of {result.swaps[0]:,} proposed swaps accepted in this call"]
          if cfg.exchange_every else []),
        *([f"local polish: {result.polishes} rounds of {cfg.polish_steps} Adam steps (lr {cfg.polish_lr:g}) from each "
           f"chain's best, {result.polishes * (cfg.polish_steps + 1):,} gradient evaluations per chain in this call "
           + (f", then {cfg.polish_lbfgs_steps} L-BFGS steps (zoom line search)" if cfg.polish_lbfgs_steps else "")
           + " (in the time below)"] if cfg.polish_every else []),
        f"this call: {n_props:,} proposals in {result.seconds:.1f} s "
        f"({n_props / max(result.seconds, 1e-9):,.0f} proposals/s, compile and checkpoints included)",
    ]
    if len(task.hidden) == 1:  # Eq. 2 models one hidden layer of p neurons
        cost = objective.cost_model(evaluations, task.mlp.sizes[0], task.n_postures, task.hidden[0])
        lines.append(f"paper cost model (Eq. 2, ep = {evaluations:,} evaluations per chain): T_e = {cost:,} "
                     f"operations per chain, {cost * cfg.chains / max(result.seconds, 1e-9) / 1e9:,.1f} G/s over all chains")
    differ = paper_differences(cfg)
    lines.append("settings: the paper's" if not differ else f"settings differing from the paper's: {', '.join(differ)}")
    lines.append(f"run directory: {result.run_dir}")
    return "\n".join(lines)


@distributed.fail_fast
def main(argv: list[str] | None = None) -> int:
    ns = parser().parse_args(argv)
    devices.use_cpu_cores()
    try:
        join_cluster(ns, PROG)
        compilation.use_cache()
        config, run_dir = agreed_config(ns, _config)
        distributed.check_divides(config.chains, "--chains")
        result = training.train(config, run_dir, resume=ns.resume, overwrite=ns.overwrite,
                                progress=not ns.no_progress and distributed.is_main())
    except (training.ConfigError, CheckpointError, distributed.DistributedError) as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    if not distributed.is_main():
        return 0
    print(summary_table(result))
    if ns.resume and result.epochs_run == 0:
        print(f"the run was already at epoch {result.config.epochs} with its summary written: nothing was run "
              "or changed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
