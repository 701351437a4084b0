"""Supervised retraining (Algorithm 4) of an online run's joint networks, from the shell.

    python -m mjx_biped.retrain runs/online-20261213-120000
"""

from __future__ import annotations

import pathlib
import sys

import jax

from mjx_biped.cli.args import Parser
from mjx_biped.engine import compilation, devices
from mjx_biped.runs.checkpoint import CheckpointError
from mjx_biped.runs.rundir import ConfigError
from mjx_biped.tasks.online import training
from mjx_biped.tasks.online.retrain import drive, fit, load_pairs


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="python -m mjx_biped.retrain",
                description="Supervised retraining (Algorithm 4) of the eight joint networks on the stable "
                            "(input, output) pairs an online run stored, with optax Adam; then the motion is "
                            "driven by the retrained networks without annealing.")
    p.add_argument("run_dir", type=pathlib.Path, help="a finished `python -m mjx_biped.online` run directory")
    p.add_argument("--steps", type=int, default=3000, help="Adam steps (default 3000)")
    p.add_argument("--batch", type=int, default=256, help="mini-batch size (default 256)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-drive", action="store_true", help="only fit; do not drive the motion")
    p.add_argument("--no-progress", action="store_true")
    ns = p.parse_args(argv)
    devices.use_cpu_cores()
    compilation.use_cache()
    try:
        if ns.steps < 1 or ns.batch < 1 or not ns.lr > 0:
            raise ConfigError("--steps and --batch must be positive and --lr > 0")
        config = training.load_config(ns.run_dir)
        x, y = load_pairs(ns.run_dir)
        params, result = fit(config.controller, x, y, jax.random.key(ns.seed), ns.steps, ns.batch, ns.lr,
                             config.limits_w)
        print(f"fit on {result.pairs} pairs: MSE {result.mse_start:.3g} -> {result.mse:.3g} rad^2, "
              f"largest error {result.max_abs:.3g} rad")
        if not ns.no_drive:
            print(training.format_table(drive(ns.run_dir, params, progress=not ns.no_progress).table))
    except (ConfigError, CheckpointError) as err:
        print(f"python -m mjx_biped.retrain: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
